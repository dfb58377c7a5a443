//! [`EnvRegistry`]: the environments an actor can step, as a value — herd's built-ins, a user
//! crate's own environments, and providers of whole id families (the Gymnasium bridge's
//! `gym:` ids).
//!
//! A user crate registers its environment with its spaces, time limit and solve threshold and
//! a factory `Fn(seed) -> impl Env`, then hands the registry to `herd_actor::run`:
//!
//! ```
//! use herd_core::env::{CartPole, EnvInfo, EnvRegistry};
//! use herd_core::Space;
//!
//! let mut registry = EnvRegistry::builtin();
//! let info = EnvInfo {
//!     id: "MyCartPole-v0".into(),
//!     action_space: Space::Discrete { n: 2 },
//!     max_episode_steps: Some(200),
//!     solve_threshold: Some(195.0),
//!     // The same observation box as the built-in's.
//!     ..EnvInfo::builtin("CartPole-v1").unwrap()
//! };
//! registry.register(info, CartPole::new).unwrap();
//! assert!(registry.get("MyCartPole-v0").is_some());
//! ```
//!
//! Registered environments are stepped by [`VecEnv`] over the user's own type: static
//! dispatch, no allocation per step, exactly as fast as a built-in.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::vec_env::VecEnv;
use super::vector::VectorEnv;
use super::{CartPoleVec, Env, TimeLimit, builtin_specs, make};
use crate::observations::ObsDType;
use crate::{HerdError, Result, Space};

/// What a learner and an actor must agree on about an environment: its id, its spaces, the
/// time limit applied to it and the mean return that counts as solved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvInfo {
    /// The id, such as `"CartPole-v1"` or `"gym:ALE/Pong-v5"`.
    pub id: String,
    /// The observation space of one environment.
    pub observation_space: Space,
    /// The action space of one environment.
    pub action_space: Space,
    /// Episodes are truncated after this many steps (Gymnasium's `TimeLimit`); `None`: never.
    #[serde(default)]
    pub max_episode_steps: Option<u32>,
    /// The mean episodic return at which a run is solved; `None`: no threshold.
    #[serde(default)]
    pub solve_threshold: Option<f64>,
    /// The element type observations are stored and sent in: `u8` for environments whose
    /// observations are whole numbers in 0..=255 (images), else `f32`.
    #[serde(default, skip_serializing_if = "is_f32")]
    pub observation_dtype: ObsDType,
}

fn is_f32(d: &ObsDType) -> bool {
    *d == ObsDType::F32
}

impl EnvInfo {
    /// The entry of a built-in id.
    pub fn builtin(id: &str) -> Result<Self> {
        let spec = super::spec(id)?;
        let env = make(id, 0)?;
        Ok(Self {
            id: spec.id.to_string(),
            observation_space: env.observation_space(),
            action_space: env.action_space(),
            max_episode_steps: spec.max_episode_steps,
            solve_threshold: Some(spec.solve_threshold),
            observation_dtype: env.observation_dtype(),
        })
    }
}

/// How many environments to build and how to seed and step them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VecEnvOptions {
    /// Number of environments N.
    pub num_envs: usize,
    /// Environment `i` is seeded `seed + i`.
    pub seed: u64,
    /// Threads to step them on (native environments; a provider may use it as it sees fit).
    pub threads: usize,
}

/// A family of ids resolved at run time, such as the Gymnasium bridge's `gym:<id>`.
pub trait EnvProvider: Send + Sync + std::fmt::Debug {
    /// The prefix of the ids it resolves, such as `"gym:"`.
    fn prefix(&self) -> &str;
    /// The entry of `id` (prefix included): builds one environment to read its spaces, so an
    /// unknown id or a missing package is an error here, before anything joins a learner.
    fn describe(&self, id: &str) -> Result<EnvInfo>;
    /// `opts.num_envs` environments of `id`, seeded and reset.
    fn make_vec(&self, id: &str, opts: &VecEnvOptions) -> Result<Box<dyn VectorEnv>>;
}

type Factory = Arc<dyn Fn(&VecEnvOptions) -> Result<Box<dyn VectorEnv>> + Send + Sync>;

#[derive(Clone)]
struct Entry {
    info: EnvInfo,
    make: Factory,
}

/// The environments an actor can step (see the module documentation).
#[derive(Clone, Default)]
pub struct EnvRegistry {
    entries: Vec<Entry>,
    providers: Vec<Arc<dyn EnvProvider>>,
}

impl std::fmt::Debug for EnvRegistry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnvRegistry")
            .field("ids", &self.entries.iter().map(|e| &e.info.id).collect::<Vec<_>>())
            .field("providers", &self.providers)
            .finish()
    }
}

impl EnvRegistry {
    /// An empty registry.
    pub fn new() -> Self {
        Self::default()
    }

    /// herd's built-in environments, the classic-control ones and MinAtar's: statically
    /// dispatched [`VecEnv`]s of [`super::GymEnv`], and for `CartPole-v1` the struct-of-arrays
    /// [`CartPoleVec`], which steps identically.
    pub fn builtin() -> Self {
        let mut r = Self::new();
        for spec in builtin_specs() {
            let info =
                EnvInfo::builtin(spec.id).unwrap_or_else(|e| unreachable!("built-in {}: {e}", spec.id));
            let id = spec.id;
            let make: Factory = Arc::new(move |o: &VecEnvOptions| {
                Ok(match id {
                    // Column by column, bit for bit the generic VecEnv's (its module says how).
                    "CartPole-v1" => {
                        Box::new(CartPoleVec::new(o.num_envs, o.seed, o.threads)?) as Box<dyn VectorEnv>
                    }
                    _ => Box::new(VecEnv::make(id, o.num_envs, o.seed, o.threads)?),
                })
            });
            r.entries.push(Entry { info, make });
        }
        r
    }

    /// Registers a single-environment type: `make(seed)` builds one environment, and
    /// [`VecEnv`] steps N of them (wrapped in [`TimeLimit`] when `info.max_episode_steps` is
    /// set, as `gym.register(max_episode_steps=…)` does). The environment must be `Clone` and
    /// serde-serialisable so that deterministic runs can snapshot and resume it exactly.
    ///
    /// One environment is built (seed 0) to check that its spaces are the ones `info` states.
    pub fn register<E, F>(&mut self, info: EnvInfo, make: F) -> Result<&mut Self>
    where
        E: Env + Clone + Serialize + serde::de::DeserializeOwned + 'static,
        F: Fn(u64) -> E + Send + Sync + 'static,
    {
        let probe = make(0);
        for (role, got, want) in [
            ("observation", probe.observation_space(), &info.observation_space),
            ("action", probe.action_space(), &info.action_space),
        ] {
            if got != *want {
                return Err(HerdError::UnsupportedSpace {
                    env: info.id.clone(),
                    role,
                    space: got.to_string(),
                    hint: format!("the registration says {want}; register the space the environment has"),
                });
            }
        }
        if probe.obs_dim() != info.observation_space.observation_dim() {
            return Err(HerdError::shape(
                "EnvRegistry::register",
                format!(
                    "{}: obs_dim() is {} but the observation space {} flattens to {}",
                    info.id,
                    probe.obs_dim(),
                    info.observation_space,
                    info.observation_space.observation_dim()
                ),
            ));
        }
        let limit = info.max_episode_steps;
        let factory: Factory = Arc::new(move |o: &VecEnvOptions| {
            let seeds = (0..o.num_envs as u64).map(|i| o.seed.wrapping_add(i));
            Ok(match limit {
                Some(steps) => {
                    let envs = seeds.map(|s| TimeLimit::new(make(s), steps)).collect();
                    Box::new(VecEnv::new(envs, o.seed, o.threads)?) as Box<dyn VectorEnv>
                }
                None => Box::new(VecEnv::new(seeds.map(&make).collect(), o.seed, o.threads)?),
            })
        });
        self.insert(info, factory)
    }

    /// Registers an environment that is already vectorised: `make` builds N of them, seeded
    /// and reset, as any [`VectorEnv`].
    pub fn register_vector<F>(&mut self, info: EnvInfo, make: F) -> Result<&mut Self>
    where
        F: Fn(&VecEnvOptions) -> Result<Box<dyn VectorEnv>> + Send + Sync + 'static,
    {
        self.insert(info, Arc::new(make))
    }

    fn insert(&mut self, info: EnvInfo, make: Factory) -> Result<&mut Self> {
        if self.entries.iter().any(|e| e.info.id == info.id) {
            return Err(HerdError::DuplicateEnv { id: info.id });
        }
        check_supported(&info)?;
        self.entries.push(Entry { info, make });
        Ok(self)
    }

    /// Adds a provider of a family of ids (its prefix must be new).
    pub fn add_provider(&mut self, provider: Arc<dyn EnvProvider>) -> Result<&mut Self> {
        if self.providers.iter().any(|p| p.prefix() == provider.prefix()) {
            return Err(HerdError::DuplicateEnv { id: format!("{}*", provider.prefix()) });
        }
        self.providers.push(provider);
        Ok(self)
    }

    /// The entry of a registered id (not of a provider's ids: see [`EnvRegistry::describe`]).
    pub fn get(&self, id: &str) -> Option<&EnvInfo> {
        self.entries.iter().find(|e| e.info.id == id).map(|e| &e.info)
    }

    /// Every registered entry, in registration order.
    pub fn entries(&self) -> impl Iterator<Item = &EnvInfo> {
        self.entries.iter().map(|e| &e.info)
    }

    /// The prefixes of the providers (`"gym:"` where the bridge is built in).
    pub fn prefixes(&self) -> impl Iterator<Item = &str> {
        self.providers.iter().map(|p| p.prefix())
    }

    /// The entry of `id`: a registered one, or one a provider resolves (which may build an
    /// environment to find out, and fails for an unknown id or a missing package).
    pub fn describe(&self, id: &str) -> Result<EnvInfo> {
        if let Some(info) = self.get(id) {
            return Ok(info.clone());
        }
        let info = self.provider(id)?.describe(id)?;
        check_supported(&info)?;
        Ok(info)
    }

    /// `opts.num_envs` environments of `id`, seeded `seed + i` and reset.
    pub fn make_vec(&self, id: &str, opts: &VecEnvOptions) -> Result<Box<dyn VectorEnv>> {
        match self.entries.iter().find(|e| e.info.id == id) {
            Some(e) => (e.make)(opts),
            None => self.provider(id)?.make_vec(id, opts),
        }
    }

    fn provider(&self, id: &str) -> Result<&Arc<dyn EnvProvider>> {
        self.providers.iter().find(|p| id.starts_with(p.prefix())).ok_or_else(|| {
            let mut known = self.entries.iter().map(|e| e.info.id.clone()).collect::<Vec<_>>();
            known.extend(self.providers.iter().map(|p| format!("{}<id>", p.prefix())));
            if id.starts_with("gym:") && !self.providers.iter().any(|p| p.prefix() == "gym:") {
                known.push(
                    "(gym:<id> needs the Gymnasium bridge: herd-actor built with `--features python`)".into(),
                );
            }
            HerdError::UnknownEnv { id: id.to_string(), known: known.join(", ") }
        })
    }
}

/// The spaces herd can train on: a `Box` or `Discrete` observation, a `Discrete` or `Box` action.
fn check_supported(info: &EnvInfo) -> Result<()> {
    if let Space::Box { shape, low, high } = &info.action_space
        && (shape.len() != 1 || low.len() != high.len())
    {
        return Err(HerdError::UnsupportedSpace {
            env: info.id.clone(),
            role: "action",
            space: info.action_space.to_string(),
            hint: "herd's continuous policies act in a one-dimensional Box; flatten the action space".into(),
        });
    }
    if info.observation_space.observation_dim() == 0 || info.action_space.observation_dim() == 0 {
        return Err(HerdError::UnsupportedSpace {
            env: info.id.clone(),
            role: "observation",
            space: format!("{} / {}", info.observation_space, info.action_space),
            hint: "spaces must have at least one component".into(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::vec_env::Actions;

    fn cartpole_info(id: &str) -> EnvInfo {
        EnvInfo { id: id.into(), max_episode_steps: Some(20), ..EnvInfo::builtin("CartPole-v1").unwrap() }
    }

    #[test]
    fn builtins_are_registered_with_their_spaces() {
        let r = EnvRegistry::builtin();
        let ids: Vec<_> = r.entries().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, builtin_specs().map(|s| s.id).collect::<Vec<_>>());
        assert_eq!(ids.len(), 17);
        let cp = r.get("CartPole-v1").unwrap();
        assert_eq!(cp.action_space, Space::Discrete { n: 2 });
        assert_eq!(cp.max_episode_steps, Some(500));
        let v = r.make_vec("Pendulum-v1", &VecEnvOptions { num_envs: 3, seed: 1, threads: 1 }).unwrap();
        assert_eq!((v.num_envs(), v.obs_dim(), v.id()), (3, 3, "Pendulum-v1"));
    }

    #[test]
    fn a_user_env_gets_its_time_limit_and_steps_like_the_builtin() {
        let mut r = EnvRegistry::builtin();
        r.register(cartpole_info("Short-v0"), crate::env::CartPole::new).unwrap();
        let opts = VecEnvOptions { num_envs: 2, seed: 5, threads: 1 };
        let mut user = r.make_vec("Short-v0", &opts).unwrap();
        let mut native = VecEnv::make("CartPole-v1", 2, 5, 1).unwrap();
        assert_eq!(user.obs(), native.obs());
        // Both envs alternate actions; the user's is truncated at 20 steps, the built-in not.
        let mut truncated_at = None;
        for step in 1..=20 {
            let a = [(step % 2) as i64, ((step + 1) % 2) as i64];
            user.step(Actions::Discrete(&a)).unwrap();
            native.step(Actions::Discrete(&a)).unwrap();
            assert_eq!(user.rewards(), native.rewards());
            if user.truncated()[0] && truncated_at.is_none() {
                truncated_at = Some(step);
            }
            if native.terminated()[0] {
                break;
            }
        }
        assert_eq!(truncated_at, Some(20), "alternating actions keep CartPole up for 20 steps");
        // Snapshots round-trip through the trait.
        let snap = VectorEnv::snapshot(user.as_ref()).unwrap();
        user.restore(snap).unwrap();
    }

    #[test]
    fn duplicates_wrong_spaces_and_unknown_ids_are_errors() {
        let mut r = EnvRegistry::builtin();
        let e = r.register(cartpole_info("CartPole-v1"), crate::env::CartPole::new).unwrap_err();
        assert!(matches!(e, HerdError::DuplicateEnv { .. }), "{e}");
        let wrong = EnvInfo { action_space: Space::Discrete { n: 3 }, ..cartpole_info("Wrong-v0") };
        let e = r.register(wrong, crate::env::CartPole::new).unwrap_err().to_string();
        assert!(e.contains("Discrete(2)") && e.contains("Discrete(3)"), "{e}");
        let e = r.describe("Nope-v0").unwrap_err().to_string();
        assert!(e.contains("Nope-v0") && e.contains("CartPole-v1"), "{e}");
        let e = r.describe("gym:CartPole-v1").unwrap_err().to_string();
        assert!(e.contains("--features python"), "{e}");
    }
}
