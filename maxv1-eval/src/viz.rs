//! Trajectory pictures as in the paper's figures: the predicted trajectory (green) and the ground
//! truth (orange) drawn on the front camera image, projected through the camera calibration onto
//! the ground plane with the ego's swept width as a translucent band, next to a bird's-eye panel.

use image::RgbImage;
use image::imageops::FilterType;
use maxv1_data::geometry::Pose;
use maxv1_data::nuscenes::KeyframeSample;
use maxv1_data::waypoints::{NUM_WAYPOINTS, Trajectory};
use nalgebra::{Matrix3, Point3};

use crate::collision::{EGO_CENTER_AHEAD, EGO_LENGTH, EGO_WIDTH, Rect};
use crate::draw::{self, Color, GREEN, ORANGE, WHITE};
use crate::l2::Prediction;

/// Projects ego-frame points (ego at the LIDAR_TOP keyframe, where the waypoints live) into the
/// CAM_FRONT image: ego(lidar time) -> global -> ego(camera time) -> camera -> pixels.
#[derive(Debug, Clone)]
pub struct CameraModel {
    /// Camera matrix of the image as stored.
    pub k: Matrix3<f64>,
    /// `cam_from_ego` for ego-frame points at the lidar time.
    pub cam_from_ego: Pose,
}

impl CameraModel {
    /// The model of a resolved keyframe sample.
    pub fn from_sample(s: &KeyframeSample) -> Option<CameraModel> {
        Some(CameraModel { k: s.cam_front.intrinsic?, cam_from_ego: s.cam_from_ego_at_lidar() })
    }

    /// A level camera `height` m above the road and `ahead` m in front of the waypoints' origin,
    /// looking along the ego's x axis: the zero-shot sets, whose waypoints are the camera's own
    /// path (VoD) or the INS's (RobotCar), with no calibrated camera-to-ground pose.
    pub fn level(k: Matrix3<f64>, height: f64, ahead: f64) -> CameraModel {
        // Ego axes (x forward, y left, z up) -> camera axes (x right, y down, z forward).
        let axes = Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
        let rotation = nalgebra::UnitQuaternion::from_matrix(&axes);
        let ego_from_cam = Pose::from_parts(nalgebra::Translation3::new(ahead, 0.0, height), rotation.inverse());
        CameraModel { k, cam_from_ego: ego_from_cam.inverse() }
    }

    /// Pixel of an ego-frame point on the ground, or `None` if it is less than 0.5 m in front of
    /// the camera.
    pub fn project(&self, p: [f64; 2], scale: f64) -> Option<[f64; 2]> {
        let c = self.cam_from_ego * Point3::new(p[0], p[1], 0.0);
        if c.z < 0.5 {
            return None;
        }
        let q = self.k * c.coords;
        Some([q.x / q.z * scale, q.y / q.z * scale])
    }
}

/// Everything drawn for one sample.
#[derive(Debug, Clone)]
pub struct SampleView {
    /// The front image.
    pub image: RgbImage,
    /// Its camera.
    pub camera: CameraModel,
    /// Ground truth (only valid steps are drawn).
    pub gt: Trajectory,
    /// The prediction, if any.
    pub pred: Option<Prediction>,
    /// Agent boxes at the current time, ego frame (bird's-eye panel).
    pub agents: Vec<Rect>,
    /// A line of text at the top.
    pub title: String,
}

/// Resampled points per straight segment of a drawn path, at most.
const MAX_STEPS_PER_SEGMENT: f64 = 400.0;

/// A sample token as part of a file name: ASCII letters, digits, `-` and `_` kept, anything
/// else (a path separator, `..`, a non-ASCII character) replaced by `_`, at most 64 characters.
pub fn file_stem(token: &str) -> String {
    let stem: String = token
        .chars()
        .take(64)
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .collect();
    if stem.is_empty() { "_".into() } else { stem }
}

/// The path from the ego origin through `points`, resampled every 0.5 m, with its heading.
fn dense_path(points: &[[f64; 2]]) -> Vec<([f64; 2], f64)> {
    let mut path = vec![[0.0, 0.0]];
    path.extend_from_slice(points);
    let mut out = Vec::new();
    let mut yaw = 0.0f64;
    for w in path.windows(2) {
        let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
        let len = dx.hypot(dy);
        if len < 1e-6 {
            continue;
        }
        yaw = dy.atan2(dx);
        // At most MAX_STEPS_PER_SEGMENT points: the segment is straight, so a far-off waypoint
        // (a diverged model's 1e9 m) costs no more than a 200 m one.
        let n = (len / 0.5).ceil().min(MAX_STEPS_PER_SEGMENT) as usize;
        for i in 0..n {
            let t = i as f64 / n as f64;
            out.push(([w[0][0] + t * dx, w[0][1] + t * dy], yaw));
        }
    }
    if let Some(last) = path.last() {
        out.push((*last, yaw));
    }
    out
}

/// Draws a trajectory's swept-width band through `to_px` (ego metres -> pixels).
fn draw_band(img: &mut RgbImage, points: &[[f64; 2]], color: Color, to_px: &dyn Fn([f64; 2]) -> Option<[f64; 2]>) {
    let path = dense_path(points);
    let hw = EGO_WIDTH / 2.0;
    let side = |(p, yaw): ([f64; 2], f64), s: f64| [p[0] - s * hw * yaw.sin(), p[1] + s * hw * yaw.cos()];
    for w in path.windows(2) {
        let quad = [side(w[0], 1.0), side(w[1], 1.0), side(w[1], -1.0), side(w[0], -1.0)];
        if let Some(px) = quad.iter().map(|&p| to_px(p)).collect::<Option<Vec<_>>>() {
            draw::fill_polygon(img, &px, color, 0.3);
        }
    }
}

/// Draws a trajectory's centre line and waypoint dots.
fn draw_line(
    img: &mut RgbImage,
    points: &[[f64; 2]],
    color: Color,
    width: f64,
    to_px: &dyn Fn([f64; 2]) -> Option<[f64; 2]>,
) {
    let path = dense_path(points);
    for w in path.windows(2) {
        if let (Some(a), Some(b)) = (to_px(w[0].0), to_px(w[1].0)) {
            draw::line(img, a, b, width, color, 1.0);
        }
    }
    for &p in points {
        if let Some(px) = to_px(p) {
            draw::disc(img, px, width + 1.0, color);
        }
    }
}

/// Both trajectories: bands first, then the prediction's line, then the ground truth's thinner
/// line on top so neither hides the other.
fn draw_pair(
    img: &mut RgbImage,
    gt: &[[f64; 2]],
    pred: Option<&Prediction>,
    to_px: &dyn Fn([f64; 2]) -> Option<[f64; 2]>,
) {
    if let Some(p) = pred {
        draw_band(img, &p.points, GREEN, to_px);
    }
    draw_band(img, gt, ORANGE, to_px);
    if let Some(p) = pred {
        draw_line(img, &p.points, GREEN, 3.0, to_px);
    }
    draw_line(img, gt, ORANGE, 1.5, to_px);
}

fn valid_points(t: &Trajectory) -> Vec<[f64; 2]> {
    (0..NUM_WAYPOINTS).take_while(|&k| t.valid[k]).map(|k| t.points[k]).collect()
}

/// Camera image (scaled to at least 640 px wide) with both trajectories, and the bird's-eye panel.
pub fn render_sample(v: &SampleView) -> RgbImage {
    let scale = (640.0 / v.image.width() as f64).max(1.0);
    let (w, h) = ((v.image.width() as f64 * scale) as u32, (v.image.height() as f64 * scale) as u32);
    let mut cam = image::imageops::resize(&v.image, w, h, FilterType::Triangle);
    let to_cam = |p: [f64; 2]| v.camera.project(p, scale);
    let gt = valid_points(&v.gt);
    draw_pair(&mut cam, &gt, v.pred.as_ref(), &to_cam);

    // Bird's-eye panel: forward up (x in [-5, 55] m), left to the left (y in [-22.5, 22.5] m).
    let bw = (h as f64 * 0.75) as u32;
    let mut bev = RgbImage::new(bw, h);
    draw::clear(&mut bev, [28, 30, 34]);
    let ppm = h as f64 / 60.0;
    let to_bev = |p: [f64; 2]| Some([bw as f64 / 2.0 - p[1] * ppm, h as f64 - (p[0] + 5.0) * ppm]);
    for m in (0..=50).step_by(10) {
        let y = h as f64 - (m as f64 + 5.0) * ppm;
        draw::line(&mut bev, [0.0, y], [bw as f64, y], 1.0, [60, 64, 70], 1.0);
        draw::text(&mut bev, 2, y as i64 - 9, &format!("{m}m"), 1, [120, 124, 130]);
    }
    for a in &v.agents {
        let px: Vec<[f64; 2]> = a.corners().iter().filter_map(|&c| to_bev(c)).collect();
        draw::fill_polygon(&mut bev, &px, [150, 150, 160], 0.8);
    }
    let ego = Rect { center: [EGO_CENTER_AHEAD, 0.0], length: EGO_LENGTH, width: EGO_WIDTH, yaw: 0.0 };
    let px: Vec<[f64; 2]> = ego.corners().iter().filter_map(|&c| to_bev(c)).collect();
    draw::fill_polygon(&mut bev, &px, WHITE, 1.0);
    draw_pair(&mut bev, &gt, v.pred.as_ref(), &to_bev);

    let mut out = RgbImage::new(w + bw, h);
    image::imageops::overlay(&mut out, &cam, 0, 0);
    image::imageops::overlay(&mut out, &bev, w as i64, 0);
    draw::text(&mut out, 9, 9, &v.title, 2, [0, 0, 0]);
    draw::text(&mut out, 8, 8, &v.title, 2, WHITE);
    let legend_y = h as i64 - 24;
    draw::text(&mut out, 9, legend_y + 1, "prediction", 2, [0, 0, 0]);
    draw::text(&mut out, 8, legend_y, "prediction", 2, GREEN);
    draw::text(&mut out, 9 + 12 * 16, legend_y + 1, "ground truth", 2, [0, 0, 0]);
    draw::text(&mut out, 8 + 12 * 16, legend_y, "ground truth", 2, ORANGE);
    out
}

#[cfg(test)]
mod tests {
    use maxv1_data::nuscenes::calibration;

    use super::*;

    fn nuscenes_camera() -> CameraModel {
        // Real n015 CAM_FRONT calibration, ego poses equal at both times.
        let ego_from_cam = calibration::ego_from_cam_front();
        let k = calibration::cam_front_intrinsic(1600, 900);
        CameraModel { k, cam_from_ego: ego_from_cam.inverse() }
    }

    #[test]
    fn ground_points_project_below_the_horizon_and_left_is_left() {
        let c = nuscenes_camera();
        let ahead = c.project([20.0, 0.0], 1.0).unwrap();
        let far = c.project([80.0, 0.0], 1.0).unwrap();
        let left = c.project([20.0, 3.0], 1.0).unwrap();
        assert!(ahead[1] > 491.0 && far[1] < ahead[1] && far[1] > 491.0, "{ahead:?} {far:?}");
        assert!(left[0] < ahead[0]);
        // Without the calibration's ~0.3 deg tilt: 20 m ahead of the ego origin is 18.30 m ahead of
        // the camera and 1.51 m below it, v = cy + fy * 1.511 / 18.30 = 596.1.
        assert!((ahead[1] - 596.1).abs() < 10.0, "{ahead:?}");
        // Exact: the pixel's ray, cast from the camera centre, meets the ground at the point again.
        let ego_from_cam = c.cam_from_ego.inverse();
        let d = ego_from_cam.rotation * (c.k.try_inverse().unwrap() * nalgebra::Vector3::new(ahead[0], ahead[1], 1.0));
        let o = ego_from_cam.translation.vector;
        let t = -o.z / d.z;
        let back = o + d * t;
        assert!((back.x - 20.0).abs() < 1e-9 && back.y.abs() < 1e-9, "{back:?}");
        assert!(c.project([-3.0, 0.0], 1.0).is_none());
    }

    #[test]
    fn a_level_camera_sees_the_road_where_a_pinhole_puts_it() {
        let k = Matrix3::new(1000.0, 0.0, 640.0, 0.0, 1000.0, 360.0, 0.0, 0.0, 1.0);
        let c = CameraModel::level(k, 1.5, 2.0);
        // 12 m ahead of the origin is 10 m ahead of the camera and 1.5 m below it:
        // v = 360 + 1000 * 1.5 / 10 = 510; 1 m to the left is 100 px left of the centre.
        let p = c.project([12.0, 1.0], 1.0).unwrap();
        assert!((p[0] - 540.0).abs() < 1e-9 && (p[1] - 510.0).abs() < 1e-9, "{p:?}");
        let p = c.project([12.0, 0.0], 0.5).unwrap();
        assert!((p[0] - 320.0).abs() < 1e-9 && (p[1] - 255.0).abs() < 1e-9, "{p:?}");
        // Behind the camera (but ahead of the origin): not drawn.
        assert!(c.project([2.2, 0.0], 1.0).is_none());
    }

    #[test]
    fn render_draws_both_colours() {
        let mut gt =
            Trajectory { points: std::array::from_fn(|k| [4.0 * (k + 1) as f64, 0.1 * k as f64]), valid: [true; 10] };
        gt.valid[8..].fill(false);
        let pred = Prediction { points: std::array::from_fn(|k| [4.0 * (k + 1) as f64, -0.4 * k as f64]) };
        let v = SampleView {
            image: RgbImage::new(1600, 900),
            camera: nuscenes_camera(),
            gt,
            pred: Some(pred),
            agents: vec![Rect { center: [15.0, 4.0], length: 4.5, width: 1.9, yaw: 0.2 }],
            title: "test".into(),
        };
        let img = render_sample(&v);
        assert_eq!(img.height(), 900);
        assert_eq!(img.width(), 1600 + 675);
        let has = |c: Color| img.pixels().any(|p| p.0 == c);
        assert!(has(GREEN) && has(ORANGE) && has(WHITE));
    }

    #[test]
    fn far_off_and_non_finite_waypoints_cost_a_bounded_path() {
        let diverged: Vec<[f64; 2]> = (1..=10).map(|k| [1e9 * k as f64, -3e8]).collect();
        assert!(dense_path(&diverged).len() <= 10 * MAX_STEPS_PER_SEGMENT as usize + 1);
        let inf = [[f64::INFINITY, 0.0], [f64::NAN, 1.0]];
        assert!(dense_path(&inf).len() <= 2 * MAX_STEPS_PER_SEGMENT as usize + 1);
        // And the picture of such a prediction is still drawn, at its usual size.
        let gt = Trajectory { points: std::array::from_fn(|k| [4.0 * (k + 1) as f64, 0.0]), valid: [true; 10] };
        let v = SampleView {
            image: RgbImage::new(320, 180),
            camera: nuscenes_camera(),
            gt,
            pred: Some(Prediction { points: std::array::from_fn(|k| diverged[k]) }),
            agents: vec![],
            title: "diverged".into(),
        };
        assert_eq!(render_sample(&v).height(), 360);
    }

    #[test]
    fn file_stems_stay_inside_the_folder() {
        assert_eq!(file_stem("ab12-cd_EF"), "ab12-cd_EF");
        assert_eq!(file_stem("../../etc/passwd"), "______etc_passwd");
        assert_eq!(file_stem("é/x"), "__x");
        assert_eq!(file_stem(""), "_");
        assert_eq!(file_stem(&"a".repeat(100)).len(), 64);
    }
}
