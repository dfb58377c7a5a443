//! MountainCarContinuous-v0, a port of
//! `gymnasium/envs/classic_control/continuous_mountain_car.py` (Gymnasium 1.4.0,
//! `Continuous_MountainCarEnv.step` and `reset`) that reproduces numpy 2's float32 arithmetic,
//! bit-identical to it on the reference trajectories.
//!
//! The mountain car with a continuous push a ∈ [−1, 1] (power 0.0015) and the flag at 0.45:
//!
//! ```text
//! F = min(max(a, −1), 1)
//! v ← v + (F·0.0015 − 0.0025·cos(3p)), then clipped to ±0.07
//! p ← p + v, then clipped to [−1.2, 0.6];   v ← 0 if p = −1.2 and v < 0
//! terminated = p ≥ 0.45 and v ≥ 0;   reward = 100·terminated − 0.1·a²  (a unclipped)
//! ```
//!
//! Float notes. Gymnasium stores the state as a float32 array after every step, while the reset
//! state is float64. Under numpy ≥ 2 (NEP 50) a Python float is "weak": `np.float32 op float`
//! is computed in float32 (the float rounded to float32 first), comparisons included, while
//! `np.float32 op np.float64` promotes to float64. The clipping `min(max(a, −1.0), 1.0)` yields
//! the Python float ±1.0 when it clips and the np.float32 action otherwise, so even the type of
//! the force depends on the action. [`Num`] tracks these three kinds of number through the step
//! so that every operation rounds where Gymnasium's does. The reward is plain float64
//! (`math.pow` converts the action to a Python float; its square is exact).

use crate::env::seeding::{EnvRng, Seeding};

use super::{Action, Env, StepOutcome, check_state_len, scalar_continuous_action};
use crate::{Result, Space};

const ID: &str = "MountainCarContinuous-v0";
const STATE_LAYOUT: &str = "position, velocity";

const MIN_ACTION: f64 = -1.0;
const MAX_ACTION: f64 = 1.0;
const MIN_POSITION: f64 = -1.2;
const MAX_POSITION: f64 = 0.6;
const MAX_SPEED: f64 = 0.07;
/// 0.45, not MountainCar-v0's 0.5 (Gymnasium follows Arnaud de Broissia's version here).
const GOAL_POSITION: f64 = 0.45;
const GOAL_VELOCITY: f64 = 0.0;
const POWER: f64 = 0.0015;
const GRAVITY: f64 = 0.0025;
/// A new episode starts at rest at a position drawn from U(RESET_LOW, RESET_HIGH).
const RESET_LOW: f64 = -0.6;
const RESET_HIGH: f64 = -0.4;
/// The reward for reaching the flag.
const GOAL_REWARD: f64 = 100.0;
/// Weight of the squared (unclipped) action in the cost.
const ACTION_COST: f64 = 0.1;

/// A number as Python/numpy 2 types it during Gymnasium's step.
#[derive(Debug, Clone, Copy)]
enum Num {
    /// A Python `float` (or `int`): weakly typed, it adopts the other operand's precision.
    Py(f64),
    /// An `np.float32` scalar.
    F32(f32),
    /// An `np.float64` scalar.
    F64(f64),
}

/// The precision an operation between two [`Num`]s runs in, by NEP 50's promotion rules.
enum Promoted {
    Py(f64, f64),
    F32(f32, f32),
    F64(f64, f64),
}

impl Num {
    fn value(self) -> f64 {
        match self {
            Num::Py(x) | Num::F64(x) => x,
            Num::F32(x) => f64::from(x),
        }
    }

    fn promote(self, other: Num) -> Promoted {
        use Num::*;
        match (self, other) {
            (Py(a), Py(b)) => Promoted::Py(a, b),
            (F32(a), F32(b)) => Promoted::F32(a, b),
            // A weak Python float is rounded to the numpy operand's float32.
            (F32(a), Py(b)) => Promoted::F32(a, b as f32),
            (Py(a), F32(b)) => Promoted::F32(a as f32, b),
            (a, b) => Promoted::F64(a.value(), b.value()),
        }
    }

    fn arith(self, other: Num, f32_op: fn(f32, f32) -> f32, f64_op: fn(f64, f64) -> f64) -> Num {
        match self.promote(other) {
            Promoted::Py(a, b) => Num::Py(f64_op(a, b)),
            Promoted::F32(a, b) => Num::F32(f32_op(a, b)),
            Promoted::F64(a, b) => Num::F64(f64_op(a, b)),
        }
    }

    fn add(self, other: Num) -> Num {
        self.arith(other, |a, b| a + b, |a, b| a + b)
    }

    fn sub(self, other: Num) -> Num {
        self.arith(other, |a, b| a - b, |a, b| a - b)
    }

    fn mul(self, other: Num) -> Num {
        self.arith(other, |a, b| a * b, |a, b| a * b)
    }

    /// `self < other`, compared in the promoted precision.
    fn lt(self, other: Num) -> bool {
        match self.promote(other) {
            Promoted::F32(a, b) => a < b,
            Promoted::Py(a, b) | Promoted::F64(a, b) => a < b,
        }
    }

    /// `self > other`, compared in the promoted precision.
    fn gt(self, other: Num) -> bool {
        other.lt(self)
    }

    /// `self == other`, compared in the promoted precision.
    fn eq(self, other: Num) -> bool {
        match self.promote(other) {
            Promoted::F32(a, b) => a == b,
            Promoted::Py(a, b) | Promoted::F64(a, b) => a == b,
        }
    }

    /// `self >= other`, compared in the promoted precision.
    fn ge(self, other: Num) -> bool {
        match self.promote(other) {
            Promoted::F32(a, b) => a >= b,
            Promoted::Py(a, b) | Promoted::F64(a, b) => a >= b,
        }
    }
}

/// The continuous mountain-car task, Gymnasium's `Continuous_MountainCarEnv` (unwrapped: it
/// never truncates).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct MountainCarContinuous {
    /// `[position, velocity]`; float32-exact when `state_is_f32`.
    state: [f64; 2],
    /// Whether Gymnasium's state array has dtype float32 (after any step, or
    /// [`MountainCarContinuous::set_state_f32`]) rather than float64 (after a reset or
    /// [`Env::set_state`]). It decides the precision of the next step's arithmetic.
    state_is_f32: bool,
    pub(crate) rng: EnvRng,
}

impl MountainCarContinuous {
    /// A new environment whose generator is seeded with `seed`. It starts in a state drawn as
    /// `reset(Some(seed))` would draw it, so it can be stepped at once.
    pub fn new(seed: u64) -> Self {
        let mut env = Self { state: [0.0; 2], state_is_f32: false, rng: EnvRng::new(Seeding::Herd, seed) };
        env.draw_initial_state();
        env
    }

    /// Sets a float32 state, as `env.unwrapped.state = np.array(state, dtype=np.float32)` does:
    /// the next step then computes in float32, like every step after the first.
    pub fn set_state_f32(&mut self, state: &[f32]) -> Result<()> {
        if state.len() != 2 {
            return Err(crate::HerdError::StateLength {
                env: ID,
                expected: 2,
                got: state.len(),
                layout: STATE_LAYOUT,
            });
        }
        self.state = [f64::from(state[0]), f64::from(state[1])];
        self.state_is_f32 = true;
        Ok(())
    }

    fn draw_initial_state(&mut self) {
        self.state = [self.rng.uniform(RESET_LOW, RESET_HIGH), 0.0];
        self.state_is_f32 = false;
    }

    /// The state components as the numpy scalars that `self.state[i]` yields.
    fn scalars(&self) -> (Num, Num) {
        let [p, v] = self.state;
        if self.state_is_f32 { (Num::F32(p as f32), Num::F32(v as f32)) } else { (Num::F64(p), Num::F64(v)) }
    }
}

impl Env for MountainCarContinuous {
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
        Space::uniform_box(MIN_ACTION as f32, MAX_ACTION as f32, 1)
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
        let a = scalar_continuous_action(ID, action)?;
        let (mut position, mut velocity) = self.scalars();

        // Python's max(x, y) returns y only if y > x, and min(x, y) returns y only if y < x.
        let action = Num::F32(a);
        let force = if Num::Py(MIN_ACTION).gt(action) { Num::Py(MIN_ACTION) } else { action };
        let force = if Num::Py(MAX_ACTION).lt(force) { Num::Py(MAX_ACTION) } else { force };

        // `math.cos` returns a Python float whatever the type of `3 * position`.
        let cos = Num::Py(Num::Py(3.0).mul(position).value().cos());
        let accel = force.mul(Num::Py(POWER)).sub(Num::Py(GRAVITY).mul(cos));
        velocity = velocity.add(accel);
        if velocity.gt(Num::Py(MAX_SPEED)) {
            velocity = Num::Py(MAX_SPEED);
        }
        if velocity.lt(Num::Py(-MAX_SPEED)) {
            velocity = Num::Py(-MAX_SPEED);
        }
        position = position.add(velocity);
        if position.gt(Num::Py(MAX_POSITION)) {
            position = Num::Py(MAX_POSITION);
        }
        if position.lt(Num::Py(MIN_POSITION)) {
            position = Num::Py(MIN_POSITION);
        }
        if position.eq(Num::Py(MIN_POSITION)) && velocity.lt(Num::Py(0.0)) {
            velocity = Num::Py(0.0);
        }

        let terminated = position.ge(Num::Py(GOAL_POSITION)) && velocity.ge(Num::Py(GOAL_VELOCITY));
        let a = f64::from(a);
        let goal = if terminated { GOAL_REWARD } else { 0.0 };
        let reward = goal - a * a * ACTION_COST;

        // `np.array([position, velocity], dtype=np.float32)`.
        self.state = [position, velocity].map(|x| f64::from(x.value() as f32));
        self.state_is_f32 = true;
        self.observe_into(obs);
        Ok(StepOutcome { reward, terminated, truncated: false })
    }

    fn observe_into(&self, obs: &mut [f32]) {
        obs.copy_from_slice(&self.state.map(|s| s as f32));
    }

    fn state(&self) -> Vec<f64> {
        self.state.to_vec()
    }

    /// Sets a float64 state, as `env.unwrapped.state = np.array(state)` does: the next step
    /// then computes in float64, like the first step after a reset.
    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        check_state_len(ID, state, 2, STATE_LAYOUT)?;
        self.state.copy_from_slice(state);
        self.state_is_f32 = false;
        Ok(())
    }
}
