//! The processor: everything that turns a camera image and a prompt into a [`Sample`] (config,
//! tokenizer with the waypoint token, image processor, Max-V1 settings), and writes those files
//! back into a checkpoint folder. The preprocessing itself is `crate::preprocess`.

use std::path::Path;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::NUM_WAYPOINTS;
use super::waypoint_head::COORD_SCALE;
use crate::backbone::{positions_of, prompt_ids};
use crate::chat::{ChatTokenizer, ImagePosition};
use crate::config::QwenVlConfig;
use crate::error::{ModelError, Result};
use crate::preprocess::{ImageProcessorConfig, PixelValues, preprocess};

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
    /// Where the image stands in the user turn (before the text in checkpoints that do not say).
    #[serde(default)]
    pub image_position: ImagePosition,
}

impl Settings {
    /// The settings of a folder without `maxv1.json`: a fresh fine-tuning run's.
    pub fn fresh(mode: Mode, fusion: bool, image_position: ImagePosition) -> Settings {
        Settings {
            mode,
            fusion,
            coord_scale: COORD_SCALE,
            waypoint_token: crate::chat::WAYPOINT_TOKEN.into(),
            image_position,
        }
    }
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

impl Sample {
    /// The ids and positions a text-baseline training pass feeds the decoder: all but the last
    /// token, which is only ever a target (the row that would read it predicts past the answer).
    pub fn answer_input(&self) -> (&[u32], &[[i64; 3]]) {
        let fed = self.ids.len().saturating_sub(1);
        (&self.ids[..fed], &self.positions[..fed])
    }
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

pub(crate) fn io_err(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::BadConfig { path: path.to_path_buf(), reason: e.to_string() }
}

impl Processor {
    /// Reads a checkpoint folder's config, tokenizer, image processor and `maxv1.json` (when
    /// absent: `mode` and `fusion` as given and the image before the text, for a fresh
    /// fine-tuning run). Adds the waypoint token; its embedding row must exist.
    pub fn from_dir(dir: &Path, mode: Mode, fusion: bool) -> Result<Processor> {
        Processor::open(dir, Settings::fresh(mode, fusion, ImagePosition::BeforeText))
    }

    /// As [`Processor::from_dir`], with `fresh` the settings of a folder without `maxv1.json`.
    pub fn open(dir: &Path, fresh: Settings) -> Result<Processor> {
        let cfg_path = dir.join("config.json");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| io_err(&cfg_path, e))?;
        let mut config_json: serde_json::Value = serde_json::from_str(&text).map_err(|e| io_err(&cfg_path, e))?;
        let settings_path = dir.join(SETTINGS_FILE);
        let settings = if settings_path.is_file() {
            let t = std::fs::read_to_string(&settings_path).map_err(|e| io_err(&settings_path, e))?;
            serde_json::from_str(&t).map_err(|e| io_err(&settings_path, e))?
        } else {
            fresh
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
        let mut ids = prompt_ids(&self.tokenizer, &self.config, &pixels, prompt, self.settings.image_position)?;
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
