//! GAE against `gae_cases.json`: Stable-Baselines3's
//! `RolloutBuffer.compute_returns_and_advantage` in float64, cross-checked by its generator
//! against a plain loop (bit-identical).
//!
//! Conventions of that file (reference README, section 2): time-major `[T][N]`; `dones[t]`
//! means the episode ended with transition t (terminated OR truncated); `truncated[t]` is a
//! time-limit end that did not also terminate (a subset of `dones`); `terminal_values[t]` is
//! V(final obs) where truncated; the advantages are computed from `rewards +
//! gamma·terminal_values·truncated`. herd's [`gae`] takes the raw rewards, `terminated` and
//! `truncated` flags and the terminal values and does that bootstrap itself, so the test maps
//! `terminated = dones ∧ ¬truncated`. Every case and element, within abs 1e-9 + rel 1e-9.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use herd_core::advantage::gae::{GaeInput, GaeOutput, GaeParams, gae, gae_alloc};
use serde_json::Value;

/// Tolerances for the float32 run against the float64 reference (SB3's own float32 path is
/// 2.3e-6 away; γ = 1 over 128 steps accumulates more).
const F32_ABS_TOL: f64 = 1e-4;
const F32_REL_TOL: f64 = 1e-4;

struct Case {
    name: String,
    t: usize,
    n: usize,
    gamma: f64,
    lambda: f64,
    rewards: Vec<f64>,
    values: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    terminal_values: Vec<f64>,
    last_value: Vec<f64>,
    advantages: Vec<f64>,
    returns: Vec<f64>,
}

impl Case {
    fn from_json(c: &Value) -> Case {
        let name = c["name"].as_str().expect("case without a name").to_string();
        let num = |k: &str| c[k].as_f64().unwrap_or_else(|| panic!("{name}: no {k}"));
        let grid = |k: &str| common::f64s_2d(&c[k]).0;
        let dones = common::bools_2d(&c["dones"]);
        let truncated = common::bools_2d(&c["truncated"]);
        assert_eq!(dones.len(), truncated.len(), "{name}: dones and truncated differ in length");
        let terminated = dones.iter().zip(&truncated).map(|(&d, &tr)| d && !tr).collect();
        Case {
            t: num("T") as usize,
            n: num("N") as usize,
            gamma: num("gamma"),
            lambda: num("lambda"),
            rewards: grid("rewards"),
            values: grid("values"),
            terminated,
            truncated,
            terminal_values: grid("terminal_values"),
            last_value: common::f64s(&c["last_value"]),
            advantages: grid("advantages"),
            returns: grid("returns"),
            name,
        }
    }

    fn input(&self) -> GaeInput<'_, f64> {
        GaeInput {
            rewards: &self.rewards,
            values: &self.values,
            terminated: &self.terminated,
            truncated: &self.truncated,
            terminal_values: &self.terminal_values,
            last_value: &self.last_value,
            t: self.t,
            b: self.n,
        }
    }

    fn params(&self) -> GaeParams {
        GaeParams { gamma: self.gamma, lambda: self.lambda }
    }
}

fn cases() -> Vec<Case> {
    let doc = common::load("gae_cases.json");
    let cases: Vec<Case> = common::cases(&doc).iter().map(Case::from_json).collect();
    assert!(!cases.is_empty(), "gae_cases.json has no cases");
    cases
}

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
fn advantages_and_returns_match_sb3() {
    let cases = cases();
    let mut failures = Vec::new();
    for c in &cases {
        let out = gae_alloc(&c.input(), &c.params()).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        compare(&mut failures, &c.name, "advantages", &out.advantages, &c.advantages, common::close);
        compare(&mut failures, &c.name, "returns", &out.returns, &c.returns, common::close);
    }
    common::report(&failures, cases.len());
}

#[test]
fn ignored_terminal_values_and_dirty_buffers_do_not_leak() {
    // Terminal values are read only where a step truncated; elsewhere NaN must change nothing.
    // The output buffers start as NaN to check that every element is written.
    let cases = cases();
    let mut failures = Vec::new();
    for c in &cases {
        let tv: Vec<f64> = c
            .terminal_values
            .iter()
            .zip(c.truncated.iter().zip(&c.terminated))
            .map(|(&v, (&tr, &te))| if tr && !te { v } else { f64::NAN })
            .collect();
        let input = GaeInput { terminal_values: &tv, ..c.input() };
        let mut out = GaeOutput { advantages: vec![f64::NAN; c.t * c.n], returns: vec![f64::NAN; c.t * c.n] };
        gae(&input, &c.params(), &mut out).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        compare(&mut failures, &c.name, "advantages", &out.advantages, &c.advantages, common::close);
        compare(&mut failures, &c.name, "returns", &out.returns, &c.returns, common::close);
    }
    common::report(&failures, cases.len());
}

#[test]
fn f32_matches_the_float64_reference_loosely() {
    let cases = cases();
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let widen = |x: &[f32]| x.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
    let close = |g: f64, w: f64| (g - w).abs() <= F32_ABS_TOL + F32_REL_TOL * w.abs();
    let mut failures = Vec::new();
    for c in &cases {
        let (r, v, tv, lv) =
            (f32s(&c.rewards), f32s(&c.values), f32s(&c.terminal_values), f32s(&c.last_value));
        let input = GaeInput {
            rewards: &r,
            values: &v,
            terminated: &c.terminated,
            truncated: &c.truncated,
            terminal_values: &tv,
            last_value: &lv,
            t: c.t,
            b: c.n,
        };
        let out = gae_alloc(&input, &c.params()).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        compare(&mut failures, &c.name, "advantages (f32)", &widen(&out.advantages), &c.advantages, close);
        compare(&mut failures, &c.name, "returns (f32)", &widen(&out.returns), &c.returns, close);
    }
    common::report(&failures, cases.len());
}
