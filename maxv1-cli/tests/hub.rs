//! `--model org/name`: found in a HuggingFace cache laid out as huggingface_hub does (refs,
//! snapshots of links into blobs), offline, by `train` and `inspect`; a model missing from the
//! cache is a clear error.
#![cfg(unix)]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_maxv1");
const COMMIT: &str = "0123456789abcdef0123456789abcdef01234567";

fn maxv1(cache: &Path, args: &[&str]) -> Output {
    Command::new(BIN).args(args).env("HF_HUB_CACHE", cache).env("HF_HUB_OFFLINE", "1").output().unwrap()
}

/// The tiny preset as the hub repo `test-org/tiny-vl`: each file a blob, the snapshot links.
fn fake_hub_cache(dir: &Path) -> PathBuf {
    let model = dir.join("tiny");
    maxv1_model::presets::write_tiny(&model, 0).unwrap();
    let repo = dir.join("cache/models--test-org--tiny-vl");
    let snapshot = repo.join("snapshots").join(COMMIT);
    std::fs::create_dir_all(repo.join("blobs")).unwrap();
    std::fs::create_dir_all(&snapshot).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    for (i, entry) in std::fs::read_dir(&model).unwrap().enumerate() {
        let path = entry.unwrap().path();
        let blob = format!("blob{i:04}");
        std::fs::copy(&path, repo.join("blobs").join(&blob)).unwrap();
        std::os::unix::fs::symlink(format!("../../blobs/{blob}"), snapshot.join(path.file_name().unwrap())).unwrap();
    }
    std::fs::write(repo.join("refs/main"), COMMIT).unwrap();
    dir.join("cache")
}

#[test]
fn a_hub_id_is_resolved_from_the_cache_offline() {
    let d = tempfile::tempdir().unwrap();
    let cache = fake_hub_cache(d.path());
    let (root, index) = common::world(d.path(), 6);
    let (r, i) = (root.to_str().unwrap(), index.to_str().unwrap());
    let ok = |o: Output| {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let out = d.path().join("run");
    let args =
        ["train", "--model", "test-org/tiny-vl", "--index", i, "--dataroot", r, "--max-steps", "1", "--lr", "1e-3"];
    let stdout = ok(maxv1(&cache, &[&args[..], &["--out", out.to_str().unwrap()]].concat()));
    assert!(stdout.contains(&format!("snapshots/{COMMIT}")), "the run names the snapshot it loaded: {stdout}");
    assert!(out.join("latest").is_file());

    let image = root.join(std::fs::read_dir(root.join("samples/CAM_FRONT")).unwrap().next().unwrap().unwrap().path());
    let stdout = ok(maxv1(
        &cache,
        &["inspect", "--model", "test-org/tiny-vl@main", "--image", image.to_str().unwrap(), "--prompt", "Drive."],
    ));
    assert!(stdout.contains("qwen2_5_vl") && stdout.contains(&format!("resolved to {}", cache.display())), "{stdout}");
    assert!(
        stdout.contains(&format!("chat template: {}", cache.display()))
            && stdout.contains("tokenizer_config.json (chat_template)"),
        "{stdout}"
    );

    let missing =
        maxv1(&cache, &["inspect", "--model", "test-org/absent", "--image", image.to_str().unwrap(), "--prompt", "x"]);
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(
        !missing.status.success() && err.contains("test-org/absent@main") && err.contains("HF_HUB_OFFLINE"),
        "{err}"
    );
}
