//! `maxv1 prepare`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use maxv1_data::index::{IndexOptions, IndexRecord, build_index, category_counts, write_index};
use maxv1_data::instructions::Instructions;
use maxv1_data::nuscenes::{LoadOptions, NuScenes};
use maxv1_data::splits::Split;
use maxv1_data::waypoints::{CategoryThresholds, HeadingCategory, TrajectoryFrame};

use crate::progress::bar;

/// Datasets `prepare` reads.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Dataset {
    /// nuScenes v1.0 (and anything in its format, e.g. `maxv1 synth` output).
    Nuscenes,
}

/// Frames the waypoints can be written in.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FrameArg {
    /// Ego frame of the current sample: x forward, y left (Max-V1).
    Ego,
    /// Current LIDAR_TOP frame (UniAD / ST-P3 / VAD).
    Lidar,
}

/// Arguments of `maxv1 prepare`.
#[derive(Debug, Args)]
pub struct PrepareArgs {
    /// Dataset format.
    #[arg(long, value_enum, default_value = "nuscenes")]
    pub dataset: Dataset,
    /// Dataroot (holds the version folder, samples/, maps/).
    #[arg(long)]
    pub dataroot: PathBuf,
    /// Version folder, e.g. v1.0-trainval, v1.0-mini, v1.0-test, v1.0-synth.
    #[arg(long)]
    pub version: String,
    /// Split: train, val, test, mini_train, mini_val, train_detect, train_track, all.
    #[arg(long, default_value = "all")]
    pub split: Split,
    /// Output index (JSON Lines).
    #[arg(long)]
    pub out: PathBuf,
    /// Frame of the written waypoints.
    #[arg(long, value_enum, default_value = "ego")]
    pub frame: FrameArg,
    /// doScenes instruction CSV, joined on scene name.
    #[arg(long)]
    pub instructions: Option<PathBuf>,
    /// Skip checking that every image and point cloud exists and is readable.
    #[arg(long)]
    pub no_check_files: bool,
    /// Heading category: waypoint index used (5 = 3 s).
    #[arg(long, default_value_t = 5)]
    pub category_step: usize,
    /// Heading category: below this distance (m) the sample is `wait`.
    #[arg(long, default_value_t = 1.0)]
    pub wait_distance: f64,
    /// Heading category: lateral offset (m) for `left` / `right`.
    #[arg(long, default_value_t = 2.0)]
    pub lateral: f64,
}

/// Loads, indexes and writes; returns the records.
pub fn prepare(a: &PrepareArgs) -> Result<Vec<IndexRecord>> {
    let Dataset::Nuscenes = a.dataset;
    if a.category_step > 9 {
        anyhow::bail!("--category-step must be 0..=9, got {}", a.category_step);
    }
    let instructions = a.instructions.as_ref().map(|p| Instructions::from_csv(p)).transpose()?;
    let opts = IndexOptions {
        split: a.split,
        frame: match a.frame {
            FrameArg::Ego => TrajectoryFrame::Ego,
            FrameArg::Lidar => TrajectoryFrame::Lidar,
        },
        thresholds: CategoryThresholds { step: a.category_step, wait_distance: a.wait_distance, lateral: a.lateral },
        check_files: !a.no_check_files,
        instructions,
    };
    let db = NuScenes::load(&a.dataroot, &a.version, LoadOptions { annotations: false })?;
    let n_scenes = (0..db.scene.len()).filter(|&i| a.split.contains(&db.scene.rows()[i].name)).count();
    let pb = bar(n_scenes, "scenes");
    let records = build_index(&db, &opts, &|n| pb.set_position(n as u64))?;
    pb.finish_and_clear();
    if let Some(parent) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    write_index(&a.out, &records)?;
    Ok(records)
}

/// The category counts as one line.
pub fn counts_line(records: &[IndexRecord]) -> String {
    let c = category_counts(records);
    HeadingCategory::ALL.iter().map(|k| format!("{} {}", k.name(), c[*k as usize])).collect::<Vec<_>>().join(", ")
}

/// Runs `maxv1 prepare`.
pub fn run(a: PrepareArgs) -> Result<()> {
    let t = std::time::Instant::now();
    let records = prepare(&a)?;
    let scenes = records.iter().map(|r| &r.scene).collect::<std::collections::BTreeSet<_>>().len();
    println!(
        "indexed {} samples of {} scenes ({} {}) in {:.2} s -> {}",
        records.len(),
        scenes,
        a.version,
        a.split,
        t.elapsed().as_secs_f64(),
        a.out.display()
    );
    println!("heading categories: {}", counts_line(&records));
    Ok(())
}
