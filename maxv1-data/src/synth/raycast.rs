//! Ray casting against the synthetic world: the ground plane (with its road surface classes) and
//! oriented boxes. Shared by the camera renderer and the lidar.

use nalgebra::Vector3;

use super::world::{BoxObj, SceneWorld};

/// What the ground is at a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// Asphalt.
    Road,
    /// White paint: lane lines, edge lines, stop line.
    Marking,
    /// Kerb stone.
    Kerb,
    /// Pavement beside the road.
    Sidewalk,
    /// Everything else.
    Grass,
}

/// The ground surface at global `(x, y)`; `scratch` avoids an allocation per call.
pub fn surface(world: &SceneWorld, p: [f64; 2], scratch: &mut Vec<(usize, f64, f64)>) -> Surface {
    let w = world.lane_w;
    world.grid.frenet(&world.lines, p, scratch);
    let mut best = Surface::Grass;
    let rank = |s: Surface| match s {
        Surface::Marking => 4,
        Surface::Road => 3,
        Surface::Kerb => 2,
        Surface::Sidewalk => 1,
        Surface::Grass => 0,
    };
    for &(li, s, d) in scratch.iter() {
        let (lo, hi) = (-w / 2.0, 1.5 * w);
        let here = if d >= lo && d <= hi {
            let centre = (d - w / 2.0).abs() < 0.08 && s.rem_euclid(9.0) < 4.5;
            let edge = d - lo < 0.15 || hi - d < 0.15;
            let stop = world.lines[li].stop_line.is_some_and(|ss| s > ss - 0.5 && s <= ss && d <= w / 2.0);
            if centre || edge || stop { Surface::Marking } else { Surface::Road }
        } else if d >= lo - 0.3 && d <= hi + 0.3 {
            Surface::Kerb
        } else if d >= lo - 3.0 && d <= hi + 3.0 {
            Surface::Sidewalk
        } else {
            Surface::Grass
        };
        if rank(here) > rank(best) {
            best = here;
        }
    }
    best
}

/// Distance along a ray (origin `o`, unit direction `d`) to the ground plane z = 0.
pub fn hit_ground(o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
    (d.z < -1e-9).then(|| -o.z / d.z).filter(|&t| t > 0.0)
}

/// A box with its heading's sine and cosine, computed once per frame rather than once per ray.
#[derive(Debug, Clone, Copy)]
pub struct OrientedBox {
    /// The box.
    pub obj: BoxObj,
    sin: f64,
    cos: f64,
}

impl OrientedBox {
    /// `obj` with its heading's sine and cosine.
    pub fn new(obj: BoxObj) -> OrientedBox {
        let (sin, cos) = obj.yaw.sin_cos();
        OrientedBox { obj, sin, cos }
    }

    /// The heading's `(sin, cos)`.
    pub fn sin_cos(&self) -> (f64, f64) {
        (self.sin, self.cos)
    }

    /// Distance along a ray (origin `o`, unit direction `d`) to the box and the outward normal
    /// (global frame) of the face hit.
    pub fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
        let (b, sy, cy) = (&self.obj, self.sin, self.cos);
        // Into the box frame: x along the heading (length), y across (width), z up.
        let rel = o - Vector3::new(b.center[0], b.center[1], b.center[2]);
        let lo = Vector3::new(cy * rel.x + sy * rel.y, -sy * rel.x + cy * rel.y, rel.z);
        let ld = Vector3::new(cy * d.x + sy * d.y, -sy * d.x + cy * d.y, d.z);
        let half = [b.size[1] / 2.0, b.size[0] / 2.0, b.size[2] / 2.0];
        let (mut t0, mut t1, mut axis) = (0.0f64, f64::INFINITY, usize::MAX);
        for a in 0..3 {
            if ld[a].abs() < 1e-12 {
                if lo[a].abs() > half[a] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / ld[a];
            let (mut ta, mut tb) = ((-half[a] - lo[a]) * inv, (half[a] - lo[a]) * inv);
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            if ta > t0 {
                t0 = ta;
                axis = a;
            }
            t1 = t1.min(tb);
            if t0 > t1 {
                return None;
            }
        }
        if axis == usize::MAX {
            return None; // origin inside the box
        }
        let mut n_local = Vector3::zeros();
        n_local[axis] = -ld[axis].signum();
        let n = Vector3::new(cy * n_local.x - sy * n_local.y, sy * n_local.x + cy * n_local.y, n_local.z);
        Some((t0, n))
    }
}

#[cfg(test)]
mod tests {
    use super::super::world::Material;
    use super::*;

    #[test]
    fn box_hit_distance_and_normal() {
        let b = BoxObj {
            center: [10.0, 0.0, 1.0],
            size: [2.0, 4.0, 2.0],
            yaw: std::f64::consts::FRAC_PI_2, // length along global y
            color: [1.0; 3],
            material: Material::Car,
            agent: None,
        };
        let b = OrientedBox::new(b);
        let (t, n) = b.hit(&Vector3::new(0.0, 0.0, 1.0), &Vector3::x()).unwrap();
        assert!((t - 9.0).abs() < 1e-9, "{t}");
        assert!((n - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9, "{n:?}");
        assert!(b.hit(&Vector3::new(0.0, 3.0, 1.0), &Vector3::x()).is_none());
        assert!(
            (hit_ground(&Vector3::new(0.0, 0.0, 2.0), &Vector3::new(1.0, 0.0, -1.0).normalize()).unwrap()
                - 8f64.sqrt())
            .abs()
                < 1e-9
        );
    }
}
