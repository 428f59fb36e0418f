//! End-to-end through the command line: synth -> prepare -> train -> resume -> predict (whole
//! and sharded) -> metrics -> viz -> eval; LoRA and data parallelism from flags; the errors a
//! mistyped command gets. Each scenario is its own test, on its own small world.

use std::path::{Path, PathBuf};

use maxv1_e2e::{maxv1, synth_and_index};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A two-scene world, its index, and a configuration file (batch 2, lr 1e-3, p_ss from 0.5).
fn world(d: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let (root, index) = synth_and_index(d, 2, 12, "128x72", 16).unwrap();
    let cfg = d.join("run.toml");
    std::fs::write(&cfg, "batch_size = 2\nlr = 1e-3\nlog_every = 1\n[scheduled_sampling]\nstart = 0.5\n").unwrap();
    (root, index, cfg)
}

/// `maxv1 train` of the tiny model from the configuration file for `steps` steps into `out`,
/// validating on 4 samples.
fn train(root: &Path, index: &Path, cfg: &Path, steps: usize, out: &Path) {
    let (i, r, n) = (s(index), s(root), steps.to_string());
    maxv1(&[
        "train",
        "--config",
        s(cfg),
        "--model",
        "tiny",
        "--index",
        i,
        "--dataroot",
        r,
        "--val-index",
        i,
        "--val-limit",
        "4",
        "--max-steps",
        &n,
        "--out",
        s(out),
    ])
    .unwrap();
}

/// A world, a run of the tiny model trained 2 steps on it, and that run's predictions of the
/// whole index: (dataroot, index, run, predictions).
fn predicted(d: &Path) -> (PathBuf, PathBuf, PathBuf, PathBuf) {
    let (root, index, cfg) = world(d);
    let run = d.join("run");
    train(&root, &index, &cfg, 2, &run);
    let pred = d.join("pred.jsonl");
    maxv1(&["predict", "--model", s(&run), "--index", s(&index), "--dataroot", s(&root), "--out", s(&pred)]).unwrap();
    (root, index, run, pred)
}

/// The waypoints of a prediction file, flattened.
fn waypoints(text: &str) -> Vec<f64> {
    text.lines()
        .flat_map(|l| {
            let rec: serde_json::Value = serde_json::from_str(l).unwrap();
            let w = rec["waypoints"].as_array().unwrap().clone();
            assert_eq!(w.len(), 10, "{l}");
            w.into_iter().flat_map(|p| p.as_array().unwrap().clone()).map(|v| v.as_f64().unwrap()).collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn a_run_from_a_file_and_flags_logs_every_step_and_resumes() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, cfg) = world(d.path());
    let run = d.path().join("run");
    train(&root, &index, &cfg, 4, &run);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<&serde_json::Value> = lines.iter().filter(|l| l.get("loss").is_some()).collect();
    assert_eq!(steps.len(), 4);
    for (k, l) in steps.iter().enumerate() {
        assert_eq!(l["step"], k + 1);
        assert!(l["loss"].as_f64().unwrap().is_finite() && l["samples_per_s"].as_f64().unwrap() > 0.0);
        assert_eq!(l["p_ss"], 0.5, "the file's scheduled-sampling start");
        assert_eq!(l["lr"], 1e-3);
    }
    let val: Vec<&serde_json::Value> = lines.iter().filter(|l| l.get("val").is_some()).collect();
    assert_eq!(val.len(), 1);
    assert_eq!(val[0]["val"]["n"], 4);
    assert!(run.join("loss_curve.png").is_file() && run.join("train_config.json").is_file());

    // Resume to 6 steps: two more lines.
    maxv1(&["train", "--resume", s(&run), "--max-steps", "6"]).unwrap();
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(text.lines().filter(|l| l.contains("\"loss\"")).count(), 6);
}

#[test]
fn predictions_shard_into_the_whole_and_agree_across_backends() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, run, pred) = predicted(d.path());
    let (i, r) = (s(&index), s(&root));
    // The whole index, then in two shards: the shards concatenate to the whole.
    let whole = std::fs::read_to_string(&pred).unwrap();
    let n_index = std::fs::read_to_string(&index).unwrap().lines().count();
    assert_eq!(whole.lines().count(), n_index);
    let mut parts = String::new();
    for k in 0..2 {
        let p = d.path().join(format!("pred.{k}.jsonl"));
        let shard = format!("{k}/2");
        maxv1(&["predict", "--model", s(&run), "--index", i, "--dataroot", r, "--out", s(&p), "--shard", &shard])
            .unwrap();
        parts.push_str(&std::fs::read_to_string(&p).unwrap());
    }
    assert_eq!(parts, whole);
    let a = waypoints(&whole);
    assert!(a.iter().all(|v| v.is_finite()));
    // The same predictions on the ndarray backend (to f32 rounding), chosen at run time.
    let p_nd = d.path().join("pred.ndarray.jsonl");
    maxv1(&["predict", "--model", s(&run), "--index", i, "--dataroot", r, "--out", s(&p_nd), "--backend", "ndarray"])
        .unwrap();
    let b = waypoints(&std::fs::read_to_string(&p_nd).unwrap());
    assert_eq!(a.len(), b.len());
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-3, "ndarray and flex predictions differ by {worst} m");
    // A backend this build lacks is refused with the feature that brings it.
    let e =
        maxv1(&["predict", "--model", s(&run), "--index", i, "--dataroot", r, "--out", s(&p_nd), "--backend", "cuda"])
            .unwrap_err();
    assert!(format!("{e:#}").contains("--features cuda"), "{e:#}");
}

#[test]
fn metrics_viz_and_eval_read_what_predict_wrote() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, run, pred) = predicted(d.path());
    let (i, r) = (s(&index), s(&root));
    let n_index = std::fs::read_to_string(&index).unwrap().lines().count();
    // metrics and viz read what predict wrote; eval does both in one go.
    let report = d.path().join("report.json");
    maxv1(&["metrics", "--pred", s(&pred), "--gt", i, "--dataroot", r, "--out", s(&report)]).unwrap();
    let rep: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(rep["n_samples"].as_u64().unwrap() as usize, n_index);
    let viz = d.path().join("viz");
    maxv1(&["viz", "--index", i, "--pred", s(&pred), "--dataroot", r, "--out", s(&viz), "--samples", "2"]).unwrap();
    assert_eq!(std::fs::read_dir(&viz).unwrap().count(), 2);
    let ev = d.path().join("eval");
    maxv1(&["eval", "--model", s(&run.join("best")), "--index", i, "--dataroot", r, "--out", s(&ev), "--viz", "1"])
        .unwrap();
    let rep2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ev.join("report.json")).unwrap()).unwrap();
    assert_eq!(rep2["n_samples"], rep["n_samples"]);
    assert_eq!(std::fs::read_dir(ev.join("viz")).unwrap().count(), 1);
}

#[test]
fn lora_from_the_command_line_keeps_its_factors_and_predicts() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, cfg) = world(d.path());
    let (i, r) = (s(&index), s(&root));
    let n_index = std::fs::read_to_string(&index).unwrap().lines().count();
    let lora = d.path().join("lora");
    let (lr, lp) = (s(&lora), d.path().join("pred.lora.jsonl"));
    maxv1(&[
        "train",
        "--config",
        s(&cfg),
        "--index",
        i,
        "--dataroot",
        r,
        "--model",
        "tiny",
        "--max-steps",
        "2",
        "--lora-rank",
        "2",
        "--out",
        lr,
    ])
    .unwrap();
    let ckpt = maxv1_train::checkpoint::resolve(&lora).unwrap();
    assert!(ckpt.join(maxv1_train::lora::ADAPTER_FILE).is_file());
    maxv1(&["predict", "--model", lr, "--index", i, "--dataroot", r, "--out", s(&lp)]).unwrap();
    assert_eq!(std::fs::read_to_string(&lp).unwrap().lines().count(), n_index);
}

#[test]
fn two_replicas_from_the_command_line_take_twice_the_batch() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, cfg) = world(d.path());
    let (i, r) = (s(&index), s(&root));
    // Two replicas (data parallelism) from the command line, the optimizer sharded: each step
    // takes twice the batch, and the run's configuration records the devices for a resume.
    let dp = d.path().join("dp");
    maxv1(&[
        "train",
        "--config",
        s(&cfg),
        "--index",
        i,
        "--dataroot",
        r,
        "--model",
        "tiny",
        "--max-steps",
        "2",
        "--batch-size",
        "2",
        "--devices",
        "0,0",
        "--multi-device-optim",
        "sharded",
        "--out",
        s(&dp),
    ])
    .unwrap();
    let dp_cfg = maxv1_train::trainer::run_config(&dp).unwrap();
    assert_eq!(
        (dp_cfg.devices, dp_cfg.multi_device_optim),
        (vec![0, 0], maxv1_train::gradients::MultiDeviceOptim::Sharded)
    );
    for line in std::fs::read_to_string(dp.join("metrics.jsonl")).unwrap().lines().filter(|l| l.contains("\"loss\"")) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let drawn: u64 = v["categories"].as_object().unwrap().values().map(|c| c.as_u64().unwrap()).sum();
        assert_eq!(drawn, 4, "2 replicas x batch 2");
    }
    let e = maxv1(&["train", "--index", i, "--dataroot", r, "--devices", "0,0", "--device", "0", "--out", s(&dp)])
        .unwrap_err();
    assert!(format!("{e:#}").contains("cannot be used with"), "{e:#}");
}

#[test]
fn configuration_mistakes_are_named() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, cfg) = world(d.path());
    let (i, r) = (s(&index), s(&root));
    let pred = d.path().join("pred.jsonl");
    // A run must say what it fine-tunes: no silent tiny model.
    let e =
        maxv1(&["train", "--config", s(&cfg), "--index", i, "--dataroot", r, "--out", s(&d.path().join("nomodel"))])
            .unwrap_err();
    assert!(format!("{e:#}").contains("no model to train") && format!("{e:#}").contains("give --model"), "{e:#}");
    assert!(!d.path().join("nomodel").exists(), "nothing was written");
    // Any key from the command line, recorded for the resume.
    let set = d.path().join("set");
    let set_args =
        ["--set", "scheduled_sampling.enabled=false", "--set", "checkpoint_minutes=5", "--set", "log_every=1"];
    maxv1(
        &[
            &["train", "--model", "tiny", "--index", i, "--dataroot", r, "--max-steps", "1", "--out", s(&set)][..],
            &set_args,
        ]
        .concat(),
    )
    .unwrap();
    let set_cfg = maxv1_train::trainer::run_config(&set).unwrap();
    assert_eq!((set_cfg.scheduled_sampling.enabled, set_cfg.checkpoint_minutes), (false, 5.0));
    let e = maxv1(&[
        "train",
        "--model",
        "tiny",
        "--index",
        i,
        "--dataroot",
        r,
        "--set",
        "warmup=3",
        "--out",
        s(&d.path().join("y")),
    ])
    .unwrap_err();
    assert!(format!("{e:#}").contains("--set warmup=3") && format!("{e:#}").contains("unknown key 'warmup'"), "{e:#}");
    // A folder that holds no model is named in the error.
    let e = maxv1(&["predict", "--model", s(d.path()), "--index", i, "--dataroot", r, "--out", s(&pred)]).unwrap_err();
    assert!(format!("{e:#}").contains("neither a run folder"), "{e:#}");
    // An unknown configuration key is named.
    std::fs::write(&cfg, "learning_rate = 1\n").unwrap();
    let e = maxv1(&["train", "--config", s(&cfg), "--index", i, "--dataroot", r, "--out", s(&d.path().join("x"))])
        .unwrap_err();
    assert!(format!("{e:#}").contains("learning_rate"), "{e:#}");
}
