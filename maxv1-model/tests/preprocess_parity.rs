//! The image processor against transformers' `Qwen2VLImageProcessorPil` and Pillow
//! (`tools/qwen_preprocess.py`, committed fixtures).

use std::path::{Path, PathBuf};

use maxv1_model::preprocess::{ImageProcessorConfig, preprocess, resize_bicubic};
use serde_json::Value;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/preprocess")
}

#[test]
fn pillow_bicubic_is_bit_exact_and_pixel_values_match() {
    let cases: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(dir().join("cases.json")).unwrap()).unwrap();
    assert_eq!(cases.len(), 6);
    for c in &cases {
        let name = c["name"].as_str().unwrap();
        let img = image::open(dir().join(format!("{name}.png"))).unwrap().to_rgb8();
        let [rh, rw] = [c["resized"][0].as_u64().unwrap() as u32, c["resized"][1].as_u64().unwrap() as u32];
        // Pillow's resize, pixel for pixel.
        let want = image::open(dir().join(format!("{name}.resized.png"))).unwrap().to_rgb8();
        let got = resize_bicubic(&img, rw, rh);
        let diff = got.as_raw().iter().zip(want.as_raw()).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{name}: {diff} bytes differ from Pillow");

        let cfg = ImageProcessorConfig {
            min_pixels: c["min_pixels"].as_u64().unwrap(),
            max_pixels: c["max_pixels"].as_u64().unwrap(),
            ..ImageProcessorConfig::default()
        };
        let pv = preprocess(&img, &cfg).unwrap();
        let grid: Vec<u32> = c["grid_thw"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        assert_eq!(pv.grid_thw.to_vec(), grid, "{name}");
        let bytes = std::fs::read(dir().join(format!("{name}.pixel_values.f32"))).unwrap();
        let reference: &[f32] = bytemuck::cast_slice(&bytes);
        assert_eq!(pv.data.len(), reference.len(), "{name}");
        assert_eq!(pv.patches(), c["rows"].as_u64().unwrap() as usize);
        let worst = pv.data.iter().zip(reference).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-6, "{name}: max |difference| {worst}");
    }
}
