//! What a command will need, estimated before it allocates: refused with a message when the
//! machine cannot hold it, rather than killed by the kernel half way.

use anyhow::{bail, Result};

/// Bytes the system can still give (Linux's MemAvailable); none where unknown.
pub fn available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Refuses `what` when its estimated `bytes` exceed the memory available.
pub fn check_fits(what: &str, bytes: u64) -> Result<()> {
    if let Some(free) = available() {
        if bytes > free {
            bail!(
                "{what} needs about {:.1} GB, more than the {:.1} GB this machine has available \
                 (use smaller sizes or batches)",
                bytes as f64 / 1e9,
                free as f64 / 1e9
            );
        }
    }
    Ok(())
}

/// Peak memory of a multi-frame prediction at `width` x `height` with `bins` planes and a batch
/// of `batch`: the activations (about 1.7 kB per input pixel, measured at 640x192) and the cost
/// volume with its masks, plus the networks (~0.2 GB).
pub fn inference(width: usize, height: usize, bins: usize, batch: usize) -> u64 {
    let pixels = (width * height * batch) as u64;
    let volume = (width / 4 * (height / 4) * bins * batch) as u64 * 4 * 4;
    pixels * 1_700 + volume + 200_000_000
}

/// Peak memory of a training step: about 10 kB per input pixel and sample (1.2 GB measured at
/// 4x320x96, the six networks, their gradients and Adam's moments included), with the cost
/// volume's planes.
pub fn training(width: usize, height: usize, bins: usize, batch: usize) -> u64 {
    let pixels = (width * height * batch) as u64;
    let volume = (width / 4 * (height / 4) * bins * batch) as u64 * 4 * 8;
    pixels * 10_000 + volume + 500_000_000
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimates_grow_with_the_work_and_huge_requests_are_refused() {
        assert!(inference(640, 192, 96, 1) < 1_000_000_000);
        assert!(training(640, 192, 96, 12) > training(320, 96, 96, 4));
        if available().is_some() {
            let err = check_fits("a test", u64::MAX / 2).unwrap_err().to_string();
            assert!(err.contains("a test needs"), "{err}");
        }
    }
}
