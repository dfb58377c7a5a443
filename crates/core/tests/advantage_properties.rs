//! Invariants of V-trace, GAE and n-step returns on random rollouts, checked against slow
//! closed forms written straight from the papers' definitions (not the recursions under
//! test), plus the error contract: bad shapes and parameters are `Err`, never a panic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use candle_core::{DType, Device, Tensor};
use herd_core::HerdError;
use herd_core::advantage::gae::{GaeInput, GaeOutput, GaeParams, gae, gae_alloc};
use herd_core::advantage::nstep::{NStepInput, NStepOutput, NStepParams, nstep, nstep_alloc};
use herd_core::advantage::vtrace::{
    AdvFloat, PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace, vtrace_alloc,
};
use herd_core::loss::ppo::{PpoLossInput, PpoLossParams, ppo_loss};
use proptest::collection::vec;
use proptest::prelude::*;

/// Random rollouts per property: enough to hit episode ends, truncations and clipping in
/// many positions while the whole file runs in seconds.
const CASES: u32 = 128;
/// Largest rollout drawn.
const MAX_T: usize = 24;
const MAX_B: usize = 4;
/// `fast_exp::<f32>` against the float64 exponential, relative (a few float32 ulp).
const FAST_EXP_REL_TOL: f64 = 4.0 * f32::EPSILON as f64;

/// A time-major `[T][B]` rollout with both kinds of episode end.
#[derive(Debug, Clone)]
struct Rollout {
    t: usize,
    b: usize,
    log_rhos: Vec<f64>,
    rewards: Vec<f64>,
    values: Vec<f64>,
    bootstrap: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    terminal_values: Vec<f64>,
    gamma: f64,
    lambda: f64,
}

impl Rollout {
    fn done(&self, i: usize) -> bool {
        self.terminated[i] || self.truncated[i]
    }

    /// γ_s = γ·(1 − done_s), how herd builds V-trace's per-step discounts.
    fn discounts(&self) -> Vec<f64> {
        (0..self.t * self.b).map(|i| if self.done(i) { 0.0 } else { self.gamma }).collect()
    }

    fn vtrace_input<'a>(&'a self, discounts: &'a [f64]) -> VTraceInput<'a, f64> {
        VTraceInput {
            log_rhos: &self.log_rhos,
            discounts,
            rewards: &self.rewards,
            values: &self.values,
            bootstrap_value: &self.bootstrap,
            t: self.t,
            b: self.b,
        }
    }

    fn gae_input(&self) -> GaeInput<'_, f64> {
        GaeInput {
            rewards: &self.rewards,
            values: &self.values,
            terminated: &self.terminated,
            truncated: &self.truncated,
            terminal_values: &self.terminal_values,
            last_value: &self.bootstrap,
            t: self.t,
            b: self.b,
        }
    }

    fn nstep_input(&self) -> NStepInput<'_, f64> {
        NStepInput {
            rewards: &self.rewards,
            terminated: &self.terminated,
            truncated: &self.truncated,
            t: self.t,
            b: self.b,
        }
    }

    /// V(observation that followed step t): V(s_{t+1}), V(final obs) after a truncation,
    /// V(x_T) on the last row, NaN after a termination (it must never be read).
    fn next_values(&self) -> Vec<f64> {
        (0..self.t * self.b)
            .map(|i| {
                if self.terminated[i] {
                    f64::NAN
                } else if self.truncated[i] {
                    self.terminal_values[i]
                } else if i + self.b < self.t * self.b {
                    self.values[i + self.b]
                } else {
                    self.bootstrap[i % self.b]
                }
            })
            .collect()
    }

    /// Rows `from..to` as a rollout of their own, bootstrapped from `bootstrap`.
    fn rows(&self, from: usize, to: usize, bootstrap: Vec<f64>) -> Rollout {
        let r = from * self.b..to * self.b;
        Rollout {
            t: to - from,
            log_rhos: self.log_rhos[r.clone()].to_vec(),
            rewards: self.rewards[r.clone()].to_vec(),
            values: self.values[r.clone()].to_vec(),
            bootstrap,
            terminated: self.terminated[r.clone()].to_vec(),
            truncated: self.truncated[r.clone()].to_vec(),
            terminal_values: self.terminal_values[r].to_vec(),
            ..self.clone()
        }
    }

    fn value_row(&self, s: usize) -> Vec<f64> {
        self.values[s * self.b..(s + 1) * self.b].to_vec()
    }
}

fn rollout() -> impl Strategy<Value = Rollout> {
    (1..=MAX_T, 1..=MAX_B).prop_flat_map(|(t, b)| {
        let n = t * b;
        (
            vec(-2.0f64..2.0, n),
            vec(-1.0f64..1.0, n),
            vec(-3.0f64..3.0, n),
            vec(-3.0f64..3.0, b),
            vec(prop::bool::weighted(0.12), n),
            vec(prop::bool::weighted(0.08), n),
            vec(-3.0f64..3.0, n),
            prop_oneof![Just(1.0), 0.5f64..1.0],
            prop_oneof![Just(1.0), Just(0.0), 0.0f64..1.0],
        )
            .prop_map(
                move |(
                    log_rhos,
                    rewards,
                    values,
                    bootstrap,
                    terminated,
                    truncated,
                    terminal_values,
                    gamma,
                    lambda,
                )| {
                    Rollout {
                        t,
                        b,
                        log_rhos,
                        rewards,
                        values,
                        bootstrap,
                        terminated,
                        truncated,
                        terminal_values,
                        gamma,
                        lambda,
                    }
                },
            )
    })
}

fn clip() -> impl Strategy<Value = Option<f64>> {
    prop_oneof![Just(None), Just(Some(0.5)), Just(Some(1.0)), Just(Some(2.0)), (0.1f64..3.0).prop_map(Some)]
}

fn assert_all_close(what: &str, got: &[f64], want: &[f64]) -> Result<(), TestCaseError> {
    prop_assert_eq!(got.len(), want.len(), "{}: lengths differ", what);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        prop_assert!(common::close(g, w), "{}[{}] = {:e}, want {:e}", what, i, g, w);
    }
    Ok(())
}

/// The IMPALA paper's definition of v_s, summed explicitly in O(T²) per column:
/// v_s = V(x_s) + Σ_{t=s}^{T−1} (Π_{i=s}^{t−1} γ_i c_i) ρ̃_t (r_t + γ_t V(x_{t+1}) − V(x_t)).
fn vs_explicit(x: &Rollout, discounts: &[f64], p: &VTraceParams) -> Vec<f64> {
    let (t_len, b) = (x.t, x.b);
    let inf = f64::INFINITY;
    let mut vs = vec![0.0; t_len * b];
    for j in 0..b {
        let v = |s: usize| if s < t_len { x.values[s * b + j] } else { x.bootstrap[j] };
        for s in 0..t_len {
            let mut sum = 0.0;
            let mut trace = 1.0;
            for t in s..t_len {
                let i = t * b + j;
                let rho = x.log_rhos[i].exp();
                let crho = rho.min(p.clip_rho_threshold.unwrap_or(inf));
                sum += trace * crho * (x.rewards[i] + discounts[i] * v(t + 1) - v(t));
                trace *= discounts[i] * p.lambda * rho.min(p.clip_c_threshold.unwrap_or(inf));
            }
            vs[s * b + j] = v(s) + sum;
        }
    }
    vs
}

/// The policy-gradient advantages from given targets, in either convention.
fn pg_explicit(x: &Rollout, discounts: &[f64], p: &VTraceParams, vs: &[f64]) -> Vec<f64> {
    let (t_len, b) = (x.t, x.b);
    (0..t_len * b)
        .map(|i| {
            let (s, j) = (i / b, i % b);
            let rho = x.log_rhos[i].exp().min(p.clip_pg_rho_threshold.unwrap_or(f64::INFINITY));
            let q = if s + 1 == t_len {
                x.bootstrap[j]
            } else {
                match p.pg_advantage {
                    PgAdvantage::Paper => vs[i + b],
                    PgAdvantage::Rlax => p.lambda * vs[i + b] + (1.0 - p.lambda) * x.values[i + b],
                }
            };
            rho * (x.rewards[i] + discounts[i] * q - x.values[i])
        })
        .collect()
}

/// The discounted return of step t until its episode ends, bootstrapped where it does not
/// terminate: from V(final obs) after a truncation, from V(x_T) at the end of the rollout.
/// At most `n` rewards are summed, the last bootstrapping from V(s_{t+n}).
fn return_explicit(x: &Rollout, n: usize) -> Vec<f64> {
    let (t_len, b) = (x.t, x.b);
    let mut out = vec![0.0; t_len * b];
    for (i, o) in out.iter_mut().enumerate() {
        let (s, j) = (i / b, i % b);
        let (mut g, mut disc) = (0.0, 1.0);
        for k in 0.. {
            let i = (s + k) * b + j;
            g += disc * x.rewards[i];
            disc *= x.gamma;
            if x.terminated[i] {
                break;
            }
            if x.truncated[i] {
                g += disc * x.terminal_values[i];
                break;
            }
            if s + k + 1 == t_len {
                g += disc * x.bootstrap[j];
                break;
            }
            if k + 1 == n {
                g += disc * x.values[i + b];
                break;
            }
        }
        *o = g;
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(CASES))]

    #[test]
    fn on_policy_vtrace_is_the_n_step_return(x in rollout()) {
        // log ρ = 0 and λ = 1: every weight is 1 and v_s is the bootstrapped discounted
        // return Σ (Π γ) r + (Π γ) V(x_T), in both pg conventions.
        let x = Rollout { log_rhos: vec![0.0; x.t * x.b], ..x };
        let discounts = x.discounts();
        let (t_len, b) = (x.t, x.b);
        let mut want = vec![0.0; t_len * b];
        for j in 0..b {
            for s in 0..t_len {
                let (mut g, mut disc) = (0.0, 1.0);
                for t in s..t_len {
                    g += disc * x.rewards[t * b + j];
                    disc *= discounts[t * b + j];
                }
                want[s * b + j] = g + disc * x.bootstrap[j];
            }
        }
        for pg_advantage in [PgAdvantage::Paper, PgAdvantage::Rlax] {
            let p = VTraceParams { pg_advantage, ..VTraceParams::default() };
            let out = vtrace_alloc(&x.vtrace_input(&discounts), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
            assert_all_close("vs", &out.vs, &want)?;
            let pg: Vec<f64> = (0..t_len * b)
                .map(|i| {
                    let next = if i + b < t_len * b { want[i + b] } else { x.bootstrap[i % b] };
                    x.rewards[i] + discounts[i] * next - x.values[i]
                })
                .collect();
            assert_all_close("pg_advantages", &out.pg_advantages, &pg)?;
        }
    }

    #[test]
    fn vtrace_matches_the_papers_explicit_sum(
        x in rollout(),
        clip_rho_threshold in clip(),
        clip_pg_rho_threshold in clip(),
        clip_c_threshold in clip(),
    ) {
        let discounts = x.discounts();
        for pg_advantage in [PgAdvantage::Paper, PgAdvantage::Rlax] {
            let p = VTraceParams { clip_rho_threshold, clip_pg_rho_threshold, clip_c_threshold, lambda: x.lambda, pg_advantage };
            let out = vtrace_alloc(&x.vtrace_input(&discounts), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let vs = vs_explicit(&x, &discounts, &p);
            assert_all_close("vs", &out.vs, &vs)?;
            assert_all_close("pg_advantages", &out.pg_advantages, &pg_explicit(&x, &discounts, &p, &vs))?;
        }
    }

    #[test]
    fn splitting_a_vtrace_at_a_done_equals_two_traces(x in rollout(), at in any::<prop::sample::Index>()) {
        prop_assume!(x.t >= 2);
        let k = at.index(x.t - 1);
        let mut x = x;
        for j in 0..x.b {
            x.terminated[k * x.b + j] = true;
        }
        let p = VTraceParams { lambda: x.lambda, pg_advantage: PgAdvantage::Rlax, clip_rho_threshold: Some(1.5), ..VTraceParams::default() };
        let discounts = x.discounts();
        let whole = vtrace_alloc(&x.vtrace_input(&discounts), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
        // The first part's bootstrap is multiplied by a zero discount: any value will do.
        let first = x.rows(0, k + 1, x.value_row(k + 1));
        let second = x.rows(k + 1, x.t, x.bootstrap.clone());
        let mut vs = Vec::new();
        let mut pg = Vec::new();
        for part in [&first, &second] {
            let d = part.discounts();
            let out = vtrace_alloc(&part.vtrace_input(&d), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
            vs.extend(out.vs);
            pg.extend(out.pg_advantages);
        }
        assert_all_close("vs", &whole.vs, &vs)?;
        assert_all_close("pg_advantages", &whole.pg_advantages, &pg)?;
    }

    #[test]
    fn clip_thresholds_above_every_rho_change_nothing(x in rollout()) {
        let discounts = x.discounts();
        let max_rho = x.log_rhos.iter().fold(0.0f64, |m, &l| m.max(l.exp()));
        let above = Some(2.0 * max_rho + 1.0);
        let unclipped = VTraceParams { clip_rho_threshold: None, clip_pg_rho_threshold: None, clip_c_threshold: None, lambda: x.lambda, pg_advantage: PgAdvantage::Rlax };
        let high = VTraceParams { clip_rho_threshold: above, clip_pg_rho_threshold: above, clip_c_threshold: above, ..unclipped };
        let a = vtrace_alloc(&x.vtrace_input(&discounts), &unclipped).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let b = vtrace_alloc(&x.vtrace_input(&discounts), &high).map_err(|e| TestCaseError::fail(e.to_string()))?;
        assert_all_close("vs", &b.vs, &a.vs)?;
        assert_all_close("pg_advantages", &b.pg_advantages, &a.pg_advantages)?;
    }

    #[test]
    fn gae_lambda_one_is_monte_carlo_minus_v(x in rollout()) {
        let out = gae_alloc(&x.gae_input(), &GaeParams { gamma: x.gamma, lambda: 1.0 }).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let g = return_explicit(&x, usize::MAX);
        let a: Vec<f64> = g.iter().zip(&x.values).map(|(g, v)| g - v).collect();
        assert_all_close("advantages", &out.advantages, &a)?;
        assert_all_close("returns", &out.returns, &g)?;
    }

    #[test]
    fn gae_lambda_zero_is_the_td_error(x in rollout()) {
        let out = gae_alloc(&x.gae_input(), &GaeParams { gamma: x.gamma, lambda: 0.0 }).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let g = return_explicit(&x, 1);
        let td: Vec<f64> = g.iter().zip(&x.values).map(|(g, v)| g - v).collect();
        assert_all_close("advantages", &out.advantages, &td)?;
    }

    #[test]
    fn splitting_gae_at_an_episode_end_equals_two_rollouts(x in rollout(), at in any::<prop::sample::Index>(), truncate in any::<bool>()) {
        prop_assume!(x.t >= 2);
        let k = at.index(x.t - 1);
        let mut x = x;
        for j in 0..x.b {
            let i = k * x.b + j;
            if truncate { x.truncated[i] = true } else { x.terminated[i] = true }
        }
        let p = GaeParams { gamma: x.gamma, lambda: x.lambda };
        let whole = gae_alloc(&x.gae_input(), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
        // The first part's last value is cut off by the episode end: any (finite) value will do.
        let first = x.rows(0, k + 1, vec![1e3; x.b]);
        let second = x.rows(k + 1, x.t, x.bootstrap.clone());
        let mut adv = Vec::new();
        for part in [&first, &second] {
            adv.extend(gae_alloc(&part.gae_input(), &p).map_err(|e| TestCaseError::fail(e.to_string()))?.advantages);
        }
        assert_all_close("advantages", &whole.advantages, &adv)?;
    }

    #[test]
    fn truncation_with_terminal_value_equals_bootstrapping(x in rollout(), at in any::<prop::sample::Index>()) {
        // An episode truncated at step k with V(final obs) = v is, up to k, the same as a
        // rollout that simply stops after step k and bootstraps from v.
        let k = at.index(x.t);
        let mut x = x;
        for j in 0..x.b {
            x.truncated[k * x.b + j] = true;
            x.terminated[k * x.b + j] = false;
        }
        let p = GaeParams { gamma: x.gamma, lambda: x.lambda };
        let whole = gae_alloc(&x.gae_input(), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let tv = x.terminal_values[k * x.b..(k + 1) * x.b].to_vec();
        let mut cut = x.rows(0, k + 1, tv);
        for j in 0..x.b {
            cut.truncated[k * x.b + j] = false;
        }
        let out = gae_alloc(&cut.gae_input(), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
        assert_all_close("advantages", &whole.advantages[..(k + 1) * x.b], &out.advantages)?;
        // And a truncation that also terminates is a termination: no bootstrap.
        let mut both = x.clone();
        for j in 0..x.b {
            both.terminated[k * x.b + j] = true;
        }
        let mut term = both.clone();
        for j in 0..x.b {
            term.truncated[k * x.b + j] = false;
        }
        let a = gae_alloc(&both.gae_input(), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let b = gae_alloc(&term.gae_input(), &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
        assert_all_close("advantages (terminated and truncated)", &a.advantages, &b.advantages)?;
    }

    #[test]
    fn one_step_nstep_is_the_td_target(x in rollout()) {
        let out = nstep_alloc(&x.nstep_input(), &NStepParams { n: 1, gamma: x.gamma }).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert!(out.bootstrap_offsets.iter().all(|&k| k == 1));
        assert_all_close("returns", &out.returns, &x.rewards)?;
        let disc: Vec<f64> = x.terminated.iter().map(|&t| if t { 0.0 } else { x.gamma }).collect();
        assert_all_close("bootstrap_discounts", &out.bootstrap_discounts, &disc)?;
        let mut targets = vec![0.0; x.t * x.b];
        out.targets_into(&x.next_values(), x.b, &mut targets).map_err(|e| TestCaseError::fail(e.to_string()))?;
        assert_all_close("targets", &targets, &return_explicit(&x, 1))?;
    }

    #[test]
    fn nstep_beyond_the_episode_length_is_the_monte_carlo_return(x in rollout(), extra in 0usize..3) {
        let out = nstep_alloc(&x.nstep_input(), &NStepParams { n: x.t + extra, gamma: x.gamma }).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mut targets = vec![0.0; x.t * x.b];
        out.targets_into(&x.next_values(), x.b, &mut targets).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mc = return_explicit(&x, usize::MAX);
        assert_all_close("targets", &targets, &mc)?;
        // The same numbers as GAE(λ = 1)'s returns, reached by a different road.
        let g = gae_alloc(&x.gae_input(), &GaeParams { gamma: x.gamma, lambda: 1.0 }).map_err(|e| TestCaseError::fail(e.to_string()))?;
        assert_all_close("GAE(1) returns", &g.returns, &targets)?;
    }

    #[test]
    fn nstep_matches_the_explicit_sum(x in rollout(), n in 1usize..6) {
        let out = nstep_alloc(&x.nstep_input(), &NStepParams { n, gamma: x.gamma }).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mut targets = vec![0.0; x.t * x.b];
        out.targets_into(&x.next_values(), x.b, &mut targets).map_err(|e| TestCaseError::fail(e.to_string()))?;
        assert_all_close("targets", &targets, &return_explicit(&x, n))?;
        // Offsets: the window stops at n, at the rollout's end and at the episode's end.
        for (i, &k) in out.bootstrap_offsets.iter().enumerate() {
            let (s, j) = (i / x.b, i % x.b);
            prop_assert!(k >= 1 && k <= n && s + k <= x.t, "offset {} at ({}, {})", k, s, j);
            for m in 0..k - 1 {
                prop_assert!(!x.done((s + m) * x.b + j), "window of ({}, {}) crosses an episode end", s, j);
            }
            let last = (s + k - 1) * x.b + j;
            prop_assert!(k == n || s + k == x.t || x.done(last), "window of ({}, {}) stopped early", s, j);
            let want = if x.terminated[last] { 0.0 } else { x.gamma.powi(k as i32) };
            prop_assert!(common::close(out.bootstrap_discounts[i], want));
        }
    }

    #[test]
    fn vtrace_f32_importance_weights_are_accurate(log_rhos in vec(-80.0f32..80.0, 1..40)) {
        // With r = 1, γ = 0, V = 0 and no clipping, A_s = ρ_s: this checks the exponential
        // that `vtrace` dispatches to on this CPU (the FMA one where available), which is
        // not `fast_exp` itself.
        let n = log_rhos.len();
        let (ones, zeros) = (vec![1.0f32; n], vec![0.0f32; n]);
        let input = VTraceInput { log_rhos: &log_rhos, discounts: &zeros, rewards: &ones, values: &zeros, bootstrap_value: &[0.0], t: n, b: 1 };
        let p = VTraceParams { clip_rho_threshold: None, clip_pg_rho_threshold: None, clip_c_threshold: None, ..VTraceParams::default() };
        let out = vtrace_alloc(&input, &p).map_err(|e| TestCaseError::fail(e.to_string()))?;
        for (&lr, &a) in log_rhos.iter().zip(&out.pg_advantages) {
            let want = f64::from(lr).exp();
            prop_assert!((f64::from(a) - want).abs() <= FAST_EXP_REL_TOL * want, "rho = exp({}) = {:e}, want {:e}", lr, a, want);
        }
    }

    #[test]
    fn fast_exp_f32_is_within_a_few_ulp(x in -87.3f32..88.3) {
        let want = f64::from(x).exp();
        let got = f64::from(x.fast_exp());
        prop_assert!((got - want).abs() <= FAST_EXP_REL_TOL * want, "fast_exp({}) = {:e}, want {:e}", x, got, want);
    }
}

#[test]
fn fast_exp_f32_edges() {
    assert_eq!(0.0f32.fast_exp(), 1.0);
    assert_eq!(f32::NEG_INFINITY.fast_exp(), 0.0);
    assert_eq!((-100.0f32).fast_exp(), 0.0);
    // Above 88.3 the result saturates at e^88.3 (finite), below ln(MIN_POSITIVE) it is 0.
    let top = 88.3f32.fast_exp();
    assert!(top.is_finite() && top > 2e38);
    assert_eq!(f32::INFINITY.fast_exp(), top);
    assert_eq!(100.0f32.fast_exp(), top);
    assert!(f32::NAN.fast_exp().is_nan());
    assert!((-87.3f32).fast_exp() >= f32::MIN_POSITIVE);
}

fn is_shape(r: herd_core::Result<()>) -> bool {
    matches!(r, Err(HerdError::Shape { .. }))
}

fn is_invalid(r: herd_core::Result<()>) -> bool {
    matches!(r, Err(HerdError::InvalidParameter { .. }))
}

#[test]
fn vtrace_rejects_bad_shapes_and_parameters() {
    let (t, b) = (3, 2);
    let x = vec![0.5; t * b];
    let short = vec![0.5; t * b - 1];
    let boot = vec![0.0; b];
    let ok =
        VTraceInput { log_rhos: &x, discounts: &x, rewards: &x, values: &x, bootstrap_value: &boot, t, b };
    let p = VTraceParams::default();
    let mut out = VTraceOutput::zeros(t, b);
    assert!(vtrace(&ok, &p, &mut out).is_ok());
    for bad in [
        VTraceInput { log_rhos: &short, ..ok },
        VTraceInput { discounts: &short, ..ok },
        VTraceInput { rewards: &short, ..ok },
        VTraceInput { values: &short, ..ok },
        VTraceInput { bootstrap_value: &x, ..ok },
        VTraceInput { t: t + 1, ..ok },
        VTraceInput { b: usize::MAX, ..ok },
    ] {
        assert!(is_shape(vtrace(&bad, &p, &mut out)), "{bad:?}");
    }
    assert!(is_shape(vtrace(&ok, &p, &mut VTraceOutput::zeros(t, b + 1))));
    for bad in [
        VTraceParams { lambda: 1.5, ..p },
        VTraceParams { lambda: f64::NAN, ..p },
        VTraceParams { clip_rho_threshold: Some(0.0), ..p },
        VTraceParams { clip_pg_rho_threshold: Some(-1.0), ..p },
        VTraceParams { clip_c_threshold: Some(f64::NAN), ..p },
    ] {
        assert!(is_invalid(vtrace(&ok, &bad, &mut out)), "{bad:?}");
    }
    // An empty batch is not an error.
    let empty = VTraceInput {
        log_rhos: &[],
        discounts: &[],
        rewards: &[],
        values: &[],
        bootstrap_value: &boot,
        t: 0,
        b,
    };
    assert!(vtrace(&empty, &p, &mut VTraceOutput::zeros(0, b)).is_ok());
}

#[test]
fn gae_rejects_bad_shapes_and_parameters() {
    let (t, b) = (3, 2);
    let x = vec![0.5; t * b];
    let short = vec![0.5; t * b - 1];
    let flags = vec![false; t * b];
    let short_flags = vec![false; t * b + 1];
    let last = vec![0.0; b];
    let ok = GaeInput {
        rewards: &x,
        values: &x,
        terminated: &flags,
        truncated: &flags,
        terminal_values: &x,
        last_value: &last,
        t,
        b,
    };
    let p = GaeParams::default();
    let mut out = GaeOutput::zeros(t, b);
    assert!(gae(&ok, &p, &mut out).is_ok());
    for bad in [
        GaeInput { rewards: &short, ..ok },
        GaeInput { values: &short, ..ok },
        GaeInput { terminated: &short_flags, ..ok },
        GaeInput { truncated: &short_flags, ..ok },
        GaeInput { terminal_values: &short, ..ok },
        GaeInput { last_value: &x, ..ok },
        GaeInput { b: 3, ..ok },
    ] {
        assert!(is_shape(gae(&bad, &p, &mut out)), "{bad:?}");
    }
    assert!(is_shape(gae(&ok, &p, &mut GaeOutput::zeros(t + 1, b))));
    for bad in
        [GaeParams { gamma: 1.01, ..p }, GaeParams { lambda: -0.1, ..p }, GaeParams { gamma: f64::NAN, ..p }]
    {
        assert!(is_invalid(gae(&ok, &bad, &mut out)), "{bad:?}");
    }
}

#[test]
fn nstep_rejects_bad_shapes_and_parameters() {
    let (t, b) = (3, 2);
    let x = vec![0.5; t * b];
    let short = vec![0.5; t * b - 1];
    let flags = vec![false; t * b];
    let ok = NStepInput { rewards: &x, terminated: &flags, truncated: &flags, t, b };
    let p = NStepParams::default();
    let mut out = NStepOutput::zeros(t, b);
    assert!(nstep(&ok, &p, &mut out).is_ok());
    for bad in [
        NStepInput { rewards: &short, ..ok },
        NStepInput { terminated: &flags[1..], ..ok },
        NStepInput { truncated: &flags[1..], ..ok },
        NStepInput { t: 4, ..ok },
    ] {
        assert!(is_shape(nstep(&bad, &p, &mut out)), "{bad:?}");
    }
    assert!(is_shape(nstep(&ok, &p, &mut NStepOutput::zeros(t, b + 1))));
    for bad in [NStepParams { n: 0, ..p }, NStepParams { gamma: 2.0, ..p }] {
        assert!(is_invalid(nstep(&ok, &bad, &mut out)), "{bad:?}");
    }
    let mut targets = vec![0.0; t * b];
    assert!(is_shape(out.targets_into(&short, b, &mut targets)));
    assert!(is_shape(out.targets_into(&x, 4, &mut targets)));
    assert!(is_shape(out.targets_into(&x, b, &mut targets[1..])));
    // Offsets are a public field: one that points outside the rollout is an error.
    let mut bad = out.clone();
    bad.bootstrap_discounts.fill(0.5);
    bad.bootstrap_offsets[0] = 0;
    assert!(is_shape(bad.targets_into(&x, b, &mut targets)));
    bad.bootstrap_offsets[0] = t + 1;
    assert!(is_shape(bad.targets_into(&x, b, &mut targets)));
}

#[test]
fn ppo_loss_rejects_bad_shapes_and_parameters() {
    let dev = Device::Cpu;
    let t = |v: &[f64]| Tensor::from_slice(v, v.len(), &dev).expect("a tensor");
    let (a, short) = (t(&[0.1, -0.2, 0.3]), t(&[0.1, -0.2]));
    let a2d = Tensor::from_slice(&[0.1, -0.2, 0.3, 0.4], (2, 2), &dev).expect("a tensor");
    let a32 = a.to_dtype(DType::F32).expect("f32");
    let ok = PpoLossInput {
        new_logprob: &a,
        old_logprob: &a,
        advantages: &a,
        returns: &a,
        values: &a,
        old_values: &a,
        entropy: &a,
    };
    let p = PpoLossParams::default();
    assert!(ppo_loss(&ok, &p).is_ok());
    let shape = |r: herd_core::Result<_>| matches!(r, Err(HerdError::Shape { .. }));
    for bad in [
        PpoLossInput { old_logprob: &short, ..ok },
        PpoLossInput { entropy: &short, ..ok },
        PpoLossInput { values: &a2d, ..ok },
        PpoLossInput { returns: &a32, ..ok },
    ] {
        assert!(shape(ppo_loss(&bad, &p)), "{bad:?}");
    }
    let one = t(&[0.5]);
    let single = PpoLossInput {
        new_logprob: &one,
        old_logprob: &one,
        advantages: &one,
        returns: &one,
        values: &one,
        old_values: &one,
        entropy: &one,
    };
    assert!(shape(ppo_loss(&single, &p)), "N = 1 with normalisation");
    assert!(ppo_loss(&single, &PpoLossParams { normalize_advantages: false, ..p }).is_ok());
    let invalid = |r: herd_core::Result<_>| matches!(r, Err(HerdError::InvalidParameter { .. }));
    for bad in [
        PpoLossParams { clip_eps: 0.0, ..p },
        PpoLossParams { clip_eps: f64::NAN, ..p },
        PpoLossParams { vf_coef: -1.0, ..p },
        PpoLossParams { ent_coef: f64::INFINITY, ..p },
    ] {
        assert!(invalid(ppo_loss(&ok, &bad)), "{bad:?}");
    }
}
