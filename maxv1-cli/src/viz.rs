//! `maxv1 viz`: trajectory pictures, for nuScenes (its calibration) and the zero-shot sets
//! (View-of-Delft and Oxford RobotCar, their own intrinsics).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use maxv1_data::index::{IndexRecord, read_index};
use maxv1_data::nuscenes::{KeyframeSample, LoadOptions, NuScenes};
use maxv1_data::pointcloud::{PointLayout, read_points};
use maxv1_data::vod;
use maxv1_eval::collision::{AgentIndex, Rect};
use maxv1_eval::l2::{Prediction, step_errors};
use maxv1_eval::predictions::{PredictionRecord, read_predictions};
use maxv1_eval::viz::{CameraModel, SampleView, render_sample};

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

/// What gives each picture its camera (and, for nuScenes, the agent boxes).
enum Cameras {
    NuScenes { db: Box<NuScenes>, agents: AgentIndex, resolved: HashMap<String, KeyframeSample> },
    Vod { height: Option<f64> },
    RobotCar { height: f64 },
}

/// Checks, before any work, that the pictures of `index` can be drawn with `rig`: one dataset,
/// one this draws, and the camera placement RobotCar needs.
pub fn check(index: &[IndexRecord], rig: &RigArgs) -> Result<()> {
    let Some(first) = index.first() else { return Ok(()) };
    if let Some(other) = index.iter().find(|r| r.dataset != first.dataset) {
        bail!("the index mixes datasets ('{}' and '{}'): draw one at a time", first.dataset, other.dataset);
    }
    if let Some(h) = rig.camera_height
        && !(h.is_finite() && (0.1..=10.0).contains(&h))
    {
        bail!("--camera-height {h} is outside 0.1..=10 m");
    }
    if !rig.camera_ahead.is_finite() || rig.camera_ahead.abs() > 10.0 {
        bail!("--camera-ahead {} is outside -10..=10 m", rig.camera_ahead);
    }
    match first.dataset.as_str() {
        "nuscenes" | "vod" => Ok(()),
        "robotcar" if rig.camera_height.is_none() => bail!(
            "RobotCar publishes no camera height above the road: give --camera-height (metres) to draw its pictures"
        ),
        "robotcar" => Ok(()),
        other => bail!("no pictures for dataset '{other}' (nuscenes, vod or robotcar)"),
    }
}

impl Cameras {
    fn new(
        dataset: &str,
        dataroot: &Path,
        version: Option<&str>,
        wanted: &[&IndexRecord],
        rig: &RigArgs,
    ) -> Result<Self> {
        Ok(match dataset {
            "nuscenes" => {
                let version = crate::metrics::resolve_version(dataroot, version)?;
                let db = NuScenes::load(dataroot, &version, LoadOptions { annotations: true })?;
                let agents = AgentIndex::new(&db)?;
                let keyframes = db.keyframe_lookup()?;
                let scenes: std::collections::HashSet<&str> = wanted.iter().map(|r| r.scene.as_str()).collect();
                let mut resolved = HashMap::new();
                for si in 0..db.scene.len() {
                    if scenes.contains(db.scene.rows()[si].name.as_str()) {
                        for s in db.scene_samples(si, &keyframes)?.samples {
                            resolved.insert(s.token.to_string(), s);
                        }
                    }
                }
                Cameras::NuScenes { db: Box::new(db), agents, resolved }
            }
            "vod" => Cameras::Vod { height: rig.camera_height },
            // `check` has made sure of the height.
            _ => Cameras::RobotCar { height: rig.camera_height.unwrap_or_default() },
        })
    }

    /// The camera of record `r` and the agent boxes around it.
    fn of(&self, r: &IndexRecord, dataroot: &Path, ahead: f64, width: u32) -> Result<(CameraModel, Vec<Rect>)> {
        match self {
            Cameras::NuScenes { db, agents, resolved } => {
                let s = resolved
                    .get(&r.sample_token)
                    .with_context(|| format!("sample {} of the index is not in the tables", r.sample_token))?;
                let camera = CameraModel::from_sample(s)
                    .with_context(|| format!("sample {} has no camera matrix", r.sample_token))?;
                let row = db.sample.index_of(&s.token).context("resolved sample is in the table")?;
                Ok((camera, agents.boxes(db, row, &s.lidar_top.global_from_ego.inverse())))
            }
            Cameras::Vod { height } => {
                let calib_path = vod::calib_of(&r.image).map(|p| dataroot.join(p)).with_context(|| {
                    format!("VoD frame {}: image path '{}' is not <part>/image_2/<frame>.jpg", r.sample_token, r.image)
                })?;
                let calib = vod::read_kitti_calib(&calib_path)?;
                let height = match height {
                    Some(h) => *h,
                    None => {
                        let lidar = dataroot.join(&r.lidar);
                        let cloud = read_points(&lidar, PointLayout::Kitti)?;
                        vod::camera_height(&cloud, &calib).with_context(|| {
                            format!(
                                "VoD frame {}: {} has too few road points 4-25 m ahead to place the camera; give --camera-height",
                                r.sample_token,
                                lidar.display()
                            )
                        })?
                    }
                };
                Ok((CameraModel::level(calib.camera_matrix(), height, ahead), Vec::new()))
            }
            Cameras::RobotCar { height } => {
                let ([w, h], _) = maxv1_data::robotcar::CENTRE_CAMERA;
                if width != w {
                    bail!(
                        "RobotCar image {} is {width} px wide; the centre camera's model is for its {w}x{h} frames",
                        dataroot.join(&r.image).display()
                    );
                }
                let k = maxv1_data::robotcar::centre_camera_matrix(&maxv1_data::robotcar::Crop::default());
                Ok((CameraModel::level(k, *height, ahead), Vec::new()))
            }
        }
    }
}

/// `n` records evenly spaced over `index`.
fn evenly_spaced(index: &[IndexRecord], n: usize) -> Vec<&IndexRecord> {
    let n = n.min(index.len());
    (0..n).map(|i| &index[i * index.len() / n]).collect()
}

/// Draws `n` evenly spaced samples of `index`; returns the files written.
pub fn draw(
    dataroot: &Path,
    version: Option<&str>,
    index: &[IndexRecord],
    preds: Option<&[PredictionRecord]>,
    rig: &RigArgs,
    out: &Path,
    n: usize,
) -> Result<Vec<PathBuf>> {
    check(index, rig)?;
    let wanted = evenly_spaced(index, n);
    let Some(first) = wanted.first() else { return Ok(Vec::new()) };
    let cameras = Cameras::new(&first.dataset, dataroot, version, &wanted, rig)?;
    let by_token: HashMap<&str, &PredictionRecord> =
        preds.unwrap_or_default().iter().map(|p| (p.sample_token.as_str(), p)).collect();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    for (i, r) in wanted.iter().enumerate() {
        let image = r.load_image(dataroot)?;
        let (camera, agents) = cameras.of(r, dataroot, rig.camera_ahead, image.width())?;
        let pred = by_token
            .get(r.sample_token.as_str())
            .filter(|p| !p.failed && !p.waypoints.is_empty())
            // A text answer that stops early ends at its last waypoint.
            .map(|p| Prediction { points: std::array::from_fn(|k| p.waypoints[k.min(p.waypoints.len() - 1)]) });
        let gt = r.trajectory();
        let mut title = format!("{} {}", r.scene, r.sample_token.chars().take(8).collect::<String>());
        if let Some(p) = &pred
            && gt.valid[5]
        {
            title.push_str(&format!("  L2@3s {:.2} m", step_errors(p, &gt)[5]));
        }
        let view = SampleView { image, camera, gt, pred, agents, title };
        let file = out.join(format!("{i:03}_{}.png", maxv1_eval::viz::file_stem(&r.sample_token)));
        render_sample(&view).save(&file).with_context(|| format!("writing {}", file.display()))?;
        written.push(file);
    }
    Ok(written)
}

/// Runs `maxv1 viz`.
pub fn run(a: VizArgs) -> Result<()> {
    let index = read_index(&a.index)?;
    let preds = a.pred.as_deref().map(read_predictions).transpose()?;
    let files = draw(&a.dataroot, a.version.as_deref(), &index, preds.as_deref(), &a.rig, &a.out, a.samples)?;
    println!("wrote {} pictures to {}", files.len(), a.out.display());
    Ok(())
}
