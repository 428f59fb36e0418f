//! One layer's attention at the 3B's sizes on flex, f32: the blocks that training runs (the
//! same tensors on flex with autodiff, nothing requiring a gradient) against inference's path,
//! Burn's fused `attention` op (flex's kernel: online softmax over tiles of 64 keys; for short
//! segments one product per segment and head).
//!
//! `cargo bench --workspace --bench attention`

use burn::tensor::{Device, Tensor, TensorData};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use maxv1_model::attention::{causal_attention, segment_attention};

/// A layer's queries, keys and values `[heads, N, head_dim]` and its segments (`None`: causal).
struct Case {
    name: &'static str,
    dims: [usize; 3],
    segments: Option<Vec<usize>>,
}

/// A full-attention vision block at 1596x896 (7,296 patches) and at 812x448 (1,856), a windowed
/// one at 1596x896 (the 64 x 114 patch grid in 112 px windows of 8 x 8 patches, the right edge
/// windows 8 x 2), the decoder's causal prefill of the 1596x896 prompt (1,870 tokens).
fn cases() -> Vec<Case> {
    let full = |n: usize| Some(vec![0, n]);
    vec![
        Case { name: "vision_full_1596x896", dims: [16, 7296, 80], segments: full(7296) },
        Case { name: "vision_full_812x448", dims: [16, 1856, 80], segments: full(1856) },
        Case { name: "vision_window_1596x896", dims: [16, 7296, 80], segments: Some(window_bounds(64, 114, 8)) },
        Case { name: "decoder_causal_1870", dims: [16, 1870, 128], segments: None },
    ]
}

/// Boundaries of `side`-patch square windows over a `rows x cols` patch grid, window by window
/// (each window's patches consecutive, as the vision tower orders them).
fn window_bounds(rows: usize, cols: usize, side: usize) -> Vec<usize> {
    let mut cu = vec![0];
    for r in (0..rows).step_by(side) {
        for c in (0..cols).step_by(side) {
            cu.push(cu.last().unwrap() + side.min(rows - r) * side.min(cols - c));
        }
    }
    cu
}

fn filled(dims: [usize; 3], seed: usize, device: &Device) -> Tensor<3> {
    let n = dims.iter().product::<usize>();
    let v: Vec<f32> = (0..n).map(|i| (((i + seed) * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    Tensor::from_data(TensorData::new(v, dims), device)
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("attention");
    g.sample_size(10);
    for case in cases() {
        let [h, n, d] = case.dims;
        let scale = 1.0 / (d as f64).sqrt();
        let pairs: usize = match &case.segments {
            Some(cu) => cu.windows(2).map(|w| (w[1] - w[0]).pow(2)).sum(),
            None => n * (n + 1) / 2,
        };
        g.throughput(Throughput::Elements((4 * h * pairs * d) as u64));
        for (path, device) in [("blocked", Device::flex().autodiff()), ("fused", Device::flex())] {
            let [q, k, v] = [1, 2, 3].map(|s| filled(case.dims, s, &device));
            g.bench_function(format!("{}_{path}", case.name), |b| {
                b.iter(|| {
                    let o = match &case.segments {
                        Some(cu) => segment_attention(q.clone(), k.clone(), v.clone(), cu, scale),
                        None => causal_attention(q.clone(), k.clone(), v.clone(), 0, scale),
                    };
                    o.into_data()
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
