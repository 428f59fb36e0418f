//! Scaled dot-product attention that builds only the scores it needs, a bounded block at a time.
//!
//! transformers never forms the dense `[heads, N, N]` matrix either: the vision tower attends
//! within `cu_window_seqlens` windows (8 x 8 merged tokens, smaller at the image's right and
//! bottom edges) and `cu_seqlens` images (`modeling_qwen2_5_vl.py` @ 5.27.1,
//! `Qwen2_5_VLVisionAttention` with flash-attention's varlen kernels or one SDPA call per
//! segment), and the decoder's causal prefill is one SDPA call. Here:
//!
//! - [`segment_attention`]: each query attends the keys of its own segment. Segments of equal
//!   length are batched into one `[S, heads, L, L]` product, so ragged edge windows need no
//!   padding and no mask; the scores held are `sum_s L_s^2` per head instead of `N^2`.
//! - [`causal_attention`]: query `i` of `l` new tokens attends keys `0..=past + i`.
//!
//! Under autodiff both take queries in chunks so that no block of scores has more than
//! [`SCORE_BUDGET`] elements: two products and between them the scaled, causally masked softmax
//! (one kernel and one node of the graph on flex, `fused::masked_softmax`; Burn's operations
//! elsewhere), so autodiff differentiates them as it does the dense computation (the values are
//! the same up to float summation order: the keys a mask would have removed contribute exact
//! zeros there). Without autodiff (inference, and the
//! forward passes of scheduled sampling and layer checkpointing) on flex, wgpu and cuda they go
//! through Burn's fused `attention` op instead, which never holds more than a tile of scores:
//! flex's kernel (online softmax over tiles of 64 keys) is 2.3x faster than the blocks on a
//! full-attention vision block at 1596x896 (`benches/attention.rs`). Burn differentiates that op
//! through the dense scores, which is why training keeps the blocks; ndarray's op is the dense
//! computation, so ndarray keeps them too.

use std::collections::BTreeMap;

use burn::tensor::activation::softmax;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Tensor};

use crate::fused::{Keys, gather, masked_softmax, narrow};
use crate::product::batched;

/// The most score elements (over all heads) one block holds: 2^24, 64 MiB in f32.
pub const SCORE_BUDGET: usize = 1 << 24;

/// Queries per block when each query has `keys` keys over `heads` heads (at least 1).
fn query_chunk(heads: usize, keys: usize) -> usize {
    (SCORE_BUDGET / (heads * keys).max(1)).max(1)
}

/// softmax(q k^T * scale) v over the keys each query sees, for `[B, heads, Lq, hd]` queries and
/// `[B, heads, Lk, hd]` keys and values (the softmax as one kernel where it can be:
/// `fused::masked_softmax`).
fn sdpa(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, scale: f64, keys: Keys) -> Tensor<4> {
    if keys == Keys::All && fused(&q.device()) {
        let head_dim = q.dims()[3];
        return attention(q, k, v, None, None, options(scale, false, head_dim));
    }
    batched(masked_softmax(batched(q, k.swap_dims(2, 3)), scale, keys), v)
}

/// Whether `device` runs attention through Burn's fused op: without autodiff, on a backend whose
/// op is a tiled kernel (flex, wgpu, cuda; not ndarray, whose op forms the dense scores).
fn fused(device: &Device) -> bool {
    !device.is_autodiff() && !crate::device::is_ndarray(device)
}

/// The fused op's options for queries of `head_dim` values. The scale is left to its default
/// where it is `head_dim^-0.5` (always, for Qwen2.5-VL), since CubeCL's flash kernel gives way
/// to the dense computation for any custom scale.
fn options(scale: f64, is_causal: bool, head_dim: usize) -> AttentionModuleOptions {
    let default = (scale * (head_dim as f64).sqrt() - 1.0).abs() < 1e-12;
    AttentionModuleOptions { scale: (!default).then_some(scale), softcap: None, is_causal }
}

/// Attention within segments: query `i` in `cu[s]..cu[s + 1]` attends keys of that segment only.
///
/// # Shapes
/// - `q`, `k`, `v`: `[heads, N, hd]`
/// - `cu`: segment boundaries, `0 = cu[0] <= cu[1] <= ... = N`
/// - returns `[heads, N, hd]`
pub fn segment_attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, cu: &[usize], scale: f64) -> Tensor<3> {
    let [q, k, v] = [q, k, v].map(|t| t.swap_dims(0, 1));
    segments(q, k, v, cu, scale, false).swap_dims(0, 1)
}

/// Causal attention within segments, token-major: query `i` of segment `s` attends keys
/// `cu[s]..=i` (packed sequences without a cache, as a training step's prompts).
///
/// # Shapes
/// - `q`, `k`, `v`: `[N, heads, hd]`; `cu` as for [`segment_attention`]
/// - returns `[N, heads, hd]`
pub fn causal_segment_attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, cu: &[usize], scale: f64) -> Tensor<3> {
    segments(q, k, v, cu, scale, true)
}

/// [`segment_attention`] on token-major `[N, heads, hd]` operands (the vision tower's and the
/// decoder's own layout, so views), causal within each segment or not. The segments of each
/// length are put one after the other, so each batch of them is a run of whole rows.
fn segments(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, cu: &[usize], scale: f64, causal: bool) -> Tensor<3> {
    let [n, h, d] = q.dims();
    let mut by_len: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for w in cu.windows(2).filter(|w| w[1] > w[0]) {
        by_len.entry(w[1] - w[0]).or_default().push(w[0]);
    }
    let order: Vec<usize> =
        by_len.iter().flat_map(|(&len, starts)| starts.iter().flat_map(move |&s| s..s + len)).collect();
    let in_order = order.len() == n && order.iter().enumerate().all(|(i, &o)| i == o);
    let [q, k, v] = [q, k, v].map(|t| if in_order { t } else { gather(t, 0, &order) });
    let keys = if causal { Keys::Causal(0) } else { Keys::All };
    let mut outs = Vec::new();
    let mut at = 0;
    for (len, starts) in by_len {
        // Segments per batch within the budget; a segment over it alone goes by query chunks.
        let per_batch = SCORE_BUDGET / (h * len * len).max(1);
        if per_batch == 0 {
            for _ in starts {
                let [qs, ks, vs] = [&q, &k, &v].map(|t| narrow(t.clone(), 0, at, len).swap_dims(0, 1));
                outs.push(chunked(qs, ks, vs, scale, causal.then_some(0)).swap_dims(0, 1));
                at += len;
            }
            continue;
        }
        for batch in starts.chunks(per_batch) {
            let m = batch.len() * len;
            let group = |t: &Tensor<3>| narrow(t.clone(), 0, at, m).reshape([batch.len(), len, h, d]).swap_dims(1, 2);
            let o = sdpa(group(&q), group(&k), group(&v), scale, keys);
            outs.push(o.swap_dims(1, 2).reshape([m, h, d]));
            at += m;
        }
    }
    let out = if outs.len() == 1 { outs.pop().expect("one batch") } else { Tensor::cat(outs, 0) };
    if in_order {
        return out;
    }
    // out[order[i]] = cat[i]
    let mut inverse = vec![0; n];
    for (i, &o) in order.iter().enumerate() {
        inverse[o] = i;
    }
    gather(out, 0, &inverse)
}

/// Causal attention of `l` new queries over `past + l` keys (the KV cache, then the new
/// tokens): query `i` attends keys `0..=past + i`.
///
/// # Shapes
/// - `q`: `[heads, l, hd]`; `k`, `v`: `[heads, past + l, hd]`
/// - returns `[heads, l, hd]`
pub fn causal_attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, past: usize, scale: f64) -> Tensor<3> {
    chunked(q, k, v, scale, Some(past))
}

/// One new token's attention under grouped-query attention: each query head attends every key
/// of its key/value head (head `j` uses kv head `j / (heads / kv_heads)`). The query heads of a
/// group are the rows of one product, so the keys and values are read as cached instead of
/// repeated `heads / kv_heads` times per step.
///
/// # Shapes
/// - `q`: `[heads, 1, hd]`; `k`, `v`: `[kv_heads, keys, hd]`
/// - returns `[heads, hd]`, the heads in order
pub fn decode_attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, scale: f64) -> Tensor<2> {
    let [heads, _, d] = q.dims();
    let kv_heads = k.dims()[0];
    let q = q.reshape([kv_heads, heads / kv_heads, d]);
    softmax(q.matmul(k.swap_dims(1, 2)).mul_scalar(scale), 2).matmul(v).reshape([heads, d])
}

/// Queries in blocks of [`query_chunk`]; with `causal = Some(past)`, block `c0..c0 + c` sees the
/// first `past + c0 + c` keys, under a causal mask.
fn chunked(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, scale: f64, causal: Option<usize>) -> Tensor<3> {
    let [h, l, d] = q.dims();
    let total = k.dims()[1];
    let device = q.device();
    if fused(&device) {
        // Burn's causal mask is aligned bottom-right: query `i` sees keys `0..=total - l + i`.
        let [q, k, v] = [q, k, v].map(|t| t.unsqueeze_dim::<4>(0));
        return attention(q, k, v, None, None, options(scale, causal.is_some(), d)).reshape([h, l, d]);
    }
    let step = query_chunk(h, total);
    let mut outs = Vec::with_capacity(l.div_ceil(step));
    for c0 in (0..l).step_by(step) {
        let c = step.min(l - c0);
        let qc = q.clone().narrow(1, c0, c).unsqueeze_dim::<4>(0);
        let (keys, seen) = match causal {
            None => (total, Keys::All),
            // One query sees every key it is given (a decode step): nothing to mask.
            Some(past) if c == 1 => (past + c0 + 1, Keys::All),
            Some(past) => (past + c0 + c, Keys::Causal(past + c0)),
        };
        let kc = k.clone().narrow(1, 0, keys).unsqueeze_dim::<4>(0);
        let vc = v.clone().narrow(1, 0, keys).unsqueeze_dim::<4>(0);
        outs.push(sdpa(qc, kc, vc, scale, seen).reshape([h, c, d]));
    }
    if outs.len() == 1 { outs.pop().expect("one block") } else { Tensor::cat(outs, 1) }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use burn::tensor::TensorData;

    use super::*;
    use crate::test_support::{max_diff, random};

    /// The dense reference: all `[heads, N, N]` scores, masked.
    fn dense(
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        allowed: impl Fn(usize, usize) -> bool,
        scale: f64,
    ) -> Tensor<3> {
        let [_, n, _] = q.dims();
        let nk = k.dims()[1];
        let m: Vec<f32> = (0..n * nk).map(|j| if allowed(j / nk, j % nk) { 0.0 } else { f32::NEG_INFINITY }).collect();
        let mask = Tensor::<2>::from_data(TensorData::new(m, [n, nk]), &q.device()).unsqueeze_dim::<3>(0);
        softmax(q.matmul(k.swap_dims(1, 2)).mul_scalar(scale) + mask, 2).matmul(v)
    }

    /// A device of every backend under test (flex, ndarray; wgpu, cuda where their driver is:
    /// `Backend::under_test`): the attention is one code path over Burn's ops, checked on each.
    fn devices() -> Vec<Device> {
        crate::device::Backend::under_test().into_iter().map(|b| b.device(None).expect("a built backend")).collect()
    }

    /// Each device without autodiff (Burn's fused op, but on ndarray) and with it (the blocks).
    fn both_paths() -> Vec<Device> {
        devices().into_iter().flat_map(|d| [d.clone(), d.autodiff()]).collect()
    }

    #[test]
    fn segments_of_ragged_lengths_match_the_masked_dense_attention() {
        let scale = 8f64.powf(-0.5);
        for device in both_paths() {
            // Windows of 16 and 9 and 6 and 16 and 1 and an empty one, as an image's edge windows are.
            let cu = [0, 16, 25, 31, 47, 48, 48];
            let seg = |i: usize| cu.windows(2).position(|w| (w[0]..w[1]).contains(&i)).unwrap();
            let [q, k, v] = [1, 2, 3].map(|s| random([3, 48, 8], s, &device));
            let want = dense(q.clone(), k.clone(), v.clone(), |i, j| seg(i) == seg(j), scale);
            let got = segment_attention(q, k, v, &cu, scale);
            let d = max_diff(got, want);
            assert!(d < 1e-6, "{device:?}: {d}");
        }
    }

    #[test]
    fn causal_blocks_match_the_dense_causal_attention_with_a_cache() {
        for device in both_paths() {
            causal_blocks_on(&device);
        }
    }

    fn causal_blocks_on(device: &Device) {
        let (past, l) = (5, 37);
        let q = random([2, l, 4], 4, device);
        let [k, v] = [5, 6].map(|s| random([2, past + l, 4], s, device));
        let want = dense(q.clone(), k.clone(), v.clone(), |i, j| j <= past + i, 0.5);
        let d = max_diff(causal_attention(q.clone(), k.clone(), v.clone(), past, 0.5), want.clone());
        assert!(d < 1e-6, "{device:?}: {d}");
        // Blocks of one query: the budget at its smallest.
        let mut outs = Vec::new();
        for c0 in 0..l {
            let keys = past + c0 + 1;
            outs.push(causal_attention(
                q.clone().narrow(1, c0, 1),
                k.clone().narrow(1, 0, keys),
                v.clone().narrow(1, 0, keys),
                past + c0,
                0.5,
            ));
        }
        let d = max_diff(Tensor::cat(outs, 1), want);
        assert!(d < 1e-6, "{device:?}: {d}");
    }

    #[test]
    fn gradients_match_the_dense_computation() {
        for device in devices() {
            gradients_on(&device.autodiff());
        }
    }

    fn gradients_on(device: &Device) {
        let cu = [0, 7, 12, 19];
        let seg = |i: usize| cu.windows(2).position(|w| (w[0]..w[1]).contains(&i)).unwrap();
        let leaves = |seed: u64| [0, 1, 2].map(|s| random([2, 19, 4], seed + s, device).require_grad());
        let [q, k, v] = leaves(7);
        let w = random([2, 19, 4], 10, device);
        let grads_of = |out: Tensor<3>, q: &Tensor<3>, k: &Tensor<3>, v: &Tensor<3>| {
            let g = (out * w.clone()).sum().backward();
            [q, k, v].map(|t| t.grad(&g).unwrap())
        };
        let a = grads_of(segment_attention(q.clone(), k.clone(), v.clone(), &cu, 0.4), &q, &k, &v);
        let b = grads_of(dense(q.clone(), k.clone(), v.clone(), |i, j| seg(i) == seg(j), 0.4), &q, &k, &v);
        for (x, y) in a.into_iter().zip(b) {
            let diff = (x - y).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "{device:?}: {diff}");
        }
        // Causal within ragged segments (packed prompts of 7, 5 and 7 tokens), token-major.
        let [q, k, v] = leaves(13);
        let tokens = |t: &Tensor<3>| t.clone().swap_dims(0, 1);
        let out = causal_segment_attention(tokens(&q), tokens(&k), tokens(&v), &cu, 0.4).swap_dims(0, 1);
        let a = grads_of(out, &q, &k, &v);
        let b = grads_of(dense(q.clone(), k.clone(), v.clone(), |i, j| seg(i) == seg(j) && j <= i, 0.4), &q, &k, &v);
        for (x, y) in a.into_iter().zip(b) {
            let diff = (x - y).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "causal segments, {device:?}: {diff}");
        }
        let [q, k, v] = leaves(11);
        let a = grads_of(causal_attention(q.clone(), k.clone(), v.clone(), 0, 0.4), &q, &k, &v);
        let b = grads_of(dense(q.clone(), k.clone(), v.clone(), |i, j| j <= i, 0.4), &q, &k, &v);
        for (x, y) in a.into_iter().zip(b) {
            let diff = (x - y).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "{device:?}: {diff}");
        }
    }

    #[test]
    fn a_decode_step_under_gqa_matches_the_attention_over_repeated_heads() {
        for device in devices() {
            // 6 query heads over 2 kv heads: heads 0-2 read kv head 0, heads 3-5 kv head 1.
            let q = random([6, 1, 4], 15, &device);
            let [k, v] = [16, 17].map(|s| random([2, 9, 4], s, &device));
            let repeat = |t: Tensor<3>| t.unsqueeze_dim::<4>(1).repeat_dim(1, 3).reshape([6, 9, 4]);
            let want = dense(q.clone(), repeat(k.clone()), repeat(v.clone()), |_, _| true, 0.5);
            let got = decode_attention(q, k, v, 0.5).unsqueeze_dim::<3>(1);
            let d = max_diff(got, want);
            assert!(d < 1e-6, "{device:?}: {d}");
        }
    }

    #[test]
    fn a_segment_over_the_budget_goes_by_query_blocks() {
        // 1 head x 4200 keys: a block holds 3994 queries, so 4200 queries take two blocks.
        assert_eq!(query_chunk(1, 4200), SCORE_BUDGET / 4200);
        assert!(query_chunk(1, 4200) < 4200);
        for device in [Device::flex().autodiff(), Device::flex()] {
            let [q, k, v] = [12, 13, 14].map(|s| random([1, 4200, 2], s, &device));
            let want = dense(q.clone(), k.clone(), v.clone(), |_, _| true, 0.7);
            assert!(max_diff(segment_attention(q, k, v, &[0, 4200], 0.7), want) < 1e-5, "{device:?}");
        }
    }

    #[test]
    fn the_fused_op_keeps_its_default_scale_where_it_is_the_head_dims() {
        assert_eq!(options(80f64.powf(-0.5), false, 80).scale, None);
        assert_eq!(options(1.0 / 128f64.sqrt(), true, 128).scale, None);
        assert_eq!(options(0.7, false, 2).scale, Some(0.7));
        assert!(options(0.5, true, 4).is_causal && options(0.5, true, 4).scale.is_none());
        assert!(fused(&Device::flex()) && !fused(&Device::flex().autodiff()));
    }
}
