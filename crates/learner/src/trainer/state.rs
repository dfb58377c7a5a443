//! The learner's run state: the counters that checkpoints persist (so a resumed run continues
//! them exactly) and the live figures `Status` reports.

use std::collections::{BTreeMap, VecDeque};

use serde::{Deserialize, Serialize};

/// Episodes the "final mean return" and the solved rule average over.
pub const RECENT_EPISODES: usize = 20;

/// Counters of a run, saved in every checkpoint. While the run goes on, the trainer writes its
/// own copy; `next_actor_id`, `rollouts_accepted` and the boundary's share of `rejected` are
/// the server's ([`super::shared::ServerCounts`]) and are merged in by
/// [`super::shared::Shared::snapshot`] for `Status`, reports and checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RunState {
    /// Identifies the run; kept across resumes.
    pub run_id: String,
    /// Gradient updates applied.
    pub updates: u64,
    /// Transitions trained on.
    pub env_steps: u64,
    /// Version of the newest published weights.
    pub weights_version: u64,
    /// The next actor id `Join` hands out.
    pub next_actor_id: u64,
    /// Completed training episodes.
    pub episodes: u64,
    /// Returns of the last [`RECENT_EPISODES`] completed episodes, oldest first.
    pub recent_returns: VecDeque<f64>,
    /// When the mean of the recent returns first reached the threshold.
    pub solved_at_env_steps: Option<u64>,
    /// … and in training seconds.
    pub solved_at_seconds: Option<f64>,
    /// Training seconds before the current process started (summed over resumes).
    pub wall_seconds_before: f64,
    /// Rollouts accepted into the training queue.
    pub rollouts_accepted: u64,
    /// Rollouts the algorithm trained on: the accepted ones less those it dropped when their
    /// turn came (e.g. `stale` for sync PPO, counted in `rejected`).
    #[serde(default)]
    pub rollouts_trained: u64,
    /// Rejected or dropped rollouts by reason.
    pub rejected: BTreeMap<String, u64>,
    /// Periodic evaluation's progress (`[eval]`).
    #[serde(default)]
    pub eval: EvalState,
}

/// Where periodic evaluation stands: checkpointed, so a resumed run neither repeats nor skips
/// an evaluation and keeps its best.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct EvalState {
    /// Evaluations started.
    pub evaluations: u64,
    /// The env steps at which the next one starts (0: at the first multiple of the interval).
    pub next_at_env_steps: u64,
    /// The newest finished evaluation: the env steps of the weights it evaluated …
    pub last_env_steps: Option<u64>,
    /// … and its mean return.
    pub last_mean_return: Option<f64>,
    /// The best mean return so far (its policy is in `checkpoints/best/`).
    pub best_mean_return: Option<f64>,
}

impl RunState {
    /// Records a completed episode; returns true when this one made the run solved.
    pub fn record_episode(&mut self, ret: f64, threshold: f64, env_steps: u64, seconds: f64) -> bool {
        self.record_training_episode(ret, threshold, env_steps, seconds, true)
    }

    /// Records a completed episode; with `judges` false (the run is solved on evaluations) it
    /// counts but cannot make the run solved. Returns true when this one made it solved.
    pub fn record_training_episode(
        &mut self,
        ret: f64,
        threshold: f64,
        env_steps: u64,
        seconds: f64,
        judges: bool,
    ) -> bool {
        self.episodes += 1;
        self.recent_returns.push_back(ret);
        while self.recent_returns.len() > RECENT_EPISODES {
            self.recent_returns.pop_front();
        }
        let newly = judges
            && self.solved_at_env_steps.is_none()
            && self.recent_returns.len() == RECENT_EPISODES
            && self.mean_recent_return() >= threshold;
        if newly {
            self.solved_at_env_steps = Some(env_steps);
            self.solved_at_seconds = Some(seconds);
        }
        newly
    }

    /// Mean of the recent returns (NaN before any episode).
    pub fn mean_recent_return(&self) -> f64 {
        if self.recent_returns.is_empty() {
            f64::NAN
        } else {
            self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64
        }
    }

    /// Counts a rejected rollout.
    pub fn reject(&mut self, reason: &str) {
        *self.rejected.entry(reason.to_string()).or_default() += 1;
    }
}

/// Figures that are live only (not checkpointed).
#[derive(Debug, Clone, Default)]
pub struct LiveStats {
    /// Environment steps per second over the last reporting window.
    pub sps: f64,
    /// Rollouts waiting in the trainer's queue.
    pub queue_depth: u32,
    /// Sum of the policy lags of the rollouts trained since the last report.
    pub lag_sum: f64,
    /// How many rollouts [`LiveStats::lag_sum`] sums over.
    pub lag_count: u64,
    /// The largest policy lag seen.
    pub lag_max: u64,
    /// Periodic checkpoints that could not be written (a full disk), since this process
    /// started.
    pub checkpoint_failures: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solved_needs_twenty_episodes_at_the_threshold() {
        let mut s = RunState::default();
        for i in 0..19 {
            assert!(!s.record_episode(500.0, 475.0, i, 0.0));
        }
        assert!(s.record_episode(500.0, 475.0, 19, 1.5));
        assert_eq!(s.solved_at_env_steps, Some(19));
        assert!(!s.record_episode(10.0, 475.0, 20, 2.0), "solved only once");
        assert_eq!(s.recent_returns.len(), RECENT_EPISODES);
        assert!((s.mean_recent_return() - (19.0 * 500.0 + 10.0) / 20.0).abs() < 1e-9);
    }
}
