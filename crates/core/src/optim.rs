//! Optimisers whose whole state can be saved and restored exactly, global gradient-norm
//! clipping, and learning-rate schedules.
//!
//! candle-nn's `AdamW` keeps its moments private, so a resumed run could not continue the same
//! trajectory; [`Optimizer`] keeps them in plain per-parameter f32 buffers, updates them in one
//! fused loop per parameter (fast for the small networks of RL), and saves them as safetensors.
//!
//! - Adam (Kingma & Ba 2015, Algorithm 1) with PyTorch's arrangement of ε:
//!   `θ ← θ − (lr / (1 − β₁ᵗ)) · m / (√v / √(1 − β₂ᵗ) + ε)`; `weight_decay` adds `wd·θ` to the
//!   gradient (L2), as `torch.optim.Adam`.
//! - AdamW (Loshchilov & Hutter 2019): the same, with decoupled decay `θ ← θ·(1 − lr·wd)` first.
//! - RMSProp (Tieleman & Hinton 2012) as `torch.optim.RMSprop` without momentum:
//!   `v ← αv + (1−α)g²`, `θ ← θ − lr·g / (√v + ε)` (TorchBeast's IMPALA: α 0.99, ε 0.01).

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::policy::params::{FileHeader, ParamStore, decode, encode, expect_format};
use crate::policy::with_f32_slice;
use crate::{HerdError, Result};

/// File format name of saved optimiser state.
pub const OPTIMIZER_FORMAT: &str = "herd-optimizer";
/// Its version.
pub const OPTIMIZER_FORMAT_VERSION: u32 = 1;

/// Which update rule, with its hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum OptimizerKind {
    /// Adam with optional L2 weight decay (Kingma & Ba 2015).
    Adam {
        /// Decay of the first-moment estimate (β₁).
        beta1: f64,
        /// Decay of the second-moment estimate (β₂).
        beta2: f64,
        /// Added to the root of the second moment (ε).
        eps: f64,
        /// L2 penalty added to the gradient.
        weight_decay: f64,
    },
    /// AdamW: Adam with decoupled weight decay (Loshchilov & Hutter 2019).
    AdamW {
        /// Decay of the first-moment estimate (β₁).
        beta1: f64,
        /// Decay of the second-moment estimate (β₂).
        beta2: f64,
        /// Added to the root of the second moment (ε).
        eps: f64,
        /// Decay applied to the parameters directly, scaled by the learning rate.
        weight_decay: f64,
    },
    /// RMSProp without momentum.
    RmsProp {
        /// Decay of the squared-gradient average (α).
        alpha: f64,
        /// Added to the root of the average (ε).
        eps: f64,
    },
}

impl OptimizerKind {
    /// Adam with PyTorch's defaults (β₁ 0.9, β₂ 0.999) and CleanRL PPO's ε = 1e-5.
    pub fn adam() -> Self {
        OptimizerKind::Adam { beta1: 0.9, beta2: 0.999, eps: 1e-5, weight_decay: 0.0 }
    }
    /// TorchBeast's IMPALA RMSProp (α 0.99, ε 0.01).
    pub fn rmsprop() -> Self {
        OptimizerKind::RmsProp { alpha: 0.99, eps: 0.01 }
    }

    fn validate(&self) -> Result<()> {
        let bad = |name, value: f64, allowed| {
            Err(HerdError::InvalidParameter { op: "optimizer", name, value: value.to_string(), allowed })
        };
        match *self {
            OptimizerKind::Adam { beta1, beta2, eps, weight_decay }
            | OptimizerKind::AdamW { beta1, beta2, eps, weight_decay } => {
                if !(0.0..1.0).contains(&beta1) {
                    return bad("beta1", beta1, "in [0, 1)");
                }
                if !(0.0..1.0).contains(&beta2) {
                    return bad("beta2", beta2, "in [0, 1)");
                }
                if eps.is_nan() || eps <= 0.0 {
                    return bad("eps", eps, "> 0");
                }
                if weight_decay.is_nan() || weight_decay < 0.0 {
                    return bad("weight_decay", weight_decay, ">= 0");
                }
            }
            OptimizerKind::RmsProp { alpha, eps } => {
                if !(0.0..1.0).contains(&alpha) {
                    return bad("alpha", alpha, "in [0, 1)");
                }
                if eps.is_nan() || eps <= 0.0 {
                    return bad("eps", eps, "> 0");
                }
            }
        }
        Ok(())
    }

    fn second_moment_only(&self) -> bool {
        matches!(self, OptimizerKind::RmsProp { .. })
    }
}

/// What one [`Optimizer::step`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// Whether clipping scaled them down.
    pub clipped: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SavedSpec {
    kind: OptimizerKind,
    step: u64,
}

/// An optimiser over one [`ParamStore`].
#[derive(Debug, Clone)]
pub struct Optimizer {
    kind: OptimizerKind,
    step: u64,
    /// First moments by parameter name (empty buffers for RMSProp).
    m: HashMap<String, Vec<f32>>,
    /// Second moments (RMSProp's square averages).
    v: HashMap<String, Vec<f32>>,
    scratch_theta: Vec<f32>,
    scratch_grads: Vec<Vec<f32>>,
}

impl Optimizer {
    /// Zero state for every parameter of `store`.
    pub fn new(kind: OptimizerKind, store: &ParamStore) -> Result<Self> {
        kind.validate()?;
        let zeros = |first: bool| {
            store
                .iter()
                .map(|(k, v)| {
                    (
                        k.to_string(),
                        if first && kind.second_moment_only() {
                            Vec::new()
                        } else {
                            vec![0.0; v.elem_count()]
                        },
                    )
                })
                .collect()
        };
        Ok(Self {
            kind,
            step: 0,
            m: zeros(true),
            v: zeros(false),
            scratch_theta: Vec::new(),
            scratch_grads: Vec::new(),
        })
    }

    /// The update rule.
    pub fn kind(&self) -> OptimizerKind {
        self.kind
    }

    /// Number of updates applied so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Applies one update with learning rate `lr` from `grads` (the result of
    /// `loss.backward()`), first scaling all gradients so that their global L2 norm is at most
    /// `max_grad_norm`, as `torch.nn.utils.clip_grad_norm_`. Parameters without a gradient are
    /// left alone (their state does not advance), as in PyTorch.
    pub fn step(
        &mut self,
        store: &ParamStore,
        grads: &GradStore,
        lr: f64,
        max_grad_norm: Option<f64>,
    ) -> Result<StepStats> {
        if !(lr >= 0.0 && lr.is_finite()) {
            return Err(HerdError::InvalidParameter {
                op: "Optimizer::step",
                name: "lr",
                value: lr.to_string(),
                allowed: "finite and >= 0",
            });
        }
        // Gather the gradients once: needed for the global norm before any update.
        let mut present = Vec::with_capacity(store.len());
        self.scratch_grads.resize_with(store.len(), Vec::new);
        let mut sq = 0.0f64;
        for (i, (name, var)) in store.iter().enumerate() {
            if let Some(g) = grads.get(var.as_tensor()) {
                let buf = &mut self.scratch_grads[i];
                buf.clear();
                with_f32_slice(g, |s| buf.extend_from_slice(s))?;
                if buf.len() != var.elem_count() {
                    return Err(HerdError::shape(
                        "Optimizer::step",
                        format!(
                            "gradient of {name} has {} values for {} parameters",
                            buf.len(),
                            var.elem_count()
                        ),
                    ));
                }
                sq += buf.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>();
                present.push(i);
            }
        }
        let grad_norm = sq.sqrt();
        if !grad_norm.is_finite() {
            return Err(HerdError::NonFiniteGradients { op: "Optimizer::step", grad_norm });
        }
        let scale = match max_grad_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        self.step += 1;
        let t = self.step as i32;
        let names: Vec<&str> = store.iter().map(|(k, _)| k).collect();
        let vars: Vec<_> = store.iter().map(|(_, v)| v).collect();
        for &i in &present {
            let (name, var) = (names[i], vars[i]);
            let g = &self.scratch_grads[i];
            self.scratch_theta.clear();
            with_f32_slice(var.as_tensor(), |s| self.scratch_theta.extend_from_slice(s))?;
            let theta = &mut self.scratch_theta;
            let v = self.v.get_mut(name).ok_or_else(|| {
                HerdError::shape("Optimizer::step", format!("no state for parameter {name}"))
            })?;
            match self.kind {
                OptimizerKind::Adam { beta1, beta2, eps, weight_decay }
                | OptimizerKind::AdamW { beta1, beta2, eps, weight_decay } => {
                    let decoupled = matches!(self.kind, OptimizerKind::AdamW { .. });
                    let m = self.m.get_mut(name).ok_or_else(|| {
                        HerdError::shape("Optimizer::step", format!("no state for parameter {name}"))
                    })?;
                    let bc1 = 1.0 - beta1.powi(t);
                    let bc2_sqrt = (1.0 - beta2.powi(t)).sqrt();
                    let step_size = (lr / bc1) as f32;
                    let (b1, b2, eps, wd) = (beta1 as f32, beta2 as f32, eps as f32, weight_decay as f32);
                    let (inv_bc2, decay, scale) =
                        ((1.0 / bc2_sqrt) as f32, (1.0 - lr * weight_decay) as f32, scale as f32);
                    for (((th, &gr), mi), vi) in theta.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                        let mut gr = gr * scale;
                        if decoupled {
                            *th *= decay;
                        } else if wd != 0.0 {
                            gr += wd * *th;
                        }
                        *mi = b1 * *mi + (1.0 - b1) * gr;
                        *vi = b2 * *vi + (1.0 - b2) * gr * gr;
                        *th -= step_size * *mi / (vi.sqrt() * inv_bc2 + eps);
                    }
                }
                OptimizerKind::RmsProp { alpha, eps } => {
                    let (a, eps, lr, scale) = (alpha as f32, eps as f32, lr as f32, scale as f32);
                    for ((th, &gr), vi) in theta.iter_mut().zip(g).zip(v.iter_mut()) {
                        let gr = gr * scale;
                        *vi = a * *vi + (1.0 - a) * gr * gr;
                        *th -= lr * gr / (vi.sqrt() + eps);
                    }
                }
            }
            var.set(&Tensor::from_slice(theta.as_slice(), var.shape(), var.device())?)?;
        }
        Ok(StepStats { grad_norm, clipped: scale < 1.0 })
    }

    /// The state (kind, step count, moments) as safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let spec = serde_json::to_value(SavedSpec { kind: self.kind, step: self.step })
            .map_err(|e| HerdError::format(OPTIMIZER_FORMAT, e.to_string()))?;
        let header =
            FileHeader { format: OPTIMIZER_FORMAT.into(), format_version: OPTIMIZER_FORMAT_VERSION, spec };
        let mut tensors = Vec::new();
        for (prefix, map) in [("m", &self.m), ("v", &self.v)] {
            for (name, buf) in map {
                if !buf.is_empty() {
                    tensors.push((
                        format!("{prefix}.{name}"),
                        Tensor::from_slice(buf.as_slice(), buf.len(), &Device::Cpu)?,
                    ));
                }
            }
        }
        encode(&header, tensors)
    }

    /// Restores state written by [`Optimizer::to_bytes`] for the parameters of `store`, which
    /// must have the same names and sizes.
    pub fn from_bytes(bytes: &[u8], store: &ParamStore, source: &str) -> Result<Self> {
        let (header, tensors) = decode(bytes, source)?;
        expect_format(&header, OPTIMIZER_FORMAT, OPTIMIZER_FORMAT_VERSION, source)?;
        let saved: SavedSpec = serde_json::from_value(header.spec)
            .map_err(|e| HerdError::format(source, format!("invalid optimizer header: {e}")))?;
        let mut opt = Self::new(saved.kind, store)?;
        opt.step = saved.step;
        let expected = store.len() * if saved.kind.second_moment_only() { 1 } else { 2 };
        if tensors.len() != expected {
            return Err(HerdError::format(
                source,
                format!(
                    "holds {} state tensors, expected {expected} for {} parameters",
                    tensors.len(),
                    store.len()
                ),
            ));
        }
        for (prefix, map) in [("m", &mut opt.m), ("v", &mut opt.v)] {
            for (name, buf) in map.iter_mut() {
                if buf.is_empty() {
                    continue;
                }
                let key = format!("{prefix}.{name}");
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| HerdError::format(source, format!("missing optimizer state {key:?}")))?;
                let data = t.to_vec1::<f32>()?;
                if data.len() != buf.len() {
                    return Err(HerdError::format(
                        source,
                        format!("{key:?} has {} values, the parameter {}", data.len(), buf.len()),
                    ));
                }
                *buf = data;
            }
        }
        Ok(opt)
    }
}

/// How the learning rate changes over training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LrSchedule {
    /// The base rate throughout.
    #[default]
    Constant,
    /// Linear from the base rate to `final_fraction × base` at the end of training (CleanRL's
    /// `anneal_lr` is `final_fraction = 0`).
    Linear {
        /// The rate at the end, as a fraction of the base rate.
        final_fraction: f64,
    },
}

impl LrSchedule {
    /// The rate at `progress ∈ [0, 1]` (fraction of the training budget used; clamped).
    pub fn lr(&self, base: f64, progress: f64) -> f64 {
        let p = progress.clamp(0.0, 1.0);
        match *self {
            LrSchedule::Constant => base,
            LrSchedule::Linear { final_fraction } => base * (1.0 - p * (1.0 - final_fraction)),
        }
    }
}
