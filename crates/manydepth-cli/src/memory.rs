//! What a command will need, estimated before it allocates: refused with a message when the
//! process cannot hold it (its memory limits, its cgroup's, the system's available memory:
//! [`manydepth_io::resources`]), rather than killed by the kernel half way.

use anyhow::Result;

/// Refuses `what` when its estimated `bytes` exceed the memory the process may still use.
pub fn check_fits(what: &str, bytes: u64) -> Result<()> {
    Ok(manydepth_io::resources::check_memory(what, bytes)?)
}

/// Peak memory of a multi-frame prediction at `width` x `height` with `bins` planes and a batch
/// of `batch` ([`manydepth::predict::inference_memory`]).
pub fn inference(width: usize, height: usize, bins: usize, batch: usize) -> u64 {
    manydepth::predict::inference_memory(width, height, bins, batch)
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
        if manydepth_io::resources::available_memory().is_some() {
            let err = check_fits("a test", u64::MAX / 2).unwrap_err().to_string();
            assert!(err.contains("a test needs"), "{err}");
        }
    }
}
