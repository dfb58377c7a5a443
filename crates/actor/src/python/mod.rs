//! The Gymnasium bridge (feature `python`): `gym:<spec>` environments stepped by an embedded
//! CPython through Gymnasium's own vector environments, behind herd's [`VectorEnv`] contract.
//!
//! [`GymProvider`] is the [`herd_core::env::EnvProvider`] of the `gym:` prefix: add it to an
//! [`herd_core::EnvRegistry`] and `gym:CartPole-v1`, `gym:ALE/Pong-v5` (with `imports:
//! ["ale_py"]`) or `gym:my_module:make_env` become ids like any built-in. [`PyVecEnv`] steps
//! `gymnasium.vector.SyncVectorEnv` or `AsyncVectorEnv` in same-step autoreset mode, so no
//! transition crosses a reset, exactly as herd's native [`herd_core::VecEnv`].
//!
//! The interpreter is embedded (libpython is linked; pyo3 finds it at build time through
//! `PYO3_PYTHON`, else `VIRTUAL_ENV`'s python, else `python`/`python3` on `PATH`). It is set up
//! once per process: an embedded interpreter ignores `VIRTUAL_ENV`, so the venv of
//! [`GymOptions::venv`] (or else `VIRTUAL_ENV`) has its `lib/python3.X/site-packages` added
//! with `site.addsitedir`. The GIL is held only inside calls into Python: the policy runs with
//! it released.
//!
//! [`VectorEnv`]: herd_core::VectorEnv

mod bench;
mod interpreter;
mod provider;
mod spaces;
mod twin;
mod vec_env;

use std::path::PathBuf;

pub use bench::{BridgeBench, BridgeBenchRow, bench_bridge};
pub use provider::GymProvider;
pub use twin::gym_twin;
pub use vec_env::PyVecEnv;

/// How Gymnasium vectorises the environments of one [`PyVecEnv`]: `Sync`
/// (`SyncVectorEnv`, every environment in the actor's process, best for cheap environments)
/// or `Async` (`AsyncVectorEnv`, one worker process per environment, for expensive steps).
pub use herd_core::env::Vectorization;

/// How the bridge builds Gymnasium environments.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct GymOptions {
    /// Modules imported before any environment is made, for the registrations they do
    /// (`"ale_py"`, `"minatar"`, a user package); an entry ending in `.py` is a file path,
    /// whose directory is put on `sys.path` and which is imported by its stem.
    pub imports: Vec<String>,
    /// Keyword arguments for `gymnasium.make` (or the entry-point callable), as a JSON object.
    pub kwargs_json: Option<String>,
    /// Sync or async vectorisation.
    pub vectorization: Vectorization,
    /// The venv whose site-packages hold gymnasium; `None`: `VIRTUAL_ENV` if set, else only
    /// the interpreter's own site-packages.
    pub venv: Option<PathBuf>,
}
