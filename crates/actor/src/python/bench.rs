//! [`bench_bridge`]: the bridge's cost over Gymnasium's own stepping, measured in one sitting
//! (`herd bench bridge`).

use std::fmt;
use std::time::Instant;

use herd_core::{Actions, HerdError, Result, Space, VectorEnv};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use super::interpreter::{env_failed, interpreter};
use super::{GymOptions, PyVecEnv};

/// One batch size of [`bench_bridge`].
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeBenchRow {
    /// Environments per batch N.
    pub num_envs: usize,
    /// Vectorised steps per timed loop.
    pub steps: usize,
    /// Environment steps per second through [`PyVecEnv`] (best round).
    pub bridge_env_steps_per_s: f64,
    /// Environment steps per second of `gymnasium.vector.SyncVectorEnv` (same-step autoreset,
    /// default `copy=True`) stepped by a Python loop timed with `time.perf_counter` (best round).
    pub gymnasium_env_steps_per_s: f64,
}

impl BridgeBenchRow {
    /// The bridge's time per step over Gymnasium's, minus one (0.1: 10% slower).
    pub fn overhead(&self) -> f64 {
        self.gymnasium_env_steps_per_s / self.bridge_env_steps_per_s - 1.0
    }
}

/// What [`bench_bridge`] measured.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeBench {
    /// The environment id.
    pub id: String,
    /// One row per batch size.
    pub rows: Vec<BridgeBenchRow>,
}

impl fmt::Display for BridgeBench {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{}: env steps/s, random actions (best of the rounds)", self.id)?;
        writeln!(f, "{:>6} {:>8} {:>14} {:>14} {:>9}", "N", "steps", "bridge", "gymnasium", "overhead")?;
        for r in &self.rows {
            writeln!(
                f,
                "{:>6} {:>8} {:>14.0} {:>14.0} {:>8.1}%",
                r.num_envs,
                r.steps,
                r.bridge_env_steps_per_s,
                r.gymnasium_env_steps_per_s,
                100.0 * r.overhead()
            )?;
        }
        Ok(())
    }
}

/// Steps `id` (a `gym:` id such as `gym:CartPole-v1`) with the same uniform random actions
/// through [`PyVecEnv`] and through Gymnasium's own `SyncVectorEnv` in a Python loop, for each
/// N of `num_envs`, about `env_steps` environment steps per loop, `rounds` alternating rounds
/// (the best of each is kept, which discounts other load on the machine).
pub fn bench_bridge(
    id: &str,
    opts: &GymOptions,
    num_envs: &[usize],
    env_steps: usize,
    rounds: usize,
) -> Result<BridgeBench> {
    let spec = id.strip_prefix("gym:").unwrap_or(id);
    let interp = interpreter(id, opts.venv.as_deref())?;
    let mut rows = Vec::new();
    for &n in num_envs {
        let steps = (env_steps / n.max(1)).max(100);
        let mut env = PyVecEnv::new(id, spec, n, 0, opts)?;
        let space = env.action_space().clone();
        let Space::Discrete { n: k } = space else {
            return Err(HerdError::UnsupportedSpace {
                env: id.to_string(),
                role: "action",
                space: space.to_string(),
                hint: "the bridge benchmark steps discrete-action environments".into(),
            });
        };
        let mut rng = SmallRng::seed_from_u64(1);
        let actions: Vec<i64> = (0..steps * n).map(|_| rng.random_range(0..k as i64)).collect();
        let (mut bridge_best, mut gym_best) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..rounds.max(1) {
            let start = Instant::now();
            for batch in actions.chunks_exact(n) {
                env.step(Actions::Discrete(batch))?;
            }
            bridge_best = bridge_best.min(start.elapsed().as_secs_f64());
            let gym_seconds = Python::attach(|py| -> Result<f64> {
                let array = PyArray1::from_slice(py, &actions)
                    .reshape([steps, n])
                    .map_err(|e| env_failed(py, id, "reshaping the actions", &e))?;
                interp
                    .helper
                    .bind(py)
                    .getattr("gymnasium_step_seconds")
                    .and_then(|f| {
                        f.call1((spec, opts.kwargs_json.as_deref(), opts.imports.clone(), n, 0, steps, array))
                    })
                    .and_then(|s| s.extract::<f64>())
                    .map_err(|e| env_failed(py, id, "timing SyncVectorEnv", &e))
            })?;
            gym_best = gym_best.min(gym_seconds);
        }
        let total = (steps * n) as f64;
        rows.push(BridgeBenchRow {
            num_envs: n,
            steps,
            bridge_env_steps_per_s: total / bridge_best,
            gymnasium_env_steps_per_s: total / gym_best,
        });
    }
    Ok(BridgeBench { id: id.to_string(), rows })
}
