//! The Qwen2.5-ViT vision tower (transformers `modeling_qwen2_5_vl.py` @ 5.27.1,
//! `Qwen2_5_VisionTransformerPretrainedModel`): patch embedding, 2-D rotary, window attention
//! with full-attention blocks, SwiGLU MLPs with biases, the patch merger, and the reverse of the
//! window order.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;

use crate::attention::segment_attention;
use crate::config::VisionConfig;
use crate::export::{ExportPart, part};
use crate::fused::{gather, narrow, rotary};
use crate::keys::{PATCH_EMBED, StoredShapes};
use crate::layers::{Mlp, RmsNorm, linear, project};
use crate::positions::{vision_rotary_ids, window_layout};
use crate::weights::{contiguous_transpose, param};

/// The patch embedding: the Conv3d with stride = kernel, run as a matrix product of the
/// flattened patches, `proj.weight` `[C * T * P * P, hidden]` (`Qwen2_5_VisionPatchEmbed`).
#[derive(Module, Debug)]
pub struct PatchEmbed {
    proj: Linear,
}

/// A vision block's attention: fused `qkv` and the output `proj`, both with biases.
#[derive(Module, Debug)]
pub struct VisionAttention {
    qkv: Linear,
    proj: Linear,
}

/// One vision block.
#[derive(Module, Debug)]
pub struct VisionBlock {
    norm1: RmsNorm,
    norm2: RmsNorm,
    attn: VisionAttention,
    mlp: Mlp,
}

/// The patch merger: RMSNorm, then `nn.Sequential(Linear, GELU, Linear)` over each 2x2 group
/// of patches. `mlp` keeps the Sequential's indices (0 and 2; the GELU at 1 has no weights), so
/// the paths are the checkpoint's `merger.mlp.0` / `merger.mlp.2`.
#[derive(Module, Debug)]
pub struct PatchMerger {
    ln_q: RmsNorm,
    mlp: Vec<Option<Linear>>,
}

impl PatchMerger {
    /// # Shapes
    /// `[M, hidden * merge^2] -> [M, out_hidden_size]`
    fn project(&self, x: Tensor<2>) -> Tensor<2> {
        let [Some(fc1), None, Some(fc2)] = &self.mlp[..] else { unreachable!("built as [Linear, GELU, Linear]") };
        project(fc2, gelu(project(fc1, x)))
    }
}

/// The vision tower.
#[derive(Module, Debug)]
pub struct VisionTower {
    patch_embed: PatchEmbed,
    blocks: Vec<VisionBlock>,
    merger: PatchMerger,
    heads: usize,
    hidden: usize,
    merge: usize,
    patch: usize,
    temporal: usize,
    in_channels: usize,
    window: usize,
    full_attention: Vec<usize>,
}

impl VisionTower {
    /// The tower of `cfg` with unloaded parameters (see [`crate::layers`]).
    pub fn skeleton(cfg: &VisionConfig, device: &Device) -> Self {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        let k = cfg.in_channels * cfg.temporal_patch_size * cfg.patch_size * cfg.patch_size;
        let block = || VisionBlock {
            norm1: RmsNorm::skeleton(h, 1e-6, device),
            norm2: RmsNorm::skeleton(h, 1e-6, device),
            attn: VisionAttention { qkv: linear(h, 3 * h, true, device), proj: linear(h, h, true, device) },
            mlp: Mlp::skeleton(h, i, true, device),
        };
        let m = h * cfg.spatial_merge_size * cfg.spatial_merge_size;
        VisionTower {
            patch_embed: PatchEmbed { proj: linear(k, h, false, device) },
            blocks: (0..cfg.depth).map(|_| block()).collect(),
            merger: PatchMerger {
                ln_q: RmsNorm::skeleton(h, 1e-6, device),
                mlp: vec![Some(linear(m, m, true, device)), None, Some(linear(m, cfg.out_hidden_size, true, device))],
            },
            heads: cfg.num_heads,
            hidden: h,
            merge: cfg.spatial_merge_size,
            patch: cfg.patch_size,
            temporal: cfg.temporal_patch_size,
            in_channels: cfg.in_channels,
            window: cfg.window_size,
            full_attention: cfg.fullatt_block_indexes.clone(),
        }
    }

    /// The patch embedding's stored Conv3d shape `[hidden, C, T, P, P]`.
    pub fn patch_embed_shape(&self) -> [usize; 5] {
        [self.hidden, self.in_channels, self.temporal, self.patch, self.patch]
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
        let w = self.patch_embed.proj.weight.val().transpose();
        let depth = Tensor::<2>::from_data(TensorData::new(depth, [self.hidden, block]), &w.device());
        self.patch_embed.proj.weight = param(PATCH_EMBED, contiguous_transpose(Tensor::cat(vec![w, depth], 1)));
        self.in_channels = 4;
        self
    }

    /// This tower's export parts under `prefix`, a block each (see [`crate::qwen_vl::QwenVl::export_parts`]).
    pub(crate) fn export_parts<'a>(
        &'a self,
        prefix: &str,
        stored: &StoredShapes,
        out: &mut Vec<Box<dyn ExportPart + 'a>>,
    ) {
        out.push(part(&self.patch_embed, format!("{prefix}patch_embed."), stored));
        for (i, block) in self.blocks.iter().enumerate() {
            out.push(part(block, format!("{prefix}blocks.{i}."), stored));
        }
        out.push(part(&self.merger, format!("{prefix}merger."), stored));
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
        let order: Vec<usize> =
            layout.window_index.iter().flat_map(|&m| (0..unit).map(move |j| m * unit + j)).collect();
        let cos =
            gather(Tensor::<2>::from_data(TensorData::new(cos, [n, hd]), &device), 0, &order).unsqueeze_dim::<3>(1);
        let sin =
            gather(Tensor::<2>::from_data(TensorData::new(sin, [n, hd]), &device), 0, &order).unsqueeze_dim::<3>(1);
        let mut x = gather(project(&self.patch_embed.proj, pixel_values), 0, &order);
        let scale = (hd as f64).powf(-0.5);
        for (b, blk) in self.blocks.iter().enumerate() {
            let segments =
                if self.full_attention.contains(&b) { &layout.cu_seqlens } else { &layout.cu_window_seqlens };
            let qkv = project(&blk.attn.qkv, blk.norm1.forward(x.clone())).reshape([n, 3, self.heads, hd]);
            let third = |t: Tensor<4>, i: usize| narrow(t, 1, i, 1).reshape([n, self.heads, hd]);
            let (q, k, v) = (third(qkv.clone(), 0), third(qkv.clone(), 1), third(qkv, 2));
            let (q, k) = (rotary(q, &cos, &sin), rotary(k, &cos, &sin));
            // [heads, N, hd]
            let (q, k, v) = (q.swap_dims(0, 1), k.swap_dims(0, 1), v.swap_dims(0, 1));
            let attn = segment_attention(q, k, v, segments, scale).swap_dims(0, 1).reshape([n, self.hidden]);
            x = x + project(&blk.attn.proj, attn);
            x = x.clone() + blk.mlp.forward(blk.norm2.forward(x));
        }
        let m = n / unit;
        let merged = self.merger.project(self.merger.ln_q.forward(x).reshape([m, self.hidden * unit]));
        // Back to raster order: out[window_index[i]] = merged[i].
        let mut inverse = vec![0; m];
        for (i, &w) in layout.window_index.iter().enumerate() {
            inverse[w] = i;
        }
        gather(merged, 0, &inverse)
    }
}
