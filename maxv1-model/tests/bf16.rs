//! bf16 loading and inference (`--precision bf16`) on flex, the latter against transformers' f32
//! reference. A test binary of its own: Burn fixes a device's float type for the whole process at
//! its first tensor.

use std::path::{Path, PathBuf};

use burn::tensor::DType;
use maxv1_model::backbone::Backbone;
use maxv1_model::config::QwenVlConfig;
use maxv1_model::device::{Backend, Placement, Precision};
use maxv1_model::export::f32_to_bf16;
use maxv1_model::planner::{Answer, MaxV1, Mode, Processor};
use maxv1_model::qwen_vl::QwenVl;
use maxv1_model::text::KvCache;
use maxv1_model::weights::Weights;
use safetensors::SafeTensors;

fn tied() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/tied")
}

#[test]
fn bf16_runs_in_bf16_and_tracks_the_f32_reference() {
    let device = Placement { backend: Backend::Flex, index: None, precision: Precision::Bf16 }.device().unwrap();
    // Asking the same device for f32 afterwards is refused, not silently ignored.
    let f32_again = Placement { backend: Backend::Flex, index: None, precision: Precision::F32 }.device();
    assert!(f32_again.unwrap_err().to_string().contains("cannot switch to f32"));

    let image = image::open(tied().join("../image.png")).unwrap().to_rgb8();
    let bb = Backbone::load(&tied(), &device).unwrap();
    let p = bb.prepare(&image, "You want follow the road. Every 0.5s").unwrap();
    let out = bb.prefill(&p, &mut KvCache::default(), &device).unwrap();
    assert_eq!(out.logits.dtype(), DType::BF16, "the forward pass computes in bf16");
    let got: Vec<f32> = out.logits.into_data().convert::<f32>().try_to_vec().unwrap();

    let bytes = std::fs::read(tied().join("reference.safetensors")).unwrap();
    let r = SafeTensors::deserialize(&bytes).unwrap();
    let want: Vec<f32> = bytemuck::pod_collect_to_vec(r.tensor("logits").unwrap().data());
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let diff = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs())) / scale;
    eprintln!("bf16 logits vs transformers f32: max |diff| {diff:.2e} of max |logit| {scale:.2}");
    // bf16 keeps 8 bits of mantissa: errors of a few 1e-3 per op, far above f32's 1e-6.
    assert!(diff < 5e-2, "bf16 logits too far from the f32 reference: {diff}");
    assert!(diff > 1e-4, "no bf16 rounding visible ({diff}): the precision was not applied");

    // Waypoint decoding in bf16 gives finite waypoints.
    let proc = Processor::from_dir(&tied(), Mode::Regression, false).unwrap();
    let model = MaxV1::load(&tied(), &proc, 3, &device).unwrap();
    let s = proc.encode(&image, "You want turn left. Output the trajectory.", Answer::None).unwrap();
    let w = model.decode_waypoints(&s).unwrap();
    assert!(w.iter().flatten().all(|v| v.is_finite()));
}

/// Every parameter of `dir`'s checkpoint loaded onto the bf16 `device`: kept in bf16, and (read
/// back through the export, linear weights transposed back to `[out, in]`) the stored value as
/// `round` maps it.
fn loads_in_bf16(dir: &Path, device: &burn::tensor::Device, round: impl Fn(f32) -> f32) {
    let cfg = QwenVlConfig::from_file(&dir.join("config.json")).unwrap();
    let vlm = QwenVl::load(&mut Weights::open(dir).unwrap(), dir, &cfg.vision, &cfg.text, device).unwrap();
    assert_eq!(vlm.model.language_model.embedding().dtype(), DType::BF16, "{}", dir.display());
    let mut stored = Weights::open(dir).unwrap();
    for t in vlm.export() {
        let (shape, values) = stored.take_values(&t.key).unwrap();
        assert_eq!(shape, t.shape, "{}", t.key);
        let want: Vec<u32> = values.into_iter().map(|v| round(v).to_bits()).collect();
        let got: Vec<u32> = t.data.iter().map(|v| v.to_bits()).collect();
        assert!(
            got == want,
            "{}: {} of {} values differ",
            t.key,
            got.iter().zip(&want).filter(|(a, b)| a != b).count(),
            got.len()
        );
    }
}

#[test]
fn loading_keeps_bf16_values_as_stored_and_rounds_f32_ones_to_nearest_even() {
    let device = Placement { backend: Backend::Flex, index: None, precision: Precision::Bf16 }.device().unwrap();
    // A bf16 checkpoint: its bits, untouched.
    loads_in_bf16(&tied(), &device, |v| v);
    // An f32 one: each value rounded to the nearest bf16, ties to even (truncating the low half
    // would differ on about half of these random values).
    let d = tempfile::tempdir().unwrap();
    maxv1_model::presets::write_tiny(d.path(), 5).unwrap();
    loads_in_bf16(d.path(), &device, |v| f32::from_bits((f32_to_bf16(v) as u32) << 16));
}
