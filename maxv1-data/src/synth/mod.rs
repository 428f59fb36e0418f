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

/// `v.floor() as i64` without libm's `floor` (the baseline x86-64 target has no rounding
/// instruction, and the renderer floors twice per ground pixel): the same value for every `v`,
/// infinities and NaN included.
pub(crate) fn floor_i64(v: f64) -> i64 {
    let t = v as i64;
    if (t as f64) > v { t.saturating_sub(1) } else { t }
}

use std::path::Path;

use crate::dataset::{IndexSource, prepare_index};
use crate::index::{IndexOptions, IndexRecord};

/// [`generate`] into `root`, then every scene indexed (ego frame, default categories) into
/// `index`: a world ready to train on, as `maxv1 synth` followed by `maxv1 prepare` makes it.
pub fn generate_indexed(
    root: &Path,
    cfg: &SynthConfig,
    index: &Path,
) -> crate::Result<(SynthSummary, Vec<IndexRecord>)> {
    let summary = generate(root, cfg, &|_| {})?;
    let source = IndexSource::NuScenes { version: cfg.version.clone(), options: IndexOptions::default() };
    let records = prepare_index(root, &source, index, &|_, _| {})?;
    Ok((summary, records))
}
