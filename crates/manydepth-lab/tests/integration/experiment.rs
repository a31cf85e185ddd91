//! The experiment end to end at a tiny size: data, training, every evaluation, and a rerun
//! that finds everything done.

use std::path::Path;
use std::process::Command;

use manydepth_testkit::assert_success;

fn tiny_experiment(out: &Path) -> std::process::Output {
    tiny_experiment_with(out, &[])
}

fn tiny_experiment_with(out: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth-lab"))
        .args(["experiment", "--out", out.to_str().unwrap()])
        .args(extra)
        .args(["--sequences", "4", "--frames", "5"])
        .args(["--render-width", "64", "--render-height", "64"])
        .args(["--width", "64", "--height", "64"])
        .args(["--batch-size", "2", "--steps", "2", "--eval-every", "1"])
        .args(["--seeds", "0,1"])
        .output()
        .unwrap()
}

#[test]
fn the_experiment_runs_end_to_end_at_a_tiny_size() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("exp");
    let run = tiny_experiment(&out);
    assert_success(&run);
    let results = std::fs::read_to_string(out.join("results.md")).unwrap();
    for row in [
        "| untrained | multi |",
        "| manydepth | teacher |",
        "| manydepth | static |",
        "| no_motion_masking | mono |",
        "Training helps",
    ] {
        assert!(
            results.contains(row),
            "results.md lacks {row:?}:\n{results}"
        );
    }
    for picture in ["curves.png", "curves_paired.png"] {
        assert!(
            results.contains(&format!("]({picture})")) && out.join(picture).is_file(),
            "{picture} drawn and shown"
        );
    }
    // The curve table pairs multi with mono and with the teacher at every step.
    let row = results.lines().find(|l| l.starts_with("| 1 |")).unwrap();
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    assert!(
        cells[9].contains('±') && cells[10].contains('±'),
        "step 1 lacks its paired differences: {row}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let runs = json["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4, "two variants, two seeds");
    let curve = runs[0]["curve"].as_array().unwrap();
    assert_eq!(
        curve
            .iter()
            .map(|p| p["step"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        [0, 1, 2],
        "scored untrained and at every step"
    );
    assert!(curve[2]["scores"][0]["report"]["static_pixels"]["metrics"]["abs_rel"].is_number());
    let findings = json["findings"].as_array().unwrap();
    assert!(findings
        .iter()
        .all(|f| f["seeds"] == 2 && f["standard_error"].is_number()));
    assert!(
        results.contains("±"),
        "means come with their spread:\n{results}"
    );
    // Rerunning finds everything done: no training, the same table.
    let again = tiny_experiment(&out);
    assert_success(&again);
    assert!(!String::from_utf8_lossy(&again.stderr).contains("training"));
    // Another recipe in the same folder would mix runs: refused before anything runs.
    let other = tiny_experiment_with(&out, &["--learning-rate", "3e-5"]);
    assert!(!other.status.success());
    let stderr = String::from_utf8_lossy(&other.stderr);
    assert!(
        stderr.contains("recipe.json") && stderr.contains("Adam 3e-5"),
        "{stderr}"
    );
    // A run stopped off track stays stopped, until --keep-off-track takes it on from there.
    let record = out.join("runs/manydepth_seed0/off_track.json");
    std::fs::write(&record, r#"{"step":1,"reason":"a test's record"}"#).unwrap();
    let stopped = tiny_experiment(&out);
    assert_success(&stopped);
    let results = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(results.contains("stopped off track at step 1"), "{results}");
    let going_on = tiny_experiment_with(&out, &["--keep-off-track"]);
    assert_success(&going_on);
    assert!(String::from_utf8_lossy(&going_on.stderr).contains("going on (--keep-off-track)"));
    let results = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(!results.contains("stopped off track"), "{results}");
    assert!(!record.exists(), "the stop is lifted for good");
}
