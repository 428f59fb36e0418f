//! RMSNorm, SwiGLU's gate, attention's scaled, causally masked softmax and the rotary embedding
//! as one pass over the rows each, forward and backward, on flex in f32; and gathers that take
//! no slice twice ([`gather`]) and slices ([`narrow`]) whose gradients are parallel copies.
//!
//! Burn 0.22 composes them from element-wise tensor operations: RMSNorm from six (`powi`,
//! `mean_dim`, `add_scalar`, `sqrt`, `div`, `mul`), `silu(a) * b` from three, and under autodiff
//! the softmax from five more (`ActivationOps::softmax`'s default in burn-backend, which
//! burn-autodiff does not override) behind the scale and the mask. Each is a node of the graph
//! with its own pass over memory forward and again backward, and burn-flex runs element-wise
//! passes on the calling thread below 4 Mi elements (`simd/portable.rs`, `PARALLEL_THRESHOLD`):
//! at the mid preset's size every one of them, so a training step spent about two fifths of its
//! time on one core (`perf record` of `benches/train_step.rs`). Here each is one kernel over
//! blocks of rows on rayon's workers and, under autodiff, one node whose backward is one more such
//! pass (the gradients as in the module docs of each kernel).
//!
//! The blocks are fixed by the shape, not the thread count, and a weight's gradient sums the
//! blocks' partial sums in block order, so the values do not depend on the machine (nor on
//! whether the CPU has AVX2: the `widened!` loops give the same bits). They differ from the composed
//! operations by float summation order and the exponential's last bit ([`exp`]) only; where the
//! fused kernels do not apply (another backend, bf16, Burn's own gradient checkpointing) the
//! composed operations run, and the tests check the two against each other, values and gradients.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::activation::{sigmoid, softmax as composed_softmax};
use burn::tensor::{BackendPrimitive, DType, Device, Float, FloatDType, Tensor, TensorData};
use rayon::prelude::*;

use crate::device::flex_kernels;

/// `fn name(args) body`, compiled twice: as written (the default target has SSE2 only) and for
/// AVX2, which it runs where the CPU has it. For element-wise loops (the kernels here, the
/// trainer's AdamW update): Rust never contracts `a * b + c` into an FMA, and a vector lane
/// rounds as the scalar operation does, so both give the same bits, eight lanes at a time
/// instead of four. The arguments are taken by value or reference as written.
#[macro_export]
macro_rules! widened {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn each($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn avx2($($arg: $ty),*) {
                each($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has just been found to have AVX2.
                return unsafe { avx2($($arg),*) };
            }
            each($($arg),*)
        }
    };
}

mod exp;

type Graph = Autodiff<Flex>;

/// A tensor of flex's autodiff graph.
pub(crate) type GraphTensor = <Float as BackendPrimitive<Graph>>::Primitive;

/// Elements one task of rayon's takes: whole rows of about 64 KiB.
const TASK_ELEMENTS: usize = 1 << 14;

/// Rows of `n` values per task (at least one).
fn task_rows(n: usize) -> usize {
    (TASK_ELEMENTS / n.max(1)).max(1)
}

/// `len` values computed on rayon's workers by `fill`, one chunk of `chunk` values per item of
/// `inputs` (as many items as chunks), each chunk cleared in its own task just before `fill`
/// writes it: the output is never cleared as a whole on the calling thread, as `vec![0.0; len]`
/// is wherever the allocator hands back memory it had before.
fn par_output<I>(len: usize, chunk: usize, inputs: I, fill: impl Fn(&mut [f32], I::Item) + Sync + Send) -> Vec<f32>
where
    I: IndexedParallelIterator,
{
    par_output_map(len, chunk, inputs, fill).0
}

/// [`par_output`] whose tasks each return a value too (a weight gradient's partial sum), in
/// chunk order.
fn par_output_map<I, R>(
    len: usize,
    chunk: usize,
    inputs: I,
    fill: impl Fn(&mut [f32], I::Item) -> R + Sync + Send,
) -> (Vec<f32>, Vec<R>)
where
    I: IndexedParallelIterator,
    R: Send,
{
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let partial = out.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk.max(1))
        .zip_eq(inputs)
        .map(|(o, item)| fill(cleared(o), item));
    let partial = partial.collect();
    // SAFETY: `zip_eq` ran `fill` over every chunk of the `len` values, each cleared first.
    unsafe { out.set_len(len) };
    (out, partial)
}

/// Two outputs of `len` values, as [`par_output`] makes one: chunk `i` of each is cleared and
/// handed to `fill` with the `i`-th item of `inputs`.
fn par_output_pair<I>(
    len: usize,
    chunk: usize,
    inputs: I,
    fill: impl Fn(&mut [f32], &mut [f32], I::Item) + Sync + Send,
) -> (Vec<f32>, Vec<f32>)
where
    I: IndexedParallelIterator,
{
    let (mut a, mut b): (Vec<f32>, Vec<f32>) = (Vec::with_capacity(len), Vec::with_capacity(len));
    let chunk = chunk.max(1);
    let (ca, cb) =
        (a.spare_capacity_mut()[..len].par_chunks_mut(chunk), b.spare_capacity_mut()[..len].par_chunks_mut(chunk));
    ca.zip_eq(cb).zip_eq(inputs).for_each(|((a, b), item)| fill(cleared(a), cleared(b), item));
    // SAFETY: as in `par_output_map`, every chunk of both was cleared and handed to `fill`.
    unsafe {
        a.set_len(len);
        b.set_len(len);
    }
    (a, b)
}

/// `o` cleared to zeros, as initialised values.
fn cleared(o: &mut [std::mem::MaybeUninit<f32>]) -> &mut [f32] {
    o.iter_mut().for_each(|v| {
        v.write(0.0);
    });
    // SAFETY: every value of `o` was written just above, and `f32` has no invalid values.
    unsafe { &mut *(o as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) }
}

/// Where an operation runs: flex's buffers directly (without autodiff or as one node of its
/// graph), or as Burn's composed operations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Path {
    Plain,
    Graph,
    Composed,
}

/// The path for operands of these dtypes on these devices: the fused kernels for f32 on flex,
/// all with autodiff or all without.
fn path(operands: &[(DType, Device)]) -> Path {
    let autodiff = operands[0].1.is_autodiff();
    let fits = |(dtype, device): &(DType, Device)| {
        *dtype == DType::F32 && flex_kernels(device) && device.is_autodiff() == autodiff
    };
    match (operands.iter().all(fits), autodiff) {
        (false, _) => Path::Composed,
        (true, false) => Path::Plain,
        (true, true) => Path::Graph,
    }
}

fn operand<const D: usize>(t: &Tensor<D>) -> (DType, Device) {
    (t.dtype(), t.device())
}

/// The contiguous f32 values of a flex tensor (a copy only where it is a strided view).
fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.as_slice::<f32>().is_some() { t } else { t.to_contiguous() }
}

fn values(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("a contiguous f32 flex tensor (`contiguous`)")
}

/// `values` as a flex tensor shaped as `like`.
fn shaped_as(values: Vec<f32>, like: &FlexTensor) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, like.layout().shape().clone()))
}

fn plain<const D: usize>(t: Tensor<D>) -> FlexTensor {
    contiguous(t.try_into_primitive::<Flex>().expect("a flex tensor without autodiff (`path`)"))
}

pub(crate) fn graph<const D: usize>(t: Tensor<D>) -> GraphTensor {
    t.try_into_primitive::<Graph>().expect("a flex tensor under autodiff without Burn's checkpointing (`path`)")
}

/// `forward` of the operands' values (each as `input` gives it: [`contiguous`] for the row
/// kernels, as it is for the products of `product`) as one node of the graph whose backward is
/// `kernel`'s, with the state `keep` makes of the operands, whether each is tracked, and the
/// output.
pub(crate) fn node<const N: usize, K: Backward<Flex, N>>(
    kernel: K,
    operands: [GraphTensor; N],
    input: fn(FlexTensor) -> FlexTensor,
    forward: impl FnOnce(&[FlexTensor; N]) -> FlexTensor,
    keep: impl FnOnce([FlexTensor; N], [bool; N], &FlexTensor) -> K::State,
) -> GraphTensor {
    let nodes = operands.each_ref().map(|t| t.node());
    let tracked = operands.each_ref().map(|t| t.is_tracked());
    let inputs = operands.map(|t| input(t.into_primitive()));
    let out = forward(&inputs);
    match kernel.prepare::<NoCheckpointing>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let state = keep(inputs, tracked, &out);
            prep.finish(state, out)
        }
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

// ---------------------------------------------------------------------------------------------
// RMSNorm
// ---------------------------------------------------------------------------------------------

/// RMSNorm over the last axis, `w * x / sqrt(mean(x^2) + eps)`, normalised in f32 whatever the
/// model's precision and scaled in it (as transformers' `Qwen2RMSNorm`; a bf16 mean of squares
/// over thousands of channels loses the small ones).
///
/// Fused, per row of `n` values with `d = sqrt(mean(x^2) + eps)` (the sum of squares in f64):
/// `y = x / d * w`; backward, with `u = g * w`, `dx = u / d - x sum(u x) / (n d^3)` and
/// `dw = sum over rows of g x / d`.
pub(crate) fn rms_norm<const D: usize>(x: Tensor<D>, w: Tensor<1>, eps: f64) -> Tensor<D> {
    // Rows of the weight's length, at least one value each; anything else is Burn's to refuse.
    let rows_fit = x.dims()[D - 1] == w.dims()[0] && w.dims()[0] > 0;
    match if rows_fit { path(&[operand(&x), operand(&w)]) } else { Path::Composed } {
        Path::Composed => composed_rms_norm(x, w, eps),
        Path::Plain => {
            let (x, w) = (plain(x), plain(w));
            Tensor::from_primitive::<Flex>(shaped_as(rms_forward(values(&x), values(&w), eps as f32), &x))
        }
        Path::Graph => {
            let eps = eps as f32;
            let forward = |[x, w]: &[FlexTensor; 2]| shaped_as(rms_forward(values(x), values(w), eps), x);
            let keep = |[x, w]: [FlexTensor; 2], [_, w_tracked]: [bool; 2], _: &FlexTensor| (x, w, w_tracked);
            Tensor::from_primitive::<Graph>(node(
                RmsNormBackward { eps },
                [graph(x), graph(w)],
                contiguous,
                forward,
                keep,
            ))
        }
    }
}

fn composed_rms_norm<const D: usize>(x: Tensor<D>, w: Tensor<1>, eps: f64) -> Tensor<D> {
    let dtype = x.dtype();
    let x = if dtype == DType::F32 { x } else { x.cast(FloatDType::F32) };
    let rms = (x.clone().powi_scalar(2).mean_dim(D - 1).add_scalar(eps)).sqrt();
    let x = x.div(rms);
    let x = if dtype == DType::F32 { x } else { x.cast(FloatDType::from(dtype)) };
    x.mul(w.unsqueeze())
}

/// `sqrt(mean(x^2) + eps)` of one row.
fn rms(x: &[f32], eps: f32) -> f32 {
    let squares: f64 = x.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
    ((squares / x.len() as f64) as f32 + eps).sqrt()
}

fn rms_forward(x: &[f32], w: &[f32], eps: f32) -> Vec<f32> {
    let n = w.len();
    let chunk = task_rows(n) * n;
    par_output(x.len(), chunk, x.par_chunks(chunk), |out, x| {
        for (o, x) in out.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
            let d = rms(x, eps);
            for ((o, &x), &w) in o.iter_mut().zip(x).zip(w) {
                *o = x / d * w;
            }
        }
    })
}

/// `dx`, and `dw` where `want_w`, of [`rms_norm`] (its docs).
fn rms_backward(x: &[f32], w: &[f32], g: &[f32], eps: f32, want_w: bool) -> (Vec<f32>, Option<Vec<f32>>) {
    let n = w.len();
    let chunk = task_rows(n) * n;
    let inputs = x.par_chunks(chunk).zip(g.par_chunks(chunk));
    let (dx, partial) = par_output_map(x.len(), chunk, inputs, |dx, (x, g)| {
        let mut dw = if want_w { vec![0.0f32; n] } else { Vec::new() };
        for ((dx, x), g) in dx.chunks_exact_mut(n).zip(x.chunks_exact(n)).zip(g.chunks_exact(n)) {
            let d = rms(x, eps);
            let dot: f64 = x.iter().zip(g).zip(w).map(|((&x, &g), &w)| f64::from(g * w) * f64::from(x)).sum();
            let c = (dot / (n as f64 * f64::from(d).powi(3))) as f32;
            for (((dx, &x), &g), &w) in dx.iter_mut().zip(x).zip(g).zip(w) {
                *dx = g * w / d - x * c;
            }
            for ((dw, &x), &g) in dw.iter_mut().zip(x).zip(g) {
                *dw += g * x / d;
            }
        }
        dw
    });
    let dw = want_w.then(|| {
        partial.iter().fold(vec![0.0f32; n], |mut sum, p| {
            sum.iter_mut().zip(p).for_each(|(s, p)| *s += p);
            sum
        })
    });
    (dx, dw)
}

#[derive(Debug)]
struct RmsNormBackward {
    eps: f32,
}

impl Backward<Flex, 2> for RmsNormBackward {
    /// `x`, `w`, and whether `w` wants its gradient.
    type State = (FlexTensor, FlexTensor, bool);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = contiguous(grads.consume::<Flex>(&ops.node));
        let [x_node, w_node] = ops.parents;
        let (x, w, want_w) = ops.state;
        let (dx, dw) = rms_backward(values(&x), values(&w), values(&g), self.eps, want_w);
        if let Some(node) = x_node {
            grads.register::<Flex>(node.id, shaped_as(dx, &x));
        }
        if let (Some(node), Some(dw)) = (w_node, dw) {
            grads.register::<Flex>(node.id, shaped_as(dw, &w));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// SwiGLU
// ---------------------------------------------------------------------------------------------

/// `silu(a) * b`, the gate of the SwiGLU MLP, element by element.
///
/// Fused, with `s = sigmoid(a)` (in the form burn-flex computes it): `y = a s b`; backward
/// `da = g b s (1 + a (1 - s))`, `db = g a s`.
pub(crate) fn swiglu<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    let p = if a.dims() == b.dims() { path(&[operand(&a), operand(&b)]) } else { Path::Composed };
    match p {
        Path::Composed => composed_swiglu(a, b),
        Path::Plain => {
            let (a, b) = (plain(a), plain(b));
            Tensor::from_primitive::<Flex>(shaped_as(swiglu_forward(values(&a), values(&b)), &a))
        }
        Path::Graph => {
            let forward = |[a, b]: &[FlexTensor; 2]| shaped_as(swiglu_forward(values(a), values(b)), a);
            let keep = |[a, b]: [FlexTensor; 2], _: [bool; 2], _: &FlexTensor| (a, b);
            Tensor::from_primitive::<Graph>(node(SwigluBackward, [graph(a), graph(b)], contiguous, forward, keep))
        }
    }
}

fn composed_swiglu<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    a.clone().mul(sigmoid(a)).mul(b)
}

/// burn-flex's sigmoid (`ops/activation.rs`), exact at both ends: `1 / (1 + e^-x)` for
/// `x >= 0`, `e^x / (1 + e^x)` below, as one expression without a branch so its loops vectorise.
#[inline(always)]
fn sigmoid_f32(x: f32) -> f32 {
    let e = exp::exp(-x.abs());
    let numerator = if x >= 0.0 { 1.0 } else { e };
    numerator / (1.0 + e)
}

fn swiglu_forward(a: &[f32], b: &[f32]) -> Vec<f32> {
    let inputs = a.par_chunks(TASK_ELEMENTS).zip(b.par_chunks(TASK_ELEMENTS));
    par_output(a.len(), TASK_ELEMENTS, inputs, |out, (a, b)| swiglu_values(out, a, b))
}

widened! {
    fn swiglu_values(out: &mut [f32], a: &[f32], b: &[f32]) {
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o = a * sigmoid_f32(a) * b;
        }
    }
}

fn swiglu_backward(a: &[f32], b: &[f32], g: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let inputs = a.par_chunks(TASK_ELEMENTS).zip(b.par_chunks(TASK_ELEMENTS)).zip(g.par_chunks(TASK_ELEMENTS));
    par_output_pair(a.len(), TASK_ELEMENTS, inputs, |da, db, ((a, b), g)| swiglu_gradients(da, db, a, b, g))
}

widened! {
    fn swiglu_gradients(da: &mut [f32], db: &mut [f32], a: &[f32], b: &[f32], g: &[f32]) {
        for ((((da, db), &a), &b), &g) in da.iter_mut().zip(db.iter_mut()).zip(a).zip(b).zip(g) {
            let s = sigmoid_f32(a);
            *da = g * b * s * (1.0 + a * (1.0 - s));
            *db = g * a * s;
        }
    }
}

#[derive(Debug)]
struct SwigluBackward;

impl Backward<Flex, 2> for SwigluBackward {
    /// `a` and `b`.
    type State = (FlexTensor, FlexTensor);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = contiguous(grads.consume::<Flex>(&ops.node));
        let [a_node, b_node] = ops.parents;
        let (a, b) = ops.state;
        let (da, db) = swiglu_backward(values(&a), values(&b), values(&g));
        if let Some(node) = a_node {
            grads.register::<Flex>(node.id, shaped_as(da, &a));
        }
        if let Some(node) = b_node {
            grads.register::<Flex>(node.id, shaped_as(db, &b));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Attention's softmax
// ---------------------------------------------------------------------------------------------

/// Which keys a row of scores `[.., queries, keys]` sees: all, or with `Causal(first)` query `i`
/// keys `0..=first + i` (the rest masked to `-inf`, weight 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Keys {
    All,
    Causal(usize),
}

/// `softmax(scores * scale)` over the last axis with the keys `keys` masks removed.
///
/// Fused, per row: `y = softmax(s * scale)` over the keys it sees, 0 elsewhere; backward
/// `ds = scale * y * (g - sum(g y))`, which is 0 at the masked keys.
pub(crate) fn masked_softmax(scores: Tensor<4>, scale: f64, keys: Keys) -> Tensor<4> {
    let [.., queries, n] = scores.dims();
    let scale32 = scale as f32;
    match if n > 0 && queries > 0 { path(&[operand(&scores)]) } else { Path::Composed } {
        Path::Composed => composed_masked_softmax(scores, scale, keys),
        Path::Plain => {
            let s = plain(scores);
            Tensor::from_primitive::<Flex>(shaped_as(softmax_forward(values(&s), queries, n, scale32, keys), &s))
        }
        Path::Graph => {
            let forward = |[s]: &[FlexTensor; 1]| shaped_as(softmax_forward(values(s), queries, n, scale32, keys), s);
            let keep = |_: [FlexTensor; 1], _: [bool; 1], out: &FlexTensor| out.clone();
            let kernel = SoftmaxBackward { scale: scale32, queries };
            Tensor::from_primitive::<Graph>(node(kernel, [graph(scores)], contiguous, forward, keep))
        }
    }
}

fn composed_masked_softmax(scores: Tensor<4>, scale: f64, keys: Keys) -> Tensor<4> {
    let [.., queries, n] = scores.dims();
    let scores = scores.mul_scalar(scale);
    let scores = match keys {
        Keys::All => scores,
        Keys::Causal(first) => {
            let mask = causal_mask(queries, n, first, &scores.device());
            scores + mask.unsqueeze_dims(&[0, 1])
        }
    };
    composed_softmax(scores, 3)
}

/// `[queries, n]`: 0 where query `i` sees key `j <= first + i`, `-inf` elsewhere.
fn causal_mask(queries: usize, n: usize, first: usize, device: &Device) -> Tensor<2> {
    let m: Vec<f32> = (0..queries * n).map(|j| if j % n <= first + j / n { 0.0 } else { f32::NEG_INFINITY }).collect();
    Tensor::from_data(TensorData::new(m, [queries, n]), device)
}

/// Keys row `row` of `[.., queries, n]` scores sees.
fn seen(keys: Keys, row: usize, queries: usize, n: usize) -> usize {
    match keys {
        Keys::All => n,
        Keys::Causal(first) => (first + row % queries + 1).min(n),
    }
}

fn softmax_forward(s: &[f32], queries: usize, n: usize, scale: f32, keys: Keys) -> Vec<f32> {
    let rows = task_rows(n);
    par_output(s.len(), rows * n, s.par_chunks(rows * n).enumerate(), |out, (task, s)| {
        for (r, (y, s)) in out.chunks_exact_mut(n).zip(s.chunks_exact(n)).enumerate() {
            let seen = seen(keys, task * rows + r, queries, n);
            let (y, s) = (&mut y[..seen], &s[..seen]);
            let max = s.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v * scale));
            for (y, &s) in y.iter_mut().zip(s) {
                *y = s * scale - max;
            }
            exp::exp_in_place(y);
            let mut sum = 0.0f32;
            for &y in y.iter() {
                sum += y;
            }
            y.iter_mut().for_each(|y| *y /= sum);
        }
    })
}

fn softmax_backward(y: &[f32], g: &[f32], n: usize, scale: f32) -> Vec<f32> {
    let chunk = task_rows(n) * n;
    par_output(y.len(), chunk, y.par_chunks(chunk).zip(g.par_chunks(chunk)), |ds, (y, g)| {
        for ((ds, y), g) in ds.chunks_exact_mut(n).zip(y.chunks_exact(n)).zip(g.chunks_exact(n)) {
            let dot = y.iter().zip(g).map(|(&y, &g)| f64::from(y) * f64::from(g)).sum::<f64>() as f32;
            for ((ds, &y), &g) in ds.iter_mut().zip(y).zip(g) {
                *ds = scale * y * (g - dot);
            }
        }
    })
}

#[derive(Debug)]
struct SoftmaxBackward {
    scale: f32,
    queries: usize,
}

impl Backward<Flex, 1> for SoftmaxBackward {
    /// The output `y`.
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = contiguous(grads.consume::<Flex>(&ops.node));
        let [s_node] = ops.parents;
        let y = ops.state;
        let n = y.layout().shape().last().copied().unwrap_or(1);
        debug_assert!(y.layout().shape().num_elements() % (self.queries * n).max(1) == 0);
        if let Some(node) = s_node {
            grads.register::<Flex>(node.id, shaped_as(softmax_backward(values(&y), values(&g), n, self.scale), &y));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Gathers without repeats
// ---------------------------------------------------------------------------------------------

/// `t.select(dim, index)` for an `index` that names no slice twice: the vision tower's window
/// order and its inverse, the attention's segments grouped by length and back, the prompt's
/// embeddings with the image's rows put in.
///
/// Fused, forward and backward are each one parallel copy of whole slices: as no slice is taken
/// twice, the gradient of slice `index[i]` is the output gradient's slice `i` alone (the slices
/// not taken get zeros), where Burn's `select` backward clears a tensor of the input's size and
/// adds into it slice by slice on the calling thread (`select_add`). An index with repeats, or
/// one past the axis, is Burn's `select` (which refuses the latter).
pub(crate) fn gather<const D: usize>(t: Tensor<D>, dim: usize, index: &[usize]) -> Tensor<D> {
    let size = t.dims()[dim];
    let distinct = {
        let mut taken = vec![false; size];
        index.iter().all(|&i| i < size && !std::mem::replace(&mut taken[i], true))
    };
    let operands = [operand(&t)];
    let sources: Vec<Option<usize>> = index.iter().map(|&i| Some(i)).collect();
    match if distinct && !index.is_empty() { path(&operands) } else { Path::Composed } {
        Path::Composed => {
            let device = t.device();
            let index: Vec<i64> = index.iter().map(|&i| i as i64).collect();
            let n = index.len();
            t.select(dim, Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(index, [n]), &device))
        }
        Path::Plain => Tensor::from_primitive::<Flex>(gathered(&plain(t), dim, &sources)),
        Path::Graph => {
            let forward = |[t]: &[FlexTensor; 1]| gathered(t, dim, &sources);
            let mut back = vec![None; size];
            for (i, &j) in index.iter().enumerate() {
                back[j] = Some(i);
            }
            let kernel = GatherBackward { dim, sources: back };
            Tensor::from_primitive::<Graph>(node(kernel, [graph(t)], contiguous, forward, |_, _, _| ()))
        }
    }
}

/// `t.narrow(dim, start, len)`, a view as Burn's; under autodiff its gradient is one parallel
/// pass that writes the output gradient into its place and zeros around it, where Burn's
/// `slice` backward clears a tensor of the input's size (flex clears and then copies it) and
/// assigns the slice into it on the calling thread. A range past the axis is Burn's to refuse.
pub(crate) fn narrow<const D: usize>(t: Tensor<D>, dim: usize, start: usize, len: usize) -> Tensor<D> {
    let size = t.dims()[dim];
    let fits = len > 0 && start.checked_add(len).is_some_and(|end| end <= size);
    match if fits { path(&[operand(&t)]) } else { Path::Composed } {
        Path::Composed | Path::Plain => t.narrow(dim, start, len),
        Path::Graph => {
            let forward = |[t]: &[FlexTensor; 1]| {
                let view = Tensor::<D>::from_primitive::<Flex>(t.clone()).narrow(dim, start, len);
                view.try_into_primitive::<Flex>().expect("a view of a flex tensor")
            };
            let sources = (0..size).map(|j| (start..start + len).contains(&j).then(|| j - start)).collect();
            let kernel = GatherBackward { dim, sources };
            Tensor::from_primitive::<Graph>(node(kernel, [graph(t)], |t| t, forward, |_, _, _| ()))
        }
    }
}

/// The contiguous tensor `t` with axis `dim` rebuilt from `sources`: slice `j` is `t`'s slice
/// `sources[j]`, or zeros for `None`; the slices copied in parallel into an uncleared output.
fn gathered(t: &FlexTensor, dim: usize, sources: &[Option<usize>]) -> FlexTensor {
    let mut dims = t.layout().shape().to_vec();
    let (size, inner) = (dims[dim], dims[dim + 1..].iter().product::<usize>());
    dims[dim] = sources.len();
    let x = values(t);
    let len = dims.iter().product::<usize>();
    let mut out: Vec<f32> = Vec::with_capacity(len);
    if inner > 0 {
        let rows = task_rows(inner);
        out.spare_capacity_mut().par_chunks_mut(rows * inner).enumerate().for_each(|(task, out)| {
            for (r, o) in out.chunks_exact_mut(inner).enumerate() {
                let row = task * rows + r;
                let (outer, j) = (row / sources.len(), row % sources.len());
                match sources[j] {
                    Some(i) => {
                        let from = (outer * size + i) * inner;
                        for (o, &x) in o.iter_mut().zip(&x[from..from + inner]) {
                            o.write(x);
                        }
                    }
                    None => o.iter_mut().for_each(|o| {
                        o.write(0.0);
                    }),
                }
            }
        });
    }
    // SAFETY: the chunks cover all `len` values, each written above.
    unsafe { out.set_len(len) };
    FlexTensor::from_data(TensorData::new(out, dims))
}

#[derive(Debug)]
struct GatherBackward {
    dim: usize,
    /// For each slice of the input, the output slice it went to.
    sources: Vec<Option<usize>>,
}

impl Backward<Flex, 1> for GatherBackward {
    type State = ();

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = contiguous(grads.consume::<Flex>(&ops.node));
        if let [Some(node)] = ops.parents {
            grads.register::<Flex>(node.id, gathered(&g, self.dim, &self.sources));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Rotary embedding
// ---------------------------------------------------------------------------------------------

/// `x * cos + rotate_half(x) * sin` over `x [L, heads, d]` with `cos`, `sin` `[L, 1, d]`, where
/// `rotate_half` is `[-x2, x1]` over the halves of the last axis (the NeoX layout of
/// transformers' `rotate_half`).
///
/// Fused, per row of `d` values with `h = d / 2`: `y_i = x_i c_i - x_{i+h} s_i` below `h` and
/// `x_i c_i + x_{i-h} s_i` from it; backward `dx_i = g_i c_i + g_{i+h} s_{i+h}` below `h` and
/// `g_i c_i - g_{i-h} s_{i-h}` from it. Each value is the two products and the one sum that
/// Burn's composed operations form (two slices, a negation, a concatenation, two products and a
/// sum, each a pass over memory forward and backward), so the two agree to the bit. `cos` and
/// `sin` are constants: where either is tracked, the composed operations run.
pub(crate) fn rotary(x: Tensor<3>, cos: &Tensor<3>, sin: &Tensor<3>) -> Tensor<3> {
    let [l, _, d] = x.dims();
    let table_fits = |t: &Tensor<3>| {
        t.dims() == [l, 1, d] && t.dtype() == DType::F32 && flex_kernels(&t.device()) && !t.is_require_grad()
    };
    let fits = x.shape().num_elements() > 0 && d % 2 == 0 && table_fits(cos) && table_fits(sin);
    match if fits { path(&[operand(&x)]) } else { Path::Composed } {
        Path::Composed => composed_rotary(x, cos, sin),
        Path::Plain => {
            let (x, cos, sin) = (plain(x), table(cos), table(sin));
            Tensor::from_primitive::<Flex>(shaped_as(rotary_pass(values(&x), values(&cos), values(&sin), d, 1.0), &x))
        }
        Path::Graph => {
            let (cos, sin) = (table(cos), table(sin));
            let forward =
                |[x]: &[FlexTensor; 1]| shaped_as(rotary_pass(values(x), values(&cos), values(&sin), d, 1.0), x);
            let kernel = RotaryBackward { cos: cos.clone(), sin: sin.clone(), d };
            Tensor::from_primitive::<Graph>(node(kernel, [graph(x)], contiguous, forward, |_, _, _| ()))
        }
    }
}

fn composed_rotary(x: Tensor<3>, cos: &Tensor<3>, sin: &Tensor<3>) -> Tensor<3> {
    let [n, h, d] = x.dims();
    let a = x.clone().narrow(2, 0, d / 2);
    let b = x.clone().narrow(2, d / 2, d / 2);
    let rotated = Tensor::cat(vec![b.neg(), a], 2).reshape([n, h, d]);
    x * cos.clone() + rotated * sin.clone()
}

/// A cos or sin table's contiguous values on flex, without autodiff.
fn table(t: &Tensor<3>) -> FlexTensor {
    let t = if t.device().is_autodiff() { t.clone().inner() } else { t.clone() };
    plain(t)
}

/// One pass of the rotation over the rows of `d` values of `x [L, heads, d]`, with `cos` and
/// `sin` `[L, d]`: `sign` 1 is the forward rotation, -1 its transpose (the backward: the angle
/// negated, each `s` read at the source's place).
fn rotary_pass(x: &[f32], cos: &[f32], sin: &[f32], d: usize, sign: f32) -> Vec<f32> {
    let (heads, h, rows) = (x.len() / cos.len(), d / 2, task_rows(d));
    let mut out: Vec<f32> = Vec::with_capacity(x.len());
    out.spare_capacity_mut().par_chunks_mut(rows * d).zip(x.par_chunks(rows * d)).enumerate().for_each(
        |(task, (out, x))| {
            for (r, (o, x)) in out.chunks_exact_mut(d).zip(x.chunks_exact(d)).enumerate() {
                let at = (task * rows + r) / heads * d;
                let (c, s) = (&cos[at..at + d], &sin[at..at + d]);
                for i in 0..h {
                    // Forward: s at the output's place; backward: at the source's.
                    let (s_lo, s_hi) = if sign > 0.0 { (s[i], s[i + h]) } else { (s[i + h], s[i]) };
                    o[i].write(x[i] * c[i] + -(sign * x[i + h]) * s_lo);
                    o[i + h].write(x[i + h] * c[i + h] + (sign * x[i]) * s_hi);
                }
            }
        },
    );
    // SAFETY: the chunks cover all `x.len()` values, each row's `d` written above.
    unsafe { out.set_len(x.len()) };
    out
}

#[derive(Debug)]
struct RotaryBackward {
    cos: FlexTensor,
    sin: FlexTensor,
    d: usize,
}

impl Backward<Flex, 1> for RotaryBackward {
    type State = ();

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = contiguous(grads.consume::<Flex>(&ops.node));
        if let [Some(node)] = ops.parents {
            let dx = rotary_pass(values(&g), values(&self.cos), values(&self.sin), self.d, -1.0);
            grads.register::<Flex>(node.id, shaped_as(dx, &g));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{max_diff, random};

    const TOLERANCE: f32 = 1e-5;

    /// N(0, scale^2) leaves of this shape on `device`, wanting gradients.
    fn leaves<const D: usize>(shape: [usize; D], seed: u64, scale: f32, device: &Device) -> Tensor<D> {
        random(shape, seed, device).mul_scalar(scale).require_grad()
    }

    /// The gradients of `sum(out * r)` for a fixed random `r`.
    fn backward<const D: usize>(out: Tensor<D>) -> burn::tensor::Gradients {
        let r = random(out.dims(), 77, &out.device());
        (out * r).sum().backward()
    }

    /// Within [`TOLERANCE`] of `b`'s largest magnitude (at least 1): a weight's gradient sums
    /// hundreds of rows.
    fn close<const D: usize>(what: &str, a: Tensor<D>, b: Tensor<D>) {
        let size = b.clone().abs().max().into_scalar::<f32>().max(1.0);
        let d = max_diff(a, b) / size;
        assert!(d < TOLERANCE, "{what}: {d} of {size}");
    }

    #[test]
    fn each_operation_takes_the_kernels_only_for_f32_on_flex() {
        let (cpu, graph) = (Device::flex(), Device::flex().autodiff());
        assert_eq!(path(&[(DType::F32, cpu.clone()), (DType::F32, cpu.clone())]), Path::Plain);
        assert_eq!(path(&[(DType::F32, graph.clone())]), Path::Graph);
        assert_eq!(path(&[(DType::F32, graph.clone()), (DType::F32, cpu.clone())]), Path::Composed);
        assert_eq!(path(&[(DType::BF16, cpu.clone())]), Path::Composed);
        if let Ok(ndarray) = crate::device::Backend::Ndarray.device(None) {
            assert_eq!(path(&[(DType::F32, ndarray)]), Path::Composed);
        }
    }

    /// 700 rows of 48 over three tasks, so the weight's gradient sums partial sums; and a frozen
    /// weight, as under LoRA.
    #[test]
    fn rms_norm_matches_the_composed_norm_values_and_gradients() {
        let graph = Device::flex().autodiff();
        let x = leaves([2, 350, 48], 1, 1.0, &graph);
        let w = leaves([48], 2, 1.0, &graph);
        let (fused, composed) = (rms_norm(x.clone(), w.clone(), 1e-6), composed_rms_norm(x.clone(), w.clone(), 1e-6));
        close("values", fused.clone().inner(), composed.clone().inner());
        let (gf, gc) = (backward(fused), backward(composed));
        close("dx", x.grad(&gf).unwrap(), x.grad(&gc).unwrap());
        close("dw", w.grad(&gf).unwrap(), w.grad(&gc).unwrap());
        let frozen = w.clone().detach();
        let (gf, gc) =
            (backward(rms_norm(x.clone(), frozen.clone(), 1e-6)), backward(composed_rms_norm(x.clone(), frozen, 1e-6)));
        close("dx, frozen weight", x.grad(&gf).unwrap(), x.grad(&gc).unwrap());
        let cpu = Device::flex();
        let (x, w) = (random([700, 48], 1, &cpu), random([48], 2, &cpu));
        close("values without autodiff", rms_norm(x.clone(), w.clone(), 1e-6), composed_rms_norm(x, w, 1e-6));
    }

    #[test]
    fn swiglu_matches_silu_times_up_values_and_gradients() {
        let graph = Device::flex().autodiff();
        // 30,000 elements: two tasks.
        let (a, b) = (leaves([3, 10_000], 3, 4.0, &graph), leaves([3, 10_000], 4, 1.0, &graph));
        let (fused, composed) = (swiglu(a.clone(), b.clone()), composed_swiglu(a.clone(), b.clone()));
        close("values", fused.clone().inner(), composed.clone().inner());
        let (gf, gc) = (backward(fused), backward(composed));
        close("da", a.grad(&gf).unwrap(), a.grad(&gc).unwrap());
        close("db", b.grad(&gf).unwrap(), b.grad(&gc).unwrap());
        let cpu = Device::flex();
        let (a, b) = (random([5, 7], 3, &cpu), random([5, 7], 4, &cpu));
        close("values without autodiff", swiglu(a.clone(), b.clone()), composed_swiglu(a, b));
    }

    /// The SwiGLU loops, eight lanes wide where the CPU has AVX2, give the bits of the one-value
    /// expression; and a NaN gate stays NaN.
    #[test]
    fn swiglu_loops_give_the_one_value_bits() {
        let n = 1003;
        let a: Vec<f32> = (0..n).map(|i| (i as f32 - 500.0) * 0.037).chain([f32::NAN]).collect();
        let (b, g): (Vec<f32>, Vec<f32>) = a.iter().map(|&a| (0.5 - a * 0.1, 1.0 + a * 0.01)).unzip();
        let mut y = vec![0.0; n + 1];
        swiglu_values(&mut y, &a, &b);
        let (mut da, mut db) = (vec![0.0; n + 1], vec![0.0; n + 1]);
        swiglu_gradients(&mut da, &mut db, &a, &b, &g);
        for i in 0..n {
            let s = std::hint::black_box(sigmoid_f32(a[i]));
            assert_eq!(y[i].to_bits(), (a[i] * s * b[i]).to_bits(), "y at {i}");
            assert_eq!(da[i].to_bits(), (g[i] * b[i] * s * (1.0 + a[i] * (1.0 - s))).to_bits(), "da at {i}");
            assert_eq!(db[i].to_bits(), (g[i] * a[i] * s).to_bits(), "db at {i}");
        }
        assert!(y[n].is_nan() && da[n].is_nan() && db[n].is_nan());
    }

    /// A gather along each axis against Burn's `select`, values and gradients exactly (copies,
    /// no arithmetic): a permutation, a subset (the slices not taken get zero gradients), with
    /// the input used twice so the gradients add; an index with a repeat goes to `select`.
    #[test]
    fn a_gather_without_repeats_is_select_values_and_gradients() {
        let graph = Device::flex().autodiff();
        let index = |dim: usize, size: usize| -> Vec<usize> {
            if dim == 1 {
                (0..size).rev().collect()
            } else {
                (0..size).filter(|i| i % 3 != 1).map(|i| (i * 3) % size).collect()
            }
        };
        for dim in 0..3 {
            let x = leaves([40, 6, 700], 5, 1.0, &graph);
            let idx = index(dim, x.dims()[dim]);
            let burn_index = || {
                let i: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
                Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(i.clone(), [i.len()]), &graph)
            };
            let ours = gather(x.clone(), dim, &idx) * 2.0 + gather(x.clone(), dim, &idx);
            let burns = x.clone().select(dim, burn_index()) * 2.0 + x.clone().select(dim, burn_index());
            assert_eq!(max_diff(ours.clone().inner(), burns.clone().inner()), 0.0, "values along {dim}");
            let (go, gb) = (backward(ours), backward(burns));
            assert_eq!(max_diff(x.grad(&go).unwrap(), x.grad(&gb).unwrap()), 0.0, "gradients along {dim}");
        }
        let cpu = Device::flex();
        let x = random([5, 3], 1, &cpu);
        let at = |i: Vec<i64>| Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(i.clone(), [i.len()]), &cpu);
        assert_eq!(max_diff(gather(x.clone(), 0, &[4, 0, 2]), x.clone().select(0, at(vec![4, 0, 2]))), 0.0);
        assert_eq!(max_diff(gather(x.clone(), 0, &[1, 1]), x.clone().select(0, at(vec![1, 1]))), 0.0, "a repeat");
    }

    /// The fused rotation against the composed one, to the bit forward and backward: 300 rows of
    /// 4 heads (several tasks, each row's angles read at its position); with the input used
    /// twice (the gradients add, in another order than the composed graph's: within
    /// [`TOLERANCE`]); without autodiff; and a tracked table goes to the composed operations
    /// (its gradient exists).
    #[test]
    fn the_rotary_embedding_is_the_composed_one_to_the_bit() {
        let graph = Device::flex().autodiff();
        let x = leaves([300, 4, 64], 8, 2.0, &graph);
        let angles = random([300, 1, 64], 9, &graph).mul_scalar(3.0);
        let (cos, sin) = (angles.clone().cos(), angles.sin());
        let (ours, burns) = (rotary(x.clone(), &cos, &sin), composed_rotary(x.clone(), &cos, &sin));
        assert_eq!(max_diff(ours.clone().inner(), burns.clone().inner()), 0.0, "values");
        let (go, gb) = (backward(ours), backward(burns));
        assert_eq!(max_diff(x.grad(&go).unwrap(), x.grad(&gb).unwrap()), 0.0, "gradients");
        let ours = rotary(x.clone(), &cos, &sin) * 3.0 + rotary(x.clone(), &cos, &sin);
        let burns = composed_rotary(x.clone(), &cos, &sin) * 3.0 + composed_rotary(x.clone(), &cos, &sin);
        let (go, gb) = (backward(ours), backward(burns));
        close("gradients of two uses", x.grad(&go).unwrap(), x.grad(&gb).unwrap());
        let plain_x = x.clone().inner();
        let (c, s) = (cos.clone().inner(), sin.clone().inner());
        assert_eq!(max_diff(rotary(plain_x.clone(), &c, &s), composed_rotary(plain_x, &c, &s)), 0.0, "plain");
        let tracked = cos.require_grad();
        let g = backward(rotary(x, &tracked, &sin));
        assert!(tracked.grad(&g).is_some(), "a tracked table's gradient");
    }

    /// A narrow along each axis against Burn's, values and gradients exactly; two ranges of the
    /// same input, so the gradients add, as the q, k, v thirds of a fused projection do.
    #[test]
    fn a_narrow_is_burns_values_and_gradients() {
        let graph = Device::flex().autodiff();
        for dim in 0..3 {
            let x = leaves([30, 6, 500], 6, 1.0, &graph);
            let size = x.dims()[dim];
            let (first, second, len) = (1, size / 3, size / 2);
            let ours = narrow(x.clone(), dim, first, len) * 2.0 + narrow(x.clone(), dim, second, len);
            let burns = x.clone().narrow(dim, first, len) * 2.0 + x.clone().narrow(dim, second, len);
            assert_eq!(max_diff(ours.clone().inner(), burns.clone().inner()), 0.0, "values along {dim}");
            let (go, gb) = (backward(ours), backward(burns));
            assert_eq!(max_diff(x.grad(&go).unwrap(), x.grad(&gb).unwrap()), 0.0, "gradients along {dim}");
        }
    }

    /// A causal block whose 300 queries start 10 keys into the sequence, over six tasks (the
    /// query of a row is its index modulo the queries, across tasks), and unmasked rows.
    #[test]
    fn the_masked_softmax_matches_the_composed_one_values_and_gradients() {
        let graph = Device::flex().autodiff();
        for (shape, keys) in
            [([1, 2, 300, 310], Keys::Causal(10)), ([2, 3, 7, 12], Keys::All), ([1, 1, 4, 4], Keys::Causal(0))]
        {
            let s = leaves(shape, 5, 3.0, &graph);
            let fused = masked_softmax(s.clone(), 0.125, keys);
            let composed = composed_masked_softmax(s.clone(), 0.125, keys);
            close("values", fused.clone().inner(), composed.clone().inner());
            let (gf, gc) = (backward(fused), backward(composed));
            close("ds", s.grad(&gf).unwrap(), s.grad(&gc).unwrap());
            let plain = s.inner();
            close(
                "values without autodiff",
                masked_softmax(plain.clone(), 0.125, keys),
                composed_masked_softmax(plain, 0.125, keys),
            );
        }
    }

    #[test]
    fn a_causal_row_weighs_only_the_keys_it_sees() {
        // Query 0 of a block starting at key 1 sees keys 0 and 1, of equal score: 1/2 each.
        let s = Tensor::<4>::zeros([1, 1, 2, 4], &Device::flex());
        let y = crate::text::read_back(masked_softmax(s, 1.0, Keys::Causal(1)), "y").unwrap();
        assert_eq!(y, [0.5, 0.5, 0.0, 0.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.0]);
    }
}
