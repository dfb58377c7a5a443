//! herd-learner's error type.

use thiserror::Error;

/// Everything the learner can fail with.
#[derive(Debug, Error)]
pub enum LearnerError {
    /// An invalid configuration (the message names the key and the allowed values).
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A checkpoint that cannot be written or read.
    #[error("checkpoint {path}: {detail}")]
    Checkpoint { path: String, detail: String },
    /// File system errors, with the path.
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// Serving or connecting failed.
    #[error("transport: {0}")]
    Transport(String),
    /// An error from herd-core (tensor maths, policies, files).
    #[error(transparent)]
    Core(#[from] herd_core::HerdError),
}

impl From<candle_core::Error> for LearnerError {
    fn from(e: candle_core::Error) -> Self {
        LearnerError::Core(e.into())
    }
}

/// `Result` with [`LearnerError`].
pub type Result<T, E = LearnerError> = std::result::Result<T, E>;

/// An I/O error with its path.
pub fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io { path: path.display().to_string(), source }
}
