//! Off-policy maths (double-DQN, Huber, SAC targets and temperature loss) against hand-computed
//! tables, and SAC's networks (squashed Gaussian actor, twin critic) against an independent f64
//! evaluation of the formulas and against invariants: bounds, density normalisation, file
//! round trips, seeding and target-network independence.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use candle_core::{DType, Device, Tensor};
use herd_core::HerdError;
use herd_core::loss::{
    DqnTargetInput, DqnTargetParams, Huber, SacTargetInput, SacTargetParams, default_target_entropy,
    double_dqn_targets, sac_q_targets, sac_temperature_loss,
};
use herd_core::policy::squashed_gaussian::{LOG_STD_MAX, LOG_STD_MIN, TANH_LOG_EPS};
use herd_core::policy::{ActBatch, SquashedGaussianActor, SquashedGaussianSpec, TwinQ, TwinQSpec};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// Hand-computed tables in f64: only the last bits may differ.
const EXACT: f64 = 1e-12;
/// f32 network outputs against the f64 reference evaluation.
const F32_TOL: f64 = 2e-5;
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

fn close(got: f64, want: f64, tol: f64) -> bool {
    (got - want).abs() <= tol * (1.0 + want.abs())
}

fn assert_all_close(got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len());
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(close(g, w, tol), "element {i}: got {g}, want {w}");
    }
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

fn tensor(data: &[f32], shape: (usize, usize)) -> Tensor {
    Tensor::from_slice(data, shape, &Device::Cpu).unwrap()
}

// ---------------------------------------------------------------------------------------------
// DQN targets

/// Row 0: the online net picks action 1 (Q = 3) where the target net's maximum is action 2, so
/// double DQN bootstraps from Q_target(s', 1) = 0.5 and DQN from max Q_target = 4.
/// Row 1 terminated: NaN bootstrap values must not be read.
/// Row 2: both choose action 2.
const Q_ONLINE: [f64; 9] = [1.0, 3.0, 2.0, f64::NAN, f64::NAN, f64::NAN, 0.0, 0.0, 5.0];
const Q_TARGET: [f64; 9] = [2.0, 0.5, 4.0, f64::NAN, f64::NAN, f64::NAN, 1.0, 2.0, 3.0];
const REWARDS: [f64; 3] = [1.0, -1.0, 0.5];
/// γ = 0.9 one-step; terminal; γ³ with γ = 0.99.
const DISCOUNTS: [f64; 3] = [0.9, 0.0, 0.970_299];

fn dqn_input<'a>(online: &'a [f64]) -> DqnTargetInput<'a, f64> {
    DqnTargetInput {
        q_next_online: online,
        q_next_target: &Q_TARGET,
        rewards: &REWARDS,
        discounts: &DISCOUNTS,
        n_actions: 3,
    }
}

#[test]
fn double_dqn_and_dqn_targets_match_hand_computed_values() {
    let mut y = [0.0f64; 3];
    double_dqn_targets(&dqn_input(&Q_ONLINE), &DqnTargetParams::default(), &mut y).unwrap();
    // 1 + 0.9·0.5; −1 (terminal); 0.5 + 0.970299·3.
    assert_all_close(&y, &[1.45, -1.0, 3.410_897], EXACT);

    double_dqn_targets(&dqn_input(&Q_ONLINE), &DqnTargetParams { double: false }, &mut y).unwrap();
    // 1 + 0.9·4; −1; the same third row.
    assert_all_close(&y, &[4.6, -1.0, 3.410_897], EXACT);

    // Plain DQN does not need the online values at all.
    double_dqn_targets(&dqn_input(&[]), &DqnTargetParams { double: false }, &mut y).unwrap();
    assert_all_close(&y, &[4.6, -1.0, 3.410_897], EXACT);
}

#[test]
fn double_dqn_ties_go_to_the_lowest_action_and_f32_works() {
    // Online values tie between actions 0 and 2: action 0 (target 10) is evaluated.
    let input = DqnTargetInput {
        q_next_online: &[2.0f32, 1.0, 2.0],
        q_next_target: &[10.0f32, 20.0, 30.0],
        rewards: &[0.0f32],
        discounts: &[0.5f32],
        n_actions: 3,
    };
    let mut y = [0.0f32];
    double_dqn_targets(&input, &DqnTargetParams::default(), &mut y).unwrap();
    assert_eq!(y, [5.0]);
}

#[test]
fn terminal_discounts_zero_the_bootstrap() {
    let online = [1.0, 2.0, 3.0, 4.0];
    let target = [5.0, 6.0, 7.0, 8.0];
    let input = DqnTargetInput {
        q_next_online: &online,
        q_next_target: &target,
        rewards: &[0.25, -0.75],
        discounts: &[0.0, 0.0],
        n_actions: 2,
    };
    for double in [true, false] {
        let mut y = [f64::NAN; 2];
        double_dqn_targets(&input, &DqnTargetParams { double }, &mut y).unwrap();
        assert_eq!(y, [0.25, -0.75]);
    }
    let sac = SacTargetInput {
        q1_next: &[100.0, f64::NAN],
        q2_next: &[200.0, f64::INFINITY],
        next_log_probs: &[-3.0, f64::NAN],
        rewards: &[0.25, -0.75],
        discounts: &[0.0, 0.0],
    };
    let mut y = [f64::NAN; 2];
    sac_q_targets(&sac, &SacTargetParams::default(), &mut y).unwrap();
    assert_eq!(y, [0.25, -0.75]);
}

#[test]
fn dqn_targets_reject_mismatched_shapes() {
    let mut y = [0.0f64; 3];
    let shape_err = |r: herd_core::Result<()>| matches!(r, Err(HerdError::Shape { .. }));
    // Double DQN needs the online values.
    assert!(shape_err(double_dqn_targets(&dqn_input(&[]), &DqnTargetParams::default(), &mut y)));
    assert!(shape_err(double_dqn_targets(&dqn_input(&Q_ONLINE[..8]), &DqnTargetParams::default(), &mut y)));
    let short_target = DqnTargetInput { q_next_target: &Q_TARGET[..6], ..dqn_input(&Q_ONLINE) };
    assert!(shape_err(double_dqn_targets(&short_target, &DqnTargetParams { double: false }, &mut y)));
    let short_disc = DqnTargetInput { discounts: &DISCOUNTS[..2], ..dqn_input(&Q_ONLINE) };
    assert!(shape_err(double_dqn_targets(&short_disc, &DqnTargetParams::default(), &mut y)));
    assert!(shape_err(double_dqn_targets(&dqn_input(&Q_ONLINE), &DqnTargetParams::default(), &mut y[..2])));
    let no_actions = DqnTargetInput { n_actions: 0, ..dqn_input(&Q_ONLINE) };
    assert!(matches!(
        double_dqn_targets(&no_actions, &DqnTargetParams::default(), &mut y),
        Err(HerdError::InvalidParameter { name: "n_actions", .. })
    ));
}

// ---------------------------------------------------------------------------------------------
// Huber

#[test]
fn huber_value_and_derivative_inside_and_outside_delta() {
    let h = Huber::default();
    assert_eq!(h.delta(), 1.0);
    // |x| ≤ 1: ½x² and x.
    assert!(close(h.value(0.5), 0.125, EXACT) && close(h.derivative(0.5), 0.5, EXACT));
    assert!(close(h.value(-0.3), 0.045, EXACT) && close(h.derivative(-0.3), -0.3, EXACT));
    // |x| > 1: |x| − ½ and sign(x).
    assert!(close(h.value(3.0), 2.5, EXACT) && close(h.derivative(3.0), 1.0, EXACT));
    assert!(close(h.value(-2.0), 1.5, EXACT) && close(h.derivative(-2.0), -1.0, EXACT));
    // Continuous with a continuous derivative at |x| = δ.
    assert!(close(h.value(1.0), 0.5, EXACT) && close(h.derivative(1.0), 1.0, EXACT));
    let h2 = Huber::new(2.0).unwrap();
    // δ = 2: 2·(3 − 1) = 4 and 2; inside, ½·1.5² = 1.125.
    assert!(close(h2.value(3.0), 4.0, EXACT) && close(h2.derivative(-3.0), -2.0, EXACT));
    assert!(close(h2.value(1.5), 1.125, EXACT) && close(h2.derivative(1.5), 1.5, EXACT));
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(Huber::new(bad), Err(HerdError::InvalidParameter { name: "delta", .. })));
    }
}

// ---------------------------------------------------------------------------------------------
// SAC targets and temperature

#[test]
fn sac_targets_match_hand_computed_values() {
    let input = SacTargetInput {
        q1_next: &[5.0, -2.0, f64::NAN],
        q2_next: &[4.0, -1.0, f64::NAN],
        next_log_probs: &[-1.5, 0.5, f64::NAN],
        rewards: &[1.0, 0.5, 2.0],
        discounts: &[0.99, 0.9, 0.0],
    };
    let mut y = [0.0f64; 3];
    sac_q_targets(&input, &SacTargetParams { alpha: 0.2 }, &mut y).unwrap();
    // 1 + 0.99·(min(5, 4) − 0.2·(−1.5)) = 1 + 0.99·4.3;  0.5 + 0.9·(−2 − 0.2·0.5) = 0.5 − 1.89;
    // terminal: r.
    assert_all_close(&y, &[5.257, -1.39, 2.0], EXACT);
    // α = 0 is the clipped double-Q target of TD3.
    sac_q_targets(&input, &SacTargetParams { alpha: 0.0 }, &mut y).unwrap();
    assert_all_close(&y, &[4.96, -1.3, 2.0], EXACT);

    assert!(matches!(
        sac_q_targets(&input, &SacTargetParams { alpha: -0.1 }, &mut y),
        Err(HerdError::InvalidParameter { name: "alpha", .. })
    ));
    assert!(matches!(
        sac_q_targets(&input, &SacTargetParams::default(), &mut y[..2]),
        Err(HerdError::Shape { .. })
    ));
    let short = SacTargetInput { q2_next: &[4.0, -1.0], ..input };
    assert!(matches!(
        sac_q_targets(&short, &SacTargetParams::default(), &mut y),
        Err(HerdError::Shape { .. })
    ));
}

#[test]
fn temperature_loss_values_and_gradient_signs() {
    let target = default_target_entropy(2);
    assert_eq!(target, -2.0);
    assert_eq!(default_target_entropy(6), -6.0);
    let log_alpha = 0.3;

    // Entropy estimate −mean log π = −1/3 is above the target −2: log π + H̄ = −2.5, −1.5, −1
    // (mean −5/3), so J = −0.3·(−5/3) = 0.5 and ∂J/∂log α = 5/3 > 0: descent lowers α.
    let high_entropy = sac_temperature_loss(log_alpha, &[-0.5f64, 0.5, 1.0], target).unwrap();
    assert!(close(high_entropy.loss, 0.5, EXACT));
    assert!(close(high_entropy.grad_log_alpha, 5.0 / 3.0, EXACT));
    assert!(high_entropy.grad_log_alpha > 0.0);

    // log π above −H̄ (entropy −2.75 below the target): +1, +0.5, mean 0.75, so J = −0.225 and
    // ∂J/∂log α = −0.75 < 0: descent raises α.
    let low_entropy = sac_temperature_loss(log_alpha, &[3.0f32, 2.5], target).unwrap();
    assert!(close(low_entropy.loss, -0.225, 1e-7));
    assert!(close(low_entropy.grad_log_alpha, -0.75, 1e-7));

    // The gradient is the derivative of the loss, and CleanRL's α-form has the same sign,
    // α times larger (central differences; both losses are smooth in log α).
    let log_pis = [-0.7f64, 1.9, 0.4, 2.6];
    let g = sac_temperature_loss(log_alpha, &log_pis, target).unwrap().grad_log_alpha;
    let h = 1e-6;
    let sb3 = |la: f64| sac_temperature_loss(la, &log_pis, target).unwrap().loss;
    let cleanrl = |la: f64| -la.exp() * log_pis.iter().map(|lp| lp + target).sum::<f64>() / 4.0;
    let d_sb3 = (sb3(log_alpha + h) - sb3(log_alpha - h)) / (2.0 * h);
    let d_cleanrl = (cleanrl(log_alpha + h) - cleanrl(log_alpha - h)) / (2.0 * h);
    assert!(close(d_sb3, g, 1e-8));
    assert!(close(d_cleanrl, log_alpha.exp() * g, 1e-8));

    assert!(matches!(sac_temperature_loss::<f64>(0.0, &[], -1.0), Err(HerdError::Shape { .. })));
    assert!(matches!(
        sac_temperature_loss(f64::NAN, &[0.0f64], -1.0),
        Err(HerdError::InvalidParameter { name: "log_alpha", .. })
    ));
}

// ---------------------------------------------------------------------------------------------
// Squashed Gaussian actor

/// 2 observations → 3 ReLU units → 2 actions in [−2, 2] × [0, 1] (scale 2 and 0.5, bias 0 and
/// 0.5), every parameter overwritten with a fixed value so the f64 reference below can be
/// written out.
fn small_actor() -> SquashedGaussianActor {
    let spec = SquashedGaussianSpec {
        hidden: vec![3],
        ..SquashedGaussianSpec::new(2, vec![-2.0, 0.0], vec![2.0, 1.0])
    };
    let actor = SquashedGaussianActor::new(spec, 0).unwrap();
    let set = |name: &str, data: &[f32]| {
        let var = actor.params().get(name).unwrap();
        var.set(&Tensor::from_slice(data, var.dims(), &Device::Cpu).unwrap()).unwrap();
    };
    set("torso.0.weight", &[0.5, -1.0, 1.5, 0.25, -0.75, 0.8]);
    set("torso.0.bias", &[0.1, -0.2, 0.3]);
    set("mean.0.weight", &[0.6, -0.4, 0.2, -0.3, 0.9, 0.5]);
    set("mean.0.bias", &[0.05, -0.1]);
    set("log_std.0.weight", &[0.3, 0.2, -0.6, -0.5, 0.4, 0.1]);
    set("log_std.0.bias", &[-0.2, 0.4]);
    actor
}

/// `small_actor`'s parameters as f64 row-major matrices.
fn param(actor: &SquashedGaussianActor, name: &str) -> Vec<f64> {
    f64s(actor.params().get(name).unwrap().as_tensor())
}

/// The actor's formulas in f64 with `std` functions: `(action, log π)` for one observation row
/// and one noise row (2 → 3 → 2 network).
fn reference(actor: &SquashedGaussianActor, obs: &[f64], eps: &[f64]) -> (Vec<f64>, f64) {
    let (w0, b0) = (param(actor, "torso.0.weight"), param(actor, "torso.0.bias"));
    let (wm, bm) = (param(actor, "mean.0.weight"), param(actor, "mean.0.bias"));
    let (ws, bs) = (param(actor, "log_std.0.weight"), param(actor, "log_std.0.bias"));
    let h: Vec<f64> =
        (0..3).map(|j| (w0[2 * j] * obs[0] + w0[2 * j + 1] * obs[1] + b0[j]).max(0.0)).collect();
    let linear = |w: &[f64], b: &[f64], k: usize| (0..3).map(|j| w[3 * k + j] * h[j]).sum::<f64>() + b[k];
    let (scale, bias) = ([2.0, 0.5], [0.0, 0.5]);
    let mut action = vec![0.0; 2];
    let mut logp = 0.0;
    for k in 0..2 {
        let mean = linear(&wm, &bm, k);
        let log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (linear(&ws, &bs, k).tanh() + 1.0);
        let std = log_std.exp();
        let u = mean + std * eps[k];
        // log N(u; mean, std), written from the density rather than from ε.
        let z = (u - mean) / std;
        let gauss = -0.5 * z * z - log_std - HALF_LN_2PI;
        action[k] = u.tanh() * scale[k] + bias[k];
        logp += gauss - (scale[k] * (1.0 - u.tanh().powi(2)) + TANH_LOG_EPS).ln();
    }
    (action, logp)
}

const SMALL_OBS: [f32; 6] = [0.4, -1.2, -0.9, 0.3, 1.5, 2.0];
const SMALL_NOISE: [f32; 6] = [0.3, -1.1, 1.7, 0.2, -0.6, 2.4];

#[test]
fn sample_log_prob_matches_an_independent_f64_evaluation() {
    let actor = small_actor();
    let (actions, log_prob) =
        actor.sample(&tensor(&SMALL_OBS, (3, 2)), &tensor(&SMALL_NOISE, (3, 2))).unwrap();
    assert_eq!(actions.dims(), &[3, 2]);
    assert_eq!(log_prob.dims(), &[3]);
    let (actions, log_prob) = (f64s(&actions), f64s(&log_prob));
    for i in 0..3 {
        let obs = [SMALL_OBS[2 * i] as f64, SMALL_OBS[2 * i + 1] as f64];
        let eps = [SMALL_NOISE[2 * i] as f64, SMALL_NOISE[2 * i + 1] as f64];
        let (want_a, want_lp) = reference(&actor, &obs, &eps);
        assert_all_close(&actions[2 * i..2 * i + 2], &want_a, F32_TOL);
        assert!(close(log_prob[i], want_lp, F32_TOL), "row {i}: {} vs {want_lp}", log_prob[i]);
    }
}

#[test]
fn act_matches_the_reference_with_the_same_noise_and_reuses_buffers() {
    let actor = small_actor();
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut replay = rng.clone();
    let mut out = ActBatch::default();
    actor.act(&SMALL_OBS, &mut rng, false, &mut out).unwrap();
    assert_eq!(out.continuous.len(), 6);
    assert_eq!(out.log_probs.len(), 3);
    assert_eq!(out.head.len(), 6);
    assert!(out.discrete.is_empty());
    for i in 0..3 {
        // ε is drawn row by row, component by component.
        let eps: Vec<f64> = (0..2).map(|_| replay.sample(StandardNormal)).collect();
        let obs = [SMALL_OBS[2 * i] as f64, SMALL_OBS[2 * i + 1] as f64];
        let (want_a, want_lp) = reference(&actor, &obs, &eps);
        let got: Vec<f64> = out.continuous[2 * i..2 * i + 2].iter().map(|&a| a as f64).collect();
        assert_all_close(&got, &want_a, F32_TOL);
        assert!(close(out.log_probs[i] as f64, want_lp, F32_TOL));
    }
    let ptrs = (out.continuous.as_ptr(), out.log_probs.as_ptr(), out.head.as_ptr());
    actor.act(&SMALL_OBS, &mut rng, false, &mut out).unwrap();
    assert_eq!(ptrs, (out.continuous.as_ptr(), out.log_probs.as_ptr(), out.head.as_ptr()));

    // Deterministic acting is ε = 0: the same as `deterministic_action`.
    actor.act(&SMALL_OBS, &mut rng, true, &mut out).unwrap();
    let det = f64s(&actor.deterministic_action(&tensor(&SMALL_OBS, (3, 2))).unwrap());
    let got: Vec<f64> = out.continuous.iter().map(|&a| a as f64).collect();
    assert_all_close(&got, &det, F32_TOL);

    assert!(matches!(actor.act(&SMALL_OBS[..5], &mut rng, false, &mut out), Err(HerdError::Shape { .. })));
}

#[test]
fn deterministic_action_is_tanh_of_the_mean_scaled() {
    let actor = small_actor();
    let obs = tensor(&SMALL_OBS, (3, 2));
    let mean = f64s(&actor.forward(&obs).unwrap().mean);
    let got = f64s(&actor.deterministic_action(&obs).unwrap());
    let (scale, bias) = ([2.0, 0.5], [0.0, 0.5]);
    let want: Vec<f64> =
        mean.iter().enumerate().map(|(i, m)| m.tanh() * scale[i % 2] + bias[i % 2]).collect();
    assert_all_close(&got, &want, F32_TOL);
    // And it is `sample` with zero noise.
    let (sampled, _) = actor.sample(&obs, &Tensor::zeros((3, 2), DType::F32, &Device::Cpu).unwrap()).unwrap();
    assert_all_close(&f64s(&sampled), &got, F32_TOL);
}

#[test]
fn actions_stay_inside_the_box_for_huge_noise_and_saturated_means() {
    // Asymmetric bounds, where scale + bias can round past `high` in f32.
    let (low, high) = (vec![-0.3f32, 0.1, -7.0], vec![0.7f32, 0.3, 13.0]);
    let spec =
        SquashedGaussianSpec { hidden: vec![8], ..SquashedGaussianSpec::new(2, low.clone(), high.clone()) };
    let actor = SquashedGaussianActor::new(spec, 3).unwrap();
    let obs: Vec<f32> = (0..8).map(|i| i as f32 * 0.37 - 1.0).collect();
    let noise: Vec<f32> = [50.0, -50.0, 1e3, -1e3, 9.0, -9.0, 1e6, -1e6, 20.0, -20.0, 30.0, -30.0].to_vec();
    let (actions, log_prob) = actor.sample(&tensor(&obs, (4, 2)), &tensor(&noise, (4, 3))).unwrap();
    let actions = actions.to_vec2::<f32>().unwrap();
    for row in &actions {
        for (k, &a) in row.iter().enumerate() {
            assert!(a >= low[k] && a <= high[k], "action {a} outside [{}, {}]", low[k], high[k]);
        }
    }
    assert!(f64s(&log_prob).iter().all(|lp| lp.is_finite()));

    // The actor process path: push the means far out with the mean head's bias, and the
    // log-std to its maximum.
    let big = |name: &str, v: f32| {
        let var = actor.params().get(name).unwrap();
        var.set(&Tensor::full(v, var.dims(), &Device::Cpu).unwrap()).unwrap();
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut out = ActBatch::default();
    for v in [40.0, -40.0] {
        big("mean.0.bias", v);
        big("log_std.0.bias", 100.0);
        actor.act(&obs, &mut rng, false, &mut out).unwrap();
        for row in out.continuous.chunks_exact(3) {
            for (k, &a) in row.iter().enumerate() {
                assert!(a >= low[k] && a <= high[k], "action {a} outside [{}, {}]", low[k], high[k]);
            }
        }
        assert!(out.log_probs.iter().all(|lp| lp.is_finite()));
    }
}

#[test]
fn squashed_density_integrates_to_one() {
    // One-dimensional actor on [−1, 3] (scale 2, bias 1): evaluate exp(log π(a)) on a midpoint
    // grid of actions by inverting the squashing, ε = (atanh((a − bias)/scale) − μ)/σ. The
    // integral over the box is 1 up to the 1e-6 inside the log and the grid.
    let spec =
        SquashedGaussianSpec { hidden: vec![4], ..SquashedGaussianSpec::new(1, vec![-1.0], vec![3.0]) };
    let actor = SquashedGaussianActor::new(spec, 9).unwrap();
    actor
        .params()
        .get("log_std.0.bias")
        .unwrap()
        .set(&Tensor::new(&[0.5f32], &Device::Cpu).unwrap())
        .unwrap();
    let out = actor.forward(&tensor(&[0.7], (1, 1))).unwrap();
    let mean = f64s(&out.mean)[0];
    let std = f64s(&out.log_std)[0].exp();
    let n = 4000;
    let da = 4.0 / n as f64;
    let noise: Vec<f32> = (0..n)
        .map(|i| {
            let a = -1.0 + (i as f64 + 0.5) * da;
            ((((a - 1.0) / 2.0).atanh() - mean) / std) as f32
        })
        .collect();
    let obs = vec![0.7f32; n];
    let (_, log_prob) = actor.sample(&tensor(&obs, (n, 1)), &tensor(&noise, (n, 1))).unwrap();
    let integral: f64 = f64s(&log_prob).iter().map(|lp| lp.exp() * da).sum();
    assert!((integral - 1.0).abs() < 2e-3, "∫π(a)da = {integral} (μ = {mean}, σ = {std})");
}

#[test]
fn gradients_reach_every_actor_parameter() {
    let spec = SquashedGaussianSpec {
        hidden: vec![16, 16],
        ..SquashedGaussianSpec::new(3, vec![-1.0; 2], vec![1.0; 2])
    };
    let actor = SquashedGaussianActor::new(spec, 4).unwrap();
    // Rows and their negations, so every first-layer ReLU is active for some row.
    let mut obs: Vec<f32> = (0..12).map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0).collect();
    obs.extend(obs.clone().iter().map(|x| -x));
    let mut rng = rand::rngs::StdRng::seed_from_u64(8);
    let noise: Vec<f32> = (0..16).map(|_| rng.sample(StandardNormal)).collect();
    let (_, log_prob) = actor.sample(&tensor(&obs, (8, 3)), &tensor(&noise, (8, 2))).unwrap();
    let grads = log_prob.mean_all().unwrap().backward().unwrap();
    assert_eq!(actor.params().len(), 8);
    for (name, var) in actor.params().iter() {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm: f64 = f64s(g).iter().map(|x| x.abs()).sum();
        assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm {norm}");
    }
}

#[test]
fn actor_bytes_round_trip_exactly() {
    let spec = SquashedGaussianSpec {
        hidden: vec![8, 8],
        ..SquashedGaussianSpec::new(3, vec![-2.0, 0.0], vec![2.0, 1.0])
    };
    let actor = SquashedGaussianActor::new(spec.clone(), 21).unwrap();
    let bytes = actor.to_bytes().unwrap();
    let loaded = SquashedGaussianActor::from_bytes(&bytes, "mem").unwrap();
    assert_eq!(loaded.spec(), &spec);
    assert_eq!(loaded.to_bytes().unwrap(), bytes);
    let obs = tensor(&[0.1, -0.5, 0.9, 1.3, 0.2, -0.7], (2, 3));
    let noise = tensor(&[0.4, -1.3, 2.0, 0.1], (2, 2));
    let (a1, lp1) = actor.sample(&obs, &noise).unwrap();
    let (a2, lp2) = loaded.sample(&obs, &noise).unwrap();
    assert_eq!(a1.to_vec2::<f32>().unwrap(), a2.to_vec2::<f32>().unwrap());
    assert_eq!(lp1.to_vec1::<f32>().unwrap(), lp2.to_vec1::<f32>().unwrap());

    // load_weights into another seed's actor gives the same outputs; a different architecture
    // or another format is refused.
    let mut other = SquashedGaussianActor::new(spec.clone(), 22).unwrap();
    assert_ne!(other.to_bytes().unwrap(), bytes);
    other.load_weights(&bytes, "mem").unwrap();
    assert_eq!(other.to_bytes().unwrap(), bytes);
    let mut wider =
        SquashedGaussianActor::new(SquashedGaussianSpec { hidden: vec![8, 9], ..spec.clone() }, 0).unwrap();
    assert!(matches!(wider.load_weights(&bytes, "mem"), Err(HerdError::Format { .. })));
    let critic_bytes = TwinQ::new(TwinQSpec::new(3, 2), 0).unwrap().to_bytes().unwrap();
    assert!(matches!(SquashedGaussianActor::from_bytes(&critic_bytes, "mem"), Err(HerdError::Format { .. })));

    let dir = std::env::temp_dir().join(format!("herd-sac-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("actor.safetensors");
    actor.save(&path).unwrap();
    assert_eq!(SquashedGaussianActor::load(&path).unwrap().to_bytes().unwrap(), bytes);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn same_seed_same_params_different_seed_different() {
    let spec =
        SquashedGaussianSpec { hidden: vec![16, 16], ..SquashedGaussianSpec::new(4, vec![-1.0], vec![1.0]) };
    let a = SquashedGaussianActor::new(spec.clone(), 7).unwrap().to_bytes().unwrap();
    assert_eq!(a, SquashedGaussianActor::new(spec.clone(), 7).unwrap().to_bytes().unwrap());
    assert_ne!(a, SquashedGaussianActor::new(spec, 8).unwrap().to_bytes().unwrap());
    let q = TwinQSpec { hidden: vec![16, 16], ..TwinQSpec::new(4, 1) };
    let b = TwinQ::new(q.clone(), 7).unwrap().to_bytes().unwrap();
    assert_eq!(b, TwinQ::new(q.clone(), 7).unwrap().to_bytes().unwrap());
    assert_ne!(b, TwinQ::new(q, 8).unwrap().to_bytes().unwrap());
}

#[test]
fn invalid_specs_are_refused() {
    let ok = SquashedGaussianSpec::new(3, vec![-1.0, -1.0], vec![1.0, 1.0]);
    assert_eq!(ok.hidden, vec![256, 256]);
    assert!(ok.validate().is_ok());
    let bad = [
        SquashedGaussianSpec { obs_dim: 0, ..ok.clone() },
        SquashedGaussianSpec { action_low: vec![], action_high: vec![], ..ok.clone() },
        SquashedGaussianSpec { action_low: vec![-1.0], ..ok.clone() },
        SquashedGaussianSpec { action_low: vec![-1.0, 1.0], ..ok.clone() },
        SquashedGaussianSpec { action_low: vec![-1.0, 2.0], ..ok.clone() },
        SquashedGaussianSpec { action_low: vec![f32::NEG_INFINITY, -1.0], ..ok.clone() },
        SquashedGaussianSpec { action_high: vec![1.0, f32::NAN], ..ok.clone() },
        SquashedGaussianSpec { hidden: vec![4, 0], ..ok.clone() },
    ];
    for spec in bad {
        assert!(
            matches!(SquashedGaussianActor::new(spec.clone(), 0), Err(HerdError::InvalidParameter { .. })),
            "{spec:?} was accepted"
        );
    }
    let space = herd_core::Space::uniform_box(-2.0, 2.0, 1);
    assert_eq!(SquashedGaussianSpec::for_space(3, &space).unwrap().action_high, vec![2.0]);
    assert!(SquashedGaussianSpec::for_space(3, &herd_core::Space::Discrete { n: 2 }).is_err());
    assert!(TwinQ::new(TwinQSpec::new(3, 0), 0).is_err());

    let actor = SquashedGaussianActor::new(SquashedGaussianSpec { hidden: vec![4], ..ok }, 0).unwrap();
    let obs = tensor(&[0.0; 6], (2, 3));
    assert!(matches!(actor.sample(&obs, &tensor(&[0.0; 6], (2, 3))), Err(HerdError::Shape { .. })));
    assert!(matches!(
        actor.sample(&tensor(&[0.0; 4], (2, 2)), &tensor(&[0.0; 4], (2, 2))),
        Err(HerdError::Shape { .. })
    ));
}

// ---------------------------------------------------------------------------------------------
// Twin critic

fn small_q(seed: u64) -> TwinQ {
    TwinQ::new(TwinQSpec { hidden: vec![16, 16], ..TwinQSpec::new(3, 2) }, seed).unwrap()
}

fn q_batch() -> (Tensor, Tensor) {
    let obs: Vec<f32> = (0..15).map(|i| ((i * 13) % 7) as f32 / 3.0 - 1.0).collect();
    let act: Vec<f32> = (0..10).map(|i| ((i * 5) % 9) as f32 / 4.0 - 1.0).collect();
    (tensor(&obs, (5, 3)), tensor(&act, (5, 2)))
}

fn q_values(q: &TwinQ) -> (Vec<f32>, Vec<f32>) {
    let (obs, act) = q_batch();
    let (q1, q2) = q.forward(&obs, &act).unwrap();
    (q1.to_vec1().unwrap(), q2.to_vec1().unwrap())
}

#[test]
fn twin_q_shapes_and_independent_heads() {
    let q = small_q(1);
    let (obs, act) = q_batch();
    let (q1, q2) = q.forward(&obs, &act).unwrap();
    assert_eq!(q1.dims(), &[5]);
    assert_eq!(q2.dims(), &[5]);
    let (q1, q2) = (q1.to_vec1::<f32>().unwrap(), q2.to_vec1::<f32>().unwrap());
    assert!(q1.iter().zip(&q2).all(|(a, b)| a != b), "Q1 {q1:?} and Q2 {q2:?} coincide");
    let names: Vec<&str> = q.params().iter().map(|(n, _)| n).collect();
    assert!(names.iter().all(|n| n.starts_with("q1.") || n.starts_with("q2.")), "{names:?}");
    assert_eq!(names.len(), 12);
    assert!(matches!(q.forward(&obs, &tensor(&[0.0; 5], (5, 1))), Err(HerdError::Shape { .. })));
    assert!(matches!(q.forward(&obs, &tensor(&[0.0; 8], (4, 2))), Err(HerdError::Shape { .. })));

    let bytes = q.to_bytes().unwrap();
    let loaded = TwinQ::from_bytes(&bytes, "mem").unwrap();
    assert_eq!(loaded.to_bytes().unwrap(), bytes);
    assert_eq!(q_values(&loaded), q_values(&q));
}

#[test]
fn target_copy_is_independent_of_the_online_critic() {
    let online = small_q(1);
    let target = online.deep_copy().unwrap();
    let before = q_values(&online);
    assert_eq!(q_values(&target), before);
    // Move the online critic (as an optimiser step would) and the copy stays put…
    online.soft_update_from(&small_q(2), 1.0).unwrap();
    assert_ne!(q_values(&online), before);
    assert_eq!(q_values(&target), before);
    // …and the other way round.
    let online_now = q_values(&online);
    target.soft_update_from(&small_q(3), 0.5).unwrap();
    assert_eq!(q_values(&online), online_now);
    assert_ne!(q_values(&target), before);
}

#[test]
fn polyak_update_moves_the_target_by_tau() {
    let target = small_q(1);
    let online = small_q(2);
    let old: Vec<(String, Vec<f64>)> =
        target.params().iter().map(|(n, v)| (n.to_string(), f64s(v.as_tensor()))).collect();
    let online_before = online.to_bytes().unwrap();
    let tau = 0.005;
    target.soft_update_from(&online, tau).unwrap();
    assert_eq!(online.to_bytes().unwrap(), online_before);
    for (name, old) in old {
        let new = f64s(target.params().get(&name).unwrap().as_tensor());
        let on = f64s(online.params().get(&name).unwrap().as_tensor());
        for ((n, o), x) in new.iter().zip(&old).zip(&on) {
            let want = (1.0 - tau) * o + tau * x;
            assert!((n - want).abs() < 1e-6, "{name}: {n} vs {want}");
        }
    }
    assert!(matches!(target.soft_update_from(&online, 1.5), Err(HerdError::InvalidParameter { .. })));
    let other_shape = TwinQ::new(TwinQSpec { hidden: vec![8], ..TwinQSpec::new(3, 2) }, 0).unwrap();
    assert!(matches!(target.soft_update_from(&other_shape, 0.1), Err(HerdError::Shape { .. })));
}
