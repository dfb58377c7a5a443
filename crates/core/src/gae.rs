//! Generalised Advantage Estimation over one time-major `[T][B]` rollout, with
//! Stable-Baselines3's alignment of `dones` and its time-limit bootstrap.
//!
//! Pure and synchronous: slices in, caller-owned buffers out, no allocation in [`gae`]. The
//! inputs are what herd's `VecEnv` reports per step (`terminated`, `truncated`) plus the
//! values the learner computed for the observations.

use num_traits::Float;

use crate::{HerdError, Result};

const OP: &str = "gae";

/// Parameters of [`gae`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaeParams {
    /// γ, the discount, in [0, 1].
    pub gamma: f64,
    /// λ, the GAE trade-off between bias (0: one-step TD) and variance (1: Monte-Carlo), in
    /// [0, 1].
    pub lambda: f64,
}

impl Default for GaeParams {
    /// γ = 0.99 and λ = 0.95: CleanRL's `ppo.py` and Stable-Baselines3's PPO defaults.
    fn default() -> Self {
        GaeParams { gamma: 0.99, lambda: 0.95 }
    }
}

/// One time-major rollout for [`gae`]. Every `[T][B]` slice is row-major: element `(t, b)` is
/// at index `t * B + b`.
#[derive(Debug, Clone, Copy)]
pub struct GaeInput<'a, F> {
    /// `[T][B]`: r_t, the reward of the transition s_t → s_{t+1}.
    pub rewards: &'a [F],
    /// `[T][B]`: V(s_t).
    pub values: &'a [F],
    /// `[T][B]`: step t reached a terminal state. Nothing after it is bootstrapped.
    pub terminated: &'a [bool],
    /// `[T][B]`: step t hit a time limit. The episode ends, but (unless it also terminated)
    /// its final observation is bootstrapped through `terminal_values`.
    pub truncated: &'a [bool],
    /// `[T][B]`: V(final observation of the episode) where `truncated && !terminated`; other
    /// entries are never read (they may hold anything, NaN included).
    pub terminal_values: &'a [F],
    /// `[B]`: V(s_T), the value of the observation after the last step.
    pub last_value: &'a [F],
    /// T, the number of time steps.
    pub t: usize,
    /// B, the number of environments.
    pub b: usize,
}

/// The outputs of [`gae`], `[T][B]` row-major like the inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct GaeOutput<F> {
    /// Â_t, the GAE(γ, λ) advantages.
    pub advantages: Vec<F>,
    /// Â_t + V(s_t), the TD(λ) returns that the value function regresses on.
    pub returns: Vec<F>,
}

impl<F: Float> GaeOutput<F> {
    /// Zeroed buffers for a `[t][b]` rollout, to be reused across calls.
    pub fn zeros(t: usize, b: usize) -> Self {
        GaeOutput { advantages: vec![F::zero(); t * b], returns: vec![F::zero(); t * b] }
    }
}

/// GAE(γ, λ) advantages and TD(λ) returns (Schulman et al. 2016, "High-Dimensional Continuous
/// Control Using Generalized Advantage Estimation", eq. 16), written into `out`.
///
/// With d_t = terminated_t ∨ truncated_t (the episode ended with step t) and
/// r'_t = r_t + γ·V(final obs) where truncated_t ∧ ¬terminated_t (else r'_t = r_t):
///
/// ```text
/// δ_t = r'_t + γ (1 − d_t) V(s_{t+1}) − V(s_t)          V(s_T) = last_value
/// Â_t = δ_t + γ λ (1 − d_t) Â_{t+1}                      Â_T = 0
/// ```
///
/// Time-index convention: step t is the transition s_t → s_{t+1}; `terminated[t]` and
/// `truncated[t]` describe that transition, so where the episode ended s_{t+1} is the first
/// observation of the next episode and is not bootstrapped. This is Stable-Baselines3's
/// `RolloutBuffer.compute_returns_and_advantage` (its `1 − episode_starts[t+1]` is our
/// `1 − d_t`), including its time-limit handling: a truncated episode is bootstrapped from
/// its final observation through the reward, and the advantage chain is still cut there.
///
/// Errors: [`HerdError::Shape`] if a slice or buffer length disagrees with `t`, `b`;
/// [`HerdError::InvalidParameter`] for γ or λ outside [0, 1].
pub fn gae<F: Float>(input: &GaeInput<'_, F>, params: &GaeParams, out: &mut GaeOutput<F>) -> Result<()> {
    let (t, b) = (input.t, input.b);
    let n = check_shapes(input, out)?;
    let gamma: F = unit(params.gamma, "gamma")?;
    let gl = gamma * unit(params.lambda, "lambda")?;
    if n == 0 {
        return Ok(());
    }
    let GaeOutput { advantages, returns } = out;
    let row = |s: usize| s * b..(s + 1) * b;
    // Backward over time, vectorised over the contiguous environment dimension. The last row
    // bootstraps from `last_value` with Â_T = 0, which the same kernel expresses by reading
    // a zero "next advantage"; rows above read the row just written.
    for s in (0..t).rev() {
        let r = row(s);
        let (adv, adv_next) = advantages.split_at_mut(r.end);
        let next = if s + 1 < t {
            Next::Row { values: &input.values[row(s + 1)], advantages: &adv_next[..b] }
        } else {
            Next::Last { values: input.last_value }
        };
        let rows = Rows {
            rewards: &input.rewards[r.clone()],
            values: &input.values[r.clone()],
            terminated: &input.terminated[r.clone()],
            truncated: &input.truncated[r.clone()],
            terminal_values: &input.terminal_values[r.clone()],
        };
        gae_row(&rows, next, gamma, gl, &mut adv[r.clone()], &mut returns[r]);
    }
    Ok(())
}

/// Allocating convenience over [`gae`].
pub fn gae_alloc<F: Float>(input: &GaeInput<'_, F>, params: &GaeParams) -> Result<GaeOutput<F>> {
    let mut out = GaeOutput::zeros(input.t, input.b);
    gae(input, params, &mut out)?;
    Ok(out)
}

/// Row t of every `[T][B]` input.
struct Rows<'r, F> {
    rewards: &'r [F],
    values: &'r [F],
    terminated: &'r [bool],
    truncated: &'r [bool],
    terminal_values: &'r [F],
}

/// What row t bootstraps from: row t+1, or `last_value` (with Â_T = 0) for t = T−1.
enum Next<'r, F> {
    Row { values: &'r [F], advantages: &'r [F] },
    Last { values: &'r [F] },
}

#[inline(always)]
fn gae_row<F: Float>(x: &Rows<'_, F>, next: Next<'_, F>, gamma: F, gl: F, adv: &mut [F], ret: &mut [F]) {
    // Re-slicing everything to one length lets LLVM drop the bounds checks and vectorise.
    let n = adv.len();
    let (ret, r, v) = (&mut ret[..n], &x.rewards[..n], &x.values[..n]);
    let (term, trunc, tv) = (&x.terminated[..n], &x.truncated[..n], &x.terminal_values[..n]);
    // Selects rather than multiplications by (1 − d): an ignored terminal value (or a value
    // after an episode end) that is NaN must not leak into the result.
    match next {
        Next::Row { values, advantages } => {
            let (vn, an) = (&values[..n], &advantages[..n]);
            for j in 0..n {
                let done = term[j] | trunc[j];
                let boot = trunc[j] & !term[j];
                let r = r[j] + if boot { gamma * tv[j] } else { F::zero() };
                let delta = r + if done { F::zero() } else { gamma * vn[j] } - v[j];
                let a = delta + if done { F::zero() } else { gl * an[j] };
                adv[j] = a;
                ret[j] = a + v[j];
            }
        }
        Next::Last { values } => {
            let vn = &values[..n];
            for j in 0..n {
                let done = term[j] | trunc[j];
                let boot = trunc[j] & !term[j];
                let r = r[j] + if boot { gamma * tv[j] } else { F::zero() };
                let a = r + if done { F::zero() } else { gamma * vn[j] } - v[j];
                adv[j] = a;
                ret[j] = a + v[j];
            }
        }
    }
}

/// Checks every length against `t`·`b`; returns `t`·`b`.
fn check_shapes<F>(input: &GaeInput<'_, F>, out: &GaeOutput<F>) -> Result<usize> {
    let (t, b) = (input.t, input.b);
    let n = t
        .checked_mul(b)
        .ok_or_else(|| HerdError::shape(OP, format!("T·B overflows (T = {t}, B = {b})")))?;
    let tb = [
        ("rewards", input.rewards.len()),
        ("values", input.values.len()),
        ("terminated", input.terminated.len()),
        ("truncated", input.truncated.len()),
        ("terminal_values", input.terminal_values.len()),
        ("out.advantages", out.advantages.len()),
        ("out.returns", out.returns.len()),
    ];
    for (name, len) in tb {
        if len != n {
            return Err(HerdError::shape(
                OP,
                format!("{name} has {len} elements, expected T·B = {t}·{b} = {n}"),
            ));
        }
    }
    if input.last_value.len() != b {
        return Err(HerdError::shape(
            OP,
            format!("last_value has {} elements, expected B = {b}", input.last_value.len()),
        ));
    }
    Ok(n)
}

/// A parameter that must lie in [0, 1], converted to F.
fn unit<F: Float>(x: f64, name: &'static str) -> Result<F> {
    if (0.0..=1.0).contains(&x) {
        if let Some(v) = F::from(x) {
            return Ok(v);
        }
    }
    Err(HerdError::InvalidParameter { op: OP, name, value: x.to_string(), allowed: "0 ≤ value ≤ 1" })
}
