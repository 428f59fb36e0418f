//! JPEG frames decode to the bytes Pillow (libjpeg-turbo) gives, the reference transformers'
//! processors read images with. Fixtures from `tools/jpeg_reference.py`: 4:2:0 at an odd size,
//! 4:2:2, 4:4:4, progressive, restart markers, greyscale.

use maxv1_data::camera_image::read_rgb;
use std::path::{Path, PathBuf};

const CASES: [&str; 6] = ["yuv420_odd", "yuv422", "yuv444", "progressive_420", "restart_420", "grey"];

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg")
}

fn pillow(name: &str) -> image::RgbImage {
    image::open(dir().join(format!("{name}.rgb.png"))).unwrap().to_rgb8()
}

#[test]
fn every_layout_decodes_to_pillows_bytes() {
    for name in CASES {
        let got = read_rgb(&dir().join(format!("{name}.jpg"))).unwrap();
        let want = pillow(name);
        assert_eq!(got.dimensions(), want.dimensions(), "{name}");
        let off = got.as_raw().iter().zip(want.as_raw()).filter(|(a, b)| a != b).count();
        assert_eq!(off, 0, "{name}: {off} of {} values differ from Pillow's", want.as_raw().len());
    }
}

/// The fixtures tell decoders apart: the `image` crate's own JPEG decoder, which maxv1 used
/// before, misses Pillow's bytes on the chroma-subsampled ones.
#[test]
fn the_fixtures_catch_another_decoder() {
    let mut differ = Vec::new();
    for name in CASES {
        let other = image::open(dir().join(format!("{name}.jpg"))).unwrap().to_rgb8();
        if other != pillow(name) {
            differ.push(name);
        }
    }
    assert!(differ.contains(&"yuv420_odd") && differ.contains(&"yuv422"), "{differ:?}");
}

#[test]
fn a_missing_or_truncated_file_names_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let cut = tmp.path().join("cut.jpg");
    let bytes = std::fs::read(dir().join("yuv420_odd.jpg")).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    for path in [cut, tmp.path().join("missing.jpg")] {
        let err = read_rgb(&path).unwrap_err().to_string();
        assert!(err.contains(&path.display().to_string()), "{err}");
    }
}

/// Corrupted streams (bytes overwritten, cut short) come back as errors or images, never as a
/// panic: a cheap, seeded stand-in for the fuzz target `camera_image`.
#[test]
fn corrupted_jpegs_never_panic() {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut errors, mut decoded) = (0, 0);
    for name in CASES {
        let clean = std::fs::read(dir().join(format!("{name}.jpg"))).unwrap();
        for _ in 0..400 {
            let mut bytes = clean.clone();
            for _ in 0..1 + next() % 4 {
                let at = (next() as usize) % bytes.len();
                bytes[at] = next() as u8;
            }
            bytes.truncate(bytes.len() - (next() as usize) % 3);
            match maxv1_data::camera_image::decode_rgb(&bytes) {
                Ok(img) => decoded += usize::from(img.width() > 0),
                Err(_) => errors += 1,
            }
        }
    }
    assert!(errors > 0 && errors + decoded == 2400, "{errors} errors, {decoded} decoded");
}
