//! Peak memory while loading a checkpoint and reading all its tensors: below the f32 model plus
//! one shard (the bound), and next to nothing before the tensors are read; and while
//! saving one: a layer's copy besides the model, not the model's. The
//! checkpoint is bf16 and sharded, as the hub's are; it is written by this process and loaded
//! by a fresh copy of this test binary (re-executed), so the writer's freed buffers cannot hide
//! in, or inflate, the loader's peak. Linux only (`/proc/self/status`).
#![cfg(target_os = "linux")]

use std::path::Path;
use std::process::Command;

use maxv1_model::backbone::Backbone;
use maxv1_model::config::QwenVlConfig;
use maxv1_model::export::{SaveDtype, random_weights, save_model, save_sharded};
use maxv1_model::presets::{mid_config_json, write_tiny};

const CHILD_DIR: &str = "MAXV1_LOAD_MEMORY_DIR";

/// `VmRSS` or `VmHWM` of this process, bytes.
fn status_bytes(field: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with(field)).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
}

/// The loading half, run in the child process: prints `base peak` (bytes).
#[test]
#[ignore = "the child half of loading_peaks_below_the_f32_model_plus_one_shard"]
fn child_load() {
    let Ok(dir) = std::env::var(CHILD_DIR) else { return };
    let device = burn::tensor::Device::flex();
    // Burn's runtime and the rayon pool start up outside the measured window.
    drop(burn::tensor::Tensor::<1>::zeros([1], &device).into_data());
    std::fs::write("/proc/self/clear_refs", "5").expect("reset VmHWM");
    let base = status_bytes("VmRSS:");
    let bb = Backbone::load(Path::new(&dir), &device).unwrap();
    let checked = status_bytes("VmHWM:");
    maxv1_model::weights::materialize(&bb.vlm);
    let peak = status_bytes("VmHWM:");
    println!("MEMORY {base} {peak} {} {checked}", bb.config.parameter_count());
    // Saving it again, the way a training run saves a checkpoint.
    let parts = bb.vlm.export_parts();
    let largest = parts.iter().map(|p| SaveDtype::F32.size_of_layout(&p.layout())).max().unwrap();
    let out = tempfile::tempdir().unwrap();
    std::fs::write("/proc/self/clear_refs", "5").expect("reset VmHWM");
    let base = status_bytes("VmRSS:");
    save_model(out.path(), &parts, SaveDtype::Bf16, 24 << 20).unwrap();
    println!("SAVING {base} {} {largest}", status_bytes("VmHWM:"));
}

#[test]
fn loading_peaks_below_the_f32_model_plus_one_shard() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write_tiny(dir, 0).unwrap();
    // The mid-size bench model with 2 LLM layers and 4 vision blocks: 80 MB in bf16, 4 shards.
    let mut cfg = mid_config_json();
    cfg["text_config"]["num_hidden_layers"] = 2.into();
    cfg["vision_config"]["depth"] = 4.into();
    cfg["vision_config"]["fullatt_block_indexes"] = serde_json::json!([1, 3]);
    let text = cfg.to_string();
    std::fs::write(dir.join("config.json"), &text).unwrap();
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    let qcfg = QwenVlConfig::from_json(&text, &dir.join("config.json")).unwrap();
    let shards = save_sharded(dir, &random_weights(&qcfg, 1), SaveDtype::Bf16, 24 << 20).unwrap();
    assert!(shards.len() >= 3, "{} shards", shards.len());
    let largest = shards.iter().map(|p| std::fs::metadata(p).unwrap().len()).max().unwrap();
    let f32_model = qcfg.parameter_count() * 4;

    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child_load", "--include-ignored", "--nocapture", "--test-threads", "1"])
        .env(CHILD_DIR, dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "child failed: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let figures = |tag: &str| -> Vec<u64> {
        let f = stdout.split(tag).nth(1).unwrap_or_else(|| panic!("no {tag}figures from the child: {stdout}"));
        f.split_whitespace().take(4).map_while(|x| x.parse().ok()).collect()
    };
    let v = figures("MEMORY ");
    let (base, peak, params, checked) = (v[0], v[1], v[2], v[3]);
    // Loading checks the tensors and reads none of them: that waits for a parameter's first use
    // (here `materialize`, which reads them all).
    let at_load = checked.saturating_sub(base);
    assert!(at_load < f32_model / 20, "loading alone grew RSS by {at_load} B, for a {f32_model} B model");
    assert_eq!(params, qcfg.parameter_count());
    let grew = peak.saturating_sub(base);
    let mb = |b: u64| b as f64 / (1 << 20) as f64;
    eprintln!(
        "loading {} shards ({:.1} MB bf16 in all, largest {:.1} MB): peak RSS +{:.1} MB; f32 model {:.1} MB + one shard = {:.1} MB",
        shards.len(),
        mb(f32_model / 2),
        mb(largest),
        mb(grew),
        mb(f32_model),
        mb(f32_model + largest)
    );
    assert!(grew <= f32_model + largest, "peak RSS grew by {grew} B, above the f32 model ({f32_model} B) + one shard");
    // The f32 weights themselves are resident: the measurement sees the load.
    assert!(grew >= f32_model * 9 / 10, "peak RSS grew by only {grew} B for a {f32_model} B model");

    // Saving: one part's values read back and transposed (a decoder layer here, 44 MB in f32),
    // where exporting the whole model first held its f32 copy (this model's 160 MB) and more.
    let v = figures("SAVING ");
    let (base, peak, part) = (v[0], v[1], v[2]);
    let grew = peak.saturating_sub(base);
    eprintln!("saving: peak RSS +{:.1} MB; largest part {:.1} MB in f32", mb(grew), mb(part));
    assert!(
        grew <= 2 * part + (16 << 20),
        "saving grew RSS by {grew} B, above two copies of its largest part ({part} B)"
    );
    assert!(2 * part + (16 << 20) < f32_model, "the bound is below the model's f32 copy");
}
