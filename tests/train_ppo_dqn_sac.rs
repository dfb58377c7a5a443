//! PPO, DQN and SAC through real learner and actor processes over gRPC on 127.0.0.1, each
//! with its preset and a fixed seed: CartPole-v1 solved by ppo and by dqn within the preset's
//! step budget, Pendulum-v1 with sac improved far past a random policy (about −1200) within
//! 8 000 steps (a full 5-seed solve is `herd bench learning`, not a test), and
//! MountainCarContinuous-v0 solved (90) by sac with pink exploration noise within 30 000 steps,
//! and the recurrent (LSTM) PPO presets solving CartPoleNoVel-v1 and PendulumNoVel-v1, the
//! velocity-masked tasks a memoryless policy cannot solve; and IMPALA learning MinAtar
//! Breakout and Space Invaders from their images (byte observations, the MinAtar CNN).
//!
//! The runs use deterministic mode (one actor in lockstep with the learner), so each outcome
//! is the same on every run whatever the machine's load; with free-running actors the result
//! depends on which weights the actors happened to act with.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::*;
use std::time::Duration;

/// A preset in deterministic mode (one actor in lockstep), then `herd eval` of its policy.
fn train(name: &str, preset: &str, extra: &str) -> serde_json::Value {
    run_preset(
        name,
        preset,
        &format!("{extra}\n[actors]\ncount = 1\n[learner]\ndeterministic = true\n"),
        true,
    )
}

/// Runs a preset with `extra` merged into it, with as many actors as it asks for, and
/// returns its `summary.json` (after checking its rollout counts).
fn run_preset(name: &str, preset: &str, extra: &str, eval: bool) -> serde_json::Value {
    let dir = temp_dir(name);
    let cfg = config_from(&dir, preset, extra);
    let run = dir.join("run");
    let (mut learner, url) = start_learner(&cfg, &run, "127.0.0.1:0", &[], &[]);
    let count: u32 = toml::from_str::<toml::Table>(&std::fs::read_to_string(&cfg).unwrap()).unwrap()["actors"]
        ["count"]
        .as_integer()
        .unwrap() as u32;
    let _actors: Vec<Proc> = (0..count).map(|_| start_actor(&url, &[])).collect();
    let status = learner.wait_exit(Duration::from_secs(300)).expect("the learner finishes its budget");
    assert!(status.success(), "learner exit status {status}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("summary.json")).unwrap()).unwrap();
    if eval {
        // `herd eval` runs the saved policy, whatever its kind.
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_herd"))
            .args(["eval", run.to_str().unwrap(), "--episodes", "3"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let _ = std::fs::remove_dir_all(&dir);
    check_counts(&summary);
    summary
}

/// Every accepted rollout was trained on, dropped with a counted reason, or was still queued
/// when the budget ran out (the queue holds at most a few). `rejected` also counts what the
/// boundary refused before accepting anything (a failed stream, a stale rollout), so it
/// bounds the accepted rollouts dropped from above: trained ≤ accepted, and at most a few
/// accepted rollouts are neither trained nor counted.
fn check_counts(s: &serde_json::Value) {
    let accepted = s["rollouts_accepted"].as_u64().unwrap();
    let trained = s["rollouts_trained"].as_u64().unwrap();
    let dropped: u64 = s["rejected"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert!(trained > 0 && trained <= accepted, "{s}");
    assert!(accepted.saturating_sub(trained + dropped) <= 8, "rollouts unaccounted for: {s}");
}

#[test]
fn ppo_solves_cartpole() {
    let s = train("ppo", "cartpole-ppo", "seed = 2\n");
    assert_eq!(s["algo"], "ppo");
    assert_eq!(s["solved"], true, "not solved: {s}");
    assert!(s["solved_at_env_steps"].as_u64().unwrap() <= 300_000, "{s}");
}

#[test]
fn dqn_solves_cartpole() {
    let s = train("dqn", "cartpole-dqn", "seed = 3\n");
    assert_eq!(s["algo"], "dqn");
    assert_eq!(s["solved"], true, "not solved: {s}");
    assert!(s["solved_at_env_steps"].as_u64().unwrap() <= 50_000, "{s}");
}

#[test]
fn sac_improves_pendulum_far_past_random() {
    let s = train("sac", "pendulum-sac", "seed = 2\ntotal_env_steps = 8000\n");
    assert_eq!(s["algo"], "sac");
    let ret = s["final_mean_return"].as_f64().unwrap();
    assert!(ret > -500.0, "mean of the last 20 returns after 8 000 steps: {ret} (random: about −1200)");
}

#[test]
fn sac_with_pink_noise_solves_mountaincar_continuous() {
    // White noise never finds the goal here (final return ≈ 0, see BENCHMARKS.md); pink does.
    let s = train("sac-mcc", "mountaincarcontinuous-sac", "seed = 1\ntotal_env_steps = 30000\n");
    assert_eq!(s["algo"], "sac");
    assert_eq!(s["solved"], true, "not solved: {s}");
    assert!(s["solved_at_env_steps"].as_u64().unwrap() <= 30_000, "{s}");
}

/// Sync PPO with two free-running actors: each brings its share of the batch and then waits
/// for the update (on-policy waiting), so almost nothing arrives too late to train on.
#[test]
fn sync_ppo_actors_wait_for_the_update_instead_of_going_stale() {
    let s = run_preset("ppo-wait", "cartpole-ppo", "total_env_steps = 40000\n[actors]\ncount = 2\n", false);
    let accepted = s["rollouts_accepted"].as_u64().unwrap();
    let stale = s["rejected"].get("stale").and_then(|v| v.as_u64()).unwrap_or(0);
    // Without the wait, 542 of 664 were stale (measured on CartPole, 60 k steps, 2 actors).
    assert!(stale * 10 <= accepted, "{stale} of {accepted} rollouts stale: {s}");
}

/// A recurrent preset in deterministic mode with its 8 environments on the one actor.
fn train_recurrent(name: &str, preset: &str) -> serde_json::Value {
    run_preset(
        name,
        preset,
        "seed = 1\n[actors]\ncount = 1\nnum_envs = 8\n[learner]\ndeterministic = true\n",
        true,
    )
}

/// CartPole without its velocities: the LSTM preset solves it (a memoryless policy cannot:
/// the same run with a 64-64 MLP ends far below 475, BENCHMARKS.md "Recurrent policies").
#[test]
fn recurrent_ppo_solves_cartpole_without_velocities() {
    let s = train_recurrent("ppo-lstm-cartpole", "cartpolenovel-ppo-lstm");
    assert_eq!((&s["algo"], &s["env_id"]), (&"ppo".into(), &"CartPoleNoVel-v1".into()));
    assert_eq!(s["solved"], true, "not solved: {s}");
    assert!(s["solved_at_env_steps"].as_u64().unwrap() <= 200_000, "{s}");
}

/// Pendulum without its angular velocity: the LSTM preset reaches −200.
#[test]
fn recurrent_ppo_solves_pendulum_without_velocity() {
    let s = train_recurrent("ppo-lstm-pendulum", "pendulumnovel-ppo-lstm");
    assert_eq!(s["env_id"], "PendulumNoVel-v1");
    assert_eq!(s["solved"], true, "not solved: {s}");
    assert!(s["solved_at_env_steps"].as_u64().unwrap() <= 300_000, "{s}");
}

/// A MinAtar preset (native game, byte observations, the MinAtar CNN) in deterministic mode
/// with a short budget: its final mean return (the last 20 episodes) must clear `min_return`,
/// far above a uniformly random policy. Random play of the `minatar` package's `-v1` ids
/// (1 000 episodes each, sticky actions on) scores Breakout 0.38 (standard deviation 0.67) and
/// Space Invaders 4.1 (3.2), so the standard error of a 20-episode mean is 0.15 and 0.72: the
/// thresholds below are 11 and 4.7 standard errors above random.
fn train_minatar(name: &str, preset: &str, steps: u64, min_return: f64) {
    let s = train(name, preset, &format!("seed = 1\ntotal_env_steps = {steps}\n"));
    let ret = s["final_mean_return"].as_f64().unwrap();
    assert!(ret >= min_return, "{preset}: final mean return {ret} < {min_return} after {steps} steps: {s}");
}

/// 2.6 at 86 k steps and 3.8 at 180 k in this mode (the 2 M-step preset: BENCHMARKS.md).
#[test]
fn impala_learns_minatar_breakout_from_pixels() {
    train_minatar("minatar-breakout", "minatar-breakout-impala", 150_000, 2.0);
}

/// 8.3 after 150 k steps in this mode.
#[test]
fn impala_learns_minatar_space_invaders_from_pixels() {
    train_minatar("minatar-spaceinvaders", "minatar-spaceinvaders-impala", 150_000, 7.5);
}
