//! DQN's bootstrap targets and loss, as pure functions over one sampled replay batch:
//! (double) DQN targets (Mnih et al. 2015; van Hasselt et al. 2016) and the Huber loss, in a
//! scalar form and as Candle tensor operations ([`Huber::loss`]).
//!
//! Batch convention: element i of every `[B]` slice belongs to transition
//! `(s_i, a_i, r_i, s'_i)` of the batch; `[B × n]` slices are row-major with transition i in row
//! i. `discounts[i]` is what multiplies the bootstrap: γ^k for a k-step transition (the
//! `bootstrap_discounts` of [`crate::nstep()`]) and 0 when the transition ended in a terminal
//! state. Where it is exactly 0, the bootstrap inputs of that row are not read (they may hold
//! anything, NaN included), so a terminal next state never leaks into a target.

use candle_core::Tensor;
use num_traits::Float;

use crate::{HerdError, Result};

/// Parameters of [`double_dqn_targets`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DqnTargetParams {
    /// Select the bootstrap action with the online network and evaluate it with the target
    /// network (double DQN); `false` takes the target network's own maximum (DQN).
    pub double: bool,
}

impl Default for DqnTargetParams {
    /// Double DQN (van Hasselt et al. 2016), as in CleanRL's and SB3's defaults for Rainbow-
    /// style learners; it removes most of DQN's overestimation at no cost.
    fn default() -> Self {
        DqnTargetParams { double: true }
    }
}

/// One replay batch for [`double_dqn_targets`].
#[derive(Debug, Clone, Copy)]
pub struct DqnTargetInput<'a, F> {
    /// `[B × n]`: Q_online(s'_i, a) for every action a. Read only with
    /// [`DqnTargetParams::double`]; otherwise it may be empty.
    pub q_next_online: &'a [F],
    /// `[B × n]`: Q_target(s'_i, a), the target network θ⁻ on the next observations.
    pub q_next_target: &'a [F],
    /// `[B]`: r_i, the (n-step) discounted reward sum of transition i.
    pub rewards: &'a [F],
    /// `[B]`: d_i, γ^k or 0 where the transition terminated.
    pub discounts: &'a [F],
    /// n, the number of discrete actions (≥ 1).
    pub n_actions: usize,
}

/// The DQN family's regression targets, written into `targets` (`[B]`):
///
/// ```text
/// double DQN (van Hasselt, Guez & Silver 2016, section "Double DQN": their eq. 4 with the
/// target network θ⁻ as the second set of weights θ′):
///     y_i = r_i + d_i · Q_target(s'_i, argmax_a Q_online(s'_i, a))
/// DQN (Mnih et al. 2015, Algorithm 1: y_j = r_j + γ max_a' Q̂(φ_{j+1}, a'; θ⁻)):
///     y_i = r_i + d_i · max_a Q_target(s'_i, a)
/// ```
///
/// The papers write γ·(1 − done); here that factor is one input, d_i, so that n-step
/// transitions (d_i = γ^k) need nothing special. Where d_i = 0, y_i = r_i and row i of the
/// Q-values is not read. Ties in an arg-max go to the lowest action index, as in
/// `QNetwork::act`.
///
/// Errors: [`HerdError::Shape`] if a slice's length disagrees with B = `rewards.len()` and
/// `n_actions` (`q_next_online` may be empty for plain DQN), or `targets` is not `[B]`;
/// [`HerdError::InvalidParameter`] for `n_actions = 0`.
pub fn double_dqn_targets<F: Float>(
    input: &DqnTargetInput<'_, F>,
    params: &DqnTargetParams,
    targets: &mut [F],
) -> Result<()> {
    const OP: &str = "double_dqn_targets";
    let n = input.n_actions;
    if n == 0 {
        return Err(HerdError::InvalidParameter {
            op: OP,
            name: "n_actions",
            value: "0".into(),
            allowed: "at least 1",
        });
    }
    let b = input.rewards.len();
    let bn = b.checked_mul(n).ok_or_else(|| HerdError::shape(OP, format!("B·n overflows ({b}·{n})")))?;
    let online_ok = input.q_next_online.len() == bn || (!params.double && input.q_next_online.is_empty());
    if !online_ok || input.q_next_target.len() != bn || input.discounts.len() != b || targets.len() != b {
        return Err(HerdError::shape(
            OP,
            format!(
                "rewards [{b}], n_actions {n}: q_next_online has {}, q_next_target {} (expected B·n = {bn}), \
                 discounts {}, targets {} (expected B = {b})",
                input.q_next_online.len(),
                input.q_next_target.len(),
                input.discounts.len(),
                targets.len()
            ),
        ));
    }
    for (i, (y, (&r, &d))) in targets.iter_mut().zip(input.rewards.iter().zip(input.discounts)).enumerate() {
        if d == F::zero() {
            *y = r;
            continue;
        }
        let target_row = &input.q_next_target[i * n..(i + 1) * n];
        let bootstrap = if params.double {
            target_row[argmax(&input.q_next_online[i * n..(i + 1) * n])]
        } else {
            target_row[argmax(target_row)]
        };
        *y = r + d * bootstrap;
    }
    Ok(())
}

/// Index of the largest element (the first of equals; a NaN is never chosen over a number).
fn argmax<F: Float>(row: &[F]) -> usize {
    row.iter().enumerate().fold(0, |best, (i, &x)| if x > row[best] { i } else { best })
}

/// The Huber loss with threshold δ (Huber 1964), the "clipped error term" of DQN: Mnih et al.
/// (2015, Methods) clip the TD error's contribution to the gradient to [−1, 1], which is the
/// derivative of this loss with δ = 1.
///
/// ```text
/// L_δ(x)  = ½x²              if |x| ≤ δ,      δ(|x| − ½δ)   otherwise
/// L_δ'(x) = x                if |x| ≤ δ,      δ·sign(x)     otherwise
/// ```
///
/// With δ = 1 this is PyTorch's `smooth_l1_loss` (β = 1), which CleanRL's and SB3's DQN use.
/// [`Huber::loss`] is the batched, differentiable form the learner runs; the scalar
/// [`Huber::value`] and [`Huber::derivative`] are its reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Huber {
    delta: f64,
}

impl Default for Huber {
    /// δ = 1 (Mnih et al. 2015).
    fn default() -> Self {
        Huber { delta: 1.0 }
    }
}

impl Huber {
    /// A Huber loss with threshold `delta`; errors unless δ is finite and positive.
    pub fn new(delta: f64) -> Result<Self> {
        if !(delta.is_finite() && delta > 0.0) {
            return Err(HerdError::InvalidParameter {
                op: "Huber",
                name: "delta",
                value: delta.to_string(),
                allowed: "finite and > 0",
            });
        }
        Ok(Huber { delta })
    }

    /// δ.
    pub fn delta(&self) -> f64 {
        self.delta
    }

    /// L_δ(x).
    pub fn value(&self, x: f64) -> f64 {
        if x.abs() <= self.delta { 0.5 * x * x } else { self.delta * (x.abs() - 0.5 * self.delta) }
    }

    /// dL_δ/dx, the TD error clipped to [−δ, δ].
    pub fn derivative(&self, x: f64) -> f64 {
        x.clamp(-self.delta, self.delta)
    }

    /// L_δ of every element of `x` (any shape and float dtype), as differentiable Candle
    /// operations, in the form
    ///
    /// ```text
    /// L_δ(x) = ½·min(|x|, δ)² + δ·(|x| − min(|x|, δ))
    /// ```
    ///
    /// which is L_δ on both sides of δ and whose gradient is x clipped to [−δ, δ], with no
    /// branch. The reduction over the batch (DQN's importance-weighted mean) is the caller's.
    ///
    /// Errors: [`HerdError::Shape`] for an integer dtype (Candle would panic on it);
    /// [`HerdError::Candle`] if a tensor operation fails.
    pub fn loss(&self, x: &Tensor) -> Result<Tensor> {
        if !x.dtype().is_float() {
            return Err(HerdError::shape(
                "Huber::loss",
                format!("x has dtype {:?}, expected a float dtype", x.dtype()),
            ));
        }
        let delta = self.delta;
        let a = x.abs()?;
        let quad = a.clamp(0.0, delta)?;
        let lin = (&a - &quad)?;
        Ok(((quad.sqr()? * 0.5)? + (lin * delta)?)?)
    }
}
