//! # maxv1-data
//!
//! Turns a dataset folder into Max-V1 training samples: a front image, a prompt, and ten future
//! waypoints with their validity mask.
//!
//! - [`nuscenes`]: the v1.0 tables as typed records with O(1) token look-up
//!   ([`nuscenes::NuScenes`]), and each keyframe sample resolved to its CAM_FRONT / LIDAR_TOP
//!   readings, poses and calibration.
//! - [`waypoints`]: ground-truth trajectories (ego or lidar frame) and heading categories.
//! - [`index`]: the JSON Lines sample index written by `maxv1 prepare`; [`dataset`]: which
//!   dataset a record comes from, and the one dispatch from a dataset folder to its index.
//! - [`splits`], [`instructions`] (doScenes), [`prompt`] (the paper's prompt), [`sampler`]
//!   (balanced sampling by heading category), [`pointcloud`] (`.pcd.bin` / KITTI `.bin`).
//! - [`vod`] (View-of-Delft) and [`robotcar`] (Oxford RobotCar): the zero-shot datasets, indexed
//!   in the same format.
//! - [`synth`]: a synthetic driving world written in the exact nuScenes format, the embedded
//!   default that runs without the real dataset.
//!
//! Data flow: `synth::generate` or a real dataroot -> `NuScenes::load` -> `index::build_index`
//! -> `index.jsonl` -> training / evaluation.
//!
//! ```
//! use maxv1_data::waypoints::{categorize, CategoryThresholds, HeadingCategory, Trajectory};
//! let mut t = Trajectory { points: [[0.0; 2]; 10], valid: [true; 10] };
//! t.points[5] = [15.0, 3.0]; // 3 s ahead, 3 m to the left
//! assert_eq!(categorize(&t, &CategoryThresholds::default()), HeadingCategory::Left);
//! ```
#![deny(missing_docs)]

pub mod camera_image;
pub mod dataset;
pub use maxv1_durable as durable;
pub mod error;
pub mod geometry;
pub mod index;
pub mod instructions;
pub mod jsonl;
pub mod nuscenes;
pub mod pointcloud;
pub mod prompt;
pub mod robotcar;
pub mod sampler;
pub mod splits;
pub mod synth;
pub mod token;
pub mod vod;
pub mod waypoints;

pub use dataset::Dataset;
pub use error::{DataError, Result};
