//! Walking scenes and their keyframe samples in order, with each sample's CAM_FRONT and LIDAR_TOP
//! keyframe resolved to poses, calibration and file names.
//!
//! Reference: the devkit's `NuScenes.__make_reverse_index__` (keyframe `sample.data` per channel)
//! and `map_pointcloud_to_image` (which ego pose belongs to which reading).

use std::collections::HashMap;

use nalgebra::Matrix3;
use rustc_hash::FxHashMap;

use super::NuScenes;
use super::tables::{SampleData, Scene};
use crate::error::{DataError, Result};
use crate::geometry::{Pose, intrinsic_from_rows, pose_from_wxyz};
use crate::token::Token;

/// The front camera channel.
pub const CAM_FRONT: &str = "CAM_FRONT";
/// The top lidar channel.
pub const LIDAR_TOP: &str = "LIDAR_TOP";

/// One sensor reading with everything needed to place it in the world.
#[derive(Debug, Clone)]
pub struct SensorFrame {
    /// Its sample_data token.
    pub sample_data_token: Token,
    /// Unix microseconds.
    pub timestamp: i64,
    /// Relative to the dataroot.
    pub filename: String,
    /// Image size (0 for lidar).
    pub width: u32,
    /// Image size (0 for lidar).
    pub height: u32,
    /// Sensor -> ego (calibrated_sensor).
    pub ego_from_sensor: Pose,
    /// Ego -> global at this reading's timestamp (ego_pose).
    pub global_from_ego: Pose,
    /// Camera matrix (cameras only).
    pub intrinsic: Option<Matrix3<f64>>,
}

/// A keyframe sample, resolved.
#[derive(Debug, Clone)]
pub struct KeyframeSample {
    /// Sample token.
    pub token: Token,
    /// Unix microseconds (the LIDAR_TOP keyframe's).
    pub timestamp: i64,
    /// The CAM_FRONT keyframe.
    pub cam_front: SensorFrame,
    /// The LIDAR_TOP keyframe.
    pub lidar_top: SensorFrame,
}

impl KeyframeSample {
    /// The CAM_FRONT frame from the ego frame at the LIDAR_TOP time, the frame the waypoints are
    /// in ([`crate::geometry::cam_from_ego_at`]). Pictures project waypoints through it; depth
    /// maps put the LiDAR's own calibration (lidar -> ego) in front of it.
    pub fn cam_from_ego_at_lidar(&self) -> Pose {
        let cam = &self.cam_front;
        crate::geometry::cam_from_ego_at(&cam.ego_from_sensor, &cam.global_from_ego, &self.lidar_top.global_from_ego)
    }
}

/// A scene and its samples in time order.
#[derive(Debug, Clone)]
pub struct SceneSamples {
    /// Scene name, `scene-0061`.
    pub name: String,
    /// Scene description from the table.
    pub description: String,
    /// Log location, e.g. `singapore-onenorth`.
    pub location: String,
    /// Log file name.
    pub logfile: String,
    /// Samples from first to last.
    pub samples: Vec<KeyframeSample>,
}

/// Per sample row: the CAM_FRONT and LIDAR_TOP keyframe sample_data rows.
#[derive(Debug)]
pub struct KeyframeLookup {
    by_sample: FxHashMap<u32, [Option<u32>; 2]>,
}

impl NuScenes {
    /// One pass over sample_data: the CAM_FRONT and LIDAR_TOP keyframe of every sample.
    pub fn keyframe_lookup(&self) -> Result<KeyframeLookup> {
        // Channel of each calibrated_sensor row: 0 = CAM_FRONT, 1 = LIDAR_TOP, None = other.
        let mut slot_of_cs = Vec::with_capacity(self.calibrated_sensor.len());
        for cs in self.calibrated_sensor.rows() {
            let sensor =
                self.sensor.get(&cs.sensor_token, || format!("calibrated_sensor '{}'.sensor_token", cs.token))?;
            slot_of_cs.push(match sensor.channel.as_str() {
                CAM_FRONT => Some(0usize),
                LIDAR_TOP => Some(1),
                _ => None,
            });
        }
        let mut by_sample: FxHashMap<u32, [Option<u32>; 2]> = FxHashMap::default();
        for (i, sd) in self.sample_data.rows().iter().enumerate() {
            if !sd.is_key_frame {
                continue;
            }
            let cs = self.calibrated_sensor.index_of(&sd.calibrated_sensor_token).ok_or_else(|| {
                DataError::DanglingToken {
                    table: "calibrated_sensor",
                    token: sd.calibrated_sensor_token.to_string(),
                    from: format!("sample_data '{}'.calibrated_sensor_token", sd.token),
                }
            })?;
            let Some(slot) = slot_of_cs[cs] else { continue };
            let sample = self.sample.index_of(&sd.sample_token).ok_or_else(|| DataError::DanglingToken {
                table: "sample",
                token: sd.sample_token.to_string(),
                from: format!("sample_data '{}'.sample_token", sd.token),
            })?;
            by_sample.entry(sample as u32).or_default()[slot] = Some(i as u32);
        }
        Ok(KeyframeLookup { by_sample })
    }

    /// The sample tokens of a scene, following `first_sample_token` and `next`.
    pub fn scene_chain(&self, scene: &Scene) -> Result<Vec<usize>> {
        let broken = |token: &Token, reason: String| DataError::BrokenChain {
            scene: scene.name.clone(),
            token: token.to_string(),
            reason,
        };
        // A chain is never longer than the sample table: the file's count is only a hint.
        let mut out: Vec<usize> = Vec::with_capacity((scene.nbr_samples as usize).min(self.sample.len()));
        let mut cur = scene.first_sample_token.clone();
        loop {
            let idx = self.sample.index_of(&cur).ok_or_else(|| DataError::DanglingToken {
                table: "sample",
                token: cur.to_string(),
                from: match out.last() {
                    None => format!("scene '{}'.first_sample_token", scene.name),
                    Some(&p) => format!("sample '{}'.next", self.sample.rows()[p].token),
                },
            })?;
            let s = &self.sample.rows()[idx];
            if s.scene_token != scene.token {
                return Err(broken(&cur, format!("sample belongs to scene '{}'", s.scene_token)));
            }
            if let Some(&p) = out.last() {
                let prev_tok = &self.sample.rows()[p].token;
                if s.prev.as_ref() != Some(prev_tok) {
                    return Err(broken(&cur, format!("prev is not '{prev_tok}'")));
                }
                if s.timestamp <= self.sample.rows()[p].timestamp {
                    return Err(broken(&cur, "timestamp does not increase".into()));
                }
            }
            out.push(idx);
            if out.len() > self.sample.len() {
                return Err(broken(&cur, "next pointers form a cycle".into()));
            }
            match &s.next {
                Some(n) => cur = n.clone(),
                None => break,
            }
        }
        if cur != scene.last_sample_token {
            return Err(broken(
                &cur,
                format!("chain ends here, but last_sample_token is '{}'", scene.last_sample_token),
            ));
        }
        if out.len() != scene.nbr_samples as usize {
            return Err(broken(&cur, format!("chain has {} samples, nbr_samples is {}", out.len(), scene.nbr_samples)));
        }
        Ok(out)
    }

    fn sensor_frame(&self, sd: &SampleData) -> Result<SensorFrame> {
        let cs = self
            .calibrated_sensor
            .get(&sd.calibrated_sensor_token, || format!("sample_data '{}'.calibrated_sensor_token", sd.token))?;
        let ep = self.ego_pose.get(&sd.ego_pose_token, || format!("sample_data '{}'.ego_pose_token", sd.token))?;
        let invalid = |table, token: &Token, field| DataError::InvalidRecord {
            table,
            token: token.to_string(),
            field,
            reason: "zero or non-finite quaternion/translation".into(),
        };
        let ego_from_sensor = pose_from_wxyz(cs.translation, cs.rotation)
            .ok_or_else(|| invalid("calibrated_sensor", &cs.token, "rotation"))?;
        let global_from_ego =
            pose_from_wxyz(ep.translation, ep.rotation).ok_or_else(|| invalid("ego_pose", &ep.token, "rotation"))?;
        let intrinsic = if cs.camera_intrinsic.is_empty() {
            None
        } else {
            Some(intrinsic_from_rows(&cs.camera_intrinsic).ok_or_else(|| DataError::InvalidRecord {
                table: "calibrated_sensor",
                token: cs.token.to_string(),
                field: "camera_intrinsic",
                reason: "expected a finite 3x3 matrix".into(),
            })?)
        };
        Ok(SensorFrame {
            sample_data_token: sd.token.clone(),
            timestamp: sd.timestamp,
            filename: sd.filename.to_string(),
            width: sd.width,
            height: sd.height,
            ego_from_sensor,
            global_from_ego,
            intrinsic,
        })
    }

    /// Resolves a scene (row index into `scene`) into its keyframe samples.
    pub fn scene_samples(&self, scene_idx: usize, keyframes: &KeyframeLookup) -> Result<SceneSamples> {
        let scene = &self.scene.rows()[scene_idx];
        let log = self.log.get(&scene.log_token, || format!("scene '{}'.log_token", scene.name))?;
        let mut samples = Vec::new();
        for idx in self.scene_chain(scene)? {
            let s = &self.sample.rows()[idx];
            let slots = keyframes.by_sample.get(&(idx as u32)).copied().unwrap_or_default();
            let frame = |slot: usize, channel: &'static str| -> Result<SensorFrame> {
                let sd =
                    slots[slot].ok_or_else(|| DataError::MissingKeyframe { sample: s.token.to_string(), channel })?;
                self.sensor_frame(&self.sample_data.rows()[sd as usize])
            };
            let cam_front = frame(0, CAM_FRONT)?;
            if cam_front.intrinsic.is_none() {
                return Err(DataError::InvalidRecord {
                    table: "calibrated_sensor",
                    token: self.sample_data.rows()[slots[0].unwrap_or_default() as usize]
                        .calibrated_sensor_token
                        .to_string(),
                    field: "camera_intrinsic",
                    reason: "CAM_FRONT calibration has no camera matrix".into(),
                });
            }
            samples.push(KeyframeSample {
                token: s.token.clone(),
                timestamp: s.timestamp,
                cam_front,
                lidar_top: frame(1, LIDAR_TOP)?,
            });
        }
        Ok(SceneSamples {
            name: scene.name.clone(),
            description: scene.description.clone(),
            location: log.location.clone(),
            logfile: log.logfile.clone(),
            samples,
        })
    }

    /// The keyframe samples of every scene whose name `keep` accepts, by sample token: the one
    /// way pictures, depth maps and tools find a sample's calibration and poses.
    pub fn keyframe_samples(&self, keep: impl Fn(&str) -> bool) -> Result<HashMap<String, KeyframeSample>> {
        let keyframes = self.keyframe_lookup()?;
        let mut by_token = HashMap::new();
        for (si, scene) in self.scene.rows().iter().enumerate() {
            if keep(&scene.name) {
                for s in self.scene_samples(si, &keyframes)?.samples {
                    by_token.insert(s.token.to_string(), s);
                }
            }
        }
        Ok(by_token)
    }

    /// One sample, resolved through its scene's chain.
    pub fn keyframe_sample(&self, token: &Token) -> Result<KeyframeSample> {
        let sample = self.sample.get(token, || "the requested sample".into())?;
        let scene = self.scene.get(&sample.scene_token, || format!("sample '{token}'.scene_token"))?;
        let mut found = self.keyframe_samples(|name| name == scene.name)?;
        found.remove(&token.to_string()).ok_or_else(|| DataError::BrokenChain {
            scene: scene.name.clone(),
            token: token.to_string(),
            reason: "the sample is not in its scene's chain of samples".into(),
        })
    }
}
