//! The optional backends against flex, on the tiny parity checkpoint with a waypoint head: cached
//! waypoint decoding (vision tower, decoder, KV cache, head), and the gradient of the
//! teacher-forced pass with respect to the previous waypoints (back through the whole decoder), on
//! every backend under test (`Backend::under_test`: wgpu and cuda where `MAXV1_TEST_GPU=1`, as in
//! CI). Exists only in a build with another backend.
#![cfg(any(feature = "ndarray", feature = "wgpu", feature = "cuda"))]

use std::path::{Path, PathBuf};
use std::process::Command;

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

/// Set for the child process of [`a_wgpu_runtime_a_tensor_already_opened_is_accepted`].
const OPENED_CHILD: &str = "MAXV1_WGPU_OPENED_CHILD";

/// A tensor made on the default wgpu device before `Backend::device` was asked for it opens and
/// registers Burn's runtime; `Backend::device` must then hand out that device, not report the
/// refused second registration as a missing driver. In its own process: the runtime and
/// `Backend::device`'s record of what it opened are per process, and the other tests open them.
#[test]
fn a_wgpu_runtime_a_tensor_already_opened_is_accepted() {
    if !Backend::under_test().contains(&Backend::Wgpu) {
        return;
    }
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "wgpu_opened_child", "--include-ignored", "--nocapture", "--test-threads", "1"])
        .env(OPENED_CHILD, "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "child failed: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("OPENED SUM 6"), "the child did not compute on the device: {stdout}");
}

#[test]
#[ignore = "the child process of a_wgpu_runtime_a_tensor_already_opened_is_accepted"]
fn wgpu_opened_child() {
    #[cfg(feature = "wgpu")]
    if std::env::var_os(OPENED_CHILD).is_some() {
        use burn::tensor::DeviceKind;
        use burn::tensor::wgpu::WgpuInitError;
        let early = Tensor::<1>::from_data([1.0f32, 2.0], &Device::wgpu(DeviceKind::DefaultDevice));
        let again = Device::wgpu_options().device_kind(DeviceKind::DefaultDevice).init();
        assert!(
            matches!(again, Err(WgpuInitError::Registration { .. })),
            "the premise: a second initialisation of an opened runtime is refused as a registration"
        );
        let device = Backend::Wgpu.device(None).expect("the already opened runtime's device");
        let sum = early.to_device(&device).mul_scalar(2.0).sum().into_scalar::<f32>();
        println!("OPENED SUM {sum}");
    }
}
