//! The learner binary and an actor binary, separate processes over real gRPC on 127.0.0.1,
//! train CartPole-v1 to `solved` (mean of the last 20 episodes ≥ 475) within the preset's step
//! budget. Deterministic mode (the actor in lockstep with the learner) makes the outcome the
//! same on every run, whatever the machine's load; free-running actors (two of them in
//! `actor_crash` and `learner_resume`) train the same code path, but whether a given seed
//! reaches 475 within the budget then depends on timing.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::*;
use std::time::Duration;

#[test]
fn learner_and_an_actor_solve_cartpole() {
    let dir = temp_dir("train");
    // The preset (800 k steps), seed 3.
    let cfg = config(&dir, "seed = 3\n[actors]\ncount = 1\n[learner]\ndeterministic = true\n");
    let run = dir.join("run");
    let (mut learner, url) = start_learner(&cfg, &run, "127.0.0.1:0", &[], &[]);
    let _a = start_actor(&url, &[]);
    let status = learner.wait_exit(Duration::from_secs(400)).expect("the learner finishes its budget");
    assert!(status.success(), "learner exit status {status}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("summary.json")).unwrap()).unwrap();
    assert!(summary["env_steps"].as_u64().unwrap() >= 800_000);
    assert_eq!(summary["solved"], true, "not solved within 800k steps: {summary}");
    assert!(summary["solved_at_env_steps"].as_u64().unwrap() <= 800_000);
    // The run directory has what the README promises.
    for f in ["config.toml", "metrics.csv", "summary.json"] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    assert!(!herd_learner::trainer::checkpoint::list(&run).unwrap().is_empty());
    let tb = std::fs::read_dir(run.join("tensorboard")).unwrap().next().unwrap().unwrap().path();
    let scalars = herd_learner::telemetry::tensorboard::read_scalars(&tb).unwrap();
    assert!(scalars.iter().any(|(tag, _, _)| tag == "charts/episodic_return"));
    // `herd eval` on the run directory: deterministic episodes of the newest checkpoint.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_herd"))
        .args(["eval", run.to_str().unwrap(), "--episodes", "5"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.starts_with("CartPole-v1: ") && text.contains(" ± ") && text.contains("over 5 episodes"),
        "{text}"
    );
    let mean: f64 = text["CartPole-v1: ".len()..].split(' ').next().unwrap().parse().unwrap();
    assert!((8.0..=500.0).contains(&mean), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The children of process `pid` (Linux: `/proc/PID/task/PID/children`).
fn children_of(pid: u32) -> Vec<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
        .unwrap_or_default()
        .split_whitespace()
        .filter_map(|p| p.parse().ok())
        .collect()
}

/// Whether `pid` is a process that has not exited (a zombie has exited).
fn running(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|s| s.rsplit(')').next().is_some_and(|rest| !rest.trim_start().starts_with('Z')))
}

/// SIGTERM to `herd train` stops its learner (which writes its final checkpoint and summary)
/// and its actors: nothing outlives the command.
#[test]
fn sigterm_to_herd_train_stops_the_learner_and_the_actors() {
    let dir = temp_dir("train-sigterm");
    let run = dir.join("run");
    // A learning rate that cannot learn: the run stays unsolved whenever the signal comes
    // (the preset solves CartPole in under two seconds, before metrics.csv may have 3 lines).
    let cfg = config(&dir, "total_env_steps = 1000000000\n[impala]\nlr = 1e-12\n");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_herd"))
        .args(["train", cfg.to_str().unwrap(), "--quiet", "--run-dir", run.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut train = Proc(child);
    wait_for(Duration::from_secs(60), "the learner and both actors, training", || {
        children_of(pid).len() == 3
            && std::fs::read_to_string(run.join("metrics.csv")).is_ok_and(|m| m.lines().count() >= 3)
    });
    let roles = children_of(pid);
    train.sigterm();
    let status = train.wait_exit(Duration::from_secs(30)).expect("herd train exits after SIGTERM");
    assert_eq!(status.code(), Some(2), "an unsolved, interrupted run exits with 2");
    assert!(run.join("summary.json").exists(), "the learner wrote its summary");
    assert!(!herd_learner::trainer::checkpoint::list(&run).unwrap().is_empty(), "a final checkpoint");
    for r in roles {
        assert!(!running(r), "process {r} of the run outlived herd train");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
