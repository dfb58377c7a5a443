//! Deterministic evaluation of a policy on a built-in environment: what `herd eval` and the
//! Python package's `herd.eval` report.

use rand::SeedableRng;

use crate::env::vec_env::{Actions, VecEnv};
use crate::policy::{ActBatch, Behaviour, Exploration};
use crate::{Env, HerdError, Result};

/// Returns of `episodes` greedy episodes of `policy` on the built-in `env_id`, one environment
/// per episode, all stepped together with one batched forward pass per step. Environment `i`
/// is seeded `seed + i`; the first episode of each counts. In episode order.
pub fn evaluate(policy: &Behaviour, env_id: &str, episodes: usize, seed: u64) -> Result<Vec<f64>> {
    evaluate_policy(policy, env_id, episodes, seed, true)
}

/// As [`evaluate`]; with `deterministic = false` the actions are sampled from the policy's
/// distribution (a Q-network stays greedy), drawn from a generator seeded with `seed`.
pub fn evaluate_policy(
    policy: &Behaviour,
    env_id: &str,
    episodes: usize,
    seed: u64,
    deterministic: bool,
) -> Result<Vec<f64>> {
    let n = episodes.max(1);
    let mut venv = VecEnv::make(env_id, n, seed, 1)?;
    if venv.obs_dim() != policy.obs_dim() {
        return Err(HerdError::shape(
            "evaluate",
            format!(
                "the policy expects {} observation values, {env_id} has {}",
                policy.obs_dim(),
                venv.obs_dim()
            ),
        ));
    }
    let continuous = venv.action_space().is_continuous();
    let mut done = vec![None; n];
    let mut act = ActBatch::default();
    // Greedy acting draws nothing; sampling draws from this generator.
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let exploration =
        if deterministic { Exploration::Greedy } else { Exploration::Explore { epsilon: 0.0, noise: None } };
    let limit = crate::make(env_id, 0)?.max_episode_steps().unwrap_or(10_000) as usize + 1;
    for _ in 0..limit {
        policy.act(venv.obs(), &exploration, &mut rng, &mut act)?;
        if continuous {
            venv.step(Actions::Continuous(&act.continuous))?;
        } else {
            venv.step(Actions::Discrete(&act.discrete))?;
        }
        act.end_episodes(venv.terminated(), venv.truncated());
        for e in venv.completed_episodes() {
            done[e.env].get_or_insert(e.episode_return);
        }
        if done.iter().all(Option::is_some) {
            break;
        }
    }
    Ok(done.into_iter().flatten().collect())
}
