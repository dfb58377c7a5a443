//! Pendulum-v1, a port of `gymnasium/envs/classic_control/pendulum.py` (Gymnasium 1.4.0,
//! `PendulumEnv.step`, `reset` and `angle_normalize`) that reproduces numpy 2's float32
//! arithmetic, bit-identical to it on the reference trajectories.
//!
//! A pendulum of mass 1 and length 1 under g = 10, driven by a torque u = clip(a, −2, 2), with
//! dt = 0.05. The cost is taken on the *pre-step* state, then the velocity is integrated first
//! and the angle with the new velocity (semi-implicit Euler):
//!
//! ```text
//! cost = norm(θ)² + 0.1·θ̇² + 0.001·u²,      norm(θ) = ((θ + π) mod 2π) − π
//! θ̇'  = clip(θ̇ + (3g/(2l)·sin θ + 3/(m·l²)·u)·dt, −8, 8)
//! θ'   = θ + θ̇'·dt
//! ```
//!
//! The reward is −cost; the task never terminates (`TimeLimit` truncates it at 200 steps) and
//! θ is never wrapped in the state.
//!
//! Float notes. The state is float64, but the action is an np.float32 and numpy ≥ 2 (NEP 50)
//! keeps `python_float * np.float32` in float32, so `3.0/(m·l²)·u` and `0.001·u²` are float32
//! products that are then promoted to float64 where they meet the float64 terms. `u**2` is
//! numpy's float32 scalar power, libm's `powf(u, 2)`, which is sometimes an ulp away from the
//! correctly rounded `u·u`; likewise the float64 squares are libm `pow`. A pure float64 port is
//! up to 7.5e-6 away from Gymnasium over 200 steps (reference README).

use crate::env::seeding::{EnvRng, Seeding};
use std::f64::consts::PI;

use super::{Action, Env, StepOutcome, check_state_len, scalar_continuous_action};
use crate::{Result, Space};

const ID: &str = "Pendulum-v1";
const STATE_LAYOUT: &str = "theta, theta_dot";

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
/// A new episode draws θ from U(−π, π) and θ̇ from U(−1, 1) (Gymnasium's `DEFAULT_X/Y`).
const DEFAULT_X: f64 = PI;
const DEFAULT_Y: f64 = 1.0;
/// Weight of the torque in the cost. Gymnasium's Python float is rounded to float32 when it
/// meets the float32 `u**2`, so it is written as f64 and cast, never as an f32 literal.
const TORQUE_COST: f64 = 0.001;
/// Weight of the squared velocity in the cost.
const VELOCITY_COST: f64 = 0.1;

unsafe extern "C" {
    /// libm's `pow`, which numpy calls for `np.float64 ** 2`.
    safe fn pow(x: f64, y: f64) -> f64;
    /// libm's `powf`, which numpy calls for `np.float32 ** 2`.
    safe fn powf(x: f32, y: f32) -> f32;
}

/// numpy's `x ** 2` on a float64 scalar: libm `pow(x, 2.0)`. The exponent goes through
/// `black_box` because LLVM would otherwise rewrite the call as `x * x`.
fn npy_square(x: f64) -> f64 {
    pow(x, std::hint::black_box(2.0))
}

/// numpy's `u ** 2` on a float32 scalar: libm `powf(u, 2.0)`, kept opaque to LLVM as above.
fn npy_square_f32(u: f32) -> f32 {
    powf(u, std::hint::black_box(2.0))
}

/// Gymnasium's `angle_normalize`: `((x + π) % 2π) − π` with Python's floor-mod, which for a
/// positive divisor is `rem_euclid`.
fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

/// The inverted-pendulum swing-up task, Gymnasium's `PendulumEnv` (unwrapped: it never
/// truncates).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Pendulum {
    /// `[theta, theta_dot]`, float64; θ is not wrapped.
    state: [f64; 2],
    pub(crate) rng: EnvRng,
}

impl Pendulum {
    /// A new environment whose generator is seeded with `seed`. It starts in a state drawn as
    /// `reset(Some(seed))` would draw it, so it can be stepped at once.
    pub fn new(seed: u64) -> Self {
        let mut env = Self { state: [0.0; 2], rng: EnvRng::new(Seeding::Herd, seed) };
        env.draw_initial_state();
        env
    }

    fn draw_initial_state(&mut self) {
        self.state = [self.rng.uniform(-DEFAULT_X, DEFAULT_X), self.rng.uniform(-DEFAULT_Y, DEFAULT_Y)];
    }
}

impl Env for Pendulum {
    fn id(&self) -> &'static str {
        ID
    }

    fn observation_space(&self) -> Space {
        let high = [1.0, 1.0, MAX_SPEED as f32];
        Space::boxed(high.iter().map(|h| -h).collect(), high.to_vec())
    }

    fn action_space(&self) -> Space {
        Space::uniform_box(-MAX_TORQUE, MAX_TORQUE, 1)
    }

    fn obs_dim(&self) -> usize {
        3
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng.reseed(seed);
        }
        self.draw_initial_state();
        self.observe_into(obs);
    }

    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome> {
        // `np.clip` of the float32 action stays float32.
        let u = scalar_continuous_action(ID, action)?.clamp(-MAX_TORQUE, MAX_TORQUE);
        let [th, thdot] = self.state;

        let costs = npy_square(angle_normalize(th))
            + VELOCITY_COST * npy_square(thdot)
            + f64::from(TORQUE_COST as f32 * npy_square_f32(u));

        // `3 * g / (2 * l)` and `3.0 / (m * l**2)` are Python floats; the second meets u.
        let gravity_term = 3.0 * G / (2.0 * L) * th.sin();
        let torque_term = (3.0 / (M * (L * L))) as f32 * u;
        let newthdot = thdot + (gravity_term + f64::from(torque_term)) * DT;
        let newthdot = newthdot.clamp(-MAX_SPEED, MAX_SPEED);
        let newth = th + newthdot * DT;
        self.state = [newth, newthdot];

        self.observe_into(obs);
        Ok(StepOutcome { reward: -costs, terminated: false, truncated: false })
    }

    fn observe_into(&self, obs: &mut [f32]) {
        let [th, thdot] = self.state;
        obs.copy_from_slice(&[th.cos(), th.sin(), thdot].map(|o| o as f32));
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
