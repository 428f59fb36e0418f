//! The depth map of paper Algorithm 1 (appendix "Projection and Depth Normalization").
//!
//! For every lidar point in front of the camera (camera z > `min_depth`), its pixel is
//! `(u, v) = (floor(x'/z'), floor(y'/z'))` with `(x', y', z') = K [R | t] p`; points with
//! `0 <= u < W` and `0 <= v < H` are kept. The pixel's value is the **Euclidean distance of the
//! point in the lidar frame**, clamped to `d_max`, and the minimum over the points that land on it
//! (the nearest surface occludes the rest); pixels where no point lands are 0. The devkit's depth
//! (camera z) is available as [`DepthKind::CameraZ`].

use maxv1_data::pointcloud::Points;
use serde::{Deserialize, Serialize};

use crate::camera::LidarToCamera;

/// Which depth a pixel stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthKind {
    /// Euclidean distance from the lidar origin (Max-V1).
    #[default]
    LidarRange,
    /// Camera z (nuscenes-devkit `map_pointcloud_to_image`).
    CameraZ,
}

/// Options of the projection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthOptions {
    /// Keep points with camera z strictly above this (m); the devkit's `min_dist` is 1.0.
    pub min_depth: f64,
    /// Depths are clamped to this (m).
    pub d_max: f32,
    /// What a pixel stores.
    pub kind: DepthKind,
}

impl Default for DepthOptions {
    fn default() -> Self {
        DepthOptions { min_depth: 1.0, d_max: 80.0, kind: DepthKind::LidarRange }
    }
}

/// A depth map, row-major `H x W`, metres, 0 = no point.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width (px).
    pub width: u32,
    /// Height (px).
    pub height: u32,
    /// `height * width` values.
    pub data: Vec<f32>,
}

/// The smallest stored depth: a point exactly at the lidar origin must not read as "empty".
const MIN_STORED: f32 = 1e-6;

impl DepthMap {
    /// An empty (all-zero) map.
    pub fn new(width: u32, height: u32) -> DepthMap {
        DepthMap { width, height, data: vec![0.0; width as usize * height as usize] }
    }

    /// Value at pixel `(u, v)`.
    pub fn get(&self, u: u32, v: u32) -> f32 {
        self.data[v as usize * self.width as usize + u as usize]
    }

    /// Pixels with a point.
    pub fn filled(&self) -> usize {
        self.data.iter().filter(|&&d| d > 0.0).count()
    }

    /// Depth divided by `d_max` (so in [0, 1]), 0 stays 0: the model input.
    pub fn normalized(&self, d_max: f32) -> DepthMap {
        DepthMap { width: self.width, height: self.height, data: self.data.iter().map(|d| d / d_max).collect() }
    }
}

/// One projected point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectedPoint {
    /// Index in the cloud.
    pub index: usize,
    /// Sub-pixel column `x'/z'`.
    pub u: f64,
    /// Sub-pixel row `y'/z'`.
    pub v: f64,
    /// Camera z (m).
    pub z: f64,
    /// Euclidean distance in the lidar frame (m, not clamped).
    pub range: f64,
}

/// Calls `f` for every point of `cloud` in front of the camera whose pixel is in the image.
#[inline(always)]
fn for_each_in_view(
    cloud: &impl Points,
    cam: &LidarToCamera,
    min_depth: f64,
    mut f: impl FnMut(ProjectedPoint, usize),
) {
    let m = cam.projection_matrix();
    let (w, h) = (cam.width as f64, cam.height as f64);
    let stride = cloud.layout().fields();
    for (index, p) in cloud.values().chunks_exact(stride).enumerate() {
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        let zc = m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)] * z + m[(2, 3)];
        // Corrupt (NaN) points are dropped here too.
        if zc.is_nan() || zc <= min_depth {
            continue;
        }
        let xu = m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)] * z + m[(0, 3)];
        let yv = m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)] * z + m[(1, 3)];
        // Cheap rejection of points far outside the image without a division (with a margin, so
        // the exact test below alone decides at the border).
        let slack = 1e-9 * zc;
        if xu < -slack || yv < -slack || xu > (w + 1e-9) * zc || yv > (h + 1e-9) * zc {
            continue;
        }
        let inv = 1.0 / zc;
        let (u, v) = (xu * inv, yv * inv);
        let (uf, vf) = (u.floor(), v.floor());
        if uf >= 0.0 && uf < w && vf >= 0.0 && vf < h {
            let pixel = vf as usize * cam.width as usize + uf as usize;
            let range = (x * x + y * y + z * z).sqrt();
            f(ProjectedPoint { index, u, v, z: zc, range }, pixel);
        }
    }
}

/// Every point that lands in the image, in cloud order (for overlays and checks).
pub fn project_points(cloud: &impl Points, cam: &LidarToCamera, min_depth: f64) -> Vec<ProjectedPoint> {
    let mut out = Vec::new();
    for_each_in_view(cloud, cam, min_depth, |p, _| out.push(p));
    out
}

/// Algorithm 1 into an existing map of the camera's size (reset to zero first), so a loop over
/// sweeps reuses one buffer.
///
/// # Panics
/// If `map` is not `cam.width x cam.height`.
pub fn depth_map_into(cloud: &impl Points, cam: &LidarToCamera, opts: &DepthOptions, map: &mut DepthMap) {
    assert!(map.width == cam.width && map.height == cam.height, "depth map size must match the camera");
    map.data.fill(0.0);
    scatter(cloud, cam, opts, &mut map.data, |_| {});
}

/// Algorithm 1's inner loop: the clamped depth of every point in view, minimum per pixel, into
/// `data` (all-zero where nothing was written before); `first_hit(pixel)` is called once for each
/// pixel that goes from empty to filled.
#[inline(always)]
fn scatter(
    cloud: &impl Points,
    cam: &LidarToCamera,
    opts: &DepthOptions,
    data: &mut [f32],
    mut first_hit: impl FnMut(usize),
) {
    let (d_max, kind) = (opts.d_max, opts.kind);
    for_each_in_view(cloud, cam, opts.min_depth, |p, pixel| {
        let d = match kind {
            DepthKind::LidarRange => p.range,
            DepthKind::CameraZ => p.z,
        };
        let d = (d as f32).clamp(MIN_STORED, d_max);
        let cur = &mut data[pixel];
        if *cur == 0.0 {
            first_hit(pixel);
            *cur = d;
        } else if d < *cur {
            *cur = d;
        }
    });
}

/// Projects sweep after sweep into one reused map, resetting only the pixels the previous sweep
/// set (a sweep fills a few thousand of the 1.44 M pixels of a 1600x900 map, so clearing the whole
/// map would cost more than the projection itself).
#[derive(Debug, Default)]
pub struct DepthProjector {
    map: Option<DepthMap>,
    touched: Vec<u32>,
}

impl DepthProjector {
    /// A projector with no buffer yet.
    pub fn new() -> DepthProjector {
        DepthProjector::default()
    }

    /// Algorithm 1 for one sweep; the map is valid until the next call.
    pub fn project(&mut self, cloud: &impl Points, cam: &LidarToCamera, opts: &DepthOptions) -> &DepthMap {
        let fits = self.map.as_ref().is_some_and(|m| m.width == cam.width && m.height == cam.height);
        if !fits {
            self.map = None;
        }
        let map = self.map.get_or_insert_with(|| DepthMap::new(cam.width, cam.height));
        if fits {
            for &i in &self.touched {
                map.data[i as usize] = 0.0;
            }
        }
        self.touched.clear();
        let touched = &mut self.touched;
        scatter(cloud, cam, opts, &mut map.data, |pixel| touched.push(pixel as u32));
        map
    }
}

/// Algorithm 1: the depth map of one sweep.
pub fn depth_map(cloud: &impl Points, cam: &LidarToCamera, opts: &DepthOptions) -> DepthMap {
    let mut map = DepthMap::new(cam.width, cam.height);
    depth_map_into(cloud, cam, opts, &mut map);
    map
}

#[cfg(test)]
mod tests {
    use maxv1_data::pointcloud::{PointCloud, PointLayout};
    use nalgebra::{Matrix3, Matrix4};

    use super::*;

    /// Camera looking along lidar +x: camera x = -lidar y, camera y = -lidar z, camera z = lidar x.
    fn forward_camera(w: u32, h: u32) -> LidarToCamera {
        let e = Matrix4::new(0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let k = Matrix3::new(100.0, 0.0, 50.0, 0.0, 100.0, 25.0, 0.0, 0.0, 1.0);
        LidarToCamera::from_matrices(&e, k, w, h).unwrap()
    }

    fn cloud(points: &[[f32; 3]]) -> PointCloud {
        PointCloud { layout: PointLayout::Kitti, data: points.iter().flat_map(|p| [p[0], p[1], p[2], 0.0]).collect() }
    }

    #[test]
    fn hand_computed_point() {
        // Lidar (10, -2, 1): camera (2, -1, 10); u = 100 * 2/10 + 50 = 70, v = 100 * -1/10 + 25 = 15.
        let c = forward_camera(100, 50);
        let m = depth_map(&cloud(&[[10.0, -2.0, 1.0]]), &c, &DepthOptions::default());
        let range = (100.0f32 + 4.0 + 1.0).sqrt();
        assert_eq!(m.get(70, 15), range);
        assert_eq!(m.filled(), 1);
        let p = project_points(&cloud(&[[10.0, -2.0, 1.0]]), &c, 1.0);
        assert!((p[0].u - 70.0).abs() < 1e-12 && (p[0].v - 15.0).abs() < 1e-12 && (p[0].z - 10.0).abs() < 1e-12);
        // Camera z instead of range.
        let z = depth_map(
            &cloud(&[[10.0, -2.0, 1.0]]),
            &c,
            &DepthOptions { kind: DepthKind::CameraZ, ..DepthOptions::default() },
        );
        assert_eq!(z.get(70, 15), 10.0);
    }

    #[test]
    fn occlusion_keeps_the_nearer_point_in_either_order() {
        let c = forward_camera(100, 50);
        let near = [10.0, -2.0, 1.0];
        let far = [20.0, -4.0, 2.0]; // same ray, twice as far
        for pts in [[near, far], [far, near]] {
            let m = depth_map(&cloud(&pts), &c, &DepthOptions::default());
            assert_eq!(m.get(70, 15), 105f32.sqrt());
            assert_eq!(m.filled(), 1);
        }
    }

    #[test]
    fn clamping_behind_outside_and_empty() {
        let c = forward_camera(100, 50);
        let opts = DepthOptions { d_max: 50.0, ..DepthOptions::default() };
        let m = depth_map(&cloud(&[[100.0, 0.0, 0.0]]), &c, &opts);
        assert_eq!(m.get(50, 25), 50.0);
        assert_eq!(m.normalized(50.0).get(50, 25), 1.0);
        // Behind the camera, closer than min_depth, exactly at min_depth.
        for p in [[-10.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]] {
            assert_eq!(depth_map(&cloud(&[p]), &c, &opts).filled(), 0, "{p:?}");
        }
        // Outside the image: u = 100 * 6/10 + 50 = 110 >= W; v < 0; and the last column/row are in.
        for p in [[10.0, -6.0, 0.0], [10.0, 0.0, 3.0]] {
            assert_eq!(depth_map(&cloud(&[p]), &c, &opts).filled(), 0, "{p:?}");
        }
        let edge = depth_map(&cloud(&[[10.0, -4.99, -2.49]]), &c, &opts);
        assert!(edge.get(99, 49) > 0.0);
        // NaN points and the empty cloud.
        assert_eq!(depth_map(&cloud(&[[f32::NAN, 0.0, 0.0]]), &c, &opts).filled(), 0);
        assert_eq!(depth_map(&cloud(&[]), &c, &opts).filled(), 0);
    }

    #[test]
    fn projector_resets_only_what_it_set_and_matches_depth_map() {
        let c = forward_camera(100, 50);
        let mut p = DepthProjector::new();
        let a = cloud(&[[10.0, -2.0, 1.0], [20.0, 3.0, 0.5], [12.0, -2.4, 1.2]]);
        let b = cloud(&[[10.0, 2.0, 1.0]]);
        assert_eq!(p.project(&a, &c, &DepthOptions::default()), &depth_map(&a, &c, &DepthOptions::default()));
        assert_eq!(p.project(&b, &c, &DepthOptions::default()), &depth_map(&b, &c, &DepthOptions::default()));
        assert_eq!(p.project(&b, &c, &DepthOptions::default()).filled(), 1);
        // A different camera size gets a new buffer.
        let c2 = forward_camera(60, 40);
        assert_eq!(p.project(&a, &c2, &DepthOptions::default()).width, 60);
    }

    #[test]
    fn reused_buffer_is_reset() {
        let c = forward_camera(100, 50);
        let mut m = DepthMap::new(100, 50);
        depth_map_into(&cloud(&[[10.0, -2.0, 1.0]]), &c, &DepthOptions::default(), &mut m);
        depth_map_into(&cloud(&[[10.0, 2.0, 1.0]]), &c, &DepthOptions::default(), &mut m);
        assert_eq!(m.filled(), 1);
        assert_eq!(m.get(70, 15), 0.0);
    }
}
