//! `e^x` in f32 without branches, so that the loops of the softmax and of SwiGLU's sigmoid
//! vectorise: `f32::exp` is a call into the C library per element, which no loop around it can
//! widen (`expf` took 3 % of a mid training step's samples in `perf record`).
//!
//! Cody-Waite range reduction and Cephes' `expf` polynomial (Moshier, Cephes Math Library 2.2,
//! `expf.c`): `x = n ln 2 + r` with `|r| <= ln 2 / 2`, `e^r` as a degree-7 polynomial, `2^n` put
//! into the exponent's bits. Within 1 ulp of the correctly rounded value over the normal range
//! (the test sweeps every 97th float against f64); PyTorch's CPU softmax likewise takes a
//! vectorised polynomial (ATen's `Vectorized<float>::exp`), not the C library's. No FMA: every
//! operation rounds as IEEE says, so the values are the same whatever width the compiler picks.

/// `ln 2` split so that `n * LN2_HI` is exact for `|n| < 2^9` (Cody-Waite).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Below this `e^x` is under the smallest normal f32 (`ln(2^-126)`); the result is 0.
const MIN_ARG: f32 = -87.336_54;
/// Above this `e^x` overflows f32 (`ln(f32::MAX)`, rounded down); the result is infinity.
const MAX_ARG: f32 = 88.722_83;
/// `1.5 * 2^23`: adding it rounds a float of magnitude under 2^22 to an integer (to even).
const ROUNDER: f32 = 12_582_912.0;

/// `e^x` (0 below [`MIN_ARG`], where the exact value is subnormal; NaN stays NaN).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let clamped = x.clamp(MIN_ARG, MAX_ARG);
    // n = round(x / ln 2), read back from the rounder's mantissa.
    let shifted = clamped * std::f32::consts::LOG2_E + ROUNDER;
    let n = shifted - ROUNDER;
    let n_bits = shifted.to_bits().wrapping_sub(ROUNDER.to_bits()) as i32;
    let r = (clamped - n * LN2_HI) - n * LN2_LO;
    let r2 = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 0.5;
    let er = p * r2 + r + 1.0;
    // 2^n for n in [-126, 128] as two normal factors (2^128 is not a float).
    let (n_lo, n_hi) = (n_bits >> 1, n_bits - (n_bits >> 1));
    let power = |k: i32| f32::from_bits(((k + 127) as u32) << 23);
    let y = er * power(n_lo) * power(n_hi);
    if x.is_nan() {
        x
    } else if x < MIN_ARG {
        0.0
    } else if x > MAX_ARG {
        f32::INFINITY
    } else {
        y
    }
}

widened! {
    /// `e^v` for each value of `values`, in place.
    pub(crate) fn exp_in_place(values: &mut [f32]) {
        values.iter_mut().for_each(|v| *v = exp(*v));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units in the last place between two finite positive floats.
    fn ulps(a: f32, b: f32) -> u32 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn within_one_ulp_of_the_exact_value_over_the_normal_range() {
        let mut worst = (0, 0.0f32);
        // Every 97th float by bits, both signs, over the whole range.
        for bits in (0..MAX_ARG.to_bits()).step_by(97) {
            for x in [f32::from_bits(bits), -f32::from_bits(bits)] {
                if x < MIN_ARG {
                    continue;
                }
                let d = ulps(exp(x), (x as f64).exp() as f32);
                if d > worst.0 {
                    worst = (d, x);
                }
            }
        }
        assert!(worst.0 <= 1, "{} ulp at {}", worst.0, worst.1);
    }

    /// The AVX2 loop and the portable one give the same bits (no FMA in either).
    #[test]
    fn every_width_gives_the_same_values() {
        let values: Vec<f32> = (0..10_007).map(|i| (i as f32 - 9_000.0) * 0.011 + 0.3).collect();
        let mut wide = values.clone();
        exp_in_place(&mut wide);
        let one_by_one: Vec<f32> = values.iter().map(|&v| exp(v)).collect();
        assert_eq!(
            wide.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            one_by_one.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn the_ends_and_the_exact_points() {
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-0.0), 1.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(f32::INFINITY), f32::INFINITY);
        assert_eq!(exp(100.0), f32::INFINITY);
        assert!(exp(f32::NAN).is_nan());
        // The largest argument gives a finite value near f32::MAX, the smallest a normal one.
        assert!(exp(MAX_ARG).is_finite() && exp(MAX_ARG) > 3.4e38);
        assert!(exp(MIN_ARG).is_normal());
        assert!(ulps(exp(1.0), std::f32::consts::E) <= 1);
    }
}
