//! The trainer driven in-process, without a socket: rollouts in, updates, weights versions,
//! counters, checkpoints and the summary out.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::sync::atomic::Ordering;

use herd_core::HerdRng;
use herd_core::env::vec_env::VecEnv;
use herd_core::rollout::random_rollout;
use herd_learner::config::TrainConfig;
use herd_learner::trainer::state::RunState;
use herd_learner::trainer::{Progress, Publisher, Shared, Trainer, checkpoint};
use herd_wire::pb;
use rand::SeedableRng;

const PRESET: &str = include_str!("../../../configs/cartpole-impala.toml");

struct Setup {
    trainer: Trainer,
    shared: Arc<Shared>,
    weights: tokio::sync::watch::Receiver<Arc<pb::Weights>>,
    run_dir: std::path::PathBuf,
    cfg: TrainConfig,
}

fn setup(name: &str, overrides: &[&str]) -> Setup {
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    let cfg = TrainConfig::parse(PRESET, &overrides).unwrap();
    let run_dir = std::env::temp_dir().join(format!("herd-trainer-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&run_dir);
    std::fs::create_dir_all(&run_dir).unwrap();
    let algo = herd_learner::algorithm::build(&cfg).unwrap();
    let state = RunState { weights_version: 1, ..Default::default() };
    let shared =
        Arc::new(Shared::new(&cfg.env_id, cfg.algo.name(), cfg.learner.max_policy_lag, state, Vec::new()));
    let (publisher, weights) = Publisher::new(pb::Weights::new(1, algo.actor_weights().unwrap()));
    let trainer = Trainer::new(algo, shared.clone(), publisher, cfg.clone(), run_dir.clone()).unwrap();
    Setup { trainer, shared, weights, run_dir, cfg }
}

#[test]
fn rollouts_become_updates_weights_and_a_final_checkpoint() {
    let mut s = setup("basic", &["total_env_steps=4096", "impala.batch_rollouts=2"]);
    let (t, b) = (s.cfg.actors.unroll_length as usize, s.cfg.actors.num_envs as usize);
    let mut venv = VecEnv::make(&s.cfg.env_id, b, 5, 1).unwrap();
    let mut rng = HerdRng::seed_from_u64(5);
    let per_rollout = (t * b) as u64;
    let mut fed = 0;
    loop {
        let mut r = random_rollout(&mut venv, t, &mut rng, fed).unwrap();
        r.policy_version = s.shared.weights_version.load(Ordering::Acquire);
        fed += 1;
        if s.trainer.on_rollout(r, 0).unwrap() == Progress::BudgetReached {
            break;
        }
        assert!(fed < 100, "the budget was never reached");
    }
    assert_eq!(fed, 4096 / per_rollout, "the budget is counted in trained environment steps");
    {
        let st = s.shared.snapshot();
        assert_eq!(st.env_steps, 4096);
        assert_eq!(st.rollouts_trained, fed);
        assert_eq!(st.updates, fed / 2, "one update per batch_rollouts = 2 rollouts");
        assert!(st.episodes > 0 && st.recent_returns.iter().all(|r| r.is_finite()));
        // A version per update plus the first.
        assert_eq!(st.weights_version, 1 + fed / 2);
    }
    assert!(s.shared.budget_reached.load(Ordering::Acquire));
    let w = s.weights.borrow_and_update().clone();
    assert_eq!(w.version, 1 + fed / 2);
    assert!(w.run_finished && w.checksum_ok());
    let summary = s.trainer.finish().unwrap();
    assert_eq!((summary.env_steps, summary.updates, summary.rollouts_trained), (4096, fed / 2, fed));
    assert!(s.run_dir.join("summary.json").exists());
    let newest = checkpoint::list(&s.run_dir).unwrap().pop().unwrap();
    let c = checkpoint::read(&newest).unwrap();
    assert_eq!(c.state.updates, fed / 2);
    assert!(c.files.contains_key("policy.safetensors") && c.files.contains_key("optimizer.safetensors"));
    let _ = std::fs::remove_dir_all(&s.run_dir);
}

#[test]
fn a_rollout_too_many_versions_old_is_dropped_as_stale_and_not_trained() {
    let mut s = setup("stale", &["learner.max_policy_lag=2"]);
    let (t, b) = (s.cfg.actors.unroll_length as usize, s.cfg.actors.num_envs as usize);
    let mut venv = VecEnv::make(&s.cfg.env_id, b, 5, 1).unwrap();
    let mut rng = HerdRng::seed_from_u64(5);
    // Three updates move the weights to version 4; a rollout of version 1 is then 3 behind.
    for i in 0..3 {
        let mut r = random_rollout(&mut venv, t, &mut rng, i).unwrap();
        r.policy_version = s.shared.weights_version.load(Ordering::Acquire);
        s.trainer.on_rollout(r, 0).unwrap();
    }
    assert_eq!(s.shared.weights_version.load(Ordering::Acquire), 4);
    let mut old = random_rollout(&mut venv, t, &mut rng, 3).unwrap();
    old.policy_version = 1;
    s.trainer.on_rollout(old, 0).unwrap();
    let st = s.shared.snapshot();
    assert_eq!(st.rollouts_trained, 3);
    assert_eq!(st.rejected.get("stale"), Some(&1));
    assert_eq!(st.env_steps, 3 * (t * b) as u64);
    drop(s.trainer);
    let _ = std::fs::remove_dir_all(&s.run_dir);
}
