//! End-to-end: `maxv1 metrics`, `maxv1 viz` and `maxv1 plot-l2` on a small synthetic world.

use std::path::{Path, PathBuf};

use maxv1_e2e::{maxv1, synth_and_index};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A five-scene world, its index and its oracle predictions.
fn oracle_world(d: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let (root, index) = synth_and_index(d, 5, 16, "128x72", 8).unwrap();
    let oracle = root.join("oracle.jsonl");
    (root, index, oracle)
}

/// `maxv1 metrics` of `pred` against `index` into `out` (with `extra` flags); the report.
fn metrics(pred: &Path, index: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let args = ["metrics", "--pred", s(pred), "--gt", s(index), "--out", s(out)];
    maxv1(&[&args[..], extra].concat()).unwrap();
    serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
}

#[test]
fn metrics_of_the_oracle_in_both_protocols() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, oracle) = oracle_world(d.path());
    // With collision from the world's annotations.
    let extra = ["--rescale", "--dataroot", s(&root), "--name", "oracle"];
    let r = metrics(&oracle, &index, &d.path().join("oracle.json"), &extra);
    for key in [
        "protocol",
        "n_samples",
        "n_failed",
        "l2_avg",
        "l2_max",
        "lambda_star",
        "rescaled",
        "collision",
        "collision_attribution",
        "by_category",
        "by_scene",
    ] {
        assert!(r.get(key).is_some(), "missing {key}");
    }
    assert_eq!(r["protocol"], "valid");
    assert_eq!(r["n_samples"], 80);
    assert!(r["l2_max"]["5s"].is_number());
    let lam = r["lambda_star"].as_f64().unwrap();
    assert!((lam - 1.0).abs() < 0.1, "the oracle drives at the right speed: {lam}");
    assert!(r["l2_avg"]["avg"].as_f64().unwrap() < 0.5);
    // The uniad protocol gives a lower 3 s figure (masked steps count as 0).
    let u = metrics(&oracle, &index, &d.path().join("uniad.json"), &["--protocol", "uniad"]);
    assert_eq!(u["protocol"], "uniad");
    assert!(u["l2_max"]["3s"].as_f64().unwrap() < r["l2_max"]["3s"].as_f64().unwrap());
    assert!(u["collision"].is_null());
    assert!(u["collision_attribution"].is_null());
}

#[test]
fn predictions_for_another_index_are_refused_with_counts_or_intersected() {
    let d = tempfile::tempdir().unwrap();
    let (root, _, oracle) = oracle_world(d.path());
    let val = d.path().join("val.jsonl");
    maxv1(&["prepare", "--dataroot", s(&root), "--version", "v1.0-synth", "--split", "val", "--out", s(&val)]).unwrap();
    let e = maxv1(&["metrics", "--pred", s(&oracle), "--gt", s(&val)]).unwrap_err().to_string();
    assert!(e.contains("64 predictions without ground truth") && e.contains("--allow-missing"), "{e}");
    let r = metrics(&oracle, &val, &d.path().join("val.json"), &["--allow-missing"]);
    assert_eq!((r["n_samples"].as_u64(), r["n_unmatched"].as_u64()), (Some(16), Some(64)), "{r}");
}

#[test]
fn viz_and_plot_draw_what_they_are_given() {
    let d = tempfile::tempdir().unwrap();
    let (root, index, oracle) = oracle_world(d.path());
    let pics = d.path().join("pics");
    let args = ["viz", "--index", s(&index), "--pred", s(&oracle), "--dataroot", s(&root), "--out", s(&pics)];
    maxv1(&[&args[..], &["--samples", "3"]].concat()).unwrap();
    let files: Vec<_> = std::fs::read_dir(&pics).unwrap().collect();
    assert_eq!(files.len(), 3);
    let img = image::open(files[0].as_ref().unwrap().path()).unwrap().to_rgb8();
    assert!(img.width() >= 640 && img.pixels().any(|p| p.0 == [255, 150, 20]), "ground truth drawn in orange");
    // The oracle next to the zero trajectory: two curves far apart.
    let records = maxv1_data::index::read_index(&index).unwrap();
    let zero_pred = d.path().join("zero.jsonl");
    let zero: Vec<_> = records
        .iter()
        .map(|r| maxv1_eval::predictions::PredictionRecord::new(&r.sample_token, &maxv1_eval::baselines::zero()))
        .collect();
    maxv1_eval::predictions::write_predictions(&zero_pred, &zero).unwrap();
    let (near, far) = (d.path().join("oracle.json"), d.path().join("zero.json"));
    metrics(&oracle, &index, &near, &[]);
    metrics(&zero_pred, &index, &far, &[]);
    let plot = d.path().join("l2.png");
    maxv1(&["plot-l2", "--report", s(&near), "--report", s(&far), "--out", s(&plot)]).unwrap();
    // Both curves are drawn (the first two series colours: green, orange), not only the axes.
    let img = image::open(&plot).unwrap().to_rgb8();
    let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    assert!(count([40, 200, 70]) > 100 && count([255, 150, 20]) > 100, "a curve is missing");
    let e = maxv1(&["plot-l2", "--report", s(&index), "--out", s(&plot)]).unwrap_err().to_string();
    assert!(e.contains("not a maxv1 metrics report"), "{e}");
}

#[test]
fn project_lidar_writes_npy_png_and_overlay() {
    let d = tempfile::tempdir().unwrap();
    let (root, index) = synth_and_index(d.path(), 2, 3, "320x180", 256).unwrap();
    let tok = maxv1_data::index::read_index(&index).unwrap()[1].sample_token.clone();
    let (npy, png, over) = (d.path().join("d.npy"), d.path().join("d.png"), d.path().join("o.png"));
    maxv1(&["project-lidar", "--dataroot", s(&root), "--sample", &tok, "--out", s(&npy), "--overlay", s(&over)])
        .unwrap();
    maxv1(&["project-lidar", "--dataroot", s(&root), "--sample", &tok, "--out", s(&png), "--d-max", "40"]).unwrap();
    let bytes = std::fs::read(&npy).unwrap();
    assert_eq!(&bytes[..6], b"\x93NUMPY");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    assert!(std::str::from_utf8(&bytes[10..10 + header_len]).unwrap().contains("(180, 320)"));
    let depths: Vec<f32> =
        bytes[10 + header_len..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    assert_eq!(depths.len(), 320 * 180);
    assert!(depths.iter().any(|&v| v > 1.0) && depths.iter().all(|&v| (0.0..=80.0).contains(&v)));
    let p = image::open(&png).unwrap().into_luma16();
    assert!(p.pixels().all(|v| v.0[0] <= 40 * 256) && p.pixels().any(|v| v.0[0] > 0));
    assert_eq!(image::open(&over).unwrap().width(), 320);
    let e = maxv1(&[
        "project-lidar",
        "--dataroot",
        s(&root),
        "--sample",
        "ffffffffffffffffffffffffffffffff",
        "--out",
        s(&npy),
    ])
    .unwrap_err()
    .to_string();
    assert!(e.contains("sample token 'ffffffffffffffffffffffffffffffff'") && e.contains("--sample"), "{e}");
}

/// A RobotCar traversal folder `dir/2014-12-10-18-10-50` whose INS (50 Hz from t = 1.418e15
/// us) heads north at `speed` m/s for `secs` seconds; `stereo/centre/` is made, empty.
fn robotcar_heading_north(dir: &Path, speed: f64, secs: f64) -> std::path::PathBuf {
    let rc = dir.join("2014-12-10-18-10-50");
    std::fs::create_dir_all(rc.join("gps")).unwrap();
    std::fs::create_dir_all(rc.join("stereo/centre")).unwrap();
    let mut ins = maxv1_data::robotcar::INS_COLUMNS.join(",") + "\n";
    for i in 0..=(secs * 50.0) as i64 {
        let t = 1_418_235_000_000_000 + i * 20_000;
        let north = 5_700_000.0 + speed * 0.02 * i as f64;
        ins += &format!("{t},INS_SOLUTION_GOOD,51.7,-1.2,100,{north},620000,-100,30U,{speed},0,0,0,0,0\n");
    }
    std::fs::write(rc.join("gps/ins.csv"), ins).unwrap();
    rc
}

#[test]
fn vod_through_the_cli_is_indexed_and_rescaled() {
    let d = tempfile::tempdir().unwrap();
    // A VoD release with one straight sequence (1 m per frame).
    let vod = d.path().join("vod");
    for n in 0..60u32 {
        let dir = vod.join("lidar/training");
        for sub in ["image_2", "velodyne", "pose"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        let id = format!("{n:05}");
        // Camera -> odom for a camera looking along odom +x, n metres ahead.
        let m = [0.0, 0.0, 1.0, n as f64, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.5, 0.0, 0.0, 0.0, 1.0];
        let row = m.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", ");
        // The UTM pose: the same drive placed at a UTM position (waypoints come from it).
        let mut u = m;
        (u[3], u[7]) = (594_000.0 + n as f64, 5_763_000.0);
        let utm = u.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", ");
        let poses = format!("{{\"odomToCamera\": [{row}]}}\n{{\"UTMToCamera\": [{utm}]}}\n");
        std::fs::write(dir.join(format!("pose/{id}.json")), poses).unwrap();
        image::RgbImage::new(4, 3).save(dir.join(format!("image_2/{id}.jpg"))).unwrap();
        std::fs::write(dir.join(format!("velodyne/{id}.bin")), [0u8; 16]).unwrap();
    }
    let vod_index = d.path().join("vod.jsonl");
    maxv1(&["prepare", "--dataset", "vod", "--root", s(&vod), "--split", "training", "--out", s(&vod_index)]).unwrap();
    let recs = maxv1_data::index::read_index(&vod_index).unwrap();
    assert_eq!(recs.len(), 60);
    assert!((recs[0].waypoints[9][0] - 50.0).abs() < 1e-9 && recs[0].dataset == maxv1_data::Dataset::Vod);
    let e = maxv1(&["prepare", "--dataset", "vod", "--root", s(&vod), "--split", "val", "--out", s(&vod_index)])
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown VoD split 'val'"), "{e}");
    let e =
        maxv1(&["prepare", "--dataset", "vod", "--root", s(&vod), "--version", "v1.0-mini", "--out", s(&vod_index)])
            .unwrap_err()
            .to_string();
    assert!(e.contains("nuScenes options"), "{e}");

    // Predictions at 80 % of the true speed: lambda* = 1.25, and zero error once rescaled.
    let preds: String = recs
        .iter()
        .map(|r| {
            let w: Vec<[f64; 2]> = r.waypoints.iter().map(|p| [0.8 * p[0], 0.8 * p[1]]).collect();
            serde_json::json!({"sample_token": r.sample_token, "waypoints": w}).to_string() + "\n"
        })
        .collect();
    let pred = d.path().join("pred.jsonl");
    std::fs::write(&pred, preds).unwrap();
    let out = d.path().join("vod_report.json");
    maxv1(&["metrics", "--pred", s(&pred), "--gt", s(&vod_index), "--rescale", "--out", s(&out)]).unwrap();
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!((r["lambda_star"].as_f64().unwrap() - 1.25).abs() < 1e-9);
    assert!(r["rescaled"]["l2_max"]["3s"].as_f64().unwrap() < 1e-9);
    assert!(r["l2_max"]["3s"].as_f64().unwrap() > 1.0);
}

#[test]
fn robotcar_through_the_cli_keeps_one_image_per_half_second() {
    let d = tempfile::tempdir().unwrap();
    // A traversal heading north at 10 m/s, images at 16 Hz.
    let rc = robotcar_heading_north(d.path(), 10.0, 10.0);
    let mut stamps = String::new();
    for i in 0..80i64 {
        let t = 1_418_235_000_000_000 + i * 62_500;
        stamps += &format!("{t} 0\n");
        image::GrayImage::new(4, 3).save(rc.join(format!("stereo/centre/{t}.png"))).unwrap();
    }
    std::fs::write(rc.join("stereo.timestamps"), stamps).unwrap();
    let rc_index = d.path().join("robotcar.jsonl");
    maxv1(&["prepare", "--dataset", "robotcar", "--root", s(&rc), "--out", s(&rc_index)]).unwrap();
    let recs = maxv1_data::index::read_index(&rc_index).unwrap();
    assert_eq!(recs.len(), 10); // 5 s of images, one kept per 0.5 s
    assert!((recs[0].waypoints[1][0] - 10.0).abs() < 1e-6 && recs[0].waypoints[1][1].abs() < 1e-6);
    assert_eq!(recs[0].scene, "2014-12-10-18-10-50");
}

#[test]
fn plot_l2_takes_a_report_with_an_empty_group() {
    use maxv1_data::index::IndexRecord;
    use maxv1_data::waypoints::{HeadingCategory, TrajectoryFrame};
    use maxv1_eval::l2::Prediction;
    use maxv1_eval::predictions::PredictionRecord;
    use maxv1_eval::report::{ReportOptions, build_report};
    let record = |i: usize, category, valid| IndexRecord {
        dataset: maxv1_data::Dataset::Nuscenes,
        sample_token: format!("tok{i}"),
        scene: "scene-0001".into(),
        timestamp: i as i64,
        image: String::new(),
        lidar: String::new(),
        waypoints: std::array::from_fn(|k| [(k + 1) as f64, 0.0]),
        valid,
        category,
        description: String::new(),
        instruction: String::new(),
        frame: TrajectoryFrame::Ego,
    };
    // The wait sample has no valid step: its group's L2 is NaN, which the report writes as null.
    let gt = vec![record(0, HeadingCategory::Straight, [true; 10]), record(1, HeadingCategory::Wait, [false; 10])];
    let preds: Vec<PredictionRecord> =
        (0..2).map(|i| PredictionRecord::new(format!("tok{i}"), &Prediction { points: [[1.0, 0.5]; 10] })).collect();
    let report = build_report(&gt, &preds, None, &ReportOptions::default()).unwrap();
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report).unwrap()).unwrap();
    assert!(std::fs::read_to_string(&path).unwrap().contains("null"));
    let plot = d.path().join("l2.png");
    maxv1(&["plot-l2", "--report", path.to_str().unwrap(), "--out", plot.to_str().unwrap()]).unwrap();
    assert!(image::open(&plot).unwrap().width() > 0);
}

/// Whether pixel `p` is the picture's ground-truth orange (drawn over the image, blended).
fn orange(p: &image::Rgb<u8>) -> bool {
    p.0[0] > 180 && p.0[1] > 90 && p.0[1] < 190 && p.0[2] < 90
}

/// Rows of column `u` of `img` (within `0..h`) where the orange line is.
fn orange_rows(img: &image::RgbImage, u: u32, h: u32) -> Vec<u32> {
    (0..h).filter(|&v| orange(img.get_pixel(u, v))).collect()
}

#[test]
fn zero_shot_pictures_use_each_datasets_own_camera() {
    let d = tempfile::tempdir().unwrap();
    // VoD: a straight drive at 0.2 m per frame (10 m in 5 s), camera intrinsics fx = 200, cx = 160, cy = 90 for a
    // 320x180 image, and a LiDAR sweep whose road lies 1.6 m below the camera.
    let vod = d.path().join("vod");
    let dir = vod.join("lidar/training");
    for sub in ["image_2", "velodyne", "pose", "calib"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    let mut road = Vec::new();
    for i in 0..300 {
        road.extend([4.0f32 + 0.07 * i as f32, -1.5 + 0.01 * i as f32, -1.6, 0.3]);
    }
    let road: Vec<u8> = road.iter().flat_map(|v| v.to_le_bytes()).collect();
    for n in 0..60u32 {
        let id = format!("{n:05}");
        let m = [0.0, 0.0, 1.0, 0.2 * n as f64, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.5, 0.0, 0.0, 0.0, 1.0];
        let row = m.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", ");
        std::fs::write(dir.join(format!("pose/{id}.json")), format!("{{\"UTMToCamera\": [{row}]}}\n")).unwrap();
        // The lidar at the camera, axes x forward, y left, z up.
        let calib = "P2: 200 0 160 0 0 200 90 0 0 0 1 0\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n";
        std::fs::write(dir.join(format!("calib/{id}.txt")), calib).unwrap();
        image::RgbImage::from_pixel(320, 180, image::Rgb([40, 40, 40]))
            .save(dir.join(format!("image_2/{id}.jpg")))
            .unwrap();
        std::fs::write(dir.join(format!("velodyne/{id}.bin")), &road).unwrap();
    }
    let vod_index = d.path().join("vod.jsonl");
    maxv1(&["prepare", "--dataset", "vod", "--root", s(&vod), "--split", "training", "--out", s(&vod_index)]).unwrap();
    let pics = d.path().join("vod-pics");
    maxv1(&["viz", "--index", s(&vod_index), "--dataroot", s(&vod), "--out", s(&pics), "--samples", "1"]).unwrap();
    let img = image::open(pics.join("000_00000.png")).unwrap().to_rgb8();
    // Drawn at twice the size (640 px wide). The ground truth runs straight ahead along the
    // image's centre column; its far end (10 m, the 10th waypoint) is at v = 90 + 200 x 1.6 / 10
    // = 122, so 244 in the picture, and nothing of it is above that.
    let rows = orange_rows(&img, 320, 360);
    assert!(!rows.is_empty(), "no ground truth drawn in the centre column");
    let top = *rows.first().unwrap();
    assert!((241..=246).contains(&top), "far end of the ground truth at row {top}, expected ~244");
    // The same with a camera said to be 0.8 m up: the far end moves to v = 90 + 200 x 0.8 / 10.
    let low = d.path().join("vod-low");
    maxv1(&[
        "viz",
        "--index",
        s(&vod_index),
        "--dataroot",
        s(&vod),
        "--out",
        s(&low),
        "--samples",
        "1",
        "--camera-height",
        "0.8",
    ])
    .unwrap();
    let img = image::open(low.join("000_00000.png")).unwrap().to_rgb8();
    let top = *orange_rows(&img, 320, 360).first().unwrap();
    assert!((209..=214).contains(&top), "far end at row {top}, expected ~212");

    // RobotCar: the raw 1280x960 Bayer frames, demosaiced and cropped to 1280x720, drawn with
    // the SDK's centre-camera model. It has no camera height: the pictures ask for one.
    let rc = robotcar_heading_north(d.path(), 2.0, 8.0);
    let t0 = 1_418_235_000_000_000i64;
    std::fs::write(rc.join("stereo.timestamps"), format!("{t0} 0\n")).unwrap();
    image::GrayImage::from_pixel(1280, 960, image::Luma([60]))
        .save(rc.join(format!("stereo/centre/{t0}.png")))
        .unwrap();
    let rc_index = d.path().join("robotcar.jsonl");
    maxv1(&["prepare", "--dataset", "robotcar", "--root", s(&rc), "--out", s(&rc_index)]).unwrap();
    let rc_pics = d.path().join("rc-pics");
    let args = ["viz", "--index", s(&rc_index), "--dataroot", s(&rc), "--out", s(&rc_pics), "--samples", "1"];
    let e = maxv1(&args).unwrap_err().to_string();
    assert!(e.contains("--camera-height") && e.contains("RobotCar"), "{e}");
    let mut with_height = args.to_vec();
    with_height.extend(["--camera-height", "1.5"]);
    maxv1(&with_height).unwrap();
    let img = image::open(rc_pics.join(format!("000_{t0}.png"))).unwrap().to_rgb8();
    assert_eq!(img.height(), 720);
    // 2 m/s for 5 s: the far end 10 m ahead, v = 493.38 + 983.04 x 1.5 / 10 = 640.8, at the
    // principal point's column u = 643.6.
    let top = *orange_rows(&img, 644, 720).first().unwrap();
    assert!((638..=643).contains(&top), "far end at row {top}, expected ~641");
}
