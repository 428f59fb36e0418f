//! The error type of `maxv1-train`.

use std::path::{Path, PathBuf};

/// Everything that stops a training or prediction run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A configuration value no run can use.
    #[error("configuration{}: {reason}", path.as_ref().map(|p| format!(" {}", p.display())).unwrap_or_default())]
    Config {
        /// The file, when read from one.
        path: Option<PathBuf>,
        /// What is wrong.
        reason: String,
    },
    /// A file that cannot be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A sample whose image or prompt cannot be turned into model input.
    #[error("sample {token} ({path}): {reason}")]
    Sample {
        /// Sample token.
        token: String,
        /// Its image.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A checkpoint that cannot be resumed from.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The folder.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The loss became NaN or infinite.
    #[error(
        "the loss is {loss} at step {step}: training stopped; the last good checkpoint is {}",
        last_checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none (no checkpoint was written yet)".into())
    )]
    Diverged {
        /// Optimizer step.
        step: usize,
        /// The loss.
        loss: f64,
        /// What to resume from.
        last_checkpoint: Option<PathBuf>,
    },
    /// A step on one of several devices failed.
    #[error("multi-device training: {reason}")]
    Parallel {
        /// What the worker reported.
        reason: String,
    },
    /// From the model crate.
    #[error(transparent)]
    Model(#[from] maxv1_model::ModelError),
    /// From the data crate.
    #[error(transparent)]
    Data(#[from] maxv1_data::DataError),
    /// From the eval crate.
    #[error(transparent)]
    Eval(#[from] maxv1_eval::EvalError),
}

impl TrainError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> TrainError {
        TrainError::Io { path: path.to_path_buf(), source }
    }
}

/// Result alias of this crate.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
