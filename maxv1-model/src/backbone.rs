//! A whole Qwen2.5-VL checkpoint folder behind one small API: embed an image and a prompt, run
//! the decoder over embeddings with a cache, read hidden states and logits.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use image::RgbImage;

use crate::chat::{ChatTokenizer, ImagePosition, Message};
use crate::config::QwenVlConfig;
use crate::error::{ModelError, Result};
use crate::positions::rope_index;
use crate::preprocess::{ImageProcessorConfig, PixelValues, preprocess};
use crate::qwen_vl::QwenVl;
use crate::text::{KvCache, TextOutput, read_back};
use crate::weights::Weights;

/// A loaded checkpoint: config, tokenizer, image processor and the model.
#[derive(Debug)]
pub struct Backbone {
    /// The folder it was loaded from.
    pub dir: PathBuf,
    /// Architecture.
    pub config: QwenVlConfig,
    /// Tokenizer and chat template.
    pub tokenizer: ChatTokenizer,
    /// Image processor settings.
    pub image_processor: ImageProcessorConfig,
    /// The model: vision tower, language model and LM head.
    pub vlm: QwenVl,
}

/// A prompt ready for the decoder.
#[derive(Debug)]
pub struct Prepared {
    /// Token ids, image pads expanded.
    pub ids: Vec<u32>,
    /// The preprocessed image.
    pub pixels: PixelValues,
    /// 3-D positions per token.
    pub positions: Vec<[i64; 3]>,
    /// Offset of decoding positions (`get_rope_index`'s delta).
    pub rope_delta: i64,
}

/// Token ids of one user turn (`prompt` and the image `at` its place) rendered by the chat
/// template with the generation prompt, the image pad expanded to the image's merged tokens.
pub fn prompt_ids(
    tokenizer: &ChatTokenizer,
    config: &QwenVlConfig,
    pixels: &PixelValues,
    prompt: &str,
    at: ImagePosition,
) -> Result<Vec<u32>> {
    if let Some(token) = tokenizer.special_token_in(prompt) {
        return Err(ModelError::SpecialTokenInPrompt { token: token.to_string() });
    }
    let text = tokenizer.render(&[Message::user_turn(prompt, at)], true)?;
    let merge = config.vision.spatial_merge_size as u32;
    let expanded = ChatTokenizer::expand_image_pads(&text, &[pixels.merged_tokens(merge)])?;
    tokenizer.encode(&expanded)
}

/// The 3-D M-RoPE position of every token of `ids` and the rope delta of decoding.
pub fn positions_of(ids: &[u32], config: &QwenVlConfig, pixels: &PixelValues) -> Result<(Vec<[i64; 3]>, i64)> {
    let merge = config.vision.spatial_merge_size as u32;
    let rope = rope_index(ids, config.image_token_id, &[pixels.grid_thw], merge)?;
    Ok(((0..ids.len()).map(|i| [0, 1, 2].map(|a| rope.positions[a][i])).collect(), rope.rope_delta))
}

impl Backbone {
    /// Loads `config.json`, the tokenizer, `preprocessor_config.json` (defaults if absent) and
    /// the weights; tensors beyond the architecture follow [`Weights::check_unused`].
    pub fn load(dir: &Path, device: &Device) -> Result<Backbone> {
        let config = QwenVlConfig::from_file(&dir.join("config.json"))?;
        let tokenizer = ChatTokenizer::from_dir(dir)?;
        let image_processor = ImageProcessorConfig::for_model(dir, &config)?;
        let mut w = Weights::open(dir)?;
        let vlm = QwenVl::load(&mut w, dir, &config.vision, &config.text, device)?;
        Ok(Backbone { dir: dir.to_path_buf(), config, tokenizer, image_processor, vlm })
    }

    /// One user turn (the image, then `prompt`) through the chat template with the generation
    /// prompt, as `processor.apply_chat_template(..., add_generation_prompt=True)`.
    pub fn prepare(&self, image: &RgbImage, prompt: &str) -> Result<Prepared> {
        let pixels = preprocess(image, &self.image_processor)?;
        let ids = prompt_ids(&self.tokenizer, &self.config, &pixels, prompt, ImagePosition::BeforeText)?;
        let (positions, rope_delta) = positions_of(&ids, &self.config, &pixels)?;
        Ok(Prepared { ids, pixels, positions, rope_delta })
    }

    /// Prefill: vision tower, embedding merge and the decoder over the whole prompt.
    pub fn prefill(&self, p: &Prepared, cache: &mut KvCache, device: &Device) -> Result<TextOutput> {
        let emb = self.vlm.embed_image(&p.pixels, &p.ids, self.config.image_token_id, device)?;
        Ok(self.vlm.forward(emb, &p.positions, cache))
    }

    /// Greedy decoding of `n` text tokens after a prefill whose last logits are `last`.
    pub fn greedy(&self, p: &Prepared, last: &[f32], n: usize, cache: &mut KvCache) -> Result<Vec<u32>> {
        let first_pos = p.ids.len() as i64 + p.rope_delta;
        self.vlm.greedy(last, first_pos, n, &[], self.config.image_token_id, cache)
    }
}

/// A prefill's logits and last hidden state read back to the host, for `maxv1 inspect`'s report
/// and its dump (the tensors `tools/` compares with transformers').
#[derive(Debug, Clone)]
pub struct PrefillReadout {
    /// The prompt's token ids.
    pub ids: Vec<u32>,
    /// `[L, vocab rows]`, row-major.
    pub logits: Vec<f32>,
    /// The final normalised hidden state, `[L, D]`, row-major.
    pub last_hidden: Vec<f32>,
    /// Vocabulary rows.
    pub vocab: usize,
    /// Model width D.
    pub width: usize,
}

impl PrefillReadout {
    /// Reads back the output of [`Backbone::prefill`] of `p`.
    pub fn read(p: &Prepared, out: &TextOutput, config: &QwenVlConfig) -> Result<PrefillReadout> {
        let last = out
            .hidden_states
            .last()
            .ok_or_else(|| ModelError::Readback { what: "hidden states".into(), reason: "none".into() })?;
        Ok(PrefillReadout {
            ids: p.ids.clone(),
            logits: read_back(out.logits.clone(), "logits")?,
            last_hidden: read_back(last.clone(), "the last hidden state")?,
            vocab: config.text.vocab_size,
            width: config.text.hidden_size,
        })
    }

    /// The logits of the last position (the next token's).
    pub fn last_logits(&self) -> &[f32] {
        &self.logits[self.logits.len() - self.vocab..]
    }

    /// The `k` most likely next tokens with their logits, most likely first.
    pub fn top(&self, k: usize) -> Vec<(u32, f32)> {
        let mut top: Vec<(u32, f32)> = self.last_logits().iter().enumerate().map(|(i, &l)| (i as u32, l)).collect();
        top.sort_by(|x, y| y.1.total_cmp(&x.1));
        top.truncate(k);
        top
    }

    /// Writes `input_ids` (i64 `[L]`), `logits` (f32 `[L, V]`) and `last_hidden_state` (f32
    /// `[L, D]`) as one safetensors file, durably.
    pub fn save(&self, path: &Path) -> Result<()> {
        use safetensors::tensor::{Dtype, TensorView};
        let ids: Vec<i64> = self.ids.iter().map(|&i| i as i64).collect();
        let l = self.ids.len();
        let parts: [(&str, Dtype, Vec<usize>, &[u8]); 3] = [
            ("input_ids", Dtype::I64, vec![l], bytemuck::cast_slice(&ids)),
            ("logits", Dtype::F32, vec![l, self.vocab], bytemuck::cast_slice(&self.logits)),
            ("last_hidden_state", Dtype::F32, vec![l, self.width], bytemuck::cast_slice(&self.last_hidden)),
        ];
        let bad = |e: String| ModelError::BadConfig { path: path.to_path_buf(), reason: e };
        let mut views = Vec::with_capacity(parts.len());
        for (key, dtype, shape, bytes) in parts {
            views.push((key, TensorView::new(dtype, shape, bytes).map_err(|e| bad(format!("tensor '{key}': {e}")))?));
        }
        maxv1_durable::write_via(path, |tmp| {
            safetensors::serialize_to_file(views, None, tmp).map_err(std::io::Error::other)
        })
        .map_err(|e| bad(e.to_string()))
    }
}
