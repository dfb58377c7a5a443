//! Unit-test helpers: real rollouts from a VecEnv with uniformly random actions.

#![allow(clippy::unwrap_used)]

use herd_core::HerdRng;
use herd_core::policy::{ActBatch, random_actions};
use herd_core::rollout::{Actions as RolloutActions, Rollout};
use herd_core::env::vec_env::{Actions, VecEnv};

/// T steps of `venv` with random actions, as a rollout with sequence `seq`.
pub fn random_rollout(venv: &mut VecEnv, t: usize, rng: &mut HerdRng, seq: u64) -> Rollout {
    let (b, o) = (venv.num_envs(), venv.obs_dim());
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
        random_actions(&space, b, rng, None, &mut act).unwrap();
        r.behaviour_log_probs.extend_from_slice(&act.log_probs);
        match &mut r.actions {
            RolloutActions::Discrete(a) => {
                a.extend_from_slice(&act.discrete);
                venv.step(Actions::Discrete(&act.discrete)).unwrap();
            }
            RolloutActions::Continuous(a) => {
                a.extend_from_slice(&act.continuous);
                venv.step(Actions::Continuous(&act.continuous)).unwrap();
            }
        }
        r.rewards.extend_from_slice(venv.rewards());
        r.terminated.extend_from_slice(venv.terminated());
        r.truncated.extend_from_slice(venv.truncated());
        for i in 0..b {
            if venv.truncated()[i] && !venv.terminated()[i] {
                r.truncated_final_obs.extend_from_slice(venv.final_obs(i).unwrap());
            }
        }
    }
    r.obs.extend_from_slice(venv.obs());
    let _ = o;
    r
}
