//! Environments with Gymnasium's semantics and exact dynamics.
//!
//! [`Env`] is the single-environment interface: `reset(seed)` and `step(action)` returning the
//! observation, reward, `terminated` and `truncated`, as in Gymnasium 1.x. The physics envs
//! ([`CartPole`], [`Acrobot`], [`MountainCar`], [`MountainCarContinuous`], [`Pendulum`]) behave
//! like Gymnasium's `env.unwrapped`: they never truncate. `CartPoleNoVel-v1` and
//! `PendulumNoVel-v1` ([`no_velocity`]) are CartPole and Pendulum with the velocities removed
//! from the observation, rl-zoo's partially observable variants. The `MinAtar/<Game>-v0|v1` ids
//! ([`minatar`]) are the five MinAtar games, exact ports of the `minatar` package. [`TimeLimit`] adds Gymnasium's
//! `TimeLimit` wrapper, and [`make`] builds a registered id with its time limit, like `gym.make`.
//!
//! The `*_into` methods write observations into caller-owned slices and never allocate, so that
//! [`crate::VecEnv`] can step thousands of environments into one contiguous buffer.

mod acrobot;
mod builtin;
mod cartpole;
mod cartpole_vec;
mod description;
pub(crate) mod fork_join;
pub mod minatar;
mod mountain_car;
mod mountain_car_continuous;
pub mod no_velocity;
mod pendulum;
mod registry;
pub mod seeding;
mod simd;
mod time_limit;
mod trig;
pub mod vec_env;
mod vector;

pub use acrobot::Acrobot;
pub use builtin::{BUILTINS, ClassicEnv, EnvSpec, GymEnv, MINATAR, builtin_specs, make, make_seeded, spec};
pub use cartpole::CartPole;
pub use cartpole_vec::CartPoleVec;
pub use description::{BridgeOptions, EnvDescription, Vectorization};
pub use minatar::MinAtar;
pub use mountain_car::MountainCar;
pub use mountain_car_continuous::MountainCarContinuous;
pub use pendulum::Pendulum;
pub use registry::{EnvInfo, EnvProvider, EnvRegistry, VecEnvOptions};
pub use seeding::{EnvRng, Seeding};
pub use time_limit::TimeLimit;
pub use vector::VectorEnv;

use crate::observations::ObsDType;
use crate::{Result, Space};

/// How many environments [`Env::step_lanes`] steps at once: four AVX2 registers of four
/// float64 lanes, whose independent dependency chains (CartPole's are three divisions long)
/// the CPU overlaps.
pub const LANES: usize = 16;

/// One action, borrowed: an index for `Discrete` spaces, a slice of floats for `Box` spaces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action<'a> {
    /// An index into `Discrete(n)`; anything outside `0..n` is an error.
    Discrete(i64),
    /// A point of the action box. Components outside the box are clipped by the environment
    /// exactly where Gymnasium clips them; NaN or infinite components are errors.
    Continuous(&'a [f32]),
}

/// What one step returns besides the observation (which is written into the caller's slice).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// The reward of the transition, in float64 as Gymnasium computes it.
    pub reward: f64,
    /// The MDP reached a terminal state: do not bootstrap from the next observation.
    pub terminated: bool,
    /// The episode was cut short (time limit): bootstrap from the final observation.
    pub truncated: bool,
}

/// A single environment with Gymnasium's semantics.
pub trait Env: Send {
    /// The Gymnasium id, such as `"CartPole-v1"`.
    fn id(&self) -> &'static str;
    /// The observation space (always a float32 `Box` for herd's environments).
    fn observation_space(&self) -> Space;
    /// The action space.
    fn action_space(&self) -> Space;
    /// Number of f32 components of one observation.
    fn obs_dim(&self) -> usize;
    /// The element type herd stores and sends the observations in: [`ObsDType::U8`] for an
    /// environment whose observation components are always whole numbers in 0..=255 (it still
    /// writes them as f32 into `obs`), else f32.
    fn observation_dtype(&self) -> ObsDType {
        ObsDType::F32
    }
    /// The time limit applied by wrappers, `None` for an unwrapped environment.
    fn max_episode_steps(&self) -> Option<u32> {
        None
    }
    /// Starts a new episode and writes its first observation into `obs` (length
    /// [`Env::obs_dim`]). `Some(seed)` reseeds the environment's generator first, so the same
    /// seed always gives the same episode; `None` continues the current random stream.
    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]);
    /// Advances one step and writes the new observation into `obs`.
    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome>;
    /// Writes the observation of the current state into `obs`.
    fn observe_into(&self, obs: &mut [f32]);
    /// The physics state, Gymnasium's `env.unwrapped.state`, as float64.
    fn state(&self) -> Vec<f64>;
    /// Overwrites the physics state (Gymnasium's `env.unwrapped.state = …`); it does not reset
    /// the episode's step count.
    fn set_state(&mut self, state: &[f64]) -> Result<()>;

    /// Steps [`LANES`] environments of this type together in one vectorised kernel, where
    /// the type has one, writing their observations into `obs` (`LANES` rows of
    /// [`Env::obs_dim`]): each lane's state, observation and outcome must be bit for bit what
    /// [`Env::step_into`] gives it. `None`, with nothing changed, where the type has no
    /// kernel, the CPU lacks its instructions, or an action is one `step_into` would refuse;
    /// the caller then steps the environments one by one. [`crate::VecEnv`] calls it for each
    /// group of `LANES` environments; the default has no kernel.
    #[inline(always)]
    fn step_lanes(
        envs: [&mut Self; LANES],
        actions: [Action<'_>; LANES],
        obs: &mut [f32],
    ) -> Option<[StepOutcome; LANES]>
    where
        Self: Sized,
    {
        let _ = (envs, actions, obs);
        None
    }

    /// Allocating convenience over [`Env::reset_into`].
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        let mut obs = vec![0.0; self.obs_dim()];
        self.reset_into(seed, &mut obs);
        obs
    }

    /// Allocating convenience over [`Env::step_into`]: `(obs, outcome)`.
    fn step(&mut self, action: Action<'_>) -> Result<(Vec<f32>, StepOutcome)> {
        let mut obs = vec![0.0; self.obs_dim()];
        let outcome = self.step_into(action, &mut obs)?;
        Ok((obs, outcome))
    }
}

/// Checks a discrete action against `Discrete(n)` and returns it as an index.
pub(crate) fn discrete_action(env: &'static str, action: Action<'_>, n: usize) -> Result<usize> {
    match action {
        Action::Discrete(a) if (0..n as i64).contains(&a) => Ok(a as usize),
        Action::Discrete(a) => Err(crate::HerdError::ActionOutOfRange { env, action: a, n }),
        Action::Continuous(_) => {
            Err(crate::HerdError::ActionKind { env, expected: "discrete", got: "continuous" })
        }
    }
}

/// Checks a one-component continuous action (length and finiteness) and returns it unclipped.
pub(crate) fn scalar_continuous_action(env: &'static str, action: Action<'_>) -> Result<f32> {
    match action {
        Action::Continuous([a]) if a.is_finite() => Ok(*a),
        Action::Continuous([a]) => Err(crate::HerdError::NonFiniteAction { env, index: 0, value: *a }),
        Action::Continuous(a) => Err(crate::HerdError::ActionLength { env, expected: 1, got: a.len() }),
        Action::Discrete(_) => {
            Err(crate::HerdError::ActionKind { env, expected: "continuous", got: "discrete" })
        }
    }
}

/// Checks the length of a state given to `set_state`.
pub(crate) fn check_state_len(
    env: &'static str,
    state: &[f64],
    expected: usize,
    layout: &'static str,
) -> Result<()> {
    if state.len() == expected {
        Ok(())
    } else {
        Err(crate::HerdError::StateLength { env, expected, got: state.len(), layout })
    }
}
