//! Projection against the official nuscenes-devkit (`tools/devkit_projection.py`): the devkit's
//! `map_pointcloud_to_image` on a synthetic sample, committed as a fixture.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use maxv1_data::geometry::pose_from_wxyz;
use maxv1_data::pointcloud::{PointLayout, read_points};
use maxv1_fusion::camera::{LidarToCamera, NuScenesChain};
use maxv1_fusion::depth::{DepthOptions, depth_map, project_points};
use nalgebra::Matrix3;
use serde_json::Value;

struct Fixture {
    dir: std::path::PathBuf,
}

impl Fixture {
    fn new(name: &str) -> Fixture {
        Fixture { dir: Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/devkit").join(name) }
    }
    fn json(&self, f: &str) -> Value {
        serde_json::from_str(&std::fs::read_to_string(self.dir.join(f)).unwrap()).unwrap()
    }
}

fn pose(v: &Value) -> maxv1_data::geometry::Pose {
    let t: [f64; 3] = serde_json::from_value(v["translation"].clone()).unwrap();
    let q: [f64; 4] = serde_json::from_value(v["rotation"].clone()).unwrap();
    pose_from_wxyz(t, q).unwrap()
}

/// The devkit's chain as numpy 1.26 computes it: `rotate` is a float64 matrix product on the
/// float32 points, stored back in float32; `translate` adds a float64 scalar to a float32 row,
/// which numpy's value-based casting does in float32; then `view_points` in float64.
fn devkit_f32(chain: &NuScenesChain, k: &Matrix3<f64>, p: &[f32]) -> (f64, f64) {
    let mut q = [p[0], p[1], p[2]];
    let rotate = |q: &mut [f32; 3], r: &nalgebra::Matrix3<f64>| {
        let v = r * nalgebra::Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
        *q = [v.x as f32, v.y as f32, v.z as f32];
    };
    let translate = |q: &mut [f32; 3], t: nalgebra::Vector3<f64>| {
        *q = [q[0] + t.x as f32, q[1] + t.y as f32, q[2] + t.z as f32];
    };
    let m = |p: &maxv1_data::geometry::Pose| p.rotation.to_rotation_matrix().into_inner();
    rotate(&mut q, &m(&chain.ego_from_lidar));
    translate(&mut q, chain.ego_from_lidar.translation.vector);
    rotate(&mut q, &m(&chain.global_from_ego_at_lidar));
    translate(&mut q, chain.global_from_ego_at_lidar.translation.vector);
    translate(&mut q, -chain.global_from_ego_at_cam.translation.vector);
    rotate(&mut q, &m(&chain.global_from_ego_at_cam).transpose());
    translate(&mut q, -chain.ego_from_cam.translation.vector);
    rotate(&mut q, &m(&chain.ego_from_cam).transpose());
    let v = k * nalgebra::Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
    (v.x / v.z, v.y / v.z)
}

/// Largest pixel differences from the devkit: our f64 chain (all points, points at camera z >= 5
/// m) and the f32 emulation of the devkit's chain.
struct Differences {
    all: f64,
    beyond_5m: f64,
    f32_emulation: f64,
}

/// Checks one fixture: the same point set, camera z, and depth values; returns the differences.
fn check(name: &str) -> Differences {
    let fx = Fixture::new(name);
    let fixture = |f: &str| fx.dir.join(f);
    let calib = fx.json("calib.json");
    let reference = fx.json("projection.json");
    let k_rows: Vec<Vec<f64>> = serde_json::from_value(calib["camera_intrinsic"].clone()).unwrap();
    let k = Matrix3::from_fn(|r, c| k_rows[r][c]);
    let (w, h) = (calib["width"].as_u64().unwrap() as u32, calib["height"].as_u64().unwrap() as u32);
    let chain = NuScenesChain {
        ego_from_lidar: pose(&calib["ego_from_lidar"]),
        global_from_ego_at_lidar: pose(&calib["global_from_ego_at_lidar"]),
        global_from_ego_at_cam: pose(&calib["global_from_ego_at_cam"]),
        ego_from_cam: pose(&calib["ego_from_cam"]),
    };
    // The camera's ego pose is 35 ms away from the lidar's.
    assert_ne!(chain.global_from_ego_at_lidar, chain.global_from_ego_at_cam);
    let cam = LidarToCamera::nuscenes(&chain, k, w, h).unwrap();
    let cloud = read_points(&fixture("lidar.pcd.bin"), PointLayout::NuScenes).unwrap();

    let ours = project_points(&cloud, &cam, 1.0);
    // The devkit keeps 1 < u < W - 1 and 1 < v < H - 1; apply the same mask to our projections.
    let (wf, hf) = (w as f64, h as f64);
    let in_devkit_mask = |u: f64, v: f64| u > 1.0 && u < wf - 1.0 && v > 1.0 && v < hf - 1.0;
    let near_mask_edge = |u: f64, v: f64| [u - 1.0, wf - 1.0 - u, v - 1.0, hf - 1.0 - v].iter().any(|d| d.abs() < 1e-2);
    let by_index: HashMap<usize, _> = ours.iter().map(|p| (p.index, *p)).collect();
    let ref_idx: Vec<usize> = serde_json::from_value(reference["index"].clone()).unwrap();
    let (ru, rv, rz): (Vec<f64>, Vec<f64>, Vec<f64>) = (
        serde_json::from_value(reference["u"].clone()).unwrap(),
        serde_json::from_value(reference["v"].clone()).unwrap(),
        serde_json::from_value(reference["z"].clone()).unwrap(),
    );
    assert!(ref_idx.len() > 500, "the fixture has {} points in view", ref_idx.len());
    let (mut worst, mut worst_5m, mut worst_f32) = (0.0f64, 0.0f64, 0.0f64);
    for (i, &idx) in ref_idx.iter().enumerate() {
        let p = by_index.get(&idx).unwrap_or_else(|| panic!("devkit point {idx} is not in our projection"));
        let d = (p.u - ru[i]).abs().max((p.v - rv[i]).abs());
        worst = worst.max(d);
        if rz[i] >= 5.0 {
            worst_5m = worst_5m.max(d);
        }
        assert!((p.z - rz[i]).abs() < 1e-3, "point {idx}: z {} vs devkit {}", p.z, rz[i]);
        let (u32_, v32_) = devkit_f32(&chain, &k, cloud.point(idx));
        worst_f32 = worst_f32.max((u32_ - ru[i]).abs()).max((v32_ - rv[i]).abs());
    }
    // Same set of points: ours within the devkit's mask are exactly the devkit's (up to points
    // within 0.01 px of the mask's edge, where f32 rounding may decide).
    let ref_set: HashSet<usize> = ref_idx.iter().copied().collect();
    for p in &ours {
        if in_devkit_mask(p.u, p.v) && !near_mask_edge(p.u, p.v) && worst < 0.1 {
            assert!(ref_set.contains(&p.index), "point {} at ({}, {}) is not in the devkit's set", p.index, p.u, p.v);
        }
    }

    // Depth values: at every interior pixel, the minimum Euclidean lidar-frame range of the
    // devkit's points that land on it, clamped to 80 m.
    let map = depth_map(&cloud, &cam, &DepthOptions::default());
    // A point within `tol` of a pixel border may fall on either side between the two chains:
    // its candidate pixels are left out of the comparison.
    let tol = worst + 1e-6;
    let mut expected: HashMap<(u32, u32), f64> = HashMap::new();
    let mut ambiguous: HashSet<(u32, u32)> = HashSet::new();
    for (i, &idx) in ref_idx.iter().enumerate() {
        let (u, v) = (ru[i].floor() as u32, rv[i].floor() as u32);
        let q = cloud.point(idx);
        let r = ((q[0] as f64).powi(2) + (q[1] as f64).powi(2) + (q[2] as f64).powi(2)).sqrt().min(80.0);
        let candidates: HashSet<(u32, u32)> = [(-tol, -tol), (-tol, tol), (tol, -tol), (tol, tol)]
            .iter()
            .map(|(du, dv)| ((ru[i] + du).floor() as u32, (rv[i] + dv).floor() as u32))
            .collect();
        if candidates.len() > 1 {
            ambiguous.extend(candidates);
            continue;
        }
        if u < 2 || v < 2 || u > w - 3 || v > h - 3 {
            continue;
        }
        let e = expected.entry((u, v)).or_insert(f64::INFINITY);
        *e = e.min(r);
    }
    expected.retain(|px, _| !ambiguous.contains(px));
    assert!(expected.len() > 300);
    for (&(u, v), &r) in &expected {
        let d = map.get(u, v) as f64;
        assert!((d - r).abs() < 1e-5 * r.max(1.0), "pixel ({u}, {v}): {d} vs {r}");
    }
    Differences { all: worst, beyond_5m: worst_5m, f32_emulation: worst_f32 }
}

#[test]
fn matches_the_devkit_within_a_hundredth_of_a_pixel() {
    // Ego ~555 m from the global origin.
    let d = check("near");
    eprintln!("near: {:.2e} px (beyond 5 m {:.2e}), f32 emulation {:.2e}", d.all, d.beyond_5m, d.f32_emulation);
    assert!(d.beyond_5m < 1e-2, "largest pixel difference beyond 5 m: {} px", d.beyond_5m);
    assert!(d.all < 2e-2, "largest pixel difference: {} px", d.all);
    // Emulating the devkit's float32 steps reproduces it to rounding: the chains are the same.
    assert!(d.f32_emulation < 1e-9, "f32 emulation differs by {} px", d.f32_emulation);
}

#[test]
fn far_from_the_origin_the_difference_is_the_devkits_float32_rounding() {
    // Ego ~2,770 m from the origin: the devkit's float32 points lose ~0.25 mm per step there, up
    // to ~0.05 px for points a few metres from the camera. Our f64 chain differs by that much,
    // while an emulation of the devkit's float32 steps reproduces it exactly, so the residual is
    // the devkit's rounding, not a different chain.
    let d = check("far");
    eprintln!("far: {:.2e} px (beyond 5 m {:.2e}), f32 emulation {:.2e}", d.all, d.beyond_5m, d.f32_emulation);
    assert!(d.all < 0.1, "largest pixel difference {} px", d.all);
    assert!(d.f32_emulation < 1e-9, "f32 emulation differs by {} px", d.f32_emulation);
}
