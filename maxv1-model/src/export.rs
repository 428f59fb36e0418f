//! Writing checkpoints back in the HuggingFace layout: the same keys (hub spelling), the same
//! `[out, in]` PyTorch orientation of linear weights and the same Conv3d shape of the patch
//! embedding as the files we load, so `Qwen2_5_VLForConditionalGeneration.from_pretrained` reads
//! what maxv1 fine-tuned. Also the random initialisation of a checkpoint from its config (the
//! built-in `tiny` model).

use std::path::Path;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use safetensors::Dtype;
use safetensors::tensor::TensorView;

use crate::config::QwenVlConfig;
use crate::error::{ModelError, Result};
use crate::keys::{ModulePath, StoredShapes};
use crate::qwen_vl::QwenVl;
use crate::weights::transpose;

/// One tensor by its checkpoint key, row-major f32.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    /// Key (hub spelling).
    pub key: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: Vec<f32>,
}

/// Appends every parameter of `module` under `prefix` as the checkpoint stores it (see
/// [`crate::keys`]): hub-spelled keys, linear weights transposed to PyTorch's `[out, in]`, LoRA
/// adapters merged into their weights.
pub fn tensors_of<M: Module>(module: &M, prefix: &str, stored: &StoredShapes, out: &mut Vec<NamedTensor>) {
    let mut e = Exporter { prefix, stored, path: ModulePath::default(), out, values: true };
    module.clone().materialize().visit(&mut e);
}

/// Every parameter's checkpoint key and stored shape under `prefix`, in the module's order;
/// unloaded parameters stay unloaded.
pub fn layout_of<M: Module>(module: &M, prefix: &str, stored: &StoredShapes) -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    module.visit(&mut Exporter { prefix, stored, path: ModulePath::default(), out: &mut out, values: false });
    out.into_iter().map(|t| (t.key, t.shape)).collect()
}

/// The walk of [`tensors_of`] and (without `values`, reading only shapes) [`layout_of`].
struct Exporter<'a> {
    prefix: &'a str,
    stored: &'a StoredShapes,
    path: ModulePath,
    out: &'a mut Vec<NamedTensor>,
    values: bool,
}

impl ModuleVisitor for Exporter<'_> {
    fn enter_module(&mut self, name: &str, container: &str) {
        self.path.enter(name, container);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let (key, linear) = (self.path.key(self.prefix), self.path.is_linear_weight());
        let (dims, data) = if self.values {
            let t = param.val();
            let dims = t.dims().to_vec();
            let data = t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 tensor data");
            match dims[..] {
                [d_in, d_out] if linear => (dims, transpose(&data, d_in, d_out)),
                _ => (dims, data),
            }
        } else {
            (param.lazy_shape().to_vec(), Vec::new())
        };
        let shape = self.stored.of(&key, &dims, linear);
        self.out.push(NamedTensor { key, shape, data });
    }
}

/// Storage precision of a written checkpoint (`save_dtype` of a training run).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SaveDtype {
    /// Exact: a run resumed from it continues bit for bit.
    #[default]
    F32,
    /// Half the size, the hub's precision; rounded to nearest even.
    Bf16,
}

impl std::str::FromStr for SaveDtype {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<SaveDtype> {
        match s {
            "f32" => Ok(SaveDtype::F32),
            "bf16" => Ok(SaveDtype::Bf16),
            _ => Err(ModelError::Backend(format!("unknown save dtype '{s}' (expected f32 or bf16)"))),
        }
    }
}

impl SaveDtype {
    /// Bytes of `tensors` stored in this precision.
    pub fn bytes_of(self, tensors: &[NamedTensor]) -> u64 {
        let width = match self {
            SaveDtype::F32 => 4,
            SaveDtype::Bf16 => 2,
        };
        tensors.iter().map(|t| (t.data.len() * width) as u64).sum()
    }
}

/// f32 -> bf16 with round-to-nearest-even (as PyTorch's `.to(torch.bfloat16)`); NaN stays NaN.
pub fn f32_to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) as u16) | 0x40;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    ((bits + round) >> 16) as u16
}

/// Writes `tensors` to one safetensors file, atomically (a temporary file renamed into place).
pub fn save_safetensors(path: &Path, tensors: &[NamedTensor], dtype: SaveDtype) -> Result<()> {
    let io = |e: std::io::Error| ModelError::BadConfig { path: path.to_path_buf(), reason: e.to_string() };
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|t| match dtype {
            SaveDtype::F32 => t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            SaveDtype::Bf16 => t.data.iter().flat_map(|&v| f32_to_bf16(v).to_le_bytes()).collect(),
        })
        .collect();
    let st_dtype = match dtype {
        SaveDtype::F32 => Dtype::F32,
        SaveDtype::Bf16 => Dtype::BF16,
    };
    let mut views = Vec::with_capacity(tensors.len());
    for (t, b) in tensors.iter().zip(&bytes) {
        let view = TensorView::new(st_dtype, t.shape.clone(), b).map_err(|e| ModelError::BadConfig {
            path: path.to_path_buf(),
            reason: format!("tensor '{}': {e}", t.key),
        })?;
        views.push((t.key.clone(), view));
    }
    let mut meta = std::collections::HashMap::new();
    meta.insert("format".to_string(), "pt".to_string());
    maxv1_durable::write_via(path, |tmp| {
        safetensors::serialize_to_file(views, Some(meta), tmp).map_err(std::io::Error::other)
    })
    .map_err(io)
}

/// Writes `tensors` as HuggingFace shards of at most about `shard_bytes` each:
/// `model-0000i-of-0000n.safetensors` and `model.safetensors.index.json` (the `weight_map` that
/// transformers and [`crate::weights::Weights::open`] read). One tensor larger than
/// `shard_bytes` gets a shard of its own. Returns the shard paths.
pub fn save_sharded(
    dir: &Path,
    tensors: &[NamedTensor],
    dtype: SaveDtype,
    shard_bytes: u64,
) -> Result<Vec<std::path::PathBuf>> {
    let mut groups: Vec<Vec<NamedTensor>> = vec![Vec::new()];
    let mut size = 0u64;
    for t in tensors {
        let b = dtype.bytes_of(std::slice::from_ref(t));
        if size > 0 && size + b > shard_bytes {
            groups.push(Vec::new());
            size = 0;
        }
        size += b;
        groups.last_mut().expect("one group").push(t.clone());
    }
    let n = groups.len();
    let mut weight_map = serde_json::Map::new();
    let mut paths = Vec::with_capacity(n);
    for (i, g) in groups.iter().enumerate() {
        let name = format!("model-{:05}-of-{n:05}.safetensors", i + 1);
        let path = dir.join(&name);
        save_safetensors(&path, g, dtype)?;
        for t in g {
            weight_map.insert(t.key.clone(), name.clone().into());
        }
        paths.push(path);
    }
    let total = dtype.bytes_of(tensors);
    let index = serde_json::json!({ "metadata": { "total_size": total }, "weight_map": weight_map });
    let path = dir.join("model.safetensors.index.json");
    let io = |e: std::io::Error| ModelError::BadConfig { path: path.clone(), reason: e.to_string() };
    maxv1_durable::write(&path, serde_json::to_string_pretty(&index).expect("json").as_bytes()).map_err(io)?;
    Ok(paths)
}

/// Every tensor key and stored shape of a Qwen2.5-VL checkpoint with this config, in the
/// model's order: a walk over the unloaded module tree.
pub fn hf_layout(cfg: &QwenVlConfig) -> Vec<(String, Vec<usize>)> {
    let skeleton = QwenVl::skeleton(&cfg.vision, &cfg.text, &Device::flex());
    layout_of(&skeleton, "", &skeleton.stored_shapes())
}

/// Standard normal samples (Box-Muller; `rand` 0.10 has no normal distribution of its own).
pub fn normal(rng: &mut impl rand::Rng, n: usize, std: f32) -> Vec<f32> {
    use rand::RngExt;
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let u1: f64 = rng.random_range(f64::EPSILON..1.0);
        let u2: f64 = rng.random();
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        out.push((r * a.cos()) as f32 * std);
        out.push((r * a.sin()) as f32 * std);
    }
    out.truncate(n);
    out
}

/// A random checkpoint as transformers' `_init_weights` draws one: linear and embedding weights
/// from N(0, 0.02), biases 0, norm gains 1. Deterministic for a seed.
pub fn random_weights(cfg: &QwenVlConfig, seed: u64) -> Vec<NamedTensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    hf_layout(cfg)
        .into_iter()
        .map(|(key, shape)| {
            let n = shape.iter().product();
            let is_norm = key.contains("norm") || key.contains("ln_q");
            let data = if is_norm {
                vec![1.0; n]
            } else if key.ends_with(".bias") {
                vec![0.0; n]
            } else {
                normal(&mut rng, n, 0.02)
            };
            NamedTensor { key, shape, data }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounding_is_nearest_even() {
        assert_eq!(f32_to_bf16(1.0), 0x3F80);
        // 1 + 2^-8 lies halfway between two bf16 values: ties go to the even mantissa (1.0).
        assert_eq!(f32_to_bf16(1.0 + 1.0 / 256.0), 0x3F80);
        // 1 + 3 * 2^-8 is halfway too: rounds up to the even 1 + 2^-6.
        assert_eq!(f32_to_bf16(1.0 + 3.0 / 256.0), 0x3F82);
        assert_eq!(f32_to_bf16(-2.5), 0xC020);
        assert!(f32::from_bits((f32_to_bf16(f32::NAN) as u32) << 16).is_nan());
    }

    #[test]
    fn normal_samples_have_the_asked_spread() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let v = normal(&mut rng, 20_001, 0.5);
        assert_eq!(v.len(), 20_001);
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.len() as f32;
        assert!(mean.abs() < 0.02 && (var.sqrt() - 0.5).abs() < 0.01, "{mean} {}", var.sqrt());
    }
}
