//! AdamW whose resumed moments go where their parameter is.
//!
//! Burn 0.22's `ModuleOptimizer::load_record` (burn-optim `optim/module/module_optimizer.rs`)
//! rebuilds every parameter's state on `Device::default()`, in that device's float type, and the
//! first step only moves it to the parameter's device. In a build with a GPU backend (wgpu is in
//! the default build) the default device is that GPU: resuming a CPU run would start the GPU
//! runtime (a panic on a machine without a driver), and a bf16 run would get f32 moments that the
//! bf16 update then refuses. [`ResumableAdamW`] is Burn's [`AdamW`] with a state that is rebuilt
//! on the always-present CPU device instead, in the type it was stored in (the checkpoint's
//! bytes are in host memory anyway, and a bf16 state is not widened on the way), and, at its
//! first step, moved to its parameter's device and cast to its parameter's type. The update
//! itself is Burn's, and the file is Burn's: the state is flattened exactly as AdamW's.

use burn::optim::{
    AdamW, AdamWState, AdaptiveMomentumState, LearningRate, Optimizer, RecordState, StateSink, StateSource, join_path,
};
use burn::tensor::{DType, Device, Tensor, TensorData};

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

    /// The leaves AdamW's derived `state_flatten` writes (`momentum.time`, `momentum.moment_1`,
    /// `momentum.moment_2`, `momentum.max_moment_2` if AMSGrad), each tensor on the CPU device
    /// in its stored type.
    fn state_unflatten(prefix: &str, src: &mut StateSource, _default: &Device) -> Option<Self> {
        let at = join_path(prefix, "momentum");
        let cpu = Device::flex();
        let host = |data: TensorData| {
            let dtype = data.dtype();
            Tensor::<D>::from_data(data, (&cpu, dtype))
        };
        let time = usize::try_from(src.take_scalar(&at, "time")?).ok()?;
        let moment_1 = host(src.take_tensor(&at, "moment_1")?);
        let moment_2 = host(src.take_tensor(&at, "moment_2")?);
        let max_moment_2 = src.take_tensor(&at, "max_moment_2").map(host);
        let momentum = AdaptiveMomentumState { time, moment_1, moment_2, max_moment_2 };
        Some(ResumableState(AdamWState { momentum }))
    }
}

/// The state on `device` in `dtype` (a no-op for a state already there, as after every step).
fn matched<const D: usize>(mut state: AdamWState<D>, device: &Device, dtype: DType) -> AdamWState<D> {
    let fit = |t: Tensor<D>| {
        let t = if t.device() == *device { t } else { t.to_device(device) };
        if t.dtype() == dtype { t } else { t.cast(dtype) }
    };
    let m = state.momentum;
    state.momentum = AdaptiveMomentumState {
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::FloatDType;

    fn bf16(values: &[f32], device: &Device) -> Tensor<1> {
        Tensor::<1>::from_data(TensorData::from(values), device).cast(FloatDType::BF16)
    }

    /// What Burn's own AdamW state writes is read back leaf for leaf, in its stored type (bf16
    /// here, where the CPU device computes in f32), and a missing leaf is no state.
    #[test]
    fn the_state_burn_flattens_is_read_back_in_its_stored_type() {
        let cpu = Device::flex();
        let (m1, m2) = ([0.5f32, -1.25, 3.0], [0.25f32, 2.0, 0.125]);
        let state = AdamWState {
            momentum: AdaptiveMomentumState {
                time: 7,
                moment_1: bf16(&m1, &cpu),
                moment_2: bf16(&m2, &cpu),
                max_moment_2: None,
            },
        };
        let mut sink = StateSink::default();
        state.state_flatten("42", &mut sink);
        let scalars: std::collections::BTreeMap<String, _> = sink.scalars.iter().cloned().collect();
        let source = |skip: &str| {
            let mut src = StateSource::new(scalars.clone());
            for (name, data) in sink.tensors.iter().filter(|(n, _)| !n.ends_with(skip)) {
                src.insert_tensor(name.clone(), data.clone());
            }
            src
        };
        let back = ResumableState::<1>::state_unflatten("42", &mut source("none"), &cpu).expect("a state");
        let m = back.0.momentum;
        assert_eq!(m.time, 7);
        assert_eq!(m.moment_1.dtype(), DType::BF16);
        assert_eq!(m.moment_1.into_data().convert::<f32>().try_to_vec::<f32>().unwrap(), m1);
        assert_eq!(m.moment_2.into_data().convert::<f32>().try_to_vec::<f32>().unwrap(), m2);
        assert!(m.max_moment_2.is_none());
        assert!(ResumableState::<1>::state_unflatten("42", &mut source("moment_2"), &cpu).is_none());
    }

    /// At its first step a resumed state takes its parameter's type: an f32 state and a bf16
    /// parameter give a bf16 update and bf16 moments (Burn's AdamW alone refuses the mix).
    #[test]
    fn a_resumed_state_takes_its_parameters_type_at_the_first_step() {
        let cpu = Device::flex();
        let f32s = |v: &[f32]| Tensor::<1>::from_data(TensorData::from(v), &cpu);
        let state = ResumableState(AdamWState {
            momentum: AdaptiveMomentumState {
                time: 1,
                moment_1: f32s(&[0.1, 0.2]),
                moment_2: f32s(&[0.01, 0.04]),
                max_moment_2: None,
            },
        });
        let optim = ResumableAdamW(burn::optim::AdamWConfig::new().build());
        let (param, grad) = (bf16(&[1.0, -1.0], &cpu), bf16(&[0.5, 0.5], &cpu));
        let (updated, state) = optim.step(1e-3, param, grad, Some(state));
        assert_eq!(updated.dtype(), DType::BF16);
        assert_eq!(state.expect("a state").0.momentum.moment_1.dtype(), DType::BF16);
    }
}
