//! The actor-critic MLP used by IMPALA and PPO: a categorical head for `Discrete` actions, a
//! diagonal Gaussian with a state-independent log-std for `Box` actions, and a value head.
//!
//! Defaults follow CleanRL's `ppo.py` / `ppo_continuous_action.py`: separate 64-64 tanh
//! networks for actor and critic, orthogonal init with gain √2 for hidden layers, 0.01 for the
//! policy output and 1 for the value output, zero biases, log-std initialised to 0. A shared
//! torso (IMPALA style, one trunk and two heads) is an option, and so is an LSTM core between
//! the torso and the heads ([`super::lstm`]; `spec.recurrent`), which makes the policy a
//! function of the history: [`ActorCritic::act`] carries the per-environment state in
//! [`ActBatch::core`], and the learner unrolls whole sequences with
//! [`ActorCritic::forward_sequence`].

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::conv::{ConvEncoder, ConvSpec};
use super::distributions::{
    categorical_entropy, categorical_log_prob, gaussian_entropy, gaussian_log_prob, sample_categorical,
    sample_gaussian,
};
use super::fused_pair;
use super::lstm::{CoreState, LstmCell, RecurrentSpec};
use super::mlp::{Activation, Mlp, MlpInit};
use super::params::{FileHeader, ParamStore, read_file, read_spec, write_atomic};
use super::with_f32_slice;
use crate::normalizer::RunningMeanStd;
use crate::{HerdError, Result, Space};

/// File format name of a saved actor-critic.
pub const POLICY_FORMAT: &str = "herd-policy";
/// Its version; bump when the layout of names or metadata changes.
pub const POLICY_FORMAT_VERSION: u32 = 1;

/// The architecture of an [`ActorCritic`]; saved in every policy file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    /// Length of a (flattened) observation.
    pub obs_dim: usize,
    /// The action space: `Discrete` gives a categorical head, `Box` a Gaussian.
    pub action_space: Space,
    /// Hidden layer widths (CleanRL: `[64, 64]`).
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity (CleanRL: tanh).
    pub activation: Activation,
    /// One trunk feeding both heads instead of separate actor and critic networks.
    pub shared_torso: bool,
    /// Initial log standard deviation of a Gaussian policy (CleanRL: 0).
    pub init_log_std: f32,
    /// An LSTM core between the torso (`hidden`, possibly empty) and the heads; `None` for a
    /// feed-forward policy (and absent from the files of one, so they read as before).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recurrent: Option<RecurrentSpec>,
    /// A convolutional torso ([`super::conv`]) in front of everything else, shared by the
    /// policy and the value; `None` for vector observations (and absent from their files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conv: Option<ConvSpec>,
}

impl PolicySpec {
    /// CleanRL's architecture for the given spaces.
    pub fn new(obs_dim: usize, action_space: Space) -> Self {
        Self {
            obs_dim,
            action_space,
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            shared_torso: false,
            init_log_std: 0.0,
            recurrent: None,
            conv: None,
        }
    }

    /// Width of the policy head: `n` logits or `d` means.
    pub fn head_dim(&self) -> usize {
        match &self.action_space {
            Space::Discrete { n } => *n,
            s @ Space::Box { .. } => s.flat_dim(),
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |name, value: String, allowed| {
            Err(HerdError::InvalidParameter { op: "PolicySpec", name, value, allowed })
        };
        if self.obs_dim == 0 {
            return bad("obs_dim", "0".into(), "at least 1");
        }
        if self.head_dim() == 0 {
            return bad("action_space", self.action_space.to_string(), "a non-empty space");
        }
        if self.hidden.contains(&0) {
            return bad("hidden", format!("{:?}", self.hidden), "widths of at least 1");
        }
        if self.shared_torso && self.hidden.is_empty() && self.recurrent.is_none() {
            return bad("hidden", "[]".into(), "at least one layer with a shared torso");
        }
        if let Some(r) = &self.recurrent
            && r.hidden == 0
        {
            return bad("recurrent.hidden", "0".into(), "at least 1");
        }
        if let Some(c) = &self.conv {
            c.validate(self.obs_dim)?;
        }
        Ok(())
    }
}

/// What one forward pass gives: the policy head and the value.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// `[B, n]` logits (discrete) or `[B, d]` means (continuous).
    pub head: Tensor,
    /// `[B]` state values.
    pub value: Tensor,
}

/// Reusable buffers for [`ActorCritic::act`]: after the first call of a given batch size,
/// acting does not grow them.
#[derive(Debug, Clone, Default)]
pub struct ActBatch {
    /// `[B]` discrete actions (empty for continuous policies).
    pub discrete: Vec<i64>,
    /// `[B × d]` continuous actions, unclipped (empty for discrete policies).
    pub continuous: Vec<f32>,
    /// `[B]` log-probabilities of the chosen actions under the policy that chose them.
    pub log_probs: Vec<f32>,
    /// `[B × head_dim]` raw policy-head outputs (logits or means).
    pub head: Vec<f32>,
    /// A recurrent policy's state for these B environments, carried from call to call
    /// (created as zeros by the first call; zero a row with [`CoreState::reset_finished`]
    /// after its episode ends). `None` for feed-forward policies.
    pub core: Option<CoreState>,
    /// Normalised observations, when the policy normalises.
    scratch: Vec<f32>,
}

impl ActBatch {
    /// Zeroes the recurrent state of every environment whose episode just ended (call after
    /// each step with its flags; nothing to do for a feed-forward policy).
    pub fn end_episodes(&mut self, terminated: &[bool], truncated: &[bool]) {
        if let Some(core) = &mut self.core {
            core.reset_finished(terminated, truncated);
        }
    }
}

/// What [`ActorCritic::forward_sequence`] gives for `S` steps of `B` sequences (rows
/// time-major, `s·B + j`).
#[derive(Debug, Clone)]
pub struct SequenceOutput {
    /// `[S·B, n]` logits or means.
    pub head: Tensor,
    /// `[S·B]` values.
    pub value: Tensor,
    /// `[S·B, H]` the core's `h` after each step.
    pub h: Tensor,
    /// `[S·B, H]` the core's `c` after each step.
    pub c: Tensor,
}

#[derive(Debug, Clone)]
enum Body {
    Separate {
        actor: Mlp,
        critic: Mlp,
    },
    Shared {
        torso: Mlp,
        pi: Mlp,
        v: Mlp,
    },
    /// torso (optional) → LSTM → linear heads.
    Recurrent {
        torso: Option<Mlp>,
        core: LstmCell,
        pi: Mlp,
        v: Mlp,
    },
}

/// An actor-critic policy.
#[derive(Debug, Clone)]
pub struct ActorCritic {
    spec: PolicySpec,
    params: ParamStore,
    /// The convolutional torso every forward pass starts with, if the spec has one.
    encoder: Option<ConvEncoder>,
    body: Body,
    log_std: Option<Tensor>,
    /// Observation statistics applied before every forward pass by [`ActorCritic::act`], and
    /// saved with the weights.
    pub obs_norm: Option<RunningMeanStd>,
    /// Return statistics used to scale rewards, saved with the weights.
    pub reward_norm: Option<RunningMeanStd>,
}

/// What a recurrent body's core reads: the torso's output, or the observations themselves
/// when there is no torso.
fn torso_features(torso: Option<&Mlp>, obs: &Tensor) -> Result<Tensor> {
    match torso {
        Some(t) => t.forward(obs),
        None => Ok(obs.clone()),
    }
}

impl ActorCritic {
    /// A freshly initialised policy; `seed` fixes the initial weights.
    pub fn new(spec: PolicySpec, seed: u64) -> Result<Self> {
        Self::new_on(spec, seed, &Device::Cpu)
    }

    /// [`ActorCritic::new`] with the parameters on `device` (a learner's `learner.device`):
    /// the same initial values on every device. Inputs are moved to it in the forward pass.
    /// Convolutional and recurrent policies run on the CPU only: their fused ops (im2col,
    /// max-pool, the LSTM's pointwise op) have CPU kernels alone.
    pub fn new_on(spec: PolicySpec, seed: u64, device: &Device) -> Result<Self> {
        spec.validate()?;
        if !device.is_cpu() && (spec.conv.is_some() || spec.recurrent.is_some()) {
            return Err(HerdError::InvalidParameter {
                op: "ActorCritic::new_on",
                name: "device",
                value: format!("{device:?}"),
                allowed: "the CPU for convolutional and recurrent policies (their fused ops have CPU kernels only)",
            });
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut params = ParamStore::on(device);
        let encoder = match &spec.conv {
            Some(c) => Some(ConvEncoder::new(&mut params, "conv", c, &mut rng)?),
            None => None,
        };
        // What the MLP layers read: the convolutional features, or the observation itself.
        let input_dim = encoder.as_ref().map_or(spec.obs_dim, ConvEncoder::features);
        let root2 = std::f64::consts::SQRT_2;
        let k = spec.head_dim();
        let act = spec.activation;
        // A torso whose last layer is activated too (it feeds heads or a core), and a linear
        // head from `input` to `out` units.
        let torso = |params: &mut ParamStore, rng: &mut rand::rngs::StdRng| {
            let mut sizes = vec![input_dim];
            sizes.extend(&spec.hidden);
            let init = MlpInit {
                prefix: "torso",
                sizes: &sizes,
                activation: act,
                hidden_gain: root2,
                out_gain: root2,
                activate_last: true,
            };
            Mlp::new(params, init, rng)
        };
        let head = |params: &mut ParamStore, rng: &mut rand::rngs::StdRng, prefix, input, out, gain| {
            let init = MlpInit {
                prefix,
                sizes: &[input, out],
                activation: act,
                hidden_gain: root2,
                out_gain: gain,
                activate_last: false,
            };
            Mlp::new(params, init, rng)
        };
        let features = spec.hidden.last().copied().unwrap_or(input_dim);
        let body = if let Some(rec) = spec.recurrent {
            let torso = if spec.hidden.is_empty() { None } else { Some(torso(&mut params, &mut rng)?) };
            let core = LstmCell::new(&mut params, "core", features, rec.hidden, &mut rng)?;
            let pi = head(&mut params, &mut rng, "pi", rec.hidden, k, 0.01)?;
            let v = head(&mut params, &mut rng, "v", rec.hidden, 1, 1.0)?;
            Body::Recurrent { torso, core, pi, v }
        } else if spec.shared_torso {
            let torso = torso(&mut params, &mut rng)?;
            let pi = head(&mut params, &mut rng, "pi", features, k, 0.01)?;
            let v = head(&mut params, &mut rng, "v", features, 1, 1.0)?;
            Body::Shared { torso, pi, v }
        } else {
            let sizes = |out| {
                let mut s = vec![input_dim];
                s.extend(&spec.hidden);
                s.push(out);
                s
            };
            let (a_sizes, c_sizes) = (sizes(k), sizes(1));
            let actor = Mlp::new(
                &mut params,
                MlpInit {
                    prefix: "actor",
                    sizes: &a_sizes,
                    activation: act,
                    hidden_gain: root2,
                    out_gain: 0.01,
                    activate_last: false,
                },
                &mut rng,
            )?;
            let critic = Mlp::new(
                &mut params,
                MlpInit {
                    prefix: "critic",
                    sizes: &c_sizes,
                    activation: act,
                    hidden_gain: root2,
                    out_gain: 1.0,
                    activate_last: false,
                },
                &mut rng,
            )?;
            Body::Separate { actor, critic }
        };
        let log_std = if spec.action_space.is_continuous() {
            Some(params.add("log_std", vec![spec.init_log_std; k], &[k])?)
        } else {
            None
        };
        Ok(Self { spec, params, encoder, body, log_std, obs_norm: None, reward_norm: None })
    }

    /// The architecture.
    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// The trainable parameters.
    pub fn params(&self) -> &ParamStore {
        &self.params
    }

    /// The Gaussian log-std parameter `[d]` (continuous policies only).
    pub fn log_std(&self) -> Option<&Tensor> {
        self.log_std.as_ref()
    }

    /// Width H of the recurrent core; `None` for a feed-forward policy.
    pub fn core_hidden(&self) -> Option<usize> {
        self.spec.recurrent.map(|r| r.hidden)
    }

    /// The convolutional torso's features of `obs` `[B, obs_dim]`, or `obs` itself when the
    /// policy has none. Byte observations (a `u8` tensor) become f32 here, and only here.
    fn encode(&self, obs: &Tensor) -> Result<Tensor> {
        match &self.encoder {
            Some(e) => e.forward(obs),
            None => super::as_f32(&obs.to_device(self.params.device())?),
        }
    }

    /// Where the parameters live (and the forward pass runs).
    pub fn device(&self) -> &Device {
        self.params.device()
    }

    fn not_recurrent(&self, op: &'static str) -> HerdError {
        HerdError::InvalidParameter {
            op,
            name: "policy",
            value: "a recurrent policy".into(),
            allowed: "a feed-forward policy (a recurrent one needs its core state: forward_sequence)",
        }
    }

    /// Policy head and value for observations `[B, obs_dim]` (already normalised), of a
    /// feed-forward policy.
    pub fn forward(&self, obs: &Tensor) -> Result<PolicyOutput> {
        let obs = &self.encode(obs)?;
        let (head, value) = match &self.body {
            Body::Separate { actor, critic } if fused_pair::applies(obs, actor, critic) => {
                // Both networks as one op ([`fused_pair`]): `[B, k + 1]`, the value last.
                let both = fused_pair::forward(obs, actor, critic)?;
                let k = self.spec.head_dim();
                (both.narrow(1, 0, k)?, both.narrow(1, k, 1)?)
            }
            Body::Separate { actor, critic } => (actor.forward(obs)?, critic.forward(obs)?),
            Body::Shared { torso, pi, v } => {
                let h = torso.forward(obs)?;
                (pi.forward(&h)?, v.forward(&h)?)
            }
            Body::Recurrent { .. } => return Err(self.not_recurrent("ActorCritic::forward")),
        };
        Ok(PolicyOutput { head, value: value.squeeze(1)? })
    }

    /// State values `[B]` only, of a feed-forward policy.
    pub fn value(&self, obs: &Tensor) -> Result<Tensor> {
        match &self.body {
            Body::Separate { critic, .. } => Ok(critic.forward(&self.encode(obs)?)?.squeeze(1)?),
            Body::Shared { .. } => Ok(self.forward(obs)?.value),
            Body::Recurrent { .. } => Err(self.not_recurrent("ActorCritic::value")),
        }
    }

    fn recurrent_parts(&self, op: &'static str) -> Result<(Option<&Mlp>, &LstmCell, &Mlp, &Mlp)> {
        match &self.body {
            Body::Recurrent { torso, core, pi, v } => Ok((torso.as_ref(), core, pi, v)),
            _ => Err(HerdError::InvalidParameter {
                op,
                name: "policy",
                value: "a feed-forward policy".into(),
                allowed: "a recurrent policy",
            }),
        }
    }

    /// A recurrent policy over `S` steps of `B` sequences: `obs` `[S·B, obs_dim]` time-major
    /// (row `s·B + j`), from `initial` (`[B × H]` each), with the state zeroed before step `s`
    /// of sequence `j` where `starts[s·B + j]`. Gradients flow through the whole unroll.
    pub fn forward_sequence(
        &self,
        obs: &Tensor,
        initial: &CoreState,
        starts: &[bool],
    ) -> Result<SequenceOutput> {
        let (torso, core, pi, v) = self.recurrent_parts("ActorCritic::forward_sequence")?;
        let (b, hd) = (initial.b, core.hidden());
        if initial.hidden != hd {
            return Err(HerdError::shape(
                "ActorCritic::forward_sequence",
                format!("initial state of width {}, the core has {hd}", initial.hidden),
            ));
        }
        let x = torso_features(torso, &self.encode(obs)?)?;
        let h0 = Tensor::from_slice(&initial.h, (b, hd), &Device::Cpu)?;
        let c0 = Tensor::from_slice(&initial.c, (b, hd), &Device::Cpu)?;
        let (h, c) = core.unroll(&x, &h0, &c0, starts)?;
        let head = pi.forward(&h)?;
        let value = v.forward(&h)?.squeeze(1)?;
        Ok(SequenceOutput { head, value, h, c })
    }

    /// Values `[K]` of observations `obs` `[K, obs_dim]` each seen from the core state in the
    /// same row of `h`, `c` `[K, H]` (one step of the core, then the value head): what a
    /// truncated step's final observation is worth to a recurrent policy.
    pub fn values_from_states(&self, obs: &Tensor, h: &Tensor, c: &Tensor) -> Result<Tensor> {
        let (torso, core, _, v) = self.recurrent_parts("ActorCritic::values_from_states")?;
        let x = torso_features(torso, &self.encode(obs)?)?;
        let (h2, _) = core.step(&core.project_input(&x)?, h, c)?;
        Ok(v.forward(&h2)?.squeeze(1)?)
    }

    /// The policy head's output for `input` `[B, obs_dim]`, one step: feed-forward, or the
    /// core advanced from `core` (created as zeros when missing or of another batch size).
    /// The value head is not evaluated: acting needs none (the learner computes its own
    /// values), and for a separate critic it would double the work.
    fn step_head(&self, input: &Tensor, core: &mut Option<CoreState>) -> Result<Tensor> {
        match &self.body {
            Body::Separate { actor, .. } => Ok(actor.forward(&self.encode(input)?)?),
            Body::Shared { torso, pi, .. } => Ok(pi.forward(&torso.forward(&self.encode(input)?)?)?),
            Body::Recurrent { torso, core: cell, pi, .. } => {
                let b = input.dim(0)?;
                let hd = cell.hidden();
                let state = match core {
                    Some(s) if s.b == b && s.hidden == hd => s,
                    _ => core.insert(CoreState::zeros(b, hd)),
                };
                let x = torso_features(torso.as_ref(), &self.encode(input)?)?;
                let h = cell.step_state(&x, state)?;
                Ok(pi.forward(&h)?)
            }
        }
    }

    /// `log π(a|s)` `[B]` of `actions` (`[B]` indices or `[B, d]` floats) given a head output.
    pub fn log_prob(&self, head: &Tensor, actions: &Tensor) -> Result<Tensor> {
        match &self.log_std {
            None => categorical_log_prob(head, actions),
            Some(ls) => gaussian_log_prob(head, ls, actions),
        }
    }

    /// Per-sample entropy `[B]` given a head output.
    pub fn entropy(&self, head: &Tensor) -> Result<Tensor> {
        match &self.log_std {
            None => categorical_entropy(head),
            Some(ls) => gaussian_entropy(ls, head.dim(0)?),
        }
    }

    /// Chooses actions for a row-major `[B × obs_dim]` batch of raw observations with one
    /// batched forward pass: samples (or takes the mode, with `deterministic`) and records
    /// log-probabilities and head outputs in `out` (no values: see [`Self::step_head`]). A recurrent policy advances
    /// `out.core` by one step.
    pub fn act<R: Rng + ?Sized>(
        &self,
        obs: &[f32],
        rng: &mut R,
        deterministic: bool,
        out: &mut ActBatch,
    ) -> Result<()> {
        let d = self.spec.obs_dim;
        if obs.is_empty() || !obs.len().is_multiple_of(d) {
            return Err(HerdError::shape(
                "ActorCritic::act",
                format!("{} observation values are not whole rows of obs_dim {d}", obs.len()),
            ));
        }
        let b = obs.len() / d;
        let input = match &self.obs_norm {
            Some(norm) => {
                out.scratch.clear();
                out.scratch.extend_from_slice(obs);
                norm.normalize_in_place(&mut out.scratch);
                Tensor::from_slice(&out.scratch, (b, d), &Device::Cpu)?
            }
            None => Tensor::from_slice(obs, (b, d), &Device::Cpu)?,
        };
        let head = self.step_head(&input, &mut out.core)?;
        let k = self.spec.head_dim();
        out.head.clear();
        with_f32_slice(&head, |h| out.head.extend_from_slice(h))?;
        out.log_probs.clear();
        match &self.log_std {
            None => {
                out.discrete.clear();
                for row in out.head.chunks_exact(k) {
                    let (a, lp) = sample_categorical(row, rng, deterministic);
                    out.discrete.push(a as i64);
                    out.log_probs.push(lp);
                }
            }
            Some(ls) => {
                let log_std = ls.to_vec1::<f32>()?;
                out.continuous.resize(b * k, 0.0);
                for (row, a) in out.head.chunks_exact(k).zip(out.continuous.chunks_exact_mut(k)) {
                    out.log_probs.push(sample_gaussian(row, &log_std, rng, deterministic, a));
                }
            }
        }
        Ok(())
    }

    /// The policy as safetensors bytes: parameters, normaliser statistics and a header with
    /// the format version and the architecture.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let header = FileHeader::with_spec(POLICY_FORMAT, POLICY_FORMAT_VERSION, &self.spec)?;
        let mut extra = Vec::new();
        if let Some(n) = &self.obs_norm {
            extra.extend(n.to_tensors("obs_norm")?);
        }
        if let Some(n) = &self.reward_norm {
            extra.extend(n.to_tensors("reward_norm")?);
        }
        self.params.to_bytes(&header, &extra)
    }

    /// Rebuilds a policy from [`ActorCritic::to_bytes`] output; `source` names it in errors.
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self> {
        let spec: PolicySpec = read_spec(bytes, source, POLICY_FORMAT, POLICY_FORMAT_VERSION)?;
        let mut policy = Self::new(spec, 0)?;
        policy.load_weights(bytes, source)?;
        Ok(policy)
    }

    /// Overwrites this policy's weights and normalisers from saved bytes, which must have been
    /// written by a policy of exactly the same architecture.
    pub fn load_weights(&mut self, bytes: &[u8], source: &str) -> Result<()> {
        let spec: PolicySpec = read_spec(bytes, source, POLICY_FORMAT, POLICY_FORMAT_VERSION)?;
        if spec != self.spec {
            return Err(HerdError::format(
                source,
                format!("architecture {spec:?} does not match this policy's {:?}", self.spec),
            ));
        }
        let (_, extra): (_, HashMap<String, Tensor>) = self.params.load_bytes(bytes, source)?;
        self.obs_norm = RunningMeanStd::from_tensors(&extra, "obs_norm", source)?;
        self.reward_norm = RunningMeanStd::from_tensors(&extra, "reward_norm", source)?;
        Ok(())
    }

    /// Saves to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    /// Loads a policy saved by [`ActorCritic::save`].
    pub fn load(path: &Path) -> Result<Self> {
        Self::from_bytes(&read_file(path)?, &path.display().to_string())
    }
}
