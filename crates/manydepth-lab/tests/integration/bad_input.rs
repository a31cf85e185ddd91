//! Bad options of the lab's commands: refused before any work, naming the option, with
//! nothing written.

use std::path::Path;
use std::process::{Command, Output};

use manydepth_testkit::assert_refused;

fn lab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth-lab"))
        .args(args)
        .output()
        .expect("run manydepth-lab")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn bad_synth_options_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("synth");
    for (option, value) in [("--supersample", "0"), ("--test-stride", "0")] {
        let run = lab(&["synth", "--out", s(&out), option, value]);
        assert_refused(&run, option);
        assert!(!out.exists());
    }
}

#[test]
fn numbers_beyond_any_real_use_are_refused_naming_the_option() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("synth");
    let synth_cases: [(&[&str], &str); 6] = [
        (&["--moving-cars", "1e9"], "--moving-cars"),
        (&["--width", "100000", "--height", "100000"], "--width"),
        (&["--supersample", "1000"], "--supersample"),
        (&["--frames", "18446744073709551615"], "--frames"),
        (
            &[
                "--val-sequences",
                "18446744073709551615",
                "--test-sequences",
                "2",
            ],
            "--val-sequences",
        ),
        (&["--speed-scale", "0"], "--speed-scale"),
    ];
    for (extra, needle) in synth_cases {
        let mut args = vec!["synth", "--out", s(&out)];
        args.extend_from_slice(extra);
        assert_refused(&lab(&args), needle);
        assert!(!out.exists());
    }
}
