//! # maxv1-model
//!
//! The Max-V1 model: the Qwen2.5-VL backbone in Burn, numerically equal to transformers, and the
//! waypoint formulation on top of it. The parts that turn an image and a prompt into model
//! inputs, each matching transformers exactly:
//!
//! - [`preprocess`]: the image processor (smart_resize, Pillow-exact BICUBIC resize, CLIP
//!   normalisation, patchify into `pixel_values [N, 1176]` and `image_grid_thw`);
//! - [`config`]: the checkpoint's `config.json` in the hub's flat and transformers 5.x's nested
//!   forms;
//! - [`chat`]: the checkpoint's tokenizer and chat template, image-pad expansion and the
//!   waypoint placeholder token;
//! - [`hub`]: `--model` as a folder, `tiny` or a hub id found in (or downloaded into) the
//!   HuggingFace cache;
//! - [`positions`]: the vision tower's window index and segment boundaries, its 2-D rotary
//!   position ids, and the language model's 3-D M-RoPE position ids with the rope delta
//!   (`get_rope_index`).
//!
//! - [`device`]: the backend (flex, ndarray, wgpu, cuda), device and precision chosen at run time;
//! - [`blas`]: inference's large f32 products through a system BLAS opened at run time (opt-in);
//! - [`weights`]: checkpoint tensors (single file or shards, both key spellings, bf16 / f32);
//! - [`attention`]: attention within segments (vision windows, images) and causal attention,
//!   in bounded blocks of scores;
//! - `fused`: RMSNorm, SwiGLU's gate and attention's softmax as one pass each on flex, forward and
//!   backward;
//! - [`layers`]: RMSNorm, the SwiGLU MLP and rotary helpers both towers share;
//! - [`vision`]: the Qwen2.5-ViT vision tower in Burn;
//! - [`text`]: the Qwen2 decoder with M-RoPE, GQA and a KV cache;
//! - [`qwen_vl`]: the module tree of the whole model, fields nested as transformers' modules;
//! - [`keys`]: module paths as checkpoint keys, the one walk behind loading, saving and LoRA;
//! - [`backbone`]: a checkpoint folder behind one API (prepare, prefill, greedy decoding);
//! - [`planner`]: Max-V1 itself: waypoint tokens, the waypoint head, teacher-forced and
//!   KV-cached waypoint decoding, the text baseline, RGB-D input;
//! - [`export`]: writing checkpoints back in the HF layout (f32 or bf16), random initialisation;
//! - [`presets`]: the built-in `tiny` model of the demo and the tests;
//! - [`huge_pages`]: the system allocator with 2 MiB pages for large blocks.
//!
//! ```
//! use maxv1_model::preprocess::smart_resize;
//! assert_eq!(smart_resize(480, 640, 28, 3136, 12_845_056).unwrap(), (476, 644));
//! ```
#![deny(missing_docs)]

pub mod attention;
pub mod backbone;
pub mod blas;
pub mod chat;
pub mod config;
pub mod device;
pub mod error;
pub mod export;
mod fused;
pub mod hub;
pub mod huge_pages;
pub mod keys;
pub mod layers;
pub mod planner;
pub mod positions;
pub mod preprocess;
pub mod presets;
mod product;
pub mod qwen_vl;
pub mod text;
pub mod vision;
pub mod weights;

#[cfg(test)]
mod test_support;

pub use error::{ModelError, Result};
