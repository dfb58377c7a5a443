//! The sections around the algorithm: the actors, the policy network, the replay buffer, the
//! learner's queue and checkpoints, and the gRPC server; each section's `check` holds its ranges.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::config::check::{Check, left_open};

/// Actors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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

impl ActorsConfig {
    /// Checks every key against its range.
    pub(crate) fn check(&self, c: &mut Check) {
        c.range("count", self.count, 1..=1024);
        c.range("num_envs", self.num_envs, 1..=65536);
        c.range("unroll_length", self.unroll_length, 1..=10_000);
        c.range("env_threads", self.env_threads, 1..=256);
    }
}

/// Nonlinearity of the hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ActivationName {
    /// Hyperbolic tangent (CleanRL's PPO).
    Tanh,
    /// Rectified linear unit, max(0, x).
    Relu,
}

/// The actor-critic network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Hidden layer widths (CleanRL: `[64, 64]`).
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity (CleanRL: tanh).
    pub activation: ActivationName,
    /// One torso with policy and value heads instead of two networks (faster, IMPALA-style).
    pub shared_torso: bool,
    /// A recurrent core between the torso (`hidden`, which may then be empty) and the heads,
    /// e.g. `{ kind = "lstm", hidden = 128 }`; absent: a feed-forward policy. impala and ppo.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recurrent: Option<RecurrentConfig>,
    /// A convolutional torso for image observations in front of `hidden`, shared by the policy
    /// and the value (and dqn's Q-network), e.g. `{ kind = "minatar" }`; absent: the MLP reads
    /// the flattened observation. impala, ppo and dqn.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub conv: Option<ConvConfig>,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            activation: ActivationName::Tanh,
            shared_torso: false,
            recurrent: None,
            conv: None,
        }
    }
}

/// Kinds of convolutional torso.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ConvKindName {
    /// One 3×3 convolution with 16 channels (Young & Tian 2019); with `hidden = [128]` the
    /// MinAtar paper's network.
    Minatar,
    /// The Nature DQN CNN (Mnih et al. 2015) for 84×84 frames; `hidden = [512]` is the paper's.
    Nature,
    /// IMPALA's residual torso (Espeholt et al. 2018); `hidden = [256]` is the paper's.
    ImpalaResnet,
}

/// How an image observation is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ImageLayoutName {
    /// Height × width × channels (MinAtar, Gymnasium's Atari frames).
    #[default]
    Hwc,
    /// Channels × height × width (frame stacks).
    Chw,
}

/// `policy.conv`: the convolutional torso.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ConvConfig {
    /// The network (`minatar`, `nature`, `impala_resnet`).
    pub kind: ConvKindName,
    /// The layout of the environment's observation shape.
    #[serde(default)]
    pub layout: ImageLayoutName,
    /// Observations are multiplied by this first (1/255 = 0.00392156862745098 for byte frames).
    #[serde(default = "default_conv_scale")]
    pub scale: f32,
}

fn default_conv_scale() -> f32 {
    1.0
}

impl PolicyConfig {
    /// The convolutional torso for observations of `space`, if the policy has one (its
    /// geometry is checked by [`herd_core::policy::ConvSpec::validate`]).
    pub fn conv_spec(&self, space: &herd_core::Space) -> Option<herd_core::policy::ConvSpec> {
        use herd_core::policy::{ConvKind, ConvSpec, ImageLayout};
        self.conv.as_ref().map(|c| ConvSpec {
            kind: match c.kind {
                ConvKindName::Minatar => ConvKind::Minatar,
                ConvKindName::Nature => ConvKind::Nature,
                ConvKindName::ImpalaResnet => ConvKind::ImpalaResnet,
            },
            shape: match space {
                herd_core::Space::Box { shape, .. } => shape.clone(),
                herd_core::Space::Discrete { n } => vec![*n],
            },
            layout: match c.layout {
                ImageLayoutName::Hwc => ImageLayout::Hwc,
                ImageLayoutName::Chw => ImageLayout::Chw,
            },
            scale: c.scale,
        })
    }
}

/// Kinds of recurrent core.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum RecurrentKindName {
    /// Long short-term memory in PyTorch's `LSTMCell` conventions.
    Lstm,
}

/// `policy.recurrent`: the recurrent core.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RecurrentConfig {
    /// The core's kind (`lstm`).
    pub kind: RecurrentKindName,
    /// Width of the core's state h and c (IMPALA: 256; sb3-contrib: 256; CleanRL: 128).
    #[serde(default = "default_core_hidden")]
    pub hidden: usize,
}

fn default_core_hidden() -> usize {
    128
}

impl PolicyConfig {
    /// Checks every key against its range.
    pub(crate) fn check(&self, c: &mut Check) {
        c.require(
            !self.hidden.is_empty() || !self.shared_torso || self.recurrent.is_some(),
            "hidden",
            format_args!("{:?}", self.hidden),
            "non-empty with a shared torso",
        );
        c.layer_widths("hidden", &self.hidden);
        if let Some(r) = &self.recurrent {
            c.layer_widths("recurrent.hidden", &[r.hidden]);
        }
    }
}

/// The replay buffer of dqn and sac (Schaul et al. 2016 for prioritised replay).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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

impl ReplayConfig {
    /// Checks every key against its range.
    pub(crate) fn check(&self, c: &mut Check) {
        // `require`, not `range`: the message writes the bound as a power of two.
        c.require((1..=1 << 28).contains(&self.capacity), "capacity", self.capacity, "in [1, 2^28]");
        c.range("alpha", self.alpha, 0.0..=1.0);
        c.range("beta0", self.beta0, 0.0..=1.0);
        c.positive("priority_eps", self.priority_eps);
        c.range("batch_size", self.batch_size, 1..=65536);
        c.range("replay_ratio", self.replay_ratio, left_open(0.0, 1024.0));
    }
}

/// Which returns decide that a run is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SolveOn {
    /// The mean of the last 20 training episodes reaches the threshold.
    #[default]
    Train,
    /// A periodic evaluation's mean return reaches it (needs `eval.every_env_steps`).
    Eval,
}

/// Periodic evaluation (`[eval]`): episodes of the current policy on environments of their
/// own, run by the learner on a thread of its own (built-in environments), written to
/// `eval.csv`, TensorBoard (`eval/mean_return`) and `Status`; the best policy is kept in
/// `checkpoints/best/` (SB3's `EvalCallback`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate every this many environment steps (0: never).
    pub every_env_steps: u64,
    /// Episodes per evaluation (environment i seeded `seed + i`).
    pub episodes: u32,
    /// The policy's mode (argmax, mean) rather than samples from it (a Q-network is greedy
    /// either way).
    pub deterministic: bool,
    /// Seed of the evaluation environments (default: the run's seed + 1 000 000, so they never
    /// share a seed with a training environment).
    pub seed: Option<u64>,
    /// Which returns make the run solved: `"train"` (20 training episodes) or `"eval"`.
    pub solve_on: SolveOn,
    /// Also write every n-th evaluation's first episode as a GIF to `videos/` (0: none).
    pub video_every: u32,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every_env_steps: 0,
            episodes: 10,
            deterministic: true,
            seed: None,
            solve_on: SolveOn::Train,
            video_every: 0,
        }
    }
}

impl EvalConfig {
    /// Checks every key against its range, and that the learner can build `env_id`.
    pub(crate) fn check(&self, c: &mut Check, env_id: &str) {
        c.range("episodes", self.episodes, 1..=10_000);
        if self.every_env_steps > 0 {
            c.require(
                herd_core::env::EnvInfo::builtin(env_id).is_ok(),
                "every_env_steps",
                self.every_env_steps,
                format_args!(
                    "0 for {env_id}: evaluation runs in the learner, which builds herd's built-in \
                     environments only (`herd env list`)"
                ),
            );
        }
        c.require(
            self.solve_on == SolveOn::Train || self.every_env_steps > 0,
            "solve_on",
            "\"eval\"",
            "\"train\" unless every_env_steps > 0",
        );
        c.require(
            self.video_every == 0 || herd_render::canvas(env_id).is_some(),
            "video_every",
            self.video_every,
            format_args!("0 for {env_id}: herd draws frames of the built-in environments only"),
        );
    }
}

/// The learner's queue, weights and checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Validated rollouts waiting for the trainer; when full, actors wait (backpressure).
    pub queue_capacity: u32,
    /// Rollouts from weights more than this many versions old are dropped and counted.
    pub max_policy_lag: u64,
    /// Rollouts the whole fleet may have under way (being stepped, travelling or queued)
    /// before the trainer takes them: each actor holds up to two credits, and an
    /// acknowledgement that returns one waits while the window is full, so surplus actors wait
    /// instead of producing rollouts that arrive stale. 0: half the lag budget, `max_policy_lag
    /// × rollouts per weights version / 2` (at least 2; the other half is for the weights'
    /// journey to the actor), for IMPALA and async PPO; unbounded for sync PPO, DQN, SAC and in
    /// deterministic mode. The window adapts below this bound: a place fewer when the trainer
    /// takes a rollout from a standing queue, one more when it finds the queue empty.
    pub rollout_window: u32,
    /// New weights are published every this many updates.
    pub publish_every: u32,
    /// A checkpoint is written every this many seconds of training (and at the end).
    pub checkpoint_every_seconds: f64,
    /// Checkpoints kept on disk (the newest ones).
    pub keep_checkpoints: u32,
    /// Deterministic mode: one actor, which waits for each new weights version before its
    /// next unroll; the same seed then gives bit-identical parameters, also across a resume.
    pub deterministic: bool,
    /// Where the trainer's networks live and its updates run: `"cpu"`, or `"cuda:N"` (GPU N;
    /// `"cuda"` is GPU 0) in a herd built with `--features cuda`, for IMPALA and PPO with
    /// MLP policies. Actors always act on their CPU.
    pub device: String,
    /// CPU threads the trainer's own kernels split each update over (the convolutions' groups
    /// of images, the largest products); 1 by default, as the actors of a one-machine run use
    /// the other cores. Results are the same bits on any count.
    pub threads: u32,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            queue_capacity: 8,
            max_policy_lag: 16,
            rollout_window: 0,
            publish_every: 1,
            checkpoint_every_seconds: 30.0,
            keep_checkpoints: 3,
            deterministic: false,
            device: "cpu".into(),
            threads: 1,
        }
    }
}

impl LearnerConfig {
    /// Checks every key against its range.
    pub(crate) fn check(&self, c: &mut Check) {
        c.range("queue_capacity", self.queue_capacity, 1..=4096);
        c.at_least("publish_every", self.publish_every, 1);
        c.positive("checkpoint_every_seconds", self.checkpoint_every_seconds);
        c.at_least("keep_checkpoints", self.keep_checkpoints, 1);
        c.range("threads", self.threads, 1..=256);
        if let Err(why) = super::super::device::parse(&self.device) {
            c.require(false, "device", format_args!("{:?}", self.device), why);
        }
    }
}

/// The gRPC server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
    /// On SIGTERM/SIGINT, seconds during which the health service answers NOT_SERVING while
    /// calls are still taken, before the server stops (so probes and load balancers see the
    /// learner leave); in [0, 60].
    pub shutdown_grace_seconds: f64,
    /// A new connection that has not sent its first 24 bytes (the HTTP/2 preface, or a TLS
    /// ClientHello) within this many seconds is closed; the TLS handshake has the same limit.
    pub handshake_timeout_seconds: f64,
    /// Open connections at most; one over it is closed at once (counted, never queued). Each
    /// connection can buffer up to 1 MiB (its HTTP/2 window) beyond `max_inflight_bytes`.
    pub max_connections: u32,
    /// Concurrent HTTP/2 streams per connection (an actor uses three: rollouts, weights,
    /// status).
    pub max_streams_per_connection: u32,
    /// Open rollout streams at most, over all connections (a few per expected actor, and at
    /// least `actors.count`); one more is refused with RESOURCE_EXHAUSTED.
    pub max_rollout_streams: u32,
    /// A rollout stream that sends no rollout within this many seconds of opening is closed
    /// with DEADLINE_EXCEEDED.
    pub first_rollout_timeout_seconds: f64,
    /// A rollout stream that sends no rollout for this many seconds is closed with
    /// DEADLINE_EXCEEDED (an actor reconnects).
    pub idle_stream_timeout_seconds: f64,
    /// Bytes of messages still arriving, over all streams; a stream whose next bytes would
    /// overrun it fails with RESOURCE_EXHAUSTED. With `max_connections`, the queue and
    /// `max_message_bytes` it bounds the learner's memory for incoming data: at most
    /// `max_inflight_bytes + (learner.queue_capacity + 1) × max_message_bytes +
    /// max_connections × 1 MiB`. At least `max_message_bytes`.
    pub max_inflight_bytes: u64,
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
            shutdown_grace_seconds: 0.5,
            handshake_timeout_seconds: 10.0,
            max_connections: 256,
            max_streams_per_connection: 16,
            max_rollout_streams: 128,
            first_rollout_timeout_seconds: 60.0,
            idle_stream_timeout_seconds: 120.0,
            max_inflight_bytes: 256 << 20,
        }
    }
}

impl ServerConfig {
    /// Checks every key against its range, and that TLS has both its files or neither.
    pub(crate) fn check(&self, c: &mut Check) {
        // `require`, not `range`: the message writes the bound as a power of two.
        c.require(
            (1024..=1 << 31).contains(&self.max_message_bytes),
            "max_message_bytes",
            self.max_message_bytes,
            "in [1024, 2^31]",
        );
        c.positive("keepalive_interval_seconds", self.keepalive_interval_seconds);
        c.positive("keepalive_timeout_seconds", self.keepalive_timeout_seconds);
        c.positive_finite("handshake_timeout_seconds", self.handshake_timeout_seconds);
        c.range("max_connections", self.max_connections, 1..=1_000_000);
        c.range("max_streams_per_connection", self.max_streams_per_connection, 3..=10_000);
        c.range("max_rollout_streams", self.max_rollout_streams, 1..=1_000_000);
        c.positive_finite("first_rollout_timeout_seconds", self.first_rollout_timeout_seconds);
        c.positive_finite("idle_stream_timeout_seconds", self.idle_stream_timeout_seconds);
        c.require(
            self.max_inflight_bytes >= self.max_message_bytes,
            "max_inflight_bytes",
            self.max_inflight_bytes,
            "at least max_message_bytes",
        );
        c.require(
            (0.0..=60.0).contains(&self.shutdown_grace_seconds),
            "shutdown_grace_seconds",
            self.shutdown_grace_seconds,
            "in [0, 60]",
        );
        c.require(
            self.tls_cert.is_some() == self.tls_key.is_some(),
            "tls_cert/tls_key",
            "one of them",
            "both set or both unset",
        );
    }
}
