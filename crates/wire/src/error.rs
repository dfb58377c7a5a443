//! herd-wire's error type.

use thiserror::Error;

/// What a conversion or a connection can fail with.
#[derive(Debug, Error)]
pub enum WireError {
    /// A protocol message whose field is missing, malformed or inconsistent.
    #[error("{field}: {detail}")]
    Field {
        /// The field's name, e.g. `observations` or `policy.action_space`.
        field: String,
        /// What is wrong with it.
        detail: String,
    },
    /// The learner could not be reached (the address and the cause).
    #[error("{url}: {detail}")]
    Connect {
        /// The URL that was dialled.
        url: String,
        /// Why it failed (invalid URL, TLS, connection refused, …).
        detail: String,
    },
    /// A file the connector needs (a CA certificate) could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// An error from herd-core (an invalid space or spec).
    #[error(transparent)]
    Core(#[from] herd_core::HerdError),
}

impl WireError {
    /// A [`WireError::Field`] for a message field.
    pub fn field(field: impl Into<String>, detail: impl Into<String>) -> Self {
        WireError::Field { field: field.into(), detail: detail.into() }
    }
}

/// `Result` with [`WireError`].
pub type Result<T, E = WireError> = std::result::Result<T, E>;
