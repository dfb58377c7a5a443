//! V-trace off-policy value targets and policy-gradient advantages (IMPALA), over one
//! time-major `[T][B]` batch.
//!
//! Pure and synchronous: slices in, caller-owned buffers out, no allocation in [`vtrace`].
//! The learner builds the inputs from a rollout (behaviour log-probs, per-step discounts
//! `γ·(1 − done)`, the bootstrap value V(x_T)) and turns the outputs into losses.

use num_traits::Float;

use super::simd::{self, ColumnPass, lanes};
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

/// Floats the V-trace kernel runs on (`f32` and `f64`; the trait is sealed). `fast_exp` is
/// the exponential of the importance weights: for `f32` a polynomial that LLVM vectorises
/// (the std `expf` is an opaque libm call that keeps the whole pass scalar); for `f64` the
/// std `exp`, so that float64 results are as exact as the reference implementations.
pub trait AdvFloat: Float + sealed::ExpKernel {
    /// e^self. For `f32`: within about 1 ulp for −87.3 ≤ x ≤ 88.3; smaller inputs give 0
    /// (so exp(−∞) = 0), larger ones saturate at e^88.3 ≈ 2.2e38; NaN stays NaN.
    fn fast_exp(self) -> Self;
}

mod sealed {
    /// The exponential with fused multiply-adds, for code compiled with FMA enabled
    /// (elsewhere `mul_add` is a libm call). Crate-private, which also seals [`AdvFloat`].
    ///
    /// [`AdvFloat`]: super::AdvFloat
    pub trait ExpKernel: Sized {
        fn exp_fma(self) -> Self;
    }

    impl ExpKernel for f64 {
        #[inline(always)]
        fn exp_fma(self) -> Self {
            self.exp()
        }
    }

    impl ExpKernel for f32 {
        #[inline(always)]
        fn exp_fma(self) -> Self {
            super::exp_f32::<true>(self)
        }
    }
}

impl AdvFloat for f64 {
    #[inline(always)]
    fn fast_exp(self) -> Self {
        self.exp()
    }
}

impl AdvFloat for f32 {
    #[inline(always)]
    fn fast_exp(self) -> Self {
        exp_f32::<false>(self)
    }
}

/// a·b + c, fused when `FMA`.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// Cephes' `expf` reduction and polynomial: e^x = 2^n · e^r with n = round(x·log2 e),
/// |r| ≤ ln2/2, e^r = 1 + r + r²·P(r) with P of degree 5. Branch-free (compares become
/// selects, rounding is the 1.5·2^23 trick, 2^n is built in the exponent bits) so that a loop
/// of it vectorises on baseline x86-64. P is evaluated by Estrin's scheme rather than
/// Horner's: its shorter dependency chain measured faster (8.5 against 9.6 µs for 16 384 f32
/// with AVX2). Fused or not, the result is within about 1 ulp of e^x.
#[inline(always)]
fn exp_f32<const FMA: bool>(x: f32) -> f32 {
    // ln(f32::MIN_POSITIVE), rounded up, so that 2^n stays a normal number; and an upper
    // clamp with round(x·log2 e) ≤ 127 by a safe margin (127.5·ln 2 ≈ 88.376).
    const LO: f32 = -87.336_55;
    const HI: f32 = 88.3;
    // Adding then subtracting 1.5·2^23 rounds to the nearest integer, and leaves that
    // integer in the low mantissa bits of the sum.
    const ROUND: f32 = 12_582_912.0;
    // ln 2 split so that n·LN2_HI is exact for the n in range (Cody–Waite).
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Cephes' coefficients (its first, 5.0000001201e-1, is 0.5 in f32).
    const P: [f32; 6] = [0.5, 1.666_666_5e-1, 4.166_579_6e-2, 8.333_452e-3, 1.398_199_9e-3, 1.987_569_1e-4];
    // One two-way select per line: a three-way `if / else if` becomes a branch and stops the
    // loop from vectorising. NaN passes through both.
    let xc = if x < LO { LO } else { x };
    let xc = if xc > HI { HI } else { xc };
    let t = madd::<FMA>(xc, std::f32::consts::LOG2_E, ROUND);
    let n = t - ROUND;
    let r = madd::<FMA>(n, -LN2_LO, madd::<FMA>(n, -LN2_HI, xc));
    let r2 = r * r;
    let r4 = r2 * r2;
    let p = madd::<FMA>(
        r4,
        madd::<FMA>(P[5], r, P[4]),
        madd::<FMA>(r2, madd::<FMA>(P[3], r, P[2]), madd::<FMA>(P[1], r, P[0])),
    );
    let er = madd::<FMA>(r2, p, 1.0 + r);
    // 2^n from the low bits of t: (n + 127) << 23. Wrapping ops: no overflow is possible for
    // clamped inputs, and an overflow check would keep debug builds scalar.
    let two_n = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    let y = er * two_n;
    if x < LO { 0.0 } else { y }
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
    let n = check_shapes(input, out)?;
    let p = Kernel::new(params)?;
    if n == 0 {
        return Ok(());
    }
    let VTraceOutput { vs, pg_advantages } = out;
    simd::run::<_, WIDE>(&Pass { x: *input, k: p }, vs, pg_advantages);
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
    let n =
        t.checked_mul(b).ok_or_else(|| HerdError::shape(OP, format!("T·B overflows (T = {t}, B = {b})")))?;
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
        super::unit_param::<F>(OP, "lambda", lambda)?;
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
}

/// Columns per block where the batch is wide (see [`simd::run`]).
const WIDE: usize = 16;

/// V-trace as a [`ColumnPass`]: outputs `a` = v_s and `b` = the pg advantages. The input is
/// held by value (it is a handful of slice references), so that [`simd::run`]'s read-only
/// `&Pass` argument covers the slices' addresses and lengths too: held by reference, they were
/// reloaded on every time step, and the f32 16-column block ran 4–7% slower at T = 100.
struct Pass<'a, F> {
    x: VTraceInput<'a, F>,
    k: Kernel<F>,
}

impl<F: AdvFloat> ColumnPass for Pass<'_, F> {
    type F = F;
    /// FMA shortens the f32 exponential by a third; it is used nowhere else, so the two builds
    /// agree to about an ulp of ρ (and exactly for f64, whose exponential is the std one).
    const FMA: bool = true;

    #[inline(always)]
    fn columns(&self) -> usize {
        self.x.b
    }

    /// ρ_s = exp(log_rhos_s) into the pg buffer, which holds it until the backward pass
    /// overwrites it with A_s: one separate, branch-free pass lets the exponentials vectorise,
    /// and needs no scratch memory. See [`sealed::ExpKernel`] for `FMA`.
    #[inline(always)]
    fn prepare<const FMA: bool>(&self, _vs: &mut [F], pg: &mut [F]) {
        for (rho, &lr) in pg.iter_mut().zip(self.x.log_rhos) {
            *rho = if FMA { lr.exp_fma() } else { lr.fast_exp() };
        }
    }

    /// Columns `j..j + W`, every time step. On entry `pg` holds ρ; on exit it holds A_s and
    /// `vs` holds v_s.
    #[inline(always)]
    fn block<const W: usize>(&self, j: usize, vs: &mut [F], pg: &mut [F]) {
        let (x, k) = (&self.x, &self.k);
        // v_{s+1} − V(x_{s+1}), zero at s + 1 = T, where v_T = V(x_T). Then the general row
        // below is exact on row T−1 too: q = V(x_T) + mix·0 and δ + γ·c·0 = δ.
        let mut acc = [F::zero(); W];
        let mut v_next = lanes::<F, W>(x.bootstrap_value, j);
        for s in (0..x.t).rev() {
            let i = s * x.b + j;
            let (rho, r, g, v) = (
                lanes::<F, W>(pg, i),
                lanes::<F, W>(x.rewards, i),
                lanes::<F, W>(x.discounts, i),
                lanes::<F, W>(x.values, i),
            );
            let (vs, pg) = (&mut vs[i..i + W], &mut pg[i..i + W]);
            for l in 0..W {
                let delta = min(k.clip_rho, rho[l]) * (r[l] + g[l] * v_next[l] - v[l]);
                let q = v_next[l] + k.pg_mix * acc[l];
                pg[l] = min(k.clip_pg_rho, rho[l]) * (r[l] + g[l] * q - v[l]);
                let c = k.lambda * min(k.clip_c, rho[l]);
                acc[l] = delta + g[l] * c * acc[l];
                vs[l] = v[l] + acc[l];
            }
            v_next = v;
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
