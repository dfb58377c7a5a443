//! The PPO clipped-surrogate loss of one minibatch, as Candle tensor operations so that
//! `loss.backward()` reaches the policy and value parameters.
//!
//! Pure and synchronous: tensors in, tensors and a few `f64` diagnostics out. The learner
//! owns the minibatch loop, the optimiser step and the logging.

use candle_core::{DType, Tensor};

use crate::{HerdError, Result};

const OP: &str = "ppo_loss";

/// CleanRL's epsilon in the advantage normalisation `(A − mean) / (std + 1e-8)`.
const ADV_NORM_EPS: f64 = 1e-8;

/// Parameters of [`ppo_loss`]; the field names follow CleanRL's `ppo.py` arguments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PpoLossParams {
    /// ε, the clip of the probability ratio to [1 − ε, 1 + ε], and of the value change to
    /// [−ε, ε] when `clip_vloss` (CleanRL's `clip_coef`). Must be > 0.
    pub clip_eps: f64,
    /// Weight of the value loss in the total (≥ 0).
    pub vf_coef: f64,
    /// Weight of the entropy bonus in the total (≥ 0).
    pub ent_coef: f64,
    /// Clip the value change around the rollout-time value, as in CleanRL's `clip_vloss`.
    pub clip_vloss: bool,
    /// Normalise the advantages over the minibatch (mean 0, unbiased std 1); needs N ≥ 2.
    pub normalize_advantages: bool,
}

impl Default for PpoLossParams {
    /// CleanRL `ppo.py` defaults: `clip_coef` 0.2, `vf_coef` 0.5, `ent_coef` 0.01,
    /// `clip_vloss` and `norm_adv` on.
    fn default() -> Self {
        PpoLossParams {
            clip_eps: 0.2,
            vf_coef: 0.5,
            ent_coef: 0.01,
            clip_vloss: true,
            normalize_advantages: true,
        }
    }
}

/// One minibatch: 1-D tensors of length N, all of one float dtype and device.
///
/// `new_logprob`, `values` and `entropy` come from the current networks and carry gradients;
/// the other four are rollout-time constants and are detached, so that no gradient flows
/// into them even if the caller's tensors are still attached to a graph.
#[derive(Debug, Clone, Copy)]
pub struct PpoLossInput<'a> {
    /// log π_θ(a|s) under the current policy (CleanRL's `newlogprob`).
    pub new_logprob: &'a Tensor,
    /// log π_old(a|s) recorded at rollout time (`b_logprobs`).
    pub old_logprob: &'a Tensor,
    /// Advantage estimates, before any normalisation (`b_advantages`).
    pub advantages: &'a Tensor,
    /// Value targets (`b_returns`).
    pub returns: &'a Tensor,
    /// V_θ(s) under the current value function (`newvalue`).
    pub values: &'a Tensor,
    /// V(s) recorded at rollout time (`b_values`).
    pub old_values: &'a Tensor,
    /// Per-sample entropy of the current policy.
    pub entropy: &'a Tensor,
}

/// What [`ppo_loss`] returns. The four losses are rank-0 tensors in the inputs' dtype,
/// attached to the graph; the diagnostics are computed without gradients.
#[derive(Debug, Clone)]
pub struct PpoLossOutput {
    /// policy_loss − ent_coef·entropy_loss + vf_coef·value_loss: what to `backward()`.
    pub loss: Tensor,
    /// mean(max(−A·ρ, −A·clip(ρ, 1 − ε, 1 + ε))).
    pub policy_loss: Tensor,
    /// ½·mean of the (clipped, if `clip_vloss`) squared value error.
    pub value_loss: Tensor,
    /// mean(entropy), positive; the total subtracts it.
    pub entropy_loss: Tensor,
    /// mean((ρ − 1) − log ρ), the low-variance KL(π_old‖π_θ) estimator (Schulman's k3).
    pub approx_kl: f64,
    /// mean(−log ρ), the naive estimator CleanRL also logs.
    pub old_approx_kl: f64,
    /// Fraction of samples with |ρ − 1| > ε (strictly), on the unclipped ratio.
    pub clipfrac: f64,
    /// ρ = exp(new_logprob − old_logprob), per sample, attached to the graph.
    pub ratio: Tensor,
    /// The advantages the surrogate used (normalised if asked), per sample, detached.
    pub advantages_used: Tensor,
}

/// PPO's clipped surrogate (Schulman et al. 2017, "Proximal Policy Optimization Algorithms",
/// eq. 7 and 9), with CleanRL's `ppo.py` conventions exactly (cleanrl 1.2.0, lines 247–281):
///
/// ```text
/// ρ = exp(new_logprob − old_logprob)
/// A = (A − mean A) / (std A + 1e-8)  if normalize_advantages   (unbiased std)
/// policy_loss  = mean(max(−A ρ, −A clip(ρ, 1 − ε, 1 + ε)))
/// value_loss   = ½ mean(max((V − R)², (V_old + clip(V − V_old, −ε, ε) − R)²))  if clip_vloss
///              = ½ mean((V − R)²)                                              otherwise
/// entropy_loss = mean(entropy)
/// loss         = policy_loss − ent_coef·entropy_loss + vf_coef·value_loss
/// ```
///
/// Sign convention: `loss` is minimised, so the surrogate objective appears negated. The
/// diagnostics (`approx_kl`, `old_approx_kl`, `clipfrac`) need one device-to-host copy.
///
/// Errors: [`HerdError::Shape`] unless all seven inputs are 1-D of one length N ≥ 1 and one
/// float dtype, or if normalisation is asked for with N = 1 (the unbiased std of one sample
/// is undefined; torch would return NaN); [`HerdError::InvalidParameter`] for a
/// non-positive ε or a negative or non-finite coefficient; [`HerdError::Candle`] if a tensor
/// operation fails (for example inputs on different devices).
pub fn ppo_loss(input: &PpoLossInput<'_>, params: &PpoLossParams) -> Result<PpoLossOutput> {
    let n = check_inputs(input, params)?;
    let eps = params.clip_eps;
    let old_logprob = input.old_logprob.detach();
    let raw_advantages = input.advantages.detach();
    let returns = input.returns.detach();
    let old_values = input.old_values.detach();

    let logratio = (input.new_logprob - &old_logprob)?;
    let ratio = logratio.exp()?;

    let (approx_kl, old_approx_kl, clipfrac) = {
        let logratio = logratio.detach();
        let ratio = ratio.detach();
        let ratio_m1 = (&ratio - 1.0)?;
        let old_approx_kl = logratio.neg()?.mean_all()?;
        let approx_kl = (&ratio_m1 - &logratio)?.mean_all()?;
        let clipfrac = ratio_m1.abs()?.gt(eps)?.to_dtype(ratio.dtype())?.mean_all()?;
        // One copy to the host for all three.
        let d = Tensor::stack(&[approx_kl, old_approx_kl, clipfrac], 0)?
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?;
        (d[0], d[1], d[2])
    };

    let advantages = if params.normalize_advantages {
        let centred = raw_advantages.broadcast_sub(&raw_advantages.mean_all()?)?;
        let std = (centred.sqr()?.sum_all()? / (n - 1) as f64)?.sqrt()?;
        centred.broadcast_div(&(std + ADV_NORM_EPS)?)?
    } else {
        raw_advantages
    };

    let pg_loss1 = (advantages.neg()? * &ratio)?;
    let pg_loss2 = (advantages.neg()? * ratio.clamp(1.0 - eps, 1.0 + eps)?)?;
    let policy_loss = pg_loss1.maximum(&pg_loss2)?.mean_all()?;

    let v_loss_unclipped = (input.values - &returns)?.sqr()?;
    let value_loss = if params.clip_vloss {
        let v_clipped = (&old_values + (input.values - &old_values)?.clamp(-eps, eps)?)?;
        let v_loss_clipped = (v_clipped - &returns)?.sqr()?;
        (v_loss_unclipped.maximum(&v_loss_clipped)?.mean_all()? * 0.5)?
    } else {
        (v_loss_unclipped.mean_all()? * 0.5)?
    };

    let entropy_loss = input.entropy.mean_all()?;
    // The coefficients multiply as rank-0 tensors, not through `affine`: Candle's backprop
    // prunes an `affine` by 0, which would leave a Var with no gradient at all when
    // `ent_coef` or `vf_coef` is 0 instead of a zero gradient.
    let coef = |c: f64| Tensor::new(c, input.entropy.device())?.to_dtype(entropy_loss.dtype());
    let loss = ((&policy_loss - (&entropy_loss * coef(params.ent_coef)?)?)?
        + (&value_loss * coef(params.vf_coef)?)?)?;

    Ok(PpoLossOutput {
        loss,
        policy_loss,
        value_loss,
        entropy_loss,
        approx_kl,
        old_approx_kl,
        clipfrac,
        ratio,
        advantages_used: advantages,
    })
}

/// Validates the parameters and the inputs' shapes and dtypes; returns N.
fn check_inputs(input: &PpoLossInput<'_>, params: &PpoLossParams) -> Result<usize> {
    let invalid = |name: &'static str, value: f64, allowed: &'static str| HerdError::InvalidParameter {
        op: OP,
        name,
        value: value.to_string(),
        allowed,
    };
    if !(params.clip_eps > 0.0 && params.clip_eps.is_finite()) {
        return Err(invalid("clip_eps", params.clip_eps, "a finite ε > 0"));
    }
    for (name, c) in [("vf_coef", params.vf_coef), ("ent_coef", params.ent_coef)] {
        if !(c >= 0.0 && c.is_finite()) {
            return Err(invalid(name, c, "a finite coefficient ≥ 0"));
        }
    }
    let named = [
        ("new_logprob", input.new_logprob),
        ("old_logprob", input.old_logprob),
        ("advantages", input.advantages),
        ("returns", input.returns),
        ("values", input.values),
        ("old_values", input.old_values),
        ("entropy", input.entropy),
    ];
    let dtype = input.new_logprob.dtype();
    if !dtype.is_float() {
        return Err(HerdError::shape(OP, format!("new_logprob has dtype {dtype:?}, expected a float dtype")));
    }
    let mut n = None;
    for (name, t) in named {
        let dims = t.dims();
        let len = match dims {
            [len] => *len,
            _ => return Err(HerdError::shape(OP, format!("{name} has shape {dims:?}, expected [N]"))),
        };
        match n {
            None => n = Some((name, len)),
            Some((first, n0)) if n0 != len => {
                return Err(HerdError::shape(OP, format!("{first} has shape [{n0}] but {name} has [{len}]")));
            }
            Some(_) => {}
        }
        if t.dtype() != dtype {
            return Err(HerdError::shape(
                OP,
                format!("new_logprob has dtype {dtype:?} but {name} has {:?}", t.dtype()),
            ));
        }
    }
    let n = n.map_or(0, |(_, n)| n);
    if n == 0 {
        return Err(HerdError::shape(OP, "an empty minibatch (N = 0)"));
    }
    if params.normalize_advantages && n < 2 {
        return Err(HerdError::shape(
            OP,
            "normalize_advantages needs N ≥ 2 (the unbiased std of one sample is undefined)",
        ));
    }
    Ok(n)
}
