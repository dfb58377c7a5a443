//! One unroll of T steps of B environments in time-major struct-of-arrays form: what an actor
//! collects and the learner trains on (its wire form, `herd.v1.Rollout`, is herd-wire's).

use crate::env::vec_env::{Actions, VecEnv};
use crate::policy::{ActBatch, random_actions};
use crate::{HerdRng, Result};

/// A rollout. Time-major; `b` environments, `t` steps, `o` = obs_dim. The learner builds one
/// only from a wire message that passed every check (shapes, finite values, action range).
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// The actor that collected it (issued at `Join`).
    pub actor_id: u64,
    /// The actor's count of rollouts sent, from 0.
    pub sequence: u64,
    /// Version of the weights that chose the actions (the behaviour policy μ).
    pub policy_version: u64,
    /// Steps T.
    pub t: usize,
    /// Environments B.
    pub b: usize,
    /// `[(t+1) × b × o]`, the last row the bootstrap observations.
    pub obs: Vec<f32>,
    /// `[t × b]` indices or `[t × b × a]` components.
    pub actions: RolloutActions,
    /// `[t × b]` log μ(a|x).
    pub behaviour_log_probs: Vec<f32>,
    /// `[t × b × n]` the behaviour policy's logits (discrete policies; empty otherwise).
    pub behaviour_logits: Vec<f32>,
    /// `[t × b]`.
    pub rewards: Vec<f32>,
    /// `[t × b]`.
    pub terminated: Vec<bool>,
    /// `[t × b]`.
    pub truncated: Vec<bool>,
    /// `[k × o]` final observations of the truncated-not-terminated steps, in (t, b) order.
    pub truncated_final_obs: Vec<f32>,
    /// Completed episodes: (return, length).
    pub episodes: Vec<(f64, u32)>,
    /// Deterministic mode: the actor's state after this unroll (JSON; empty otherwise).
    pub actor_state: Vec<u8>,
}

/// The actions of a rollout (owned, time-major; the env layer's borrowed batch is
/// [`crate::env::vec_env::Actions`]).
#[derive(Debug, Clone, PartialEq)]
pub enum RolloutActions {
    /// `[t × b]` indices.
    Discrete(Vec<i64>),
    /// `[t × b × a]`.
    Continuous(Vec<f32>),
}

impl Rollout {
    /// Transitions in the rollout (`t × b`).
    pub fn env_steps(&self) -> u64 {
        (self.t * self.b) as u64
    }
}

/// T steps of `venv` with uniformly random actions, as a rollout with sequence `seq` and
/// policy version 1 (what an actor in its replay warm-up sends; benchmarks and tests use it
/// for valid rollouts without a policy).
pub fn random_rollout(venv: &mut VecEnv, t: usize, rng: &mut HerdRng, seq: u64) -> Result<Rollout> {
    let b = venv.num_envs();
    let space = venv.action_space().clone();
    let continuous = space.is_continuous();
    let mut act = ActBatch::default();
    let mut r = Rollout {
        actor_id: 0,
        sequence: seq,
        policy_version: 1,
        t,
        b,
        obs: Vec::new(),
        actions: if continuous {
            RolloutActions::Continuous(vec![])
        } else {
            RolloutActions::Discrete(vec![])
        },
        behaviour_log_probs: vec![],
        behaviour_logits: vec![],
        rewards: vec![],
        terminated: vec![],
        truncated: vec![],
        truncated_final_obs: vec![],
        episodes: vec![],
        actor_state: vec![],
    };
    for _ in 0..t {
        r.obs.extend_from_slice(venv.obs());
        random_actions(&space, b, rng, None, &mut act)?;
        r.behaviour_log_probs.extend_from_slice(&act.log_probs);
        match &mut r.actions {
            RolloutActions::Discrete(a) => {
                a.extend_from_slice(&act.discrete);
                venv.step(Actions::Discrete(&act.discrete))?;
            }
            RolloutActions::Continuous(a) => {
                a.extend_from_slice(&act.continuous);
                venv.step(Actions::Continuous(&act.continuous))?;
            }
        }
        r.rewards.extend_from_slice(venv.rewards());
        r.terminated.extend_from_slice(venv.terminated());
        r.truncated.extend_from_slice(venv.truncated());
        for i in 0..b {
            if venv.truncated()[i]
                && !venv.terminated()[i]
                && let Some(f) = venv.final_obs(i)
            {
                r.truncated_final_obs.extend_from_slice(f);
            }
        }
        r.episodes.extend(venv.completed_episodes().iter().map(|e| (e.episode_return, e.length)));
    }
    r.obs.extend_from_slice(venv.obs());
    Ok(r)
}
