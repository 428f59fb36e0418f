//! Max-V1's next waypoint prediction (paper section "Next Waypoint Prediction"): the backbone
//! plus a waypoint head, driving as a sequence of 10 waypoint tokens.
//!
//! - The assistant turn is the prompt followed by 10 `<|waypoint|>` placeholders.
//! - Input side: placeholder t is embedded as the token's embedding **plus** a small MLP of the
//!   previous waypoint `w_{t-1}` (`w_0 = (0, 0)`), so token t is conditioned on the trajectory so
//!   far: `p(w_t | w_0 .. w_{t-1}, image, prompt)`.
//! - Output side: a small MLP maps the final hidden state at placeholder t to `w_t = (x_t, y_t)`.
//! - Training ([`MaxV1::forward_waypoints`]): the whole sequence in one pass (teacher forcing, or
//!   any mixture of inputs for scheduled sampling). Inference ([`MaxV1::decode_waypoints`]):
//!   prefill once, then 10 cached steps, each fed the waypoint just predicted. Always exactly 10
//!   finite waypoints: there is nothing to parse and nothing to fail.
//! - The text baseline ([`MaxV1::answer_logits`], [`MaxV1::generate_text`]): the same backbone
//!   answers the trajectory as text through the LM head.
//!
//! Coordinates are divided by [`COORD_SCALE`] inside the head (metres in the API): waypoints
//! reach ~50 m, and unit-scale inputs and outputs keep the MLPs' activations in range.

use std::path::Path;

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::backbone::{positions_of, prompt_ids};
use crate::chat::ChatTokenizer;
use crate::config::QwenVlConfig;
use crate::error::{ModelError, Result};
use crate::export::{NamedTensor, SaveDtype, normal, push_linear, save_safetensors, save_sharded};
use crate::preprocess::{ImageProcessorConfig, PixelValues, preprocess};
use crate::text::{KvCache, TextModel, argmax};
use crate::vision::VisionTower;
use crate::weights::{Weights, contiguous_transpose, param};

/// Waypoints per trajectory (5 s at 2 Hz).
pub const NUM_WAYPOINTS: usize = 10;

/// Metres per unit inside the waypoint head.
pub const COORD_SCALE: f32 = 10.0;

/// File of the head (and the RGB-D patch embedding is in the backbone's own file).
pub const HEAD_FILE: &str = "waypoint_head.safetensors";
/// File of the Max-V1 settings next to the checkpoint.
pub const SETTINGS_FILE: &str = "maxv1.json";

/// Supervision of the assistant turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Waypoint tokens regressed by the head, L2 distance loss (Max-V1).
    #[default]
    Regression,
    /// Waypoints as text, cross-entropy (the paper's "token" ablation).
    Text,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "regression" => Ok(Mode::Regression),
            "text" => Ok(Mode::Text),
            o => Err(format!("unknown mode '{o}' (regression | text)")),
        }
    }
}

/// `maxv1.json`: what a checkpoint folder holds beyond the HF backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    /// Supervision mode the model was trained in.
    pub mode: Mode,
    /// RGB-D input (4-channel patch embedding).
    pub fusion: bool,
    /// Metres per head unit.
    pub coord_scale: f32,
    /// The placeholder token.
    pub waypoint_token: String,
}

/// Largest shard of a saved checkpoint (transformers' default `max_shard_size`, 5 GB).
const SHARD_BYTES: u64 = 5_000_000_000;

/// Maps the previous waypoint into the embedding (input side) and a hidden state to a waypoint
/// (output side); both two-layer GELU MLPs of the LLM's width.
#[derive(Module, Debug)]
pub struct WaypointHead {
    enc1: Linear,
    enc2: Linear,
    dec1: Linear,
    dec2: Linear,
}

fn linear(key: &str, d_in: usize, d_out: usize, rng: &mut impl rand::Rng, device: &Device) -> Linear {
    // Xavier-normal weights, zero bias: unit-variance activations through both layers. Drawn in
    // PyTorch's [out, in] layout and transposed as a loaded head is, so a saved and reloaded
    // head holds the same values in the same layout and computes bit for bit the same.
    let std = (2.0 / (d_in + d_out) as f32).sqrt();
    let w = contiguous_transpose(Tensor::<2>::from_data(
        TensorData::new(normal(rng, d_in * d_out, std), [d_out, d_in]),
        device,
    ));
    let b = Tensor::<1>::zeros([d_out], device);
    Linear { weight: param(&format!("{key}.weight"), w), bias: Some(param(&format!("{key}.bias"), b)) }
}

const HEAD_LAYERS: [&str; 4] = ["waypoint_head.enc1", "waypoint_head.enc2", "waypoint_head.dec1", "waypoint_head.dec2"];

impl WaypointHead {
    /// A fresh head for an LLM of width `d`, from `seed`.
    pub fn init(d: usize, seed: u64, device: &Device) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let [e1, e2, d1, d2] = HEAD_LAYERS;
        WaypointHead {
            enc1: linear(e1, 2, d, &mut rng, device),
            enc2: linear(e2, d, d, &mut rng, device),
            dec1: linear(d1, d, d, &mut rng, device),
            dec2: linear(d2, d, 2, &mut rng, device),
        }
    }

    /// Loads a head saved by [`WaypointHead::export`].
    pub fn load(w: &mut Weights, d: usize, device: &Device) -> Result<Self> {
        let [e1, e2, d1, d2] = HEAD_LAYERS;
        Ok(WaypointHead {
            enc1: w.linear(e1, 2, d, true, device)?,
            enc2: w.linear(e2, d, d, true, device)?,
            dec1: w.linear(d1, d, d, true, device)?,
            dec2: w.linear(d2, d, 2, true, device)?,
        })
    }

    /// Loads the head file of a Max-V1 checkpoint ([`HEAD_FILE`]); every tensor must be used.
    pub fn from_file(path: &Path, d: usize, device: &Device) -> Result<Self> {
        let mut hw = Weights::open_file(path)?;
        let head = WaypointHead::load(&mut hw, d, device)?;
        if let Some(k) = hw.unused("").first() {
            return Err(io_err(path, format!("unexpected tensor '{k}'")));
        }
        Ok(head)
    }

    /// The head's tensors (PyTorch layout).
    pub fn export(&self, out: &mut Vec<NamedTensor>) {
        for (k, l) in HEAD_LAYERS.iter().zip([&self.enc1, &self.enc2, &self.dec1, &self.dec2]) {
            push_linear(out, k, l);
        }
    }

    /// Previous waypoints (metres) -> embedding offsets. `[T, 2] -> [T, D]`
    pub fn encode(&self, prev: Tensor<2>) -> Tensor<2> {
        self.enc2.forward(gelu(self.enc1.forward(prev.div_scalar(COORD_SCALE))))
    }

    /// Hidden states -> waypoints (metres). `[T, D] -> [T, 2]`
    pub fn decode(&self, h: Tensor<2>) -> Tensor<2> {
        self.dec2.forward(gelu(self.dec1.forward(h))).mul_scalar(COORD_SCALE)
    }
}

/// The trainable Max-V1 model: vision tower, language model and waypoint head.
#[derive(Module, Debug)]
pub struct MaxV1 {
    /// Vision tower.
    pub vision: VisionTower,
    /// Language model.
    pub text: TextModel,
    /// Waypoint head.
    pub head: WaypointHead,
    image_token_id: usize,
    waypoint_token_id: usize,
}

/// One tokenised sample: the prompt (with its image) and, for training, the assistant's answer.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Token ids, image pads expanded: prompt, then the answer (10 placeholders, or text).
    pub ids: Vec<u32>,
    /// The preprocessed image.
    pub pixels: PixelValues,
    /// 3-D positions of every token.
    pub positions: Vec<[i64; 3]>,
    /// `get_rope_index`'s delta (positions of generated tokens).
    pub rope_delta: i64,
    /// Tokens of the prompt (up to and including `<|im_start|>assistant\n`).
    pub prompt_len: usize,
}

/// What follows the prompt in a [`Sample`].
#[derive(Debug, Clone, Copy)]
pub enum Answer<'a> {
    /// Nothing (inference).
    None,
    /// The 10 waypoint placeholders (regression training).
    Waypoints,
    /// This text and `<|im_end|>` (text-baseline training).
    Text(&'a str),
}

/// The source checkpoint's files that maxv1 reads nothing from but writes back into every
/// checkpoint, so transformers' `AutoTokenizer` and `GenerationConfig` find the settings they
/// had (`preprocessor_config.json` is carried too, with the image budget maxv1 used).
pub const CARRIED_FILES: [&str; 2] = ["tokenizer_config.json", "generation_config.json"];

/// Everything that turns an image and a prompt into a [`Sample`]: config, tokenizer with the
/// waypoint token, image processor, settings.
#[derive(Debug)]
pub struct Processor {
    /// Architecture (with `in_channels` 4 under fusion).
    pub config: QwenVlConfig,
    /// `config.json` as read, written back on save.
    pub config_json: serde_json::Value,
    /// Tokenizer and chat template.
    pub tokenizer: ChatTokenizer,
    /// Image processor.
    pub image_processor: ImageProcessorConfig,
    /// Max-V1 settings.
    pub settings: Settings,
    /// Id of `<|waypoint|>`.
    pub waypoint_id: u32,
    /// Id of `<|im_end|>` (end of the text answer).
    pub im_end_id: u32,
    /// [`CARRIED_FILES`] the source folder has, as read.
    pub carried: Vec<(String, serde_json::Value)>,
    /// The source folder's `preprocessor_config.json` as read (keys maxv1 does not use kept).
    pub preprocessor_json: Option<serde_json::Value>,
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| io_err(path, e))
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::BadConfig { path: path.to_path_buf(), reason: e.to_string() }
}

impl Processor {
    /// Reads a checkpoint folder's config, tokenizer, image processor and `maxv1.json` (when
    /// absent: `mode` and `fusion` as given, for a fresh fine-tuning run). Adds the waypoint
    /// token; its embedding row must exist.
    pub fn from_dir(dir: &Path, mode: Mode, fusion: bool) -> Result<Processor> {
        let cfg_path = dir.join("config.json");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| io_err(&cfg_path, e))?;
        let mut config_json: serde_json::Value = serde_json::from_str(&text).map_err(|e| io_err(&cfg_path, e))?;
        let settings_path = dir.join(SETTINGS_FILE);
        let settings = if settings_path.is_file() {
            let t = std::fs::read_to_string(&settings_path).map_err(|e| io_err(&settings_path, e))?;
            serde_json::from_str(&t).map_err(|e| io_err(&settings_path, e))?
        } else {
            Settings { mode, fusion, coord_scale: COORD_SCALE, waypoint_token: crate::chat::WAYPOINT_TOKEN.into() }
        };
        if settings.coord_scale != COORD_SCALE {
            return Err(io_err(&settings_path, format!("coord_scale {} is not {COORD_SCALE}", settings.coord_scale)));
        }
        let mut config = QwenVlConfig::from_json(&text, &cfg_path)?;
        if settings.fusion {
            // The RGB-D model's patch embedding has 4 input channels. `config.json` is kept as
            // read (keys maxv1 does not use go back to transformers untouched) but for this one.
            config.vision.in_channels = 4;
            config_json
                .get_mut("vision_config")
                .and_then(serde_json::Value::as_object_mut)
                .ok_or_else(|| io_err(&cfg_path, "vision_config is not an object"))?
                .insert("in_channels".into(), 4.into());
        }
        let mut tokenizer = ChatTokenizer::from_dir(dir)?;
        let waypoint_id = tokenizer.add_waypoint_token();
        if waypoint_id as usize >= config.text.vocab_size {
            return Err(io_err(
                &cfg_path,
                format!(
                    "the waypoint token gets id {waypoint_id} but the embedding has only {} rows",
                    config.text.vocab_size
                ),
            ));
        }
        let im_end_id = tokenizer
            .token_id("<|im_end|>")
            .ok_or_else(|| io_err(&dir.join("tokenizer.json"), "no <|im_end|> token"))?;
        let image_processor = ImageProcessorConfig::for_model(dir, &config)?;
        let mut carried = Vec::new();
        for name in CARRIED_FILES {
            let p = dir.join(name);
            if p.is_file() {
                carried.push((name.to_string(), read_json(&p)?));
            }
        }
        let pp = dir.join("preprocessor_config.json");
        let preprocessor_json = if pp.is_file() { Some(read_json(&pp)?) } else { None };
        Ok(Processor {
            config,
            config_json,
            tokenizer,
            image_processor,
            settings,
            waypoint_id,
            im_end_id,
            carried,
            preprocessor_json,
        })
    }

    /// `tokenizer_config.json` with the waypoint token in its `added_tokens_decoder`, where it
    /// has one (transformers reads the added tokens from there as well as from tokenizer.json).
    fn tokenizer_config(&self, mut v: serde_json::Value) -> serde_json::Value {
        if let Some(added) = v.get_mut("added_tokens_decoder").and_then(|a| a.as_object_mut()) {
            added.entry(self.waypoint_id.to_string()).or_insert_with(|| {
                serde_json::json!({"content": self.settings.waypoint_token, "lstrip": false, "normalized": false,
                    "rstrip": false, "single_word": false, "special": true})
            });
        }
        v
    }

    /// `preprocessor_config.json`: the source's, with the settings maxv1 used written over it
    /// (in both spellings of the pixel budget: `min_pixels`/`max_pixels` and `size`).
    fn preprocessor_config(&self) -> serde_json::Value {
        let ip = &self.image_processor;
        let mut v = match &self.preprocessor_json {
            Some(serde_json::Value::Object(o)) => o.clone(),
            _ => serde_json::Map::new(),
        };
        let ours = serde_json::json!({"min_pixels": ip.min_pixels, "max_pixels": ip.max_pixels,
            "patch_size": ip.patch_size, "merge_size": ip.merge_size, "temporal_patch_size": ip.temporal_patch_size,
            "image_mean": ip.image_mean, "image_std": ip.image_std});
        v.extend(ours.as_object().expect("an object").clone());
        if let Some(size) = v.get_mut("size").and_then(|s| s.as_object_mut()) {
            size.insert("shortest_edge".into(), ip.min_pixels.into());
            size.insert("longest_edge".into(), ip.max_pixels.into());
        }
        serde_json::Value::Object(v)
    }

    /// Preprocesses `image` and tokenises the prompt with `answer`.
    pub fn encode(&self, image: &RgbImage, prompt: &str, answer: Answer) -> Result<Sample> {
        self.encode_pixels(preprocess(image, &self.image_processor)?, prompt, answer)
    }

    /// As [`Processor::encode`] with the image already preprocessed (e.g. RGB-D).
    pub fn encode_pixels(&self, pixels: PixelValues, prompt: &str, answer: Answer) -> Result<Sample> {
        let mut ids = prompt_ids(&self.tokenizer, &self.config, &pixels, prompt)?;
        let prompt_len = ids.len();
        match answer {
            Answer::None => {}
            Answer::Waypoints => ids.extend([self.waypoint_id; NUM_WAYPOINTS]),
            Answer::Text(t) => {
                ids.extend(self.tokenizer.encode(t)?);
                ids.push(self.im_end_id);
            }
        }
        let (positions, rope_delta) = positions_of(&ids, &self.config, &pixels)?;
        Ok(Sample { ids, pixels, positions, rope_delta, prompt_len })
    }

    /// Writes config, tokenizer (with the waypoint token), image processor, `maxv1.json` and
    /// the [`CARRIED_FILES`] the source had.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            maxv1_durable::write(&p, text.as_bytes()).map_err(|e| io_err(&p, e))
        };
        let json = |v: &serde_json::Value| serde_json::to_string_pretty(v).expect("json");
        write("config.json", &json(&self.config_json))?;
        write(SETTINGS_FILE, &json(&serde_json::to_value(&self.settings).expect("json")))?;
        write("preprocessor_config.json", &json(&self.preprocessor_config()))?;
        for (name, v) in &self.carried {
            let v = if name == "tokenizer_config.json" { self.tokenizer_config(v.clone()) } else { v.clone() };
            write(name, &json(&v))?;
        }
        write("chat_template.jinja", &self.tokenizer.template)?;
        let tok = dir.join("tokenizer.json");
        self.tokenizer.tokenizer.save(&tok, false).map_err(|e| io_err(&tok, e))
    }
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| ModelError::Readback { what: "waypoints".into(), reason: format!("{e:?}") })
}

impl MaxV1 {
    /// Loads the backbone of checkpoint `dir`, then the head from `waypoint_head.safetensors`
    /// when the folder has one (a Max-V1 checkpoint) or a fresh one from `seed` (a plain
    /// Qwen2.5-VL checkpoint). Under fusion, a 3-channel checkpoint gets its depth channel here.
    /// Tensors beyond the architecture follow [`Weights::check_unused`].
    pub fn load(dir: &Path, processor: &Processor, seed: u64, device: &Device) -> Result<MaxV1> {
        let mut w = Weights::open(dir)?;
        let mut vcfg = processor.config.vision.clone();
        let stored_channels = w.shape("visual.patch_embed.proj.weight").map(|s| s.get(1).copied().unwrap_or(0));
        let add_depth = processor.settings.fusion && stored_channels == Some(3);
        if add_depth {
            vcfg.in_channels = 3;
        }
        let mut vision = VisionTower::load(&mut w, &vcfg, device)?;
        if add_depth {
            vision = vision.with_depth_channel(seed ^ 0xde97);
        }
        let text = TextModel::load(&mut w, &processor.config.text, device)?;
        for k in w.check_unused(dir, processor.config.text.tie_word_embeddings)? {
            tracing::warn!("{}: '{k}' skipped: the head is tied to the embedding", dir.display());
        }
        let d = processor.config.text.hidden_size;
        let head_path = dir.join(HEAD_FILE);
        let head = if head_path.is_file() {
            WaypointHead::from_file(&head_path, d, device)?
        } else {
            WaypointHead::init(d, seed, device)
        };
        Ok(MaxV1 {
            vision,
            text,
            head,
            image_token_id: processor.config.image_token_id as usize,
            waypoint_token_id: processor.waypoint_id as usize,
        })
    }

    /// Saves the model into `dir` (created): the backbone in the HF layout (`model.safetensors`,
    /// or above 5 GB shards with `model.safetensors.index.json`, as transformers writes them),
    /// the head in `waypoint_head.safetensors`, and the processor's files.
    pub fn save(&self, processor: &Processor, dir: &Path, dtype: SaveDtype) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let mut backbone = Vec::new();
        self.vision.export(&mut backbone);
        self.text.export(&mut backbone);
        if dtype.bytes_of(&backbone) > SHARD_BYTES {
            save_sharded(dir, &backbone, dtype, SHARD_BYTES)?;
        } else {
            save_safetensors(&dir.join("model.safetensors"), &backbone, dtype)?;
        }
        let mut head = Vec::new();
        self.head.export(&mut head);
        save_safetensors(&dir.join(HEAD_FILE), &head, SaveDtype::F32)?;
        processor.save(dir)
    }

    /// Vision features merged into the token embeddings of `ids`.
    fn embed(&self, s: &Sample, ids: &[u32], device: &Device) -> Result<Tensor<2>> {
        let x = Tensor::<2>::from_data(
            TensorData::new(s.pixels.data.clone(), [s.pixels.patches(), s.pixels.row_len]),
            device,
        );
        let vision = self.vision.forward(x, &[s.pixels.grid_thw]);
        self.text.embed(ids, self.image_token_id as u32, Some(vision))
    }

    /// The device of the model's parameters.
    pub fn device(&self) -> Device {
        self.head.enc1.weight.val().device()
    }

    /// Teacher-forced (or mixed-input) pass over a regression sample: `prev[t]` is the waypoint
    /// fed to placeholder t (`prev[0] = (0, 0)`); returns the 10 predicted waypoints in metres.
    ///
    /// # Shapes
    /// `prev`: `[10, 2]` -> `[10, 2]`
    pub fn forward_waypoints(&self, s: &Sample, prev: Tensor<2>) -> Result<Tensor<2>> {
        let device = self.device();
        let n = s.ids.len() - s.prompt_len;
        if n != NUM_WAYPOINTS || s.ids[s.prompt_len..].iter().any(|&t| t as usize != self.waypoint_token_id) {
            return Err(ModelError::NotWaypointSample { answer_tokens: n });
        }
        let emb = self.embed(s, &s.ids, &device)?;
        let answer = emb.clone().narrow(0, s.prompt_len, n) + self.head.encode(prev);
        let emb = Tensor::cat(vec![emb.narrow(0, 0, s.prompt_len), answer], 0);
        let h = self.text.hidden(emb, &s.positions, &mut KvCache::default());
        Ok(self.head.decode(h.narrow(0, s.prompt_len, n)))
    }

    /// Prefills the prompt of `s` into `cache`; returns the final hidden state of its last token.
    fn prefill(&self, s: &Sample, cache: &mut KvCache) -> Result<Tensor<2>> {
        let device = self.device();
        let ids = &s.ids[..s.prompt_len];
        let emb = self.embed(s, ids, &device)?;
        let h = self.text.hidden(emb, &s.positions[..s.prompt_len], cache);
        Ok(h.narrow(0, s.prompt_len - 1, 1))
    }

    /// Next waypoint prediction at inference: prefill the image and prompt once, then 10 cached
    /// steps, each fed the waypoint it predicted before. Always 10 finite waypoints (metres); a
    /// non-finite value (a diverged model) is an error, never a silent zero.
    pub fn decode_waypoints(&self, s: &Sample) -> Result<[[f32; 2]; NUM_WAYPOINTS]> {
        let device = self.device();
        let mut cache = KvCache::default();
        self.prefill(s, &mut cache)?;
        let token = self.text.embed(&[self.waypoint_token_id as u32], self.image_token_id as u32, None)?;
        let mut prev = Tensor::<2>::zeros([1, 2], &device);
        let mut out = [[0.0f32; 2]; NUM_WAYPOINTS];
        for (t, slot) in out.iter_mut().enumerate() {
            let pos = (s.prompt_len + t) as i64 + s.rope_delta;
            let h = self.text.hidden(token.clone() + self.head.encode(prev), &[[pos; 3]], &mut cache);
            let w = self.head.decode(h);
            let v = to_vec(w.clone())?;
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
        let n = s.ids.len() - s.prompt_len;
        if n == 0 {
            return Err(ModelError::MissingAnswer);
        }
        let emb = self.embed(s, &s.ids, &device)?;
        let h = self.text.hidden(emb, &s.positions, &mut KvCache::default());
        Ok(self.text.logits(h.narrow(0, s.prompt_len - 1, n)))
    }

    /// Text baseline, inference: greedy decoding with the KV cache until a token of `stop` or
    /// `max_new` tokens; returns the generated ids (without the stop token).
    pub fn generate_text(&self, s: &Sample, max_new: usize, stop: &[u32]) -> Result<Vec<u32>> {
        let mut cache = KvCache::default();
        let h = self.prefill(s, &mut cache)?;
        let mut next = argmax(&to_vec(self.text.logits(h))?);
        let mut out = Vec::new();
        while !stop.contains(&next) && out.len() < max_new {
            out.push(next);
            let pos = (s.prompt_len + out.len() - 1) as i64 + s.rope_delta;
            let emb = self.text.embed(&[next], self.image_token_id as u32, None)?;
            let h = self.text.hidden(emb, &[[pos; 3]], &mut cache);
            next = argmax(&to_vec(self.text.logits(h))?);
        }
        Ok(out)
    }
}
