//! AdamW whose resumed moments go where their parameter is.
//!
//! Burn 0.22's `ModuleOptimizer::load_record` (burn-optim `optim/module/module_optimizer.rs`)
//! rebuilds every parameter's state on `Device::default()`, in that device's float type, and the
//! first step only moves it to the parameter's device. In a build with a GPU backend (wgpu is in
//! the default build) the default device is that GPU: resuming a CPU run would start the GPU
//! runtime (a panic on a machine without a driver), and a bf16 run would get f32 moments that the
//! bf16 update then refuses. [`ResumableAdamW`] is Burn's [`AdamW`] with a state that is rebuilt
//! on the always-present CPU device instead (the checkpoint's bytes are in host memory anyway)
//! and, at its first step, moved to its parameter's device and cast to its parameter's type. The
//! update itself is Burn's, and the file is Burn's: the state is flattened exactly as AdamW's.

use burn::optim::{AdamW, AdamWState, LearningRate, Optimizer, RecordState, StateSink, StateSource};
use burn::tensor::{DType, Device, Tensor};

/// Burn's AdamW, its resumed state rebuilt on the CPU and matched to each parameter (module docs).
#[derive(Clone)]
pub struct ResumableAdamW(pub AdamW);

/// AdamW's state of one parameter; rebuilt from a checkpoint on the CPU device.
#[derive(Clone)]
pub struct ResumableState<const D: usize>(pub AdamWState<D>);

impl<const D: usize> RecordState for ResumableState<D> {
    fn state_flatten(&self, prefix: &str, out: &mut StateSink) {
        self.0.state_flatten(prefix, out);
    }

    fn state_unflatten(prefix: &str, src: &mut StateSource, _default: &Device) -> Option<Self> {
        AdamWState::state_unflatten(prefix, src, &Device::flex()).map(ResumableState)
    }
}

/// The state on `device` in `dtype` (a no-op for a state already there, as after every step).
fn matched<const D: usize>(mut state: AdamWState<D>, device: &Device, dtype: DType) -> AdamWState<D> {
    let fit = |t: Tensor<D>| {
        let t = if t.device() == *device { t } else { t.to_device(device) };
        if t.dtype() == dtype { t } else { t.cast(dtype) }
    };
    let m = state.momentum;
    state.momentum = burn::optim::AdaptiveMomentumState {
        time: m.time,
        moment_1: fit(m.moment_1),
        moment_2: fit(m.moment_2),
        max_moment_2: m.max_moment_2.map(fit),
    };
    state
}

impl Optimizer for ResumableAdamW {
    type State<const D: usize> = ResumableState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let state = state.map(|s| matched(s.0, &tensor.device(), tensor.dtype()));
        let (tensor, state) = self.0.step(lr, tensor, grad, state);
        (tensor, state.map(ResumableState))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        ResumableState(AdamW::to_device(state.0, device))
    }
}
