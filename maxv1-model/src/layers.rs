//! The building blocks both towers of Qwen2.5-VL share (transformers `modeling_qwen2_5_vl.py`
//! @ 5.27.1): RMSNorm, the SwiGLU MLP and the half-split rotary layout, and the unloaded
//! ("skeleton") modules a checkpoint is loaded into.
//!
//! A skeleton's parameters are Burn's lazy parameters: they hold a shape and are never
//! allocated, so building the module tree of a 7B model costs nothing, and
//! [`crate::weights::Weights::load_module`] replaces each one by its checkpoint tensor.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

/// An unloaded `nn.Linear(d_in, d_out, bias)`.
pub(crate) fn linear(d_in: usize, d_out: usize, bias: bool, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).with_bias(bias).init(device)
}

/// Blocks a one-row product is cut into on the flex backend (see [`project`]).
const ROW_BLOCKS: usize = 8;

/// The smallest one-row product (`K x N` weights) worth cutting: smaller ones take longer in
/// blocks than whole (measured on the mid preset's decode step, where none reaches it).
const BLOCKED_MIN: usize = 1 << 22;

/// `x W + b`, as `Linear::forward`, with a decode step's single row spread over the cores.
///
/// On the flex backend a `[1, K] x [K, N]` product is a gemv that the `gemm` crate (0.19,
/// `gemm-common` `gemm.rs`, the `m <= 1` branches) runs on the calling thread alone whatever
/// parallelism it is handed, so one core streams all the weights of a decode step. Cut into
/// [`ROW_BLOCKS`] blocks of consecutive weight rows (`[T, K / T, N]`, a view, no copy), it is a
/// batched product that burn-flex (0.22.1, `matmul_batched_gemm`) runs on rayon's workers, each
/// block read front to back; the `T` partial rows are then summed. Row blocks rather than
/// column tiles: a column tile reads short strided runs, which measured no faster than one
/// core. The blocks are fixed by the shape, not the thread count, so the values do not depend
/// on the machine; they differ from the uncut product by float summation order only.
///
/// Products of several rows on flex go to a system BLAS where one is open, else to the `gemm`
/// crate into an uncleared output ([`crate::product`]).
///
/// A weight with a LoRA adapter (Burn's `apply_lora`) is not merged: `x W + s (x A) B`, as PEFT
/// computes a LoRA layer (`peft/tuners/lora/layer.py` @ 0.22.0, `Linear.forward`: the base
/// layer's output plus `lora_B(lora_A(x)) * scaling`). Merged, as `Param::val` would give it,
/// `x (W + s A B)` makes the merged weight a node of the graph, so the backward pass forms its
/// full `[in, out]` gradient `x^T g` (a product as large as the forward's) only to reduce it to
/// the factors', and every forward pass writes a copy of `W`. Factored, the frozen `W` gets no
/// gradient and the factors' come from `[L, rank]` products.
pub(crate) fn project(linear: &Linear, x: Tensor<2>) -> Tensor<2> {
    let bias = linear.bias.as_ref().map(|b| b.val());
    let Some(lora) = linear.weight.adapter() else {
        return product(x, linear.weight.val(), bias);
    };
    let (a, b) = (lora.a.val(), lora.b.val());
    // As Burn's merge does, the frozen base at the factors' dtype.
    let w = match linear.weight.base() {
        w if w.dtype() != a.dtype() => w.cast(a.dtype()),
        w => w,
    };
    let low = x.clone().matmul(a).matmul(b).mul_scalar(lora.scale);
    product(x, w, bias) + low
}

/// `x W + b` (`W: [K, N]`) through the BLAS, by row blocks, or as `Linear::forward` computes it.
fn product(x: Tensor<2>, w: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<2> {
    let [k, n] = w.dims();
    if let Some(engine) = crate::product::for_product(&x, k, n) {
        return engine.product(x, w, bias);
    }
    if !by_blocks(&x, k, k * n) {
        return burn::tensor::module::linear(x, w, bias);
    }
    let t = ROW_BLOCKS;
    let parts = x.reshape([1, t, k / t]).swap_dims(0, 1).matmul(w.reshape([t, k / t, n]));
    let out = parts.sum_dim(0).reshape([1, n]);
    match bias {
        Some(b) => out + b.unsqueeze(),
        None => out,
    }
}

/// `x E^T` for `E: [N, K]` (the tied LM head), a single row spread over the cores as in
/// [`project`]: here by blocks of consecutive rows of `E`, each a block of the outputs, so every
/// output is the dot product the uncut product computes.
pub(crate) fn times_transposed(x: Tensor<2>, e: Tensor<2>) -> Tensor<2> {
    let [n, k] = e.dims();
    if let Some(engine) = crate::product::for_product(&x, k, n) {
        return engine.product(x, e.transpose(), None);
    }
    if !by_blocks(&x, n, k * n) {
        return x.matmul(e.transpose());
    }
    let t = ROW_BLOCKS;
    x.unsqueeze::<3>().matmul(e.reshape([t, n / t, k]).swap_dims(1, 2)).reshape([1, n])
}

/// Whether a product of `x` and `size` weights goes by blocks: one row (a decode step; training
/// products have many) on flex without autodiff, at least [`BLOCKED_MIN`] weights, `cut` rows
/// divisible into the blocks.
fn by_blocks(x: &Tensor<2>, cut: usize, size: usize) -> bool {
    x.dims()[0] == 1 && size >= BLOCKED_MIN && cut.is_multiple_of(ROW_BLOCKS) && crate::device::plain_flex(&x.device())
}

/// RMSNorm in f32: `w * x / sqrt(mean(x^2) + eps)` (Qwen2.5-ViT hard-codes eps 1e-6), computed
/// by `fused::rms_norm`.
#[derive(Module, Debug)]
pub struct RmsNorm {
    /// Gain.
    pub weight: Param<Tensor<1>>,
    /// Epsilon.
    pub eps: f64,
}

impl RmsNorm {
    /// An unloaded norm of `dim` channels.
    pub(crate) fn skeleton(dim: usize, eps: f64, device: &Device) -> Self {
        RmsNorm { weight: Initializer::Ones.init([dim], device), eps }
    }

    /// # Shapes
    /// `[.., dim] -> [.., dim]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        crate::fused::rms_norm(x, self.weight.val(), self.eps)
    }
}

/// The SwiGLU MLP of both towers, `down(silu(gate(x)) * up(x))` (`Qwen2MLP`,
/// `Qwen2_5_VLMLP`): with biases in the vision tower, without in the language model.
#[derive(Module, Debug)]
pub struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl Mlp {
    /// An unloaded MLP of width `d` and inner width `inner`.
    pub(crate) fn skeleton(d: usize, inner: usize, bias: bool, device: &Device) -> Self {
        Mlp {
            gate_proj: linear(d, inner, bias, device),
            up_proj: linear(d, inner, bias, device),
            down_proj: linear(inner, d, bias, device),
        }
    }

    /// # Shapes
    /// `[L, d] -> [L, d]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let inner = crate::fused::swiglu(project(&self.gate_proj, x.clone()), project(&self.up_proj, x));
        project(&self.down_proj, inner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::max_diff;
    use burn::module::{Lora, ModuleMapper};

    fn random<const D: usize>(shape: [usize; D], seed: u64) -> Tensor<D> {
        crate::test_support::random(shape, seed, &Device::flex())
    }

    #[test]
    fn a_row_by_blocks_is_the_linear_layers_product() {
        // 2048 x 2048 weights go by blocks; 2047 rows (not divisible), 1024 x 2048 (under the
        // size) and 3 rows of input as Linear does.
        for (rows, k, n, bias) in [
            (1, 2048, 2048, true),
            (1, 2048, 2048, false),
            (1, 2047, 2048, true),
            (1, 1024, 2048, true),
            (3, 2048, 2048, true),
        ] {
            let mut layer = linear(k, n, bias, &Device::flex());
            layer.weight = Param::from_tensor(random([k, n], 1));
            layer.bias = bias.then(|| Param::from_tensor(random([n], 2)));
            let x = random([rows, k], 3);
            let want = layer.forward(x.clone());
            let scale = want.clone().abs().max().into_scalar::<f32>();
            let d = max_diff(project(&layer, x), want) / scale;
            assert!(d < 1e-5, "{rows} x {k} x {n}, bias {bias}: {d}");
        }
    }

    /// Gives every `[rows, cols]` parameter random values (Burn starts LoRA's `B` at zero, which
    /// would leave the low-rank term out of the comparison).
    struct Randomise {
        shape: [usize; 2],
        seed: u64,
    }

    impl ModuleMapper for Randomise {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if param.dims()[..] != self.shape[..] {
                return param;
            }
            let (id, t, mapper) = param.consume();
            let values = crate::test_support::random(self.shape, self.seed, &t.device()).reshape(t.dims());
            Param::from_mapped_value(id, values.set_require_grad(t.is_require_grad()), mapper)
        }
    }

    #[test]
    fn an_adapted_projection_gives_the_merged_weights_values_and_gradients() {
        let device = Device::flex().autodiff();
        let (k, n, rank) = (96, 40, 4);
        let mut layer = linear(k, n, true, &device);
        layer.weight = Param::from_tensor(crate::test_support::random([k, n], 1, &device));
        layer.bias = Some(Param::from_tensor(crate::test_support::random([n], 2, &device)));
        let layer = layer.apply_lora(Lora::new(rank, 8.0)).map(&mut Randomise { shape: [rank, n], seed: 3 });
        let lora = layer.weight.adapter().expect("an adapter on the weight");
        // `apply_lora` freezes the weight and the bias.
        assert!(!layer.weight.base().is_require_grad());
        let x = crate::test_support::random([5, k], 4, &device).require_grad();
        let g = crate::test_support::random([5, n], 5, &device);
        let run = |out: Tensor<2>| {
            let grads = (out.clone() * g.clone()).sum().backward();
            let of = |t: Tensor<2>| t.grad(&grads).expect("a gradient");
            (out, [of(x.clone()), of(lora.a.val()), of(lora.b.val())])
        };
        let merged = burn::tensor::module::linear(x.clone(), layer.weight.val(), layer.bias.as_ref().map(|b| b.val()));
        let (want, want_grads) = run(merged);
        let (got, got_grads) = run(project(&layer, x.clone()));
        let rel = |a: Tensor<2>, b: Tensor<2>| max_diff(a, b.clone()) / b.abs().max().into_scalar::<f32>();
        assert!(rel(got, want) < 1e-5);
        for (what, (a, b)) in ["x", "lora_a", "lora_b"].iter().zip(got_grads.into_iter().zip(want_grads)) {
            let d = rel(a, b);
            assert!(d < 1e-5, "the gradient of {what}: {d}");
        }
    }

    #[test]
    fn a_row_times_a_transposed_table_by_blocks_is_the_plain_product() {
        let e = random([4096, 1024], 4);
        let x = random([1, 1024], 5);
        let got = times_transposed(x.clone(), e.clone());
        assert_eq!(got.dims(), [1, 4096]);
        let d = max_diff(got, x.matmul(e.transpose()));
        assert!(d < 1e-6, "{d}");
    }
}
