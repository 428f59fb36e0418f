//! The lidar-to-camera chain: one rigid transform `cam_from_lidar` and a pinhole matrix.
//!
//! nuScenes (devkit `map_pointcloud_to_image`): lidar -> ego at the lidar time (calibrated
//! sensor) -> global (ego pose at the lidar time) -> ego at the camera time (inverse ego pose at
//! the camera time) -> camera (inverse calibrated sensor). The chain is composed once, in f64,
//! and applied as a single 3x4 matrix `K [R | t]` per point.

use maxv1_data::geometry::Pose;
use maxv1_data::nuscenes::KeyframeSample;
use nalgebra::{Isometry3, Matrix3, Matrix3x4, Matrix4, Rotation3, Translation3, UnitQuaternion};

use crate::error::{FusionError, Result};

/// Projects lidar-frame points into an image.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarToCamera {
    /// Lidar -> camera.
    pub cam_from_lidar: Pose,
    /// Pinhole camera matrix (last row `[0, 0, 1]`).
    pub k: Matrix3<f64>,
    /// Image width (px).
    pub width: u32,
    /// Image height (px).
    pub height: u32,
}

/// The four transforms of the nuScenes chain.
#[derive(Debug, Clone, Copy)]
pub struct NuScenesChain {
    /// LIDAR_TOP calibrated_sensor: lidar -> ego.
    pub ego_from_lidar: Pose,
    /// Ego pose at the lidar timestamp.
    pub global_from_ego_at_lidar: Pose,
    /// Ego pose at the camera timestamp.
    pub global_from_ego_at_cam: Pose,
    /// CAM_FRONT calibrated_sensor: camera -> ego.
    pub ego_from_cam: Pose,
}

/// The widest or tallest image a camera may have: 16k px a side (nuScenes' is 1600x900; a
/// 16384 x 16384 depth map is 1 GiB of f32).
pub const MAX_IMAGE_SIDE: u32 = 16_384;

fn check_size(width: u32, height: u32, context: &str) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(FusionError::ZeroSizeImage { width, height, context: context.to_string() });
    }
    if width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(FusionError::ImageTooLarge { width, height, max: MAX_IMAGE_SIDE, context: context.to_string() });
    }
    Ok(())
}

fn check_intrinsics(k: &Matrix3<f64>, context: &str) -> Result<()> {
    let bad =
        |reason: &str| Err(FusionError::InvalidIntrinsics { context: context.to_string(), reason: reason.into() });
    if k.iter().any(|v| !v.is_finite()) {
        return bad("non-finite entry");
    }
    if k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(2, 2)] != 1.0 {
        return bad("last row must be [0, 0, 1]");
    }
    if k[(0, 0)] <= 0.0 || k[(1, 1)] <= 0.0 {
        return bad("focal lengths must be positive");
    }
    Ok(())
}

impl LidarToCamera {
    /// The nuScenes chain, composed right to left.
    pub fn nuscenes(chain: &NuScenesChain, k: Matrix3<f64>, width: u32, height: u32) -> Result<Self> {
        check_size(width, height, "")?;
        check_intrinsics(&k, "")?;
        let cam_from_ego = maxv1_data::geometry::cam_from_ego_at(
            &chain.ego_from_cam,
            &chain.global_from_ego_at_cam,
            &chain.global_from_ego_at_lidar,
        );
        let cam_from_lidar = cam_from_ego * chain.ego_from_lidar;
        Ok(LidarToCamera { cam_from_lidar, k, width, height })
    }

    /// The chain of a resolved nuScenes keyframe sample (CAM_FRONT and LIDAR_TOP).
    pub fn from_sample(s: &KeyframeSample) -> Result<Self> {
        let context = format!(" of sample '{}'", s.token);
        let cam = &s.cam_front;
        let k = cam.intrinsic.ok_or_else(|| FusionError::InvalidIntrinsics {
            context: context.clone(),
            reason: "CAM_FRONT calibration has no camera matrix".into(),
        })?;
        check_size(cam.width, cam.height, &context)?;
        check_intrinsics(&k, &context)?;
        let chain = NuScenesChain {
            ego_from_lidar: s.lidar_top.ego_from_sensor,
            global_from_ego_at_lidar: s.lidar_top.global_from_ego,
            global_from_ego_at_cam: cam.global_from_ego,
            ego_from_cam: cam.ego_from_sensor,
        };
        Self::nuscenes(&chain, k, cam.width, cam.height)
    }

    /// A plain rig: a 4x4 `cam_from_lidar` extrinsic (rigid) and a 3x3 intrinsic (VoD, KITTI).
    pub fn from_matrices(cam_from_lidar: &Matrix4<f64>, k: Matrix3<f64>, width: u32, height: u32) -> Result<Self> {
        check_size(width, height, "")?;
        check_intrinsics(&k, "")?;
        let bad = |reason: String| FusionError::NonInvertiblePose { context: " (cam_from_lidar)".into(), reason };
        if cam_from_lidar.iter().any(|v| !v.is_finite()) {
            return Err(bad("non-finite entry".into()));
        }
        let bottom = cam_from_lidar.fixed_view::<1, 4>(3, 0);
        if (bottom - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)).abs().max() > 1e-9 {
            return Err(bad(format!("last row is {bottom}, expected [0, 0, 0, 1]")));
        }
        let r: Matrix3<f64> = cam_from_lidar.fixed_view::<3, 3>(0, 0).into();
        let det = r.determinant();
        if det.abs() < 1e-9 {
            return Err(bad(format!("rotation block is singular (det {det:.3e})")));
        }
        let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
        if ortho > 1e-6 || det < 0.0 {
            return Err(bad(format!("rotation block is not a rotation (|R^T R - I| = {ortho:.3e}, det {det:.6})")));
        }
        let t = cam_from_lidar.fixed_view::<3, 1>(0, 3);
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        Ok(LidarToCamera {
            cam_from_lidar: Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rot),
            k,
            width,
            height,
        })
    }

    /// `K [R | t]`: lidar point (homogeneous) -> `(x', y', z')` with `z'` the camera z.
    pub fn projection_matrix(&self) -> Matrix3x4<f64> {
        let m = self.cam_from_lidar.to_homogeneous();
        self.k * m.fixed_view::<3, 4>(0, 0)
    }
}
