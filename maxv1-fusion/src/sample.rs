//! One nuScenes sample's LiDAR sweep and front camera, as `maxv1 project-lidar` projects them:
//! the keyframe resolved in the tables, its sweep read, its image checked against the
//! calibration.

use std::path::{Path, PathBuf};

use image::RgbImage;
use maxv1_data::nuscenes::{LoadOptions, NuScenes, resolve_version};
use maxv1_data::pointcloud::{PointCloud, PointLayout, read_points};
use maxv1_data::token::Token;

use crate::camera::LidarToCamera;
use crate::depth::{DepthMap, DepthOptions, ProjectedPoint, depth_map, project_points};
use crate::error::{FusionError, Result};

/// A keyframe's LIDAR_TOP sweep with the chain into its CAM_FRONT image.
#[derive(Debug, Clone)]
pub struct SampleSweep {
    /// LIDAR_TOP -> CAM_FRONT.
    pub camera: LidarToCamera,
    /// The sweep, in the lidar frame.
    pub cloud: PointCloud,
    /// The CAM_FRONT image file.
    pub image: PathBuf,
}

impl SampleSweep {
    /// Sample `token` of the dataroot's version folder (found when there is only one).
    pub fn load(dataroot: &Path, version: Option<&str>, token: &str) -> Result<SampleSweep> {
        let version = resolve_version(dataroot, version)?;
        let db = NuScenes::load(dataroot, &version, LoadOptions { annotations: false })?;
        let s = db.keyframe_sample(&Token::new(token))?;
        let camera = LidarToCamera::from_sample(&s)?;
        let cloud = read_points(&dataroot.join(&s.lidar_top.filename), PointLayout::NuScenes)?;
        Ok(SampleSweep { camera, cloud, image: dataroot.join(&s.cam_front.filename) })
    }

    /// The depth map (paper Algorithm 1) at the camera's own size.
    pub fn depth(&self, opts: &DepthOptions) -> DepthMap {
        depth_map(&self.cloud, &self.camera, opts)
    }

    /// The points in view, at least `min_depth` in front of the camera.
    pub fn in_view(&self, min_depth: f64) -> Vec<ProjectedPoint> {
        project_points(&self.cloud, &self.camera, min_depth)
    }

    /// The camera image with the points in view drawn on it, coloured by depth up to `d_max`;
    /// an image of another size than the calibration says is refused.
    pub fn overlay(&self, min_depth: f64, d_max: f64) -> Result<RgbImage> {
        let io = |message: String| FusionError::Io { path: self.image.clone(), message };
        let img = maxv1_data::camera_image::read_rgb(&self.image).map_err(|e| io(e.to_string()))?;
        let (w, h) = (self.camera.width, self.camera.height);
        if img.dimensions() != (w, h) {
            return Err(io(format!("{}x{} but sample_data says {w}x{h}", img.width(), img.height())));
        }
        Ok(crate::io::overlay(&img, &self.in_view(min_depth), d_max))
    }
}
