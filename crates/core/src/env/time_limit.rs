//! Gymnasium's `TimeLimit` wrapper: truncation after a fixed number of steps.

use super::{Action, Env, LANES, StepOutcome};
use crate::{Result, Space};

/// Wraps an environment so that the step that reaches `max_episode_steps` reports
/// `truncated = true` (whether or not it also terminated), as Gymnasium's `TimeLimit` does.
/// Without a limit (ids registered with none, such as MinAtar's) it only counts the steps.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TimeLimit<E> {
    inner: E,
    /// Serialised as the number (or `null` for none), as it was when it was always set.
    max_episode_steps: Option<u32>,
    elapsed: u32,
}

impl<E: Env> TimeLimit<E> {
    /// Wraps `inner` with a limit of `max_episode_steps` steps per episode.
    pub fn new(inner: E, max_episode_steps: u32) -> Self {
        Self::with_limit(inner, Some(max_episode_steps))
    }

    /// Wraps `inner` with a limit of `max_episode_steps` steps per episode, or none.
    pub fn with_limit(inner: E, max_episode_steps: Option<u32>) -> Self {
        Self { inner, max_episode_steps, elapsed: 0 }
    }

    /// `inner` with `elapsed` steps of its episode taken (for [`super::CartPoleVec`]'s snapshots).
    pub(crate) fn from_parts(inner: E, max_episode_steps: Option<u32>, elapsed: u32) -> Self {
        Self { inner, max_episode_steps, elapsed }
    }

    /// The wrapped environment, the limit and the steps taken, as [`TimeLimit::from_parts`] takes them.
    pub(crate) fn into_parts(self) -> (E, Option<u32>, u32) {
        (self.inner, self.max_episode_steps, self.elapsed)
    }

    /// Steps taken in the current episode.
    pub fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    /// Counts one step of the inner environment and sets `truncated` on the step that
    /// reaches the limit.
    #[inline(always)]
    fn count_step(&mut self, mut outcome: StepOutcome) -> StepOutcome {
        self.elapsed = self.elapsed.saturating_add(1);
        if self.max_episode_steps.is_some_and(|limit| self.elapsed >= limit) {
            outcome.truncated = true;
        }
        outcome
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The wrapped environment, mutably (Gymnasium's `env.unwrapped`).
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }
}

impl<E: Env> Env for TimeLimit<E> {
    fn id(&self) -> &'static str {
        self.inner.id()
    }
    fn observation_space(&self) -> Space {
        self.inner.observation_space()
    }
    fn action_space(&self) -> Space {
        self.inner.action_space()
    }
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }
    fn observation_dtype(&self) -> crate::observations::ObsDType {
        self.inner.observation_dtype()
    }
    fn max_episode_steps(&self) -> Option<u32> {
        self.max_episode_steps
    }
    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        self.elapsed = 0;
        self.inner.reset_into(seed, obs);
    }
    #[inline]
    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome> {
        let outcome = self.inner.step_into(action, obs)?;
        Ok(self.count_step(outcome))
    }
    #[inline]
    fn step_lanes(
        envs: [&mut Self; LANES],
        actions: [Action<'_>; LANES],
        obs: &mut [f32],
    ) -> Option<[StepOutcome; LANES]> {
        let mut envs = envs;
        let outcomes = E::step_lanes(envs.each_mut().map(|e| &mut e.inner), actions, obs)?;
        Some(std::array::from_fn(|k| envs[k].count_step(outcomes[k])))
    }
    fn observe_into(&self, obs: &mut [f32]) {
        self.inner.observe_into(obs)
    }
    fn state(&self) -> Vec<f64> {
        self.inner.state()
    }
    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        self.inner.set_state(state)
    }
}
