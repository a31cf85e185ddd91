//! What a command will need, estimated before it allocates: refused with a message when the
//! process cannot hold it (its memory limits, its cgroup's, the system's available memory:
//! [`manydepth_io::resources`]), rather than killed by the kernel half way.

use anyhow::Result;

/// Refuses `what` when its estimated `bytes` exceed the memory the process may still use.
pub fn check_fits(what: &str, bytes: u64) -> Result<()> {
    Ok(manydepth_io::resources::check_memory(what, bytes)?)
}

/// Peak memory of a multi-frame prediction at `width` x `height` with `bins` planes and a batch
/// of `batch` ([`manydepth::inference_memory`]).
pub fn inference(width: usize, height: usize, bins: usize, batch: usize) -> u64 {
    manydepth::inference_memory(width, height, bins, batch)
}

/// Peak memory of a training step: 0.9 GB for the six networks, their gradients, Adam's
/// moments and the program, 6 kB per input pixel and sample, and the cost volume's planes.
/// Measured peak address space (release, flex, 2 steps): 0.87 GB at 1x64x64 with 8 planes,
/// 0.96 GB at 4x192x64 and 1.28 GB at 4x320x96 with 96; the estimate is 0.93, 1.20 and 1.66.
pub fn training(width: usize, height: usize, bins: usize, batch: usize) -> u64 {
    let pixels = (width * height * batch) as u64;
    let volume = (width / 4 * (height / 4) * bins * batch) as u64 * 4 * 8;
    pixels * 6_000 + volume + 900_000_000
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
