//! Candle policies: distributions against closed forms, file round trips and mismatch errors;
//! the LSTM core against PyTorch's `LSTMCell` (`reference/lstm_cases.json`, values and autograd
//! gradients) and a recurrent actor-critic's gradients against finite differences.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use candle_core::{DType, Device, Tensor, Var};
use herd_core::Space;
use herd_core::normalizer::RunningMeanStd;
use herd_core::policy::{
    ActBatch, Activation, ActorCritic, CoreState, LstmCell, PolicySpec, QNetSpec, QNetwork, RecurrentKind,
    RecurrentSpec,
};
use rand::SeedableRng;

const TOL: f64 = 1e-5;

fn discrete_spec() -> PolicySpec {
    PolicySpec::new(4, Space::Discrete { n: 2 })
}

fn continuous_spec() -> PolicySpec {
    PolicySpec::new(3, Space::uniform_box(-2.0, 2.0, 1))
}

fn obs_batch(b: usize, d: usize) -> Vec<f32> {
    (0..b * d).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect()
}

#[test]
fn categorical_log_probs_sum_to_one_and_entropy_matches() {
    let p =
        ActorCritic::new(PolicySpec { hidden: vec![16], ..PolicySpec::new(4, Space::Discrete { n: 3 }) }, 1)
            .unwrap();
    let obs = Tensor::from_vec(obs_batch(5, 4), (5, 4), &Device::Cpu).unwrap();
    let out = p.forward(&obs).unwrap();
    assert_eq!(out.head.dims(), &[5, 3]);
    assert_eq!(out.value.dims(), &[5]);
    let mut probs = [0.0f64; 5];
    let mut ent = [0.0f64; 5];
    for a in 0..3u32 {
        let acts = Tensor::from_vec(vec![a; 5], 5, &Device::Cpu).unwrap();
        let lp =
            p.log_prob(&out.head, &acts).unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap();
        for i in 0..5 {
            probs[i] += lp[i].exp();
            ent[i] -= lp[i].exp() * lp[i];
        }
    }
    let got_ent = p.entropy(&out.head).unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap();
    for i in 0..5 {
        assert!((probs[i] - 1.0).abs() < TOL, "probabilities sum to {}", probs[i]);
        assert!((got_ent[i] - ent[i]).abs() < TOL);
        // Entropy of a 3-way categorical is at most ln 3 (and near it at init: output gain 0.01).
        assert!(got_ent[i] <= 3f64.ln() + 1e-6 && got_ent[i] > 3f64.ln() - 0.01);
    }
}

#[test]
fn gaussian_log_prob_and_entropy_match_closed_form() {
    let spec = PolicySpec { init_log_std: -0.5, ..PolicySpec::new(3, Space::uniform_box(-1.0, 1.0, 2)) };
    let p = ActorCritic::new(spec, 2).unwrap();
    let obs = Tensor::from_vec(obs_batch(4, 3), (4, 3), &Device::Cpu).unwrap();
    let out = p.forward(&obs).unwrap();
    let mean = out.head.to_vec2::<f32>().unwrap();
    let actions: Vec<f32> = (0..8).map(|i| i as f32 * 0.3 - 1.0).collect();
    let at = Tensor::from_vec(actions.clone(), (4, 2), &Device::Cpu).unwrap();
    let lp = p.log_prob(&out.head, &at).unwrap().to_vec1::<f32>().unwrap();
    let std = (-0.5f64).exp();
    for i in 0..4 {
        let want: f64 = (0..2)
            .map(|j| {
                let z = (actions[i * 2 + j] as f64 - mean[i][j] as f64) / std;
                -0.5 * z * z - std.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
            })
            .sum();
        assert!((lp[i] as f64 - want).abs() < TOL, "{} vs {want}", lp[i]);
    }
    let ent = p.entropy(&out.head).unwrap().to_vec1::<f32>().unwrap();
    let want = 2.0 * (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + std.ln());
    assert!(ent.iter().all(|&e| (e as f64 - want).abs() < TOL));
}

#[test]
fn act_records_log_probs_that_the_tensor_path_agrees_with() {
    for spec in [discrete_spec(), continuous_spec()] {
        let p = ActorCritic::new(spec.clone(), 3).unwrap();
        let b = 64;
        let obs = obs_batch(b, spec.obs_dim);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
        let mut out = ActBatch::default();
        p.act(&obs, &mut rng, false, &mut out).unwrap();
        assert_eq!(out.log_probs.len(), b);
        assert_eq!(out.head.len(), b * spec.head_dim());
        let head =
            p.forward(&Tensor::from_vec(obs.clone(), (b, spec.obs_dim), &Device::Cpu).unwrap()).unwrap().head;
        let actions = if spec.action_space.is_continuous() {
            Tensor::from_vec(out.continuous.clone(), (b, 1), &Device::Cpu).unwrap()
        } else {
            assert!(out.discrete.iter().all(|&a| a == 0 || a == 1));
            Tensor::from_vec(out.discrete.clone(), b, &Device::Cpu).unwrap()
        };
        let lp = p.log_prob(&head, &actions).unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in lp.iter().zip(&out.log_probs) {
            assert!((a - b).abs() < 1e-4, "tensor log-prob {a} vs sampled {b}");
        }
    }
}

#[test]
fn sampling_frequencies_follow_the_policy() {
    // A Discrete(2) policy at init is near uniform: frequencies of action 1 near its probability.
    let p = ActorCritic::new(discrete_spec(), 4).unwrap();
    let obs = [0.1f32, -0.2, 0.05, 0.3].repeat(4000);
    let mut rng = rand::rngs::SmallRng::seed_from_u64(9);
    let mut out = ActBatch::default();
    p.act(&obs, &mut rng, false, &mut out).unwrap();
    let freq = out.discrete.iter().filter(|&&a| a == 1).count() as f64 / 4000.0;
    let p1 = (out.head[1] - out.head[0]).exp() as f64;
    let p1 = p1 / (1.0 + p1);
    assert!((freq - p1).abs() < 0.03, "frequency {freq} vs probability {p1}");
    // Deterministic acting takes the arg-max.
    p.act(&obs[..4], &mut rng, true, &mut out).unwrap();
    assert_eq!(out.discrete[0], if out.head[1] > out.head[0] { 1 } else { 0 });
}

#[test]
fn save_and_load_round_trip_with_normalisers() {
    let dir = std::env::temp_dir().join(format!("herd-policy-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (i, spec) in
        [discrete_spec(), continuous_spec(), PolicySpec { shared_torso: true, ..discrete_spec() }]
            .into_iter()
            .enumerate()
    {
        let mut p = ActorCritic::new(spec.clone(), 10 + i as u64).unwrap();
        let mut norm = RunningMeanStd::new(spec.obs_dim, 10.0);
        norm.update(&obs_batch(8, spec.obs_dim)).unwrap();
        p.obs_norm = Some(norm);
        let path = dir.join(format!("p{i}.safetensors"));
        p.save(&path).unwrap();
        let q = ActorCritic::load(&path).unwrap();
        assert_eq!(q.spec(), p.spec());
        assert_eq!(q.obs_norm, p.obs_norm);
        for ((n1, v1), (n2, v2)) in p.params().iter().zip(q.params().iter()) {
            assert_eq!(n1, n2);
            assert_eq!(
                v1.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                v2.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            );
        }
        // Saving again gives the same bytes.
        assert_eq!(p.to_bytes().unwrap(), q.to_bytes().unwrap());
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn loading_a_mismatched_file_is_a_clear_error() {
    let p = ActorCritic::new(discrete_spec(), 1).unwrap();
    let bytes = p.to_bytes().unwrap();
    // Different architecture.
    let mut other = ActorCritic::new(PolicySpec { hidden: vec![32, 32], ..discrete_spec() }, 1).unwrap();
    let err = other.load_weights(&bytes, "weights.safetensors").unwrap_err().to_string();
    assert!(err.contains("weights.safetensors") && err.contains("does not match"), "{err}");
    // A Q-network file is not a policy.
    let q = QNetwork::new(
        QNetSpec {
            obs_dim: 4,
            n_actions: 2,
            hidden: vec![8],
            activation: Activation::Relu,
            dueling: true,
            conv: None,
        },
        0,
    )
    .unwrap();
    let err = ActorCritic::from_bytes(&q.to_bytes().unwrap(), "q.safetensors").unwrap_err().to_string();
    assert!(err.contains("herd-qnet") && err.contains("herd-policy"), "{err}");
    // Garbage.
    let err = ActorCritic::from_bytes(b"not a file", "junk").unwrap_err().to_string();
    assert!(err.contains("junk") && err.contains("safetensors"), "{err}");
    // A plain safetensors file without herd's metadata.
    let t = Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap();
    let plain = safetensors::serialize([("x", &t)], None).unwrap();
    let err = ActorCritic::from_bytes(&plain, "plain").unwrap_err().to_string();
    assert!(err.contains("no herd metadata"), "{err}");
    // Missing path.
    let err = ActorCritic::load(std::path::Path::new("/nonexistent/p.safetensors")).unwrap_err().to_string();
    assert!(err.contains("/nonexistent/p.safetensors"), "{err}");
}

#[test]
fn dueling_q_values_decompose_and_round_trip() {
    let spec = QNetSpec {
        obs_dim: 4,
        n_actions: 3,
        hidden: vec![16, 16],
        activation: Activation::Relu,
        dueling: true,
        conv: None,
    };
    let q = QNetwork::new(spec, 5).unwrap();
    let obs = Tensor::from_vec(obs_batch(6, 4), (6, 4), &Device::Cpu).unwrap();
    let qv = q.forward(&obs).unwrap();
    assert_eq!(qv.dims(), &[6, 3]);
    let back = QNetwork::from_bytes(&q.to_bytes().unwrap(), "q").unwrap();
    assert_eq!(qv.to_vec2::<f32>().unwrap(), back.forward(&obs).unwrap().to_vec2::<f32>().unwrap());
    // Greedy actions are the arg-max of the Q-values; ε = 1 gives uniform choices.
    let mut rng = rand::rngs::SmallRng::seed_from_u64(1);
    let mut acts = Vec::new();
    q.act(&obs_batch(6, 4), 0.0, &mut rng, &mut acts).unwrap();
    for (row, a) in qv.to_vec2::<f32>().unwrap().iter().zip(&acts) {
        let best = row.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        assert_eq!(*a as usize, best);
    }
    let obs = obs_batch(3000, 4);
    q.act(&obs, 1.0, &mut rng, &mut acts).unwrap();
    for k in 0..3 {
        let f = acts.iter().filter(|&&a| a == k).count() as f64 / 3000.0;
        assert!((f - 1.0 / 3.0).abs() < 0.04);
    }
}

#[test]
fn invalid_specs_are_errors() {
    assert!(ActorCritic::new(PolicySpec { obs_dim: 0, ..discrete_spec() }, 0).is_err());
    assert!(ActorCritic::new(PolicySpec { hidden: vec![64, 0], ..discrete_spec() }, 0).is_err());
    assert!(ActorCritic::new(PolicySpec::new(4, Space::Discrete { n: 0 }), 0).is_err());
    let p = ActorCritic::new(discrete_spec(), 0).unwrap();
    let mut out = ActBatch::default();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
    assert!(p.act(&[0.0; 5], &mut rng, false, &mut out).is_err());
}

fn var(v: &serde_json::Value, shape: &[usize]) -> Var {
    let (data, _) = if v.as_array().is_some_and(|a| a.first().is_some_and(|r| r.is_array())) {
        common::f64s_2d(v)
    } else {
        (common::f64s(v), 1)
    };
    let data: Vec<f32> = data.iter().map(|&x| x as f32).collect();
    Var::from_vec(data, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f64::from).collect()
}

/// Every case of the PyTorch file: h and c after every step, and the gradients of
/// Σ g_h·h + Σ g_c·c with respect to the four weights, the inputs and the initial state.
#[test]
fn lstm_matches_pytorch_lstm_cell_values_and_gradients() {
    let doc = common::load("lstm_cases.json");
    let cases = common::cases(&doc);
    assert!(!cases.is_empty());
    let mut failures = Vec::new();
    let (mut worst_value, mut worst_grad) = (0.0f64, 0.0f64);
    for (ci, c) in cases.iter().enumerate() {
        let n = |k: &str| c[k].as_u64().unwrap() as usize;
        let (input, hd, b, steps) = (n("input"), n("hidden"), n("batch"), n("steps"));
        let w_ih = var(&c["weight_ih"], &[4 * hd, input]);
        let w_hh = var(&c["weight_hh"], &[4 * hd, hd]);
        let b_ih = var(&c["bias_ih"], &[4 * hd]);
        let b_hh = var(&c["bias_hh"], &[4 * hd]);
        let x = var(&c["x"], &[steps * b, input]);
        let h0 = var(&c["h0"], &[b, hd]);
        let c0 = var(&c["c0"], &[b, hd]);
        let starts = common::bools(&c["starts"]);
        let cell = LstmCell::from_tensors(
            w_ih.as_tensor().clone(),
            w_hh.as_tensor().clone(),
            b_ih.as_tensor().clone(),
            b_hh.as_tensor().clone(),
        )
        .unwrap();
        let (h, cs) = cell.unroll(x.as_tensor(), h0.as_tensor(), c0.as_tensor(), &starts).unwrap();
        let g_h = var(&c["g_h"], &[steps * b, hd]);
        let g_c = var(&c["g_c"], &[steps * b, hd]);
        let loss = ((&h * g_h.as_tensor()).unwrap().sum_all().unwrap()
            + (&cs * g_c.as_tensor()).unwrap().sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let mut check = |what: String, got: Vec<f64>, want: Vec<f64>, abs: f64, rel: f64, worst: &mut f64| {
            if got.len() != want.len() {
                failures.push(format!("case {ci} {what}: {} values, want {}", got.len(), want.len()));
                return;
            }
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                *worst = worst.max((g - w).abs() / (1.0 + w.abs()));
                if (g - w).abs() > abs + rel * w.abs() {
                    failures.push(format!("case {ci} {what}[{i}]: {g} vs PyTorch {w}"));
                    return;
                }
            }
        };
        check("h".into(), values(&h), common::f64s_2d(&c["h"]).0, 2e-5, 1e-4, &mut worst_value);
        check("c".into(), values(&cs), common::f64s_2d(&c["c"]).0, 2e-5, 1e-4, &mut worst_value);
        for (name, v) in [
            ("weight_ih", &w_ih),
            ("weight_hh", &w_hh),
            ("bias_ih", &b_ih),
            ("bias_hh", &b_hh),
            ("x", &x),
            ("h0", &h0),
            ("c0", &c0),
        ] {
            let want = &c["grad"][name];
            let want = if want[0].is_array() { common::f64s_2d(want).0 } else { common::f64s(want) };
            let got = grads.get(v.as_tensor()).map(values).unwrap_or_default();
            check(format!("grad {name}"), got, want, 1e-4, 5e-4, &mut worst_grad);
        }
    }
    eprintln!(
        "{} LSTM cases: worst |Δ|/(1+|want|) {worst_value:.2e} (h, c), {worst_grad:.2e} (gradients)",
        cases.len()
    );
    common::report(&failures, cases.len());
}

fn recurrent_spec(space: Space) -> PolicySpec {
    PolicySpec {
        hidden: vec![5],
        shared_torso: false,
        recurrent: Some(RecurrentSpec { kind: RecurrentKind::Lstm, hidden: 4 }),
        ..PolicySpec::new(3, space)
    }
}

/// Central differences of a scalar of the recurrent policy's whole unroll (heads and values,
/// through the torso, the state masking and every LSTM step) against Candle's backward pass,
/// for every parameter element.
#[test]
fn recurrent_actor_critic_gradients_match_finite_differences() {
    let p = ActorCritic::new(recurrent_spec(Space::Discrete { n: 2 }), 3).unwrap();
    let (steps, b, hd) = (5, 2, 4);
    let obs = Tensor::from_vec(obs_batch(steps * b, 3), (steps * b, 3), &Device::Cpu).unwrap();
    let mut initial = CoreState::zeros(b, hd);
    initial.h.iter_mut().enumerate().for_each(|(i, x)| *x = (i as f32 * 0.3).sin() * 0.5);
    initial.c.iter_mut().enumerate().for_each(|(i, x)| *x = (i as f32 * 0.7).cos());
    let starts = [false, false, false, true, false, false, true, true, false, false];
    let gh: Vec<f32> = (0..steps * b * 2).map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0).collect();
    let gv: Vec<f32> = (0..steps * b).map(|i| ((i * 13) % 7) as f32 / 3.0 - 1.0).collect();
    let gh = Tensor::from_vec(gh, (steps * b, 2), &Device::Cpu).unwrap();
    let gv = Tensor::from_vec(gv, steps * b, &Device::Cpu).unwrap();
    let loss = |p: &ActorCritic| {
        let out = p.forward_sequence(&obs, &initial, &starts).unwrap();
        ((out.head * &gh).unwrap().sum_all().unwrap() + (out.value * &gv).unwrap().sum_all().unwrap())
            .unwrap()
    };
    let grads = loss(&p).backward().unwrap();
    let eps = 1e-2f32;
    let (mut checked, mut failures) = (0, Vec::new());
    for (name, v) in p.params().iter() {
        let analytic = values(grads.get(v.as_tensor()).unwrap());
        let base = v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for i in 0..base.len() {
            let at = |d: f32| {
                let mut w = base.clone();
                w[i] += d;
                v.set(&Tensor::from_vec(w, v.as_tensor().shape(), &Device::Cpu).unwrap()).unwrap();
                loss(&p).to_scalar::<f32>().unwrap() as f64
            };
            let numeric = (at(eps) - at(-eps)) / (2.0 * eps as f64);
            v.set(&Tensor::from_vec(base.clone(), v.as_tensor().shape(), &Device::Cpu).unwrap()).unwrap();
            checked += 1;
            if (numeric - analytic[i]).abs() > 3e-3 + 2e-2 * analytic[i].abs() {
                failures
                    .push(format!("{name}[{i}]: backward {} vs finite difference {numeric}", analytic[i]));
            }
        }
    }
    assert!(checked > 200, "{checked} parameters checked");
    assert!(
        failures.is_empty(),
        "{} of {checked} gradients differ:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// Acting step by step carries the state exactly as the learner's unroll computes it, and
/// zeroing a row after its episode ends is the unroll's start flag.
#[test]
fn acting_step_by_step_is_the_learners_unroll() {
    for space in [Space::Discrete { n: 3 }, Space::uniform_box(-1.0, 1.0, 2)] {
        let p = ActorCritic::new(recurrent_spec(space), 9).unwrap();
        let (steps, b) = (6, 3);
        let raw = obs_batch(steps * b, 3);
        let mut act = ActBatch::default();
        let mut rng = herd_core::HerdRng::seed_from_u64(1);
        let mut starts = vec![false; steps * b];
        let mut heads = Vec::new();
        for s in 0..steps {
            p.act(&raw[s * b * 3..(s + 1) * b * 3], &mut rng, false, &mut act).unwrap();
            heads.extend_from_slice(&act.head);
            // Environment 1 ends its episode after step 2, environment 2 after step 4.
            let ended: Vec<bool> = (0..b).map(|j| (j == 1 && s == 2) || (j == 2 && s == 4)).collect();
            act.end_episodes(&ended, &vec![false; b]);
            if s + 1 < steps {
                for (j, &e) in ended.iter().enumerate() {
                    starts[(s + 1) * b + j] = e;
                }
            }
        }
        let obs = Tensor::from_vec(raw, (steps * b, 3), &Device::Cpu).unwrap();
        let out = p.forward_sequence(&obs, &CoreState::zeros(b, 4), &starts).unwrap();
        let close = |a: &[f32], b: &[f64]| a.iter().zip(b).all(|(&x, &y)| (x as f64 - y).abs() < 1e-6);
        assert!(close(&heads, &values(&out.head)), "heads differ");
        // Without the resets the later steps differ: the state is what carries the history.
        let out = p.forward_sequence(&obs, &CoreState::zeros(b, 4), &vec![false; steps * b]).unwrap();
        assert!(!close(&heads, &values(&out.head)));
        // A recurrent policy refuses the feed-forward entry points.
        assert!(p.forward(&obs).is_err() && p.value(&obs).is_err());
    }
}

#[test]
fn recurrent_policy_files_round_trip_and_refuse_another_core() {
    let p = ActorCritic::new(recurrent_spec(Space::Discrete { n: 2 }), 4).unwrap();
    let bytes = p.to_bytes().unwrap();
    let back = ActorCritic::from_bytes(&bytes, "mem").unwrap();
    assert_eq!(back.spec(), p.spec());
    assert_eq!(back.to_bytes().unwrap(), bytes);
    let mut wider = ActorCritic::new(
        PolicySpec {
            recurrent: Some(RecurrentSpec { kind: RecurrentKind::Lstm, hidden: 8 }),
            ..p.spec().clone()
        },
        4,
    )
    .unwrap();
    let e = wider.load_weights(&bytes, "mem").unwrap_err().to_string();
    assert!(e.contains("architecture"), "{e}");
    let mut ff = ActorCritic::new(PolicySpec { recurrent: None, ..p.spec().clone() }, 4).unwrap();
    assert!(ff.load_weights(&bytes, "mem").is_err());
    // A feed-forward policy's file does not mention the core at all (old files read as before).
    let header = String::from_utf8_lossy(&ff.to_bytes().unwrap()[..400]).to_string();
    assert!(!header.contains("recurrent"), "{header}");
}

fn f32_tensor(v: &serde_json::Value) -> Tensor {
    let (shape, data) = common::b64_tensor(v);
    Tensor::from_vec(data.into_iter().map(|x| x as f32).collect::<Vec<_>>(), shape, &Device::Cpu).unwrap()
}

/// Every case of `reference/conv_cases.json` (PyTorch float64, `reference/make_conv.py`): the
/// MinAtar, Nature and IMPALA ResNet torsos' outputs and the autograd gradients of
/// Σ g·output with respect to every weight and bias, with herd's parameter names.
#[test]
fn conv_torsos_match_pytorch_values_and_gradients() {
    use herd_core::policy::{ConvEncoder, ConvSpec, ParamStore};
    let doc = common::load("conv_cases.json");
    let cases = common::cases(&doc);
    assert!(!cases.is_empty());
    let mut kinds = std::collections::BTreeSet::new();
    let mut failures = Vec::new();
    let (mut worst_value, mut worst_grad) = (0.0f64, 0.0f64);
    for (ci, c) in cases.iter().enumerate() {
        let spec = ConvSpec {
            kind: serde_json::from_value(c["kind"].clone()).unwrap(),
            shape: c["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect(),
            layout: serde_json::from_value(c["layout"].clone()).unwrap(),
            scale: c["scale"].as_f64().unwrap() as f32,
        };
        kinds.insert(c["kind"].as_str().unwrap().to_string());
        let mut params = ParamStore::new();
        let enc =
            ConvEncoder::new(&mut params, "conv", &spec, &mut rand::rngs::StdRng::seed_from_u64(0)).unwrap();
        let names: Vec<&str> = params.iter().map(|(n, _)| n).collect();
        let file_names: Vec<&str> = c["params"].as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(names, file_names, "case {ci}: parameter names");
        for (name, v) in params.iter() {
            v.set(&f32_tensor(&c["params"][name])).unwrap();
        }
        let obs = f32_tensor(&c["obs"]);
        let out = enc.forward(&obs).unwrap();
        let g = f32_tensor(&c["grad_output"]);
        let grads = (&out * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let mut check = |what: &str, got: Vec<f64>, want: Vec<f64>, abs: f64, rel: f64, worst: &mut f64| {
            if got.len() != want.len() {
                failures.push(format!("case {ci} {what}: {} values, want {}", got.len(), want.len()));
                return;
            }
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                *worst = worst.max((g - w).abs() / (1.0 + w.abs()));
                if (g - w).abs() > abs + rel * w.abs() {
                    failures
                        .push(format!("case {ci} ({}) {what}[{i}]: {g} vs PyTorch {w}", spec.kind.name()));
                    return;
                }
            }
        };
        check("output", values(&out), common::b64_tensor(&c["output"]).1, 1e-4, 1e-4, &mut worst_value);
        for (name, v) in params.iter() {
            let got = grads.get(v.as_tensor()).map(values).unwrap_or_default();
            check(
                &format!("grad {name}"),
                got,
                common::b64_tensor(&c["grads"][name]).1,
                2e-4,
                5e-4,
                &mut worst_grad,
            );
        }
    }
    assert_eq!(
        kinds.into_iter().collect::<Vec<_>>(),
        ["impala_resnet", "minatar", "nature"],
        "the file must cover every torso"
    );
    eprintln!(
        "{} conv cases: worst |Δ|/(1+|want|) {worst_value:.2e} (outputs), {worst_grad:.2e} (gradients)",
        cases.len()
    );
    common::report(&failures, cases.len());
}

/// An actor-critic with a convolutional torso: Candle's backward pass through the heads, the
/// MLP and the convolutions against central differences, for every parameter element. ReLU
/// kinks within the difference step of a pre-activation make a few elements differ; at most
/// 1 % may.
#[test]
fn conv_actor_critic_gradients_match_finite_differences() {
    use herd_core::policy::{ConvKind, ConvSpec, ImageLayout};
    for (kind, shape, layout) in [
        (ConvKind::Minatar, vec![5, 4, 2], ImageLayout::Hwc),
        (ConvKind::ImpalaResnet, vec![1, 4, 3], ImageLayout::Chw),
    ] {
        let dim: usize = shape.iter().product();
        let spec = PolicySpec {
            hidden: vec![6],
            shared_torso: true,
            conv: Some(ConvSpec { kind, shape, layout, scale: 1.0 }),
            ..PolicySpec::new(dim, Space::Discrete { n: 3 })
        };
        let p = ActorCritic::new(spec, 11).unwrap();
        let b = 3;
        let obs = Tensor::from_vec(obs_batch(b, dim), (b, dim), &Device::Cpu).unwrap();
        let gh = Tensor::from_vec(
            (0..b * 3).map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0).collect(),
            (b, 3),
            &Device::Cpu,
        )
        .unwrap();
        let gv = Tensor::from_vec(vec![0.7f32, -1.1, 0.4], b, &Device::Cpu).unwrap();
        let loss = |p: &ActorCritic| {
            let out = p.forward(&obs).unwrap();
            ((out.head * &gh).unwrap().sum_all().unwrap() + (out.value * &gv).unwrap().sum_all().unwrap())
                .unwrap()
        };
        let grads = loss(&p).backward().unwrap();
        // A small step: the deep torso has many ReLU and max-pool kinks that a large one crosses.
        let eps = if kind == ConvKind::ImpalaResnet { 1e-3f32 } else { 1e-2 };
        let (mut checked, mut failures) = (0, Vec::new());
        for (name, v) in p.params().iter() {
            let analytic = values(grads.get(v.as_tensor()).unwrap());
            let base = v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            // Up to 48 components of each tensor, spread evenly over it (the IMPALA torso has
            // ~100 k parameters; two forward passes each would take minutes).
            let stride = base.len().div_ceil(48);
            for i in (0..base.len()).step_by(stride) {
                let at = |d: f32| {
                    let mut w = base.clone();
                    w[i] += d;
                    v.set(&Tensor::from_vec(w, v.as_tensor().shape(), &Device::Cpu).unwrap()).unwrap();
                    loss(&p).to_scalar::<f32>().unwrap() as f64
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps as f64);
                v.set(&Tensor::from_vec(base.clone(), v.as_tensor().shape(), &Device::Cpu).unwrap()).unwrap();
                checked += 1;
                if (numeric - analytic[i]).abs() > 3e-3 + 2e-2 * analytic[i].abs() {
                    failures.push(format!(
                        "{name}[{i}]: backward {} vs finite difference {numeric}",
                        analytic[i]
                    ));
                }
            }
        }
        assert!(checked > 100, "{kind:?}: {checked} parameters checked");
        assert!(
            failures.len() * 100 <= checked,
            "{kind:?}: {} of {checked} gradients differ:\n{}",
            failures.len(),
            failures.join("\n")
        );
        eprintln!("{kind:?}: {checked} gradients, {} within a kink's reach of differing", failures.len());
    }
}

/// A convolutional policy's file names its torso, reads back identically, and a file of an
/// MLP over the same observation is refused by name.
#[test]
fn conv_policy_files_round_trip_and_refuse_another_torso() {
    use herd_core::policy::{ConvKind, ConvSpec, ImageLayout};
    let conv =
        ConvSpec { kind: ConvKind::Minatar, shape: vec![10, 10, 4], layout: ImageLayout::Hwc, scale: 1.0 };
    let spec = PolicySpec {
        hidden: vec![128],
        activation: Activation::Relu,
        shared_torso: true,
        conv: Some(conv.clone()),
        ..PolicySpec::new(400, Space::Discrete { n: 3 })
    };
    let p = ActorCritic::new(spec.clone(), 2).unwrap();
    let bytes = p.to_bytes().unwrap();
    let back = ActorCritic::from_bytes(&bytes, "p").unwrap();
    assert_eq!(back.to_bytes().unwrap(), bytes);
    let obs = obs_batch(2, 400);
    let (mut a, mut b) = (ActBatch::default(), ActBatch::default());
    p.act(&obs, &mut rand::rngs::StdRng::seed_from_u64(1), false, &mut a).unwrap();
    back.act(&obs, &mut rand::rngs::StdRng::seed_from_u64(1), false, &mut b).unwrap();
    assert_eq!((a.head, a.log_probs), (b.head, b.log_probs));
    let mut mlp = ActorCritic::new(PolicySpec { conv: None, ..spec.clone() }, 2).unwrap();
    let err = mlp.load_weights(&bytes, "cnn.safetensors").unwrap_err().to_string();
    assert!(err.contains("cnn.safetensors") && err.contains("Minatar"), "{err}");
    let mut nature = ActorCritic::new(
        PolicySpec { conv: Some(ConvSpec { kind: ConvKind::ImpalaResnet, ..conv }), ..spec },
        2,
    )
    .unwrap();
    assert!(nature.load_weights(&bytes, "cnn").is_err());
    // A Q-network with the MinAtar torso round-trips too.
    let q = QNetwork::new(
        QNetSpec {
            obs_dim: 400,
            n_actions: 6,
            hidden: vec![128],
            activation: Activation::Relu,
            dueling: false,
            conv: Some(ConvSpec {
                kind: ConvKind::Minatar,
                shape: vec![10, 10, 4],
                layout: ImageLayout::Hwc,
                scale: 1.0,
            }),
        },
        3,
    )
    .unwrap();
    let qb = q.to_bytes().unwrap();
    assert_eq!(QNetwork::from_bytes(&qb, "q").unwrap().to_bytes().unwrap(), qb);
    assert!(q.params().iter().any(|(n, _)| n == "conv.0.weight"));
    // Geometry the torso cannot take is refused when the network is built.
    let tiny =
        ConvSpec { kind: ConvKind::Nature, shape: vec![10, 10, 4], layout: ImageLayout::Hwc, scale: 1.0 };
    let err = ActorCritic::new(
        PolicySpec { conv: Some(tiny), ..PolicySpec::new(400, Space::Discrete { n: 2 }) },
        0,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("36"), "{err}");
}
