//! The Qwen2 language model of Qwen2.5-VL (transformers `modeling_qwen2_5_vl.py` @ 5.27.1,
//! `Qwen2_5_VLTextModel`): token embedding with the vision tokens merged in, M-RoPE over 3-D
//! positions, GQA attention with q/k/v biases, SwiGLU MLP, RMSNorm, tied or untied `lm_head`,
//! and a KV cache for incremental decoding.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::silu;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::attention::causal_attention;
use crate::config::TextConfig;
use crate::error::{ModelError, Result};
use crate::export::{NamedTensor, push, push_linear};
use crate::vision::{RmsNorm, rotate_half};
use crate::weights::Weights;

/// A tensor's values on the host as f32 (any dtype), or a readback error naming `what`.
pub(crate) fn read_back<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| ModelError::Readback { what: what.into(), reason: format!("{e:?}") })
}

/// Index of the largest logit (the first on ties): greedy decoding.
pub fn argmax(row: &[f32]) -> u32 {
    row.iter().enumerate().fold((0, f32::MIN), |b, (i, &v)| if v > b.1 { (i, v) } else { b }).0 as u32
}

/// One decoder layer.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

/// Keys and values of the tokens seen so far, per layer: `[kv_heads, len, head_dim]`.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<(Tensor<3>, Tensor<3>)>,
    /// Tokens in the cache.
    pub len: usize,
}

/// The language model.
#[derive(Module, Debug)]
pub struct TextModel {
    embed_tokens: Param<Tensor<2>>,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Option<Linear>,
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
    /// Loads `model.*` and `lm_head.*` (absent when tied).
    pub fn load(w: &mut Weights, cfg: &TextConfig, device: &Device) -> Result<Self> {
        let (d, i, hd) = (cfg.hidden_size, cfg.intermediate_size, cfg.head_dim());
        let kv = cfg.num_key_value_heads * hd;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for l in 0..cfg.num_hidden_layers {
            let p = |s: &str| format!("model.layers.{l}.{s}");
            layers.push(DecoderLayer {
                input_layernorm: RmsNorm::load(w, &p("input_layernorm"), d, cfg.rms_norm_eps, device)?,
                post_attention_layernorm: RmsNorm::load(
                    w,
                    &p("post_attention_layernorm"),
                    d,
                    cfg.rms_norm_eps,
                    device,
                )?,
                q_proj: w.linear(&p("self_attn.q_proj"), d, d, true, device)?,
                k_proj: w.linear(&p("self_attn.k_proj"), d, kv, true, device)?,
                v_proj: w.linear(&p("self_attn.v_proj"), d, kv, true, device)?,
                o_proj: w.linear(&p("self_attn.o_proj"), d, d, false, device)?,
                gate_proj: w.linear(&p("mlp.gate_proj"), d, i, false, device)?,
                up_proj: w.linear(&p("mlp.up_proj"), d, i, false, device)?,
                down_proj: w.linear(&p("mlp.down_proj"), i, d, false, device)?,
            });
        }
        let lm_head =
            if cfg.tie_word_embeddings { None } else { Some(w.linear("lm_head", d, cfg.vocab_size, false, device)?) };
        Ok(TextModel {
            embed_tokens: w.param("model.embed_tokens.weight", [cfg.vocab_size, d], device)?,
            layers,
            norm: RmsNorm::load(w, "model.norm", d, cfg.rms_norm_eps, device)?,
            lm_head,
            heads: cfg.num_attention_heads,
            kv_heads: cfg.num_key_value_heads,
            head_dim: hd,
            rope_theta: cfg.rope_theta,
            mrope_section: cfg.mrope_section,
        })
    }

    /// Token embeddings with the rows of `image_token_id` replaced, in order, by `vision`.
    ///
    /// # Shapes
    /// `ids`: L; `vision`: `[M, D]` with M the number of image tokens -> `[L, D]`
    pub fn embed(&self, ids: &[u32], image_token_id: u32, vision: Option<Tensor<2>>) -> Result<Tensor<2>> {
        let device = self.embed_tokens.val().device();
        let idx = Tensor::<1, Int>::from_data(
            TensorData::new(ids.iter().map(|&i| i as i64).collect::<Vec<_>>(), [ids.len()]),
            &device,
        );
        let emb = self.embed_tokens.val().select(0, idx);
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
        let mut source: Vec<i64> = (0..ids.len() as i64).collect();
        for (k, &r) in image_rows.iter().enumerate() {
            source[r] = (ids.len() + k) as i64;
        }
        let all = Tensor::cat(vec![emb, vision], 0);
        Ok(all.select(0, Tensor::<1, Int>::from_data(TensorData::new(source, [ids.len()]), &device)))
    }

    /// cos and sin `[L, 1, head_dim]` of M-RoPE for positions `[t, h, w]` per token.
    fn rope(&self, positions: &[[i64; 3]], device: &Device) -> (Tensor<3>, Tensor<3>) {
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
        (t(cos), t(sin))
    }

    /// Runs the decoder over `x` (new tokens) after the tokens in `cache`, appending to it.
    ///
    /// # Shapes
    /// `x`: `[L, D]`, `positions`: L -> hidden states and logits of the L new tokens
    pub fn forward(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache) -> TextOutput {
        let hidden_states = self.run(x, positions, cache, true);
        let logits = self.logits(hidden_states.last().expect("the final state").clone());
        TextOutput { hidden_states, logits }
    }

    /// As [`TextModel::forward`], but only the final normalised hidden state `[L, D]` and no
    /// logits: the waypoint head reads hidden states, and a `[L, 151936]` logits matrix would
    /// dominate the cost of a step.
    pub fn hidden(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache) -> Tensor<2> {
        self.run(x, positions, cache, false).pop().expect("the final state")
    }

    /// Greedy decoding with the KV cache after a prefill whose last logits are `last`: the
    /// tokens after the prompt, the first at M-RoPE position `first_pos` (all three axes, as
    /// every text token after the image), until a token of `stop` (not included) or `max_new`
    /// tokens. The last token kept is never fed back: nothing reads what would follow it.
    pub fn greedy(
        &self,
        last: &[f32],
        first_pos: i64,
        max_new: usize,
        stop: &[u32],
        image_token_id: u32,
        cache: &mut KvCache,
    ) -> Result<Vec<u32>> {
        let mut out = Vec::with_capacity(max_new);
        let mut next = argmax(last);
        while !stop.contains(&next) && out.len() < max_new {
            out.push(next);
            if out.len() == max_new {
                break;
            }
            let pos = first_pos + out.len() as i64 - 1;
            let h = self.hidden(self.embed(&[next], image_token_id, None)?, &[[pos; 3]], cache);
            next = argmax(&read_back(self.logits(h), "logits")?);
        }
        Ok(out)
    }

    /// The LM head (the tied embedding when there is no `lm_head`): `[L, D] -> [L, vocab rows]`.
    pub fn logits(&self, h: Tensor<2>) -> Tensor<2> {
        match &self.lm_head {
            Some(head) => head.forward(h),
            None => h.matmul(self.embed_tokens.val().transpose()),
        }
    }

    /// Rows of the embedding (`vocab_size`).
    pub fn vocab_rows(&self) -> usize {
        self.embed_tokens.val().dims()[0]
    }

    /// Width D.
    pub fn width(&self) -> usize {
        self.embed_tokens.val().dims()[1]
    }

    /// Appends the language model's tensors in the checkpoint's layout and key spelling.
    pub fn export(&self, out: &mut Vec<NamedTensor>) {
        push(out, "model.embed_tokens.weight", self.embed_tokens.val());
        for (l, layer) in self.layers.iter().enumerate() {
            let k = |s: &str| format!("model.layers.{l}.{s}");
            push(out, &k("input_layernorm.weight"), layer.input_layernorm.weight.val());
            push(out, &k("post_attention_layernorm.weight"), layer.post_attention_layernorm.weight.val());
            push_linear(out, &k("self_attn.q_proj"), &layer.q_proj);
            push_linear(out, &k("self_attn.k_proj"), &layer.k_proj);
            push_linear(out, &k("self_attn.v_proj"), &layer.v_proj);
            push_linear(out, &k("self_attn.o_proj"), &layer.o_proj);
            push_linear(out, &k("mlp.gate_proj"), &layer.gate_proj);
            push_linear(out, &k("mlp.up_proj"), &layer.up_proj);
            push_linear(out, &k("mlp.down_proj"), &layer.down_proj);
        }
        push(out, "model.norm.weight", self.norm.weight.val());
        if let Some(head) = &self.lm_head {
            push_linear(out, "lm_head", head);
        }
    }

    /// The decoder layers and the final norm; with `all`, the input of every layer too.
    fn run(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache, all: bool) -> Vec<Tensor<2>> {
        let device = x.device();
        let [l, d] = x.dims();
        let (hd, heads, kvh) = (self.head_dim, self.heads, self.kv_heads);
        let (cos, sin) = self.rope(positions, &device);
        let past = cache.len;
        let total = past + l;
        let mut hidden = Vec::new();
        if all {
            hidden.push(x.clone());
        }
        let mut x = x;
        for (li, layer) in self.layers.iter().enumerate() {
            let h = layer.input_layernorm.forward(x.clone());
            let q = layer.q_proj.forward(h.clone()).reshape([l, heads, hd]);
            let k = layer.k_proj.forward(h.clone()).reshape([l, kvh, hd]);
            let v = layer.v_proj.forward(h).reshape([l, kvh, hd]);
            let q = (q.clone() * cos.clone() + rotate_half(q) * sin.clone()).swap_dims(0, 1);
            let k = (k.clone() * cos.clone() + rotate_half(k) * sin.clone()).swap_dims(0, 1);
            let v = v.swap_dims(0, 1);
            let (k, v) = match cache.layers.get(li) {
                Some((pk, pv)) => (Tensor::cat(vec![pk.clone(), k], 1), Tensor::cat(vec![pv.clone(), v], 1)),
                None => (k, v),
            };
            if li < cache.layers.len() {
                cache.layers[li] = (k.clone(), v.clone());
            } else {
                cache.layers.push((k.clone(), v.clone()));
            }
            // GQA: query head j uses kv head j / (heads / kv_heads).
            let rep = heads / kvh;
            let expand = |t: Tensor<3>| t.unsqueeze_dim::<4>(1).repeat_dim(1, rep).reshape([heads, total, hd]);
            let (k, v) = (expand(k), expand(v));
            let attn = causal_attention(q, k, v, past, (hd as f64).powf(-0.5)).swap_dims(0, 1).reshape([l, d]);
            x = x + layer.o_proj.forward(attn);
            let h = layer.post_attention_layernorm.forward(x.clone());
            x = x + layer.down_proj.forward(silu(layer.gate_proj.forward(h.clone())) * layer.up_proj.forward(h));
            if all && li + 1 < self.layers.len() {
                hidden.push(x.clone());
            }
        }
        cache.len = total;
        hidden.push(self.norm.forward(x));
        hidden
    }
}
