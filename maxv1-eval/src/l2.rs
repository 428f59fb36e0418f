//! L2 displacement errors in both published conventions (ST-P3 `stp3/metrics.py` and UniAD
//! `planning_metrics.py`, as re-implemented by `tools/peer_metrics.py`).
//!
//! Step k (0-based) is at (k + 1) x 0.5 s: 1 s = step 1, 2 s = step 3, 3 s = step 5, 5 s = step 9.
//! `e_ik = ||p_hat_ik - p_ik||_2`.
//!
//! - `l2_max`, the **UniAD convention**: the per-step mean error at step 2T - 1.
//! - `l2_avg`, the **ST-P3 convention**: the mean of the per-step means over the steps k < 2T.
//!
//! Two protocols for the per-step mean ([`Protocol`]): `valid` averages each step over the
//! samples where that step exists; `uniad` reproduces UniAD's and the shared evaluator's
//! `sqrt(mask * squared error)` divided by *all* samples, so an invalid step counts as error 0 and
//! still counts in N (which pulls the 3 s figure down).

use maxv1_data::waypoints::{NUM_WAYPOINTS, Trajectory};
use serde::{Deserialize, Serialize};

/// A predicted trajectory (10 waypoints, metres, the ground truth's frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// `(x, y)` per step.
    pub points: [[f64; 2]; NUM_WAYPOINTS],
}

impl Prediction {
    /// Every waypoint scaled by `lambda` (the speed scale of [`crate::rescale`]).
    pub fn scaled(&self, lambda: f64) -> Prediction {
        Prediction { points: self.points.map(|[x, y]| [lambda * x, lambda * y]) }
    }
}

/// How the per-step mean treats invalid steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// Mean over the samples where the step is valid.
    #[default]
    Valid,
    /// UniAD / shared-evaluator quirk: masked error, divided by all samples.
    Uniad,
}

/// Reads a figure JSON wrote as `null`: serde_json writes a NaN (a group with no sample) as
/// `null`, so a report must read it back as NaN.
pub fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The columns of a Table-1 style row (NaN, written `null`, where no sample counts).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Horizons {
    /// At 1 s.
    #[serde(rename = "1s", deserialize_with = "nan_if_null")]
    pub at_1s: f64,
    /// At 2 s.
    #[serde(rename = "2s", deserialize_with = "nan_if_null")]
    pub at_2s: f64,
    /// At 3 s.
    #[serde(rename = "3s", deserialize_with = "nan_if_null")]
    pub at_3s: f64,
    /// Mean of the 1, 2 and 3 s values.
    #[serde(deserialize_with = "nan_if_null")]
    pub avg: f64,
    /// At 5 s (step 9); `null` where no sample has a valid step 9.
    #[serde(rename = "5s")]
    pub at_5s: Option<f64>,
}

/// L2 in both conventions plus the per-step means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct L2Table {
    /// ST-P3 convention.
    pub l2_avg: Horizons,
    /// UniAD convention.
    pub l2_max: Horizons,
    /// Per-step mean error (NaN -> `null` where the protocol has no sample for the step).
    pub per_step: [Option<f64>; NUM_WAYPOINTS],
    /// Samples counted per step (valid samples for `valid`, all samples for `uniad`).
    pub n_per_step: [usize; NUM_WAYPOINTS],
}

/// `e_ik` for one sample.
pub fn step_errors(pred: &Prediction, gt: &Trajectory) -> [f64; NUM_WAYPOINTS] {
    ErrorPart::Distance.of(pred, gt)
}

/// What of a waypoint's error is averaged: the distance `e_ik` (the L2 of the paper's tables),
/// or the absolute error along one axis of the trajectories' frame. In the ego frame x points
/// forward and y left, so they split the L2 into speed and steering: a model that reads the
/// speed but not the road's course has a small x part and a y part no smaller than the mean
/// trajectory's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorPart {
    /// `||w_hat - w||`.
    Distance,
    /// `|x_hat - x|`.
    AlongX,
    /// `|y_hat - y|`.
    AlongY,
}

impl ErrorPart {
    /// This part of each step's error of one sample.
    pub fn of(self, pred: &Prediction, gt: &Trajectory) -> [f64; NUM_WAYPOINTS] {
        std::array::from_fn(|k| {
            let (dx, dy) = (pred.points[k][0] - gt.points[k][0], pred.points[k][1] - gt.points[k][1]);
            match self {
                ErrorPart::Distance => dx.hypot(dy),
                ErrorPart::AlongX => dx.abs(),
                ErrorPart::AlongY => dy.abs(),
            }
        })
    }
}

/// Per-step means of `e_ik` under `protocol`, with their sample counts.
pub fn per_step_means(
    preds: &[Prediction],
    gts: &[Trajectory],
    protocol: Protocol,
) -> ([Option<f64>; NUM_WAYPOINTS], [usize; NUM_WAYPOINTS]) {
    per_step_means_of(ErrorPart::Distance, preds, gts, protocol)
}

/// Per-step means of one part of the error under `protocol`, with their sample counts.
pub fn per_step_means_of(
    part: ErrorPart,
    preds: &[Prediction],
    gts: &[Trajectory],
    protocol: Protocol,
) -> ([Option<f64>; NUM_WAYPOINTS], [usize; NUM_WAYPOINTS]) {
    assert_eq!(preds.len(), gts.len(), "one prediction per ground-truth sample");
    let mut sum = [0.0; NUM_WAYPOINTS];
    let mut n = [0usize; NUM_WAYPOINTS];
    for (p, g) in preds.iter().zip(gts) {
        let e = part.of(p, g);
        for k in 0..NUM_WAYPOINTS {
            match (protocol, g.valid[k]) {
                (_, true) => {
                    sum[k] += e[k];
                    n[k] += 1;
                }
                // sqrt(0 * squared error) = 0, and the sample still counts.
                (Protocol::Uniad, false) => n[k] += 1,
                (Protocol::Valid, false) => {}
            }
        }
    }
    (std::array::from_fn(|k| (n[k] > 0).then(|| sum[k] / n[k] as f64)), n)
}

/// Both conventions from per-step means.
pub fn conventions(per_step: &[Option<f64>; NUM_WAYPOINTS]) -> (Horizons, Horizons) {
    let v = |k: usize| per_step[k].unwrap_or(f64::NAN);
    let avg_upto = |t: usize| (0..2 * t).map(v).sum::<f64>() / (2 * t) as f64;
    let row = |f: &dyn Fn(usize) -> f64| {
        let (a, b, c) = (f(1), f(2), f(3));
        let five = f(5);
        Horizons { at_1s: a, at_2s: b, at_3s: c, avg: (a + b + c) / 3.0, at_5s: five.is_finite().then_some(five) }
    };
    (row(&avg_upto), row(&|t| v(2 * t - 1)))
}

/// Evaluates predictions against ground truth (same order, same length).
///
/// # Panics
/// If the slices differ in length: joining predictions to ground truth is [`crate::predictions::join`]'s job.
pub fn evaluate(preds: &[Prediction], gts: &[Trajectory], protocol: Protocol) -> L2Table {
    let (per_step, n_per_step) = per_step_means(preds, gts, protocol);
    let (l2_avg, l2_max) = conventions(&per_step);
    L2Table { l2_avg, l2_max, per_step, n_per_step }
}

/// The error split along the frame's two axes, in the ST-P3 convention (the mean over the steps
/// up to T of each step's mean absolute error along the axis).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisErrors {
    /// Along x (forward in the ego frame).
    pub x: Horizons,
    /// Along y (left in the ego frame).
    pub y: Horizons,
}

/// [`AxisErrors`] of predictions against ground truth (same order, same length).
pub fn axis_errors(preds: &[Prediction], gts: &[Trajectory], protocol: Protocol) -> AxisErrors {
    let st_p3 = |part| conventions(&per_step_means_of(part, preds, gts, protocol).0).0;
    AxisErrors { x: st_p3(ErrorPart::AlongX), y: st_p3(ErrorPart::AlongY) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sample A: error k+1 m at step k (lateral offset), all valid.
    /// Sample B: error 10 m everywhere, only the first 2 steps valid.
    fn two_samples() -> (Vec<Prediction>, Vec<Trajectory>) {
        let gt_a = Trajectory { points: [[0.0; 2]; 10], valid: [true; 10] };
        let pred_a = Prediction { points: std::array::from_fn(|k| [0.0, (k + 1) as f64]) };
        let mut gt_b = gt_a;
        gt_b.valid = [true, true, false, false, false, false, false, false, false, false];
        let pred_b = Prediction { points: [[10.0, 0.0]; 10] };
        (vec![pred_a, pred_b], vec![gt_a, gt_b])
    }

    #[test]
    fn valid_protocol_by_hand() {
        let (p, g) = two_samples();
        let t = evaluate(&p, &g, Protocol::Valid);
        // Steps 0, 1: mean over both samples; steps >= 2: sample A only.
        assert_eq!(t.per_step[0], Some(5.5));
        assert_eq!(t.per_step[1], Some(6.0));
        assert_eq!(t.per_step[2], Some(3.0));
        assert_eq!(t.n_per_step[..3], [2, 2, 1]);
        // UniAD convention: steps 1, 3, 5 (and 9).
        assert_eq!((t.l2_max.at_1s, t.l2_max.at_2s, t.l2_max.at_3s), (6.0, 4.0, 6.0));
        assert_eq!(t.l2_max.at_5s, Some(10.0));
        assert!((t.l2_max.avg - 16.0 / 3.0).abs() < 1e-12);
        // ST-P3 convention: 1 s = mean(5.5, 6); 2 s = mean(5.5, 6, 3, 4); 3 s adds 5, 6.
        assert!((t.l2_avg.at_1s - 5.75).abs() < 1e-12);
        assert!((t.l2_avg.at_2s - 4.625).abs() < 1e-12);
        assert!((t.l2_avg.at_3s - 29.5 / 6.0).abs() < 1e-12);
        assert!(
            (t.l2_avg.at_5s.unwrap() - (5.5 + 6.0 + 3.0 + 4.0 + 5.0 + 6.0 + 7.0 + 8.0 + 9.0 + 10.0) / 10.0).abs()
                < 1e-12
        );
    }

    #[test]
    fn uniad_protocol_counts_invalid_steps_as_zero() {
        let (p, g) = two_samples();
        let t = evaluate(&p, &g, Protocol::Uniad);
        assert_eq!(t.per_step[0], Some(5.5));
        // Step 5: sample A's 6 m plus sample B's masked 0, over 2 samples.
        assert_eq!(t.per_step[5], Some(3.0));
        assert_eq!(t.n_per_step, [2; 10]);
        assert_eq!(t.l2_max.at_3s, 3.0);
        // The two protocols differ exactly where masks are involved.
        assert_ne!(t.l2_max.at_3s, evaluate(&p, &g, Protocol::Valid).l2_max.at_3s);
    }

    #[test]
    fn no_valid_step_is_null_not_zero() {
        let mut g = Trajectory { points: [[0.0; 2]; 10], valid: [true; 10] };
        g.valid[9] = false;
        let t = evaluate(&[Prediction { points: [[1.0, 0.0]; 10] }], &[g], Protocol::Valid);
        assert_eq!(t.per_step[9], None);
        assert_eq!(t.l2_max.at_5s, None);
        assert_eq!(t.l2_max.at_3s, 1.0);
    }

    #[test]
    fn the_axes_split_the_error_into_forward_and_lateral_parts() {
        // Sample A's error is all lateral (k + 1 m in y), sample B's all forward (10 m in x,
        // two valid steps): steps 0, 1 average both, later steps sample A only.
        let (p, g) = two_samples();
        let a = axis_errors(&p, &g, Protocol::Valid);
        // x: 5, 5, then 0 (A has none); ST-P3 1 s = mean(5, 5), 2 s = mean(5, 5, 0, 0).
        assert_eq!((a.x.at_1s, a.x.at_2s, a.x.at_3s), (5.0, 2.5, 10.0 / 6.0));
        // y: 0.5, 1 (A's 1, 2 m halved by B's zeros), then 3, 4, 5, 6.
        assert_eq!((a.y.at_1s, a.y.at_2s), (0.75, 8.5 / 4.0));
        assert!((a.y.at_3s - 19.5 / 6.0).abs() < 1e-12);
        // The distance is never below either part, and equals the one part that is non-zero.
        let d = evaluate(&p, &g, Protocol::Valid).l2_avg;
        assert!(d.at_3s >= a.x.at_3s.max(a.y.at_3s));
        assert_eq!(ErrorPart::AlongY.of(&p[0], &g[0]), step_errors(&p[0], &g[0]));
        assert_eq!(ErrorPart::AlongX.of(&p[1], &g[1]), [10.0; 10]);
    }

    #[test]
    fn euclidean_not_squared() {
        let gt = Trajectory { points: [[3.0, 4.0]; 10], valid: [true; 10] };
        let p = Prediction { points: [[0.0, 0.0]; 10] };
        assert_eq!(step_errors(&p, &gt), [5.0; 10]);
    }
}
