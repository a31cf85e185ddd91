//! Beyond the output rule ([`manydepth_io::output::check`]), one more for sequences: an output
//! folder never holds the frames it is made from, whose next run would read the outputs as
//! frames.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use manydepth_io::output::resolved;

/// Refuses an output folder that directly holds input frames: the next run over that folder
/// would read the outputs written beside them as frames. (A folder above the frames' own is
/// fine: its outputs are never listed with them.)
pub fn folder_apart(out_option: &str, out: &Path, frames: &[PathBuf]) -> Result<()> {
    let out = resolved(out);
    if let Some(frame) = frames
        .iter()
        .find(|f| resolved(f).parent() == Some(out.as_path()))
    {
        bail!(
            "{out_option} {}: holds the input frame {}; the outputs written there would be read \
             as frames by the next run (choose a folder outside the input)",
            out.display(),
            frame.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_folder_holding_the_frames_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let frame = dir.path().join("0001.png");
        std::fs::write(&frame, "x").unwrap();
        let spelled = dir.path().join("sub/..");
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        let err = folder_apart("--out", &spelled, std::slice::from_ref(&frame))
            .unwrap_err()
            .to_string();
        assert!(err.contains("holds the input frame"), "{err}");
        folder_apart("--out", &dir.path().join("sub"), &[frame]).unwrap();
    }
}
