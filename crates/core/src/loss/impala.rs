//! IMPALA's loss of one batch (policy gradient, baseline and entropy terms), as Candle tensor
//! operations so that `loss.backward()` reaches the policy and value parameters, and the
//! optional standardisation of its advantages.
//!
//! Pure and synchronous: tensors in, tensors out. The learner computes the V-trace targets and
//! advantages ([`crate::vtrace()`]) and owns the optimiser step and the logging.

use candle_core::Tensor;
use num_traits::Float;

use crate::{HerdError, Result};

const OP: &str = "impala_loss";

/// The ε in the advantage standardisation `(A − mean) / (std + 1e-8)`, CleanRL's.
const ADV_NORM_EPS: f64 = 1e-8;

/// Parameters of [`impala_loss`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpalaLossParams {
    /// Weight of the baseline loss in the total (≥ 0; scalable_agent's `baseline_cost`).
    pub baseline_coef: f64,
    /// Weight of the entropy bonus in the total (≥ 0; scalable_agent's `entropy_cost`).
    pub entropy_coef: f64,
}

impl Default for ImpalaLossParams {
    /// DeepMind's scalable_agent (the IMPALA paper's code) flag defaults: `baseline_cost` 0.5
    /// and `entropy_cost` 0.00025 (the paper tunes the latter per experiment).
    fn default() -> Self {
        ImpalaLossParams { baseline_coef: 0.5, entropy_coef: 0.00025 }
    }
}

/// One batch of N = T·B steps: 1-D tensors of length N, all of one float dtype and device.
///
/// `log_probs`, `values` and `entropy` come from the current networks and carry gradients;
/// `pg_advantages` and `vs` are V-trace outputs, constants of the loss, and are detached so
/// that no gradient flows into them even if the caller's tensors are attached to a graph.
#[derive(Debug, Clone, Copy)]
pub struct ImpalaLossInput<'a> {
    /// log π(a_s|x_s) under the current policy.
    pub log_probs: &'a Tensor,
    /// The policy-gradient advantages ρ_s^pg (r_s + γ_s v_{s+1} − V(x_s)) of V-trace
    /// ([`crate::VTraceOutput::pg_advantages`]), standardised or not.
    pub pg_advantages: &'a Tensor,
    /// v_s, the V-trace value targets ([`crate::VTraceOutput::vs`]).
    pub vs: &'a Tensor,
    /// V(x_s) under the current value function.
    pub values: &'a Tensor,
    /// H(π(·|x_s)), the per-step entropy of the current policy.
    pub entropy: &'a Tensor,
}

/// What [`impala_loss`] returns: rank-0 tensors in the inputs' dtype, attached to the graph.
#[derive(Debug, Clone)]
pub struct ImpalaLossOutput {
    /// policy_loss + baseline_coef·baseline_loss − entropy_coef·entropy: what to `backward()`.
    pub loss: Tensor,
    /// −mean_s A_s · log π(a_s|x_s).
    pub policy_loss: Tensor,
    /// ½·mean_s (v_s − V(x_s))².
    pub baseline_loss: Tensor,
    /// mean_s H(π(·|x_s)), positive; the total subtracts it.
    pub entropy: Tensor,
}

/// IMPALA's loss (Espeholt et al. 2018, "IMPALA: Scalable Distributed Deep-RL with Importance
/// Weighted Actor-Learner Architectures", section 4.2):
///
/// ```text
/// policy_loss   = −(1/N) Σ_s A_s · log π(a_s|x_s)                 A_s = ρ_s^pg (r_s + γ_s v_{s+1} − V(x_s))
/// baseline_loss = ½ (1/N) Σ_s (v_s − V(x_s))²
/// entropy       = (1/N) Σ_s H(π(·|x_s))
/// loss          = policy_loss + baseline_coef·baseline_loss − entropy_coef·entropy
/// ```
///
/// The paper ascends ρ_s (r_s + γ v_{s+1} − V(x_s)) ∇ log π(a_s|x_s) (eq. 4, the policy
/// gradient), descends the baseline towards v_s by (v_s − V(x_s)) ∇V(x_s) and adds the entropy
/// bonus −∇ Σ_a π log π; this `loss` is minimised, so its gradient is the negation of their
/// sum, with the weights above. Notation differs in two places: the paper writes the discount
/// as a constant γ (here, as in [`crate::vtrace()`], it is per step and 0 after an episode
/// end), and scalable_agent and torchbeast sum the terms over the batch where herd takes the
/// mean, so its coefficients do not depend on the batch size.
///
/// A coefficient of exactly 0 removes its term from the graph (Candle's backprop prunes a
/// product by the constant 0), which leaves the other terms' gradients unchanged.
///
/// Errors: [`HerdError::Shape`] unless all five inputs are 1-D of one length N ≥ 1 and one
/// float dtype; [`HerdError::InvalidParameter`] for a negative or non-finite coefficient;
/// [`HerdError::Candle`] if a tensor operation fails (for example inputs on different
/// devices).
pub fn impala_loss(input: &ImpalaLossInput<'_>, params: &ImpalaLossParams) -> Result<ImpalaLossOutput> {
    check_inputs(input, params)?;
    let advantages = input.pg_advantages.detach();
    let vs = input.vs.detach();
    let policy_loss = (input.log_probs * &advantages)?.mean_all()?.neg()?;
    let baseline_loss = ((&vs - input.values)?.sqr()?.mean_all()? * 0.5)?;
    let entropy = input.entropy.mean_all()?;
    let loss =
        ((&policy_loss + (&baseline_loss * params.baseline_coef)?)? - (&entropy * params.entropy_coef)?)?;
    Ok(ImpalaLossOutput { loss, policy_loss, baseline_loss, entropy })
}

/// Standardises the policy-gradient advantages in place, in f64:
///
/// ```text
/// A_s ← (A_s − mean A) / (std A + 1e-8)          std with the unbiased 1/(N − 1)
/// ```
///
/// Not in the IMPALA paper: it is CleanRL's PPO advantage normalisation, applied once per
/// batch (herd's `impala.normalize_advantages`), and keeps the policy step's scale independent
/// of the return scale.
///
/// Errors: [`HerdError::Shape`] for fewer than 2 advantages (the unbiased std of one sample
/// is undefined).
pub fn standardize_pg_advantages<F: Float>(advantages: &mut [F]) -> Result<()> {
    let n = advantages.len();
    if n < 2 {
        return Err(HerdError::shape(
            "standardize_pg_advantages",
            format!(
                "{n} advantages; standardising needs N ≥ 2 (the unbiased std of one sample is undefined)"
            ),
        ));
    }
    let f64_of = |x: F| x.to_f64().unwrap_or(f64::NAN);
    let mean = advantages.iter().map(|&x| f64_of(x)).sum::<f64>() / n as f64;
    let var = advantages.iter().map(|&x| (f64_of(x) - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let scale = 1.0 / (var.sqrt() + ADV_NORM_EPS);
    for x in advantages.iter_mut() {
        *x = F::from((f64_of(*x) - mean) * scale).unwrap_or_else(F::nan);
    }
    Ok(())
}

/// Validates the coefficients and the inputs' shapes and dtypes.
fn check_inputs(input: &ImpalaLossInput<'_>, params: &ImpalaLossParams) -> Result<()> {
    for (name, c) in [("baseline_coef", params.baseline_coef), ("entropy_coef", params.entropy_coef)] {
        if !(c >= 0.0 && c.is_finite()) {
            return Err(HerdError::InvalidParameter {
                op: OP,
                name,
                value: c.to_string(),
                allowed: "a finite coefficient ≥ 0",
            });
        }
    }
    let named = [
        ("log_probs", input.log_probs),
        ("pg_advantages", input.pg_advantages),
        ("vs", input.vs),
        ("values", input.values),
        ("entropy", input.entropy),
    ];
    let dtype = input.log_probs.dtype();
    if !dtype.is_float() {
        return Err(HerdError::shape(OP, format!("log_probs has dtype {dtype:?}, expected a float dtype")));
    }
    let n = input.log_probs.dims1().map_err(|_| {
        HerdError::shape(OP, format!("log_probs has shape {:?}, expected [N]", input.log_probs.dims()))
    })?;
    if n == 0 {
        return Err(HerdError::shape(OP, "an empty batch (N = 0)"));
    }
    for (name, t) in named {
        if t.dims() != [n] {
            return Err(HerdError::shape(
                OP,
                format!("log_probs has shape [{n}] but {name} has {:?}", t.dims()),
            ));
        }
        if t.dtype() != dtype {
            return Err(HerdError::shape(
                OP,
                format!("log_probs has dtype {dtype:?} but {name} has {:?}", t.dtype()),
            ));
        }
    }
    Ok(())
}
