//! Where the learner's tensors live: the CPU (burn's flex backend, the default) or a GPU through
//! burn's wgpu backend on Vulkan (cargo feature `wgpu`).
//!
//! Receives a [`DeviceChoice`] (`--device cpu|wgpu`, `[learner] device`); produces the autodiff
//! [`Device`] the learner's networks and optimizer state are created on, or an error that names
//! what is missing: a build without the feature, no Vulkan loader, no Vulkan driver (ICD), no
//! adapter. The GPU is never chosen implicitly: burn's `Device::default()` prefers wgpu once the
//! feature is on, so the learner never calls it.
//!
//! The wgpu runtime is initialized once per process (burn refuses a second initialization of a
//! selector), with the Vulkan API pinned, and the outcome — device or error — is kept for every
//! later caller.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::LearnerError;

/// The learner's device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// burn's flex backend on the CPU; the loss head runs on the host (see `ppo.rs`).
    #[default]
    Cpu,
    /// burn's wgpu backend on the first Vulkan adapter (a discrete GPU before an integrated one
    /// before a CPU one such as Mesa's lavapipe); the whole update runs on it.
    Wgpu,
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Cpu => "cpu",
            Self::Wgpu => "wgpu",
        })
    }
}

impl FromStr for DeviceChoice {
    type Err = LearnerError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "wgpu" => Ok(Self::Wgpu),
            other => Err(LearnerError::Config { key: "device", reason: format!("`{other}` is not one of cpu, wgpu") }),
        }
    }
}

/// Exit status of a learner process whose device cannot be opened: `sitecrew train` then stops
/// with the learner's message instead of restarting it.
pub const EXIT_DEVICE: i32 = 4;

/// Whether this build has the wgpu backend (cargo feature `wgpu`).
pub const WGPU_BUILT: bool = cfg!(feature = "wgpu");

/// The autodiff device of `choice`, or a [`LearnerError::Device`] naming what is missing.
pub fn open(choice: DeviceChoice) -> Result<Device, LearnerError> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::flex().autodiff()),
        DeviceChoice::Wgpu => wgpu().map(|d| d.autodiff()),
    }
}

/// A name for the adapter behind `choice`'s device, for logs and benchmark reports.
pub fn describe(choice: DeviceChoice) -> String {
    match choice {
        DeviceChoice::Cpu => "cpu (burn flex)".into(),
        DeviceChoice::Wgpu => adapter_name().unwrap_or_else(|| "wgpu (not initialized)".into()),
    }
}

#[cfg(not(feature = "wgpu"))]
fn wgpu() -> Result<Device, LearnerError> {
    Err(LearnerError::Device(
        "this sitecrew was built without the GPU learner: build it with `cargo build --release --features wgpu` \
         (see README, \"The learner on a GPU\")"
            .into(),
    ))
}

#[cfg(not(feature = "wgpu"))]
fn adapter_name() -> Option<String> {
    None
}

#[cfg(feature = "wgpu")]
static WGPU: std::sync::OnceLock<Result<(Device, String), String>> = std::sync::OnceLock::new();

#[cfg(feature = "wgpu")]
fn wgpu() -> Result<Device, LearnerError> {
    use burn::tensor::DeviceKind;
    use burn::tensor::wgpu::WgpuBackend;

    let outcome = WGPU.get_or_init(|| {
        Device::wgpu_options()
            .graphics_api(WgpuBackend::Vulkan)
            .device_kind(DeviceKind::DefaultDevice)
            .init_with_setup()
            .map(|(device, setup)| {
                let info = setup.adapter.get_info();
                (
                    device,
                    format!(
                        "wgpu/vulkan: {} ({:?}, driver {} {})",
                        info.name, info.device_type, info.driver, info.driver_info
                    ),
                )
            })
            .map_err(|e| explain(&e.to_string()))
    });
    match outcome {
        Ok((device, _)) => Ok(device.clone()),
        Err(message) => Err(LearnerError::Device(message.clone())),
    }
}

#[cfg(feature = "wgpu")]
fn adapter_name() -> Option<String> {
    WGPU.get().and_then(|r| r.as_ref().ok()).map(|(_, name)| name.clone())
}

/// burn's initialization error with what to install.
#[cfg(feature = "wgpu")]
fn explain(error: &str) -> String {
    format!(
        "no usable Vulkan device for `--device wgpu` ({error}). It needs the Vulkan loader (libvulkan.so.1, Debian \
         `libvulkan1`) and a Vulkan driver: on NVIDIA the driver's Vulkan ICD (nvidia_icd.json; containers that mount \
         only the compute libraries lack it, see NVIDIA_DRIVER_CAPABILITIES=graphics), elsewhere Mesa (`apt-get \
         install mesa-vulkan-drivers`, which also gives the CPU driver lavapipe). `vulkaninfo --summary` lists what \
         the loader finds; VK_DRIVER_FILES names an ICD file explicitly. `--device cpu` needs none of it."
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_and_print() {
        for c in [DeviceChoice::Cpu, DeviceChoice::Wgpu] {
            assert_eq!(c.to_string().parse::<DeviceChoice>().unwrap(), c);
        }
        let e = "cuda".parse::<DeviceChoice>().unwrap_err().to_string();
        assert!(e.contains("device") && e.contains("cuda") && e.contains("cpu, wgpu"), "{e}");
    }

    #[cfg(not(feature = "wgpu"))]
    #[test]
    fn wgpu_without_the_feature_says_how_to_build_it() {
        let e = open(DeviceChoice::Wgpu).unwrap_err().to_string();
        assert!(e.contains("--features wgpu"), "{e}");
    }
}
