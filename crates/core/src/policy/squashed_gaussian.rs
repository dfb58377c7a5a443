//! Soft Actor-Critic's actor (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
//! Applications"): the tanh-squashed Gaussian ([`SquashedGaussianActor`]), laid out as in
//! CleanRL's `sac_continuous_action.py`; its critic is [`super::twin_q::TwinQ`].
//!
//! Initialisation: CleanRL keeps PyTorch's default `Linear` init here; herd uses its one
//! initialiser instead, orthogonal ([`super::init`]), with gain √2 for the ReLU hidden layers,
//! 0.01 for the actor's two heads and 1 for the critics' outputs, and zero biases. At init
//! both give an actor whose mean is near the middle of the action box and whose log-std is near
//! the midpoint −1.5 of [−5, 2], and critics with outputs of the order of the observations.
//! Everything is drawn from a `StdRng` seeded by the caller, so one seed gives bit-identical
//! parameters.
//!
//! Cloning a candle `Var` shares its storage. The actor is `Clone` like [`super::ActorCritic`]
//! (clones share weights, which is what an actor process's threads want).

use std::path::Path;

use candle_core::{D, DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::actor_critic::ActBatch;
use super::distributions::HALF_LN_2PI;
use super::mlp::{Activation, Mlp, MlpInit};
use super::params::{FileHeader, ParamStore, read_file, read_spec, write_atomic};
use super::with_f32_slice;
use crate::{HerdError, Result, Space};

/// File format name of a saved SAC actor.
pub const SAC_ACTOR_FORMAT: &str = "herd-sac-actor";
/// Its version; bump when the layout of names or metadata changes.
pub const SAC_ACTOR_FORMAT_VERSION: u32 = 1;

/// Lower end of the actor's log-std (CleanRL's `LOG_STD_MIN`).
pub const LOG_STD_MIN: f64 = -5.0;
/// Upper end of the actor's log-std (CleanRL's `LOG_STD_MAX`).
pub const LOG_STD_MAX: f64 = 2.0;
/// Added inside the log of the tanh Jacobian so that a saturated tanh gives a finite
/// log-probability (CleanRL's and SpinningUp's 1e-6).
pub const TANH_LOG_EPS: f64 = 1e-6;

/// The architecture of a [`SquashedGaussianActor`]; saved in every actor file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SquashedGaussianSpec {
    /// Length of an observation.
    pub obs_dim: usize,
    /// Lower bound of every action component (finite: the squashing maps onto the box).
    pub action_low: Vec<f32>,
    /// Upper bound of every action component, above the lower one.
    pub action_high: Vec<f32>,
    /// Hidden layer widths (CleanRL: `[256, 256]`).
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity (CleanRL: ReLU).
    pub activation: Activation,
}

impl SquashedGaussianSpec {
    /// CleanRL's architecture for a box with bounds `action_low` / `action_high`.
    pub fn new(obs_dim: usize, action_low: Vec<f32>, action_high: Vec<f32>) -> Self {
        Self { obs_dim, action_low, action_high, hidden: vec![256, 256], activation: Activation::Relu }
    }

    /// CleanRL's architecture for a one-dimensional `Box` action space.
    pub fn for_space(obs_dim: usize, action_space: &Space) -> Result<Self> {
        match action_space {
            Space::Box { low, high, shape } if shape.len() == 1 => {
                Ok(Self::new(obs_dim, low.clone(), high.clone()))
            }
            other => Err(HerdError::InvalidParameter {
                op: "SquashedGaussianSpec",
                name: "action_space",
                value: other.to_string(),
                allowed: "a one-dimensional Box",
            }),
        }
    }

    /// Number of action components.
    pub fn action_dim(&self) -> usize {
        self.action_low.len()
    }

    /// Checks sizes and bounds; every constructor calls it.
    pub fn validate(&self) -> Result<()> {
        let bad = |name, value: String, allowed| {
            Err(HerdError::InvalidParameter { op: "SquashedGaussianSpec", name, value, allowed })
        };
        if self.obs_dim == 0 {
            return bad("obs_dim", "0".into(), "at least 1");
        }
        if self.action_low.is_empty() || self.action_low.len() != self.action_high.len() {
            return bad(
                "action_low/action_high",
                format!("{} and {} components", self.action_low.len(), self.action_high.len()),
                "the same number of components, at least 1",
            );
        }
        for (i, (&lo, &hi)) in self.action_low.iter().zip(&self.action_high).enumerate() {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return bad(
                    "action_low/action_high",
                    format!("component {i}: [{lo}, {hi}]"),
                    "finite bounds with low < high",
                );
            }
        }
        if self.hidden.contains(&0) {
            return bad("hidden", format!("{:?}", self.hidden), "widths of at least 1");
        }
        Ok(())
    }

    /// The affine map of the squashed action: `(scale, bias)` = ((high − low)/2, (high + low)/2)
    /// per component, in f32 as CleanRL computes them.
    fn scale_bias(&self) -> (Vec<f32>, Vec<f32>) {
        let lh = || self.action_low.iter().zip(&self.action_high);
        (lh().map(|(&l, &h)| (h - l) / 2.0).collect(), lh().map(|(&l, &h)| (h + l) / 2.0).collect())
    }
}

/// The actor's two heads for a batch of observations.
#[derive(Debug, Clone)]
pub struct SquashedGaussianOutput {
    /// `[B, A]`: the mean of the Gaussian before squashing.
    pub mean: Tensor,
    /// `[B, A]`: its log-std, in [[`LOG_STD_MIN`], [`LOG_STD_MAX`]].
    pub log_std: Tensor,
}

/// SAC's policy: an MLP torso, a mean head and a log-std head, and a tanh squashing onto the
/// action box.
///
/// ```text
/// log σ = LOG_STD_MIN + ½ (LOG_STD_MAX − LOG_STD_MIN) (tanh(raw) + 1)
/// u     = μ + σ ε,  ε ~ N(0, I)
/// a     = tanh(u) · scale + bias,  scale = (high − low)/2,  bias = (high + low)/2
/// log π(a|s) = Σ_d [ log N(u_d; μ_d, σ_d) − log(scale_d (1 − tanh²(u_d)) + 1e-6) ]
/// ```
///
/// The change of variables is Haarnoja et al.'s appendix C (with the box's scale in the
/// Jacobian and CleanRL's 1e-6 inside the log); the log-std squashing is CleanRL's.
///
/// `clone()` shares the parameters with the original (as candle `Var`s do).
#[derive(Debug, Clone)]
pub struct SquashedGaussianActor {
    spec: SquashedGaussianSpec,
    params: ParamStore,
    torso: Mlp,
    mean_head: Mlp,
    log_std_head: Mlp,
    scale: Vec<f32>,
    bias: Vec<f32>,
    /// `[A]` tensors of `scale`, `bias`, `low` and `high`.
    scale_t: Tensor,
    bias_t: Tensor,
    low_t: Tensor,
    high_t: Tensor,
}

impl SquashedGaussianActor {
    /// A freshly initialised actor; `seed` fixes the initial weights.
    pub fn new(spec: SquashedGaussianSpec, seed: u64) -> Result<Self> {
        spec.validate()?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut params = ParamStore::new();
        let root2 = std::f64::consts::SQRT_2;
        let a = spec.action_dim();
        let mut sizes = vec![spec.obs_dim];
        sizes.extend(&spec.hidden);
        let h = *sizes.last().unwrap_or(&spec.obs_dim);
        let init = |prefix, sizes, out_gain, activate_last| MlpInit {
            prefix,
            sizes,
            activation: spec.activation,
            hidden_gain: root2,
            out_gain,
            activate_last,
        };
        // With no hidden layers the torso has no layers and passes the observation through.
        let torso = Mlp::new(&mut params, init("torso", &sizes, root2, true), &mut rng)?;
        let head_sizes = [h, a];
        let mean_head = Mlp::new(&mut params, init("mean", &head_sizes, 0.01, false), &mut rng)?;
        let log_std_head = Mlp::new(&mut params, init("log_std", &head_sizes, 0.01, false), &mut rng)?;
        let (scale, bias) = spec.scale_bias();
        let vector = |v: &[f32]| Tensor::from_slice(v, a, &Device::Cpu);
        Ok(Self {
            scale_t: vector(&scale)?,
            bias_t: vector(&bias)?,
            low_t: vector(&spec.action_low)?,
            high_t: vector(&spec.action_high)?,
            spec,
            params,
            torso,
            mean_head,
            log_std_head,
            scale,
            bias,
        })
    }

    /// The architecture.
    pub fn spec(&self) -> &SquashedGaussianSpec {
        &self.spec
    }

    /// The trainable parameters.
    pub fn params(&self) -> &ParamStore {
        &self.params
    }

    /// Mean and (squashed) log-std `[B, A]` for observations `[B, obs_dim]`.
    pub fn forward(&self, obs: &Tensor) -> Result<SquashedGaussianOutput> {
        self.check_obs(obs, "SquashedGaussianActor::forward")?;
        let h = self.torso.forward(obs)?;
        let mean = self.mean_head.forward(&h)?;
        let raw = self.log_std_head.forward(&h)?;
        let half_range = 0.5 * (LOG_STD_MAX - LOG_STD_MIN);
        let log_std = (raw.tanh()? + 1.0)?.affine(half_range, LOG_STD_MIN)?;
        Ok(SquashedGaussianOutput { mean, log_std })
    }

    /// Reparameterised actions `[B, A]` (in the environment's scale, inside the box) and their
    /// log-probabilities `[B]`, for observations `[B, obs_dim]` and standard normal noise ε
    /// `[B, A]` that the caller draws (from its own seeded generator), all differentiable with
    /// respect to the parameters.
    ///
    /// The Gaussian term uses ε itself: (u − μ)/σ is ε identically, so this has the value and
    /// the gradients of CleanRL's `normal.log_prob(x_t)` without the rounding of recomputing it.
    pub fn sample(&self, obs: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
        const OP: &str = "SquashedGaussianActor::sample";
        let b = self.check_obs(obs, OP)?;
        let a = self.spec.action_dim();
        if noise.dims() != [b, a] {
            return Err(HerdError::shape(
                OP,
                format!("noise has shape {:?}, expected [B, A] = [{b}, {a}]", noise.dims()),
            ));
        }
        let SquashedGaussianOutput { mean, log_std } = self.forward(obs)?;
        let noise = noise.to_dtype(DType::F32)?;
        let u = (&mean + (log_std.exp()? * &noise)?)?;
        let y = u.tanh()?;
        let actions = self.squash(&y)?;
        // log N(u; μ, σ) = −½ε² − log σ − ½ln 2π.
        let gauss = ((noise.sqr()? * -0.5)? - &log_std)?;
        let jacobian = (y.sqr()?.affine(-1.0, 1.0)?.broadcast_mul(&self.scale_t)? + TANH_LOG_EPS)?.log()?;
        let log_prob = ((gauss - jacobian)?.sum(D::Minus1)? - a as f64 * HALF_LN_2PI)?;
        Ok((actions, log_prob))
    }

    /// The deterministic (evaluation) action tanh(μ)·scale + bias `[B, A]`.
    pub fn deterministic_action(&self, obs: &Tensor) -> Result<Tensor> {
        let mean = self.forward(obs)?.mean;
        self.squash(&mean.tanh()?)
    }

    /// `y · scale + bias`, clamped to the box: in f32, tanh rounds to ±1 for |u| ≳ 9, and
    /// `scale + bias` can then round one ulp past `high`.
    fn squash(&self, y: &Tensor) -> Result<Tensor> {
        let a = y.broadcast_mul(&self.scale_t)?.broadcast_add(&self.bias_t)?;
        Ok(a.broadcast_maximum(&self.low_t)?.broadcast_minimum(&self.high_t)?)
    }

    /// Chooses actions for a row-major `[B × obs_dim]` batch of observations with one batched
    /// forward pass, drawing ε from `rng` (or taking ε = 0, the action tanh(μ)·scale + bias,
    /// with `deterministic`). Fills `out.continuous` (`[B × A]`, environment scale, inside the
    /// box), `out.log_probs` (`[B]`, log π of those actions; with `deterministic`, of the mode's
    /// pre-squash value u = μ) and `out.head` (`[B × A]`, the means); clears `out.discrete`. The buffers are reused.
    ///
    /// The per-element maths runs in f64 on the CPU, so it agrees with [`Self::sample`] (f32
    /// tensors) to f32 rounding, not bit for bit.
    pub fn act<R: Rng + ?Sized>(
        &self,
        obs: &[f32],
        rng: &mut R,
        deterministic: bool,
        out: &mut ActBatch,
    ) -> Result<()> {
        if deterministic {
            self.act_with(obs, |_| 0.0, out)
        } else {
            self.act_with(obs, |_| rng.sample(StandardNormal), out)
        }
    }

    /// [`Self::act`] with ε taken from `noise`, row-major `[B × A]` N(0, 1) values that the
    /// caller drew (pink noise, [`crate::noise::PinkNoise`]); the log-probabilities are those
    /// of each step's marginal, which is the same Gaussian.
    pub fn act_with_noise(&self, obs: &[f32], noise: &[f64], out: &mut ActBatch) -> Result<()> {
        let need = obs.len() / self.spec.obs_dim.max(1) * self.spec.action_dim();
        if noise.len() != need {
            return Err(HerdError::shape(
                "SquashedGaussianActor::act_with_noise",
                format!("{} noise values for {need} action values", noise.len()),
            ));
        }
        self.act_with(obs, |i| noise[i], out)
    }

    /// Samples with ε = `eps(i)` for the i-th action value (row-major).
    fn act_with(&self, obs: &[f32], mut eps: impl FnMut(usize) -> f64, out: &mut ActBatch) -> Result<()> {
        let d = self.spec.obs_dim;
        if obs.is_empty() || !obs.len().is_multiple_of(d) {
            return Err(HerdError::shape(
                "SquashedGaussianActor::act",
                format!("{} observation values are not whole rows of obs_dim {d}", obs.len()),
            ));
        }
        let b = obs.len() / d;
        let a = self.spec.action_dim();
        let SquashedGaussianOutput { mean, log_std } =
            self.forward(&Tensor::from_slice(obs, (b, d), &Device::Cpu)?)?;
        out.discrete.clear();
        out.head.clear();
        with_f32_slice(&mean, |m| out.head.extend_from_slice(m))?;
        out.continuous.resize(b * a, 0.0);
        out.log_probs.clear();
        let (low, high) = (&self.spec.action_low, &self.spec.action_high);
        with_f32_slice(&log_std, |log_std| {
            let rows =
                out.head.chunks_exact(a).zip(log_std.chunks_exact(a)).zip(out.continuous.chunks_exact_mut(a));
            for (row, ((mean, log_std), action)) in rows.enumerate() {
                let mut logp = 0.0f64;
                for j in 0..a {
                    let eps = eps(row * a + j);
                    let ls = log_std[j] as f64;
                    let y = (mean[j] as f64 + ls.exp() * eps).tanh();
                    let scale = self.scale[j] as f64;
                    action[j] = ((y * scale + self.bias[j] as f64) as f32).clamp(low[j], high[j]);
                    logp += -0.5 * eps * eps - ls - HALF_LN_2PI - (scale * (1.0 - y * y) + TANH_LOG_EPS).ln();
                }
                out.log_probs.push(logp as f32);
            }
        })?;
        Ok(())
    }

    fn check_obs(&self, obs: &Tensor, op: &'static str) -> Result<usize> {
        match obs.dims() {
            &[b, d] if d == self.spec.obs_dim => Ok(b),
            dims => Err(HerdError::shape(
                op,
                format!("observations have shape {dims:?}, expected [B, {}]", self.spec.obs_dim),
            )),
        }
    }

    /// The actor as safetensors bytes: parameters and a header with the format version and
    /// the architecture.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.params
            .to_bytes(&FileHeader::with_spec(SAC_ACTOR_FORMAT, SAC_ACTOR_FORMAT_VERSION, &self.spec)?, &[])
    }

    /// Rebuilds an actor from [`Self::to_bytes`] output; `source` names it in errors.
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self> {
        let spec = read_spec(bytes, source, SAC_ACTOR_FORMAT, SAC_ACTOR_FORMAT_VERSION)?;
        let mut actor = Self::new(spec, 0)?;
        actor.load_weights(bytes, source)?;
        Ok(actor)
    }

    /// Overwrites this actor's weights from saved bytes, which must have been written by an
    /// actor of exactly the same architecture (the weight broadcast path of an actor process).
    pub fn load_weights(&mut self, bytes: &[u8], source: &str) -> Result<()> {
        let spec: SquashedGaussianSpec =
            read_spec(bytes, source, SAC_ACTOR_FORMAT, SAC_ACTOR_FORMAT_VERSION)?;
        if spec != self.spec {
            return Err(HerdError::format(
                source,
                format!("architecture {spec:?} does not match this actor's {:?}", self.spec),
            ));
        }
        self.params.load_bytes(bytes, source)?;
        Ok(())
    }

    /// Saves to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    /// Loads an actor saved by [`Self::save`].
    pub fn load(path: &Path) -> Result<Self> {
        Self::from_bytes(&read_file(path)?, &path.display().to_string())
    }
}
