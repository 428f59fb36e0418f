//! Balanced sampling by heading category (paper section "Balanced sampling"): sample i is drawn
//! with probability proportional to 1 / n_c(i), n_c the size of its category, so each non-empty
//! category is drawn equally often.
//!
//! An epoch's order is a pure function of `(seed, epoch)`, so a resumed run draws exactly what an
//! uninterrupted one would.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::waypoints::HeadingCategory;

/// How an epoch is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SamplingMode {
    /// Independent draws with probability 1/n_c: categories balanced, samples may repeat.
    WithReplacement,
    /// Weighted draws without replacement (Efraimidis-Spirakis keys u^(1/w)): distinct samples,
    /// rare categories first. With `epoch_len` below the dataset size this is a balanced subset;
    /// with the full size it is every sample once, in a category-biased order.
    WithoutReplacement,
    /// Plain shuffle, no balancing.
    Uniform,
}

/// The balanced sampler.
#[derive(Debug, Clone)]
pub struct BalancedSampler {
    weights: Vec<f64>,
    cumulative: Vec<f64>,
    counts: [usize; 4],
    /// Drawing mode.
    pub mode: SamplingMode,
    /// Samples per epoch.
    pub epoch_len: usize,
    /// Base seed.
    pub seed: u64,
}

impl BalancedSampler {
    /// A sampler over samples with these categories; `epoch_len` defaults to their number.
    pub fn new(categories: &[HeadingCategory], mode: SamplingMode, seed: u64) -> Self {
        let mut counts = [0usize; 4];
        for &c in categories {
            counts[c as usize] += 1;
        }
        let weights: Vec<f64> = categories.iter().map(|&c| 1.0 / counts[c as usize] as f64).collect();
        let mut acc = 0.0;
        let cumulative = weights
            .iter()
            .map(|w| {
                acc += w;
                acc
            })
            .collect();
        BalancedSampler { weights, cumulative, counts, mode, epoch_len: categories.len(), seed }
    }

    /// Samples per category, in [`HeadingCategory::ALL`] order.
    pub fn category_counts(&self) -> [usize; 4] {
        self.counts
    }

    /// Probability that one draw is sample `i`: its balanced weight over the total for the
    /// weighted modes (for [`SamplingMode::WithoutReplacement`], of the first draw), `1/n` for
    /// [`SamplingMode::Uniform`].
    pub fn probability(&self, i: usize) -> f64 {
        match self.mode {
            SamplingMode::Uniform => 1.0 / self.weights.len() as f64,
            _ => self.weights[i] / self.cumulative.last().copied().unwrap_or(1.0),
        }
    }

    /// The sample indices of one epoch.
    pub fn epoch(&self, epoch: u64) -> Vec<usize> {
        let n = self.weights.len();
        if n == 0 {
            return Vec::new();
        }
        // Distinct stream per epoch: seed and epoch mixed by the golden-ratio constant.
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        match self.mode {
            SamplingMode::WithReplacement => {
                let total = self.cumulative[n - 1];
                (0..self.epoch_len)
                    .map(|_| {
                        let u = rng.random::<f64>() * total;
                        self.cumulative.partition_point(|&c| c <= u).min(n - 1)
                    })
                    .collect()
            }
            SamplingMode::WithoutReplacement => {
                let mut keyed: Vec<(f64, usize)> = self
                    .weights
                    .iter()
                    .enumerate()
                    .map(|(i, &w)| {
                        // ln(u)/w orders like u^(1/w) and does not underflow.
                        let u: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
                        (u.ln() / w, i)
                    })
                    .collect();
                keyed.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
                keyed.into_iter().take(self.epoch_len.min(n)).map(|(_, i)| i).collect()
            }
            SamplingMode::Uniform => {
                let mut idx: Vec<usize> = (0..n).collect();
                for i in (1..n).rev() {
                    idx.swap(i, rng.random_range(0..=i));
                }
                idx.truncate(self.epoch_len.min(n));
                idx
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use HeadingCategory::*;

    fn imbalanced() -> Vec<HeadingCategory> {
        // 800 straight, 100 left, 60 right, 40 wait.
        let mut c = vec![Straight; 800];
        c.extend([Left; 100]);
        c.extend([Right; 60]);
        c.extend([Wait; 40]);
        c
    }

    #[test]
    fn with_replacement_balances_categories() {
        let cats = imbalanced();
        let mut s = BalancedSampler::new(&cats, SamplingMode::WithReplacement, 7);
        s.epoch_len = 40_000;
        let mut hits = [0usize; 4];
        for i in s.epoch(0) {
            hits[cats[i] as usize] += 1;
        }
        // Pearson chi-squared against 1/4 each, 3 dof: 16.27 is the 0.001 critical value.
        let e = 10_000.0;
        let chi2: f64 = hits.iter().map(|&h| (h as f64 - e).powi(2) / e).sum();
        assert!(chi2 < 16.27, "hits {hits:?} chi2 {chi2}");
        // A uniform sampler would give 80 % straight; make sure we are far from it.
        assert!(hits[0] < 11_000);
        assert!((s.probability(0) - 0.25 / 800.0).abs() < 1e-15);
        assert!((s.probability(999) - 0.25 / 40.0).abs() < 1e-15);
    }

    #[test]
    fn without_replacement_gives_distinct_balanced_subset() {
        let cats = imbalanced();
        let mut s = BalancedSampler::new(&cats, SamplingMode::WithoutReplacement, 3);
        s.epoch_len = 100;
        let e = s.epoch(0);
        let mut d = e.clone();
        d.sort();
        d.dedup();
        assert_eq!(d.len(), 100);
        let wait = e.iter().filter(|&&i| cats[i] == Wait).count();
        // Uniform would pick ~4 wait samples out of 100; balanced picks many more.
        assert!(wait > 15, "{wait}");
        s.epoch_len = 1000;
        let mut full = s.epoch(1);
        full.sort();
        assert_eq!(full, (0..1000).collect::<Vec<_>>());
    }

    #[test]
    fn epochs_are_reproducible_and_distinct() {
        let cats = imbalanced();
        for mode in [SamplingMode::WithReplacement, SamplingMode::WithoutReplacement, SamplingMode::Uniform] {
            let a = BalancedSampler::new(&cats, mode, 11);
            let b = BalancedSampler::new(&cats, mode, 11);
            assert_eq!(a.epoch(2), b.epoch(2));
            assert_ne!(a.epoch(2), a.epoch(3));
            assert_ne!(a.epoch(2), BalancedSampler::new(&cats, mode, 12).epoch(2));
        }
        let uniform = BalancedSampler::new(&cats, SamplingMode::Uniform, 1);
        let mut sorted = uniform.epoch(0);
        sorted.sort();
        assert_eq!(sorted, (0..1000).collect::<Vec<_>>());
        // Every sample once: a wait sample is as likely as a straight one.
        assert_eq!((uniform.probability(0), uniform.probability(999)), (1e-3, 1e-3));
    }
}
