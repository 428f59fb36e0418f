//! Collision rate of a planned trajectory with the ground-truth agents (beyond the paper; UniAD,
//! ST-P3, VAD and OpenDriveVLA report it).
//!
//! Definition used here (after UniAD's `planning_metrics.py`, `evaluate_coll`):
//! - At each future step k the ego is a rectangle of 4.084 m x 1.85 m (UniAD's ego size) whose
//!   centre is 0.5 m ahead of the ego origin, turned to the heading of the trajectory at that
//!   step: the direction from waypoint k-1 to waypoint k (waypoint -1 = the origin); when the
//!   ego moves less than 0.1 m in a step the previous heading is kept (initially +x).
//! - The agents are the ground-truth boxes (`vehicle.*` and `human.pedestrian.*`
//!   `sample_annotation`s) of the (k+1)-th next sample, in the current ego frame, with their yaw.
//! - A collision is a non-empty intersection of the two rotated rectangles (separating-axis
//!   test, exact, touching counts); no raster.
//! - Steps whose ground-truth step is invalid, and steps where the ground-truth trajectory itself
//!   collides (annotation noise; UniAD skips them too), are not counted; the report says how many
//!   were skipped.
//! - The per-step rate is collisions over counted sample-steps under the `valid` protocol; under
//!   `uniad` it is collisions over *all* samples, as UniAD's `obj_box_col / total` (skipped and
//!   invalid steps then count as collision-free). The 1/2/3 s figures average the per-step rates
//!   over the steps k < 2T (the ST-P3 convention).

use std::collections::HashMap;

use maxv1_data::DataError;
use maxv1_data::geometry::Pose;
use maxv1_data::nuscenes::NuScenes;
use maxv1_data::waypoints::{NUM_WAYPOINTS, Trajectory};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::l2::{Prediction, Protocol};

/// UniAD's ego box: length, width (m), and the offset of its centre ahead of the ego origin.
pub const EGO_LENGTH: f64 = 4.084;
/// Ego width (m).
pub const EGO_WIDTH: f64 = 1.85;
/// Ego box centre ahead of the ego origin (m).
pub const EGO_CENTER_AHEAD: f64 = 0.5;

/// A rectangle on the ground plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    /// Centre (m).
    pub center: [f64; 2],
    /// Extent along the heading (m).
    pub length: f64,
    /// Extent across the heading (m).
    pub width: f64,
    /// Heading (rad).
    pub yaw: f64,
}

impl Rect {
    /// The four corners, counter-clockwise.
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
            .map(|(a, b)| [self.center[0] + c * a - s * b, self.center[1] + s * a + c * b])
    }
}

/// Whether two rectangles intersect (closed sets: touching counts), by the separating-axis theorem.
pub fn intersects(a: &Rect, b: &Rect) -> bool {
    let (ca, cb) = (a.corners(), b.corners());
    let axes = [a.yaw, a.yaw + std::f64::consts::FRAC_PI_2, b.yaw, b.yaw + std::f64::consts::FRAC_PI_2];
    axes.iter().all(|&t| {
        let (s, c) = t.sin_cos();
        let proj = |pts: &[[f64; 2]; 4]| {
            pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                let v = c * p[0] + s * p[1];
                (lo.min(v), hi.max(v))
            })
        };
        let ((alo, ahi), (blo, bhi)) = (proj(&ca), proj(&cb));
        // A tiny tolerance so that exactly touching boxes are not split by rounding.
        ahi >= blo - 1e-9 && bhi >= alo - 1e-9
    })
}

/// The ego rectangle at every step of a trajectory.
pub fn ego_boxes(points: &[[f64; 2]; NUM_WAYPOINTS]) -> [Rect; NUM_WAYPOINTS] {
    let mut yaw = 0.0;
    let mut prev = [0.0, 0.0];
    std::array::from_fn(|k| {
        let p = points[k];
        let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
        if dx.hypot(dy) >= 0.1 {
            yaw = dy.atan2(dx);
        }
        prev = p;
        let (s, c) = f64::sin_cos(yaw);
        Rect {
            center: [p[0] + EGO_CENTER_AHEAD * c, p[1] + EGO_CENTER_AHEAD * s],
            length: EGO_LENGTH,
            width: EGO_WIDTH,
            yaw,
        }
    })
}

/// The ground-truth agent boxes of one sample's future, per step, in its ego frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FutureAgents {
    /// Boxes at step k (of the (k+1)-th next sample); empty past the scene's end.
    pub steps: Vec<Vec<Rect>>,
}

/// Collision figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollisionReport {
    /// Mean per-step rate over steps k < 2 (ST-P3 convention).
    #[serde(rename = "1s", deserialize_with = "crate::l2::nan_if_null")]
    pub at_1s: f64,
    /// Over steps k < 4.
    #[serde(rename = "2s", deserialize_with = "crate::l2::nan_if_null")]
    pub at_2s: f64,
    /// Over steps k < 6.
    #[serde(rename = "3s", deserialize_with = "crate::l2::nan_if_null")]
    pub at_3s: f64,
    /// Mean of the three.
    #[serde(deserialize_with = "crate::l2::nan_if_null")]
    pub avg: f64,
    /// Rate per step (`null` where nothing was counted).
    pub per_step: Vec<Option<f64>>,
    /// Sample-steps skipped because the ground truth itself collides.
    pub skipped_gt_collisions: usize,
    /// Counted sample-steps per step.
    pub n_per_step: Vec<usize>,
    /// Every counted sample-step where the prediction collides, in input order: which samples
    /// to look at (and draw) when the rate is high.
    #[serde(default)]
    pub hits: Vec<CollisionHit>,
}

/// One sample-step where the predicted ego box overlaps an agent's.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CollisionHit {
    /// The sample.
    pub sample_token: String,
    /// The waypoint, 1..=10 (at `0.5 x step` s).
    pub step: usize,
}

/// Collision rates of `preds` against the future agents of each sample (`tokens` names them
/// in [`CollisionReport::hits`]).
pub fn collision_rates(
    preds: &[Prediction],
    gts: &[Trajectory],
    agents: &[&FutureAgents],
    tokens: &[&str],
    protocol: Protocol,
) -> CollisionReport {
    let mut hits = [0usize; NUM_WAYPOINTS];
    let mut n = [0usize; NUM_WAYPOINTS];
    let mut skipped = 0;
    let mut listed = Vec::new();
    for (((p, g), a), token) in preds.iter().zip(gts).zip(agents).zip(tokens) {
        let (pe, ge) = (ego_boxes(&p.points), ego_boxes(&g.points));
        for k in 0..NUM_WAYPOINTS {
            let Some(boxes) = a.steps.get(k).filter(|_| g.valid[k]) else { continue };
            if boxes.iter().any(|b| intersects(&ge[k], b)) {
                skipped += 1;
                continue;
            }
            n[k] += 1;
            if boxes.iter().any(|b| intersects(&pe[k], b)) {
                hits[k] += 1;
                listed.push(CollisionHit { sample_token: token.to_string(), step: k + 1 });
            }
        }
    }
    let denominator = |k: usize| match protocol {
        Protocol::Valid => n[k],
        Protocol::Uniad => preds.len(),
    };
    let per_step: Vec<Option<f64>> =
        (0..NUM_WAYPOINTS).map(|k| (denominator(k) > 0).then(|| hits[k] as f64 / denominator(k) as f64)).collect();
    let upto = |t: usize| (0..2 * t).map(|k| per_step[k].unwrap_or(0.0)).sum::<f64>() / (2 * t) as f64;
    let (a, b, c) = (upto(1), upto(2), upto(3));
    CollisionReport {
        at_1s: a,
        at_2s: b,
        at_3s: c,
        avg: (a + b + c) / 3.0,
        per_step,
        skipped_gt_collisions: skipped,
        n_per_step: n.to_vec(),
        hits: listed,
    }
}

/// A planner's collision rate with one axis of its trajectories replaced by the ground
/// truth's: the collisions its longitudinal errors cause alone (its x, the truth's y) and those
/// its lateral errors cause alone (the truth's x, its y). A planner that reads the speed but not
/// the road's course collides in the second and not the first. The two need not add up to the
/// whole: a box can hit only when both axes are off, or under either alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollisionAttribution {
    /// The prediction's x (forward) with the ground truth's y (left).
    pub truth_y: CollisionReport,
    /// The ground truth's x with the prediction's y.
    pub truth_x: CollisionReport,
}

impl CollisionAttribution {
    /// Both 3 s rates, in percent, with what each isolates.
    pub fn in_words(&self) -> String {
        format!(
            "with the ground truth's y {:.2} (longitudinal errors alone), with its x {:.2} (lateral errors alone)",
            100.0 * self.truth_y.at_3s,
            100.0 * self.truth_x.at_3s
        )
    }
}

/// [`collision_rates`] of `preds` with the ground truth's y, then with its x, at every valid
/// step (the heading of each step follows the mixed waypoints, as the ego box's does).
pub fn collision_attribution(
    preds: &[Prediction],
    gts: &[Trajectory],
    agents: &[&FutureAgents],
    tokens: &[&str],
    protocol: Protocol,
) -> CollisionAttribution {
    let with_truth = |axis| preds.iter().zip(gts).map(|(p, g)| with_truth_axis(p, g, axis)).collect::<Vec<_>>();
    CollisionAttribution {
        truth_y: collision_rates(&with_truth(1), gts, agents, tokens, protocol),
        truth_x: collision_rates(&with_truth(0), gts, agents, tokens, protocol),
    }
}

/// `p` with coordinate `axis` (0: x, 1: y) taken from `g` at each of `g`'s valid steps.
fn with_truth_axis(p: &Prediction, g: &Trajectory, axis: usize) -> Prediction {
    let mut q = *p;
    for k in (0..NUM_WAYPOINTS).filter(|&k| g.valid[k]) {
        q.points[k][axis] = g.points[k][axis];
    }
    q
}

/// The vehicle and pedestrian annotations of each sample of a loaded nuScenes version
/// (annotations loaded).
#[derive(Debug)]
pub struct AgentIndex {
    by_sample: HashMap<usize, Vec<usize>>,
}

impl AgentIndex {
    /// One pass over `instance` and `sample_annotation`.
    pub fn new(db: &NuScenes) -> Result<AgentIndex> {
        let mut keep_instance = HashMap::new();
        for inst in db.instance.rows() {
            let cat = db.category.get(&inst.category_token, || format!("instance '{}'.category_token", inst.token))?;
            keep_instance.insert(
                inst.token.clone(),
                cat.name.starts_with("vehicle.") || cat.name.starts_with("human.pedestrian."),
            );
        }
        let mut by_sample: HashMap<usize, Vec<usize>> = HashMap::new();
        for (i, a) in db.sample_annotation.rows().iter().enumerate() {
            let keep = *keep_instance.get(&a.instance_token).ok_or_else(|| DataError::DanglingToken {
                table: "instance",
                token: a.instance_token.to_string(),
                from: format!("sample_annotation '{}'.instance_token", a.token),
            })?;
            if keep {
                let s = db.sample.index_of(&a.sample_token).ok_or_else(|| DataError::DanglingToken {
                    table: "sample",
                    token: a.sample_token.to_string(),
                    from: format!("sample_annotation '{}'.sample_token", a.token),
                })?;
                by_sample.entry(s).or_default().push(i);
            }
        }
        Ok(AgentIndex { by_sample })
    }

    /// The boxes of sample row `sample` in the frame given by `ego_from_global`.
    pub fn boxes(&self, db: &NuScenes, sample: usize, ego_from_global: &Pose) -> Vec<Rect> {
        let Some(anns) = self.by_sample.get(&sample) else { return Vec::new() };
        anns.iter()
            .map(|&ai| {
                let a = &db.sample_annotation.rows()[ai];
                let c = ego_from_global * Point3::from(a.translation);
                let [w, x, y, z] = a.rotation;
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
                let heading = ego_from_global.rotation * (q * Vector3::x());
                Rect { center: [c.x, c.y], length: a.size[1], width: a.size[0], yaw: heading.y.atan2(heading.x) }
            })
            .collect()
    }
}

/// The future agents of every sample of a loaded nuScenes version (annotations loaded), in each
/// sample's ego frame (at its LIDAR_TOP keyframe), keyed by sample token.
pub fn future_agents(db: &NuScenes) -> Result<HashMap<String, FutureAgents>> {
    let agents = AgentIndex::new(db)?;
    let keyframes = db.keyframe_lookup()?;
    let mut out = HashMap::new();
    for si in 0..db.scene.len() {
        let scene = db.scene_samples(si, &keyframes)?;
        let chain = db.scene_chain(&db.scene.rows()[si])?;
        for (i, s) in scene.samples.iter().enumerate() {
            let ego_from_global = s.lidar_top.global_from_ego.inverse();
            let steps =
                chain[i + 1..].iter().take(NUM_WAYPOINTS).map(|&row| agents.boxes(db, row, &ego_from_global)).collect();
            out.insert(s.token.to_string(), FutureAgents { steps });
        }
    }
    Ok(out)
}

/// [`future_agents`] of a dataroot's tables (its version folder found when there is only one).
pub fn load_future_agents(dataroot: &std::path::Path, version: Option<&str>) -> Result<HashMap<String, FutureAgents>> {
    let version = maxv1_data::nuscenes::resolve_version(dataroot, version)?;
    let db = NuScenes::load(dataroot, &version, maxv1_data::nuscenes::LoadOptions { annotations: true })?;
    future_agents(&db)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(x: f64, y: f64, yaw_deg: f64) -> Rect {
        Rect { center: [x, y], length: 4.0, width: 2.0, yaw: yaw_deg.to_radians() }
    }

    #[test]
    fn separated_touching_and_rotated_overlap() {
        // Side by side with a 0.5 m gap: separated.
        assert!(!intersects(&rect(0.0, 0.0, 0.0), &rect(0.0, 2.5, 0.0)));
        // Exactly touching along a long edge.
        assert!(intersects(&rect(0.0, 0.0, 0.0), &rect(0.0, 2.0, 0.0)));
        // Touching corner to corner.
        assert!(intersects(&rect(0.0, 0.0, 0.0), &rect(4.0, 2.0, 0.0)));
        // Rotated 45 deg: its corner reaches sqrt(4+1)=2.236 m along the diagonal... placed so the
        // axis-aligned bounding boxes overlap but the rectangles do not.
        let r = rect(3.9, 2.9, 45.0);
        assert!(!intersects(&rect(0.0, 0.0, 0.0), &r));
        // Nudged closer, they overlap.
        assert!(intersects(&rect(0.0, 0.0, 0.0), &rect(3.2, 2.2, 45.0)));
        // Crossing at 90 deg through the centre.
        assert!(intersects(&rect(0.0, 0.0, 0.0), &rect(0.0, 0.0, 90.0)));
    }

    #[test]
    fn ego_box_follows_the_trajectory_heading() {
        let pts: [[f64; 2]; 10] = std::array::from_fn(|k| [0.0, (k + 1) as f64 * 2.0]); // straight left
        let b = ego_boxes(&pts);
        assert!((b[0].yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((b[0].center[1] - 2.5).abs() < 1e-12 && b[0].center[0].abs() < 1e-12);
        // Standing still keeps the initial heading.
        let b = ego_boxes(&[[0.0; 2]; 10]);
        assert_eq!(b[9].yaw, 0.0);
        assert!((b[9].center[0] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn rates_skip_gt_collisions_and_invalid_steps() {
        // GT drives straight at 5 m/step; an agent is parked at x = 20 m, 3 m to the left.
        let gt = Trajectory { points: std::array::from_fn(|k| [5.0 * (k + 1) as f64, 0.0]), valid: [true; 10] };
        let parked = Rect { center: [20.0, 3.0], length: 4.0, width: 1.8, yaw: 0.0 };
        let agents = FutureAgents { steps: vec![vec![parked]; 10] };
        // The prediction swerves 3 m left from step 3 on: it hits the car at steps 3 (x = 20).
        let mut pred = Prediction { points: gt.points };
        for k in 3..10 {
            pred.points[k][1] = 3.0;
        }
        let r = collision_rates(&[pred], &[gt], &[&agents], &["s0"], Protocol::Valid);
        assert_eq!(r.per_step[3], Some(1.0));
        // The car (x 18..22) overlaps the swerved ego box at x = 20 only: waypoint 4.
        assert_eq!(r.hits, vec![CollisionHit { sample_token: "s0".into(), step: 4 }]);
        assert_eq!(r.per_step[0], Some(0.0));
        assert_eq!(r.skipped_gt_collisions, 0);
        // 2 s: steps 0..4, one hit -> 0.25.
        assert!((r.at_2s - 0.25).abs() < 1e-12);
        // An agent on the GT path: those steps are skipped, not counted.
        let blocking =
            FutureAgents { steps: vec![vec![Rect { center: [10.5, 0.0], length: 4.0, width: 1.8, yaw: 0.0 }]; 10] };
        let r = collision_rates(&[pred], &[gt], &[&blocking], &["s0"], Protocol::Valid);
        assert!(r.skipped_gt_collisions >= 1);
        assert!(r.n_per_step[1] == 0);
        // Invalid steps are not counted.
        let mut short = gt;
        short.valid[5..].fill(false);
        let r = collision_rates(&[pred], &[short], &[&agents], &["s0"], Protocol::Valid);
        assert_eq!(r.n_per_step[6], 0);
        assert_eq!(r.per_step[6], None);
    }

    #[test]
    fn attribution_tells_a_steering_error_from_a_speed_error() {
        // GT drives straight at 5 m/step and stops behind a lead car that stands at x = 32 m.
        let gt =
            Trajectory { points: std::array::from_fn(|k| [(5.0 * (k + 1) as f64).min(25.0), 0.0]), valid: [true; 10] };
        let parked = Rect { center: [20.0, 3.0], length: 4.0, width: 1.8, yaw: 0.0 };
        let lead = Rect { center: [32.0, 0.0], length: 4.0, width: 1.8, yaw: 0.0 };
        let agents = FutureAgents { steps: vec![vec![parked, lead]; 10] };
        // Steers 3 m left from waypoint 4 on (into the parked car at x = 20) at the right speed.
        let mut steers = Prediction { points: gt.points };
        for k in 3..10 {
            steers.points[k][1] = 3.0;
        }
        // Keeps its lane and never stops: 5 m/step into the lead car (x 30..34) at waypoints 6 and 7.
        let speeds = Prediction { points: std::array::from_fn(|k| [5.0 * (k + 1) as f64, 0.0]) };
        let preds = [steers, speeds];
        let a = collision_attribution(&preds, &[gt, gt], &[&agents, &agents], &["s", "v"], Protocol::Valid);
        let hit = |r: &CollisionReport| r.hits.iter().map(|h| (h.sample_token.clone(), h.step)).collect::<Vec<_>>();
        // With the truth's y only the speed error is left; with the truth's x only the steering.
        assert_eq!(hit(&a.truth_y), vec![("v".to_string(), 6), ("v".to_string(), 7)]);
        assert_eq!(hit(&a.truth_x), vec![("s".to_string(), 4)]);
        let whole = collision_rates(&preds, &[gt, gt], &[&agents, &agents], &["s", "v"], Protocol::Valid);
        assert_eq!(whole.hits.len(), 3);
        // 3 s: the mean of the per-step rates over waypoints 1..=6 of the two samples; each
        // reading leaves one hit among them (waypoint 6, then waypoint 4): 0.5 / 6.
        assert!((a.truth_y.at_3s - 0.5 / 6.0).abs() < 1e-12);
        assert!((a.truth_x.at_3s - 0.5 / 6.0).abs() < 1e-12);
    }
}
