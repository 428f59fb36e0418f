//! `maxv1 synth`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use maxv1_data::synth::{SynthConfig, generate};

use crate::progress::bar;

/// Arguments of `maxv1 synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output dataroot (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes (train + held-out).
    #[arg(long, default_value_t = 40)]
    pub scenes: usize,
    /// Keyframe samples per scene (2 Hz).
    #[arg(long, default_value_t = 40)]
    pub samples_per_scene: usize,
    /// Image size WxH (intrinsics are scaled from 1600x900).
    #[arg(long, default_value = "256x144", value_parser = crate::parse_size)]
    pub image_size: (u32, u32),
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Version folder name.
    #[arg(long, default_value = "v1.0-synth")]
    pub version: String,
    /// Fraction of scenes held out (named from the official val list).
    #[arg(long, default_value_t = 0.2)]
    pub val_fraction: f64,
    /// Lidar azimuth steps per ring (32 rings; each point is 20 bytes).
    #[arg(long, default_value_t = 64)]
    pub lidar_azimuth_steps: usize,
    /// Write only the tables, no images or point clouds.
    #[arg(long)]
    pub tables_only: bool,
    /// All 12 nuScenes channels with sweeps at their real rates (with --tables-only): the
    /// table sizes of the real dataset, for benchmarks.
    #[arg(long)]
    pub full_rig: bool,
    /// Write into an existing version folder.
    #[arg(long)]
    pub overwrite: bool,
}

impl SynthArgs {
    fn config(&self) -> SynthConfig {
        SynthConfig {
            scenes: self.scenes,
            samples_per_scene: self.samples_per_scene,
            width: self.image_size.0,
            height: self.image_size.1,
            seed: self.seed,
            version: self.version.clone(),
            val_fraction: self.val_fraction,
            lidar_azimuth_steps: self.lidar_azimuth_steps,
            tables_only: self.tables_only,
            full_rig: self.full_rig,
            overwrite: self.overwrite,
        }
    }
}

/// Runs `maxv1 synth`.
pub fn run(args: SynthArgs) -> Result<()> {
    let t = std::time::Instant::now();
    let cfg = args.config();
    crate::create_dir(&args.out)?;
    let pb = bar(cfg.scenes, "scenes");
    let s = generate(&args.out, &cfg, &|n| pb.set_position(n as u64))?;
    pb.finish_and_clear();
    println!(
        "wrote {} scenes ({} train, {} held out), {} samples, {} sample_data to {}/{} in {:.1} s",
        s.train_scenes.len() + s.val_scenes.len(),
        s.train_scenes.len(),
        s.val_scenes.len(),
        s.samples,
        s.sample_data,
        s.dataroot.display(),
        s.version,
        t.elapsed().as_secs_f64()
    );
    println!("oracle-from-world predictions: {}", s.oracle.display());
    Ok(())
}
