//! The f32 products of a 3B prefill on flex (the `gemm` crate) and, where `MAXV1_BLAS` names a
//! library, through it (`maxv1_model::blas`): throughput in multiply-adds x 2 per second.
//!
//! `MAXV1_BLAS=libopenblas.so.0 cargo bench --workspace --bench sgemm`

use burn::tensor::{Device, Tensor, TensorData};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

/// `[M, K] x [K, N]`: a square reference, the 3B vision MLP over 1,856 patches, its decoder MLP
/// over a 510-token prompt; then the backward's product for the input of that MLP's `down_proj`
/// (`g [510, 2048]` times the transpose of the stored `[11008, 2048]` weight, a strided view),
/// which every training step with a frozen or trained weight runs once per forward product; and
/// the mid preset's decoder MLP over a packed micro-batch of 4 x 275 tokens, forward and the
/// weight's gradient (`x^T g`, the stored `[1100, 1024]` input transposed).
const SHAPES: [(&str, [usize; 3], Layout); 6] = [
    ("square_2048", [2048, 2048, 2048], Layout::Plain),
    ("vision_mlp", [1856, 1280, 3420], Layout::Plain),
    ("decoder_mlp", [510, 2048, 11008], Layout::Plain),
    ("decoder_mlp_input_gradient", [510, 2048, 11008], Layout::TransposedWeight),
    ("mid_decoder_mlp", [1100, 1024, 2816], Layout::Plain),
    ("mid_decoder_mlp_weight_gradient", [1024, 1100, 2816], Layout::TransposedInput),
];

/// How the operands are stored.
#[derive(Clone, Copy)]
enum Layout {
    Plain,
    /// The right operand stored `[N, K]`, as the backward meets a `[K, N]` weight.
    TransposedWeight,
    /// The left operand stored `[K', M]`: the layer input `[L, d]` in the weight's gradient.
    TransposedInput,
}

fn filled(rows: usize, cols: usize) -> Tensor<2> {
    let v: Vec<f32> = (0..rows * cols).map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5).collect();
    Tensor::from_data(TensorData::new(v, [rows, cols]), &Device::flex())
}

fn bench(c: &mut Criterion) {
    let blas = maxv1_model::blas::from_env().unwrap();
    let mut g = c.benchmark_group("sgemm");
    g.sample_size(10);
    for (name, [m, k, n], layout) in SHAPES {
        let (x, w) = match layout {
            Layout::Plain => (filled(m, k), filled(k, n)),
            Layout::TransposedWeight => (filled(m, k), filled(n, k).transpose()),
            Layout::TransposedInput => (filled(k, m).transpose(), filled(k, n)),
        };
        g.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        g.bench_function(format!("{name}_flex"), |b| b.iter(|| x.clone().matmul(w.clone()).into_data()));
        if let Some(blas) = blas {
            g.bench_function(format!("{name}_blas"), |b| {
                b.iter(|| blas.matmul(x.clone(), w.clone(), None).unwrap().into_data())
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
