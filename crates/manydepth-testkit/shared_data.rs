// The build script of each crate whose tests read the reference data (`include!`d from there):
// where the data is not found it sets `cfg(without_shared_data)`, under which those tests are
// reported as ignored, with the reason. The data is `MANYDEPTH_SHARED`, else `../shared` beside
// the workspace. CI always has it: under `CI=true` the tests run regardless, and fail without it.

fn main() {
    use std::path::PathBuf;
    println!("cargo::rustc-check-cfg=cfg(without_shared_data)");
    println!("cargo::rerun-if-env-changed=MANYDEPTH_SHARED");
    println!("cargo::rerun-if-env-changed=CI");
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let dir = match std::env::var("MANYDEPTH_SHARED") {
        Ok(d) if !d.is_empty() => PathBuf::from(d),
        _ => manifest.join("../../../shared"),
    };
    // The folder above it changes when the data appears or goes.
    if let Some(parent) = dir.parent().filter(|p| p.is_dir()) {
        println!("cargo::rerun-if-changed={}", parent.display());
    }
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    if !dir.join("reference").is_dir() && !ci {
        println!("cargo::rustc-cfg=without_shared_data");
    }
}
