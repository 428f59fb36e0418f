//! The training loop: balanced sampling of the index, two-pass scheduled sampling, the L2
//! distance loss (or the text baseline's cross-entropy), AdamW with warmup / decay and global
//! gradient-norm clipping, validation with maxv1-eval's metrics, checkpoints that resume
//! exactly, `metrics.jsonl` and a loss-curve picture.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::tensor::Device;
use maxv1_data::index::{IndexRecord, read_index};
use maxv1_data::prompt::PromptBuilder;
use maxv1_data::sampler::BalancedSampler;
use maxv1_data::waypoints::HeadingCategory;
use maxv1_eval::l2::Horizons;
use maxv1_eval::plot::plot_curves;
use maxv1_eval::report::{ReportOptions, build_report};
use maxv1_model::device::{Placement, Precision};
use maxv1_model::export::SaveDtype;
use maxv1_model::hub::{HubEnv, ModelSource};
use maxv1_model::planner::{HEAD_FILE, MaxV1, Mode, NUM_WAYPOINTS, Processor, Settings, WaypointHead};
use serde::{Deserialize, Serialize};

use crate::adamw::{Hyper, ResumableAdamW};
use crate::augment::{Draw, view_of};
use crate::checkpoint::{
    OPTIMIZER_FILE, TINY_INIT_DIR, TrainState, first_non_finite, read_state, resolve, save_step, save_to, update_state,
};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::examples::{DepthSource, ExampleSource, prefetch};
use crate::micro_batch::MicroBatch;
use crate::parallel::Executor;
use crate::predict::{predict, spread};
use crate::run_lock::RunLock;
use crate::tensorboard::EventWriter;

/// One line of `metrics.jsonl` per logged step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    /// Optimizer steps done (1-based).
    pub step: usize,
    /// Epoch of this step (0-based).
    pub epoch: usize,
    /// Loss of the step (mean over its samples).
    pub loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Scheduled-sampling probability of the epoch.
    pub p_ss: f64,
    /// Training throughput of the step.
    pub samples_per_s: f64,
    /// Fraction of the placeholders (with ground truth) that were fed a prediction.
    pub ss_fraction: f64,
    /// Heading categories of the step's samples.
    pub categories: BTreeMap<String, usize>,
    /// Samples left out of the step because they could not be loaded (`skip_bad_samples`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub skipped: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// One validation, logged as `{"step", "epoch", "val": {...}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValLog {
    /// Optimizer steps done.
    pub step: usize,
    /// Epoch.
    pub epoch: usize,
    /// Figures.
    pub val: ValFigures,
}

/// Validation figures (maxv1-eval, valid-step protocol).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValFigures {
    /// Samples evaluated.
    pub n: usize,
    /// ST-P3 convention.
    pub l2_avg: Horizons,
    /// UniAD convention.
    pub l2_max: Horizons,
    /// Unparsable text answers (text mode).
    pub failed: usize,
    /// Tokens decoded per trajectory.
    pub tokens_per_trajectory: f64,
}

/// What a run is about to do.
#[derive(Debug, Clone)]
pub struct RunInfo {
    /// The model folder it starts from.
    pub model_dir: PathBuf,
    /// First step (0, or the resumed checkpoint's).
    pub start_step: usize,
    /// Last step.
    pub total_steps: usize,
    /// Optimizer steps per epoch.
    pub steps_per_epoch: usize,
    /// Samples per optimizer step (batch size x gradient accumulation x replicas).
    pub samples_per_step: usize,
    /// Model replicas (devices) a step is spread over.
    pub replicas: usize,
    /// Training samples.
    pub train_samples: usize,
    /// Samples left out because no future step of theirs is valid (both modes).
    pub dropped_no_future: usize,
    /// Validation samples per validation.
    pub val_samples: usize,
    /// Parameters of the model.
    pub parameters: usize,
    /// Parameters that are trained (all but a frozen vision tower; under LoRA the factors and
    /// the head).
    pub trainable_parameters: usize,
    /// Training samples per heading category.
    pub category_counts: [usize; 4],
    /// Steps between logged steps (`log_every`).
    pub log_every: usize,
    /// Where the prompt's chat template came from.
    pub chat_template: String,
}

/// Receives the progress of a run (the CLI draws a progress bar; tests record).
pub trait Observer {
    /// Before the first step.
    fn start(&mut self, _info: &RunInfo) {}
    /// After each optimizer step.
    fn step(&mut self, _log: &StepLog) {}
    /// After each validation.
    fn validation(&mut self, _log: &ValLog) {}
    /// A checkpoint was written.
    fn checkpoint(&mut self, _dir: &Path) {}
    /// Work between steps begins: loading the model, writing a checkpoint, validating.
    fn phase(&mut self, _what: &str) {}
}

/// An observer that ignores everything.
pub struct Quiet;
impl Observer for Quiet {}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct Summary {
    /// Steps done.
    pub steps: usize,
    /// Loss of the last step.
    pub last_loss: Option<f64>,
    /// Last validation.
    pub last_val: Option<ValFigures>,
    /// Best validation L2_avg (mean of 1/2/3 s) and its step.
    pub best: Option<(f64, usize)>,
    /// The newest checkpoint.
    pub last_checkpoint: Option<PathBuf>,
    /// Stopped by the stop flag (Ctrl-C, SIGTERM).
    pub interrupted: bool,
    /// Training samples left out because they could not be loaded (`skip_bad_samples`).
    pub skipped: usize,
}

/// Reads the configuration of an existing run folder (to resume it).
pub fn run_config(run: &Path) -> Result<TrainConfig> {
    TrainConfig::from_file(&run.join("train_config.json"))
}

struct MetricsFile {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsFile {
    /// Opens `metrics.jsonl` for appending, first dropping lines after `keep_until` (a resumed
    /// run logs those steps again).
    fn open(path: &Path, keep_until: usize) -> Result<(MetricsFile, Vec<StepLog>, Vec<ValLog>)> {
        let (mut steps, mut vals, mut kept) = (Vec::new(), Vec::new(), String::new());
        if let Ok(text) = std::fs::read_to_string(path) {
            for line in text.lines() {
                let v: serde_json::Value = match serde_json::from_str(line) {
                    Ok(v) => v,
                    Err(_) => continue,
                };
                if v["step"].as_u64().is_some_and(|s| s as usize <= keep_until) {
                    if v.get("val").is_some() {
                        vals.extend(serde_json::from_value::<ValLog>(v).ok());
                    } else {
                        steps.extend(serde_json::from_value::<StepLog>(v).ok());
                    }
                    kept.push_str(line);
                    kept.push('\n');
                }
            }
        }
        maxv1_data::durable::write(path, kept.as_bytes()).map_err(|e| TrainError::io(path, e))?;
        let file = std::fs::OpenOptions::new().append(true).open(path).map_err(|e| TrainError::io(path, e))?;
        Ok((MetricsFile { path: path.to_path_buf(), file }, steps, vals))
    }

    fn write(&mut self, v: &impl Serialize) -> Result<()> {
        let line = serde_json::to_string(v).expect("json");
        writeln!(self.file, "{line}").and_then(|_| self.file.flush()).map_err(|e| TrainError::io(&self.path, e))
    }
}

/// The loss curve. In regression mode the loss is drawn as `sqrt(loss / 10)`, the RMS error of
/// a waypoint in metres, on the same axis as the validation L2; the first steps' spikes are
/// clipped (at 1.5x the 95th percentile) so the rest of the curve stays readable.
fn loss_curve(path: &Path, mode: Mode, steps: &[StepLog], vals: &[ValLog]) -> Result<()> {
    let y = |l: f64| if mode == Mode::Regression { (l / NUM_WAYPOINTS as f64).sqrt() } else { l };
    let mut sorted: Vec<f64> = steps.iter().map(|s| y(s.loss)).filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let clip = sorted.get(sorted.len() * 95 / 100).copied().unwrap_or(f64::INFINITY) * 1.5;
    let loss: Vec<[f64; 2]> = steps.iter().map(|s| [s.step as f64, y(s.loss).min(clip)]).collect();
    let val: Vec<[f64; 2]> = vals.iter().map(|v| [v.step as f64, v.val.l2_avg.avg]).collect();
    let name = if mode == Mode::Regression { "train sqrt(loss / 10) (m)" } else { "train cross-entropy" };
    let img = plot_curves(&[(name.into(), loss), ("val L2_avg avg (m)".into(), val)], "Max-V1 training");
    img.save(path).map_err(|e| TrainError::io(path, std::io::Error::other(e.to_string())))
}

/// The model a run starts from: `cfg.model` (a folder, or a hub id resolved in the HuggingFace
/// cache), or for the `tiny` preset the folder it is written to in the run (kept: a LoRA run
/// resumes from it).
fn base_model_dir(cfg: &TrainConfig) -> Result<PathBuf> {
    Ok(HubEnv::from_env().resolve(cfg.model_source()?)?.unwrap_or_else(|| cfg.out.join(TINY_INIT_DIR)))
}

/// Runs (or with `resume`, continues) the training described by `cfg`. Writes into `cfg.out`:
/// `train_config.json`, `metrics.jsonl`, `tensorboard/`, `loss_curve.png`, `checkpoints/step-N/`, `latest`,
/// `best/`. Returns when the steps are done, or early, after a checkpoint, when `stop` is set.
///
/// The phases (private functions of this module): `prepare_run` (devices, where the weights
/// come from, the configuration written), `load_model` (processor, model, LoRA, optimizer),
/// `load_data` (the index, the sampler, the validation set), then the loop of `Run`: a step, a
/// checkpoint when due, validation when due.
pub fn train(cfg: &TrainConfig, resume: bool, obs: &mut dyn Observer, stop: &AtomicBool) -> Result<Summary> {
    cfg.validate()?;
    let _lock = RunLock::acquire(&cfg.out)?;
    let start = prepare_run(cfg, resume)?;
    obs.phase("loading the model");
    let loaded = load_model(cfg, resume, &start.model_dir, &start.devices[0])?;
    let data = load_data(cfg)?;
    let mut run = Run::new(cfg, resume, start, loaded, data, obs)?;
    run.steps(obs, stop)?;
    Ok(run.summary())
}

/// Where a run starts: its devices, the model folder its weights come from, the loop state.
struct RunStart {
    /// One autodiff device per replica; the first holds the model, the optimizer and validation.
    devices: Vec<Device>,
    executor: Executor,
    model_dir: PathBuf,
    state: TrainState,
}

/// The devices, the weights' folder (the newest checkpoint when resuming, after refusing
/// changes that would break exactness), and `train_config.json` written.
fn prepare_run(cfg: &TrainConfig, resume: bool) -> Result<RunStart> {
    let out = &cfg.out;
    let devices = cfg
        .device_indices()
        .into_iter()
        .map(|index| {
            let base = Placement { backend: cfg.backend, index, precision: cfg.precision }.device()?;
            Ok(base.autodiff())
        })
        .collect::<Result<Vec<Device>>>()?;
    let executor = Executor::new(&devices, cfg.multi_device_optim);
    let (model_dir, state) = if resume {
        let changes = cfg.changes_breaking_resume(&run_config(out)?);
        if !changes.is_empty() {
            return Err(TrainError::ResumeChanges { dir: out.clone(), changes });
        }
        let dir = resolve(out)?;
        let state = read_state(&dir)?;
        if cfg.save_dtype == SaveDtype::Bf16 && cfg.precision == Precision::F32 {
            tracing::warn!("resuming f32 training from bf16 weights: the run goes on from rounded weights");
        }
        (dir, state)
    } else {
        check_fresh(out)?;
        let dir = base_model_dir(cfg)?;
        if cfg.model == Some(ModelSource::Tiny) {
            maxv1_model::presets::write_tiny(&dir, cfg.seed)?;
        }
        (dir, TrainState::default())
    };
    let cfg_path = out.join("train_config.json");
    maxv1_data::durable::write(&cfg_path, serde_json::to_string_pretty(cfg).expect("json").as_bytes())
        .map_err(|e| TrainError::io(&cfg_path, e))?;
    Ok(RunStart { devices, executor, model_dir, state })
}

/// The model and what drives it.
struct LoadedModel {
    processor: Processor,
    model: MaxV1,
    optim: ModuleOptimizer,
    parameters: usize,
    trainable_parameters: usize,
}

/// The processor (mode and fusion checked against the checkpoint's, the image budget applied),
/// the model (with LoRA attached or restored, the vision tower frozen if asked) and AdamW (its
/// state restored when resuming).
fn load_model(cfg: &TrainConfig, resume: bool, model_dir: &Path, device: &Device) -> Result<LoadedModel> {
    let load = tracing::info_span!("loading the model", dir = %model_dir.display()).entered();
    let mut processor = Processor::open(model_dir, Settings::fresh(cfg.mode, cfg.fusion, cfg.image_position))?;
    let had = &processor.settings;
    if (had.mode, had.fusion, had.image_position) != (cfg.mode, cfg.fusion, cfg.image_position) {
        return Err(TrainError::Config {
            path: Some(model_dir.join(maxv1_model::planner::SETTINGS_FILE)),
            reason: format!(
                "the checkpoint was trained with mode {:?}, fusion {}, image position {:?}; the run asks for mode \
                 {:?}, fusion {}, image position {:?}",
                had.mode, had.fusion, had.image_position, cfg.mode, cfg.fusion, cfg.image_position
            ),
        });
    }
    if let Some(mp) = cfg.max_pixels {
        processor.image_processor.max_pixels = mp;
        processor.image_processor.min_pixels = processor.image_processor.min_pixels.min(mp);
    }
    let mut model = match (&cfg.lora, resume) {
        // The checkpoint holds merged weights; LoRA continues from the base and the saved factors.
        (Some(l), true) => {
            let mut m = MaxV1::load(&base_model_dir(cfg)?, &processor, cfg.seed, device)?;
            m.waypoint_head =
                WaypointHead::from_file(&model_dir.join(HEAD_FILE), processor.config.text.hidden_size, device)?;
            crate::lora::restore(crate::lora::attach(m, l, cfg.seed)?, &model_dir.join(crate::lora::ADAPTER_FILE))?
        }
        (Some(l), false) => crate::lora::attach(MaxV1::load(model_dir, &processor, cfg.seed, device)?, l, cfg.seed)?,
        (None, _) => MaxV1::load(model_dir, &processor, cfg.seed, device)?,
    };
    if cfg.freeze_vision {
        model.vlm.model.visual = model.vlm.model.visual.freeze();
    }
    let parameters = model.num_params();
    let trainable_parameters = crate::lora::trainable_parameters(&model);
    let hyper = Hyper { betas: cfg.betas, epsilon: cfg.eps, weight_decay: cfg.weight_decay };
    // Global-norm clipping is the trainer's own (`gradients`), so the optimizer has none.
    let mut optim = ModuleOptimizer::from(ResumableAdamW::new(hyper));
    if resume {
        let p = model_dir.join(OPTIMIZER_FILE);
        optim = optim
            .load(&p)
            .map_err(|e| TrainError::Checkpoint { path: p.clone(), reason: format!("optimizer state: {e:?}") })?;
    }
    drop(load);
    tracing::info!(parameters, trainable_parameters, "model loaded from {}", model_dir.display());
    Ok(LoadedModel { processor, model, optim, parameters, trainable_parameters })
}

/// The training samples, how they are drawn, and the validation samples.
struct TrainData {
    source: Arc<ExampleSource>,
    sampler: BalancedSampler,
    dropped_no_future: usize,
    val: Option<(ExampleSource, Vec<usize>)>,
}

/// Reads the index (leaving out samples with no valid future step), builds the sampler, checks
/// that every file exists, and picks the validation samples.
fn load_data(cfg: &TrainConfig) -> Result<TrainData> {
    let depth = |root: &Path| -> Result<Option<DepthSource>> {
        if cfg.fusion { Ok(Some(DepthSource::nuscenes(root, None)?)) } else { Ok(None) }
    };
    let mut records = read_index(&cfg.index)?;
    let before = records.len();
    // A sample with no valid future step (a scene's last keyframe) teaches nothing: its loss is
    // 0 whatever the model says. It stays in the index and out of training and of the category
    // counts that balanced sampling draws by.
    records.retain(IndexRecord::has_future);
    let dropped_no_future = before - records.len();
    if records.is_empty() {
        return Err(TrainError::Config {
            path: Some(cfg.index.clone()),
            reason: format!("no training samples: none of the {before} has a valid future step"),
        });
    }
    let prompts = PromptBuilder { description: cfg.description };
    let categories: Vec<HeadingCategory> = records.iter().map(|r| r.category).collect();
    let sampler = BalancedSampler::new(&categories, cfg.sampling_mode(), cfg.seed);
    let source =
        Arc::new(ExampleSource { records, dataroot: cfg.dataroot.clone(), prompts, depth: depth(&cfg.dataroot)? });
    if !cfg.skip_bad_samples {
        check_files(&source, &cfg.index)?;
    }
    let val = match &cfg.val_index {
        None => None,
        Some(p) => {
            let records: Vec<IndexRecord> = read_index(p)?;
            let idx = spread(records.len(), cfg.val_limit);
            if idx.is_empty() {
                return Err(TrainError::Config {
                    path: Some(p.clone()),
                    reason: format!(
                        "no validation samples ({} records, val_limit {:?}): leave val_index out to train without validation",
                        records.len(),
                        cfg.val_limit
                    ),
                });
            }
            let src = ExampleSource { records, dataroot: cfg.dataroot.clone(), prompts, depth: depth(&cfg.dataroot)? };
            check_files(&src, p)?;
            Some((src, idx))
        }
    };
    Ok(TrainData { source, sampler, dropped_no_future, val })
}

/// A run in progress: the model and optimizer, the data, the loop state and the logs.
struct Run<'a> {
    cfg: &'a TrainConfig,
    executor: Executor,
    /// Always `Some` between steps (a step moves it through the optimizer).
    model: Option<MaxV1>,
    optim: ModuleOptimizer,
    processor: Arc<Processor>,
    data: TrainData,
    state: TrainState,
    /// Micro-batches per step (`grad_accum x replicas`) and samples per step.
    micro_per_step: usize,
    per_step: usize,
    steps_per_epoch: usize,
    total_steps: usize,
    metrics: MetricsFile,
    events: EventWriter,
    step_logs: Vec<StepLog>,
    val_logs: Vec<ValLog>,
    last_loss: Option<f64>,
    last_val: Option<ValFigures>,
    last_checkpoint: Option<PathBuf>,
    /// The step of the newest checkpoint: an error after a later step saves first (`stopped`).
    saved_step: usize,
    last_save: Instant,
    skipped_total: usize,
    interrupted: bool,
}

impl<'a> Run<'a> {
    /// The step counts, the logs (a resumed run's kept up to its step), and `obs.start`.
    fn new(
        cfg: &'a TrainConfig,
        resume: bool,
        start: RunStart,
        loaded: LoadedModel,
        data: TrainData,
        obs: &mut dyn Observer,
    ) -> Result<Run<'a>> {
        let RunStart { executor, model_dir, state, .. } = start;
        // Each replica takes its own micro-batches: a step is batch_size x grad_accum x replicas.
        let micro_per_step = cfg.grad_accum * executor.replicas();
        let per_step = cfg.samples_per_step();
        let n = data.source.records.len();
        let steps_per_epoch = (n / per_step).max(1);
        // As transformers' `TrainingArguments.max_steps`: when set it overrides the epoch count.
        let total_steps = cfg.max_steps.unwrap_or(cfg.epochs * steps_per_epoch);
        let processor = Arc::new(loaded.processor);
        obs.start(&RunInfo {
            model_dir: model_dir.clone(),
            start_step: state.step,
            total_steps,
            steps_per_epoch,
            samples_per_step: per_step,
            replicas: executor.replicas(),
            train_samples: n,
            dropped_no_future: data.dropped_no_future,
            val_samples: data.val.as_ref().map_or(0, |v| v.1.len()),
            parameters: loaded.parameters,
            trainable_parameters: loaded.trainable_parameters,
            category_counts: data.sampler.category_counts(),
            log_every: cfg.log_every,
            chat_template: processor.tokenizer.template_source().to_string(),
        });
        let (metrics, step_logs, val_logs) = MetricsFile::open(&cfg.out.join("metrics.jsonl"), state.step)?;
        let events = EventWriter::create(&cfg.out.join(TENSORBOARD_DIR), resume.then_some(state.step))?;
        Ok(Run {
            cfg,
            executor,
            model: Some(loaded.model),
            optim: loaded.optim,
            processor,
            data,
            micro_per_step,
            per_step,
            steps_per_epoch,
            total_steps,
            metrics,
            events,
            last_val: val_logs.last().map(|v| v.val.clone()),
            step_logs,
            val_logs,
            last_loss: None,
            last_checkpoint: resume.then_some(model_dir),
            saved_step: state.step,
            state,
            last_save: Instant::now(),
            skipped_total: 0,
            interrupted: false,
        })
    }

    fn model(&self) -> &MaxV1 {
        self.model.as_ref().expect("the model is in place between steps")
    }

    /// `e`, after saving the steps done since the last checkpoint.
    fn stopped(&self, e: TrainError) -> TrainError {
        stopped(e, self.cfg, self.model(), &self.processor, &self.optim, &self.state, self.saved_step)
    }

    /// Epoch after epoch until the last step, or until `stop` is set (after a checkpoint).
    fn steps(&mut self, obs: &mut dyn Observer, stop: &AtomicBool) -> Result<()> {
        let cfg = self.cfg;
        let mut epoch = self.state.step / self.steps_per_epoch;
        while self.state.step < self.total_steps && !self.interrupted {
            let order = self.data.sampler.epoch(epoch as u64);
            let first_step = self.state.step % self.steps_per_epoch;
            let last_step = self.steps_per_epoch.min(first_step + (self.total_steps - self.state.step));
            // Micro-batches of this epoch from the current step on; indices wrap so every batch is full.
            let draw = |position: usize| Draw {
                index: order[position % order.len()],
                view: view_of(cfg.seed, epoch, position, cfg.augment.mirror),
            };
            let batches: Vec<Vec<Draw>> = (first_step * self.micro_per_step..last_step * self.micro_per_step)
                .map(|m| (0..cfg.batch_size).map(|j| draw(m * cfg.batch_size + j)).collect())
                .collect();
            let mut loader = prefetch(
                self.data.source.clone(),
                self.processor.clone(),
                batches,
                true,
                cfg.prefetch * self.micro_per_step,
                cfg.skip_bad_samples,
            );
            let p_ss = if cfg.mode == Mode::Regression { cfg.scheduled_sampling.p(epoch) } else { 0.0 };
            for _ in first_step..last_step {
                let log = self.step(&mut loader, epoch, p_ss)?;
                obs.step(&log);
                if self.state.step.is_multiple_of(cfg.log_every) || self.state.step == self.total_steps {
                    let written =
                        self.metrics.write(&log).and_then(|_| self.events.scalars(log.step, &step_scalars(&log)));
                    written.map_err(|e| self.stopped(e))?;
                    self.step_logs.push(log);
                }
                if self.after_step(obs, epoch, stop.load(Ordering::SeqCst))? {
                    break;
                }
            }
            epoch += 1;
        }
        Ok(())
    }

    /// One optimizer step: its micro-batches loaded, run (on one device or spread over the
    /// replicas), their gradients checked, clipped and applied.
    fn step(&mut self, loader: &mut crate::examples::Prefetch, epoch: usize, p_ss: f64) -> Result<StepLog> {
        let cfg = self.cfg;
        let t0 = Instant::now();
        let lr = cfg.lr_at(self.state.step, self.total_steps);
        let mut cats: BTreeMap<String, usize> = BTreeMap::new();
        let mut batches = Vec::with_capacity(self.micro_per_step);
        let mut skipped = 0;
        for index in 0..self.micro_per_step {
            let next = loader.next().unwrap_or_else(|| {
                Err(TrainError::Config { path: None, reason: "the data loader stopped early".into() })
            });
            let loaded = next.map_err(|e| self.stopped(e))?;
            skipped += loaded.skipped;
            let examples = loaded.examples;
            for ex in &examples {
                *cats.entry(ex.category.name().to_string()).or_default() += 1;
            }
            batches.push(MicroBatch {
                index,
                examples,
                mode: cfg.mode,
                p_ss,
                first_pass: cfg.scheduled_sampling.first_pass,
                seed: cfg.seed,
                step: self.state.step,
                first: index * cfg.batch_size,
                divisor: self.micro_per_step as f32,
                checkpointed: cfg.gradient_checkpointing,
            });
        }
        self.skipped_total += skipped;
        // The step's loss is the mean over the micro-batches that ran (all, unless every
        // sample of one was skipped).
        let ran = batches.iter().filter(|b| !b.examples.is_empty()).count().max(1);
        let (mut loss_sum, mut fed, mut eligible) = (0.0, 0, 0);
        let (step, last_checkpoint) = (self.state.step, &self.last_checkpoint);
        let mut grads = self.executor.run(self.model(), batches, &mut |o| {
            if !o.loss.is_finite() {
                return Err(TrainError::Diverged {
                    step: step + 1,
                    loss: o.loss,
                    last_checkpoint: last_checkpoint.clone(),
                });
            }
            loss_sum += o.loss;
            fed += o.fed;
            eligible += o.eligible;
            Ok(())
        })?;
        grads.check(self.model(), cfg.grad_clip, step + 1, &self.last_checkpoint)?;
        let model = self.model.take().expect("the model is in place between steps");
        self.model = Some(grads.apply(&mut self.optim, lr, model));
        self.state.step += 1;
        self.state.samples_seen += self.per_step;
        let loss = loss_sum / ran as f64;
        self.last_loss = Some(loss);
        Ok(StepLog {
            step: self.state.step,
            epoch,
            loss,
            lr,
            p_ss,
            samples_per_s: self.per_step as f64 / t0.elapsed().as_secs_f64(),
            ss_fraction: if eligible == 0 { 0.0 } else { fed as f64 / eligible as f64 },
            categories: cats,
            skipped,
        })
    }

    /// After a step: a checkpoint when due (before validating, so a failing validation loses no
    /// steps), validation when due, the loss curve at an epoch's end. Returns whether to stop.
    fn after_step(&mut self, obs: &mut dyn Observer, epoch: usize, stop_now: bool) -> Result<bool> {
        let (cfg, step) = (self.cfg, self.state.step);
        let epoch_end = step.is_multiple_of(self.steps_per_epoch) || step == self.total_steps;
        // Every val_every steps and at the end of the run, or at each epoch's end.
        let val_now =
            if cfg.val_every > 0 { step.is_multiple_of(cfg.val_every) || step == self.total_steps } else { epoch_end };
        let minutes =
            cfg.checkpoint_minutes > 0.0 && self.last_save.elapsed().as_secs_f64() >= 60.0 * cfg.checkpoint_minutes;
        let ckpt_now =
            (cfg.checkpoint_every > 0 && step.is_multiple_of(cfg.checkpoint_every)) || epoch_end || stop_now || minutes;
        let step_dir = if ckpt_now { Some(self.checkpoint(obs)?) } else { None };
        if val_now && self.data.val.is_some() {
            obs.phase("validating");
            let v = self.validate(epoch).map_err(|e| self.stopped(e))?;
            self.record_validation(obs, v, step_dir.as_deref())?;
        }
        if epoch_end {
            loss_curve(&cfg.out.join("loss_curve.png"), cfg.mode, &self.step_logs, &self.val_logs)?;
        }
        self.interrupted = stop_now;
        Ok(stop_now)
    }

    /// Writes `checkpoints/step-N` (never with a non-finite weight) and points `latest` at it.
    fn checkpoint(&mut self, obs: &mut dyn Observer) -> Result<PathBuf> {
        if let Some(key) = first_non_finite(self.model()) {
            return Err(TrainError::NonFiniteWeights {
                key,
                step: self.state.step,
                last_checkpoint: self.last_checkpoint.clone(),
            });
        }
        obs.phase("writing a checkpoint");
        let t = Instant::now();
        let dir = save_step(self.model(), &self.processor, &self.optim, &self.state, self.cfg)?;
        tracing::info!(
            step = self.state.step,
            "checkpoint {} written in {:.1} s",
            dir.display(),
            t.elapsed().as_secs_f64()
        );
        obs.checkpoint(&dir);
        self.saved_step = self.state.step;
        self.last_save = Instant::now();
        self.last_checkpoint = Some(dir.clone());
        Ok(dir)
    }

    /// Predicts the validation samples and scores them (maxv1-eval, valid-step protocol).
    fn validate(&self, epoch: usize) -> Result<ValLog> {
        let (src, idx) = self.data.val.as_ref().expect("validate is called with a validation set");
        let step = self.state.step;
        let _span = tracing::info_span!("validation", step, samples = idx.len()).entered();
        let inference = self.model().valid();
        let p = predict(&inference, &self.processor, src, idx, self.cfg.batch_size, &|_| {})?;
        let gt: Vec<IndexRecord> = idx.iter().map(|&i| src.records[i].clone()).collect();
        let opts = ReportOptions { allow_missing: false, ..Default::default() };
        let report = build_report(&gt, &p.records, None, &opts)?;
        Ok(ValLog {
            step,
            epoch,
            val: ValFigures {
                n: report.n_samples,
                l2_avg: report.l2_avg,
                l2_max: report.l2_max,
                failed: report.n_failed,
                tokens_per_trajectory: p.tokens_per_trajectory,
            },
        })
    }

    /// Logs a validation and, when it is the best so far, writes `best/` (and records it in
    /// this step's checkpoint, if one was just written).
    fn record_validation(&mut self, obs: &mut dyn Observer, v: ValLog, step_dir: Option<&Path>) -> Result<()> {
        tracing::info!(
            step = v.step,
            l2_avg = v.val.l2_avg.avg,
            l2_max = v.val.l2_max.avg,
            "validated on {} samples",
            v.val.n
        );
        let written = self.metrics.write(&v).and_then(|_| self.events.scalars(v.step, &val_scalars(&v.val)));
        written.map_err(|e| self.stopped(e))?;
        obs.validation(&v);
        if improves(self.state.best_val, v.val.l2_avg.avg) {
            self.state.best_val = Some(v.val.l2_avg.avg);
            self.state.best_step = Some(self.state.step);
            save_to(&self.cfg.out.join("best"), self.model(), &self.processor, None, &self.state, self.cfg)?;
            if let Some(dir) = step_dir {
                update_state(dir, &self.state)?;
            }
        }
        self.last_val = Some(v.val.clone());
        self.val_logs.push(v);
        Ok(())
    }

    fn summary(&self) -> Summary {
        Summary {
            steps: self.state.step,
            last_loss: self.last_loss,
            last_val: self.last_val.clone(),
            best: self.state.best_val.zip(self.state.best_step),
            last_checkpoint: self.last_checkpoint.clone(),
            interrupted: self.interrupted,
            skipped: self.skipped_total,
        }
    }
}

/// A fresh run's folder must not hold another run's files: its `latest`, or the metrics and
/// configuration of a run that stopped before its first checkpoint (a fresh start would
/// overwrite them).
fn check_fresh(out: &Path) -> Result<()> {
    let exists = |earlier: Vec<String>| Err(TrainError::RunExists { dir: out.to_path_buf(), earlier });
    if out.join(crate::checkpoint::LATEST).exists() {
        return exists(Vec::new());
    }
    let earlier: Vec<String> = ["metrics.jsonl", "train_config.json", "checkpoints", TENSORBOARD_DIR]
        .into_iter()
        .filter(|f| out.join(f).exists())
        .map(String::from)
        .collect();
    if !earlier.is_empty() {
        return exists(earlier);
    }
    Ok(())
}

/// Every image (and, for RGB-D, LiDAR sweep) a record names exists: a missing file stops the
/// run before its first step, not hours into it.
fn check_files(src: &ExampleSource, index: &Path) -> Result<()> {
    for r in &src.records {
        let files = std::iter::once(&r.image).chain(src.depth.as_ref().map(|_| &r.lidar));
        for f in files {
            let path = src.dataroot.join(f);
            if !path.is_file() {
                return Err(TrainError::Sample {
                    token: r.sample_token.clone(),
                    path,
                    reason: format!("named by {} but not a file", index.display()),
                });
            }
        }
    }
    Ok(())
}

/// The folder of a run's TensorBoard event files (`tensorboard --logdir OUT`).
pub const TENSORBOARD_DIR: &str = "tensorboard";

/// A logged step as TensorBoard scalars.
fn step_scalars(l: &StepLog) -> Vec<(&'static str, f64)> {
    vec![
        ("train/loss", l.loss),
        ("train/lr", l.lr),
        ("train/p_ss", l.p_ss),
        ("train/ss_fraction", l.ss_fraction),
        ("train/samples_per_s", l.samples_per_s),
    ]
}

/// A validation as TensorBoard scalars: both L2 conventions at 1, 2, 3 s and their mean.
fn val_scalars(v: &ValFigures) -> Vec<(&'static str, f64)> {
    let (a, m) = (&v.l2_avg, &v.l2_max);
    vec![
        ("val/l2_avg_1s", a.at_1s),
        ("val/l2_avg_2s", a.at_2s),
        ("val/l2_avg_3s", a.at_3s),
        ("val/l2_avg", a.avg),
        ("val/l2_max_1s", m.at_1s),
        ("val/l2_max_2s", m.at_2s),
        ("val/l2_max_3s", m.at_3s),
        ("val/l2_max", m.avg),
    ]
}

/// Whether a validation L2 is a new best: a NaN or infinite one never is.
pub fn improves(best: Option<f64>, l2: f64) -> bool {
    l2.is_finite() && best.is_none_or(|b| l2 < b)
}

/// The error `e` that stops the run, after saving the steps done since the last checkpoint.
fn stopped(
    e: TrainError,
    cfg: &TrainConfig,
    model: &MaxV1,
    processor: &Processor,
    optim: &ModuleOptimizer,
    state: &TrainState,
    saved_step: usize,
) -> TrainError {
    if state.step == saved_step || first_non_finite(model).is_some() {
        return e;
    }
    match save_step(model, processor, optim, state, cfg) {
        Ok(checkpoint) => TrainError::Stopped { step: state.step, checkpoint, source: Box::new(e) },
        Err(_) => e,
    }
}
