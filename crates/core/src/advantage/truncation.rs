//! The time-limit bootstrap of the V-trace users (IMPALA, and PPO's asynchronous APPO path):
//! a step that ended because a time limit was hit is bootstrapped from the value of its final
//! observation, folded into its reward, and the trace is cut there.
//!
//! Pure and synchronous: slices in, the caller's rewards updated in place, no allocation.

use num_traits::Float;

use crate::{HerdError, Result};

const OP: &str = "bootstrap_truncated";

/// Parameters of [`bootstrap_truncated`]. There is no `Default`: γ must be the discount of
/// the estimator that the rewards then go to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruncationParams {
    /// γ, the discount that multiplies V(final observation), in [0, 1].
    pub gamma: f64,
}

/// The flags and values of one batch for [`bootstrap_truncated`], in the layout of the
/// rewards (time-major `[T][B]` for V-trace; any layout works, element by element).
#[derive(Debug, Clone, Copy)]
pub struct TruncationInput<'a, F> {
    /// `truncated_t ∧ ¬terminated_t`: step t hit a time limit without reaching a terminal
    /// state. A step that did both is terminal and is not bootstrapped.
    pub truncated_only: &'a [bool],
    /// V(final observation of the episode) where `truncated_only`; other entries are ignored
    /// (they may hold anything, NaN included). The layout of [`crate::GaeInput`]'s
    /// `terminal_values`.
    pub final_values: &'a [F],
}

/// Folds the time-limit bootstrap into `rewards`, in place:
///
/// ```text
/// r_t ← r_t + γ·V(x_final_t)     where truncated_t ∧ ¬terminated_t
/// r_t unchanged                  elsewhere
/// ```
///
/// Convention: the discount the estimator then uses for step t must be 0 wherever the episode
/// ended with step t (terminated or truncated), so that x_{t+1}, the first observation of the
/// next episode, is not bootstrapped and the trace is cut. The truncated step's return is
/// then r_t + γ·V(x_final_t), as if the episode had continued from its final observation —
/// the time limit is not part of the environment (Pardo et al. 2018, "Time Limits in
/// Reinforcement Learning", partial-episode bootstrapping). This is Stable-Baselines3's
/// handling of `TimeLimit.truncated` for GAE (it adds γ·V(terminal observation) to the reward
/// in `OnPolicyAlgorithm.collect_rollouts`), applied here to V-trace's rewards.
///
/// [`crate::gae()`] applies the same rule to its rewards inside its own vectorised first pass
/// (it reads the two flags separately and adds a zero elsewhere, which it writes straight into
/// its output buffer), so it does not call this function.
///
/// The bootstrap is a select, not a product with the flag, so that a final value that is not
/// meant to be used (NaN, say) cannot leak into a reward.
///
/// Errors: [`HerdError::Shape`] unless `rewards`, `truncated_only` and `final_values` have one
/// length; [`HerdError::InvalidParameter`] for γ outside [0, 1].
pub fn bootstrap_truncated<F: Float>(
    rewards: &mut [F],
    input: &TruncationInput<'_, F>,
    params: &TruncationParams,
) -> Result<()> {
    let gamma: F = super::unit_param(OP, "gamma", params.gamma)?;
    let n = rewards.len();
    if input.truncated_only.len() != n || input.final_values.len() != n {
        return Err(HerdError::shape(
            OP,
            format!(
                "rewards has {n} elements but truncated_only has {} and final_values {}",
                input.truncated_only.len(),
                input.final_values.len()
            ),
        ));
    }
    for ((r, &tr), &v) in rewards.iter_mut().zip(input.truncated_only).zip(input.final_values) {
        if tr {
            *r = *r + gamma * v;
        }
    }
    Ok(())
}
