//! What the actor-critic learners (IMPALA, PPO) share: the policy architecture a config asks
//! for, the batch's actions as a tensor, the values of the truncated steps' final observations,
//! and the policy + optimiser checkpoint files.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use herd_core::normalizer::RunningMeanStd;
use herd_core::observations::Observations;
use herd_core::optim::Optimizer;
use herd_core::policy::{ActorCritic, PolicySpec, with_f32_slice};

use super::files::{OPTIMIZER_FILE, POLICY_FILE, file};
use crate::config::{ActivationName, TrainConfig};
use crate::error::{LearnerError, Result};

/// The actor-critic architecture a config asks for on its environment.
pub fn policy_spec(cfg: &TrainConfig) -> Result<PolicySpec> {
    let env = cfg.env_info();
    let mut spec = PolicySpec::new(env.observation_space.observation_dim(), env.action_space);
    spec.hidden = cfg.policy.hidden.clone();
    spec.activation = match cfg.policy.activation {
        ActivationName::Tanh => herd_core::policy::Activation::Tanh,
        ActivationName::Relu => herd_core::policy::Activation::Relu,
    };
    spec.shared_torso = cfg.policy.shared_torso;
    spec.recurrent = cfg.policy.recurrent.as_ref().map(|r| herd_core::policy::RecurrentSpec {
        kind: match r.kind {
            crate::config::RecurrentKindName::Lstm => herd_core::policy::RecurrentKind::Lstm,
        },
        hidden: r.hidden,
    });
    spec.conv = cfg.policy.conv_spec(&env.observation_space);
    Ok(spec)
}

/// The batch's actions as a tensor on `dev`: `[n]` indices or `[n, d]` floats.
pub fn actions_tensor(discrete: Vec<i64>, continuous: Vec<f32>, n: usize, dev: &Device) -> Result<Tensor> {
    Ok(if discrete.is_empty() {
        let d = continuous.len() / n.max(1);
        Tensor::from_vec(continuous, (n, d), dev)?
    } else {
        Tensor::from_vec(discrete, n, dev)?
    })
}

/// `[T × B]` V(final observation) of every truncated-not-terminated step (0 elsewhere), the
/// `final_values` of [`herd_core::advantage::bootstrap_truncated`] and the `terminal_values`
/// of GAE. `final_obs` is the batch's `[K × O]` final observations, one per flagged step in
/// order (as [`super::batch::Batch::final_obs`] holds them, normalised if the policy's
/// observations are); an empty `final_obs` gives all zeros without a forward pass.
pub fn terminal_values(
    policy: &ActorCritic,
    final_obs: &Observations,
    truncated_only: &[bool],
) -> Result<Vec<f32>> {
    let mut values = vec![0.0f32; truncated_only.len()];
    if final_obs.is_empty() {
        return Ok(values);
    }
    let o = policy.spec().obs_dim;
    let k = final_obs.len() / o;
    let v = policy.value(&final_obs.tensor(0..k, o)?)?;
    with_f32_slice(&v, |v| {
        let mut it = v.iter();
        for (tv, &tr) in values.iter_mut().zip(truncated_only) {
            if tr {
                *tv = *it.next().unwrap_or(&0.0);
            }
        }
    })?;
    Ok(values)
}

/// [`terminal_values`] of a recurrent policy: the final observation of the truncated step
/// at row `i` of the batch is seen from the core state after that step's own observation,
/// row `i` of `h` and `c` (`[T·B (+ B), H]`, as [`ActorCritic::forward_sequence`] gives them).
pub fn recurrent_terminal_values(
    policy: &ActorCritic,
    final_obs: &Observations,
    truncated_only: &[bool],
    h: &Tensor,
    c: &Tensor,
) -> Result<Vec<f32>> {
    let mut values = vec![0.0f32; truncated_only.len()];
    if final_obs.is_empty() {
        return Ok(values);
    }
    let o = policy.spec().obs_dim;
    let k = final_obs.len() / o;
    let rows: Vec<u32> =
        truncated_only.iter().enumerate().filter(|&(_, &tr)| tr).map(|(i, _)| i as u32).collect();
    let rows_t = Tensor::from_vec(rows.clone(), rows.len(), h.device())?;
    let (hk, ck) = (h.detach().index_select(&rows_t, 0)?, c.detach().index_select(&rows_t, 0)?);
    let v = policy.values_from_states(&final_obs.tensor(0..k, o)?, &hk, &ck)?;
    with_f32_slice(&v, |v| {
        for (&i, &x) in rows.iter().zip(v) {
            values[i as usize] = x;
        }
    })?;
    Ok(values)
}

/// Normalises `obs` in place with the policy's observation statistics. Observation
/// normalisation is for f32 observations: the config refuses it for byte observations, and a
/// byte batch here is an error.
pub fn normalize_observations(norm: &RunningMeanStd, obs: &mut Observations) -> Result<()> {
    let (empty, dtype) = (obs.is_empty(), obs.dtype());
    match obs.as_f32_mut() {
        Some(v) => {
            norm.normalize_in_place(v);
            Ok(())
        }
        None if empty => Ok(()),
        None => Err(LearnerError::Batch(format!(
            "observation normalisation needs f32 observations, the batch holds {dtype}"
        ))),
    }
}

/// The checkpoint files of an actor-critic learner: the policy and its optimiser.
pub fn save_actor_critic(policy: &ActorCritic, optimizer: &Optimizer) -> Result<Vec<(String, Vec<u8>)>> {
    Ok(vec![(POLICY_FILE.into(), policy.to_bytes()?), (OPTIMIZER_FILE.into(), optimizer.to_bytes()?)])
}

/// Restores what [`save_actor_critic`] wrote.
pub fn load_actor_critic(
    policy: &mut ActorCritic,
    optimizer: &mut Optimizer,
    files: &BTreeMap<String, Vec<u8>>,
    source: &str,
) -> Result<()> {
    policy.load_weights(file(files, POLICY_FILE, source)?, &format!("{source}/{POLICY_FILE}"))?;
    *optimizer = Optimizer::from_bytes(
        file(files, OPTIMIZER_FILE, source)?,
        policy.params(),
        &format!("{source}/{OPTIMIZER_FILE}"),
    )?;
    Ok(())
}
