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
use crate::env::simd::Real;

use super::{Action, Env, LANES, StepOutcome, check_state_len, discrete_action};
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
        self.state = initial_state(&mut self.rng);
        self.steps_beyond_terminated = None;
    }

    /// An environment in exactly this state (for [`super::CartPoleVec`]'s snapshots).
    pub(crate) fn from_parts(state: [f64; 4], steps_beyond_terminated: Option<u32>, rng: EnvRng) -> Self {
        Self { state, steps_beyond_terminated, rng }
    }

    /// The state, `steps_beyond_terminated` and generator, as [`CartPole::from_parts`] takes them.
    pub(crate) fn into_parts(self) -> ([f64; 4], Option<u32>, EnvRng) {
        (self.state, self.steps_beyond_terminated, self.rng)
    }

    /// Applies Gymnasium's termination and reward rules to the state just stepped into.
    #[inline(always)]
    fn settle(&mut self) -> StepOutcome {
        self.reward(is_terminal(&self.state))
    }

    /// The step's outcome given whether its new state is terminal.
    #[inline(always)]
    fn reward(&mut self, terminated: bool) -> StepOutcome {
        let reward = reward_of(terminated, &mut self.steps_beyond_terminated);
        StepOutcome { reward, terminated, truncated: false }
    }
}

/// A new episode's state, `[x, ẋ, θ, θ̇]` each from U(−0.05, 0.05), drawn in that order.
#[inline]
pub(crate) fn initial_state(rng: &mut EnvRng) -> [f64; 4] {
    std::array::from_fn(|_| rng.uniform(-RESET_BOUND, RESET_BOUND))
}

/// Whether a state is terminal: Gymnasium's four comparisons, kept as they are (a NaN state
/// does not terminate, where `!(-b..=b).contains(&x)` would say it does; the vector kernels
/// make the same four).
#[inline(always)]
pub(crate) fn is_terminal(&[x, _, theta, _]: &[f64; 4]) -> bool {
    #[allow(clippy::manual_range_contains)]
    let out = x < -X_THRESHOLD
        || x > X_THRESHOLD
        || theta < -THETA_THRESHOLD_RADIANS
        || theta > THETA_THRESHOLD_RADIANS;
    out
}

/// The reward of a step whose new state is (or is not) terminal, updating Gymnasium's
/// `steps_beyond_terminated`: the terminating step is rewarded, no step after it while the
/// state stays out of bounds; a state that comes back within bounds is rewarded again.
#[inline(always)]
pub(crate) fn reward_of(terminated: bool, steps_beyond_terminated: &mut Option<u32>) -> f64 {
    if !terminated {
        1.0
    } else if let Some(steps) = steps_beyond_terminated.as_mut() {
        *steps = steps.saturating_add(1);
        0.0
    } else {
        *steps_beyond_terminated = Some(0);
        1.0
    }
}

/// [`is_terminal`] for four lanes at once: bit `k` set where lane `k`'s new state is terminal,
/// the same four comparisons (false for NaN). Only inside an `avx2,fma` function (see
/// [`crate::env::simd::x86`]): both vector kernels, [`Env::step_lanes`]'s and
/// [`super::CartPoleVec`]'s, test termination with it.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn terminal_lanes(x: R4, theta: R4) -> u32 {
    let (x_max, theta_max) = (R4::splat(X_THRESHOLD), R4::splat(THETA_THRESHOLD_RADIANS));
    x.lt_mask(-x_max) | x_max.lt_mask(x) | theta.lt_mask(-theta_max) | theta_max.lt_mask(theta)
}
/// Four float64 lanes.
#[cfg(target_arch = "x86_64")]
type R4 = crate::env::simd::x86::F64x4;

/// The force of action 0 (push left) or 1 (push right).
#[inline(always)]
pub(crate) fn force_of(action: usize) -> f64 {
    if action == 1 { FORCE_MAG } else { -FORCE_MAG }
}

/// One step of the dynamics from `[x, ẋ, θ, θ̇]`, given `sin θ` and `cos θ`, for one
/// environment (`f64`) or for lanes of them ([`Real`]): one expression, rounded the same way.
#[inline(always)]
pub(crate) fn next_state<R: Real>(state: [R; 4], force: R, sintheta: R, costheta: R) -> [R; 4] {
    let c = R::splat;
    let [x, x_dot, theta, theta_dot] = state;
    let temp = (force + c(POLEMASS_LENGTH) * (theta_dot * theta_dot) * sintheta) / c(TOTAL_MASS);
    let thetaacc = (c(GRAVITY) * sintheta - costheta * temp)
        / (c(LENGTH) * (c(4.0 / 3.0) - c(MASSPOLE) * (costheta * costheta) / c(TOTAL_MASS)));
    let xacc = temp - c(POLEMASS_LENGTH) * thetaacc * costheta / c(TOTAL_MASS);
    // Explicit Euler: positions advance with the velocities of the previous state.
    let tau = c(TAU);
    [x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc]
}

/// The vectorised form of [`next_state`], compiled for the CPU's vector instructions.
mod lanes {
    use super::{CartPole, LANES};

    /// Steps every lane's state with [`super::next_state`] and writes its observation (row
    /// `k` of `obs` for lane `k`); returns the lanes whose new state is terminal (bit `k`, the
    /// comparisons of [`CartPole::settle`]), or `None`, with nothing changed, where this CPU
    /// has no kernel (AVX2 and FMA on x86-64: the certified `sin`/`cos` need the FMA).
    #[inline]
    pub(super) fn step(
        envs: &mut [&mut CartPole; LANES],
        force: &[f64; LANES],
        obs: &mut [f32; 4 * LANES],
    ) -> Option<u32> {
        #[cfg(target_arch = "x86_64")]
        {
            if crate::env::simd::has_avx2_fma() {
                // SAFETY: the CPU has the features the function is compiled for.
                return Some(unsafe { avx2::step(envs, force, obs) });
            }
            None
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (envs, force, obs);
            None
        }
    }

    #[cfg(target_arch = "x86_64")]
    mod avx2 {
        use super::super::{CartPole, next_state, terminal_lanes};
        use super::LANES;
        use crate::env::simd::Real;
        use crate::env::simd::x86::F64x4;
        use crate::env::trig::{fix_uncertified, sin_cos_x4};

        /// AVX2 registers per call.
        const G: usize = LANES / 4;
        const _: () = assert!(LANES.is_multiple_of(4), "whole AVX2 registers of float64 lanes");

        /// Struct-of-arrays across the lanes: the states are loaded one register per
        /// environment and transposed, so each expression is one vector instruction per four
        /// environments, the registers' chains independent of each other; the new states and
        /// observations are transposed back and stored one register per environment. (No
        /// closures here: they would not be compiled with this function's features.)
        #[target_feature(enable = "avx2,fma")]
        pub(super) fn step(
            envs: &mut [&mut CartPole; LANES],
            force: &[f64; LANES],
            obs: &mut [f32; 4 * LANES],
        ) -> u32 {
            let zero = F64x4::splat(0.0);
            let mut fields = [[zero; 4]; G];
            let mut sin = [zero; G];
            let mut cos = [zero; G];
            let mut certified = [(0u32, 0u32); G];
            for g in 0..G {
                let e = &envs[4 * g..4 * g + 4];
                fields[g] = F64x4::transpose([
                    F64x4::load(&e[0].state),
                    F64x4::load(&e[1].state),
                    F64x4::load(&e[2].state),
                    F64x4::load(&e[3].state),
                ]);
                (sin[g], cos[g], certified[g]) = sin_cos_x4(fields[g][2]);
            }
            for g in 0..G {
                if certified[g] != (0b1111, 0b1111) {
                    (sin[g], cos[g]) = fix_uncertified(fields[g][2], sin[g], cos[g], certified[g]);
                }
            }
            let mut terminated = 0;
            let (force, _) = force.as_chunks::<4>();
            let (obs, _) = obs.as_chunks_mut::<4>();
            for g in 0..G {
                let new = next_state(fields[g], F64x4::load(&force[g]), sin[g], cos[g]);
                terminated |= terminal_lanes(new[0], new[2]) << (4 * g);
                let rows = F64x4::transpose(new);
                for (k, row) in rows.into_iter().enumerate() {
                    let i = 4 * g + k;
                    row.store(&mut envs[i].state);
                    row.store_f32(&mut obs[i]);
                }
            }
            terminated
        }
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
        let force = force_of(discrete_action(ID, action, 2)?);
        let theta = self.state[2];
        self.state = next_state(self.state, force, theta.sin(), theta.cos());
        let outcome = self.settle();
        self.observe_into(obs);
        Ok(outcome)
    }

    /// `LANES` cart-poles in one vectorised kernel (AVX2 + FMA on x86-64; elsewhere `None`):
    /// the same expressions, lane by lane, and `sin`/`cos` from [`super::trig`], which are
    /// the libm's to the bit, so every lane is exactly what `step_into` gives.
    fn step_lanes(
        envs: [&mut Self; LANES],
        actions: [Action<'_>; LANES],
        obs: &mut [f32],
    ) -> Option<[StepOutcome; LANES]> {
        let mut force = [0.0; LANES];
        for (f, a) in force.iter_mut().zip(actions) {
            *f = match a {
                Action::Discrete(a @ (0 | 1)) => force_of(a as usize),
                _ => return None,
            };
        }
        let mut envs = envs;
        let obs: &mut [f32; 4 * LANES] = obs.try_into().ok()?;
        let terminated = lanes::step(&mut envs, &force, obs)?;
        Some(std::array::from_fn(|k| envs[k].reward(terminated & (1 << k) != 0)))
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
