//! Training in bf16 (`precision = "bf16"`) on flex: weights, activations, gradients and AdamW
//! moments in bf16. A test binary of its own: Burn fixes a device's float type per process.

mod common;

use std::sync::atomic::AtomicBool;

use maxv1_model::device::Precision;
use maxv1_model::export::SaveDtype;
use maxv1_train::checkpoint::resolve;
use maxv1_train::config::TrainConfig;
use maxv1_train::trainer::{Quiet, StepLog, run_config, train};

#[test]
fn bf16_training_learns_and_checkpoints() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 12, 5);
    let cfg = TrainConfig {
        max_steps: Some(16),
        epochs: 10,
        precision: Precision::Bf16,
        save_dtype: SaveDtype::Bf16,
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
    // The checkpoint's weights are stored in bf16, as asked, and read back.
    let ckpt = resolve(&cfg.out).unwrap();
    let raw = std::fs::read(ckpt.join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&raw).unwrap();
    assert!(st.tensors().iter().all(|(_, t)| t.dtype() == safetensors::Dtype::BF16));
    // Read back as f32, each value is its bf16 bits widened (bf16 is f32's top half).
    let key = "model.embed_tokens.weight";
    let stored: Vec<f32> = st
        .tensor(key)
        .unwrap()
        .data()
        .chunks_exact(2)
        .map(|b| f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16))
        .collect();
    let (shape, read) = maxv1_model::weights::Weights::open(&ckpt).unwrap().take_values(key).unwrap();
    assert_eq!(shape.iter().product::<usize>(), stored.len());
    assert!(read == stored && stored.iter().any(|&v| v != 0.0), "{key} does not read back as stored");
}

#[test]
fn bf16_checkpoints_of_bf16_training_resume_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 12, 5);
    let base = TrainConfig {
        max_steps: Some(6),
        precision: Precision::Bf16,
        save_dtype: SaveDtype::Bf16,
        ..common::tiny_run(&root, &index, &tmp.path().join("a"))
    };
    let no = AtomicBool::new(false);
    train(&base, false, &mut Quiet, &no).unwrap();
    let half = TrainConfig { max_steps: Some(3), out: tmp.path().join("b"), ..base.clone() };
    train(&half, false, &mut Quiet, &no).unwrap();
    let resumed = TrainConfig { max_steps: Some(6), ..run_config(&half.out).unwrap() };
    train(&resumed, true, &mut Quiet, &no).unwrap();
    // Weights that are bf16 in training lose nothing in a bf16 checkpoint.
    let weights = |run: &std::path::Path| std::fs::read(resolve(run).unwrap().join("model.safetensors")).unwrap();
    assert!(weights(&base.out) == weights(&half.out), "a resumed bf16 run differs");
}
