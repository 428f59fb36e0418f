//! Reading a camera frame into RGB, as the Python reference reads it.
//!
//! transformers' Qwen2.5-VL processor takes a PIL image, and Pillow decodes JPEG through
//! libjpeg-turbo (integer inverse DCT, "fancy" triangle upsampling of the chroma, its fixed-point
//! YCbCr conversion). The `image` crate's decoder (zune-jpeg) makes other choices: on a 1600x900
//! picture it gives 1.4-1.6 % of the values another byte at 4:2:0, by up to 4, and on an 812x448
//! 4:4:4 frame 0.24 %, which moved the 3B model's logits by 7.6e-4 of the largest, against
//! 1.8e-6 for the same frame as PNG. So JPEG goes through libjpeg-turbo-rs, a port of
//! libjpeg-turbo's decoder checked byte for byte against the C library, with libjpeg-turbo's
//! defaults (`JDCT_ISLOW`, fancy upsampling), which Pillow keeps; every other format (PNG:
//! lossless, so nothing to match) through the `image` crate.
//!
//! A truncated file is an error, as in Pillow (unless `LOAD_TRUNCATED_IMAGES` is set), and so is
//! a corrupt one, warnings included, where Pillow decodes some past the damage (15 of 30 copies of
//! a test picture with 3 bytes overwritten) into a damaged picture no model should be trained or
//! scored on. EXIF orientation is not applied, as `PIL.Image.open` does not apply it.

use crate::error::{DataError, Result};
use image::RgbImage;
use libjpeg_turbo_rs::{DecodeLimits, Decoder, PixelFormat};
use std::path::Path;

/// The largest decoded frame accepted: 512 MiB of RGB (the `image` crate's default allocation
/// limit), ~179 M pixels; a nuScenes frame is 1.44 M.
pub const MAX_RGB_BYTES: u64 = 512 << 20;

/// The largest file read, far above any camera frame (the 1600x900 JPEGs made here: 61-167 KB).
pub const MAX_FILE_BYTES: u64 = 256 << 20;

/// The frame at `path` as 8-bit RGB (greyscale replicated), JPEG decoded as libjpeg-turbo does.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    use std::io::Read;
    let bad = |message: String| DataError::BadImage { path: path.to_path_buf(), message };
    // One open and a bounded read: a file that grows while it is read cannot pass the bound.
    let mut bytes = Vec::new();
    let file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
    file.take(MAX_FILE_BYTES + 1).read_to_end(&mut bytes).map_err(|e| bad(e.to_string()))?;
    if bytes.len() as u64 > MAX_FILE_BYTES {
        return Err(bad(format!("above the {MAX_FILE_BYTES}-byte bound for a camera frame")));
    }
    decode_rgb(&bytes).map_err(bad)
}

/// [`read_rgb`] of bytes already in memory; the error is the decoder's message.
pub fn decode_rgb(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    if is_jpeg(bytes) {
        return decode_jpeg(bytes);
    }
    let mut reader =
        image::ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().map_err(|e| e.to_string())?;
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(MAX_RGB_BYTES);
    reader.limits(limits);
    Ok(reader.decode().map_err(|e| e.to_string())?.to_rgb8())
}

/// A JPEG stream starts with the SOI marker.
fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8])
}

fn decode_jpeg(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    let limits =
        DecodeLimits { max_pixels: MAX_RGB_BYTES / 3, max_memory: Some(2 * MAX_RGB_BYTES), ..DecodeLimits::default() };
    let mut decoder = Decoder::new_with_limits(bytes, limits).map_err(|e| format!("JPEG header: {e}"))?;
    decoder.set_output_format(PixelFormat::Rgb);
    decoder.set_stop_on_warning(true);
    let img = decoder.decode_image().map_err(|e| format!("JPEG data: {e}"))?;
    let (w, h) = (img.width, img.height);
    let size = |d: usize| u32::try_from(d).map_err(|_| format!("JPEG of {w}x{h}: a side above {}", u32::MAX));
    RgbImage::from_raw(size(w)?, size(h)?, img.data)
        .ok_or_else(|| format!("JPEG of {w}x{h}: the decoder returned another number of RGB bytes"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4:2:0 JPEG of an odd size, from the `image` crate's encoder.
    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 11) as u8, ((x + y) * 5) as u8]));
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&img).unwrap();
        out
    }

    #[test]
    fn a_jpeg_decodes_to_its_size_and_near_its_colours() {
        let img = decode_rgb(&jpeg(37, 23)).unwrap();
        assert_eq!(img.dimensions(), (37, 23));
        let p = img.get_pixel(20, 10).0;
        let want = [140i32, 110, 150];
        assert!(p.iter().zip(want).all(|(&a, b)| (a as i32 - b).abs() <= 12), "{p:?}");
    }

    #[test]
    fn a_truncated_jpeg_is_an_error_not_grey() {
        let bytes = jpeg(64, 48);
        let err = decode_rgb(&bytes[..bytes.len() / 2]).unwrap_err();
        assert!(err.starts_with("JPEG"), "{err}");
    }

    #[test]
    fn a_frame_above_the_bound_is_refused_before_decoding() {
        // A valid stream whose frame header says 60000 x 60000: 10.8 GB of RGB.
        let mut bytes = jpeg(16, 16);
        let sof = bytes.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        bytes[sof + 5..sof + 9].copy_from_slice(&[0xEA, 0x60, 0xEA, 0x60]);
        let err = decode_rgb(&bytes).unwrap_err();
        assert!(err.contains("3600000000") && err.contains(&(MAX_RGB_BYTES / 3).to_string()), "{err}");
    }

    #[test]
    fn png_goes_through_the_image_crate_unchanged() {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8, y as u8, 200]));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert_eq!(decode_rgb(&png).unwrap(), img);
        assert!(decode_rgb(b"not an image").is_err());
    }
}
