//! Acrobot-v1, a port of `gymnasium/envs/classic_control/acrobot.py` (Gymnasium 1.4.0,
//! `AcrobotEnv.step`, `_dsdt`, `rk4`, `wrap`, `bound`), bit-identical to it on the reference
//! trajectories.
//!
//! Two links of length 1 and mass 1 (centres of mass at 0.5, moments of inertia 1) hang from a
//! pivot; torque −1, 0 or +1 acts on the joint between them. The equations of motion are the
//! "book" ones (Sutton & Barto 2018), which add the −m2·l1·lc2·θ̇1²·sin θ2 term to θ̈2:
//!
//! ```text
//! d1   = m1·lc1² + m2·(l1² + lc2² + 2·l1·lc2·cos θ2) + I1 + I2
//! d2   = m2·(lc2² + l1·lc2·cos θ2) + I2
//! φ2   = m2·lc2·g·cos(θ1 + θ2 − π/2)
//! φ1   = −m2·l1·lc2·θ̇2²·sin θ2 − 2·m2·l1·lc2·θ̇2·θ̇1·sin θ2 + (m1·lc1 + m2·l1)·g·cos(θ1 − π/2) + φ2
//! θ̈2   = (a + d2/d1·φ1 − m2·l1·lc2·θ̇1²·sin θ2 − φ2) / (m2·lc2² + I2 − d2²/d1)
//! θ̈1   = −(d2·θ̈2 + φ1) / d1
//! ```
//!
//! One classical RK4 step of dt = 0.2 integrates the augmented state (θ1, θ2, θ̇1, θ̇2, a), the
//! torque having derivative 0. Then θ1 and θ2 are wrapped into [−π, π] and the velocities
//! bounded to ±4π and ±9π. The step is terminal when −cos θ1 − cos(θ1 + θ2) > 1 (the free end
//! above the bar); the reward is −1, or 0 on the terminal step.
//!
//! Float notes: Gymnasium draws the reset state as float32 (`uniform(−0.1, 0.1).astype(float32)`),
//! so [`Acrobot`] rounds it the same way; a step computes in float64 from then on (`np.append`
//! of a python float promotes the state to float64). The reset observation is computed in
//! float64 and rounded, where Gymnasium applies numpy's float32 `cos`/`sin` to the float32
//! state: the two agree on every stored reset, but a reset observation could in principle
//! differ by one float32 ulp (the state and every later step are unaffected). Powers `x**2` of
//! numpy float64 scalars go through libm's `pow`, which is not always the correctly rounded
//! `x*x`, so [`npy_square`] calls `pow` too (the Acrobot vectors match either way; Pendulum's
//! tell the two apart and confirm `pow`).

use crate::env::seeding::{EnvRng, Seeding};
use std::f64::consts::PI;

use super::{Action, Env, StepOutcome, check_state_len, discrete_action};
use crate::{Result, Space};

const ID: &str = "Acrobot-v1";
const STATE_LAYOUT: &str = "theta1, theta2, dtheta1, dtheta2";

/// Integration time step [s].
const DT: f64 = 0.2;
const LINK_LENGTH_1: f64 = 1.0;
const LINK_MASS_1: f64 = 1.0;
const LINK_MASS_2: f64 = 1.0;
const LINK_COM_POS_1: f64 = 0.5;
const LINK_COM_POS_2: f64 = 0.5;
const LINK_MOI: f64 = 1.0;
const GRAVITY: f64 = 9.8;
const MAX_VEL_1: f64 = 4.0 * PI;
const MAX_VEL_2: f64 = 9.0 * PI;
/// Torque applied for each action.
const AVAIL_TORQUE: [f64; 3] = [-1.0, 0.0, 1.0];
/// Each state component of a new episode is drawn from U(−RESET_BOUND, RESET_BOUND).
const RESET_BOUND: f64 = 0.1;

unsafe extern "C" {
    /// libm's `pow`, which numpy calls for `np.float64 ** 2`.
    safe fn pow(x: f64, y: f64) -> f64;
}

/// numpy's `x ** 2` on a float64 scalar: libm `pow(x, 2.0)`. The exponent goes through
/// `black_box` because LLVM would otherwise rewrite `pow(x, 2.0)` as `x * x`, which differs
/// from glibc's `pow` in about one case in a thousand.
fn npy_square(x: f64) -> f64 {
    pow(x, std::hint::black_box(2.0))
}

/// The two-link underactuated pendulum, Gymnasium's `AcrobotEnv` (unwrapped: it never
/// truncates).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Acrobot {
    /// `[theta1, theta2, dtheta1, dtheta2]`, float64 (float32-exact right after a reset).
    state: [f64; 4],
    pub(crate) rng: EnvRng,
}

impl Acrobot {
    /// A new environment whose generator is seeded with `seed`. It starts in a state drawn as
    /// `reset(Some(seed))` would draw it, so it can be stepped at once.
    pub fn new(seed: u64) -> Self {
        let mut env = Self { state: [0.0; 4], rng: EnvRng::new(Seeding::Herd, seed) };
        env.draw_initial_state();
        env
    }

    fn draw_initial_state(&mut self) {
        for s in &mut self.state {
            // Gymnasium stores the reset state as float32.
            *s = f64::from(self.rng.uniform(-RESET_BOUND, RESET_BOUND) as f32);
        }
    }

    fn terminal(&self) -> bool {
        let [s0, s1, ..] = self.state;
        -s0.cos() - (s1 + s0).cos() > 1.0
    }
}

/// Gymnasium's `_dsdt` ("book" dynamics): the time derivative of the augmented state
/// `[θ1, θ2, θ̇1, θ̇2, a]`. Written term by term in Gymnasium's order so that it rounds the same.
fn dsdt(y: &[f64; 5]) -> [f64; 5] {
    let (m1, m2, l1, lc1, lc2) = (LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1, LINK_COM_POS_1, LINK_COM_POS_2);
    let (i1, i2, g) = (LINK_MOI, LINK_MOI, GRAVITY);
    let [theta1, theta2, dtheta1, dtheta2, a] = *y;

    // The squares of constants are exact, so plain products equal Python's `**` there.
    let d1 = m1 * (lc1 * lc1) + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * theta2.cos()) + i1 + i2;
    let d2 = m2 * (lc2 * lc2 + l1 * lc2 * theta2.cos()) + i2;
    let phi2 = m2 * lc2 * g * (theta1 + theta2 - PI / 2.0).cos();
    let phi1 = -m2 * l1 * lc2 * npy_square(dtheta2) * theta2.sin()
        - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * theta2.sin()
        + (m1 * lc1 + m2 * l1) * g * (theta1 - PI / 2.0).cos()
        + phi2;
    let ddtheta2 = (a + d2 / d1 * phi1 - m2 * l1 * lc2 * npy_square(dtheta1) * theta2.sin() - phi2)
        / (m2 * (lc2 * lc2) + i2 - npy_square(d2) / d1);
    let ddtheta1 = -(d2 * ddtheta2 + phi1) / d1;
    [dtheta1, dtheta2, ddtheta1, ddtheta2, 0.0]
}

/// `y + h·k`, elementwise, as numpy evaluates `y0 + dt2 * k1`.
fn axpy(y: &[f64; 5], h: f64, k: &[f64; 5]) -> [f64; 5] {
    std::array::from_fn(|i| y[i] + h * k[i])
}

/// Gymnasium's `rk4(derivs, y0, [0, dt])`: one classical Runge–Kutta step.
fn rk4(y0: &[f64; 5]) -> [f64; 5] {
    let dt = DT - 0.0;
    let dt2 = dt / 2.0;
    let k1 = dsdt(y0);
    let k2 = dsdt(&axpy(y0, dt2, &k1));
    let k3 = dsdt(&axpy(y0, dt2, &k2));
    let k4 = dsdt(&axpy(y0, dt, &k3));
    let h = dt / 6.0;
    std::array::from_fn(|i| y0[i] + h * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

/// Beyond this many turns out of range, [`wrap`]'s loops would spin for seconds (forever for an
/// infinite angle, where Gymnasium hangs). Only a hand-set state gets there.
const MAX_WRAP_TURNS: f64 = 1e6;

/// Gymnasium's `wrap(x, −π, π)`: shifts by whole turns with while-loops (not a modulo), which
/// rounds differently from `rem_euclid` for angles more than a turn out. Angles beyond
/// [`MAX_WRAP_TURNS`] are wrapped with `rem_euclid` instead, so that a step always ends.
fn wrap(mut x: f64, m: f64, big_m: f64) -> f64 {
    let diff = big_m - m;
    if x.abs() > MAX_WRAP_TURNS * diff {
        return (x - m).rem_euclid(diff) + m;
    }
    while x > big_m {
        x -= diff;
    }
    while x < m {
        x += diff;
    }
    x
}

/// Gymnasium's `bound(x, m, M) = min(max(x, m), M)`.
fn bound(x: f64, m: f64, big_m: f64) -> f64 {
    let x = if m > x { m } else { x };
    if big_m < x { big_m } else { x }
}

impl Env for Acrobot {
    fn id(&self) -> &'static str {
        ID
    }

    fn observation_space(&self) -> Space {
        let high = [1.0, 1.0, 1.0, 1.0, MAX_VEL_1 as f32, MAX_VEL_2 as f32];
        Space::boxed(high.iter().map(|h| -h).collect(), high.to_vec())
    }

    fn action_space(&self) -> Space {
        Space::Discrete { n: 3 }
    }

    fn obs_dim(&self) -> usize {
        6
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng.reseed(seed);
        }
        self.draw_initial_state();
        self.observe_into(obs);
    }

    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome> {
        let torque = AVAIL_TORQUE[discrete_action(ID, action, 3)?];
        let [s0, s1, s2, s3] = self.state;
        let ns = rk4(&[s0, s1, s2, s3, torque]);
        self.state = [
            wrap(ns[0], -PI, PI),
            wrap(ns[1], -PI, PI),
            bound(ns[2], -MAX_VEL_1, MAX_VEL_1),
            bound(ns[3], -MAX_VEL_2, MAX_VEL_2),
        ];
        let terminated = self.terminal();
        let reward = if terminated { 0.0 } else { -1.0 };
        self.observe_into(obs);
        Ok(StepOutcome { reward, terminated, truncated: false })
    }

    fn observe_into(&self, obs: &mut [f32]) {
        let [s0, s1, s2, s3] = self.state;
        obs.copy_from_slice(&[s0.cos(), s0.sin(), s1.cos(), s1.sin(), s2, s3].map(|o| o as f32));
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
