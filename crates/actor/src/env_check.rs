//! Checking a [`VectorEnv`]: [`compare`] steps two implementations of the same environment
//! with the same random actions and reports the first difference (herd's native CartPole
//! against Gymnasium's through the bridge, say); [`random_steps`] steps one alone and reports
//! its speed and ranges, failing on a NaN. `herd env check` prints their reports.

use std::fmt;
use std::time::Instant;

use herd_core::{Actions, HerdError, Result, Space, VectorEnv};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// The first place where two vector environments disagreed.
#[derive(Debug, Clone, PartialEq)]
pub struct Difference {
    /// Steps taken before it (0: right after the reset).
    pub step: usize,
    /// The environment index (`None` for a difference of the whole batch, such as its spaces).
    pub env: Option<usize>,
    /// What differed: `obs`, `reward`, `terminated`, `truncated`, `final_obs`, `episode`,
    /// `spaces`.
    pub field: &'static str,
    /// The first environment's value.
    pub a: String,
    /// The second environment's value.
    pub b: String,
}

/// What [`compare`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct CompareReport {
    /// The ids of the two environments.
    pub ids: (String, String),
    /// Environments per batch.
    pub num_envs: usize,
    /// Vectorised steps compared (up to and including the one that differed).
    pub steps: usize,
    /// Episodes that ended, identically, in both.
    pub episodes: usize,
    /// The first difference, if any.
    pub difference: Option<Difference>,
}

impl CompareReport {
    /// Whether every step was identical.
    pub fn identical(&self) -> bool {
        self.difference.is_none()
    }
}

impl fmt::Display for CompareReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (a, b) = &self.ids;
        match &self.difference {
            None => write!(
                f,
                "{a} and {b} are identical: {} steps × {} environments, {} episodes (observations and \
                 rewards bitwise, flags, final observations and episode returns)",
                self.steps, self.num_envs, self.episodes
            ),
            Some(d) => {
                let env = d.env.map_or_else(String::new, |i| format!(", environment {i}"));
                write!(
                    f,
                    "{a} and {b} differ at step {}{env} in {}:\n  {a}: {}\n  {b}: {}\n(identical before: {} \
                     episodes)",
                    d.step, d.field, d.a, d.b, self.episodes
                )
            }
        }
    }
}

/// A batch of uniform random actions for `space` (discrete `0..n`; a box as
/// [`Space::sample_into`] draws it).
#[derive(Debug)]
struct RandomActions {
    discrete: Vec<i64>,
    continuous: Vec<f32>,
}

impl RandomActions {
    fn new(space: &Space, n: usize) -> Self {
        match space {
            Space::Discrete { .. } => Self { discrete: vec![0; n], continuous: Vec::new() },
            Space::Box { .. } => Self { discrete: Vec::new(), continuous: vec![0.0; n * space.flat_dim()] },
        }
    }

    fn draw(&mut self, space: &Space, rng: &mut SmallRng) -> Actions<'_> {
        match space {
            Space::Discrete { n } => {
                for a in &mut self.discrete {
                    *a = rng.random_range(0..*n as i64);
                }
                Actions::Discrete(&self.discrete)
            }
            Space::Box { .. } => {
                for row in self.continuous.chunks_exact_mut(space.flat_dim()) {
                    space.sample_into(rng, row);
                }
                Actions::Continuous(&self.continuous)
            }
        }
    }
}

fn first_diff<T: PartialEq + fmt::Debug>(
    step: usize,
    field: &'static str,
    width: usize,
    a: &[T],
    b: &[T],
    same: impl Fn(&T, &T) -> bool,
) -> Option<Difference> {
    let at = a.iter().zip(b).position(|(x, y)| !same(x, y))?;
    let env = at / width.max(1);
    let row = |v: &[T]| {
        if width == 1 { format!("{:?}", v[at]) } else { format!("{:?}", &v[env * width..][..width]) }
    };
    Some(Difference { step, env: Some(env), field, a: row(a), b: row(b) })
}

fn bits(x: &f32, y: &f32) -> bool {
    x.to_bits() == y.to_bits()
}

/// The first difference between the state of `a` and `b` after `step` steps.
fn diff_state(step: usize, a: &dyn VectorEnv, b: &dyn VectorEnv) -> Option<Difference> {
    let d = a.obs_dim();
    first_diff(step, "obs", d, a.obs(), b.obs(), bits)
        .or_else(|| first_diff(step, "reward", 1, a.rewards(), b.rewards(), bits))
        .or_else(|| first_diff(step, "terminated", 1, a.terminated(), b.terminated(), PartialEq::eq))
        .or_else(|| first_diff(step, "truncated", 1, a.truncated(), b.truncated(), PartialEq::eq))
        .or_else(|| {
            (0..a.num_envs()).find_map(|i| {
                let (x, y) = (a.final_obs(i)?, b.final_obs(i)?);
                first_diff(step, "final_obs", d, x, y, bits).map(|df| Difference { env: Some(i), ..df })
            })
        })
        .or_else(|| {
            let (x, y) = (a.completed_episodes(), b.completed_episodes());
            let same = |p: &herd_core::EpisodeRecord, q: &herd_core::EpisodeRecord| {
                p.env == q.env
                    && p.episode_return.to_bits() == q.episode_return.to_bits()
                    && p.length == q.length
                    && p.truncated == q.truncated
            };
            if x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same(p, q)) {
                return None;
            }
            let env = x.iter().zip(y).find(|(p, q)| !same(p, q)).map(|(p, _)| p.env);
            Some(Difference { step, env, field: "episode", a: format!("{x:?}"), b: format!("{y:?}") })
        })
}

/// Steps `a` and `b` (the same environment, built with the same seeds and count) `steps` times
/// with the same uniform random actions (drawn from a generator seeded `rng_seed`), comparing
/// observations and rewards bitwise, the flags, the final observations of ended episodes and
/// the completed episodes after the reset and after every step; stops at the first difference.
///
/// An error of either environment's step is returned as it is.
pub fn compare(
    a: &mut dyn VectorEnv,
    b: &mut dyn VectorEnv,
    steps: usize,
    rng_seed: u64,
) -> Result<CompareReport> {
    let mut report = CompareReport {
        ids: (a.id().to_string(), b.id().to_string()),
        num_envs: a.num_envs(),
        steps: 0,
        episodes: 0,
        difference: None,
    };
    let shape = |v: &dyn VectorEnv| {
        format!(
            "{} × {} obs {} actions {}",
            v.num_envs(),
            v.obs_dim(),
            v.observation_space(),
            v.action_space()
        )
    };
    if a.num_envs() != b.num_envs()
        || a.obs_dim() != b.obs_dim()
        || a.observation_space() != b.observation_space()
        || a.action_space() != b.action_space()
    {
        report.difference =
            Some(Difference { step: 0, env: None, field: "spaces", a: shape(a), b: shape(b) });
        return Ok(report);
    }
    if let Some(d) = diff_state(0, a, b) {
        report.difference = Some(d);
        return Ok(report);
    }
    let space = a.action_space().clone();
    let mut rng = SmallRng::seed_from_u64(rng_seed);
    let mut actions = RandomActions::new(&space, a.num_envs());
    for step in 1..=steps {
        let batch = actions.draw(&space, &mut rng);
        a.step(batch)?;
        b.step(batch)?;
        report.steps = step;
        if let Some(d) = diff_state(step, a, b) {
            report.difference = Some(d);
            return Ok(report);
        }
        report.episodes += a.completed_episodes().len();
    }
    Ok(report)
}

/// What [`random_steps`] measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Stats {
    /// The environment id.
    pub id: String,
    /// Environments per batch.
    pub num_envs: usize,
    /// Vectorised steps taken.
    pub steps: usize,
    /// Wall time of the steps, in seconds (drawing the actions included).
    pub seconds: f64,
    /// Environment steps per second (`steps × num_envs / seconds`).
    pub env_steps_per_second: f64,
    /// Episodes that ended.
    pub episodes: usize,
    /// Their mean return (`None` when none ended).
    pub mean_return: Option<f64>,
    /// The smallest observation component seen.
    pub obs_min: f32,
    /// The largest observation component seen.
    pub obs_max: f32,
}

impl fmt::Display for Stats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mean = self.mean_return.map_or_else(|| "none ended".into(), |m| format!("mean return {m:.3}"));
        write!(
            f,
            "{}: {} steps × {} environments in {:.3} s ({:.0} env steps/s); {} episodes, {mean}; observations \
             in [{}, {}]",
            self.id,
            self.steps,
            self.num_envs,
            self.seconds,
            self.env_steps_per_second,
            self.episodes,
            self.obs_min,
            self.obs_max
        )
    }
}

/// Steps `v` `steps` times with uniform random actions (generator seeded `seed`), timing it;
/// a NaN in an observation, a final observation or a reward is an error naming the step and
/// the environment.
pub fn random_steps(v: &mut dyn VectorEnv, steps: usize, seed: u64) -> Result<Stats> {
    let space = v.action_space().clone();
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut actions = RandomActions::new(&space, v.num_envs());
    let (mut obs_min, mut obs_max) = (f32::INFINITY, f32::NEG_INFINITY);
    let (mut episodes, mut return_sum) = (0usize, 0.0f64);
    let d = v.obs_dim().max(1);
    let mut check = |step: usize, v: &dyn VectorEnv| -> Result<()> {
        let nan = |what: &str, at: usize, width: usize| HerdError::EnvFailed {
            env: v.id().to_string(),
            message: format!("NaN in the {what} of environment {} at step {step}", at / width),
        };
        if let Some(at) = v.obs().iter().position(|x| x.is_nan()) {
            return Err(nan("observation", at, d));
        }
        if let Some(at) = v.rewards().iter().position(|x| x.is_nan()) {
            return Err(nan("reward", at, 1));
        }
        for i in 0..v.num_envs() {
            if v.final_obs(i).is_some_and(|o| o.iter().any(|x| x.is_nan())) {
                return Err(nan("final observation", i, 1));
            }
        }
        for &x in v.obs() {
            obs_min = obs_min.min(x);
            obs_max = obs_max.max(x);
        }
        Ok(())
    };
    check(0, v)?;
    let start = Instant::now();
    for step in 1..=steps {
        v.step(actions.draw(&space, &mut rng))?;
        check(step, v)?;
        episodes += v.completed_episodes().len();
        return_sum += v.completed_episodes().iter().map(|e| e.episode_return).sum::<f64>();
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(Stats {
        id: v.id().to_string(),
        num_envs: v.num_envs(),
        steps,
        seconds,
        env_steps_per_second: (steps * v.num_envs()) as f64 / seconds.max(f64::MIN_POSITIVE),
        episodes,
        mean_return: (episodes > 0).then(|| return_sum / episodes as f64),
        obs_min,
        obs_max,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use herd_core::VecEnv;

    #[test]
    fn the_same_env_twice_is_identical_and_a_different_seed_is_not() {
        let mut a = VecEnv::make("CartPole-v1", 4, 7, 1).unwrap();
        let mut b = VecEnv::make("CartPole-v1", 4, 7, 1).unwrap();
        let r = compare(&mut a, &mut b, 2000, 1).unwrap();
        assert!(r.identical() && r.steps == 2000 && r.episodes > 50, "{r}");
        assert!(r.to_string().contains("identical"), "{r}");
        let mut c = VecEnv::make("CartPole-v1", 4, 8, 1).unwrap();
        let r = compare(&mut a, &mut c, 10, 1).unwrap();
        let d = r.difference.clone().unwrap();
        assert_eq!((d.step, d.env, d.field), (0, Some(0), "obs"), "{r}");
        assert!(r.to_string().contains("differ at step 0, environment 0 in obs"), "{r}");
    }

    #[test]
    fn random_steps_reports_episodes_and_ranges() {
        let mut v = VecEnv::make("Pendulum-v1", 2, 0, 1).unwrap();
        let s = random_steps(&mut v, 1000, 3).unwrap();
        assert_eq!((s.steps, s.episodes), (1000, 10), "{s}");
        assert!(s.obs_min >= -8.0 && s.obs_max <= 8.0 && s.mean_return.unwrap() < 0.0, "{s}");
    }
}
