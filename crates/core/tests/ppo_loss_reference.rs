//! The PPO loss against `ppo_loss_cases.json`: CleanRL 1.2.0 `ppo.py`'s loss lines in numpy
//! and torch float64 (agreement 1e-12), and its gradients against finite differences.
//!
//! Conventions of that file (reference README, section 3): one minibatch per case, 1-D arrays
//! of length N; `clip_eps` clips both the ratio and the value change; advantages are
//! normalised with torch's unbiased std; `clipfrac` uses a strict `>` on the raw ratio. Every
//! case, every field, within abs 1e-9 + rel 1e-9 in F64.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use candle_core::{DType, Device, Tensor, Var};
use herd_core::loss::ppo::{PpoLossInput, PpoLossParams, ppo_loss};
use serde_json::Value;

/// Finite-difference step and tolerance for the gradient check (float64, central
/// differences: truncation error O(h²), rounding error O(ε/h)).
const FD_STEP: f64 = 1e-6;
const FD_TOL: f64 = 1e-6;
/// Tolerance for the float32 run against the float64 reference.
const F32_TOL: f64 = 1e-4;

struct Case {
    name: String,
    params: PpoLossParams,
    /// new_logprob, old_logprob, advantages, returns, values, old_values, entropy.
    inputs: [Vec<f64>; 7],
    doc: Value,
}

impl Case {
    fn from_json(c: &Value) -> Case {
        let name = c["name"].as_str().expect("case without a name").to_string();
        let num = |k: &str| c[k].as_f64().unwrap_or_else(|| panic!("{name}: no {k}"));
        let flag = |k: &str| c[k].as_bool().unwrap_or_else(|| panic!("{name}: no {k}"));
        let params = PpoLossParams {
            clip_eps: num("clip_eps"),
            vf_coef: num("vf_coef"),
            ent_coef: num("ent_coef"),
            clip_vloss: flag("clip_vloss"),
            normalize_advantages: flag("normalize_advantages"),
        };
        let inputs =
            ["new_logprob", "old_logprob", "advantages", "returns", "values", "old_values", "entropy"]
                .map(|k| common::f64s(&c[k]));
        Case { name, params, inputs, doc: c.clone() }
    }

    fn tensors(&self, dtype: DType) -> [Tensor; 7] {
        self.inputs.clone().map(|v| {
            let n = v.len();
            Tensor::from_vec(v, n, &Device::Cpu)
                .and_then(|t| t.to_dtype(dtype))
                .unwrap_or_else(|e| panic!("{}: {e}", self.name))
        })
    }
}

fn input_of(t: &[Tensor; 7]) -> PpoLossInput<'_> {
    PpoLossInput {
        new_logprob: &t[0],
        old_logprob: &t[1],
        advantages: &t[2],
        returns: &t[3],
        values: &t[4],
        old_values: &t[5],
        entropy: &t[6],
    }
}

fn cases() -> Vec<Case> {
    let doc = common::load("ppo_loss_cases.json");
    let cases: Vec<Case> = common::cases(&doc).iter().map(Case::from_json).collect();
    assert!(!cases.is_empty(), "ppo_loss_cases.json has no cases");
    cases
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).and_then(|t| t.to_scalar::<f64>()).expect("a rank-0 tensor")
}

fn vec1(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).and_then(|t| t.to_vec1::<f64>()).expect("a 1-D tensor")
}

fn check_case(c: &Case, dtype: DType, close: impl Fn(f64, f64) -> bool, failures: &mut Vec<String>) {
    let t = c.tensors(dtype);
    let out = ppo_loss(&input_of(&t), &c.params).unwrap_or_else(|e| panic!("{}: {e}", c.name));
    let scalars = [
        ("policy_loss", scalar(&out.policy_loss)),
        ("value_loss", scalar(&out.value_loss)),
        ("entropy_loss", scalar(&out.entropy_loss)),
        ("approx_kl", out.approx_kl),
        ("old_approx_kl", out.old_approx_kl),
        ("clipfrac", out.clipfrac),
        ("loss", scalar(&out.loss)),
    ];
    for (field, got) in scalars {
        let want = c.doc[field].as_f64().unwrap_or_else(|| panic!("{}: no {field}", c.name));
        if !close(got, want) {
            failures.push(format!("{} ({dtype:?}): {field} = {got:e}, want {want:e}", c.name));
        }
    }
    for (field, got) in [("ratio", vec1(&out.ratio)), ("advantages_used", vec1(&out.advantages_used))] {
        let want = common::f64s(&c.doc[field]);
        if got.len() != want.len() {
            failures.push(format!(
                "{} ({dtype:?}): {field} has {} elements, want {}",
                c.name,
                got.len(),
                want.len()
            ));
            continue;
        }
        for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
            if !close(g, w) {
                failures.push(format!("{} ({dtype:?}): {field}[{i}] = {g:e}, want {w:e}", c.name));
            }
        }
    }
}

#[test]
fn every_field_matches_cleanrl_in_f64() {
    let cases = cases();
    let mut failures = Vec::new();
    for c in &cases {
        check_case(c, DType::F64, common::close, &mut failures);
    }
    common::report(&failures, cases.len());
}

#[test]
fn f32_matches_the_float64_reference_loosely() {
    let cases = cases();
    let close = |g: f64, w: f64| (g - w).abs() <= F32_TOL + F32_TOL * w.abs();
    let mut failures = Vec::new();
    for c in &cases {
        check_case(c, DType::F32, close, &mut failures);
    }
    common::report(&failures, cases.len());
}

/// The loss as a plain function of (new_logprob, values, entropy), for finite differences.
fn loss_at(c: &Case, which: usize, i: usize, delta: f64) -> f64 {
    let mut inputs = c.inputs.clone();
    inputs[which][i] += delta;
    let perturbed = Case { name: c.name.clone(), params: c.params, inputs, doc: Value::Null };
    let t = perturbed.tensors(DType::F64);
    let out = ppo_loss(&input_of(&t), &c.params).unwrap_or_else(|e| panic!("{}: {e}", c.name));
    scalar(&out.loss)
}

#[test]
fn gradients_match_finite_differences() {
    // Gradients reach new_logprob, values and entropy when they are Vars; the loss is
    // piecewise smooth, so an element whose one-sided differences disagree sits on a kink
    // (a clip boundary) and is skipped.
    let cases = cases();
    let mut failures = Vec::new();
    let (mut checked, mut skipped) = (0usize, 0usize);
    for c in &cases {
        let t = c.tensors(DType::F64);
        let vars = [0usize, 4, 6].map(|k| Var::from_tensor(&t[k]).expect("a Var"));
        let input = PpoLossInput {
            new_logprob: vars[0].as_tensor(),
            values: vars[1].as_tensor(),
            entropy: vars[2].as_tensor(),
            ..input_of(&t)
        };
        let out = ppo_loss(&input, &c.params).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        let grads = out.loss.backward().expect("backward");
        for (var, (which, field)) in vars.iter().zip([(0, "new_logprob"), (4, "values"), (6, "entropy")]) {
            let g =
                grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{}: no gradient for {field}", c.name));
            let g = vec1(g);
            for (i, &gi) in g.iter().enumerate() {
                let f0 = loss_at(c, which, i, 0.0);
                let (fp, fm) = (loss_at(c, which, i, FD_STEP), loss_at(c, which, i, -FD_STEP));
                let (right, left) = ((fp - f0) / FD_STEP, (f0 - fm) / FD_STEP);
                if (right - left).abs() > 1e-3 * (1.0 + right.abs()) {
                    skipped += 1;
                    continue;
                }
                let fd = (fp - fm) / (2.0 * FD_STEP);
                checked += 1;
                if (gi - fd).abs() > FD_TOL * (1.0 + fd.abs()) {
                    failures.push(format!(
                        "{}: d loss / d {field}[{i}] = {gi:e}, finite difference {fd:e}",
                        c.name
                    ));
                }
            }
        }
    }
    common::report(&failures, cases.len());
    assert!(checked > 0, "no gradient element was checked");
    assert!(skipped * 100 <= checked, "{skipped} elements on kinks out of {checked}: the check is too weak");
}

#[test]
fn f32_backward_gives_gradients() {
    let cases = cases();
    let c = cases.last().expect("a case");
    let t = c.tensors(DType::F32);
    let vars = [0usize, 4, 6].map(|k| Var::from_tensor(&t[k]).expect("a Var"));
    let input = PpoLossInput {
        new_logprob: vars[0].as_tensor(),
        values: vars[1].as_tensor(),
        entropy: vars[2].as_tensor(),
        ..input_of(&t)
    };
    let out = ppo_loss(&input, &c.params).expect("ppo_loss");
    let grads = out.loss.backward().expect("backward");
    for v in &vars {
        let g = grads.get(v.as_tensor()).expect("a gradient");
        assert_eq!(g.dtype(), DType::F32);
        assert_eq!(g.dims(), v.as_tensor().dims());
    }
    // d loss / d entropy_i = −ent_coef / N exactly.
    let n = t[6].dims()[0] as f64;
    let ge = vec1(grads.get(vars[2].as_tensor()).expect("entropy gradient"));
    for g in ge {
        assert!((g + c.params.ent_coef / n).abs() <= 1e-7, "{}: entropy gradient {g}", c.name);
    }
}

#[test]
fn rollout_time_inputs_get_no_gradient() {
    // old_logprob, advantages, returns and old_values are constants of the rollout, even
    // when the caller hands in tensors that are still attached to a graph.
    let cases = cases();
    let c = &cases[0];
    let t = c.tensors(DType::F64);
    let vars = t.clone().map(|x| Var::from_tensor(&x).expect("a Var"));
    let input = PpoLossInput {
        new_logprob: vars[0].as_tensor(),
        old_logprob: vars[1].as_tensor(),
        advantages: vars[2].as_tensor(),
        returns: vars[3].as_tensor(),
        values: vars[4].as_tensor(),
        old_values: vars[5].as_tensor(),
        entropy: vars[6].as_tensor(),
    };
    let grads = ppo_loss(&input, &c.params).expect("ppo_loss").loss.backward().expect("backward");
    for k in [1, 2, 3, 5] {
        assert!(grads.get(vars[k].as_tensor()).is_none(), "{}: input {k} received a gradient", c.name);
    }
    for k in [0, 4, 6] {
        assert!(grads.get(vars[k].as_tensor()).is_some(), "{}: input {k} has no gradient", c.name);
    }
}
