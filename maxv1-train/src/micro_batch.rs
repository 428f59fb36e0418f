//! One micro-batch of a training step: its samples and what their loss needs (mode,
//! scheduled-sampling probability and draws), the loss (paper section "Next Waypoint
//! Prediction": the distance loss over the 10 waypoint tokens, or the text baseline's
//! cross-entropy), and its forward and backward pass. The single-device step and the parallel
//! workers ([`crate::parallel`]) both run micro-batches through here.

use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use maxv1_loss::{IGNORE_INDEX, distance_loss, next_token_cross_entropy};
use maxv1_model::planner::layer_checkpointing::CheckpointedPass;
use maxv1_model::planner::{MaxV1, Mode, NUM_WAYPOINTS, Sample};
use maxv1_model::text::{PackedKvCache, read_back};

use crate::config::FirstPassMode;
use crate::error::Result;
use crate::examples::Example;
use crate::scheduled_sampling::{SequentialMix, mix, stream, teacher_forcing};

/// One micro-batch and what its loss needs to know.
#[derive(Debug, Clone)]
pub struct MicroBatch {
    /// Position in the step (0-based), in the single-device order.
    pub index: usize,
    /// The samples.
    pub examples: Vec<Example>,
    /// Regression or text.
    pub mode: Mode,
    /// Scheduled-sampling probability.
    pub p_ss: f64,
    /// How scheduled sampling's first pass predicts.
    pub first_pass: FirstPassMode,
    /// Run seed (scheduled-sampling draws).
    pub seed: u64,
    /// Optimizer step (scheduled-sampling draws).
    pub step: usize,
    /// Index of its first sample in the step (scheduled-sampling draws).
    pub first: usize,
    /// The loss is divided by this before the backward pass (the micro-batches of the step).
    pub divisor: f32,
    /// The backward pass a decoder layer at a time (`gradient_checkpointing`).
    pub checkpointed: bool,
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
    if b.checkpointed {
        return checkpointed_step(model, b);
    }
    let (loss, outcome) = batch_loss(model, b)?;
    if !outcome.loss.is_finite() {
        return Ok((GradientsParams::new(), outcome));
    }
    let grads = loss.div_scalar(b.divisor).backward();
    Ok((GradientsParams::from_grads(grads, model), outcome))
}

/// [`micro_step`] with each sample's backward pass a decoder layer at a time
/// ([`MaxV1::checkpointed_backward`]): the graph of one sample's layer is held at a time.
fn checkpointed_step(model: &MaxV1, b: &MicroBatch) -> Result<(GradientsParams, MicroOutcome)> {
    let inference = first_pass(model, b);
    let n = b.examples.len();
    let mut sum = GradientsAccumulator::new();
    let mut outcome = MicroOutcome { index: b.index, loss: 0.0, fed: 0, eligible: 0 };
    for (k, ex) in b.examples.iter().enumerate() {
        let (loss, pass) = checkpointed_sample_loss(model, b, k, ex, inference.as_ref(), &mut outcome)?;
        let value = loss.clone().into_scalar::<f64>();
        outcome.loss += value / n as f64;
        if value.is_finite() {
            let grads = loss.div_scalar(n as f32 * b.divisor).backward();
            sum.accumulate(model, model.checkpointed_backward(pass, grads)?);
        }
    }
    let grads = if outcome.loss.is_finite() { sum.grads() } else { GradientsParams::new() };
    Ok((grads, outcome))
}

/// `[10, 2]` waypoints.
fn tensor2(rows: &[[f32; 2]; NUM_WAYPOINTS], device: &Device) -> Tensor<2> {
    tensor3(std::slice::from_ref(rows), device).squeeze_dim(0)
}

/// Scheduled sampling's first pass: the model without autodiff (it only supplies inputs), and,
/// for the pass a layer at a time, whether its vision features serve the training pass too (no
/// vision parameter trains). Without checkpointing both passes share the training pass's prompt.
struct FirstPass {
    model: MaxV1,
    reuse_features: bool,
}

/// The first pass of a micro-batch, when scheduled sampling feeds it predictions.
fn first_pass(model: &MaxV1, b: &MicroBatch) -> Option<FirstPass> {
    (b.mode == Mode::Regression && b.p_ss > 0.0)
        .then(|| FirstPass { model: model.valid(), reuse_features: !model.vision_trains() })
}

/// Loss of one micro-batch (mean over its samples), and its outcome: the loss's value and the
/// placeholders fed predictions / the placeholders that could have been. The micro-batch runs
/// as one packed pass ([`MaxV1::packed_waypoints_after`], [`MaxV1::packed_answer_logits`]).
pub fn batch_loss(model: &MaxV1, b: &MicroBatch) -> Result<(Tensor<1>, MicroOutcome)> {
    if b.mode == Mode::Regression {
        return packed_waypoint_loss(model, b);
    }
    let mut outcome = MicroOutcome { index: b.index, loss: 0.0, fed: 0, eligible: 0 };
    let samples: Vec<&Sample> = b.examples.iter().map(|ex| &ex.sample).collect();
    let logits = model.packed_answer_logits(&samples)?;
    let losses: Vec<_> = logits.into_iter().zip(&b.examples).map(|(l, ex)| text_loss(l, ex)).collect();
    let n = losses.len();
    let loss = Tensor::cat(losses, 0).sum().div_scalar(n as f32);
    outcome.loss = loss.clone().into_scalar::<f64>();
    Ok((loss, outcome))
}

/// The distance loss of a regression micro-batch, its samples packed into one pass
/// ([`MaxV1::packed_prompt_cache`]): the prompts' pass under the graph serves both of scheduled
/// sampling's passes, the first reading its keys and values without the graph.
fn packed_waypoint_loss(model: &MaxV1, b: &MicroBatch) -> Result<(Tensor<1>, MicroOutcome)> {
    let device = model.device();
    let mut outcome = MicroOutcome { index: b.index, loss: 0.0, fed: 0, eligible: 0 };
    let samples: Vec<&Sample> = b.examples.iter().map(|ex| &ex.sample).collect();
    let cache = model.packed_prompt_cache(&samples, model.packed_vision_features(&samples)?)?;
    let prev = match first_pass(model, b) {
        None => b.examples.iter().map(|ex| teacher_forcing(&ex.target)).collect(),
        Some(FirstPass { model: m, .. }) => {
            first_pass_inputs(&m, b, 0, &b.examples, &cache.without_autodiff(), &mut outcome)?
        }
    };
    for ex in &b.examples {
        outcome.eligible += eligible(ex);
    }
    let pred = model.packed_waypoints_after(&samples, tensor3(&prev, &device), &cache)?;
    let loss = waypoint_loss(pred, &b.examples);
    outcome.loss = loss.clone().into_scalar::<f64>();
    Ok((loss, outcome))
}

/// Scheduled sampling's inputs of `examples`, the micro-batch's samples from its `k0`-th on,
/// from the first pass on `m` (the model without autodiff) after their prompts held in
/// `cache`, the draws counted into `outcome`.
fn first_pass_inputs(
    m: &MaxV1,
    b: &MicroBatch,
    k0: usize,
    examples: &[Example],
    cache: &PackedKvCache,
    outcome: &mut MicroOutcome,
) -> Result<Vec<[[f32; 2]; NUM_WAYPOINTS]>> {
    let samples: Vec<&Sample> = examples.iter().map(|ex| &ex.sample).collect();
    if b.first_pass == FirstPassMode::Sequential {
        return sequential_inputs(m, b, k0, examples, &samples, cache, outcome);
    }
    let teacher: Vec<_> = examples.iter().map(|ex| teacher_forcing(&ex.target)).collect();
    let first = m.packed_waypoints_after(&samples, tensor3(&teacher, &m.device()), cache)?;
    let first = read_back(first, "the first pass of the micro-batch")?;
    let each = first.chunks_exact(2 * NUM_WAYPOINTS);
    Ok(examples
        .iter()
        .zip(each)
        .enumerate()
        .map(|(k, (ex, pred))| scheduled_inputs(b, k0 + k, ex, pred, outcome))
        .collect())
}

/// [`first_pass_inputs`] of the sequential first pass: each sample's draws made placeholder
/// after placeholder as the pass predicts ([`MaxV1::packed_waypoints_fed`]).
fn sequential_inputs(
    m: &MaxV1,
    b: &MicroBatch,
    k0: usize,
    examples: &[Example],
    samples: &[&Sample],
    cache: &PackedKvCache,
    outcome: &mut MicroOutcome,
) -> Result<Vec<[[f32; 2]; NUM_WAYPOINTS]>> {
    let mut mixes = vec![SequentialMix::new(b.p_ss); examples.len()];
    let mut rngs: Vec<_> = (0..examples.len()).map(|k| stream(b.seed, b.step, b.first + k0 + k)).collect();
    m.packed_waypoints_fed(samples, cache, |t, predicted| {
        let each = mixes.iter_mut().zip(&mut rngs).zip(examples).zip(predicted);
        each.map(|(((mx, rng), ex), p)| mx.feed(t, &ex.target, &ex.valid, *p, rng)).collect()
    })?;
    outcome.fed += mixes.iter().map(|mx| mx.inputs.from_prediction).sum::<usize>();
    Ok(mixes.into_iter().map(|mx| mx.inputs.prev).collect())
}

/// Placeholders of `ex` that scheduled sampling could feed a prediction.
fn eligible(ex: &Example) -> usize {
    ex.valid[..NUM_WAYPOINTS - 1].iter().filter(|v| **v).count()
}

/// Scheduled sampling's inputs of sample `k` of the micro-batch: the teacher's waypoints mixed
/// with the first pass's prediction `pred` (20 values), the draws counted into `outcome`.
fn scheduled_inputs(
    b: &MicroBatch,
    k: usize,
    ex: &Example,
    pred: &[f32],
    outcome: &mut MicroOutcome,
) -> [[f32; 2]; NUM_WAYPOINTS] {
    let pred: [[f32; 2]; NUM_WAYPOINTS] = std::array::from_fn(|t| [pred[2 * t], pred[2 * t + 1]]);
    let m = mix(&ex.target, &ex.valid, &pred, b.p_ss, &mut stream(b.seed, b.step, b.first + k));
    outcome.fed += m.from_prediction;
    m.prev
}

/// `[B, 10, 2]` waypoints.
fn tensor3(rows: &[[[f32; 2]; NUM_WAYPOINTS]], device: &Device) -> Tensor<3> {
    let v: Vec<f32> = rows.iter().flatten().flatten().copied().collect();
    Tensor::from_data(TensorData::new(v, [rows.len(), NUM_WAYPOINTS, 2]), device)
}

/// The loss of sample `k` of the micro-batch (`[1]`) checkpointed a layer at a time (through
/// [`MaxV1::checkpointed_waypoints`] / [`MaxV1::checkpointed_answer_logits`]), with the pass
/// their backward needs: the distance loss of a waypoint sample fed the waypoints scheduled
/// sampling chose (its draws counted into `outcome`), or the text baseline's cross-entropy.
fn checkpointed_sample_loss<'a>(
    model: &MaxV1,
    b: &MicroBatch,
    k: usize,
    ex: &'a Example,
    inference: Option<&FirstPass>,
    outcome: &mut MicroOutcome,
) -> Result<(Tensor<1>, CheckpointedPass<'a>)> {
    if b.mode == Mode::Text {
        return checkpointed_text_loss(model, ex);
    }
    let device = model.device();
    outcome.eligible += eligible(ex);
    // A layer at a time: the first pass runs whole, and a frozen vision tower's features from
    // it serve the training pass too.
    let mut features = None;
    let prev = match inference {
        None => teacher_forcing(&ex.target),
        Some(FirstPass { model: m, reuse_features }) => {
            let image = m.vision_features(&ex.sample);
            if *reuse_features {
                features = Some(image.clone().autodiff());
            }
            let cache = m.packed_prompt_cache(&[&ex.sample], vec![image])?;
            first_pass_inputs(m, b, k, std::slice::from_ref(ex), &cache, outcome)?[0]
        }
    };
    let (pred, pass) = model.checkpointed_waypoints(&ex.sample, tensor2(&prev, &device), features)?;
    Ok((waypoint_loss(pred.unsqueeze_dim(0), std::slice::from_ref(ex)), pass))
}

/// The distance loss of the examples' predicted waypoints (`[B, 10, 2]`, metres): `[1]`.
fn waypoint_loss(pred: Tensor<3>, examples: &[Example]) -> Tensor<1> {
    let device = pred.device();
    let targets: Vec<_> = examples.iter().map(|ex| ex.target).collect();
    let valid: Vec<f32> = examples.iter().flat_map(|ex| ex.valid.map(|v| if v { 1.0 } else { 0.0 })).collect();
    let valid = Tensor::<2>::from_data(TensorData::new(valid, [examples.len(), NUM_WAYPOINTS]), &device);
    distance_loss(pred, tensor3(&targets, &device), valid, None)
}

/// The text baseline's cross-entropy over the answer tokens of `ex`, checkpointed a layer at a
/// time with the pass its backward needs.
fn checkpointed_text_loss<'a>(model: &MaxV1, ex: &'a Example) -> Result<(Tensor<1>, CheckpointedPass<'a>)> {
    let (logits, pass) = model.checkpointed_answer_logits(&ex.sample)?;
    Ok((text_loss(logits, ex), pass))
}

/// The text baseline's cross-entropy of `ex` from its answer rows' logits (`[n, V]`: row r
/// predicts `ids[prompt_len + r]`).
fn text_loss(logits: Tensor<2>, ex: &Example) -> Tensor<1> {
    let device = logits.device();
    let [n, v] = logits.dims();
    // next_token_cross_entropy shifts by one: label r + 1 is scored at row r.
    let mut labels = vec![IGNORE_INDEX];
    labels.extend(ex.sample.ids[ex.sample.prompt_len..].iter().map(|&t| t as i64));
    let padded = Tensor::cat(vec![logits, Tensor::zeros([1, v], &device)], 0).unsqueeze_dim(0);
    let labels = Tensor::<2, Int>::from_data(TensorData::new(labels, [1, n + 1]), &device);
    next_token_cross_entropy(padded, labels)
}
