//! # maxv1-train
//!
//! Fine-tuning Max-V1 and running it: the part of the workspace that drives the data, model,
//! loss and eval crates together.
//!
//! - [`config`]: every setting of a run (TOML / JSON file, defaults of the paper);
//! - [`examples`]: index records to model inputs (RGB or RGB-D), loaded in parallel ahead of
//!   the training thread;
//! - [`scheduled_sampling`]: the two-pass input mixing with probability p_ss;
//! - [`augment`]: left-right mirroring of training draws (off by default);
//! - [`micro_batch`]: one micro-batch's loss and its forward and backward pass (used by the
//!   single-device step and the parallel workers alike);
//! - [`adamw`]: Burn's AdamW, its resumed moments put on their parameter's device and type;
//! - [`trainer`]: the loop (balanced sampling, L2 distance loss or cross-entropy, AdamW,
//!   global-norm clipping, validation, `metrics.jsonl`, loss curve);
//! - [`gradients`]: a step's gradients (on one device or sharded), global-norm clipping;
//! - [`parallel`]: data parallelism over several devices (Burn's multi-device train step);
//! - [`lora`]: LoRA adapters (Burn's own) with ids and initialisation that resume exactly;
//! - [`checkpoint`]: durable checkpoints that resume exactly;
//! - [`run_lock`]: one trainer per run folder;
//! - [`predict`]: a trained model opened for inference, batched into maxv1-eval's prediction
//!   records;
//! - [`demo`]: the main job on the synthetic world, end to end (`maxv1 demo`);
//! - [`tensorboard`]: the run's curves as TensorBoard event files.
#![deny(missing_docs)]

pub mod adamw;
pub mod augment;
pub mod checkpoint;
pub mod config;
pub mod demo;
pub mod error;
pub mod examples;
pub mod gradients;
pub mod lora;
pub mod micro_batch;
pub mod parallel;
pub mod predict;
pub mod run_lock;
pub mod scheduled_sampling;
pub mod tensorboard;
pub mod trainer;

pub use error::{Result, TrainError};
