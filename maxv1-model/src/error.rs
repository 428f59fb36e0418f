//! The error type of `maxv1-model`.

use std::path::PathBuf;

/// Everything that can go wrong while preparing model inputs.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// An image the processor cannot take.
    #[error("image of {height}x{width}: {reason}")]
    BadImage {
        /// Height (px).
        height: u32,
        /// Width (px).
        width: u32,
        /// What is wrong.
        reason: String,
    },
    /// A configuration file that cannot be read.
    #[error("{path}: {reason}")]
    BadConfig {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A backend, device or precision this build or machine cannot give.
    #[error("{0}")]
    Backend(String),
    /// A hub model that cannot be found in the cache or downloaded.
    #[error("hub model {id}@{revision}: {reason}")]
    Hub {
        /// `org/name`.
        id: String,
        /// Branch, tag or commit.
        revision: String,
        /// What failed, and what to do.
        reason: String,
    },
    /// A chat template that does not compile or render.
    #[error("chat template {origin}: {reason}")]
    Template {
        /// Where it came from (a file, a file and key, or the built-in one).
        origin: String,
        /// What is wrong, or the bound it broke.
        reason: String,
    },
    /// A tensor the architecture needs is not in the checkpoint.
    #[error("{}: no tensor '{key}'{}", .origin.display(), expected_shape(.expected))]
    MissingTensor {
        /// The key (hub spelling).
        key: String,
        /// The checkpoint folder or file.
        origin: PathBuf,
        /// The shape the configuration implies, when known.
        expected: Option<Vec<usize>>,
    },
    /// Several tensors the architecture needs are not in the checkpoint: all of them, with the
    /// shapes the configuration implies.
    #[error(
        "{}: {} tensors the architecture of config.json needs are missing, first '{}' (expected shape {:?}): {}{}",
        .origin.display(),
        .keys.len(),
        .keys[0].0,
        .keys[0].1,
        .keys.iter().take(8).map(|k| k.0.clone()).collect::<Vec<_>>().join(", "),
        if .keys.len() > 8 { ", ..." } else { "" }
    )]
    MissingTensors {
        /// The checkpoint folder or file.
        origin: PathBuf,
        /// Every missing key (hub spelling) with its expected shape (at least two).
        keys: Vec<(String, Vec<usize>)>,
    },
    /// Checkpoint tensors the architecture of `config.json` does not have.
    #[error(
        "{}: {} checkpoint tensor(s) that the architecture of config.json does not have, first '{}' ({}{})",
        .origin.display(),
        .keys.len(),
        .keys[0],
        .keys.iter().take(8).cloned().collect::<Vec<_>>().join(", "),
        if .keys.len() > 8 { ", ..." } else { "" }
    )]
    UnusedTensors {
        /// The checkpoint folder.
        origin: PathBuf,
        /// Every unused key (at least one).
        keys: Vec<String>,
    },
    /// A tensor of another shape than the configuration implies.
    #[error("{}: tensor '{key}' has shape {found:?}, expected {expected:?}", .file.display())]
    ShapeMismatch {
        /// The key.
        key: String,
        /// The safetensors file holding it.
        file: PathBuf,
        /// Its shape in the file.
        found: Vec<usize>,
        /// The shape the configuration implies.
        expected: Vec<usize>,
    },
    /// A tensor that cannot be read as stored: a dtype other than bf16 and f32, bytes that do
    /// not fill its shape, a 2-D view of a tensor that is not 2-D, a tensor read twice.
    #[error("{}: tensor '{key}' {reason}", .file.display())]
    BadTensor {
        /// The key.
        key: String,
        /// The safetensors file holding it.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The tokenizer failed to encode or decode.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// Prompt text (a description or instruction) that holds a special token as text.
    #[error(
        "the prompt holds the special token '{token}' as text (from a description or instruction?): it would be read as that token; remove it"
    )]
    SpecialTokenInPrompt {
        /// The token.
        token: String,
    },
    /// Token ids and image grids that do not fit together.
    #[error("prompt and images do not match: {0}")]
    PromptImages(String),
    /// A regression sample whose answer is not the 10 waypoint placeholders.
    #[error("a regression sample ends with 10 waypoint placeholders; this one has {answer_tokens} answer tokens")]
    NotWaypointSample {
        /// Tokens after the prompt.
        answer_tokens: usize,
    },
    /// Placeholders run over a prompt cache that is not their sample's prompt.
    #[error("a prompt cache of {cached} tokens for a sample whose prompt has {prompt}")]
    PromptCache {
        /// Tokens in the cache.
        cached: usize,
        /// Tokens in the sample's prompt.
        prompt: usize,
    },
    /// Packed sequences whose rows, positions or cache do not agree.
    #[error("a packed pass: {0}")]
    Pack(String),
    /// A text-baseline training sample without an answer.
    #[error("a text-baseline training sample needs an answer")]
    MissingAnswer,
    /// A decoded waypoint that is not finite (a diverged model).
    #[error("waypoint {step} is not finite: {value:?}")]
    NonFinite {
        /// Its step (1-based).
        step: usize,
        /// Its values.
        value: Vec<f32>,
    },
    /// Tensor values that could not be read back from the device.
    #[error("reading {what} back from the device: {reason}")]
    Readback {
        /// What was read.
        what: String,
        /// The backend's error.
        reason: String,
    },
}

fn expected_shape(shape: &Option<Vec<usize>>) -> String {
    shape.as_ref().map(|s| format!(" (expected shape {s:?})")).unwrap_or_default()
}

/// Result alias of this crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
