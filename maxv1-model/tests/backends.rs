//! The optional backends against flex, on the tiny parity checkpoint with a waypoint head: cached
//! waypoint decoding (vision tower, decoder, KV cache, head), and the gradient of the
//! teacher-forced pass with respect to the previous waypoints (back through the whole decoder), on
//! every backend under test (`Backend::under_test`: wgpu and cuda where `MAXV1_TEST_GPU=1`, as in
//! CI). Exists only in a build with another backend.
#![cfg(any(feature = "ndarray", feature = "wgpu", feature = "cuda"))]

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use maxv1_model::device::Backend;
use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor};

fn tied() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/tied")
}

fn rel_diff(a: &[f32], b: &[f32]) -> f32 {
    let scale = a.iter().chain(b).fold(1e-12f32, |m, v| m.max(v.abs()));
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// Decoded waypoints, and d(sum of squared teacher-forced outputs)/d(previous waypoints).
fn run(device: &Device) -> (Vec<f32>, Vec<f32>) {
    let image =
        image::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/image.png")).unwrap().to_rgb8();
    let proc = Processor::from_dir(&tied(), Mode::Regression, false).unwrap();
    let s = proc.encode(&image, "You want turn left. Output the trajectory.", Answer::Waypoints).unwrap();
    let model = MaxV1::load(&tied(), &proc, 11, device).unwrap();
    let decoded: Vec<f32> = model.decode_waypoints(&s).unwrap().iter().flatten().copied().collect();

    let ad = device.clone().autodiff();
    let model = MaxV1::load(&tied(), &proc, 11, &ad).unwrap();
    let prev: Vec<f32> = (0..NUM_WAYPOINTS * 2).map(|i| i as f32 * 0.3 - 1.0).collect();
    let prev = Tensor::<2>::from_data(TensorData::new(prev, [NUM_WAYPOINTS, 2]), &ad).require_grad();
    let out = model.forward_waypoints(&s, prev.clone()).unwrap();
    let grads = out.powi_scalar(2).sum().backward();
    let g: Vec<f32> =
        prev.grad(&grads).expect("a gradient for the previous waypoints").into_data().try_to_vec().unwrap();
    (decoded, g)
}

#[test]
fn every_backend_decodes_and_differentiates_like_flex() {
    let (want_w, want_g) = run(&Device::flex());
    assert!(want_g.iter().any(|v| v.abs() > 1e-6), "the reference gradient is not trivially zero");
    for backend in Backend::under_test().into_iter().filter(|b| *b != Backend::Flex) {
        let (w, g) = run(&backend.device(None).unwrap());
        let (dw, dg) = (rel_diff(&w, &want_w), rel_diff(&g, &want_g));
        eprintln!("{backend}: waypoints {dw:.2e}, gradient {dg:.2e} (relative to flex)");
        assert!(dw <= 1e-4, "{backend}: waypoints differ from flex by {dw}");
        assert!(dg <= 1e-3, "{backend}: gradient differs from flex by {dg}");
    }
}
