//! Writing a synthetic world as a nuScenes version folder.

use std::io::BufWriter;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use super::sensors::{Camera, lidar_sweep, render};
use super::world::{Material, SceneWorld};
use crate::error::{DataError, Result};
use crate::geometry::{Pose, pose_from_wxyz, wxyz};
use crate::nuscenes::calibration::*;
use crate::nuscenes::tables::*;
use crate::pointcloud::write_points;
use crate::splits::Split;
use crate::token::Token;

/// CAM_FRONT keyframes are ~35 ms before the LIDAR_TOP keyframe.
const CAM_OFFSET_US: i64 = 35_000;
/// First timestamp of scene 0; scenes are an hour apart.
const T0_US: i64 = 1_767_225_600_000_000;

const CATEGORIES: [&str; 23] = [
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
];
const ATTRIBUTES: [&str; 8] = [
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
];

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    /// Number of scenes (train + held-out).
    pub scenes: usize,
    /// Keyframe samples per scene (2 Hz; real nuScenes has ~40).
    pub samples_per_scene: usize,
    /// Image size (px); intrinsics are scaled from 1600 x 900.
    pub width: u32,
    /// Image height (px).
    pub height: u32,
    /// World seed.
    pub seed: u64,
    /// Version folder name.
    pub version: String,
    /// Fraction of scenes that are held out (named from the official val list).
    pub val_fraction: f64,
    /// Lidar azimuth steps per ring (32 rings).
    pub lidar_azimuth_steps: usize,
    /// Write only the tables (no images, point clouds or annotations' lidar counts).
    pub tables_only: bool,
    /// Write sample_data for all 12 nuScenes channels at their real rates (sweeps included), as
    /// in the real tables: used to benchmark the reader at full v1.0-trainval scale. Needs
    /// `tables_only`, since only CAM_FRONT and LIDAR_TOP files are ever rendered.
    pub full_rig: bool,
    /// Write into an existing version folder (otherwise that is an error, so a dataset is never
    /// overwritten by accident).
    pub overwrite: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            scenes: 40,
            samples_per_scene: 40,
            width: 256,
            height: 144,
            seed: 0,
            version: "v1.0-synth".into(),
            val_fraction: 0.2,
            lidar_azimuth_steps: 64,
            tables_only: false,
            full_rig: false,
            overwrite: false,
        }
    }
}

/// What [`generate`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct SynthSummary {
    /// The dataroot.
    pub dataroot: PathBuf,
    /// Version folder name.
    pub version: String,
    /// Train scene names.
    pub train_scenes: Vec<String>,
    /// Held-out scene names.
    pub val_scenes: Vec<String>,
    /// Keyframe samples.
    pub samples: usize,
    /// sample_data records.
    pub sample_data: usize,
    /// `oracle.jsonl`: the oracle-from-world-parameters predictions.
    pub oracle: PathBuf,
}

/// A deterministic hex token: 16 bytes from SplitMix64 of (kind, a, b).
fn token(kind: u64, a: u64, b: u64) -> Token {
    let mut x = kind.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ a.wrapping_mul(0xBF58_476D_1CE4_E5B9)
        ^ b.wrapping_mul(0x94D0_49BB_1331_11EB);
    let mut out = [0u8; 16];
    for chunk in out.chunks_mut(8) {
        x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        chunk.copy_from_slice(&(z ^ (z >> 31)).to_le_bytes());
    }
    Token::from_bytes(out)
}

// Token kinds.
const K_SCENE: u64 = 1;
const K_SAMPLE: u64 = 2;
const K_SD: u64 = 3;
const K_CS: u64 = 5;
const K_LOG: u64 = 6;
const K_ANN: u64 = 7;
const K_INST: u64 = 8;
const K_CAT: u64 = 9;
const K_ATTR: u64 = 10;
const K_MAP: u64 = 11;
const K_SENSOR: u64 = 12;

/// A channel of the rig: name, modality, readings per 0.5 s interval, keyframe time offset (us).
struct Channel {
    name: &'static str,
    modality: &'static str,
    per_interval: u32,
    offset_us: i64,
    ext: &'static str,
    sensor: Token,
}

fn rig(full: bool) -> Vec<Channel> {
    let ch = |name, modality, per_interval, offset_us, ext, sensor: Token| Channel {
        name,
        modality,
        per_interval,
        offset_us,
        ext,
        sensor,
    };
    let mut v = vec![
        ch("CAM_FRONT", "camera", 6, -CAM_OFFSET_US, "jpg", Token::new(CAM_FRONT_SENSOR_TOKEN)),
        ch("LIDAR_TOP", "lidar", 10, 0, "pcd.bin", Token::new(LIDAR_TOP_SENSOR_TOKEN)),
    ];
    if full {
        for (i, c) in
            ["CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"].into_iter().enumerate()
        {
            v.push(ch(c, "camera", 6, -CAM_OFFSET_US + 8_000 * i as i64, "jpg", token(K_SENSOR, 0, i as u64)));
        }
        for (i, c) in ["RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT"]
            .into_iter()
            .enumerate()
        {
            v.push(ch(c, "radar", 7, -20_000 + 5_000 * i as i64, "pcd", token(K_SENSOR, 1, i as u64)));
        }
    }
    v
}

/// Calibration of a channel: the real CAM_FRONT / LIDAR_TOP values, the other cameras as the
/// front camera turned about the vertical, radars level and facing their side.
fn calibration(c: &Channel, i: usize, width: u32, height: u32) -> ([f64; 3], [f64; 4], Vec<Vec<f64>>) {
    let k = |w: u32, h: u32| {
        let m = cam_front_intrinsic(w, h);
        (0..3).map(|r| (0..3).map(|c| m[(r, c)]).collect()).collect::<Vec<Vec<f64>>>()
    };
    let yaw_of = [0.0f64, 55.0, -55.0, 180.0, 110.0, -110.0];
    match (c.modality, c.name) {
        (_, "CAM_FRONT") => (CAM_FRONT_TRANSLATION, CAM_FRONT_ROTATION, k(width, height)),
        (_, "LIDAR_TOP") => (LIDAR_TOP_TRANSLATION, LIDAR_TOP_ROTATION, vec![]),
        ("camera", _) => {
            let yaw = yaw_of[i.saturating_sub(1).min(5)].to_radians();
            let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
            (CAM_FRONT_TRANSLATION, wxyz(&(turn * ego_from_cam_front().rotation)), k(1600, 900))
        }
        _ => {
            let yaw = (i as f64 * 72.0).to_radians();
            (
                [yaw.cos() * 2.0 + 1.0, yaw.sin(), 0.5],
                wxyz(&UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)),
                vec![],
            )
        }
    }
}

#[derive(Default)]
struct SceneRows {
    scene: Vec<Scene>,
    sample: Vec<Sample>,
    sample_data: Vec<SampleData>,
    ego_pose: Vec<EgoPose>,
    calibrated_sensor: Vec<CalibratedSensor>,
    log: Vec<Log>,
    sample_annotation: Vec<SampleAnnotation>,
    instance: Vec<Instance>,
    oracle: Vec<String>,
}

fn link_chain<T>(rows: &mut [T], tok: impl Fn(&T) -> Token, set: impl Fn(&mut T, Option<Token>, Option<Token>)) {
    let toks: Vec<Token> = rows.iter().map(&tok).collect();
    for (i, r) in rows.iter_mut().enumerate() {
        let prev = (i > 0).then(|| toks[i - 1].clone());
        let next = toks.get(i + 1).cloned();
        set(r, prev, next);
    }
}

fn ego_pose_row(token: Token, ts: i64, pose: &Pose) -> EgoPose {
    let t = pose.translation.vector;
    EgoPose { token, timestamp: ts, rotation: wxyz(&pose.rotation), translation: [t.x, t.y, t.z] }
}

fn scene_rows(cfg: &SynthConfig, si: usize, name: &str, root: &Path, channels: &[Channel]) -> Result<SceneRows> {
    let m = cfg.samples_per_scene;
    let duration = (m as f64 - 1.0) * 0.5 + 1.0;
    let world = SceneWorld::generate(cfg.seed, si, duration);
    let s64 = si as u64;
    let t0 = T0_US + si as i64 * 3_600_000_000;
    let logfile = format!("n900-2026-01-{:02}-{:02}-{:02}-00+0000", 1 + si / 1440 % 28, si / 60 % 24, si % 60);
    let mut rows = SceneRows::default();
    let log_token = token(K_LOG, cfg.seed, s64);
    rows.log.push(Log {
        token: log_token.clone(),
        logfile: logfile.clone(),
        vehicle: "n900".into(),
        date_captured: format!("2026-01-{:02}", 1 + si / 1440 % 28),
        location: "synth-town".into(),
    });
    let sample_tok = |k: usize| token(K_SAMPLE, cfg.seed, (s64 << 20) | k as u64);
    // Lidar keyframe times with a deterministic +-2 ms jitter, as real keyframes are not exactly 0.5 s apart.
    let lidar_ts: Vec<i64> =
        (0..m).map(|k| t0 + 500_000 * k as i64 + ((k * 7919 + si * 104_729) % 4001) as i64 - 2000).collect();
    let sim_t = |ts: i64| (ts - t0) as f64 * 1e-6;
    for (k, &ts) in lidar_ts.iter().enumerate() {
        rows.sample.push(Sample {
            token: sample_tok(k),
            timestamp: ts,
            prev: None,
            next: None,
            scene_token: token(K_SCENE, cfg.seed, s64),
        });
    }
    link_chain(&mut rows.sample, |s| s.token.clone(), |s, p, n| (s.prev, s.next) = (p, n));

    let mut cam_pose_for_render = Vec::new();
    for (ci, ch) in channels.iter().enumerate() {
        let cs_token = token(K_CS, cfg.seed, (s64 << 8) | ci as u64);
        let (t, q, k) = calibration(ch, ci, cfg.width, cfg.height);
        let ego_from_sensor = pose_from_wxyz(t, q).expect("constant calibration is valid");
        rows.calibrated_sensor.push(CalibratedSensor {
            token: cs_token.clone(),
            sensor_token: ch.sensor.clone(),
            translation: t,
            rotation: q,
            camera_intrinsic: k.clone(),
        });
        let start = rows.sample_data.len();
        for (kf, &kf_ts) in lidar_ts.iter().enumerate() {
            // Sweeps only with the full rig (tables only); otherwise every record has its file.
            let n = if kf + 1 == m || !cfg.full_rig { 1 } else { ch.per_interval };
            for j in 0..n {
                let key = j == 0;
                let ts = kf_ts + ch.offset_us + (500_000 * j as i64) / ch.per_interval as i64;
                let idx = (s64 << 28) | ((ci as u64) << 20) | ((kf as u64) << 4) | j as u64;
                let sd_token = token(K_SD, cfg.seed, idx);
                let global_from_ego = world.ego_pose(sim_t(ts));
                rows.ego_pose.push(ego_pose_row(sd_token.clone(), ts, &global_from_ego));
                let folder = if key { "samples" } else { "sweeps" };
                let filename = format!("{folder}/{}/{logfile}__{}__{ts}.{}", ch.name, ch.name, ch.ext).into_boxed_str();
                let (w, h) = match (ch.modality, ch.name) {
                    (_, "CAM_FRONT") => (cfg.width, cfg.height),
                    ("camera", _) => (1600, 900),
                    _ => (0, 0),
                };
                // A sweep belongs to the next sample in time, as nuscenes-devkit's `sample_data` chains do.
                let owner = if key || ch.offset_us + (500_000 * j as i64) / ch.per_interval as i64 <= 0 {
                    kf
                } else {
                    (kf + 1).min(m - 1)
                };
                rows.sample_data.push(SampleData {
                    token: sd_token.clone(),
                    sample_token: sample_tok(owner),
                    ego_pose_token: sd_token,
                    calibrated_sensor_token: cs_token.clone(),
                    timestamp: ts,
                    fileformat: if ch.modality == "camera" { "jpg" } else { "pcd" }.into(),
                    is_key_frame: key,
                    height: h,
                    width: w,
                    filename,
                    prev: None,
                    next: None,
                });
                if key && !cfg.tables_only {
                    let path = root.join(&*rows.sample_data.last().expect("just pushed").filename);
                    match ch.name {
                        "CAM_FRONT" => {
                            let km = Matrix3::from_fn(|r, c| k[r][c]);
                            let cam = Camera {
                                width: cfg.width,
                                height: cfg.height,
                                k: km,
                                global_from_cam: global_from_ego * ego_from_sensor,
                            };
                            cam_pose_for_render.push((path, sim_t(ts), cam));
                        }
                        "LIDAR_TOP" => {
                            let (pts, per_agent) = lidar_sweep(
                                &world,
                                sim_t(ts),
                                &(global_from_ego * ego_from_sensor),
                                cfg.lidar_azimuth_steps,
                            );
                            write_points(&path, &pts)?;
                            annotate(&world, cfg.seed, si, kf, sample_tok(kf), sim_t(ts), Some(&per_agent), &mut rows);
                        }
                        _ => {}
                    }
                } else if key && ch.name == "LIDAR_TOP" {
                    annotate(&world, cfg.seed, si, kf, sample_tok(kf), sim_t(ts), None, &mut rows);
                }
            }
        }
        link_chain(&mut rows.sample_data[start..], |s| s.token.clone(), |s, p, n| (s.prev, s.next) = (p, n));
    }
    for (path, t, cam) in cam_pose_for_render {
        let img = render(&world, t, &cam);
        let f = std::fs::File::create(&path).map_err(|e| DataError::io(&path, e))?;
        let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(BufWriter::new(f), 90);
        enc.encode_image(&img).map_err(|e| DataError::BadImage { path: path.clone(), message: e.to_string() })?;
    }
    finish_instances(&mut rows);
    rows.scene.push(Scene {
        token: token(K_SCENE, cfg.seed, s64),
        log_token,
        nbr_samples: m as u32,
        first_sample_token: sample_tok(0),
        last_sample_token: sample_tok(m - 1),
        name: name.to_string(),
        description: world.description.clone(),
    });
    for (k, &ts) in lidar_ts.iter().enumerate() {
        let wp = world.oracle(sim_t(ts));
        rows.oracle.push(serde_json::json!({"sample_token": sample_tok(k).to_string(), "waypoints": wp}).to_string());
    }
    Ok(rows)
}

/// Boxes of the agents within 50 m of the ego at a keyframe, as sample_annotation rows.
#[allow(clippy::too_many_arguments)]
fn annotate(
    world: &SceneWorld,
    seed: u64,
    si: usize,
    kf: usize,
    sample: Token,
    t: f64,
    lidar_pts: Option<&[u32]>,
    rows: &mut SceneRows,
) {
    let ego = world.ego_pose(t).translation.vector;
    for b in world.boxes(t) {
        let Some(a) = b.agent else { continue };
        if (Vector3::from(b.center) - ego).norm() > 50.0 {
            continue;
        }
        let agent = &world.agents[a];
        let attr = match (agent.material, agent.v == 0.0) {
            (Material::Car, true) => 2,
            (Material::Car, false) => 0,
            (_, true) => 6,
            (_, false) => 7,
        };
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), b.yaw);
        rows.sample_annotation.push(SampleAnnotation {
            token: token(K_ANN, seed, ((si as u64) << 32) | ((a as u64) << 12) | kf as u64),
            sample_token: sample.clone(),
            instance_token: token(K_INST, seed, ((si as u64) << 16) | a as u64),
            visibility_token: Token::new("4"),
            attribute_tokens: vec![token(K_ATTR, 0, attr)],
            translation: b.center,
            size: b.size,
            rotation: wxyz(&q),
            prev: None,
            next: None,
            num_lidar_pts: lidar_pts.map_or(0, |p| p[a]),
            num_radar_pts: 0,
        });
    }
}

/// Instances of the annotated agents, and the prev/next chains of their annotations.
fn finish_instances(rows: &mut SceneRows) {
    let mut order: Vec<usize> = (0..rows.sample_annotation.len()).collect();
    order.sort_by_key(|&i| (rows.sample_annotation[i].instance_token.clone(), i));
    let mut start = 0;
    while start < order.len() {
        let inst = rows.sample_annotation[order[start]].instance_token.clone();
        let mut end = start;
        while end < order.len() && rows.sample_annotation[order[end]].instance_token == inst {
            end += 1;
        }
        let group: Vec<usize> = order[start..end].to_vec();
        for (j, &i) in group.iter().enumerate() {
            let prev = (j > 0).then(|| rows.sample_annotation[group[j - 1]].token.clone());
            let next = group.get(j + 1).map(|&n| rows.sample_annotation[n].token.clone());
            rows.sample_annotation[i].prev = prev;
            rows.sample_annotation[i].next = next;
        }
        let first = &rows.sample_annotation[group[0]];
        let is_ped = first.size[0] < 1.0;
        rows.instance.push(Instance {
            token: inst,
            category_token: token(K_CAT, 0, if is_ped { 1 } else { 16 }),
            nbr_annotations: group.len() as u32,
            first_annotation_token: first.token.clone(),
            last_annotation_token: rows.sample_annotation[group[group.len() - 1]].token.clone(),
        });
        start = end;
    }
}

fn write_table<T: Serialize>(dir: &Path, name: &str, rows: &[T]) -> Result<()> {
    let path = dir.join(format!("{name}.json"));
    crate::durable::write_with(&path, |w| {
        // One key per line, no indentation: the layout of the real files (json.dump(indent=0)).
        let mut ser =
            serde_json::Serializer::with_formatter(&mut *w, serde_json::ser::PrettyFormatter::with_indent(b""));
        rows.serialize(&mut ser).map_err(std::io::Error::from)?;
        w.write_all(b"\n")
    })
    .map_err(|e| DataError::io(&path, e))
}

/// Generates the world into `root`; `progress(done_scenes)` is called as scenes finish.
pub fn generate(root: &Path, cfg: &SynthConfig, progress: &(dyn Fn(usize) + Sync)) -> Result<SynthSummary> {
    if cfg.full_rig && !cfg.tables_only {
        return Err(DataError::Conflict { option: "full_rig", needs: "tables_only" });
    }
    let out_of_range = |option: &'static str, value: String, expected: &str| {
        Err(DataError::OutOfRange { option, value, expected: expected.into() })
    };
    if cfg.scenes == 0 {
        return out_of_range("scenes", "0".into(), "at least 1");
    }
    if !(2..=4000).contains(&cfg.samples_per_scene) {
        return out_of_range("samples_per_scene", cfg.samples_per_scene.to_string(), "2..=4000");
    }
    if cfg.width < 16 || cfg.height < 16 {
        return out_of_range("image_size", format!("{}x{}", cfg.width, cfg.height), "at least 16x16");
    }
    if cfg.lidar_azimuth_steps == 0 {
        return out_of_range("lidar_azimuth_steps", "0".into(), "at least 1");
    }
    let n_val = if cfg.scenes < 2 {
        0
    } else {
        ((cfg.scenes as f64 * cfg.val_fraction).round() as usize).clamp(1, cfg.scenes - 1)
    };
    let n_train = cfg.scenes - n_val;
    let train_names: Vec<String> =
        Split::Train.scene_names().into_iter().flatten().take(n_train).map(String::from).collect();
    let val_names: Vec<String> = Split::Val.scene_names().into_iter().flatten().take(n_val).map(String::from).collect();
    if train_names.len() < n_train || val_names.len() < n_val {
        return out_of_range(
            "scenes",
            format!("{} ({n_train} train + {n_val} held out)", cfg.scenes),
            "scenes are named from the official lists: at most 700 train and 150 held-out scenes",
        );
    }
    let dir = root.join(&cfg.version);
    if dir.exists() && !cfg.overwrite {
        return Err(DataError::Exists { path: dir });
    }
    let channels = rig(cfg.full_rig);
    let mut folders = vec![dir.clone(), root.join("maps")];
    if !cfg.tables_only {
        folders.extend(["samples/CAM_FRONT", "samples/LIDAR_TOP"].map(|f| root.join(f)));
    }
    for f in &folders {
        std::fs::create_dir_all(f).map_err(|e| DataError::io(f, e))?;
    }
    let names: Vec<&String> = train_names.iter().chain(&val_names).collect();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_scene: Vec<SceneRows> = (0..cfg.scenes)
        .into_par_iter()
        .map(|si| {
            let r = scene_rows(cfg, si, names[si], root, &channels);
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            r
        })
        .collect::<Result<_>>()?;

    let mut all = SceneRows::default();
    for mut r in per_scene {
        all.scene.append(&mut r.scene);
        all.sample.append(&mut r.sample);
        all.sample_data.append(&mut r.sample_data);
        all.ego_pose.append(&mut r.ego_pose);
        all.calibrated_sensor.append(&mut r.calibrated_sensor);
        all.log.append(&mut r.log);
        all.sample_annotation.append(&mut r.sample_annotation);
        all.instance.append(&mut r.instance);
        all.oracle.append(&mut r.oracle);
    }
    let sensors: Vec<Sensor> = channels
        .iter()
        .map(|c| Sensor { token: c.sensor.clone(), channel: c.name.into(), modality: c.modality.into() })
        .collect();
    let map_token = token(K_MAP, cfg.seed, 0);
    let map_file = format!("maps/{map_token}.png");
    let maps = vec![Map {
        category: "semantic_prior".into(),
        token: map_token,
        filename: map_file.clone(),
        log_tokens: all.log.iter().map(|l| l.token.clone()).collect(),
    }];
    let categories: Vec<Category> = CATEGORIES
        .iter()
        .enumerate()
        .map(|(i, n)| Category {
            token: token(K_CAT, 0, i as u64),
            name: n.to_string(),
            description: format!("Synthetic {n}."),
        })
        .collect();
    let attributes: Vec<Attribute> = ATTRIBUTES
        .iter()
        .enumerate()
        .map(|(i, n)| Attribute {
            token: token(K_ATTR, 0, i as u64),
            name: n.to_string(),
            description: format!("Synthetic {n}."),
        })
        .collect();
    let visibility: Vec<Visibility> = ["v0-40", "v40-60", "v60-80", "v80-100"]
        .iter()
        .enumerate()
        .map(|(i, l)| Visibility {
            token: Token::new(&(i + 1).to_string()),
            level: l.to_string(),
            description: format!("visibility of whole object is {l}"),
        })
        .collect();

    // A small semantic prior mask: the devkit only needs the PNG to exist.
    let map_path = root.join(&map_file);
    image::GrayImage::from_pixel(64, 64, image::Luma([255]))
        .save(&map_path)
        .map_err(|e| DataError::BadImage { path: map_path.clone(), message: e.to_string() })?;

    write_table(&dir, "scene", &all.scene)?;
    write_table(&dir, "sample", &all.sample)?;
    write_table(&dir, "sample_data", &all.sample_data)?;
    write_table(&dir, "ego_pose", &all.ego_pose)?;
    write_table(&dir, "calibrated_sensor", &all.calibrated_sensor)?;
    write_table(&dir, "sensor", &sensors)?;
    write_table(&dir, "log", &all.log)?;
    write_table(&dir, "map", &maps)?;
    write_table(&dir, "sample_annotation", &all.sample_annotation)?;
    write_table(&dir, "instance", &all.instance)?;
    write_table(&dir, "category", &categories)?;
    write_table(&dir, "attribute", &attributes)?;
    write_table(&dir, "visibility", &visibility)?;
    let oracle = root.join("oracle.jsonl");
    crate::durable::write(&oracle, (all.oracle.join("\n") + "\n").as_bytes()).map_err(|e| DataError::io(&oracle, e))?;
    Ok(SynthSummary {
        dataroot: root.to_path_buf(),
        version: cfg.version.clone(),
        train_scenes: train_names,
        val_scenes: val_names,
        samples: all.sample.len(),
        sample_data: all.sample_data.len(),
        oracle,
    })
}
