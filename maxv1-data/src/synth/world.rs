//! The synthetic driving world: one scene's road network, traffic, traffic light and the ego's
//! simulated drive, all a pure function of `(seed, scene index)`.
//!
//! What the ego does next is visible in the front image: road curvature from the lane markings,
//! a red light and stop line ahead, a lead vehicle's distance, and the cruise speed from the lane
//! width (wider roads are driven faster). What is *not* visible is a small random drift of the
//! driver's target speed and when a red light will turn green; that is what keeps the
//! [`SceneWorld::oracle`] from being exact.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::road::{Piece, RoadGrid, RoadLine};
use crate::geometry::{Pose, planar_pose};
use crate::waypoints::{NUM_WAYPOINTS, WAYPOINT_DT};

/// Simulation step (s).
pub const SIM_DT: f64 = 0.05;
/// Comfortable lateral acceleration used for curve speeds (m/s^2).
const A_LAT: f64 = 2.0;

/// The kind of a scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneKind {
    /// Straight roads and gentle curves.
    Cruise,
    /// Following a lead vehicle.
    Follow,
    /// A traffic light with a stop line on the way.
    TrafficLight,
    /// A turn at an intersection (left when `true`).
    Turn(bool),
}

/// What a box is, for colours, lidar intensity and annotations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Material {
    /// A car (annotated as `vehicle.car`).
    Car,
    /// A pedestrian (annotated as `human.pedestrian.adult`).
    Pedestrian,
    /// A building.
    Building,
    /// Traffic light pole and housing.
    Pole,
    /// A lit traffic-light lamp (emissive).
    Lamp,
}

/// An oriented box in the global frame.
#[derive(Debug, Clone, Copy)]
pub struct BoxObj {
    /// Centre (m).
    pub center: [f64; 3],
    /// `[w, l, h]` as in nuScenes (width across, length along the heading).
    pub size: [f64; 3],
    /// Heading (rad).
    pub yaw: f64,
    /// Linear RGB in [0, 1].
    pub color: [f32; 3],
    /// Material.
    pub material: Material,
    /// Agent index for annotated objects.
    pub agent: Option<usize>,
}

/// A moving (or parked) road user on a road line.
#[derive(Debug, Clone)]
pub struct Agent {
    /// Car or pedestrian.
    pub material: Material,
    /// Road line it moves along.
    pub line: usize,
    /// Lateral offset (m, left positive).
    pub d: f64,
    /// Arc length at t = 0.
    pub s0: f64,
    /// Signed speed along the line (m/s).
    pub v: f64,
    /// `[w, l, h]`.
    pub size: [f64; 3],
    /// Colour.
    pub color: [f32; 3],
}

/// A traffic light guarding a stop line on the ego's road.
#[derive(Debug, Clone, Copy)]
pub struct Light {
    /// Arc length of the stop line on line 0.
    pub s_stop: f64,
    /// Time (s) it turns green (may be past the scene's end).
    pub t_green: f64,
    /// The far-side signal head: a line and an arc length on it past the junction or 14 m down
    /// the road. The near head, 1 m past the stop line, leaves the camera's view as the ego
    /// comes to the line (its lamp is 3.7 m above the camera, 21 deg is the top of the
    /// view), so only the far head shows a waiting ego why it waits, as at a real crossing.
    pub far: (usize, f64),
}

impl Light {
    /// Where the two signal heads stand: (line, arc length) of the near and the far one.
    pub fn heads(&self) -> [(usize, f64); 2] {
        [(0, self.s_stop + 1.0), self.far]
    }
}

/// One scene of the world.
#[derive(Debug)]
pub struct SceneWorld {
    /// Scene kind.
    pub kind: SceneKind,
    /// Road lines; line 0 is the ego's path.
    pub lines: Vec<RoadLine>,
    /// Frenet look-up grid over `lines`.
    pub grid: RoadGrid,
    /// Lane width (m).
    pub lane_w: f64,
    /// The driver's cruise speed (m/s).
    pub v_cruise: f64,
    /// Traffic light, if any.
    pub light: Option<Light>,
    /// Index of the lead vehicle in `agents`, if any.
    pub lead: Option<usize>,
    /// Road users.
    pub agents: Vec<Agent>,
    /// Buildings and traffic-light structure.
    pub statics: Vec<BoxObj>,
    /// nuScenes-style description.
    pub description: String,
    /// Ego arc length per simulation step.
    pub ego_s: Vec<f64>,
    /// Ego speed per simulation step.
    pub ego_v: Vec<f64>,
    /// Hidden drift of the target speed per simulation step.
    drift: Vec<f64>,
}

/// State the driver reacts to.
#[derive(Clone, Copy)]
struct DriveState {
    t: f64,
    s: f64,
    v: f64,
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

impl SceneWorld {
    /// Generates scene `index` of the world seeded by `seed`, simulated for `duration` seconds.
    pub fn generate(seed: u64, index: usize, duration: f64) -> SceneWorld {
        let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ (index as u64 + 1));
        let kind = match rng.random_range(0..100) {
            0..30 => SceneKind::Cruise,
            30..45 => SceneKind::Follow,
            45..70 => SceneKind::TrafficLight,
            70..85 => SceneKind::Turn(true),
            _ => SceneKind::Turn(false),
        };
        let v_cruise = match kind {
            SceneKind::Turn(_) => uniform(&mut rng, 5.0, 10.0),
            _ => uniform(&mut rng, 4.0, 14.0),
        };
        // Wider lanes are driven faster: the visual cue for speed.
        let lane_w = 2.8 + 0.1 * v_cruise + uniform(&mut rng, -0.1, 0.1);
        let start = [uniform(&mut rng, 300.0, 2500.0), uniform(&mut rng, 300.0, 2500.0)];
        let yaw0 = uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI);
        let need = v_cruise * (duration + 2.0) + 140.0;

        let mut lines = Vec::new();
        let mut light = None;
        let mut start_waiting = false;
        let mut pieces = Vec::new();
        match kind {
            SceneKind::Turn(left) => {
                let l_in = uniform(&mut rng, 2.0, 10.0) * v_cruise + 15.0;
                let r = uniform(&mut rng, 9.0, 14.0);
                let sign = if left { 1.0 } else { -1.0 };
                pieces.push(Piece::Straight(l_in));
                pieces.push(Piece::Arc(r, sign * std::f64::consts::FRAC_PI_2));
                pieces.push(Piece::Straight(need));
                let ego = RoadLine::from_pieces(start, yaw0, &pieces);
                // The road goes on straight through the intersection, and a cross road comes in
                // from the other side: a four-way crossing.
                let (entry, h_in) = ego.at(l_in);
                let stub = RoadLine::from_pieces(entry, h_in, &[Piece::Straight(2.0 * r + 40.0)]);
                let s_exit = l_in + r * std::f64::consts::FRAC_PI_2;
                let (exit, h_out) = ego.at(s_exit);
                let back = [exit[0] - (2.0 * r + 40.0) * h_out.cos(), exit[1] - (2.0 * r + 40.0) * h_out.sin()];
                let cross = RoadLine::from_pieces(back, h_out, &[Piece::Straight(2.0 * r + 40.0)]);
                if rng.random_bool(0.5) {
                    // The far head stands past the cross road, on the straight road through.
                    let far = (1, r + lane_w + 3.0);
                    light = Some(Light { s_stop: l_in - 2.0, t_green: uniform(&mut rng, 0.0, duration + 6.0), far });
                }
                lines.push(ego);
                lines.push(stub);
                lines.push(cross);
            }
            _ => {
                let mut len = 0.0;
                while len < need {
                    let p = if rng.random_bool(0.5) || kind == SceneKind::TrafficLight && len < 60.0 {
                        Piece::Straight(uniform(&mut rng, 30.0, 120.0))
                    } else {
                        let r = uniform(&mut rng, 40.0, 300.0);
                        let a = uniform(&mut rng, 15f64.to_radians(), 70f64.to_radians());
                        Piece::Arc(r, if rng.random_bool(0.5) { a } else { -a })
                    };
                    len += match p {
                        Piece::Straight(l) => l,
                        Piece::Arc(r, a) => r * a.abs(),
                    };
                    pieces.push(p);
                }
                lines.push(RoadLine::from_pieces(start, yaw0, &pieces));
                if kind == SceneKind::TrafficLight {
                    // Either waiting at the line already, or far enough to stop comfortably from
                    // cruise speed and close enough to matter.
                    start_waiting = rng.random_bool(0.3);
                    let s_stop = if start_waiting {
                        1.0 + uniform(&mut rng, 0.5, 3.0)
                    } else {
                        v_cruise * v_cruise / 3.0 + uniform(&mut rng, 5.0, 50.0)
                    };
                    let t_green = uniform(&mut rng, 0.0, duration + 8.0);
                    light = Some(Light { s_stop, t_green, far: (0, s_stop + 14.0) });
                }
            }
        }
        if let Some(l) = &light {
            lines[0].stop_line = Some(l.s_stop);
        }
        let grid = RoadGrid::new(&lines, 2.0 * lane_w + 14.0);

        // Road users.
        let mut agents = Vec::new();
        let car_colors: [[f32; 3]; 6] =
            [[0.8, 0.1, 0.1], [0.1, 0.2, 0.7], [0.9, 0.9, 0.9], [0.15, 0.15, 0.15], [0.5, 0.5, 0.55], [0.9, 0.7, 0.1]];
        let car = |rng: &mut ChaCha8Rng, line, d, s0, v| Agent {
            material: Material::Car,
            line,
            d,
            s0,
            v,
            size: [uniform(rng, 1.8, 2.0), uniform(rng, 4.2, 4.9), uniform(rng, 1.45, 1.75)],
            color: car_colors[rng.random_range(0..car_colors.len())],
        };
        let mut lead = None;
        if kind == SceneKind::Follow {
            let v_lead = v_cruise * uniform(&mut rng, 0.6, 0.95);
            let gap = 6.0 + 1.5 * v_lead + uniform(&mut rng, 0.0, 15.0);
            lead = Some(agents.len());
            let a = car(&mut rng, 0, 0.0, gap + 4.5, v_lead);
            agents.push(a);
        }
        let len0 = lines[0].length();
        for _ in 0..rng.random_range(0..6) {
            let s0 = uniform(&mut rng, 10.0, len0);
            let v = -uniform(&mut rng, 5.0, 13.0);
            let a = car(&mut rng, 0, lane_w, s0, v);
            agents.push(a);
        }
        for _ in 0..rng.random_range(0..5) {
            let s0 = uniform(&mut rng, 15.0, len0 * 0.7);
            if light.is_some_and(|l| (s0 - l.s_stop).abs() < 15.0) {
                continue;
            }
            let a = car(&mut rng, 0, -lane_w / 2.0 - 1.15, s0, 0.0);
            agents.push(a);
        }
        for _ in 0..rng.random_range(0..6) {
            let side = if rng.random_bool(0.5) { -lane_w / 2.0 - 1.6 } else { 1.5 * lane_w + 1.6 };
            let v = if rng.random_bool(0.5) { 1.3 } else { -1.3 } * uniform(&mut rng, 0.0, 1.2);
            agents.push(Agent {
                material: Material::Pedestrian,
                line: 0,
                d: side,
                s0: uniform(&mut rng, 5.0, len0 * 0.6),
                v,
                size: [0.6, 0.5, uniform(&mut rng, 1.55, 1.9)],
                color: [uniform(&mut rng, 0.1, 0.9) as f32, 0.3, uniform(&mut rng, 0.1, 0.9) as f32],
            });
        }

        // Buildings on both sides of the ego road, kept off every road and sidewalk.
        let mut statics = Vec::new();
        let mut near = Vec::new();
        for side in [-1.0, 1.0] {
            let mut s = uniform(&mut rng, 0.0, 10.0);
            while s < len0 {
                let (w, l, h) =
                    (uniform(&mut rng, 6.0, 14.0), uniform(&mut rng, 8.0, 20.0), uniform(&mut rng, 5.0, 25.0));
                let off = uniform(&mut rng, 4.0, 9.0) + w / 2.0;
                let d = if side < 0.0 { -lane_w / 2.0 - 3.0 - off } else { 1.5 * lane_w + 3.0 + off };
                let (c, hd) = lines[0].frenet_to_xy(s + l / 2.0, d);
                grid.frenet(&lines, c, &mut near);
                let clear = near.iter().all(|&(_, _, dd)| {
                    let gap = w.max(l) / 2.0 + 3.0;
                    dd < -lane_w / 2.0 - gap || dd > 1.5 * lane_w + gap
                });
                if clear {
                    let g = uniform(&mut rng, 0.35, 0.8) as f32;
                    statics.push(BoxObj {
                        center: [c[0], c[1], h / 2.0],
                        size: [w, l, h],
                        yaw: hd,
                        color: [g, g * uniform(&mut rng, 0.8, 1.0) as f32, g * uniform(&mut rng, 0.6, 1.0) as f32],
                        material: Material::Building,
                        agent: None,
                    });
                }
                s += l + uniform(&mut rng, 2.0, 15.0);
            }
        }
        if let Some(l) = &light {
            // Each head: a pole on the right kerb, an arm over the ego lane, a housing above the
            // lane centre.
            for (line, s) in l.heads() {
                let line = &lines[line];
                let (pole, h) = line.frenet_to_xy(s, -lane_w / 2.0 - 0.8);
                let (over, _) = line.frenet_to_xy(s, 0.0);
                let (arm, _) = line.frenet_to_xy(s, -lane_w / 4.0 - 0.4);
                let dark = [0.12, 0.12, 0.12];
                let part =
                    |center, size| BoxObj { center, size, yaw: h, color: dark, material: Material::Pole, agent: None };
                statics.push(part([pole[0], pole[1], 2.75], [0.2, 0.2, 5.5]));
                statics.push(part([arm[0], arm[1], 5.45], [lane_w / 2.0 + 0.8, 0.15, 0.15]));
                statics.push(part([over[0], over[1], 4.9], [0.5, 0.35, 1.1]));
            }
        }

        let description = describe(kind, &agents, lead.is_some(), light.is_some());
        let mut world = SceneWorld {
            kind,
            lines,
            grid,
            lane_w,
            v_cruise,
            light,
            lead,
            agents,
            statics,
            description,
            ego_s: Vec::new(),
            ego_v: Vec::new(),
            drift: Vec::new(),
        };
        world.simulate(&mut rng, duration, if start_waiting { 0.0 } else { v_cruise });
        world
    }

    /// Whether the light is red at time `t`.
    pub fn light_red(&self, t: f64) -> bool {
        self.light.is_some_and(|l| t < l.t_green)
    }

    fn agent_s(&self, i: usize, t: f64) -> f64 {
        let a = &self.agents[i];
        a.s0 + a.v * t
    }

    /// The driver: target speed from cruise, curvature ahead, lead vehicle; braking for a red light.
    fn accel(&self, st: DriveState, red: bool, drift: f64) -> f64 {
        let line = &self.lines[0];
        let mut target = (self.v_cruise + drift).max(1.0);
        target = target.min((A_LAT * line.min_radius(st.s, 10.0 + 2.5 * st.v)).sqrt());
        if let Some(i) = self.lead {
            let gap = self.agent_s(i, st.t) - st.s - self.agents[i].size[1];
            let desired = 6.0 + 1.5 * st.v;
            target = target.min((self.agents[i].v + 0.5 * (gap - desired)).max(0.0));
        }
        let mut a = (target - st.v).clamp(-4.0, 1.5);
        if let (Some(l), true) = (self.light, red) {
            let dist = l.s_stop - 1.0 - st.s;
            if dist > -0.5 && dist < st.v * st.v / 3.0 + 20.0 {
                a = a.min(if dist < 0.3 { -8.0 } else { -st.v * st.v / (2.0 * dist) });
            }
        }
        a
    }

    fn step(&self, st: DriveState, red: bool, drift: f64) -> DriveState {
        let a = self.accel(st, red, drift);
        let v = (st.v + a * SIM_DT).max(0.0);
        DriveState { t: st.t + SIM_DT, s: st.s + 0.5 * (st.v + v) * SIM_DT, v }
    }

    fn simulate(&mut self, rng: &mut ChaCha8Rng, duration: f64, v0: f64) {
        let n = (duration / SIM_DT).ceil() as usize + 2;
        // Ornstein-Uhlenbeck drift of the target speed: sigma 0.8 m/s, time constant 4 s.
        let (theta, sigma) = (1.0 / 4.0, 0.8);
        let mut x: f64 = 0.0;
        self.drift = (0..n)
            .map(|_| {
                let g: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
                x += -theta * x * SIM_DT + sigma * (2.0 * theta * SIM_DT).sqrt() * g;
                x
            })
            .collect();
        let mut st = DriveState { t: 0.0, s: 0.0, v: v0 };
        for i in 0..n {
            self.ego_s.push(st.s);
            self.ego_v.push(st.v);
            st = self.step(st, self.light_red(st.t), self.drift[i]);
        }
    }

    fn ego_state(&self, t: f64) -> (f64, f64) {
        let f = (t / SIM_DT).clamp(0.0, (self.ego_s.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.ego_s.len() - 2);
        let w = f - i as f64;
        (
            self.ego_s[i] + w * (self.ego_s[i + 1] - self.ego_s[i]),
            self.ego_v[i] + w * (self.ego_v[i + 1] - self.ego_v[i]),
        )
    }

    /// `global_from_ego` at time `t` (the ego drives on the centre of its lane).
    pub fn ego_pose(&self, t: f64) -> Pose {
        let (s, _) = self.ego_state(t);
        let (p, h) = self.lines[0].at(s);
        planar_pose(p[0], p[1], 0.0, h)
    }

    /// Ego speed at time `t` (m/s).
    pub fn ego_speed(&self, t: f64) -> f64 {
        self.ego_state(t).1
    }

    /// Every box at time `t`: road users, buildings, the light structure and its lit lamp.
    pub fn boxes(&self, t: f64) -> Vec<BoxObj> {
        let mut out = self.statics.clone();
        for (i, a) in self.agents.iter().enumerate() {
            let line = &self.lines[a.line];
            let s = self.agent_s(i, t);
            if s < 0.0 || s > line.length() {
                continue;
            }
            let (c, h) = line.frenet_to_xy(s, a.d);
            out.push(BoxObj {
                center: [c[0], c[1], a.size[2] / 2.0],
                size: a.size,
                yaw: if a.v < 0.0 { h + std::f64::consts::PI } else { h },
                color: a.color,
                material: a.material,
                agent: Some(i),
            });
        }
        if let Some(l) = &self.light {
            let red = self.light_red(t);
            for (line, s) in l.heads() {
                // On the housing's face towards the ego.
                let (c, h) = self.lines[line].frenet_to_xy(s - 0.2, 0.0);
                out.push(BoxObj {
                    center: [c[0], c[1], if red { 5.25 } else { 4.55 }],
                    size: [0.4, 0.1, 0.35],
                    yaw: h,
                    color: if red { [1.0, 0.05, 0.02] } else { [0.05, 1.0, 0.2] },
                    material: Material::Lamp,
                    agent: None,
                });
            }
        }
        out
    }

    /// The "oracle from the world parameters": knows the road, the traffic, the light's current
    /// state and the ego's speed and target speed now, and drives the same controller ahead
    /// assuming the light stays as it is and the target speed stops drifting. Waypoints in the ego
    /// frame at time `t`.
    pub fn oracle(&self, t: f64) -> [[f64; 2]; NUM_WAYPOINTS] {
        let (s, v) = self.ego_state(t);
        let red = self.light_red(t);
        let drift = self.drift[((t / SIM_DT) as usize).min(self.drift.len() - 1)];
        let mut st = DriveState { t, s, v };
        let ego_from_global = self.ego_pose(t).inverse();
        let per_wp = (WAYPOINT_DT / SIM_DT).round() as usize;
        let mut out = [[0.0; 2]; NUM_WAYPOINTS];
        for o in out.iter_mut() {
            for _ in 0..per_wp {
                st = self.step(st, red, drift);
            }
            let (p, _) = self.lines[0].at(st.s);
            let q = ego_from_global * nalgebra::Point3::new(p[0], p[1], 0.0);
            *o = [q.x, q.y];
        }
        out
    }
}

fn describe(kind: SceneKind, agents: &[Agent], lead: bool, light: bool) -> String {
    let mut parts: Vec<&str> = match kind {
        SceneKind::Cruise => vec!["Drive along the road"],
        SceneKind::Follow => vec!["Follow car ahead"],
        SceneKind::TrafficLight => vec!["Traffic light, stop line"],
        SceneKind::Turn(true) => vec!["Intersection, turn left"],
        SceneKind::Turn(false) => vec!["Intersection, turn right"],
    };
    if light && matches!(kind, SceneKind::Turn(_)) {
        parts.push("traffic light");
    }
    if agents.iter().any(|a| a.material == Material::Car && a.v < 0.0) {
        parts.push("oncoming traffic");
    }
    if agents.iter().any(|a| a.material == Material::Car && a.v == 0.0) {
        parts.push("parked cars");
    }
    if agents.iter().any(|a| a.material == Material::Pedestrian) {
        parts.push("peds on sidewalk");
    }
    if lead {
        parts.push("lead vehicle");
    }
    parts.join(", ")
}
