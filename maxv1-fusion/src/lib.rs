//! # maxv1-fusion
//!
//! The LiDAR fusion ablation of Max-V1: the LiDAR sweep projected into the front camera as a
//! depth map (paper appendix "Projection and Depth Normalization", Algorithm 1) and concatenated
//! to the RGB image as a fourth channel.
//!
//! - [`camera::LidarToCamera`]: the lidar -> camera chain (nuScenes' four transforms, or a plain
//!   4x4 extrinsic and 3x3 intrinsic), composed once in f64.
//! - [`depth`]: Algorithm 1 ([`depth::depth_map`]): Euclidean lidar-frame range, clamped to
//!   `d_max`, nearest point per pixel, 0 where none; camera-z depth on request.
//! - [`rgbd::RgbdImage`]: planar `[4, H, W]` RGB-D, resized with min-pooled depth.
//! - [`io`]: `.npy` / 16-bit KITTI PNG output and overlays.
//! - [`sample::SampleSweep`]: one nuScenes keyframe's sweep and camera, ready to project.
//!
//! Point clouds are read by `maxv1_data::pointcloud`.
//!
//! ```
//! use maxv1_data::pointcloud::{PointCloud, PointLayout};
//! use maxv1_fusion::camera::LidarToCamera;
//! use maxv1_fusion::depth::{depth_map, DepthOptions};
//! use nalgebra::{Matrix3, Matrix4};
//! // A camera looking along lidar +x (camera x = -lidar y, camera y = -lidar z).
//! let cam_from_lidar = Matrix4::new(0., -1., 0., 0., 0., 0., -1., 0., 1., 0., 0., 0., 0., 0., 0., 1.);
//! let k = Matrix3::new(100., 0., 50., 0., 100., 25., 0., 0., 1.);
//! let cam = LidarToCamera::from_matrices(&cam_from_lidar, k, 100, 50).unwrap();
//! let cloud = PointCloud { layout: PointLayout::Kitti, data: vec![20.0, 0.0, 0.0, 0.0] };
//! let map = depth_map(&cloud, &cam, &DepthOptions::default());
//! assert_eq!(map.get(50, 25), 20.0);
//! ```
#![deny(missing_docs)]

pub mod camera;
pub mod depth;
pub mod error;
pub mod io;
pub mod rgbd;
pub mod sample;

pub use error::{FusionError, Result};
