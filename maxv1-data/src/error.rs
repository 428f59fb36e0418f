//! The one error type of `maxv1-data`: every variant names the file, table, token or row at fault.

use std::path::PathBuf;

/// Everything that can go wrong while reading or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A table file of the version folder does not exist.
    #[error("missing nuScenes table '{table}': {path} does not exist")]
    MissingTable {
        /// Table name, e.g. `sample_data`.
        table: &'static str,
        /// Where it was looked for.
        path: PathBuf,
    },
    /// A file is not valid JSON or does not match the table's schema.
    #[error("malformed JSON in {path} at line {line}, column {column}: {message}")]
    MalformedJson {
        /// The file.
        path: PathBuf,
        /// 1-based line of the error.
        line: usize,
        /// 1-based column of the error.
        column: usize,
        /// What serde_json reported.
        message: String,
    },
    /// A record refers to a token that is not in the table it should be in.
    #[error("dangling token: {from} refers to {table} token '{token}', which is not in {table}.json")]
    DanglingToken {
        /// The table that should hold the token.
        table: &'static str,
        /// The token.
        token: String,
        /// The record and field that refer to it, e.g. `sample_data 'ab..'.ego_pose_token`.
        from: String,
    },
    /// A `prev`/`next` chain or a scene's sample list is inconsistent.
    #[error("broken chain in scene '{scene}' at sample '{token}': {reason}")]
    BrokenChain {
        /// Scene name.
        scene: String,
        /// The sample where the chain breaks.
        token: String,
        /// What is wrong.
        reason: String,
    },
    /// A sample has no keyframe for a channel the index needs.
    #[error("sample '{sample}' has no keyframe sample_data for channel {channel}")]
    MissingKeyframe {
        /// Sample token.
        sample: String,
        /// Sensor channel, e.g. `CAM_FRONT`.
        channel: &'static str,
    },
    /// A record holds a value that cannot be used (zero quaternion, bad intrinsics, ...).
    #[error("invalid value in {table} '{token}', field {field}: {reason}")]
    InvalidRecord {
        /// Table name.
        table: &'static str,
        /// Record token.
        token: String,
        /// Field name.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A point cloud file whose length is not a whole number of points.
    #[error("corrupt point cloud {path}: {len} bytes is not a multiple of {record} bytes ({fields} x f32 per point)")]
    BadPointCloud {
        /// The file.
        path: PathBuf,
        /// Its length in bytes.
        len: u64,
        /// Bytes per point.
        record: usize,
        /// f32 fields per point.
        fields: usize,
    },
    /// An image file that cannot be opened or decoded.
    #[error("unreadable image {path}: {message}")]
    BadImage {
        /// The file.
        path: PathBuf,
        /// What the decoder reported.
        message: String,
    },
    /// A data file referenced by a table is missing.
    #[error("missing file {path} (referenced by {table} '{token}')")]
    MissingFile {
        /// The file.
        path: PathBuf,
        /// The table that references it.
        table: &'static str,
        /// The referencing record.
        token: String,
    },
    /// A split that selects no scene of the loaded version.
    #[error("split '{split}' selects none of the {present} scenes in {version}")]
    EmptySplit {
        /// Split name.
        split: String,
        /// Version folder.
        version: String,
        /// How many scenes the version has.
        present: usize,
    },
    /// A CSV/JSONL file with a bad row or header.
    #[error("{path}: {reason}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong (row, column).
        reason: String,
    },
    /// An option's value outside what it can be.
    #[error("{option} = {value}: {expected}")]
    OutOfRange {
        /// The option, as its configuration field is named (`frame_rate`, `samples_per_scene`).
        option: &'static str,
        /// The value given.
        value: String,
        /// What it must be.
        expected: String,
    },
    /// Two options that need each other, one given without the other.
    #[error("{option} needs {needs}")]
    Conflict {
        /// The option given.
        option: &'static str,
        /// The option it needs.
        needs: &'static str,
    },
    /// A folder that would be overwritten while overwriting is off.
    #[error("{path} already exists")]
    Exists {
        /// The folder.
        path: PathBuf,
    },
    /// A dataroot whose version folder cannot be chosen alone: none or several hold a `scene.json`.
    #[error("{} in {dataroot}", if found.is_empty() { "no version folder with a scene.json".to_string() } else { format!("several version folders ({})", found.join(", ")) })]
    NoSingleVersion {
        /// The dataroot.
        dataroot: PathBuf,
        /// The version folders found.
        found: Vec<String>,
    },
    /// A View-of-Delft pose file without the pose the index reads.
    #[error("{path}: no {} object", poses.key())]
    MissingPose {
        /// The pose file.
        path: PathBuf,
        /// The poses asked for.
        poses: crate::vod::VodPoses,
    },
    /// Something this host cannot do.
    #[error("unsupported here: {0}")]
    Unsupported(&'static str),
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
pub type Result<T, E = DataError> = std::result::Result<T, E>;

impl DataError {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io { path: path.into(), source }
    }

    /// Wraps a serde_json error with the path of the file.
    pub fn json(path: impl Into<PathBuf>, e: &serde_json::Error) -> Self {
        DataError::MalformedJson { path: path.into(), line: e.line(), column: e.column(), message: e.to_string() }
    }
}
