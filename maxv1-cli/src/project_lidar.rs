//! `maxv1 project-lidar`: the LiDAR depth map of one sample (paper Algorithm 1).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use maxv1_fusion::depth::{DepthKind, DepthOptions};
use maxv1_fusion::io::write_depth;
use maxv1_fusion::sample::SampleSweep;

/// Arguments of `maxv1 project-lidar`.
#[derive(Debug, Args)]
pub struct ProjectArgs {
    /// Dataroot.
    #[arg(long)]
    pub dataroot: PathBuf,
    /// Version folder (found automatically when there is only one).
    #[arg(long)]
    pub version: Option<String>,
    /// Sample token.
    #[arg(long)]
    pub sample: String,
    /// Output depth map: `.npy` (float32 metres, H x W) or `.png` (16-bit, metres x 256).
    #[arg(long)]
    pub out: PathBuf,
    /// Depths are clamped to this (m).
    #[arg(long, default_value_t = 80.0)]
    pub d_max: f32,
    /// Keep points with camera z above this (m).
    #[arg(long, default_value_t = 1.0)]
    pub min_depth: f64,
    /// Store camera z (the devkit's depth) instead of the lidar-frame range (Max-V1).
    #[arg(long)]
    pub camera_z: bool,
    /// Also draw the projected points, coloured by depth, on the camera image.
    #[arg(long)]
    pub overlay: Option<PathBuf>,
}

/// Runs `maxv1 project-lidar`.
pub fn run(a: ProjectArgs) -> Result<()> {
    if a.d_max.is_nan() || a.d_max <= 0.0 {
        anyhow::bail!("--d-max must be positive, got {}", a.d_max);
    }
    let sweep = SampleSweep::load(&a.dataroot, a.version.as_deref(), &a.sample)
        .map_err(|e| anyhow::anyhow!("--sample {}: {e}", a.sample))?;
    let opts = DepthOptions {
        min_depth: a.min_depth,
        d_max: a.d_max,
        kind: if a.camera_z { DepthKind::CameraZ } else { DepthKind::LidarRange },
    };
    let map = sweep.depth(&opts);
    write_depth(&a.out, &map)?;
    println!(
        "{} of {} points in view, {} of {} pixels filled ({}x{}) -> {}",
        sweep.in_view(a.min_depth).len(),
        sweep.cloud.len(),
        map.filled(),
        map.data.len(),
        map.width,
        map.height,
        a.out.display()
    );
    if let Some(path) = &a.overlay {
        sweep
            .overlay(a.min_depth, a.d_max as f64)?
            .save(path)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("overlay: {}", path.display());
    }
    Ok(())
}
