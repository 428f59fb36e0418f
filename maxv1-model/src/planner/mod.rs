//! Max-V1's next waypoint prediction (paper section "Next Waypoint Prediction"): the backbone
//! plus a waypoint head, driving as a sequence of 10 waypoint tokens.
//!
//! - The assistant turn is the prompt followed by 10 `<|waypoint|>` placeholders.
//! - Input side: placeholder t is embedded as the token's embedding **plus** a small MLP of the
//!   previous waypoint `w_{t-1}` (`w_0 = (0, 0)`), so token t is conditioned on the trajectory so
//!   far: `p(w_t | w_0 .. w_{t-1}, image, prompt)`.
//! - Output side: a small MLP maps the final hidden state at placeholder t to `w_t = (x_t, y_t)`.
//! - Training ([`MaxV1::forward_waypoints`]): the prompt prefilled once ([`MaxV1::prompt_cache`]),
//!   then the 10 placeholders together over its cache ([`MaxV1::waypoints_after`]), fed the
//!   teacher's waypoints or any mixture for scheduled sampling: one causal pass over the whole
//!   sequence, split where scheduled sampling's two passes can share the prompt's part.
//!   Inference ([`MaxV1::decode_waypoints`]):
//!   prefill once, then 10 cached steps, each fed the waypoint just predicted. Always exactly 10
//!   finite waypoints: there is nothing to parse and nothing to fail.
//! - The text baseline ([`MaxV1::answer_logits`], [`MaxV1::generate_text`]): the same backbone
//!   answers the trajectory as text through the LM head.
//!
//! Split by concept: [`processor`] (image and prompt to a [`Sample`]), [`waypoint_head`] (the
//! head's two MLPs), [`layer_checkpointing`] (the training pass whose backward runs a decoder
//! layer at a time), `packing` (a micro-batch as one pass: [`MaxV1::packed_prompt_cache`],
//! [`MaxV1::packed_waypoints_after`]) and, here, the planner itself.

pub mod layer_checkpointing;
mod packing;
pub mod processor;
pub mod waypoint_head;

use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use self::processor::io_err;
pub use self::processor::{Answer, CARRIED_FILES, Mode, Processor, SETTINGS_FILE, Sample, Settings};
pub use self::waypoint_head::{COORD_SCALE, HEAD_FILE, WaypointHead};
use crate::error::{ModelError, Result};
use crate::export::{SaveDtype, save_model, save_safetensors};
use crate::keys::PATCH_EMBED;
use crate::qwen_vl::QwenVl;
use crate::text::{KvCache, read_back};
use crate::weights::Weights;

/// Waypoints per trajectory (5 s at 2 Hz).
pub const NUM_WAYPOINTS: usize = 10;

/// The answer tokens of a text-baseline training sample (at least one), after its prompt.
fn answer_tokens(s: &Sample) -> Result<usize> {
    match s.ids.len() - s.prompt_len {
        0 => Err(ModelError::MissingAnswer),
        n => Ok(n),
    }
}

/// The trainable Max-V1 model: the Qwen2.5-VL backbone and the waypoint head. Module paths
/// are checkpoint keys below `vlm.` (`vlm.model.language_model.layers.0.self_attn.q_proj`) and
/// in the head's file (`waypoint_head.enc1`).
#[derive(Module, Debug)]
pub struct MaxV1 {
    /// The backbone.
    pub vlm: QwenVl,
    /// Waypoint head.
    pub waypoint_head: WaypointHead,
    image_token_id: usize,
    waypoint_token_id: usize,
}

/// Largest shard of a saved checkpoint (transformers' default `max_shard_size`, 5 GB).
const SHARD_BYTES: u64 = 5_000_000_000;

impl MaxV1 {
    /// Loads the backbone of checkpoint `dir`, then the head from `waypoint_head.safetensors`
    /// when the folder has one (a Max-V1 checkpoint) or a fresh one from `seed` (a plain
    /// Qwen2.5-VL checkpoint). Under fusion, a 3-channel checkpoint gets its depth channel here.
    /// Tensors beyond the architecture follow [`Weights::check_unused`].
    pub fn load(dir: &Path, processor: &Processor, seed: u64, device: &Device) -> Result<MaxV1> {
        let mut w = Weights::open(dir)?;
        let mut vcfg = processor.config.vision.clone();
        let stored_channels = w.shape(PATCH_EMBED).map(|s| s.get(1).copied().unwrap_or(0));
        let add_depth = processor.settings.fusion && stored_channels == Some(3);
        if add_depth {
            vcfg.in_channels = 3;
        }
        let mut vlm = QwenVl::load(&mut w, dir, &vcfg, &processor.config.text, device)?;
        if add_depth {
            vlm.model.visual = vlm.model.visual.with_depth_channel(seed ^ 0xde97);
        }
        let d = processor.config.text.hidden_size;
        let head_path = dir.join(HEAD_FILE);
        let waypoint_head = if head_path.is_file() {
            WaypointHead::from_file(&head_path, d, device)?
        } else {
            WaypointHead::init(d, seed, device)
        };
        Ok(MaxV1 {
            vlm,
            waypoint_head,
            image_token_id: processor.config.image_token_id as usize,
            waypoint_token_id: processor.waypoint_id as usize,
        })
    }

    /// Saves the model into `dir` (created): the backbone in the HF layout (`model.safetensors`,
    /// or above 5 GB shards with `model.safetensors.index.json`, as transformers writes them),
    /// the head in `waypoint_head.safetensors`, and the processor's files. The backbone is read
    /// back and written a layer at a time, so saving needs a layer's copy besides the model.
    pub fn save(&self, processor: &Processor, dir: &Path, dtype: SaveDtype) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        save_model(dir, &self.vlm.export_parts(), dtype, SHARD_BYTES)?;
        save_safetensors(&dir.join(HEAD_FILE), &self.waypoint_head.export(), SaveDtype::F32)?;
        processor.save(dir)
    }

    /// Vision features merged into the token embeddings of `ids`.
    fn embed(&self, s: &Sample, ids: &[u32], device: &Device) -> Result<Tensor<2>> {
        self.vlm.embed_image(&s.pixels, ids, self.image_token_id as u32, device)
    }

    /// The device of the model's parameters.
    pub fn device(&self) -> Device {
        self.waypoint_head.device()
    }

    /// Teacher-forced (or mixed-input) pass over a regression sample: `prev[t]` is the waypoint
    /// fed to placeholder t (`prev[0] = (0, 0)`); returns the 10 predicted waypoints in metres.
    ///
    /// # Shapes
    /// `prev`: `[10, 2]` -> `[10, 2]`
    pub fn forward_waypoints(&self, s: &Sample, prev: Tensor<2>) -> Result<Tensor<2>> {
        self.forward_waypoints_from(s, prev, self.vision_features(s))
    }

    /// [`MaxV1::forward_waypoints`] from the image's vision features computed before
    /// ([`MaxV1::vision_features`]): scheduled sampling's first pass and the training pass see
    /// the same image, so a frozen vision tower need run once for both.
    pub fn forward_waypoints_from(&self, s: &Sample, prev: Tensor<2>, features: Tensor<2>) -> Result<Tensor<2>> {
        let cache = self.prompt_cache(s, features)?;
        self.waypoints_after(s, prev, &cache)
    }

    /// The prompt of a waypoint sample (its image as `features`) prefilled into a fresh cache,
    /// under the model's own graph: the keys and values its placeholders attend to in
    /// [`MaxV1::waypoints_after`]. The prompt does not see the placeholders (causal attention),
    /// so scheduled sampling's two passes, which feed the placeholders different waypoints, share
    /// one prompt pass (the first through [`KvCache::without_autodiff`]).
    pub fn prompt_cache(&self, s: &Sample, features: Tensor<2>) -> Result<KvCache> {
        self.check_waypoint_sample(s)?;
        let emb = self.prompt_input(s, features)?;
        let mut cache = KvCache::default();
        self.vlm.language_model().fill_cache(emb, &s.positions[..s.prompt_len], &mut cache);
        Ok(cache)
    }

    /// The 10 waypoints (metres) of the placeholders fed `prev` (`[10, 2]`, `prev[0] = (0, 0)`)
    /// after the prompt held in `cache` ([`MaxV1::prompt_cache`]; it is left as it was).
    pub fn waypoints_after(&self, s: &Sample, prev: Tensor<2>, cache: &KvCache) -> Result<Tensor<2>> {
        self.check_waypoint_sample(s)?;
        if cache.len != s.prompt_len {
            return Err(ModelError::PromptCache { cached: cache.len, prompt: s.prompt_len });
        }
        let emb = self.placeholder_input(s, prev)?;
        let h = self.vlm.language_model().hidden(emb, &s.positions[s.prompt_len..], &mut cache.clone());
        Ok(self.waypoint_head.decode(h))
    }

    /// The vision tower's features of the sample's image: `[image tokens, D]`.
    pub fn vision_features(&self, s: &Sample) -> Tensor<2> {
        self.vlm.vision_features(&s.pixels, &self.device())
    }

    /// Whether any parameter of the vision tower trains (else its features need no graph).
    pub fn vision_trains(&self) -> bool {
        layer_checkpointing::trains(&self.vlm.model.visual)
    }

    /// Refuses a sample whose answer is not the 10 waypoint placeholders.
    fn check_waypoint_sample(&self, s: &Sample) -> Result<()> {
        let n = s.ids.len() - s.prompt_len;
        if n != NUM_WAYPOINTS || s.ids[s.prompt_len..].iter().any(|&t| t as usize != self.waypoint_token_id) {
            return Err(ModelError::NotWaypointSample { answer_tokens: n });
        }
        Ok(())
    }

    /// The decoder's input for a waypoint sample: the token embeddings with the image's
    /// `features` in its image rows, and each placeholder's row plus the encoding of the
    /// waypoint fed to it (`prev`, `[10, 2]`).
    fn waypoint_input(&self, s: &Sample, prev: Tensor<2>, features: Tensor<2>) -> Result<Tensor<2>> {
        Ok(Tensor::cat(vec![self.prompt_input(s, features)?, self.placeholder_input(s, prev)?], 0))
    }

    /// The prompt's rows of [`MaxV1::waypoint_input`]: its token embeddings with the image's
    /// `features` in the image rows.
    fn prompt_input(&self, s: &Sample, features: Tensor<2>) -> Result<Tensor<2>> {
        let ids = &s.ids[..s.prompt_len];
        self.vlm.language_model().embed(ids, self.image_token_id as u32, Some(features))
    }

    /// The placeholders' rows of [`MaxV1::waypoint_input`]: each placeholder's embedding plus
    /// the encoding of the waypoint fed to it.
    fn placeholder_input(&self, s: &Sample, prev: Tensor<2>) -> Result<Tensor<2>> {
        let ids = &s.ids[s.prompt_len..];
        let token = self.vlm.language_model().embed(ids, self.image_token_id as u32, None)?;
        Ok(token + self.waypoint_head.encode(prev))
    }

    /// The decoder's input for the prompt of `s` at inference: its token embeddings with the
    /// image's vision features in the image rows.
    fn prefill_input(&self, s: &Sample) -> Result<Tensor<2>> {
        self.embed(s, &s.ids[..s.prompt_len], &self.device())
    }

    /// Next waypoint prediction at inference: prefill the image and prompt once, then 10 cached
    /// steps, each fed the waypoint it predicted before. Always 10 finite waypoints (metres); a
    /// non-finite value (a diverged model) is an error, never a silent zero.
    pub fn decode_waypoints(&self, s: &Sample) -> Result<[[f32; 2]; NUM_WAYPOINTS]> {
        let device = self.device();
        let mut cache = KvCache::default();
        // The placeholders read only the prompt's cache.
        let lm = self.vlm.language_model();
        lm.fill_cache(self.prefill_input(s)?, &s.positions[..s.prompt_len], &mut cache);
        let token = lm.embed(&[self.waypoint_token_id as u32], self.image_token_id as u32, None)?;
        let mut prev = Tensor::<2>::zeros([1, 2], &device);
        let mut out = [[0.0f32; 2]; NUM_WAYPOINTS];
        for (t, slot) in out.iter_mut().enumerate() {
            let pos = (s.prompt_len + t) as i64 + s.rope_delta;
            let h = lm.hidden(token.clone() + self.waypoint_head.encode(prev), &[[pos; 3]], &mut cache);
            let w = self.waypoint_head.decode(h);
            let v = read_back(w.clone(), "waypoints")?;
            if !v.iter().all(|x| x.is_finite()) {
                return Err(ModelError::NonFinite { step: t + 1, value: v });
            }
            *slot = [v[0], v[1]];
            prev = w;
        }
        Ok(out)
    }

    /// Text baseline, training: logits at the positions that predict the answer tokens
    /// (`prompt_len - 1 ..= L - 2`), i.e. `[L - prompt_len, vocab rows]`, row r predicting
    /// `ids[prompt_len + r]`. Only these rows go through the LM head.
    pub fn answer_logits(&self, s: &Sample) -> Result<Tensor<2>> {
        let device = self.device();
        let n = answer_tokens(s)?;
        let (ids, positions) = s.answer_input();
        let emb = self.embed(s, ids, &device)?;
        // The last n rows fed, prompt_len - 1 ..= L - 2, predict the answer's n tokens.
        let h = self.vlm.language_model().hidden_last(emb, positions, &mut KvCache::default(), n)?;
        Ok(self.vlm.logits(h))
    }

    /// Text baseline, inference: greedy decoding with the KV cache until a token of `stop` or
    /// `max_new` tokens; returns the generated ids (without the stop token).
    pub fn generate_text(&self, s: &Sample, max_new: usize, stop: &[u32]) -> Result<Vec<u32>> {
        let mut cache = KvCache::default();
        let lm = self.vlm.language_model();
        let h = lm.hidden_last(self.prefill_input(s)?, &s.positions[..s.prompt_len], &mut cache, 1)?;
        let last = read_back(self.vlm.logits(h), "logits")?;
        let first_pos = s.prompt_len as i64 + s.rope_delta;
        self.vlm.greedy(&last, first_pos, max_new, stop, self.image_token_id as u32, &mut cache)
    }
}
