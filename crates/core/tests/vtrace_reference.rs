//! V-trace against `vtrace_cases.json`: rlax's `vtrace_td_error_and_advantage` in float64,
//! cross-checked by its generator against a numpy recursion and the paper's explicit sum.
//!
//! Conventions of that file (reference README, section 1): time-major `[T][B]`;
//! `discounts[s][b] = gamma·(1 − dones[s][b])` multiplies V(x_{s+1}); `bootstrap_value[b]` is
//! V(x_T); a `null` clip threshold means no clipping; `pg_advantages` is rlax's convention
//! (λ also mixes the pg bootstrap) and `pg_advantages_paper` the paper's (λ only in c_s). Every
//! case is checked, every element, within abs 1e-9 + rel 1e-9.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use herd_core::advantage::vtrace::{
    PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace, vtrace_alloc,
};
use serde_json::Value;

/// Tolerances for the float32 run against the float64 reference: f32 rounding over up to 50
/// steps with unclipped weights up to e^6, and the polynomial `fast_exp`.
const F32_ABS_TOL: f64 = 1e-3;
const F32_REL_TOL: f64 = 1e-4;

struct Case {
    name: String,
    t: usize,
    b: usize,
    log_rhos: Vec<f64>,
    discounts: Vec<f64>,
    rewards: Vec<f64>,
    values: Vec<f64>,
    bootstrap_value: Vec<f64>,
    clip_rho: Option<f64>,
    clip_pg_rho: Option<f64>,
    clip_c: Option<f64>,
    lambda: f64,
    vs: Vec<f64>,
    pg_rlax: Vec<f64>,
    pg_paper: Vec<f64>,
}

impl Case {
    fn from_json(c: &Value) -> Case {
        let name = c["name"].as_str().expect("case without a name").to_string();
        let dim = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("{name}: no {k}")) as usize;
        let grid = |k: &str| common::f64s_2d(&c[k]).0;
        Case {
            t: dim("T"),
            b: dim("B"),
            log_rhos: grid("log_rhos"),
            discounts: grid("discounts"),
            rewards: grid("rewards"),
            values: grid("values"),
            bootstrap_value: common::f64s(&c["bootstrap_value"]),
            // `null` (no clipping) parses as None.
            clip_rho: c["clip_rho_threshold"].as_f64(),
            clip_pg_rho: c["clip_pg_rho_threshold"].as_f64(),
            clip_c: c["clip_c_threshold"].as_f64(),
            lambda: c["lambda"].as_f64().unwrap_or_else(|| panic!("{name}: no lambda")),
            vs: grid("vs"),
            pg_rlax: grid("pg_advantages"),
            pg_paper: grid("pg_advantages_paper"),
            name,
        }
    }

    fn params(&self, pg_advantage: PgAdvantage) -> VTraceParams {
        VTraceParams {
            clip_rho_threshold: self.clip_rho,
            clip_pg_rho_threshold: self.clip_pg_rho,
            clip_c_threshold: self.clip_c,
            lambda: self.lambda,
            pg_advantage,
        }
    }

    fn input(&self) -> VTraceInput<'_, f64> {
        VTraceInput {
            log_rhos: &self.log_rhos,
            discounts: &self.discounts,
            rewards: &self.rewards,
            values: &self.values,
            bootstrap_value: &self.bootstrap_value,
            t: self.t,
            b: self.b,
        }
    }
}

fn cases() -> Vec<Case> {
    let doc = common::load("vtrace_cases.json");
    let cases: Vec<Case> = common::cases(&doc).iter().map(Case::from_json).collect();
    assert!(!cases.is_empty(), "vtrace_cases.json has no cases");
    cases
}

/// Appends one line per mismatching element to `failures`.
fn compare(
    failures: &mut Vec<String>,
    case: &str,
    field: &str,
    got: &[f64],
    want: &[f64],
    close: impl Fn(f64, f64) -> bool,
) {
    if got.len() != want.len() {
        failures.push(format!("{case}: {field} has {} elements, want {}", got.len(), want.len()));
        return;
    }
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if !close(g, w) {
            failures.push(format!("{case}: {field}[{i}] = {g:e}, want {w:e} (diff {:e})", g - w));
        }
    }
}

#[test]
fn vs_and_rlax_pg_advantages_match_rlax() {
    let cases = cases();
    let mut failures = Vec::new();
    for c in &cases {
        let out = vtrace_alloc(&c.input(), &c.params(PgAdvantage::Rlax))
            .unwrap_or_else(|e| panic!("{}: {e}", c.name));
        compare(&mut failures, &c.name, "vs", &out.vs, &c.vs, common::close);
        compare(&mut failures, &c.name, "pg_advantages", &out.pg_advantages, &c.pg_rlax, common::close);
    }
    common::report(&failures, cases.len());
}

#[test]
fn vs_and_paper_pg_advantages_match_the_paper_convention() {
    let cases = cases();
    let mut failures = Vec::new();
    for c in &cases {
        let out = vtrace_alloc(&c.input(), &c.params(PgAdvantage::Paper))
            .unwrap_or_else(|e| panic!("{}: {e}", c.name));
        compare(&mut failures, &c.name, "vs", &out.vs, &c.vs, common::close);
        compare(
            &mut failures,
            &c.name,
            "pg_advantages_paper",
            &out.pg_advantages,
            &c.pg_paper,
            common::close,
        );
    }
    common::report(&failures, cases.len());
}

#[test]
fn reused_buffers_give_the_same_results() {
    // `vtrace` must overwrite every element: run each case into a buffer dirtied by NaN.
    let cases = cases();
    let mut failures = Vec::new();
    for c in &cases {
        let mut out =
            VTraceOutput { vs: vec![f64::NAN; c.t * c.b], pg_advantages: vec![f64::NAN; c.t * c.b] };
        vtrace(&c.input(), &c.params(PgAdvantage::Rlax), &mut out)
            .unwrap_or_else(|e| panic!("{}: {e}", c.name));
        compare(&mut failures, &c.name, "vs", &out.vs, &c.vs, common::close);
        compare(&mut failures, &c.name, "pg_advantages", &out.pg_advantages, &c.pg_rlax, common::close);
    }
    common::report(&failures, cases.len());
}

#[test]
fn f32_matches_the_float64_reference_loosely() {
    let cases = cases();
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let close = |g: f64, w: f64| (g - w).abs() <= F32_ABS_TOL + F32_REL_TOL * w.abs();
    let mut failures = Vec::new();
    for c in &cases {
        let (lr, d, r, v, bv) = (
            f32s(&c.log_rhos),
            f32s(&c.discounts),
            f32s(&c.rewards),
            f32s(&c.values),
            f32s(&c.bootstrap_value),
        );
        let input = VTraceInput {
            log_rhos: &lr,
            discounts: &d,
            rewards: &r,
            values: &v,
            bootstrap_value: &bv,
            t: c.t,
            b: c.b,
        };
        let out =
            vtrace_alloc(&input, &c.params(PgAdvantage::Rlax)).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        let widen = |x: &[f32]| x.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
        compare(&mut failures, &c.name, "vs (f32)", &widen(&out.vs), &c.vs, close);
        compare(&mut failures, &c.name, "pg_advantages (f32)", &widen(&out.pg_advantages), &c.pg_rlax, close);
    }
    common::report(&failures, cases.len());
}
