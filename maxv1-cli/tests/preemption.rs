//! `maxv1 train` as a cluster preempts it: SIGTERM checkpoints after the step in progress and
//! exits cleanly, a second signal exits at once, and a second trainer on the same folder is
//! refused while the first runs. These run the real binary and send it real signals.
#![cfg(unix)]

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_maxv1");

fn maxv1(args: &[&str]) -> Output {
    let out = Command::new(BIN).args(args).output().unwrap();
    assert!(out.status.success(), "maxv1 {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Starts a long tiny-model training into `out`, `batch` samples a step.
fn start_training(root: &Path, index: &Path, out: &Path, batch: usize) -> Child {
    Command::new(BIN)
        .args(["train", "--model", "tiny", "--epochs", "1000", "--batch-size", &batch.to_string(), "--lr", "1e-3"])
        .args(["--index", index.to_str().unwrap(), "--dataroot", root.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap()])
        .env("RUST_LOG", "maxv1_train=info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits until the run has logged a step (the model is loaded and training).
fn wait_for_a_step(child: &mut Child, out: &Path) {
    let t = Instant::now();
    let metrics = out.join("metrics.jsonl");
    while !std::fs::read_to_string(&metrics).is_ok_and(|m| m.lines().count() >= 1) {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the trainer exited early: {status}");
        }
        assert!(t.elapsed() < Duration::from_secs(120), "no step logged in 120 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal(child: &Child, sig: i32) {
    assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
}

fn wait_with_timeout(child: Child) -> Output {
    let pid = child.id();
    let t = Instant::now();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || tx.send(child.wait_with_output()).unwrap());
    match rx.recv_timeout(Duration::from_secs(120)) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
            panic!("the trainer did not exit within {:?} of the signal", t.elapsed());
        }
    }
}

fn checkpoint_step(out: &Path) -> usize {
    let latest = std::fs::read_to_string(out.join("latest")).unwrap();
    let state = std::fs::read_to_string(out.join(latest.trim()).join("state.json")).unwrap();
    serde_json::from_str::<serde_json::Value>(&state).unwrap()["step"].as_u64().unwrap() as usize
}

/// A training of `batch` samples a step into `dir/run`, past its first step: the trainer, the
/// world's dataroot and index, and the run folder.
fn training_under_way(dir: &Path, batch: usize) -> (Child, PathBuf, PathBuf, PathBuf) {
    let (root, index) = common::world(dir, 10);
    let out = dir.join("run");
    let mut child = start_training(&root, &index, &out, batch);
    wait_for_a_step(&mut child, &out);
    (child, root, index, out)
}

#[test]
fn sigterm_checkpoints_then_exits_and_the_run_resumes() {
    let d = tempfile::tempdir().unwrap();
    let (child, root, index, out) = training_under_way(d.path(), 1);

    // Meanwhile a second trainer on the same folder is refused, naming the first.
    let second = Command::new(BIN)
        .args(["train", "--model", "tiny", "--max-steps", "1", "--out", out.to_str().unwrap()])
        .args(["--index", index.to_str().unwrap(), "--dataroot", root.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success() && err.contains(&format!("pid {}", child.id())), "{err}");
    assert!(err.contains("in use by another trainer"), "{err}");

    signal(&child, libc::SIGTERM);
    let done = wait_with_timeout(child);
    let stdout = String::from_utf8_lossy(&done.stdout);
    assert!(done.status.success(), "{done:?}");
    assert!(stdout.contains("stopped after") && stdout.contains("resume with"), "{stdout}");
    // Off a terminal, each step is a plain line (the bar cannot be drawn), and RUST_LOG is read.
    // 1000 epochs of 9 one-sample steps: the scene's last keyframe has no future and is left out.
    assert!(stdout.contains("1 with no valid future step left out"), "{stdout}");
    assert!(stdout.contains("    step 1/9000 epoch 1 loss ") && stdout.contains(" samples/s eta "), "{stdout}");
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(stderr.contains("model loaded from") && stderr.contains("written in"), "{stderr}");
    assert!(!stderr.contains('\u{1b}'), "no colour codes in a log file: {stderr}");
    let step = checkpoint_step(&out);
    assert!(step >= 1, "checkpoint of step {step}");

    let more = (step + 1).to_string();
    maxv1(&["train", "--resume", out.to_str().unwrap(), "--max-steps", &more]);
    assert_eq!(checkpoint_step(&out), step + 1);
}

#[test]
fn a_second_signal_exits_at_once() {
    let d = tempfile::tempdir().unwrap();
    // Steps of 48 samples take long enough that the second signal lands while the first one's
    // step is still running (two signals sent back to back would merge into one).
    let (mut child, _, _, out) = training_under_way(d.path(), 48);
    let stderr = child.stderr.take().unwrap();
    let (tx, lines) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    signal(&child, libc::SIGTERM);
    let acknowledged = Instant::now();
    while !lines.recv_timeout(Duration::from_secs(120)).unwrap().contains("interrupted") {
        assert!(acknowledged.elapsed() < Duration::from_secs(120));
    }
    signal(&child, libc::SIGTERM);
    let done = wait_with_timeout(child);
    assert_eq!(done.status.code(), Some(130), "{done:?}");
    let rest: Vec<String> = lines.iter().collect(); // until the exited process's stderr closes
    assert!(rest.iter().any(|l| l.contains("second signal")), "{rest:?}");
    // Whatever it had saved is complete: `latest`, if written, names a loadable checkpoint.
    if out.join("latest").exists() {
        assert!(checkpoint_step(&out) >= 1);
    }
}
