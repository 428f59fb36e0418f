//! L2 displacement errors in both published conventions (metrics.md, "L2 at 1 s / 2 s / 3 s").
//!
//! Step k (0-based) is at (k + 1) x 0.5 s: 1 s = step 1, 2 s = step 3, 3 s = step 5.
//! `e_ik = ||p_hat_ik - p_ik||_2`. Each step's mean is over the samples where that step is valid
//! (the "valid" protocol; UniAD's divide-by-all quirk is not reproduced here).

use maxv1_data::waypoints::{NUM_WAYPOINTS, Trajectory};
use serde::Serialize;

/// A predicted trajectory (always 10 waypoints, metres, same frame as the ground truth).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// `(x, y)` per step.
    pub points: [[f64; 2]; NUM_WAYPOINTS],
}

/// One row of a Table-1 style report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Horizons {
    /// At 1 s.
    #[serde(rename = "1s")]
    pub at_1s: f64,
    /// At 2 s.
    #[serde(rename = "2s")]
    pub at_2s: f64,
    /// At 3 s.
    #[serde(rename = "3s")]
    pub at_3s: f64,
    /// Mean of the three.
    pub avg: f64,
}

/// L2 in both conventions plus the per-step means.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct L2Table {
    /// ST-P3 convention: mean over steps k < 2T of the per-step means.
    pub l2_avg: Horizons,
    /// UniAD convention: the per-step mean at step 2T - 1.
    pub l2_max: Horizons,
    /// Per-step mean error over valid samples (NaN where no sample is valid).
    pub per_step: [f64; NUM_WAYPOINTS],
    /// Valid samples per step.
    pub valid_per_step: [usize; NUM_WAYPOINTS],
}

/// `e_ik` for one sample.
pub fn step_errors(pred: &Prediction, gt: &Trajectory) -> [f64; NUM_WAYPOINTS] {
    std::array::from_fn(|k| (pred.points[k][0] - gt.points[k][0]).hypot(pred.points[k][1] - gt.points[k][1]))
}

/// Evaluates predictions against ground truth (same order, same length).
///
/// # Panics
/// If the slices differ in length: joining predictions to ground truth is the caller's job.
pub fn evaluate(preds: &[Prediction], gts: &[Trajectory]) -> L2Table {
    assert_eq!(preds.len(), gts.len(), "one prediction per ground-truth sample");
    let mut sum = [0.0; NUM_WAYPOINTS];
    let mut n = [0usize; NUM_WAYPOINTS];
    for (p, g) in preds.iter().zip(gts) {
        let e = step_errors(p, g);
        for k in 0..NUM_WAYPOINTS {
            if g.valid[k] {
                sum[k] += e[k];
                n[k] += 1;
            }
        }
    }
    let per_step: [f64; NUM_WAYPOINTS] =
        std::array::from_fn(|k| if n[k] > 0 { sum[k] / n[k] as f64 } else { f64::NAN });
    let avg_upto = |t: usize| per_step[..2 * t].iter().sum::<f64>() / (2 * t) as f64;
    let horizons = |f: &dyn Fn(usize) -> f64| {
        let (a, b, c) = (f(1), f(2), f(3));
        Horizons { at_1s: a, at_2s: b, at_3s: c, avg: (a + b + c) / 3.0 }
    };
    L2Table { l2_avg: horizons(&avg_upto), l2_max: horizons(&|t| per_step[2 * t - 1]), per_step, valid_per_step: n }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_conventions_and_masking() {
        // Sample A: error k+1 metres at step k (lateral offset), all valid.
        // Sample B: error 0 everywhere, but only the first 2 steps valid.
        let gt_a = Trajectory { points: [[0.0; 2]; 10], valid: [true; 10] };
        let pred_a = Prediction { points: std::array::from_fn(|k| [0.0, (k + 1) as f64]) };
        let mut gt_b = gt_a;
        gt_b.valid = [true, true, false, false, false, false, false, false, false, false];
        let pred_b = Prediction { points: [[0.0; 2]; 10] };
        let t = evaluate(&[pred_a, pred_b], &[gt_a, gt_b]);
        // Steps 0, 1: mean over both samples; steps >= 2: sample A only.
        assert_eq!(t.per_step[0], 0.5);
        assert_eq!(t.per_step[1], 1.0);
        assert_eq!(t.per_step[2], 3.0);
        assert_eq!(t.valid_per_step[..3], [2, 2, 1]);
        // UniAD: value at steps 1, 3, 5.
        assert_eq!((t.l2_max.at_1s, t.l2_max.at_2s, t.l2_max.at_3s), (1.0, 4.0, 6.0));
        assert!((t.l2_max.avg - 11.0 / 3.0).abs() < 1e-12);
        // ST-P3: 1 s = mean(0.5, 1) ; 2 s = mean(0.5, 1, 3, 4) ; 3 s = mean(0.5, 1, 3, 4, 5, 6).
        assert!((t.l2_avg.at_1s - 0.75).abs() < 1e-12);
        assert!((t.l2_avg.at_2s - 2.125).abs() < 1e-12);
        assert!((t.l2_avg.at_3s - 19.5 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn euclidean_not_squared() {
        let gt = Trajectory { points: [[3.0, 4.0]; 10], valid: [true; 10] };
        let p = Prediction { points: [[0.0, 0.0]; 10] };
        assert_eq!(step_errors(&p, &gt), [5.0; 10]);
    }
}
