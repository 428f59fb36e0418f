//! A one-scene synthetic world for the tests that run the `maxv1` binary.

use std::path::{Path, PathBuf};

/// One scene of `samples` keyframes at 128x72 in `dir/w`, indexed into `dir/all.jsonl`;
/// returns (dataroot, index).
pub fn world(dir: &Path, samples: usize) -> (PathBuf, PathBuf) {
    let (root, index) = (dir.join("w"), dir.join("all.jsonl"));
    let cfg = maxv1_data::synth::SynthConfig {
        scenes: 1,
        samples_per_scene: samples,
        width: 128,
        height: 72,
        ..Default::default()
    };
    maxv1_data::synth::generate_indexed(&root, &cfg, &index).unwrap();
    (root, index)
}
