//! Loading a sharded bf16 checkpoint to f32 (`Backbone::load`: decode, transpose the linear
//! layers, build the tensors), as the hub's checkpoints are stored: the mid-size bench model
//! (vision 8 x 512, LLM 8 x 1024, 118 M parameters) in 64 MB shards. Before each load the
//! files are read once, so the figure is the loader's work on files in the page cache, not the
//! disk's. CPU, flex.
//!
//! `cargo bench -p maxv1-model --bench loading`

use burn::tensor::Device;
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use maxv1_model::backbone::Backbone;
use maxv1_model::config::QwenVlConfig;
use maxv1_model::export::{SaveDtype, random_weights, save_sharded};
use maxv1_model::presets::{mid_config_json, write_tiny};

fn bench(c: &mut Criterion) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write_tiny(dir, 0).unwrap();
    let text = mid_config_json().to_string();
    std::fs::write(dir.join("config.json"), &text).unwrap();
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    let cfg = QwenVlConfig::from_json(&text, &dir.join("config.json")).unwrap();
    let shards = save_sharded(dir, &random_weights(&cfg, 1), SaveDtype::Bf16, 64 << 20).unwrap();
    let bytes: u64 = shards.iter().map(|p| std::fs::metadata(p).unwrap().len()).sum();
    eprintln!("{} parameters, {} shards, {:.0} MB bf16", cfg.parameter_count(), shards.len(), bytes as f64 / 1e6);
    let device = Device::flex();
    let mut g = c.benchmark_group("loading_mid_bf16");
    g.sample_size(10);
    let warm = || {
        for s in &shards {
            std::hint::black_box(std::fs::read(s).unwrap());
        }
    };
    g.bench_function("backbone_load_to_f32", |b| {
        b.iter_batched(warm, |()| Backbone::load(dir, &device).unwrap(), BatchSize::PerIteration)
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
