//! Pillow's BICUBIC resampling, bit for bit (Pillow `src/libImaging/Resample.c`): the resize the
//! Qwen2.5-VL PIL image processor applies.
//!
//! Separable and antialiased: for each output pixel the bicubic kernel (a = -0.5, support 2) is
//! stretched by the downscale factor, its weights normalised and converted to 22-bit fixed point;
//! the horizontal pass runs first (over the source rows the vertical pass needs) and is rounded
//! to u8, then the vertical pass. Each pass is skipped when its size does not change.

use image::RgbImage;

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Fixed-point coefficients of one pass: for output index i, source range
/// `[bounds[i].0, bounds[i].0 + bounds[i].1)` and weights `coeffs[i * ksize..]`.
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    coeffs: Vec<i32>,
}

// Pillow `precompute_coeffs` + `normalize_coeffs_8bpc`.
fn precompute(in_size: usize, out_size: usize) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut coeffs = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates towards zero; the result is clamped at 0 anyway.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize - xmin;
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(xmax) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for x in 0..ksize {
            let w = if x < xmax && ww != 0.0 {
                k[x] / ww
            } else if x < xmax {
                k[x]
            } else {
                0.0
            };
            let f = w * (1u32 << PRECISION_BITS) as f64;
            coeffs[xx * ksize + x] = if w < 0.0 { (-0.5 + f) as i32 } else { (0.5 + f) as i32 };
        }
        bounds.push((xmin, xmax));
    }
    Coeffs { ksize, bounds, coeffs }
}

fn clip8(v: i32) -> u8 {
    if v >= (1 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

/// Horizontal pass: `rows` rows of width `sw` starting at row `row0` of `src` -> width `horiz.len`.
fn pass_h(src: &[u8], sw: usize, row0: usize, rows: usize, horiz: &Coeffs) -> Vec<u8> {
    let w = horiz.bounds.len();
    let mut out = vec![0u8; rows * w * 3];
    for y in 0..rows {
        let src_row = &src[(y + row0) * sw * 3..(y + row0 + 1) * sw * 3];
        for x in 0..w {
            let (xmin, xmax) = horiz.bounds[x];
            let k = &horiz.coeffs[x * horiz.ksize..x * horiz.ksize + xmax];
            for c in 0..3 {
                let mut ss = 1i32 << (PRECISION_BITS - 1);
                for (i, &kv) in k.iter().enumerate() {
                    ss = ss.wrapping_add(src_row[(xmin + i) * 3 + c] as i32 * kv);
                }
                out[(y * w + x) * 3 + c] = clip8(ss);
            }
        }
    }
    out
}

/// Vertical pass over images of width `w` whose row 0 is source row `row0`.
fn pass_v(src: &[u8], w: usize, row0: usize, vert: &Coeffs) -> Vec<u8> {
    let h = vert.bounds.len();
    let mut out = vec![0u8; h * w * 3];
    for y in 0..h {
        let (ymin, ymax) = vert.bounds[y];
        let k = &vert.coeffs[y * vert.ksize..y * vert.ksize + ymax];
        for x in 0..w {
            for c in 0..3 {
                let mut ss = 1i32 << (PRECISION_BITS - 1);
                for (i, &kv) in k.iter().enumerate() {
                    ss = ss.wrapping_add(src[((ymin - row0 + i) * w + x) * 3 + c] as i32 * kv);
                }
                out[(y * w + x) * 3 + c] = clip8(ss);
            }
        }
    }
    out
}

/// Resizes like `PIL.Image.resize((width, height), Image.BICUBIC)` on an RGB image.
///
/// Pass order: Pillow's C code runs the horizontal pass first (over the source rows the vertical
/// pass reads); Pillow 13.0.0 as installed runs the vertical pass first when the height shrinks
/// while the width grows, and the horizontal one first otherwise (measured against Pillow on
/// every combination of growing and shrinking sides; the fixture covers both orders). The order
/// changes the rounding of the intermediate u8 image, so it matters for bit-exactness.
pub fn resize_bicubic(src: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (sw, sh) = (src.width() as usize, src.height() as usize);
    let (w, h) = (width as usize, height as usize);
    let data = src.as_raw();
    let (need_h, need_v) = (w != sw, h != sh);
    let out = match (need_h, need_v) {
        (false, false) => data.to_vec(),
        (true, false) => pass_h(data, sw, 0, sh, &precompute(sw, w)),
        (false, true) => pass_v(data, sw, 0, &precompute(sh, h)),
        (true, true) if h < sh && w > sw => {
            let tmp = pass_v(data, sw, 0, &precompute(sh, h));
            pass_h(&tmp, sw, 0, h, &precompute(sw, w))
        }
        (true, true) => {
            let vert = precompute(sh, h);
            let (first, last) = (vert.bounds[0].0, vert.bounds[h - 1].0 + vert.bounds[h - 1].1);
            let tmp = pass_h(data, sw, first, last - first, &precompute(sw, w));
            pass_v(&tmp, w, first, &vert)
        }
    };
    RgbImage::from_raw(width, height, out).expect("buffer has the output size")
}
