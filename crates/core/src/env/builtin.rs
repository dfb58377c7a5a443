//! herd's built-in environments: their Gymnasium ids, time limits and solve thresholds
//! ([`BUILTINS`] for the classic-control ones, [`MINATAR`] for the MinAtar games, both in
//! [`builtin_specs`]), and [`make`], herd's `gym.make` for them. [`super::EnvRegistry::builtin`]
//! registers every one of them.

pub use super::minatar::MINATAR;
use super::minatar::MinAtar;
use super::no_velocity::NoVelocity;
use super::seeding::{EnvRng, Seeding};
use super::{
    Acrobot, Action, CartPole, Env, LANES, MountainCar, MountainCarContinuous, Pendulum, StepOutcome,
    TimeLimit,
};
use crate::{HerdError, Result, Space};

/// What the registry knows about one environment id.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvSpec {
    /// Gymnasium id.
    pub id: &'static str,
    /// Gymnasium's `max_episode_steps` for the id (the `TimeLimit` that `make` applies);
    /// `None` where the id is registered without one (the MinAtar ids).
    pub max_episode_steps: Option<u32>,
    /// The mean episodic return at which herd calls a run solved (Gymnasium's
    /// `reward_threshold` where it has one; −200 for Pendulum, which has none; herd's own
    /// choice for MinAtar).
    pub solve_threshold: f64,
}

/// The classic-control built-in ids, with Gymnasium 1.4.0's time limits (rl-baselines3-zoo's
/// for the velocity-masked ids, which are their unmasked twins'). The MinAtar ids are in
/// [`MINATAR`]; [`builtin_specs`] lists both.
pub const BUILTINS: [EnvSpec; 7] = [
    EnvSpec { id: "CartPole-v1", max_episode_steps: Some(500), solve_threshold: 475.0 },
    EnvSpec { id: "Acrobot-v1", max_episode_steps: Some(500), solve_threshold: -100.0 },
    EnvSpec { id: "MountainCar-v0", max_episode_steps: Some(200), solve_threshold: -110.0 },
    EnvSpec { id: "MountainCarContinuous-v0", max_episode_steps: Some(999), solve_threshold: 90.0 },
    EnvSpec { id: "Pendulum-v1", max_episode_steps: Some(200), solve_threshold: -200.0 },
    EnvSpec { id: "CartPoleNoVel-v1", max_episode_steps: Some(500), solve_threshold: 475.0 },
    EnvSpec { id: "PendulumNoVel-v1", max_episode_steps: Some(200), solve_threshold: -200.0 },
];

/// Every built-in id: [`BUILTINS`], then [`MINATAR`].
pub fn builtin_specs() -> impl Iterator<Item = &'static EnvSpec> {
    BUILTINS.iter().chain(MINATAR.iter())
}

/// The built-in entry for `id`, or [`HerdError::UnknownEnv`] listing the built-in ids.
pub fn spec(id: &str) -> Result<&'static EnvSpec> {
    builtin_specs().find(|s| s.id == id).ok_or_else(|| HerdError::UnknownEnv {
        id: id.to_string(),
        known: builtin_specs().map(|s| s.id).collect::<Vec<_>>().join(", "),
    })
}

/// Any of herd's built-in environments, unwrapped. An enum rather than a trait object so
/// that vectorised stepping is statically dispatched and inlined. The MinAtar games are boxed
/// (several hundred bytes each), so the enum stays the size of the physics variants.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub enum ClassicEnv {
    /// `CartPole-v1`'s dynamics.
    CartPole(CartPole),
    /// `Acrobot-v1`'s dynamics.
    Acrobot(Acrobot),
    /// `MountainCar-v0`'s dynamics.
    MountainCar(MountainCar),
    /// `MountainCarContinuous-v0`'s dynamics.
    MountainCarContinuous(MountainCarContinuous),
    /// `Pendulum-v1`'s dynamics.
    Pendulum(Pendulum),
    /// `CartPoleNoVel-v1`: CartPole observed without its velocities.
    CartPoleNoVel(NoVelocity<CartPole>),
    /// `PendulumNoVel-v1`: Pendulum observed without its angular velocity.
    PendulumNoVel(NoVelocity<Pendulum>),
    /// The `MinAtar/<Game>-v0|v1` ids ([`super::minatar`]).
    MinAtar(Box<MinAtar>),
}

/// A built-in environment as [`make`] builds it: the physics inside Gymnasium's `TimeLimit`
/// (which only counts steps for the MinAtar ids, registered without a limit).
pub type GymEnv = TimeLimit<ClassicEnv>;

/// Builds a built-in environment with its time limit, like `gym.make(id)`. The generator is
/// seeded from `seed`; `reset(Some(s))` reseeds it as in Gymnasium.
pub fn make(id: &str, seed: u64) -> Result<GymEnv> {
    let spec = spec(id)?;
    let inner = match spec.id {
        "CartPole-v1" => ClassicEnv::CartPole(CartPole::new(seed)),
        "Acrobot-v1" => ClassicEnv::Acrobot(Acrobot::new(seed)),
        "MountainCar-v0" => ClassicEnv::MountainCar(MountainCar::new(seed)),
        "MountainCarContinuous-v0" => ClassicEnv::MountainCarContinuous(MountainCarContinuous::new(seed)),
        "Pendulum-v1" => ClassicEnv::Pendulum(Pendulum::new(seed)),
        "CartPoleNoVel-v1" => ClassicEnv::CartPoleNoVel(NoVelocity::cartpole(seed)),
        "PendulumNoVel-v1" => ClassicEnv::PendulumNoVel(NoVelocity::pendulum(seed)),
        other => match MinAtar::parse_id(other) {
            Some((game, actions)) => ClassicEnv::MinAtar(Box::new(MinAtar::new(game, actions, seed))),
            None => unreachable!("registry entry {other} has no constructor"),
        },
    };
    Ok(TimeLimit::with_limit(inner, spec.max_episode_steps))
}

macro_rules! delegate {
    ($self:ident, $e:ident => $body:expr) => {
        match $self {
            ClassicEnv::CartPole($e) => $body,
            ClassicEnv::Acrobot($e) => $body,
            ClassicEnv::MountainCar($e) => $body,
            ClassicEnv::MountainCarContinuous($e) => $body,
            ClassicEnv::Pendulum($e) => $body,
            ClassicEnv::CartPoleNoVel($e) => $body,
            ClassicEnv::PendulumNoVel($e) => $body,
            ClassicEnv::MinAtar($e) => $body,
        }
    };
}

/// [`make`] with the resets drawn from `seeding`'s generator: with [`Seeding::Gymnasium`],
/// `reset(Some(s))` gives the state of `gym.make(id).reset(seed=s)` and the autoresets after it
/// Gymnasium's too.
pub fn make_seeded(id: &str, seed: u64, seeding: Seeding) -> Result<GymEnv> {
    let mut env = make(id, seed)?;
    env.inner_mut().set_seeding(seeding, seed);
    Ok(env)
}

impl ClassicEnv {
    /// Draws the resets from a generator of kind `seeding` seeded with `seed` from now on (a
    /// later `reset(Some(s))` reseeds it, keeping the kind). The MinAtar games ignore it: they
    /// always draw from the package's own generator (NumPy's `RandomState`), so they are the
    /// package's trajectories under either kind.
    pub fn set_seeding(&mut self, seeding: Seeding, seed: u64) {
        let rng = EnvRng::new(seeding, seed);
        match self {
            ClassicEnv::CartPole(e) => e.rng = rng,
            ClassicEnv::Acrobot(e) => e.rng = rng,
            ClassicEnv::MountainCar(e) => e.rng = rng,
            ClassicEnv::MountainCarContinuous(e) => e.rng = rng,
            ClassicEnv::Pendulum(e) => e.rng = rng,
            ClassicEnv::CartPoleNoVel(e) => e.inner.rng = rng,
            ClassicEnv::PendulumNoVel(e) => e.inner.rng = rng,
            ClassicEnv::MinAtar(_) => {}
        }
    }
}

/// Every element, where none is `None`.
#[inline(always)]
fn all_some<T, const L: usize>(xs: [Option<T>; L]) -> Option<[T; L]> {
    if xs.iter().any(Option::is_none) {
        return None;
    }
    Some(xs.map(|x| x.unwrap_or_else(|| unreachable!("checked above"))))
}

impl Env for ClassicEnv {
    fn id(&self) -> &'static str {
        delegate!(self, e => e.id())
    }
    fn observation_space(&self) -> Space {
        delegate!(self, e => e.observation_space())
    }
    fn action_space(&self) -> Space {
        delegate!(self, e => e.action_space())
    }
    fn obs_dim(&self) -> usize {
        delegate!(self, e => e.obs_dim())
    }
    fn observation_dtype(&self) -> crate::observations::ObsDType {
        delegate!(self, e => e.observation_dtype())
    }
    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        delegate!(self, e => e.reset_into(seed, obs))
    }
    #[inline]
    fn step_into(&mut self, action: Action<'_>, obs: &mut [f32]) -> Result<StepOutcome> {
        delegate!(self, e => e.step_into(action, obs))
    }
    /// CartPole's kernel where all `LANES` environments are CartPole-v1 (or all
    /// CartPoleNoVel-v1); no kernel for the others.
    #[inline]
    fn step_lanes(
        envs: [&mut Self; LANES],
        actions: [Action<'_>; LANES],
        obs: &mut [f32],
    ) -> Option<[StepOutcome; LANES]> {
        let mut envs = envs;
        if let Some(carts) = all_some(envs.each_mut().map(|e| match e {
            ClassicEnv::CartPole(c) => Some(c),
            _ => None,
        })) {
            return CartPole::step_lanes(carts, actions, obs);
        }
        let masked = all_some(envs.each_mut().map(|e| match e {
            ClassicEnv::CartPoleNoVel(c) => Some(c),
            _ => None,
        }))?;
        NoVelocity::step_lanes(masked, actions, obs)
    }
    fn observe_into(&self, obs: &mut [f32]) {
        delegate!(self, e => e.observe_into(obs))
    }
    fn state(&self) -> Vec<f64> {
        delegate!(self, e => e.state())
    }
    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        delegate!(self, e => e.set_state(state))
    }
}
