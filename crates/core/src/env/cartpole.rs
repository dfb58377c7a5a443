//! CartPole-v1, a port of `gymnasium/envs/classic_control/cartpole.py` (Gymnasium 1.4.0,
//! `CartPoleEnv.step` and `reset`), bit-identical to it on the reference trajectories.
//!
//! Dynamics (Florian 2005, "Correct equations for the dynamics of the cart-pole system"), with
//! g = 9.8, m_cart = 1, m_pole = 0.1, half-length l = 0.5, force ±10 and τ = 0.02:
//!
//! ```text
//! temp = (F + m_pole·l·θ̇²·sin θ) / (m_cart + m_pole)
//! θ̈    = (g·sin θ − cos θ·temp) / (l·(4/3 − m_pole·cos²θ / (m_cart + m_pole)))
//! ẍ    = temp − m_pole·l·θ̈·cos θ / (m_cart + m_pole)
//! ```
//!
//! integrated with explicit Euler (x and θ advance with the *old* ẋ and θ̇). The episode
//! terminates when |x| > 2.4 or |θ| > 12° (strict, on the new state).
//!
//! Everything is float64, as in Gymnasium; only the observation is rounded to float32. The
//! expressions keep Gymnasium's operation order and parenthesisation (`np.square(c)` is one
//! rounded product, so `m_pole * (c * c)`, not `m_pole * c * c`): on long open-loop replays a
//! reordered expression drifts visibly (the reference README measured 0.34 after 500 steps).

use crate::env::seeding::{EnvRng, Seeding};

use super::{Action, Env, StepOutcome, check_state_len, discrete_action};
use crate::{Result, Space};

const ID: &str = "CartPole-v1";
const STATE_LAYOUT: &str = "x, x_dot, theta, theta_dot";

const GRAVITY: f64 = 9.8;
const MASSCART: f64 = 1.0;
const MASSPOLE: f64 = 0.1;
/// Computed as Gymnasium does (`masspole + masscart`), so the rounding is the same.
const TOTAL_MASS: f64 = MASSPOLE + MASSCART;
/// Half the pole's length.
const LENGTH: f64 = 0.5;
const POLEMASS_LENGTH: f64 = MASSPOLE * LENGTH;
const FORCE_MAG: f64 = 10.0;
/// Seconds between state updates.
const TAU: f64 = 0.02;
/// `12 * 2 * math.pi / 360`, evaluated left to right as in Python.
const THETA_THRESHOLD_RADIANS: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
const X_THRESHOLD: f64 = 2.4;
/// Each state component of a new episode is drawn from U(−RESET_BOUND, RESET_BOUND).
const RESET_BOUND: f64 = 0.05;

/// The cart-pole balancing task, Gymnasium's `CartPoleEnv` (unwrapped: it never truncates).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct CartPole {
    /// `[x, x_dot, theta, theta_dot]`, float64.
    state: [f64; 4],
    /// Gymnasium's `steps_beyond_terminated`: `None` until a step terminates, then the number
    /// of steps taken after the terminating one. It decides the reward after termination.
    steps_beyond_terminated: Option<u32>,
    pub(crate) rng: EnvRng,
}

impl CartPole {
    /// A new environment whose generator is seeded with `seed`. It starts in a state drawn as
    /// `reset(Some(seed))` would draw it, so it can be stepped at once.
    pub fn new(seed: u64) -> Self {
        let mut env =
            Self { state: [0.0; 4], steps_beyond_terminated: None, rng: EnvRng::new(Seeding::Herd, seed) };
        env.draw_initial_state();
        env
    }

    fn draw_initial_state(&mut self) {
        for s in &mut self.state {
            *s = self.rng.uniform(-RESET_BOUND, RESET_BOUND);
        }
        self.steps_beyond_terminated = None;
    }
}

impl Env for CartPole {
    fn id(&self) -> &'static str {
        ID
    }

    fn observation_space(&self) -> Space {
        // Twice the termination bounds, so that a terminal observation is still inside.
        let high = [
            (X_THRESHOLD * 2.0) as f32,
            f32::INFINITY,
            (THETA_THRESHOLD_RADIANS * 2.0) as f32,
            f32::INFINITY,
        ];
        Space::boxed(high.iter().map(|h| -h).collect(), high.to_vec())
    }

    fn action_space(&self) -> Space {
        Space::Discrete { n: 2 }
    }

    fn obs_dim(&self) -> usize {
        4
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng.reseed(seed);
        }
        self.draw_initial_state();
        self.observe_into(obs);
    }

    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome> {
        let action = discrete_action(ID, action, 2)?;
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if action == 1 { FORCE_MAG } else { -FORCE_MAG };
        let costheta = theta.cos();
        let sintheta = theta.sin();

        let temp = (force + POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / TOTAL_MASS;
        let thetaacc = (GRAVITY * sintheta - costheta * temp)
            / (LENGTH * (4.0 / 3.0 - MASSPOLE * (costheta * costheta) / TOTAL_MASS));
        let xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS;

        // Explicit Euler: positions advance with the velocities of the previous state.
        self.state =
            [x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc];
        let [x, _, theta, _] = self.state;

        // Gymnasium's four comparisons, kept as they are: a NaN state does not terminate,
        // where `!(-b..=b).contains(&x)` would say it does.
        #[allow(clippy::manual_range_contains)]
        let terminated = x < -X_THRESHOLD
            || x > X_THRESHOLD
            || theta < -THETA_THRESHOLD_RADIANS
            || theta > THETA_THRESHOLD_RADIANS;

        // Gymnasium rewards the terminating step, and no step after it while the state stays
        // out of bounds; a state that comes back within bounds is rewarded again.
        let reward = if !terminated {
            1.0
        } else if let Some(steps) = self.steps_beyond_terminated.as_mut() {
            *steps = steps.saturating_add(1);
            0.0
        } else {
            self.steps_beyond_terminated = Some(0);
            1.0
        };

        self.observe_into(obs);
        Ok(StepOutcome { reward, terminated, truncated: false })
    }

    fn observe_into(&self, obs: &mut [f32]) {
        obs.copy_from_slice(&self.state.map(|s| s as f32));
    }

    fn state(&self) -> Vec<f64> {
        self.state.to_vec()
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        check_state_len(ID, state, 4, STATE_LAYOUT)?;
        self.state.copy_from_slice(state);
        Ok(())
    }
}
