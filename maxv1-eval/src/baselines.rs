//! Blind baselines: predictors that ignore the image. A planner that cannot beat them has learned
//! nothing from what it sees.

use maxv1_data::waypoints::{NUM_WAYPOINTS, Trajectory};

use crate::l2::Prediction;

/// Always predicts standing still.
pub fn zero() -> Prediction {
    Prediction { points: [[0.0; 2]; NUM_WAYPOINTS] }
}

/// The per-step mean of the valid training waypoints (zero where no step is valid).
pub fn mean_trajectory(train: &[Trajectory]) -> Prediction {
    let mut sum = [[0.0; 2]; NUM_WAYPOINTS];
    let mut n = [0usize; NUM_WAYPOINTS];
    for t in train {
        for k in 0..NUM_WAYPOINTS {
            if t.valid[k] {
                sum[k][0] += t.points[k][0];
                sum[k][1] += t.points[k][1];
                n[k] += 1;
            }
        }
    }
    Prediction {
        points: std::array::from_fn(|k| {
            if n[k] == 0 { [0.0; 2] } else { [sum[k][0] / n[k] as f64, sum[k][1] / n[k] as f64] }
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_skips_invalid_steps() {
        let a = Trajectory { points: [[2.0, 1.0]; 10], valid: [true; 10] };
        let mut b = Trajectory { points: [[4.0, -1.0]; 10], valid: [true; 10] };
        b.valid[9] = false;
        b.points[9] = [0.0, 0.0];
        let m = mean_trajectory(&[a, b]);
        assert_eq!(m.points[0], [3.0, 0.0]);
        assert_eq!(m.points[9], [2.0, 1.0]);
        assert_eq!(mean_trajectory(&[]).points[3], [0.0, 0.0]);
    }
}
