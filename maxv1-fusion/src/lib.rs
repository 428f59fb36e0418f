//! # maxv1-fusion
//!
//! Reserved for LiDAR-to-camera depth projection (paper Algorithm 1) and RGB-D images.
//! This crate has no code yet: it is part of the workspace layout so the crate graph is fixed
//! from the start (see `docs/architecture.md`), and it exports nothing that could be mistaken
//! for a working implementation.
#![deny(missing_docs)]
