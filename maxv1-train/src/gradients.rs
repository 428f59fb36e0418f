//! The gradients of one optimizer step, and the step itself: summed on the main device, or
//! spread over several devices (each parameter summed and updated on the device Burn's
//! `MultiGradientsParams` picks for it, so its AdamW moments live there); global-norm clipping
//! over either (PyTorch's `clip_grad_norm_`: Burn's own clipping is per parameter tensor).

use std::path::PathBuf;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, ModuleOptimizer, MultiGradientsParams};
use burn::tensor::{Device, Tensor};
use maxv1_model::planner::MaxV1;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// Where several devices' gradients are summed and the optimizer runs (Burn's
/// `MultiDeviceOptim`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MultiDeviceOptim {
    /// On the first device (`OptimMainDevice`): it holds every gradient sum and AdamW moment.
    #[default]
    Main,
    /// Each parameter on one device, chosen from its id (`OptimSharded`): the gradient sums and
    /// AdamW moments are spread over the devices; the updated weights return to the first.
    Sharded,
}

impl std::str::FromStr for MultiDeviceOptim {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "main" => Ok(MultiDeviceOptim::Main),
            "sharded" => Ok(MultiDeviceOptim::Sharded),
            _ => Err(format!("unknown multi-device optimizer '{s}' (main, sharded)")),
        }
    }
}

/// A step's gradients.
pub enum StepGradients {
    /// All on the main device.
    Main(GradientsParams),
    /// Per device, each device's partial sum (summed per parameter by the optimizer step);
    /// `main` is where the updated weights go.
    Sharded {
        /// The partial sums.
        grads: MultiGradientsParams,
        /// The first device.
        main: Device,
    },
}

/// Sum of squares of the gradients, then scaling; each parameter's gradient is in one of `grads`.
struct GradNorm<'a> {
    grads: Vec<&'a mut GradientsParams>,
    sum_sq: f64,
    scale: Option<f32>,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        for grads in self.grads.iter_mut() {
            match self.scale {
                None => {
                    if let Some(g) = grads.get::<D>(param.id) {
                        self.sum_sq += g.powi_scalar(2).sum().into_scalar::<f64>();
                    }
                }
                Some(s) => {
                    if let Some(g) = grads.remove::<D>(param.id) {
                        grads.register(param.id, g.mul_scalar(s));
                    }
                }
            }
        }
    }
}

/// Sums each parameter's partial gradients on the device the optimizer will use for it (as
/// `MultiGradientsParams::remove` does), leaving one gradient per parameter.
struct Reduce<'a>(&'a mut MultiGradientsParams);

impl ModuleVisitor for Reduce<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some((sum, device)) = self.0.remove::<D>(param.id) {
            // Replicas may share a device (the CPU): any entry of that device serves.
            let entry = self.0.grads.iter_mut().find(|(_, d)| *d == device).expect("the device came from an entry");
            entry.0.register(param.id, sum);
        }
    }
}

impl StepGradients {
    /// Clips to a global L2 norm of `max`; returns the norm before clipping.
    pub fn clip(&mut self, model: &MaxV1, max: f32) -> f64 {
        let grads: Vec<&mut GradientsParams> = match self {
            StepGradients::Main(g) => vec![g],
            StepGradients::Sharded { grads, .. } => {
                model.visit(&mut Reduce(grads));
                grads.grads.iter_mut().map(|(g, _)| g).collect()
            }
        };
        let mut v = GradNorm { grads, sum_sq: 0.0, scale: None };
        model.visit(&mut v);
        let norm = v.sum_sq.sqrt();
        if norm > max as f64 {
            v.scale = Some((max as f64 / (norm + 1e-6)) as f32);
            model.visit(&mut v);
        }
        norm
    }

    /// The step's gradient norm where it decides nothing but divergence (no clipping): on one
    /// device the global L2 norm; sharded, the norm over the devices' partial sums, which is
    /// finite exactly when every partial sum is (and leaves them as the optimizer expects).
    pub fn norm_for_divergence(&mut self, model: &MaxV1) -> f64 {
        let grads: Vec<&mut GradientsParams> = match self {
            StepGradients::Main(g) => vec![g],
            StepGradients::Sharded { grads, .. } => grads.grads.iter_mut().map(|(g, _)| g).collect(),
        };
        let mut v = GradNorm { grads, sum_sq: 0.0, scale: None };
        model.visit(&mut v);
        v.sum_sq.sqrt()
    }

    /// Clips the gradients to a global norm of `clip` (when given) and stops the run if their
    /// norm is not finite, before the step is applied: a NaN gradient with a finite loss would
    /// otherwise poison the weights. Returns the norm.
    pub fn check(
        &mut self,
        model: &MaxV1,
        clip: Option<f32>,
        step: usize,
        last_checkpoint: &Option<PathBuf>,
    ) -> Result<f64> {
        let norm = match clip {
            Some(max) => self.clip(model, max),
            None => self.norm_for_divergence(model),
        };
        if norm.is_finite() {
            Ok(norm)
        } else {
            Err(TrainError::NonFiniteGradient { step, norm, last_checkpoint: last_checkpoint.clone() })
        }
    }

    /// The optimizer step.
    pub fn apply(self, optim: &mut ModuleOptimizer, lr: f64, model: MaxV1) -> MaxV1 {
        match self {
            StepGradients::Main(g) => optim.step(lr, model, g),
            // Validation, checkpoints and the next step's replicas start from the first device.
            StepGradients::Sharded { grads, main } => optim.step_multi(lr, model, grads).fork(&main),
        }
    }
}
