//! Deterministic mode (`learner.deterministic`, one actor that waits for each new weights
//! version), for impala, ppo, dqn and sac, and recurrent (LSTM) impala and ppo, through real
//! learner and actor processes:
//!
//! - the same seed gives bit-identical checkpoints (parameters, optimiser, replay buffer, RNG);
//! - a learner killed with `kill -9` and resumed from its checkpoint ends with exactly the
//!   files of an uninterrupted run (the actor gets its saved state back at `Join`);
//! - a checkpoint loaded and written again is byte-identical.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use common::*;

/// Runs a learner and one actor to the end of the budget; with `kill_at`, kills the learner
/// (SIGKILL) once it has trained that many steps and holds a checkpoint, and resumes it.
fn run(cfg: &Path, run_dir: &Path, kill_at: Option<u64>) {
    let listen = format!("127.0.0.1:{}", free_port());
    let (mut learner, url) = start_learner(cfg, run_dir, &listen, &[], &[]);
    let mut actor = start_actor(&url, &[]);
    if let Some(at) = kill_at {
        let rt = rt();
        let mut c = client(&rt, &url);
        // Polled every millisecond, not wait_for's 50: on a fast machine these short runs pass
        // from the kill point to their end in less than 50 ms.
        let (every, timeout) = (Duration::from_millis(1), Duration::from_secs(120));
        wait_for_every(every, timeout, "training past the kill point with a checkpoint", || {
            let s = status(&rt, &mut c);
            assert!(!s.finished, "the run finished before the kill point; raise the budget");
            s.env_steps >= at && herd_learner::trainer::checkpoint::list(run_dir).unwrap().len() >= 2
        });
        learner.0.kill().unwrap();
        learner.0.wait().unwrap();
        let (l2, _) = start_learner(cfg, run_dir, &listen, &["--resume"], &[]);
        learner = l2;
    }
    assert!(learner.wait_exit(Duration::from_secs(240)).is_some_and(|s| s.success()), "the learner failed");
    assert!(actor.wait_exit(Duration::from_secs(30)).is_some(), "the actor did not stop at the end");
}

/// Every file of the newest checkpoint but `state.json` (wall-clock seconds differ) and
/// `manifest.json` (it holds `state.json`'s checksum; `checkpoint::read` checks it).
fn final_files(run_dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let dir = herd_learner::trainer::checkpoint::list(run_dir).unwrap().pop().unwrap();
    std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap() != "state.json" && p.file_name().unwrap() != "manifest.json")
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect()
}

fn assert_same(a: &BTreeMap<String, Vec<u8>>, b: &BTreeMap<String, Vec<u8>>, what: &str) {
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>(), "{what}: different files");
    for (name, bytes) in a {
        assert!(bytes == &b[name], "{what}: {name} differs");
    }
}

/// Loads the newest checkpoint of `run_dir` into a fresh learner and writes it again.
fn rewrite_is_identical(run_dir: &Path, out: &Path) {
    let dir = herd_learner::trainer::checkpoint::list(run_dir).unwrap().pop().unwrap();
    let toml = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let cfg = herd_learner::config::TrainConfig::parse(&toml, &[]).unwrap();
    let contents = herd_learner::trainer::checkpoint::read(&dir).unwrap();
    let mut algo = herd_learner::algorithm::build(&cfg).unwrap();
    algo.load(&contents.files, "test").unwrap();
    let again = herd_learner::trainer::checkpoint::write(
        out,
        &algo.save().unwrap(),
        &contents.state,
        &contents.actor_state,
        &toml,
        1,
    )
    .unwrap();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let p = entry.unwrap().path();
        let name = p.file_name().unwrap();
        assert!(
            std::fs::read(&p).unwrap() == std::fs::read(again.join(name)).unwrap(),
            "{name:?} changed when loaded and written again"
        );
    }
}

fn check(name: &str, preset: &str, extra: &str, kill_at: u64) {
    let dir = temp_dir(&format!("det-{name}"));
    let cfg = config_from(
        &dir,
        preset,
        &format!(
            "{extra}\n[actors]\ncount = 1\n[learner]\ndeterministic = true\ncheckpoint_every_seconds = 0.01\nkeep_checkpoints = 2\n"
        ),
    );
    run(&cfg, &dir.join("a"), None);
    run(&cfg, &dir.join("b"), None);
    let a = final_files(&dir.join("a"));
    assert!(a.contains_key("policy.safetensors") && a.contains_key("actor_state.json"));
    assert_same(&a, &final_files(&dir.join("b")), &format!("{name}: two runs of one seed"));
    run(&cfg, &dir.join("c"), Some(kill_at));
    assert_same(&a, &final_files(&dir.join("c")), &format!("{name}: killed and resumed"));
    rewrite_is_identical(&dir.join("a"), &dir.join("rewrite"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn impala_is_deterministic_and_resumes_exactly() {
    check("impala", "cartpole-impala", "total_env_steps = 60000", 20_000);
}

#[test]
fn ppo_is_deterministic_and_resumes_exactly() {
    check("ppo", "cartpole-ppo", "total_env_steps = 40000", 15_000);
}

#[test]
fn dqn_is_deterministic_and_resumes_exactly() {
    check(
        "dqn",
        "cartpole-dqn",
        "total_env_steps = 4000\n[dqn]\nhidden = [64, 64]\n[replay]\nlearning_starts = 500",
        2_000,
    );
}

/// The convolutional torso (MinAtar's network, its fused convolution ops) under IMPALA.
#[test]
fn conv_impala_is_deterministic_and_resumes_exactly() {
    check("impala-minatar", "minatar-breakout-impala", "total_env_steps = 12000", 5_000);
}

/// The convolutional Q-network on byte images from prioritised replay.
#[test]
fn conv_dqn_is_deterministic_and_resumes_exactly() {
    check(
        "dqn-minatar",
        "minatar-breakout-dqn",
        "total_env_steps = 2400\n[replay]\nlearning_starts = 800\nbatch_size = 32",
        1_600,
    );
}

#[test]
fn sac_is_deterministic_and_resumes_exactly() {
    check(
        "sac",
        "pendulum-sac",
        "total_env_steps = 2400\n[replay]\nlearning_starts = 400\nbatch_size = 64",
        1_200,
    );
}

/// Pink exploration noise: the generator's state travels in the actor snapshot, so a resumed
/// actor continues the same noise. The kill falls after the (pink-driven) warm-up.
#[test]
fn sac_with_pink_noise_is_deterministic_and_resumes_exactly() {
    check(
        "sac-pink",
        "mountaincarcontinuous-sac",
        "total_env_steps = 2400\n[sac]\naction_noise = \"pink\"\n[replay]\nlearning_starts = 800\nbatch_size = 64",
        1_600,
    );
}

/// A recurrent policy: the actors' LSTM state travels in the actor snapshot, so a resumed
/// actor carries on from the state it had, and the run's files match an uninterrupted one.
#[test]
fn recurrent_impala_is_deterministic_and_resumes_exactly() {
    check(
        "impala-lstm",
        "cartpole-impala",
        "env_id = \"CartPoleNoVel-v1\"\ntotal_env_steps = 30000\n[policy]\nhidden = [32]\nrecurrent = { kind = \"lstm\", hidden = 16 }\n[impala]\nnormalize_observations = true",
        12_000,
    );
}

#[test]
fn recurrent_ppo_is_deterministic_and_resumes_exactly() {
    check("ppo-lstm", "pendulumnovel-ppo-lstm", "total_env_steps = 12000\n[ppo]\nepochs = 2", 5_000);
}

/// PPO's reward scaling keeps a running return per actor: the resumed actor continues as the
/// same actor (deterministic mode has one, always actor 0), so the scaling carries on exactly.
#[test]
fn ppo_with_normalised_observations_and_rewards_resumes_exactly() {
    check("ppo-pendulum", "pendulum-ppo", "total_env_steps = 12000\n[ppo]\nepochs = 2", 5_000);
}
