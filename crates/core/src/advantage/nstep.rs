//! n-step returns for replay learners (Ape-X, Rainbow), over one time-major `[T][B]`
//! rollout.
//!
//! For every transition t this computes what a replay buffer needs to store the tuple
//! `(s_t, a_t, R_t, γ_t^boot, s_{t+k})` and what the learner needs to form the target
//! `R_t + γ_t^boot · V(s_{t+k})` later with its (target) network: the bootstrap value itself
//! is not an input, because a replay learner evaluates it at learning time.

use num_traits::Float;

use crate::{HerdError, Result};

const OP: &str = "nstep";

/// Parameters of [`nstep`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NStepParams {
    /// n, the most rewards summed per transition (≥ 1).
    pub n: usize,
    /// γ, the discount, in [0, 1].
    pub gamma: f64,
}

impl Default for NStepParams {
    /// n = 3 and γ = 0.99, as in Rainbow (Hessel et al. 2018, table 1) and Ape-X (Horgan et
    /// al. 2018).
    fn default() -> Self {
        NStepParams { n: 3, gamma: 0.99 }
    }
}

/// One time-major rollout for [`nstep`]: element `(t, b)` is at index `t * B + b`.
#[derive(Debug, Clone, Copy)]
pub struct NStepInput<'a, F> {
    /// `[T][B]`: r_t, the reward of the transition s_t → s_{t+1}.
    pub rewards: &'a [F],
    /// `[T][B]`: step t reached a terminal state; nothing after it is bootstrapped.
    pub terminated: &'a [bool],
    /// `[T][B]`: step t hit a time limit; the episode ends, but its final observation is
    /// bootstrapped (unless the step also terminated).
    pub truncated: &'a [bool],
    /// T, the number of time steps.
    pub t: usize,
    /// B, the number of environments.
    pub b: usize,
}

/// The outputs of [`nstep`], `[T][B]` row-major like the inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct NStepOutput<F> {
    /// R_t = Σ_{i<k} γ^i r_{t+i}, the discounted rewards of the k steps used (no bootstrap).
    pub returns: Vec<F>,
    /// γ^k, or 0 where step t+k−1 terminated: what multiplies the bootstrap value.
    pub bootstrap_discounts: Vec<F>,
    /// k in 1..=n: the bootstrap observation s_{t+k} is the observation that followed step
    /// t+k−1 of the same environment, that is the final observation where that step
    /// truncated, x_T where t+k = T, and otherwise the stored observation of step t+k.
    pub bootstrap_offsets: Vec<usize>,
}

impl<F: Float> NStepOutput<F> {
    /// Zeroed buffers for a `[t][b]` rollout, to be reused across calls.
    pub fn zeros(t: usize, b: usize) -> Self {
        NStepOutput {
            returns: vec![F::zero(); t * b],
            bootstrap_discounts: vec![F::zero(); t * b],
            bootstrap_offsets: vec![0; t * b],
        }
    }

    /// The full targets `R_t + γ_t^boot · V(s_{t+k})` into `targets` (`[T][B]`), given
    /// `next_values[t][b]` = V(observation that followed step t): V(s_{t+1}) inside an
    /// episode, V(final observation) where step t truncated, V(x_T) on the last row. Entries
    /// where step t terminated are never used (they may hold anything, NaN included).
    ///
    /// Errors: [`HerdError::Shape`] if `next_values` or `targets` is not as long as
    /// `returns`, or `b` does not divide it.
    pub fn targets_into(&self, next_values: &[F], b: usize, targets: &mut [F]) -> Result<()> {
        let n = self.returns.len();
        if next_values.len() != n || targets.len() != n || !n.is_multiple_of(b) {
            return Err(HerdError::shape(
                "nstep targets",
                format!(
                    "returns has {n} elements, next_values {}, targets {}, B = {b}",
                    next_values.len(),
                    targets.len()
                ),
            ));
        }
        let parts = self.returns.iter().zip(&self.bootstrap_discounts).zip(&self.bootstrap_offsets);
        for (i, (out, ((&ret, &disc), &k))) in targets.iter_mut().zip(parts).enumerate() {
            *out = if disc == F::zero() {
                ret
            } else {
                // Step t+k−1 of the same column, k − 1 rows below this one. Checked: the
                // offsets are a public field, and a bad one must be an error, not a panic.
                let at = k.checked_sub(1).and_then(|m| m.checked_mul(b)).and_then(|o| o.checked_add(i));
                match at.and_then(|at| next_values.get(at)) {
                    Some(&v) => ret + disc * v,
                    None => {
                        return Err(HerdError::shape(
                            "nstep targets",
                            format!("element {i} has bootstrap offset {k}, outside 1..=T−t"),
                        ));
                    }
                }
            };
        }
        Ok(())
    }
}

/// n-step returns (Sutton & Barto 2018, eq. 7.1; as used by Ape-X and Rainbow), written into
/// `out`, cut at episode ends and at the end of the rollout.
///
/// For each step t, with k the number of steps used:
///
/// ```text
/// k     = min(n, T − t, 1 + steps until the episode ends)   (the ending step is included)
/// R_t   = Σ_{i=0}^{k−1} γ^i r_{t+i}
/// G_t   = R_t + γ^k (1 − terminated_{t+k−1}) V(s_{t+k})
/// ```
///
/// and `out` receives R_t, γ^k (1 − terminated_{t+k−1}) and k; see
/// [`NStepOutput::targets_into`] for G_t.
///
/// Time-index convention: step t is the transition s_t → s_{t+1} with reward r_t;
/// `terminated[t]` or `truncated[t]` means the episode ended with step t (terminated wins
/// when both are set). After a truncation s_{t+k} is the final observation of the episode,
/// which herd's `VecEnv` reports separately, not the reset observation stored at t+k.
/// Transitions in the last n−1 rows use fewer steps and bootstrap from x_T.
///
/// Errors: [`HerdError::Shape`] if a slice or buffer length disagrees with `t`, `b`;
/// [`HerdError::InvalidParameter`] for n = 0 or γ outside [0, 1].
pub fn nstep<F: Float>(
    input: &NStepInput<'_, F>,
    params: &NStepParams,
    out: &mut NStepOutput<F>,
) -> Result<()> {
    let (t, b) = (input.t, input.b);
    check_shapes(input, out)?;
    if params.n == 0 {
        return Err(HerdError::InvalidParameter { op: OP, name: "n", value: "0".into(), allowed: "n ≥ 1" });
    }
    let gamma: F = super::unit_param(OP, "gamma", params.gamma)?;
    // One scalar walk per transition, O(T·B·n): n is small and episode ends are rare, so the
    // early exit predicts well. Row-vectorised versions with per-lane masks measured slower
    // (60–100 µs against 50 µs for f32 2048×8, n = 3).
    let NStepOutput { returns, bootstrap_discounts, bootstrap_offsets } = out;
    let outs = returns.iter_mut().zip(bootstrap_discounts.iter_mut()).zip(bootstrap_offsets.iter_mut());
    for (i, ((ret, disc), offset)) in outs.enumerate() {
        let s = i / b;
        let steps = params.n.min(t - s);
        let (mut sum, mut g, mut k) = (F::zero(), F::one(), 0);
        let mut terminal = false;
        for idx in (i..).step_by(b).take(steps) {
            sum = sum + g * input.rewards[idx];
            g = g * gamma;
            k += 1;
            if input.terminated[idx] || input.truncated[idx] {
                terminal = input.terminated[idx];
                break;
            }
        }
        *ret = sum;
        *disc = if terminal { F::zero() } else { g };
        *offset = k;
    }
    Ok(())
}

/// Allocating convenience over [`nstep`].
pub fn nstep_alloc<F: Float>(input: &NStepInput<'_, F>, params: &NStepParams) -> Result<NStepOutput<F>> {
    let mut out = NStepOutput::zeros(input.t, input.b);
    nstep(input, params, &mut out)?;
    Ok(out)
}

fn check_shapes<F>(input: &NStepInput<'_, F>, out: &NStepOutput<F>) -> Result<()> {
    let (t, b) = (input.t, input.b);
    let n =
        t.checked_mul(b).ok_or_else(|| HerdError::shape(OP, format!("T·B overflows (T = {t}, B = {b})")))?;
    let tb = [
        ("rewards", input.rewards.len()),
        ("terminated", input.terminated.len()),
        ("truncated", input.truncated.len()),
        ("out.returns", out.returns.len()),
        ("out.bootstrap_discounts", out.bootstrap_discounts.len()),
        ("out.bootstrap_offsets", out.bootstrap_offsets.len()),
    ];
    for (name, len) in tb {
        if len != n {
            return Err(HerdError::shape(
                OP,
                format!("{name} has {len} elements, expected T·B = {t}·{b} = {n}"),
            ));
        }
    }
    Ok(())
}
