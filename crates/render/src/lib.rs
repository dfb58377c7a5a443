//! herd-render: pictures of environments. [`frame`] draws an RGB frame of a built-in
//! environment from its physics state the way Gymnasium's `rgb_array` rendering draws it;
//! [`episode`] records a greedy episode of a policy as frames and writes them as an animated
//! GIF (`herd eval --video`, and the learner's periodic `eval.video_every`).

pub mod episode;
pub mod frame;

pub use episode::{record_episode, write_gif};
pub use frame::{Frame, canvas, render};

/// What drawing or recording can fail with.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// herd has no drawing of this environment.
    #[error("{0}: herd draws no frames of it (it renders the built-in classic-control environments)")]
    Unsupported(String),
    /// The state does not fit the environment.
    #[error("{env}: a state of {got} values, not {want}")]
    State {
        /// The environment.
        env: &'static str,
        /// Values given.
        got: usize,
        /// Values needed.
        want: usize,
    },
    /// The drawing backend failed.
    #[error("drawing a frame: {0}")]
    Draw(String),
    /// The episode could not be run (policy and environment disagree, or it never ended).
    #[error("recording an episode: {0}")]
    Episode(String),
    /// Writing the GIF failed.
    #[error("{path}: {detail}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        detail: String,
    },
    /// An environment or policy error.
    #[error(transparent)]
    Core(#[from] herd_core::HerdError),
}

/// This crate's result type.
pub type Result<T> = std::result::Result<T, RenderError>;
