//! View-of-Delft and Oxford RobotCar on small fixtures in the real formats, written by the
//! generators below: ground truth against hand-computed values, and clear errors on bad input.

use std::f64::consts::{FRAC_PI_2, PI};
use std::path::Path;

use image::{GrayImage, Luma, RgbImage};
use maxv1_data::DataError;
use maxv1_data::robotcar::{self, Crop, RobotCarOptions, demosaic_gbrg, demosaic_gbrg_f32, robotcar_index};
use maxv1_data::vod::{VodOptions, VodPoses, VodSplit, read_kitti_calib, vod_index};
use maxv1_data::waypoints::{CategoryRule, CategoryThresholds, HeadingCategory};
use nalgebra::{Matrix4, Rotation3, Vector3};

// ---- View-of-Delft generator -------------------------------------------------------------

/// `odomToCamera` (camera -> odom) of a camera at `(x, y)` on the ground, 1.5 m up, heading
/// `yaw` (odom x forward, y left, z up; camera x right, y down, z forward).
fn odom_from_cam(x: f64, y: f64, yaw: f64) -> Matrix4<f64> {
    // Columns: camera axes in odom coordinates.
    let (s, c) = yaw.sin_cos();
    let cam_x = Vector3::new(s, -c, 0.0); // right
    let cam_y = Vector3::new(0.0, 0.0, -1.0); // down
    let cam_z = Vector3::new(c, s, 0.0); // forward
    let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[cam_x, cam_y, cam_z]));
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m[(0, 3)] = x;
    m[(1, 3)] = y;
    m[(2, 3)] = 1.5;
    m
}

fn write_vod_frame(root: &Path, part: &str, frame: u32, pose: &Matrix4<f64>) {
    write_vod_frame_poses(root, part, frame, pose, Some(pose));
}

/// A frame whose odometry and UTM poses differ (`utm: None`: a file without `UTMToCamera`).
fn write_vod_frame_poses(root: &Path, part: &str, frame: u32, odom: &Matrix4<f64>, utm: Option<&Matrix4<f64>>) {
    let dir = root.join("lidar").join(part);
    for sub in ["image_2", "velodyne", "calib", "pose"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    let id = format!("{frame:05}");
    let row = |m: &Matrix4<f64>| (0..16).map(|i| m[(i / 4, i % 4)].to_string()).collect::<Vec<_>>().join(", ");
    let mut pose_text = format!("{{\"odomToCamera\": [{}]}}\n{{\"mapToCamera\": [{}]}}\n", row(odom), row(odom));
    if let Some(utm) = utm {
        pose_text += &format!("{{\"UTMToCamera\": [{}]}}\n", row(utm));
    }
    std::fs::write(dir.join("pose").join(format!("{id}.json")), pose_text).unwrap();
    std::fs::write(
        dir.join("calib").join(format!("{id}.txt")),
        "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nP1: 1 0 0 0 0 1 0 0 0 0 1 0\nP2: 1495.4 0 961.3 0 0 1495.4 624.9 0 0 0 1 0\nP3: 1 0 0 0 0 1 0 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0.1 0 0 -1 -0.2 1 0 0 -0.3\nTr_imu_to_velo: 1 0 0 0 0 1 0 0 0 0 1 0\n",
    )
    .unwrap();
    RgbImage::new(8, 5).save(dir.join("image_2").join(format!("{id}.jpg"))).unwrap();
    std::fs::write(dir.join("velodyne").join(format!("{id}.bin")), [0u8; 32]).unwrap();
}

#[test]
fn vod_straight_drive_and_sequence_gap() {
    let d = tempfile::tempdir().unwrap();
    // Sequence A: frames 0..60 at 1 m per frame (10 m/s, 10 Hz) heading 30 deg; a gap; sequence B.
    let yaw = 30f64.to_radians();
    for n in 0..60u32 {
        let s = n as f64;
        write_vod_frame(d.path(), "training", n, &odom_from_cam(100.0 + s * yaw.cos(), 50.0 + s * yaw.sin(), yaw));
    }
    for n in 70..80u32 {
        write_vod_frame(d.path(), "training", n, &odom_from_cam(0.0, 0.0, 0.0));
    }
    let recs = vod_index(d.path(), &VodOptions::default()).unwrap();
    assert_eq!(recs.len(), 70);
    let r0 = &recs[0];
    assert_eq!(
        (r0.dataset, r0.sample_token.as_str(), r0.scene.as_str()),
        (maxv1_data::Dataset::Vod, "00000", "vod-00000")
    );
    assert_eq!(r0.image, "lidar/training/image_2/00000.jpg");
    assert_eq!(r0.lidar, "lidar/training/velodyne/00000.bin");
    for k in 0..10 {
        // 0.5 s = 5 frames = 5 m straight ahead, in x forward / y left.
        assert!((r0.waypoints[k][0] - 5.0 * (k + 1) as f64).abs() < 1e-9, "{:?}", r0.waypoints[k]);
        assert!(r0.waypoints[k][1].abs() < 1e-9);
    }
    assert_eq!(r0.category, HeadingCategory::Straight);
    assert!(r0.valid.iter().all(|&v| v));
    // Frame 40 sees 19 more frames of its sequence: steps 0..3 (frames 45, 50, 55) only.
    let r40 = &recs[40];
    assert_eq!(r40.valid, [true, true, true, false, false, false, false, false, false, false]);
    assert_eq!(r40.waypoints[3], [0.0, 0.0]);
    // The gap starts a new sequence; a still camera is `wait`.
    let b = recs.iter().find(|r| r.sample_token == "00070").unwrap();
    assert_eq!(b.scene, "vod-00070");
    assert_eq!(b.category, HeadingCategory::Wait);
    assert!(b.valid[0] && !b.valid[1]);
}

#[test]
fn vod_left_turn_and_odometry_reset() {
    let d = tempfile::tempdir().unwrap();
    let r = 20.0;
    let ds = 0.8; // m per frame
    for n in 0..70u32 {
        let th = n as f64 * ds / r;
        write_vod_frame(d.path(), "testing", n, &odom_from_cam(r * th.sin(), r * (1.0 - th.cos()), th));
    }
    // Frame 70 follows in number but the odometry restarts: a new sequence.
    write_vod_frame(d.path(), "testing", 70, &odom_from_cam(500.0, 0.0, 0.0));
    let recs = vod_index(d.path(), &VodOptions { split: VodSplit::Testing, ..VodOptions::default() }).unwrap();
    let r10 = &recs[10];
    for k in 0..10 {
        let dth = 5.0 * (k + 1) as f64 * ds / r;
        assert!((r10.waypoints[k][0] - r * dth.sin()).abs() < 1e-9, "{k}: {:?}", r10.waypoints[k]);
        assert!((r10.waypoints[k][1] - r * (1.0 - dth.cos())).abs() < 1e-9, "{k}: {:?}", r10.waypoints[k]);
    }
    assert_eq!(r10.category, HeadingCategory::Left);
    // By the heading rule too: by 3 s (30 frames) the car has turned 30 x 0.8 m / 20 m = 1.2 rad
    // (68.75 deg).
    let heading = CategoryThresholds { rule: CategoryRule::Heading, ..CategoryThresholds::default() };
    let by_heading =
        vod_index(d.path(), &VodOptions { split: VodSplit::Testing, thresholds: heading, ..VodOptions::default() })
            .unwrap();
    assert_eq!(by_heading[10].category, HeadingCategory::Left);
    let strict = CategoryThresholds { heading_deg: 69.0, ..heading };
    let by_strict =
        vod_index(d.path(), &VodOptions { split: VodSplit::Testing, thresholds: strict, ..VodOptions::default() })
            .unwrap();
    assert_eq!(by_strict[10].category, HeadingCategory::Straight, "68.75 deg is under 69");
    assert_eq!(recs[70].scene, "vod-00070");
    assert!(!recs[69].valid[0]);
    // The training part is missing: asking for it is an error naming the folder.
    let e = vod_index(d.path(), &VodOptions { split: VodSplit::Training, ..VodOptions::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("lidar/training/pose"), "{e}");
}

#[test]
fn vod_waypoints_come_from_utm_poses_and_survive_odometry_restarts() {
    let d = tempfile::tempdir().unwrap();
    // The true drive: 1 m a frame along a 40 m circle to the left. UTM = that drive placed at a
    // real UTM position and rotated 30 deg; odometry = the same, restarting at frame 30.
    let (r, ds) = (40.0, 1.0);
    let truth = |n: u32| {
        let th = n as f64 * ds / r;
        odom_from_cam(r * th.sin(), r * (1.0 - th.cos()), th)
    };
    let mut utm_from_odom = Matrix4::identity();
    utm_from_odom.fixed_view_mut::<3, 3>(0, 0).copy_from(Rotation3::from_axis_angle(&Vector3::z_axis(), 0.52).matrix());
    (utm_from_odom[(0, 3)], utm_from_odom[(1, 3)]) = (594_000.0, 5_763_000.0);
    let reset = truth(30).try_inverse().unwrap();
    for n in 0..60u32 {
        let odom = if n < 30 { truth(n) } else { reset * truth(n) };
        write_vod_frame_poses(d.path(), "testing", n, &odom, Some(&(utm_from_odom * truth(n))));
    }
    let opts = VodOptions { split: VodSplit::Testing, ..VodOptions::default() };
    let utm = vod_index(d.path(), &opts).unwrap();
    let odom = vod_index(d.path(), &VodOptions { poses: VodPoses::Odometry, ..opts.clone() }).unwrap();
    // Frame 9 sees 5..50 frames ahead: across the restart, its whole future is there in UTM.
    let (u, o) = (&utm[9], &odom[9]);
    assert!(u.valid.iter().all(|&v| v), "{:?}", u.valid);
    for k in 0..10 {
        let dth = 5.0 * (k + 1) as f64 * ds / r;
        assert!((u.waypoints[k][0] - r * dth.sin()).abs() < 1e-6, "{k}: {:?}", u.waypoints[k]);
        assert!((u.waypoints[k][1] - r * (1.0 - dth.cos())).abs() < 1e-6, "{k}: {:?}", u.waypoints[k]);
    }
    // Odometry: the restart ends the sequence, so steps past frame 29 are missing; before it the
    // two agree (a rigid change of world frame does not move ego-centric waypoints).
    assert_eq!(o.valid, [true, true, true, true, false, false, false, false, false, false]);
    assert!(
        (o.waypoints[0][0] - u.waypoints[0][0]).abs() < 1e-6 && (o.waypoints[0][1] - u.waypoints[0][1]).abs() < 1e-6
    );
    let valid = |recs: &[maxv1_data::index::IndexRecord]| {
        recs.iter().map(|r| r.valid.iter().filter(|&&v| v).count()).sum::<usize>()
    };
    assert!(valid(&utm) > valid(&odom), "{} vs {}", valid(&utm), valid(&odom));
    // A frame without a UTM pose is refused by name (the command line points at the odometry
    // option).
    write_vod_frame_poses(d.path(), "testing", 60, &truth(60), None);
    let e = vod_index(d.path(), &opts).unwrap_err();
    assert!(matches!(&e, DataError::MissingPose { path, poses: VodPoses::Utm } if path.ends_with("00060.json")), "{e}");
    assert!(e.to_string().contains("00060.json: no UTMToCamera object"), "{e}");
    // The odometry index reads the new frame (its pose jumps back past the restart, so it is a
    // sequence of its own) and leaves the others as they were.
    let again = vod_index(d.path(), &VodOptions { poses: VodPoses::Odometry, ..opts }).unwrap();
    assert_eq!((again.len(), &again[..odom.len()]), (odom.len() + 1, &odom[..]));
    assert_eq!(again[odom.len()].valid, [false; 10]);
}

#[test]
fn vod_bad_input_is_named() {
    let d = tempfile::tempdir().unwrap();
    for n in 0..12u32 {
        write_vod_frame(d.path(), "training", n, &odom_from_cam(n as f64, 0.0, 0.0));
    }
    let calib = read_kitti_calib(&d.path().join("lidar/training/calib/00003.txt")).unwrap();
    assert_eq!(calib.p2[(0, 0)], 1495.4);
    assert_eq!(calib.cam_from_lidar[(2, 0)], 1.0);
    assert_eq!(calib.cam_from_lidar[(3, 3)], 1.0);
    let pose = d.path().join("lidar/training/pose/00004.json");
    std::fs::write(&pose, "{\"odomToCamera\": [1, 2, 3\n").unwrap();
    let e = vod_index(d.path(), &VodOptions::default()).unwrap_err().to_string();
    assert!(e.contains("00004.json") && e.contains("line 1"), "{e}");
    std::fs::write(&pose, "{\"mapToCamera\": [1]}\n").unwrap();
    let odometry = VodOptions { poses: VodPoses::Odometry, ..VodOptions::default() };
    let e = vod_index(d.path(), &odometry).unwrap_err().to_string();
    assert!(e.contains("00004.json") && e.contains("no odomToCamera"), "{e}");
    std::fs::write(&pose, "{\"UTMToCamera\": [1, 0, 0]}\n").unwrap();
    let e = vod_index(d.path(), &VodOptions::default()).unwrap_err().to_string();
    assert!(e.contains("UTMToCamera must be 16 finite numbers"), "{e}");
    write_vod_frame(d.path(), "training", 4, &odom_from_cam(4.0, 0.0, 0.0));
    std::fs::remove_file(d.path().join("lidar/training/image_2/00007.jpg")).unwrap();
    let e = vod_index(d.path(), &VodOptions::default()).unwrap_err().to_string();
    assert!(e.contains("missing file") && e.contains("00007.jpg"), "{e}");
    std::fs::write(d.path().join("lidar/training/calib/00003.txt"), "P2: 1 2 3\n").unwrap();
    let e = read_kitti_calib(&d.path().join("lidar/training/calib/00003.txt")).unwrap_err().to_string();
    assert!(e.contains("Tr_velo_to_cam") || e.contains("12"), "{e}");
    assert!(vod_index(d.path(), &VodOptions { frame_rate: 7.0, check_files: false, ..VodOptions::default() }).is_err());
    for rate in [f64::INFINITY, f64::NAN, 0.0, -2.0, 1e6] {
        let e = vod_index(d.path(), &VodOptions { frame_rate: rate, check_files: false, ..VodOptions::default() })
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame_rate") && e.contains("2..=1000"), "{rate}: {e}");
    }
}

// ---- Oxford RobotCar generator -----------------------------------------------------------

const T0: i64 = 1_418_381_798_000_000;

/// INS rows at 50 Hz along `pose(t) -> (northing, easting, yaw)` for `secs` seconds.
fn write_ins(root: &Path, secs: f64, pose: impl Fn(f64) -> (f64, f64, f64)) {
    std::fs::create_dir_all(root.join("gps")).unwrap();
    let mut s = robotcar::INS_COLUMNS.join(",") + "\n";
    for i in 0..=(secs * 50.0) as i64 {
        let t = i as f64 / 50.0;
        let (n, e, yaw) = pose(t);
        s += &format!(
            "{},INS_SOLUTION_GOOD,51.76,-1.26,110.0,{n},{e},-110.0,30U,0,0,0,0.01,-0.02,{yaw}\n",
            T0 + i * 20_000
        );
    }
    std::fs::write(root.join("gps/ins.csv"), s).unwrap();
}

/// Images every 1/16 s (as the stereo camera), each a tiny Bayer PNG.
fn write_images(root: &Path, secs: f64) -> Vec<i64> {
    std::fs::create_dir_all(root.join("stereo/centre")).unwrap();
    let stamps: Vec<i64> = (0..(secs * 16.0) as i64).map(|i| T0 + 7_000 + i * 62_500).collect();
    let mut list = String::new();
    for &t in &stamps {
        list += &format!("{t} 1\n");
        GrayImage::from_pixel(8, 6, Luma([90])).save(root.join(format!("stereo/centre/{t}.png"))).unwrap();
    }
    std::fs::write(root.join("stereo.timestamps"), list).unwrap();
    stamps
}

#[test]
fn robotcar_straight_east_and_right_turn() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("2014-12-12-10-45-15");
    // Heading east (yaw pi/2) at 8 m/s.
    write_ins(&root, 12.0, |t| (5_735_000.0, 620_000.0 + 8.0 * t, FRAC_PI_2));
    write_images(&root, 12.0);
    let recs = robotcar_index(&root, &RobotCarOptions::default()).unwrap();
    assert_eq!(recs[0].scene, "2014-12-12-10-45-15");
    assert_eq!(recs[0].image, format!("stereo/centre/{}.png", T0 + 7_000));
    // Kept at least 0.5 s apart.
    assert!(recs.windows(2).all(|w| w[1].timestamp - w[0].timestamp >= 500_000));
    for k in 0..10 {
        assert!((recs[0].waypoints[k][0] - 4.0 * (k + 1) as f64).abs() < 1e-6, "{:?}", recs[0].waypoints[k]);
        assert!(recs[0].waypoints[k][1].abs() < 1e-6);
    }
    assert!(recs[0].valid.iter().all(|&v| v));
    // Near the end of the INS, the future is masked.
    assert!(!recs.last().unwrap().valid[9]);

    // A clockwise circle (yaw from north towards east grows): a right turn, y < 0.
    let root = d.path().join("turn");
    let (v, w) = (6.0, 0.2); // m/s, rad/s -> radius 30 m
    let r = v / w;
    write_ins(&root, 8.0, |t| (r * (w * t).sin(), r * (1.0 - (w * t).cos()), w * t));
    write_images(&root, 8.0);
    let recs = robotcar_index(&root, &RobotCarOptions { interval_s: 0.0, ..RobotCarOptions::default() }).unwrap();
    let rec = &recs[0];
    for k in 0..5 {
        // Relative heading change over 0.5 (k+1) s: forward r sin(dth), left -r (1 - cos(dth)).
        let dth = w * 0.5 * (k + 1) as f64;
        assert!((rec.waypoints[k][0] - r * dth.sin()).abs() < 2e-3, "{k}: {:?}", rec.waypoints[k]);
        assert!((rec.waypoints[k][1] + r * (1.0 - dth.cos())).abs() < 2e-3, "{k}: {:?}", rec.waypoints[k]);
    }
    assert_eq!(rec.category, HeadingCategory::Right);
    // By the heading rule: 0.2 rad/s for 3 s is 34 deg to the right.
    let heading =
        CategoryThresholds { rule: CategoryRule::Heading, heading_deg: 34.0, ..CategoryThresholds::default() };
    let opts = RobotCarOptions { interval_s: 0.0, thresholds: heading, ..RobotCarOptions::default() };
    assert_eq!(robotcar_index(&root, &opts).unwrap()[0].category, HeadingCategory::Right);
    let opts = RobotCarOptions { thresholds: CategoryThresholds { heading_deg: 35.0, ..heading }, ..opts };
    assert_eq!(robotcar_index(&root, &opts).unwrap()[0].category, HeadingCategory::Straight, "34.4 deg is under 35");
}

#[test]
fn robotcar_heading_wraps_around_north() {
    // Yaw going from +179 deg to -179 deg between two rows is a 2 deg turn, not 358.
    let rows = [
        robotcar::InsRow { timestamp: 0, northing: 0.0, easting: 0.0, yaw: 179f64.to_radians() },
        robotcar::InsRow { timestamp: 1_000_000, northing: 0.0, easting: 0.0, yaw: -179f64.to_radians() },
    ];
    let mid = robotcar::interpolate(&rows, 500_000).unwrap();
    assert!((mid.yaw.rem_euclid(2.0 * PI) - PI).abs() < 1e-9, "{}", mid.yaw);
    assert!(robotcar::interpolate(&rows, 1_000_001).is_none());
    assert!(robotcar::interpolate(&rows, -1).is_none());
}

#[test]
fn robotcar_bad_input_is_named() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().to_path_buf();
    write_ins(&root, 3.0, |t| (10.0 * t, 0.0, 0.0));
    let stamps = write_images(&root, 3.0);
    // Missing image.
    std::fs::remove_file(root.join(format!("stereo/centre/{}.png", stamps[0]))).unwrap();
    let e = robotcar_index(&root, &RobotCarOptions::default()).unwrap_err().to_string();
    assert!(e.contains("missing file") && e.contains(&stamps[0].to_string()), "{e}");
    // Missing column.
    let ins = root.join("gps/ins.csv");
    let text = std::fs::read_to_string(&ins).unwrap();
    std::fs::write(&ins, text.replacen(",yaw\n", ",heading\n", 1)).unwrap();
    let e = robotcar_index(&root, &RobotCarOptions::default()).unwrap_err().to_string();
    assert!(e.contains("ins.csv") && e.contains("missing column 'yaw'"), "{e}");
    // Unsorted timestamps.
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines.swap(5, 6);
    std::fs::write(&ins, lines.join("\n") + "\n").unwrap();
    let e = robotcar_index(&root, &RobotCarOptions::default()).unwrap_err().to_string();
    assert!(e.contains("row 7") && e.contains("does not increase"), "{e}");
    // A non-numeric value.
    std::fs::write(
        &ins,
        text.replacen(",INS_SOLUTION_GOOD,51.76,-1.26,110.0,0,", ",INS_SOLUTION_GOOD,51.76,-1.26,110.0,north,", 1),
    )
    .unwrap();
    let e = robotcar_index(&root, &RobotCarOptions::default()).unwrap_err().to_string();
    assert!(e.contains("row 2") && e.contains("'northing' is not a number"), "{e}");
    std::fs::write(root.join("stereo.timestamps"), "12 1\n11 1\n").unwrap();
    let e = robotcar::read_stereo_timestamps(&root.join("stereo.timestamps")).unwrap_err().to_string();
    assert!(e.contains("line 2"), "{e}");
    // Timestamps at the i64 extremes would wrap into far-away "valid" waypoints.
    std::fs::write(root.join("stereo.timestamps"), format!("1 1\n{} 1\n", i64::MAX)).unwrap();
    let e = robotcar::read_stereo_timestamps(&root.join("stereo.timestamps")).unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains(&i64::MAX.to_string()) && e.contains("0..=9007199254740992"), "{e}");
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let last = lines.len() - 1;
    let tail = lines[last].split_once(',').unwrap().1.to_string();
    lines[last] = format!("{},{tail}", i64::MAX);
    std::fs::write(&ins, lines.join("\n") + "\n").unwrap();
    let e = robotcar::read_ins(&ins).unwrap_err().to_string();
    assert!(e.contains("ins.csv") && e.contains(&format!("row {}", last + 1)) && e.contains("outside"), "{e}");
}

// ---- Demosaicing -------------------------------------------------------------------------

#[test]
fn demosaic_uniform_colour_and_sdk_reference() {
    // A uniform scene of colour (200, 100, 50) seen through a GBRG mosaic demosaics back to it.
    let raw = GrayImage::from_fn(12, 8, |x, y| {
        Luma([match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 100,
            (0, 1) => 50,
            _ => 200,
        }])
    });
    let rgb = demosaic_gbrg(&raw);
    for y in 1..7 {
        for x in 1..11 {
            assert_eq!(rgb.get_pixel(x, y).0, [200, 100, 50], "({x}, {y})");
        }
    }
    // Against colour-demosaicing's bilinear demosaicing (the SDK's), on random Bayer data,
    // including the borders.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let raw = image::open(dir.join("robotcar_bayer_gbrg.png")).unwrap().into_luma8();
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("robotcar_bayer_gbrg_rgb.json")).unwrap()).unwrap();
    let planes = demosaic_gbrg_f32(&raw);
    for y in 0..8usize {
        for x in 0..10usize {
            for c in 0..3 {
                let want = reference["rgb"][y][x][c].as_f64().unwrap();
                let got = planes[c][y * 10 + x] as f64;
                assert!((got - want).abs() < 1e-4, "({x}, {y}) channel {c}: {got} vs {want}");
            }
        }
    }
}

#[test]
fn crop_keeps_the_top_16_9() {
    let img = RgbImage::from_fn(1280, 960, |_, y| image::Rgb([(y / 4) as u8, 0, 0]));
    let c = robotcar::crop_to_aspect(&img, &Crop::default());
    assert_eq!(c.dimensions(), (1280, 720));
    assert_eq!(c.get_pixel(0, 0).0[0], 0); // the top row is kept, the bonnet rows are gone
    let centred = robotcar::crop_to_aspect(&img, &Crop { top_fraction: 0.5, ..Crop::default() });
    assert_eq!(centred.get_pixel(0, 0).0[0], 30); // 120 rows removed from the top
}

#[test]
fn centre_camera_matrix_follows_the_crop() {
    let k = robotcar::centre_camera_matrix(&Crop::default());
    assert_eq!((k[(0, 0)], k[(0, 2)], k[(1, 2)]), (983.044006, 643.646973, 493.378998));
    // 240 rows removed, half of them from the top: the principal point moves up 120 rows.
    let k = robotcar::centre_camera_matrix(&Crop { top_fraction: 0.5, ..Crop::default() });
    assert!((k[(1, 2)] - (493.378998 - 120.0)).abs() < 1e-9);
}

// ---- What the model and the pictures see ---------------------------------------------------

fn record(dataset: maxv1_data::Dataset, image: &str) -> maxv1_data::index::IndexRecord {
    maxv1_data::index::IndexRecord {
        dataset,
        sample_token: "t".into(),
        scene: "s".into(),
        timestamp: 0,
        image: image.into(),
        lidar: String::new(),
        waypoints: [[0.0; 2]; 10],
        valid: [false; 10],
        category: HeadingCategory::Wait,
        description: String::new(),
        instruction: String::new(),
        frame: Default::default(),
    }
}

#[test]
fn a_robotcar_record_loads_demosaiced_and_cropped_others_as_stored() {
    let d = tempfile::tempdir().unwrap();
    // A GBRG mosaic of one colour (R 200, G 100, B 50): demosaiced, every pixel has it back.
    let raw = GrayImage::from_fn(32, 24, |x, y| {
        Luma([match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 100,
            (0, 1) => 50,
            _ => 200,
        }])
    });
    raw.save(d.path().join("raw.png")).unwrap();
    let rc = record(maxv1_data::Dataset::Robotcar, "raw.png").load_image(d.path()).unwrap();
    assert_eq!(rc.dimensions(), (32, 18));
    assert_eq!(rc.get_pixel(7, 9).0, [200, 100, 50]);
    // The same file as a VoD or nuScenes image is taken as stored: grey.
    let vod = record(maxv1_data::Dataset::Vod, "raw.png").load_image(d.path()).unwrap();
    assert_eq!(vod.dimensions(), (32, 24));
    assert_eq!(vod.get_pixel(1, 1).0, [100, 100, 100]);
    let e = record(maxv1_data::Dataset::Robotcar, "missing.png").load_image(d.path()).unwrap_err().to_string();
    assert!(e.contains("missing.png"), "{e}");
}

#[test]
fn vod_camera_height_from_the_road_in_the_lidar() {
    use maxv1_data::pointcloud::{PointCloud, PointLayout};
    use maxv1_data::vod::{KittiCalib, calib_of, camera_height};
    // Lidar x forward, y left, z up, 0.4 m above the camera and 0.3 m behind it; the road 1.62 m
    // below the camera; a car (2 m of points, up to 1.5 m high) 10 m ahead.
    let mut cam_from_lidar = Matrix4::zeros();
    cam_from_lidar[(0, 1)] = -1.0;
    cam_from_lidar[(1, 2)] = -1.0;
    cam_from_lidar[(2, 0)] = 1.0;
    (cam_from_lidar[(1, 3)], cam_from_lidar[(2, 3)], cam_from_lidar[(3, 3)]) = (-0.4, -0.3, 1.0);
    let calib = KittiCalib { p2: nalgebra::Matrix3x4::identity(), cam_from_lidar };
    let mut data = Vec::new();
    for i in 0..400 {
        let (x, y) = (3.0 + 0.08 * i as f32, -1.5 + 0.0075 * i as f32);
        data.extend([x, y, -2.02, 0.5]); // road: 1.62 m below the camera = 2.02 m below the lidar
    }
    for i in 0..60 {
        data.extend([10.0, -0.8 + 0.02 * i as f32, -2.0 + 0.04 * i as f32, 0.5]); // the car's back
    }
    let cloud = PointCloud { layout: PointLayout::Kitti, data };
    let h = camera_height(&cloud, &calib).unwrap();
    assert!((h - 1.62).abs() < 1e-6, "{h}");
    // No road ahead (everything behind the camera): no height.
    let behind = PointCloud { layout: PointLayout::Kitti, data: [-5.0, 0.0, -1.2, 0.5].repeat(100) };
    assert_eq!(camera_height(&behind, &calib), None);
    assert_eq!(calib_of("lidar/training/image_2/00042.jpg").unwrap(), Path::new("lidar/training/calib/00042.txt"));
    assert_eq!(calib_of("00042.jpg"), None);
}
