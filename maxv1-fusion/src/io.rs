//! Writing depth maps: `.npy` (float32 metres, `H x W`), 16-bit PNG in the KITTI convention
//! (metres x 256, 0 = no point), and an overlay of the projected points on the camera image.

use std::path::Path;

use image::{ImageBuffer, Luma, RgbImage};

use crate::depth::{DepthMap, ProjectedPoint};
use crate::error::{FusionError, Result};

fn io_err(path: &Path, e: impl std::fmt::Display) -> FusionError {
    FusionError::Io { path: path.to_path_buf(), message: e.to_string() }
}

/// The bytes of a `.npy` file (format 1.0) holding the map as little-endian float32 `(H, W)`.
pub fn npy_bytes(map: &DepthMap) -> Vec<u8> {
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}", map.height, map.width);
    // Magic (6) + version (2) + length (2) + header + '\n' must be a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + 4 * map.data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in &map.data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// The map as a 16-bit KITTI depth PNG: `round(metres x 256)`, 0 where no point landed.
pub fn kitti_png(map: &DepthMap) -> ImageBuffer<Luma<u16>, Vec<u16>> {
    ImageBuffer::from_fn(map.width, map.height, |u, v| {
        Luma([(map.get(u, v) as f64 * 256.0).round().min(65535.0) as u16])
    })
}

/// Writes `.npy` or `.png` by the file's extension, atomically and durably.
pub fn write_depth(path: &Path, map: &DepthMap) -> Result<()> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let bytes = match ext.as_str() {
        "npy" => npy_bytes(map),
        "png" => {
            let mut png = std::io::Cursor::new(Vec::new());
            kitti_png(map).write_to(&mut png, image::ImageFormat::Png).map_err(|e| io_err(path, e))?;
            png.into_inner()
        }
        _ => {
            return Err(io_err(path, "unknown depth format: use .npy (float32 metres) or .png (16-bit, metres x 256)"));
        }
    };
    maxv1_data::durable::write(path, &bytes).map_err(|e| io_err(path, e))
}

/// A colour for a depth: red near, through yellow and green, to blue at `d_max`.
pub fn depth_color(d: f64, d_max: f64) -> [u8; 3] {
    let t = (d / d_max).clamp(0.0, 1.0);
    let stops = [[230.0, 30.0, 30.0], [240.0, 220.0, 40.0], [40.0, 200.0, 80.0], [40.0, 120.0, 240.0]];
    let f = t * 3.0;
    let i = (f.floor() as usize).min(2);
    let w = f - i as f64;
    std::array::from_fn(|c| (stops[i][c] * (1.0 - w) + stops[i + 1][c] * w) as u8)
}

/// Draws the projected points (3x3 px, coloured by depth) on a copy of the camera image.
pub fn overlay(image: &RgbImage, points: &[ProjectedPoint], d_max: f64) -> RgbImage {
    let mut out = image.clone();
    let (w, h) = (out.width() as i64, out.height() as i64);
    // Far points first so the near ones stay on top.
    let mut order: Vec<&ProjectedPoint> = points.iter().collect();
    order.sort_by(|a, b| b.range.total_cmp(&a.range));
    for p in order {
        let c = image::Rgb(depth_color(p.range, d_max));
        let (u, v) = (p.u.floor() as i64, p.v.floor() as i64);
        for y in v - 1..=v + 1 {
            for x in u - 1..=u + 1 {
                if x >= 0 && y >= 0 && x < w && y < h {
                    out.put_pixel(x as u32, y as u32, c);
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_data_follows() {
        let map = DepthMap { width: 3, height: 2, data: vec![0.0, 1.5, 0.0, 0.0, 0.0, 80.0] };
        let b = npy_bytes(&map);
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hlen]).unwrap();
        assert!(header.contains("'shape': (2, 3)") && header.contains("'<f4'") && header.ends_with('\n'));
        let data = &b[10 + hlen..];
        assert_eq!(data.len(), 24);
        assert_eq!(f32::from_le_bytes([data[4], data[5], data[6], data[7]]), 1.5);
    }

    #[test]
    fn kitti_png_scale() {
        let map = DepthMap { width: 2, height: 1, data: vec![0.0, 10.25] };
        let img = kitti_png(&map);
        assert_eq!(img.get_pixel(0, 0).0, [0]);
        assert_eq!(img.get_pixel(1, 0).0, [2624]);
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("d.png");
        write_depth(&p, &map).unwrap();
        let back = image::open(&p).unwrap().into_luma16();
        assert_eq!(back.get_pixel(1, 0).0, [2624]);
        assert!(write_depth(&d.path().join("d.tiff"), &map).unwrap_err().to_string().contains(".npy"));
    }
}
