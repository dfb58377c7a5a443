//! [`VecEnv`]: N environments stepped together into struct-of-arrays buffers.
//!
//! Observations of all environments live in one contiguous `[N × obs_dim]` f32 buffer (the
//! layout a batched policy forward pass wants), next to `[N]` buffers of rewards, `terminated`
//! and `truncated`. Environments reset themselves when an episode ends. By default this is
//! Gymnasium's "same-step" autoreset, as in Stable-Baselines3 and herd's actor: after `step`,
//! `obs()` holds the first observation of the new episode, and `final_obs(i)` the last
//! observation of the one that just ended, so a truncated episode can be bootstrapped from it.
//! [`AutoReset::NextStep`] is Gymnasium 1.x's default instead: `obs()` holds the last
//! observation, and the next `step` resets that environment (ignoring its action) and reports
//! reward 0 with neither flag set. Both modes reset from the environment's own random stream,
//! so the episodes are the same. Completed episodes' returns and lengths are collected per step.
//!
//! Environment `i` is seeded with `seed + i` on the first reset (Gymnasium's vector-env
//! convention) and then owns its own random stream, so trajectories do not depend on the thread
//! count. With `threads > 1` and enough environments, contiguous chunks of environments are
//! stepped in parallel on a small fork-join pool of its own. A step never allocates.
//!
//! [`VecEnv::snapshot`] and [`VecEnv::restore`] save and restore everything that decides the
//! future (every environment's physics, step counter and random generator, the running episode
//! returns, the current observations), so a deterministic run can resume exactly.

use crate::env::fork_join::{Splitter, part_range};
use crate::env::{Action, Env, GymEnv, LANES, Seeding, make_seeded};
use crate::{HerdError, Result, Space};

/// Everything a [`VecEnv`] needs to continue exactly where it was (see [`VecEnv::snapshot`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VecEnvSnapshot<E> {
    /// The environments, with their generators and time-limit counters.
    pub envs: Vec<E>,
    /// Return so far of each running episode.
    pub ep_return: Vec<f64>,
    /// Length so far of each running episode.
    pub ep_len: Vec<u32>,
    /// The current observations, `[N × obs_dim]`.
    pub obs: Vec<f32>,
    /// [`AutoReset::NextStep`]: the environments whose next step is a reset (empty otherwise,
    /// and then not written, so same-step snapshots keep their format).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pending_reset: Vec<bool>,
}

/// When an environment whose episode ended is reset (Gymnasium's `AutoresetMode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AutoReset {
    /// In the step that ends the episode; its last observation goes to `final_obs`.
    #[default]
    SameStep,
    /// In the environment's next step, whose action is ignored.
    NextStep,
}

/// One batch of actions for all N environments.
#[derive(Debug, Clone, Copy)]
pub enum Actions<'a> {
    /// `[N]` indices for a `Discrete` action space.
    Discrete(&'a [i64]),
    /// `[N × act_dim]` row-major floats for a `Box` action space.
    Continuous(&'a [f32]),
}

impl Actions<'_> {
    /// Checks a batch for `n` environments of `env` acting in `space`: the right kind and
    /// length, discrete actions in `0..n`, continuous components finite. Every
    /// [`crate::VectorEnv`] checks its actions with this before any environment moves.
    #[inline]
    pub fn validate(self, env: &'static str, n: usize, space: &Space) -> Result<()> {
        match (self, space) {
            (Actions::Discrete(a), Space::Discrete { n: k }) => {
                if a.len() != n {
                    return Err(HerdError::ActionLength { env, expected: n, got: a.len() });
                }
                // A branch-free pass (vectorised) first; the search only where it failed.
                let k = *k as i64;
                if a.iter().fold(false, |bad, &x| bad | !(0..k).contains(&x))
                    && let Some(&bad) = a.iter().find(|&&x| !(0..k).contains(&x))
                {
                    return Err(HerdError::ActionOutOfRange { env, action: bad, n: k as usize });
                }
            }
            (Actions::Continuous(a), Space::Box { .. }) => {
                let expected = n * space.flat_dim();
                if a.len() != expected {
                    return Err(HerdError::ActionLength { env, expected, got: a.len() });
                }
                if let Some(index) = a.iter().position(|x| !x.is_finite()) {
                    return Err(HerdError::NonFiniteAction { env, index, value: a[index] });
                }
            }
            (Actions::Discrete(_), Space::Box { .. }) => {
                return Err(HerdError::ActionKind { env, expected: "continuous", got: "discrete" });
            }
            (Actions::Continuous(_), Space::Discrete { .. }) => {
                return Err(HerdError::ActionKind { env, expected: "discrete", got: "continuous" });
            }
        }
        Ok(())
    }
}

/// An episode that ended during the last step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeRecord {
    /// Index of the environment it ran in.
    pub env: usize,
    /// Undiscounted sum of rewards (float64, as Gymnasium's `RecordEpisodeStatistics`).
    pub episode_return: f64,
    /// Number of steps.
    pub length: u32,
    /// Whether it ended by the time limit rather than a terminal state.
    pub truncated: bool,
}

/// An environment with its running episode statistics.
#[derive(Debug, Clone)]
struct Slot<E> {
    env: E,
    ep_return: f64,
    ep_len: u32,
    /// Return and length of the episode that ended on the last step (valid where done).
    last_return: f64,
    last_len: u32,
    /// [`AutoReset::NextStep`]: the next step resets this environment.
    pending_reset: bool,
}

/// The per-chunk view that one worker steps: the same ranges of every buffer.
struct Chunk<'a, E> {
    slots: &'a mut [Slot<E>],
    obs: &'a mut [f32],
    final_obs: &'a mut [f32],
    rewards: &'a mut [f32],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
}

/// N environments in struct-of-arrays form with auto-reset.
#[derive(Debug)]
pub struct VecEnv<E: Env = GymEnv> {
    slots: Vec<Slot<E>>,
    obs_dim: usize,
    action_space: Space,
    observation_space: Space,
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    completed: Vec<EpisodeRecord>,
    /// Workers for `threads > 1` (the calling thread steps the first chunk itself), and
    /// whether a step is split across them.
    splitter: Splitter,
    autoreset: AutoReset,
}

impl VecEnv<GymEnv> {
    /// `n` copies of the registered environment `id`, seeded `seed, seed + 1, …`, stepped on
    /// `threads` threads, and reset.
    pub fn make(id: &str, n: usize, seed: u64, threads: usize) -> Result<Self> {
        Self::make_seeded(id, n, seed, threads, Seeding::Herd)
    }

    /// [`VecEnv::make`] with the resets drawn from `seeding`'s generator
    /// ([`Seeding::Gymnasium`]: environment `i` resets exactly as Gymnasium's environment `i` of a
    /// vector env reset with `seed`, which seeds it `seed + i`).
    pub fn make_seeded(id: &str, n: usize, seed: u64, threads: usize, seeding: Seeding) -> Result<Self> {
        let envs = (0..n)
            .map(|i| make_seeded(id, seed.wrapping_add(i as u64), seeding))
            .collect::<Result<Vec<_>>>()?;
        Self::new(envs, seed, threads)
    }
}

impl<E: Env> VecEnv<E> {
    /// Wraps existing environments (all of the same kind) and resets them, environment `i` with
    /// seed `seed + i`.
    pub fn new(envs: Vec<E>, seed: u64, threads: usize) -> Result<Self> {
        let first = envs.first().ok_or_else(|| HerdError::InvalidParameter {
            op: "VecEnv::new",
            name: "n",
            value: "0".into(),
            allowed: "at least one environment",
        })?;
        if threads == 0 {
            return Err(HerdError::InvalidParameter {
                op: "VecEnv::new",
                name: "threads",
                value: "0".into(),
                allowed: "at least 1",
            });
        }
        let (obs_dim, action_space, observation_space) =
            (first.obs_dim(), first.action_space(), first.observation_space());
        if let Some(e) = envs.iter().find(|e| e.obs_dim() != obs_dim || e.action_space() != action_space) {
            return Err(HerdError::shape(
                "VecEnv::new",
                format!("{} does not share the spaces of {}", e.id(), first.id()),
            ));
        }
        let n = envs.len();
        let splitter = Splitter::new(threads, "herd-vecenv").map_err(|e| HerdError::InvalidParameter {
            op: "VecEnv::new",
            name: "threads",
            value: format!("{threads} ({e})"),
            allowed: "a thread count the OS can start",
        })?;
        let mut venv = Self {
            slots: envs
                .into_iter()
                .map(|env| Slot {
                    env,
                    ep_return: 0.0,
                    ep_len: 0,
                    last_return: 0.0,
                    last_len: 0,
                    pending_reset: false,
                })
                .collect(),
            obs_dim,
            action_space,
            observation_space,
            obs: vec![0.0; n * obs_dim],
            final_obs: vec![0.0; n * obs_dim],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            completed: Vec::with_capacity(n),
            splitter,
            autoreset: AutoReset::SameStep,
        };
        venv.reset(seed);
        Ok(venv)
    }

    /// The state that decides every future step (taken between steps).
    pub fn snapshot(&self) -> VecEnvSnapshot<E>
    where
        E: Clone,
    {
        VecEnvSnapshot {
            envs: self.slots.iter().map(|s| s.env.clone()).collect(),
            ep_return: self.slots.iter().map(|s| s.ep_return).collect(),
            ep_len: self.slots.iter().map(|s| s.ep_len).collect(),
            obs: self.obs.clone(),
            pending_reset: match self.autoreset {
                AutoReset::SameStep => Vec::new(),
                AutoReset::NextStep => self.slots.iter().map(|s| s.pending_reset).collect(),
            },
        }
    }

    /// Chooses when ended episodes are reset (from the next step on; default
    /// [`AutoReset::SameStep`]). Leaving `NextStep` resets at once any environment that was
    /// waiting for its reset.
    pub fn set_autoreset(&mut self, mode: AutoReset) {
        if mode == AutoReset::SameStep {
            let d = self.obs_dim;
            for (slot, obs) in self.slots.iter_mut().zip(self.obs.chunks_exact_mut(d)) {
                if std::mem::take(&mut slot.pending_reset) {
                    slot.env.reset_into(None, obs);
                }
            }
        }
        self.autoreset = mode;
    }

    /// When ended episodes are reset.
    pub fn autoreset(&self) -> AutoReset {
        self.autoreset
    }

    /// Puts this VecEnv back into the state of `snap`, which must hold as many environments of
    /// the same spaces; the next `step` continues exactly as it would have after the snapshot.
    pub fn restore(&mut self, snap: VecEnvSnapshot<E>) -> Result<()> {
        let n = self.slots.len();
        if snap.envs.len() != n
            || snap.ep_return.len() != n
            || snap.ep_len.len() != n
            || snap.obs.len() != n * self.obs_dim
            || !(snap.pending_reset.is_empty() || snap.pending_reset.len() == n)
            || snap.envs.iter().any(|e| e.obs_dim() != self.obs_dim || e.action_space() != self.action_space)
        {
            return Err(HerdError::shape(
                "VecEnv::restore",
                format!("a snapshot of {} environments does not fit this VecEnv of {n}", snap.envs.len()),
            ));
        }
        let pending: Vec<bool> =
            (0..n).map(|i| snap.pending_reset.get(i).copied().unwrap_or(false)).collect();
        for ((((slot, env), r), l), p) in
            self.slots.iter_mut().zip(snap.envs).zip(snap.ep_return).zip(snap.ep_len).zip(pending)
        {
            *slot = Slot { env, ep_return: r, ep_len: l, last_return: 0.0, last_len: 0, pending_reset: p };
        }
        self.obs.copy_from_slice(&snap.obs);
        self.rewards.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.completed.clear();
        Ok(())
    }

    /// Resets every environment, environment `i` with seed `seed + i`.
    pub fn reset(&mut self, seed: u64) {
        self.reset_with(Some(seed));
    }

    /// Resets every environment from its own random stream (Gymnasium's `reset()` without a
    /// seed), as an autoreset does.
    pub fn reset_unseeded(&mut self) {
        self.reset_with(None);
    }

    fn reset_with(&mut self, seed: Option<u64>) {
        let d = self.obs_dim;
        for (i, (slot, obs)) in self.slots.iter_mut().zip(self.obs.chunks_exact_mut(d)).enumerate() {
            slot.env.reset_into(seed.map(|s| s.wrapping_add(i as u64)), obs);
            slot.ep_return = 0.0;
            slot.ep_len = 0;
            slot.pending_reset = false;
        }
        self.rewards.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.completed.clear();
    }

    /// Steps every environment with its action, auto-resetting those whose episode ended.
    ///
    /// All actions are validated before any environment moves, so an error leaves the batch
    /// untouched.
    pub fn step(&mut self, actions: Actions<'_>) -> Result<()> {
        let n = self.slots.len();
        self.validate(actions)?;
        let d = self.obs_dim;
        let act_dim = self.action_space.flat_dim();
        let next_step = self.autoreset == AutoReset::NextStep;
        let (slots, obs, final_obs) = (&mut self.slots, &mut self.obs, &mut self.final_obs);
        let (rewards, terminated, truncated) = (&mut self.rewards, &mut self.terminated, &mut self.truncated);
        self.splitter.step(n, |pool| {
            let Some(pool) = pool else {
                let chunk = Chunk { slots, obs, final_obs, rewards, terminated, truncated };
                return step_chunk(chunk, actions, d, act_dim, next_step);
            };
            let parts = pool.parts();
            let base = RawBuffers {
                slots: slots.as_mut_ptr(),
                obs: obs.as_mut_ptr(),
                final_obs: final_obs.as_mut_ptr(),
                rewards: rewards.as_mut_ptr(),
                terminated: terminated.as_mut_ptr(),
                truncated: truncated.as_mut_ptr(),
            };
            let first_error = std::sync::Mutex::new(None);
            pool.run(&|part| {
                let std::ops::Range { start, end } = part_range(n, parts, part, LANES);
                // SAFETY: parts cover disjoint ranges of environments, and `run` returns only
                // when every part is done, while the buffers stay mutably borrowed.
                let chunk = unsafe { base.chunk(start, end, d) };
                let part_actions = slice_actions(actions, start, act_dim);
                if let Err(e) = step_chunk(chunk, part_actions, d, act_dim, next_step)
                    && let Ok(mut slot) = first_error.lock()
                {
                    slot.get_or_insert(e);
                }
            });
            first_error.into_inner().ok().flatten().map_or(Ok(()), Err)
        })?;
        let slots = &self.slots;
        collect_completed(
            &self.terminated,
            &self.truncated,
            |i| (slots[i].last_return, slots[i].last_len),
            &mut self.completed,
        );
        Ok(())
    }

    fn validate(&self, actions: Actions<'_>) -> Result<()> {
        actions.validate(self.slots[0].env.id(), self.slots.len(), &self.action_space)
    }

    /// Number of environments.
    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }
    /// Components of one observation.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// The shared action space.
    pub fn action_space(&self) -> &Space {
        &self.action_space
    }
    /// The shared observation space.
    pub fn observation_space(&self) -> &Space {
        &self.observation_space
    }
    /// Current observations, `[N × obs_dim]` row-major (first observations of new episodes
    /// where an episode just ended).
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }
    /// Rewards of the last step, `[N]`.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    /// Whether each environment reached a terminal state on the last step, `[N]`.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    /// Whether each environment was truncated on the last step, `[N]`.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    /// The last observation of the episode that environment `i` ended on the last step, or
    /// `None` if its episode goes on.
    pub fn final_obs(&self, i: usize) -> Option<&[f32]> {
        (self.terminated[i] || self.truncated[i]).then(|| &self.final_obs[i * self.obs_dim..][..self.obs_dim])
    }
    /// The whole `[N × obs_dim]` final-observation buffer; rows are valid where an episode ended.
    pub fn final_obs_buffer(&self) -> &[f32] {
        &self.final_obs
    }
    /// Episodes that ended on the last step.
    pub fn completed_episodes(&self) -> &[EpisodeRecord] {
        &self.completed
    }
    /// Environment `i`, for inspection.
    pub fn env(&self, i: usize) -> &E {
        &self.slots[i].env
    }
}

/// Replaces `completed` with one record per environment whose `terminated` or `truncated`
/// flag is set, in environment order; `episode(i)` gives the return and length of the
/// episode environment `i` just ended.
#[inline]
pub(crate) fn collect_completed(
    terminated: &[bool],
    truncated: &[bool],
    episode: impl Fn(usize) -> (f64, u32),
    completed: &mut Vec<EpisodeRecord>,
) {
    completed.clear();
    // Eight environments' flags at a time as the bytes of one word (one load): only the set
    // bytes (the environments whose episode ended, a few percent) are visited.
    const WORD: usize = 8;
    let word = |flags: &[bool]| {
        // SAFETY: `bool` has the size and alignment of `u8`, and every bool is a valid u8.
        let bytes = unsafe { std::slice::from_raw_parts(flags.as_ptr().cast::<u8>(), flags.len()) };
        let mut w = [0u8; WORD];
        w[..bytes.len()].copy_from_slice(bytes);
        u64::from_le_bytes(w)
    };
    for (w, (terms, truncs)) in terminated.chunks(WORD).zip(truncated.chunks(WORD)).enumerate() {
        let mut ended = word(terms) | word(truncs);
        while ended != 0 {
            let j = ended.trailing_zeros() as usize / 8;
            ended &= !(0xff << (8 * j));
            let i = w * WORD + j;
            let (episode_return, length) = episode(i);
            completed.push(EpisodeRecord {
                env: i,
                episode_return,
                length,
                truncated: truncs[j] && !terms[j],
            });
        }
    }
}

/// Base pointers of every per-environment buffer, for handing disjoint ranges to workers.
struct RawBuffers<E> {
    slots: *mut Slot<E>,
    obs: *mut f32,
    final_obs: *mut f32,
    rewards: *mut f32,
    terminated: *mut bool,
    truncated: *mut bool,
}

// SAFETY: used only to build chunks over disjoint ranges, one per thread (see `chunk`).
unsafe impl<E: Send> Sync for RawBuffers<E> {}

impl<E> RawBuffers<E> {
    /// The buffers of environments `start..end`.
    ///
    /// # Safety
    /// `start..end` must lie within the buffers, and no other live chunk may overlap it.
    unsafe fn chunk<'a>(&self, start: usize, end: usize, d: usize) -> Chunk<'a, E> {
        let len = end - start;
        // SAFETY: in bounds and unaliased, by the caller's contract.
        unsafe {
            Chunk {
                slots: std::slice::from_raw_parts_mut(self.slots.add(start), len),
                obs: std::slice::from_raw_parts_mut(self.obs.add(start * d), len * d),
                final_obs: std::slice::from_raw_parts_mut(self.final_obs.add(start * d), len * d),
                rewards: std::slice::from_raw_parts_mut(self.rewards.add(start), len),
                terminated: std::slice::from_raw_parts_mut(self.terminated.add(start), len),
                truncated: std::slice::from_raw_parts_mut(self.truncated.add(start), len),
            }
        }
    }
}

/// The actions of environments `start..` of a batch.
fn slice_actions(actions: Actions<'_>, start: usize, act_dim: usize) -> Actions<'_> {
    match actions {
        Actions::Discrete(a) => Actions::Discrete(&a[start..]),
        Actions::Continuous(a) => Actions::Continuous(&a[start * act_dim..]),
    }
}

/// Steps the environments of one chunk (actions may be longer than the chunk; the extra tail
/// belongs to later chunks). `next_step`: [`AutoReset::NextStep`]. Groups of [`LANES`]
/// environments go through [`Env::step_lanes`] where the type has a kernel; the rest, and any
/// group it declines, one by one through [`Env::step_into`]: the same results either way.
#[inline]
fn step_chunk<E: Env>(
    c: Chunk<'_, E>,
    actions: Actions<'_>,
    d: usize,
    act_dim: usize,
    next_step: bool,
) -> Result<()> {
    let n = c.slots.len();
    let action = |i: usize| match actions {
        Actions::Discrete(a) => Action::Discrete(a[i]),
        Actions::Continuous(a) => Action::Continuous(&a[i * act_dim..(i + 1) * act_dim]),
    };
    let mut start = 0;
    while start < n {
        let end = (start + LANES).min(n);
        let group = &mut c.slots[start..end];
        let lanes = match <&mut [Slot<E>; LANES]>::try_from(&mut *group) {
            Ok(group) if !group.iter().any(|s| s.pending_reset) => E::step_lanes(
                group.each_mut().map(|s| &mut s.env),
                std::array::from_fn(|k| action(start + k)),
                &mut c.obs[start * d..end * d],
            ),
            _ => None,
        };
        let rows = group
            .iter_mut()
            .zip(c.obs[start * d..end * d].chunks_exact_mut(d))
            .zip(c.final_obs[start * d..end * d].chunks_exact_mut(d))
            .zip(c.rewards[start..end].iter_mut())
            .zip(c.terminated[start..end].iter_mut().zip(c.truncated[start..end].iter_mut()));
        for (k, ((((slot, obs), final_obs), reward), (term, trunc))) in rows.enumerate() {
            let out = match &lanes {
                Some(outcomes) => outcomes[k],
                None if slot.pending_reset => {
                    slot.pending_reset = false;
                    slot.env.reset_into(None, obs);
                    (*reward, *term, *trunc) = (0.0, false, false);
                    continue;
                }
                None => slot.env.step_into(action(start + k), obs)?,
            };
            *reward = out.reward as f32;
            *term = out.terminated;
            *trunc = out.truncated;
            slot.ep_return += out.reward;
            slot.ep_len += 1;
            if out.terminated || out.truncated {
                final_obs.copy_from_slice(obs);
                slot.last_return = slot.ep_return;
                slot.last_len = slot.ep_len;
                slot.ep_return = 0.0;
                slot.ep_len = 0;
                if next_step {
                    slot.pending_reset = true;
                } else {
                    slot.env.reset_into(None, obs);
                }
            }
        }
        start = end;
    }
    Ok(())
}
