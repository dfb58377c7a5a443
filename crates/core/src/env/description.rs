//! [`EnvDescription`]: everything a learner tells its actors about the run's environment — its
//! [`EnvInfo`] and, for the Gymnasium bridge's `gym:` ids, how to build it.

use serde::{Deserialize, Serialize};

use super::EnvInfo;

/// How the Gymnasium bridge vectorises a `gym:` environment.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Vectorization {
    /// `gymnasium.vector.SyncVectorEnv`: every environment on the actor's stepping thread.
    #[default]
    Sync,
    /// `gymnasium.vector.AsyncVectorEnv`: one Python worker process per environment.
    Async,
}

/// The options of the Gymnasium bridge (ignored for native environments).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BridgeOptions {
    /// Modules imported before the environment is made (they register their ids).
    pub imports: Vec<String>,
    /// Keyword arguments of `gymnasium.make` (or of the entry point), a JSON object.
    pub kwargs_json: Option<String>,
    /// Sync or async vectorisation.
    pub vectorization: Vectorization,
}

/// The run's environment as `Describe` sends it.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvDescription {
    /// Id, spaces, time limit and solve threshold.
    pub info: EnvInfo,
    /// How the bridge builds a `gym:` id.
    pub bridge: BridgeOptions,
}
