//! Writing checkpoints back in the HuggingFace layout: the same keys (hub spelling), the same
//! `[out, in]` PyTorch orientation of linear weights and the same Conv3d shape of the patch
//! embedding as the files we load, so `Qwen2_5_VLForConditionalGeneration.from_pretrained` reads
//! what maxv1 fine-tuned. Also the random initialisation of a checkpoint from its config (the
//! built-in `tiny` model).

use std::borrow::Cow;
use std::io::Write;
use std::path::Path;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, bf16};
use rand::SeedableRng;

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

/// Every parameter's checkpoint key and stored shape under `prefix`, in the module's order, as
/// [`tensors_of`] exports them (LoRA factors left out: merging folds them into their weights);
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
        if !self.values && self.path.factor_key().is_some() {
            return;
        }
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
    /// Bytes of a tensor of `shape` stored in this precision.
    fn size_of(self, shape: &[usize]) -> u64 {
        let width = match self {
            SaveDtype::F32 => 4,
            SaveDtype::Bf16 => 2,
        };
        width * shape.iter().product::<usize>() as u64
    }

    /// Bytes of every tensor of `layout` (an [`ExportPart::layout`], [`hf_layout`]) stored in
    /// this precision.
    pub fn size_of_layout(self, layout: &[(String, Vec<usize>)]) -> u64 {
        layout.iter().map(|(_, shape)| self.size_of(shape)).sum()
    }

    /// The safetensors dtype name.
    fn name(self) -> &'static str {
        match self {
            SaveDtype::F32 => "F32",
            SaveDtype::Bf16 => "BF16",
        }
    }
}

/// f32 -> bf16 bits, rounded to nearest even as PyTorch's `.to(torch.bfloat16)` (NaN stays NaN):
/// the rounding of a tensor kept in bf16 on the device, so a saved model reads back as it ran.
pub fn f32_to_bf16(x: f32) -> u16 {
    bf16::from_f32(x).to_bits()
}

/// One part of a model's export (a submodule's tensors): its layout is known up front (for the
/// file headers) and its values are computed when the writer reaches it, so a checkpoint is
/// written holding one part's values at a time besides the model, never a host copy of the
/// whole model (15 GB in f32 for the 3B one).
pub trait ExportPart {
    /// The keys and stored shapes of [`ExportPart::tensors`], in order.
    fn layout(&self) -> Vec<(String, Vec<usize>)>;
    /// The tensors, LoRA adapters merged.
    fn tensors(&self) -> Vec<NamedTensor>;
}

/// `module`'s tensors under `prefix` as one [`ExportPart`].
pub fn part<'a, M: Module>(module: &'a M, prefix: String, stored: &StoredShapes) -> Box<dyn ExportPart + 'a> {
    Box::new(ModulePart { module, prefix, stored: stored.clone() })
}

struct ModulePart<'a, M> {
    module: &'a M,
    prefix: String,
    stored: StoredShapes,
}

impl<M: Module> ExportPart for ModulePart<'_, M> {
    fn layout(&self) -> Vec<(String, Vec<usize>)> {
        layout_of(self.module, &self.prefix, &self.stored)
    }
    fn tensors(&self) -> Vec<NamedTensor> {
        let mut out = Vec::new();
        tensors_of(self.module, &self.prefix, &self.stored, &mut out);
        out
    }
}

/// Writes `tensors` to one safetensors file, atomically (a temporary file renamed into place).
pub fn save_safetensors(path: &Path, tensors: &[NamedTensor], dtype: SaveDtype) -> Result<()> {
    write_file(path, &layout(tensors), &mut tensors.iter().map(Cow::Borrowed), dtype)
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
    write_shards(dir, &layout(tensors), &mut tensors.iter().map(Cow::Borrowed), dtype, shard_bytes)
}

/// Writes a model's weights into `dir` as transformers does: `model.safetensors` when they fit
/// in `shard_bytes`, else shards and their index ([`save_sharded`]), a part at a time.
pub fn save_model(
    dir: &Path,
    parts: &[Box<dyn ExportPart + '_>],
    dtype: SaveDtype,
    shard_bytes: u64,
) -> Result<Vec<std::path::PathBuf>> {
    let layout: Vec<(String, Vec<usize>)> = parts.iter().flat_map(|p| p.layout()).collect();
    let mut tensors = parts.iter().flat_map(|p| p.tensors()).map(Cow::Owned);
    if dtype.size_of_layout(&layout) <= shard_bytes {
        let path = dir.join("model.safetensors");
        write_file(&path, &layout, &mut tensors, dtype)?;
        return Ok(vec![path]);
    }
    write_shards(dir, &layout, &mut tensors, dtype, shard_bytes)
}

fn layout(tensors: &[NamedTensor]) -> Vec<(String, Vec<usize>)> {
    tensors.iter().map(|t| (t.key.clone(), t.shape.clone())).collect()
}

/// The tensors a file or shard writer takes in order: borrowed from a slice, or owned as each
/// [`ExportPart`] produces them.
type Tensors<'a> = dyn Iterator<Item = Cow<'a, NamedTensor>> + 'a;

fn write_shards(
    dir: &Path,
    layout: &[(String, Vec<usize>)],
    tensors: &mut Tensors<'_>,
    dtype: SaveDtype,
    shard_bytes: u64,
) -> Result<Vec<std::path::PathBuf>> {
    let mut groups: Vec<&[(String, Vec<usize>)]> = Vec::new();
    let (mut first, mut size) = (0, 0u64);
    for (i, (_, shape)) in layout.iter().enumerate() {
        let b = dtype.size_of(shape);
        if size > 0 && size + b > shard_bytes {
            groups.push(&layout[first..i]);
            (first, size) = (i, 0);
        }
        size += b;
    }
    groups.push(&layout[first..]);
    let n = groups.len();
    let mut weight_map = serde_json::Map::new();
    let mut paths = Vec::with_capacity(n);
    for (i, group) in groups.iter().enumerate() {
        let name = format!("model-{:05}-of-{n:05}.safetensors", i + 1);
        let path = dir.join(&name);
        write_file(&path, group, tensors, dtype)?;
        for (key, _) in group.iter() {
            weight_map.insert(key.clone(), name.clone().into());
        }
        paths.push(path);
    }
    let index =
        serde_json::json!({ "metadata": { "total_size": dtype.size_of_layout(layout) }, "weight_map": weight_map });
    let path = dir.join("model.safetensors.index.json");
    let io = |e: std::io::Error| ModelError::BadConfig { path: path.clone(), reason: e.to_string() };
    maxv1_durable::write(&path, serde_json::to_string_pretty(&index).expect("json").as_bytes()).map_err(io)?;
    Ok(paths)
}

/// One safetensors file of the tensors `layout` names, taken in order from `tensors` and
/// converted as they are written: the header (keys, dtypes, shapes, offsets; `"format": "pt"`
/// as PyTorch's files carry), padded to 8 bytes as the safetensors library pads it, then the
/// little-endian values.
fn write_file(path: &Path, layout: &[(String, Vec<usize>)], tensors: &mut Tensors<'_>, dtype: SaveDtype) -> Result<()> {
    let bad = |reason: String| ModelError::BadConfig { path: path.to_path_buf(), reason };
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), serde_json::json!({ "format": "pt" }));
    let mut offset = 0u64;
    for (key, shape) in layout {
        let end = offset + dtype.size_of(shape);
        let entry = serde_json::json!({ "dtype": dtype.name(), "shape": shape, "data_offsets": [offset, end] });
        if header.insert(key.clone(), entry).is_some() {
            return Err(bad(format!("tensor '{key}' is written twice")));
        }
        offset = end;
    }
    let mut header = serde_json::to_vec(&header).expect("json");
    header.resize(header.len().next_multiple_of(8), b' ');
    maxv1_durable::write_with(path, |w| {
        w.write_all(&(header.len() as u64).to_le_bytes())?;
        w.write_all(&header)?;
        for (key, shape) in layout {
            let t = tensors.next().ok_or_else(|| std::io::Error::other(format!("no values for tensor '{key}'")))?;
            if t.key != *key || t.shape != *shape || t.data.len() != shape.iter().product::<usize>() {
                return Err(std::io::Error::other(format!(
                    "tensor '{}' {:?} ({} values) where the layout has '{key}' {shape:?}",
                    t.key,
                    t.shape,
                    t.data.len()
                )));
            }
            write_values(w, &t.data, dtype)?;
        }
        Ok(())
    })
    .map_err(|e| bad(e.to_string()))
}

/// `values` in `dtype`, little-endian, through a small buffer (no byte copy of the tensor).
fn write_values(w: &mut dyn Write, values: &[f32], dtype: SaveDtype) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(1 << 16);
    for chunk in values.chunks(1 << 14) {
        buf.clear();
        match dtype {
            SaveDtype::F32 => chunk.iter().for_each(|v| buf.extend_from_slice(&v.to_le_bytes())),
            SaveDtype::Bf16 => chunk.iter().for_each(|&v| buf.extend_from_slice(&f32_to_bf16(v).to_le_bytes())),
        }
        w.write_all(&buf)?;
    }
    Ok(())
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
