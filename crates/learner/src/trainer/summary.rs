//! What a finished run reports: [`Summary`], written as `summary.json` in the run directory
//! (what `herd train` prints and `herd bench learning` aggregates).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::shared::Shared;
use crate::error::{LearnerError, Result};

/// What a finished run reports (also written as `summary.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    /// The run's id.
    pub run_id: String,
    /// Its environment.
    pub env_id: String,
    /// Its algorithm.
    pub algo: String,
    /// Environment steps trained on.
    pub env_steps: u64,
    /// Gradient updates applied.
    pub updates: u64,
    /// Training seconds, summed over resumes.
    pub wall_seconds: f64,
    /// `env_steps / wall_seconds`.
    pub sps: f64,
    /// Whether the mean of 20 training returns (or, with `eval.solve_on = "eval"`, an
    /// evaluation's mean return) reached the threshold.
    pub solved: bool,
    /// When it first did, in environment steps.
    pub solved_at_env_steps: Option<u64>,
    /// When it first did, in seconds.
    pub solved_at_seconds: Option<f64>,
    /// Mean return of the last 20 training episodes.
    pub final_mean_return: Option<f64>,
    /// Completed training episodes.
    pub episodes: u64,
    /// Rollouts accepted into the queue.
    pub rollouts_accepted: u64,
    /// Rollouts the algorithm trained on.
    #[serde(default)]
    pub rollouts_trained: u64,
    /// Rejected or dropped rollouts by reason.
    pub rejected: std::collections::BTreeMap<String, u64>,
    /// The newest periodic evaluation's mean return (`[eval]`).
    #[serde(default)]
    pub final_eval_return: Option<f64>,
    /// The best periodic evaluation's mean return (its policy: `checkpoints/best/`).
    #[serde(default)]
    pub best_eval_return: Option<f64>,
}

pub(super) fn write_summary(run_dir: &Path, summary: &Summary) -> Result<()> {
    let json = serde_json::to_vec_pretty(summary)
        .map_err(|e| LearnerError::Checkpoint { path: "summary.json".into(), detail: e.to_string() })?;
    herd_core::io::write_atomic(&run_dir.join("summary.json"), &json)?;
    Ok(())
}

pub(super) fn summarize(shared: &Shared) -> Summary {
    let wall = shared.wall_seconds();
    let st = shared.snapshot();
    Summary {
        run_id: st.run_id.clone(),
        env_id: shared.env_id.clone(),
        algo: shared.algo.clone(),
        env_steps: st.env_steps,
        updates: st.updates,
        wall_seconds: wall,
        sps: st.env_steps as f64 / wall.max(1e-9),
        solved: st.solved_at_env_steps.is_some(),
        solved_at_env_steps: st.solved_at_env_steps,
        solved_at_seconds: st.solved_at_seconds,
        final_mean_return: (!st.recent_returns.is_empty()).then(|| st.mean_recent_return()),
        episodes: st.episodes,
        rollouts_accepted: st.rollouts_accepted,
        rollouts_trained: st.rollouts_trained,
        rejected: st.rejected.clone(),
        final_eval_return: st.eval.last_mean_return,
        best_eval_return: st.eval.best_mean_return,
    }
}
