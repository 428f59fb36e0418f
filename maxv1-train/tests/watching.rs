//! A run can be watched from outside: TensorBoard event files hold the logged steps and the
//! validations, and a resumed run continues them in a new file.

mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use maxv1_train::config::TrainConfig;
use maxv1_train::tensorboard::{Scalar, read_scalars};
use maxv1_train::trainer::{Quiet, TENSORBOARD_DIR, run_config, train};

fn event_files(run: &Path) -> Vec<PathBuf> {
    let mut f: Vec<PathBuf> =
        std::fs::read_dir(run.join(TENSORBOARD_DIR)).unwrap().map(|e| e.unwrap().path()).collect();
    f.sort();
    f
}

#[test]
fn tensorboard_holds_the_logged_steps_and_validations() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 1, 12, 8);
    let cfg = TrainConfig {
        max_steps: Some(4),
        epochs: 4,
        val_index: Some(index.clone()),
        val_limit: Some(2),
        val_every: 2,
        ..common::tiny_run(&root, &index, &tmp.path().join("r"))
    };
    train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap();
    let files = event_files(&cfg.out);
    assert_eq!(files.len(), 1);
    assert!(files[0].file_name().unwrap().to_str().unwrap().starts_with("events.out.tfevents."));
    let s = read_scalars(&files[0]).unwrap();
    let of = |tag: &str| s.iter().filter(|x| x.tag == tag).cloned().collect::<Vec<Scalar>>();
    let logged = common::steps(&cfg.out);
    let losses = of("train/loss");
    assert_eq!(losses.len(), 4);
    for (l, x) in logged.iter().zip(&losses) {
        assert_eq!((x.step, x.value), (l.step as i64, l.loss as f32));
    }
    assert_eq!(of("train/lr").len(), 4);
    assert_eq!(of("train/p_ss")[0].value, 0.4);
    let vals = of("val/l2_avg_3s");
    assert_eq!(vals.iter().map(|v| v.step).collect::<Vec<_>>(), [2, 4]);
    let text = std::fs::read_to_string(cfg.out.join("metrics.jsonl")).unwrap();
    let last_val: serde_json::Value =
        serde_json::from_str(text.lines().rfind(|l| l.contains("\"val\"")).unwrap()).unwrap();
    assert_eq!(vals[1].value, last_val["val"]["l2_avg"]["3s"].as_f64().unwrap() as f32);
    for tag in [
        "val/l2_avg_1s",
        "val/l2_avg_2s",
        "val/l2_avg",
        "val/l2_max_1s",
        "val/l2_max_2s",
        "val/l2_max_3s",
        "val/l2_max",
    ] {
        assert_eq!(of(tag).len(), 2, "{tag}");
    }

    // Resumed: a second file that starts after the checkpoint.
    let more = TrainConfig { max_steps: Some(6), epochs: 6, ..run_config(&cfg.out).unwrap() };
    train(&more, true, &mut Quiet, &AtomicBool::new(false)).unwrap();
    let files = event_files(&cfg.out);
    assert_eq!(files.len(), 2);
    let second = read_scalars(&files[1]).unwrap();
    let steps: Vec<i64> = second.iter().filter(|x| x.tag == "train/loss").map(|x| x.step).collect();
    assert_eq!(steps, [5, 6]);
}
