//! End-to-end: `maxv1 metrics`, `maxv1 viz` and `maxv1 plot-l2` on a small synthetic world.

use std::path::Path;

use maxv1_e2e::maxv1;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn metrics_viz_and_plot_on_the_synthetic_world() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("w");
    maxv1(&[
        "synth",
        "--out",
        s(&root),
        "--scenes",
        "5",
        "--samples-per-scene",
        "16",
        "--image-size",
        "128x72",
        "--lidar-azimuth-steps",
        "8",
    ])
    .unwrap();
    let index = d.path().join("all.jsonl");
    maxv1(&["prepare", "--dataroot", s(&root), "--version", "v1.0-synth", "--out", s(&index)]).unwrap();
    let oracle = root.join("oracle.jsonl");

    // The oracle against the index, with collision from the world's annotations.
    let report = d.path().join("oracle.json");
    maxv1(&[
        "metrics",
        "--pred",
        s(&oracle),
        "--gt",
        s(&index),
        "--rescale",
        "--dataroot",
        s(&root),
        "--out",
        s(&report),
        "--name",
        "oracle",
    ])
    .unwrap();
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for key in [
        "protocol",
        "n_samples",
        "n_failed",
        "l2_avg",
        "l2_max",
        "lambda_star",
        "rescaled",
        "collision",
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

    // The uniad protocol gives a lower or equal 3 s figure (masked steps count as 0).
    let uniad = d.path().join("uniad.json");
    maxv1(&["metrics", "--pred", s(&oracle), "--gt", s(&index), "--protocol", "uniad", "--out", s(&uniad)]).unwrap();
    let u: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&uniad).unwrap()).unwrap();
    assert_eq!(u["protocol"], "uniad");
    assert!(u["l2_max"]["3s"].as_f64().unwrap() < r["l2_max"]["3s"].as_f64().unwrap());
    assert!(u["collision"].is_null());

    // Predictions for another index are refused with counts, or evaluated on the intersection.
    let val = d.path().join("val.jsonl");
    maxv1(&["prepare", "--dataroot", s(&root), "--version", "v1.0-synth", "--split", "val", "--out", s(&val)]).unwrap();
    let e = maxv1(&["metrics", "--pred", s(&oracle), "--gt", s(&val)]).unwrap_err().to_string();
    assert!(e.contains("64 predictions without ground truth") && e.contains("--allow-missing"), "{e}");
    maxv1(&["metrics", "--pred", s(&oracle), "--gt", s(&val), "--allow-missing"]).unwrap();

    // Pictures and the L2 plot.
    let pics = d.path().join("pics");
    maxv1(&[
        "viz",
        "--index",
        s(&val),
        "--pred",
        s(&oracle),
        "--dataroot",
        s(&root),
        "--out",
        s(&pics),
        "--samples",
        "3",
    ])
    .unwrap();
    let files: Vec<_> = std::fs::read_dir(&pics).unwrap().collect();
    assert_eq!(files.len(), 3);
    let img = image::open(files[0].as_ref().unwrap().path()).unwrap().to_rgb8();
    assert!(img.width() >= 640 && img.pixels().any(|p| p.0 == [255, 150, 20]), "ground truth drawn in orange");
    let plot = d.path().join("l2.png");
    maxv1(&["plot-l2", "--report", s(&report), "--report", s(&uniad), "--out", s(&plot)]).unwrap();
    assert!(image::open(&plot).is_ok());
    let e = maxv1(&["plot-l2", "--report", s(&index), "--out", s(&plot)]).unwrap_err().to_string();
    assert!(e.contains("not a maxv1 metrics report"), "{e}");
}

#[test]
fn project_lidar_writes_npy_png_and_overlay() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("w");
    maxv1(&[
        "synth",
        "--out",
        s(&root),
        "--scenes",
        "2",
        "--samples-per-scene",
        "3",
        "--image-size",
        "320x180",
        "--lidar-azimuth-steps",
        "256",
    ])
    .unwrap();
    let index = d.path().join("i.jsonl");
    maxv1(&["prepare", "--dataroot", s(&root), "--version", "v1.0-synth", "--out", s(&index)]).unwrap();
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
