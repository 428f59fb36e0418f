//! View-of-Delft (VoD) in its KITTI-style release (vod-devkit
//! `vod/frame/transformations.py`).
//!
//! Layout: `lidar/{training,testing}/{image_2/<frame>.jpg, velodyne/<frame>.bin, calib/<frame>.txt,
//! pose/<frame>.json}` with 5-digit frame numbers. `pose/<frame>.json` holds three JSON objects,
//! one per line (`odomToCamera`, `mapToCamera`, `UTMToCamera`, each 16 row-major values); the
//! devkit uses them as camera -> world transforms, so the camera at frame k seen from frame t0
//! is `T_world_cam(t0)^-1 * T_world_cam(tk)`. The world is UTM by default, as the paper
//! converts GPS/UTM poses into ego-centric waypoints ([`VodPoses::Utm`]); the odometry
//! ([`VodPoses::Odometry`]) is the alternative: it drifts and restarts with every recording.
//!
//! Frames are 10 Hz (the lidar leads; there are no per-frame timestamps in this release), so the
//! waypoint 0.5 s ahead is 5 frames ahead. A sequence is a run of consecutive frame numbers whose
//! pose moves by less than [`VodOptions::max_step`] per frame: a gap in the numbering or a jump
//! of the pose (between recordings; with odometry, also at each of its restarts) ends it. Waypoints are the
//! camera's future positions in the current camera frame, turned from camera axes (x right, y
//! down, z forward) into x forward, y left.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3x4, Matrix4};

use crate::error::{DataError, Result};
use crate::index::IndexRecord;
use crate::waypoints::{CategoryThresholds, NUM_WAYPOINTS, Trajectory, TrajectoryFrame, category_of};

/// Which part of the release.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VodSplit {
    /// `lidar/training`.
    Training,
    /// `lidar/testing`.
    Testing,
    /// Both (Max-V1 evaluates zero-shot on the whole dataset).
    All,
}

impl std::str::FromStr for VodSplit {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "training" => Ok(VodSplit::Training),
            "testing" => Ok(VodSplit::Testing),
            "all" => Ok(VodSplit::All),
            _ => Err(format!("unknown VoD split '{s}' (expected training, testing or all)")),
        }
    }
}

/// Which of a frame's poses the waypoints come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VodPoses {
    /// `UTMToCamera`: the GPS/UTM pose, as the paper uses.
    #[default]
    Utm,
    /// `odomToCamera`: the vehicle odometry.
    Odometry,
}

impl VodPoses {
    /// The key in `pose/<frame>.json`.
    pub fn key(self) -> &'static str {
        match self {
            VodPoses::Utm => "UTMToCamera",
            VodPoses::Odometry => "odomToCamera",
        }
    }
}

impl std::str::FromStr for VodPoses {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "utm" => Ok(VodPoses::Utm),
            "odometry" => Ok(VodPoses::Odometry),
            _ => Err(format!("unknown VoD poses '{s}' (expected utm or odometry)")),
        }
    }
}

/// Options of the VoD index.
#[derive(Debug, Clone)]
pub struct VodOptions {
    /// Part of the release.
    pub split: VodSplit,
    /// Frames per second (10 in VoD): frames per waypoint = rate x 0.5 s.
    pub frame_rate: f64,
    /// Largest plausible camera motion between consecutive frames (m); more ends a sequence.
    pub max_step: f64,
    /// Category thresholds.
    pub thresholds: CategoryThresholds,
    /// Check that every image and point cloud exists (and the cloud's length).
    pub check_files: bool,
    /// The poses the waypoints come from.
    pub poses: VodPoses,
}

impl Default for VodOptions {
    fn default() -> Self {
        VodOptions {
            split: VodSplit::All,
            frame_rate: 10.0,
            max_step: 5.0,
            thresholds: CategoryThresholds::default(),
            check_files: true,
            poses: VodPoses::Utm,
        }
    }
}

/// KITTI calibration of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiCalib {
    /// `P2`: the 3x4 projection of the colour camera.
    pub p2: Matrix3x4<f64>,
    /// `Tr_velo_to_cam` as a 4x4 `cam_from_lidar`.
    pub cam_from_lidar: Matrix4<f64>,
}

impl KittiCalib {
    /// The colour camera's matrix: `P2 = K [I | t]` for the rectified camera 2, so `K` is its
    /// first three columns.
    pub fn camera_matrix(&self) -> nalgebra::Matrix3<f64> {
        self.p2.fixed_view::<3, 3>(0, 0).into_owned()
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> DataError {
    DataError::BadFile { path: path.to_path_buf(), reason: reason.into() }
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))
}

/// Reads a KITTI `calib/<frame>.txt` (keys `P2:` and `Tr_velo_to_cam:`, 12 values each).
pub fn read_kitti_calib(path: &Path) -> Result<KittiCalib> {
    let text = read_text(path)?;
    let mut rows: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let Some((key, values)) = line.split_once(':') else { continue };
        let v: std::result::Result<Vec<f64>, _> = values.split_whitespace().map(str::parse).collect();
        let v = v.map_err(|_| bad(path, format!("line {}: '{key}' has a non-numeric value", i + 1)))?;
        rows.insert(key.trim(), v);
    }
    let get = |key: &str| -> Result<Matrix3x4<f64>> {
        let v = rows.get(key).ok_or_else(|| bad(path, format!("no '{key}:' line")))?;
        if v.len() != 12 {
            return Err(bad(path, format!("'{key}' has {} values, expected 12", v.len())));
        }
        Ok(Matrix3x4::from_row_slice(v))
    };
    let tr = get("Tr_velo_to_cam")?;
    let mut cam_from_lidar = Matrix4::identity();
    cam_from_lidar.fixed_view_mut::<3, 4>(0, 0).copy_from(&tr);
    Ok(KittiCalib { p2: get("P2")?, cam_from_lidar })
}

/// `calib/<frame>.txt` of an indexed VoD frame, from its image path
/// (`<part>/image_2/<frame>.jpg` -> `<part>/calib/<frame>.txt`), relative to the root.
pub fn calib_of(image: &str) -> Option<PathBuf> {
    let p = Path::new(image);
    let part = p.parent()?.parent()?;
    Some(part.join("calib").join(format!("{}.txt", p.file_stem()?.to_str()?)))
}

/// Points that [`camera_height`] needs, at least.
pub const MIN_GROUND_POINTS: usize = 30;

/// The colour camera's height above the road in one frame, from that frame's LiDAR sweep (VoD
/// publishes none). The points 4-25 m ahead of the camera and within 2 m of its axis, moved into
/// the camera frame (x right, y down, z forward), are mostly road; the road is the lowest surface
/// there (vehicles and kerbs stand above it), so the height is the 80th percentile of their `y`.
/// `None` with fewer than [`MIN_GROUND_POINTS`] such points or a height outside 0.3-4 m (a frame
/// that sees no road ahead).
pub fn camera_height(cloud: &crate::pointcloud::PointCloud, calib: &KittiCalib) -> Option<f64> {
    let mut below: Vec<f64> = (0..cloud.len())
        .filter_map(|i| {
            let p = cloud.point(i);
            let c = calib.cam_from_lidar * nalgebra::Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
            ((4.0..=25.0).contains(&c.z) && c.x.abs() <= 2.0 && c.y.is_finite()).then_some(c.y)
        })
        .collect();
    if below.len() < MIN_GROUND_POINTS {
        return None;
    }
    below.sort_by(f64::total_cmp);
    let h = below[(below.len() - 1) * 4 / 5];
    (0.3..=4.0).contains(&h).then_some(h)
}

/// Reads `pose/<frame>.json` and returns the `poses` matrix (camera -> world, as the devkit
/// uses it).
pub fn read_vod_pose(path: &Path, poses: VodPoses) -> Result<Matrix4<f64>> {
    let key = poses.key();
    let text = read_text(path)?;
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| DataError::MalformedJson {
            path: path.to_path_buf(),
            line: i + 1,
            column: e.column(),
            message: e.to_string(),
        })?;
        if let Some(m) = v.get(key) {
            let vals: Vec<f64> =
                serde_json::from_value(m.clone()).map_err(|e| bad(path, format!("line {}: {key}: {e}", i + 1)))?;
            if vals.len() != 16 || vals.iter().any(|x| !x.is_finite()) {
                return Err(bad(path, format!("line {}: {key} must be 16 finite numbers, got {}", i + 1, vals.len())));
            }
            return Ok(Matrix4::from_row_slice(&vals));
        }
    }
    Err(DataError::MissingPose { path: path.to_path_buf(), poses })
}

struct Frame {
    number: u32,
    dir: PathBuf,
    rel_dir: String,
    id: String,
    /// Camera -> world (UTM or odometry).
    world_from_cam: Matrix4<f64>,
}

fn split_dirs(split: VodSplit) -> &'static [&'static str] {
    match split {
        VodSplit::Training => &["training"],
        VodSplit::Testing => &["testing"],
        VodSplit::All => &["training", "testing"],
    }
}

/// The frames of the chosen split, sorted by number (a frame is a file in `pose/`).
fn frames(root: &Path, split: VodSplit, poses: VodPoses) -> Result<Vec<Frame>> {
    let mut out = Vec::new();
    for part in split_dirs(split) {
        let dir = root.join("lidar").join(part);
        let pose_dir = dir.join("pose");
        if !pose_dir.is_dir() {
            // With `all`, a release may hold only one of the two parts.
            if split == VodSplit::All {
                continue;
            }
            return Err(DataError::MissingFile { path: pose_dir, table: "vod", token: part.to_string() });
        }
        let entries = std::fs::read_dir(&pose_dir).map_err(|e| DataError::io(&pose_dir, e))?;
        for e in entries {
            let e = e.map_err(|e| DataError::io(&pose_dir, e))?;
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(id) = name.strip_suffix(".json") else { continue };
            let number: u32 = id.parse().map_err(|_| bad(&e.path(), "pose file name is not a frame number"))?;
            out.push(Frame {
                number,
                dir: dir.clone(),
                rel_dir: format!("lidar/{part}"),
                id: id.to_string(),
                world_from_cam: read_vod_pose(&e.path(), poses)?,
            });
        }
    }
    if out.is_empty() {
        return Err(DataError::MissingFile { path: root.join("lidar"), table: "vod", token: "pose/*.json".into() });
    }
    out.sort_by_key(|f| f.number);
    if let Some(w) = out.windows(2).find(|w| w[0].number == w[1].number) {
        return Err(bad(&w[1].dir, format!("frame {} appears in both training and testing", w[1].id)));
    }
    Ok(out)
}

/// The VoD index: one record per frame with a pose, sequences split at gaps.
pub fn vod_index(root: &Path, opts: &VodOptions) -> Result<Vec<IndexRecord>> {
    let rate = opts.frame_rate;
    if !(rate.is_finite() && rate > 0.0 && rate <= 1000.0) || (rate * 0.5).fract().abs() > 1e-9 {
        return Err(DataError::OutOfRange {
            option: "frame_rate",
            value: opts.frame_rate.to_string(),
            expected: "a multiple of 2 in 2..=1000 (waypoints are 0.5 s apart)".into(),
        });
    }
    let step = (opts.frame_rate * 0.5).round() as usize;
    let frames = frames(root, opts.split, opts.poses)?;
    // Sequence boundaries.
    let mut seq_start = vec![0usize; frames.len()];
    for i in 1..frames.len() {
        let (a, b) = (&frames[i - 1], &frames[i]);
        let moved = (a.world_from_cam.fixed_view::<3, 1>(0, 3) - b.world_from_cam.fixed_view::<3, 1>(0, 3)).norm();
        seq_start[i] = if b.number == a.number + 1 && moved <= opts.max_step { seq_start[i - 1] } else { i };
    }
    let mut out = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let image = format!("{}/image_2/{}.jpg", f.rel_dir, f.id);
        let lidar = format!("{}/velodyne/{}.bin", f.rel_dir, f.id);
        if opts.check_files {
            for rel in [&image, &lidar] {
                let p = root.join(rel);
                if !p.is_file() {
                    return Err(DataError::MissingFile { path: p, table: "vod", token: f.id.clone() });
                }
            }
            crate::pointcloud::check_len(&root.join(&lidar), crate::pointcloud::PointLayout::Kitti)?;
        }
        let inv = f
            .world_from_cam
            .try_inverse()
            .ok_or_else(|| bad(&f.dir.join("pose"), format!("frame {}: {} is singular", f.id, opts.poses.key())))?;
        let mut t = Trajectory { points: [[0.0; 2]; NUM_WAYPOINTS], valid: [false; NUM_WAYPOINTS] };
        let mut yaw = [0.0; NUM_WAYPOINTS];
        for (k, turned) in yaw.iter_mut().enumerate() {
            let j = i + step * (k + 1);
            if j >= frames.len() || seq_start[j] != seq_start[i] {
                break;
            }
            let rel = inv * frames[j].world_from_cam;
            let (x_right, z_fwd) = (rel[(0, 3)], rel[(2, 3)]);
            t.points[k] = [z_fwd, -x_right];
            t.valid[k] = true;
            // The future camera's forward axis (its z) in the current camera frame, turned into
            // the ego frame's x forward, y left.
            *turned = (-rel[(0, 2)]).atan2(rel[(2, 2)]);
        }
        out.push(IndexRecord {
            dataset: crate::Dataset::Vod,
            sample_token: f.id.clone(),
            scene: format!("vod-{:05}", frames[seq_start[i]].number),
            timestamp: (f.number as f64 / opts.frame_rate * 1e6).round() as i64,
            image,
            lidar,
            waypoints: t.points,
            valid: t.valid,
            category: category_of(&t, &yaw, &opts.thresholds),
            description: String::new(),
            instruction: String::new(),
            frame: TrajectoryFrame::Ego,
        });
    }
    Ok(out)
}
