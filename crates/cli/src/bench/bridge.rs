//! `herd bench bridge`: Gymnasium's CartPole-v1 through the Python bridge against Gymnasium's
//! own `SyncVectorEnv` loop, in one sitting, at N = 1, 16, 256 — with random actions
//! (`herd_actor::python::bench_bridge`), and with herd's policy choosing the actions (one
//! batched forward pass per vectorised step), next to the native CartPole-v1 with the same
//! policy. End-to-end SPS and time to solve: `herd bench learning --presets
//! cartpole-impala,gym-cartpole-impala`.

use anyhow::Result;
use herd_actor::python::{GymOptions, bench_bridge};
use herd_core::env::{EnvRegistry, VecEnvOptions, VectorEnv};
use herd_core::policy::{ActBatch, Behaviour, Exploration, PolicySpec};
use herd_core::{Actions, ActorCritic, HerdRng, Space};
use rand::SeedableRng;
use serde_json::json;

use super::BenchOptions;
use super::micro::Measurement;

const SIZES: [usize; 3] = [1, 16, 256];

pub(crate) fn bench_bridge_suite(opts: &BenchOptions, emit: &mut impl FnMut(Measurement)) -> Result<()> {
    let gym = GymOptions { venv: std::env::var_os("VIRTUAL_ENV").map(Into::into), ..Default::default() };
    let rounds = opts.repeats.max(1);
    let env_steps = ((opts.repeat_seconds * 100_000.0) as usize).max(2_000);
    let bench = bench_bridge("gym:CartPole-v1", &gym, &SIZES, env_steps, rounds)?;
    for r in &bench.rows {
        for (name, value) in [
            ("random/bridge", r.bridge_env_steps_per_s),
            ("random/gymnasium-syncvectorenv", r.gymnasium_env_steps_per_s),
        ] {
            emit(Measurement::single(
                "bridge",
                name,
                json!({ "env": "CartPole-v1", "n": r.num_envs }),
                value,
                "steps/s",
                rounds,
            ));
        }
        emit(Measurement::single(
            "bridge",
            "random/overhead",
            json!({ "env": "CartPole-v1", "n": r.num_envs }),
            r.overhead() * 100.0,
            "%",
            rounds,
        ));
    }
    // With the policy: the actor's loop (forward pass, sampling, step), native and bridged.
    let mut registry = EnvRegistry::builtin();
    registry.add_provider(std::sync::Arc::new(herd_actor::python::GymProvider::new(gym)))?;
    for n in SIZES {
        for id in ["CartPole-v1", "gym:CartPole-v1"] {
            let mut venv = registry.make_vec(id, &VecEnvOptions { num_envs: n, seed: 0, threads: 1 })?;
            let sps = with_policy(venv.as_mut(), env_steps, rounds)?;
            emit(Measurement::single(
                "bridge",
                "policy/actor-loop",
                json!({ "env": id, "n": n }),
                sps,
                "steps/s",
                rounds,
            ));
        }
    }
    Ok(())
}

/// Env steps per second of the actor's loop over `venv`: the best of `rounds` timed loops of
/// about `env_steps` environment steps.
fn with_policy(venv: &mut dyn VectorEnv, env_steps: usize, rounds: usize) -> Result<f64> {
    let n = venv.num_envs();
    let spec = PolicySpec::new(venv.obs_dim(), Space::Discrete { n: 2 });
    let policy = Behaviour::ActorCritic(ActorCritic::new(spec, 0)?);
    let mut rng = HerdRng::seed_from_u64(0);
    let mut act = ActBatch::default();
    let steps = (env_steps / n).max(50);
    let mut best = 0.0f64;
    for _ in 0..rounds {
        let t = std::time::Instant::now();
        for _ in 0..steps {
            policy.act(
                venv.obs(),
                &Exploration::Explore { epsilon: 0.0, noise: None },
                &mut rng,
                &mut act,
            )?;
            venv.step(Actions::Discrete(&act.discrete))?;
        }
        best = best.max((steps * n) as f64 / t.elapsed().as_secs_f64());
    }
    Ok(best)
}
