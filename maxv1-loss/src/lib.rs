//! # maxv1-loss
//!
//! The training losses of Max-V1, on Burn tensors (any device; autodiff when the device has it):
//!
//! - [`distance_loss`]: the paper's physical distance loss (section "Next Waypoint Prediction",
//!   eq. `dist_loss`): `L = sum_i sum_t m_it a_t ||w_it - w_hat_it||^2` over the waypoints that
//!   exist (`m`, the validity mask), reduced as a **mean over the batch** (divided by the number
//!   of samples B, not by the number of valid steps), so the loss of a sample does not depend on
//!   what else is in its batch and a step near a scene's end is neither up- nor down-weighted.
//!   `a_t` is an optional time-decay weight per step, 1 by default (as in the paper).
//! - [`next_token_cross_entropy`]: the text baseline's cross-entropy over next tokens, with the
//!   label masking of causal-LM fine-tuning (positions labelled [`IGNORE_INDEX`], the prompt, do
//!   not count), averaged over the counted tokens.
//!
//! ```
//! use burn::tensor::{Device, Tensor};
//! use maxv1_loss::distance_loss;
//! let device = Device::flex();
//! // One sample, two steps; the second step does not exist.
//! let pred = Tensor::<3>::from_floats([[[1.0, 2.0], [9.0, 9.0]]], &device);
//! let target = Tensor::<3>::from_floats([[[1.0, 0.0], [0.0, 0.0]]], &device);
//! let valid = Tensor::<2>::from_floats([[1.0, 0.0]], &device);
//! let loss = distance_loss(pred, target, valid, None);
//! assert_eq!(loss.into_data().try_to_vec::<f32>().unwrap(), vec![4.0]);
//! ```
#![deny(missing_docs)]

use burn::tensor::{Int, Tensor, TensorData, activation::log_softmax};

/// Label of a position that is not predicted (transformers' convention).
pub const IGNORE_INDEX: i64 = -100;

/// The distance loss.
///
/// # Shapes
/// - `pred`, `target`: `[B, T, 2]` waypoints (metres)
/// - `valid`: `[B, T]`, 1.0 where the target step exists, 0.0 elsewhere
/// - `step_weights`: `T` weights `a_t` (`None`: all 1)
/// - returns `[1]`
pub fn distance_loss(pred: Tensor<3>, target: Tensor<3>, valid: Tensor<2>, step_weights: Option<&[f32]>) -> Tensor<1> {
    let [b, t, _] = pred.dims();
    let device = pred.device();
    let sq = (pred - target).powi_scalar(2).sum_dim(2).squeeze_dim::<2>(2); // [B, T]
    let mut w = valid;
    if let Some(a) = step_weights {
        assert_eq!(a.len(), t, "one time-decay weight per step");
        let a = Tensor::<1>::from_data(TensorData::new(a.to_vec(), [t]), &device).unsqueeze_dim::<2>(0);
        w = w * a;
    }
    (sq * w).sum().div_scalar(b as f32)
}

/// Cross-entropy of next-token prediction: position `l` predicts `labels[l + 1]`; labels equal to
/// [`IGNORE_INDEX`] are not counted; the mean is over the counted tokens (0 when none counts).
///
/// # Shapes
/// - `logits`: `[B, L, V]`
/// - `labels`: `[B, L]` token ids, [`IGNORE_INDEX`] where not predicted
/// - returns `[1]`
pub fn next_token_cross_entropy(logits: Tensor<3>, labels: Tensor<2, Int>) -> Tensor<1> {
    let [_, l, _] = logits.dims();
    let log_p = log_softmax(logits.narrow(1, 0, l - 1), 2); // [B, L-1, V]
    let target = labels.narrow(1, 1, l - 1); // [B, L-1]
    let counted = target.clone().not_equal_elem(IGNORE_INDEX);
    let index = target.mask_fill(counted.clone().bool_not(), 0).unsqueeze_dim::<3>(2);
    let picked = log_p.gather(2, index).squeeze_dim::<2>(2); // [B, L-1]
    let counted = counted.float();
    let n = counted.clone().sum().clamp_min(1.0);
    (picked * counted).sum().neg().div(n)
}

/// Labels for fine-tuning on `ids`: a copy with the first `prompt_len` positions set to
/// [`IGNORE_INDEX`], so only the answer is learned.
pub fn mask_prompt(ids: &[i64], prompt_len: usize) -> Vec<i64> {
    ids.iter().enumerate().map(|(i, &t)| if i < prompt_len { IGNORE_INDEX } else { t }).collect()
}
