//! `maxv1 train`: its flags over the configuration file, and a progress printer of the run.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use maxv1_model::device::Placement;
use maxv1_model::export::SaveDtype;
use maxv1_model::hub::ModelSource;
use maxv1_model::planner::Mode;
use maxv1_train::config::TrainConfig;
use maxv1_train::gradients::MultiDeviceOptim;
use maxv1_train::trainer::{Observer, RunInfo, StepLog, Summary, ValLog, run_config, train};

use crate::placement::DeviceArgs;

/// Arguments of `maxv1 train`. Flags override the configuration file; the file overrides the
/// defaults (docs/training.md lists every key).
#[derive(Debug, Args, Default)]
pub struct TrainArgs {
    /// Configuration file (TOML or JSON).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// What to fine-tune (required, here or in --config): a checkpoint folder (Qwen2.5-VL-3B/7B,
    /// MiMo-VL-7B, or one written by maxv1), a hub id `org/name[@revision]` (found in the
    /// HuggingFace cache, downloaded there if missing and HF_HUB_OFFLINE is unset), or `tiny`.
    #[arg(long)]
    pub model: Option<String>,
    /// Training index (`maxv1 prepare`).
    #[arg(long)]
    pub index: Option<PathBuf>,
    /// Dataroot of the index's images.
    #[arg(long)]
    pub dataroot: Option<PathBuf>,
    /// Held-out index, validated every epoch.
    #[arg(long)]
    pub val_index: Option<PathBuf>,
    /// Validate on at most this many held-out samples.
    #[arg(long)]
    pub val_limit: Option<usize>,
    /// `regression` (Max-V1) or `text` (the token baseline).
    #[arg(long)]
    pub mode: Option<Mode>,
    /// RGB-D input: LiDAR depth as a fourth image channel.
    #[arg(long)]
    pub fusion: bool,
    /// Epochs (ignored when --max-steps is given; given alone, it clears the file's max_steps).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Optimizer steps in all, overriding --epochs as transformers' `max_steps` does: the run
    /// goes on into further epochs until this many steps are done.
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Samples per micro-batch.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Micro-batches per optimizer step.
    #[arg(long)]
    pub grad_accum: Option<usize>,
    /// Peak learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Warmup steps.
    #[arg(long)]
    pub warmup_steps: Option<usize>,
    /// Image budget in pixels (e.g. 200704 to train at a lower resolution).
    #[arg(long)]
    pub max_pixels: Option<u64>,
    /// Seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// LoRA of this rank on the LLM's projections instead of full fine-tuning (alpha = 2 x rank;
    /// the `[lora]` table of the configuration file sets the rest).
    #[arg(long)]
    pub lora_rank: Option<usize>,
    /// Data parallelism: one model replica per listed device index (`0,1,2,3,4,5,6,7` for
    /// eight GPUs; the first is the main device). Each replica takes its own micro-batches, so a
    /// step is batch size x grad accum x replicas samples. On the CPU backends, `0,0` runs two
    /// replicas side by side.
    #[arg(long, value_delimiter = ',', conflicts_with = "device")]
    pub devices: Option<Vec<usize>>,
    /// With several devices, where gradients are summed and AdamW runs: `main` (the first
    /// device) or `sharded` (spread over the devices by parameter).
    #[arg(long)]
    pub multi_device_optim: Option<MultiDeviceOptim>,
    /// Precision of the weights in every checkpoint: f32, or bf16 (half the disk, the hub's
    /// precision; a run resumed from bf16 weights goes on from the rounded values).
    #[arg(long)]
    pub save_dtype: Option<SaveDtype>,
    /// Output folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its newest checkpoint (its own configuration,
    /// overridden by --epochs / --max-steps).
    #[arg(long, conflicts_with_all = ["config", "model", "index", "out"])]
    pub resume: Option<PathBuf>,
    /// Any configuration key, `key=value` (repeatable): `--set scheduled_sampling.cap=0.5`,
    /// `--set checkpoint_every=500`, `--set lora.rank=8`; applied after the file and the flags.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    #[command(flatten)]
    pub placement: DeviceArgs,
}

/// `train`'s flags with the defaults they fall back to in `--help`. The flags are optional (a
/// configuration file may set the key instead), so clap has no default to show; each flag
/// named as a [`TrainConfig`] key shows that key's default.
pub fn with_config_defaults(cmd: clap::Command) -> clap::Command {
    let defaults = serde_json::to_value(TrainConfig::default()).expect("the configuration serialises");
    let ids: Vec<String> = cmd.get_arguments().map(|a| a.get_id().to_string()).collect();
    ids.iter().fold(cmd, |cmd, id| {
        let shown = match defaults.get(id) {
            None => return cmd,
            Some(serde_json::Value::String(s)) if s.is_empty() => return cmd,
            Some(serde_json::Value::Null) => "none".to_string(),
            Some(serde_json::Value::Array(a)) if a.is_empty() => "none".to_string(),
            Some(serde_json::Value::String(s)) => s.clone(),
            Some(v) => v.to_string(),
        };
        cmd.mut_arg(id, |a| {
            let with_default = |h: Option<&clap::builder::StyledStr>| {
                format!("{} [default: {shown}]", h.map(|h| h.to_string()).unwrap_or_default())
            };
            let long = a.get_long_help().map(|h| with_default(Some(h)));
            let a = a.clone().help(with_default(a.get_help()));
            match long {
                Some(l) => a.long_help(l),
                None => a,
            }
        })
    })
}

impl TrainArgs {
    /// The run's configuration: defaults, then the file, then the flags.
    pub fn resolve(&self) -> Result<(TrainConfig, bool)> {
        let (mut c, resume) = match (&self.resume, &self.config) {
            (Some(run), _) => (run_config(run)?, true),
            (None, Some(f)) => (TrainConfig::from_file(f)?, false),
            (None, None) => (TrainConfig::default(), false),
        };
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = &self.$f { c.$f = v.clone(); } )* };
        }
        set!(index, dataroot, epochs, batch_size, grad_accum, lr, warmup_steps, seed, out, mode, save_dtype);
        if let Some(m) = &self.model {
            c.model = Some(ModelSource::parse(m));
        }
        if self.val_index.is_some() {
            c.val_index = self.val_index.clone();
        }
        if self.val_limit.is_some() {
            c.val_limit = self.val_limit;
        }
        if self.max_steps.is_some() || self.epochs.is_some() {
            // `--epochs` alone means that many epochs, whatever `max_steps` the file or the
            // resumed run had.
            c.max_steps = self.max_steps;
        }
        if self.max_pixels.is_some() {
            c.max_pixels = self.max_pixels;
        }
        if self.fusion {
            c.fusion = true;
        }
        if let Some(r) = self.lora_rank {
            let l = c.lora.get_or_insert_with(Default::default);
            l.rank = r;
            l.alpha = 2.0 * r as f64;
        }
        if let Some(run) = &self.resume {
            c.out = run.clone();
        }
        if let Some(o) = self.multi_device_optim {
            c.multi_device_optim = o;
        }
        if let Some(d) = &self.devices {
            c.devices = d.clone();
        }
        if let Some(d) = self.placement.device {
            c.devices = vec![d];
        }
        let p = self.placement.over(Placement { backend: c.backend, index: None, precision: c.precision });
        (c.backend, c.precision) = (p.backend, p.precision);
        for kv in &self.set {
            let (k, v) = kv.split_once('=').with_context(|| format!("--set {kv}: expected KEY=VALUE"))?;
            c.set(k.trim(), v.trim()).with_context(|| format!("--set {kv}"))?;
        }
        Ok((c, resume))
    }
}

/// The index samples training leaves out, for the run's header.
fn left_out(i: &RunInfo) -> String {
    if i.dropped_no_future > 0 {
        format!(", {} with no valid future step left out", i.dropped_no_future)
    } else {
        String::new()
    }
}

/// The progress of a training run: a bar on a terminal; elsewhere (a log file, `nohup`, a
/// batch scheduler) a plain line every `log_every` steps when `step_lines`.
pub struct Progress {
    pb: ProgressBar,
    quiet: bool,
    step_lines: bool,
    log_every: usize,
    started: Option<(Instant, usize)>,
}

impl Progress {
    /// A bar (hidden when `quiet`, e.g. under tests); `step_lines`: plain step lines where the
    /// bar cannot be drawn.
    pub fn new(quiet: bool, step_lines: bool) -> Progress {
        let pb = if quiet { ProgressBar::hidden() } else { ProgressBar::new(0) };
        pb.set_style(
            ProgressStyle::with_template("    step {pos}/{len} [{bar:28}] {msg} eta {eta}")
                .expect("constant template")
                .progress_chars("=> "),
        );
        Progress { pb, quiet, step_lines, log_every: 1, started: None }
    }

    /// The plain line of step `l`: where it stands, its figures, and the time left at the pace
    /// since the run (or its resume) started.
    fn step_line(&self, l: &StepLog) -> String {
        let total = self.pb.length().unwrap_or(0) as usize;
        let eta = self.started.and_then(|(t0, first)| {
            let done = l.step.checked_sub(first).filter(|&d| d > 0)?;
            Some(t0.elapsed().as_secs_f64() / done as f64 * total.saturating_sub(l.step) as f64)
        });
        format!(
            "    step {}/{total} epoch {} loss {:.4} lr {:.2e} p_ss {:.2} {:.1} samples/s eta {}",
            l.step,
            l.epoch + 1,
            l.loss,
            l.lr,
            l.p_ss,
            l.samples_per_s,
            eta.map_or("-".into(), |s| indicatif::HumanDuration(std::time::Duration::from_secs_f64(s)).to_string())
        )
    }

    fn say(&self, s: String) {
        if self.quiet {
            return;
        }
        if self.pb.is_hidden() {
            // Not a terminal (a log file, CI): plain lines instead of the bar.
            println!("{s}");
        } else {
            self.pb.println(s);
        }
    }
}

impl Observer for Progress {
    fn start(&mut self, i: &RunInfo) {
        self.log_every = i.log_every.max(1);
        self.started = Some((Instant::now(), i.start_step));
        self.pb.set_length(i.total_steps as u64);
        self.pb.set_position(i.start_step as u64);
        self.pb.reset_eta();
        let c = i.category_counts;
        self.say(format!(
            "    model {} ({:.2} M parameters, {:.2} M trained); {} training samples (straight {}, left {}, right {}, wait {}){}",
            i.model_dir.display(),
            i.parameters as f64 / 1e6,
            i.trainable_parameters as f64 / 1e6,
            i.train_samples,
            c[0],
            c[1],
            c[2],
            c[3],
            left_out(i)
        ));
        self.say(format!("    chat template: {}", i.chat_template));
        self.say(format!(
            "    {} steps of {} samples{} ({} per epoch){}{}",
            i.total_steps,
            i.samples_per_step,
            if i.replicas > 1 { format!(" over {} replicas", i.replicas) } else { String::new() },
            i.steps_per_epoch,
            if i.start_step > 0 { format!(", resuming after step {}", i.start_step) } else { String::new() },
            if i.val_samples > 0 { format!(", validating on {} samples", i.val_samples) } else { String::new() }
        ));
    }

    fn step(&mut self, l: &StepLog) {
        if self.step_lines && !self.quiet && self.pb.is_hidden() && l.step.is_multiple_of(self.log_every) {
            println!("{}", self.step_line(l));
        }
        self.pb.set_position(l.step as u64);
        self.pb.set_message(format!(
            "loss {:.3} lr {:.1e} p_ss {:.1} {:.1} samples/s",
            l.loss, l.lr, l.p_ss, l.samples_per_s
        ));
    }

    fn phase(&mut self, what: &str) {
        self.pb.set_message(format!("{what} ..."));
    }

    fn validation(&mut self, v: &ValLog) {
        let (a, m) = (&v.val.l2_avg, &v.val.l2_max);
        self.say(format!(
            "    val @ step {} (epoch {}): L2_avg {:.2} / {:.2} / {:.2} (avg {:.2})  L2_max avg {:.2}{}",
            v.step,
            v.epoch + 1,
            a.at_1s,
            a.at_2s,
            a.at_3s,
            a.avg,
            m.avg,
            if v.val.failed > 0 { format!("  {} unparsable", v.val.failed) } else { String::new() }
        ));
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.pb.finish_and_clear();
    }
}

/// Exit status of a run stopped by a second signal (128 + SIGINT, as a shell reports Ctrl-C).
pub const SECOND_SIGNAL_EXIT: i32 = 130;

/// Sets the returned flag on Ctrl-C, SIGTERM or SIGHUP (once per process: later calls share the
/// first flag); the run then checkpoints after the step in progress and exits. A second signal
/// exits at once: the checkpoint being written is a temporary folder, so the one before it
/// stays intact.
pub(crate) fn interrupt_flag() -> Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        if ctrlc::set_handler(move || {
            if f.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond signal: exiting now; the last complete checkpoint is kept");
                std::process::exit(SECOND_SIGNAL_EXIT);
            }
            eprintln!("\ninterrupted: writing a checkpoint after this step (signal again to exit at once) ...");
        })
        .is_err()
        {
            tracing::warn!("signal handler unavailable: an interrupted run keeps its last periodic checkpoint");
        }
        flag
    })
    .clone()
}

/// Runs a configured training with a progress bar (and plain step lines off a terminal when
/// `step_lines`); returns the summary.
pub fn run_training(cfg: &TrainConfig, resume: bool, quiet: bool, step_lines: bool) -> Result<Summary> {
    let flag = interrupt_flag();
    flag.store(false, Ordering::SeqCst);
    let mut progress = Progress::new(quiet, step_lines);
    let s = train(cfg, resume, &mut progress, &flag)?;
    drop(progress);
    Ok(s)
}

/// Runs `maxv1 train`.
pub fn run(a: TrainArgs) -> Result<()> {
    let (cfg, resume) = a.resolve()?;
    println!(
        "maxv1 train: {:?} mode{}{} on {}{} ({}) -> {}",
        cfg.mode,
        if cfg.fusion { ", RGB-D" } else { "" },
        cfg.lora.as_ref().map_or(String::new(), |l| format!(", LoRA rank {}", l.rank)),
        cfg.backend,
        match cfg.devices.len() {
            0 | 1 => String::new(),
            n => format!(
                " x {n} replicas (devices {})",
                cfg.devices.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(",")
            ),
        },
        cfg.precision,
        cfg.out.display()
    );
    let t = Instant::now();
    let s = run_training(&cfg, resume, false, true)?;
    println!(
        "{} after {} steps in {:.1} s; last loss {}",
        if s.interrupted { "stopped" } else { "done" },
        s.steps,
        t.elapsed().as_secs_f64(),
        s.last_loss.map_or("-".into(), |l| format!("{l:.4}"))
    );
    if let Some((l2, step)) = s.best {
        println!("best val L2_avg {l2:.3} m at step {step}: {}", cfg.out.join("best").display());
    }
    if let Some(c) = &s.last_checkpoint {
        println!("checkpoint: {}", c.display());
    }
    println!(
        "metrics: {}  loss curve: {}  tensorboard --logdir {}",
        cfg.out.join("metrics.jsonl").display(),
        cfg.out.join("loss_curve.png").display(),
        cfg.out.display()
    );
    if s.skipped > 0 {
        println!("{} training samples could not be loaded and were skipped (skip_bad_samples)", s.skipped);
    }
    if s.interrupted {
        println!("resume with: maxv1 train --resume {}", cfg.out.display());
    }
    Ok(())
}
