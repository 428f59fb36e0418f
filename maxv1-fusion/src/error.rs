//! The error type of `maxv1-fusion`: each variant names the file, sample or matrix at fault.

use std::path::PathBuf;

/// Everything that can go wrong while projecting a sweep.
#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    /// A point cloud, table or image error from the data crate (names the file or token).
    #[error(transparent)]
    Data(#[from] maxv1_data::DataError),
    /// A camera matrix that is not a pinhole projection.
    #[error("invalid camera intrinsics{context}: {reason}")]
    InvalidIntrinsics {
        /// Where the matrix came from (" of sample ..."), or empty.
        context: String,
        /// What is wrong.
        reason: String,
    },
    /// An extrinsic that is not a rigid transform (singular, scaled, sheared or non-finite).
    #[error("non-invertible pose{context}: {reason}")]
    NonInvertiblePose {
        /// Where the pose came from.
        context: String,
        /// What is wrong.
        reason: String,
    },
    /// An image size no camera has: a depth map of it could not be allocated.
    #[error("image size {width}x{height}{context} is over {max} px a side")]
    ImageTooLarge {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// The bound.
        max: u32,
        /// Where the size came from.
        context: String,
    },
    /// A zero-size output image.
    #[error("zero-size image ({width}x{height}){context}")]
    ZeroSizeImage {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Where the size came from.
        context: String,
    },
    /// RGB and depth of different sizes.
    #[error("RGB image is {rgb:?} but the depth map is {depth:?}")]
    SizeMismatch {
        /// RGB (width, height).
        rgb: (u32, u32),
        /// Depth (width, height).
        depth: (u32, u32),
    },
    /// An I/O error on a named file.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What happened.
        message: String,
    },
}

/// Result alias of this crate.
pub type Result<T, E = FusionError> = std::result::Result<T, E>;
