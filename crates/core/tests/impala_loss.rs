//! IMPALA's loss ([`impala_loss`]) on a tiny batch whose value is derived by hand, its
//! gradients with respect to the policy logits and the values against central finite
//! differences of an independent plain-f64 evaluation of the formula, the detaching of the
//! V-trace constants, the error contract, and the advantage standardisation.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use candle_core::{D, DType, Device, Tensor, Var};
use herd_core::HerdError;
use herd_core::loss::impala::{
    ImpalaLossInput, ImpalaLossOutput, ImpalaLossParams, impala_loss, standardize_pg_advantages,
};

/// float64 tensor ops against closed forms: only the last bits may differ.
const EXACT: f64 = 1e-12;
/// Central finite differences in float64: truncation error O(h²), rounding error O(ε/h).
const FD_STEP: f64 = 1e-6;
const FD_TOL: f64 = 1e-7;
/// float32 standardisation against the float64 closed form.
const F32_TOL: f64 = 1e-6;

fn close(got: f64, want: f64, tol: f64) -> bool {
    (got - want).abs() <= tol * (1.0 + want.abs())
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

/// The batch: N = 3 steps, 2 actions. Row 0 has logits (0, 0), so π = (½, ½); rows 1 and 2
/// have (ln 3, 0), so π = (¾, ¼). Actions 0, 0, 1.
fn logits() -> [[f64; 2]; 3] {
    [[0.0, 0.0], [3f64.ln(), 0.0], [3f64.ln(), 0.0]]
}
const ACTIONS: [usize; 3] = [0, 0, 1];
const ADVANTAGES: [f64; 3] = [1.0, -2.0, 0.5];
const VALUES: [f64; 3] = [0.5, -1.0, 2.0];
const VS: [f64; 3] = [1.5, -1.0, 1.0];
const PARAMS: ImpalaLossParams = ImpalaLossParams { baseline_coef: 0.5, entropy_coef: 0.1 };

/// The loss straight from its definition, in plain f64 (log-softmax and entropy by hand):
/// −mean A log π(a) + c_b·½·mean (v − V)² − c_e·mean H. Written independently of the tensor
/// code, for the finite differences.
fn reference_loss(logits: &[[f64; 2]; 3], values: &[f64; 3], p: &ImpalaLossParams) -> f64 {
    let n = 3.0;
    let (mut pg, mut base, mut ent) = (0.0, 0.0, 0.0);
    for s in 0..3 {
        let z = logits[s];
        let lse = (z[0].exp() + z[1].exp()).ln();
        let logp = [z[0] - lse, z[1] - lse];
        pg += ADVANTAGES[s] * logp[ACTIONS[s]];
        base += (VS[s] - values[s]).powi(2);
        ent -= logp[0].exp() * logp[0] + logp[1].exp() * logp[1];
    }
    -pg / n + p.baseline_coef * 0.5 * base / n - p.entropy_coef * ent / n
}

/// The tensor loss, with logits and values as variables (and the two V-trace constants too,
/// to see that no gradient reaches them).
struct Run {
    out: ImpalaLossOutput,
    grad_logits: Option<Vec<f64>>,
    grad_values: Option<Vec<f64>>,
    constants_got_gradients: bool,
}

fn run(logits: &[[f64; 2]; 3], values: &[f64; 3], p: &ImpalaLossParams) -> Run {
    let dev = Device::Cpu;
    let z = Var::from_tensor(&Tensor::new(logits, &dev).unwrap()).unwrap();
    let v = Var::from_tensor(&Tensor::new(values, &dev).unwrap()).unwrap();
    let adv = Var::from_tensor(&Tensor::new(&ADVANTAGES, &dev).unwrap()).unwrap();
    let vs = Var::from_tensor(&Tensor::new(&VS, &dev).unwrap()).unwrap();
    let logp_all = candle_nn::ops::log_softmax(z.as_tensor(), D::Minus1).unwrap();
    let a = Tensor::new(&ACTIONS.map(|a| a as u32), &dev).unwrap().unsqueeze(1).unwrap();
    let log_probs = logp_all.gather(&a, 1).unwrap().squeeze(1).unwrap();
    let entropy = (logp_all.exp().unwrap() * &logp_all).unwrap().sum(1).unwrap().neg().unwrap();
    let out = impala_loss(
        &ImpalaLossInput {
            log_probs: &log_probs,
            pg_advantages: adv.as_tensor(),
            vs: vs.as_tensor(),
            values: v.as_tensor(),
            entropy: &entropy,
        },
        p,
    )
    .unwrap();
    let grads = out.loss.backward().unwrap();
    Run {
        grad_logits: grads.get(z.as_tensor()).map(f64s),
        grad_values: grads.get(v.as_tensor()).map(f64s),
        constants_got_gradients: grads.get(adv.as_tensor()).is_some() || grads.get(vs.as_tensor()).is_some(),
        out,
    }
}

fn scalar(t: &Tensor) -> f64 {
    assert_eq!(t.rank(), 0, "a rank-0 loss");
    t.to_scalar::<f64>().unwrap()
}

#[test]
fn the_loss_of_a_tiny_batch_matches_the_hand_derivation() {
    let r = run(&logits(), &VALUES, &PARAMS);
    let (ln2, ln3) = (2f64.ln(), 3f64.ln());
    // log π(a_s) = ln ½, ln ¾, ln ¼ = −ln 2, ln 3 − 2 ln 2, −2 ln 2, so
    // Σ A log π = −ln 2 − 2(ln 3 − 2 ln 2) − ln 2 = 2 ln 2 − 2 ln 3, and
    // policy_loss = −(1/3)(2 ln 2 − 2 ln 3) = (2/3) ln(3/2) ≈ 0.270310.
    let policy = 2.0 / 3.0 * 1.5f64.ln();
    // v − V = (1, 0, −1): ½ · (1 + 0 + 1)/3 = 1/3.
    let baseline = 1.0 / 3.0;
    // H(½, ½) = ln 2; H(¾, ¼) = −¾ ln ¾ − ¼ ln ¼ = 2 ln 2 − ¾ ln 3; mean (5 ln 2 − 1.5 ln 3)/3
    // ≈ 0.605939.
    let entropy = (5.0 * ln2 - 1.5 * ln3) / 3.0;
    // 0.270310 + 0.5·0.333333 − 0.1·0.605939 ≈ 0.376383.
    let total = policy + 0.5 * baseline - 0.1 * entropy;
    assert!(close(scalar(&r.out.policy_loss), policy, EXACT), "{}", scalar(&r.out.policy_loss));
    assert!(close(scalar(&r.out.baseline_loss), baseline, EXACT));
    assert!(close(scalar(&r.out.entropy), entropy, EXACT));
    assert!(close(scalar(&r.out.loss), total, EXACT), "{} vs {total}", scalar(&r.out.loss));
    assert!(close(total, 0.376_382_823_078_857_5, EXACT), "the closed form itself: {total}");
    assert!(close(reference_loss(&logits(), &VALUES, &PARAMS), total, EXACT), "the f64 reference agrees");
    assert!(!r.constants_got_gradients, "the advantages and v_s are detached");
}

#[test]
fn gradients_match_finite_differences_of_the_formula() {
    // With both coefficients positive, and with a zero entropy coefficient (the term then
    // leaves the graph; the others' gradients must stay right).
    for p in [PARAMS, ImpalaLossParams { baseline_coef: 1.0, entropy_coef: 0.0 }] {
        let r = run(&logits(), &VALUES, &p);
        let grad_z = r.grad_logits.expect("no gradient for the logits");
        let grad_v = r.grad_values.expect("no gradient for the values");
        for s in 0..3 {
            for j in 0..2 {
                let (mut up, mut down) = (logits(), logits());
                up[s][j] += FD_STEP;
                down[s][j] -= FD_STEP;
                let fd =
                    (reference_loss(&up, &VALUES, &p) - reference_loss(&down, &VALUES, &p)) / (2.0 * FD_STEP);
                let got = grad_z[s * 2 + j];
                assert!(close(got, fd, FD_TOL), "{p:?}: ∂L/∂z[{s}][{j}] = {got}, finite differences {fd}");
            }
            let (mut up, mut down) = (VALUES, VALUES);
            up[s] += FD_STEP;
            down[s] -= FD_STEP;
            let fd =
                (reference_loss(&logits(), &up, &p) - reference_loss(&logits(), &down, &p)) / (2.0 * FD_STEP);
            assert!(
                close(grad_v[s], fd, FD_TOL),
                "{p:?}: ∂L/∂V[{s}] = {}, finite differences {fd}",
                grad_v[s]
            );
            // By hand: ∂L/∂V_s = c_b (V_s − v_s)/N.
            let hand = p.baseline_coef * (VALUES[s] - VS[s]) / 3.0;
            assert!(close(grad_v[s], hand, EXACT), "{p:?}: ∂L/∂V[{s}] = {} vs {hand}", grad_v[s]);
        }
    }
}

#[test]
fn bad_shapes_dtypes_and_coefficients_are_errors() {
    let dev = Device::Cpu;
    let t3 = Tensor::new(&[0.1f64, 0.2, 0.3], &dev).unwrap();
    let t2 = Tensor::new(&[0.1f64, 0.2], &dev).unwrap();
    let empty = Tensor::new(&[] as &[f64], &dev).unwrap();
    let matrix = Tensor::new(&[[0.1f64, 0.2, 0.3]], &dev).unwrap();
    let t3_f32 = t3.to_dtype(DType::F32).unwrap();
    let ints = Tensor::new(&[1i64, 2, 3], &dev).unwrap();
    let input =
        |log_probs, values| ImpalaLossInput { log_probs, pg_advantages: &t3, vs: &t3, values, entropy: &t3 };
    assert!(impala_loss(&input(&t3, &t3), &PARAMS).is_ok());
    for (lp, v) in [(&t3, &t2), (&t2, &t3), (&matrix, &t3), (&t3, &matrix), (&t3, &t3_f32), (&ints, &t3)] {
        assert!(
            matches!(impala_loss(&input(lp, v), &PARAMS), Err(HerdError::Shape { op: "impala_loss", .. })),
            "{:?} and {:?}",
            lp.dims(),
            v.dims()
        );
    }
    let e = ImpalaLossInput {
        log_probs: &empty,
        pg_advantages: &empty,
        vs: &empty,
        values: &empty,
        entropy: &empty,
    };
    assert!(matches!(impala_loss(&e, &PARAMS), Err(HerdError::Shape { .. })), "an empty batch");
    for p in [
        ImpalaLossParams { baseline_coef: -0.5, ..PARAMS },
        ImpalaLossParams { entropy_coef: f64::NAN, ..PARAMS },
        ImpalaLossParams { baseline_coef: f64::INFINITY, ..PARAMS },
    ] {
        assert!(
            matches!(impala_loss(&input(&t3, &t3), &p), Err(HerdError::InvalidParameter { .. })),
            "{p:?}"
        );
    }
}

#[test]
fn standardised_advantages_have_mean_zero_and_unbiased_std_one() {
    // A = (1, 2, 3, 6): mean 3, deviations (−2, −1, 0, 3), Σ² = 14, unbiased var 14/3.
    let std = (14.0f64 / 3.0).sqrt();
    let want: Vec<f64> = [-2.0, -1.0, 0.0, 3.0].iter().map(|d| d / (std + 1e-8)).collect();
    let mut a64 = [1.0f64, 2.0, 3.0, 6.0];
    standardize_pg_advantages(&mut a64).unwrap();
    let mut a32 = [1.0f32, 2.0, 3.0, 6.0];
    standardize_pg_advantages(&mut a32).unwrap();
    for i in 0..4 {
        assert!(close(a64[i], want[i], EXACT), "{i}: {} vs {}", a64[i], want[i]);
        assert!(close(a32[i] as f64, want[i], F32_TOL), "{i}: {} vs {}", a32[i], want[i]);
    }
    assert!(matches!(standardize_pg_advantages(&mut [1.0f32]), Err(HerdError::Shape { .. })));
    assert!(matches!(standardize_pg_advantages::<f64>(&mut []), Err(HerdError::Shape { .. })));
}
