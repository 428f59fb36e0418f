//! The nuScenes v1.0 reader: typed tables ([`tables`]), loading with token indexes
//! ([`NuScenes`]), and scene/sample walking ([`SceneSamples`], [`KeyframeSample`]).

pub mod calibration;
mod db;
#[allow(missing_docs)] // Field names are the files' own; see the devkit's schema document.
pub mod tables;
mod walk;

pub use db::{LoadOptions, NuScenes, Table, read_table, resolve_version};
pub use walk::{CAM_FRONT, KeyframeLookup, KeyframeSample, LIDAR_TOP, SceneSamples, SensorFrame};
