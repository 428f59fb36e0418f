//! `maxv1 prepare`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use maxv1_data::Dataset;
use maxv1_data::dataset::{IndexSource, prepare_index};
use maxv1_data::index::{IndexOptions, IndexRecord, category_counts};
use maxv1_data::instructions::Instructions;
use maxv1_data::robotcar::RobotCarOptions;
use maxv1_data::splits::Split;
use maxv1_data::vod::{VodOptions, VodPoses};
use maxv1_data::waypoints::{CategoryRule, CategoryThresholds, HeadingCategory, TrajectoryFrame};

use crate::progress::bar;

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
    /// Dataset format: nuscenes (and anything in its format, e.g. `maxv1 synth` output), vod
    /// (View-of-Delft, KITTI-style release) or robotcar (one Oxford RobotCar traversal folder).
    #[arg(long, default_value = "nuscenes")]
    pub dataset: Dataset,
    /// Dataset root: the nuScenes dataroot (version folder, samples/, maps/), the VoD root (holds
    /// lidar/) or a RobotCar traversal folder.
    #[arg(long, alias = "root")]
    pub dataroot: PathBuf,
    /// nuScenes version folder, e.g. v1.0-trainval, v1.0-mini, v1.0-test, v1.0-synth.
    #[arg(long)]
    pub version: Option<String>,
    /// nuScenes: train, val, test, mini_train, mini_val, train_detect, train_track, all.
    /// VoD: training, testing, all.
    #[arg(long, default_value = "all")]
    pub split: String,
    /// VoD: frames per second (10).
    #[arg(long, default_value_t = 10.0)]
    pub frame_rate: f64,
    /// VoD: the poses the waypoints come from: `utm` (`UTMToCamera`, GPS/UTM as in the paper)
    /// or `odometry` (`odomToCamera`, which restarts with every recording).
    #[arg(long, default_value = "utm")]
    pub vod_poses: VodPoses,
    /// RobotCar: keep images at least this many seconds apart (0 keeps all).
    #[arg(long, default_value_t = 0.5)]
    pub interval: f64,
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
    /// Heading category: lateral offset (m) for `left` / `right` (position rule).
    #[arg(long, default_value_t = 2.0)]
    pub lateral: f64,
    /// Heading category rule for moving samples: `position` (the lateral offset at the category
    /// step, UniAD's command rule) or `heading` (the yaw change by then, the paper's "heading
    /// direction").
    #[arg(long, default_value = "position")]
    pub category_rule: CategoryRule,
    /// Heading category: yaw change (degrees) for `left` / `right` (heading rule).
    #[arg(long, default_value_t = 10.0)]
    pub heading_deg: f64,
}

impl PrepareArgs {
    /// What to index, from the flags.
    pub fn source(&self) -> Result<IndexSource> {
        let thresholds = CategoryThresholds {
            step: self.category_step,
            wait_distance: self.wait_distance,
            lateral: self.lateral,
            rule: self.category_rule,
            heading_deg: self.heading_deg,
        };
        let check_files = !self.no_check_files;
        if self.dataset != Dataset::Nuscenes
            && (self.version.is_some() || self.instructions.is_some() || !matches!(self.frame, FrameArg::Ego))
        {
            anyhow::bail!("--version, --instructions and --frame are nuScenes options");
        }
        Ok(match self.dataset {
            Dataset::Vod => IndexSource::Vod(VodOptions {
                split: self.split.parse().map_err(anyhow::Error::msg)?,
                frame_rate: self.frame_rate,
                thresholds,
                check_files,
                poses: self.vod_poses,
                ..VodOptions::default()
            }),
            Dataset::Robotcar => {
                IndexSource::RobotCar(RobotCarOptions { interval_s: self.interval, thresholds, check_files })
            }
            Dataset::Nuscenes => IndexSource::NuScenes {
                version: self.version.clone().context("--version is required for nuScenes (e.g. v1.0-trainval)")?,
                options: IndexOptions {
                    split: self.split.parse::<Split>().map_err(anyhow::Error::msg)?,
                    frame: match self.frame {
                        FrameArg::Ego => TrajectoryFrame::Ego,
                        FrameArg::Lidar => TrajectoryFrame::Lidar,
                    },
                    thresholds,
                    check_files,
                    instructions: self.instructions.as_ref().map(|p| Instructions::from_csv(p)).transpose()?,
                },
            },
        })
    }
}

/// Loads, indexes and writes with a progress bar; returns the records.
pub fn prepare(a: &PrepareArgs) -> Result<Vec<IndexRecord>> {
    let source = a.source()?;
    let pb = bar(0, "scenes");
    let records = prepare_index(&a.dataroot, &source, &a.out, &|done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    })?;
    pb.finish_and_clear();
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
        "indexed {} samples of {} scenes ({} {} {}) in {:.2} s -> {}",
        records.len(),
        scenes,
        a.dataset,
        a.version.as_deref().unwrap_or(""),
        a.split,
        t.elapsed().as_secs_f64(),
        a.out.display()
    );
    println!("heading categories: {}", counts_line(&records));
    Ok(())
}
