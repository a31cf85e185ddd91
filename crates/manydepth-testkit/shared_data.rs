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
    // One file of the data, not a folder: cargo scans a watched folder recursively, and the
    // folder above the data holds this workspace, whose `target` changes with every build, so
    // every cargo command rebuilt the crates. Without the data nothing on disk is watched (a path
    // that does not exist would rebuild them every time): setting MANYDEPTH_SHARED, or CI=true,
    // reruns this script.
    // The manifest: every reference has one, the shared one and those
    // `scripts/make_reference.sh` makes.
    let marker = dir.join("reference").join("manifest.json");
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    if marker.is_file() {
        println!("cargo::rerun-if-changed={}", marker.display());
    } else if !ci {
        println!("cargo::rustc-cfg=without_shared_data");
    }
}
