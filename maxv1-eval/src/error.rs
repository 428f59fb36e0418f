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
        "predictions and ground truth do not match: {unmatched} predictions without ground truth, {duplicates} duplicates, {missing} ground-truth samples without prediction (first: {example})"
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
    /// An index whose records are in different trajectory frames.
    #[error("the ground truth mixes ego-frame and lidar-frame records")]
    MixedFrames,
    /// The collision rate asked of an index that is not in the ego frame.
    #[error("the collision rate needs an ego-frame index; this one is in the {frame} frame")]
    CollisionNeedsEgoFrame {
        /// The index's frame.
        frame: String,
    },
    /// Nothing left to evaluate.
    #[error("no sample to evaluate: {gt} ground-truth samples, {joined} joined predictions ({failed} failed)")]
    Empty {
        /// Ground-truth samples.
        gt: usize,
        /// Samples with a prediction.
        joined: usize,
        /// Of them, unparsable answers.
        failed: usize,
    },
    /// Pictures of an index that holds several datasets.
    #[error("the index mixes datasets ('{first}' and '{other}'): draw one at a time")]
    MixedDatasets {
        /// The first record's dataset.
        first: maxv1_data::Dataset,
        /// Another one.
        other: maxv1_data::Dataset,
    },
    /// A camera placement outside what a car's camera can be.
    #[error("{option} = {value} m is outside {bound}")]
    RigOutOfRange {
        /// `camera_height` or `camera_ahead`.
        option: &'static str,
        /// The value given.
        value: f64,
        /// The range it must be in.
        bound: &'static str,
    },
    /// A dataset whose camera height above the road is not published (RobotCar).
    #[error("{} publishes no camera height above the road: its pictures need one (metres)", dataset.title())]
    CameraHeightNeeded {
        /// The dataset.
        dataset: maxv1_data::Dataset,
    },
    /// A sample whose camera cannot be placed for its picture.
    #[error("sample {token}: {reason}")]
    NoCamera {
        /// Sample token (or frame id).
        token: String,
        /// Why: not in the tables, no camera matrix, too few road points, an unexpected width.
        reason: String,
    },
    /// A VoD frame whose LiDAR sees too little road to estimate the camera height.
    #[error("VoD frame {token}: {} has too few road points 4-25 m ahead to estimate the camera height", lidar.display())]
    NoRoadPoints {
        /// The frame.
        token: String,
        /// Its point cloud.
        lidar: PathBuf,
    },
    /// A picture or plot that could not be written.
    #[error("writing {path}: {source}")]
    Image {
        /// The file.
        path: PathBuf,
        /// What the encoder reported.
        #[source]
        source: image::ImageError,
    },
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
