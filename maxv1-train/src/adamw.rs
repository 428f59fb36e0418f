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
//! first step, moved to its parameter's device and cast to its parameter's type. The file is
//! Burn's: the state is flattened exactly as AdamW's.
//!
//! The update is Burn's too, value for value, but for f32 parameters on flex it runs as one pass
//! over each parameter on rayon's workers (`fused_step`) instead of AdamW's dozen element-wise
//! tensor operations, each of which burn-flex runs on the calling thread below 4 Mi elements
//! (`simd/portable.rs`): in a full fine-tuning step of the mid preset those serial passes over
//! every weight, gradient and both moments were a sixth of the main thread's work (`perf
//! record` of `benches/train_step.rs`). The pass computes each element with the same f32
//! operations in the same order as burn-optim's `adamw.rs` @ 0.22.1, so the two agree to the
//! bit (tested), four or eight lanes at a time (`maxv1_model::widened!`: AVX2 where the CPU has
//! it).

use burn::optim::{
    AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, Optimizer, RecordState, StateSink,
    StateSource, join_path,
};
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

/// AdamW's hyper-parameters, as `AdamWConfig` takes them (AdamW keeps its own private).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hyper {
    /// `beta_1`, `beta_2`: the moments' decay.
    pub betas: [f32; 2],
    /// Added to the root of the second moment.
    pub epsilon: f32,
    /// Decoupled weight decay (times the learning rate).
    pub weight_decay: f32,
}

/// Burn's AdamW, its resumed state rebuilt on the CPU and matched to each parameter, its f32
/// update on flex one pass per parameter (module docs).
#[derive(Clone)]
pub struct ResumableAdamW {
    burn: AdamW,
    hyper: Hyper,
}

impl ResumableAdamW {
    /// AdamW with these hyper-parameters, without AMSGrad or cautious weight decay (AdamW's
    /// defaults).
    pub fn new(hyper: Hyper) -> ResumableAdamW {
        let burn = AdamWConfig::new()
            .with_beta_1(hyper.betas[0])
            .with_beta_2(hyper.betas[1])
            .with_epsilon(hyper.epsilon)
            .with_weight_decay(hyper.weight_decay)
            .build();
        ResumableAdamW { burn, hyper }
    }
}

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
        if fusable(&tensor, &grad, state.as_ref()) {
            let (tensor, state) = fused_step(self.hyper, lr, tensor, grad, state);
            return (tensor, Some(ResumableState(state)));
        }
        let (tensor, state) = self.burn.step(lr, tensor, grad, state);
        (tensor, state.map(ResumableState))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        ResumableState(AdamW::to_device(state.0, device))
    }
}

/// Whether [`fused_step`] applies: an f32 parameter, its gradient and moments on flex without
/// autodiff (where the optimizer runs), no AMSGrad maximum.
fn fusable<const D: usize>(tensor: &Tensor<D>, grad: &Tensor<D>, state: Option<&AdamWState<D>>) -> bool {
    let device = tensor.device();
    let on_cpu = |t: &Tensor<D>| t.dtype() == DType::F32 && t.device() == device;
    let moments = state.is_none_or(|s| {
        let m = &s.momentum;
        on_cpu(&m.moment_1) && on_cpu(&m.moment_2) && m.max_moment_2.is_none()
    });
    device == Device::flex() && !device.is_autodiff() && on_cpu(tensor) && on_cpu(grad) && moments
}

/// Elements per task of the fused update.
const TASK_ELEMENTS: usize = 1 << 14;

/// The f32 values of a tensor (without a copy where flex holds them alone and contiguous).
fn f32_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("f32 values (checked by `fusable`)")
}

/// One AdamW step of `tensor` as burn-optim 0.22.1's `AdamW::step` computes it, element by
/// element: `m1 = b1 m1 + (1 - b1) g`, `m2 = b2 m2 + (1 - b2) g^2` (on the first step without
/// the old moments), `delta = (m1 / (1 - b1^t)) / (sqrt(m2 / (1 - b2^t)) + eps)`, the weight
/// decayed by `1 - lr wd` where that is not 1, then `- lr delta`.
fn fused_step<const D: usize>(
    hyper: Hyper,
    lr: LearningRate,
    tensor: Tensor<D>,
    grad: Tensor<D>,
    state: Option<AdamWState<D>>,
) -> (Tensor<D>, AdamWState<D>) {
    let (shape, device) = (tensor.shape(), tensor.device());
    let [b1, b2] = hyper.betas;
    let (f1, f2) = (1.0 - b1, 1.0 - b2);
    let (mut p, g) = (f32_values(tensor), f32_values(grad));
    let (time, mut m1, mut m2, first) = match state {
        Some(s) => (s.momentum.time + 1, f32_values(s.momentum.moment_1), f32_values(s.momentum.moment_2), false),
        None => (1, vec![0.0; p.len()], vec![0.0; p.len()], true),
    };
    let t = time as i32;
    let (c1, c2) = (1f32 - b1.powi(t), 1f32 - b2.powi(t));
    let decay_rate = lr * f64::from(hyper.weight_decay);
    let keep = (decay_rate != 0.0).then_some((1.0 - decay_rate) as f32);
    let step = Step { b1, b2, f1, f2, c1, c2, epsilon: hyper.epsilon, lr: lr as f32, keep, first };
    let moments = m1.par_chunks_mut(TASK_ELEMENTS).zip(m2.par_chunks_mut(TASK_ELEMENTS));
    p.par_chunks_mut(TASK_ELEMENTS)
        .zip(moments)
        .zip(g.par_chunks(TASK_ELEMENTS))
        .for_each(|((p, (m1, m2)), g)| update(p, m1, m2, g, step));
    let tensor = |v: Vec<f32>| Tensor::<D>::from_data(TensorData::new(v, shape.clone()), &device);
    let momentum = AdaptiveMomentumState { time, moment_1: tensor(m1), moment_2: tensor(m2), max_moment_2: None };
    (tensor(p), AdamWState { momentum })
}

/// The scalars of one step, passed by value so that the loop keeps them in registers and
/// vectorises: behind a reference they might alias the slices it writes, and it would read
/// them (and `first`) from memory at every element.
#[derive(Clone, Copy)]
struct Step {
    b1: f32,
    b2: f32,
    f1: f32,
    f2: f32,
    c1: f32,
    c2: f32,
    epsilon: f32,
    lr: f32,
    keep: Option<f32>,
    first: bool,
}

maxv1_model::widened! {
    /// One chunk of [`fused_step`]'s update.
    fn update(p: &mut [f32], m1: &mut [f32], m2: &mut [f32], g: &[f32], step: Step) {
        let Step { b1, b2, f1, f2, c1, c2, epsilon, lr, keep, first } = step;
        for (((p, m1), m2), &g) in p.iter_mut().zip(m1.iter_mut()).zip(m2.iter_mut()).zip(g) {
            (*m1, *m2) = if first { (g * f1, g * g * f2) } else { (*m1 * b1 + g * f1, *m2 * b2 + g * g * f2) };
            let delta = (*m1 / c1) / ((*m2 / c2).sqrt() + epsilon);
            let decayed = keep.map_or(*p, |k| *p * k);
            *p = decayed - delta * lr;
        }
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
        let optim = ResumableAdamW::new(HYPER);
        let (param, grad) = (bf16(&[1.0, -1.0], &cpu), bf16(&[0.5, 0.5], &cpu));
        let (updated, state) = optim.step(1e-3, param, grad, Some(state));
        assert_eq!(updated.dtype(), DType::BF16);
        assert_eq!(state.expect("a state").0.momentum.moment_1.dtype(), DType::BF16);
    }

    const HYPER: Hyper = Hyper { betas: [0.9, 0.999], epsilon: 1e-8, weight_decay: 0.1 };

    /// Three steps of the fused update against Burn's AdamW from the same values: the
    /// parameters and both moments equal to the bit, with weight decay and without.
    #[test]
    fn the_fused_update_is_burns_adamw_to_the_bit() {
        let cpu = Device::flex();
        for weight_decay in [0.1, 0.0] {
            let hyper = Hyper { weight_decay, ..HYPER };
            let ours = ResumableAdamW::new(hyper);
            let burn = AdamWConfig::new().with_epsilon(1e-8).with_weight_decay(weight_decay).build();
            // 40,000 values: three tasks.
            let values = |seed: u32| -> Vec<f32> {
                (0..40_000u32)
                    .map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 20_011) as f32 / 9_000.0 - 1.1)
                    .collect()
            };
            let t = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [200, 200]), &cpu);
            let (mut a, mut b) = (t(values(1)), t(values(1)));
            let (mut sa, mut sb): (Option<ResumableState<2>>, Option<AdamWState<2>>) = (None, None);
            for step in 0..3u32 {
                let g = t(values(7 + step));
                assert!(fusable(&a, &g, sa.as_ref().map(|s| &s.0)));
                (a, sa) = ours.step(1e-2, a, g.clone(), sa);
                (b, sb) = burn.step(1e-2, b, g, sb);
                let bits = |t: &Tensor<2>| {
                    t.to_data().try_to_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                };
                let (ma, mb) = (&sa.as_ref().unwrap().0.momentum, &sb.as_ref().unwrap().momentum);
                assert_eq!(ma.time, mb.time);
                assert!(bits(&a) == bits(&b), "parameters differ at step {step} (weight decay {weight_decay})");
                assert!(
                    bits(&ma.moment_1) == bits(&mb.moment_1) && bits(&ma.moment_2) == bits(&mb.moment_2),
                    "moments"
                );
            }
        }
    }

    /// A bf16 parameter is not the fused update's: Burn's AdamW takes it.
    #[test]
    fn a_bf16_parameter_takes_burns_update() {
        let cpu = Device::flex();
        let (p, g) = (bf16(&[1.0, -1.0], &cpu), bf16(&[0.5, 0.5], &cpu));
        assert!(!fusable(&p, &g, None));
        let f32s = Tensor::<1>::from_data(TensorData::from([1.0f32, -1.0]), &cpu);
        assert!(fusable(&f32s, &f32s.clone(), None));
        assert!(!fusable(&f32s, &p, None));
    }
}
