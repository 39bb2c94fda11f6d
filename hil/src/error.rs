//! The bench's errors: bad input (exit code 2) or a failure while running (exit code 1).

use std::path::PathBuf;

use avp_dataset::DatasetError;

/// Everything a bench command can fail with.
#[derive(Debug, thiserror::Error)]
pub enum HilError {
    /// The user asked for something impossible (exit code 2).
    #[error("{0}")]
    BadInput(String),
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// The dataset layer failed.
    #[error("dataset: {0}")]
    Dataset(#[from] DatasetError),
    /// Anything else that went wrong while running.
    #[error("{0}")]
    Runtime(String),
}

impl HilError {
    /// The process exit code for this error: 2 for bad input, 1 otherwise.
    pub fn exit_code(&self) -> u8 {
        match self {
            HilError::BadInput(_) => 2,
            HilError::Dataset(e) if e.is_bad_input() => 2,
            _ => 1,
        }
    }

    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        HilError::Io {
            path: path.into(),
            message: e.to_string(),
        }
    }
}

impl From<avp_host::figure::DrawError> for HilError {
    fn from(e: avp_host::figure::DrawError) -> Self {
        HilError::Runtime(e.to_string())
    }
}
