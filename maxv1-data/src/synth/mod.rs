//! The synthetic driving world in the exact nuScenes on-disk format: the embedded default that
//! lets maxv1 run and be tested without the real dataset.
//!
//! [`generate`] writes all 13 tables, `maps/*.png`, CAM_FRONT JPEG keyframes and LIDAR_TOP
//! `.pcd.bin` keyframes, with the real n015 CAM_FRONT / LIDAR_TOP calibration (intrinsics scaled
//! to the image size) and the camera keyframe ~35 ms before the lidar's. Scene `i` is a pure
//! function of `(seed, i)` ([`world::SceneWorld::generate`]), so scenes are generated in parallel
//! and the output is byte-identical for a seed.

pub mod raycast;
pub mod road;
pub mod sensors;
mod tables;
pub mod world;

pub use tables::{SynthConfig, SynthSummary, generate};
