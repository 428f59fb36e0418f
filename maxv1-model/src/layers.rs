//! The building blocks both towers of Qwen2.5-VL share (transformers `modeling_qwen2_5_vl.py`
//! @ 5.27.1): RMSNorm, the SwiGLU MLP and the half-split rotary layout, and the unloaded
//! ("skeleton") modules a checkpoint is loaded into.
//!
//! A skeleton's parameters are Burn's lazy parameters: they hold a shape and are never
//! allocated, so building the module tree of a 7B model costs nothing, and
//! [`crate::weights::Weights::load_module`] replaces each one by its checkpoint tensor.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::activation::silu;
use burn::tensor::{DType, Device, FloatDType, Tensor};

/// An unloaded `nn.Linear(d_in, d_out, bias)`.
pub(crate) fn linear(d_in: usize, d_out: usize, bias: bool, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).with_bias(bias).init(device)
}

/// RMSNorm in f32: `w * x / sqrt(mean(x^2) + eps)` (Qwen2.5-ViT hard-codes eps 1e-6).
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
        // As transformers: normalise in f32 whatever the model's precision (a bf16 mean of
        // squares over thousands of channels loses the small ones), then scale in that precision.
        let dtype = x.dtype();
        let x = if dtype == DType::F32 { x } else { x.cast(FloatDType::F32) };
        let rms = (x.clone().powi_scalar(2).mean_dim(D - 1).add_scalar(self.eps)).sqrt();
        let x = x.div(rms);
        let x = if dtype == DType::F32 { x } else { x.cast(FloatDType::from(dtype)) };
        x.mul(self.weight.val().unsqueeze())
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
        self.down_proj.forward(silu(self.gate_proj.forward(x.clone())) * self.up_proj.forward(x))
    }
}

/// `[-x2, x1]` over the last axis (the half-split, NeoX, rotary layout).
pub(crate) fn rotate_half(x: Tensor<3>) -> Tensor<3> {
    let [n, h, d] = x.dims();
    let a = x.clone().narrow(2, 0, d / 2);
    let b = x.narrow(2, d / 2, d / 2);
    Tensor::cat(vec![b.neg(), a], 2).reshape([n, h, d])
}

/// `x * cos + rotate_half(x) * sin`: a rotary embedding applied to `[L, heads, head_dim]`.
pub(crate) fn apply_rotary(x: Tensor<3>, cos: &Tensor<3>, sin: &Tensor<3>) -> Tensor<3> {
    x.clone() * cos.clone() + rotate_half(x) * sin.clone()
}
