//! Report assembly: joins, failed predictions, breakdowns, and the printed table.

use maxv1_data::index::IndexRecord;
use maxv1_data::waypoints::{HeadingCategory, TrajectoryFrame};
use maxv1_eval::EvalError;
use maxv1_eval::l2::Prediction;
use maxv1_eval::predictions::{PredictionRecord, read_predictions, write_predictions};
use maxv1_eval::report::{ReportOptions, build_report};

fn record(i: usize, category: HeadingCategory) -> IndexRecord {
    IndexRecord {
        dataset: maxv1_data::Dataset::Nuscenes,
        sample_token: format!("tok{i}"),
        scene: format!("scene-{:04}", i % 2),
        timestamp: i as i64,
        image: String::new(),
        lidar: String::new(),
        waypoints: std::array::from_fn(|k| [(k + 1) as f64, 0.0]),
        valid: [true; 10],
        category,
        description: String::new(),
        instruction: String::new(),
        frame: TrajectoryFrame::Ego,
    }
}

fn offset(i: usize, dy: f64) -> PredictionRecord {
    PredictionRecord::new(format!("tok{i}"), &Prediction { points: std::array::from_fn(|k| [(k + 1) as f64, dy]) })
}

#[test]
fn failed_predictions_are_counted_and_not_scored() {
    let gt: Vec<IndexRecord> = (0..4).map(|i| record(i, HeadingCategory::ALL[i])).collect();
    let preds = vec![
        offset(0, 1.0),
        offset(1, 3.0),
        PredictionRecord::from_text("tok2", "[1, 2], [3, 4]"),
        PredictionRecord::from_text("tok3", "[1, 2], [x, 4]"),
    ];
    let r = build_report(&gt, &preds, None, &ReportOptions::default()).unwrap();
    assert_eq!(r.n_samples, 2);
    assert_eq!(r.n_failed, 2);
    assert_eq!(r.failed_by_type["incomplete"], 1);
    assert_eq!(r.failed_by_type["invalid_chars"], 1);
    assert_eq!(r.failed_by_type["malformed"], 0);
    assert!((r.failure_rate - 0.5).abs() < 1e-12);
    // Only the two parsed samples are scored: (1 + 3) / 2, not (1 + 3 + 0 + 0) / 4.
    assert!((r.l2_max.at_3s - 2.0).abs() < 1e-12);
    assert_eq!(r.by_category["straight"].n, 1);
    assert!((r.by_category["left"].l2_avg.avg - 3.0).abs() < 1e-12);
    assert!(!r.by_category.contains_key("right"));
    assert_eq!(r.by_scene["scene-0000"].n, 1);
    let md = r.markdown("text baseline", false);
    assert!(md.contains("| text baseline | 2.00 | 2.00 |"), "{md}");
    assert!(md.contains("2 failed to parse (50.0 %: incomplete 1, invalid_chars 1, malformed 0)"), "{md}");
    // The two scored predictions are off sideways only (1 m and 3 m): all the error is along y.
    let axes = r.axes.unwrap();
    assert_eq!((axes.x.at_3s, axes.y.at_1s, axes.y.at_3s), (0.0, 2.0, 2.0));
    assert_eq!(r.by_category["left"].axes.unwrap().y.avg, 3.0);
    assert!(
        md.contains("along x (forward): 1s 0.00 | 2s 0.00 | 3s 0.00; along y (left): 1s 2.00 | 2s 2.00 | 3s 2.00."),
        "{md}"
    );
    // A report written before the split existed still reads.
    let mut old = serde_json::to_value(&r).unwrap();
    old.as_object_mut().unwrap().remove("axes");
    old["by_category"]["left"].as_object_mut().unwrap().remove("axes");
    let back: maxv1_eval::report::Report = serde_json::from_value(old).unwrap();
    assert!(back.axes.is_none() && back.by_category["left"].axes.is_none());
}

#[test]
fn join_errors_name_the_counts() {
    let gt: Vec<IndexRecord> = (0..3).map(|i| record(i, HeadingCategory::Straight)).collect();
    let preds = vec![offset(0, 0.5), offset(0, 0.5), offset(7, 0.5)];
    let e = build_report(&gt, &preds, None, &ReportOptions::default()).unwrap_err();
    match &e {
        EvalError::Join { unmatched, duplicates, missing, .. } => {
            assert_eq!((*unmatched, *duplicates, *missing), (1, 1, 2))
        }
        other => panic!("{other}"),
    }
    assert!(e.to_string().contains("2 ground-truth samples without prediction"), "{e}");
    let r =
        build_report(&gt, &preds, None, &ReportOptions { allow_missing: true, ..ReportOptions::default() }).unwrap();
    assert_eq!((r.n_samples, r.n_missing, r.n_unmatched, r.n_duplicates), (1, 2, 1, 1));
    let none =
        build_report(&gt, &[offset(9, 0.0)], None, &ReportOptions { allow_missing: true, ..ReportOptions::default() });
    assert!(matches!(none, Err(EvalError::Empty { gt: 3, joined: 0, failed: 0 })), "{none:?}");
}

#[test]
fn prediction_files_are_checked() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("pred.jsonl");
    let texts = [PredictionRecord::from_text("tok1", "[1, 2]"), PredictionRecord::from_text("tok2", "left")];
    write_predictions(&p, &[offset(0, 0.0), texts[0].clone(), texts[1].clone()]).unwrap();
    let back = read_predictions(&p).unwrap();
    assert_eq!(back.len(), 3);
    // A one-waypoint answer is a (short) prediction; no waypoint at all is a failure.
    assert!(!back[1].failed && back[1].waypoints == [[1.0, 2.0]] && back[1].text.as_deref() == Some("[1, 2]"));
    assert!(back[2].failed && back[2].failure == Some(maxv1_eval::text::FailureKind::Incomplete));
    for bad in ["[]", &format!("[{}]", ["[1, 2]"; 11].join(", "))] {
        std::fs::write(&p, format!("{{\"sample_token\": \"a\", \"waypoints\": {bad}}}\n")).unwrap();
        let e = read_predictions(&p).unwrap_err().to_string();
        assert!(e.contains("pred.jsonl:1") && e.contains("waypoints, expected 1 to 10"), "{e}");
    }
    std::fs::write(&p, "\n{\"sample_token\": \"a\", \"failed\": true}\n").unwrap();
    let e = read_predictions(&p).unwrap_err().to_string();
    assert!(e.contains("pred.jsonl:2") && e.contains("no \"failure\" kind"), "{e}");
    std::fs::write(&p, "{\"waypoints\": []}\n").unwrap();
    let e = read_predictions(&p).unwrap_err().to_string();
    assert!(e.contains("sample_token"), "{e}");
}

#[test]
fn lidar_frame_index_refuses_collision() {
    let mut r = record(0, HeadingCategory::Straight);
    r.frame = TrajectoryFrame::Lidar;
    let agents = std::collections::HashMap::new();
    let e = build_report(&[r], &[offset(0, 0.0)], Some(&agents), &ReportOptions::default()).unwrap_err();
    assert!(e.to_string().contains("ego-frame"), "{e}");
}

#[test]
fn a_report_with_an_empty_group_reads_back() {
    // A sample with no valid step (a scene's last keyframe) makes its group's L2 NaN, written `null`.
    let mut gt: Vec<IndexRecord> = (0..3).map(|i| record(i, HeadingCategory::Straight)).collect();
    gt[2].category = HeadingCategory::Wait;
    gt[2].valid = [false; 10];
    let preds: Vec<PredictionRecord> = (0..3).map(|i| offset(i, 1.0)).collect();
    let r = build_report(&gt, &preds, None, &ReportOptions::default()).unwrap();
    assert!(r.by_category["wait"].l2_avg.avg.is_nan());
    let text = serde_json::to_string_pretty(&r).unwrap();
    assert!(text.contains("null"), "{text}");
    let back: maxv1_eval::report::Report = serde_json::from_str(&text).unwrap();
    assert!(back.by_category["wait"].l2_avg.avg.is_nan() && back.by_category["wait"].l2_max.at_1s.is_nan());
    assert_eq!(back.l2_avg, r.l2_avg);
    assert_eq!(back.per_step, r.per_step);
}

#[test]
fn both_readings_of_lambda_star_in_the_zero_shot_table() {
    // Ground truth x = 1..10 m; one prediction at half the speed, one at twice.
    let gt: Vec<IndexRecord> = (0..2).map(|i| record(i, HeadingCategory::Straight)).collect();
    let scaled = |i: usize, s: f64| {
        PredictionRecord::new(
            format!("tok{i}"),
            &Prediction { points: std::array::from_fn(|k| [s * (k + 1) as f64, 0.0]) },
        )
    };
    let r = build_report(&gt, &[scaled(0, 0.5), scaled(1, 2.0)], None, &ReportOptions::default()).unwrap();
    assert_eq!(r.lambda_fits.iter().map(|f| f.steps).collect::<Vec<_>>(), [6, 10]);
    let (three, five) = (&r.lambda_fits[0], &r.lambda_fits[1]);
    // Pooled: 2.5 / 4.25 for any fit horizon (both are pure speed errors); the old field agrees.
    assert!((three.pooled.unwrap() - 2.5 / 4.25).abs() < 1e-12 && (five.pooled.unwrap() - 2.5 / 4.25).abs() < 1e-12);
    assert_eq!(r.lambda_star, three.pooled);
    // Per trajectory: 2 and 0.5, and each rescaled prediction is exact.
    let spread = three.per_trajectory.as_ref().unwrap();
    assert_eq!((spread.n, spread.median, spread.mean_deviation), (2, 1.25, 0.75));
    assert!(three.per_trajectory_l2.as_ref().unwrap().l2_max.avg < 1e-12);
    assert!(three.pooled_l2.as_ref().unwrap().l2_max.avg > 0.5, "one scale cannot fix both");
    let table = r.zero_shot_markdown("m");
    assert_eq!(table.lines().count(), 2 + 4, "{table}");
    assert!(table.contains("| m, lambda* per trajectory (median), fit to 3 s | 1.00 |"), "{table}");
    assert!(table.contains("| m, lambda* pooled, fit to 5 s | 1.00 |"), "{table}");
    let words = r.lambda_summary();
    assert!(
        words.contains("fitted up to 3 s: pooled 0.5882") && words.contains("median 1.250, 10-90 % 0.650-1.850"),
        "{words}"
    );
    // It reads back, and a report written before these fields existed still does.
    let json = serde_json::to_value(&r).unwrap();
    let back: maxv1_eval::report::Report = serde_json::from_value(json.clone()).unwrap();
    assert_eq!(back.lambda_fits.len(), 2);
    let mut old = json;
    old.as_object_mut().unwrap().remove("lambda_fits");
    assert!(serde_json::from_value::<maxv1_eval::report::Report>(old).unwrap().lambda_fits.is_empty());
}

#[test]
fn a_text_answer_as_long_as_its_future_is_scored() {
    // Two samples whose future ends after 3 s (6 valid steps), one with all ten.
    let mut gt: Vec<IndexRecord> = (0..3).map(|i| record(i, HeadingCategory::Straight)).collect();
    for r in &mut gt[..2] {
        r.valid = std::array::from_fn(|k| k < 6);
    }
    let list = |n: usize, dy: f64| (1..=n).map(|k| format!("[{k}, {dy}]")).collect::<Vec<_>>().join(", ");
    let preds = vec![
        PredictionRecord::from_text("tok0", &list(6, 1.0)), // covers its 6 steps: scored
        PredictionRecord::from_text("tok1", &list(5, 0.0)), // stops a step short: incomplete
        PredictionRecord::from_text("tok2", &list(6, 0.0)), // its truth has 10 steps: incomplete
    ];
    let r = build_report(&gt, &preds, None, &ReportOptions::default()).unwrap();
    assert_eq!((r.n_samples, r.n_failed, r.failed_by_type["incomplete"]), (1, 2, 2));
    // The scored one is 1 m off at every step it has; steps past it are not scored.
    assert!((r.l2_avg.avg - 1.0).abs() < 1e-12 && r.l2_max.at_5s.is_none(), "{:?}", r.l2_avg);
    // The file keeps the six waypoints and reads back.
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("pred.jsonl");
    write_predictions(&path, &preds).unwrap();
    assert_eq!(read_predictions(&path).unwrap()[0].waypoints.len(), 6);
}
