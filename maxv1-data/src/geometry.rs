//! Rigid transforms with their frames in their names (`global_from_ego` maps ego points to the
//! global frame); composition reads right to left: `ego_from_lidar = inv(global_from_ego) * ...`.

use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `parent_from_child`, in f64.
pub type Pose = Isometry3<f64>;

/// The transform of a nuScenes record: quaternion `[w, x, y, z]` and translation, child -> parent.
///
/// Returns `None` for a zero or non-finite quaternion; a non-unit one is normalised, as the
/// devkit's `pyquaternion.Quaternion` does.
pub fn pose_from_wxyz(translation: [f64; 3], rotation: [f64; 4]) -> Option<Pose> {
    let [w, x, y, z] = rotation;
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !(n.is_finite() && n > 1e-12) || translation.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(Isometry3::from_parts(Translation3::from(Vector3::from(translation)), UnitQuaternion::from_quaternion(q)))
}

/// `[w, x, y, z]` of a unit quaternion, the nuScenes order.
pub fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// A pose on the ground plane at height `z` with heading `yaw` (rad, counter-clockwise from x).
pub fn planar_pose(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw))
}

/// A 3x3 row-major camera matrix from the table's nested list; `None` unless it is 3x3 and finite.
pub fn intrinsic_from_rows(rows: &[Vec<f64>]) -> Option<Matrix3<f64>> {
    if rows.len() != 3 || rows.iter().any(|r| r.len() != 3 || r.iter().any(|v| !v.is_finite())) {
        return None;
    }
    Some(Matrix3::from_fn(|r, c| rows[r][c]))
}

/// The camera frame from the ego frame at another sensor's time: camera <- ego at the camera
/// time <- global <- ego at the other sensor's time (nuscenes-devkit
/// `NuScenesExplorer.map_pointcloud_to_image`, after its first step, sensor -> ego). Cameras and
/// LiDAR fire at different instants, so the ego moved between them; the chain goes through the
/// global frame to carry that motion.
pub fn cam_from_ego_at(ego_from_cam: &Pose, global_from_ego_at_cam: &Pose, global_from_ego_at_other: &Pose) -> Pose {
    ego_from_cam.inverse() * global_from_ego_at_cam.inverse() * global_from_ego_at_other
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nuscenes_lidar_calibration_points_x_right() {
        // LIDAR_TOP of n015: about -90 deg yaw, so the lidar's +y axis points along ego +x.
        let ego_from_lidar = crate::nuscenes::calibration::ego_from_lidar_top();
        let fwd = ego_from_lidar.rotation * Vector3::y();
        assert!(fwd.x > 0.99, "{fwd:?}");
        let right = ego_from_lidar.rotation * Vector3::x();
        assert!(right.y < -0.99, "{right:?}");
    }

    #[test]
    fn zero_quaternion_is_rejected() {
        assert!(pose_from_wxyz([0.0; 3], [0.0; 4]).is_none());
        assert!(pose_from_wxyz([f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]).is_none());
    }
}
