//! The time-limit bootstrap of the V-trace users ([`bootstrap_truncated`]) on a hand-made
//! batch, its error contract, and its agreement with GAE's own handling of truncation: on
//! policy with λ = 1, V-trace over the folded rewards gives GAE(λ = 1)'s returns.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use herd_core::HerdError;
use herd_core::advantage::gae::{GaeInput, GaeParams, gae_alloc};
use herd_core::advantage::truncation::{TruncationInput, TruncationParams, bootstrap_truncated};
use herd_core::advantage::vtrace::{VTraceInput, VTraceParams, vtrace_alloc};

/// Two float64 recursions over the same returns, summed in different orders.
const RECURSION_TOL: f64 = 1e-12;

#[test]
fn only_truncated_not_terminated_steps_change() {
    // T = 3, B = 2, row-major: step s of environment j at 2s + j.
    //   index:        0      1      2      3      4      5
    let terminated = [false, false, true, false, false, true];
    let truncated = [false, true, true, true, false, false];
    // Truncated only at 1 and 3; at 2 the episode both terminated and hit the limit, so it
    // is terminal. NaN where the final values must not be read.
    let truncated_only: Vec<bool> = terminated.iter().zip(&truncated).map(|(&te, &tr)| tr && !te).collect();
    assert_eq!(truncated_only, [false, true, false, true, false, false]);
    let final_values = [f64::NAN, 10.0, f64::NAN, -20.0, f64::NAN, f64::NAN];
    let mut rewards = [1.0, 2.0, 3.0, 4.0, -0.0, 6.0];
    let input = TruncationInput { truncated_only: &truncated_only, final_values: &final_values };
    bootstrap_truncated(&mut rewards, &input, &TruncationParams { gamma: 0.5 }).unwrap();
    // 2 + 0.5·10 = 7 and 4 + 0.5·(−20) = −6; the others unchanged, bit for bit (−0 stays −0).
    assert_eq!(rewards[..4], [1.0, 7.0, 3.0, -6.0]);
    assert!(rewards[4] == 0.0 && rewards[4].is_sign_negative());
    assert_eq!(rewards[5], 6.0);

    // f32 and γ = 0: nothing is added.
    let mut r32 = [1.5f32, 2.5];
    let v32 = [3.0f32, 4.0];
    let input = TruncationInput { truncated_only: &[true, false], final_values: &v32 };
    bootstrap_truncated(&mut r32, &input, &TruncationParams { gamma: 0.0 }).unwrap();
    assert_eq!(r32, [1.5, 2.5]);
}

#[test]
fn mismatched_lengths_and_a_discount_outside_the_unit_interval_are_errors() {
    let mut rewards = [1.0f64, 2.0];
    let flags = [true, false];
    let ok = TruncationInput { truncated_only: &flags, final_values: &[0.0, 0.0] };
    let short = TruncationInput { truncated_only: &flags, final_values: &[0.0] };
    let few_flags = TruncationInput { truncated_only: &[true], final_values: &[0.0, 0.0] };
    let g = TruncationParams { gamma: 0.9 };
    for input in [short, few_flags] {
        assert!(matches!(
            bootstrap_truncated(&mut rewards, &input, &g),
            Err(HerdError::Shape { op: "bootstrap_truncated", .. })
        ));
    }
    for gamma in [1.5, -0.1, f64::NAN] {
        assert!(matches!(
            bootstrap_truncated(&mut rewards, &ok, &TruncationParams { gamma }),
            Err(HerdError::InvalidParameter { name: "gamma", .. })
        ));
    }
    assert_eq!(rewards, [1.0, 2.0], "an error leaves the rewards untouched");
}

#[test]
fn vtrace_over_folded_rewards_matches_gae_on_policy_with_lambda_one() {
    // T = 4, B = 2 with a truncation (env 0, step 1), a termination (env 1, step 2) and a step
    // that did both (env 0, step 3).
    let (t, b, gamma) = (4, 2, 0.9);
    let rewards = [0.5, -1.0, 1.0, 2.0, -0.5, 0.25, 3.0, 1.5];
    let values = [0.1, 0.2, -0.3, 0.4, 0.5, -0.6, 0.7, 0.8];
    let last = [1.1, -1.2];
    let terminated = [false, false, false, false, false, true, true, false];
    let truncated = [false, false, true, false, false, false, true, false];
    let terminal_values = [0.0, 0.0, 2.5, 0.0, 0.0, 0.0, 9.0, 0.0];

    let g = gae_alloc(
        &GaeInput {
            rewards: &rewards,
            values: &values,
            terminated: &terminated,
            truncated: &truncated,
            terminal_values: &terminal_values,
            last_value: &last,
            t,
            b,
        },
        &GaeParams { gamma, lambda: 1.0 },
    )
    .unwrap();

    let truncated_only: Vec<bool> = terminated.iter().zip(&truncated).map(|(&te, &tr)| tr && !te).collect();
    let mut folded = rewards;
    let input = TruncationInput { truncated_only: &truncated_only, final_values: &terminal_values };
    bootstrap_truncated(&mut folded, &input, &TruncationParams { gamma }).unwrap();
    let discounts: Vec<f64> =
        terminated.iter().zip(&truncated).map(|(&te, &tr)| if te || tr { 0.0 } else { gamma }).collect();
    let v = vtrace_alloc(
        &VTraceInput {
            log_rhos: &[0.0; 8],
            discounts: &discounts,
            rewards: &folded,
            values: &values,
            bootstrap_value: &last,
            t,
            b,
        },
        &VTraceParams::default(),
    )
    .unwrap();
    for i in 0..t * b {
        assert!(
            (v.vs[i] - g.returns[i]).abs() <= RECURSION_TOL,
            "step {i}: V-trace v_s = {}, GAE return = {}",
            v.vs[i],
            g.returns[i]
        );
    }
    // By hand, env 0 step 1 (index 2, truncated): r = 1 and V(final) = 2.5, and the trace is
    // cut there, so v = 1 + 0.9·2.5 = 3.25.
    assert!((v.vs[2] - 3.25).abs() <= RECURSION_TOL, "{}", v.vs[2]);
}
