//! herd-core: everything herd's actors and learner share.
//!
//! - [`env`]: Gymnasium environments with exact dynamics, and [`VecEnv`] to step many at once.
//! - Advantage maths as pure functions over time-major batches: [`vtrace`], [`gae`],
//!   [`nstep`], and the PPO loss in [`ppo_loss`].
//! - Candle policies ([`policy`]), their safetensors format, the optimiser ([`optim`]),
//!   learning-rate schedules and running normalisers.
//! - Exploration noise for continuous actions ([`noise`]: white or pink).

pub mod env;
pub mod error;
mod fork_join;
pub mod gae;
pub mod noise;
pub mod normalizer;
pub mod nstep;
pub mod offpolicy;
pub mod optim;
pub mod policy;
pub mod ppo_loss;
pub mod replay;
pub mod rng;
pub mod rollout;
pub mod spaces;
pub mod sum_tree;
pub mod vec_env;
pub mod vtrace;
pub mod wire;

pub use env::{Action, Env, EnvSpec, StepOutcome, make};
pub use error::{HerdError, Result};
pub use gae::{GaeInput, GaeOutput, GaeParams, gae};
pub use normalizer::{RewardNormalizer, RunningMeanStd};
pub use nstep::{NStepInput, NStepOutput, NStepParams, nstep};
pub use optim::{LrSchedule, Optimizer, OptimizerKind};
pub use policy::{ActBatch, ActorCritic, PolicySpec, QNetSpec, QNetwork};
pub use ppo_loss::{PpoLossInput, PpoLossOutput, PpoLossParams, ppo_loss};
pub use replay::{
    ActionColumn, ActionLayout, Prioritization, ReplayBuffer, ReplayConfig, SampleBatch, TransitionsRef,
    beta_at,
};
pub use rng::HerdRng;
pub use spaces::Space;
pub use sum_tree::SumTree;
pub use vec_env::{Actions, EpisodeRecord, VecEnv, VecEnvSnapshot};
pub use vtrace::{PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace};
