//! MountainCar-v0, a port of `gymnasium/envs/classic_control/mountain_car.py` (Gymnasium
//! 1.4.0, `MountainCarEnv.step` and `reset`), bit-identical to it on the reference trajectories.
//!
//! An underpowered car in a valley of height sin(3p) must rock back and forth to reach the flag
//! at p = 0.5. With a ∈ {0, 1, 2} (push left, none, right):
//!
//! ```text
//! v ← clip(v + ((a − 1)·0.001 + cos(3p)·(−0.0025)), −0.07, 0.07)
//! p ← clip(p + v, −1.2, 0.6);   v ← 0 if p = −1.2 and v < 0  (an inelastic left wall)
//! ```
//!
//! Terminated when p ≥ 0.5 and v ≥ 0; the reward is −1 on every step.
//!
//! Everything is float64 (Python floats and numpy float64 scalars; `math.cos` is libm's `cos`);
//! only the observation is rounded to float32. Note that the velocity increment is summed first
//! and then added to v, as Python's `velocity += a + b` does.

use crate::env::seeding::{EnvRng, Seeding};

use super::{Action, Env, StepOutcome, check_state_len, discrete_action};
use crate::{Result, Space};

const ID: &str = "MountainCar-v0";
const STATE_LAYOUT: &str = "position, velocity";

const MIN_POSITION: f64 = -1.2;
const MAX_POSITION: f64 = 0.6;
const MAX_SPEED: f64 = 0.07;
const GOAL_POSITION: f64 = 0.5;
const GOAL_VELOCITY: f64 = 0.0;
const FORCE: f64 = 0.001;
const GRAVITY: f64 = 0.0025;
/// A new episode starts at rest at a position drawn from U(RESET_LOW, RESET_HIGH).
const RESET_LOW: f64 = -0.6;
const RESET_HIGH: f64 = -0.4;

/// The discrete mountain-car task, Gymnasium's `MountainCarEnv` (unwrapped: it never
/// truncates).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct MountainCar {
    /// `[position, velocity]`, float64.
    state: [f64; 2],
    pub(crate) rng: EnvRng,
}

impl MountainCar {
    /// A new environment whose generator is seeded with `seed`. It starts in a state drawn as
    /// `reset(Some(seed))` would draw it, so it can be stepped at once.
    pub fn new(seed: u64) -> Self {
        let mut env = Self { state: [0.0; 2], rng: EnvRng::new(Seeding::Herd, seed) };
        env.draw_initial_state();
        env
    }

    fn draw_initial_state(&mut self) {
        self.state = [self.rng.uniform(RESET_LOW, RESET_HIGH), 0.0];
    }
}

/// `np.clip(x, lo, hi)` on a float64 scalar (a NaN stays NaN, as in numpy).
fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    if x < lo {
        lo
    } else if x > hi {
        hi
    } else {
        x
    }
}

impl Env for MountainCar {
    fn id(&self) -> &'static str {
        ID
    }

    fn observation_space(&self) -> Space {
        Space::boxed(
            vec![MIN_POSITION as f32, -MAX_SPEED as f32],
            vec![MAX_POSITION as f32, MAX_SPEED as f32],
        )
    }

    fn action_space(&self) -> Space {
        Space::Discrete { n: 3 }
    }

    fn obs_dim(&self) -> usize {
        2
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng.reseed(seed);
        }
        self.draw_initial_state();
        self.observe_into(obs);
    }

    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome> {
        let action = discrete_action(ID, action, 3)?;
        let [mut position, mut velocity] = self.state;
        // (action − 1) is a Python int in {−1, 0, 1}; its product with FORCE is exact.
        let push = (action as f64 - 1.0) * FORCE;
        velocity += push + (3.0 * position).cos() * (-GRAVITY);
        velocity = clip(velocity, -MAX_SPEED, MAX_SPEED);
        position += velocity;
        position = clip(position, MIN_POSITION, MAX_POSITION);
        if position == MIN_POSITION && velocity < 0.0 {
            velocity = 0.0;
        }
        let terminated = position >= GOAL_POSITION && velocity >= GOAL_VELOCITY;
        self.state = [position, velocity];
        self.observe_into(obs);
        Ok(StepOutcome { reward: -1.0, terminated, truncated: false })
    }

    fn observe_into(&self, obs: &mut [f32]) {
        obs.copy_from_slice(&self.state.map(|s| s as f32));
    }

    fn state(&self) -> Vec<f64> {
        self.state.to_vec()
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        check_state_len(ID, state, 2, STATE_LAYOUT)?;
        self.state.copy_from_slice(state);
        Ok(())
    }
}
