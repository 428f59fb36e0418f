//! The products of the linear layers (`x W`, `x E^T`) on flex in f32, and under autodiff their
//! gradients', as one node of Burn's graph: through a system BLAS where one is open
//! ([`crate::blas`]), otherwise through the `gemm` crate called exactly as burn-flex calls it,
//! but into an output that is not cleared first.
//!
//! burn-flex (0.22.1, `ops/matmul.rs`, `matmul_2d_strided`) allocates each product's output
//! with `FlexTensor::empty`, `vec![0u8; n]`: glibc's `calloc` clears the memory it hands back
//! from its heap, on the calling thread alone, before `gemm` overwrites every value
//! (`read_dst = false`). On the mid preset's training step that clearing took ~5 % of the
//! profile's samples, with the second core idle meanwhile. [`Engine::Crate`] allocates the
//! output without clearing it and hands `gemm` the operands' own strides and the parallelism
//! flex would choose, so its values are flex's to the bit, forward and backward (tested against
//! `burn::tensor::module::linear` under autodiff).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{DType, Tensor, TensorData};

use crate::blas::Blas;
use crate::device::flex_kernels;
use crate::fused::{graph, node};

/// burn-flex's `PARALLEL_THRESHOLD` (0.22.1, `ops/matmul.rs`): products of fewer multiply-adds
/// run on the calling thread, larger ones on rayon's workers inside `gemm`.
const FLEX_PARALLEL_FLOPS: usize = 192 * 192 * 192;

/// Who computes a product that qualifies for [`for_product`].
#[derive(Clone, Copy)]
pub(crate) enum Engine {
    /// The system BLAS ([`crate::blas`]).
    Library(&'static Blas),
    /// The `gemm` crate, as flex calls it, into an uncleared output.
    Crate,
}

/// The engine for `x [M, K]` times `K x N` weights on flex in f32 (without autodiff, or under
/// it without Burn's checkpointing), or `None` for flex's own product. A single row stays with
/// the row blocks of `layers::project`; the BLAS takes what [`crate::blas::for_blas`] admits.
pub(crate) fn for_product(x: &Tensor<2>, k: usize, n: usize) -> Option<Engine> {
    let [m, _] = x.dims();
    if m <= 1 || k == 0 || n == 0 || x.dtype() != DType::F32 || !flex_kernels(&x.device()) {
        return None;
    }
    Some(crate::blas::for_blas(m, k, n).map_or(Engine::Crate, Engine::Library))
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Engine::Library(blas) => write!(f, "Library({})", blas.name),
            Engine::Crate => f.write_str("Crate"),
        }
    }
}

impl Engine {
    /// `x [M, K] W [K, N] (+ b [N])`, f32 on flex, under autodiff or not: the forward and the
    /// two gradients of the product through this engine, the bias as Burn adds it (the BLAS
    /// folds it into its product where there is no graph).
    pub(crate) fn product(self, x: Tensor<2>, w: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<2> {
        let out = match (self, x.device().is_autodiff()) {
            (Engine::Library(blas), false) => return blas.plain_product(x, w, bias),
            (Engine::Crate, false) => plain(self.flex_product(x, w)),
            (_, true) => self.tracked(x, w),
        };
        match bias {
            Some(b) => out + b.unsqueeze(),
            None => out,
        }
    }

    /// `x W` as a node of Burn's graph whose backward pass runs through this engine as well
    /// (the operands as they are: the products read any strides).
    fn tracked(self, x: Tensor<2>, w: Tensor<2>) -> Tensor<2> {
        product_node(Multiply::Linear(self), x, w)
    }

    /// `x W` of two flex tensors without autodiff (any strides), as flex's own tensor.
    fn flex_product(self, x: Tensor<2>, w: Tensor<2>) -> FlexTensor {
        match self {
            Engine::Library(blas) => blas
                .plain_product(x, w, None)
                .try_into_primitive::<Flex>()
                .expect("the library's product is a flex tensor"),
            Engine::Crate => {
                let (x, w) = (flex(x), flex(w));
                crate_product(&x, &w).unwrap_or_else(|| flex(plain(x).matmul(plain(w))))
            }
        }
    }
}

fn flex<const D: usize>(t: Tensor<D>) -> FlexTensor {
    t.try_into_primitive::<Flex>().expect("a flex tensor without autodiff (checked by `for_product`, `batched`)")
}

/// A flex tensor of the graph as a tensor of its own (no autodiff).
fn plain(t: FlexTensor) -> Tensor<2> {
    Tensor::from_primitive::<Flex>(t)
}

/// A 2-D f32 operand's first value, rows, columns and strides, where every value it reaches lies
/// in its storage with non-negative strides; `None` sends the product to flex.
fn strided(t: &FlexTensor) -> Option<(*const f32, [usize; 2], isize, isize)> {
    let (rows, cols, s0, s1) = t.layout().as_2d_strides().filter(|&(rows, cols, ..)| rows > 0 && cols > 0)?;
    let offset = t.layout().start_offset();
    let values = t.storage::<f32>();
    let reach = |extent: usize, stride: isize| usize::try_from(stride).ok().and_then(|s| s.checked_mul(extent - 1));
    let last = offset.checked_add(reach(rows, s0)?)?.checked_add(reach(cols, s1)?)?;
    (last < values.len()).then(|| (values[offset..].as_ptr(), [rows, cols], s0, s1))
}

/// `x [M, K] W [K, N]` by `gemm::gemm` with the arguments of burn-flex's `matmul_2d_strided`
/// (output row-major, the operands' strides as they are, flex's parallelism rule), into an
/// output `gemm` writes in full; `None` where [`strided`] refuses an operand's layout.
fn crate_product(x: &FlexTensor, w: &FlexTensor) -> Option<FlexTensor> {
    let ((a, [m, k], a_rs, a_cs), (b, [_, n], b_rs, b_cs)) = (strided(x)?, strided(w)?);
    let parallelism = match m.saturating_mul(n).saturating_mul(k) {
        flops if flops >= FLEX_PARALLEL_FLOPS => gemm::Parallelism::Rayon(0),
        _ => gemm::Parallelism::None,
    };
    let mut out: Vec<f32> = Vec::with_capacity(m * n);
    // SAFETY: `strided` checked that every value the operands' strides reach from `a` and `b`
    // lies in their storage; `out` holds `m * n` values with rows `n` apart, each of which
    // `gemm` writes because `read_dst` is false and `k > 0` (`for_product`), so every value is
    // initialised before `set_len`. `x` and `w` are borrowed across the call.
    unsafe {
        gemm_into(out.as_mut_ptr(), [m, k, n], (a, [a_rs, a_cs]), (b, [b_rs, b_cs]), parallelism);
        out.set_len(m * n);
    }
    Some(FlexTensor::from_data(TensorData::new(out, [m, n])))
}

/// `gemm::gemm` as burn-flex calls it (0.22.1, `gemm_call`): `out = a b` for `a [m, k]` and
/// `b [k, n]` at these (row, column) strides, `out` row-major and not read.
///
/// # Safety
/// Every value the strides reach from `a` and `b` lies in their allocations, and `out` holds
/// `m * n` values; all of them are written where `k > 0`.
unsafe fn gemm_into(
    out: *mut f32,
    [m, k, n]: [usize; 3],
    (a, [a_rs, a_cs]): (*const f32, [isize; 2]),
    (b, [b_rs, b_cs]): (*const f32, [isize; 2]),
    parallelism: gemm::Parallelism,
) {
    // SAFETY: the caller's.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out,
            1,
            n as isize,
            false,
            a,
            a_cs,
            a_rs,
            b,
            b_cs,
            b_rs,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// `a b` as one node of the graph, computed and differentiated by `multiply` (the operands as
/// they are: the products read any strides).
fn product_node<const D: usize>(multiply: Multiply, a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    let forward = |[a, b]: &[FlexTensor; 2]| multiply.apply(a.clone(), b.clone());
    // Each gradient keeps only what it reads: a frozen weight keeps no activations.
    let keep = |[a, b]: [FlexTensor; 2], [a_tracked, b_tracked]: [bool; 2], _: &FlexTensor| {
        (b_tracked.then_some(a), a_tracked.then_some(b))
    };
    let out = node(ProductBackward(multiply), [graph(a), graph(b)], std::convert::identity, forward, keep);
    Tensor::from_primitive::<Autodiff<Flex>>(out)
}

/// Which product a [`ProductBackward`] differentiates.
#[derive(Debug, Clone, Copy)]
enum Multiply {
    /// [`Engine::tracked`]'s `x W`, through its engine.
    Linear(Engine),
    /// [`batched`]'s `a b`.
    Batched,
}

impl Multiply {
    fn apply(&self, a: FlexTensor, b: FlexTensor) -> FlexTensor {
        match self {
            Multiply::Linear(engine) => engine.flex_product(plain(a), plain(b)),
            Multiply::Batched => flex_batched(a, b),
        }
    }
}

/// The backward pass of a product `a b`: its gradient `g` gives `a`'s, `g b^T`, and `b`'s,
/// `a^T g`, each a product of the same size as the forward's, computed as the forward was
/// (transposed views, no copies).
#[derive(Debug)]
struct ProductBackward(Multiply);

impl Backward<Flex, 2> for ProductBackward {
    /// `(a, b)`, each kept only where the other factor's gradient is wanted.
    type State = (Option<FlexTensor>, Option<FlexTensor>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [a_node, b_node] = ops.parents;
        let g = grads.consume::<Flex>(&ops.node);
        let (a, b) = ops.state;
        let transposed = |t: FlexTensor| {
            let r = t.layout().num_dims();
            t.transpose(r - 2, r - 1)
        };
        if let (Some(node), Some(b)) = (a_node, b) {
            grads.register::<Flex>(node.id, self.0.apply(g.clone(), transposed(b)));
        }
        if let (Some(node), Some(a)) = (b_node, a) {
            grads.register::<Flex>(node.id, self.0.apply(transposed(a), g));
        }
    }
}

/// `a [.., M, K] b [.., K, N]` of two f32 tensors on flex with the same batch dimensions (the
/// attention's scores and their mix of values), as burn-flex's `matmul_batched_gemm` computes
/// it (0.22.1: the operands' strides, its rules for parallel matrices or a parallel batch) but
/// into an output that is not cleared first; under autodiff one node whose gradients, `g b^T`
/// and `a^T g`, are two such products of transposed views. Anything else is Burn's `matmul`.
pub(crate) fn batched<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    let (da, db) = (a.dims(), b.dims());
    let fits = D >= 3
        && da[..D - 2] == db[..D - 2]
        && da[D - 1] == db[D - 2]
        && [da[D - 2], da[D - 1], db[D - 1]].iter().all(|&n| n > 0)
        && a.dtype() == DType::F32
        && b.dtype() == DType::F32
        && flex_kernels(&a.device())
        && a.device() == b.device();
    if !fits {
        return a.matmul(b);
    }
    if !a.device().is_autodiff() {
        return Tensor::from_primitive::<Flex>(flex_batched(flex(a), flex(b)));
    }
    product_node(Multiply::Batched, a, b)
}

/// The product of `batched` for flex tensors, flex's own where an operand's layout is not one
/// [`batch_layout`] admits.
fn flex_batched(a: FlexTensor, b: FlexTensor) -> FlexTensor {
    crate_batched(&a, &b).unwrap_or_else(|| {
        let (a, b) = (a.to_contiguous(), b.to_contiguous());
        crate_batched(&a, &b).expect("contiguous operands of `batched`'s shapes")
    })
}

/// An operand's dimensions and strides, where every value they reach from its first lies in
/// its storage with non-negative strides.
fn batch_layout(t: &FlexTensor) -> Option<(&[f32], Vec<usize>, Vec<usize>)> {
    let layout = t.layout();
    let dims = layout.shape().to_vec();
    let strides: Vec<usize> = layout.strides().iter().map(|&s| usize::try_from(s).ok()).collect::<Option<_>>()?;
    let reach = dims
        .iter()
        .zip(&strides)
        .try_fold(layout.start_offset(), |at, (&d, &s)| at.checked_add(s.checked_mul(d.checked_sub(1)?)?))?;
    let values = t.storage::<f32>();
    (reach < values.len()).then(|| (&values[layout.start_offset()..], dims, strides))
}

/// The offset of matrix `i` of the batch (row-major over `batch`) under `strides`.
fn matrix_offset(mut i: usize, batch: &[usize], strides: &[usize]) -> usize {
    let mut offset = 0;
    for (&d, &s) in batch.iter().zip(strides).rev() {
        offset += (i % d) * s;
        i /= d;
    }
    offset
}

/// flex's batch-parallel threshold (0.22.1 `BATCH_PARALLEL_THRESHOLD`): below it in total
/// multiply-adds, the matrices run one after the other on the calling thread.
const FLEX_BATCH_PARALLEL_FLOPS: usize = 128 * 128 * 128;

/// `a b` matrix by matrix through `gemm::gemm` with flex's arguments and strategy: each matrix
/// parallel inside `gemm` where it is large and the batch is short, the batch across rayon's
/// workers where the matrices are small and their total is not.
fn crate_batched(a: &FlexTensor, b: &FlexTensor) -> Option<FlexTensor> {
    let ((av, ad, ast), (bv, bd, bst)) = (batch_layout(a)?, batch_layout(b)?);
    let r = ad.len();
    let (m, k, n) = (ad[r - 2], ad[r - 1], bd[r - 1]);
    let batch = &ad[..r - 2];
    let count: usize = batch.iter().product();
    let per_matrix = m.saturating_mul(n).saturating_mul(k);
    let total = count.saturating_mul(per_matrix);
    let run = |i: usize, out: *mut f32, parallelism: gemm::Parallelism| {
        let (a0, b0) = (matrix_offset(i, batch, &ast), matrix_offset(i, batch, &bst));
        // SAFETY: `batch_layout` checked that every value the strides reach lies in `av` and
        // `bv`; `out` is the start of this matrix's `m * n` values, rows `n` apart, all of which
        // `gemm` writes (`read_dst` false, `k > 0`).
        unsafe {
            let strides = |s: &[usize]| [s[r - 2] as isize, s[r - 1] as isize];
            gemm_into(
                out,
                [m, k, n],
                (av[a0..].as_ptr(), strides(&ast)),
                (bv[b0..].as_ptr(), strides(&bst)),
                parallelism,
            )
        }
    };
    let mut out: Vec<f32> = Vec::with_capacity(count * m * n);
    let matrices = out.spare_capacity_mut().chunks_mut(m * n);
    let batch_parallel = count > 1 && total >= FLEX_BATCH_PARALLEL_FLOPS;
    if per_matrix >= FLEX_PARALLEL_FLOPS && !(count >= 4 && batch_parallel) {
        matrices.enumerate().for_each(|(i, o)| run(i, o.as_mut_ptr().cast(), gemm::Parallelism::Rayon(0)));
    } else if batch_parallel {
        use rayon::prelude::*;
        let matrices = out.spare_capacity_mut().par_chunks_mut(m * n);
        matrices.enumerate().for_each(|(i, o)| run(i, o.as_mut_ptr().cast(), gemm::Parallelism::None));
    } else {
        matrices.enumerate().for_each(|(i, o)| run(i, o.as_mut_ptr().cast(), gemm::Parallelism::None));
    }
    // SAFETY: each of the `count` matrices was written in full above.
    unsafe { out.set_len(count * m * n) };
    let mut dims = batch.to_vec();
    dims.extend([m, n]);
    Some(FlexTensor::from_data(TensorData::new(out, dims)))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Tensor};

    use super::*;
    use crate::test_support::random;

    /// Exactly equal values: the same `gemm` call as flex's, so not a tolerance.
    fn same<const D: usize>(what: &str, a: Tensor<D>, b: Tensor<D>) {
        let (a, b) = (a.into_data().try_to_vec::<f32>().unwrap(), b.into_data().try_to_vec::<f32>().unwrap());
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let differ = a.iter().zip(&b).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
        assert_eq!(differ, 0, "{what}: {differ} of {} values differ", a.len());
    }

    /// `x W + b` through the crate engine and through Burn's linear, both under autodiff: the
    /// values and the three gradients of `sum(out * r)` to the bit. `[m, k, n]` below and above
    /// flex's parallel threshold, the weight as stored and as a transposed view (the tied head).
    #[test]
    fn the_crate_engine_is_flex_to_the_bit_forward_and_backward() {
        let graph = Device::flex().autodiff();
        for (i, &[m, k, n]) in [[5, 7, 3], [257, 192, 150], [300, 200, 130]].iter().enumerate() {
            for transposed in [false, true] {
                // Fresh leaves for each graph: a backward pass consumes the tape it walks.
                let leaves = || {
                    let seed = 10 * i as u64;
                    let w_shape = if transposed { [n, k] } else { [k, n] };
                    let (x, w, b) = (
                        random([m, k], seed, &graph),
                        random(w_shape, seed + 1, &graph),
                        random([n], seed + 2, &graph),
                    );
                    (x.require_grad(), w.require_grad(), b.require_grad())
                };
                let run = |ours: bool| {
                    let (x, w, b) = leaves();
                    let view = if transposed { w.clone().transpose() } else { w.clone() };
                    let out = if ours {
                        let engine = for_product(&x, k, n).expect("flex f32 under autodiff qualifies");
                        assert!(matches!(engine, Engine::Crate), "no BLAS is open in this test binary");
                        engine.product(x.clone(), view, Some(b.clone()))
                    } else {
                        burn::tensor::module::linear(x.clone(), view, Some(b.clone()))
                    };
                    let grads = (out.clone() * random([m, n], 99, &graph)).sum().backward();
                    (out.inner(), x.grad(&grads).unwrap(), w.grad(&grads).unwrap(), b.grad(&grads).unwrap())
                };
                let (ours, burns) = (run(true), run(false));
                let what = format!("[{m}, {k}] x [{k}, {n}], transposed {transposed}");
                same(&format!("{what}: values"), ours.0, burns.0);
                same(&format!("{what}: dx"), ours.1, burns.1);
                same(&format!("{what}: dw"), ours.2, burns.2);
                same(&format!("{what}: db"), ours.3, burns.3);
            }
        }
    }

    /// The batched product against Burn's `matmul` under autodiff: values and both gradients to
    /// the bit, for each of flex's three strategies (large matrices one after the other, a
    /// parallel batch of small ones, a small total on one thread) and for the attention's
    /// operands: 4-D views with their heads swapped and the keys transposed.
    #[test]
    fn the_batched_product_is_flex_to_the_bit_forward_and_backward() {
        let graph = Device::flex().autodiff();
        let shapes: [([usize; 4], usize); 4] =
            [([1, 2, 200, 200], 200), ([1, 16, 64, 48], 64), ([1, 3, 5, 7], 4), ([2, 3, 10, 8], 10)];
        for (i, &([b0, b1, m, k], n)) in shapes.iter().enumerate() {
            let seed = 10 * i as u64;
            // The operands as the attention builds them: `[b1, b0, ..]` storage with the first two
            // axes swapped, and the second factor as a transposed view.
            let leaves = || {
                let a = random([b1, b0, m, k], seed, &graph).require_grad();
                let b = random([b1, b0, n, k], seed + 1, &graph).require_grad();
                (a, b)
            };
            let run = |ours: bool| {
                let (a, b) = leaves();
                let (av, bv) = (a.clone().swap_dims(0, 1), b.clone().swap_dims(0, 1).swap_dims(2, 3));
                let out = if ours { batched(av, bv) } else { av.matmul(bv) };
                let grads = (out.clone() * random([b0, b1, m, n], 99, &graph)).sum().backward();
                (out.inner(), a.grad(&grads).unwrap(), b.grad(&grads).unwrap())
            };
            let (ours, burns) = (run(true), run(false));
            let what = format!("[{b0}, {b1}, {m}, {k}] x [.., {k}, {n}]");
            same(&format!("{what}: values"), ours.0, burns.0);
            same(&format!("{what}: da"), ours.1, burns.1);
            same(&format!("{what}: db"), ours.2, burns.2);
        }
        // Without autodiff, and where the batch shapes differ (Burn's broadcast, not ours).
        let cpu = Device::flex();
        let (a, b) = (random([4, 6, 5], 1, &cpu), random([4, 5, 3], 2, &cpu));
        same("plain", batched(a.clone(), b.clone()), a.clone().matmul(b));
        let broadcast = random([1, 5, 3], 3, &cpu);
        same("broadcast", batched(a.clone(), broadcast.clone()), a.matmul(broadcast));
    }

    /// Without autodiff, a strided input (every other row of a larger tensor) included.
    #[test]
    fn the_crate_engine_matches_flex_on_plain_tensors_and_views() {
        let cpu = Device::flex();
        let (x, w) = (random([400, 96], 1, &cpu), random([96, 64], 2, &cpu));
        let rows = x.clone().reshape([200, 2, 96]).narrow(1, 0, 1).reshape([200, 96]);
        for (what, x) in [("contiguous", x), ("every other row", rows)] {
            let [_, k] = x.dims();
            let engine = for_product(&x, k, 64).unwrap();
            same(what, engine.product(x.clone(), w.clone(), None), x.matmul(w.clone()));
        }
    }

    #[test]
    fn single_rows_other_dtypes_and_empty_products_stay_with_flex() {
        let cpu = Device::flex();
        assert!(for_product(&random([1, 8], 1, &cpu), 8, 4).is_none(), "a decode step's row");
        assert!(for_product(&random([3, 8], 1, &cpu).cast(DType::BF16), 8, 4).is_none());
        assert!(for_product(&random([3, 8], 1, &cpu), 8, 0).is_none());
        if let Ok(ndarray) = crate::device::Backend::Ndarray.device(None) {
            assert!(for_product(&random([3, 8], 1, &ndarray), 8, 4).is_none());
        }
    }
}
