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
use maxv1_eval::l2::{L2Table, Prediction, evaluate};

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

fn table_row(name: &str, t: &L2Table) -> String {
    let a = &t.l2_avg;
    let m = &t.l2_max;
    format!(
        "| {name:<22} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
        a.at_1s, a.at_2s, a.at_3s, a.avg, m.at_1s, m.at_2s, m.at_3s, m.avg
    )
}

fn read_oracle(path: &PathBuf) -> Result<HashMap<String, Prediction>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = HashMap::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{}:{}", path.display(), i + 1))?;
        let token =
            v["sample_token"].as_str().with_context(|| format!("{}:{}: no sample_token", path.display(), i + 1))?;
        let points: [[f64; 2]; 10] = serde_json::from_value(v["waypoints"].clone())
            .with_context(|| format!("{}:{}: waypoints", path.display(), i + 1))?;
        out.insert(token.to_string(), Prediction { points });
    }
    Ok(out)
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
            version: "v1.0-synth".into(),
            split,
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

    stage(4, "blind baselines vs the oracle from the world parameters, held-out scenes");
    let t = Instant::now();
    let gts: Vec<Trajectory> = val.iter().map(IndexRecord::trajectory).collect();
    let train_gts: Vec<Trajectory> = train.iter().map(IndexRecord::trajectory).collect();
    let zero = evaluate(&vec![baselines::zero(); val.len()], &gts);
    let mean = evaluate(&vec![baselines::mean_trajectory(&train_gts); val.len()], &gts);
    let oracle_preds = read_oracle(&summary.oracle)?;
    let oracle: Vec<Prediction> = val
        .iter()
        .map(|r| {
            oracle_preds
                .get(&r.sample_token)
                .copied()
                .with_context(|| format!("oracle has no prediction for sample {}", r.sample_token))
        })
        .collect::<Result<_>>()?;
    let oracle = evaluate(&oracle, &gts);
    timings.insert("evaluate".into(), t.elapsed().as_secs_f64().into());
    println!("    L2 (m), valid-step protocol, ego frame; L2_avg = ST-P3 convention, L2_max = UniAD convention");
    println!("| method                 | avg 1s | 2s | 3s | Avg. | max 1s | 2s | 3s | Avg. |");
    println!("|------------------------|------|------|------|------|------|------|------|------|");
    println!("{}", table_row("zero trajectory", &zero));
    println!("{}", table_row("mean trajectory", &mean));
    println!("{}", table_row("oracle (world params)", &oracle));

    timings.insert("total".into(), total.elapsed().as_secs_f64().into());
    let report = serde_json::json!({
        "protocol": "valid",
        "frame": "ego",
        "n_samples": val.len(),
        "baselines": {"zero": zero, "mean": mean, "oracle_world": oracle},
        "categories_train": HeadingCategory::ALL.iter().map(|c| (c.name(), counts[*c as usize])).collect::<HashMap<_, _>>(),
        "timings_s": timings,
    });
    let path = a.out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!("\nreport: {}   first held-out image: {}", path.display(), world.join(&val[0].image).display());
    println!("done in {:.1} s", total.elapsed().as_secs_f64());
    Ok(())
}
