//! herd-actor's error type. A session that fails with one of these is retried (with backoff)
//! unless [`ActorError::is_fatal`] says retrying cannot help: the environment cannot be built
//! or failed (a Python exception), or the learner refused this actor's environment.

use thiserror::Error;

/// Everything an actor can fail with.
#[derive(Debug, Error)]
pub enum ActorError {
    /// Connecting, or a message of the learner that does not convert.
    #[error(transparent)]
    Wire(#[from] herd_wire::WireError),
    /// A call to the learner failed (the call and the status it got).
    #[error("{call}: {status}")]
    Call {
        /// `join`, `watch weights`, `stream rollouts`, `rollout stream`.
        call: &'static str,
        /// The status.
        status: tonic::Status,
    },
    /// The environment could not be resolved or built (unknown id, missing package,
    /// unsupported space): fatal, reported before the actor joins.
    #[error("environment {id}: {source}")]
    Env {
        /// The id the actor was asked to step.
        id: String,
        /// Why it cannot.
        source: herd_core::HerdError,
    },
    /// The learner refused this actor at `Join` (another environment or protocol): fatal.
    #[error("the learner refused this actor: {}", .0.message())]
    Refused(tonic::Status),
    /// The learner's `Join` answer lacks something the actor needs.
    #[error("join: {0}")]
    Join(&'static str),
    /// The learner's policy or weights do not fit the environment the actor built.
    #[error("the learner's {what} does not fit {env_id}")]
    Mismatch {
        /// `policy`, `weights` or `core state`.
        what: &'static str,
        /// The environment.
        env_id: String,
    },
    /// The deterministic actor state a resumed learner handed back does not decode, or the
    /// actor's own could not be encoded.
    #[error("the deterministic actor state: {0}")]
    Snapshot(#[from] serde_json::Error),
    /// The session ended (the learner or the link went away): reconnect.
    #[error("{0}")]
    SessionEnded(&'static str),
    /// Environments, policies or tensor maths (herd-core).
    #[error(transparent)]
    Core(#[from] herd_core::HerdError),
    /// The stepping thread failed: the real cause of whatever ended the stream.
    #[error("stepping environments: {0}")]
    Stepping(Box<ActorError>),
    /// The stepping thread panicked (a bug; its message is in the log above).
    #[error("the stepping thread panicked")]
    SteppingPanicked,
    /// `max_attempts` consecutive sessions failed.
    #[error("giving up after {attempts} attempts: {last}")]
    GaveUp {
        /// Consecutive failures.
        attempts: u32,
        /// The last one.
        last: Box<ActorError>,
    },
    /// The runtime or a thread could not be started.
    #[error("starting the actor: {0}")]
    Start(std::io::Error),
}

impl ActorError {
    /// Whether retrying the session cannot help: the environment is broken or refused, or
    /// the stepping thread failed inside the environment (a Python exception, an invalid
    /// action the policy chose). The actor then stops with this error.
    pub fn is_fatal(&self) -> bool {
        match self {
            ActorError::Env { .. } | ActorError::Refused(_) => true,
            ActorError::Stepping(inner) => inner.is_fatal() || matches!(**inner, ActorError::Core(_)),
            ActorError::GaveUp { last, .. } => last.is_fatal(),
            _ => false,
        }
    }
}

/// `Result` with [`ActorError`].
pub type Result<T, E = ActorError> = std::result::Result<T, E>;
