//! PNG line plots: L2 versus horizon for one or more reports, and training curves.

use image::RgbImage;
use maxv1_data::waypoints::{NUM_WAYPOINTS, WAYPOINT_DT};

use crate::draw::{self, Color};

const PALETTE: [Color; 6] =
    [[40, 200, 70], [255, 150, 20], [70, 130, 230], [220, 60, 60], [170, 90, 200], [30, 30, 30]];

/// Plots per-step errors (metres, step k at (k + 1) x 0.5 s) of each named series.
pub fn plot_per_step(series: &[(String, [Option<f64>; NUM_WAYPOINTS])], title: &str) -> RgbImage {
    let lines: Vec<(String, Vec<[f64; 2]>)> = series
        .iter()
        .map(|(n, s)| {
            (
                n.clone(),
                s.iter().enumerate().filter_map(|(k, v)| v.map(|v| [(k + 1) as f64 * WAYPOINT_DT, v])).collect(),
            )
        })
        .collect();
    plot_lines(&lines, title, "horizon (s)", Some(NUM_WAYPOINTS as f64 * WAYPOINT_DT), true)
}

/// Plots training curves (x = optimizer step), e.g. the training loss and the validation L2.
pub fn plot_curves(series: &[(String, Vec<[f64; 2]>)], title: &str) -> RgbImage {
    plot_lines(series, title, "step", None, false)
}

/// A round upper limit: 1, 2 or 5 times a power of ten.
fn round_up(v: f64) -> f64 {
    let mag = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|&x| x >= v).unwrap_or(10.0 * mag)
}

/// Line chart from 0 on both axes; `xmax` none: rounded up from the data. `markers`: a disc at
/// every point (few points); off for long curves.
fn plot_lines(
    series: &[(String, Vec<[f64; 2]>)],
    title: &str,
    xlabel: &str,
    xmax: Option<f64>,
    markers: bool,
) -> RgbImage {
    let (w, h) = (900u32, 560u32);
    let (left, right, top, bottom) = (80.0, 30.0, 50.0, 60.0);
    let mut img = RgbImage::new(w, h);
    draw::clear(&mut img, [255, 255, 255]);
    let finite = || series.iter().flat_map(|(_, s)| s.iter()).filter(|p| p[0].is_finite() && p[1].is_finite());
    let ymax = round_up(finite().fold(0.0f64, |a, p| a.max(p[1])).max(1e-3));
    let xmax = xmax.unwrap_or_else(|| round_up(finite().fold(0.0f64, |a, p| a.max(p[0])).max(1.0)));
    let (pw, ph) = (w as f64 - left - right, h as f64 - top - bottom);
    let to_px = |t: f64, v: f64| [left + t / xmax * pw, top + ph - v / ymax * ph];
    let grey = [200, 200, 200];
    for i in 0..=5 {
        let v = ymax * i as f64 / 5.0;
        let [_, y] = to_px(0.0, v);
        draw::line(&mut img, [left, y], [left + pw, y], 1.0, grey, 1.0);
        draw::text(&mut img, 8, y as i64 - 8, &format!("{v:.2}"), 2, [60, 60, 60]);
    }
    for s in 1..=5 {
        let t = xmax * s as f64 / 5.0;
        let [x, _] = to_px(t, 0.0);
        draw::line(&mut img, [x, top], [x, top + ph], 1.0, grey, 1.0);
        let label = if xlabel == "horizon (s)" { format!("{t}s") } else { format!("{t}") };
        draw::text(&mut img, x as i64 - 16, (top + ph + 10.0) as i64, &label, 2, [60, 60, 60]);
    }
    draw::line(&mut img, [left, top + ph], [left + pw, top + ph], 2.0, [0, 0, 0], 1.0);
    draw::line(&mut img, [left, top], [left, top + ph], 2.0, [0, 0, 0], 1.0);
    draw::text(&mut img, left as i64, 14, title, 2, [0, 0, 0]);
    draw::text(&mut img, (left + pw / 2.0) as i64 - 80, h as i64 - 22, xlabel, 2, [60, 60, 60]);
    for (i, (name, s)) in series.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        let pts: Vec<[f64; 2]> =
            s.iter().filter(|p| p[0].is_finite() && p[1].is_finite()).map(|p| to_px(p[0], p[1])).collect();
        for p in pts.windows(2) {
            draw::line(&mut img, p[0], p[1], if markers { 3.0 } else { 2.0 }, c, 1.0);
        }
        if markers || pts.len() == 1 {
            for &p in &pts {
                draw::disc(&mut img, p, 5.0, c);
            }
        }
        let ly = top as i64 + 10 + 22 * i as i64;
        draw::line(&mut img, [left + 20.0, ly as f64 + 7.0], [left + 50.0, ly as f64 + 7.0], 3.0, c, 1.0);
        draw::text(&mut img, left as i64 + 60, ly, name, 2, [30, 30, 30]);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_each_series_in_its_colour() {
        let a: [Option<f64>; 10] = std::array::from_fn(|k| Some(0.1 * (k + 1) as f64));
        let mut b = a.map(|v| v.map(|x| x * 2.0));
        b[9] = None;
        let img = plot_per_step(&[("model".into(), a), ("baseline".into(), b)], "L2 per step");
        assert!(img.pixels().any(|p| p.0 == PALETTE[0]));
        assert!(img.pixels().any(|p| p.0 == PALETTE[1]));
    }

    #[test]
    fn curves_scale_to_their_data() {
        let loss: Vec<[f64; 2]> = (0..300).map(|s| [s as f64, 50.0 / (1.0 + s as f64 / 20.0)]).collect();
        let img = plot_curves(&[("train loss".into(), loss), ("val L2".into(), vec![[300.0, 3.0]])], "loss");
        assert!(img.pixels().filter(|p| p.0 == PALETTE[0]).count() > 500);
        assert!(img.pixels().any(|p| p.0 == PALETTE[1]), "a single point is drawn as a disc");
        assert_eq!(round_up(37.0), 50.0);
        assert_eq!(round_up(0.013), 0.02);
    }
}
