//! Ground-truth future waypoints and the heading category used by balanced sampling.
//!
//! Waypoint k (k = 1..10) is the ego position at the k-th next keyframe sample of the same
//! scene (0.5 s apart), taken from the ego poses of the LIDAR_TOP keyframes and expressed in the
//! ego frame of the current sample (x forward, y left) with the full 3-D rotation. Steps past the
//! scene's end are invalid and hold `[0, 0]` (as the planning ground truth of UniAD and ST-P3).

use serde::{Deserialize, Serialize};

use crate::geometry::Pose;

/// Waypoints per trajectory: 5 s at 2 Hz.
pub const NUM_WAYPOINTS: usize = 10;
/// Seconds between waypoints.
pub const WAYPOINT_DT: f64 = 0.5;

/// The frame a trajectory is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrajectoryFrame {
    /// Ego frame of the current sample: x forward, y left (Max-V1).
    #[default]
    Ego,
    /// Current LIDAR_TOP frame (x right, y forward in nuScenes): the UniAD / ST-P3 / VAD convention.
    Lidar,
}

/// Ten future positions with their validity mask.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// `(x, y)` in metres.
    pub points: [[f64; 2]; NUM_WAYPOINTS],
    /// Whether step k exists (the scene has a (k+1)-th next sample).
    pub valid: [bool; NUM_WAYPOINTS],
}

/// The future ego positions of `future` (ego poses of the next samples, at most 10 used) in the
/// frame of `now`.
///
/// `now` and every `future` pose are `global_from_ego` at the LIDAR_TOP keyframes;
/// `ego_from_lidar` is the current LIDAR_TOP calibration (used for [`TrajectoryFrame::Lidar`]).
pub fn future_waypoints(now: &Pose, future: &[Pose], frame: TrajectoryFrame, ego_from_lidar: &Pose) -> Trajectory {
    let ego_from_global = now.inverse();
    let lidar_from_ego = ego_from_lidar.inverse();
    let mut t = Trajectory { points: [[0.0; 2]; NUM_WAYPOINTS], valid: [false; NUM_WAYPOINTS] };
    for (k, pose) in future.iter().take(NUM_WAYPOINTS).enumerate() {
        let p_global = nalgebra::Point3::from(pose.translation.vector);
        let p_ego = ego_from_global * p_global;
        let p = match frame {
            TrajectoryFrame::Ego => p_ego,
            TrajectoryFrame::Lidar => lidar_from_ego * p_ego,
        };
        t.points[k] = [p.x, p.y];
        t.valid[k] = true;
    }
    t
}

/// Heading category of a sample (balanced sampling, paper section "Balanced sampling").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadingCategory {
    /// Moving, less than the lateral threshold sideways.
    Straight,
    /// Lateral offset at least the threshold to the left.
    Left,
    /// Lateral offset at least the threshold to the right.
    Right,
    /// Moves less than the wait distance.
    Wait,
}

impl HeadingCategory {
    /// All four, in report order.
    pub const ALL: [HeadingCategory; 4] = [Self::Straight, Self::Left, Self::Right, Self::Wait];

    /// Lowercase name as written in the index.
    pub fn name(self) -> &'static str {
        match self {
            Self::Straight => "straight",
            Self::Left => "left",
            Self::Right => "right",
            Self::Wait => "wait",
        }
    }
}

/// Which rule sorts moving samples into `straight`, `left` and `right`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CategoryRule {
    /// The lateral position at the category step (UniAD's driving-command rule).
    #[default]
    Position,
    /// How far the ego has turned by the category step: the paper's "simple heading direction".
    Heading,
}

impl std::str::FromStr for CategoryRule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "position" => Ok(CategoryRule::Position),
            "heading" => Ok(CategoryRule::Heading),
            _ => Err(format!("unknown category rule '{s}' (expected position or heading)")),
        }
    }
}

/// Thresholds of [`categorize`] and [`category_of`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CategoryThresholds {
    /// Waypoint index used (default 5: the 3 s waypoint).
    pub step: usize,
    /// Below this distance from the origin (m) the sample is `wait` (default 1.0).
    pub wait_distance: f64,
    /// Lateral offset (m) at or beyond which the sample is `left` / `right` (default 2.0).
    pub lateral: f64,
    /// The rule for moving samples (default: position).
    #[serde(default)]
    pub rule: CategoryRule,
    /// Under the heading rule, the yaw change (degrees, left positive) at or beyond which the
    /// sample is `left` / `right` (default 10).
    #[serde(default = "default_heading_deg")]
    pub heading_deg: f64,
}

fn default_heading_deg() -> f64 {
    // On the demo world the yaw change at 3 s has a lane-keeping shoulder up to ~10 deg (curved
    // roads, lane changes) and a turning tail beyond it; 10 deg is also where the heading rule
    // agrees best with the position rule (docs/data.md).
    10.0
}

impl Default for CategoryThresholds {
    fn default() -> Self {
        CategoryThresholds {
            step: 5,
            wait_distance: 1.0,
            lateral: 2.0,
            rule: CategoryRule::Position,
            heading_deg: default_heading_deg(),
        }
    }
}

impl CategoryThresholds {
    /// Whether the thresholds can classify: the step one of the ten waypoints, the distances
    /// finite and not negative, the yaw threshold inside (0, 180) degrees.
    pub fn check(&self) -> crate::Result<()> {
        let out = |option: &'static str, value: String, expected: &str| {
            Err(crate::DataError::OutOfRange { option, value, expected: expected.into() })
        };
        if self.step >= NUM_WAYPOINTS {
            return out("category_step", self.step.to_string(), "0..=9 (a waypoint index; 5 = 3 s)");
        }
        for (option, v) in [("wait_distance", self.wait_distance), ("lateral", self.lateral)] {
            if !(v.is_finite() && v >= 0.0) {
                return out(option, v.to_string(), "a distance >= 0 (m)");
            }
        }
        if !(self.heading_deg.is_finite() && self.heading_deg > 0.0 && self.heading_deg < 180.0) {
            return out("heading_deg", self.heading_deg.to_string(), "inside (0, 180) degrees");
        }
        Ok(())
    }
}

/// The yaw of each future pose in the frame of `now` (radians, left positive, in (-pi, pi]);
/// poses as for [`future_waypoints`].
pub fn future_yaws(now: &Pose, future: &[Pose]) -> [f64; NUM_WAYPOINTS] {
    let mut yaw = [0.0; NUM_WAYPOINTS];
    let ego_from_global = now.inverse();
    for (k, pose) in future.iter().take(NUM_WAYPOINTS).enumerate() {
        // The future heading (its x axis) seen from the current ego frame.
        let forward = (ego_from_global * pose).rotation * nalgebra::Vector3::x();
        yaw[k] = forward.y.atan2(forward.x);
    }
    yaw
}

/// The heading category under `th.rule`: [`categorize`] (position), or by heading: `wait` as
/// for position, else `left` if the yaw change at the category step (or the last valid step
/// before it) is at least `heading_deg`, `right` if at most `-heading_deg`, else `straight`.
/// `yaw[k]` is the yaw of waypoint k in the current frame ([`future_yaws`]).
pub fn category_of(t: &Trajectory, yaw: &[f64; NUM_WAYPOINTS], th: &CategoryThresholds) -> HeadingCategory {
    let Some(k) = category_step(t, th) else { return HeadingCategory::Wait };
    let p = t.points[k];
    let (left, right) = match th.rule {
        CategoryRule::Position => (p[1] >= th.lateral, p[1] <= -th.lateral),
        CategoryRule::Heading => (yaw[k].to_degrees() >= th.heading_deg, yaw[k].to_degrees() <= -th.heading_deg),
    };
    if p[0].hypot(p[1]) < th.wait_distance {
        HeadingCategory::Wait
    } else if left {
        HeadingCategory::Left
    } else if right {
        HeadingCategory::Right
    } else {
        HeadingCategory::Straight
    }
}

/// The waypoint a category is read at: `th.step`, or the last valid one before it.
fn category_step(t: &Trajectory, th: &CategoryThresholds) -> Option<usize> {
    (0..=th.step.min(NUM_WAYPOINTS - 1)).rev().find(|&k| t.valid[k])
}

/// Heading category of an ego-frame trajectory: the waypoint at `th.step`, or the last valid one
/// before it when that step is invalid; `wait` if it is within `wait_distance` of the origin
/// (so a sample with no valid future at all is `wait`), else `left` if y >= `lateral`, `right`
/// if y <= -`lateral`, else `straight`.
pub fn categorize(t: &Trajectory, th: &CategoryThresholds) -> HeadingCategory {
    category_of(t, &[0.0; NUM_WAYPOINTS], &CategoryThresholds { rule: CategoryRule::Position, ..*th })
}

#[cfg(test)]
mod tests {
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

    use super::*;
    use crate::geometry::planar_pose;

    fn traj(points: &[[f64; 2]]) -> Trajectory {
        let mut t = Trajectory { points: [[0.0; 2]; NUM_WAYPOINTS], valid: [false; NUM_WAYPOINTS] };
        for (k, p) in points.iter().enumerate() {
            t.points[k] = *p;
            t.valid[k] = true;
        }
        t
    }

    #[test]
    fn straight_line_at_constant_speed_in_a_rotated_world() {
        // Ego heading 30 deg in the global frame, 5 m per step.
        let yaw = 30f64.to_radians();
        let poses: Vec<Pose> = (0..=10)
            .map(|k| {
                let d = 5.0 * k as f64;
                planar_pose(100.0 + d * yaw.cos(), -50.0 + d * yaw.sin(), 0.0, yaw)
            })
            .collect();
        let t = future_waypoints(&poses[0], &poses[1..], TrajectoryFrame::Ego, &Pose::identity());
        for k in 0..10 {
            assert!((t.points[k][0] - 5.0 * (k + 1) as f64).abs() < 1e-9);
            assert!(t.points[k][1].abs() < 1e-9);
            assert!(t.valid[k]);
        }
    }

    #[test]
    fn arc_with_roll_and_pitch_uses_the_full_rotation() {
        // Left arc of radius 20 m on flat ground; the current pose is pitched 5 deg nose-down and
        // rolled 3 deg. A yaw-only frame would give the planar arc; the full rotation tilts it.
        let r = 20.0;
        let dtheta = 0.1f64;
        let (roll, pitch) = (3f64.to_radians(), 5f64.to_radians());
        let now = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(roll, pitch, 0.0),
        );
        let future: Vec<Pose> = (1..=10)
            .map(|k| {
                let th = dtheta * k as f64;
                planar_pose(r * th.sin(), r * (1.0 - th.cos()), 0.0, th)
            })
            .collect();
        let t = future_waypoints(&now, &future, TrajectoryFrame::Ego, &Pose::identity());
        let rot_inv = now.rotation.inverse();
        for k in 0..10 {
            let th = dtheta * (k + 1) as f64;
            // Hand computation: p_ego = R^T p_global.
            let p = rot_inv * Vector3::new(r * th.sin(), r * (1.0 - th.cos()), 0.0);
            assert!((t.points[k][0] - p.x).abs() < 1e-12);
            assert!((t.points[k][1] - p.y).abs() < 1e-12);
            // And it is not the yaw-only answer (pitch shortens x by cos(pitch) ~ 0.4 % here).
            let planar_x = r * th.sin();
            assert!((t.points[k][0] - planar_x).abs() > 1e-3 * planar_x);
        }
        // Sanity of the hand computation itself: with no tilt the planar arc comes back.
        let flat = future_waypoints(&Pose::identity(), &future, TrajectoryFrame::Ego, &Pose::identity());
        assert!((flat.points[9][0] - r * 1.0f64.sin()).abs() < 1e-12);
        assert!((flat.points[9][1] - r * (1.0 - 1.0f64.cos())).abs() < 1e-12);
    }

    #[test]
    fn scene_end_is_masked() {
        let poses: Vec<Pose> = (1..=3).map(|k| planar_pose(k as f64, 0.0, 0.0, 0.0)).collect();
        let t = future_waypoints(&Pose::identity(), &poses, TrajectoryFrame::Ego, &Pose::identity());
        assert_eq!(t.valid, [true, true, true, false, false, false, false, false, false, false]);
        assert_eq!(t.points[3], [0.0, 0.0]);
        assert_eq!(t.points[2], [3.0, 0.0]);
    }

    #[test]
    fn lidar_frame_applies_the_lever_arm() {
        // nuScenes-like lidar: 0.94 m ahead of the ego origin, rotated -90 deg (x right, y forward).
        let ego_from_lidar = Isometry3::from_parts(
            Translation3::new(0.94, 0.0, 1.84),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_2),
        );
        let future = vec![planar_pose(5.0, 1.0, 0.0, 0.0)];
        let t = future_waypoints(&Pose::identity(), &future, TrajectoryFrame::Lidar, &ego_from_lidar);
        // Ego (5, 1) -> relative to lidar origin (4.06, 1); lidar x = -ego y, lidar y = ego x.
        assert!((t.points[0][0] - (-1.0)).abs() < 1e-12, "{:?}", t.points[0]);
        assert!((t.points[0][1] - 4.06).abs() < 1e-12, "{:?}", t.points[0]);
    }

    #[test]
    fn category_thresholds() {
        let th = CategoryThresholds::default();
        let at3 = |x: f64, y: f64| {
            let mut p = vec![[0.0, 0.0]; 10];
            p[5] = [x, y];
            categorize(&traj(&p), &th)
        };
        assert_eq!(at3(20.0, 0.0), HeadingCategory::Straight);
        assert_eq!(at3(20.0, 1.99), HeadingCategory::Straight);
        assert_eq!(at3(20.0, 2.0), HeadingCategory::Left);
        assert_eq!(at3(20.0, -2.0), HeadingCategory::Right);
        assert_eq!(at3(20.0, -1.99), HeadingCategory::Straight);
        assert_eq!(at3(0.99, 0.0), HeadingCategory::Wait);
        assert_eq!(at3(0.6, 0.8), HeadingCategory::Straight); // distance exactly 1.0 is not wait
        // 3 s invalid: the last valid waypoint decides.
        let t = traj(&[[1.0, 0.0], [2.0, -1.0], [3.0, -2.5]]);
        assert_eq!(categorize(&t, &th), HeadingCategory::Right);
        // Nothing valid: the origin, so wait.
        assert_eq!(categorize(&traj(&[]), &th), HeadingCategory::Wait);
        // Custom thresholds.
        let loose = CategoryThresholds { lateral: 3.0, ..th };
        assert_eq!(categorize(&traj(&[[1.0, 0.0], [2.0, 0.0], [3.0, 2.5]]), &loose), HeadingCategory::Straight);
    }

    #[test]
    fn heading_rule_looks_at_the_turn_not_the_offset() {
        // A lane change: 3 m to the left at 3 s but heading straight again; a turn begun late:
        // 1 m to the left but already 30 deg round.
        let heading = CategoryThresholds { rule: CategoryRule::Heading, ..CategoryThresholds::default() };
        let lane_change: Vec<Pose> =
            (1..=10).map(|k| planar_pose(5.0 * k as f64, (k.min(6) as f64) * 0.5, 0.0, 0.0)).collect();
        let late_turn: Vec<Pose> = (1..=10)
            .map(|k| planar_pose(5.0 * k as f64, if k >= 6 { 1.0 } else { 0.0 }, 0.0, if k >= 6 { 0.52 } else { 0.0 }))
            .collect();
        let now = Pose::identity();
        let id = Pose::identity();
        for (future, by_position, by_heading) in [
            (&lane_change, HeadingCategory::Left, HeadingCategory::Straight),
            (&late_turn, HeadingCategory::Straight, HeadingCategory::Left),
        ] {
            let t = future_waypoints(&now, future, TrajectoryFrame::Ego, &id);
            let yaw = future_yaws(&now, future);
            assert_eq!(category_of(&t, &yaw, &CategoryThresholds::default()), by_position);
            assert_eq!(category_of(&t, &yaw, &heading), by_heading);
        }
        // Yaw is relative to the current pose: a car already heading 90 deg that turns 20 deg
        // right has turned right.
        let now = planar_pose(0.0, 0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let future: Vec<Pose> =
            (1..=10).map(|k| planar_pose(0.0, 5.0 * k as f64, 0.0, std::f64::consts::FRAC_PI_2 - 0.35)).collect();
        let yaw = future_yaws(&now, &future);
        assert!((yaw[5].to_degrees() + 20.05).abs() < 0.01, "{}", yaw[5].to_degrees());
        let t = future_waypoints(&now, &future, TrajectoryFrame::Ego, &id);
        assert_eq!(category_of(&t, &yaw, &heading), HeadingCategory::Right);
        // Standing still is wait under either rule.
        let still: Vec<Pose> = (0..10).map(|_| planar_pose(0.3, 0.0, 0.0, 0.4)).collect();
        let t = future_waypoints(&Pose::identity(), &still, TrajectoryFrame::Ego, &id);
        assert_eq!(category_of(&t, &future_yaws(&Pose::identity(), &still), &heading), HeadingCategory::Wait);
    }
}
