//! PPO's learner (Schulman et al. 2017, "Proximal Policy Optimization Algorithms"), with
//! CleanRL's `ppo.py` / `ppo_continuous_action.py` conventions, through the distributed loop.
//!
//! One iteration gathers `batch_rollouts` rollouts, computes advantages and value targets,
//! then runs K epochs of shuffled minibatches of the clipped objective (value clipping,
//! entropy bonus, per-minibatch advantage normalisation, global gradient clipping, linear
//! learning-rate annealing, optional early stop once the approximate KL passes `target_kl`)
//! and publishes the new weights.
//!
//! - **Sync** (on-policy): rollouts of weights older than the last update are dropped and
//!   counted as `stale`; advantages are GAE(γ, λ) (Schulman et al. 2016), a time-limit
//!   truncation bootstrapped from V(final observation) as Stable-Baselines3 does.
//! - **Async** (APPO): rollouts up to `learner.max_policy_lag` versions old are used. The lag
//!   is corrected with V-trace (Espeholt et al. 2018, eq. 1 and 4): the value targets are the
//!   V-trace targets v_s and the advantages ρ̄_s(r_s + γ v_{s+1} − V(x_s)), computed with the
//!   learner's current values and π/μ ratios; the surrogate's ratio is taken against the
//!   behaviour policy μ's log-probabilities. This is Sample Factory's APPO (Petrenko et al.
//!   2020, "Sample Factory", §3.3) and RLlib's APPO. Time-limit truncation is bootstrapped as
//!   in IMPALA ([`herd_core::advantage::bootstrap_truncated`]).
//!
//! Recurrent policies (an LSTM core): the first pass unrolls every column of the batch from the
//! core state its actor carried into step 0 (zeroed after every end flag), and the epochs'
//! minibatches are whole sequences — `minibatches` groups of the batch's B columns (at most B),
//! each unrolled again over its T steps from its carried state with backpropagation through
//! time — never shuffled steps, whose order the core needs.
//!
//! Observation normalisation uses running statistics that travel with the weights, so the
//! actors normalise exactly as the learner does; they are updated after each iteration, so an
//! iteration trains with the statistics its rollouts were collected with. Reward scaling
//! divides by the running standard deviation of each environment's discounted return
//! (Gymnasium's `NormalizeReward`, SB3's `VecNormalize`), tracked per actor and environment.

use std::collections::BTreeMap;

use candle_core::Tensor;
use herd_core::HerdRng;
use herd_core::advantage::gae::{GaeInput, GaeOutput, GaeParams, gae};
use herd_core::advantage::truncation::{TruncationInput, TruncationParams, bootstrap_truncated};
use herd_core::advantage::vtrace::{PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace};
use herd_core::loss::ppo::{PpoLossInput, PpoLossParams, ppo_loss};
use herd_core::normalizer::{NORM_EPS, RunningMeanStd};
use herd_core::optim::{LrSchedule, Optimizer, OptimizerKind};
use herd_core::policy::PolicyArchitecture;
use herd_core::policy::{ActorCritic, PolicyOutput};
use herd_core::rollout::Rollout;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::batch::Batch;
use super::files::{file, from_json, json_bytes};
use super::on_policy::{
    actions_tensor, load_actor_critic, normalize_observations, recurrent_terminal_values, save_actor_critic,
    terminal_values,
};
use super::{ActorHints, Algorithm, Intake, LearnMetrics, RolloutAge, Trained};
use crate::config::{PpoConfig, PpoMode, ScheduleName, TrainConfig};
use crate::error::Result;

const STATE_FILE: &str = "ppo_state.json";
/// Scaled rewards are clipped to ±this (Gymnasium's `NormalizeReward` default).
const REWARD_CLIP: f64 = 10.0;

/// What PPO keeps besides the networks and the optimiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct PpoState {
    /// Shuffles the minibatches.
    rng: HerdRng,
    /// Running discounted return of every environment of every actor (reward scaling).
    returns: BTreeMap<u64, Vec<f64>>,
    /// Iterations done.
    iterations: u64,
}

/// The PPO learner.
#[derive(Debug)]
pub struct PpoLearner {
    /// The actor-critic being trained (its weights are what the actors run).
    pub policy: ActorCritic,
    /// The optimiser of `policy`'s parameters.
    pub optimizer: Optimizer,
    cfg: PpoConfig,
    /// On-policy waiting: rollouts per actor and weights version (sync PPO; 0 otherwise).
    rollouts_per_version: u32,
    schedule: LrSchedule,
    state: PpoState,
    pending: Vec<Rollout>,
    vtrace_out: VTraceOutput<f32>,
}

impl PpoLearner {
    /// A fresh learner for `cfg` (algo = "ppo").
    pub fn new(cfg: &TrainConfig) -> Result<Self> {
        let p = cfg.ppo();
        let device = crate::config::device::open(&cfg.learner.device)?;
        let mut policy = ActorCritic::new_on(super::on_policy::policy_spec(cfg)?, cfg.seed, &device)?;
        if p.normalize_observations {
            policy.obs_norm = Some(RunningMeanStd::new(policy.spec().obs_dim, 10.0));
        }
        if p.normalize_rewards {
            policy.reward_norm = Some(RunningMeanStd::new(1, REWARD_CLIP));
        }
        let optimizer = Optimizer::new(
            OptimizerKind::Adam { beta1: 0.9, beta2: 0.999, eps: p.adam_eps, weight_decay: 0.0 },
            policy.params(),
        )?;
        let schedule = match p.lr_schedule {
            ScheduleName::Constant => LrSchedule::Constant,
            ScheduleName::Linear => LrSchedule::Linear { final_fraction: 0.0 },
        };
        Ok(Self {
            policy,
            optimizer,
            schedule,
            state: PpoState {
                rng: HerdRng::seed_from_u64(cfg.seed ^ 0x5050_0000_0000_0001),
                returns: BTreeMap::new(),
                iterations: 0,
            },
            // Sync PPO trains on `batch_rollouts` rollouts of the current version: each of the
            // expected actors brings its share, then waits for the update instead of collecting
            // rollouts that would arrive stale. (Deterministic mode waits after every rollout.)
            rollouts_per_version: if p.mode == PpoMode::Sync && !cfg.learner.deterministic {
                p.batch_rollouts.div_ceil(cfg.actors.count.max(1))
            } else {
                0
            },
            cfg: p,
            pending: Vec::new(),
            vtrace_out: VTraceOutput::zeros(0, 0),
        })
    }

    /// Scales `rewards` (`[T × B]` of `batch`) by the running std of the discounted return of
    /// each environment, updating the statistics step by step as `NormalizeReward` does.
    fn scale_rewards(&mut self, batch: &Batch, rewards: &mut [f32]) {
        let Some(stats) = self.policy.reward_norm.as_mut() else { return };
        let (t, b) = (batch.t, batch.b);
        let gamma = self.cfg.gamma;
        // Column ranges of each actor's rollout in the concatenated batch.
        let mut col = 0;
        while col < b {
            let actor = batch.column_actor[col];
            let end = (col..b).find(|&j| batch.column_actor[j] != actor).unwrap_or(b);
            let width = end - col;
            let ret = self.state.returns.entry(actor).or_insert_with(|| vec![0.0; width]);
            if ret.len() != width {
                *ret = vec![0.0; width];
            }
            for s in 0..t {
                let row = s * b + col..s * b + end;
                for (x, &r) in ret.iter_mut().zip(&rewards[row.clone()]) {
                    *x = *x * gamma + r as f64;
                }
                let n = width as f64;
                let mean = ret.iter().sum::<f64>() / n;
                let var = ret.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
                stats.merge(&[mean], &[var], n);
                let scale = 1.0 / (stats.var[0] + NORM_EPS).sqrt();
                for r in &mut rewards[row.clone()] {
                    *r = (*r as f64 * scale).clamp(-REWARD_CLIP, REWARD_CLIP) as f32;
                }
                for (x, i) in ret.iter_mut().zip(row) {
                    if batch.terminated[i] || batch.truncated[i] {
                        *x = 0.0;
                    }
                }
            }
            col = end;
        }
    }

    /// One PPO iteration on `rollouts`.
    pub fn iterate(&mut self, rollouts: &[Rollout], progress: f64) -> Result<Trained> {
        let o = self.policy.spec().obs_dim;
        let batch = Batch::concat(rollouts, o)?;
        let (t, b, n) = (batch.t, batch.b, batch.len());
        let dev = self.policy.device().clone();
        let gamma = self.cfg.gamma as f32;
        let raw_obs = self.policy.obs_norm.as_ref().map(|_| batch.obs.to_f32(0..n * o));
        let (mut obs, mut final_obs) = (batch.obs.clone(), batch.final_obs.clone());
        if let Some(norm) = &self.policy.obs_norm {
            normalize_observations(norm, &mut obs)?;
            normalize_observations(norm, &mut final_obs)?;
        }
        let mut rewards = batch.rewards.clone();
        self.scale_rewards(&batch, &mut rewards);

        // Values, bootstrap values and current log-probabilities, without gradients.
        let obs_all = obs.tensor(0..(t + 1) * b, o)?.to_device(&dev)?;
        let trunc_only = batch.truncated_only();
        // A recurrent policy: every column's carried initial state, and where its state is
        // zeroed (before the observation after each end flag).
        let recurrent = self.policy.core_hidden().map(|hd| batch.core_inputs(hd)).transpose()?;
        let (out, terminal_values) = match &recurrent {
            None => {
                let out = self.policy.forward(&obs_all)?;
                let tv = terminal_values(&self.policy, &final_obs, &trunc_only)?;
                (out, tv)
            }
            Some((initial, starts)) => {
                let seq = self.policy.forward_sequence(&obs_all, initial, starts)?;
                let tv = recurrent_terminal_values(&self.policy, &final_obs, &trunc_only, &seq.h, &seq.c)?;
                (PolicyOutput { head: seq.head, value: seq.value }, tv)
            }
        };
        let values_v: Vec<f32> = out.value.narrow(0, 0, n)?.to_vec1()?;
        let bootstrap: Vec<f32> = out.value.narrow(0, n, b)?.to_vec1()?;
        let actions_t = actions_tensor(batch.discrete.clone(), batch.continuous.clone(), n, &dev)?;

        let (advantages, returns) = match self.cfg.mode {
            PpoMode::Sync => {
                let mut g = GaeOutput::zeros(t, b);
                let input = GaeInput {
                    rewards: &rewards,
                    values: &values_v,
                    terminated: &batch.terminated,
                    truncated: &batch.truncated,
                    terminal_values: &terminal_values,
                    last_value: &bootstrap,
                    t,
                    b,
                };
                gae(&input, &GaeParams { gamma: self.cfg.gamma, lambda: self.cfg.gae_lambda }, &mut g)?;
                (g.advantages, g.returns)
            }
            PpoMode::Async => {
                let head = out.head.narrow(0, 0, n)?;
                let logp: Vec<f32> = self.policy.log_prob(&head, &actions_t)?.to_vec1()?;
                let log_rhos: Vec<f32> =
                    logp.iter().zip(&batch.behaviour_log_probs).map(|(p, m)| p - m).collect();
                let mut folded = rewards.clone();
                let input = TruncationInput { truncated_only: &trunc_only, final_values: &terminal_values };
                bootstrap_truncated(&mut folded, &input, &TruncationParams { gamma: self.cfg.gamma })?;
                let discounts: Vec<f32> = batch
                    .terminated
                    .iter()
                    .zip(&batch.truncated)
                    .map(|(&te, &tr)| if te || tr { 0.0 } else { gamma })
                    .collect();
                if self.vtrace_out.vs.len() != n {
                    self.vtrace_out = VTraceOutput::zeros(t, b);
                }
                let input = VTraceInput {
                    log_rhos: &log_rhos,
                    discounts: &discounts,
                    rewards: &folded,
                    values: &values_v,
                    bootstrap_value: &bootstrap,
                    t,
                    b,
                };
                let params = VTraceParams {
                    clip_rho_threshold: Some(1.0),
                    clip_pg_rho_threshold: Some(1.0),
                    clip_c_threshold: Some(1.0),
                    lambda: self.cfg.gae_lambda,
                    pg_advantage: PgAdvantage::Paper,
                };
                vtrace(&input, &params, &mut self.vtrace_out)?;
                (self.vtrace_out.pg_advantages.clone(), self.vtrace_out.vs.clone())
            }
        };

        let obs_t = obs_all.narrow(0, 0, n)?;
        let adv_t = Tensor::from_vec(advantages, n, &dev)?;
        let ret_t = Tensor::from_vec(returns, n, &dev)?;
        let old_logp_t = Tensor::from_slice(&batch.behaviour_log_probs, n, &dev)?;
        let old_v_t = Tensor::from_vec(values_v, n, &dev)?;
        let params = PpoLossParams {
            clip_eps: self.cfg.clip_coef,
            vf_coef: self.cfg.vf_coef,
            ent_coef: self.cfg.ent_coef,
            clip_vloss: self.cfg.clip_value_loss,
            normalize_advantages: self.cfg.normalize_advantages,
        };
        let lr = self.schedule.lr(self.cfg.lr, progress);
        // Feed-forward: minibatches of shuffled steps. Recurrent: of shuffled whole columns.
        let units = if recurrent.is_some() { b } else { n };
        let mb = units.div_ceil(self.cfg.minibatches as usize).max(1);
        let mut order: Vec<u32> = (0..units as u32).collect();
        let mut rows: Vec<u32> = Vec::with_capacity(n);
        let mut updates = 0u64;
        let mut m = LearnMetrics { learning_rate: lr, env_steps: n as u64, ..Default::default() };
        'epochs: for _ in 0..self.cfg.epochs {
            // Fisher–Yates shuffle with the learner's own generator (checkpointed).
            for i in (1..units).rev() {
                let j = self.state.rng.random_range(0..=i);
                order.swap(i, j);
            }
            let mut kl_sum = 0.0;
            let mut kl_n = 0usize;
            for chunk in order.chunks(mb) {
                let (chunk, out) = match &recurrent {
                    None => (chunk, None),
                    Some((initial, starts)) => {
                        // The minibatch's columns over all T steps, time-major, unrolled from
                        // their carried states.
                        rows.clear();
                        for s in 0..t {
                            rows.extend(chunk.iter().map(|&j| (s * b) as u32 + j));
                        }
                        let sub = initial.select(chunk.iter().map(|&j| j as usize));
                        let sub_starts: Vec<bool> = rows.iter().map(|&r| starts[r as usize]).collect();
                        let idx = Tensor::from_slice(&rows, rows.len(), &dev)?;
                        let seq =
                            self.policy.forward_sequence(&obs_t.index_select(&idx, 0)?, &sub, &sub_starts)?;
                        (&rows[..], Some(PolicyOutput { head: seq.head, value: seq.value }))
                    }
                };
                // A minibatch of one sample cannot be normalised; skip such a remainder.
                if chunk.len() < 2 && self.cfg.normalize_advantages {
                    continue;
                }
                let idx = Tensor::from_slice(chunk, chunk.len(), &dev)?;
                let out = match out {
                    Some(out) => out,
                    None => self.policy.forward(&obs_t.index_select(&idx, 0)?)?,
                };
                let new_logp = self.policy.log_prob(&out.head, &actions_t.index_select(&idx, 0)?)?;
                let entropy = self.policy.entropy(&out.head)?;
                let loss = ppo_loss(
                    &PpoLossInput {
                        new_logprob: &new_logp,
                        old_logprob: &old_logp_t.index_select(&idx, 0)?,
                        advantages: &adv_t.index_select(&idx, 0)?,
                        returns: &ret_t.index_select(&idx, 0)?,
                        values: &out.value,
                        old_values: &old_v_t.index_select(&idx, 0)?,
                        entropy: &entropy,
                    },
                    &params,
                )?;
                let grads = loss.loss.backward()?;
                let stats =
                    self.optimizer.step(self.policy.params(), &grads, lr, Some(self.cfg.max_grad_norm))?;
                updates += 1;
                kl_sum += loss.approx_kl;
                kl_n += 1;
                m.policy_loss = loss.policy_loss.to_scalar::<f32>()? as f64;
                m.baseline_loss = loss.value_loss.to_scalar::<f32>()? as f64;
                m.entropy = loss.entropy_loss.to_scalar::<f32>()? as f64;
                m.grad_norm = stats.grad_norm;
                m.approx_kl = loss.approx_kl;
            }
            if let Some(target) = self.cfg.target_kl
                && kl_n > 0
                && kl_sum / kl_n as f64 > target
            {
                break 'epochs;
            }
        }
        if let (Some(norm), Some(raw)) = (self.policy.obs_norm.as_mut(), raw_obs) {
            norm.update(&raw)?;
        }
        self.state.iterations += 1;
        Ok(Trained { updates, metrics: m })
    }
}

impl Algorithm for PpoLearner {
    fn offer(&mut self, rollout: Rollout, age: RolloutAge) -> Result<Intake> {
        if self.cfg.mode == PpoMode::Sync && age.before_last_update {
            return Ok(Intake::Dropped("stale"));
        }
        self.pending.push(rollout);
        Ok(Intake::Used)
    }

    fn train(&mut self, progress: f64) -> Result<Option<Trained>> {
        if self.pending.len() < self.cfg.batch_rollouts as usize {
            return Ok(None);
        }
        let batch = std::mem::take(&mut self.pending);
        self.iterate(&batch, progress).map(Some)
    }

    fn at_boundary(&self) -> bool {
        self.pending.is_empty()
    }

    fn actor_weights(&self) -> Result<Vec<u8>> {
        Ok(self.policy.to_bytes()?)
    }

    /// Sync PPO's on-policy waiting.
    fn actor_hints(&self, _progress: f64) -> ActorHints {
        ActorHints { rollouts_per_version: self.rollouts_per_version, ..ActorHints::default() }
    }

    fn architecture(&self) -> PolicyArchitecture {
        PolicyArchitecture::ActorCritic(self.policy.spec().clone())
    }

    fn save(&self) -> Result<Vec<(String, Vec<u8>)>> {
        let mut files = save_actor_critic(&self.policy, &self.optimizer)?;
        files.push((STATE_FILE.into(), json_bytes(&self.state, STATE_FILE)?));
        Ok(files)
    }

    fn load(&mut self, files: &BTreeMap<String, Vec<u8>>, source: &str) -> Result<()> {
        load_actor_critic(&mut self.policy, &mut self.optimizer, files, source)?;
        self.state = from_json(file(files, STATE_FILE, source)?, &format!("{source}/{STATE_FILE}"))?;
        self.pending.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use herd_core::rollout::RolloutActions;

    fn config(extra: &str) -> TrainConfig {
        let text = format!(
            "algo = \"ppo\"\nenv_id = \"CartPole-v1\"\nseed = 1\ntotal_env_steps = 1000\n[actors]\nnum_envs = 4\nunroll_length = 8\n[ppo]\nbatch_rollouts = 2\n{extra}"
        );
        TrainConfig::parse(&text, &[]).unwrap()
    }

    fn rollout(actor: u64, seed: u64) -> Rollout {
        let (t, b, o) = (8, 4, 4);
        let mut rng = HerdRng::seed_from_u64(seed);
        Rollout {
            actor_id: actor,
            sequence: 0,
            policy_version: 1,
            t,
            b,
            obs: (0..(t + 1) * b * o).map(|_| rng.random_range(-0.1f32..0.1)).collect::<Vec<_>>().into(),
            actions: RolloutActions::Discrete((0..t * b).map(|_| rng.random_range(0..2)).collect()),
            behaviour_log_probs: vec![(0.5f32).ln(); t * b],
            behaviour_logits: vec![],
            rewards: vec![1.0; t * b],
            terminated: (0..t * b).map(|i| i == 13).collect(),
            truncated: (0..t * b).map(|i| i == 22).collect(),
            truncated_final_obs: vec![0.05f32; o].into(),
            episodes: vec![],
            actor_state: vec![],
            initial_core_state: vec![],
        }
    }

    #[test]
    fn an_iteration_is_epochs_times_minibatches_optimizer_steps() {
        let mut p = PpoLearner::new(&config("epochs = 3\nminibatches = 4\n")).unwrap();
        let t = p.iterate(&[rollout(0, 1), rollout(1, 2)], 0.0).unwrap();
        // 2 rollouts × 8 steps × 4 envs = 64 transitions: 4 minibatches of 16, 3 epochs.
        assert_eq!(t.updates, 12);
        assert_eq!(p.optimizer.steps(), 12);
        assert_eq!(t.metrics.env_steps, 64);
        assert!(t.metrics.policy_loss.is_finite() && t.metrics.baseline_loss > 0.0);
    }

    /// A recurrent policy: minibatches are whole columns (8 columns in 4 minibatches of 2
    /// sequences of all 8 steps), sync and async, from the rollouts' carried core states.
    #[test]
    fn a_recurrent_iteration_trains_on_minibatches_of_whole_sequences() {
        for mode in ["sync", "async"] {
            let cfg = config(&format!(
                "mode = \"{mode}\"\nepochs = 3\nminibatches = 4\n[policy]\nhidden = [8]\nrecurrent = {{ kind = \"lstm\", hidden = 6 }}\n"
            ));
            let mut p = PpoLearner::new(&cfg).unwrap();
            let with_core = |actor, seed| {
                let mut r = rollout(actor, seed);
                r.initial_core_state = (0..2 * 4 * 6).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect();
                r
            };
            let t = p.iterate(&[with_core(0, 1), with_core(1, 2)], 0.0).unwrap();
            assert_eq!(t.updates, 12, "{mode}");
            assert!(t.metrics.policy_loss.is_finite() && t.metrics.baseline_loss > 0.0, "{mode}");
            // More minibatches than columns: one column each.
            let cfg = config(&format!(
                "mode = \"{mode}\"\nepochs = 1\nminibatches = 32\n[policy]\nhidden = []\nrecurrent = {{ kind = \"lstm\", hidden = 6 }}\n"
            ));
            let mut p = PpoLearner::new(&cfg).unwrap();
            let t = p.iterate(&[with_core(0, 1), with_core(1, 2)], 0.0).unwrap();
            assert_eq!(t.updates, 8, "{mode}");
            // A rollout without its core state is an error, not a silent zero state.
            assert!(p.iterate(&[rollout(0, 1), rollout(1, 2)], 0.0).is_err());
        }
    }

    #[test]
    fn target_kl_stops_after_the_first_epoch() {
        let mut p =
            PpoLearner::new(&config("epochs = 10\nminibatches = 2\ntarget_kl = 1e-12\nlr = 0.01\n")).unwrap();
        let t = p.iterate(&[rollout(0, 1), rollout(1, 2)], 0.0).unwrap();
        assert_eq!(t.updates, 2, "one epoch of two minibatches, then the KL stop");
    }

    #[test]
    fn sync_drops_rollouts_older_than_the_last_update_and_async_keeps_them() {
        let old = RolloutAge { versions_behind: 1, before_last_update: true };
        let mut p = PpoLearner::new(&config("")).unwrap();
        assert_eq!(p.offer(rollout(0, 1), old).unwrap(), Intake::Dropped("stale"));
        let mut a = PpoLearner::new(&config("mode = \"async\"\n")).unwrap();
        assert_eq!(a.offer(rollout(0, 1), old).unwrap(), Intake::Used);
        assert!(!a.at_boundary());
        assert!(a.train(0.0).unwrap().is_none(), "one of two rollouts: no update yet");
        a.offer(rollout(1, 2), old).unwrap();
        assert!(a.train(0.0).unwrap().is_some_and(|t| t.updates == 16));
        assert!(a.at_boundary());
    }

    #[test]
    fn reward_scaling_divides_by_the_return_std_per_environment() {
        let mut p = PpoLearner::new(&config("normalize_rewards = true\n")).unwrap();
        let r = rollout(7, 3);
        let batch = Batch::concat(std::slice::from_ref(&r), 4).unwrap();
        let mut rewards = batch.rewards.clone();
        p.scale_rewards(&batch, &mut rewards);
        // Every environment's running return is tracked; the scaled rewards are 1/σ.
        assert_eq!(p.state.returns[&7].len(), 4);
        let var = p.policy.reward_norm.as_ref().unwrap().var[0];
        let last_row = &rewards[7 * 4..8 * 4];
        for &x in last_row {
            assert!((x as f64 - 1.0 / (var + NORM_EPS).sqrt()).abs() < 1e-5, "{x} vs var {var}");
        }
    }

    #[test]
    fn a_checkpoint_round_trips_byte_for_byte() {
        let cfg = config("normalize_observations = true\nnormalize_rewards = true\n");
        let mut p = PpoLearner::new(&cfg).unwrap();
        p.offer(rollout(0, 1), RolloutAge { versions_behind: 0, before_last_update: false }).unwrap();
        p.offer(rollout(1, 2), RolloutAge { versions_behind: 0, before_last_update: false }).unwrap();
        p.train(0.1).unwrap();
        let saved: BTreeMap<String, Vec<u8>> = p.save().unwrap().into_iter().collect();
        let mut q = PpoLearner::new(&cfg).unwrap();
        q.load(&saved, "test").unwrap();
        let again: BTreeMap<String, Vec<u8>> = q.save().unwrap().into_iter().collect();
        assert_eq!(saved, again);
    }
}
