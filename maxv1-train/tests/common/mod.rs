//! A small synthetic world and its index, shared by the training tests.

use std::path::{Path, PathBuf};

use maxv1_data::index::IndexRecord;
use maxv1_data::synth::{SynthConfig, generate_indexed};
use maxv1_train::config::TrainConfig;

/// `scenes x samples` synthetic keyframes at 128x72 under `dir/world`, indexed into
/// `dir/index.jsonl`; returns the dataroot, the index path and its records.
pub fn world(dir: &Path, scenes: usize, samples: usize, seed: u64) -> (PathBuf, PathBuf, Vec<IndexRecord>) {
    let (root, index) = (dir.join("world"), dir.join("index.jsonl"));
    let cfg = SynthConfig {
        scenes,
        samples_per_scene: samples,
        width: 128,
        height: 72,
        seed,
        lidar_azimuth_steps: 16,
        val_fraction: 0.0,
        ..Default::default()
    };
    let (_, records) = generate_indexed(&root, &cfg, &index).unwrap();
    (root, index, records)
}

/// A fast configuration on the tiny preset.
pub fn tiny_run(root: &Path, index: &Path, out: &Path) -> TrainConfig {
    TrainConfig {
        model: Some(maxv1_model::hub::ModelSource::Tiny),
        index: index.to_path_buf(),
        dataroot: root.to_path_buf(),
        out: out.to_path_buf(),
        batch_size: 2,
        lr: 1e-3,
        description: maxv1_data::prompt::Description::Omitted,
        ..Default::default()
    }
}

/// The records training uses: those with at least one valid future step (a scene's last
/// keyframe has none and is left out).
#[allow(dead_code)] // not every test binary that shares this module needs it
pub fn trainable(records: &[IndexRecord]) -> Vec<IndexRecord> {
    records.iter().filter(|r| r.has_future()).cloned().collect()
}

/// The step lines of a run's `metrics.jsonl`.
#[allow(dead_code)] // not every test binary that shares this module reads the log
pub fn steps(run: &Path) -> Vec<maxv1_train::trainer::StepLog> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter(|l| !l.contains("\"val\""))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}
