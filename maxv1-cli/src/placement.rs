//! `--backend`, `--device`, `--precision`: where the model of a command runs.

use clap::Args;
use maxv1_model::device::{Backend, Placement, Precision};

/// Where the model runs. Each flag left out keeps the default (or, for `maxv1 train`, the
/// configuration file's value).
#[derive(Debug, Args, Default, Clone, Copy)]
pub struct DeviceArgs {
    /// Compute backend: flex (CPU, default), ndarray (CPU), wgpu (GPU through Vulkan / Metal /
    /// DX12), cuda (only in a build with `--features cuda`).
    #[arg(long)]
    pub backend: Option<Backend>,
    /// Device index on the backend (default: its first, for wgpu its best, device).
    #[arg(long)]
    pub device: Option<usize>,
    /// f32 (default) or bf16 (weights and activations in bf16: half the memory).
    #[arg(long)]
    pub precision: Option<Precision>,
}

impl DeviceArgs {
    /// The placement these flags ask for, on top of `base`.
    pub fn over(&self, base: Placement) -> Placement {
        Placement {
            backend: self.backend.unwrap_or(base.backend),
            index: self.device.or(base.index),
            precision: self.precision.unwrap_or(base.precision),
        }
    }

    /// The placement these flags ask for, on top of the defaults.
    pub fn placement(&self) -> Placement {
        self.over(Placement::default())
    }
}
