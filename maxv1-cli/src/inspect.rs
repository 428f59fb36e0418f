//! `maxv1 inspect`: load a Qwen2.5-VL checkpoint, run one image + prompt, show what came out.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use maxv1_model::backbone::{Backbone, PrefillReadout};
use maxv1_model::text::KvCache;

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
        "{} from {} in {:.2} s on {} ({}{}): {:.3} B parameters; LLM {} layers x {} (heads {}, kv {}, head_dim {}), vocab rows {}, {} head; ViT {} blocks x {} (full attention {:?})",
        bb.config.model_type,
        a.model.display(),
        t.elapsed().as_secs_f64(),
        placement.backend,
        placement.precision,
        maxv1_model::blas::opened().map(|b| format!(", products through {}", b.name)).unwrap_or_default(),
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
    // Loading checked the tensors; reading them now keeps the prefill's time its own.
    let t = Instant::now();
    maxv1_model::weights::materialize(&bb.vlm);
    println!("weights read from the checkpoint in {:.2} s", t.elapsed().as_secs_f64());
    println!("chat template: {}", bb.tokenizer.template_source());
    let image = maxv1_data::camera_image::read_rgb(&a.image)?;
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
    let read = PrefillReadout::read(&p, &out, &bb.config)?;
    println!("prefill {:.2} s; top tokens of the last position:", t.elapsed().as_secs_f64());
    for (id, l) in read.top(5) {
        let s = bb.tokenizer.tokenizer.decode(&[id], false).unwrap_or_default();
        println!("  {id:>7}  {l:>9.4}  {s:?}");
    }
    if a.generate > 0 {
        let t = Instant::now();
        let ids = bb.greedy(&p, read.last_logits(), a.generate, &mut cache)?;
        let text = bb.tokenizer.tokenizer.decode(&ids, false).unwrap_or_default();
        println!("greedy {} tokens in {:.2} s: {ids:?} {text:?}", ids.len(), t.elapsed().as_secs_f64());
    }
    if let Some(path) = &a.dump {
        read.save(path)?;
        println!("dump: {}", path.display());
    }
    Ok(())
}
