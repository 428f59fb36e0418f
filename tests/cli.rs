//! End-to-end: the `maxv1` command line as a user runs it.

use maxv1_e2e::maxv1;

#[test]
fn help_on_every_subcommand() {
    for sub in [vec!["--help"], vec!["demo", "--help"], vec!["synth", "--help"], vec!["prepare", "--help"]] {
        maxv1(&sub).unwrap();
    }
    let e = maxv1(&["prepare", "--dataroot", "x"]).unwrap_err().to_string();
    assert!(e.contains("--out"), "{e}");
    let e = maxv1(&["prepare", "--dataroot", "x", "--out", "o"]).unwrap_err().to_string();
    assert!(e.contains("--version is required for nuScenes"), "{e}");
    let e = maxv1(&["synth", "--out", "x", "--image-size", "big"]).unwrap_err().to_string();
    assert!(e.contains("WxH"), "{e}");
    // The binary prefixes "error: " itself: clap's own prefix is not repeated.
    assert!(e.starts_with("invalid value 'big'"), "{e}");
    let e = maxv1(&["prepare", "--dataroot", "x", "--version", "v", "--out", "o", "--split", "validation"])
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown split 'validation'"), "{e}");
}

#[test]
fn synth_then_prepare_writes_the_index_format() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("w");
    let root_s = root.to_str().unwrap();
    maxv1(&[
        "synth",
        "--out",
        root_s,
        "--scenes",
        "4",
        "--samples-per-scene",
        "12",
        "--image-size",
        "96x54",
        "--seed",
        "3",
    ])
    .unwrap();
    // A second synth into the same dataset is refused unless asked for.
    let e = maxv1(&["synth", "--out", root_s, "--scenes", "4"]).unwrap_err().to_string();
    assert!(e.contains("already exists") && e.contains("--overwrite"), "{e}");
    let out = d.path().join("idx/val.jsonl");
    maxv1(&[
        "prepare",
        "--dataset",
        "nuscenes",
        "--dataroot",
        root_s,
        "--version",
        "v1.0-synth",
        "--split",
        "val",
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap();
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 12);
    let r = &lines[0];
    for key in [
        "dataset",
        "sample_token",
        "scene",
        "timestamp",
        "image",
        "lidar",
        "waypoints",
        "valid",
        "category",
        "description",
        "instruction",
    ] {
        assert!(r.get(key).is_some(), "missing {key} in {r}");
    }
    assert_eq!(r["dataset"], "nuscenes");
    assert_eq!(r["scene"], "scene-0003");
    assert_eq!(r["waypoints"].as_array().unwrap().len(), 10);
    assert_eq!(r["sample_token"].as_str().unwrap().len(), 32);
    // The index reads back through the library with the same records.
    let back = maxv1_data::index::read_index(&out).unwrap();
    assert_eq!(back.len(), 12);
    assert_eq!(back[0].sample_token, r["sample_token"].as_str().unwrap());
    // doScenes instructions are joined on the scene name.
    let csv = d.path().join("doscenes.csv");
    std::fs::write(&csv, "Scene Number,Instruction Type,Instruction\n3,s,follow the road\n").unwrap();
    maxv1(&[
        "prepare",
        "--dataroot",
        root_s,
        "--version",
        "v1.0-synth",
        "--split",
        "val",
        "--out",
        out.to_str().unwrap(),
        "--instructions",
        csv.to_str().unwrap(),
    ])
    .unwrap();
    let back = maxv1_data::index::read_index(&out).unwrap();
    assert!(back.iter().all(|r| r.instruction == "follow the road"));
    // A bad index line is reported with its line number.
    std::fs::write(&out, format!("{}\n{{\"dataset\": 3}}\n", text.lines().next().unwrap())).unwrap();
    let e = maxv1_data::index::read_index(&out).unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains("val.jsonl"), "{e}");
}

#[test]
fn demo_refuses_a_folder_it_did_not_make() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("mine");
    std::fs::create_dir_all(out.join("model")).unwrap();
    std::fs::write(out.join("model/notes.txt"), "my own work").unwrap();
    let e = maxv1(&["demo", "--quick", "--out", out.to_str().unwrap()]).unwrap_err().to_string();
    assert!(e.contains("mine") && e.contains("not made by maxv1 demo") && e.contains(".maxv1-demo"), "{e}");
    assert_eq!(std::fs::read_to_string(out.join("model/notes.txt")).unwrap(), "my own work");
}

#[test]
fn demo_quick_trains_a_model_that_beats_the_mean_trajectory() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("demo");
    maxv1(&["demo", "--quick", "--out", out.to_str().unwrap()]).unwrap();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let l2 = |r: &serde_json::Value| r["l2_avg"]["avg"].as_f64().unwrap();
    let (model, mean, zero) =
        (l2(&report["model"]), l2(&report["baselines"]["mean"]), l2(&report["baselines"]["zero"]));
    // The tiny model learned to look: more than 25 % better than the mean trajectory on its 32
    // held-out scenes (the bar for `--quick`; it measures -54 % on AVX2 cores, -42 to
    // -54 % over three seeds there, docs/synthetic-world.md).
    assert!(model < 0.75 * mean, "model {model} vs mean trajectory {mean}");
    // ... and in each heading category (the bar for the full demo, which `--quick` meets
    // too in each of three seeds).
    for c in ["straight", "left", "right", "wait"] {
        let by = |r: &serde_json::Value| l2(&r["by_category"][c]);
        let (m, b) = (by(&report["model"]), by(&report["baselines"]["mean"]));
        assert!(m < b, "{c}: model {m} vs mean trajectory {b}");
    }
    assert!(mean < zero && l2(&report["baselines"]["oracle_world"]) < 0.5 * mean, "{report}");
    assert_eq!(report["model"]["n_samples"], report["baselines"]["mean"]["n_samples"]);
    assert!(report["model"]["collision"]["3s"].is_number());
    for axis in ["truth_x", "truth_y"] {
        assert!(report["model"]["collision_attribution"][axis]["3s"].is_number(), "{axis}: {report}");
    }
    assert!(report["model"]["lambda_star"].as_f64().is_some_and(f64::is_finite));
    for k in ["synth", "prepare", "train", "evaluate", "pictures", "total"] {
        assert!(report["timings_s"][k].as_f64().is_some_and(|t| t > 0.0), "timing {k}: {report}");
    }
    assert!(report.get("text_baseline").is_none());
    // Plots hold their curves (the first two series colours: green, orange), not only axes.
    for (p, min) in [(out.join("l2_per_step.png"), 200), (out.join("model/loss_curve.png"), 200)] {
        let img = image::open(&p).unwrap().to_rgb8();
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count([40, 200, 70]) > min && count([255, 150, 20]) > 20, "{} misses a curve", p.display());
    }
    assert_eq!(std::fs::read_dir(out.join("pictures")).unwrap().count(), 6);
    // The trained model is a checkpoint `maxv1 predict` takes.
    assert!(out.join("model/best/model.safetensors").is_file());
    assert!(out.join("model/latest").is_file());
    assert!(out.join(".maxv1-demo").is_file(), "the folder is marked as the demo's own");
}
