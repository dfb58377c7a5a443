//! The optimiser against hand-computed Adam/AdamW/RMSProp steps, exact save/restore,
//! gradient clipping and schedules.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use candle_core::{DType, Device, Tensor, Var};
use herd_core::optim::{LrSchedule, Optimizer, OptimizerKind};
use herd_core::policy::ParamStore;

fn store(values: &[f32]) -> ParamStore {
    let mut s = ParamStore::new();
    s.add("w", values.to_vec(), &[values.len()]).unwrap();
    s
}

fn var(s: &ParamStore) -> &Var {
    s.get("w").unwrap()
}

fn values(s: &ParamStore) -> Vec<f32> {
    var(s).to_vec1::<f32>().unwrap()
}

/// Loss = Σ c_i w_i² / 2, so the gradient is c_i w_i.
fn grads(s: &ParamStore, c: &[f32]) -> candle_core::backprop::GradStore {
    let c = Tensor::from_slice(c, c.len(), &Device::Cpu).unwrap();
    let loss = (var(s).as_tensor().sqr().unwrap() * &c).unwrap().sum_all().unwrap().affine(0.5, 0.0).unwrap();
    loss.backward().unwrap()
}

#[test]
fn adam_matches_hand_computed_steps() {
    let (b1, b2, eps, lr) = (0.9f64, 0.999f64, 1e-8f64, 0.01f64);
    let c = [1.0f32, 3.0, -0.5];
    let s = store(&[0.5, -1.0, 2.0]);
    let mut opt =
        Optimizer::new(OptimizerKind::Adam { beta1: b1, beta2: b2, eps, weight_decay: 0.0 }, &s).unwrap();
    let mut w: Vec<f64> = vec![0.5, -1.0, 2.0];
    let (mut m, mut v) = (vec![0.0f64; 3], vec![0.0f64; 3]);
    for t in 1..=20 {
        opt.step(&s, &grads(&s, &c), lr, None).unwrap();
        for i in 0..3 {
            let g = c[i] as f64 * w[i];
            m[i] = b1 * m[i] + (1.0 - b1) * g;
            v[i] = b2 * v[i] + (1.0 - b2) * g * g;
            let mh = m[i] / (1.0 - b1.powi(t));
            let vh = v[i] / (1.0 - b2.powi(t));
            w[i] -= lr * mh / (vh.sqrt() + eps);
        }
    }
    for (got, want) in values(&s).iter().zip(&w) {
        assert!((*got as f64 - want).abs() < 1e-5, "{got} vs {want}");
    }
    assert_eq!(opt.steps(), 20);
}

#[test]
fn adamw_decays_decoupled_and_rmsprop_matches() {
    let s = store(&[1.0]);
    let mut opt =
        Optimizer::new(OptimizerKind::AdamW { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.1 }, &s)
            .unwrap();
    opt.step(&s, &grads(&s, &[0.0]), 0.1, None).unwrap();
    // Zero gradient: only the decay acts, w ← w(1 − lr·wd).
    assert!((values(&s)[0] - 0.99).abs() < 1e-7);

    let s = store(&[2.0]);
    let mut opt = Optimizer::new(OptimizerKind::RmsProp { alpha: 0.99, eps: 0.01 }, &s).unwrap();
    let (mut w, mut sq) = (2.0f64, 0.0f64);
    for _ in 0..5 {
        opt.step(&s, &grads(&s, &[1.0]), 0.05, None).unwrap();
        let g = w;
        sq = 0.99 * sq + 0.01 * g * g;
        w -= 0.05 * g / (sq.sqrt() + 0.01);
    }
    assert!((values(&s)[0] as f64 - w).abs() < 1e-5);
}

#[test]
fn clipping_scales_the_global_norm() {
    let s = store(&[3.0, 4.0]);
    let mut opt = Optimizer::new(OptimizerKind::RmsProp { alpha: 0.0, eps: 1e-12 }, &s).unwrap();
    // Gradient (3, 4) has norm 5. With α = 0, RMSProp's step is lr·g/|g| per component, so it
    // does not reveal the scale; check the reported statistics instead and SGD-like behaviour below.
    let stats = opt.step(&s, &grads(&s, &[1.0, 1.0]), 0.0, Some(1.0)).unwrap();
    assert!((stats.grad_norm - 5.0).abs() < 1e-6 && stats.clipped);
    let stats = opt.step(&s, &grads(&s, &[1.0, 1.0]), 0.0, Some(10.0)).unwrap();
    assert!(!stats.clipped);
    // Adam's first step is lr·sign(g) whatever the scale, so use the moments: after one clipped
    // step m = (1 − β₁)·g·(max/|g|).
    let s = store(&[3.0, 4.0]);
    let mut opt =
        Optimizer::new(OptimizerKind::Adam { beta1: 0.5, beta2: 0.5, eps: 1e-8, weight_decay: 0.0 }, &s)
            .unwrap();
    opt.step(&s, &grads(&s, &[1.0, 1.0]), 0.0, Some(1.0)).unwrap();
    let bytes = opt.to_bytes().unwrap();
    let (_, t) = safetensors_tensors(&bytes);
    let m = t.iter().find(|(k, _)| k == "m.w").unwrap().1.clone();
    assert!((m[0] as f64 - 0.5 * 0.6).abs() < 1e-5 && (m[1] as f64 - 0.5 * 0.8).abs() < 1e-5, "{m:?}");
}

fn safetensors_tensors(bytes: &[u8]) -> ((), Vec<(String, Vec<f32>)>) {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let mut out: Vec<(String, Vec<f32>)> = st
        .tensors()
        .into_iter()
        .map(|(k, v)| {
            (k, v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    ((), out)
}

#[test]
fn restored_state_continues_exactly() {
    let c = [1.0f32, 2.0, 0.5, -1.5];
    let init = [0.3f32, -0.7, 1.1, 0.9];
    let a = store(&init);
    let mut opt_a = Optimizer::new(OptimizerKind::adam(), &a).unwrap();
    for _ in 0..7 {
        opt_a.step(&a, &grads(&a, &c), 3e-3, Some(0.5)).unwrap();
    }
    let saved_params = values(&a);
    let saved_opt = opt_a.to_bytes().unwrap();
    for _ in 0..7 {
        opt_a.step(&a, &grads(&a, &c), 3e-3, Some(0.5)).unwrap();
    }
    let b = store(&saved_params);
    let mut opt_b = Optimizer::from_bytes(&saved_opt, &b, "opt").unwrap();
    assert_eq!(opt_b.steps(), 7);
    // Written again, the restored state is byte-identical.
    assert_eq!(opt_b.to_bytes().unwrap(), saved_opt);
    for _ in 0..7 {
        opt_b.step(&b, &grads(&b, &c), 3e-3, Some(0.5)).unwrap();
    }
    assert_eq!(values(&a), values(&b), "resumed optimiser diverged");
}

#[test]
fn mismatched_state_and_bad_inputs_are_errors() {
    let a = store(&[1.0, 2.0]);
    let opt = Optimizer::new(OptimizerKind::adam(), &a).unwrap();
    let bytes = opt.to_bytes().unwrap();
    let b = store(&[1.0, 2.0, 3.0]);
    let err = Optimizer::from_bytes(&bytes, &b, "opt.safetensors").unwrap_err().to_string();
    assert!(err.contains("opt.safetensors"), "{err}");
    assert!(
        Optimizer::new(OptimizerKind::Adam { beta1: 1.0, beta2: 0.9, eps: 1e-8, weight_decay: 0.0 }, &a)
            .is_err()
    );
    let mut opt = Optimizer::new(OptimizerKind::adam(), &a).unwrap();
    assert!(opt.step(&a, &grads(&a, &[1.0, 1.0]), f64::NAN, None).is_err());
    // NaN gradients are refused and leave the parameters alone.
    let nan = Tensor::from_slice(&[f32::NAN, 1.0], 2, &Device::Cpu).unwrap();
    let loss = (var(&a).as_tensor() * &nan).unwrap().sum_all().unwrap();
    let before = values(&a);
    assert!(opt.step(&a, &loss.backward().unwrap(), 0.1, None).is_err());
    assert_eq!(values(&a), before);
    let _ = DType::F32;
}

#[test]
fn schedules() {
    assert_eq!(LrSchedule::Constant.lr(1e-3, 0.7), 1e-3);
    let lin = LrSchedule::Linear { final_fraction: 0.0 };
    assert!((lin.lr(1.0, 0.25) - 0.75).abs() < 1e-12);
    assert_eq!(lin.lr(1.0, 2.0), 0.0);
    let lin = LrSchedule::Linear { final_fraction: 0.1 };
    assert!((lin.lr(2.0, 1.0) - 0.2).abs() < 1e-12);
}
