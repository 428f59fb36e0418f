//! The nuScenes reader and the index on a small synthetic world: round trip, determinism,
//! and a clear error for each kind of bad input.

use std::path::Path;

use maxv1_data::index::{IndexOptions, build_index};
use maxv1_data::nuscenes::{LoadOptions, NuScenes};
use maxv1_data::splits::Split;
use maxv1_data::synth::{SynthConfig, generate};
use maxv1_data::waypoints::{HeadingCategory, TrajectoryFrame};
use maxv1_data::{DataError, Result};
use serde_json::Value;

const V: &str = "v1.0-synth";

fn small(scenes: usize, seed: u64) -> SynthConfig {
    SynthConfig {
        scenes,
        samples_per_scene: 14,
        width: 64,
        height: 36,
        seed,
        lidar_azimuth_steps: 16,
        ..SynthConfig::default()
    }
}

fn world(dir: &Path, cfg: &SynthConfig) {
    generate(dir, cfg, &|_| {}).unwrap();
}

fn index(dir: &Path, opts: &IndexOptions) -> Result<Vec<maxv1_data::index::IndexRecord>> {
    let db = NuScenes::load(dir, V, LoadOptions::default())?;
    build_index(&db, opts, &|_| {})
}

fn edit_table(dir: &Path, table: &str, f: impl FnOnce(&mut Vec<Value>)) {
    let p = dir.join(V).join(format!("{table}.json"));
    let mut rows: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut rows);
    std::fs::write(&p, serde_json::to_string(&rows).unwrap()).unwrap();
}

#[test]
fn round_trip_synth_to_index() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small(5, 1);
    world(d.path(), &cfg);
    let recs = index(d.path(), &IndexOptions::default()).unwrap();
    assert_eq!(recs.len(), 5 * 14);
    // In scene order, each scene's samples in time order.
    for w in recs.windows(2) {
        if w[0].scene == w[1].scene {
            assert!(w[1].timestamp > w[0].timestamp);
        }
    }
    let scene0: Vec<_> = recs.iter().filter(|r| r.scene == recs[0].scene).collect();
    assert_eq!(scene0.len(), 14);
    // Masking at the scene end: sample i has min(10, 13 - i) valid steps.
    for (i, r) in scene0.iter().enumerate() {
        let n_valid = r.valid.iter().filter(|&&v| v).count();
        assert_eq!(n_valid, 10.min(13 - i), "sample {i}");
        assert!(r.valid.iter().take(n_valid).all(|&v| v));
        assert!(r.waypoints[n_valid..].iter().all(|p| *p == [0.0, 0.0]));
    }
    // Files are where the index says.
    for r in &recs {
        assert!(d.path().join(&r.image).is_file() && d.path().join(&r.lidar).is_file());
        assert!(r.image.starts_with("samples/CAM_FRONT/") && r.lidar.ends_with(".pcd.bin"));
    }
    // The waypoints are the world's drive: the oracle (which knows the world) is close to them.
    let oracle = std::fs::read_to_string(d.path().join("oracle.jsonl")).unwrap();
    let mut sum = 0.0;
    let mut n = 0;
    for (line, r) in oracle.lines().zip(&recs) {
        let v: Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["sample_token"], r.sample_token);
        if r.valid[1] {
            let p = &v["waypoints"][1];
            sum += (p[0].as_f64().unwrap() - r.waypoints[1][0]).hypot(p[1].as_f64().unwrap() - r.waypoints[1][1]);
            n += 1;
        }
    }
    assert!(sum / (n as f64) < 0.3, "oracle 1 s error {}", sum / n as f64);
    // Lidar frame: same positions shifted by the ~0.99 m lever arm and rotated ~-90 deg.
    let lidar = index(d.path(), &IndexOptions { frame: TrajectoryFrame::Lidar, ..IndexOptions::default() }).unwrap();
    for (e, l) in recs.iter().zip(&lidar) {
        assert_eq!(e.category, l.category);
        if e.valid[0] {
            let (ex, ey) = (e.waypoints[0][0], e.waypoints[0][1]);
            let (lx, ly) = (l.waypoints[0][0], l.waypoints[0][1]);
            assert!(
                (ly - (ex - maxv1_data::nuscenes::calibration::LIDAR_TOP_TRANSLATION[0])).abs() < 0.1
                    && (lx + ey).abs() < 0.1,
                "{e:?} {l:?}"
            );
        }
    }
}

#[test]
fn generation_is_deterministic() {
    let (a, b, c) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    world(a.path(), &small(3, 7));
    world(b.path(), &small(3, 7));
    world(c.path(), &small(3, 8));
    for t in ["sample_data", "ego_pose", "sample_annotation", "scene"] {
        let f = |d: &Path| std::fs::read(d.join(V).join(format!("{t}.json"))).unwrap();
        assert_eq!(f(a.path()), f(b.path()), "{t}");
        assert_ne!(f(a.path()), f(c.path()), "{t}");
    }
    let recs = index(a.path(), &IndexOptions::default()).unwrap();
    for r in recs.iter().step_by(5) {
        assert_eq!(std::fs::read(a.path().join(&r.image)).unwrap(), std::fs::read(b.path().join(&r.image)).unwrap());
        assert_eq!(std::fs::read(a.path().join(&r.lidar)).unwrap(), std::fs::read(b.path().join(&r.lidar)).unwrap());
    }
}

#[test]
fn full_rig_sweeps_do_not_change_the_index() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    world(a.path(), &small(3, 4));
    world(b.path(), &SynthConfig { tables_only: true, full_rig: true, ..small(3, 4) });
    let db = NuScenes::load(b.path(), V, LoadOptions::default()).unwrap();
    assert_eq!(db.sensor.len(), 12);
    assert!(db.sample_data.len() > 3 * 14 * 70, "{}", db.sample_data.len());
    let opts = IndexOptions { check_files: false, ..IndexOptions::default() };
    assert_eq!(index(a.path(), &opts).unwrap(), index(b.path(), &opts).unwrap());
}

#[test]
fn splits_filter_by_scene_name() {
    let d = tempfile::tempdir().unwrap();
    world(d.path(), &small(5, 2)); // 4 train-named + 1 val-named scenes
    let val = index(d.path(), &IndexOptions { split: Split::Val, ..IndexOptions::default() }).unwrap();
    assert_eq!(val.len(), 14);
    assert!(Split::Val.contains(&val[0].scene));
    let train = index(d.path(), &IndexOptions { split: Split::Train, ..IndexOptions::default() }).unwrap();
    assert_eq!(train.len(), 4 * 14);
    let e = index(d.path(), &IndexOptions { split: Split::MiniVal, ..IndexOptions::default() }).unwrap_err();
    assert!(matches!(e, DataError::EmptySplit { present: 5, .. }), "{e}");
    // Every record is of its split's scenes: one held-out scene, the four others in train.
    let scenes = |recs: &[maxv1_data::index::IndexRecord], split: Split| {
        assert!(recs.iter().all(|r| split.contains(&r.scene)), "{split:?}");
        recs.iter().map(|r| r.scene.clone()).collect::<std::collections::BTreeSet<_>>()
    };
    let (v, t) = (scenes(&val, Split::Val), scenes(&train, Split::Train));
    assert_eq!((v.len(), t.len(), v.intersection(&t).count()), (1, 4, 0));
}

#[test]
fn both_category_rules_index_the_same_samples() {
    use maxv1_data::waypoints::{CategoryRule, CategoryThresholds};
    let d = tempfile::tempdir().unwrap();
    world(d.path(), &SynthConfig { samples_per_scene: 40, ..small(8, 5) });
    let by_position = index(d.path(), &IndexOptions::default()).unwrap();
    let th = CategoryThresholds { rule: CategoryRule::Heading, ..CategoryThresholds::default() };
    let by_heading = index(d.path(), &IndexOptions { thresholds: th, ..IndexOptions::default() }).unwrap();
    assert_eq!(by_position.len(), by_heading.len());
    let mut differ = 0;
    for (p, h) in by_position.iter().zip(&by_heading) {
        assert_eq!((&p.sample_token, p.waypoints), (&h.sample_token, h.waypoints));
        // `wait` is the same rule under both.
        assert_eq!(p.category == HeadingCategory::Wait, h.category == HeadingCategory::Wait, "{}", p.sample_token);
        differ += (p.category != h.category) as usize;
    }
    let count = |r: &[maxv1_data::index::IndexRecord]| maxv1_data::index::category_counts(r);
    assert!(differ > 0, "the heading rule changed no category: {:?} {:?}", count(&by_position), count(&by_heading));
}

#[test]
fn test_split_scenes_get_the_papers_placeholder() {
    let d = tempfile::tempdir().unwrap();
    world(d.path(), &small(2, 3));
    // One scene renamed into the official test split, one with its description removed.
    edit_table(d.path(), "scene", |rows| {
        rows[0]["name"] = "scene-0077".into();
        rows[1]["description"] = "".into();
    });
    let records = index(d.path(), &IndexOptions::default()).unwrap();
    let of = |scene: &str| records.iter().find(|r| r.scene == scene).unwrap().description.clone();
    assert_eq!(of("scene-0077"), maxv1_data::prompt::TEST_PLACEHOLDER);
    let other = records.iter().find(|r| r.scene != "scene-0077").unwrap();
    assert_eq!(other.description, "", "an empty description elsewhere stays empty");
}

fn broken(edit: impl FnOnce(&Path)) -> String {
    let d = tempfile::tempdir().unwrap();
    world(d.path(), &small(2, 3));
    edit(d.path());
    index(d.path(), &IndexOptions::default()).unwrap_err().to_string()
}

#[test]
fn missing_table_is_named() {
    let e = broken(|d| std::fs::remove_file(d.join(V).join("log.json")).unwrap());
    assert!(e.contains("missing nuScenes table 'log'") && e.contains("log.json"), "{e}");
    let e = NuScenes::load("/nonexistent/root", "v1.0-mini", LoadOptions::default()).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/root/v1.0-mini"), "{e}");
}

#[test]
fn malformed_json_names_file_and_position() {
    let e =
        broken(|d| std::fs::write(d.join(V).join("scene.json"), "[\n{\n\"token\": \"ab\",\n\"name\" 3\n}]").unwrap());
    assert!(e.contains("scene.json") && e.contains("line 4"), "{e}");
    let e = broken(|d| std::fs::write(d.join(V).join("sample.json"), "").unwrap());
    assert!(e.contains("sample.json") && e.contains("empty file"), "{e}");
    // A wrong type in a field is a schema error with its position, too.
    let e = broken(|d| edit_table(d, "ego_pose", |rows| rows[3]["rotation"] = Value::from("north")));
    assert!(e.contains("ego_pose.json") && e.contains("line 1"), "{e}");
}

#[test]
fn dangling_tokens_are_named() {
    let bogus = "0123456789abcdef0123456789abcdef";
    let e = broken(|d| edit_table(d, "sample_data", |rows| rows[5]["ego_pose_token"] = Value::from(bogus)));
    assert!(e.contains("ego_pose token '0123456789abcdef0123456789abcdef'") && e.contains(".ego_pose_token"), "{e}");
    let e = broken(|d| edit_table(d, "scene", |rows| rows[1]["log_token"] = Value::from(bogus)));
    assert!(e.contains("log token") && e.contains("scene 'scene-0003'.log_token"), "{e}");
    let e = broken(|d| edit_table(d, "calibrated_sensor", |rows| rows[0]["sensor_token"] = Value::from(bogus)));
    assert!(e.contains("sensor token") && e.contains("calibrated_sensor"), "{e}");
}

#[test]
fn broken_chains_are_named() {
    // A scene whose chain stops early.
    let e = broken(|d| edit_table(d, "sample", |rows| rows[4]["next"] = Value::from("")));
    assert!(e.contains("broken chain in scene 'scene-0001'") && e.contains("last_sample_token"), "{e}");
    // A next pointer into the other scene.
    let e = broken(|d| {
        edit_table(d, "sample", |rows| {
            let other = rows[20]["token"].clone();
            rows[4]["next"] = other;
        })
    });
    assert!(e.contains("broken chain") && e.contains("belongs to scene"), "{e}");
    // A count no table can hold is checked against the chain, not allocated.
    let e = broken(|d| edit_table(d, "scene", |rows| rows[0]["nbr_samples"] = Value::from(4_294_967_295u64)));
    assert!(e.contains("broken chain in scene 'scene-0001'") && e.contains("nbr_samples is 4294967295"), "{e}");
    // A sample without its CAM_FRONT keyframe.
    let e = broken(|d| edit_table(d, "sample_data", |rows| rows[2]["is_key_frame"] = Value::from(false)));
    assert!(e.contains("no keyframe sample_data for channel CAM_FRONT"), "{e}");
}

#[test]
fn bad_files_are_named() {
    let d = tempfile::tempdir().unwrap();
    world(d.path(), &small(2, 5));
    let recs = index(d.path(), &IndexOptions::default()).unwrap();
    let pcd = d.path().join(&recs[3].lidar);
    let mut bytes = std::fs::read(&pcd).unwrap();
    bytes.truncate(bytes.len() - 3);
    std::fs::write(&pcd, &bytes).unwrap();
    let e = index(d.path(), &IndexOptions::default()).unwrap_err().to_string();
    assert!(
        e.contains("corrupt point cloud") && e.contains(&recs[3].lidar) && e.contains("not a multiple of 20"),
        "{e}"
    );
    // Skipping the checks is an explicit choice.
    assert_eq!(index(d.path(), &IndexOptions { check_files: false, ..IndexOptions::default() }).unwrap(), recs);

    std::fs::write(&pcd, vec![0u8; 40]).unwrap();
    let img = d.path().join(&recs[7].image);
    std::fs::write(&img, b"this is not a jpeg").unwrap();
    let e = index(d.path(), &IndexOptions::default()).unwrap_err().to_string();
    assert!(e.contains("unreadable image") && e.contains(&recs[7].image), "{e}");

    std::fs::remove_file(&img).unwrap();
    let e = index(d.path(), &IndexOptions::default()).unwrap_err().to_string();
    assert!(e.contains("missing file") && e.contains(&recs[7].image) && e.contains("sample_data"), "{e}");
}

#[test]
fn zero_quaternion_is_an_invalid_record() {
    let e = broken(|d| edit_table(d, "ego_pose", |rows| rows[0]["rotation"] = serde_json::json!([0.0, 0.0, 0.0, 0.0])));
    assert!(e.contains("invalid value in ego_pose") && e.contains("rotation"), "{e}");
}

#[test]
fn index_paths_that_leave_the_dataroot_are_refused() {
    let d = tempfile::tempdir().unwrap();
    world(d.path(), &small(1, 9));
    let recs = index(d.path(), &IndexOptions::default()).unwrap();
    let path = d.path().join("idx.jsonl");
    maxv1_data::index::write_index(&path, &recs).unwrap();
    assert_eq!(maxv1_data::index::read_index(&path).unwrap().len(), recs.len());
    for (field, bad) in [("image", "../../etc/hostname"), ("lidar", "/etc/hostname")] {
        let mut r = recs.clone();
        if field == "image" {
            r[2].image = bad.into();
        } else {
            r[2].lidar = bad.into();
        }
        maxv1_data::index::write_index(&path, &r).unwrap();
        let e = maxv1_data::index::read_index(&path).unwrap_err().to_string();
        assert!(e.contains("idx.jsonl") && e.contains("line 3") && e.contains(&format!("{field} '{bad}'")), "{e}");
    }
}
