//! The tensor forms of DQN's Huber loss ([`Huber::loss`]) and SAC's temperature loss
//! ([`sac_alpha_loss`]), which the learners differentiate, against their scalar references
//! ([`Huber::value`] and [`Huber::derivative`]; [`sac_temperature_loss`]): values, and
//! gradients through Candle's backward pass.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use candle_core::{DType, Device, Tensor, Var};
use herd_core::HerdError;
use herd_core::loss::{
    AlphaLossInput, AlphaLossParams, Huber, default_target_entropy, sac_alpha_loss, sac_temperature_loss,
};

/// float64 tensor ops against the scalar float64 reference: only the last bits may differ.
const F64_TOL: f64 = 1e-12;
/// float32 tensor ops against the float64 reference.
const F32_TOL: f64 = 1e-6;

fn close(got: f64, want: f64, tol: f64) -> bool {
    (got - want).abs() <= tol * (1.0 + want.abs())
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

// ---------------------------------------------------------------------------------------------
// Huber

/// TD errors on both sides of δ = 1 and δ = 2, and between them, none exactly at ±δ or 0
/// (where the scalar derivative picks one side of a kink).
const TD_ERRORS: [f64; 10] = [-7.5, -3.0, -1.5, -0.9, -0.25, 0.1, 0.6, 1.3, 2.5, 40.0];

/// The tensor loss element by element, and its gradient (of the sum, so element i's gradient
/// is L_δ'(x_i)), against the scalar value and derivative.
fn check_huber(delta: f64, dtype: DType, tol: f64) {
    let h = Huber::new(delta).unwrap();
    let x =
        Var::from_tensor(&Tensor::new(&TD_ERRORS, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()).unwrap();
    let loss = h.loss(x.as_tensor()).unwrap();
    assert_eq!(loss.dims(), &[TD_ERRORS.len()], "elementwise: one loss per TD error");
    assert_eq!(loss.dtype(), dtype);
    let grads = loss.sum_all().unwrap().backward().unwrap();
    let grad = f64s(grads.get(x.as_tensor()).expect("no gradient for the TD errors"));
    let value = f64s(&loss);
    // The inputs as the tensor saw them (rounded to f32 in the f32 run).
    let xs = f64s(x.as_tensor());
    for (i, &xi) in xs.iter().enumerate() {
        assert!(
            close(value[i], h.value(xi), tol),
            "δ = {delta}, x = {xi}: L = {} vs {}",
            value[i],
            h.value(xi)
        );
        assert!(
            close(grad[i], h.derivative(xi), tol),
            "δ = {delta}, x = {xi}: L' = {} vs {}",
            grad[i],
            h.derivative(xi)
        );
    }
}

#[test]
fn tensor_huber_matches_the_scalar_value_and_derivative_on_both_sides_of_delta() {
    for delta in [1.0, 2.0, 0.3] {
        check_huber(delta, DType::F64, F64_TOL);
        check_huber(delta, DType::F32, F32_TOL);
    }
}

#[test]
fn tensor_huber_is_quadratic_inside_delta_and_linear_outside() {
    // Moved from the DQN learner's tests, with the same assertions, when its inline copy of
    // the loss was replaced by `Huber::loss`. ½x² inside: 0.125 at ±0.5; δ(|x| − δ/2) outside:
    // 2.5 at −3 and 1.5 at 2 for δ = 1, 4 and 2 for δ = 2.
    let x = Tensor::new(&[-3.0f32, -0.5, 0.0, 0.5, 2.0], &Device::Cpu).unwrap();
    let h: Vec<f32> = Huber::new(1.0).unwrap().loss(&x).unwrap().to_vec1().unwrap();
    assert_eq!(h, vec![2.5, 0.125, 0.0, 0.125, 1.5]);
    let h2: Vec<f32> = Huber::new(2.0).unwrap().loss(&x).unwrap().to_vec1().unwrap();
    assert_eq!(h2, vec![4.0, 0.125, 0.0, 0.125, 2.0]);
}

#[test]
fn tensor_huber_keeps_the_shape_and_rejects_integer_tensors() {
    let x = Tensor::new(&[[0.5f64, -2.0], [3.0, 0.0]], &Device::Cpu).unwrap();
    let l = Huber::default().loss(&x).unwrap();
    assert_eq!(l.dims(), &[2, 2]);
    assert_eq!(f64s(&l), vec![0.125, 1.5, 2.5, 0.0]);
    let ints = Tensor::new(&[1i64, -2], &Device::Cpu).unwrap();
    assert!(matches!(Huber::default().loss(&ints), Err(HerdError::Shape { op: "Huber::loss", .. })));
}

// ---------------------------------------------------------------------------------------------
// SAC temperature

/// log π of a batch of four fresh samples, entropy-like magnitudes for a 1-D action.
const LOG_PIS: [f64; 4] = [-1.2, 0.3, -2.5, 0.7];

/// Value and ∂/∂log α of the tensor loss, with `log_probs` a variable too (to check that no
/// gradient reaches it).
fn alpha_loss(log_alpha: f64, log_pis: &[f64], target_entropy: f64, dtype: DType) -> (f64, f64, bool) {
    let dev = Device::Cpu;
    let la = Var::from_tensor(&Tensor::new(&[log_alpha], &dev).unwrap().to_dtype(dtype).unwrap()).unwrap();
    let lp = Var::from_tensor(&Tensor::new(log_pis, &dev).unwrap().to_dtype(dtype).unwrap()).unwrap();
    let loss = sac_alpha_loss(
        &AlphaLossInput { log_alpha: la.as_tensor(), log_probs: lp.as_tensor() },
        &AlphaLossParams { target_entropy },
    )
    .unwrap();
    assert_eq!(loss.rank(), 0, "a scalar loss");
    let grads = loss.backward().unwrap();
    let g = f64s(grads.get(la.as_tensor()).expect("no gradient for log α"));
    (f64s(&loss)[0], g[0], grads.get(lp.as_tensor()).is_some())
}

#[test]
fn tensor_temperature_loss_matches_the_scalar_value_and_gradient() {
    let h = default_target_entropy(1);
    // Entropy below target (mean log π + H̄ > 0: α must rise, the gradient is negative), above
    // target, and log α on both sides of 0.
    for (log_alpha, target) in [(0.2f64.ln(), h), (0.2f64.ln(), -5.0), (1.5, 2.0), (0.0, h)] {
        let want = sac_temperature_loss(log_alpha, &LOG_PIS, target).unwrap();
        let (loss, grad, log_probs_grad) = alpha_loss(log_alpha, &LOG_PIS, target, DType::F64);
        assert!(close(loss, want.loss, F64_TOL), "log α = {log_alpha}: J = {loss} vs {}", want.loss);
        assert!(
            close(grad, want.grad_log_alpha, F64_TOL),
            "log α = {log_alpha}: J' = {grad} vs {}",
            want.grad_log_alpha
        );
        assert!(!log_probs_grad, "the log-probabilities are detached: no gradient may reach them");

        let (loss32, grad32, _) = alpha_loss(log_alpha, &LOG_PIS, target, DType::F32);
        assert!(close(loss32, want.loss, F32_TOL), "f32: J = {loss32} vs {}", want.loss);
        assert!(close(grad32, want.grad_log_alpha, F32_TOL), "f32: J' = {grad32} vs {}", want.grad_log_alpha);
    }
    // By hand, log α = 0 and H̄ = −1: J = −0·(…) = 0 and J' = −mean(log π − 1) =
    // −((−1.2 + 0.3 − 2.5 + 0.7)/4 − 1) = −(−0.675 − 1) = 1.675.
    let (loss, grad, _) = alpha_loss(0.0, &LOG_PIS, -1.0, DType::F64);
    assert_eq!(loss, 0.0);
    assert!(close(grad, 1.675, F64_TOL), "{grad}");
}

#[test]
fn tensor_temperature_loss_rejects_bad_shapes_and_a_non_finite_target() {
    let dev = Device::Cpu;
    let la = Tensor::new(&[0.1f64], &dev).unwrap();
    let lp = Tensor::new(&LOG_PIS, &dev).unwrap();
    let run = |la: &Tensor, lp: &Tensor, h: f64| {
        sac_alpha_loss(
            &AlphaLossInput { log_alpha: la, log_probs: lp },
            &AlphaLossParams { target_entropy: h },
        )
    };
    assert!(run(&la, &lp, -1.0).is_ok());
    assert!(run(&Tensor::new(0.1f64, &dev).unwrap(), &lp, -1.0).is_ok(), "a rank-0 log α broadcasts too");
    assert!(matches!(
        run(&la, &lp, f64::NAN),
        Err(HerdError::InvalidParameter { name: "target_entropy", .. })
    ));
    assert!(matches!(run(&la, &lp, f64::INFINITY), Err(HerdError::InvalidParameter { .. })));
    let empty = Tensor::new(&[] as &[f64], &dev).unwrap();
    assert!(matches!(run(&la, &empty, -1.0), Err(HerdError::Shape { op: "sac_alpha_loss", .. })));
    let two = Tensor::new(&[0.1f64, 0.2], &dev).unwrap();
    assert!(matches!(run(&two, &lp, -1.0), Err(HerdError::Shape { .. })));
    let matrix = Tensor::new(&[[0.1f64, 0.2]], &dev).unwrap();
    assert!(matches!(run(&la, &matrix, -1.0), Err(HerdError::Shape { .. })));
    let la32 = la.to_dtype(DType::F32).unwrap();
    assert!(matches!(run(&la32, &lp, -1.0), Err(HerdError::Shape { .. })), "mixed dtypes");
}
