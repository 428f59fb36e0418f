//! Typed records of the 13 nuScenes v1.0 tables, with the files' own field names.
//!
//! Reference: the devkit's schema (`nuscenes-devkit/docs/schema_nuscenes.md`, v1.2.0).
//! Fields the devkit adds in memory only (`sample.data`, `sample_data.channel`, ...) are not here;
//! [`super::NuScenes`] resolves them through its token indexes instead.

use serde::{Deserialize, Serialize};

use crate::token::{Token, link};

/// A record of a table, addressed by its token.
pub trait Record: for<'de> Deserialize<'de> + Send {
    /// The table's file stem, e.g. `sample_data`.
    const TABLE: &'static str;
    /// The record's own token.
    fn token(&self) -> &Token;
}

macro_rules! record {
    ($t:ty, $name:literal) => {
        impl Record for $t {
            const TABLE: &'static str = $name;
            fn token(&self) -> &Token {
                &self.token
            }
        }
    };
}

/// `scene.json`: a 20 s drive.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Scene {
    pub token: Token,
    pub log_token: Token,
    pub nbr_samples: u32,
    pub first_sample_token: Token,
    pub last_sample_token: Token,
    /// `scene-0061`.
    pub name: String,
    pub description: String,
}
record!(Scene, "scene");

/// `sample.json`: a 2 Hz keyframe; `timestamp` is the LIDAR_TOP keyframe's.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Sample {
    pub token: Token,
    pub timestamp: i64,
    #[serde(with = "link")]
    pub prev: Option<Token>,
    #[serde(with = "link")]
    pub next: Option<Token>,
    pub scene_token: Token,
}
record!(Sample, "sample");

/// `sample_data.json`: one sensor reading (keyframe or sweep).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SampleData {
    pub token: Token,
    pub sample_token: Token,
    pub ego_pose_token: Token,
    pub calibrated_sensor_token: Token,
    pub timestamp: i64,
    /// `jpg`, `pcd`, ...
    pub fileformat: String,
    pub is_key_frame: bool,
    pub height: u32,
    pub width: u32,
    /// Relative to the dataroot.
    pub filename: Box<str>,
    #[serde(with = "link")]
    pub prev: Option<Token>,
    #[serde(with = "link")]
    pub next: Option<Token>,
}
record!(SampleData, "sample_data");

/// `ego_pose.json`: ego -> global at one timestamp.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EgoPose {
    pub token: Token,
    pub timestamp: i64,
    /// Quaternion `[w, x, y, z]`, ego -> global.
    pub rotation: [f64; 4],
    pub translation: [f64; 3],
}
record!(EgoPose, "ego_pose");

/// `calibrated_sensor.json`: sensor -> ego, plus camera intrinsics.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalibratedSensor {
    pub token: Token,
    pub sensor_token: Token,
    pub translation: [f64; 3],
    /// Quaternion `[w, x, y, z]`, sensor -> ego.
    pub rotation: [f64; 4],
    /// 3x3 row-major for cameras, `[]` otherwise.
    pub camera_intrinsic: Vec<Vec<f64>>,
}
record!(CalibratedSensor, "calibrated_sensor");

/// `sensor.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Sensor {
    pub token: Token,
    /// `CAM_FRONT`, `LIDAR_TOP`, ...
    pub channel: String,
    /// `camera`, `lidar`, `radar`.
    pub modality: String,
}
record!(Sensor, "sensor");

/// `log.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Log {
    pub token: Token,
    /// `n015-2018-07-24-11-22-45+0800`.
    pub logfile: String,
    pub vehicle: String,
    pub date_captured: String,
    /// `singapore-onenorth`, `boston-seaport`, ...
    pub location: String,
}
record!(Log, "log");

/// `map.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Map {
    pub category: String,
    pub token: Token,
    /// `maps/<token>.png`.
    pub filename: String,
    pub log_tokens: Vec<Token>,
}
record!(Map, "map");

/// `sample_annotation.json`: a 3-D box in the global frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SampleAnnotation {
    pub token: Token,
    pub sample_token: Token,
    pub instance_token: Token,
    pub visibility_token: Token,
    pub attribute_tokens: Vec<Token>,
    /// Box centre, global frame.
    pub translation: [f64; 3],
    /// **w, l, h**.
    pub size: [f64; 3],
    pub rotation: [f64; 4],
    #[serde(with = "link")]
    pub prev: Option<Token>,
    #[serde(with = "link")]
    pub next: Option<Token>,
    pub num_lidar_pts: u32,
    pub num_radar_pts: u32,
}
record!(SampleAnnotation, "sample_annotation");

/// `instance.json`: one tracked object.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Instance {
    pub token: Token,
    pub category_token: Token,
    pub nbr_annotations: u32,
    pub first_annotation_token: Token,
    pub last_annotation_token: Token,
}
record!(Instance, "instance");

/// `category.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Category {
    pub token: Token,
    /// Dotted, e.g. `vehicle.car`.
    pub name: String,
    pub description: String,
}
record!(Category, "category");

/// `attribute.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Attribute {
    pub token: Token,
    pub name: String,
    pub description: String,
}
record!(Attribute, "attribute");

/// `visibility.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Visibility {
    pub token: Token,
    pub level: String,
    pub description: String,
}
record!(Visibility, "visibility");
