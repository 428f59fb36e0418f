//! Scheduled sampling for the transformer (paper section "Next Waypoint Prediction"): the
//! input of placeholder t is the model's own prediction of `w_{t-1}` with probability p_ss,
//! else the ground truth. One training step runs two passes: a first pass without gradient
//! gives the predictions and mixes the inputs per position, then the second, trained pass is
//! fed the mixture. The first pass runs all ten placeholders at once under teacher forcing
//! ([`mix`]; the default), or one after the other, so that the prediction fed at t - 1 is the
//! model's from the mixed inputs before it, as the paper writes ŵ_k = M(T, V, w'_0, ...,
//! w'_{k-1}) ([`SequentialMix`]; `scheduled_sampling.first_pass = "sequential"`).

use maxv1_model::planner::NUM_WAYPOINTS;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Waypoints fed to the 10 placeholders, and how many came from the prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MixedInputs {
    /// `prev[t]`: the waypoint fed to placeholder t (`prev[0] = (0, 0)`).
    pub prev: [[f32; 2]; NUM_WAYPOINTS],
    /// Positions (of the 9 that can be) fed a prediction.
    pub from_prediction: usize,
}

/// Teacher forcing: `prev[t] = gt[t - 1]`.
pub fn teacher_forcing(gt: &[[f32; 2]; NUM_WAYPOINTS]) -> [[f32; 2]; NUM_WAYPOINTS] {
    std::array::from_fn(|t| if t == 0 { [0.0, 0.0] } else { gt[t - 1] })
}

/// The random stream of sample `k` of optimizer step `step`: a pure function of the run's seed
/// and the position, so a resumed run draws the same mixture.
pub fn stream(seed: u64, step: usize, k: usize) -> ChaCha8Rng {
    let mixed =
        seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    ChaCha8Rng::seed_from_u64(mixed)
}

/// Mixes ground truth and predictions: for t >= 1, `prev[t] = pred[t - 1]` with probability
/// `p`, else `gt[t - 1]`. Predictions of steps without ground truth are always used (there is
/// nothing else), and do not count in `from_prediction`; their losses are masked anyway.
pub fn mix(
    gt: &[[f32; 2]; NUM_WAYPOINTS],
    valid: &[bool; NUM_WAYPOINTS],
    pred: &[[f32; 2]; NUM_WAYPOINTS],
    p: f64,
    rng: &mut impl rand::Rng,
) -> MixedInputs {
    let mut m = SequentialMix::new(p);
    for t in 1..NUM_WAYPOINTS {
        m.feed(t, gt, valid, pred[t - 1], rng);
    }
    m.inputs
}

/// [`mix`] one placeholder at a time, for a first pass that predicts placeholder t - 1 from
/// the inputs mixed before it ([`crate::config::FirstPassMode::Sequential`]): the same draws
/// in the same order, so fed the same predictions it chooses the same inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SequentialMix {
    /// The inputs chosen so far (`prev[0] = (0, 0)`; the others (0, 0) until fed).
    pub inputs: MixedInputs,
    p: f64,
}

impl SequentialMix {
    /// Nothing fed yet.
    pub fn new(p: f64) -> SequentialMix {
        SequentialMix { inputs: MixedInputs { prev: [[0.0; 2]; NUM_WAYPOINTS], from_prediction: 0 }, p }
    }

    /// Chooses the input of placeholder `t` (1..=9) given the prediction at `t - 1`, and returns it.
    pub fn feed(
        &mut self,
        t: usize,
        gt: &[[f32; 2]; NUM_WAYPOINTS],
        valid: &[bool; NUM_WAYPOINTS],
        predicted: [f32; 2],
        rng: &mut impl rand::Rng,
    ) -> [f32; 2] {
        // Always draw, so the stream does not depend on the data.
        let u: f64 = rng.random();
        let fed = if !valid[t - 1] {
            predicted
        } else if u < self.p {
            self.inputs.from_prediction += 1;
            predicted
        } else {
            gt[t - 1]
        };
        self.inputs.prev[t] = fed;
        fed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt() -> [[f32; 2]; NUM_WAYPOINTS] {
        std::array::from_fn(|t| [t as f32 + 1.0, 0.5])
    }
    fn pred() -> [[f32; 2]; NUM_WAYPOINTS] {
        std::array::from_fn(|t| [-(t as f32) - 1.0, 9.0])
    }

    #[test]
    fn zero_is_teacher_forcing_and_one_is_the_first_pass() {
        let v = [true; NUM_WAYPOINTS];
        let a = mix(&gt(), &v, &pred(), 0.0, &mut stream(1, 0, 0));
        assert_eq!(a.prev, teacher_forcing(&gt()));
        assert_eq!(a.prev[0], [0.0, 0.0]);
        assert_eq!(a.prev[3], gt()[2]);
        assert_eq!(a.from_prediction, 0);
        let b = mix(&gt(), &v, &pred(), 1.0, &mut stream(1, 0, 0));
        assert_eq!(b.prev[0], [0.0, 0.0]);
        for t in 1..NUM_WAYPOINTS {
            assert_eq!(b.prev[t], pred()[t - 1]);
        }
        assert_eq!(b.from_prediction, 9);
    }

    #[test]
    fn mixing_frequency_matches_p_and_is_reproducible() {
        let v = [true; NUM_WAYPOINTS];
        for p in [0.4, 0.6] {
            let n = 4000;
            let hits: usize = (0..n).map(|k| mix(&gt(), &v, &pred(), p, &mut stream(3, 7, k)).from_prediction).sum();
            let f = hits as f64 / (9 * n) as f64;
            // 36,000 Bernoulli draws: the standard deviation of f is ~0.0026.
            assert!((f - p).abs() < 0.015, "p = {p}, observed {f}");
        }
        let a = mix(&gt(), &v, &pred(), 0.5, &mut stream(3, 7, 1));
        assert_eq!(a, mix(&gt(), &v, &pred(), 0.5, &mut stream(3, 7, 1)));
        assert_ne!(stream(3, 7, 1).random::<u64>(), stream(3, 8, 1).random::<u64>());
    }

    #[test]
    fn steps_without_ground_truth_take_the_prediction() {
        let mut v = [true; NUM_WAYPOINTS];
        v[6..].fill(false);
        let m = mix(&gt(), &v, &pred(), 0.0, &mut stream(0, 0, 0));
        assert_eq!(m.prev[6], gt()[5]);
        assert_eq!(m.prev[7], pred()[6]);
        assert_eq!(m.from_prediction, 0);
    }
}
