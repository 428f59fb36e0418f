//! Every failure is a typed error that names the file, token or matrix.

use maxv1_data::pointcloud::{PointLayout, Points, map_points, read_points};
use maxv1_fusion::FusionError;
use maxv1_fusion::camera::{LidarToCamera, NuScenesChain};
use nalgebra::{Matrix3, Matrix4};

fn k() -> Matrix3<f64> {
    Matrix3::new(100.0, 0.0, 50.0, 0.0, 100.0, 25.0, 0.0, 0.0, 1.0)
}

#[test]
fn missing_file_and_bad_length() {
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("nope.pcd.bin");
    let e = FusionError::from(read_points(&missing, PointLayout::NuScenes).unwrap_err()).to_string();
    assert!(e.contains("nope.pcd.bin"), "{e}");
    let bad = d.path().join("bad.bin");
    std::fs::write(&bad, [0u8; 18]).unwrap();
    for e in [read_points(&bad, PointLayout::Kitti).unwrap_err(), map_points(&bad, PointLayout::Kitti).unwrap_err()] {
        let e = FusionError::from(e).to_string();
        assert!(e.contains("bad.bin") && e.contains("18 bytes is not a multiple of 16"), "{e}");
    }
    // An empty sweep is valid and projects nothing.
    let empty = d.path().join("empty.bin");
    std::fs::write(&empty, []).unwrap();
    let m = map_points(&empty, PointLayout::Kitti).unwrap();
    assert_eq!((m.layout(), m.values().len()), (PointLayout::Kitti, 0));
}

#[test]
fn non_invertible_and_non_rigid_extrinsics() {
    let mut singular = Matrix4::identity();
    singular[(2, 2)] = 0.0;
    let e = LidarToCamera::from_matrices(&singular, k(), 100, 50).unwrap_err();
    assert!(matches!(e, FusionError::NonInvertiblePose { .. }) && e.to_string().contains("singular"), "{e}");
    let mut scaled = Matrix4::identity();
    scaled[(0, 0)] = 2.0;
    assert!(LidarToCamera::from_matrices(&scaled, k(), 100, 50).unwrap_err().to_string().contains("not a rotation"));
    let mut mirrored = Matrix4::identity();
    mirrored[(0, 0)] = -1.0;
    assert!(LidarToCamera::from_matrices(&mirrored, k(), 100, 50).is_err());
    let mut bottom = Matrix4::identity();
    bottom[(3, 0)] = 1.0;
    assert!(LidarToCamera::from_matrices(&bottom, k(), 100, 50).unwrap_err().to_string().contains("last row"));
    let mut nan = Matrix4::identity();
    nan[(0, 3)] = f64::NAN;
    assert!(LidarToCamera::from_matrices(&nan, k(), 100, 50).is_err());
}

#[test]
fn bad_intrinsics_and_zero_size() {
    let e = LidarToCamera::from_matrices(&Matrix4::identity(), k(), 0, 50).unwrap_err();
    assert!(matches!(e, FusionError::ZeroSizeImage { width: 0, height: 50, .. }), "{e}");
    // A calibrated size no camera has is refused before a 40 GB depth map is allocated.
    let e = LidarToCamera::from_matrices(&Matrix4::identity(), k(), 100_000, 100_000).unwrap_err();
    assert!(e.to_string().contains("100000x100000") && e.to_string().contains("16384 px a side"), "{e}");
    let mut skewed_row = k();
    skewed_row[(2, 0)] = 0.1;
    assert!(
        LidarToCamera::from_matrices(&Matrix4::identity(), skewed_row, 100, 50)
            .unwrap_err()
            .to_string()
            .contains("last row")
    );
    let mut zero_f = k();
    zero_f[(0, 0)] = 0.0;
    let chain = NuScenesChain {
        ego_from_lidar: Default::default(),
        global_from_ego_at_lidar: Default::default(),
        global_from_ego_at_cam: Default::default(),
        ego_from_cam: Default::default(),
    };
    let e = LidarToCamera::nuscenes(&chain, zero_f, 100, 50).unwrap_err();
    assert!(matches!(e, FusionError::InvalidIntrinsics { .. }) && e.to_string().contains("focal"), "{e}");
}

#[test]
fn plain_rig_matches_the_composed_chain() {
    // A 4x4 extrinsic built from a nuScenes-style chain gives the same projection matrix.
    let ego_from_lidar = maxv1_data::geometry::planar_pose(1.0, 0.0, 1.8, -std::f64::consts::FRAC_PI_2);
    let ego_from_cam = maxv1_data::geometry::pose_from_wxyz([1.7, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5]).unwrap();
    let pose = maxv1_data::geometry::planar_pose(500.0, 200.0, 0.0, 0.3);
    let chain =
        NuScenesChain { ego_from_lidar, global_from_ego_at_lidar: pose, global_from_ego_at_cam: pose, ego_from_cam };
    let a = LidarToCamera::nuscenes(&chain, k(), 100, 50).unwrap();
    let b = LidarToCamera::from_matrices(&a.cam_from_lidar.to_homogeneous(), k(), 100, 50).unwrap();
    assert!((a.projection_matrix() - b.projection_matrix()).abs().max() < 1e-12);
}
