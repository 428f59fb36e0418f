//! Which samples of an index get a picture and which camera each is drawn through: nuScenes
//! through its calibration (with the agent boxes), View-of-Delft through its P2 matrix and a
//! camera height estimated from the frame's LiDAR, RobotCar through the centre camera's model
//! and a camera height the user gives ([`crate::viz`] draws each one).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use maxv1_data::Dataset;
use maxv1_data::index::IndexRecord;
use maxv1_data::nuscenes::{KeyframeSample, LoadOptions, NuScenes, resolve_version};
use maxv1_data::pointcloud::{PointLayout, read_points};
use maxv1_data::{robotcar, vod};

use crate::collision::{AgentIndex, Rect};
use crate::error::{EvalError, Result};
use crate::l2::{Prediction, step_errors};
use crate::predictions::PredictionRecord;
use crate::viz::{CameraModel, SampleView, file_stem, render_sample};

/// Where the camera of a zero-shot picture sits (nuScenes pictures use the calibration).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rig {
    /// Camera height above the road (m). VoD's is estimated from each frame's LiDAR when
    /// `None`; RobotCar publishes none, so its pictures need it.
    pub camera_height: Option<f64>,
    /// How far the camera sits ahead of the waypoints' origin (m): 0 for VoD, whose waypoints
    /// are the camera's own path; for RobotCar, how far the INS sits behind the camera
    /// (robotcar-dataset-sdk `extrinsics/ins.txt`).
    pub camera_ahead: f64,
}

/// Checks, before any work, that the pictures of `index` can be drawn with `rig`: one dataset,
/// and the camera placement RobotCar needs, inside what a car's camera can be.
pub fn check(index: &[IndexRecord], rig: &Rig) -> Result<()> {
    let Some(first) = index.first() else { return Ok(()) };
    if let Some(other) = index.iter().find(|r| r.dataset != first.dataset) {
        return Err(EvalError::MixedDatasets { first: first.dataset, other: other.dataset });
    }
    if let Some(h) = rig.camera_height
        && !(h.is_finite() && (0.1..=10.0).contains(&h))
    {
        return Err(EvalError::RigOutOfRange { option: "camera_height", value: h, bound: "0.1..=10 m" });
    }
    if !rig.camera_ahead.is_finite() || rig.camera_ahead.abs() > 10.0 {
        return Err(EvalError::RigOutOfRange { option: "camera_ahead", value: rig.camera_ahead, bound: "-10..=10 m" });
    }
    if first.dataset == Dataset::Robotcar && rig.camera_height.is_none() {
        return Err(EvalError::CameraHeightNeeded { dataset: Dataset::Robotcar });
    }
    Ok(())
}

/// What gives each picture its camera (and, for nuScenes, the agent boxes).
enum Cameras {
    NuScenes { db: Box<NuScenes>, agents: AgentIndex, resolved: HashMap<String, KeyframeSample> },
    Vod { height: Option<f64> },
    RobotCar { height: f64 },
}

impl Cameras {
    fn new(
        dataset: Dataset,
        dataroot: &Path,
        version: Option<&str>,
        wanted: &[&IndexRecord],
        rig: &Rig,
    ) -> Result<Self> {
        Ok(match dataset {
            Dataset::Nuscenes => {
                let version = resolve_version(dataroot, version)?;
                let db = NuScenes::load(dataroot, &version, LoadOptions { annotations: true })?;
                let agents = AgentIndex::new(&db)?;
                let scenes: std::collections::HashSet<&str> = wanted.iter().map(|r| r.scene.as_str()).collect();
                let resolved = db.keyframe_samples(|name| scenes.contains(name))?;
                Cameras::NuScenes { db: Box::new(db), agents, resolved }
            }
            Dataset::Vod => Cameras::Vod { height: rig.camera_height },
            // `check` has made sure of the height.
            Dataset::Robotcar => Cameras::RobotCar { height: rig.camera_height.unwrap_or_default() },
        })
    }

    /// The camera of record `r` and the agent boxes around it.
    fn of(&self, r: &IndexRecord, dataroot: &Path, ahead: f64, width: u32) -> Result<(CameraModel, Vec<Rect>)> {
        let no_camera = |reason: String| EvalError::NoCamera { token: r.sample_token.clone(), reason };
        match self {
            Cameras::NuScenes { db, agents, resolved } => {
                let s = resolved.get(&r.sample_token).ok_or_else(|| no_camera("not in the tables".into()))?;
                let camera = CameraModel::from_sample(s).ok_or_else(|| no_camera("no camera matrix".into()))?;
                let row = db.sample.index_of(&s.token).ok_or_else(|| no_camera("not in sample.json".into()))?;
                Ok((camera, agents.boxes(db, row, &s.lidar_top.global_from_ego.inverse())))
            }
            Cameras::Vod { height } => {
                let calib_path = vod::calib_of(&r.image)
                    .map(|p| dataroot.join(p))
                    .ok_or_else(|| no_camera(format!("image path '{}' is not <part>/image_2/<frame>.jpg", r.image)))?;
                let calib = vod::read_kitti_calib(&calib_path)?;
                let height = match height {
                    Some(h) => *h,
                    None => {
                        let lidar = dataroot.join(&r.lidar);
                        let cloud = read_points(&lidar, PointLayout::Kitti)?;
                        vod::camera_height(&cloud, &calib)
                            .ok_or_else(|| EvalError::NoRoadPoints { token: r.sample_token.clone(), lidar })?
                    }
                };
                Ok((CameraModel::level(calib.camera_matrix(), height, ahead), Vec::new()))
            }
            Cameras::RobotCar { height } => {
                let ([w, h], _) = robotcar::CENTRE_CAMERA;
                if width != w {
                    return Err(no_camera(format!(
                        "image {} is {width} px wide; the centre camera's model is for its {w}x{h} frames",
                        dataroot.join(&r.image).display()
                    )));
                }
                let k = robotcar::centre_camera_matrix(&robotcar::Crop::default());
                Ok((CameraModel::level(k, *height, ahead), Vec::new()))
            }
        }
    }
}

/// `n` records evenly spaced over `index`.
pub fn evenly_spaced(index: &[IndexRecord], n: usize) -> Vec<&IndexRecord> {
    let n = n.min(index.len());
    (0..n).map(|i| &index[i * index.len() / n]).collect()
}

/// What to draw: the index (one dataset), the predictions, the rig of a zero-shot set.
#[derive(Debug, Clone, Copy)]
pub struct Pictures<'a> {
    /// Dataroot of the images (and, for nuScenes, the tables).
    pub dataroot: &'a Path,
    /// nuScenes version folder (found when there is only one).
    pub version: Option<&'a str>,
    /// The ground truth.
    pub index: &'a [IndexRecord],
    /// Predictions by sample token (none: the ground truth alone).
    pub preds: Option<&'a [PredictionRecord]>,
    /// Camera placement of VoD and RobotCar.
    pub rig: Rig,
}

/// The waypoints a prediction record draws: none when it failed; a text answer that stops early
/// ends at its last waypoint.
fn drawn(p: &PredictionRecord) -> Option<Prediction> {
    let last = p.waypoints.len().checked_sub(1).filter(|_| !p.failed)?;
    Some(Prediction { points: std::array::from_fn(|k| p.waypoints[k.min(last)]) })
}

/// Draws `n` evenly spaced samples into `out` (created); returns the files written.
pub fn draw(p: &Pictures, out: &Path, n: usize) -> Result<Vec<PathBuf>> {
    check(p.index, &p.rig)?;
    let wanted = evenly_spaced(p.index, n);
    let Some(first) = wanted.first() else { return Ok(Vec::new()) };
    let cameras = Cameras::new(first.dataset, p.dataroot, p.version, &wanted, &p.rig)?;
    let by_token: HashMap<&str, &PredictionRecord> =
        p.preds.unwrap_or_default().iter().map(|p| (p.sample_token.as_str(), p)).collect();
    std::fs::create_dir_all(out).map_err(|e| EvalError::io(out, e))?;
    let mut written = Vec::new();
    for (i, r) in wanted.iter().enumerate() {
        let image = r.load_image(p.dataroot)?;
        let (camera, agents) = cameras.of(r, p.dataroot, p.rig.camera_ahead, image.width())?;
        let pred = by_token.get(r.sample_token.as_str()).and_then(|p| drawn(p));
        let gt = r.trajectory();
        let mut title = format!("{} {}", r.scene, r.sample_token.chars().take(8).collect::<String>());
        if let Some(p) = &pred
            && gt.valid[5]
        {
            title.push_str(&format!("  L2@3s {:.2} m", step_errors(p, &gt)[5]));
        }
        let view = SampleView { image, camera, gt, pred, agents, title };
        let file = out.join(format!("{i:03}_{}.png", file_stem(&r.sample_token)));
        render_sample(&view).save(&file).map_err(|source| EvalError::Image { path: file.clone(), source })?;
        written.push(file);
    }
    Ok(written)
}
