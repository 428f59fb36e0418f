//! The main job on the embedded synthetic world, end to end: generate the world, index it,
//! train the tiny model (and, if asked, the text baseline), evaluate it on held-out scenes next
//! to the blind baselines and the oracle, draw pictures, and write `report.json`. `maxv1 demo`
//! is this function with a printer as its [`DemoObserver`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use maxv1_data::dataset::{IndexSource, prepare_index};
use maxv1_data::index::{IndexOptions, IndexRecord};
use maxv1_data::prompt::Description;
use maxv1_data::sampler::BalancedSampler;
use maxv1_data::splits::Split;
use maxv1_data::synth::{SynthConfig, SynthSummary, generate};
use maxv1_data::waypoints::{CategoryRule, CategoryThresholds, HeadingCategory, Trajectory};
use maxv1_eval::baselines;
use maxv1_eval::collision::load_future_agents;
use maxv1_eval::l2::Prediction;
use maxv1_eval::pictures::{Pictures, Rig, draw};
use maxv1_eval::plot::plot_per_step;
use maxv1_eval::predictions::{PredictionRecord, read_predictions, write_predictions};
use maxv1_eval::report::{Report, ReportOptions, build_report};
use maxv1_model::chat::ImagePosition;
use maxv1_model::device::{Backend, Placement};
use maxv1_model::hub::ModelSource;
use maxv1_model::planner::Mode;
use serde::{Deserialize, Serialize};

use crate::config::{LrSchedule, TrainConfig};
use crate::error::{Result, TrainError};
use crate::predict::{Predicted, Trained};
use crate::trainer::{Observer, Summary, train};

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoConfig {
    /// Output folder (world, indexes, runs, pictures, `report.json`).
    pub out: PathBuf,
    /// A smaller world ([`DEMO_QUICK_SCENES`] instead of [`DEMO_SCENES`]): fewer training steps and
    /// held-out samples, for a fast look.
    pub quick: bool,
    /// World and training seed.
    pub seed: u64,
    /// Also train and evaluate the text baseline.
    pub with_text_baseline: bool,
    /// Training epochs; none: [`DEMO_EPOCHS`], or [`DEMO_QUICK_STEPS`] optimizer steps with `quick`.
    pub epochs: Option<usize>,
    /// Where the model runs.
    pub placement: Placement,
}

/// Name of the version folder of the demo's world.
pub const DEMO_VERSION: &str = "v1.0-synth";
/// Marks a folder as the demo's own: only such a folder's contents are replaced by a rerun.
pub const DEMO_MARKER: &str = ".maxv1-demo";
/// Pictures drawn of the held-out scenes.
pub const DEMO_PICTURES: usize = 6;
/// Frame size of the demo's world (px).
pub const DEMO_FRAME: (u32, u32) = (256, 144);
/// Epochs of the demo's training run: one pass over 320 scenes generalises better than two over
/// 64 (docs/synthetic-world.md, "How the demo trains").
pub const DEMO_EPOCHS: usize = 1;
/// Optimizer steps of `--quick`'s run, 1.2 passes over its 128 training scenes (624 steps a
/// pass): 86.6 s wall on AVX2 cores at their usual speed, where two passes took 119.4 s, at
/// -54 / -45 / -42 % against the mean trajectory over three seeds (one pass: -55 / -46 / -34 %,
/// with more collisions in seed 0 than the mean trajectory's; docs/synthetic-world.md).
pub const DEMO_QUICK_STEPS: usize = 760;
/// Scenes of the demo's world: (training, held out). The held-out scenes are as many as the
/// demo could afford to score: with 16 of them one trained model measured -51 % against the
/// mean trajectory where 64 measure -32 % (docs/synthetic-world.md).
pub const DEMO_SCENES: (usize, usize) = (320, 64);
/// Scenes of `--quick`'s world: (training, held out).
pub const DEMO_QUICK_SCENES: (usize, usize) = (128, 32);

/// `report.json`: every row of the held-out table, the training run, the category counts and
/// the time each stage took.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DemoReport {
    /// Max-V1 (tiny).
    pub model: Report,
    /// The blind baselines and the oracle.
    pub baselines: Baselines,
    /// The Max-V1 training run.
    pub training: TrainingFigures,
    /// Training samples per heading category (samples with a valid future step).
    pub categories_train: BTreeMap<String, usize>,
    /// Seconds per stage: synth, prepare, train, train_text_baseline, evaluate, pictures, total.
    pub timings_s: BTreeMap<String, f64>,
    /// The text baseline, when trained.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text_baseline: Option<Report>,
}

/// The rows Max-V1 is compared with.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Baselines {
    /// Always predicting the origin.
    pub zero: Report,
    /// The mean training trajectory.
    pub mean: Report,
    /// The world's own parameters (an upper bound: what a perfect model could reach).
    pub oracle_world: Report,
}

/// How the Max-V1 run went.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainingFigures {
    /// Optimizer steps.
    pub steps: usize,
    /// Loss of the last step.
    pub last_loss: Option<f64>,
    /// The newest checkpoint.
    pub checkpoint: Option<PathBuf>,
    /// Tokens decoded per held-out trajectory.
    pub tokens_per_trajectory: f64,
}

/// What the demo tells its observer as it goes; the figures a printer shows at each stage.
#[derive(Debug)]
#[allow(missing_docs)] // Each field is named for what it holds.
pub enum DemoEvent<'a> {
    /// A stage begins (numbered from 1).
    Stage(usize, &'a str),
    /// The world is written.
    World { summary: &'a SynthSummary, seconds: f64 },
    /// Both indexes are written.
    Indexed { train: &'a [IndexRecord], val: &'a [IndexRecord], train_path: &'a Path, val_path: &'a Path },
    /// How training draws the trainable samples (`left_out`: with no valid future step), and
    /// the heading rule's categories of the same samples.
    Sampling {
        trainable: &'a [IndexRecord],
        left_out: usize,
        by_heading: &'a [IndexRecord],
        sampler: &'a BalancedSampler,
    },
    /// A training run starts.
    Training(&'a TrainConfig),
    /// A training run ended.
    Trained { cfg: &'a TrainConfig, summary: &'a Summary, seconds: f64 },
    /// The text baseline's held-out answers are decoded.
    TextDecoded { tokens_per_trajectory: f64 },
    /// The held-out table is ready (the pictures are next).
    Evaluated(&'a DemoReport),
    /// The pictures and plots are written.
    Pictures { files: &'a [PathBuf], dir: &'a Path, plot: &'a Path, loss_curve: &'a Path },
    /// `report.json` is written.
    Done { report: &'a Path, seconds: f64 },
}

/// Follows a demo: its events, the training runs, and progress counters.
pub trait DemoObserver {
    /// A stage began or ended.
    fn event(&mut self, e: DemoEvent<'_>);
    /// The observer of the training runs.
    fn trainer(&mut self) -> &mut dyn Observer;
    /// A counter for `what` (scenes generated, scenes indexed, samples predicted), called with
    /// (done, total).
    fn counter(&self, _what: &'static str) -> Box<dyn Fn(usize, usize) + Sync> {
        Box::new(|_, _| {})
    }
}

/// The demo's training run: the tiny preset from scratch, so a higher learning rate than the
/// paper's 1e-5 for fine-tuning a pre-trained 3B model, with warmup and cosine decay
/// (`configs/demo.toml` is the same run as a file).
pub fn demo_train_config(c: &DemoConfig, mode: Mode, name: &str) -> TrainConfig {
    let p = c.placement;
    // On the CPU, two replicas side by side (data parallelism, 4 samples each) keep both cores
    // busy: the tiny model's small kernels leave one idle otherwise. A step is 8 samples either
    // way.
    let replicas = if matches!(p.backend, Backend::Flex | Backend::Ndarray) { 2 } else { 1 };
    TrainConfig {
        model: Some(ModelSource::Tiny),
        index: c.out.join("train.jsonl"),
        val_index: Some(c.out.join("val.jsonl")),
        val_limit: Some(64),
        dataroot: c.out.join("world"),
        out: c.out.join(name),
        mode,
        epochs: c.epochs.unwrap_or(DEMO_EPOCHS),
        max_steps: (c.quick && c.epochs.is_none()).then_some(DEMO_QUICK_STEPS),
        // The tiny preset's 25,088-pixel budget (196x112, 28 image tokens), not the frames as
        // rendered (252x140, 45 tokens): over three training seeds of the full demo the same L2
        // (1.79 m against 1.77), fewer collisions in each (0.52-0.60 % against 0.65-0.82 %) and
        // a sixth less training time (docs/synthetic-world.md).
        max_pixels: None,
        // The prompt's text, then the image: the waypoint tokens then stand a fixed distance
        // after every image token, and with the tiny preset's fast rotary frequencies its decoder
        // reads which image column a token comes from: -52 % against the mean trajectory where
        // the image before the text measures -43 % (docs/synthetic-world.md).
        image_position: ImagePosition::AfterText,
        batch_size: 8 / replicas,
        devices: if replicas > 1 { vec![p.index.unwrap_or(0); replicas] } else { p.index.into_iter().collect() },
        lr: if mode == Mode::Text { 2e-3 } else { 1e-3 },
        warmup_steps: 20,
        schedule: LrSchedule::Cosine,
        // Every sample once, in a shuffled order: on this world the paper's balanced draws
        // (p = 1/n_i, the default of `maxv1 train`) train a tiny model that turns where the road
        // goes straight, worse in L2 and in collisions (docs/synthetic-world.md).
        balanced_sampling: false,
        seed: c.seed,
        backend: p.backend,
        precision: p.precision,
        ..TrainConfig::default()
    }
}

/// Takes `out` for the demo: a new or empty folder (marked as the demo's), or one an earlier
/// demo marked. Anything else is refused, since the demo replaces `model/`, `text-baseline/`
/// and `world/` inside it.
fn claim_folder(out: &Path) -> Result<()> {
    let marker = out.join(DEMO_MARKER);
    if marker.is_file() {
        return Ok(());
    }
    let empty = match std::fs::read_dir(out) {
        Ok(mut entries) => entries.next().is_none(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => true,
        Err(e) => return Err(TrainError::io(out, e)),
    };
    if !empty {
        return Err(TrainError::NotTheDemosFolder { dir: out.to_path_buf(), marker: DEMO_MARKER });
    }
    std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
    maxv1_data::durable::write(&marker, b"made by maxv1 demo: a rerun replaces this folder's contents\n")
        .map_err(|e| TrainError::io(&marker, e))
}

/// The world: [`DEMO_SCENES`] (or [`DEMO_QUICK_SCENES`]) x 40 keyframes at 256x144.
fn world_config(c: &DemoConfig) -> SynthConfig {
    let (train, held_out) = if c.quick { DEMO_QUICK_SCENES } else { DEMO_SCENES };
    SynthConfig {
        scenes: train + held_out,
        samples_per_scene: 40,
        width: DEMO_FRAME.0,
        height: DEMO_FRAME.1,
        seed: c.seed,
        version: DEMO_VERSION.into(),
        val_fraction: held_out as f64 / (train + held_out) as f64,
        // The demo reads no point cloud: a quarter of the default sweep keeps the world's
        // LIDAR_TOP files at 180 MB instead of 570.
        lidar_azimuth_steps: 16,
        tables_only: false,
        full_rig: false,
        // The demo owns its folder: a second run replaces the world it wrote the first time.
        overwrite: true,
    }
}

/// Indexes one split of the world by `rule` into `out/name`.
fn index_split(
    c: &DemoConfig,
    split: Split,
    name: &str,
    rule: CategoryRule,
    obs: &dyn DemoObserver,
) -> Result<Vec<IndexRecord>> {
    let source = IndexSource::NuScenes {
        version: DEMO_VERSION.into(),
        options: IndexOptions {
            split,
            thresholds: CategoryThresholds { rule, ..CategoryThresholds::default() },
            ..IndexOptions::default()
        },
    };
    Ok(prepare_index(&c.out.join("world"), &source, &c.out.join(name), &*obs.counter("scenes"))?)
}

/// Runs the demo; returns what `report.json` holds.
pub fn run_demo(c: &DemoConfig, obs: &mut dyn DemoObserver, stop: &AtomicBool) -> Result<DemoReport> {
    let total = Instant::now();
    let mut timings = BTreeMap::new();
    let world = c.out.join("world");
    // The demo owns its folder: a rerun starts its training from scratch.
    claim_folder(&c.out)?;
    for d in ["model", "text-baseline"] {
        let p = c.out.join(d);
        if p.exists() {
            std::fs::remove_dir_all(&p).map_err(|e| TrainError::io(&p, e))?;
        }
    }
    let mut stage_no = 0;
    let mut stage = |obs: &mut dyn DemoObserver, what: &str| {
        stage_no += 1;
        obs.event(DemoEvent::Stage(stage_no, what));
    };

    let wc = world_config(c);
    stage(obs, &format!("synthetic driving world: {} scenes x 40 keyframes (20 s each), nuScenes format", wc.scenes));
    let t = Instant::now();
    std::fs::create_dir_all(&world).map_err(|e| TrainError::io(&world, e))?;
    let scenes_done = obs.counter("scenes");
    let summary = generate(&world, &wc, &|n| scenes_done(n, wc.scenes))?;
    timings.insert("synth".to_string(), t.elapsed().as_secs_f64());
    obs.event(DemoEvent::World { summary: &summary, seconds: t.elapsed().as_secs_f64() });

    stage(obs, "sample index with ground-truth waypoints (maxv1 prepare)");
    let t = Instant::now();
    let train_index = index_split(c, Split::Train, "train.jsonl", CategoryRule::Position, obs)?;
    let val = index_split(c, Split::Val, "val.jsonl", CategoryRule::Position, obs)?;
    timings.insert("prepare".to_string(), t.elapsed().as_secs_f64());
    let (train_path, val_path) = (c.out.join("train.jsonl"), c.out.join("val.jsonl"));
    obs.event(DemoEvent::Indexed { train: &train_index, val: &val, train_path: &train_path, val_path: &val_path });

    let cfg = demo_train_config(c, Mode::Regression, "model");
    stage(obs, "heading categories of the training samples, and how training draws them");
    // As training draws them: samples with no valid future step (scene ends) left out.
    let trainable: Vec<IndexRecord> = train_index.iter().filter(|r| r.has_future()).cloned().collect();
    let cats: Vec<HeadingCategory> = trainable.iter().map(|r| r.category).collect();
    let sampler = BalancedSampler::new(&cats, cfg.sampling_mode(), c.seed);
    // The paper's "heading direction" rule on the same samples, for comparison.
    let mut by_heading = index_split(c, Split::Train, "train-heading.jsonl", CategoryRule::Heading, obs)?;
    by_heading.retain(IndexRecord::has_future);
    let left_out = train_index.len() - trainable.len();
    obs.event(DemoEvent::Sampling { trainable: &trainable, left_out, by_heading: &by_heading, sampler: &sampler });

    stage(obs, "training a tiny Qwen2.5-VL-architecture model from scratch: next waypoint prediction, L2 loss");
    let trained = train_timed(&cfg, obs, stop, &mut timings, "train")?;
    let text_cfg = c.with_text_baseline.then(|| demo_train_config(c, Mode::Text, "text-baseline"));
    if let Some(tc) = &text_cfg {
        stage(obs, "the text baseline: the same model and data, waypoints as text, cross-entropy");
        train_timed(tc, obs, stop, &mut timings, "train_text_baseline")?;
    }

    stage(obs, "held-out scenes: the model next to the blind baselines and the oracle (maxv1 eval)");
    let t = Instant::now();
    let train_gts: Vec<Trajectory> = train_index.iter().map(IndexRecord::trajectory).collect();
    let blind = |p: &Prediction| -> Vec<PredictionRecord> {
        val.iter().map(|r| PredictionRecord::new(&r.sample_token, p)).collect()
    };
    let zero_path = write_preds(&c.out, "pred_zero.jsonl", &blind(&baselines::zero()))?;
    let mean_path = write_preds(&c.out, "pred_mean.jsonl", &blind(&baselines::mean_trajectory(&train_gts)))?;
    let predicted = predict_held_out(&cfg, &val, c, obs)?;
    let model_path = write_preds(&c.out, "pred_model.jsonl", &predicted.records)?;
    let text_path = match &text_cfg {
        None => None,
        Some(tc) => {
            let p = predict_held_out(tc, &val, c, obs)?;
            obs.event(DemoEvent::TextDecoded { tokens_per_trajectory: p.tokens_per_trajectory });
            Some(write_preds(&c.out, "pred_text_baseline.jsonl", &p.records)?)
        }
    };
    let agents = load_future_agents(&world, Some(DEMO_VERSION))?;
    let opts = ReportOptions { allow_missing: true, ..ReportOptions::default() };
    let report =
        |path: &Path| -> Result<Report> { Ok(build_report(&val, &read_predictions(path)?, Some(&agents), &opts)?) };
    let counts = sampler.category_counts();
    let mut demo = DemoReport {
        model: report(&model_path)?,
        baselines: Baselines {
            zero: report(&zero_path)?,
            mean: report(&mean_path)?,
            oracle_world: report(&summary.oracle)?,
        },
        training: TrainingFigures {
            steps: trained.steps,
            last_loss: trained.last_loss,
            checkpoint: trained.last_checkpoint.clone(),
            tokens_per_trajectory: predicted.tokens_per_trajectory,
        },
        categories_train: HeadingCategory::ALL.iter().map(|c| (c.name().to_string(), counts[*c as usize])).collect(),
        timings_s: BTreeMap::new(),
        text_baseline: text_path.as_deref().map(report).transpose()?,
    };
    timings.insert("evaluate".to_string(), t.elapsed().as_secs_f64());
    obs.event(DemoEvent::Evaluated(&demo));

    stage(obs, "pictures: prediction (green) and ground truth (orange), L2 per step, loss curve");
    let t = Instant::now();
    draw_pictures(c, &cfg, &val, &predicted, &demo, obs)?;
    timings.insert("pictures".to_string(), t.elapsed().as_secs_f64());

    timings.insert("total".to_string(), total.elapsed().as_secs_f64());
    demo.timings_s = timings;
    let path = c.out.join("report.json");
    let text = serde_json::to_string_pretty(&demo).expect("the report serialises") + "\n";
    maxv1_data::durable::write(&path, text.as_bytes()).map_err(|e| TrainError::io(&path, e))?;
    obs.event(DemoEvent::Done { report: &path, seconds: total.elapsed().as_secs_f64() });
    Ok(demo)
}

/// One training run, told to the observer and timed under `key`.
fn train_timed(
    cfg: &TrainConfig,
    obs: &mut dyn DemoObserver,
    stop: &AtomicBool,
    timings: &mut BTreeMap<String, f64>,
    key: &str,
) -> Result<Summary> {
    obs.event(DemoEvent::Training(cfg));
    let t = Instant::now();
    let summary = train(cfg, false, obs.trainer(), stop)?;
    let seconds = t.elapsed().as_secs_f64();
    timings.insert(key.to_string(), seconds);
    obs.event(DemoEvent::Trained { cfg, summary: &summary, seconds });
    Ok(summary)
}

/// The held-out predictions of a run's newest checkpoint.
fn predict_held_out(
    run: &TrainConfig,
    val: &[IndexRecord],
    c: &DemoConfig,
    obs: &dyn DemoObserver,
) -> Result<Predicted> {
    let trained = Trained::open(&ModelSource::Dir(run.out.clone()), &c.placement.device()?)?;
    let done = obs.counter("predict");
    let n = val.len();
    trained.predict_index(val.to_vec(), &run.dataroot, 8, Description::Scene, &|k| done(k, n))
}

fn write_preds(out: &Path, name: &str, recs: &[PredictionRecord]) -> Result<PathBuf> {
    let path = out.join(name);
    write_predictions(&path, recs)?;
    Ok(path)
}

/// The pictures of the first held-out samples and the L2-per-step plot of every row.
fn draw_pictures(
    c: &DemoConfig,
    cfg: &TrainConfig,
    val: &[IndexRecord],
    predicted: &Predicted,
    demo: &DemoReport,
    obs: &mut dyn DemoObserver,
) -> Result<()> {
    let dir = c.out.join("pictures");
    let pictures = Pictures {
        dataroot: &cfg.dataroot,
        version: Some(DEMO_VERSION),
        index: val,
        preds: Some(&predicted.records),
        rig: Rig::default(),
    };
    let files = draw(&pictures, &dir, DEMO_PICTURES)?;
    let plot = c.out.join("l2_per_step.png");
    let b = &demo.baselines;
    let mut series = vec![
        ("zero".to_string(), b.zero.per_step),
        ("mean".to_string(), b.mean.per_step),
        ("Max-V1 (tiny)".to_string(), demo.model.per_step),
        ("oracle".to_string(), b.oracle_world.per_step),
    ];
    if let Some(t) = &demo.text_baseline {
        series.push(("text baseline".to_string(), t.per_step));
    }
    plot_per_step(&series, "L2 (m) per step, held-out scenes")
        .save(&plot)
        .map_err(|source| maxv1_eval::EvalError::Image { path: plot.clone(), source })?;
    let loss_curve = cfg.out.join("loss_curve.png");
    obs.event(DemoEvent::Pictures { files: &files, dir: &dir, plot: &plot, loss_curve: &loss_curve });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo(quick: bool, epochs: Option<usize>) -> DemoConfig {
        DemoConfig {
            out: "maxv1-demo".into(),
            quick,
            seed: 0,
            with_text_baseline: false,
            epochs,
            placement: Placement::default(),
        }
    }

    #[test]
    fn configs_demo_toml_is_the_demos_training_run() {
        let demo = demo_train_config(&demo(false, None), Mode::Regression, "model");
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/demo.toml");
        assert_eq!(TrainConfig::from_file(&file).unwrap(), demo);
    }

    #[test]
    fn quick_trains_its_steps_unless_epochs_are_asked_for() {
        let run = |quick, epochs| {
            let t = demo_train_config(&demo(quick, epochs), Mode::Regression, "model");
            (t.epochs, t.max_steps)
        };
        assert_eq!(run(true, None), (DEMO_EPOCHS, Some(DEMO_QUICK_STEPS)));
        assert_eq!(run(true, Some(3)), (3, None));
        assert_eq!(run(false, None), (DEMO_EPOCHS, None));
        assert_eq!(run(false, Some(2)), (2, None));
    }
}
