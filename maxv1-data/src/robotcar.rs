//! Oxford RobotCar (robotcar-dataset-sdk `python/interpolate_poses.py`,
//! `python/image.py`).
//!
//! Reads `gps/ins.csv` (15 columns: timestamp, ins_status, latitude, longitude, altitude,
//! northing, easting, down, utm_zone, velocity_north, velocity_east, velocity_down, roll, pitch,
//! yaw; microseconds, metres, radians), `stereo.timestamps` (`timestamp chunk` per line) and the
//! raw `stereo/centre/<timestamp>.png` Bayer images.
//!
//! Waypoint k is the INS position at image time + k x 0.5 s, linearly interpolated (heading by the
//! shorter arc), as a UTM displacement rotated into the heading at image time. The INS frame is
//! north-east-down with the yaw measured from north towards east, so
//! `forward = dN cos(yaw) + dE sin(yaw)` and `left = dN sin(yaw) - dE cos(yaw)` (the SDK's vehicle
//! frame is x forward, y right; ours is y left). Earth curvature is ignored (a few cm over 5 s).

use std::path::Path;

use image::{GrayImage, RgbImage};
use nalgebra::Matrix3;

use crate::error::{DataError, Result};
use crate::index::IndexRecord;
use crate::waypoints::{CategoryThresholds, NUM_WAYPOINTS, Trajectory, TrajectoryFrame, WAYPOINT_DT, category_of};

/// One INS row (the columns used).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InsRow {
    /// Microseconds.
    pub timestamp: i64,
    /// UTM northing (m).
    pub northing: f64,
    /// UTM easting (m).
    pub easting: f64,
    /// Heading (rad), from north towards east.
    pub yaw: f64,
}

/// The 15 columns of `gps/ins.csv`.
pub const INS_COLUMNS: [&str; 15] = [
    "timestamp",
    "ins_status",
    "latitude",
    "longitude",
    "altitude",
    "northing",
    "easting",
    "down",
    "utm_zone",
    "velocity_north",
    "velocity_east",
    "velocity_down",
    "roll",
    "pitch",
    "yaw",
];

fn bad(path: &Path, reason: impl Into<String>) -> DataError {
    DataError::BadFile { path: path.to_path_buf(), reason: reason.into() }
}

/// The latest timestamp accepted (us): 2^53, exact in an f64 and some 285 years after 1970. Below
/// it every difference and offset of two timestamps fits an i64, so none can wrap into a
/// "valid" waypoint hundreds of kilometres away.
pub const MAX_TIMESTAMP_US: i64 = 1 << 53;

fn check_timestamp(path: &Path, place: &str, t: i64) -> Result<()> {
    if (0..=MAX_TIMESTAMP_US).contains(&t) {
        Ok(())
    } else {
        Err(bad(path, format!("{place}: timestamp {t} is outside 0..={MAX_TIMESTAMP_US} us")))
    }
}

/// Reads `gps/ins.csv`; the header must name the 15 columns and timestamps must increase.
pub fn read_ins(path: &Path) -> Result<Vec<InsRow>> {
    let mut rdr =
        csv::ReaderBuilder::new().trim(csv::Trim::All).from_path(path).map_err(|e| bad(path, e.to_string()))?;
    let headers = rdr.headers().map_err(|e| bad(path, e.to_string()))?.clone();
    let col = |name: &str| {
        headers.iter().position(|h| h == name).ok_or_else(|| {
            bad(
                path,
                format!(
                    "missing column '{name}' (RobotCar INS has {}; header: {})",
                    INS_COLUMNS.join(", "),
                    headers.iter().collect::<Vec<_>>().join(", ")
                ),
            )
        })
    };
    if headers.len() != INS_COLUMNS.len() {
        return Err(bad(path, format!("{} columns in the header, expected {}", headers.len(), INS_COLUMNS.len())));
    }
    let (ct, cn, ce, cy) = (col("timestamp")?, col("northing")?, col("easting")?, col("yaw")?);
    let mut out: Vec<InsRow> = Vec::new();
    for (i, rec) in rdr.records().enumerate() {
        let row = i + 2;
        let rec = rec.map_err(|e| bad(path, format!("row {row}: {e}")))?;
        let num = |c: usize, name: &str| -> Result<f64> {
            rec.get(c)
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(path, format!("row {row}: '{name}' is not a number")))
        };
        let timestamp = rec
            .get(ct)
            .and_then(|v| v.parse::<i64>().ok())
            .ok_or_else(|| bad(path, format!("row {row}: 'timestamp' is not an integer")))?;
        check_timestamp(path, &format!("row {row}"), timestamp)?;
        if let Some(prev) = out.last()
            && timestamp <= prev.timestamp
        {
            return Err(bad(
                path,
                format!("row {row}: timestamp {timestamp} does not increase (previous {})", prev.timestamp),
            ));
        }
        out.push(InsRow {
            timestamp,
            northing: num(cn, "northing")?,
            easting: num(ce, "easting")?,
            yaw: num(cy, "yaw")?,
        });
    }
    if out.len() < 2 {
        return Err(bad(path, "fewer than 2 INS rows"));
    }
    Ok(out)
}

/// Reads `stereo.timestamps` (`timestamp chunk` per line); timestamps must increase.
pub fn read_stereo_timestamps(path: &Path) -> Result<Vec<i64>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let mut out: Vec<i64> = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let t: i64 =
            line.split_whitespace().next().and_then(|v| v.parse().ok()).ok_or_else(|| {
                bad(path, format!("line {}: '{line}' does not start with an integer timestamp", i + 1))
            })?;
        check_timestamp(path, &format!("line {}", i + 1), t)?;
        if out.last().is_some_and(|&p| t <= p) {
            return Err(bad(path, format!("line {}: timestamp {t} does not increase", i + 1)));
        }
        out.push(t);
    }
    Ok(out)
}

/// `a` wrapped into [-pi, pi).
fn wrap_angle(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// The INS pose at `t` (us), linearly interpolated; `None` outside the recorded span.
pub fn interpolate(ins: &[InsRow], t: i64) -> Option<InsRow> {
    let j = ins.partition_point(|r| r.timestamp <= t);
    if j == 0 {
        return None;
    }
    let a = ins[j - 1];
    if a.timestamp == t {
        return Some(a);
    }
    let b = *ins.get(j)?;
    let w = (t - a.timestamp) as f64 / (b.timestamp - a.timestamp) as f64;
    let dyaw = wrap_angle(b.yaw - a.yaw);
    Some(InsRow {
        timestamp: t,
        northing: a.northing + w * (b.northing - a.northing),
        easting: a.easting + w * (b.easting - a.easting),
        yaw: a.yaw + w * dyaw,
    })
}

/// Future waypoints from the INS at image time `t` (us), and the yaw of each in the current
/// frame (radians, left positive: the INS yaw is clockwise from north, NED).
pub fn waypoints_at(ins: &[InsRow], t: i64) -> Option<(Trajectory, [f64; NUM_WAYPOINTS])> {
    let now = interpolate(ins, t)?;
    let (s, c) = now.yaw.sin_cos();
    let mut traj = Trajectory { points: [[0.0; 2]; NUM_WAYPOINTS], valid: [false; NUM_WAYPOINTS] };
    let mut yaw = [0.0; NUM_WAYPOINTS];
    for (k, turned) in yaw.iter_mut().enumerate() {
        let Some(f) = interpolate(ins, t + ((k + 1) as f64 * WAYPOINT_DT * 1e6).round() as i64) else { break };
        let (dn, de) = (f.northing - now.northing, f.easting - now.easting);
        traj.points[k] = [dn * c + de * s, dn * s - de * c];
        traj.valid[k] = true;
        *turned = wrap_angle(now.yaw - f.yaw);
    }
    Some((traj, yaw))
}

/// Options of the RobotCar index.
#[derive(Debug, Clone)]
pub struct RobotCarOptions {
    /// Keep images at least this many seconds apart (0 keeps every image).
    pub interval_s: f64,
    /// Category thresholds.
    pub thresholds: CategoryThresholds,
    /// Check that every image exists.
    pub check_files: bool,
}

impl Default for RobotCarOptions {
    fn default() -> Self {
        RobotCarOptions { interval_s: 0.5, thresholds: CategoryThresholds::default(), check_files: true }
    }
}

/// The RobotCar index of one traversal folder (`gps/ins.csv`, `stereo.timestamps`, `stereo/centre/`).
pub fn robotcar_index(root: &Path, opts: &RobotCarOptions) -> Result<Vec<IndexRecord>> {
    let ins = read_ins(&root.join("gps/ins.csv"))?;
    let stamps = read_stereo_timestamps(&root.join("stereo.timestamps"))?;
    let traversal = root.file_name().map_or_else(|| "robotcar".into(), |n| n.to_string_lossy().into_owned());
    let mut out = Vec::new();
    let mut last_kept: Option<i64> = None;
    for &t in &stamps {
        if last_kept.is_some_and(|l| ((t - l) as f64) < opts.interval_s * 1e6) {
            continue;
        }
        let Some((traj, yaw)) = waypoints_at(&ins, t) else { continue };
        let image = format!("stereo/centre/{t}.png");
        if opts.check_files && !root.join(&image).is_file() {
            return Err(DataError::MissingFile {
                path: root.join(&image),
                table: "stereo.timestamps",
                token: t.to_string(),
            });
        }
        last_kept = Some(t);
        out.push(IndexRecord {
            dataset: crate::Dataset::Robotcar,
            sample_token: t.to_string(),
            scene: traversal.clone(),
            timestamp: t,
            image,
            lidar: String::new(),
            waypoints: traj.points,
            valid: traj.valid,
            category: category_of(&traj, &yaw, &opts.thresholds),
            description: String::new(),
            instruction: String::new(),
            frame: TrajectoryFrame::Ego,
        });
    }
    if out.is_empty() {
        return Err(bad(&root.join("stereo.timestamps"), "no image falls inside the INS time span"));
    }
    Ok(out)
}

/// Bilinear demosaicing of a GBRG Bayer image (the stereo cameras' pattern), as the SDK does
/// (colour-demosaicing's `demosaicing_CFA_Bayer_bilinear`: each channel's samples convolved with
/// the bilinear kernels, borders reflected). Returns `[R, G, B]` planes in the input's units.
pub fn demosaic_gbrg_f32(raw: &GrayImage) -> [Vec<f32>; 3] {
    let (w, h) = (raw.width() as i64, raw.height() as i64);
    // GBRG: row 0 = G B G B ..., row 1 = R G R G ...
    let channel = |x: i64, y: i64| -> usize {
        match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 1,
            (0, 1) => 2,
            _ => 0,
        }
    };
    // scipy.ndimage 'reflect': d c b a | a b c d | d c b a.
    let reflect = |i: i64, n: i64| -> i64 {
        let p = 2 * n;
        let m = i.rem_euclid(p);
        if m < n { m } else { p - 1 - m }
    };
    let k_g = [[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]];
    let k_rb = [[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]];
    let n = (w * h) as usize;
    let mut out = [vec![0f32; n], vec![0f32; n], vec![0f32; n]];
    for y in 0..h {
        for x in 0..w {
            for (c, plane) in out.iter_mut().enumerate() {
                let k = if c == 1 { &k_g } else { &k_rb };
                let mut acc = 0.0f64;
                for (dy, row) in k.iter().enumerate() {
                    for (dx, &kv) in row.iter().enumerate() {
                        if kv == 0.0 {
                            continue;
                        }
                        let (sx, sy) = (reflect(x + dx as i64 - 1, w), reflect(y + dy as i64 - 1, h));
                        if channel(sx, sy) == c {
                            acc += kv * raw.get_pixel(sx as u32, sy as u32).0[0] as f64;
                        }
                    }
                }
                plane[(y * w + x) as usize] = acc as f32;
            }
        }
    }
    out
}

/// Demosaiced RGB image (rounded to u8).
pub fn demosaic_gbrg(raw: &GrayImage) -> RgbImage {
    let planes = demosaic_gbrg_f32(raw);
    RgbImage::from_fn(raw.width(), raw.height(), |x, y| {
        let i = (y * raw.width() + x) as usize;
        image::Rgb(std::array::from_fn(|c| planes[c][i].round().clamp(0.0, 255.0) as u8))
    })
}

/// How much of the image to keep: Max-V1 crops the lower part of the 4:3 stereo image (the
/// bonnet) so the effective aspect is 16:9.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    /// Target width / height.
    pub aspect: f64,
    /// Fraction of the removed rows taken from the top (0 = all from the bottom).
    pub top_fraction: f64,
}

impl Default for Crop {
    fn default() -> Self {
        Crop { aspect: 16.0 / 9.0, top_fraction: 0.0 }
    }
}

/// Crops rows so that width / height = `crop.aspect` (no-op if the image is already wider).
pub fn crop_to_aspect(img: &RgbImage, crop: &Crop) -> RgbImage {
    let (keep, top) = crop_rows(img.width(), img.height(), crop);
    image::imageops::crop_imm(img, 0, top, img.width(), keep).to_image()
}

/// Rows kept and the first row kept when `crop` is applied to a `w` x `h` image.
fn crop_rows(w: u32, h: u32, crop: &Crop) -> (u32, u32) {
    let keep = ((w as f64 / crop.aspect).round() as u32).min(h);
    let top = ((h - keep) as f64 * crop.top_fraction.clamp(0.0, 1.0)).round() as u32;
    (keep, top)
}

/// The centre camera's 1280x960 frame, and its pinhole model as the SDK has it
/// (robotcar-dataset-sdk `python/camera_model.py` reads `models/stereo_narrow_left.txt` for
/// `stereo/centre`): fx, fy, cx, cy.
pub const CENTRE_CAMERA: ([u32; 2], [f64; 4]) = ([1280, 960], [983.044006, 983.044006, 643.646973, 493.378998]);

/// The camera matrix of a centre-camera image after `crop` (rows removed at the top move the
/// principal point up; those at the bottom change nothing).
pub fn centre_camera_matrix(crop: &Crop) -> Matrix3<f64> {
    let ([w, h], [fx, fy, cx, cy]) = CENTRE_CAMERA;
    let (_, top) = crop_rows(w, h, crop);
    Matrix3::new(fx, 0.0, cx, 0.0, fy, cy - top as f64, 0.0, 0.0, 1.0)
}

/// Loads a raw RobotCar stereo image: decode, demosaic GBRG, crop to 16:9.
pub fn load_image(path: &Path, crop: &Crop) -> Result<RgbImage> {
    let img =
        image::open(path).map_err(|e| DataError::BadImage { path: path.to_path_buf(), message: e.to_string() })?;
    let raw = match img {
        image::DynamicImage::ImageLuma8(g) => g,
        other => {
            return Err(DataError::BadImage {
                path: path.to_path_buf(),
                message: format!("expected a raw 8-bit Bayer (grey) image, got {:?}", other.color()),
            });
        }
    };
    Ok(crop_to_aspect(&demosaic_gbrg(&raw), crop))
}
