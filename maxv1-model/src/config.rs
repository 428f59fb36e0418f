//! The checkpoint's `config.json`, in both forms (transformers `configuration_qwen2_5_vl.py`
//! @ 5.27.1 reads both): the hub's flat layout (text
//! keys at the top level, `rope_scaling` + `rope_theta`) and transformers 5.x's nested one
//! (`text_config`, `rope_parameters`), resolved into one architecture description.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Most layers (decoder layers, vision blocks) a configuration may name.
pub const MAX_LAYERS: usize = 1024;
/// Widest model (hidden size) a configuration may name.
pub const MAX_WIDTH: usize = 65_536;
/// Largest vocabulary a configuration may name.
pub const MAX_VOCAB: usize = 1 << 22;

/// The Qwen2 language model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TextConfig {
    /// Model width D.
    pub hidden_size: usize,
    /// Decoder layers.
    pub num_hidden_layers: usize,
    /// Query heads.
    pub num_attention_heads: usize,
    /// Key/value heads (GQA).
    pub num_key_value_heads: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// Embedding rows (more than the tokenizer's tokens).
    pub vocab_size: usize,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f64,
    /// RoPE base.
    pub rope_theta: f64,
    /// M-RoPE split of the head_dim / 2 frequencies over (t, h, w).
    pub mrope_section: [usize; 3],
    /// Longest context.
    pub max_position_embeddings: usize,
    /// `lm_head` shares the embedding.
    pub tie_word_embeddings: bool,
}

impl TextConfig {
    /// Per-head width.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

/// The Qwen2.5-ViT vision tower.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VisionConfig {
    /// Blocks.
    pub depth: usize,
    /// Width.
    pub hidden_size: usize,
    /// Heads.
    pub num_heads: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// Patch side (14).
    pub patch_size: usize,
    /// Frames per temporal patch (2).
    pub temporal_patch_size: usize,
    /// Merge side (2).
    pub spatial_merge_size: usize,
    /// Window side in pixels (112).
    pub window_size: usize,
    /// Blocks with full attention.
    pub fullatt_block_indexes: Vec<usize>,
    /// Width of the merged tokens (= the LLM width).
    pub out_hidden_size: usize,
    /// Input channels (3; 4 for RGB-D).
    pub in_channels: usize,
}

/// A Qwen2.5-VL (or MiMo-VL) checkpoint's architecture.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QwenVlConfig {
    /// `model_type` (`qwen2_5_vl`).
    pub model_type: String,
    /// Language model.
    pub text: TextConfig,
    /// Vision tower.
    pub vision: VisionConfig,
    /// `<|image_pad|>`.
    pub image_token_id: u32,
    /// `<|video_pad|>`.
    pub video_token_id: u32,
    /// `<|vision_start|>`.
    pub vision_start_token_id: u32,
    /// `<|vision_end|>`.
    pub vision_end_token_id: u32,
}

/// The keys of `config.json` that maxv1 reads, in either form: the language model's at the top
/// level (hub) or under `text_config` (transformers 5.x). Every field is optional here; which
/// are required is decided once both forms are merged, so a missing key is named.
#[derive(Debug, Default, Deserialize)]
struct TextKeys {
    hidden_size: Option<u64>,
    num_hidden_layers: Option<u64>,
    num_attention_heads: Option<u64>,
    num_key_value_heads: Option<u64>,
    intermediate_size: Option<u64>,
    vocab_size: Option<u64>,
    rms_norm_eps: Option<f64>,
    rope_theta: Option<f64>,
    max_position_embeddings: Option<u64>,
    tie_word_embeddings: Option<bool>,
    /// RoPE settings: `rope_parameters` (5.x) or `rope_scaling` (hub).
    rope_parameters: Option<RopeKeys>,
    rope_scaling: Option<RopeKeys>,
}

#[derive(Debug, Default, Clone, Deserialize)]
struct RopeKeys {
    rope_theta: Option<f64>,
    mrope_section: Option<Vec<u64>>,
}

#[derive(Debug, Default, Deserialize)]
struct VisionKeys {
    depth: Option<u64>,
    hidden_size: Option<u64>,
    num_heads: Option<u64>,
    intermediate_size: Option<u64>,
    patch_size: Option<u64>,
    temporal_patch_size: Option<u64>,
    spatial_merge_size: Option<u64>,
    window_size: Option<u64>,
    fullatt_block_indexes: Option<Vec<u64>>,
    out_hidden_size: Option<u64>,
    /// transformers 5.x's spelling; the hub's is `in_chans`.
    in_channels: Option<u64>,
    in_chans: Option<u64>,
}

#[derive(Debug, Deserialize)]
struct ConfigKeys {
    model_type: Option<String>,
    text_config: Option<TextKeys>,
    vision_config: Option<VisionKeys>,
    image_token_id: Option<u64>,
    video_token_id: Option<u64>,
    vision_start_token_id: Option<u64>,
    vision_end_token_id: Option<u64>,
}

/// Reads required keys, naming the file and the key that is missing.
struct Required<'a> {
    path: &'a Path,
}

impl Required<'_> {
    fn missing(&self, key: &str) -> ModelError {
        ModelError::BadConfig { path: self.path.to_path_buf(), reason: format!("missing or invalid key '{key}'") }
    }

    fn get<T>(&self, v: Option<T>, key: &str) -> Result<T> {
        v.ok_or_else(|| self.missing(key))
    }

    /// A size: bounded later by `validate`; one past `usize` is out of every bound anyway.
    fn size(&self, v: Option<u64>, key: &str) -> Result<usize> {
        self.get(v, key).map(|v| usize::try_from(v).unwrap_or(usize::MAX))
    }

    fn token(&self, v: Option<u64>, key: &str) -> Result<u32> {
        let v = self.get(v, key)?;
        u32::try_from(v).map_err(|_| ModelError::BadConfig {
            path: self.path.to_path_buf(),
            reason: format!("'{key}' = {v} is not a token id (at most {})", u32::MAX),
        })
    }
}

impl QwenVlConfig {
    /// Reads a `config.json`.
    pub fn from_file(path: &Path) -> Result<QwenVlConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ModelError::BadConfig { path: path.to_path_buf(), reason: e.to_string() })?;
        Self::from_json(&text, path)
    }

    /// Parses the text of a `config.json`; `path` names it in errors.
    pub fn from_json(text: &str, path: &Path) -> Result<QwenVlConfig> {
        // Read twice, for the top-level text keys and for the rest, so that serde's error for a
        // value of the wrong type points at its line and column.
        let bad = |e: serde_json::Error| ModelError::BadConfig { path: path.to_path_buf(), reason: e.to_string() };
        let keys: ConfigKeys = serde_json::from_str(text).map_err(bad)?;
        let top: TextKeys = serde_json::from_str(text).map_err(bad)?;
        let r = Required { path };
        let nested = keys.text_config.unwrap_or_default();
        // A text key: `text_config.<key>` (transformers 5.x), else the top level (hub).
        macro_rules! text {
            ($k:ident) => {
                nested.$k.clone().or(top.$k.clone())
            };
        }
        let rope = text!(rope_parameters).or(text!(rope_scaling)).unwrap_or_default();
        let rope_theta = r.get(rope.rope_theta.or(text!(rope_theta)), "rope_theta")?;
        let mrope = r.get(rope.mrope_section, "rope_scaling.mrope_section")?;
        let mrope_section: [usize; 3] = <[u64; 3]>::try_from(mrope.as_slice())
            .map(|m| m.map(|v| usize::try_from(v).unwrap_or(usize::MAX)))
            .map_err(|_| r.missing("rope_scaling.mrope_section (3 values)"))?;
        let text = TextConfig {
            hidden_size: r.size(text!(hidden_size), "hidden_size")?,
            num_hidden_layers: r.size(text!(num_hidden_layers), "num_hidden_layers")?,
            num_attention_heads: r.size(text!(num_attention_heads), "num_attention_heads")?,
            num_key_value_heads: r.size(text!(num_key_value_heads), "num_key_value_heads")?,
            intermediate_size: r.size(text!(intermediate_size), "intermediate_size")?,
            vocab_size: r.size(text!(vocab_size), "vocab_size")?,
            rms_norm_eps: r.get(text!(rms_norm_eps), "rms_norm_eps")?,
            rope_theta,
            mrope_section,
            max_position_embeddings: r.size(text!(max_position_embeddings), "max_position_embeddings")?,
            // The hub writes it at the top level even in the nested form.
            tie_word_embeddings: top.tie_word_embeddings.or(nested.tie_word_embeddings).unwrap_or(false),
        };
        let v = r.get(keys.vision_config, "vision_config")?;
        let vision_size = |value: Option<u64>, key: &str, default: Option<usize>| -> Result<usize> {
            match value {
                Some(x) => Ok(usize::try_from(x).unwrap_or(usize::MAX)),
                None => r.get(default, &format!("vision_config.{key}")),
            }
        };
        let vision = VisionConfig {
            depth: vision_size(v.depth, "depth", None)?,
            hidden_size: vision_size(v.hidden_size, "hidden_size", None)?,
            num_heads: vision_size(v.num_heads, "num_heads", None)?,
            intermediate_size: vision_size(v.intermediate_size, "intermediate_size", None)?,
            patch_size: vision_size(v.patch_size, "patch_size", Some(14))?,
            temporal_patch_size: vision_size(v.temporal_patch_size, "temporal_patch_size", Some(2))?,
            spatial_merge_size: vision_size(v.spatial_merge_size, "spatial_merge_size", Some(2))?,
            window_size: vision_size(v.window_size, "window_size", Some(112))?,
            fullatt_block_indexes: r
                .get(v.fullatt_block_indexes, "vision_config.fullatt_block_indexes")?
                .into_iter()
                .map(|b| usize::try_from(b).unwrap_or(usize::MAX))
                .collect(),
            out_hidden_size: vision_size(v.out_hidden_size, "out_hidden_size", Some(text.hidden_size))?,
            in_channels: vision_size(v.in_channels.or(v.in_chans), "in_channels", Some(3))?,
        };
        let cfg = QwenVlConfig {
            model_type: keys.model_type.unwrap_or_else(|| "qwen2_5_vl".into()),
            text,
            vision,
            image_token_id: r.token(keys.image_token_id, "image_token_id")?,
            video_token_id: r.token(keys.video_token_id, "video_token_id")?,
            vision_start_token_id: r.token(keys.vision_start_token_id, "vision_start_token_id")?,
            vision_end_token_id: r.token(keys.vision_end_token_id, "vision_end_token_id")?,
        };
        cfg.validate(path)?;
        Ok(cfg)
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let bad = |reason: String| Err(ModelError::BadConfig { path: path.to_path_buf(), reason });
        let t = &self.text;
        let v = &self.vision;
        // Far above any released checkpoint (Qwen2.5-VL-72B: 80 layers, width 8192, 152k
        // tokens); a value past them is a broken file, and would otherwise ask for an
        // allocation that cannot succeed.
        let caps = [
            ("num_hidden_layers", t.num_hidden_layers, MAX_LAYERS),
            ("vision_config.depth", v.depth, MAX_LAYERS),
            ("hidden_size", t.hidden_size, MAX_WIDTH),
            ("intermediate_size", t.intermediate_size, 8 * MAX_WIDTH),
            ("vision_config.hidden_size", v.hidden_size, MAX_WIDTH),
            ("vision_config.intermediate_size", v.intermediate_size, 8 * MAX_WIDTH),
            ("vocab_size", t.vocab_size, MAX_VOCAB),
            ("vision_config.patch_size", v.patch_size, 64),
            ("vision_config.temporal_patch_size", v.temporal_patch_size, 16),
            ("vision_config.spatial_merge_size", v.spatial_merge_size, 16),
            ("vision_config.in_channels", v.in_channels, 16),
        ];
        for (key, value, cap) in caps {
            if value == 0 || value > cap {
                return bad(format!("'{key}' = {value} is outside 1..={cap}"));
            }
        }
        let unit = v.spatial_merge_size * v.patch_size;
        // transformers floors `window_size / unit` to merged tokens per window side; zero of them
        // is no window at all.
        if v.window_size < unit {
            return bad(format!(
                "vision_config.window_size {} is under spatial_merge_size x patch_size = {unit} (one merged token)",
                v.window_size
            ));
        }
        if t.num_attention_heads == 0 || !t.hidden_size.is_multiple_of(t.num_attention_heads) {
            return bad(format!(
                "hidden_size {} is not a multiple of num_attention_heads {}",
                t.hidden_size, t.num_attention_heads
            ));
        }
        if t.num_key_value_heads == 0 || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads) {
            return bad(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                t.num_attention_heads, t.num_key_value_heads
            ));
        }
        if t.mrope_section.iter().sum::<usize>() * 2 != t.head_dim() {
            return bad(format!("mrope_section {:?} must sum to head_dim / 2 = {}", t.mrope_section, t.head_dim() / 2));
        }
        if v.num_heads == 0 || !v.hidden_size.is_multiple_of(v.num_heads) {
            return bad(format!("vision hidden_size {} is not a multiple of num_heads {}", v.hidden_size, v.num_heads));
        }
        if let Some(&b) = v.fullatt_block_indexes.iter().find(|&&b| b >= v.depth) {
            return bad(format!("fullatt_block_indexes names block {b} of a {}-block tower", v.depth));
        }
        if v.out_hidden_size != t.hidden_size {
            return bad(format!(
                "vision out_hidden_size {} differs from the LLM hidden_size {}",
                v.out_hidden_size, t.hidden_size
            ));
        }
        Ok(())
    }

    /// Parameter count (unique tensors; a tied head counts once).
    pub fn parameter_count(&self) -> u64 {
        let (t, v) = (&self.text, &self.vision);
        let (d, i, kv) =
            (t.hidden_size as u64, t.intermediate_size as u64, (t.num_key_value_heads * t.head_dim()) as u64);
        let layer = d * d + d + 2 * (kv * d + kv) + d * d + 3 * d * i + 2 * d;
        let text = t.vocab_size as u64 * d * if t.tie_word_embeddings { 1 } else { 2 }
            + t.num_hidden_layers as u64 * layer
            + d;
        let (vh, vi) = (v.hidden_size as u64, v.intermediate_size as u64);
        let patch = vh * (v.in_channels * v.temporal_patch_size * v.patch_size * v.patch_size) as u64;
        let block = 2 * vh + (3 * vh * vh + 3 * vh) + (vh * vh + vh) + 2 * (vi * vh + vi) + (vh * vi + vh);
        let m = vh * (v.spatial_merge_size * v.spatial_merge_size) as u64;
        let merger = vh + m * m + m + d * m + d;
        text + patch + v.depth as u64 * block + merger
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_names_the_problem() {
        let good = include_str!("../tests/fixtures/config/qwen2_5_vl_3b_hub.json");
        let p = Path::new("config.json");
        let c = QwenVlConfig::from_json(good, p).unwrap();
        assert_eq!(c.text.head_dim(), 128);
        let broken = good.replace("\"mrope_section\": [16, 24, 24]", "\"mrope_section\": [16, 24, 20]");
        assert!(QwenVlConfig::from_json(&broken, p).unwrap_err().to_string().contains("head_dim / 2 = 64"));
        let broken = good.replace("\"num_key_value_heads\": 2,", "\"num_key_value_heads\": 3,");
        assert!(QwenVlConfig::from_json(&broken, p).unwrap_err().to_string().contains("num_key_value_heads 3"));
        let broken = good.replace("\"image_token_id\": 151655,", "");
        let e = QwenVlConfig::from_json(&broken, p).unwrap_err().to_string();
        assert!(e.contains("config.json") && e.contains("'image_token_id'"), "{e}");
        let broken = good.replace("[7, 15, 23, 31]", "[7, 15, 23, 32]");
        assert!(QwenVlConfig::from_json(&broken, p).unwrap_err().to_string().contains("block 32"));
        // A value of the wrong type is placed in the file.
        let broken = good.replace("\"num_key_value_heads\": 2,", "\"num_key_value_heads\": \"two\",");
        let line = broken.lines().position(|l| l.contains("\"two\"")).unwrap() + 1;
        let e = QwenVlConfig::from_json(&broken, p).unwrap_err().to_string();
        assert!(e.contains("config.json") && e.contains("\"two\"") && e.contains(&format!("line {line}")), "{e}");
    }

    #[test]
    fn sizes_from_the_file_are_bounded() {
        let good = include_str!("../tests/fixtures/config/qwen2_5_vl_3b_hub.json");
        let p = Path::new("ckpt/config.json");
        let err = |from: &str, to: &str| {
            assert!(good.contains(from), "fixture lacks {from}");
            QwenVlConfig::from_json(&good.replace(from, to), p).unwrap_err().to_string()
        };
        let e = err("\"num_hidden_layers\": 36", "\"num_hidden_layers\": 1000000000000000000");
        assert!(
            e.contains("ckpt/config.json")
                && e.contains("'num_hidden_layers' = 1000000000000000000")
                && e.contains("1..=1024"),
            "{e}"
        );
        let e = err("\"depth\": 32", "\"depth\": 1000000000000000000");
        assert!(e.contains("'vision_config.depth'"), "{e}");
        let e = err("\"window_size\": 112", "\"window_size\": 0");
        assert!(e.contains("window_size 0") && e.contains("= 28"), "{e}");
        let e = err("\"window_size\": 112", "\"window_size\": 27");
        assert!(e.contains("window_size 27"), "{e}");
        let e = err("\"image_token_id\": 151655", "\"image_token_id\": 4294967296");
        assert!(e.contains("'image_token_id' = 4294967296") && e.contains("4294967295"), "{e}");
    }
}
