//! Built-in model presets. `tiny` is a small model of the Qwen2.5-VL architecture (every part of
//! the real one: windowed and full-attention vision blocks, patch merger, GQA decoder with
//! M-RoPE, tied head) initialised at random, for the demo and the tests: it trains on a CPU in
//! minutes. It is written out as an ordinary checkpoint folder, so everything downstream (load,
//! `maxv1 inspect`, training, saving) runs the same code as for Qwen2.5-VL-3B.
//!
//! Its tokenizer is the byte-level BPE with 400 merges and Qwen2.5-VL's special tokens that
//! `tools/qwen_tiny_reference.py` trained for the parity fixtures (the same file is embedded).

use std::path::Path;

use crate::config::QwenVlConfig;
use crate::error::{ModelError, Result};
use crate::export::{SaveDtype, random_weights, save_safetensors};

const TOKENIZER: &str = include_str!("../tests/fixtures/tiny/tied/tokenizer.json");
const TOKENIZER_CONFIG: &str = include_str!("../tests/fixtures/tiny/tied/tokenizer_config.json");

/// `config.json` of the `tiny` preset (transformers 5.x nested form).
pub fn tiny_config_json() -> serde_json::Value {
    serde_json::json!({
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "model_type": "qwen2_5_vl",
        "dtype": "float32",
        "image_token_id": 412,
        "video_token_id": 413,
        "vision_start_token_id": 409,
        "vision_end_token_id": 410,
        "tie_word_embeddings": true,
        "text_config": {
            "model_type": "qwen2_5_vl_text",
            "hidden_size": 128,
            "intermediate_size": 256,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "vocab_size": 512,
            "rms_norm_eps": 1e-6,
            "max_position_embeddings": 2048,
            "bos_token_id": 400,
            "eos_token_id": 402,
            "pad_token_id": 400,
            "hidden_act": "silu",
            // Qwen2.5-VL's 1e6 turns the width section (the slowest six of the 16 frequency
            // pairs) by under 0.002 rad across a 7-token image row, so a model learning from
            // scratch cannot tell the image's columns apart; at 10 it turns by 0.24-0.12 rad a
            // column (docs/synthetic-world.md, "Where the image stands in the prompt").
            "rope_parameters": {"rope_type": "default", "type": "mrope", "rope_theta": 10.0,
                                "mrope_section": [4, 6, 6]}
        },
        "vision_config": {
            "model_type": "qwen2_5_vl_vision",
            "depth": 2,
            "hidden_size": 64,
            "num_heads": 4,
            "intermediate_size": 96,
            "out_hidden_size": 128,
            "patch_size": 14,
            "temporal_patch_size": 2,
            "spatial_merge_size": 2,
            "window_size": 112,
            "fullatt_block_indexes": [1],
            "in_channels": 3,
            "hidden_act": "silu"
        }
    })
}

/// The image budget of the `tiny` preset: a 256x144 synthetic frame becomes 196x112 (8 x 14
/// patches, 28 merged image tokens).
pub const TINY_MAX_PIXELS: u64 = 25_088;

/// Writes the `tiny` preset into `dir` as a checkpoint folder (config, tokenizer, image
/// processor, random f32 weights from `seed`).
pub fn write_tiny(dir: &Path, seed: u64) -> Result<()> {
    let io = |p: &Path, e: std::io::Error| ModelError::BadConfig { path: p.to_path_buf(), reason: e.to_string() };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let text = serde_json::to_string_pretty(&tiny_config_json()).expect("json");
    let cfg = QwenVlConfig::from_json(&text, &dir.join("config.json"))?;
    let write = |name: &str, text: &str| {
        maxv1_durable::write(&dir.join(name), text.as_bytes()).map_err(|e| io(&dir.join(name), e))
    };
    write("config.json", &text)?;
    write("tokenizer.json", TOKENIZER)?;
    write("tokenizer_config.json", TOKENIZER_CONFIG)?;
    write(
        "preprocessor_config.json",
        &serde_json::json!({"min_pixels": 3136, "max_pixels": TINY_MAX_PIXELS, "patch_size": 14, "merge_size": 2,
                            "temporal_patch_size": 2})
        .to_string(),
    )?;
    save_safetensors(&dir.join("model.safetensors"), &random_weights(&cfg, seed), SaveDtype::F32)
}

/// `config.json` of the mid-size random model of the speed benches (vision 8 blocks x 512,
/// LLM 8 layers x 1024 with 16 heads, 2 KV heads and MLP 2816, the tiny vocabulary):
/// `tools/torch_speed.py --size mid` builds the same model in PyTorch.
pub fn mid_config_json() -> serde_json::Value {
    let mut cfg = tiny_config_json();
    let t = &mut cfg["text_config"];
    t["hidden_size"] = 1024.into();
    t["intermediate_size"] = 2816.into();
    t["num_hidden_layers"] = 8.into();
    t["num_attention_heads"] = 16.into();
    t["num_key_value_heads"] = 2.into();
    t["rope_parameters"] = serde_json::json!({"rope_type": "default", "type": "mrope", "rope_theta": 1_000_000.0,
                                              "mrope_section": [8, 12, 12]});
    let v = &mut cfg["vision_config"];
    v["depth"] = 8.into();
    v["hidden_size"] = 512.into();
    v["num_heads"] = 8.into();
    v["intermediate_size"] = 1368.into();
    v["out_hidden_size"] = 1024.into();
    v["fullatt_block_indexes"] = serde_json::json!([3, 7]);
    cfg
}

/// The image budget of the mid-size model: a 448x252 image stays 448x252 (18 x 32 patches).
pub const MID_MAX_PIXELS: u64 = 112_896;

/// Writes the mid-size random model (bench only: it trains nothing useful) into `dir`.
pub fn write_mid(dir: &Path, seed: u64) -> Result<()> {
    write_tiny(dir, seed)?;
    let io = |p: &Path, e: std::io::Error| ModelError::BadConfig { path: p.to_path_buf(), reason: e.to_string() };
    let text = serde_json::to_string_pretty(&mid_config_json()).expect("json");
    let cfg = QwenVlConfig::from_json(&text, &dir.join("config.json"))?;
    maxv1_durable::write(&dir.join("config.json"), text.as_bytes()).map_err(|e| io(&dir.join("config.json"), e))?;
    let pp = dir.join("preprocessor_config.json");
    let budget = serde_json::json!({"min_pixels": 3136, "max_pixels": MID_MAX_PIXELS}).to_string();
    maxv1_durable::write(&pp, budget.as_bytes()).map_err(|e| io(&pp, e))?;
    save_safetensors(&dir.join("model.safetensors"), &random_weights(&cfg, seed), SaveDtype::F32)
}

/// The speed benches' pair: `tiny` or `mid` written into `dir`, and the 448x252 test image both
/// are fed (a deterministic pattern; the content does not matter for timing).
pub fn bench_model(name: &str, dir: &Path) -> Result<image::RgbImage> {
    match name {
        "tiny" => write_tiny(dir, 0)?,
        "mid" => write_mid(dir, 0)?,
        other => return Err(ModelError::BadConfig { path: dir.to_path_buf(), reason: format!("no preset '{other}'") }),
    }
    Ok(image::RgbImage::from_fn(448, 252, |x, y| image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 7) as u8])))
}
