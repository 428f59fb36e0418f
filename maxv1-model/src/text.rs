//! The Qwen2 language model of Qwen2.5-VL (transformers `modeling_qwen2_5_vl.py` @ 5.27.1,
//! `Qwen2_5_VLTextModel`): token embedding with the vision tokens merged in, M-RoPE over 3-D
//! positions, GQA attention with q/k/v biases, SwiGLU MLP, RMSNorm, and a KV cache for
//! incremental decoding. The LM head is the model's, beside this one
//! ([`crate::qwen_vl::QwenVl`]), as in transformers.

use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig, Linear};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::attention::{causal_attention, causal_segment_attention, decode_attention};
use crate::config::TextConfig;
use crate::error::{ModelError, Result};
use crate::export::{ExportPart, part};
use crate::fused::{gather, rotary};
use crate::keys::StoredShapes;
use crate::layers::{Mlp, RmsNorm, linear, project};

/// A tensor's values on the host as f32 (any dtype), or a readback error naming `what`.
pub fn read_back<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| ModelError::Readback { what: what.into(), reason: format!("{e:?}") })
}

/// Index of the largest logit (the first on ties): greedy decoding.
pub(crate) fn argmax(row: &[f32]) -> u32 {
    row.iter().enumerate().fold((0, f32::MIN), |b, (i, &v)| if v > b.1 { (i, v) } else { b }).0 as u32
}

/// A decoder layer's attention: q/k/v with biases, the output without.
#[derive(Module, Debug)]
pub struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
}

/// One decoder layer.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
    self_attn: Attention,
    mlp: Mlp,
}

/// Keys and values of the tokens seen so far, per layer: `[kv_heads, len, head_dim]`.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<(Tensor<3>, Tensor<3>)>,
    /// Tokens in the cache.
    pub len: usize,
}

impl KvCache {
    /// The same keys and values without the autodiff graph, for a pass of the model's inner
    /// (inference) copy ([`burn::module::Module::valid`]).
    pub fn without_autodiff(&self) -> KvCache {
        KvCache { layers: layers_without_autodiff(&self.layers), len: self.len }
    }
}

/// The keys and values of several sequences packed along the token axis, per layer:
/// `[kv_heads, sum of lengths, head_dim]`, sequence after sequence. A training micro-batch runs
/// as one such pack, so every projection and MLP is one product over all its tokens while each
/// sequence attends only to its own tokens (as flash-attention's varlen kernels with
/// `cu_seqlens` do; nothing is padded).
#[derive(Debug, Clone, Default)]
pub struct PackedKvCache {
    layers: Vec<(Tensor<3>, Tensor<3>)>,
    seqs: Vec<usize>,
}

impl PackedKvCache {
    /// Cached tokens of each sequence (empty before the first pass).
    pub fn seq_lens(&self) -> &[usize] {
        &self.seqs
    }

    /// As [`KvCache::without_autodiff`].
    pub fn without_autodiff(&self) -> PackedKvCache {
        PackedKvCache { layers: layers_without_autodiff(&self.layers), seqs: self.seqs.clone() }
    }
}

/// The sequences of a pass, packed along the rows: sequence `s` has `past[s]` cached tokens and
/// `new[s]` new rows, in order.
#[derive(Debug, Clone, Copy)]
struct Packing<'a> {
    past: &'a [usize],
    new: &'a [usize],
}

/// The rows whose final state a pass returns: every new row, or the last `last[s]` new rows of
/// each sequence `s` (none at all: the pass only fills the cache). Only the last layer gains:
/// every layer below feeds its keys and values to the rows above, but the last layer's
/// attention output and MLP at a row nobody reads are work thrown away (a prompt whose
/// placeholders or answer follow reads only its cache; transformers computes them anyway).
#[derive(Debug, Clone, Copy)]
enum Rows<'a> {
    All,
    Last(&'a [usize]),
}

impl Rows<'_> {
    /// The rows wanted of each sequence of `packing`.
    fn per_sequence(self, packing: Packing<'_>) -> Vec<usize> {
        match self {
            Rows::All => packing.new.to_vec(),
            Rows::Last(last) => last.to_vec(),
        }
    }
}

/// Refuses a request for the last `last` of `l` rows unless `1 <= last <= l`; `context` says
/// of what, in the error.
fn within_rows(last: usize, l: usize, context: std::fmt::Arguments<'_>) -> Result<()> {
    if last == 0 || last > l {
        return Err(ModelError::Pack(format!("the last {last} of {l} rows {context}")));
    }
    Ok(())
}

/// The packed row indices of the last `last[s]` of each sequence's `new[s]` rows.
fn last_rows(new: &[usize], last: &[usize]) -> Vec<usize> {
    let mut at = 0;
    let mut rows = Vec::with_capacity(last.iter().sum());
    for (&n, &t) in new.iter().zip(last) {
        rows.extend(at + n - t..at + n);
        at += n;
    }
    rows
}

fn layers_without_autodiff(layers: &[(Tensor<3>, Tensor<3>)]) -> Vec<(Tensor<3>, Tensor<3>)> {
    layers.iter().map(|(k, v)| (k.clone().without_autodiff(), v.clone().without_autodiff())).collect()
}

/// The language model.
#[derive(Module, Debug)]
pub struct TextModel {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    rope_theta: f64,
    mrope_section: [usize; 3],
}

/// Hidden states and logits of a forward pass.
#[derive(Debug)]
pub struct TextOutput {
    /// The input of every layer and the final normalised state (as transformers'
    /// `output_hidden_states`): `layers + 1` tensors `[L, D]`.
    pub hidden_states: Vec<Tensor<2>>,
    /// `[L, vocab rows]`.
    pub logits: Tensor<2>,
}

impl TextModel {
    /// The language model of `cfg` with unloaded parameters (see [`crate::layers`]).
    pub fn skeleton(cfg: &TextConfig, device: &Device) -> Self {
        let (d, hd, eps) = (cfg.hidden_size, cfg.head_dim(), cfg.rms_norm_eps);
        let kv = cfg.num_key_value_heads * hd;
        let layer = || DecoderLayer {
            input_layernorm: RmsNorm::skeleton(d, eps, device),
            post_attention_layernorm: RmsNorm::skeleton(d, eps, device),
            self_attn: Attention {
                q_proj: linear(d, d, true, device),
                k_proj: linear(d, kv, true, device),
                v_proj: linear(d, kv, true, device),
                o_proj: linear(d, d, false, device),
            },
            mlp: Mlp::skeleton(d, cfg.intermediate_size, false, device),
        };
        TextModel {
            embed_tokens: EmbeddingConfig::new(cfg.vocab_size, d).init(device),
            layers: (0..cfg.num_hidden_layers).map(|_| layer()).collect(),
            norm: RmsNorm::skeleton(d, eps, device),
            heads: cfg.num_attention_heads,
            kv_heads: cfg.num_key_value_heads,
            head_dim: hd,
            rope_theta: cfg.rope_theta,
            mrope_section: cfg.mrope_section,
        }
    }

    /// The token embedding `[vocab rows, D]` (also the tied LM head).
    pub fn embedding(&self) -> Tensor<2> {
        self.embed_tokens.weight.val()
    }

    /// Token embeddings with the rows of `image_token_id` replaced, in order, by `vision`.
    ///
    /// # Shapes
    /// `ids`: L; `vision`: `[M, D]` with M the number of image tokens -> `[L, D]`
    pub fn embed(&self, ids: &[u32], image_token_id: u32, vision: Option<Tensor<2>>) -> Result<Tensor<2>> {
        let device = self.embedding().device();
        let idx = Tensor::<1, Int>::from_data(
            TensorData::new(ids.iter().map(|&i| i as i64).collect::<Vec<_>>(), [ids.len()]),
            &device,
        );
        let emb = self.embedding().select(0, idx);
        let image_rows: Vec<usize> =
            ids.iter().enumerate().filter(|(_, t)| **t == image_token_id).map(|(i, _)| i).collect();
        let Some(vision) = vision else {
            return if image_rows.is_empty() {
                Ok(emb)
            } else {
                Err(ModelError::PromptImages(format!("{} image tokens but no vision features", image_rows.len())))
            };
        };
        let [m, _] = vision.dims();
        if m != image_rows.len() {
            return Err(ModelError::PromptImages(format!("{} image tokens but {m} vision features", image_rows.len())));
        }
        // Gather from [embeddings; vision]: row i is embedding i, or vision row k for the k-th image token.
        let mut source: Vec<usize> = (0..ids.len()).collect();
        for (k, &r) in image_rows.iter().enumerate() {
            source[r] = ids.len() + k;
        }
        Ok(gather(Tensor::cat(vec![emb, vision], 0), 0, &source))
    }

    /// cos and sin `[L, 1, head_dim]` of M-RoPE for positions `[t, h, w]` per token.
    pub fn rope(&self, positions: &[[i64; 3]], device: &Device) -> Rope {
        let half = self.head_dim / 2;
        // As transformers: inv_freq in f32 from an f32 power, products in f32.
        let inv: Vec<f32> =
            (0..half).map(|j| 1.0 / (self.rope_theta as f32).powf((2 * j) as f32 / self.head_dim as f32)).collect();
        let [s0, s1, _] = self.mrope_section;
        let (mut cos, mut sin) = (Vec::new(), Vec::new());
        for p in positions {
            let f: Vec<f32> = (0..half)
                .map(|j| {
                    let axis = if j < s0 {
                        0
                    } else if j < s0 + s1 {
                        1
                    } else {
                        2
                    };
                    p[axis] as f32 * inv[j]
                })
                .collect();
            for _ in 0..2 {
                cos.extend(f.iter().map(|x| x.cos()));
                sin.extend(f.iter().map(|x| x.sin()));
            }
        }
        let l = positions.len();
        let t =
            |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [l, self.head_dim]), device).unsqueeze_dim::<3>(1);
        Rope { cos: t(cos), sin: t(sin) }
    }

    /// The final normalised hidden state `[L, D]` of `x` (new tokens) after the tokens in
    /// `cache`, appending to it.
    ///
    /// # Shapes
    /// `x`: `[L, D]`, `positions`: L -> `[L, D]`
    pub fn hidden(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache) -> Tensor<2> {
        self.hidden_states_of(x, positions, cache, false).pop().expect("the final state")
    }

    /// As [`TextModel::hidden`], with the input of every layer before the final state (as
    /// transformers' `output_hidden_states`): `layers + 1` tensors `[L, D]`.
    pub fn hidden_states(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache) -> Vec<Tensor<2>> {
        self.hidden_states_of(x, positions, cache, true)
    }

    fn hidden_states_of(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache, all: bool) -> Vec<Tensor<2>> {
        self.one_sequence(x, positions, cache, all, Rows::All)
    }

    /// One sequence's pass after the tokens in `cache`, appending to it (see [`TextModel::run`]).
    fn one_sequence(
        &self,
        x: Tensor<2>,
        positions: &[[i64; 3]],
        cache: &mut KvCache,
        all: bool,
        rows: Rows<'_>,
    ) -> Vec<Tensor<2>> {
        let l = x.dims()[0];
        let out = self.run(x, positions, Packing { past: &[cache.len], new: &[l] }, &mut cache.layers, all, rows);
        cache.len += l;
        out
    }

    /// The final states `[last, D]` of the last `last` rows of `x` (new tokens after those in
    /// `cache`, appended to it): [`TextModel::hidden`]'s last rows, the last layer computing no
    /// other row's output.
    pub fn hidden_last(
        &self,
        x: Tensor<2>,
        positions: &[[i64; 3]],
        cache: &mut KvCache,
        last: usize,
    ) -> Result<Tensor<2>> {
        let l = x.dims()[0];
        within_rows(last, l, format_args!("at {} positions", positions.len()))?;
        if positions.len() != l {
            return Err(ModelError::Pack(format!("the last {last} of {l} rows at {} positions", positions.len())));
        }
        let mut out = self.one_sequence(x, positions, cache, false, Rows::Last(&[last]));
        Ok(out.pop().expect("the final state"))
    }

    /// The keys and values of `x` (new tokens after those in `cache`) appended to the cache, no
    /// final state: a prompt whose placeholders come in another pass.
    pub fn fill_cache(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache) {
        self.one_sequence(x, positions, cache, false, Rows::Last(&[0]));
    }

    /// [`TextModel::hidden`] over several sequences packed along the rows: `new[s]` rows of
    /// sequence `s`, in order, each after its own tokens in `cache` (an empty cache: none), each
    /// attending to its own tokens only. Appends to the cache.
    ///
    /// # Shapes
    /// `x`: `[sum of new, D]`, `positions`: one per row -> `[sum of new, D]`
    pub fn hidden_packed(
        &self,
        x: Tensor<2>,
        positions: &[[i64; 3]],
        new: &[usize],
        cache: &mut PackedKvCache,
    ) -> Result<Tensor<2>> {
        let out = self.packed(x, positions, new, Rows::All, cache)?;
        Ok(out.expect("every row's final state"))
    }

    /// [`TextModel::hidden_packed`]'s rows for the last `last[s]` rows of each sequence `s`
    /// only (`[sum of last, D]`, sequence after sequence), the last layer computing no other
    /// row's output.
    pub fn hidden_packed_last(
        &self,
        x: Tensor<2>,
        positions: &[[i64; 3]],
        new: &[usize],
        last: &[usize],
        cache: &mut PackedKvCache,
    ) -> Result<Tensor<2>> {
        if last.len() != new.len() || last.iter().zip(new).any(|(t, n)| t > n) || last.iter().all(|&t| t == 0) {
            return Err(ModelError::Pack(format!("the last {last:?} rows of sequences of {new:?} new tokens")));
        }
        let out = self.packed(x, positions, new, Rows::Last(last), cache)?;
        Ok(out.expect("a final state for the rows asked"))
    }

    /// [`TextModel::fill_cache`] over packed sequences: each sequence's keys and values
    /// appended to `cache`, no final state.
    pub fn fill_cache_packed(
        &self,
        x: Tensor<2>,
        positions: &[[i64; 3]],
        new: &[usize],
        cache: &mut PackedKvCache,
    ) -> Result<()> {
        self.packed(x, positions, new, Rows::Last(&vec![0; new.len()]), cache).map(|_| ())
    }

    /// A packed pass whose final states are `rows` (none where no row is asked for).
    fn packed(
        &self,
        x: Tensor<2>,
        positions: &[[i64; 3]],
        new: &[usize],
        rows: Rows<'_>,
        cache: &mut PackedKvCache,
    ) -> Result<Option<Tensor<2>>> {
        let n = x.dims()[0];
        if new.iter().sum::<usize>() != n || positions.len() != n || new.contains(&0) {
            return Err(ModelError::Pack(format!(
                "{n} rows and {} positions for sequences of {new:?} new tokens (each at least 1)",
                positions.len()
            )));
        }
        let past = match cache.seqs.len() {
            0 => vec![0; new.len()],
            k if k == new.len() => cache.seqs.clone(),
            k => return Err(ModelError::Pack(format!("a cache of {k} sequences for {} sequences", new.len()))),
        };
        let packing = Packing { past: &past, new };
        let out = self.run(x, positions, packing, &mut cache.layers, false, rows).pop();
        cache.seqs = past.iter().zip(new).map(|(p, n)| p + n).collect();
        Ok(out)
    }

    /// This model's export parts under `prefix`, a layer each (see [`crate::qwen_vl::QwenVl::export_parts`]).
    pub(crate) fn export_parts<'a>(
        &'a self,
        prefix: &str,
        stored: &StoredShapes,
        out: &mut Vec<Box<dyn ExportPart + 'a>>,
    ) {
        out.push(part(&self.embed_tokens, format!("{prefix}embed_tokens."), stored));
        for (i, layer) in self.layers.iter().enumerate() {
            out.push(part(layer, format!("{prefix}layers.{i}."), stored));
        }
        out.push(part(&self.norm, format!("{prefix}norm."), stored));
    }

    /// The decoder layers and the final norm over the sequences of `packing`, whose keys and
    /// values are `layers`, updated; with `all`, the input of every layer too. The final state
    /// is that of `rows` (absent where no row is asked for).
    fn run(
        &self,
        x: Tensor<2>,
        positions: &[[i64; 3]],
        packing: Packing<'_>,
        layers: &mut Vec<(Tensor<3>, Tensor<3>)>,
        all: bool,
        rows: Rows<'_>,
    ) -> Vec<Tensor<2>> {
        let rope = self.rope(positions, &x.device());
        let mut hidden = Vec::new();
        if all {
            hidden.push(x.clone());
        }
        let mut x = Some(x);
        let top = self.layers.len().saturating_sub(1);
        for li in 0..self.layers.len() {
            let wanted = if li == top { rows } else { Rows::All };
            let input = x.take().expect("a layer below the top returns every row");
            let (out, kv) = self.layer_forward(li, input, &rope, layers.get(li), packing, wanted);
            x = out;
            if li < layers.len() {
                layers[li] = kv;
            } else {
                layers.push(kv);
            }
            if all && li + 1 < self.layers.len() {
                hidden.extend(x.clone());
            }
        }
        hidden.extend(x.map(|x| self.norm.forward(x)));
        hidden
    }

    /// Decoder layer `li` over `x` (the new tokens of `packing`'s sequences at `rope`'s
    /// positions), their cached tokens' keys and values `cached`: the layer's output at `rows`
    /// (none where no row is asked for) and the keys and values of all tokens, packed.
    fn layer_forward(
        &self,
        li: usize,
        x: Tensor<2>,
        rope: &Rope,
        cached: Option<&(Tensor<3>, Tensor<3>)>,
        packing: Packing<'_>,
        rows: Rows<'_>,
    ) -> (Option<Tensor<2>>, (Tensor<3>, Tensor<3>)) {
        let [l, d] = x.dims();
        let (hd, heads, kvh) = (self.head_dim, self.heads, self.kv_heads);
        let layer = &self.layers[li];
        let (h, attn) = (layer.input_layernorm.forward(x.clone()), &layer.self_attn);
        let k = project(&attn.k_proj, h.clone()).reshape([l, kvh, hd]);
        let v = project(&attn.v_proj, h.clone()).reshape([l, kvh, hd]);
        let k = rotary(k, &rope.cos, &rope.sin).swap_dims(0, 1);
        let v = v.swap_dims(0, 1);
        let queries = rows.per_sequence(packing);
        let m: usize = queries.iter().sum();
        let (x, h, rope) = match rows {
            Rows::Last(last) if m < l => {
                let picked = last_rows(packing.new, last);
                (gather(x, 0, &picked), gather(h, 0, &picked), rope.rows(&picked))
            }
            _ => (x, h, rope.clone()),
        };
        let q = (m > 0).then(|| {
            let q = project(&attn.q_proj, h).reshape([m, heads, hd]);
            rotary(q, &rope.cos, &rope.sin).swap_dims(0, 1)
        });
        let scale = (hd as f64).powf(-0.5);
        let (heads_out, kv) = match (q, packing.new, cached) {
            (Some(q), [1], Some((pk, pv))) => {
                let (k, v) = (Tensor::cat(vec![pk.clone(), k], 1), Tensor::cat(vec![pv.clone(), v], 1));
                (Some(decode_attention(q, k.clone(), v.clone(), scale).reshape([1, d])), (k, v))
            }
            (q, _, _) => {
                let (out, kv) = self.packed_causal_attention(q, (k, v), cached, packing, &queries, scale);
                (out.map(|o| o.swap_dims(0, 1).reshape([m, d])), kv)
            }
        };
        let Some(heads_out) = heads_out else { return (None, kv) };
        let x = x + project(&attn.o_proj, heads_out);
        let x = x.clone() + layer.mlp.forward(layer.post_attention_layernorm.forward(x));
        (Some(x), kv)
    }

    /// Causal attention of each packed sequence's queries over its cached and new keys
    /// (`[heads, sum of queries, hd]` queries, the last `queries[s]` rows of each sequence's new
    /// ones; `[kv_heads, rows, hd]` new keys and values): the output `[heads, sum of queries, hd]`
    /// (none without queries) and every sequence's keys and values, packed.
    fn packed_causal_attention(
        &self,
        q: Option<Tensor<3>>,
        (k, v): (Tensor<3>, Tensor<3>),
        cached: Option<&(Tensor<3>, Tensor<3>)>,
        packing: Packing<'_>,
        queries: &[usize],
        scale: f64,
    ) -> (Option<Tensor<3>>, (Tensor<3>, Tensor<3>)) {
        let (heads, kvh, hd) = (self.heads, self.kv_heads, self.head_dim);
        if q.is_none() && cached.is_none() {
            // No row asks for an output and nothing was cached: the new keys are the cache.
            return (None, (k, v));
        }
        if let (Some(q), None) = (&q, cached)
            && q.device().is_autodiff()
            && queries == packing.new
        {
            return (Some(self.segment_prompts(q.clone(), (&k, &v), packing, scale)), (k, v));
        }
        // GQA: query head j uses kv head j / (heads / kv_heads).
        let expand =
            |t: Tensor<3>, total: usize| t.unsqueeze_dim::<4>(1).repeat_dim(1, heads / kvh).reshape([heads, total, hd]);
        let (mut outs, mut keys, mut values) = (Vec::new(), Vec::new(), Vec::new());
        let (mut at_past, mut at_new, mut at_query) = (0, 0, 0);
        for ((&p, &n), &t) in packing.past.iter().zip(packing.new).zip(queries) {
            let (ks, vs) = sequence_kv((&k, &v), cached, (at_past, p), (at_new, n));
            if let Some(q) = q.as_ref().filter(|_| t > 0) {
                let qs = q.clone().narrow(1, at_query, t);
                outs.push(causal_attention(qs, expand(ks.clone(), p + n), expand(vs.clone(), p + n), p + n - t, scale));
            }
            if cached.is_some() {
                keys.push(ks);
                values.push(vs);
            }
            (at_past, at_new, at_query) = (at_past + p, at_new + n, at_query + t);
        }
        // Nothing was cached: the new keys are already packed sequence after sequence.
        let kv = if keys.is_empty() { (k, v) } else { (one(keys), one(values)) };
        ((!outs.is_empty()).then(|| one(outs)), kv)
    }

    /// A training step's prompts (every row a query, nothing cached): the sequences as causal
    /// segments of one batch, token-major (views of the projections), the kv heads repeated once
    /// for all of them. Returns `[heads, rows, hd]`.
    fn segment_prompts(
        &self,
        q: Tensor<3>,
        (k, v): (&Tensor<3>, &Tensor<3>),
        packing: Packing<'_>,
        scale: f64,
    ) -> Tensor<3> {
        let (heads, kvh, hd) = (self.heads, self.kv_heads, self.head_dim);
        let mut cu = vec![0];
        cu.extend(packing.new.iter().scan(0, |at, &n| {
            *at += n;
            Some(*at)
        }));
        let rows = q.dims()[1];
        let expand = |t: &Tensor<3>| {
            t.clone().swap_dims(0, 1).unsqueeze_dim::<4>(2).repeat_dim(2, heads / kvh).reshape([rows, heads, hd])
        };
        causal_segment_attention(q.swap_dims(0, 1), expand(k), expand(v), &cu, scale).swap_dims(0, 1)
    }

    /// Decoder layers in the model.
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// Decoder layer `li` over a whole sequence `x` at `rope`'s positions, no cache: the unit
    /// that [`crate::planner::layer_checkpointing`] recomputes in the backward pass. With
    /// `last`, the output of the last `last` rows only (`[last, D]`); `last` outside `1..=L`
    /// is refused, as by [`TextModel::hidden_last`], and so is a layer the decoder lacks.
    ///
    /// # Shapes
    /// `x`: `[L, D]` -> `[L, D]`, or `[last, D]`
    pub fn layer(&self, li: usize, x: Tensor<2>, rope: &Rope, last: Option<usize>) -> Result<Tensor<2>> {
        let (l, layers) = (x.dims()[0], self.layers.len());
        if li >= layers {
            return Err(ModelError::Pack(format!("layer {li} of a decoder of {layers} layers")));
        }
        let tail = [last.unwrap_or(l)];
        within_rows(tail[0], l, format_args!("of layer {li}"))?;
        let rows = if last.is_some() { Rows::Last(&tail) } else { Rows::All };
        let out = self.layer_forward(li, x, rope, None, Packing { past: &[0], new: &[l] }, rows).0;
        Ok(out.expect("at least one row"))
    }

    /// The final norm (the state the heads read).
    pub fn final_norm(&self, x: Tensor<2>) -> Tensor<2> {
        self.norm.forward(x)
    }
}

/// One sequence's keys and values: its `p` cached ones at `at_past` of `cached` (when there
/// are any) followed by its `n` new ones at `at_new`.
fn sequence_kv(
    (k, v): (&Tensor<3>, &Tensor<3>),
    cached: Option<&(Tensor<3>, Tensor<3>)>,
    (at_past, p): (usize, usize),
    (at_new, n): (usize, usize),
) -> (Tensor<3>, Tensor<3>) {
    match cached {
        Some((pk, pv)) if p > 0 => (
            Tensor::cat(vec![pk.clone().narrow(1, at_past, p), k.clone().narrow(1, at_new, n)], 1),
            Tensor::cat(vec![pv.clone().narrow(1, at_past, p), v.clone().narrow(1, at_new, n)], 1),
        ),
        _ => (k.clone().narrow(1, at_new, n), v.clone().narrow(1, at_new, n)),
    }
}

/// The parts concatenated along the token axis (the one part as it is).
fn one(mut parts: Vec<Tensor<3>>) -> Tensor<3> {
    if parts.len() == 1 { parts.pop().expect("one") } else { Tensor::cat(parts, 1) }
}

/// M-RoPE's cos and sin `[L, 1, head_dim]` for the positions of a sequence.
#[derive(Debug, Clone)]
pub struct Rope {
    cos: Tensor<3>,
    sin: Tensor<3>,
}

impl Rope {
    /// The same tables without autodiff (for a forward pass on the model's `valid()` twin).
    pub fn inner(&self) -> Rope {
        Rope { cos: self.cos.clone().inner(), sin: self.sin.clone().inner() }
    }

    /// The tables of the given rows, in that order.
    fn rows(&self, rows: &[usize]) -> Rope {
        Rope { cos: gather(self.cos.clone(), 0, rows), sin: gather(self.sin.clone(), 0, rows) }
    }
}
