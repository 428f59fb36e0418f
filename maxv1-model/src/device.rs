//! Where the model runs: the compute backend chosen at run time (`--backend`, `--device`) among
//! those compiled into this build.
//!
//! `flex` (Burn's SIMD + rayon CPU backend) is always there. `ndarray` (CPU, f32 only), `wgpu`
//! (Vulkan / Metal / DX12 GPUs; also llvmpipe's software Vulkan on a CPU machine) and `cuda`
//! (NVIDIA, needs the CUDA toolkit; its build downloads an LLVM bundle) are Cargo features of
//! the same names. ndarray and wgpu are in the default build (wgpu opens the system's GPU driver
//! at run time, so building needs none); cuda is opt-in.

use std::fmt;
use std::str::FromStr;

use burn::tensor::{Device, FloatDType};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Whether `device` is flex without autodiff: where maxv1's own CPU paths for products apply
/// (the row blocks of `layers::project`, [`crate::blas`]), reading flex's buffers directly.
pub(crate) fn plain_flex(device: &Device) -> bool {
    *device == Device::flex() && !device.is_autodiff()
}

/// Whether `device` is flex, without autodiff or under Burn's autodiff without its own
/// gradient checkpointing (maxv1 checkpoints layers itself, `planner::layer_checkpointing`):
/// where the kernels that read flex's buffers and join its graph as nodes of their own apply
/// ([`crate::blas`], `fused`).
pub(crate) fn flex_kernels(device: &Device) -> bool {
    let plain_graph =
        device.gradient_checkpointing_strategy() == Some(burn::backend::GradientCheckpointingStrategy::Disabled);
    plain_flex(device) || (plain_graph && *device == Device::flex())
}

/// A compute backend of Burn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// Burn's CPU backend (default).
    #[default]
    Flex,
    /// The ndarray CPU backend (feature `ndarray`; f32 only).
    Ndarray,
    /// A GPU through wgpu (feature `wgpu`).
    Wgpu,
    /// An NVIDIA GPU through CUDA (feature `cuda`).
    Cuda,
}

/// Every backend, in the order the help text lists them.
pub const ALL_BACKENDS: [Backend; 4] = [Backend::Flex, Backend::Ndarray, Backend::Wgpu, Backend::Cuda];

impl Backend {
    /// The name used on the command line and in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::Ndarray => "ndarray",
            Backend::Wgpu => "wgpu",
            Backend::Cuda => "cuda",
        }
    }

    /// Whether this build contains the backend.
    pub fn compiled(self) -> bool {
        match self {
            Backend::Flex => true,
            Backend::Ndarray => cfg!(feature = "ndarray"),
            Backend::Wgpu => cfg!(feature = "wgpu"),
            Backend::Cuda => cfg!(feature = "cuda"),
        }
    }

    /// An error saying how to get the backend unless this build contains it.
    pub fn require(self) -> Result<()> {
        if self.compiled() {
            return Ok(());
        }
        Err(ModelError::Backend(format!(
            "this build has no {} backend (built with: {}); rebuild with `cargo build --release --features {}`",
            self.name(),
            Backend::available().iter().map(|b| b.name()).collect::<Vec<_>>().join(", "),
            self.name()
        )))
    }

    /// The backends of this build.
    pub fn available() -> Vec<Backend> {
        ALL_BACKENDS.into_iter().filter(|b| b.compiled()).collect()
    }

    /// Whether the backend runs on a GPU driver (a machine without one cannot make its device).
    pub fn needs_driver(self) -> bool {
        matches!(self, Backend::Wgpu | Backend::Cuda)
    }

    /// The backends a test run exercises: every CPU backend of this build, and its GPU backends
    /// only where the environment variable `MAXV1_TEST_GPU` is `1`. The default build has wgpu
    /// but a machine may have no driver for it, and the README's test command must pass there;
    /// CI installs Mesa's llvmpipe (software Vulkan) and sets the variable, so every CI run
    /// executes the GPU kernels. Which backends were left out is printed (once); asking for GPU backends
    /// in a build without one panics, so a CI run cannot pass without them.
    pub fn under_test() -> Vec<Backend> {
        let gpu = std::env::var("MAXV1_TEST_GPU").is_ok_and(|v| v == "1");
        let built = Backend::available();
        assert!(
            !gpu || built.iter().any(|b| b.needs_driver()),
            "MAXV1_TEST_GPU=1 asks for the GPU backends, but this build has none (built with: {built:?})"
        );
        let (run, skip): (Vec<_>, Vec<_>) = built.into_iter().partition(|b| gpu || !b.needs_driver());
        // Once per process: the attention tests ask for their devices in every test.
        static SAID: std::sync::Once = std::sync::Once::new();
        if !skip.is_empty() {
            let names: Vec<_> = skip.iter().map(|b| b.name()).collect();
            SAID.call_once(|| {
                eprintln!(
                    "not tested: the {} backend (set MAXV1_TEST_GPU=1 where its driver is installed)",
                    names.join(", ")
                )
            });
        }
        run
    }

    /// Whether the backend computes in bf16 (ndarray does not).
    pub fn supports_bf16(self) -> bool {
        !matches!(self, Backend::Ndarray)
    }

    /// Device `index` of this backend (`None`: the backend's default device). For wgpu the index
    /// counts discrete GPUs; the default is the adapter wgpu ranks best, which on a machine
    /// without a GPU is a software (CPU) adapter such as llvmpipe.
    pub fn device(self, index: Option<usize>) -> Result<Device> {
        self.require()?;
        let single = |what: &str| match index {
            None | Some(0) => Ok(()),
            Some(i) => Err(ModelError::Backend(format!("{what} has one device (0), not device {i}"))),
        };
        match self {
            Backend::Flex => {
                single("flex")?;
                crate::blas::from_env()?;
                Ok(Device::flex())
            }
            Backend::Ndarray => single("ndarray").and_then(|_| ndarray_device()),
            Backend::Wgpu => wgpu_device(index),
            Backend::Cuda => cuda_device(index.unwrap_or(0)),
        }
    }
}

#[cfg(feature = "ndarray")]
#[allow(deprecated)] // burn 0.22 deprecates ndarray in favour of flex; the issue asks for both.
fn ndarray_device() -> Result<Device> {
    Ok(Device::ndarray())
}
#[cfg(not(feature = "ndarray"))]
fn ndarray_device() -> Result<Device> {
    unreachable!("checked by Backend::compiled")
}

/// Whether `device` is ndarray's (never, in a build without it).
#[cfg(feature = "ndarray")]
pub(crate) fn is_ndarray(device: &Device) -> bool {
    ndarray_device().is_ok_and(|d| *device == d)
}
#[cfg(not(feature = "ndarray"))]
pub(crate) fn is_ndarray(_: &Device) -> bool {
    false
}

/// The wgpu device, its adapter acquired here the first time (once per process and index), so
/// that a machine without a usable driver gets an error instead of a panic at the first tensor.
#[cfg(feature = "wgpu")]
fn wgpu_device(index: Option<usize>) -> Result<Device> {
    use std::sync::Mutex;

    use burn::tensor::DeviceKind;
    use burn::tensor::wgpu::WgpuInitError;
    /// Each index asked for, with the acquisition's error if it failed.
    type Acquired = Vec<(Option<usize>, std::result::Result<(), String>)>;
    static ACQUIRED: Mutex<Acquired> = Mutex::new(Vec::new());
    let kind = match index {
        None => DeviceKind::DefaultDevice,
        Some(i) => DeviceKind::DiscreteGpu(i),
    };
    let mut acquired = ACQUIRED.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let outcome = match acquired.iter().find(|(i, _)| *i == index) {
        Some((_, outcome)) => outcome.clone(),
        None => {
            let outcome = match Device::wgpu_options().device_kind(kind.clone()).init() {
                // Already opened (by a tensor made on this device before it was asked for here).
                Ok(_) | Err(WgpuInitError::Registration { .. }) => Ok(()),
                Err(e) => Err(e.to_string()),
            };
            acquired.push((index, outcome.clone()));
            outcome
        }
    };
    outcome.map(|()| Device::wgpu(kind)).map_err(|e| {
        let which = index.map_or("the default adapter".to_string(), |i| format!("discrete GPU {i}"));
        ModelError::Backend(format!(
            "wgpu could not open {which}: {e} (it needs a Vulkan, Metal, DX12 or OpenGL driver; on a machine \
             without a GPU, Mesa's software Vulkan: apt-get install mesa-vulkan-drivers libvulkan1)"
        ))
    })
}
#[cfg(not(feature = "wgpu"))]
fn wgpu_device(_: Option<usize>) -> Result<Device> {
    unreachable!("checked by Backend::compiled")
}

#[cfg(feature = "cuda")]
fn cuda_device(index: usize) -> Result<Device> {
    Ok(Device::cuda(index))
}
#[cfg(not(feature = "cuda"))]
fn cuda_device(_: usize) -> Result<Device> {
    unreachable!("checked by Backend::compiled")
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Backend {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Backend> {
        ALL_BACKENDS.into_iter().find(|b| b.name() == s).ok_or_else(|| {
            ModelError::Backend(format!("unknown backend '{s}' (expected one of: flex, ndarray, wgpu, cuda)"))
        })
    }
}

/// The floating-point type the model computes and stores its weights in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 everywhere (default; the parity tests' precision).
    #[default]
    F32,
    /// bf16 weights, activations and (when training) gradients and AdamW moments: half the
    /// memory. Burn has no mixed precision, so there are no f32 master weights.
    Bf16,
}

impl FromStr for Precision {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Precision> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(ModelError::Backend(format!("unknown precision '{s}' (expected f32 or bf16)"))),
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        })
    }
}

/// Where and how to run: backend, device index, precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Placement {
    /// The backend.
    pub backend: Backend,
    /// Its device (`None`: the backend's default).
    pub index: Option<usize>,
    /// The float type.
    pub precision: Precision,
}

impl Placement {
    /// The device, with its float type set. Must be called before any tensor is created on that
    /// device (Burn fixes a device's default dtype at its first tensor): a second call for the
    /// same device with another precision is an error.
    pub fn device(&self) -> Result<Device> {
        let mut device = self.backend.device(self.index)?;
        if self.precision == Precision::Bf16 && !self.backend.supports_bf16() {
            return Err(ModelError::Backend(format!("the {} backend has no bf16; use f32", self.backend)));
        }
        let dtype = match self.precision {
            Precision::F32 => FloatDType::F32,
            Precision::Bf16 => FloatDType::BF16,
        };
        if let Err(e) = device.configure(dtype) {
            // Already set (an earlier placement in this process): fine if it is the same type.
            let current = device.settings().float_dtype;
            if current != dtype {
                return Err(ModelError::Backend(format!(
                    "the {} device computes in {current:?} and cannot switch to {} (a device keeps the type it \
                     was first set to, and not every adapter has bf16): {e:?}",
                    self.backend, self.precision
                )));
            }
        }
        Ok(device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_missing_backends_say_how_to_get_them() {
        for b in ALL_BACKENDS {
            assert_eq!(b.name().parse::<Backend>().unwrap(), b);
        }
        assert!("tpu".parse::<Backend>().unwrap_err().to_string().contains("unknown backend 'tpu'"));
        // The CPU backend's default device is its one device.
        assert_eq!(Backend::Flex.device(None).unwrap(), Backend::Flex.device(Some(0)).unwrap());
        assert!(Backend::Flex.device(Some(1)).unwrap_err().to_string().contains("not device 1"));
        for b in ALL_BACKENDS.into_iter().filter(|b| !b.compiled()) {
            let e = b.device(None).unwrap_err().to_string();
            assert!(e.contains(&format!("--features {}", b.name())), "{e}");
        }
        assert_eq!("bf16".parse::<Precision>().unwrap(), Precision::Bf16);
        assert!("fp8".parse::<Precision>().is_err());
    }
}
