//! herd-core's one error type. Every variant names the operation (or environment) that failed
//! and the values or shapes involved, so a message is actionable without a debugger.

use thiserror::Error;

/// Everything herd-core can fail with.
///
/// The fields of each variant are what its message prints (the environment or operation, the
/// values involved), so they are not documented one by one.
#[allow(missing_docs)]
#[derive(Debug, Error)]
pub enum HerdError {
    /// `make` was asked for an environment id that is not registered.
    #[error("unknown environment id {id:?}; registered ids: {known}")]
    UnknownEnv { id: String, known: String },

    /// An environment id registered twice.
    #[error("environment id {id:?} is already registered")]
    DuplicateEnv { id: String },

    /// A space herd cannot train on (Dict, Tuple, Text, Graph, …), or one that does not fit
    /// its use; `hint` says what to do instead.
    #[error("{env}: unsupported {role} space {space}: {hint}")]
    UnsupportedSpace { env: String, role: &'static str, space: String, hint: String },

    /// An environment failed while it was made, reset or stepped (for the Gymnasium bridge:
    /// the Python exception with its traceback). Not a transient fault: the actor stops.
    #[error("environment {env}: {message}")]
    EnvFailed { env: String, message: String },

    /// A vectorised environment's state could not be captured or restored.
    #[error("environment snapshot: {0}")]
    Snapshot(String),

    /// A discrete action outside `0..n`.
    #[error("{env}: action {action} is outside the action space Discrete({n})")]
    ActionOutOfRange { env: &'static str, action: i64, n: usize },

    /// A continuous action (or a batch of them) of the wrong length.
    #[error("{env}: expected an action of length {expected}, got {got}")]
    ActionLength { env: &'static str, expected: usize, got: usize },

    /// A discrete action given to a continuous environment or the other way round.
    #[error("{env}: the action space is {expected} but a {got} action was given")]
    ActionKind { env: &'static str, expected: &'static str, got: &'static str },

    /// A NaN or infinite continuous action component.
    #[error("{env}: action component {index} is not finite ({value})")]
    NonFiniteAction { env: &'static str, index: usize, value: f32 },

    /// `set_state` with the wrong number of components.
    #[error("{env}: a state has {expected} components ({layout}), got {got}")]
    StateLength { env: &'static str, expected: usize, got: usize, layout: &'static str },

    /// Inputs of an operation whose shapes do not agree.
    #[error("{op}: shape mismatch: {detail}")]
    Shape { op: &'static str, detail: String },

    /// A parameter outside its allowed range (a discount above 1, a negative clip, ...).
    #[error("{op}: invalid parameter {name} = {value}: {allowed}")]
    InvalidParameter { op: &'static str, name: &'static str, value: String, allowed: &'static str },

    /// The gradients of a loss are NaN or infinite (finite but extreme inputs can overflow
    /// them); the optimiser skipped the update and left the parameters as they were.
    #[error(
        "{op}: the gradient norm is {grad_norm}: the loss produced NaN or infinite gradients; the update was skipped"
    )]
    NonFiniteGradients { op: &'static str, grad_norm: f64 },

    /// A saved policy, optimiser or normaliser that does not match what loads it.
    #[error("{path}: {detail}")]
    Format { path: String, detail: String },

    /// File system errors, with the path.
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },

    /// An error from Candle's tensor operations.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// `Result` with [`HerdError`].
pub type Result<T, E = HerdError> = std::result::Result<T, E>;

impl HerdError {
    /// A [`HerdError::Shape`] for `op`.
    pub fn shape(op: &'static str, detail: impl Into<String>) -> Self {
        HerdError::Shape { op, detail: detail.into() }
    }

    /// A [`HerdError::Format`] for the file at `path`.
    pub fn format(path: impl Into<String>, detail: impl Into<String>) -> Self {
        HerdError::Format { path: path.into(), detail: detail.into() }
    }
}
