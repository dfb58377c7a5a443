//! The state the server, the trainer and `Status` share: the run's counters, the live figures,
//! the newest weights version and the stop flags.

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;

use super::state::{LiveStats, RunState};

/// State shared by the service, the trainer and `Status`.
#[derive(Debug, Default)]
pub struct Shared {
    pub(crate) state: Mutex<RunState>,
    pub(crate) live: Mutex<LiveStats>,
    /// `learner.max_policy_lag`: older rollouts are stale.
    pub max_policy_lag: u64,
    /// Version of the newest published weights.
    pub weights_version: AtomicU64,
    /// Actors with an open rollout stream.
    pub connected: AtomicU32,
    /// Training has stopped (budget reached, error or signal): no rollout is taken.
    pub finished: AtomicBool,
    /// The step budget is reached: actors are told the run is over. A learner stopped any
    /// other way (a signal) closes the streams as unavailable instead, so actors retry and
    /// reconnect to its successor.
    pub budget_reached: AtomicBool,
    /// The run's environment id (for `Status`).
    pub env_id: String,
    /// The run's algorithm name (for `Status`).
    pub algo: String,
    pub(crate) started: Mutex<Option<Instant>>,
    /// Deterministic mode: the actor state after the last rollout trained on, handed back to
    /// an actor that joins (so a resumed run continues exactly).
    pub actor_resume: Mutex<Vec<u8>>,
}

impl Shared {
    /// The shared state of a run of `algo` on `env_id` whose counters are `state` (fresh, or
    /// from a checkpoint) and whose deterministic actor resumes from `actor_resume`; the clock
    /// of [`Shared::wall_seconds`] starts now.
    pub fn new(
        env_id: &str,
        algo: &str,
        max_policy_lag: u64,
        state: RunState,
        actor_resume: Vec<u8>,
    ) -> Self {
        Self {
            weights_version: AtomicU64::new(state.weights_version),
            state: Mutex::new(state),
            live: Mutex::new(LiveStats::default()),
            max_policy_lag,
            connected: AtomicU32::new(0),
            finished: AtomicBool::new(false),
            budget_reached: AtomicBool::new(false),
            env_id: env_id.to_string(),
            algo: algo.to_string(),
            started: Mutex::new(Some(Instant::now())),
            actor_resume: Mutex::new(actor_resume),
        }
    }

    /// The run's counters (never held across an `.await`).
    pub fn state(&self) -> MutexGuard<'_, RunState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(crate) fn live(&self) -> MutexGuard<'_, LiveStats> {
        self.live.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Seconds trained, summed over resumes.
    pub fn wall_seconds(&self) -> f64 {
        let before = self.state().wall_seconds_before;
        let started = *self.started.lock().unwrap_or_else(|p| p.into_inner());
        before + started.map_or(0.0, |s| s.elapsed().as_secs_f64())
    }

    /// How old a rollout of `policy_version` is against the newest weights: the one staleness
    /// rule, applied where a rollout arrives (the service) and again where its turn comes (the
    /// trainer), since it may have waited in the queue.
    pub fn age(&self, policy_version: u64) -> Age {
        let version = self.weights_version.load(Ordering::Acquire);
        if policy_version > version {
            Age::Future { newest: version }
        } else if version - policy_version > self.max_policy_lag {
            Age::Stale
        } else {
            Age::Fresh { lag: version - policy_version }
        }
    }
}

/// [`Shared::age`]'s verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Age {
    /// Weights versions behind the newest, within `learner.max_policy_lag`.
    Fresh {
        /// Versions behind.
        lag: u64,
    },
    /// More than `learner.max_policy_lag` versions old: dropped and counted as `stale`.
    Stale,
    /// Newer than any weights the learner published: a forged or confused sender.
    Future {
        /// The newest version there is.
        newest: u64,
    },
}
