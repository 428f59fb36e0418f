//! One trajectory by next waypoint prediction (prefill + 10 cached decode steps, the head on
//! each) against the text baseline (the same prefill + 60 greedy tokens through the LM head),
//! on the same random model: the `tiny` preset and a mid-size config. CPU, flex, f32.
//!
//! `cargo bench -p maxv1-model --bench trajectory`

use std::path::Path;

use burn::tensor::Device;
use criterion::{Criterion, criterion_group, criterion_main};
use maxv1_model::export::{SaveDtype, random_weights, save_safetensors};
use maxv1_model::planner::{Answer, MaxV1, Mode, Processor};

const PROMPT: &str = "You are given a description of the current scene: Synthetic cruise. You want . You are a \
responsible driver, you need to follow the rules of the road and stay safe as efficiently as possible.";

/// The tiny preset with its architecture widened to a mid-size model (vision depth 8 width 512,
/// LLM 8 layers width 1024), random weights.
fn mid_size(dir: &Path) {
    maxv1_model::presets::write_tiny(dir, 0).unwrap();
    let mut cfg = maxv1_model::presets::tiny_config_json();
    let t = &mut cfg["text_config"];
    t["hidden_size"] = 1024.into();
    t["intermediate_size"] = 2816.into();
    t["num_hidden_layers"] = 8.into();
    t["num_attention_heads"] = 16.into();
    t["num_key_value_heads"] = 2.into();
    t["rope_parameters"]["mrope_section"] = serde_json::json!([8, 12, 12]);
    let v = &mut cfg["vision_config"];
    v["depth"] = 8.into();
    v["hidden_size"] = 512.into();
    v["num_heads"] = 8.into();
    v["intermediate_size"] = 1368.into();
    v["out_hidden_size"] = 1024.into();
    v["fullatt_block_indexes"] = serde_json::json!([3, 7]);
    let text = serde_json::to_string_pretty(&cfg).unwrap();
    std::fs::write(dir.join("config.json"), &text).unwrap();
    let parsed = maxv1_model::config::QwenVlConfig::from_json(&text, &dir.join("config.json")).unwrap();
    save_safetensors(&dir.join("model.safetensors"), &random_weights(&parsed, 0), SaveDtype::F32).unwrap();
    std::fs::write(dir.join("preprocessor_config.json"), r#"{"min_pixels": 3136, "max_pixels": 112896}"#).unwrap();
}

fn bench(c: &mut Criterion) {
    let device = Device::flex();
    let img =
        image::RgbImage::from_fn(448, 252, |x, y| image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 7) as u8]));
    for name in ["tiny", "mid"] {
        let tmp = tempfile::tempdir().unwrap();
        if name == "tiny" {
            maxv1_model::presets::write_tiny(tmp.path(), 0).unwrap();
        } else {
            mid_size(tmp.path());
        }
        let proc = Processor::from_dir(tmp.path(), Mode::Regression, false).unwrap();
        let model = MaxV1::load(tmp.path(), &proc, 0, &device).unwrap();
        let s = proc.encode(&img, PROMPT, Answer::None).unwrap();
        eprintln!("{name}: {} prompt tokens, image grid {:?}", s.prompt_len, s.pixels.grid_thw);
        let mut g = c.benchmark_group(format!("trajectory_{name}"));
        g.sample_size(10);
        g.bench_function("regression_prefill_plus_10_waypoints", |b| b.iter(|| model.decode_waypoints(&s).unwrap()));
        // No stop token: exactly 60 generated tokens, the length of a short text answer.
        g.bench_function("text_prefill_plus_60_tokens", |b| b.iter(|| model.generate_text(&s, 60, &[]).unwrap()));
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
