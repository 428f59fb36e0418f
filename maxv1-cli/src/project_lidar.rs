//! `maxv1 project-lidar`: the LiDAR depth map of one sample (paper Algorithm 1).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use maxv1_data::nuscenes::{LoadOptions, NuScenes};
use maxv1_data::pointcloud::{PointLayout, read_points};
use maxv1_data::token::Token;
use maxv1_fusion::camera::LidarToCamera;
use maxv1_fusion::depth::{DepthKind, DepthOptions, depth_map, project_points};
use maxv1_fusion::io::{overlay, write_depth};

use crate::metrics::resolve_version;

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
    let version = resolve_version(&a.dataroot, a.version.as_deref())?;
    let db = NuScenes::load(&a.dataroot, &version, LoadOptions { annotations: false })?;
    let token = Token::new(&a.sample);
    let sample = db.sample.get(&token, || "--sample".into())?;
    let scene_row = db.scene.index_of(&sample.scene_token).with_context(|| {
        format!("sample {} refers to scene '{}', which is not in scene.json", a.sample, sample.scene_token)
    })?;
    let keyframes = db.keyframe_lookup()?;
    let scene = db.scene_samples(scene_row, &keyframes)?;
    let s = scene.samples.iter().find(|s| s.token == token).context("the sample is in its scene's chain")?;
    let cam = LidarToCamera::from_sample(s)?;
    let cloud = read_points(&a.dataroot.join(&s.lidar_top.filename), PointLayout::NuScenes)?;
    let opts = DepthOptions {
        min_depth: a.min_depth,
        d_max: a.d_max,
        kind: if a.camera_z { DepthKind::CameraZ } else { DepthKind::LidarRange },
    };
    let map = depth_map(&cloud, &cam, &opts);
    write_depth(&a.out, &map)?;
    println!(
        "{} of {} points in view, {} of {} pixels filled ({}x{}) -> {}",
        project_points(&cloud, &cam, a.min_depth).len(),
        cloud.len(),
        map.filled(),
        map.data.len(),
        map.width,
        map.height,
        a.out.display()
    );
    if let Some(path) = &a.overlay {
        let img_path = a.dataroot.join(&s.cam_front.filename);
        let img = image::open(&img_path).with_context(|| format!("reading {}", img_path.display()))?.to_rgb8();
        if img.dimensions() != (cam.width, cam.height) {
            anyhow::bail!(
                "{} is {}x{} but sample_data says {}x{}",
                img_path.display(),
                img.width(),
                img.height(),
                cam.width,
                cam.height
            );
        }
        let points = project_points(&cloud, &cam, a.min_depth);
        overlay(&img, &points, a.d_max as f64).save(path).with_context(|| format!("writing {}", path.display()))?;
        println!("overlay: {}", path.display());
    }
    Ok(())
}
