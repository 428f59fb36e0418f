//! The optimal speed scale for zero-shot evaluation (Max-V1 appendix; metrics.md):
//! `lambda* = argmin_lambda sum_i ||lambda w_hat_i - w_i||^2 = sum(w_hat . w) / sum(w_hat . w_hat)`
//! over every valid waypoint up to the horizon, over the whole set. `|lambda* - 1|` measures how
//! far the model's speed is from the new domain's.

use maxv1_data::waypoints::Trajectory;

use crate::l2::Prediction;

/// lambda* over the valid waypoints of steps `k < steps`; `None` if the predictions are all zero
/// there (no scale is defined).
pub fn lambda_star(preds: &[Prediction], gts: &[Trajectory], steps: usize) -> Option<f64> {
    let (mut num, mut den) = (0.0, 0.0);
    for (p, g) in preds.iter().zip(gts) {
        for k in 0..steps.min(p.points.len()) {
            if g.valid[k] {
                num += p.points[k][0] * g.points[k][0] + p.points[k][1] * g.points[k][1];
                den += p.points[k][0] * p.points[k][0] + p.points[k][1] * p.points[k][1];
            }
        }
    }
    (den > 0.0).then(|| num / den)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::l2::{Protocol, evaluate};

    #[test]
    fn known_scale_is_recovered_exactly() {
        let gt =
            Trajectory { points: std::array::from_fn(|k| [5.0 * (k + 1) as f64, 0.3 * k as f64]), valid: [true; 10] };
        let pred = Prediction { points: gt.points.map(|[x, y]| [0.8 * x, 0.8 * y]) };
        let l = lambda_star(&[pred], &[gt], 6).unwrap();
        assert!((l - 1.25).abs() < 1e-12, "{l}");
        let t = evaluate(&[pred.scaled(l)], &[gt], Protocol::Valid);
        assert!(t.l2_avg.avg.abs() < 1e-12 && t.l2_max.at_5s.unwrap().abs() < 1e-12);
    }

    #[test]
    fn invalid_steps_and_steps_past_the_horizon_are_ignored() {
        let mut gt = Trajectory { points: [[1.0, 0.0]; 10], valid: [true; 10] };
        gt.valid[1] = false;
        gt.points[1] = [0.0, 0.0];
        let mut pred = Prediction { points: [[2.0, 0.0]; 10] };
        pred.points[1] = [100.0, 0.0]; // invalid step: ignored
        pred.points[7] = [-50.0, 0.0]; // past a 6-step horizon: ignored
        assert_eq!(lambda_star(&[pred], &[gt], 6), Some(0.5));
        assert_eq!(lambda_star(&[Prediction { points: [[0.0; 2]; 10] }], &[gt], 6), None);
    }
}
