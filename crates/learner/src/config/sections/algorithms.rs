//! The hyperparameters of each algorithm: IMPALA, PPO, DQN and SAC, one section each, with the
//! optimiser and learning-rate choices they share; each section's `check` holds its ranges.

use serde::{Deserialize, Serialize};

use crate::config::ActorsConfig;
use crate::config::check::{Check, MAX_LAYER_WIDTH, left_open, widths_in_range};

/// Which optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OptimizerName {
    /// Adam (ε = `adam_eps`).
    Adam,
    /// RMSProp as TorchBeast's IMPALA (α = `rmsprop_alpha`, ε = `rmsprop_eps`).
    Rmsprop,
}

/// How the learning rate changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ScheduleName {
    /// Constant.
    Constant,
    /// Linear decay to 0 over `total_env_steps` (TorchBeast's IMPALA default).
    Linear,
}

/// IMPALA (Espeholt et al. 2018) hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ImpalaConfig {
    /// Discount γ.
    pub gamma: f64,
    /// Learning rate.
    pub lr: f64,
    /// Learning-rate schedule.
    pub lr_schedule: ScheduleName,
    /// Optimiser.
    pub optimizer: OptimizerName,
    /// Adam's ε.
    pub adam_eps: f64,
    /// RMSProp's smoothing constant α.
    pub rmsprop_alpha: f64,
    /// RMSProp's ε.
    pub rmsprop_eps: f64,
    /// Every reward is multiplied by this before V-trace, so the critic learns returns in these
    /// units (the episode returns reported are the environment's own). The critic's output
    /// starts near 0 and Adam moves each weight by about `lr` per update, so a critic that must
    /// reach 1/(1 − γ) = 100 (CartPole at γ = 0.99) lags its targets for its whole run: its
    /// advantages are biased and noisy, and the solved policy drifts and falls back. Scaled
    /// to about 10, it keeps up. `entropy_coef` is relative to the scaled advantages.
    pub reward_scale: f64,
    /// Weight of the baseline (value) loss ½(v_s − V(x_s))² (paper: 0.5).
    pub baseline_coef: f64,
    /// Weight of the entropy bonus.
    pub entropy_coef: f64,
    /// Global gradient-norm clip (TorchBeast: 40).
    pub max_grad_norm: f64,
    /// V-trace ρ̄ (paper: 1).
    pub clip_rho_threshold: f64,
    /// V-trace ρ̄ of the policy-gradient term (paper: 1).
    pub clip_pg_rho_threshold: f64,
    /// V-trace c̄ (paper: 1).
    pub clip_c_threshold: f64,
    /// V-trace λ (Remark 1; 1 is the paper's eq. 1).
    pub lambda: f64,
    /// Rollouts concatenated into one learner batch.
    pub batch_rollouts: u32,
    /// Standardise the policy-gradient advantages over each batch (as CleanRL's PPO does; not
    /// in the IMPALA paper). It keeps the policy step's scale independent of the return scale.
    pub normalize_advantages: bool,
    /// Normalise observations with running statistics (shipped to the actors with the
    /// weights), as `ppo.normalize_observations` does; what small-valued observations such as
    /// CartPoleNoVel's `[x, θ]` need to reach a recurrent core at a usable scale.
    pub normalize_observations: bool,
}

impl Default for ImpalaConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            lr: 1e-3,
            lr_schedule: ScheduleName::Constant,
            optimizer: OptimizerName::Adam,
            adam_eps: 1e-5,
            rmsprop_alpha: 0.99,
            rmsprop_eps: 0.01,
            reward_scale: 1.0,
            baseline_coef: 0.5,
            entropy_coef: 0.01,
            max_grad_norm: 40.0,
            clip_rho_threshold: 1.0,
            clip_pg_rho_threshold: 1.0,
            clip_c_threshold: 1.0,
            lambda: 1.0,
            batch_rollouts: 1,
            normalize_advantages: false,
            normalize_observations: false,
        }
    }
}

impl ImpalaConfig {
    /// Checks every key against its range.
    pub(crate) fn check(&self, c: &mut Check) {
        c.range("gamma", self.gamma, 0.0..=1.0);
        c.range("lr", self.lr, left_open(0.0, 1.0));
        c.positive("adam_eps", self.adam_eps);
        c.range("rmsprop_alpha", self.rmsprop_alpha, 0.0..1.0);
        c.positive("rmsprop_eps", self.rmsprop_eps);
        c.positive_finite("reward_scale", self.reward_scale);
        c.at_least_finite("baseline_coef", self.baseline_coef, 0.0);
        c.at_least_finite("entropy_coef", self.entropy_coef, 0.0);
        c.positive("max_grad_norm", self.max_grad_norm);
        c.positive("clip_rho_threshold", self.clip_rho_threshold);
        c.positive("clip_pg_rho_threshold", self.clip_pg_rho_threshold);
        c.positive("clip_c_threshold", self.clip_c_threshold);
        c.range("lambda", self.lambda, 0.0..=1.0);
        c.range("batch_rollouts", self.batch_rollouts, 1..=1024);
    }
}

/// How PPO treats rollouts of older policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PpoMode {
    /// On-policy: every iteration trains only on rollouts of the newest weights; older ones
    /// are dropped and counted as `stale`.
    Sync,
    /// Asynchronous (APPO): rollouts up to `learner.max_policy_lag` versions old are used, with
    /// V-trace targets and advantages correcting for the lag (Espeholt et al. 2018; as Sample
    /// Factory's APPO, Petrenko et al. 2020), and the clipped ratio taken against the
    /// behaviour policy's log-probabilities.
    Async,
}

/// PPO (Schulman et al. 2017) hyperparameters; defaults are CleanRL's `ppo.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Sync or async (APPO).
    pub mode: PpoMode,
    /// Discount γ.
    pub gamma: f64,
    /// GAE λ (sync) / V-trace λ (async).
    pub gae_lambda: f64,
    /// Learning rate.
    pub lr: f64,
    /// Learning-rate schedule (CleanRL anneals linearly).
    pub lr_schedule: ScheduleName,
    /// Adam's ε.
    pub adam_eps: f64,
    /// Rollouts (of all actors) gathered for one iteration.
    pub batch_rollouts: u32,
    /// Epochs K over each iteration's batch.
    pub epochs: u32,
    /// Minibatches per epoch (shuffled transitions).
    pub minibatches: u32,
    /// Clip ε of the surrogate objective.
    pub clip_coef: f64,
    /// Clip the value loss around the old values (CleanRL's `clip_vloss`).
    pub clip_value_loss: bool,
    /// Weight of the value loss.
    pub vf_coef: f64,
    /// Weight of the entropy bonus.
    pub ent_coef: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Stop the epochs early once the approximate KL exceeds this (none: never).
    pub target_kl: Option<f64>,
    /// Standardise advantages per minibatch.
    pub normalize_advantages: bool,
    /// Normalise observations with running statistics (shipped to the actors with the weights).
    pub normalize_observations: bool,
    /// Scale rewards by the running standard deviation of the discounted return.
    pub normalize_rewards: bool,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            mode: PpoMode::Sync,
            gamma: 0.99,
            gae_lambda: 0.95,
            lr: 2.5e-4,
            lr_schedule: ScheduleName::Linear,
            adam_eps: 1e-5,
            batch_rollouts: 4,
            epochs: 4,
            minibatches: 4,
            clip_coef: 0.2,
            clip_value_loss: true,
            vf_coef: 0.5,
            ent_coef: 0.01,
            max_grad_norm: 0.5,
            target_kl: None,
            normalize_advantages: true,
            normalize_observations: false,
            normalize_rewards: false,
        }
    }
}

impl PpoConfig {
    /// Checks every key against its range; `actors` sets how many transitions an iteration has,
    /// the most minibatches it can be split into.
    pub(crate) fn check(&self, c: &mut Check, actors: &ActorsConfig) {
        c.range("gamma", self.gamma, 0.0..=1.0);
        c.range("gae_lambda", self.gae_lambda, 0.0..=1.0);
        c.range("lr", self.lr, left_open(0.0, 1.0));
        c.positive("adam_eps", self.adam_eps);
        c.range("batch_rollouts", self.batch_rollouts, 1..=1024);
        c.range("epochs", self.epochs, 1..=1000);
        // Saturating: out-of-range actor counts are reported on their own and must not overflow.
        let batch = u64::from(self.batch_rollouts)
            .saturating_mul(u64::from(actors.num_envs))
            .saturating_mul(u64::from(actors.unroll_length));
        c.require(
            (1..=batch).contains(&u64::from(self.minibatches)),
            "minibatches",
            self.minibatches,
            format_args!("in [1, {batch}] (the transitions per iteration)"),
        );
        c.positive("clip_coef", self.clip_coef);
        c.at_least("vf_coef", self.vf_coef, 0.0);
        c.at_least("ent_coef", self.ent_coef, 0.0);
        c.positive("max_grad_norm", self.max_grad_norm);
        if let Some(k) = self.target_kl {
            c.positive("target_kl", k);
        }
    }
}

/// DQN-family hyperparameters (Ape-X style: Horgan et al. 2018).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DqnConfig {
    /// Discount γ.
    pub gamma: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// Adam's ε.
    pub adam_eps: f64,
    /// Multi-step return length n (Sutton 1988; Hessel et al. 2018).
    pub n_step: u32,
    /// Double DQN targets (van Hasselt et al. 2016) instead of max over the target network.
    pub double: bool,
    /// Dueling value/advantage heads (Wang et al. 2016).
    pub dueling: bool,
    /// Hidden widths of the Q-network.
    pub hidden: Vec<usize>,
    /// Target network: Polyak weight τ per update (1 = hard copy).
    pub tau: f64,
    /// Target network updated every this many gradient updates.
    pub target_update_every: u32,
    /// Huber loss threshold δ (Mnih et al. 2015 clip the TD error at 1).
    pub huber_delta: f64,
    /// Global gradient-norm clip (Ape-X: 40).
    pub max_grad_norm: f64,
    /// Base exploration ε of Ape-X's ε_i = ε^(1 + α·i/(N−1)).
    pub epsilon: f64,
    /// Ape-X's α.
    pub epsilon_alpha: f64,
    /// Before this fraction of the run, every actor's ε is at least a floor annealed linearly
    /// from 1 to 0 (as SB3's exploration schedule); 0 disables the floor.
    pub exploration_fraction: f64,
}

impl Default for DqnConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            lr: 1e-3,
            adam_eps: 1.5e-4,
            n_step: 3,
            double: true,
            dueling: true,
            hidden: vec![256, 256],
            tau: 1.0,
            target_update_every: 250,
            huber_delta: 1.0,
            max_grad_norm: 10.0,
            epsilon: 0.4,
            epsilon_alpha: 7.0,
            exploration_fraction: 0.1,
        }
    }
}

impl DqnConfig {
    /// Checks every key against its range.
    pub(crate) fn check(&self, c: &mut Check) {
        c.range("gamma", self.gamma, 0.0..=1.0);
        c.range("lr", self.lr, left_open(0.0, 1.0));
        c.positive("adam_eps", self.adam_eps);
        c.range("n_step", self.n_step, 1..=1000);
        c.require(
            !self.hidden.is_empty() || !self.dueling,
            "hidden",
            format_args!("{:?}", self.hidden),
            "non-empty with dueling",
        );
        c.layer_widths("hidden", &self.hidden);
        c.range("tau", self.tau, left_open(0.0, 1.0));
        c.at_least("target_update_every", self.target_update_every, 1);
        c.positive("huber_delta", self.huber_delta);
        c.positive("max_grad_norm", self.max_grad_norm);
        c.range("epsilon", self.epsilon, 0.0..=1.0);
        c.at_least("epsilon_alpha", self.epsilon_alpha, 0.0);
        c.range("exploration_fraction", self.exploration_fraction, 0.0..=1.0);
    }
}

/// SAC hyperparameters (Haarnoja et al. 2018); defaults are CleanRL's
/// `sac_continuous_action.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Discount γ.
    pub gamma: f64,
    /// Polyak weight τ of the target critics.
    pub tau: f64,
    /// Actor learning rate.
    pub policy_lr: f64,
    /// Critic learning rate.
    pub q_lr: f64,
    /// Temperature learning rate.
    pub alpha_lr: f64,
    /// Tune the temperature α automatically towards `target_entropy`.
    pub autotune: bool,
    /// Initial (or fixed, without autotune) temperature α.
    pub alpha: f64,
    /// Target entropy H̄ (none: −action dimension).
    pub target_entropy: Option<f64>,
    /// Hidden widths of actor and critics.
    pub hidden: Vec<usize>,
    /// The actor (and α) is updated every this many critic updates (CleanRL: 2, TD3-style).
    pub policy_update_every: u32,
    /// Multi-step return length.
    pub n_step: u32,
    /// Gradient-norm clip (none: no clipping, as SAC's paper).
    pub max_grad_norm: Option<f64>,
    /// The actors' exploration noise: "white" (independent per step, SAC's paper) or "pink"
    /// (1/f, correlated over time; Eberhard et al. 2023), which also drives the random warm-up.
    #[schemars(with = "serde_json::Value")]
    pub action_noise: herd_core::noise::ActionNoise,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            tau: 0.005,
            policy_lr: 3e-4,
            q_lr: 1e-3,
            alpha_lr: 1e-3,
            autotune: true,
            alpha: 0.2,
            target_entropy: None,
            hidden: vec![256, 256],
            policy_update_every: 2,
            n_step: 1,
            max_grad_norm: None,
            action_noise: herd_core::noise::ActionNoise::White,
        }
    }
}

impl SacConfig {
    /// Checks every key against its range.
    pub(crate) fn check(&self, c: &mut Check) {
        c.range("gamma", self.gamma, 0.0..=1.0);
        c.range("tau", self.tau, left_open(0.0, 1.0));
        c.range("policy_lr", self.policy_lr, left_open(0.0, 1.0));
        c.range("q_lr", self.q_lr, left_open(0.0, 1.0));
        c.range("alpha_lr", self.alpha_lr, left_open(0.0, 1.0));
        c.positive_finite("alpha", self.alpha);
        c.require(
            !self.hidden.is_empty() && widths_in_range(&self.hidden),
            "hidden",
            format_args!("{:?}", self.hidden),
            format_args!("non-empty, widths in [1, {MAX_LAYER_WIDTH}]"),
        );
        c.at_least("policy_update_every", self.policy_update_every, 1);
        c.range("n_step", self.n_step, 1..=1000);
        if let Some(g) = self.max_grad_norm {
            c.positive("max_grad_norm", g);
        }
    }
}
