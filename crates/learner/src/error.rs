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
    Checkpoint {
        /// The checkpoint (or file in it).
        path: String,
        /// What is wrong.
        detail: String,
    },
    /// File system errors, with the path.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// Serving failed (binding the address, TLS setup, the server itself).
    #[error("transport: {0}")]
    Transport(String),
    /// Rollouts that cannot form one batch (none, or of different lengths): a trainer bug.
    #[error("batch: {0}")]
    Batch(String),
    /// A replay buffer holding the other kind of actions than the algorithm needs.
    #[error("replay: {0}")]
    Replay(String),
    /// The trainer thread panicked (a bug: its message is in the log above).
    #[error("the trainer thread panicked")]
    TrainerPanicked,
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
