//! IMPALA's learner step (Espeholt et al. 2018): V-trace targets from the learner's current
//! value estimates, then one gradient step on
//!
//! ```text
//! L = −mean_s ρ̄_s^pg-clipped advantage_s · log π(a_s|x_s)          (policy gradient, eq. 4)
//!     + baseline_coef · ½ mean_s (v_s − V(x_s))²                     (baseline)
//!     − entropy_coef · mean_s H(π(·|x_s))                            (entropy bonus)
//! ```
//!
//! Synchronous and transport-free: [`ImpalaLearner::learn`] takes validated rollouts and
//! returns metrics, so tests drive it in-process and the server runs it on its own thread.
//!
//! Truncation: a step that ended by the time limit is bootstrapped from the value of its final
//! observation, folded into the reward (`r + γ·V(x_final)`) with the trace cut there, as SB3
//! does for GAE.

use candle_core::{Device, Tensor};
use herd_core::optim::{LrSchedule, Optimizer, OptimizerKind};
use herd_core::policy::{ActorCritic, PolicySpec, with_f32_slice};
use herd_core::rollout::{Actions, Rollout};
use herd_core::vtrace::{PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace};

use crate::config::{ImpalaConfig, OptimizerName, ScheduleName};
use crate::error::{LearnerError, Result};

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LearnMetrics {
    pub policy_loss: f64,
    pub baseline_loss: f64,
    pub entropy: f64,
    pub grad_norm: f64,
    pub learning_rate: f64,
    /// Mean importance ratio π/μ before clipping.
    pub mean_rho: f64,
    /// Mean of log μ − log π, an estimate of KL(μ‖π).
    pub approx_kl: f64,
    /// Transitions in the batch.
    pub env_steps: u64,
}

/// The learner's model and optimiser.
#[derive(Debug)]
pub struct ImpalaLearner {
    pub policy: ActorCritic,
    pub optimizer: Optimizer,
    cfg: ImpalaConfig,
    schedule: LrSchedule,
    vtrace_out: VTraceOutput<f32>,
}

impl ImpalaLearner {
    /// A new learner with a freshly initialised policy.
    pub fn new(spec: PolicySpec, cfg: ImpalaConfig, seed: u64) -> Result<Self> {
        let policy = ActorCritic::new(spec, seed)?;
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
        Ok(Self { policy, optimizer, cfg, schedule, vtrace_out: VTraceOutput::zeros(0, 0) })
    }

    /// One update on `rollouts` (same T; concatenated along B). `progress` ∈ [0, 1] is the
    /// fraction of the step budget used, for the learning-rate schedule.
    pub fn learn(&mut self, rollouts: &[Rollout], progress: f64) -> Result<LearnMetrics> {
        let first = rollouts.first().ok_or_else(|| LearnerError::Config("learn: empty batch".into()))?;
        let t = first.t;
        if rollouts.iter().any(|r| r.t != t) {
            return Err(LearnerError::Config("learn: rollouts of different lengths in one batch".into()));
        }
        let o = self.policy.spec().obs_dim;
        let b: usize = rollouts.iter().map(|r| r.b).sum();
        let n = t * b;
        let dev = Device::Cpu;

        // Concatenate along B, time-major: row (s, j) is step s of environment j.
        let mut obs = Vec::with_capacity((t + 1) * b * o);
        for s in 0..=t {
            for r in rollouts {
                obs.extend_from_slice(&r.obs[s * r.b * o..(s + 1) * r.b * o]);
            }
        }
        let cat_tb = |get: &dyn Fn(&Rollout) -> &[f32]| {
            let mut v = Vec::with_capacity(n);
            for s in 0..t {
                for r in rollouts {
                    v.extend_from_slice(&get(r)[s * r.b..(s + 1) * r.b]);
                }
            }
            v
        };
        let behaviour = cat_tb(&|r| &r.behaviour_log_probs);
        let mut rewards = cat_tb(&|r| &r.rewards);
        let mut done = Vec::with_capacity(n);
        let mut trunc_only = Vec::with_capacity(n);
        for s in 0..t {
            for r in rollouts {
                for j in 0..r.b {
                    let (te, tr) = (r.terminated[s * r.b + j], r.truncated[s * r.b + j]);
                    done.push(te || tr);
                    trunc_only.push(tr && !te);
                }
            }
        }
        // Final observations of truncated steps in the concatenated (s, j) order.
        let mut final_obs = Vec::new();
        {
            let mut cursor: Vec<usize> = vec![0; rollouts.len()];
            for s in 0..t {
                for (ri, r) in rollouts.iter().enumerate() {
                    for j in 0..r.b {
                        let i = s * r.b + j;
                        if r.truncated[i] && !r.terminated[i] {
                            let k = cursor[ri];
                            final_obs.extend_from_slice(&r.truncated_final_obs[k * o..(k + 1) * o]);
                            cursor[ri] += 1;
                        }
                    }
                }
            }
        }

        let obs_t = Tensor::from_vec(obs, ((t + 1) * b, o), &dev)?;
        let out = self.policy.forward(&obs_t)?;
        let head = out.head.narrow(0, 0, n)?;
        let values = out.value.narrow(0, 0, n)?;
        let bootstrap: Vec<f32> = out.value.narrow(0, n, b)?.to_vec1()?;
        let actions_t = match (&rollouts[0].actions, self.policy.spec().action_space.flat_dim()) {
            (Actions::Discrete(_), _) => {
                let mut a = Vec::with_capacity(n);
                for s in 0..t {
                    for r in rollouts {
                        if let Actions::Discrete(x) = &r.actions {
                            a.extend_from_slice(&x[s * r.b..(s + 1) * r.b]);
                        }
                    }
                }
                Tensor::from_vec(a, n, &dev)?
            }
            (Actions::Continuous(_), d) => {
                let mut a = Vec::with_capacity(n * d);
                for s in 0..t {
                    for r in rollouts {
                        if let Actions::Continuous(x) = &r.actions {
                            a.extend_from_slice(&x[s * r.b * d..(s + 1) * r.b * d]);
                        }
                    }
                }
                Tensor::from_vec(a, (n, d), &dev)?
            }
        };
        let logp = self.policy.log_prob(&head, &actions_t)?;
        let logp_v: Vec<f32> = logp.to_vec1()?;
        let values_v: Vec<f32> = values.to_vec1()?;

        let gamma = self.cfg.gamma as f32;
        if !final_obs.is_empty() {
            let k = final_obs.len() / o;
            let v_final = self.policy.value(&Tensor::from_vec(final_obs, (k, o), &dev)?)?;
            let mut v_final_iter = Vec::with_capacity(k);
            with_f32_slice(&v_final, |v| v_final_iter.extend_from_slice(v))?;
            let mut it = v_final_iter.into_iter();
            for (r, &tr) in rewards.iter_mut().zip(&trunc_only) {
                if tr {
                    *r += gamma * it.next().unwrap_or(0.0);
                }
            }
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
            let a = &mut self.vtrace_out.pg_advantages;
            let mean = a.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
            let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let scale = 1.0 / (var.sqrt() + 1e-8);
            a.iter_mut().for_each(|x| *x = ((*x as f64 - mean) * scale) as f32);
        }
        let adv = Tensor::from_slice(&self.vtrace_out.pg_advantages, n, &dev)?;
        let policy_loss = (logp * adv)?.mean_all()?.neg()?;
        let baseline_loss = ((vs - &values)?.sqr()?.mean_all()? * 0.5)?;
        let entropy = self.policy.entropy(&head)?.mean_all()?;
        let loss = ((&policy_loss + (&baseline_loss * self.cfg.baseline_coef)?)?
            - (&entropy * self.cfg.entropy_coef)?)?;
        let grads = loss.backward()?;
        let lr = self.schedule.lr(self.cfg.lr, progress);
        let stats = self.optimizer.step(self.policy.params(), &grads, lr, Some(self.cfg.max_grad_norm))?;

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
            env_steps: n as u64,
        })
    }
}
