//! The training configuration: TOML, one struct per concern, every field documented, unknown
//! keys rejected, values validated once at load with messages naming the key and the range.
//!
//! `--set KEY=VALUE` overrides any key by its dotted path (`impala.lr=3e-4`,
//! `actors.count=4`, `seed=7`): the value is read as a TOML literal (a bare word is taken as a
//! string), applied to the parsed document, and the whole document is then deserialised and
//! validated as if it had been written in the file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::LearnerError;

/// Which learning algorithm the learner runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    /// IMPALA: V-trace off-policy actor-critic (Espeholt et al. 2018).
    Impala,
    /// PPO: clipped surrogate objective with GAE (Schulman et al. 2017), synchronous or
    /// asynchronous with V-trace-corrected advantages (APPO).
    Ppo,
    /// DQN family, Ape-X style: n-step double DQN with dueling heads and prioritised replay
    /// (Horgan et al. 2018).
    Dqn,
    /// Soft actor-critic with twin Q networks and automatic temperature (Haarnoja et al. 2018).
    Sac,
}

impl Algo {
    /// The name used in configs, `Status` and summaries.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Impala => "impala",
            Algo::Ppo => "ppo",
            Algo::Dqn => "dqn",
            Algo::Sac => "sac",
        }
    }
}

/// Everything a run needs. Written back, resolved, into the run directory as `config.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The learning algorithm.
    pub algo: Algo,
    /// Gymnasium id of the environment (see `herd_core::env::REGISTRY`).
    pub env_id: String,
    /// Seed of the whole run: policy init, actors' environments and sampling.
    pub seed: u64,
    /// Training stops after this many environment steps (transitions trained on).
    pub total_env_steps: u64,
    /// Actor processes and what each one runs.
    #[serde(default)]
    pub actors: ActorsConfig,
    /// The policy network.
    #[serde(default)]
    pub policy: PolicyConfig,
    /// IMPALA's hyperparameters (algo = "impala").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub impala: Option<ImpalaConfig>,
    /// PPO's hyperparameters (algo = "ppo").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<PpoConfig>,
    /// DQN's hyperparameters (algo = "dqn").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dqn: Option<DqnConfig>,
    /// SAC's hyperparameters (algo = "sac").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sac: Option<SacConfig>,
    /// The replay buffer of the replay-based algorithms (dqn, sac).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayConfig>,
    /// The learner's queue, weight publishing and checkpoints.
    #[serde(default)]
    pub learner: LearnerConfig,
    /// The gRPC server.
    #[serde(default)]
    pub server: ServerConfig,
}

/// Actors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorsConfig {
    /// Actor processes `herd train` starts (separate machines start their own).
    pub count: u32,
    /// Environments per actor, stepped as one VecEnv (a rollout's B).
    pub num_envs: u32,
    /// Steps per rollout (T). IMPALA's paper uses 20 (Atari) to 100.
    pub unroll_length: u32,
    /// Threads each actor steps its environments on.
    pub env_threads: u32,
}

impl Default for ActorsConfig {
    fn default() -> Self {
        Self { count: 2, num_envs: 16, unroll_length: 32, env_threads: 1 }
    }
}

/// Nonlinearity of the hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActivationName {
    Tanh,
    Relu,
}

/// The actor-critic network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Hidden layer widths (CleanRL: `[64, 64]`).
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity (CleanRL: tanh).
    pub activation: ActivationName,
    /// One torso with policy and value heads instead of two networks (faster, IMPALA-style).
    pub shared_torso: bool,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self { hidden: vec![64, 64], activation: ActivationName::Tanh, shared_torso: false }
    }
}

/// Which optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OptimizerName {
    /// Adam (ε = `adam_eps`).
    Adam,
    /// RMSProp as TorchBeast's IMPALA (α = `rmsprop_alpha`, ε = `rmsprop_eps`).
    Rmsprop,
}

/// How the learning rate changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScheduleName {
    /// Constant.
    Constant,
    /// Linear decay to 0 over `total_env_steps` (TorchBeast's IMPALA default).
    Linear,
}

/// IMPALA (Espeholt et al. 2018) hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
            baseline_coef: 0.5,
            entropy_coef: 0.01,
            max_grad_norm: 40.0,
            clip_rho_threshold: 1.0,
            clip_pg_rho_threshold: 1.0,
            clip_c_threshold: 1.0,
            lambda: 1.0,
            batch_rollouts: 1,
            normalize_advantages: false,
        }
    }
}

/// How PPO treats rollouts of older policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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

/// The replay buffer of dqn and sac (Schaul et al. 2016 for prioritised replay).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Transitions kept (the oldest are overwritten).
    pub capacity: u64,
    /// Proportional prioritisation instead of uniform sampling.
    pub prioritized: bool,
    /// Priority exponent α.
    pub alpha: f64,
    /// Initial importance-sampling exponent β, annealed linearly to 1 over the run.
    pub beta0: f64,
    /// Added to |δ| so that no transition has priority 0.
    pub priority_eps: f64,
    /// Transitions sampled per gradient update.
    pub batch_size: u32,
    /// Gradient updates per environment step, enforced by the learner: it trains exactly
    /// ⌊ratio × inserted steps⌋ updates, and takes no new rollout while updates are due, so
    /// fast actors wait (backpressure) and slow ones never cause extra updates.
    pub replay_ratio: f64,
    /// Environment steps collected (with uniformly random actions) before the first update.
    pub learning_starts: u64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 100_000,
            prioritized: false,
            alpha: 0.6,
            beta0: 0.4,
            priority_eps: 1e-6,
            batch_size: 64,
            replay_ratio: 0.25,
            learning_starts: 1_000,
        }
    }
}

/// DQN-family hyperparameters (Ape-X style: Horgan et al. 2018).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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

/// SAC hyperparameters (Haarnoja et al. 2018); defaults are CleanRL's
/// `sac_continuous_action.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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

/// The learner's queue, weights and checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Validated rollouts waiting for the trainer; when full, actors wait (backpressure).
    pub queue_capacity: u32,
    /// Rollouts from weights more than this many versions old are dropped and counted.
    pub max_policy_lag: u64,
    /// New weights are published every this many updates.
    pub publish_every: u32,
    /// A checkpoint is written every this many seconds of training (and at the end).
    pub checkpoint_every_seconds: f64,
    /// Checkpoints kept on disk (the newest ones).
    pub keep_checkpoints: u32,
    /// Deterministic mode: one actor, which waits for each new weights version before its
    /// next unroll; the same seed then gives bit-identical parameters, also across a resume.
    pub deterministic: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            queue_capacity: 8,
            max_policy_lag: 16,
            publish_every: 1,
            checkpoint_every_seconds: 30.0,
            keep_checkpoints: 3,
            deterministic: false,
        }
    }
}

/// The gRPC server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Largest accepted message, bytes; larger rollouts are refused with OUT_OF_RANGE.
    pub max_message_bytes: u64,
    /// HTTP/2 keepalive ping interval, seconds.
    pub keepalive_interval_seconds: f64,
    /// A connection whose keepalive ping is not answered within this many seconds is closed.
    pub keepalive_timeout_seconds: f64,
    /// Name of the environment variable holding the bearer token every call must carry
    /// (none: no authentication). The token itself never goes in a config file.
    pub auth_token_env: Option<String>,
    /// PEM certificate chain for TLS (with `tls_key`); none: plaintext.
    pub tls_cert: Option<PathBuf>,
    /// PEM private key for TLS.
    pub tls_key: Option<PathBuf>,
    /// Address (`host:port`; the first address it resolves to) of the Prometheus `/metrics`
    /// endpoint (none: not served, and nothing is recorded).
    pub metrics_listen: Option<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            max_message_bytes: 16 << 20,
            keepalive_interval_seconds: 10.0,
            keepalive_timeout_seconds: 20.0,
            auth_token_env: None,
            tls_cert: None,
            tls_key: None,
            metrics_listen: None,
        }
    }
}

impl TrainConfig {
    /// Reads `path`, applies `overrides` (`KEY=VALUE`), and validates.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, LearnerError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| LearnerError::Config(format!("{}: {e}", path.display())))?;
        Self::parse(&text, overrides).map_err(|e| match e {
            LearnerError::Config(m) => LearnerError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// Parses TOML text, applies `overrides`, and validates.
    pub fn parse(text: &str, overrides: &[String]) -> Result<Self, LearnerError> {
        let mut doc: toml::Table = toml::from_str(text).map_err(|e| LearnerError::Config(e.to_string()))?;
        for o in overrides {
            apply_override(&mut doc, o)?;
        }
        let mut cfg: TrainConfig = toml::Value::Table(doc)
            .try_into()
            .map_err(|e: toml::de::Error| LearnerError::Config(e.message().to_string()))?;
        cfg.fill_defaults();
        cfg.validate()?;
        Ok(cfg)
    }

    /// Gives the chosen algorithm's sections their defaults when the file has none, so that the
    /// resolved config shows every value in use.
    fn fill_defaults(&mut self) {
        match self.algo {
            Algo::Impala => {
                self.impala.get_or_insert_with(Default::default);
            }
            Algo::Ppo => {
                self.ppo.get_or_insert_with(Default::default);
            }
            Algo::Dqn => {
                self.dqn.get_or_insert_with(Default::default);
                self.replay.get_or_insert_with(Default::default);
            }
            Algo::Sac => {
                self.sac.get_or_insert_with(Default::default);
                self.replay.get_or_insert_with(Default::default);
            }
        }
    }

    /// IMPALA's section (its defaults when absent).
    pub fn impala(&self) -> ImpalaConfig {
        self.impala.clone().unwrap_or_default()
    }

    /// PPO's section.
    pub fn ppo(&self) -> PpoConfig {
        self.ppo.clone().unwrap_or_default()
    }

    /// DQN's section.
    pub fn dqn(&self) -> DqnConfig {
        self.dqn.clone().unwrap_or_default()
    }

    /// SAC's section.
    pub fn sac(&self) -> SacConfig {
        self.sac.clone().unwrap_or_default()
    }

    /// The replay section.
    pub fn replay(&self) -> ReplayConfig {
        self.replay.clone().unwrap_or_default()
    }

    /// The resolved configuration as TOML.
    pub fn to_toml(&self) -> Result<String, LearnerError> {
        toml::to_string_pretty(self).map_err(|e| LearnerError::Config(format!("cannot write config: {e}")))
    }

    /// Checks every value against its allowed range.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let mut errors = Vec::new();
        let mut check = |ok: bool, key: &str, value: String, allowed: &str| {
            if !ok {
                errors.push(format!("{key} = {value}: must be {allowed}"));
            }
        };
        check(
            herd_core::env::spec(&self.env_id).is_ok(),
            "env_id",
            format!("{:?}", self.env_id),
            &format!(
                "one of {}",
                herd_core::env::REGISTRY.iter().map(|s| s.id).collect::<Vec<_>>().join(", ")
            ),
        );
        check(self.total_env_steps > 0, "total_env_steps", self.total_env_steps.to_string(), ">= 1");
        let a = &self.actors;
        check((1..=1024).contains(&a.count), "actors.count", a.count.to_string(), "in [1, 1024]");
        check((1..=65536).contains(&a.num_envs), "actors.num_envs", a.num_envs.to_string(), "in [1, 65536]");
        check(
            (1..=10_000).contains(&a.unroll_length),
            "actors.unroll_length",
            a.unroll_length.to_string(),
            "in [1, 10000]",
        );
        check(
            (1..=256).contains(&a.env_threads),
            "actors.env_threads",
            a.env_threads.to_string(),
            "in [1, 256]",
        );
        let p = &self.policy;
        check(
            !p.hidden.is_empty() || !p.shared_torso,
            "policy.hidden",
            format!("{:?}", p.hidden),
            "non-empty with a shared torso",
        );
        check(
            p.hidden.iter().all(|&h| (1..=65536).contains(&h)),
            "policy.hidden",
            format!("{:?}", p.hidden),
            "widths in [1, 65536]",
        );
        let unit = |x: f64| (0.0..=1.0).contains(&x);
        let algo = self.algo.name();
        for (section, present, used) in [
            ("impala", self.impala.is_some(), self.algo == Algo::Impala),
            ("ppo", self.ppo.is_some(), self.algo == Algo::Ppo),
            ("dqn", self.dqn.is_some(), self.algo == Algo::Dqn),
            ("sac", self.sac.is_some(), self.algo == Algo::Sac),
            ("replay", self.replay.is_some(), matches!(self.algo, Algo::Dqn | Algo::Sac)),
        ] {
            check(
                !present || used,
                &format!("[{section}]"),
                "present".into(),
                &format!("absent with algo = {algo:?}"),
            );
        }
        let space = herd_core::env::make(&self.env_id, 0).map(|e| herd_core::Env::action_space(&e));
        if let Ok(space) = &space {
            let continuous = space.is_continuous();
            check(
                self.algo != Algo::Dqn || !continuous,
                "algo",
                "\"dqn\"".into(),
                &format!("an algorithm for continuous actions on {} (dqn needs Discrete)", self.env_id),
            );
            check(
                self.algo != Algo::Sac || continuous,
                "algo",
                "\"sac\"".into(),
                &format!("an algorithm for discrete actions on {} (sac needs a Box)", self.env_id),
            );
        }
        if self.learner.deterministic {
            check(
                self.actors.count == 1,
                "actors.count",
                self.actors.count.to_string(),
                "1 with learner.deterministic",
            );
        }
        if let Some(p) = &self.ppo {
            check(unit(p.gamma), "ppo.gamma", p.gamma.to_string(), "in [0, 1]");
            check(unit(p.gae_lambda), "ppo.gae_lambda", p.gae_lambda.to_string(), "in [0, 1]");
            check(p.lr > 0.0 && p.lr <= 1.0, "ppo.lr", p.lr.to_string(), "in (0, 1]");
            check(p.adam_eps > 0.0, "ppo.adam_eps", p.adam_eps.to_string(), "> 0");
            check(
                (1..=1024).contains(&p.batch_rollouts),
                "ppo.batch_rollouts",
                p.batch_rollouts.to_string(),
                "in [1, 1024]",
            );
            check((1..=1000).contains(&p.epochs), "ppo.epochs", p.epochs.to_string(), "in [1, 1000]");
            let batch =
                p.batch_rollouts as u64 * self.actors.num_envs as u64 * self.actors.unroll_length as u64;
            check(
                p.minibatches >= 1 && p.minibatches as u64 <= batch,
                "ppo.minibatches",
                p.minibatches.to_string(),
                &format!("in [1, {batch}] (the transitions per iteration)"),
            );
            check(p.clip_coef > 0.0, "ppo.clip_coef", p.clip_coef.to_string(), "> 0");
            check(p.vf_coef >= 0.0, "ppo.vf_coef", p.vf_coef.to_string(), ">= 0");
            check(p.ent_coef >= 0.0, "ppo.ent_coef", p.ent_coef.to_string(), ">= 0");
            check(p.max_grad_norm > 0.0, "ppo.max_grad_norm", p.max_grad_norm.to_string(), "> 0");
            if let Some(k) = p.target_kl {
                check(k > 0.0, "ppo.target_kl", k.to_string(), "> 0");
            }
        }
        if let Some(r) = &self.replay {
            check(
                (1..=1 << 28).contains(&r.capacity),
                "replay.capacity",
                r.capacity.to_string(),
                "in [1, 2^28]",
            );
            check(r.alpha >= 0.0 && r.alpha <= 1.0, "replay.alpha", r.alpha.to_string(), "in [0, 1]");
            check(unit(r.beta0), "replay.beta0", r.beta0.to_string(), "in [0, 1]");
            check(r.priority_eps > 0.0, "replay.priority_eps", r.priority_eps.to_string(), "> 0");
            check(
                (1..=65536).contains(&r.batch_size),
                "replay.batch_size",
                r.batch_size.to_string(),
                "in [1, 65536]",
            );
            check(
                r.replay_ratio > 0.0 && r.replay_ratio <= 1024.0,
                "replay.replay_ratio",
                r.replay_ratio.to_string(),
                "in (0, 1024]",
            );
        }
        if let Some(d) = &self.dqn {
            check(unit(d.gamma), "dqn.gamma", d.gamma.to_string(), "in [0, 1]");
            check(d.lr > 0.0 && d.lr <= 1.0, "dqn.lr", d.lr.to_string(), "in (0, 1]");
            check(d.adam_eps > 0.0, "dqn.adam_eps", d.adam_eps.to_string(), "> 0");
            check((1..=1000).contains(&d.n_step), "dqn.n_step", d.n_step.to_string(), "in [1, 1000]");
            check(
                !d.hidden.is_empty() || !d.dueling,
                "dqn.hidden",
                format!("{:?}", d.hidden),
                "non-empty with dueling",
            );
            check(
                d.hidden.iter().all(|&h| (1..=65536).contains(&h)),
                "dqn.hidden",
                format!("{:?}", d.hidden),
                "widths in [1, 65536]",
            );
            check(d.tau > 0.0 && d.tau <= 1.0, "dqn.tau", d.tau.to_string(), "in (0, 1]");
            check(
                d.target_update_every >= 1,
                "dqn.target_update_every",
                d.target_update_every.to_string(),
                ">= 1",
            );
            check(d.huber_delta > 0.0, "dqn.huber_delta", d.huber_delta.to_string(), "> 0");
            check(d.max_grad_norm > 0.0, "dqn.max_grad_norm", d.max_grad_norm.to_string(), "> 0");
            check(unit(d.epsilon), "dqn.epsilon", d.epsilon.to_string(), "in [0, 1]");
            check(d.epsilon_alpha >= 0.0, "dqn.epsilon_alpha", d.epsilon_alpha.to_string(), ">= 0");
            check(
                unit(d.exploration_fraction),
                "dqn.exploration_fraction",
                d.exploration_fraction.to_string(),
                "in [0, 1]",
            );
        }
        if let Some(c) = &self.sac {
            check(unit(c.gamma), "sac.gamma", c.gamma.to_string(), "in [0, 1]");
            check(c.tau > 0.0 && c.tau <= 1.0, "sac.tau", c.tau.to_string(), "in (0, 1]");
            for (k, v) in [("sac.policy_lr", c.policy_lr), ("sac.q_lr", c.q_lr), ("sac.alpha_lr", c.alpha_lr)]
            {
                check(v > 0.0 && v <= 1.0, k, v.to_string(), "in (0, 1]");
            }
            check(c.alpha > 0.0 && c.alpha.is_finite(), "sac.alpha", c.alpha.to_string(), "> 0");
            check(
                !c.hidden.is_empty() && c.hidden.iter().all(|&h| (1..=65536).contains(&h)),
                "sac.hidden",
                format!("{:?}", c.hidden),
                "non-empty, widths in [1, 65536]",
            );
            check(
                c.policy_update_every >= 1,
                "sac.policy_update_every",
                c.policy_update_every.to_string(),
                ">= 1",
            );
            check((1..=1000).contains(&c.n_step), "sac.n_step", c.n_step.to_string(), "in [1, 1000]");
            if let Some(g) = c.max_grad_norm {
                check(g > 0.0, "sac.max_grad_norm", g.to_string(), "> 0");
            }
        }
        let i = &self.impala();
        check(unit(i.gamma), "impala.gamma", i.gamma.to_string(), "in [0, 1]");
        check(i.lr > 0.0 && i.lr <= 1.0, "impala.lr", i.lr.to_string(), "in (0, 1]");
        check(i.adam_eps > 0.0, "impala.adam_eps", i.adam_eps.to_string(), "> 0");
        check(
            (0.0..1.0).contains(&i.rmsprop_alpha),
            "impala.rmsprop_alpha",
            i.rmsprop_alpha.to_string(),
            "in [0, 1)",
        );
        check(i.rmsprop_eps > 0.0, "impala.rmsprop_eps", i.rmsprop_eps.to_string(), "> 0");
        check(
            i.baseline_coef >= 0.0 && i.baseline_coef.is_finite(),
            "impala.baseline_coef",
            i.baseline_coef.to_string(),
            ">= 0",
        );
        check(
            i.entropy_coef >= 0.0 && i.entropy_coef.is_finite(),
            "impala.entropy_coef",
            i.entropy_coef.to_string(),
            ">= 0",
        );
        check(i.max_grad_norm > 0.0, "impala.max_grad_norm", i.max_grad_norm.to_string(), "> 0");
        for (k, v) in [
            ("impala.clip_rho_threshold", i.clip_rho_threshold),
            ("impala.clip_pg_rho_threshold", i.clip_pg_rho_threshold),
            ("impala.clip_c_threshold", i.clip_c_threshold),
        ] {
            check(v > 0.0, k, v.to_string(), "> 0");
        }
        check(unit(i.lambda), "impala.lambda", i.lambda.to_string(), "in [0, 1]");
        check(
            (1..=1024).contains(&i.batch_rollouts),
            "impala.batch_rollouts",
            i.batch_rollouts.to_string(),
            "in [1, 1024]",
        );
        let l = &self.learner;
        check(
            (1..=4096).contains(&l.queue_capacity),
            "learner.queue_capacity",
            l.queue_capacity.to_string(),
            "in [1, 4096]",
        );
        check(l.publish_every >= 1, "learner.publish_every", l.publish_every.to_string(), ">= 1");
        check(
            l.checkpoint_every_seconds > 0.0,
            "learner.checkpoint_every_seconds",
            l.checkpoint_every_seconds.to_string(),
            "> 0",
        );
        check(l.keep_checkpoints >= 1, "learner.keep_checkpoints", l.keep_checkpoints.to_string(), ">= 1");
        let s = &self.server;
        check(
            (1024..=1 << 31).contains(&s.max_message_bytes),
            "server.max_message_bytes",
            s.max_message_bytes.to_string(),
            "in [1024, 2^31]",
        );
        check(
            s.keepalive_interval_seconds > 0.0,
            "server.keepalive_interval_seconds",
            s.keepalive_interval_seconds.to_string(),
            "> 0",
        );
        check(
            s.keepalive_timeout_seconds > 0.0,
            "server.keepalive_timeout_seconds",
            s.keepalive_timeout_seconds.to_string(),
            "> 0",
        );
        check(
            s.tls_cert.is_some() == s.tls_key.is_some(),
            "server.tls_cert/tls_key",
            "one of them".into(),
            "both set or both unset",
        );
        if errors.is_empty() { Ok(()) } else { Err(LearnerError::Config(errors.join("; "))) }
    }

    /// The mean return at which the run counts as solved.
    pub fn solve_threshold(&self) -> f64 {
        herd_core::env::spec(&self.env_id).map(|s| s.solve_threshold).unwrap_or(f64::INFINITY)
    }
}

/// Applies one `a.b.c=value` override to a parsed document.
fn apply_override(doc: &mut toml::Table, o: &str) -> Result<(), LearnerError> {
    let (key, raw) =
        o.split_once('=').ok_or_else(|| LearnerError::Config(format!("--set {o:?}: expected KEY=VALUE")))?;
    let key = key.trim();
    // A TOML literal (number, bool, array, quoted string); anything else is a bare string.
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(LearnerError::Config(format!("--set {o:?}: empty key component")));
    }
    let mut table = doc;
    for p in &parts[..parts.len() - 1] {
        let entry = table.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry
            .as_table_mut()
            .ok_or_else(|| LearnerError::Config(format!("--set {o:?}: {p} is not a table")))?;
    }
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = "algo = \"impala\"\nenv_id = \"CartPole-v1\"\nseed = 1\ntotal_env_steps = 1000\n";

    #[test]
    fn defaults_fill_in_and_overrides_reach_every_level() {
        let c = TrainConfig::parse(MINIMAL, &[]).unwrap();
        assert_eq!(c.actors, ActorsConfig::default());
        let c = TrainConfig::parse(
            MINIMAL,
            &[
                "seed=7".into(),
                "total_env_steps=5000".into(),
                "impala.lr=3e-4".into(),
                "policy.hidden=[32, 32]".into(),
                "server.auth_token_env=HERD_TOKEN".into(),
            ],
        )
        .unwrap();
        assert_eq!((c.seed, c.total_env_steps, c.impala().lr), (7, 5000, 3e-4));
        assert_eq!(c.policy.hidden, vec![32, 32]);
        assert_eq!(c.server.auth_token_env.as_deref(), Some("HERD_TOKEN"));
        // The resolved TOML parses back to the same config.
        assert_eq!(TrainConfig::parse(&c.to_toml().unwrap(), &[]).unwrap(), c);
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key() {
        let e = TrainConfig::parse(MINIMAL, &["impala.gama=0.9".into()]).unwrap_err().to_string();
        assert!(e.contains("gama"), "{e}");
        let e = TrainConfig::parse(&format!("{MINIMAL}bogus = 1\n"), &[]).unwrap_err().to_string();
        assert!(e.contains("bogus"), "{e}");
        let e = TrainConfig::parse(MINIMAL, &["impala.gamma=1.5".into()]).unwrap_err().to_string();
        assert!(e.contains("impala.gamma = 1.5") && e.contains("[0, 1]"), "{e}");
        let e = TrainConfig::parse(MINIMAL, &["env_id=CartPole-v0".into()]).unwrap_err().to_string();
        assert!(e.contains("env_id") && e.contains("CartPole-v1"), "{e}");
        let e = TrainConfig::parse(MINIMAL, &["actors.count=0".into()]).unwrap_err().to_string();
        assert!(e.contains("actors.count = 0"), "{e}");
        assert!(TrainConfig::parse(MINIMAL, &["novalue".into()]).is_err());
    }
}
