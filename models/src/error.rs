//! Typed errors: every failure on user input (paths, files, shapes, values) is one of these,
//! never a panic.
use std::path::PathBuf;

use avp_dataset::DatasetError;

/// Building, running or training a network.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("unknown {what} `{name}` (known: {known})")]
    UnknownName {
        what: &'static str,
        name: String,
        known: String,
    },
    #[error("bad configuration: {0}")]
    BadConfig(String),
    #[error("device `{name}`: {problem}")]
    Device {
        name: String,
        problem: crate::cuda::CudaUnavailable,
    },
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Observation(#[from] ObservationError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("training: {0}")]
    Training(String),
    #[error("the network produced a non-finite action (are the weights damaged?)")]
    NonFiniteOutput,
}

impl ModelError {
    /// Whether the user's input is at fault (a name, configuration, device, path or observation),
    /// for the CLI's exit code 2; everything else is a runtime failure (exit 1).
    pub fn is_bad_input(&self) -> bool {
        match self {
            ModelError::UnknownName { .. }
            | ModelError::BadConfig(_)
            | ModelError::Device { .. }
            | ModelError::Observation(_) => true,
            ModelError::Dataset(e) => e.is_bad_input(),
            // A damaged, hostile or foreign checkpoint is the file's fault, not the system's.
            ModelError::Checkpoint(e) => !matches!(e, CheckpointError::Io { .. }),
            _ => false,
        }
    }
}

/// Saving or loading a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: manifest is not valid: {message}")]
    BadManifest { path: PathBuf, message: String },
    #[error("{path}: checkpoint does not match this code: {message}")]
    Mismatch { path: PathBuf, message: String },
    #[error("{path}: weights are corrupt: {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error("{0}: no checkpoint there")]
    NotFound(PathBuf),
}

/// An observation history handed to the policy.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObservationError {
    #[error("`{field}` has shape {got:?}, expected {expected:?}")]
    Shape {
        field: &'static str,
        got: Vec<i64>,
        expected: Vec<i64>,
    },
    #[error("`{field}` has a non-finite value at flat index {index}")]
    NonFinite { field: &'static str, index: usize },
    #[error("`{field}` needs {expected} values, got {got}")]
    Length {
        field: &'static str,
        got: usize,
        expected: usize,
    },
}
