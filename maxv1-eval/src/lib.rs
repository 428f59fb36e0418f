//! # maxv1-eval
//!
//! Open-loop planning metrics computed the way the peers compute them, each labelled with its
//! convention (evaluation.md):
//!
//! - [`l2`]: per-step L2 errors and the two published conventions, `l2_avg` (ST-P3: mean over
//!   the steps up to the horizon) and `l2_max` (UniAD: the error at the horizon step), under the
//!   `valid` or the `uniad` masking protocol.
//! - [`rescale`]: the optimal speed scale lambda* for zero-shot evaluation.
//! - [`collision`]: collision rate against the ground-truth boxes, with exact rotated rectangles.
//! - [`text`]: parsing generated text into waypoints, with the paper's failure taxonomy.
//! - [`predictions`]: prediction files and their join with the index.
//! - [`report`]: everything above as one JSON report and a Table-1 style Markdown table.
//! - [`baselines`]: blind predictors (zero, mean trajectory).
//! - [`viz`] and [`plot`]: trajectory pictures on the camera image and in bird's-eye view, and
//!   L2-versus-horizon plots; [`pictures`]: which samples get one, through which camera.
//!
//! ```
//! use maxv1_eval::l2::{evaluate, Prediction, Protocol};
//! use maxv1_data::waypoints::Trajectory;
//! let gt = Trajectory { points: [[1.0, 0.0]; 10], valid: [true; 10] };
//! let pred = Prediction { points: [[1.0, 0.5]; 10] };
//! let t = evaluate(&[pred], &[gt], Protocol::Valid);
//! assert!((t.l2_max.at_1s - 0.5).abs() < 1e-12 && (t.l2_avg.avg - 0.5).abs() < 1e-12);
//! ```
#![deny(missing_docs)]

pub mod baselines;
pub mod collision;
pub mod draw;
pub mod error;
pub mod l2;
pub mod pictures;
pub mod plot;
pub mod predictions;
pub mod report;
pub mod rescale;
pub mod text;
pub mod viz;

pub use error::{EvalError, Result};
