//! Candle policies: distributions against closed forms, file round trips and mismatch errors.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use candle_core::{DType, Device, Tensor};
use herd_core::Space;
use herd_core::normalizer::RunningMeanStd;
use herd_core::policy::{ActBatch, Activation, ActorCritic, PolicySpec, QNetSpec, QNetwork};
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
        assert_eq!(out.values.len(), b);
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
        QNetSpec { obs_dim: 4, n_actions: 2, hidden: vec![8], activation: Activation::Relu, dueling: true },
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
