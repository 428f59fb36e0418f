//! The Rust report against the peers' formulas re-implemented in numpy/shapely
//! (`tools/peer_metrics.py`, committed fixture): every figure must match to 1e-6.

use std::collections::HashMap;
use std::path::Path;

use maxv1_data::index::read_index;
use maxv1_eval::collision::{FutureAgents, Rect};
use maxv1_eval::l2::Protocol;
use maxv1_eval::predictions::read_predictions;
use maxv1_eval::report::{ReportOptions, build_report};
use serde_json::Value;

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn close(a: f64, b: &Value, what: &str) {
    let b = b.as_f64().unwrap_or_else(|| panic!("{what}: expected a number, got {b}"));
    assert!((a - b).abs() < 1e-6, "{what}: rust {a} vs numpy {b}");
}

#[test]
fn report_matches_numpy_reference() {
    let gt = read_index(&fixture("peer_gt.jsonl")).unwrap();
    let preds = read_predictions(&fixture("peer_pred.jsonl")).unwrap();
    let raw: HashMap<String, Vec<Vec<[f64; 5]>>> =
        serde_json::from_str(&std::fs::read_to_string(fixture("peer_agents.json")).unwrap()).unwrap();
    let agents: HashMap<String, FutureAgents> = raw
        .into_iter()
        .map(|(tok, steps)| {
            let steps = steps
                .into_iter()
                .map(|s| {
                    s.into_iter().map(|[x, y, l, w, yaw]| Rect { center: [x, y], length: l, width: w, yaw }).collect()
                })
                .collect();
            (tok, FutureAgents { steps })
        })
        .collect();
    let expected: Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("peer_expected.json")).unwrap()).unwrap();
    for (protocol, key) in [(Protocol::Valid, "valid"), (Protocol::Uniad, "uniad")] {
        let r =
            build_report(&gt, &preds, Some(&agents), &ReportOptions { protocol, ..ReportOptions::default() }).unwrap();
        let e = &expected[key];
        for (conv, h) in [("l2_avg", &r.l2_avg), ("l2_max", &r.l2_max)] {
            for (col, v) in
                [("1s", h.at_1s), ("2s", h.at_2s), ("3s", h.at_3s), ("avg", h.avg), ("5s", h.at_5s.unwrap())]
            {
                close(v, &e[conv][col], &format!("{key} {conv} {col}"));
            }
        }
        for k in 0..10 {
            close(r.per_step[k].unwrap(), &e["per_step"][k], &format!("{key} per_step {k}"));
        }
        let rs = r.rescaled.as_ref().unwrap();
        for (conv, h) in [("l2_avg", &rs.l2_avg), ("l2_max", &rs.l2_max)] {
            for (col, v) in [("1s", h.at_1s), ("2s", h.at_2s), ("3s", h.at_3s), ("avg", h.avg)] {
                close(v, &e["rescaled"][conv][col], &format!("{key} rescaled {conv} {col}"));
            }
        }
        close(r.lambda_star.unwrap(), &expected["lambda_star"], "lambda*");
        let c = r.collision.as_ref().unwrap();
        for (col, v) in [("1s", c.at_1s), ("2s", c.at_2s), ("3s", c.at_3s), ("avg", c.avg)] {
            close(v, &e["collision"][col], &format!("{key} collision {col}"));
        }
        for k in 0..10 {
            close(c.per_step[k].unwrap(), &e["collision"]["per_step"][k], &format!("{key} collision step {k}"));
        }
        assert!(c.per_step.iter().flatten().any(|&v| v > 0.0), "the fixture exercises collisions");
        assert!(c.skipped_gt_collisions > 0, "the fixture exercises skipped ground-truth collisions");
        // The listed hits are the counted ones, step by step, and name samples of the set.
        for k in 0..10 {
            let listed = c.hits.iter().filter(|h| h.step == k + 1).count();
            let counted = match protocol {
                Protocol::Valid => c.per_step[k].unwrap() * c.n_per_step[k] as f64,
                Protocol::Uniad => c.per_step[k].unwrap() * gt.len() as f64,
            };
            assert_eq!(listed, counted.round() as usize, "{key} hits listed at step {}", k + 1);
        }
        assert!(c.hits.iter().all(|h| gt.iter().any(|g| g.sample_token == h.sample_token)));
    }
    // The fixture is built so that the two protocols disagree at 3 s.
    let v = build_report(&gt, &preds, None, &ReportOptions::default()).unwrap();
    let u = build_report(&gt, &preds, None, &ReportOptions { protocol: Protocol::Uniad, ..ReportOptions::default() })
        .unwrap();
    assert!((v.l2_max.at_3s - u.l2_max.at_3s).abs() > 0.1);
}
