//! The decoder's last layer computes only the rows a pass reads (`TextModel::hidden_last`,
//! `fill_cache`, their packed forms, and `TextModel::layer` with `last`): at those rows the
//! same final states as the whole pass, the same cache for the tokens after, the same gradients
//! of every parameter and of the input; and a request for rows a pass does not have is refused.

use std::path::{Path, PathBuf};

use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use maxv1_model::ModelError;
use maxv1_model::planner::{MaxV1, Mode, Processor};
use maxv1_model::text::{KvCache, PackedKvCache, TextModel};

mod support;
use support::{assert_same_gradients, weighted_sum};

fn model(device: &Device) -> MaxV1 {
    let dir: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/tied");
    let proc = Processor::from_dir(&dir, Mode::Regression, false).unwrap();
    MaxV1::load(&dir, &proc, 7, device).unwrap()
}

/// Decoder input `[rows, D]`, distinct per row and seed.
fn input(rows: usize, d: usize, seed: usize, device: &Device) -> Tensor<2> {
    let v: Vec<f32> = (0..rows * d).map(|i| ((i * 31 + seed * 17) as f32 * 0.173).sin()).collect();
    Tensor::from_data(TensorData::new(v, [rows, d]), device)
}

/// Text positions `from..from + n` (the three M-RoPE axes equal).
fn positions(from: usize, n: usize) -> Vec<[i64; 3]> {
    (from..from + n).map(|p| [p as i64; 3]).collect()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Largest difference relative to the largest magnitude.
fn rel_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = a.iter().chain(b).fold(1.0f32, |m, v| m.max(v.abs()));
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

fn lm(model: &MaxV1) -> &TextModel {
    model.vlm.language_model()
}

/// `check(device, decoder, hidden size)` on the tiny model, with and without autodiff.
fn on_both_devices(check: impl Fn(&Device, &TextModel, usize)) {
    for device in [Device::flex(), Device::flex().autodiff()] {
        let m = model(&device);
        let lm = lm(&m);
        check(&device, lm, lm.embedding().dims()[1]);
    }
}

#[test]
fn the_last_rows_and_the_cache_are_the_whole_passs() {
    on_both_devices(|device, lm, d| {
        let (x, next) = (input(12, d, 1, device), input(4, d, 2, device));
        let mut whole = KvCache::default();
        let full = values(lm.hidden(x.clone(), &positions(0, 12), &mut whole).narrow(0, 9, 3));
        let mut part = KvCache::default();
        let last = values(lm.hidden_last(x.clone(), &positions(0, 12), &mut part, 3).unwrap());
        assert!(rel_diff(&full, &last) <= 1e-6, "{device:?}: {full:?} vs {last:?}");
        // A cache filled without the top layer's output, then four tokens after it.
        let mut filled = KvCache::default();
        lm.fill_cache(x.clone(), &positions(0, 12), &mut filled);
        assert_eq!(filled.len, 12);
        let after_whole = lm.hidden(next.clone(), &positions(12, 4), &mut whole.clone());
        let after_filled = lm.hidden(next.clone(), &positions(12, 4), &mut filled.clone());
        assert_eq!(values(after_whole.clone()), values(after_filled), "{device:?}: the cache differs");
        // The last of four tokens over the cache, and one token (a decode step) over it.
        let one = values(lm.hidden_last(next.clone(), &positions(12, 4), &mut filled.clone(), 1).unwrap());
        assert!(rel_diff(&values(after_whole.narrow(0, 3, 1)), &one) <= 1e-6, "{device:?}");
        let step = next.clone().narrow(0, 0, 1);
        let want = values(lm.hidden(step.clone(), &positions(12, 1), &mut whole.clone()));
        let got = values(lm.hidden_last(step, &positions(12, 1), &mut filled.clone(), 1).unwrap());
        assert!(rel_diff(&want, &got) <= 1e-6, "{device:?}");
    });
}

#[test]
fn packed_sequences_give_each_its_last_rows_and_cache() {
    on_both_devices(|device, lm, d| {
        let new = [5, 7, 4];
        let x = input(16, d, 3, device);
        let pos: Vec<[i64; 3]> = new.iter().flat_map(|&n| positions(0, n)).collect();
        let mut whole = PackedKvCache::default();
        let full = lm.hidden_packed(x.clone(), &pos, &new, &mut whole).unwrap();
        // Rows 3, 4 of the first, none of the second, all four of the third.
        let want: Vec<f32> =
            [(3, 2), (12, 4)].iter().flat_map(|&(r, n)| values(full.clone().narrow(0, r, n))).collect();
        let got = lm.hidden_packed_last(x.clone(), &pos, &new, &[2, 0, 4], &mut PackedKvCache::default()).unwrap();
        assert!(rel_diff(&want, &values(got)) <= 1e-6, "{device:?}");
        let mut filled = PackedKvCache::default();
        lm.fill_cache_packed(x, &pos, &new, &mut filled).unwrap();
        assert_eq!(filled.seq_lens(), new);
        let (more, after) = ([1, 2, 1], input(4, d, 4, device));
        let pos_after: Vec<[i64; 3]> = new.iter().zip(more).flat_map(|(&p, n)| positions(p, n)).collect();
        let a = lm.hidden_packed(after.clone(), &pos_after, &more, &mut whole.clone()).unwrap();
        let b = lm.hidden_packed(after, &pos_after, &more, &mut filled.clone()).unwrap();
        assert_eq!(values(a), values(b), "{device:?}: the packed cache differs");
    });
}

#[test]
fn the_last_rows_have_the_whole_passs_gradients() {
    let device = Device::flex().autodiff();
    let m = model(&device);
    let lm = lm(&m);
    let d = lm.embedding().dims()[1];
    let x = input(12, d, 5, &device).require_grad();
    let full = lm.hidden(x.clone(), &positions(0, 12), &mut KvCache::default()).narrow(0, 8, 4);
    let mut grads = weighted_sum(full).backward();
    let gx_full = values(x.grad_remove(&mut grads).unwrap());
    let whole = GradientsParams::from_grads(grads, &m);
    let last = lm.hidden_last(x.clone(), &positions(0, 12), &mut KvCache::default(), 4).unwrap();
    let mut grads = weighted_sum(last).backward();
    let gx_last = values(x.grad_remove(&mut grads).unwrap());
    let pruned = GradientsParams::from_grads(grads, &m);
    assert!(rel_diff(&gx_full, &gx_last) <= 1e-5);
    // Every decoder parameter but the embedding (the input is given), none of the head's.
    let decoder = burn::module::list_param_ids(lm).len() - 1;
    assert_eq!(assert_same_gradients(&m, &whole, &pruned), decoder);
    // The same through one layer, as layer checkpointing recomputes the top one.
    let rope = lm.rope(&positions(0, 12), &device);
    let top = lm.num_layers() - 1;
    let a = values(lm.layer(top, x.clone(), &rope, None).unwrap().narrow(0, 10, 2));
    let b = values(lm.layer(top, x, &rope, Some(2)).unwrap());
    assert!(rel_diff(&a, &b) <= 1e-6);
}

#[test]
fn rows_a_pass_does_not_have_are_refused() {
    let device = Device::flex();
    let m = model(&device);
    let lm = lm(&m);
    let d = lm.embedding().dims()[1];
    let x = input(3, d, 6, &device);
    let pack = |err: ModelError| match err {
        ModelError::Pack(m) => m,
        other => panic!("not a pack error: {other}"),
    };
    let m = pack(lm.hidden_last(x.clone(), &positions(0, 3), &mut KvCache::default(), 4).unwrap_err());
    assert!(m.contains("the last 4 of 3 rows"), "{m}");
    assert!(lm.hidden_last(x.clone(), &positions(0, 3), &mut KvCache::default(), 0).is_err());
    let m = pack(
        lm.hidden_packed_last(x.clone(), &positions(0, 3), &[1, 2], &[2, 1], &mut PackedKvCache::default())
            .unwrap_err(),
    );
    assert!(m.contains("the last [2, 1] rows of sequences of [1, 2]"), "{m}");
    assert!(
        lm.hidden_packed_last(x.clone(), &positions(0, 3), &[1, 2], &[0, 0], &mut PackedKvCache::default()).is_err()
    );
    let rope = lm.rope(&positions(0, 3), &device);
    let m = pack(lm.layer(1, x.clone(), &rope, Some(4)).unwrap_err());
    assert!(m.contains("the last 4 of 3 rows of layer 1"), "{m}");
    assert!(lm.layer(1, x.clone(), &rope, Some(0)).is_err());
    let layers = lm.num_layers();
    let m = pack(lm.layer(layers, x, &rope, None).unwrap_err());
    assert!(m.contains(&format!("layer {layers} of a decoder of {layers} layers")), "{m}");
}
