//! The products through a system BLAS (`maxv1_model::blas`): the library opened at run time gives
//! flex's values, in every operand layout flex hands it and in a whole model, and under autodiff
//! the gradients of Burn's own matmul.
//!
//! Which library: `MAXV1_BLAS`, else Debian's OpenBLAS (`libopenblas.so.0`). Where it cannot be
//! opened the BLAS cases say so and pass, unless `MAXV1_TEST_BLAS=1` (as in CI, which installs
//! `libopenblas0-pthread`): then they fail. Once open, every qualifying product of this test
//! process goes through it, so the references are computed in f64 or on ndarray, never on flex.

use std::sync::{Mutex, MutexGuard};

use burn::tensor::{Device, Tensor, TensorData};
use maxv1_model::blas::{self, Blas};

// The planner's gradients compared parameter by parameter (this file uses the tolerant form).
#[allow(dead_code)]
mod support;

/// The library, and this test's turn with it: the tests count the products it computes in this
/// process (`Blas::products`), so they take turns.
fn library() -> Option<(&'static Blas, MutexGuard<'static, ()>)> {
    static TURN: Mutex<()> = Mutex::new(());
    let turn = TURN.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let name = std::env::var(blas::ENV).ok().filter(|n| !n.is_empty()).unwrap_or("libopenblas.so.0".into());
    let required = std::env::var("MAXV1_TEST_BLAS").is_ok_and(|v| v == "1");
    match blas::open(&name) {
        Ok(blas) => Some((blas, turn)),
        Err(e) if required => panic!("MAXV1_TEST_BLAS=1 but {e}"),
        Err(e) => {
            eprintln!("not tested: the system BLAS ({e}; set MAXV1_TEST_BLAS=1 where it is installed)");
            None
        }
    }
}

/// Values from a fixed recurrence, so every case has its own numbers of both signs.
fn values(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(12_345);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        })
        .collect()
}

fn tensor(rows: usize, cols: usize, seed: u32) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values(rows * cols, seed), [rows, cols]), &Device::flex())
}

fn read(t: Tensor<2>) -> (Vec<f32>, [usize; 2]) {
    let dims = t.dims();
    (t.into_data().try_to_vec().unwrap(), dims)
}

/// `x W + b` in f64 from the logical values of the operands.
fn reference(x: &Tensor<2>, w: &Tensor<2>, b: Option<&[f32]>) -> Vec<f32> {
    let ((x, [m, k]), (w, [_, n])) = (read(x.clone()), read(w.clone()));
    let mut out = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let dot: f64 = (0..k).map(|l| x[i * k + l] as f64 * w[l * n + j] as f64).sum();
            out[i * n + j] = (dot + b.map_or(0.0, |b| b[j] as f64)) as f32;
        }
    }
    out
}

fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst <= 1e-5 * scale, "{what}: max |diff| {worst:e} against scale {scale}");
}

#[test]
fn products_in_every_operand_layout_match_an_f64_reference() {
    let Some((blas, _turn)) = library() else { return };
    let bias = values(96, 9);
    let b = || Some(Tensor::<1>::from_data(TensorData::new(bias.clone(), [96]), &Device::flex()));
    let cases: Vec<(&str, Tensor<2>, Tensor<2>)> = vec![
        ("row-major operands", tensor(37, 64, 1), tensor(64, 96, 2)),
        // Blocks of 128 rows, the last one of 44.
        ("three row blocks", tensor(300, 64, 14), tensor(64, 96, 15)),
        // The tied head's layout: the weight is a transposed view of an [N, K] matrix.
        ("a transposed weight", tensor(37, 64, 3), tensor(96, 64, 4).transpose()),
        ("a transposed input", tensor(64, 37, 5).transpose(), tensor(64, 96, 6)),
        // Rows 5.. of a larger buffer: a start offset, rows `K` apart.
        ("an input at an offset", tensor(45, 64, 7).narrow(0, 5, 37), tensor(64, 96, 8)),
        // Columns 8..72 of 80: rows 80 apart, longer than they are.
        ("an input with a row stride", tensor(37, 80, 10).narrow(1, 8, 64), tensor(64, 96, 11)),
        // Neither direction contiguous: copied first.
        (
            "an input strided both ways",
            tensor(74, 128, 12).reshape([37, 2, 64, 2]).narrow(3, 0, 1).narrow(1, 1, 1).reshape([37, 64]),
            tensor(64, 96, 13),
        ),
    ];
    for (what, x, w) in cases {
        let want = reference(&x, &w, None);
        let rows = x.dims()[0];
        let (got, dims) = read(blas.matmul(x.clone(), w.clone(), None).unwrap());
        assert_eq!(dims, [rows, 96], "{what}");
        assert_close(&got, &want, what);
        let want = reference(&x, &w, Some(&bias));
        assert_close(&read(blas.matmul(x, w, b()).unwrap()).0, &want, &format!("{what}, with a bias"));
    }
}

#[test]
fn a_product_the_library_cannot_take_is_an_error_naming_it() {
    let Some((blas, _turn)) = library() else { return };
    let e = blas.matmul(tensor(4, 8, 1), tensor(9, 3, 2), None).unwrap_err().to_string();
    assert!(e.contains("[4, 8] x [9, 3]: the shapes do not chain"), "{e}");
    let bias = Tensor::<1>::from_data(TensorData::new(vec![0f32; 4], [4]), &Device::flex());
    let e = blas.matmul(tensor(4, 8, 1), tensor(8, 3, 2), Some(bias)).unwrap_err().to_string();
    assert!(e.contains("+ [4]: the shapes do not chain"), "{e}");
    let e =
        blas.matmul(tensor(4, 8, 1).cast(burn::tensor::DType::BF16), tensor(8, 3, 2), None).unwrap_err().to_string();
    assert!(e.contains("x is BF16 on") && e.contains("f32 on flex only"), "{e}");
    let ad = Device::flex().autodiff();
    let x = Tensor::<2>::from_data(TensorData::new(values(32, 1), [4, 8]), &ad);
    let e = blas.matmul(x, tensor(8, 3, 2), None).unwrap_err().to_string();
    assert!(e.contains("x is under autodiff and w is not"), "{e}");
    // Another library in the same process.
    let e = blas::open("libm.so.6").err().unwrap().to_string();
    assert!(e.contains("MAXV1_BLAS=libm.so.6: this process already uses"), "{e}");
}

#[test]
fn a_library_that_is_missing_is_named_in_the_error() {
    let e = blas::open("libmaxv1-no-such-blas.so").err().unwrap().to_string();
    assert!(e.starts_with("MAXV1_BLAS=libmaxv1-no-such-blas.so: "), "{e}");
    // Either it cannot be opened, or (once another test opened a BLAS) it is not the one in use.
    assert!(e.contains("cannot open it") || e.contains("already uses"), "{e}");
}

/// The tiny preset with its image budget raised to 576 patches, so that some of its products
/// (the vision qkv and merger, the decoder's MLP, the tied head) qualify for the BLAS and others
/// (the vision MLP, the decoder's projections) stay on flex: its logits against ndarray's, which
/// never takes the BLAS path.
#[cfg(feature = "ndarray")]
#[test]
fn a_whole_prefill_with_the_blas_matches_the_ndarray_backend() {
    use maxv1_model::backbone::Backbone;
    use maxv1_model::text::KvCache;
    let Some((blas, _turn)) = library() else { return };
    let dir = tempfile::tempdir().unwrap();
    maxv1_model::presets::write_tiny(dir.path(), 3).unwrap();
    let pre = dir.path().join("preprocessor_config.json");
    let config = std::fs::read_to_string(&pre).unwrap().replace("25088", "112896");
    std::fs::write(&pre, config).unwrap();
    let pixels: Vec<u8> = values(448 * 252 * 3, 21).iter().map(|v| ((v + 0.5) * 255.0) as u8).collect();
    let image = image::RgbImage::from_raw(448, 252, pixels).unwrap();
    let logits = |device: &Device| {
        let bb = Backbone::load(dir.path(), device).unwrap();
        let p = bb.prepare(&image, "You want turn left.").unwrap();
        assert_eq!(p.pixels.patches(), 576);
        let out = bb.prefill(&p, &mut KvCache::default(), device).unwrap();
        let logits: Vec<f32> = out.logits.into_data().convert::<f32>().try_to_vec().unwrap();
        logits
    };
    let before = blas.products();
    let flex = logits(&Device::flex());
    let through = blas.products() - before;
    assert!(through >= 4, "only {through} products went through the BLAS");
    let ndarray = logits(&maxv1_model::device::Backend::Ndarray.device(None).unwrap());
    assert_close(&flex, &ndarray, "logits, flex with the BLAS against ndarray");
}

/// A training gradient of the tiny planner on a 448x252 frame (576 patches): some of its
/// products (the patch embedding, the vision qkv and merger, the decoder's MLP) qualify for the
/// library and take it under autodiff, forward and backward; every parameter's gradient against
/// the ndarray backend's, which never takes that path. The two backends' own summation orders
/// put ~1.1e-3 (relative) between their gradients at this size, with or without the library, so
/// the bound is 5e-3; a gradient off by 1 % fails it.
#[cfg(feature = "ndarray")]
#[test]
fn a_training_gradient_with_the_blas_matches_the_ndarray_backend() {
    use burn::module::Module;
    use burn::optim::GradientsParams;
    use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor};
    let Some((blas, _turn)) = library() else { return };
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/tied");
    let proc = Processor::from_dir(&dir, Mode::Regression, false).unwrap();
    let pixels: Vec<u8> = values(448 * 252 * 3, 22).iter().map(|v| ((v + 0.5) * 255.0) as u8).collect();
    let image = image::RgbImage::from_raw(448, 252, pixels).unwrap();
    let sample = proc.encode(&image, "You want turn left. Output the trajectory.", Answer::Waypoints).unwrap();
    assert_eq!(sample.pixels.patches(), 576);
    let flex = Device::flex().autodiff();
    let model = MaxV1::load(&dir, &proc, 7, &flex).unwrap();
    let gradients = |model: &MaxV1, device: &Device| {
        let prev: Vec<f32> = values(2 * NUM_WAYPOINTS, 23).iter().map(|v| v * 8.0).collect();
        let prev = Tensor::from_data(TensorData::new(prev, [NUM_WAYPOINTS, 2]), device);
        let loss = support::weighted_sum(model.forward_waypoints(&sample, prev).unwrap());
        GradientsParams::from_grads(loss.backward(), model)
    };
    let before = blas.products();
    let through = gradients(&model, &flex);
    let products = blas.products() - before;
    assert!(products >= 12, "only {products} products went through the BLAS");
    let ndarray = maxv1_model::device::Backend::Ndarray.device(None).unwrap().autodiff();
    let on_ndarray = model.clone().fork(&ndarray);
    let trained = support::assert_gradients_within(&model, &through, &gradients(&on_ndarray, &ndarray), 5e-3);
    assert!(trained > 50, "{trained} parameters with a gradient");
}

/// The products are cut into blocks of rows over the threads; the values are the same on any
/// number of them.
#[test]
fn the_values_do_not_depend_on_the_thread_count() {
    let Some((blas, _turn)) = library() else { return };
    let (x, w) = (tensor(600, 96, 31), tensor(96, 80, 32));
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| read(blas.matmul(x.clone(), w.clone(), None).unwrap()).0)
    };
    let one = on(1);
    assert_eq!(one, on(2), "1 thread against 2");
    assert_eq!(one, on(3), "1 thread against 3");
}

/// `x W + b` under autodiff: the values and the gradients of the input, the weight and the bias
/// (of a loss weighing each output differently) against f64 references, each product through the
/// library, and a frozen weight gets no gradient and costs the backward one product, not two.
#[test]
fn a_product_under_autodiff_gives_burns_gradients() {
    let Some((blas, _turn)) = library() else { return };
    let ad = Device::flex().autodiff();
    let on_ad = |t: Tensor<2>| Tensor::<2>::from_data(t.into_data(), &ad);
    let (x0, w0, c0) = (tensor(300, 64, 41), tensor(64, 96, 42), tensor(300, 96, 43));
    let bias = values(96, 44);
    let (x, w) = (on_ad(x0.clone()).require_grad(), on_ad(w0.clone()).require_grad());
    let b = Tensor::<1>::from_data(TensorData::new(bias.clone(), [96]), &ad).require_grad();
    let before = blas.products();
    let out = blas.matmul(x.clone(), w.clone(), Some(b.clone())).unwrap();
    assert_close(&read(out.clone().inner()).0, &reference(&x0, &w0, Some(&bias)), "values");
    let grads = (out * on_ad(c0.clone())).sum().backward();
    assert_eq!(blas.products() - before, 3, "the forward product and both gradients' through the library");
    let grad = |t: &Tensor<2>| read(t.grad(&grads).expect("a gradient"));
    // d/dx = c W^T, d/dW = x^T c, d/db = the column sums of c.
    assert_close(&grad(&x).0, &reference(&c0, &w0.clone().transpose(), None), "the input's gradient");
    assert_close(&grad(&w).0, &reference(&x0.clone().transpose(), &c0, None), "the weight's gradient");
    let ones = Tensor::<2>::from_data(TensorData::new(vec![1f32; 300], [1, 300]), &Device::flex());
    let db = b.grad(&grads).expect("the bias's gradient").into_data().try_to_vec::<f32>().unwrap();
    assert_close(&db, &reference(&ones, &c0, None), "the bias's gradient");

    let (x, frozen) = (on_ad(x0.clone()).require_grad(), on_ad(w0.clone()));
    let before = blas.products();
    let grads = (blas.matmul(x.clone(), frozen.clone(), None).unwrap() * on_ad(c0.clone())).sum().backward();
    assert_eq!(blas.products() - before, 2, "a frozen weight: the forward and the input's gradient");
    assert!(frozen.grad(&grads).is_none());
    assert_close(&read(x.grad(&grads).unwrap()).0, &reference(&c0, &w0.transpose(), None), "the input's gradient");
}
