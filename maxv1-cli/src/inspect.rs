//! `maxv1 inspect`: load a Qwen2.5-VL checkpoint, run one image + prompt, show what came out.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use maxv1_model::backbone::Backbone;
use maxv1_model::text::KvCache;
use safetensors::tensor::{Dtype, TensorView};

use crate::placement::DeviceArgs;

/// Arguments of `maxv1 inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Checkpoint folder (config.json, safetensors, tokenizer.json, preprocessor_config.json), or
    /// a hub id `org/name[@revision]` from the HuggingFace cache.
    #[arg(long)]
    pub model: PathBuf,
    /// The image.
    #[arg(long)]
    pub image: PathBuf,
    /// The user text (after the image).
    #[arg(long)]
    pub prompt: String,
    /// Write input_ids (i64), logits (f32, [L, V]) and the last hidden state (f32, [L, D]).
    #[arg(long)]
    pub dump: Option<PathBuf>,
    /// Greedy-decode this many text tokens.
    #[arg(long, default_value_t = 0)]
    pub generate: usize,
    #[command(flatten)]
    pub placement: DeviceArgs,
}

/// Runs `maxv1 inspect`.
pub fn run(a: InspectArgs) -> Result<()> {
    let placement = a.placement.placement();
    let device = placement.device()?;
    let t = Instant::now();
    let dir = crate::model_dir(&a.model)?;
    let bb = Backbone::load(&dir, &device).with_context(|| format!("loading {}", dir.display()))?;
    let (c, v) = (&bb.config.text, &bb.config.vision);
    println!(
        "{} from {} in {:.2} s on {} ({}): {:.3} B parameters; LLM {} layers x {} (heads {}, kv {}, head_dim {}), vocab rows {}, {} head; ViT {} blocks x {} (full attention {:?})",
        bb.config.model_type,
        a.model.display(),
        t.elapsed().as_secs_f64(),
        placement.backend,
        placement.precision,
        bb.config.parameter_count() as f64 / 1e9,
        c.num_hidden_layers,
        c.hidden_size,
        c.num_attention_heads,
        c.num_key_value_heads,
        c.head_dim(),
        c.vocab_size,
        if c.tie_word_embeddings { "tied" } else { "untied" },
        v.depth,
        v.hidden_size,
        v.fullatt_block_indexes
    );
    if dir != a.model {
        println!("resolved to {}", dir.display());
    }
    println!("chat template: {}", bb.tokenizer.template_source());
    let image = image::open(&a.image).with_context(|| format!("reading {}", a.image.display()))?.to_rgb8();
    let p = bb.prepare(&image, &a.prompt)?;
    let [_, gh, gw] = p.pixels.grid_thw;
    println!(
        "image {}x{} -> {}x{} px, grid (1, {gh}, {gw}), {} patches, {} image tokens; prompt {} tokens (rope delta {})",
        image.width(),
        image.height(),
        gw * 14,
        gh * 14,
        p.pixels.patches(),
        p.pixels.merged_tokens(2),
        p.ids.len(),
        p.rope_delta
    );
    let t = Instant::now();
    let mut cache = KvCache::default();
    let out = bb.prefill(&p, &mut cache, &device)?;
    let logits: Vec<f32> = out.logits.clone().into_data().try_to_vec().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let vocab = c.vocab_size;
    let last = &logits[(p.ids.len() - 1) * vocab..];
    let mut top: Vec<(usize, f32)> = last.iter().copied().enumerate().collect();
    top.sort_by(|x, y| y.1.total_cmp(&x.1));
    println!("prefill {:.2} s; top tokens of the last position:", t.elapsed().as_secs_f64());
    for (id, l) in top.iter().take(5) {
        let s = bb.tokenizer.tokenizer.decode(&[*id as u32], false).unwrap_or_default();
        println!("  {id:>7}  {l:>9.4}  {s:?}");
    }
    if a.generate > 0 {
        let t = Instant::now();
        let ids = bb.greedy(&p, last, a.generate, &mut cache)?;
        let text = bb.tokenizer.tokenizer.decode(&ids, false).unwrap_or_default();
        println!("greedy {} tokens in {:.2} s: {ids:?} {text:?}", ids.len(), t.elapsed().as_secs_f64());
    }
    if let Some(path) = &a.dump {
        let ids: Vec<i64> = p.ids.iter().map(|&i| i as i64).collect();
        let hidden: Vec<f32> = out
            .hidden_states
            .last()
            .context("hidden states")?
            .clone()
            .into_data()
            .try_to_vec()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let (l, d) = (p.ids.len(), c.hidden_size);
        let bytes = |v: &[u8]| v.to_vec();
        let (b_ids, b_logits, b_hidden) = (
            bytes(bytemuck::cast_slice(&ids)),
            bytes(bytemuck::cast_slice(&logits)),
            bytes(bytemuck::cast_slice(&hidden)),
        );
        let mut tensors = HashMap::new();
        tensors.insert("input_ids".to_string(), TensorView::new(Dtype::I64, vec![l], &b_ids)?);
        tensors.insert("logits".to_string(), TensorView::new(Dtype::F32, vec![l, vocab], &b_logits)?);
        tensors.insert("last_hidden_state".to_string(), TensorView::new(Dtype::F32, vec![l, d], &b_hidden)?);
        safetensors::serialize_to_file(tensors, None, path).with_context(|| format!("writing {}", path.display()))?;
        println!("dump: {}", path.display());
    }
    Ok(())
}
