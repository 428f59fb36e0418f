//! RGB-D input: the depth map as a fourth channel next to the RGB image.
//!
//! Layout: planar, channel-first `[4, H, W]` f32 (R, G, B in [0, 1], then depth), the layout of
//! an image processor's `pixel_values` before patchification; a 4-channel patch embedding takes
//! it as it takes RGB (the depth channel's weights Xavier-initialised, paper appendix).
//!
//! Resizing keeps RGB and depth aligned pixel for pixel, but treats them differently on purpose:
//! RGB is resampled with a bicubic (Catmull-Rom) filter like any image, while depth is
//! **min-pooled** over the source pixels each target pixel covers, ignoring empty (0) pixels, and
//! sampled nearest when enlarging. Bilinear or bicubic blending would mix empty pixels (0) with
//! real depths and invent surfaces at distances no point was measured at; min-pooling keeps
//! only measured depths and, like the projection itself, lets the nearest surface win.

use image::{ImageBuffer, Rgb, RgbImage};

use crate::depth::DepthMap;
use crate::error::{FusionError, Result};

/// A 4-channel RGB-D image, planar `[4, H, W]`.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdImage {
    /// Width (px).
    pub width: u32,
    /// Height (px).
    pub height: u32,
    /// `4 * H * W` values: R plane, G plane, B plane, depth plane.
    pub data: Vec<f32>,
}

impl RgbdImage {
    /// Concatenates an RGB image (scaled to [0, 1]) and a depth map of the same size. With
    /// `normalize_by = Some(d_max)` the depth channel is divided by `d_max` (so in [0, 1]).
    pub fn new(rgb: &RgbImage, depth: &DepthMap, normalize_by: Option<f32>) -> Result<RgbdImage> {
        if rgb.dimensions() != (depth.width, depth.height) {
            return Err(FusionError::SizeMismatch { rgb: rgb.dimensions(), depth: (depth.width, depth.height) });
        }
        let n = depth.data.len();
        let mut data = vec![0.0f32; 4 * n];
        for (i, p) in rgb.pixels().enumerate() {
            for c in 0..3 {
                data[c * n + i] = p.0[c] as f32 / 255.0;
            }
        }
        let scale = normalize_by.map_or(1.0, |d| 1.0 / d);
        for (o, d) in data[3 * n..].iter_mut().zip(&depth.data) {
            *o = d * scale;
        }
        Ok(RgbdImage { width: rgb.width(), height: rgb.height(), data })
    }

    /// Plane `c` (0..4).
    pub fn channel(&self, c: usize) -> &[f32] {
        let n = (self.width * self.height) as usize;
        &self.data[c * n..(c + 1) * n]
    }

    /// Resized to `width x height`: RGB bicubic, depth min-pooled (see the module docs).
    pub fn resize(&self, width: u32, height: u32) -> Result<RgbdImage> {
        if width == 0 || height == 0 {
            return Err(FusionError::ZeroSizeImage { width, height, context: " (RGB-D resize target)".into() });
        }
        let n = (self.width * self.height) as usize;
        let rgb: ImageBuffer<Rgb<f32>, Vec<f32>> = ImageBuffer::from_fn(self.width, self.height, |x, y| {
            let i = (y * self.width + x) as usize;
            Rgb([self.data[i], self.data[n + i], self.data[2 * n + i]])
        });
        let rgb = image::imageops::resize(&rgb, width, height, image::imageops::FilterType::CatmullRom);
        let depth = min_pool(
            &DepthMap { width: self.width, height: self.height, data: self.channel(3).to_vec() },
            width,
            height,
        );
        let m = (width * height) as usize;
        let mut data = vec![0.0f32; 4 * m];
        for (i, p) in rgb.pixels().enumerate() {
            for c in 0..3 {
                data[c * m + i] = p.0[c].clamp(0.0, 1.0);
            }
        }
        data[3 * m..].copy_from_slice(&depth.data);
        Ok(RgbdImage { width, height, data })
    }
}

/// Resizes a depth map: each target pixel takes the minimum non-zero depth over the source
/// pixels it covers (0 if none); when enlarging, the nearest source pixel.
pub fn min_pool(src: &DepthMap, width: u32, height: u32) -> DepthMap {
    let (sx, sy) = (src.width as f64 / width as f64, src.height as f64 / height as f64);
    let span = |t: u32, s: f64, n: u32| {
        let lo = ((t as f64 * s).floor() as u32).min(n - 1);
        let hi = (((t + 1) as f64 * s).ceil() as u32).clamp(lo + 1, n);
        if s < 1.0 {
            // Enlarging: the source pixel under the target pixel's centre.
            let c = (((t as f64 + 0.5) * s).floor() as u32).min(n - 1);
            (c, c + 1)
        } else {
            (lo, hi)
        }
    };
    let mut out = DepthMap::new(width, height);
    for ty in 0..height {
        let (y0, y1) = span(ty, sy, src.height);
        for tx in 0..width {
            let (x0, x1) = span(tx, sx, src.width);
            let mut best = 0.0f32;
            for y in y0..y1 {
                for &d in &src.data[(y * src.width + x0) as usize..(y * src.width + x1) as usize] {
                    if d > 0.0 && (best == 0.0 || d < best) {
                        best = d;
                    }
                }
            }
            out.data[(ty * width + tx) as usize] = best;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_pool_ignores_empty_pixels_and_keeps_the_nearest() {
        // 4x2 source: one 2x2 block holds {0, 7, 0, 5}, the other is empty.
        let src = DepthMap { width: 4, height: 2, data: vec![0.0, 7.0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0] };
        let out = min_pool(&src, 2, 1);
        assert_eq!(out.data, vec![5.0, 0.0]);
        // Enlarging is nearest: no invented intermediate depths.
        let up = min_pool(&DepthMap { width: 2, height: 1, data: vec![3.0, 9.0] }, 4, 1);
        assert_eq!(up.data, vec![3.0, 3.0, 9.0, 9.0]);
        // Non-integer ratio: every source pixel is covered by some target pixel.
        let src = DepthMap { width: 5, height: 1, data: vec![0.0, 0.0, 0.0, 0.0, 4.0] };
        assert_eq!(min_pool(&src, 2, 1).data, vec![0.0, 4.0]);
    }

    #[test]
    fn rgbd_layout_and_resize() {
        let mut rgb = RgbImage::new(4, 2);
        rgb.put_pixel(1, 0, Rgb([255, 0, 51]));
        let depth = DepthMap { width: 4, height: 2, data: vec![0.0, 40.0, 0.0, 0.0, 0.0, 0.0, 0.0, 80.0] };
        let x = RgbdImage::new(&rgb, &depth, Some(80.0)).unwrap();
        assert_eq!(x.data.len(), 32);
        assert_eq!(x.channel(0)[1], 1.0);
        assert!((x.channel(2)[1] - 0.2).abs() < 1e-6);
        assert_eq!(x.channel(3)[1], 0.5);
        assert_eq!(x.channel(3)[7], 1.0);
        let small = x.resize(2, 1).unwrap();
        assert_eq!(small.channel(3), &[0.5, 1.0]);
        assert!(RgbdImage::new(&RgbImage::new(3, 2), &depth, None).is_err());
        assert!(x.resize(0, 1).is_err());
    }
}
