//! `maxv1 viz`: trajectory pictures, for nuScenes (its calibration) and the zero-shot sets
//! (View-of-Delft and Oxford RobotCar, their own intrinsics).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use maxv1_data::index::read_index;
use maxv1_eval::pictures::{Pictures, Rig, draw};
use maxv1_eval::predictions::read_predictions;

/// Arguments of `maxv1 viz`.
#[derive(Debug, Args)]
pub struct VizArgs {
    /// Ground truth index (nuScenes, View-of-Delft or RobotCar).
    #[arg(long)]
    pub index: PathBuf,
    /// Predictions (omit to draw the ground truth only).
    #[arg(long)]
    pub pred: Option<PathBuf>,
    /// Dataroot of the images (and, for nuScenes, the tables).
    #[arg(long)]
    pub dataroot: PathBuf,
    /// nuScenes version folder (found automatically when there is only one).
    #[arg(long)]
    pub version: Option<String>,
    /// Output folder for the PNGs.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of samples, evenly spaced over the index.
    #[arg(long, default_value_t = 8)]
    pub samples: usize,
    #[command(flatten)]
    pub rig: RigArgs,
}

/// Where the camera of a zero-shot picture sits (nuScenes pictures use the calibration).
#[derive(Debug, Clone, Default, Args)]
pub struct RigArgs {
    /// Camera height above the road (m) for VoD and RobotCar pictures. VoD's is estimated from
    /// each frame's LiDAR when omitted; RobotCar publishes none, so its pictures need it.
    #[arg(long)]
    pub camera_height: Option<f64>,
    /// How far the camera sits ahead of the waypoints' origin (m): 0 for VoD, whose waypoints
    /// are the camera's own path; for RobotCar, how far the INS sits behind the camera
    /// (robotcar-dataset-sdk `extrinsics/ins.txt`).
    #[arg(long, default_value_t = 0.0)]
    pub camera_ahead: f64,
}

impl RigArgs {
    /// The rig the flags describe.
    pub fn rig(&self) -> Rig {
        Rig { camera_height: self.camera_height, camera_ahead: self.camera_ahead }
    }
}

/// Runs `maxv1 viz`.
pub fn run(a: VizArgs) -> Result<()> {
    let index = read_index(&a.index)?;
    let preds = a.pred.as_deref().map(read_predictions).transpose()?;
    let pictures = Pictures {
        dataroot: &a.dataroot,
        version: a.version.as_deref(),
        index: &index,
        preds: preds.as_deref(),
        rig: a.rig.rig(),
    };
    let files = draw(&pictures, &a.out, a.samples)?;
    println!("wrote {} pictures to {}", files.len(), a.out.display());
    Ok(())
}
