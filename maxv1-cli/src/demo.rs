//! `maxv1 demo`: the main job on the embedded synthetic world.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use maxv1_data::index::IndexRecord;
use maxv1_data::sampler::{BalancedSampler, SamplingMode};
use maxv1_data::splits::Split;
use maxv1_data::waypoints::{CategoryRule, HeadingCategory, Trajectory};
use maxv1_eval::baselines;
use maxv1_eval::l2::Prediction;
use maxv1_eval::plot::plot_per_step;
use maxv1_eval::predictions::{PredictionRecord, read_predictions, write_predictions};
use maxv1_eval::report::{Report, ReportOptions, build_report, table_header, table_row};

use maxv1_model::device::Backend;
use maxv1_model::planner::Mode;
use maxv1_train::config::{LrSchedule, TrainConfig};

use crate::metrics::{load_agents, write_report};
use crate::placement::DeviceArgs;
use crate::prepare::{Dataset, FrameArg, PrepareArgs, counts_line, prepare};
use crate::synth::{SynthArgs, synthesize};

/// Arguments of `maxv1 demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (world, indexes, report.json).
    #[arg(long, default_value = "maxv1-demo")]
    pub out: PathBuf,
    /// Half the world (40 scenes instead of 80): half the training steps, for a fast look.
    #[arg(long)]
    pub quick: bool,
    /// World and training seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also train and evaluate the text baseline (waypoints as text, cross-entropy).
    #[arg(long)]
    pub with_text_baseline: bool,
    /// Training epochs (default 1).
    #[arg(long)]
    pub epochs: Option<usize>,
    #[command(flatten)]
    pub placement: DeviceArgs,
}

/// The demo's training run: the tiny preset from scratch, so a higher learning rate than the
/// paper's 1e-5 for fine-tuning a pre-trained 3B model, with warmup and cosine decay.
fn demo_config(a: &DemoArgs, world: &Path, mode: Mode, name: &str) -> TrainConfig {
    let p = a.placement.placement();
    // On the CPU, two replicas side by side (data parallelism, 4 samples each) keep both cores
    // of a laptop busy: the tiny model's small kernels leave one idle otherwise. A step is 8
    // samples either way.
    let replicas = if matches!(p.backend, Backend::Flex | Backend::Ndarray) { 2 } else { 1 };
    TrainConfig {
        model: "tiny".into(),
        index: a.out.join("train.jsonl"),
        val_index: Some(a.out.join("val.jsonl")),
        val_limit: Some(64),
        dataroot: world.to_path_buf(),
        out: a.out.join(name),
        mode,
        // One epoch: the tiny model overfits the 32 training scenes after that (measured: 2.66 m
        // after 1 epoch, 3.16 m after 3; docs/benchmarks.md).
        epochs: a.epochs.unwrap_or(1),
        batch_size: 8 / replicas,
        devices: if replicas > 1 { vec![p.index.unwrap_or(0); replicas] } else { Vec::new() },
        lr: if mode == Mode::Text { 2e-3 } else { 1e-3 },
        warmup_steps: 20,
        schedule: LrSchedule::Cosine,
        seed: a.seed,
        backend: p.backend,
        device: if replicas > 1 { None } else { p.index },
        precision: p.precision,
        ..TrainConfig::default()
    }
}

/// Marks a folder as the demo's own: only such a folder's contents are replaced by a rerun.
pub const DEMO_MARKER: &str = ".maxv1-demo";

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
        Err(e) => return Err(e).with_context(|| format!("reading {}", out.display())),
    };
    if !empty {
        bail!(
            "{} is not empty and was not made by maxv1 demo (no {DEMO_MARKER} in it): the demo replaces its model/, text-baseline/ and world/ folders, so it runs only in a new folder or one it made; choose another --out",
            out.display()
        );
    }
    crate::create_dir(out)?;
    std::fs::write(&marker, "made by maxv1 demo: a rerun replaces this folder's contents\n")
        .with_context(|| format!("writing {}", marker.display()))
}

fn stage(n: usize, what: &str) {
    println!("\n[{n}] {what}");
}

/// Runs `maxv1 demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    let total = Instant::now();
    let mut timings = serde_json::Map::new();
    let world = a.out.join("world");
    let scenes = if a.quick { 40 } else { 80 };
    println!("maxv1 demo: Max-V1 on the embedded synthetic world -> {}", a.out.display());
    // The demo owns its folder: a rerun starts its training from scratch.
    claim_folder(&a.out)?;
    for d in ["model", "text-baseline"] {
        let p = a.out.join(d);
        if p.exists() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }

    stage(1, &format!("synthetic driving world: {scenes} scenes x 40 keyframes (20 s each), nuScenes format"));
    let t = Instant::now();
    let synth = SynthArgs {
        out: world.clone(),
        scenes,
        samples_per_scene: 40,
        image_size: (256, 144),
        seed: a.seed,
        version: "v1.0-synth".into(),
        val_fraction: 0.2,
        lidar_azimuth_steps: 64,
        tables_only: false,
        full_rig: false,
        // The demo owns its folder: a second run replaces the world it wrote the first time.
        overwrite: true,
    };
    let summary = synthesize(&synth)?;
    timings.insert("synth".into(), t.elapsed().as_secs_f64().into());
    println!(
        "    {} train + {} held-out scenes, {} samples in {:.1} s ({}/v1.0-synth)",
        summary.train_scenes.len(),
        summary.val_scenes.len(),
        summary.samples,
        t.elapsed().as_secs_f64(),
        world.display()
    );

    stage(2, "sample index with ground-truth waypoints (maxv1 prepare)");
    let t = Instant::now();
    let index_by = |split: Split, name: &str, rule: CategoryRule| -> Result<Vec<IndexRecord>> {
        prepare(&PrepareArgs {
            dataset: Dataset::Nuscenes,
            dataroot: world.clone(),
            version: Some("v1.0-synth".into()),
            split: split.name().into(),
            frame_rate: 10.0,
            vod_poses: maxv1_data::vod::VodPoses::Utm,
            interval: 0.5,
            out: a.out.join(name),
            frame: FrameArg::Ego,
            instructions: None,
            no_check_files: false,
            category_step: 5,
            wait_distance: 1.0,
            lateral: 2.0,
            category_rule: rule,
            heading_deg: 10.0,
        })
    };
    let index = |split: Split, name: &str| index_by(split, name, CategoryRule::Position);
    let train = index(Split::Train, "train.jsonl")?;
    let val = index(Split::Val, "val.jsonl")?;
    timings.insert("prepare".into(), t.elapsed().as_secs_f64().into());
    println!("    train: {} samples -> {}", train.len(), a.out.join("train.jsonl").display());
    println!("    held out: {} samples -> {}", val.len(), a.out.join("val.jsonl").display());

    stage(3, "balanced sampling by heading category (p = 1/n_i)");
    // As training draws them: samples with no valid future step (scene ends) left out.
    let trainable: Vec<IndexRecord> = train.iter().filter(|r| r.has_future()).cloned().collect();
    let cats: Vec<HeadingCategory> = trainable.iter().map(|r| r.category).collect();
    let sampler = BalancedSampler::new(&cats, SamplingMode::WithReplacement, a.seed);
    println!(
        "    train categories: {} ({} with no valid future step left out)",
        counts_line(&trainable),
        train.len() - trainable.len()
    );
    // The paper's "heading direction" rule on the same samples, for comparison.
    let by_heading: Vec<IndexRecord> = index_by(Split::Train, "train-heading.jsonl", CategoryRule::Heading)?
        .into_iter()
        .filter(IndexRecord::has_future)
        .collect();
    println!("    by the heading rule (yaw change >= 10 deg at 3 s): {}", counts_line(&by_heading));
    let counts = sampler.category_counts();
    for c in HeadingCategory::ALL {
        let n = counts[c as usize];
        if n > 0 {
            let p = cats.iter().position(|&x| x == c).map_or(0.0, |i| sampler.probability(i));
            println!("    {:<8} n = {n:>4}   p(sample) = {p:.5}   p(category) = {:.2}", c.name(), p * n as f64);
        }
    }

    let mut stage_no = 3;
    let mut next_stage = |what: &str| {
        stage_no += 1;
        stage(stage_no, what);
    };
    next_stage("training a tiny Qwen2.5-VL-architecture model from scratch: next waypoint prediction, L2 loss");
    let t = Instant::now();
    let cfg = demo_config(&a, &world, Mode::Regression, "model");
    println!(
        "    {} epoch(s), batch {}{}, AdamW lr {:.0e} (warmup {}, cosine), scheduled sampling p_ss {:.1} +{:.1}/epoch (cap {:.1}), balanced sampling",
        cfg.epochs,
        cfg.samples_per_step(),
        match cfg.devices.len() {
            0 | 1 => String::new(),
            n => format!(" ({n} replicas x {} on {})", cfg.batch_size, cfg.backend),
        },
        cfg.lr,
        cfg.warmup_steps,
        cfg.scheduled_sampling.start,
        cfg.scheduled_sampling.per_epoch,
        cfg.scheduled_sampling.cap
    );
    let trained = crate::train::run_training(&cfg, false, false, false)?;
    let train_s = t.elapsed().as_secs_f64();
    timings.insert("train".into(), train_s.into());
    println!(
        "    {} steps in {:.1} s ({:.1} samples/s); loss curve {}",
        trained.steps,
        train_s,
        (trained.steps * cfg.samples_per_step()) as f64 / train_s,
        cfg.out.join("loss_curve.png").display()
    );
    let text_cfg = a.with_text_baseline.then(|| demo_config(&a, &world, Mode::Text, "text-baseline"));
    if let Some(tc) = &text_cfg {
        next_stage("the text baseline: the same model and data, waypoints as text, cross-entropy");
        let t = Instant::now();
        let s = crate::train::run_training(tc, false, false, false)?;
        timings.insert("train_text_baseline".into(), t.elapsed().as_secs_f64().into());
        println!("    {} steps in {:.1} s", s.steps, t.elapsed().as_secs_f64());
    }

    next_stage("held-out scenes: the model next to the blind baselines and the oracle (maxv1 eval)");
    let t = Instant::now();
    let train_gts: Vec<Trajectory> = train.iter().map(IndexRecord::trajectory).collect();
    let write = |name: &str, recs: &[PredictionRecord]| -> Result<PathBuf> {
        let path = a.out.join(name);
        write_predictions(&path, recs)?;
        Ok(path)
    };
    let blind = |p: &Prediction| -> Vec<PredictionRecord> {
        val.iter().map(|r| PredictionRecord::new(&r.sample_token, p)).collect()
    };
    let zero_path = write("pred_zero.jsonl", &blind(&baselines::zero()))?;
    let mean_path = write("pred_mean.jsonl", &blind(&baselines::mean_trajectory(&train_gts)))?;
    let loaded = crate::train::load(&cfg.out, None, a.placement.placement())?;
    let predicted = crate::train::predict_all(&loaded, val.clone(), &world, 8, maxv1_data::prompt::Description::Scene)?;
    let model_path = write("pred_model.jsonl", &predicted.records)?;
    let text_path = match &text_cfg {
        None => None,
        Some(tc) => {
            let l = crate::train::load(&tc.out, None, a.placement.placement())?;
            let p = crate::train::predict_all(&l, val.clone(), &world, 8, maxv1_data::prompt::Description::Scene)?;
            println!("    text baseline: {:.1} tokens per trajectory (Max-V1: 10)", p.tokens_per_trajectory);
            Some(write("pred_text_baseline.jsonl", &p.records)?)
        }
    };
    let agents = load_agents(&world, Some("v1.0-synth"))?;
    let opts = ReportOptions { allow_missing: true, ..ReportOptions::default() };
    let report = |path: &PathBuf| -> Result<Report> {
        let preds = read_predictions(path)?;
        Ok(build_report(&val, &preds, Some(&agents), &opts)?)
    };
    let (zero, mean, oracle) = (report(&zero_path)?, report(&mean_path)?, report(&summary.oracle)?);
    let model = report(&model_path)?;
    let text = text_path.as_ref().map(report).transpose()?;
    timings.insert("evaluate".into(), t.elapsed().as_secs_f64().into());
    println!("{}", table_header());
    let mut rows = vec![("zero trajectory", &zero), ("mean trajectory", &mean)];
    if let Some(t) = &text {
        rows.push(("text baseline (tiny)", t));
    }
    rows.push(("Max-V1 (tiny, maxv1)", &model));
    rows.push(("oracle (world params)", &oracle));
    for (name, r) in &rows {
        println!("{}", table_row(name, &r.l2_avg, &r.l2_max));
    }
    println!(
        "    L2 (m), ego frame, protocol valid; L2_avg = ST-P3 convention, L2_max = UniAD convention; {} held-out samples",
        model.n_samples
    );
    println!(
        "    Max-V1 vs mean trajectory: L2_avg {:.2} vs {:.2} m ({:+.0} %)",
        model.l2_avg.avg,
        mean.l2_avg.avg,
        100.0 * (model.l2_avg.avg / mean.l2_avg.avg - 1.0)
    );
    if let Some(t) = &text {
        println!("    text baseline: {} of {} answers unparsable ({:?})", t.n_failed, t.n_gt, t.failed_by_type);
    }
    if let (Some(l), Some(d)) = (model.lambda_star, model.lambda_deviation) {
        println!(
            "    lambda* of the model = {l:.3} (|lambda* - 1| = {d:.3}); L2_avg avg after rescaling {:.2} m",
            model.rescaled.as_ref().map_or(f64::NAN, |r| r.l2_avg.avg)
        );
    }
    println!("{}", per_category(&[("mean", &mean), ("Max-V1", &model), ("oracle", &oracle)]));
    for (name, r) in &rows {
        if let Some(c) = &r.collision {
            println!(
                "    collision rate {name:<22} 1s {:.2} %  2s {:.2} %  3s {:.2} %",
                100.0 * c.at_1s,
                100.0 * c.at_2s,
                100.0 * c.at_3s
            );
        }
    }

    next_stage("pictures: prediction (green) and ground truth (orange), L2 per step, loss curve");
    let t = Instant::now();
    let pictures = a.out.join("pictures");
    let files = crate::viz::draw(
        &world,
        Some("v1.0-synth"),
        &val,
        Some(&predicted.records),
        &Default::default(),
        &pictures,
        6,
    )?;
    let plot = a.out.join("l2_per_step.png");
    let mut series = vec![
        ("zero".to_string(), zero.per_step),
        ("mean".to_string(), mean.per_step),
        ("Max-V1 (tiny)".to_string(), model.per_step),
        ("oracle".to_string(), oracle.per_step),
    ];
    if let Some(t) = &text {
        series.push(("text baseline".to_string(), t.per_step));
    }
    plot_per_step(&series, "L2 (m) per step, held-out scenes")
        .save(&plot)
        .with_context(|| format!("writing {}", plot.display()))?;
    timings.insert("pictures".into(), t.elapsed().as_secs_f64().into());
    println!("    {} pictures in {}", files.len(), pictures.display());
    println!("    plot: {}", plot.display());
    println!("    loss curve: {}", cfg.out.join("loss_curve.png").display());

    timings.insert("total".into(), total.elapsed().as_secs_f64().into());
    let mut report = serde_json::json!({
        "model": model,
        "baselines": {"zero": zero, "mean": mean, "oracle_world": oracle},
        "training": {"steps": trained.steps, "last_loss": trained.last_loss, "checkpoint": trained.last_checkpoint,
                     "tokens_per_trajectory": predicted.tokens_per_trajectory},
        "categories_train": HeadingCategory::ALL.iter().map(|c| (c.name(), counts[*c as usize])).collect::<HashMap<_, _>>(),
        "timings_s": timings,
    });
    if let Some(t) = text {
        report["text_baseline"] = serde_json::to_value(t)?;
    }
    let path = a.out.join("report.json");
    write_report(&path, &report)?;
    println!("\nreport: {}", path.display());
    println!("done in {:.1} s", total.elapsed().as_secs_f64());
    Ok(())
}

/// L2_avg (avg of 1/2/3 s) per heading category of the held-out set, one column per report,
/// with the number of samples in each category.
fn per_category(reports: &[(&str, &Report)]) -> String {
    let names: Vec<&str> = reports.iter().map(|(n, _)| *n).collect();
    let mut s = format!("    L2_avg by category (m):  {:>8}", "n");
    for n in &names {
        s += &format!(" {n:>8}");
    }
    for c in HeadingCategory::ALL {
        let Some(g) = reports[0].1.by_category.get(c.name()) else { continue };
        s += &format!("\n    {:<24} {:>8}", c.name(), g.n);
        for (_, r) in reports {
            let v = r.by_category.get(c.name()).map_or(f64::NAN, |g| g.l2_avg.avg);
            s += &format!(" {v:>8.2}");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_demo_toml_is_the_demos_training_run() {
        let a = DemoArgs {
            out: "maxv1-demo".into(),
            quick: false,
            seed: 0,
            with_text_baseline: false,
            epochs: None,
            placement: DeviceArgs::default(),
        };
        let demo = demo_config(&a, &a.out.join("world"), Mode::Regression, "model");
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/demo.toml");
        assert_eq!(TrainConfig::from_file(&file).unwrap(), demo);
    }
}
