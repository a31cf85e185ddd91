//! What the `manydepth` program's commands share with each other and with the lab's program
//! (`manydepth-lab`): the device option, option values and their messages, the output guard,
//! memory estimates, progress bars, and the program's entry point.

pub mod guard;
pub mod interrupt;
pub mod memory;
pub mod progress;
pub mod values;

use anyhow::Result;
use manydepth::{Device, DeviceSpec};

/// Where the networks run.
#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// cpu, cuda, cuda:N, wgpu, wgpu:N or vulkan (GPU backends need their cargo feature);
    /// without it, MANYDEPTH_DEVICE, else cpu.
    #[arg(long)]
    pub device: Option<DeviceSpec>,
}

/// The variable that names the device where no option does.
pub const DEVICE_VARIABLE: &str = "MANYDEPTH_DEVICE";

/// The devices `MANYDEPTH_DEVICE` names (comma-separated), or none where it is unset or empty;
/// a bad value is an error naming the variable.
pub fn devices_from_env() -> Result<Option<Vec<DeviceSpec>>> {
    let Ok(value) = std::env::var(DEVICE_VARIABLE) else {
        return Ok(None);
    };
    if value.trim().is_empty() {
        return Ok(None);
    }
    let specs = value
        .split(',')
        .map(|s| s.trim().parse::<DeviceSpec>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow::anyhow!("{DEVICE_VARIABLE}={value}: {e}"))?;
    Ok(Some(specs))
}

impl DeviceArgs {
    /// The device asked for: the option, else the variable, else the CPU.
    pub fn spec(&self) -> Result<DeviceSpec> {
        Ok(match (&self.device, devices_from_env()?) {
            (Some(spec), _) => *spec,
            (None, Some(specs)) => specs[0],
            (None, None) => DeviceSpec::Cpu,
        })
    }

    /// Opens the device, naming it when it cannot be opened.
    pub fn open(&self) -> Result<Device> {
        Ok(self.spec()?.open()?)
    }
}

/// A program's `main`: the allocator set for training (see [`keep_freed_memory`]), the
/// interrupt handler installed ([`interrupt`]), the command line parsed by `parse`, and `run`'s
/// error printed with option fields shown as flags. A bad
/// option is refused like any other bad input, with exit status 1 (help and `--version` exit 0).
pub fn main_of<C>(
    parse: impl FnOnce() -> Result<C, clap::Error>,
    run: impl FnOnce(C) -> Result<()>,
) -> std::process::ExitCode {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    keep_freed_memory();
    interrupt::install();
    let cli = match parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return match e.use_stderr() {
                true => std::process::ExitCode::FAILURE,
                false => std::process::ExitCode::SUCCESS,
            };
        }
    };
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", values::describe(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// Tells glibc to keep freed memory for reuse instead of returning it to the kernel.
///
/// A training step frees and allocates hundreds of megabytes of tensors. By default glibc maps
/// large blocks fresh and unmaps them when freed, and every thread allocates from its own arena
/// whose emptied heaps go back too; the kernel then zeroes each page again on its next use,
/// which on a busy virtual machine took a quarter of the step. One arena, no separate mapping
/// below 32 MiB (glibc's upper limit; larger tensors, such as the first features of a 640x192
/// batch of 12, are still mapped fresh) and trimming only beyond 2 GiB keep those pages in the
/// process. Must run before any thread starts.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: mallopt only sets allocator parameters; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 1);
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}
