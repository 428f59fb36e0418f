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
        let forward = |[x, w]: &[FlexTensor; 2]| self.flex_product(plain(x.clone()), plain(w.clone()));
        // Each gradient keeps only what it reads: a frozen weight keeps no activations.
        let keep = |[x, w]: [FlexTensor; 2], [x_tracked, w_tracked]: [bool; 2], _: &FlexTensor| {
            (w_tracked.then_some(x), x_tracked.then_some(w))
        };
        let out = node(ProductBackward(self), [graph(x), graph(w)], std::convert::identity, forward, keep);
        Tensor::from_primitive::<Autodiff<Flex>>(out)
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

fn flex(t: Tensor<2>) -> FlexTensor {
    t.try_into_primitive::<Flex>().expect("a flex tensor without autodiff (checked by `for_product`)")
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
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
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
        );
        out.set_len(m * n);
    }
    Some(FlexTensor::from_data(TensorData::new(out, [m, n])))
}

/// The backward pass of [`Engine::tracked`]: the gradient `g` of `x W` gives the input's,
/// `g W^T`, and the weight's, `x^T g`, each a product of the same size as the forward's, through
/// the engine that computed the forward (transposed views, no copies).
#[derive(Debug)]
struct ProductBackward(Engine);

impl Backward<Flex, 2> for ProductBackward {
    /// `(x, W)`, each kept only where the other factor's gradient is wanted.
    type State = (Option<FlexTensor>, Option<FlexTensor>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node, w_node] = ops.parents;
        let g = grads.consume::<Flex>(&ops.node);
        let (x, w) = ops.state;
        if let (Some(node), Some(w)) = (x_node, w) {
            grads.register::<Flex>(node.id, self.0.flex_product(plain(g.clone()), plain(w).transpose()));
        }
        if let (Some(node), Some(x)) = (w_node, x) {
            grads.register::<Flex>(node.id, self.0.flex_product(plain(x).transpose(), plain(g)));
        }
    }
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
