//! The interface between the trainer thread and the learning algorithms (IMPALA, PPO, DQN,
//! SAC). An algorithm is synchronous and transport-free: the trainer offers it validated
//! rollouts one at a time, asks it to run whatever updates are due, and publishes its actor
//! weights; tests drive it the same way in-process.
//!
//! Checkpoints are taken at *boundaries*: after an offer and the updates it made due, when the
//! algorithm holds no half-gathered batch ([`Algorithm::at_boundary`]). What an algorithm
//! saves is then its whole state (parameters, optimiser moments, normalisers, replay buffer,
//! random generator), and nothing about rollouts still waiting for an update is needed.

use std::collections::BTreeMap;

use herd_core::policy::PolicyArchitecture;
use herd_core::rollout::Rollout;

use crate::error::Result;

pub mod batch;
mod build;
pub mod dqn;
pub mod files;
mod hints;
pub mod impala;
pub mod off_policy;
pub mod on_policy;
pub mod ppo;
pub mod sac;

pub use build::build;
pub use hints::{ActorHints, ApeX};

/// What one update (or one batch of updates) measured. Not every field means something for
/// every algorithm: the value-side loss is the V-trace/GAE baseline loss (impala, ppo) or
/// the TD loss (dqn, sac critics); the policy loss is the actor's (sac) or the surrogate's.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LearnMetrics {
    /// The policy's loss: the policy-gradient or surrogate term (impala, ppo), the actor's
    /// (sac).
    pub policy_loss: f64,
    /// The value-side loss: the V-trace/GAE baseline loss (impala, ppo) or the TD loss (dqn,
    /// sac critics).
    pub baseline_loss: f64,
    /// Mean entropy of the policy over the batch (nats).
    pub entropy: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// The learning rate of the update.
    pub learning_rate: f64,
    /// Mean importance ratio π/μ before clipping (impala, async ppo).
    pub mean_rho: f64,
    /// Estimate of KL(μ‖π) (impala, ppo).
    pub approx_kl: f64,
    /// SAC's temperature α; DQN's mean Q.
    pub extra: f64,
    /// Transitions the update(s) consumed from rollouts (on-policy) — informational.
    pub env_steps: u64,
}

/// How old a rollout is when the trainer offers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutAge {
    /// Weights versions between the rollout's and the newest.
    pub versions_behind: u64,
    /// The weights changed (an update was published) since the rollout's version.
    pub before_last_update: bool,
}

/// What became of an offered rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Intake {
    /// Taken: its transitions count towards the step budget.
    Used,
    /// Not usable (counted under this reason, never trained on).
    Dropped(&'static str),
}

/// Updates made by one [`Algorithm::train`] call.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trained {
    /// Gradient updates (optimiser steps of the main network).
    pub updates: u64,
    /// Metrics of the last of them.
    pub metrics: LearnMetrics,
}

/// A learning algorithm as the trainer drives it.
pub trait Algorithm: Send + std::fmt::Debug {
    /// Takes a validated rollout.
    fn offer(&mut self, rollout: Rollout, age: RolloutAge) -> Result<Intake>;
    /// Runs the updates that are due now (none: `None`). `progress` ∈ [0, 1] is the fraction of
    /// the step budget used.
    fn train(&mut self, progress: f64) -> Result<Option<Trained>>;
    /// True when no offered rollout is waiting for an update (a checkpoint may be taken).
    fn at_boundary(&self) -> bool;
    /// The policy the actors run, as the bytes `Weights.safetensors` carries.
    fn actor_weights(&self) -> Result<Vec<u8>>;
    /// The architecture `Join` announces.
    fn architecture(&self) -> PolicyArchitecture;
    /// The whole state as named files (each deterministic: the same state gives the same
    /// bytes). `policy.safetensors` must be the actor policy, for `herd eval`.
    fn save(&self) -> Result<Vec<(String, Vec<u8>)>>;
    /// Restores what [`Algorithm::save`] wrote (files by name).
    fn load(&mut self, files: &BTreeMap<String, Vec<u8>>, source: &str) -> Result<()>;
    /// What the actors must do at `progress` ∈ [0, 1] of the step budget (nothing special by
    /// default).
    fn actor_hints(&self, _progress: f64) -> ActorHints {
        ActorHints::default()
    }
}
