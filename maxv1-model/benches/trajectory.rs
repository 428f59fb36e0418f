//! One trajectory by next waypoint prediction (prefill + 10 cached decode steps, the head on
//! each) against the text baseline (the same prefill + 60 greedy tokens through the LM head),
//! on the same random model: the `tiny` preset and a mid-size config. CPU, flex, f32.
//!
//! `cargo bench -p maxv1-model --bench trajectory` (with `MAXV1_BLAS=libopenblas.so.0`, the
//! prefill's products go through that library: `maxv1_model::blas`)

use burn::tensor::Device;
use criterion::{Criterion, criterion_group, criterion_main};
use maxv1_model::planner::{Answer, MaxV1, Mode, Processor};

const PROMPT: &str = "You are given a description of the current scene: Synthetic cruise. You want . You are a \
responsible driver, you need to follow the rules of the road and stay safe as efficiently as possible.";

fn bench(c: &mut Criterion) {
    maxv1_model::blas::from_env().unwrap();
    let device = Device::flex();
    for name in ["tiny", "mid"] {
        let tmp = tempfile::tempdir().unwrap();
        let img = maxv1_model::presets::bench_model(name, tmp.path()).unwrap();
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
