//! The Qwen2.5-ViT vision tower (transformers `modeling_qwen2_5_vl.py` @ 5.27.1,
//! `Qwen2_5_VisionTransformerPretrainedModel`): patch embedding, 2-D rotary, window attention
//! with full-attention blocks, SwiGLU MLPs with biases, the patch merger, and the reverse of the
//! window order.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::{gelu, silu};
use burn::tensor::{DType, Device, FloatDType, Int, Tensor, TensorData};
use rand::SeedableRng;

use crate::attention::segment_attention;
use crate::config::VisionConfig;
use crate::error::Result;
use crate::export::{NamedTensor, push, push_linear};
use crate::positions::{vision_rotary_ids, window_layout};
use crate::weights::{Weights, contiguous_transpose, param};

const PATCH_EMBED: &str = "visual.patch_embed.proj.weight";

/// RMSNorm in f32: `w * x / sqrt(mean(x^2) + eps)` (Qwen2.5-ViT hard-codes eps 1e-6).
#[derive(Module, Debug)]
pub struct RmsNorm {
    /// Gain.
    pub weight: Param<Tensor<1>>,
    /// Epsilon.
    pub eps: f64,
}

impl RmsNorm {
    /// Loads `key.weight`.
    pub fn load(w: &mut Weights, key: &str, dim: usize, eps: f64, device: &Device) -> Result<Self> {
        Ok(RmsNorm { weight: w.param(&format!("{key}.weight"), [dim], device)?, eps })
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

/// One vision block.
#[derive(Module, Debug)]
pub struct VisionBlock {
    norm1: RmsNorm,
    norm2: RmsNorm,
    qkv: Linear,
    proj: Linear,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

/// The vision tower.
#[derive(Module, Debug)]
pub struct VisionTower {
    /// Patch embedding as a matrix `[3 * t * p * p, hidden]` (the Conv3d with stride = kernel).
    patch_embed: Param<Tensor<2>>,
    blocks: Vec<VisionBlock>,
    ln_q: RmsNorm,
    mlp0: Linear,
    mlp2: Linear,
    heads: usize,
    hidden: usize,
    merge: usize,
    patch: usize,
    temporal: usize,
    in_channels: usize,
    window: usize,
    full_attention: Vec<usize>,
}

/// `[-x2, x1]` over the last axis (the half-split, NeoX, rotary layout).
pub(crate) fn rotate_half(x: Tensor<3>) -> Tensor<3> {
    let [n, h, d] = x.dims();
    let a = x.clone().narrow(2, 0, d / 2);
    let b = x.narrow(2, d / 2, d / 2);
    Tensor::cat(vec![b.neg(), a], 2).reshape([n, h, d])
}

impl VisionTower {
    /// Loads `visual.*` from a checkpoint.
    pub fn load(w: &mut Weights, cfg: &VisionConfig, device: &Device) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        let k = cfg.in_channels * cfg.temporal_patch_size * cfg.patch_size * cfg.patch_size;
        let conv: Tensor<5> =
            w.take(PATCH_EMBED, [h, cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size, cfg.patch_size], device)?;
        let mut blocks = Vec::with_capacity(cfg.depth);
        for b in 0..cfg.depth {
            let p = |s: &str| format!("visual.blocks.{b}.{s}");
            blocks.push(VisionBlock {
                norm1: RmsNorm::load(w, &p("norm1"), h, 1e-6, device)?,
                norm2: RmsNorm::load(w, &p("norm2"), h, 1e-6, device)?,
                qkv: w.linear(&p("attn.qkv"), h, 3 * h, true, device)?,
                proj: w.linear(&p("attn.proj"), h, h, true, device)?,
                gate_proj: w.linear(&p("mlp.gate_proj"), h, i, true, device)?,
                up_proj: w.linear(&p("mlp.up_proj"), h, i, true, device)?,
                down_proj: w.linear(&p("mlp.down_proj"), i, h, true, device)?,
            });
        }
        let m = h * cfg.spatial_merge_size * cfg.spatial_merge_size;
        Ok(VisionTower {
            patch_embed: param(PATCH_EMBED, contiguous_transpose(conv.reshape([h, k]))),
            blocks,
            ln_q: RmsNorm::load(w, "visual.merger.ln_q", h, 1e-6, device)?,
            mlp0: w.linear("visual.merger.mlp.0", m, m, true, device)?,
            mlp2: w.linear("visual.merger.mlp.2", m, cfg.out_hidden_size, true, device)?,
            heads: cfg.num_heads,
            hidden: h,
            merge: cfg.spatial_merge_size,
            patch: cfg.patch_size,
            temporal: cfg.temporal_patch_size,
            in_channels: cfg.in_channels,
            window: cfg.window_size,
            full_attention: cfg.fullatt_block_indexes.clone(),
        })
    }

    /// Input channels of the patch embedding (3, or 4 with the depth channel).
    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    /// Adds a fourth (depth) input channel to the patch embedding for RGB-D input (the paper's
    /// LiDAR ablation). The checkpoint's RGB weights are kept; the depth weights are
    /// Xavier-uniform initialised from `seed` with the fan-in and fan-out of the 4-channel
    /// Conv3d, `U(+-sqrt(6 / (fan_in + fan_out)))`. A patch row is laid out channel-major
    /// (`c * t*p*p + ti * p*p + ...`, the Conv3d's `[C, T, P, P]` flattened), so the depth block
    /// is appended after the three colour blocks and its `t` temporal copies see the same
    /// (duplicated) depth frame, as the colour channels do.
    pub fn with_depth_channel(mut self, seed: u64) -> Self {
        assert_eq!(self.in_channels, 3, "the patch embedding already has {} channels", self.in_channels);
        let block = self.temporal * self.patch * self.patch;
        let fan_in = 4 * block;
        let fan_out = self.hidden * block;
        let bound = (6.0 / (fan_in + fan_out) as f64).sqrt() as f32;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let depth: Vec<f32> =
            (0..block * self.hidden).map(|_| rand::RngExt::random_range(&mut rng, -bound..bound)).collect();
        // Built as the Conv3d's [hidden, 4 * block] and transposed, as a loaded 4-channel
        // checkpoint is, so a saved and reloaded RGB-D tower computes bit for bit the same.
        let w = self.patch_embed.val().transpose();
        let depth = Tensor::<2>::from_data(TensorData::new(depth, [self.hidden, block]), &w.device());
        self.patch_embed = param(PATCH_EMBED, contiguous_transpose(Tensor::cat(vec![w, depth], 1)));
        self.in_channels = 4;
        self
    }

    /// Appends this tower's tensors in the checkpoint's layout and key spelling.
    pub fn export(&self, out: &mut Vec<NamedTensor>) {
        let (h, p) = (self.hidden, self.patch);
        push(out, PATCH_EMBED, self.patch_embed.val().transpose().reshape([h, self.in_channels, self.temporal, p, p]));
        for (b, blk) in self.blocks.iter().enumerate() {
            let k = |s: &str| format!("visual.blocks.{b}.{s}");
            push(out, &k("norm1.weight"), blk.norm1.weight.val());
            push(out, &k("norm2.weight"), blk.norm2.weight.val());
            push_linear(out, &k("attn.qkv"), &blk.qkv);
            push_linear(out, &k("attn.proj"), &blk.proj);
            push_linear(out, &k("mlp.gate_proj"), &blk.gate_proj);
            push_linear(out, &k("mlp.up_proj"), &blk.up_proj);
            push_linear(out, &k("mlp.down_proj"), &blk.down_proj);
        }
        push(out, "visual.merger.ln_q.weight", self.ln_q.weight.val());
        push_linear(out, "visual.merger.mlp.0", &self.mlp0);
        push_linear(out, "visual.merger.mlp.2", &self.mlp2);
    }

    /// The merged vision tokens, images concatenated in raster order.
    ///
    /// # Shapes
    /// - `pixel_values`: `[N, 3 * t * p * p]` (from [`crate::preprocess::preprocess`])
    /// - returns `[N / merge^2, out_hidden_size]`
    pub fn forward(&self, pixel_values: Tensor<2>, grids: &[[u32; 3]]) -> Tensor<2> {
        let device = pixel_values.device();
        let [n, _] = pixel_values.dims();
        let unit = self.merge * self.merge;
        let hd = self.hidden / self.heads;
        let layout = window_layout(grids, self.merge as u32, self.patch as u32, self.window as u32);
        // 2-D rotary: inv_freq over head_dim / 2, (h, w) halves, emb = [f | f].
        let dim = hd / 2;
        let inv: Vec<f64> = (0..dim / 2).map(|k| 1.0 / 10000f64.powf(2.0 * k as f64 / dim as f64)).collect();
        let ids = vision_rotary_ids(grids, self.merge as u32);
        let mut cos = Vec::with_capacity(n * hd);
        let mut sin = Vec::with_capacity(n * hd);
        for [ph, pw] in &ids {
            // Products and cos/sin in f32, as transformers computes them.
            let f: Vec<f32> =
                inv.iter().map(|&v| *ph as f32 * v as f32).chain(inv.iter().map(|&v| *pw as f32 * v as f32)).collect();
            for _ in 0..2 {
                cos.extend(f.iter().map(|x| x.cos()));
                sin.extend(f.iter().map(|x| x.sin()));
            }
        }
        // Window order: merged token window_index[i] goes to place i (with its 4 patches).
        let patch_order: Vec<i64> =
            layout.window_index.iter().flat_map(|&m| (0..unit).map(move |j| (m * unit + j) as i64)).collect();
        let order = Tensor::<1, Int>::from_data(TensorData::new(patch_order, [n]), &device);
        let cos = Tensor::<2>::from_data(TensorData::new(cos, [n, hd]), &device)
            .select(0, order.clone())
            .unsqueeze_dim::<3>(1);
        let sin = Tensor::<2>::from_data(TensorData::new(sin, [n, hd]), &device)
            .select(0, order.clone())
            .unsqueeze_dim::<3>(1);
        let mut x = pixel_values.matmul(self.patch_embed.val()).select(0, order);
        let scale = (hd as f64).powf(-0.5);
        for (b, blk) in self.blocks.iter().enumerate() {
            let segments =
                if self.full_attention.contains(&b) { &layout.cu_seqlens } else { &layout.cu_window_seqlens };
            let qkv = blk.qkv.forward(blk.norm1.forward(x.clone())).reshape([n, 3, self.heads, hd]);
            let q = qkv.clone().narrow(1, 0, 1).reshape([n, self.heads, hd]);
            let k = qkv.clone().narrow(1, 1, 1).reshape([n, self.heads, hd]);
            let v = qkv.narrow(1, 2, 1).reshape([n, self.heads, hd]);
            let q = q.clone() * cos.clone() + rotate_half(q) * sin.clone();
            let k = k.clone() * cos.clone() + rotate_half(k) * sin.clone();
            // [heads, N, hd]
            let (q, k, v) = (q.swap_dims(0, 1), k.swap_dims(0, 1), v.swap_dims(0, 1));
            let attn = segment_attention(q, k, v, segments, scale).swap_dims(0, 1).reshape([n, self.hidden]);
            x = x + blk.proj.forward(attn);
            let h = blk.norm2.forward(x.clone());
            x = x + blk.down_proj.forward(silu(blk.gate_proj.forward(h.clone())) * blk.up_proj.forward(h));
        }
        let m = n / unit;
        let merged = self.mlp2.forward(gelu(self.mlp0.forward(self.ln_q.forward(x).reshape([m, self.hidden * unit]))));
        // Back to raster order: out[window_index[i]] = merged[i].
        let mut inverse = vec![0i64; m];
        for (i, &w) in layout.window_index.iter().enumerate() {
            inverse[w] = i as i64;
        }
        merged.select(0, Tensor::<1, Int>::from_data(TensorData::new(inverse, [m]), &device))
    }
}
