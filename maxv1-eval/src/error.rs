//! The error type of `maxv1-eval`: every variant names the file, line or sample token at fault.

use std::path::PathBuf;

/// Everything that can go wrong while reading predictions or computing a report.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A prediction line that is not valid JSON or misses a field.
    #[error("{path}:{line}: {reason}")]
    BadPrediction {
        /// The prediction file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// Predictions and ground truth do not match one-to-one.
    #[error(
        "predictions and ground truth do not match: {unmatched} predictions without ground truth, {duplicates} duplicates, {missing} ground-truth samples without prediction (first: {example}); pass --allow-missing to evaluate the intersection"
    )]
    Join {
        /// Predictions whose token is not in the ground truth.
        unmatched: usize,
        /// Tokens predicted more than once.
        duplicates: usize,
        /// Ground-truth samples with no prediction.
        missing: usize,
        /// One offending token.
        example: String,
    },
    /// Inputs that cannot be evaluated together (mixed frames, collision on a lidar-frame index).
    #[error("{0}")]
    Invalid(String),
    /// Nothing left to evaluate.
    #[error("no sample to evaluate: {0}")]
    Empty(String),
    /// An error from the data crate (index, tables, images).
    #[error(transparent)]
    Data(#[from] maxv1_data::DataError),
    /// An I/O error on a named file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

/// Result alias of this crate.
pub type Result<T, E = EvalError> = std::result::Result<T, E>;

impl EvalError {
    /// Wraps an I/O error with its path.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EvalError::Io { path: path.into(), source }
    }
}
