//! What the actor-critic learners (IMPALA, PPO) share: the policy architecture a config asks
//! for, the batch's actions as a tensor, and the policy + optimiser checkpoint files.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use herd_core::optim::Optimizer;
use herd_core::policy::{ActorCritic, PolicySpec};

use super::files::{OPTIMIZER_FILE, POLICY_FILE, file};
use crate::config::{ActivationName, TrainConfig};
use crate::error::Result;

/// The actor-critic architecture a config asks for on its environment.
pub fn policy_spec(cfg: &TrainConfig) -> Result<PolicySpec> {
    let env = herd_core::make(&cfg.env_id, 0)?;
    use herd_core::Env;
    let mut spec = PolicySpec::new(env.obs_dim(), env.action_space());
    spec.hidden = cfg.policy.hidden.clone();
    spec.activation = match cfg.policy.activation {
        ActivationName::Tanh => herd_core::policy::Activation::Tanh,
        ActivationName::Relu => herd_core::policy::Activation::Relu,
    };
    spec.shared_torso = cfg.policy.shared_torso;
    Ok(spec)
}

/// The batch's actions as a tensor: `[n]` indices or `[n, d]` floats.
pub fn actions_tensor(discrete: Vec<i64>, continuous: Vec<f32>, n: usize) -> Result<Tensor> {
    let dev = Device::Cpu;
    Ok(if discrete.is_empty() {
        let d = continuous.len() / n.max(1);
        Tensor::from_vec(continuous, (n, d), &dev)?
    } else {
        Tensor::from_vec(discrete, n, &dev)?
    })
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
