//! Training in bf16 (`precision = "bf16"`) on flex: weights, activations, gradients and AdamW
//! moments in bf16. A test binary of its own: Burn fixes a device's float type per process.

mod common;

use std::sync::atomic::AtomicBool;

use maxv1_model::device::Precision;
use maxv1_train::checkpoint::resolve;
use maxv1_train::config::TrainConfig;
use maxv1_train::trainer::{Quiet, StepLog, train};

#[test]
fn bf16_training_learns_and_checkpoints() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 12, 5);
    let cfg = TrainConfig {
        max_steps: Some(16),
        epochs: 10,
        precision: Precision::Bf16,
        ..common::tiny_run(&root, &index, &tmp.path().join("run"))
    };
    let s = train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap();
    assert_eq!(s.steps, 16);
    let logs: Vec<StepLog> = std::fs::read_to_string(cfg.out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(logs.iter().all(|l| l.loss.is_finite()));
    let mean = |l: &[StepLog]| l.iter().map(|s| s.loss).sum::<f64>() / l.len() as f64;
    let (first, last) = (mean(&logs[..4]), mean(&logs[12..]));
    assert!(last < 0.8 * first, "bf16 training did not learn: mean loss {first} -> {last}");
    // The checkpoint is written in f32 (bf16 values are exact in f32) and reads back.
    let ckpt = resolve(&cfg.out).unwrap();
    let w = maxv1_model::weights::Weights::open(&ckpt).unwrap();
    assert!(w.shape("model.embed_tokens.weight").is_some());
}
