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
    /// The gradient norm became NaN or infinite while the loss was finite: the step is not
    /// applied.
    #[error(
        "the gradient norm is {norm} at step {step} (the loss was finite): training stopped before applying it; the last good checkpoint is {}",
        last_checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none (no checkpoint was written yet)".into())
    )]
    NonFiniteGradient {
        /// Optimizer step.
        step: usize,
        /// The global L2 norm of the step's gradients.
        norm: f64,
        /// What to resume from.
        last_checkpoint: Option<PathBuf>,
    },
    /// The weights hold NaN or infinite values: they are not written as a checkpoint.
    #[error(
        "tensor '{key}' holds non-finite values after step {step}: not checkpointed; the last good checkpoint is {}",
        last_checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none (no checkpoint was written yet)".into())
    )]
    NonFiniteWeights {
        /// The first parameter found with a NaN or infinity.
        key: String,
        /// Optimizer step.
        step: usize,
        /// What to resume from.
        last_checkpoint: Option<PathBuf>,
    },
    /// Another trainer holds the run folder's lock.
    #[error(
        "{} is in use by another trainer{}: two runs in one folder would overwrite each other's checkpoints; wait for it, or choose another output folder",
        dir.display(),
        holder.map(|p| format!(" (pid {p})")).unwrap_or_default()
    )]
    Busy {
        /// The run folder.
        dir: PathBuf,
        /// The holder's process id, as it wrote it into the lock file.
        holder: Option<u32>,
    },
    /// A resumed run asks for settings that would make it differ from the uninterrupted run.
    #[error(
        "resuming {}: these settings differ from the run's train_config.json and would break an exact resume: {}; start a new run to change them",
        dir.display(),
        changes.join(", ")
    )]
    ResumeChanges {
        /// The run folder.
        dir: PathBuf,
        /// `key: saved -> asked`.
        changes: Vec<String>,
    },
    /// The run stopped on an error after writing a checkpoint of the steps done.
    #[error("{source}; the {step} steps done are saved in {} (resume from it once the cause is fixed)", checkpoint.display())]
    Stopped {
        /// Optimizer steps done and saved.
        step: usize,
        /// The checkpoint written.
        checkpoint: PathBuf,
        /// What stopped the run.
        source: Box<TrainError>,
    },
    /// A step on one of several devices failed.
    #[error("multi-device training: {reason}")]
    Parallel {
        /// What the worker reported.
        reason: String,
    },
    /// A fresh run asked in a folder that holds another run's files.
    #[error("{} {}", dir.display(), if earlier.is_empty() { "already holds a training run".to_string() } else { format!("holds {} of an earlier run that wrote no checkpoint", earlier.join(", ")) })]
    RunExists {
        /// The output folder.
        dir: PathBuf,
        /// What an earlier run that wrote no checkpoint left (empty: a run with checkpoints).
        earlier: Vec<String>,
    },
    /// A model folder that is not a Max-V1 checkpoint (no waypoint head).
    #[error("{} has no {file}: it is not a Max-V1 checkpoint (fine-tune it first)", dir.display())]
    NotAPlanner {
        /// The folder.
        dir: PathBuf,
        /// The head file it lacks.
        file: &'static str,
    },
    /// A demo asked to run in a folder it did not make.
    #[error(
        "{} is not empty and was not made by maxv1 demo (no {marker} in it): the demo replaces its model/, text-baseline/ and world/ folders, so it runs only in a new folder or one it made",
        dir.display()
    )]
    NotTheDemosFolder {
        /// The folder.
        dir: PathBuf,
        /// The file that marks a demo's folder.
        marker: &'static str,
    },
    /// A run that does not say what it fine-tunes (no silent default model).
    #[error(
        "no model to train: the configuration's model is unset (a checkpoint folder, a hub id such as Qwen/Qwen2.5-VL-3B-Instruct, or tiny)"
    )]
    NoModel,
    /// The tiny preset asked where a trained model is needed.
    #[error("`tiny` is a preset to train from scratch, not a model to load")]
    TinyIsNotAModel,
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
