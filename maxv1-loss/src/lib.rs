//! # maxv1-loss
//!
//! Reserved for the L2 distance loss on waypoints and the cross-entropy of the text baseline.
//! This crate has no code yet: it is part of the workspace layout so the crate graph is fixed
//! from the start (see `docs/architecture.md`), and it exports nothing that could be mistaken
//! for a working implementation.
#![deny(missing_docs)]
