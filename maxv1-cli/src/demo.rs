//! `maxv1 demo`: the main job on the embedded synthetic world.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use maxv1_data::index::IndexRecord;
use maxv1_data::sampler::{BalancedSampler, SamplingMode};
use maxv1_data::splits::Split;
use maxv1_data::waypoints::{HeadingCategory, Trajectory};
use maxv1_eval::baselines;
use maxv1_eval::l2::Prediction;
use maxv1_eval::plot::plot_per_step;
use maxv1_eval::predictions::{PredictionRecord, read_predictions, write_predictions};
use maxv1_eval::report::{Report, ReportOptions, build_report, table_header, table_row};

use crate::metrics::{load_agents, write_report};
use crate::prepare::{Dataset, FrameArg, PrepareArgs, counts_line, prepare};
use crate::synth::{SynthArgs, synthesize};

/// Arguments of `maxv1 demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (world, indexes, report.json).
    #[arg(long, default_value = "maxv1-demo")]
    pub out: PathBuf,
    /// A smaller world (12 scenes) for a fast look.
    #[arg(long)]
    pub quick: bool,
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn stage(n: usize, what: &str) {
    println!("\n[{n}] {what}");
}

/// Runs `maxv1 demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    let total = Instant::now();
    let mut timings = serde_json::Map::new();
    let world = a.out.join("world");
    let scenes = if a.quick { 12 } else { 40 };
    println!("maxv1 demo: Max-V1 data pipeline on the embedded synthetic world -> {}", a.out.display());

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
    let index = |split: Split, name: &str| -> Result<Vec<IndexRecord>> {
        prepare(&PrepareArgs {
            dataset: Dataset::Nuscenes,
            dataroot: world.clone(),
            version: Some("v1.0-synth".into()),
            split: split.name().into(),
            frame_rate: 10.0,
            interval: 0.5,
            out: a.out.join(name),
            frame: FrameArg::Ego,
            instructions: None,
            no_check_files: false,
            category_step: 5,
            wait_distance: 1.0,
            lateral: 2.0,
        })
    };
    let train = index(Split::Train, "train.jsonl")?;
    let val = index(Split::Val, "val.jsonl")?;
    timings.insert("prepare".into(), t.elapsed().as_secs_f64().into());
    println!("    train: {} samples -> {}", train.len(), a.out.join("train.jsonl").display());
    println!("    held out: {} samples -> {}", val.len(), a.out.join("val.jsonl").display());

    stage(3, "balanced sampling by heading category (p = 1/n_i)");
    let cats: Vec<HeadingCategory> = train.iter().map(|r| r.category).collect();
    let sampler = BalancedSampler::new(&cats, SamplingMode::WithReplacement, a.seed);
    println!("    train categories: {}", counts_line(&train));
    let counts = sampler.category_counts();
    for c in HeadingCategory::ALL {
        let n = counts[c as usize];
        if n > 0 {
            let p = cats.iter().position(|&x| x == c).map_or(0.0, |i| sampler.probability(i));
            println!("    {:<8} n = {n:>4}   p(sample) = {p:.5}   p(category) = {:.2}", c.name(), p * n as f64);
        }
    }

    stage(4, "blind baselines vs the oracle from the world parameters, held-out scenes (maxv1 metrics)");
    let t = Instant::now();
    let train_gts: Vec<Trajectory> = train.iter().map(IndexRecord::trajectory).collect();
    let write = |name: &str, p: &Prediction| -> Result<PathBuf> {
        let path = a.out.join(name);
        let recs: Vec<PredictionRecord> = val.iter().map(|r| PredictionRecord::new(&r.sample_token, p)).collect();
        write_predictions(&path, &recs)?;
        Ok(path)
    };
    let zero_path = write("pred_zero.jsonl", &baselines::zero())?;
    let mean_path = write("pred_mean.jsonl", &baselines::mean_trajectory(&train_gts))?;
    let agents = load_agents(&world, Some("v1.0-synth"))?;
    let opts = ReportOptions { allow_missing: true, ..ReportOptions::default() };
    let report = |path: &PathBuf| -> Result<Report> {
        let preds = read_predictions(path)?;
        Ok(build_report(&val, &preds, Some(&agents), &opts)?)
    };
    let (zero, mean, oracle) = (report(&zero_path)?, report(&mean_path)?, report(&summary.oracle)?);
    timings.insert("evaluate".into(), t.elapsed().as_secs_f64().into());
    println!("{}", table_header());
    for (name, r) in [("zero trajectory", &zero), ("mean trajectory", &mean), ("oracle (world params)", &oracle)] {
        println!("{}", table_row(name, &r.l2_avg, &r.l2_max));
    }
    println!(
        "    L2 (m), ego frame, protocol valid; L2_avg = ST-P3 convention, L2_max = UniAD convention; {} held-out samples",
        oracle.n_samples
    );
    for (name, r) in [("zero", &zero), ("mean", &mean), ("oracle", &oracle)] {
        if let Some(c) = &r.collision {
            println!(
                "    collision rate {name:<6} 1s {:.2} %  2s {:.2} %  3s {:.2} %",
                100.0 * c.at_1s,
                100.0 * c.at_2s,
                100.0 * c.at_3s
            );
        }
    }

    stage(5, "pictures: oracle (green) and ground truth (orange), and L2 per step");
    let t = Instant::now();
    let oracle_preds = read_predictions(&summary.oracle)?;
    let pictures = a.out.join("pictures");
    let files = crate::viz::draw(&world, "v1.0-synth", &val, Some(&oracle_preds), &pictures, 6)?;
    let plot = a.out.join("l2_per_step.png");
    let series = vec![
        ("zero".to_string(), zero.per_step),
        ("mean".to_string(), mean.per_step),
        ("oracle".to_string(), oracle.per_step),
    ];
    plot_per_step(&series, "L2 (m) per step, held-out scenes")
        .save(&plot)
        .with_context(|| format!("writing {}", plot.display()))?;
    timings.insert("pictures".into(), t.elapsed().as_secs_f64().into());
    println!("    {} pictures in {}", files.len(), pictures.display());
    println!("    plot: {}", plot.display());

    timings.insert("total".into(), total.elapsed().as_secs_f64().into());
    let report = serde_json::json!({
        "baselines": {"zero": zero, "mean": mean, "oracle_world": oracle},
        "categories_train": HeadingCategory::ALL.iter().map(|c| (c.name(), counts[*c as usize])).collect::<HashMap<_, _>>(),
        "timings_s": timings,
    });
    let path = a.out.join("report.json");
    write_report(&path, &report)?;
    println!("\nreport: {}", path.display());
    println!("done in {:.1} s", total.elapsed().as_secs_f64());
    Ok(())
}
