//! Any byte string given as a camera frame decodes or is refused with an error, never a panic,
//! and a decoded frame holds exactly width x height RGB values.
#![no_main]

use libfuzzer_sys::fuzz_target;
use maxv1_data::camera_image::decode_rgb;

fuzz_target!(|data: &[u8]| {
    if let Ok(img) = decode_rgb(data) {
        assert_eq!(img.as_raw().len(), img.width() as usize * img.height() as usize * 3);
    }
});
