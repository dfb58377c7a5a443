//! SAC's soft clipped double-Q targets and temperature loss, as pure functions over one
//! sampled replay batch (batch convention as in [`super::dqn`]: `discounts[i]` multiplies the
//! bootstrap and is 0 after a terminal state, whose bootstrap inputs are then not read). The
//! temperature loss comes in a scalar form with its gradient ([`sac_temperature_loss`]) and
//! as the Candle tensor operations the learner differentiates ([`sac_alpha_loss`]).
//!
//! References: Haarnoja et al. 2018a is "Soft Actor-Critic: Off-Policy Maximum Entropy Deep
//! Reinforcement Learning with a Stochastic Actor" (ICML), 2018b is "Soft Actor-Critic
//! Algorithms and Applications" (arXiv:1812.05905), which adds the learned temperature.

use candle_core::Tensor;
use num_traits::Float;

use crate::{HerdError, Result};

/// Parameters of [`sac_q_targets`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SacTargetParams {
    /// α, the entropy temperature (≥ 0); with automatic tuning, the current exp(log α).
    pub alpha: f64,
}

impl Default for SacTargetParams {
    /// α = 0.2, CleanRL's `sac_continuous_action.py` value when `autotune` is off (Haarnoja et
    /// al. 2018a used a reward scale instead; 0.2 corresponds to their scale 5).
    fn default() -> Self {
        SacTargetParams { alpha: 0.2 }
    }
}

/// One replay batch for [`sac_q_targets`]: a'_i ~ π(·|s'_i) sampled from the current policy.
#[derive(Debug, Clone, Copy)]
pub struct SacTargetInput<'a, F> {
    /// `[B]`: Q1_target(s'_i, a'_i), the first target critic.
    pub q1_next: &'a [F],
    /// `[B]`: Q2_target(s'_i, a'_i), the second target critic.
    pub q2_next: &'a [F],
    /// `[B]`: log π(a'_i | s'_i), with the tanh correction (what `SquashedGaussianActor::sample`
    /// returns).
    pub next_log_probs: &'a [F],
    /// `[B]`: r_i.
    pub rewards: &'a [F],
    /// `[B]`: d_i, γ^k or 0 where the transition terminated.
    pub discounts: &'a [F],
}

/// SAC's soft Bellman targets for both critics, written into `targets` (`[B]`):
///
/// ```text
/// y_i = r_i + d_i · ( min(Q1'(s'_i, a'_i), Q2'(s'_i, a'_i)) − α log π(a'_i | s'_i) ),
///       a'_i ~ π(· | s'_i)
/// ```
///
/// This is the soft value V(s') = E_{a'~π}[Q(s', a') − α log π(a'|s')] of Haarnoja et al.
/// 2018b ("Soft Actor-Critic Algorithms and Applications", eq. 3) inside the TD target of their
/// critic objective (eq. 5), estimated with one action sample, with the clipped double-Q
/// minimum over two target critics that they adopt from Fujimoto et al. (2018); it is what
/// CleanRL's `sac_continuous_action.py` computes as `next_q_value`. The paper writes γ(1 −
/// done); here that factor is d_i. Where d_i = 0, y_i = r_i and the row's bootstrap inputs are
/// not read.
///
/// Errors: [`HerdError::Shape`] if the slices and `targets` do not all have length B =
/// `rewards.len()`; [`HerdError::InvalidParameter`] if α is negative or not finite.
pub fn sac_q_targets<F: Float>(
    input: &SacTargetInput<'_, F>,
    params: &SacTargetParams,
    targets: &mut [F],
) -> Result<()> {
    const OP: &str = "sac_q_targets";
    let alpha = match F::from(params.alpha) {
        Some(a) if params.alpha.is_finite() && params.alpha >= 0.0 => a,
        _ => {
            return Err(HerdError::InvalidParameter {
                op: OP,
                name: "alpha",
                value: params.alpha.to_string(),
                allowed: "finite and ≥ 0",
            });
        }
    };
    let b = input.rewards.len();
    let lens = [
        ("q1_next", input.q1_next.len()),
        ("q2_next", input.q2_next.len()),
        ("next_log_probs", input.next_log_probs.len()),
        ("discounts", input.discounts.len()),
        ("targets", targets.len()),
    ];
    for (name, len) in lens {
        if len != b {
            return Err(HerdError::shape(OP, format!("{name} has {len} elements, rewards (B) {b}")));
        }
    }
    let next = input.q1_next.iter().zip(input.q2_next).zip(input.next_log_probs);
    let now = input.rewards.iter().zip(input.discounts);
    for (y, ((&r, &d), ((&q1, &q2), &logp))) in targets.iter_mut().zip(now.zip(next)) {
        *y = if d == F::zero() { r } else { r + d * (q1.min(q2) - alpha * logp) };
    }
    Ok(())
}

/// [`sac_temperature_loss`]'s value and its gradient.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemperatureLoss {
    /// J(log α) = −mean_i[ log α · (log π_i + H̄) ].
    pub loss: f64,
    /// ∂J/∂log α = −mean_i[ log π_i + H̄ ].
    pub grad_log_alpha: f64,
}

/// SAC's temperature objective over a batch of fresh samples a_i ~ π(·|s_i), and its gradient
/// with respect to log α (the log-probabilities are constants here: they are detached):
///
/// ```text
/// J(log α)      = −(1/B) Σ_i log α · (log π(a_i|s_i) + H̄)
/// ∂J / ∂log α   = −(1/B) Σ_i (log π(a_i|s_i) + H̄)
/// ```
///
/// Haarnoja et al. 2018b (eq. 18) minimise J(α) = E[−α log π(a|s) − α H̄] with H̄ the target
/// entropy, which is what CleanRL writes (`-log_alpha.exp() * (log_pi + target_entropy)`). This
/// is SB3's form, with log α in place of α. Both are optimised over log α, so by the chain rule
/// CleanRL's gradient is α times this one: the same sign at every point, a different step size
/// (which Adam, the optimiser both use, largely normalises away). Since −log π estimates the
/// entropy, the gradient is negative exactly when the policy's entropy is below H̄, so gradient
/// descent raises α then and lowers it when the entropy is above the target.
///
/// Errors: [`HerdError::Shape`] for an empty batch; [`HerdError::InvalidParameter`] if log α or
/// H̄ is not finite.
pub fn sac_temperature_loss<F: Float>(
    log_alpha: f64,
    log_pis: &[F],
    target_entropy: f64,
) -> Result<TemperatureLoss> {
    const OP: &str = "sac_temperature_loss";
    for (name, v) in [("log_alpha", log_alpha), ("target_entropy", target_entropy)] {
        if !v.is_finite() {
            return Err(HerdError::InvalidParameter {
                op: OP,
                name,
                value: v.to_string(),
                allowed: "finite",
            });
        }
    }
    if log_pis.is_empty() {
        return Err(HerdError::shape(OP, "log_pis is empty: the mean over the batch is undefined"));
    }
    let sum: f64 = log_pis.iter().map(|lp| lp.to_f64().unwrap_or(f64::NAN) + target_entropy).sum();
    let mean = sum / log_pis.len() as f64;
    Ok(TemperatureLoss { loss: -log_alpha * mean, grad_log_alpha: -mean })
}

/// Parameters of [`sac_alpha_loss`]. No `Default`: H̄ depends on the action space (see
/// [`default_target_entropy`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlphaLossParams {
    /// H̄, the target entropy (finite).
    pub target_entropy: f64,
}

/// One batch of fresh samples a_i ~ π(·|s_i) for [`sac_alpha_loss`], tensors of one float
/// dtype and device.
#[derive(Debug, Clone, Copy)]
pub struct AlphaLossInput<'a> {
    /// log α, the trained parameter: `[1]` (or rank 0).
    pub log_alpha: &'a Tensor,
    /// `[B]`: log π(a_i|s_i), with the tanh correction. Detached inside: the temperature loss
    /// trains log α only.
    pub log_probs: &'a Tensor,
}

/// SAC's temperature loss as Candle tensor operations, so that `backward()` reaches log α:
///
/// ```text
/// J(log α) = −(1/B) Σ_i log α · (log π(a_i|s_i) + H̄)
/// ```
///
/// the objective of Haarnoja et al. 2018b (eq. 18) in SB3's log-α form; see
/// [`sac_temperature_loss`], its scalar reference (value and gradient), for the derivation and
/// how it relates to CleanRL's α form. Returns J as a rank-0 tensor (`[1]`-shaped log α
/// broadcasts over the batch, then the mean reduces it).
///
/// Errors: [`HerdError::Shape`] unless `log_probs` is `[B]` with B ≥ 1 and `log_alpha` has
/// one element, both of one float dtype; [`HerdError::InvalidParameter`] if H̄ is not finite;
/// [`HerdError::Candle`] if a tensor operation fails.
pub fn sac_alpha_loss(input: &AlphaLossInput<'_>, params: &AlphaLossParams) -> Result<Tensor> {
    const OP: &str = "sac_alpha_loss";
    if !params.target_entropy.is_finite() {
        return Err(HerdError::InvalidParameter {
            op: OP,
            name: "target_entropy",
            value: params.target_entropy.to_string(),
            allowed: "finite",
        });
    }
    let (log_alpha, log_probs) = (input.log_alpha, input.log_probs);
    let dtype = log_probs.dtype();
    if !dtype.is_float() || log_alpha.dtype() != dtype {
        return Err(HerdError::shape(
            OP,
            format!(
                "log_alpha has dtype {:?} and log_probs {dtype:?}, expected one float dtype",
                log_alpha.dtype()
            ),
        ));
    }
    if !matches!(log_probs.dims(), [b] if *b > 0) || log_alpha.elem_count() != 1 || log_alpha.rank() > 1 {
        return Err(HerdError::shape(
            OP,
            format!(
                "log_alpha has shape {:?} and log_probs {:?}, expected [1] (or []) and [B] with B ≥ 1",
                log_alpha.dims(),
                log_probs.dims()
            ),
        ));
    }
    let shifted = (log_probs.detach() + params.target_entropy)?;
    Ok(log_alpha.broadcast_mul(&shifted)?.mean_all()?.neg()?)
}

/// The target entropy H̄ = −dim(A) of Haarnoja et al. 2018b (section 5 and their appendix's
/// hyperparameters), CleanRL's and SB3's default.
pub fn default_target_entropy(action_dim: usize) -> f64 {
    -(action_dim as f64)
}
