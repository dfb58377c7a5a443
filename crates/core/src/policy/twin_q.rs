//! SAC's twin Q-critic ([`TwinQ`]): two independent MLPs Q₁, Q₂ over (observation, action),
//! whose minimum is the clipped double-Q target (Fujimoto et al. 2018, used by Haarnoja et al.
//! 2018), laid out as in CleanRL's `sac_continuous_action.py`. Initialisation as the actor's
//! ([`super::sac`]): orthogonal, gain √2 for the ReLU hidden layers and 1 for the outputs.
//!
//! [`TwinQ`] is deliberately not `Clone`: cloning a candle `Var` shares its storage, so a
//! target network made that way would move with the online one; [`TwinQ::deep_copy`] makes an
//! independent copy.

use std::path::Path;

use candle_core::Tensor;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::mlp::{Activation, Mlp, MlpInit};
use super::params::{FileHeader, ParamStore, read_file, read_spec, write_atomic};
use crate::{HerdError, Result};

/// File format name of a saved twin critic.
pub const TWIN_Q_FORMAT: &str = "herd-twin-q";
/// Its version.
pub const TWIN_Q_FORMAT_VERSION: u32 = 1;

/// The architecture of a [`TwinQ`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwinQSpec {
    /// Length of an observation.
    pub obs_dim: usize,
    /// Number of action components.
    pub action_dim: usize,
    /// Hidden widths of each critic (CleanRL: `[256, 256]`).
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity (CleanRL: ReLU).
    pub activation: Activation,
}

impl TwinQSpec {
    /// CleanRL's architecture.
    pub fn new(obs_dim: usize, action_dim: usize) -> Self {
        Self { obs_dim, action_dim, hidden: vec![256, 256], activation: Activation::Relu }
    }

    /// Checks the sizes; every constructor calls it.
    pub fn validate(&self) -> Result<()> {
        if self.obs_dim == 0 || self.action_dim == 0 || self.hidden.contains(&0) {
            return Err(HerdError::InvalidParameter {
                op: "TwinQSpec",
                name: "spec",
                value: format!("{self:?}"),
                allowed: "non-zero obs_dim, action_dim and hidden widths",
            });
        }
        Ok(())
    }
}

/// SAC's two critics Q1, Q2: separate MLPs from concat(observation, action) to a scalar, in one
/// [`ParamStore`] (names `q1.*` and `q2.*`), so that one optimiser, one Polyak update and one
/// file cover both. Actions are in the environment's scale, as the replay buffer stores them
/// and as [`SquashedGaussianActor::sample`] returns them.
#[derive(Debug)]
pub struct TwinQ {
    spec: TwinQSpec,
    params: ParamStore,
    q1: Mlp,
    q2: Mlp,
}

impl TwinQ {
    /// Freshly initialised critics; `seed` fixes the weights (Q1 and Q2 are drawn one after the
    /// other, so they differ).
    pub fn new(spec: TwinQSpec, seed: u64) -> Result<Self> {
        spec.validate()?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut params = ParamStore::new();
        let mut sizes = vec![spec.obs_dim + spec.action_dim];
        sizes.extend(&spec.hidden);
        sizes.push(1);
        let init = |prefix| MlpInit {
            prefix,
            sizes: &sizes,
            activation: spec.activation,
            hidden_gain: std::f64::consts::SQRT_2,
            out_gain: 1.0,
            activate_last: false,
        };
        let q1 = Mlp::new(&mut params, init("q1"), &mut rng)?;
        let q2 = Mlp::new(&mut params, init("q2"), &mut rng)?;
        Ok(Self { spec, params, q1, q2 })
    }

    /// The architecture.
    pub fn spec(&self) -> &TwinQSpec {
        &self.spec
    }

    /// The trainable parameters of both critics.
    pub fn params(&self) -> &ParamStore {
        &self.params
    }

    /// `(Q1(s, a), Q2(s, a))`, each `[B]`, for observations `[B, obs_dim]` and actions
    /// `[B, action_dim]`.
    pub fn forward(&self, obs: &Tensor, actions: &Tensor) -> Result<(Tensor, Tensor)> {
        let (o, a) = (self.spec.obs_dim, self.spec.action_dim);
        let ok = match (obs.dims(), actions.dims()) {
            (&[b1, d1], &[b2, d2]) => b1 == b2 && d1 == o && d2 == a,
            _ => false,
        };
        if !ok {
            return Err(HerdError::shape(
                "TwinQ::forward",
                format!(
                    "observations {:?} and actions {:?}, expected [B, {o}] and [B, {a}]",
                    obs.dims(),
                    actions.dims()
                ),
            ));
        }
        let x = Tensor::cat(&[obs, &actions.to_dtype(obs.dtype())?], 1)?;
        Ok((self.q1.forward(&x)?.squeeze(1)?, self.q2.forward(&x)?.squeeze(1)?))
    }

    /// An independent copy with identical weights (new storage), to serve as the target
    /// network: updating either afterwards leaves the other unchanged. Costs one
    /// initialisation plus one copy of the parameters.
    pub fn deep_copy(&self) -> Result<Self> {
        let copy = Self::new(self.spec.clone(), 0)?;
        copy.params.copy_from(&self.params)?;
        Ok(copy)
    }

    /// The target update `self ← (1 − τ)·self + τ·online` (Polyak averaging; CleanRL and
    /// Haarnoja et al. use τ = 0.005); τ = 1 copies.
    ///
    /// Errors: [`HerdError::InvalidParameter`] unless 0 ≤ τ ≤ 1; [`HerdError::Shape`] if the
    /// architectures differ.
    pub fn soft_update_from(&self, online: &TwinQ, tau: f64) -> Result<()> {
        if !(0.0..=1.0).contains(&tau) {
            return Err(HerdError::InvalidParameter {
                op: "TwinQ::soft_update_from",
                name: "tau",
                value: tau.to_string(),
                allowed: "0 ≤ τ ≤ 1",
            });
        }
        self.params.polyak_from(&online.params, tau)
    }

    /// Safetensors bytes with the architecture in the header.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.params.to_bytes(&FileHeader::with_spec(TWIN_Q_FORMAT, TWIN_Q_FORMAT_VERSION, &self.spec)?, &[])
    }

    /// Rebuilds critics from [`Self::to_bytes`] output.
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self> {
        let spec = read_spec(bytes, source, TWIN_Q_FORMAT, TWIN_Q_FORMAT_VERSION)?;
        let net = Self::new(spec, 0)?;
        net.params.load_bytes(bytes, source)?;
        Ok(net)
    }

    /// Saves to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    /// Loads critics saved by [`Self::save`].
    pub fn load(path: &Path) -> Result<Self> {
        Self::from_bytes(&read_file(path)?, &path.display().to_string())
    }
}
