//! Minimal raster drawing on RGB images: alpha-blended polygons, thick lines, discs and 8x8
//! bitmap text (font8x8, public-domain glyphs, so no font file is needed at run time).

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

/// An sRGB colour.
pub type Color = [u8; 3];

/// Prediction green.
pub const GREEN: Color = [40, 200, 70];
/// Ground-truth orange.
pub const ORANGE: Color = [255, 150, 20];
/// White.
pub const WHITE: Color = [255, 255, 255];

/// Blends `c` into pixel `(x, y)` with opacity `alpha`; outside the image it does nothing.
pub fn blend(img: &mut RgbImage, x: i64, y: i64, c: Color, alpha: f32) {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 {
        return;
    }
    let p = img.get_pixel_mut(x as u32, y as u32);
    for (v, &t) in p.0.iter_mut().zip(&c) {
        *v = (*v as f32 * (1.0 - alpha) + t as f32 * alpha).round() as u8;
    }
}

/// Fills a polygon (even-odd rule, pixel centres) with opacity `alpha`.
pub fn fill_polygon(img: &mut RgbImage, pts: &[[f64; 2]], c: Color, alpha: f32) {
    if pts.len() < 3 || pts.iter().flatten().any(|v| !v.is_finite()) {
        return;
    }
    let (ymin, ymax) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p[1]), b.max(p[1])));
    let y0 = ymin.floor().max(0.0) as i64;
    let y1 = ymax.ceil().min(img.height() as f64 - 1.0) as i64;
    let mut xs = Vec::new();
    for y in y0..=y1 {
        let yc = y as f64 + 0.5;
        xs.clear();
        for i in 0..pts.len() {
            let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
            if (a[1] <= yc) != (b[1] <= yc) {
                xs.push(a[0] + (yc - a[1]) / (b[1] - a[1]) * (b[0] - a[0]));
            }
        }
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks_exact(2) {
            let xa = (pair[0] - 0.5).ceil().max(0.0) as i64;
            let xb = (pair[1] - 0.5).floor().min(img.width() as f64 - 1.0) as i64;
            for x in xa..=xb {
                blend(img, x, y, c, alpha);
            }
        }
    }
}

/// A filled disc.
pub fn disc(img: &mut RgbImage, center: [f64; 2], r: f64, c: Color) {
    let n = 16;
    let pts: Vec<[f64; 2]> = (0..n)
        .map(|i| {
            let t = i as f64 * std::f64::consts::TAU / n as f64;
            [center[0] + r * t.cos(), center[1] + r * t.sin()]
        })
        .collect();
    fill_polygon(img, &pts, c, 1.0);
}

/// A line of the given width (px).
pub fn line(img: &mut RgbImage, a: [f64; 2], b: [f64; 2], width: f64, c: Color, alpha: f32) {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = dx.hypot(dy);
    if len < 1e-9 {
        return;
    }
    let (nx, ny) = (-dy / len * width / 2.0, dx / len * width / 2.0);
    fill_polygon(
        img,
        &[[a[0] + nx, a[1] + ny], [b[0] + nx, b[1] + ny], [b[0] - nx, b[1] - ny], [a[0] - nx, a[1] - ny]],
        c,
        alpha,
    );
}

/// Text at `(x, y)` (top left) in 8x8 glyphs scaled by `scale`; unknown characters are skipped.
pub fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, c: Color) {
    for (i, ch) in s.chars().enumerate() {
        let Some(glyph) = font8x8::BASIC_FONTS.get(ch) else { continue };
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    for sy in 0..scale {
                        for sx in 0..scale {
                            let px = x + (i as i64 * 8 + col) * scale + sx;
                            let py = y + row as i64 * scale + sy;
                            blend(img, px, py, c, 1.0);
                        }
                    }
                }
            }
        }
    }
}

/// Fills the whole image with one colour.
pub fn clear(img: &mut RgbImage, c: Color) {
    for p in img.pixels_mut() {
        *p = Rgb(c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygon_fill_covers_pixel_centres_inside() {
        let mut img = RgbImage::new(10, 10);
        fill_polygon(&mut img, &[[2.0, 2.0], [6.0, 2.0], [6.0, 5.0], [2.0, 5.0]], WHITE, 1.0);
        let lit = img.pixels().filter(|p| p.0 == WHITE).count();
        assert_eq!(lit, 4 * 3);
        assert_eq!(img.get_pixel(2, 2).0, WHITE);
        assert_eq!(img.get_pixel(6, 2).0, [0, 0, 0]);
        // Half-transparent blending.
        fill_polygon(&mut img, &[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], [200, 100, 0], 0.5);
        assert_eq!(img.get_pixel(0, 0).0, [100, 50, 0]);
        // Text draws something, off-image drawing is ignored.
        text(&mut img, 0, 0, "L2", 1, WHITE);
        text(&mut img, 100, 100, "x", 1, WHITE);
        line(&mut img, [-50.0, -50.0], [-40.0, -40.0], 3.0, WHITE, 1.0);
    }
}
