//! # maxv1-model
//!
//! Reserved for the Qwen2.5-VL backbone in Burn, the waypoint head and KV-cached generation.
//! This crate has no code yet: it is part of the workspace layout so the crate graph is fixed
//! from the start (see `docs/architecture.md`), and it exports nothing that could be mistaken
//! for a working implementation.
#![deny(missing_docs)]
