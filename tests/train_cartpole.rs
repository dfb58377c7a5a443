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
