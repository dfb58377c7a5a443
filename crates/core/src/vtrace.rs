//! V-trace off-policy value targets and policy-gradient advantages (IMPALA), over one
//! time-major `[T][B]` batch.
//!
//! Pure and synchronous: slices in, caller-owned buffers out, no allocation in [`vtrace`].
//! The learner builds the inputs from a rollout (behaviour log-probs, per-step discounts
//! `γ·(1 − done)`, the bootstrap value V(x_T)) and turns the outputs into losses.

use num_traits::Float;

use crate::{HerdError, Result};

const OP: &str = "vtrace";

/// Which bootstrap the policy-gradient advantage uses when λ < 1 (the two agree when λ = 1).
///
/// The default is [`PgAdvantage::Paper`]: herd follows the IMPALA paper and its reference
/// implementations (DeepMind's scalable_agent, torchbeast), so a run with λ < 1 reproduces
/// theirs. [`PgAdvantage::Rlax`] matches `rlax.vtrace_td_error_and_advantage`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PgAdvantage {
    /// IMPALA paper / scalable_agent: `A_s = ρ_s^pg (r_s + γ_s v_{s+1} − V(x_s))`.
    #[default]
    Paper,
    /// rlax: `A_s = ρ_s^pg (r_s + γ_s q_{s+1} − V(x_s))` with
    /// `q_{s+1} = λ v_{s+1} + (1 − λ) V(x_{s+1})` (and `q_T = V(x_T)`).
    Rlax,
}

/// Parameters of [`vtrace`]. `None` for a clip threshold means no clipping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VTraceParams {
    /// ρ̄, the truncation of the importance weight in δ_s (it fixes the value that v_s
    /// converges to). IMPALA uses 1.
    pub clip_rho_threshold: Option<f64>,
    /// The truncation of the importance weight of the policy-gradient advantage. IMPALA
    /// (scalable_agent) uses 1.
    pub clip_pg_rho_threshold: Option<f64>,
    /// c̄, the truncation of the trace coefficients c_s (it sets the speed of convergence).
    /// IMPALA uses 1; rlax and scalable_agent hard-code it to 1.
    pub clip_c_threshold: Option<f64>,
    /// λ of Remark 1: c_s = λ·min(c̄, ρ_s). 1 recovers eq. 1. Must lie in [0, 1].
    pub lambda: f64,
    /// How the policy-gradient advantage is bootstrapped when λ < 1.
    pub pg_advantage: PgAdvantage,
}

impl Default for VTraceParams {
    /// ρ̄ = ρ̄_pg = c̄ = 1 and λ = 1, as in the IMPALA paper's experiments (Espeholt et al. 2018,
    /// section 4) and scalable_agent's `vtrace.from_importance_weights` defaults.
    fn default() -> Self {
        VTraceParams {
            clip_rho_threshold: Some(1.0),
            clip_pg_rho_threshold: Some(1.0),
            clip_c_threshold: Some(1.0),
            lambda: 1.0,
            pg_advantage: PgAdvantage::Paper,
        }
    }
}

/// One time-major batch for [`vtrace`]. Every `[T][B]` slice is row-major with `T` rows of
/// `B` entries: element `(s, b)` is at index `s * B + b`.
#[derive(Debug, Clone, Copy)]
pub struct VTraceInput<'a, F> {
    /// `[T][B]`: log π(a_s|x_s) − log μ(a_s|x_s), target minus behaviour log-probability.
    pub log_rhos: &'a [F],
    /// `[T][B]`: γ_s = γ·(1 − done_s), where `done_s` means the episode ended with transition
    /// s, so the discount multiplies V(x_{s+1}) and cuts the trace at an episode end.
    pub discounts: &'a [F],
    /// `[T][B]`: r_s, the reward of the transition x_s → x_{s+1}.
    pub rewards: &'a [F],
    /// `[T][B]`: V(x_s) under the current value function.
    pub values: &'a [F],
    /// `[B]`: V(x_T), the value of the observation after the last step.
    pub bootstrap_value: &'a [F],
    /// T, the number of time steps.
    pub t: usize,
    /// B, the number of independent sequences.
    pub b: usize,
}

/// The outputs of [`vtrace`], `[T][B]` row-major like the inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct VTraceOutput<F> {
    /// v_s, the V-trace value targets.
    pub vs: Vec<F>,
    /// The policy-gradient advantages (see [`PgAdvantage`] for which one).
    pub pg_advantages: Vec<F>,
}

impl<F: Float> VTraceOutput<F> {
    /// Zeroed buffers for a `[t][b]` batch, to be reused across calls.
    pub fn zeros(t: usize, b: usize) -> Self {
        VTraceOutput { vs: vec![F::zero(); t * b], pg_advantages: vec![F::zero(); t * b] }
    }
}

/// Floats the advantage kernels run on. `fast_exp` is the exponential used for the importance
/// weights: for `f32` a polynomial that LLVM vectorises (the std `expf` is an opaque libm call
/// that keeps the whole pass scalar); for `f64` the std `exp`, so that float64 results are
/// as exact as the reference implementations.
pub trait AdvFloat: Float {
    /// e^self. For `f32`: within 2 ulp of the true value for normal results; results below
    /// `f32::MIN_POSITIVE` flush to 0, results above `f32::MAX` are +∞, NaN stays NaN.
    fn fast_exp(self) -> Self;
}

impl AdvFloat for f64 {
    #[inline(always)]
    fn fast_exp(self) -> Self {
        self.exp()
    }
}

impl AdvFloat for f32 {
    /// Cephes' `expf`: e^x = 2^n · e^r with n = round(x·log2 e) and |r| ≤ ln2/2, e^r from a
    /// degree-6 polynomial. Written with compares/selects and bit casts only (no `round`,
    /// no branches) so that a loop of it vectorises on baseline x86-64 (SSE2).
    #[inline(always)]
    fn fast_exp(self) -> Self {
        // ln(f32::MIN_POSITIVE) and ln(f32::MAX), rounded inwards.
        const LO: f32 = -87.336_55;
        const HI: f32 = 88.722_83;
        // Adding then subtracting 1.5·2^23 rounds to the nearest integer in the current
        // (round-to-nearest) mode; the integer is also left in the low mantissa bits.
        const ROUND: f32 = 12_582_912.0;
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        let x = self;
        let xc = if x < LO {
            LO
        } else if x > HI {
            HI
        } else {
            x
        };
        let t = xc * std::f32::consts::LOG2_E + ROUND;
        let n = t - ROUND;
        let r = xc - n * LN2_HI - n * LN2_LO;
        let r2 = r * r;
        let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2)
            * r
            + 1.666_666_5e-1)
            * r
            + 5.000_000_1e-1;
        let er = p * r2 + r + 1.0;
        // n lies in [-126, 128]; scaling by 2^(n/2) twice keeps both factors normal.
        let ni = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
        let n1 = ni >> 1;
        let n2 = ni - n1;
        let s1 = f32::from_bits(((n1 + 127) << 23) as u32);
        let s2 = f32::from_bits(((n2 + 127) << 23) as u32);
        let y = er * s1 * s2;
        if x < LO {
            0.0
        } else if x > HI {
            f32::INFINITY
        } else {
            y
        }
    }
}

/// V-trace targets and policy-gradient advantages (Espeholt et al. 2018, "IMPALA", eq. 1 and
/// Remark 1), written into `out` (no allocation).
///
/// With ρ_s = exp(log_rhos_s), ρ̃_s = min(ρ̄, ρ_s), c_s = λ·min(c̄, ρ_s), δ_s V =
/// ρ̃_s (r_s + γ_s V(x_{s+1}) − V(x_s)) and V(x_T) = `bootstrap_value`, the targets satisfy,
/// backwards from v_T = V(x_T):
///
/// ```text
/// v_s − V(x_s) = δ_s V + γ_s c_s (v_{s+1} − V(x_{s+1}))
/// A_s          = min(ρ̄_pg, ρ_s) (r_s + γ_s q_{s+1} − V(x_s))
/// ```
///
/// with q_{s+1} = v_{s+1} ([`PgAdvantage::Paper`]) or λ v_{s+1} + (1 − λ) V(x_{s+1})
/// ([`PgAdvantage::Rlax`]), and q_T = V(x_T) in both.
///
/// Time-index convention: step s is the transition x_s → x_{s+1} with reward r_s; the
/// discount γ_s multiplies V(x_{s+1}) and is 0 where the episode ended with step s, which
/// also cuts the trace there. Notation differs from the paper in one place: the paper writes
/// the discount as a constant γ, herd (like scalable_agent and rlax) takes it per step.
///
/// Errors: [`HerdError::Shape`] if a slice or buffer length disagrees with `t`, `b`;
/// [`HerdError::InvalidParameter`] for λ outside [0, 1] or a clip threshold that is not > 0.
pub fn vtrace<F: AdvFloat>(
    input: &VTraceInput<'_, F>,
    params: &VTraceParams,
    out: &mut VTraceOutput<F>,
) -> Result<()> {
    let (t, b) = (input.t, input.b);
    let n = check_shapes(input, out)?;
    let p = Kernel::new(params)?;
    if n == 0 {
        return Ok(());
    }
    let VTraceOutput { vs, pg_advantages } = out;
    // The pg buffer holds ρ_s until the backward pass overwrites row s with A_s: a separate,
    // branch-free pass lets the exponentials vectorise, and needs no scratch memory.
    for (rho, &lr) in pg_advantages.iter_mut().zip(input.log_rhos) {
        *rho = lr.fast_exp();
    }
    // Backward over time. While row s is computed, row s+1 of `vs` still holds the
    // accumulator v_{s+1} − V(x_{s+1}); adding V(x_{s+1}) afterwards finalises it. Keeping
    // the accumulator exact (rather than recomputing it as v − V) avoids a cancellation.
    let last = (t - 1) * b;
    p.last_row(
        &mut vs[last..],
        &mut pg_advantages[last..],
        &input.rewards[last..],
        &input.discounts[last..],
        &input.values[last..],
        input.bootstrap_value,
    );
    for s in (0..t - 1).rev() {
        let (i, j, k) = (s * b, (s + 1) * b, (s + 2) * b);
        p.row(
            &mut vs[i..k],
            &mut pg_advantages[i..j],
            &input.rewards[i..j],
            &input.discounts[i..j],
            &input.values[i..k],
        );
    }
    for (v, &value) in vs[..b].iter_mut().zip(&input.values[..b]) {
        *v = *v + value;
    }
    Ok(())
}

/// Allocating convenience over [`vtrace`].
pub fn vtrace_alloc<F: AdvFloat>(
    input: &VTraceInput<'_, F>,
    params: &VTraceParams,
) -> Result<VTraceOutput<F>> {
    let mut out = VTraceOutput::zeros(input.t, input.b);
    vtrace(input, params, &mut out)?;
    Ok(out)
}

/// Checks every length against `t`·`b`; returns `t`·`b`.
fn check_shapes<F>(input: &VTraceInput<'_, F>, out: &VTraceOutput<F>) -> Result<usize> {
    let (t, b) = (input.t, input.b);
    let n = t
        .checked_mul(b)
        .ok_or_else(|| HerdError::shape(OP, format!("T·B overflows (T = {t}, B = {b})")))?;
    let tb = [
        ("log_rhos", input.log_rhos.len()),
        ("discounts", input.discounts.len()),
        ("rewards", input.rewards.len()),
        ("values", input.values.len()),
        ("out.vs", out.vs.len()),
        ("out.pg_advantages", out.pg_advantages.len()),
    ];
    for (name, len) in tb {
        if len != n {
            return Err(HerdError::shape(
                OP,
                format!("{name} has {len} elements, expected T·B = {t}·{b} = {n}"),
            ));
        }
    }
    if input.bootstrap_value.len() != b {
        return Err(HerdError::shape(
            OP,
            format!("bootstrap_value has {} elements, expected B = {b}", input.bootstrap_value.len()),
        ));
    }
    Ok(n)
}

/// Validated parameters in the working float type; `None` clips become +∞.
struct Kernel<F> {
    clip_rho: F,
    clip_pg_rho: F,
    clip_c: F,
    lambda: F,
    /// Weight of v_{s+1} − V(x_{s+1}) in the pg bootstrap: 1 (paper) or λ (rlax).
    pg_mix: F,
}

impl<F: AdvFloat> Kernel<F> {
    fn new(params: &VTraceParams) -> Result<Self> {
        let lambda = params.lambda;
        if !(0.0..=1.0).contains(&lambda) {
            return Err(HerdError::InvalidParameter {
                op: OP,
                name: "lambda",
                value: lambda.to_string(),
                allowed: "0 ≤ λ ≤ 1",
            });
        }
        let clip = |name: &'static str, c: Option<f64>| -> Result<F> {
            match c {
                None => Ok(F::infinity()),
                Some(c) if c > 0.0 => Ok(F::from(c).unwrap_or_else(F::infinity)),
                Some(c) => Err(HerdError::InvalidParameter {
                    op: OP,
                    name,
                    value: c.to_string(),
                    allowed: "a threshold > 0, or None for no clipping",
                }),
            }
        };
        let lambda = cast(lambda);
        Ok(Kernel {
            clip_rho: clip("clip_rho_threshold", params.clip_rho_threshold)?,
            clip_pg_rho: clip("clip_pg_rho_threshold", params.clip_pg_rho_threshold)?,
            clip_c: clip("clip_c_threshold", params.clip_c_threshold)?,
            lambda,
            pg_mix: match params.pg_advantage {
                PgAdvantage::Paper => F::one(),
                PgAdvantage::Rlax => lambda,
            },
        })
    }

    /// Row T−1: v_T − V(x_T) = 0 and q_T = V(x_T), for both pg conventions.
    #[inline(always)]
    fn last_row(&self, acc: &mut [F], pg: &mut [F], r: &[F], g: &[F], v: &[F], boot: &[F]) {
        let n = acc.len();
        let (pg, r, g, v, boot) = (&mut pg[..n], &r[..n], &g[..n], &v[..n], &boot[..n]);
        for j in 0..n {
            let rho = pg[j];
            let td = r[j] + g[j] * boot[j] - v[j];
            acc[j] = min(self.clip_rho, rho) * td;
            pg[j] = min(self.clip_pg_rho, rho) * td;
        }
    }

    /// Row s < T−1, given rows s and s+1 of `acc` and `v`. On entry `acc` holds
    /// v_{s+1} − V(x_{s+1}) in its second row, and `pg` holds ρ_s; on exit the first row of
    /// `acc` holds v_s − V(x_s), the second is finalised to v_{s+1}, and `pg` holds A_s.
    #[inline(always)]
    fn row(&self, acc: &mut [F], pg: &mut [F], r: &[F], g: &[F], v: &[F]) {
        let n = pg.len();
        let (acc, acc_next) = acc.split_at_mut(n);
        let (v, v_next) = v.split_at(n);
        // Re-slicing to one length lets LLVM drop every bounds check and vectorise over b.
        let (acc, acc_next, r, g, v, v_next) =
            (&mut acc[..n], &mut acc_next[..n], &r[..n], &g[..n], &v[..n], &v_next[..n]);
        for j in 0..n {
            let rho = pg[j];
            let an = acc_next[j];
            let delta = min(self.clip_rho, rho) * (r[j] + g[j] * v_next[j] - v[j]);
            let c = self.lambda * min(self.clip_c, rho);
            acc[j] = delta + g[j] * c * an;
            let q = v_next[j] + self.pg_mix * an;
            pg[j] = min(self.clip_pg_rho, rho) * (r[j] + g[j] * q - v[j]);
            acc_next[j] = v_next[j] + an;
        }
    }
}

/// min(clip, x) as one compare-and-select (what `minps` does); unlike `Float::min` it keeps a
/// NaN `x` as NaN, so a NaN log-ratio shows up in the outputs instead of being clipped away.
#[inline(always)]
fn min<F: Float>(clip: F, x: F) -> F {
    if clip < x { clip } else { x }
}

/// f64 → F for values already validated to lie in [0, 1].
fn cast<F: Float>(x: f64) -> F {
    F::from(x).unwrap_or_else(F::nan)
}
