//! IMPALA's learner step (Espeholt et al. 2018): V-trace targets from the learner's current
//! value estimates, then one gradient step on
//!
//! ```text
//! L = −mean_s ρ̄_s^pg-clipped advantage_s · log π(a_s|x_s)          (policy gradient, eq. 4)
//!     + baseline_coef · ½ mean_s (v_s − V(x_s))²                     (baseline)
//!     − entropy_coef · mean_s H(π(·|x_s))                            (entropy bonus)
//! ```
//!
//! (the loss is [`herd_core::loss::impala_loss`]).
//!
//! Synchronous and transport-free: [`ImpalaLearner::learn`] takes validated rollouts and
//! returns metrics, so tests drive it in-process and the server runs it on its own thread.
//!
//! Rewards are multiplied by `impala.reward_scale` first (the returns the critic learns are in
//! those units; see the key's doc for why CartPole's preset uses 0.1).
//!
//! Truncation: a step that ended by the time limit is bootstrapped from the value of its final
//! observation, folded into the reward with the trace cut there
//! ([`herd_core::advantage::bootstrap_truncated`]), as SB3 does for GAE.
//!
//! Recurrent policies (an LSTM core): each rollout is unrolled from the core state its actor
//! carried into step 0, over its T + 1 observations, with the state zeroed after every end
//! flag, and the loss backpropagates through the whole unroll (truncated BPTT at T). The
//! carried state came from the behaviour policy's weights, not the learner's: IMPALA's policy
//! lag reaches the state too, and like IMPALA herd does not correct it (V-trace corrects the
//! actions' lag; R2D2's burn-in would re-derive the state, at the cost of extra steps).

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use herd_core::advantage::truncation::{TruncationInput, TruncationParams, bootstrap_truncated};
use herd_core::advantage::vtrace::{PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace};
use herd_core::loss::impala::{
    ImpalaLossInput, ImpalaLossOutput, ImpalaLossParams, impala_loss, standardize_pg_advantages,
};
use herd_core::normalizer::RunningMeanStd;
use herd_core::optim::{LrSchedule, Optimizer, OptimizerKind};
use herd_core::policy::PolicyArchitecture;
use herd_core::policy::{ActorCritic, PolicySpec};
use herd_core::rollout::Rollout;

use super::batch::Batch;
use super::on_policy::{
    actions_tensor, load_actor_critic, normalize_observations, recurrent_terminal_values, save_actor_critic,
    terminal_values,
};
use super::{Algorithm, Intake, LearnMetrics, RolloutAge, Trained};
use crate::config::{ImpalaConfig, OptimizerName, ScheduleName};
use crate::error::Result;

/// The learner's model and optimiser.
#[derive(Debug)]
pub struct ImpalaLearner {
    /// The actor-critic being trained (its weights are what the actors run).
    pub policy: ActorCritic,
    /// The optimiser of `policy`'s parameters.
    pub optimizer: Optimizer,
    cfg: ImpalaConfig,
    schedule: LrSchedule,
    vtrace_out: VTraceOutput<f32>,
    /// Rollouts gathered for the next update (`batch_rollouts` of them).
    pending: Vec<Rollout>,
}

impl ImpalaLearner {
    /// A new learner with a freshly initialised policy on the CPU.
    pub fn new(spec: PolicySpec, cfg: ImpalaConfig, seed: u64) -> Result<Self> {
        Self::new_on(spec, cfg, seed, &Device::Cpu)
    }

    /// [`ImpalaLearner::new`] with the policy and its updates on `device`.
    pub fn new_on(spec: PolicySpec, cfg: ImpalaConfig, seed: u64, device: &Device) -> Result<Self> {
        let mut policy = ActorCritic::new_on(spec, seed, device)?;
        if cfg.normalize_observations {
            policy.obs_norm = Some(RunningMeanStd::new(policy.spec().obs_dim, 10.0));
        }
        let kind = match cfg.optimizer {
            OptimizerName::Adam => {
                OptimizerKind::Adam { beta1: 0.9, beta2: 0.999, eps: cfg.adam_eps, weight_decay: 0.0 }
            }
            OptimizerName::Rmsprop => {
                OptimizerKind::RmsProp { alpha: cfg.rmsprop_alpha, eps: cfg.rmsprop_eps }
            }
        };
        let optimizer = Optimizer::new(kind, policy.params())?;
        let schedule = match cfg.lr_schedule {
            ScheduleName::Constant => LrSchedule::Constant,
            ScheduleName::Linear => LrSchedule::Linear { final_fraction: 0.0 },
        };
        Ok(Self {
            policy,
            optimizer,
            cfg,
            schedule,
            vtrace_out: VTraceOutput::zeros(0, 0),
            pending: Vec::new(),
        })
    }

    /// One update on `rollouts` (same T; concatenated along B). `progress` ∈ [0, 1] is the
    /// fraction of the step budget used, for the learning-rate schedule.
    pub fn learn(&mut self, rollouts: &[Rollout], progress: f64) -> Result<LearnMetrics> {
        let o = self.policy.spec().obs_dim;
        let batch = Batch::concat(rollouts, o)?;
        let (t, b, n) = (batch.t, batch.b, batch.len());
        let dev = self.policy.device().clone();
        let trunc_only = batch.truncated_only();
        let done: Vec<bool> = batch.terminated.iter().zip(&batch.truncated).map(|(&a, &b)| a || b).collect();
        let core_inputs = self.policy.core_hidden().map(|hd| batch.core_inputs(hd)).transpose()?;
        let Batch {
            mut obs,
            discrete,
            continuous,
            behaviour_log_probs: behaviour,
            mut rewards,
            mut final_obs,
            ..
        } = batch;
        // The statistics the actors normalised with; updated after this step from the raw
        // observations (bootstrap row excluded, as PPO does).
        let raw_obs = self.policy.obs_norm.as_ref().map(|_| obs.to_f32(0..n * o));
        if let Some(norm) = &self.policy.obs_norm {
            normalize_observations(norm, &mut obs)?;
            normalize_observations(norm, &mut final_obs)?;
        }

        let obs_t = obs.tensor(0..(t + 1) * b, o)?;
        let (all_head, all_value, core_states) = match core_inputs {
            None => {
                let out = self.policy.forward(&obs_t)?;
                (out.head, out.value, None)
            }
            Some((initial, starts)) => {
                let out = self.policy.forward_sequence(&obs_t, &initial, &starts)?;
                (out.head, out.value, Some((out.h, out.c)))
            }
        };
        let head = all_head.narrow(0, 0, n)?;
        let values = all_value.narrow(0, 0, n)?;
        let bootstrap: Vec<f32> = all_value.narrow(0, n, b)?.to_vec1()?;
        let actions_t = actions_tensor(discrete, continuous, n, &dev)?;
        let logp = self.policy.log_prob(&head, &actions_t)?;
        let logp_v: Vec<f32> = logp.to_vec1()?;
        let values_v: Vec<f32> = values.to_vec1()?;

        let gamma = self.cfg.gamma as f32;
        // Scaled before the truncation bootstrap: γ·V(x_final) is already in the critic's units.
        if self.cfg.reward_scale != 1.0 {
            let scale = self.cfg.reward_scale as f32;
            rewards.iter_mut().for_each(|r| *r *= scale);
        }
        if !final_obs.is_empty() {
            let final_values = match &core_states {
                None => terminal_values(&self.policy, &final_obs, &trunc_only)?,
                Some((h, c)) => recurrent_terminal_values(&self.policy, &final_obs, &trunc_only, h, c)?,
            };
            let input = TruncationInput { truncated_only: &trunc_only, final_values: &final_values };
            bootstrap_truncated(&mut rewards, &input, &TruncationParams { gamma: self.cfg.gamma })?;
        }
        let discounts: Vec<f32> = done.iter().map(|&d| if d { 0.0 } else { gamma }).collect();
        let log_rhos: Vec<f32> = logp_v.iter().zip(&behaviour).map(|(p, m)| p - m).collect();
        let params = VTraceParams {
            clip_rho_threshold: Some(self.cfg.clip_rho_threshold),
            clip_pg_rho_threshold: Some(self.cfg.clip_pg_rho_threshold),
            clip_c_threshold: Some(self.cfg.clip_c_threshold),
            lambda: self.cfg.lambda,
            pg_advantage: PgAdvantage::Paper,
        };
        if self.vtrace_out.vs.len() != n {
            self.vtrace_out = VTraceOutput::zeros(t, b);
        }
        let input = VTraceInput {
            log_rhos: &log_rhos,
            discounts: &discounts,
            rewards: &rewards,
            values: &values_v,
            bootstrap_value: &bootstrap,
            t,
            b,
        };
        vtrace(&input, &params, &mut self.vtrace_out)?;

        let vs = Tensor::from_slice(&self.vtrace_out.vs, n, &dev)?;
        if self.cfg.normalize_advantages && n > 1 {
            standardize_pg_advantages(&mut self.vtrace_out.pg_advantages)?;
        }
        let adv = Tensor::from_slice(&self.vtrace_out.pg_advantages, n, &dev)?;
        let entropy = self.policy.entropy(&head)?;
        let ImpalaLossOutput { loss, policy_loss, baseline_loss, entropy } = impala_loss(
            &ImpalaLossInput {
                log_probs: &logp,
                pg_advantages: &adv,
                vs: &vs,
                values: &values,
                entropy: &entropy,
            },
            &ImpalaLossParams { baseline_coef: self.cfg.baseline_coef, entropy_coef: self.cfg.entropy_coef },
        )?;
        let grads = loss.backward()?;
        let lr = self.schedule.lr(self.cfg.lr, progress);
        let stats = self.optimizer.step(self.policy.params(), &grads, lr, Some(self.cfg.max_grad_norm))?;
        if let (Some(norm), Some(raw)) = (self.policy.obs_norm.as_mut(), raw_obs) {
            norm.update(&raw)?;
        }

        let mean_rho = log_rhos.iter().map(|&x| (x as f64).exp()).sum::<f64>() / n as f64;
        let approx_kl = -log_rhos.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        Ok(LearnMetrics {
            policy_loss: policy_loss.to_scalar::<f32>()? as f64,
            baseline_loss: baseline_loss.to_scalar::<f32>()? as f64,
            entropy: entropy.to_scalar::<f32>()? as f64,
            grad_norm: stats.grad_norm,
            learning_rate: lr,
            mean_rho,
            approx_kl,
            extra: 0.0,
            env_steps: n as u64,
        })
    }
}

impl Algorithm for ImpalaLearner {
    fn offer(&mut self, rollout: Rollout, _age: RolloutAge) -> Result<Intake> {
        // V-trace corrects for any lag the trainer let through (learner.max_policy_lag).
        self.pending.push(rollout);
        Ok(Intake::Used)
    }

    fn train(&mut self, progress: f64) -> Result<Option<Trained>> {
        if self.pending.len() < self.cfg.batch_rollouts as usize {
            return Ok(None);
        }
        let batch = std::mem::take(&mut self.pending);
        let metrics = self.learn(&batch, progress)?;
        Ok(Some(Trained { updates: 1, metrics }))
    }

    fn at_boundary(&self) -> bool {
        self.pending.is_empty()
    }

    fn actor_weights(&self) -> Result<Vec<u8>> {
        Ok(self.policy.to_bytes()?)
    }

    fn architecture(&self) -> PolicyArchitecture {
        PolicyArchitecture::ActorCritic(self.policy.spec().clone())
    }

    fn save(&self) -> Result<Vec<(String, Vec<u8>)>> {
        save_actor_critic(&self.policy, &self.optimizer)
    }

    fn load(&mut self, files: &BTreeMap<String, Vec<u8>>, source: &str) -> Result<()> {
        load_actor_critic(&mut self.policy, &mut self.optimizer, files, source)?;
        self.pending.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use herd_core::VecEnv;
    use herd_core::policy::{ActBatch, CoreState, RecurrentKind, RecurrentSpec};
    use herd_core::{HerdRng, Space};
    use rand::SeedableRng;

    /// Rollouts collected as the actor collects them (state carried across unrolls and zeroed
    /// after each episode), with the learner's own weights.
    fn collect(
        policy: &ActorCritic,
        venv: &mut VecEnv,
        act: &mut ActBatch,
        n: usize,
        t: usize,
    ) -> Vec<Rollout> {
        let mut rng = HerdRng::seed_from_u64(5);
        let (b, o) = (venv.num_envs(), venv.obs_dim());
        (0..n)
            .map(|i| {
                let mut r = Rollout {
                    sequence: i as u64,
                    ..Rollout::with_capacity(t, b, o, Default::default(), venv.action_space())
                };
                if let Some(core) = act.core.as_ref() {
                    core.write_flat(&mut r.initial_core_state);
                }
                for _ in 0..t {
                    r.obs.extend_from_f32(venv.obs());
                    policy.act(venv.obs(), &mut rng, false, act).unwrap();
                    r.step(venv, act).unwrap();
                    act.end_episodes(venv.terminated(), venv.truncated());
                }
                r.obs.extend_from_f32(venv.obs());
                r
            })
            .collect()
    }

    /// With the weights that acted, the learner's unroll from the carried states gives back
    /// exactly the behaviour log-probabilities: ρ = 1 everywhere, across episode ends inside
    /// an unroll and across unrolls.
    #[test]
    fn the_recurrent_unroll_reproduces_the_behaviour_policy() {
        let spec = PolicySpec {
            hidden: vec![16],
            recurrent: Some(RecurrentSpec { kind: RecurrentKind::Lstm, hidden: 8 }),
            ..PolicySpec::new(2, Space::Discrete { n: 2 })
        };
        let mut learner = ImpalaLearner::new(spec.clone(), ImpalaConfig::default(), 3).unwrap();
        let behaviour = ActorCritic::from_bytes(&learner.policy.to_bytes().unwrap(), "w").unwrap();
        let mut venv = VecEnv::make("CartPoleNoVel-v1", 4, 1, 1).unwrap();
        let mut act = ActBatch::default();
        act.core = Some(CoreState::zeros(4, 8));
        let rollouts = collect(&behaviour, &mut venv, &mut act, 6, 20);
        let ends: usize = rollouts.iter().map(|r| r.terminated.iter().filter(|&&d| d).count()).sum();
        assert!(ends >= 4, "{ends} episodes ended inside the unrolls");
        for r in &rollouts {
            let m = learner.learn(std::slice::from_ref(r), 0.0).unwrap();
            // Only the first update's weights are the behaviour's; later ones drift.
            assert!((m.mean_rho - 1.0).abs() < 1e-5 && m.approx_kl.abs() < 1e-5, "{m:?}");
            learner.policy.params().copy_from(behaviour.params()).unwrap();
        }
        // A wrong initial state shows: the ratios move off 1.
        let mut wrong = rollouts[3].clone();
        wrong.initial_core_state.iter_mut().for_each(|x| *x = 0.5);
        let m = learner.learn(&[wrong], 0.0).unwrap();
        assert!(m.approx_kl.abs() > 1e-5, "{m:?}");
    }

    /// `reward_scale` multiplies the rewards before the truncation bootstrap, whose γ·V(x_final)
    /// is already in the critic's units. With the critic's output layer set to a constant k,
    /// V ≡ k and every V-trace target has a closed form, computed here in f64 from the
    /// rollout's flags: v_s = c·r_s + γ·(k if truncated only, 0 if terminated, v_{s+1}
    /// otherwise), v_T = k; the baseline loss is ½ mean (v_s − k)².
    #[test]
    fn reward_scale_multiplies_the_rewards_before_the_truncation_bootstrap() {
        let spec = PolicySpec { hidden: vec![8], ..PolicySpec::new(4, Space::Discrete { n: 2 }) };
        let (k, gamma) = (3.0f32, 0.99f64);
        let mut venv = VecEnv::make("CartPole-v1", 3, 1, 1).unwrap();
        let mut act = ActBatch::default();
        let behaviour = ImpalaLearner::new(spec.clone(), ImpalaConfig::default(), 3).unwrap().policy;
        let mut rollout = collect(&behaviour, &mut venv, &mut act, 1, 40).remove(0);
        let (t, b) = (rollout.t, rollout.b);
        assert!(
            rollout.terminated.iter().filter(|&&d| d).count() >= 2,
            "random play ends episodes in 40 steps"
        );
        assert!(!rollout.truncated.iter().any(|&d| d) && rollout.truncated_final_obs.is_empty());
        // One mid-rollout step of environment 1 marked as a time-limit truncation, with its final
        // observation (the step's next one: any observation serves).
        let s_trunc = (0..t - 1).find(|&s| !rollout.terminated[s * b + 1]).unwrap();
        rollout.truncated[s_trunc * b + 1] = true;
        rollout
            .truncated_final_obs
            .extend_from_f32(&rollout.obs.to_f32(((s_trunc + 1) * b + 1) * 4..((s_trunc + 1) * b + 2) * 4));
        for c in [1.0f64, 0.1, 7.5] {
            let cfg = ImpalaConfig { reward_scale: c, gamma, ..ImpalaConfig::default() };
            let mut learner = ImpalaLearner::new(spec.clone(), cfg, 3).unwrap();
            let p = learner.policy.params();
            let (w, bias) = (p.get("critic.1.weight").unwrap(), p.get("critic.1.bias").unwrap());
            w.set(&w.zeros_like().unwrap()).unwrap();
            bias.set(&(bias.ones_like().unwrap() * k as f64).unwrap()).unwrap();
            let m = learner.learn(std::slice::from_ref(&rollout), 0.0).unwrap();
            assert!((m.mean_rho - 1.0).abs() < 1e-5, "on-policy: {m:?}");
            let mut sq = 0.0f64;
            for e in 0..b {
                let mut next = k as f64;
                for s in (0..t).rev() {
                    let i = s * b + e;
                    let tail = match (rollout.terminated[i], rollout.truncated[i]) {
                        (true, _) => 0.0,
                        (false, true) => gamma * k as f64,
                        (false, false) => gamma * next,
                    };
                    next = c * rollout.rewards[i] as f64 + tail;
                    sq += (next - k as f64).powi(2);
                }
            }
            let want = 0.5 * sq / (t * b) as f64;
            assert!(
                (m.baseline_loss - want).abs() <= 1e-4 * want.max(1.0),
                "c = {c}: {} vs {want}",
                m.baseline_loss
            );
        }
    }
}
