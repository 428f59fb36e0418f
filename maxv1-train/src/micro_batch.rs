//! One micro-batch of a training step: its samples and what their loss needs (mode,
//! scheduled-sampling probability and draws), the loss (paper section "Next Waypoint
//! Prediction": the distance loss over the 10 waypoint tokens, or the text baseline's
//! cross-entropy), and its forward and backward pass. The single-device step and the parallel
//! workers ([`crate::parallel`]) both run micro-batches through here.

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use maxv1_loss::{IGNORE_INDEX, distance_loss, next_token_cross_entropy};
use maxv1_model::planner::{MaxV1, Mode, NUM_WAYPOINTS};

use crate::error::Result;
use crate::examples::Example;
use crate::scheduled_sampling::{mix, stream, teacher_forcing};

/// One micro-batch and what its loss needs to know.
#[derive(Debug)]
pub struct MicroBatch {
    /// Position in the step (0-based), in the single-device order.
    pub index: usize,
    /// The samples.
    pub examples: Vec<Example>,
    /// Regression or text.
    pub mode: Mode,
    /// Scheduled-sampling probability.
    pub p_ss: f64,
    /// Run seed (scheduled-sampling draws).
    pub seed: u64,
    /// Optimizer step (scheduled-sampling draws).
    pub step: usize,
    /// Index of its first sample in the step (scheduled-sampling draws).
    pub first: usize,
    /// The loss is divided by this before the backward pass (the micro-batches of the step).
    pub divisor: f32,
}

/// What a micro-batch reports besides its gradients.
#[derive(Debug, Clone)]
pub struct MicroOutcome {
    /// [`MicroBatch::index`].
    pub index: usize,
    /// Mean loss of its samples (before `divisor`); not finite: no gradients were taken.
    pub loss: f64,
    /// Placeholders fed a prediction.
    pub fed: usize,
    /// Placeholders that could have been.
    pub eligible: usize,
}

/// The forward and backward pass of one micro-batch on `model`'s device.
pub fn micro_step(model: &MaxV1, b: &MicroBatch) -> Result<(GradientsParams, MicroOutcome)> {
    // Every sample of it was skipped as unreadable (`skip_bad_samples`): it adds nothing.
    if b.examples.is_empty() {
        return Ok((GradientsParams::new(), MicroOutcome { index: b.index, loss: 0.0, fed: 0, eligible: 0 }));
    }
    let (loss, outcome) = batch_loss(model, b)?;
    if !outcome.loss.is_finite() {
        return Ok((GradientsParams::new(), outcome));
    }
    let grads = loss.div_scalar(b.divisor).backward();
    Ok((GradientsParams::from_grads(grads, model), outcome))
}

fn tensor2(rows: &[[f32; 2]; NUM_WAYPOINTS], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(rows.iter().flatten().copied().collect::<Vec<_>>(), [NUM_WAYPOINTS, 2]), device)
}

/// Loss of one micro-batch (mean over its samples), and its outcome: the loss's value and the
/// placeholders fed predictions / the placeholders that could have been.
pub fn batch_loss(model: &MaxV1, b: &MicroBatch) -> Result<(Tensor<1>, MicroOutcome)> {
    let (batch, mode, p_ss, seed, step, first) = (&b.examples[..], b.mode, b.p_ss, b.seed, b.step, b.first);
    let device = model.device();
    // The first pass of scheduled sampling runs without autodiff: it only supplies inputs.
    let inference = (mode == Mode::Regression && p_ss > 0.0).then(|| model.valid());
    let mut losses = Vec::with_capacity(batch.len());
    let (mut fed, mut eligible) = (0, 0);
    for (k, ex) in batch.iter().enumerate() {
        let loss = match mode {
            Mode::Regression => {
                let tf = teacher_forcing(&ex.target);
                let prev = match &inference {
                    None => tf,
                    Some(m) => {
                        let first_pass = m.forward_waypoints(&ex.sample, tensor2(&tf, &m.device()))?;
                        let v = first_pass.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| {
                            maxv1_model::ModelError::Readback {
                                what: format!("the first pass of {}", ex.token),
                                reason: format!("{e:?}"),
                            }
                        })?;
                        let pred: [[f32; 2]; NUM_WAYPOINTS] = std::array::from_fn(|t| [v[2 * t], v[2 * t + 1]]);
                        let m = mix(&ex.target, &ex.valid, &pred, p_ss, &mut stream(seed, step, first + k));
                        fed += m.from_prediction;
                        m.prev
                    }
                };
                eligible += ex.valid[..NUM_WAYPOINTS - 1].iter().filter(|v| **v).count();
                let pred = model.forward_waypoints(&ex.sample, tensor2(&prev, &device))?;
                let valid: Vec<f32> = ex.valid.iter().map(|&v| if v { 1.0 } else { 0.0 }).collect();
                let valid = Tensor::<2>::from_data(TensorData::new(valid, [1, NUM_WAYPOINTS]), &device);
                distance_loss(pred.unsqueeze_dim(0), tensor2(&ex.target, &device).unsqueeze_dim(0), valid, None)
            }
            Mode::Text => {
                let logits = model.answer_logits(&ex.sample)?; // [n, V]: row r predicts ids[prompt_len + r]
                let [n, v] = logits.dims();
                // next_token_cross_entropy shifts by one: label r + 1 is scored at row r.
                let mut labels = vec![IGNORE_INDEX];
                labels.extend(ex.sample.ids[ex.sample.prompt_len..].iter().map(|&t| t as i64));
                let padded = Tensor::cat(vec![logits, Tensor::zeros([1, v], &device)], 0).unsqueeze_dim(0);
                let labels = Tensor::<2, Int>::from_data(TensorData::new(labels, [1, n + 1]), &device);
                next_token_cross_entropy(padded, labels)
            }
        };
        losses.push(loss);
    }
    let n = losses.len();
    let loss = Tensor::cat(losses, 0).sum().div_scalar(n as f32);
    let value = loss.clone().into_scalar::<f64>();
    Ok((loss, MicroOutcome { index: b.index, loss: value, fed, eligible }))
}
