//! Generalised Advantage Estimation over one time-major `[T][B]` rollout, with
//! Stable-Baselines3's alignment of `dones` and its time-limit bootstrap.
//!
//! Pure and synchronous: slices in, caller-owned buffers out, no allocation in [`gae`]. The
//! inputs are what herd's `VecEnv` reports per step (`terminated`, `truncated`) plus the
//! values the learner computed for the observations.

use num_traits::Float;

use super::simd::{self, ColumnPass, lanes};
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
    /// `[T][B]`: V(s_t). Must be finite: across an episode end V(s_{t+1}) is multiplied by 0,
    /// as in SB3, and a NaN or ±∞ would survive that.
    pub values: &'a [F],
    /// `[T][B]`: step t reached a terminal state. Nothing after it is bootstrapped.
    pub terminated: &'a [bool],
    /// `[T][B]`: step t hit a time limit. The episode ends, but (unless it also terminated)
    /// its final observation is bootstrapped through `terminal_values`.
    pub truncated: &'a [bool],
    /// `[T][B]`: V(final observation of the episode) where `truncated && !terminated`; other
    /// entries are ignored (they may hold anything, NaN included).
    pub terminal_values: &'a [F],
    /// `[B]`: V(s_T), the value of the observation after the last step. Must be finite, like
    /// `values`.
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
    let n = check_shapes(input, out)?;
    let gamma: F = super::unit_param(OP, "gamma", params.gamma)?;
    let gl = gamma * super::unit_param::<F>(OP, "lambda", params.lambda)?;
    if n == 0 {
        return Ok(());
    }
    let pass = Pass { x: input, c: Coeffs { gamma, gl } };
    simd::run::<_, WIDE>(&pass, &mut out.advantages, &mut out.returns);
    Ok(())
}

/// Allocating convenience over [`gae`].
pub fn gae_alloc<F: Float>(input: &GaeInput<'_, F>, params: &GaeParams) -> Result<GaeOutput<F>> {
    let mut out = GaeOutput::zeros(input.t, input.b);
    gae(input, params, &mut out)?;
    Ok(out)
}

/// γ and γλ in the working float type.
#[derive(Clone, Copy)]
struct Coeffs<F> {
    gamma: F,
    gl: F,
}

/// Columns per block where the batch is wide (see [`simd::run`]).
const WIDE: usize = 32;

/// GAE as a [`ColumnPass`]: outputs `a` = the advantages and `b` = the returns. Unlike
/// V-trace's pass, this one holds the input by reference: by value, the f64 build of the
/// 32-column block ran 12–20% slower (more spills), and the f32 one no faster.
struct Pass<'k, 'a, F> {
    x: &'k GaeInput<'a, F>,
    c: Coeffs<F>,
}

impl<F: Float> ColumnPass for Pass<'_, '_, F> {
    type F = F;
    /// No FMA: both builds round every operation identically and give bit-identical results.
    const FMA: bool = false;

    #[inline(always)]
    fn columns(&self) -> usize {
        self.x.b
    }

    /// Turns the flags into numbers: `ret` receives r'_t (the reward plus the time-limit
    /// bootstrap) and `adv` the mask 1 − d_t. The bootstrap is a select, not a product with
    /// the flag, so that a terminal value that is not meant to be used (NaN, say) cannot leak
    /// in; the backward pass multiplies values by the mask, which is why they must be finite.
    #[inline(always)]
    fn prepare<const FMA: bool>(&self, adv: &mut [F], ret: &mut [F]) {
        let (x, c) = (self.x, self.c);
        let flags = x.terminated.iter().zip(x.truncated);
        let inputs = x.rewards.iter().zip(x.terminal_values).zip(flags);
        for ((rp, nd), ((&r, &tv), (&term, &trunc))) in ret.iter_mut().zip(adv.iter_mut()).zip(inputs) {
            let boot = c.gamma * tv;
            *rp = r + if trunc & !term { boot } else { F::zero() };
            *nd = if term | trunc { F::zero() } else { F::one() };
        }
    }

    /// Columns `j..j + W`, every time step. On entry `ret` holds r'_t and `adv` holds 1 − d_t.
    #[inline(always)]
    fn block<const W: usize>(&self, j: usize, adv: &mut [F], ret: &mut [F]) {
        let (x, c) = (self.x, self.c);
        // Â_T = 0, so the general step below is exact on the last row too (δ + 0 = δ).
        let mut a_next = [F::zero(); W];
        let mut v_next = lanes::<F, W>(x.last_value, j);
        for s in (0..x.t).rev() {
            let i = s * x.b + j;
            let (r, nd, v) = (lanes::<F, W>(ret, i), lanes::<F, W>(adv, i), lanes::<F, W>(x.values, i));
            let (adv, ret) = (&mut adv[i..i + W], &mut ret[i..i + W]);
            for l in 0..W {
                // SB3's form and order of operations. A multiplication by the mask, not a
                // select: selects here kept LLVM from vectorising the 8-lane block (26 µs
                // instead of 7 µs for f32 2048×8).
                let delta = r[l] + c.gamma * v_next[l] * nd[l] - v[l];
                a_next[l] = delta + c.gl * nd[l] * a_next[l];
                adv[l] = a_next[l];
                ret[l] = a_next[l] + v[l];
            }
            v_next = v;
        }
    }
}

/// Checks every length against `t`·`b`; returns `t`·`b`.
fn check_shapes<F>(input: &GaeInput<'_, F>, out: &GaeOutput<F>) -> Result<usize> {
    let (t, b) = (input.t, input.b);
    let n =
        t.checked_mul(b).ok_or_else(|| HerdError::shape(OP, format!("T·B overflows (T = {t}, B = {b})")))?;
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
