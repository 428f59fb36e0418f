//! The two sensors of the synthetic world: the CAM_FRONT renderer and the 32-ring LIDAR_TOP,
//! both ray casting the same scene at their own timestamps.

use image::RgbImage;
use nalgebra::{Matrix3, Point3, Vector3};

use super::raycast::{OrientedBox, Surface, hit_ground, surface};
use super::world::{BoxObj, Material, SceneWorld};
use crate::geometry::Pose;

/// A pinhole camera placed in the world.
#[derive(Debug, Clone)]
pub struct Camera {
    /// Image width (px).
    pub width: u32,
    /// Image height (px).
    pub height: u32,
    /// Camera matrix for this image size.
    pub k: Matrix3<f64>,
    /// Camera -> global.
    pub global_from_cam: Pose,
}

const SKY_HORIZON: [f32; 3] = [0.78, 0.84, 0.92];
const SKY_TOP: [f32; 3] = [0.42, 0.58, 0.86];

fn ground_color(s: Surface) -> [f32; 3] {
    match s {
        Surface::Road => [0.33, 0.33, 0.35],
        Surface::Marking => [0.93, 0.93, 0.9],
        Surface::Kerb => [0.62, 0.62, 0.6],
        Surface::Sidewalk => [0.56, 0.53, 0.5],
        Surface::Grass => [0.27, 0.46, 0.2],
    }
}

/// A small deterministic texture so the ground is not flat colour (hash of a 25 cm cell).
fn texture(p: [f64; 2]) -> f32 {
    let (i, j) = (super::floor_i64(p[0] * 4.0), super::floor_i64(p[1] * 4.0));
    let mut h = (i.wrapping_mul(0x9E37_79B9) ^ j.wrapping_mul(0x85EB_CA6B)) as u64;
    h ^= h >> 13;
    h = h.wrapping_mul(0xC2B2_AE35);
    0.94 + 0.12 * ((h >> 40) & 0xff) as f32 / 255.0
}

/// Boxes that can appear in the image, with their pixel bounding rectangle.
fn visible_boxes(boxes: &[BoxObj], cam: &Camera) -> Vec<(OrientedBox, [f64; 4])> {
    let cam_from_global = cam.global_from_cam.inverse();
    let (w, h) = (cam.width as f64, cam.height as f64);
    boxes
        .iter()
        .filter_map(|b| {
            let c = cam_from_global * Point3::from(b.center);
            if c.coords.norm() > 200.0 {
                return None;
            }
            let ob = OrientedBox::new(*b);
            let (sy, cy) = ob.sin_cos();
            let mut rect = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
            let mut behind = 0;
            for corner in 0..8 {
                let l = if corner & 1 == 0 { -0.5 } else { 0.5 } * b.size[1];
                let wd = if corner & 2 == 0 { -0.5 } else { 0.5 } * b.size[0];
                let z = if corner & 4 == 0 { -0.5 } else { 0.5 } * b.size[2];
                let g = Point3::new(b.center[0] + cy * l - sy * wd, b.center[1] + sy * l + cy * wd, b.center[2] + z);
                let p = cam_from_global * g;
                if p.z < 0.05 {
                    behind += 1;
                    continue;
                }
                let q = cam.k * p.coords;
                let (u, v) = (q.x / q.z, q.y / q.z);
                rect = [rect[0].min(u), rect[1].min(v), rect[2].max(u), rect[3].max(v)];
            }
            match behind {
                8 => None,
                0 => (rect[2] >= 0.0 && rect[0] < w && rect[3] >= 0.0 && rect[1] < h).then_some((ob, rect)),
                _ => Some((ob, [0.0, 0.0, w, h])), // straddles the image plane: test every pixel
            }
        })
        .collect()
}

/// Renders the front camera image at time `t`.
pub fn render(world: &SceneWorld, t: f64, cam: &Camera) -> RgbImage {
    let boxes = visible_boxes(&world.boxes(t), cam);
    let k_inv = cam.k.try_inverse().expect("a camera matrix with fx, fy > 0 is invertible");
    let rot = cam.global_from_cam.rotation;
    let o = cam.global_from_cam.translation.vector;
    let near = nearest_hits(&boxes, &o);
    let rows = boxes_by_row(&boxes, &near, cam.height);
    let sun = Vector3::new(0.4, 0.3, 0.85).normalize();
    let mut scratch = Vec::new();
    let mut img = RgbImage::new(cam.width, cam.height);
    for (u, v, px) in img.enumerate_pixels_mut() {
        let (uf, vf) = (u as f64 + 0.5, v as f64 + 0.5);
        let d = (rot * (k_inv * Vector3::new(uf, vf, 1.0))).normalize();
        let best = nearest_hit(&o, &d, uf, &rows[v as usize], &boxes, &near);
        let sky = {
            let e = (d.z.max(0.0) * 3.0).min(1.0) as f32;
            [0, 1, 2].map(|i| SKY_HORIZON[i] * (1.0 - e) + SKY_TOP[i] * e)
        };
        let rgb = match best {
            None => sky,
            Some((tt, hit)) => {
                let base = match hit.map(|(i, n)| (&boxes[i].0.obj, n)) {
                    Some((b, _)) if b.material == Material::Lamp => b.color,
                    Some((b, n)) => {
                        let lit = 0.45 + 0.55 * n.dot(&sun).max(0.0) as f32;
                        b.color.map(|c| c * lit)
                    }
                    None => {
                        let p = o + d * tt;
                        let tex = texture([p.x, p.y]);
                        ground_color(surface(world, [p.x, p.y], &mut scratch)).map(|c| c * tex)
                    }
                };
                let fog = 1.0 - (-tt / 260.0).exp() as f32;
                [0, 1, 2].map(|i| base[i] * (1.0 - fog) + SKY_HORIZON[i] * fog)
            }
        };
        *px = image::Rgb(rgb.map(|c| round_level(c.clamp(0.0, 1.0) * 255.0)));
    }
    img
}

/// A box hit: its place in the frame's boxes and the outward normal of the face hit.
type BoxHit = Option<(usize, Vector3<f64>)>;

/// The nearest hit of the ray from `o` along `d` through pixel column `uf`: the ground (no box),
/// else the first of `boxes` of those hit nearest, as testing the ground and then every box in
/// order would find it; `row` holds the boxes whose rectangles span the pixel's row, nearest
/// first by `near` ([`boxes_by_row`]).
fn nearest_hit(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    uf: f64,
    row: &[usize],
    boxes: &[(OrientedBox, [f64; 4])],
    near: &[f64],
) -> Option<(f64, BoxHit)> {
    let mut best = hit_ground(o, d).map(|t| (t, None));
    for &i in row {
        // None left can be hit nearer than the best, nor as near.
        if best.is_some_and(|(tg, _)| tg <= near[i]) {
            break;
        }
        let (b, r) = &boxes[i];
        if uf < r[0] || uf > r[2] {
            continue;
        }
        if let Some((tb, n)) = b.hit(o, d)
            && best.is_none_or(|(tg, was)| tb < tg || (tb == tg && was.is_some_and(|(j, _)| i < j)))
        {
            best = Some((tb, Some((i, n))));
        }
    }
    best
}

/// The least distance along any ray from `o` at which each box can be hit: to its bounding
/// sphere, less a micrometre for the hit test's rounding (0 from inside the sphere).
fn nearest_hits(boxes: &[(OrientedBox, [f64; 4])], o: &Vector3<f64>) -> Vec<f64> {
    let near = |b: &BoxObj| {
        let r = 0.5 * (b.size[0].powi(2) + b.size[1].powi(2) + b.size[2].powi(2)).sqrt();
        ((Vector3::from(b.center) - o).norm() - r - 1e-6).max(0.0)
    };
    boxes.iter().map(|(b, _)| near(&b.obj)).collect()
}

/// For each image row, the boxes whose pixel rectangle spans it, nearest first by `near`.
fn boxes_by_row(boxes: &[(OrientedBox, [f64; 4])], near: &[f64], height: u32) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|&a, &b| near[a].total_cmp(&near[b]).then(a.cmp(&b)));
    let spans = |r: &[f64; 4], vf: f64| !(vf < r[1] || vf > r[3]);
    (0..height).map(|v| order.iter().copied().filter(|&i| spans(&boxes[i].1, v as f64 + 0.5)).collect()).collect()
}

/// `x.round() as u8` for `x` in [0, 255] without libm's `roundf`: the same level, halves away
/// from zero (`x - trunc(x)` is exact).
fn round_level(x: f32) -> u8 {
    let t = x as u32;
    if x - t as f32 >= 0.5 { (t + 1) as u8 } else { t as u8 }
}

/// Elevation angles (deg) of the 32 rings of a Velodyne HDL-32E, the nuScenes LIDAR_TOP.
pub fn ring_elevations() -> [f64; 32] {
    std::array::from_fn(|i| -30.67 + i as f64 * (41.34 / 31.0))
}

/// Maximum lidar range (m).
pub const LIDAR_RANGE: f64 = 100.0;

fn intensity(hit: Option<&BoxObj>, ground: Surface) -> f32 {
    match hit.map(|b| b.material) {
        Some(Material::Car) => 60.0,
        Some(Material::Pedestrian) => 20.0,
        Some(Material::Building) => 35.0,
        Some(Material::Pole) => 40.0,
        Some(Material::Lamp) => 200.0,
        None => match ground {
            Surface::Road => 12.0,
            Surface::Marking => 150.0,
            Surface::Kerb => 30.0,
            Surface::Sidewalk => 25.0,
            Surface::Grass => 8.0,
        },
    }
}

/// One lidar sweep at time `t`: points `[x, y, z, intensity, ring]` in the lidar frame, and the
/// number of points on each agent (for `num_lidar_pts`).
pub fn lidar_sweep(world: &SceneWorld, t: f64, global_from_lidar: &Pose, azimuth_steps: usize) -> (Vec<f32>, Vec<u32>) {
    let o = global_from_lidar.translation.vector;
    let rot = global_from_lidar.rotation;
    let boxes: Vec<OrientedBox> = world
        .boxes(t)
        .into_iter()
        .filter(|b| (Vector3::from(b.center) - o).norm() < LIDAR_RANGE + 30.0)
        .map(OrientedBox::new)
        .collect();
    let mut pts = Vec::with_capacity(32 * azimuth_steps * 5);
    let mut per_agent = vec![0u32; world.agents.len()];
    let mut scratch = Vec::new();
    for (ring, el) in ring_elevations().iter().enumerate() {
        let (se, ce) = el.to_radians().sin_cos();
        for a in 0..azimuth_steps {
            let az = a as f64 * std::f64::consts::TAU / azimuth_steps as f64;
            let dl = Vector3::new(ce * az.cos(), ce * az.sin(), se);
            let d = rot * dl;
            let mut best: Option<(f64, Option<&BoxObj>)> = hit_ground(&o, &d).map(|t| (t, None));
            for b in &boxes {
                if let Some((tb, _)) = b.hit(&o, &d)
                    && best.is_none_or(|(tg, _)| tb < tg)
                {
                    best = Some((tb, Some(&b.obj)));
                }
            }
            let Some((range, hit)) = best.filter(|(r, _)| *r <= LIDAR_RANGE) else { continue };
            let ground = if hit.is_none() {
                let p = o + d * range;
                surface(world, [p.x, p.y], &mut scratch)
            } else {
                Surface::Grass
            };
            if let Some(i) = hit.and_then(|b| b.agent) {
                per_agent[i] += 1;
            }
            let p = dl * range;
            pts.extend_from_slice(&[p.x as f32, p.y as f32, p.z as f32, intensity(hit, ground), ring as f32]);
        }
    }
    (pts, per_agent)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The world's CAM_FRONT at 256x144 on the ego at `t`.
    fn front_camera(world: &SceneWorld, t: f64) -> Camera {
        use crate::nuscenes::calibration::{cam_front_intrinsic, ego_from_cam_front};
        let global_from_cam = world.ego_pose(t) * ego_from_cam_front();
        Camera { width: 256, height: 144, k: cam_front_intrinsic(256, 144), global_from_cam }
    }

    #[test]
    fn the_nearest_hit_is_the_one_every_box_in_order_gives() {
        let (mut boxes_hit, mut pixels) = (0, 0);
        for (scene, t) in [(0, 3.0), (1, 10.0), (2, 6.5), (5, 0.5), (8, 12.0)] {
            let world = SceneWorld::generate(0, scene, 20.0);
            let cam = front_camera(&world, t);
            let boxes = visible_boxes(&world.boxes(t), &cam);
            let k_inv = cam.k.try_inverse().unwrap();
            let (rot, o) = (cam.global_from_cam.rotation, cam.global_from_cam.translation.vector);
            let near = nearest_hits(&boxes, &o);
            let rows = boxes_by_row(&boxes, &near, cam.height);
            for v in 0..cam.height {
                for u in 0..cam.width {
                    let (uf, vf) = (u as f64 + 0.5, v as f64 + 0.5);
                    let d = (rot * (k_inv * Vector3::new(uf, vf, 1.0))).normalize();
                    // Every box in order, each tested where its rectangle holds the pixel.
                    let mut want = hit_ground(&o, &d).map(|t| (t, None));
                    for (i, (b, r)) in boxes.iter().enumerate() {
                        if uf < r[0] || uf > r[2] || vf < r[1] || vf > r[3] {
                            continue;
                        }
                        if let Some((tb, n)) = b.hit(&o, &d)
                            && want.is_none_or(|(tg, _)| tb < tg)
                        {
                            want = Some((tb, Some((i, n))));
                        }
                    }
                    assert_eq!(
                        nearest_hit(&o, &d, uf, &rows[v as usize], &boxes, &near),
                        want,
                        "scene {scene} ({u}, {v})"
                    );
                    boxes_hit += usize::from(want.is_some_and(|(_, h)| h.is_some()));
                    pixels += 1;
                }
            }
        }
        assert!(boxes_hit > pixels / 10, "the frames show boxes ({boxes_hit} of {pixels} pixels)");
    }

    #[test]
    fn levels_round_as_roundf_does() {
        // Every level, its halves, and the floats either side of them.
        for k in 0..=255u32 {
            for x in [k as f32, k as f32 + 0.5, (k as f32 + 0.5).next_down(), (k as f32 + 0.5).next_up()] {
                if x <= 255.0 {
                    assert_eq!(round_level(x), x.round() as u8, "{x}");
                }
            }
        }
        assert_eq!((round_level(0.5), round_level(0.49999997), round_level(254.5)), (1, 0, 255));
    }

    #[test]
    fn floors_as_libm_does() {
        for v in [
            -2.5,
            -2.0,
            -1e-300,
            -0.0,
            0.0,
            0.999_999,
            3.0,
            1e15 + 0.5,
            -1e15 - 0.5,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ] {
            assert_eq!(crate::synth::floor_i64(v), v.floor() as i64, "{v}");
        }
    }
}
