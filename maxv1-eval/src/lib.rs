//! # maxv1-eval
//!
//! Open-loop planning metrics, computed the way the peers compute them and labelled with their
//! convention (metrics.md):
//!
//! - [`l2`]: per-step L2 errors and the two published conventions, `l2_avg` (ST-P3: mean over
//!   the steps up to the horizon) and `l2_max` (UniAD: the error at the horizon step), averaged
//!   over the samples where each step is valid.
//! - [`baselines`]: blind predictors that never look at the image (zero and mean trajectory),
//!   the floor a planner must beat.
//!
//! ```
//! use maxv1_eval::l2::{evaluate, Prediction};
//! use maxv1_data::waypoints::Trajectory;
//! let gt = Trajectory { points: [[1.0, 0.0]; 10], valid: [true; 10] };
//! let pred = Prediction { points: [[1.0, 0.5]; 10] };
//! let t = evaluate(&[pred], &[gt]);
//! assert!((t.l2_max.at_1s - 0.5).abs() < 1e-12 && (t.l2_avg.avg - 0.5).abs() < 1e-12);
//! ```
#![deny(missing_docs)]

pub mod baselines;
pub mod l2;
