//! The training configuration: one struct, read from a TOML or JSON file (`--config`), every
//! key optional with the default below, overridden by command-line flags. The resolved
//! configuration is written to `OUT/train_config.json` so every run can be repeated.

use std::path::{Path, PathBuf};

use maxv1_data::prompt::Description;
use maxv1_data::sampler::SamplingMode;
use maxv1_model::chat::ImagePosition;
use maxv1_model::device::{Backend, Precision};
use maxv1_model::export::SaveDtype;
use maxv1_model::hub::ModelSource;
use maxv1_model::planner::Mode;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::gradients::MultiDeviceOptim;
use crate::lora::LoraConfig;

/// The most samples one optimizer step may take (`batch_size x grad_accum x replicas`): far above
/// any real run (the paper's is 8), low enough that the step's bookkeeping cannot overflow.
pub const MAX_SAMPLES_PER_STEP: usize = 1 << 20;

/// Keys that `--resume` may change: they steer how long the run goes, what it writes and how it
/// validates, not the numbers of a step. Any other key differing from the run's
/// `train_config.json` would make the resumed run differ from an uninterrupted one.
pub const RESUMABLE_KEYS: &[&str] = &[
    "epochs",
    "max_steps",
    "log_every",
    "checkpoint_every",
    "checkpoint_minutes",
    "keep_checkpoints",
    "prefetch",
    "val_index",
    "val_limit",
    "val_every",
    "skip_bad_samples",
    "save_dtype",
    // The same run and data moved to another place.
    "out",
    "dataroot",
];

/// Learning-rate shape after warmup.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// Constant.
    Constant,
    /// Cosine decay to 0 at the last step.
    Cosine,
    /// Linear decay to 0 at the last step (HF Trainer's default).
    Linear,
}

/// Scheduled sampling (paper: 0.4, +0.1 per epoch, capped at 0.6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduledSamplingConfig {
    /// Off: pure teacher forcing.
    pub enabled: bool,
    /// p_ss in the first epoch.
    pub start: f64,
    /// Added per epoch.
    pub per_epoch: f64,
    /// Upper bound.
    pub cap: f64,
    /// How the first pass makes the predictions that are fed: `teacher_forced` (the default)
    /// or `sequential`.
    pub first_pass: FirstPassMode,
}

/// How scheduled sampling's first pass (no gradient) predicts the waypoints it may feed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FirstPassMode {
    /// One placeholder after the other, each fed the mixed input chosen before it, so that the
    /// prediction fed at t - 1 is the model's from its own mixed history (the paper's equations
    /// for ŵ_k and w'_{k-1}); a run of predictions fed in a row compounds as at inference.
    Sequential,
    /// All ten placeholders in one pass under teacher forcing: each prediction fed was made
    /// from the ground truth before it, so a prediction fed is one step off the truth at most.
    TeacherForced,
}

impl Default for ScheduledSamplingConfig {
    fn default() -> Self {
        ScheduledSamplingConfig {
            enabled: true,
            start: 0.4,
            per_epoch: 0.1,
            cap: 0.6,
            first_pass: FirstPassMode::TeacherForced,
        }
    }
}

impl ScheduledSamplingConfig {
    /// p_ss of epoch `e` (0-based).
    pub fn p(&self, epoch: usize) -> f64 {
        if !self.enabled { 0.0 } else { (self.start + self.per_epoch * epoch as f64).min(self.cap).clamp(0.0, 1.0) }
    }
}

/// Augmentation of the training draws (see [`crate::augment`]); none by default, as the paper.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Probability that a draw is mirrored left-right (image, waypoints' y, the words left and
    /// right of the prompt).
    pub mirror: f64,
}

/// `grad_clip`: a norm, `null` or the word `"none"` (no clipping).
fn norm_or_none<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Option<f32>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Clip {
        Norm(f32),
        Word(String),
    }
    match Option::<Clip>::deserialize(d)? {
        None => Ok(None),
        Some(Clip::Norm(v)) => Ok(Some(v)),
        Some(Clip::Word(w)) if w == "none" => Ok(None),
        Some(Clip::Word(w)) => Err(serde::de::Error::custom(format!("\"{w}\" is neither a norm nor \"none\""))),
    }
}

/// Every setting of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// A checkpoint folder (Qwen2.5-VL / MiMo-VL, or one written by `maxv1 train`), a hub id
    /// (`org/name[@revision]`, from the HuggingFace cache), or `tiny`, written as that string.
    /// No default: a run must say what it fine-tunes.
    pub model: Option<ModelSource>,
    /// Training index (`maxv1 prepare`).
    pub index: PathBuf,
    /// Dataroot the index's image paths are relative to.
    pub dataroot: PathBuf,
    /// Held-out index for validation (none: no validation).
    pub val_index: Option<PathBuf>,
    /// Validate on at most this many held-out samples (evenly spaced); none: all.
    pub val_limit: Option<usize>,
    /// `regression` (Max-V1) or `text` (the token baseline).
    pub mode: Mode,
    /// RGB-D input (LiDAR depth as a fourth channel).
    pub fusion: bool,
    /// Image budget (pixels after smart_resize); none: the checkpoint's preprocessor config.
    pub max_pixels: Option<u64>,
    /// The prompt's scene description: `scene` (the record's; the paper's setting), `empty`
    /// (the sentence with an empty field: the paper's description ablation) or `omitted` (the
    /// sentence left out).
    pub description: Description,
    /// Where the image stands in the user turn: `before_text` (Qwen2.5-VL's own order, the
    /// default) or `after_text`. A fresh model records it in its `maxv1.json`, which `maxv1
    /// predict` and `maxv1 eval` follow; a checkpoint that has one must agree.
    pub image_position: ImagePosition,
    /// Epochs (one epoch = as many draws as the index has samples).
    pub epochs: usize,
    /// Optimizer steps in all; when set it overrides `epochs`, running as many epochs as the
    /// steps take, as transformers' `max_steps` does (none: `epochs` epochs).
    pub max_steps: Option<usize>,
    /// Samples per micro-batch.
    pub batch_size: usize,
    /// Micro-batches per optimizer step.
    pub grad_accum: usize,
    /// Peak learning rate (paper: 1e-5).
    pub lr: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f32,
    /// AdamW betas.
    pub betas: [f32; 2],
    /// AdamW epsilon.
    pub eps: f32,
    /// Linear warmup from 0 over this many steps.
    pub warmup_steps: usize,
    /// Shape after warmup.
    pub schedule: LrSchedule,
    /// Clip the global gradient norm (PyTorch's `clip_grad_norm_`); none (`"none"` in TOML and
    /// `--set`, which have no null; `null` in JSON): no clipping.
    #[serde(deserialize_with = "norm_or_none")]
    pub grad_clip: Option<f32>,
    /// Scheduled sampling schedule.
    pub scheduled_sampling: ScheduledSamplingConfig,
    /// Balanced sampling by heading category (p = 1 / n_i); off: uniform shuffle.
    pub balanced_sampling: bool,
    /// Augmentation of the training draws (`[augment]` table); none by default.
    pub augment: AugmentConfig,
    /// Train only the language model and head (vision tower frozen).
    pub freeze_vision: bool,
    /// LoRA instead of full fine-tuning (`[lora]` table: rank, alpha, targets, vision); none:
    /// full fine-tuning, as the paper.
    pub lora: Option<LoraConfig>,
    /// Keep only each decoder layer's input in the forward pass and recompute the layers one at a
    /// time in the backward pass (transformers' `gradient_checkpointing`): the graph of one
    /// layer is held at a time, for one more forward pass of compute; the same gradients up to
    /// float summation order.
    pub gradient_checkpointing: bool,
    /// Seed of the head initialisation, data order and scheduled sampling.
    pub seed: u64,
    /// Backend: `flex` (CPU), `ndarray` (CPU), `wgpu` or `cuda` (each of the last three only in a
    /// build with the Cargo feature of the same name).
    pub backend: Backend,
    /// The device indices of `backend` the run uses: empty, the backend's default device; one,
    /// that device; several, data parallelism with one model replica per entry (Burn's
    /// multi-device train step, the optimizer on the first). Each replica takes its own
    /// micro-batches, so a step is `batch_size x grad_accum x replicas` samples. An index may
    /// repeat: the CPU backends have one device (0), and `[0, 0]` runs two replicas side by
    /// side.
    pub devices: Vec<usize>,
    /// With several devices, where the gradients are summed and AdamW runs: `main` (the first
    /// device holds every sum and moment) or `sharded` (each parameter's on one device, picked
    /// from its id: the optimizer's memory spread over the devices).
    pub multi_device_optim: MultiDeviceOptim,
    /// `f32`, or `bf16` (weights, activations, gradients and AdamW moments in bf16; no f32
    /// master weights: Burn has no mixed precision).
    pub precision: Precision,
    /// Precision of the model weights in every checkpoint: `f32`, or `bf16` (the hub's
    /// precision, half the disk; the optimizer state stays f32). Under `precision = "f32"` a
    /// run resumed from a bf16 checkpoint continues from the rounded weights, so it is not bit
    /// for bit the run that would have gone on.
    pub save_dtype: SaveDtype,
    /// Output folder.
    pub out: PathBuf,
    /// Log a metrics line every N steps.
    pub log_every: usize,
    /// Write a checkpoint every N steps (0: at the end of each epoch and of the run only).
    pub checkpoint_every: usize,
    /// Also write one when this many minutes have passed since the last (0: off). Bounds the
    /// work lost when a machine dies without a signal; SIGTERM and Ctrl-C checkpoint anyway.
    pub checkpoint_minutes: f64,
    /// Validate every N steps (0: at the end of each epoch).
    pub val_every: usize,
    /// Keep this many step checkpoints (the best one is kept apart).
    pub keep_checkpoints: usize,
    /// Images decoded and tokenised ahead of the training thread (batches).
    pub prefetch: usize,
    /// A training sample whose image or LiDAR sweep cannot be read is left out of its
    /// micro-batch, logged and counted (`skipped` in metrics.jsonl), instead of stopping the
    /// run. Off: the run stops, naming the sample, after checkpointing the steps done.
    pub skip_bad_samples: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            model: None,
            index: PathBuf::from("train.jsonl"),
            dataroot: PathBuf::from("."),
            val_index: None,
            val_limit: None,
            mode: Mode::Regression,
            fusion: false,
            max_pixels: None,
            description: Description::Scene,
            image_position: ImagePosition::BeforeText,
            epochs: 1,
            max_steps: None,
            batch_size: 8,
            grad_accum: 1,
            lr: 1e-5,
            weight_decay: 0.0,
            betas: [0.9, 0.999],
            eps: 1e-8,
            warmup_steps: 0,
            schedule: LrSchedule::Constant,
            grad_clip: Some(1.0),
            scheduled_sampling: ScheduledSamplingConfig::default(),
            balanced_sampling: true,
            augment: AugmentConfig::default(),
            freeze_vision: false,
            lora: None,
            gradient_checkpointing: false,
            seed: 0,
            backend: Backend::Flex,
            devices: Vec::new(),
            multi_device_optim: MultiDeviceOptim::Main,
            precision: Precision::F32,
            save_dtype: SaveDtype::F32,
            out: PathBuf::from("maxv1-run"),
            log_every: 1,
            checkpoint_every: 0,
            checkpoint_minutes: 30.0,
            val_every: 0,
            keep_checkpoints: 2,
            prefetch: 2,
            skip_bad_samples: false,
        }
    }
}

impl TrainConfig {
    /// Reads a `.toml` or `.json` file; unknown keys are errors (a typo must not be ignored).
    pub fn from_file(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        let bad = |reason: String| TrainError::Config { path: Some(path.to_path_buf()), reason };
        match path.extension().and_then(|e| e.to_str()) {
            Some("toml") => toml::from_str(&text).map_err(|e| bad(e.to_string())),
            Some("json") => serde_json::from_str(&text).map_err(|e| bad(e.to_string())),
            _ => Err(bad("the configuration file must end in .toml or .json".into())),
        }
    }

    /// Checks the values that no run can use.
    pub fn validate(&self) -> Result<()> {
        let bad = |reason: &str| Err(TrainError::Config { path: None, reason: reason.into() });
        if self.batch_size == 0 || self.grad_accum == 0 {
            return bad("batch_size and grad_accum must be at least 1");
        }
        let replicas = self.device_indices().len();
        if self
            .batch_size
            .checked_mul(self.grad_accum)
            .and_then(|n| n.checked_mul(replicas))
            .is_none_or(|n| n > MAX_SAMPLES_PER_STEP)
        {
            return Err(TrainError::Config {
                path: None,
                reason: format!(
                    "batch_size x grad_accum x replicas = {} x {} x {replicas} is over {MAX_SAMPLES_PER_STEP} samples per step",
                    self.batch_size, self.grad_accum
                ),
            });
        }
        if !(self.checkpoint_minutes.is_finite() && self.checkpoint_minutes >= 0.0) {
            return bad("checkpoint_minutes must be a number of minutes >= 0 (0: off)");
        }
        if self.grad_clip.is_some_and(|c| !(c.is_finite() && c > 0.0)) {
            return bad("grad_clip must be a positive norm, or \"none\" for no clipping");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr must be a positive number");
        }
        if self.epochs == 0 && self.max_steps.is_none() {
            return bad("epochs must be at least 1 (or max_steps set)");
        }
        if self.max_steps == Some(0) {
            return bad("max_steps must be at least 1 (unset: train for epochs)");
        }
        if self.log_every == 0 {
            return bad("log_every must be at least 1");
        }
        let ss = &self.scheduled_sampling;
        if !(0.0..=1.0).contains(&ss.start) || !(0.0..=1.0).contains(&ss.cap) {
            return bad("scheduled_sampling.start and .cap are probabilities in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.augment.mirror) {
            return bad("augment.mirror is a probability in [0, 1]");
        }
        if let Some(l) = &self.lora {
            l.validate()?;
            if self.fusion {
                return bad(
                    "LoRA with fusion: the depth channel of the patch embedding is new and must be trained in full; use full fine-tuning for RGB-D",
                );
            }
        }
        self.backend.require()?;
        if self.precision == Precision::Bf16 && !self.backend.supports_bf16() {
            return bad("bf16 needs a backend with bf16 (flex, wgpu, cuda), not ndarray");
        }
        self.model_source().map(|_| ())
    }

    /// Sets one key, as the command line's `--set key=value` does: `key` is a field, or a table's
    /// field with a dot (`scheduled_sampling.cap`, `lora.rank`); `value` is read as a TOML value
    /// (`2e-5`, `true`, `[0, 1]`, `"cuda"`), or as a string when it is not one (`cuda`). An
    /// unknown key or a value of the wrong type is an error naming both.
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        let bad = |reason: String| TrainError::Config { path: None, reason: format!("{key} = {value}: {reason}") };
        let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let parsed = serde_json::to_value(parsed).map_err(|e| bad(e.to_string()))?;
        let mut tree = serde_json::to_value(&*self).expect("json");
        let mut node = &mut tree;
        let parts: Vec<&str> = key.split('.').collect();
        for (i, part) in parts.iter().enumerate() {
            let obj = match node {
                serde_json::Value::Null if parts[..i] == ["lora"] => {
                    // The absent optional `[lora]` table: start it from its defaults.
                    *node = serde_json::to_value(LoraConfig::default()).expect("json");
                    node.as_object_mut().expect("a table")
                }
                serde_json::Value::Object(o) => o,
                _ => return Err(bad(format!("'{}' is not a table", parts[..i].join(".")))),
            };
            if !obj.contains_key(*part) {
                return Err(bad(format!("unknown key '{}'", parts[..=i].join("."))));
            }
            node = obj.get_mut(*part).expect("checked");
        }
        *node = parsed;
        *self = serde_json::from_value(tree).map_err(|e| bad(e.to_string()))?;
        Ok(())
    }

    /// The keys, other than [`RESUMABLE_KEYS`], whose values differ from `saved`, each as
    /// `key: saved -> now`.
    pub fn changes_breaking_resume(&self, saved: &TrainConfig) -> Vec<String> {
        let (now, was) = (serde_json::to_value(self).expect("json"), serde_json::to_value(saved).expect("json"));
        let (Some(now), Some(was)) = (now.as_object(), was.as_object()) else { return Vec::new() };
        // The run may move to other devices, as long as it keeps its number of replicas.
        let same_replicas = self.device_indices().len() == saved.device_indices().len();
        now.iter()
            .filter(|(k, _)| !(RESUMABLE_KEYS.contains(&k.as_str()) || same_replicas && k.as_str() == "devices"))
            .filter(|(k, v)| was.get(*k) != Some(*v))
            .map(|(k, v)| format!("{k}: {} -> {v}", was.get(k).unwrap_or(&serde_json::Value::Null)))
            .collect()
    }

    /// What the run fine-tunes (an error when the configuration does not say).
    pub fn model_source(&self) -> Result<&ModelSource> {
        self.model.as_ref().ok_or(TrainError::NoModel)
    }

    /// The device index of each replica (one entry without data parallelism).
    pub fn device_indices(&self) -> Vec<Option<usize>> {
        if self.devices.is_empty() { vec![None] } else { self.devices.iter().map(|&i| Some(i)).collect() }
    }

    /// How an epoch draws the training samples: balanced (p = 1/n_i, with replacement) or a
    /// plain shuffle.
    pub fn sampling_mode(&self) -> SamplingMode {
        if self.balanced_sampling { SamplingMode::WithReplacement } else { SamplingMode::Uniform }
    }

    /// Samples of one optimizer step: `batch_size x grad_accum x replicas`.
    pub fn samples_per_step(&self) -> usize {
        self.batch_size * self.grad_accum * self.device_indices().len()
    }

    /// Learning rate at optimizer step `step` (0-based) of `total`.
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total.saturating_sub(self.warmup_steps).max(1) as f64;
        let done = (step - self.warmup_steps) as f64 / span;
        match self.schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => self.lr * 0.5 * (1.0 + (std::f64::consts::PI * done).cos()),
            LrSchedule::Linear => self.lr * (1.0 - done),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_schedule_of_scheduled_sampling() {
        let ss = ScheduledSamplingConfig::default();
        let p: Vec<f64> = (0..5).map(|e| ss.p(e)).collect();
        assert!((p[0] - 0.4).abs() < 1e-12 && (p[1] - 0.5).abs() < 1e-12);
        assert!((p[2] - 0.6).abs() < 1e-12 && (p[4] - 0.6).abs() < 1e-12);
        assert_eq!(ScheduledSamplingConfig { enabled: false, ..ss }.p(3), 0.0);
    }

    #[test]
    fn lr_warmup_and_decay() {
        let c = TrainConfig { lr: 1.0, warmup_steps: 4, schedule: LrSchedule::Cosine, ..Default::default() };
        assert_eq!(c.lr_at(0, 14), 0.25);
        assert_eq!(c.lr_at(3, 14), 1.0);
        assert_eq!(c.lr_at(4, 14), 1.0);
        assert!((c.lr_at(9, 14) - 0.5).abs() < 1e-12);
        let l = TrainConfig { lr: 2.0, schedule: LrSchedule::Linear, ..Default::default() };
        assert_eq!(l.lr_at(5, 10), 1.0);
    }

    #[test]
    fn any_key_can_be_set_from_the_command_line() {
        let mut c = TrainConfig::default();
        c.set("lr", "2e-5").unwrap();
        c.set("scheduled_sampling.cap", "0.5").unwrap();
        c.set("devices", "[0, 1]").unwrap();
        c.set("backend", "ndarray").unwrap();
        c.set("max_pixels", "200704").unwrap();
        c.set("lora.rank", "8").unwrap();
        assert_eq!((c.lr, c.scheduled_sampling.cap, c.devices.clone()), (2e-5, 0.5, vec![0, 1]));
        assert_eq!(
            (c.backend, c.max_pixels, c.lora.as_ref().map(|l| l.rank)),
            (Backend::Ndarray, Some(200704), Some(8))
        );
        assert_eq!(c.lora.as_ref().unwrap().alpha, LoraConfig::default().alpha, "the rest of [lora] from its defaults");
        let e = c.set("learning_rate", "1").unwrap_err().to_string();
        assert!(e.contains("learning_rate = 1") && e.contains("unknown key 'learning_rate'"), "{e}");
        let e = c.set("scheduled_sampling.capp", "1").unwrap_err().to_string();
        assert!(e.contains("unknown key 'scheduled_sampling.capp'"), "{e}");
        let e = c.set("batch_size", "eight").unwrap_err().to_string();
        assert!(e.contains("batch_size") && e.contains("eight"), "{e}");
        c.set("grad_clip", "none").unwrap();
        assert_eq!(c.grad_clip, None);
        c.set("grad_clip", "2.5").unwrap();
        assert_eq!(c.grad_clip, Some(2.5));
        let e = c.set("grad_clip", "off").unwrap_err().to_string();
        assert!(e.contains("\"off\" is neither a norm nor \"none\""), "{e}");
        c.set("grad_clip", "-1").unwrap();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("grad_clip must be a positive norm"), "{e}");
        c.set("grad_clip", "1.0").unwrap();
        assert_eq!(c.scheduled_sampling.first_pass, FirstPassMode::TeacherForced);
        c.set("scheduled_sampling.first_pass", "sequential").unwrap();
        assert_eq!(c.scheduled_sampling.first_pass, FirstPassMode::Sequential);
        let e = c.set("scheduled_sampling.first_pass", "free_running").unwrap_err().to_string();
        assert!(e.contains("free_running") && e.contains("sequential"), "{e}");
    }

    #[test]
    fn files_in_both_formats_and_unknown_keys() {
        let d = tempfile::tempdir().unwrap();
        let t = d.path().join("run.toml");
        std::fs::write(&t, "lr = 2e-5\nbatch_size = 4\ngrad_clip = \"none\"\n[scheduled_sampling]\ncap = 0.5\n")
            .unwrap();
        let c = TrainConfig::from_file(&t).unwrap();
        assert_eq!((c.lr, c.batch_size, c.scheduled_sampling.cap, c.epochs), (2e-5, 4, 0.5, 1));
        // No clipping survives the run's JSON copy (null) and a file that does not name it clips.
        assert_eq!(c.grad_clip, None);
        let back: TrainConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back.grad_clip, None);
        assert_eq!(serde_json::from_str::<TrainConfig>("{}").unwrap().grad_clip, Some(1.0));
        let j = d.path().join("run.json");
        std::fs::write(&j, r#"{"mode": "text", "epochs": 8}"#).unwrap();
        assert_eq!(TrainConfig::from_file(&j).unwrap().mode, Mode::Text);
        std::fs::write(&t, "learning_rate = 1e-5\n").unwrap();
        let e = TrainConfig::from_file(&t).unwrap_err().to_string();
        assert!(e.contains("run.toml") && e.contains("learning_rate"), "{e}");
    }
}
