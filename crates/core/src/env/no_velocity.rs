//! Velocity-masked classic control: rl-baselines3-zoo's `CartPoleNoVel-v1` and
//! `PendulumNoVel-v1`, the partially observable tasks sb3-contrib's `RecurrentPPO` is
//! benchmarked on. The dynamics, rewards, resets and time limits are the unmasked
//! environment's (Gymnasium-exact); the observation keeps only the position components:
//! CartPole `[x, θ]` (indices 0 and 2 of `[x, ẋ, θ, θ̇]`), Pendulum `[cos θ, sin θ]` (0 and 1
//! of `[cos θ, sin θ, θ̇]`). rl-zoo's `MaskVelocityWrapper` multiplies the velocities by zero
//! instead; removing them is the same information in fewer inputs. One observation then does
//! not determine the state, so a memoryless policy cannot solve either task.

use serde::{Deserialize, Serialize};

use super::{Action, CartPole, Env, LANES, Pendulum, StepOutcome};
use crate::{Result, Space};

/// The widest unmasked observation among the wrapped environments.
const MAX_FULL_OBS: usize = 4;

/// Which masked task a [`NoVelocity`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum NoVelKind {
    /// `CartPoleNoVel-v1`.
    CartPole,
    /// `PendulumNoVel-v1`.
    Pendulum,
}

impl NoVelKind {
    /// The unmasked observation's components that are kept.
    fn keep(self) -> &'static [usize] {
        match self {
            Self::CartPole => &[0, 2],
            Self::Pendulum => &[0, 1],
        }
    }

    fn id(self) -> &'static str {
        match self {
            Self::CartPole => "CartPoleNoVel-v1",
            Self::Pendulum => "PendulumNoVel-v1",
        }
    }
}

/// An environment whose observation keeps only some components of the inner one's.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NoVelocity<E> {
    /// The unmasked environment.
    pub(crate) inner: E,
    kind: NoVelKind,
}

impl NoVelocity<CartPole> {
    /// `CartPoleNoVel-v1`: CartPole-v1 observed as `[x, θ]`.
    pub fn cartpole(seed: u64) -> Self {
        Self { inner: CartPole::new(seed), kind: NoVelKind::CartPole }
    }
}

impl NoVelocity<Pendulum> {
    /// `PendulumNoVel-v1`: Pendulum-v1 observed as `[cos θ, sin θ]`.
    pub fn pendulum(seed: u64) -> Self {
        Self { inner: Pendulum::new(seed), kind: NoVelKind::Pendulum }
    }
}

impl<E: Env> NoVelocity<E> {
    fn mask(&self, full: &[f32], obs: &mut [f32]) {
        for (o, &k) in obs.iter_mut().zip(self.kind.keep()) {
            *o = full[k];
        }
    }
}

impl<E: Env> Env for NoVelocity<E> {
    fn id(&self) -> &'static str {
        self.kind.id()
    }
    fn observation_space(&self) -> Space {
        let keep = self.kind.keep();
        match self.inner.observation_space() {
            Space::Box { low, high, .. } => Space::Box {
                low: keep.iter().map(|&k| low[k]).collect(),
                high: keep.iter().map(|&k| high[k]).collect(),
                shape: vec![keep.len()],
            },
            other => other,
        }
    }
    fn action_space(&self) -> Space {
        self.inner.action_space()
    }
    fn obs_dim(&self) -> usize {
        self.kind.keep().len()
    }
    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        let mut full = [0.0f32; MAX_FULL_OBS];
        self.inner.reset_into(seed, &mut full[..self.inner.obs_dim()]);
        self.mask(&full, obs);
    }
    #[inline]
    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome> {
        let mut full = [0.0f32; MAX_FULL_OBS];
        let out = self.inner.step_into(action, &mut full[..self.inner.obs_dim()])?;
        self.mask(&full, obs);
        Ok(out)
    }
    #[inline]
    fn step_lanes(
        envs: [&mut Self; LANES],
        actions: [Action<'_>; LANES],
        obs: &mut [f32],
    ) -> Option<[StepOutcome; LANES]> {
        let mut envs = envs;
        // Every lane is the same kind of environment.
        let (full_dim, d) = (envs[0].inner.obs_dim(), envs[0].obs_dim());
        let mut full = [0.0f32; LANES * MAX_FULL_OBS];
        let full = &mut full[..LANES * full_dim];
        let outcomes = E::step_lanes(envs.each_mut().map(|e| &mut e.inner), actions, full)?;
        for ((env, row), full) in envs.iter().zip(obs.chunks_exact_mut(d)).zip(full.chunks_exact(full_dim)) {
            env.mask(full, row);
        }
        Some(outcomes)
    }
    fn observe_into(&self, obs: &mut [f32]) {
        let mut full = [0.0f32; MAX_FULL_OBS];
        self.inner.observe_into(&mut full[..self.inner.obs_dim()]);
        self.mask(&full, obs);
    }
    fn state(&self) -> Vec<f64> {
        self.inner.state()
    }
    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        self.inner.set_state(state)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::env::{make, make_seeded, seeding::Seeding};

    /// The masked environment steps exactly as the unmasked one and shows the position
    /// components of its observation, through resets and time limits.
    fn masks_its_twin(masked: &str, full: &str, keep: &[usize], action: impl Fn(usize) -> Vec<f32>) {
        let (mut m, mut f) = (
            make_seeded(masked, 7, Seeding::Gymnasium).unwrap(),
            make_seeded(full, 7, Seeding::Gymnasium).unwrap(),
        );
        assert_eq!(m.max_episode_steps(), f.max_episode_steps());
        assert_eq!(m.obs_dim(), keep.len());
        let (om, of) = (m.reset(Some(11)), f.reset(Some(11)));
        assert_eq!(om, keep.iter().map(|&k| of[k]).collect::<Vec<_>>());
        let mut ends = 0;
        for i in 0..1500 {
            let a = action(i);
            let act = if f.action_space().is_continuous() {
                Action::Continuous(&a)
            } else {
                Action::Discrete(a[0] as i64)
            };
            let (om, rm) = m.step(act).unwrap();
            let (of, rf) = f.step(act).unwrap();
            assert_eq!(rm, rf, "step {i}");
            assert_eq!(om, keep.iter().map(|&k| of[k]).collect::<Vec<_>>(), "step {i}");
            assert_eq!(m.state(), f.state());
            if rf.terminated || rf.truncated {
                ends += 1;
                let (om, of) = (m.reset(None), f.reset(None));
                assert_eq!(om, keep.iter().map(|&k| of[k]).collect::<Vec<_>>());
            }
        }
        assert!(ends >= 3, "{ends} episodes ended");
        let space = m.observation_space();
        assert_eq!(space.flat_dim(), keep.len());
        assert!(make(masked, 0).unwrap().observation_space() == space);
    }

    #[test]
    fn cartpole_no_vel_is_cartpole_without_velocities() {
        masks_its_twin("CartPoleNoVel-v1", "CartPole-v1", &[0, 2], |i| vec![((i * 7) % 3 % 2) as f32]);
    }

    #[test]
    fn pendulum_no_vel_is_pendulum_without_velocity() {
        masks_its_twin("PendulumNoVel-v1", "Pendulum-v1", &[0, 1], |i| vec![((i as f32) * 0.37).sin() * 2.0]);
    }
}
