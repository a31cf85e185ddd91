//! Choosing where the networks run: `cpu` (flex), `cuda[:N]`, `wgpu[:N]` or `vulkan`.
//!
//! Which backends exist is decided by cargo features; which one runs is decided here, at run
//! time, from a name. Every other part of the crate takes the resulting [`Device`].

use std::fmt;
use std::str::FromStr;

use burn::tensor::{Device, Tensor};

use crate::error::DeviceError;

/// A device by name, before it is opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum DeviceSpec {
    /// The CPU, through burn's pure-Rust flex backend.
    #[default]
    Cpu,
    /// The CUDA GPU with this index.
    Cuda(usize),
    /// A GPU through wgpu's choice of graphics API: `None` is wgpu's preferred adapter,
    /// `Some(i)` the i-th discrete GPU.
    Wgpu(Option<usize>),
    /// wgpu pinned to Vulkan, on its preferred adapter.
    Vulkan,
}

impl FromStr for DeviceSpec {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, DeviceError> {
        let unknown = || DeviceError::Unknown(s.to_string());
        let (name, index) = match s.split_once(':') {
            Some((name, i)) => (name, Some(i.parse::<usize>().map_err(|_| unknown())?)),
            None => (s, None),
        };
        match (name.to_ascii_lowercase().as_str(), index) {
            ("cpu" | "flex", None) => Ok(DeviceSpec::Cpu),
            ("cuda", i) => Ok(DeviceSpec::Cuda(i.unwrap_or(0))),
            ("wgpu", i) => Ok(DeviceSpec::Wgpu(i)),
            ("vulkan", None) => Ok(DeviceSpec::Vulkan),
            _ => Err(unknown()),
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(i) => write!(f, "cuda:{i}"),
            DeviceSpec::Wgpu(None) => write!(f, "wgpu"),
            DeviceSpec::Wgpu(Some(i)) => write!(f, "wgpu:{i}"),
            DeviceSpec::Vulkan => write!(f, "vulkan"),
        }
    }
}

impl DeviceSpec {
    /// The device, checked by running one small operation on it, so that a missing driver is
    /// reported here, naming the device, rather than deep inside the first prediction.
    pub fn open(self) -> Result<Device, DeviceError> {
        let device = self.construct()?;
        // GPU runtimes start lazily and report a missing driver by panicking; the probe turns
        // that into an error that names the device.
        let probe = std::panic::catch_unwind(|| {
            let t = Tensor::<1>::from_floats([1.0, 2.0], &device);
            t.sum().into_scalar::<f32>()
        });
        match probe {
            Ok(3.0) => Ok(device),
            Ok(v) => Err(self.unavailable(format!("a test sum gave {v}, not 3"))),
            Err(panic) => {
                let reason = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "its runtime failed to start".into());
                Err(self.unavailable(reason))
            }
        }
    }

    fn unavailable(self, reason: String) -> DeviceError {
        DeviceError::Unavailable {
            device: self.to_string(),
            reason,
        }
    }

    fn not_compiled(self, feature: &'static str) -> DeviceError {
        DeviceError::NotCompiled {
            device: self.to_string(),
            feature,
        }
    }

    /// The burn device for this name, where its backend is compiled in. This is the one place
    /// that picks a backend.
    fn construct(self) -> Result<Device, DeviceError> {
        match self {
            #[cfg(feature = "flex")]
            DeviceSpec::Cpu => Ok(Device::flex()),
            #[cfg(not(feature = "flex"))]
            DeviceSpec::Cpu => Err(self.not_compiled("flex")),
            #[cfg(feature = "cuda")]
            DeviceSpec::Cuda(i) => Ok(Device::cuda(i)),
            #[cfg(not(feature = "cuda"))]
            DeviceSpec::Cuda(_) => Err(self.not_compiled("cuda")),
            #[cfg(feature = "wgpu")]
            DeviceSpec::Wgpu(i) => Ok(Device::wgpu(match i {
                None => burn::tensor::DeviceKind::DefaultDevice,
                Some(i) => burn::tensor::DeviceKind::DiscreteGpu(i),
            })),
            #[cfg(not(feature = "wgpu"))]
            DeviceSpec::Wgpu(_) => Err(self.not_compiled("wgpu")),
            #[cfg(feature = "vulkan")]
            DeviceSpec::Vulkan => Ok(Device::vulkan(burn::tensor::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "vulkan"))]
            DeviceSpec::Vulkan => Err(self.not_compiled("vulkan")),
        }
    }
}

/// Whether `device` (with or without autodiff) runs on flex, where the crate's own CPU kernels
/// apply.
#[cfg(feature = "flex")]
pub(crate) fn is_flex(device: &Device) -> bool {
    matches!(
        device.clone().without_autodiff().as_dispatch(),
        burn::backend::DispatchDevice::Flex(_)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_print_back() {
        for name in ["cpu", "cuda:0", "cuda:3", "wgpu", "wgpu:1", "vulkan"] {
            assert_eq!(name.parse::<DeviceSpec>().unwrap().to_string(), name);
        }
        assert_eq!("cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
        assert!(matches!(
            "tpu".parse::<DeviceSpec>(),
            Err(DeviceError::Unknown(_))
        ));
        assert!("cuda:x".parse::<DeviceSpec>().is_err());
        assert!("vulkan:2".parse::<DeviceSpec>().is_err());
    }

    #[test]
    fn the_cpu_opens() {
        assert!(DeviceSpec::Cpu.open().is_ok());
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn a_backend_not_compiled_in_names_its_feature() {
        let err = DeviceSpec::Cuda(1).open().unwrap_err();
        assert_eq!(
            err,
            DeviceError::NotCompiled {
                device: "cuda:1".into(),
                feature: "cuda"
            }
        );
        assert!(err.to_string().contains("--features cuda"));
    }
}
