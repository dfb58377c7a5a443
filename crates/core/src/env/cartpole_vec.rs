//! [`CartPoleVec`]: N `CartPole-v1` environments (Gymnasium's `CartPoleEnv` inside its
//! 500-step `TimeLimit`) held column by column, every per-environment field in its own `[N]`
//! array, so that one AVX2 instruction steps four environments through the dynamics, and only
//! the few environments whose episode ends leave the straight-line path.
//!
//! It is what [`crate::EnvRegistry::builtin`] builds for `CartPole-v1`, and it is bit for bit
//! [`crate::VecEnv`] of [`crate::GymEnv`]: the same observations, rewards, flags, final
//! observations and completed episodes at every step, the same random streams, and the same
//! snapshot (a [`VecEnvSnapshot`] of `GymEnv`, so a checkpoint of `CartPole-v1` with its time
//! limit, written by either, restores into the other). The module's tests step both side by
//! side.
//!
//! What the generic [`crate::VecEnv`] does per environment and step — reading the slot, the
//! `TimeLimit` counter, the reward rule, the running return and length, the flags — is here
//! done on columns: the physics in four float64 lanes ([`super::cartpole::next_state`], the
//! same expression the scalar port uses, with `sin`/`cos` certified to round as the libm does,
//! [`super::trig`]), the termination tests as vector comparisons, the observation rows
//! written by a register transpose. Gymnasium's `steps_beyond_terminated` is `None` in every
//! environment of a same-step-autoreset vector env (a terminating step resets at once), so the
//! reward is 1 everywhere and the four-lane path needs no reward rule; a snapshot that holds a
//! `Some` (restored from elsewhere) is stepped environment by environment with the full rule
//! until none is left. So is the tail of N mod 4, and every environment on a CPU without AVX2
//! and FMA: the same results either way.
//!
//! With `threads > 1`, workers step contiguous parts of whole blocks of 16 environments, each
//! recording the episodes its part ended in a list of its own (on a cache line of its own), so
//! no thread reads another's flags to find them; the columns start on cache lines, so parts
//! share at most the line at each boundary of the narrow columns.
//!
//! Only same-step autoreset (Gymnasium's `SAME_STEP`, herd's actor's mode): a snapshot with
//! environments waiting for a next-step reset is refused (the generic [`crate::VecEnv`] has
//! both modes).

use super::cartpole::{self, CartPole};
use super::fork_join::{Splitter, part_range};
use super::seeding::{EnvRng, Seeding};
use super::vec_env::{Actions, EpisodeRecord, VecEnvSnapshot};
use super::{ClassicEnv, Env, GymEnv, TimeLimit, VectorEnv, spec};
use crate::{HerdError, Result, Space};

const ID: &str = "CartPole-v1";

/// Components of one observation.
const OBS: usize = 4;
/// Environments per AVX2 register of float64 lanes.
const W: usize = 4;

/// Bytes per cache line.
const LINE: usize = 64;
/// Parts handed to workers are whole blocks of this many environments (the kernel's block of
/// four registers).
const PART_ALIGN: usize = 16;

/// One per-environment column whose first element starts a cache line (where the element's
/// size divides the line's and the allocation allows it; the generators' 40-byte column is
/// left as it falls), so that parts of whole lines share none. Dereferences to the `[len]`
/// slice.
#[derive(Debug)]
struct Column<T> {
    /// `start` elements of padding, the column, then padding: `len + pad` elements in all.
    buf: Vec<T>,
    start: usize,
    len: usize,
}

impl<T: Clone> Column<T> {
    /// The elements of `v` (at least one) in a line-aligned column.
    fn from_vec(v: Vec<T>) -> Self {
        let (size, len) = (std::mem::size_of::<T>(), v.len());
        let pad = if size > 0 && LINE.is_multiple_of(size) { LINE / size } else { 0 };
        let mut buf = Vec::with_capacity(len + pad);
        let misalign = buf.as_ptr() as usize % LINE;
        let start =
            if pad == 0 || !misalign.is_multiple_of(size) { 0 } else { (LINE - misalign) % LINE / size };
        let fill = v[0].clone();
        buf.extend(std::iter::repeat_n(fill.clone(), start));
        buf.extend(v);
        buf.extend(std::iter::repeat_n(fill, pad - start));
        // Within the capacity reserved above, so the buffer never moved: the offset still holds.
        debug_assert!(start == 0 || (buf[start..].as_ptr() as usize).is_multiple_of(LINE));
        Self { buf, start, len }
    }

    /// `len` copies of `x`.
    fn filled(x: T, len: usize) -> Self {
        Self::from_vec(vec![x; len])
    }
}

impl<T> std::ops::Deref for Column<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.buf[self.start..self.start + self.len]
    }
}

impl<T> std::ops::DerefMut for Column<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.buf[self.start..self.start + self.len]
    }
}

/// Declares the per-environment columns once: the owning [`Columns`], the borrowed [`Part`]
/// one worker steps, and the [`RawColumns`] base pointers that disjoint parts are cut from.
macro_rules! columns {
    ($($(#[$doc:meta])* $name:ident: $ty:ty, $width:expr;)*) => {
        /// Every per-environment field, one `[N × width]` column each.
        #[derive(Debug)]
        struct Columns {
            $($(#[$doc])* $name: Column<$ty>,)*
        }

        /// The same ranges of every column: the environments one worker steps, and where it
        /// records the episodes they end.
        struct Part<'a> {
            $($name: &'a mut [$ty],)*
            /// The episodes that ended in this part on this step, in environment order.
            completed: &'a mut Vec<EpisodeRecord>,
            /// The index of the part's first environment.
            offset: usize,
        }

        /// Base pointers of every column, for handing disjoint ranges to workers.
        struct RawColumns {
            $($name: *mut $ty,)*
        }

        impl Columns {
            fn whole<'a>(&'a mut self, completed: &'a mut Vec<EpisodeRecord>) -> Part<'a> {
                Part { $($name: &mut self.$name[..],)* completed, offset: 0 }
            }
            fn raw(&mut self) -> RawColumns {
                RawColumns { $($name: self.$name[..].as_mut_ptr(),)* }
            }
        }

        impl RawColumns {
            /// The columns of environments `start..end`.
            ///
            /// # Safety
            /// `start..end` must lie within the columns, the columns must outlive `'a` without
            /// being moved or resized, and no other live part may overlap the range;
            /// `completed` must be this part's alone.
            unsafe fn part<'a>(&self, start: usize, end: usize, completed: &'a mut Vec<EpisodeRecord>) -> Part<'a> {
                // SAFETY: in bounds and unaliased, by the caller's contract.
                unsafe {
                    Part {
                        $($name: std::slice::from_raw_parts_mut(
                            self.$name.add(start * $width),
                            (end - start) * $width,
                        ),)*
                        completed,
                        offset: start,
                    }
                }
            }
        }
    };
}

columns! {
    /// Cart position.
    x: f64, 1;
    /// Cart velocity.
    x_dot: f64, 1;
    /// Pole angle.
    theta: f64, 1;
    /// Pole angular velocity.
    theta_dot: f64, 1;
    /// Gymnasium's `steps_beyond_terminated`.
    beyond: Option<u32>, 1;
    /// The `TimeLimit`'s steps taken in the episode.
    elapsed: u32, 1;
    /// Each environment's reset generator.
    rng: EnvRng, 1;
    /// Return so far of each running episode (float64, as `RecordEpisodeStatistics`).
    ep_return: f64, 1;
    /// Length so far of each running episode.
    ep_len: u32, 1;
    /// Current observations, `[N × 4]`.
    obs: f32, OBS;
    /// Last observations of the episodes that ended on the last step, `[N × 4]`.
    final_obs: f32, OBS;
    /// Rewards of the last step.
    rewards: f32, 1;
    /// Terminal flags of the last step.
    terminated: bool, 1;
    /// Truncation flags of the last step.
    truncated: bool, 1;
}

// SAFETY: the pointers are used only to build parts over disjoint ranges, one per worker,
// while the owning `Columns` stays mutably borrowed (see `CartPoleVec::step`); every column's
// element type is `Send` (checked below), so handing a part to another thread is sound.
unsafe impl Sync for RawColumns {}
const _: fn() = || {
    fn send<T: Send>() {}
    send::<Columns>();
    send::<EpisodeRecord>();
};

/// One part's list of ended episodes, on a cache line of its own (its worker writes the
/// header every step).
#[derive(Debug)]
#[repr(align(64))]
struct PartList(Vec<EpisodeRecord>);

/// The base of the per-part episode lists, for handing each worker its own.
struct RawLists(*mut PartList);

// SAFETY: each worker takes only the list of its own part (see `CartPoleVec::step`).
unsafe impl Sync for RawLists {}

impl RawLists {
    /// The list of part `part`.
    ///
    /// # Safety
    /// `part` must be within the lists, which must outlive `'a` unmoved, and no one else may
    /// use that list meanwhile.
    unsafe fn get<'a>(&self, part: usize) -> &'a mut Vec<EpisodeRecord> {
        // SAFETY: by the caller's contract.
        unsafe { &mut (*self.0.add(part)).0 }
    }
}

/// N `CartPole-v1` environments in struct-of-arrays form (see the module documentation).
#[derive(Debug)]
pub struct CartPoleVec {
    cols: Columns,
    n: usize,
    max_episode_steps: Option<u32>,
    completed: Vec<EpisodeRecord>,
    /// With workers, the episodes each part ended on the last step (each worker writes its
    /// own, so the flags of other workers' environments are never read to find them).
    part_completed: Vec<PartList>,
    /// Some environment's `steps_beyond_terminated` is set: step one by one until none is.
    any_beyond: bool,
    /// The four-lane kernel runs on this CPU (AVX2 and FMA), and is not switched off.
    kernel: bool,
    /// Workers for `threads > 1` (the calling thread steps the first part itself), and
    /// whether a step is split across them.
    splitter: Splitter,
    observation_space: Space,
    action_space: Space,
}

impl CartPoleVec {
    /// `n` environments seeded `seed, seed + 1, …` (herd's generator, as
    /// [`crate::VecEnv::make`]), stepped on `threads` threads, and reset.
    pub fn new(n: usize, seed: u64, threads: usize) -> Result<Self> {
        Self::make_seeded(n, seed, threads, Seeding::Herd)
    }

    /// [`CartPoleVec::new`] with the resets drawn from `seeding`'s generator, as
    /// [`crate::VecEnv::make_seeded`].
    pub fn make_seeded(n: usize, seed: u64, threads: usize, seeding: Seeding) -> Result<Self> {
        let invalid = |name, value: String, allowed| HerdError::InvalidParameter {
            op: "CartPoleVec::make_seeded",
            name,
            value,
            allowed,
        };
        if n == 0 {
            return Err(invalid("n", "0".into(), "at least one environment"));
        }
        if threads == 0 {
            return Err(invalid("threads", "0".into(), "at least 1"));
        }
        let splitter = Splitter::new(threads, "herd-vecenv")
            .map_err(|e| invalid("threads", format!("{threads} ({e})"), "a thread count the OS can start"))?;
        // Room for every environment of the largest part to end an episode at once.
        let parts = splitter.parts();
        let most = (0..parts).map(|p| part_range(n, parts, p, PART_ALIGN).len()).max().unwrap_or(0);
        let probe = CartPole::new(0);
        let mut venv = Self {
            cols: Columns {
                x: Column::filled(0.0, n),
                x_dot: Column::filled(0.0, n),
                theta: Column::filled(0.0, n),
                theta_dot: Column::filled(0.0, n),
                beyond: Column::filled(None, n),
                elapsed: Column::filled(0, n),
                rng: Column::from_vec(
                    (0..n).map(|i| EnvRng::new(seeding, seed.wrapping_add(i as u64))).collect(),
                ),
                ep_return: Column::filled(0.0, n),
                ep_len: Column::filled(0, n),
                obs: Column::filled(0.0, n * OBS),
                final_obs: Column::filled(0.0, n * OBS),
                rewards: Column::filled(0.0, n),
                terminated: Column::filled(false, n),
                truncated: Column::filled(false, n),
            },
            n,
            max_episode_steps: spec(ID)?.max_episode_steps,
            completed: Vec::with_capacity(n),
            part_completed: (0..parts).map(|_| PartList(Vec::with_capacity(most))).collect(),
            any_beyond: false,
            kernel: lanes::available(),
            splitter,
            observation_space: probe.observation_space(),
            action_space: probe.action_space(),
        };
        venv.reset(seed);
        Ok(venv)
    }

    /// Resets every environment, environment `i` with seed `seed + i`.
    pub fn reset(&mut self, seed: u64) {
        self.reset_with(Some(seed));
    }

    /// Resets every environment from its own random stream (Gymnasium's `reset()` without a
    /// seed).
    pub fn reset_unseeded(&mut self) {
        self.reset_with(None);
    }

    fn reset_with(&mut self, seed: Option<u64>) {
        let mut p = self.cols.whole(&mut self.completed);
        for i in 0..self.n {
            if let Some(s) = seed {
                p.rng[i].reseed(s.wrapping_add(i as u64));
            }
            p.start_episode(i);
            p.ep_return[i] = 0.0;
            p.ep_len[i] = 0;
        }
        p.rewards.fill(0.0);
        p.terminated.fill(false);
        p.truncated.fill(false);
        p.completed.clear();
        self.any_beyond = false;
    }

    /// Steps every environment with its action, auto-resetting those whose episode ended.
    /// All actions are validated before any environment moves, so an error leaves the batch
    /// untouched.
    pub fn step(&mut self, actions: Actions<'_>) -> Result<()> {
        let n = self.n;
        actions.validate(ID, n, &self.action_space)?;
        let Actions::Discrete(actions) = actions else { unreachable!("validated against Discrete(2)") };
        let mode =
            Mode { kernel: self.kernel && !self.any_beyond, max_episode_steps: self.max_episode_steps };
        let (cols, completed, part_completed) =
            (&mut self.cols, &mut self.completed, &mut self.part_completed);
        self.splitter.step(n, |pool| {
            let Some(pool) = pool else {
                cols.whole(completed).step(actions, mode);
                return;
            };
            let parts = pool.parts();
            let (raw, lists) = (cols.raw(), RawLists(part_completed.as_mut_ptr()));
            debug_assert_eq!(part_completed.len(), parts);
            pool.run(&|part| {
                let std::ops::Range { start, end } = part_range(n, parts, part, PART_ALIGN);
                // SAFETY: parts cover disjoint ranges within the columns and each has its own
                // list (`part < parts`), and `run` returns only when every part is done, while
                // the columns and the lists stay mutably borrowed and unresized.
                let p = unsafe { raw.part(start, end, lists.get(part)) };
                p.step(&actions[start..end], mode);
            });
            completed.clear();
            for list in part_completed.iter() {
                completed.extend_from_slice(&list.0);
            }
        });
        if self.any_beyond {
            self.any_beyond = self.cols.beyond.iter().any(Option::is_some);
        }
        Ok(())
    }

    /// The state that decides every future step, in the form [`crate::VecEnv`] of
    /// [`GymEnv`] takes it (taken between steps).
    pub fn snapshot(&self) -> VecEnvSnapshot<GymEnv> {
        let c = &self.cols;
        let envs = (0..self.n)
            .map(|i| {
                let state = [c.x[i], c.x_dot[i], c.theta[i], c.theta_dot[i]];
                let cart = CartPole::from_parts(state, c.beyond[i], c.rng[i].clone());
                TimeLimit::from_parts(ClassicEnv::CartPole(cart), self.max_episode_steps, c.elapsed[i])
            })
            .collect();
        VecEnvSnapshot {
            envs,
            ep_return: c.ep_return.to_vec(),
            ep_len: c.ep_len.to_vec(),
            obs: c.obs.to_vec(),
            pending_reset: Vec::new(),
        }
    }

    /// Puts the environments back into the state of `snap` (of this many `CartPole-v1`
    /// environments with this time limit, none waiting for a next-step reset); the next `step`
    /// continues exactly as it would have after the snapshot.
    pub fn restore(&mut self, snap: VecEnvSnapshot<GymEnv>) -> Result<()> {
        let n = self.n;
        let misfit = |why: String| HerdError::shape("CartPoleVec::restore", why);
        if snap.envs.len() != n {
            return Err(misfit(format!(
                "a snapshot of {} environments does not fit {n} CartPole-v1 environments",
                snap.envs.len()
            )));
        }
        let mut parts = Vec::with_capacity(n);
        for (i, env) in snap.envs.into_iter().enumerate() {
            let (inner, limit, elapsed) = env.into_parts();
            match inner {
                ClassicEnv::CartPole(cart) if limit == self.max_episode_steps => {
                    parts.push((cart.into_parts(), elapsed))
                }
                other => {
                    return Err(misfit(format!(
                        "environment {i} is {} with time limit {limit:?}, not CartPole-v1 with {:?}",
                        other.id(),
                        self.max_episode_steps
                    )));
                }
            }
        }
        if snap.ep_return.len() != n || snap.ep_len.len() != n || snap.obs.len() != n * OBS {
            return Err(misfit(format!(
                "the snapshot's episode statistics or observations do not fit {n} CartPole-v1 environments"
            )));
        }
        if !(snap.pending_reset.is_empty() || snap.pending_reset.len() == n) {
            return Err(misfit(format!(
                "the snapshot has {} pending-reset flags for {n} environments",
                snap.pending_reset.len()
            )));
        }
        if snap.pending_reset.iter().any(|&p| p) {
            return Err(misfit(
                "the snapshot has environments waiting for a next-step reset; CartPoleVec resets in the same step"
                    .into(),
            ));
        }
        let c = &mut self.cols;
        for (i, ((state, beyond, rng), elapsed)) in parts.into_iter().enumerate() {
            [c.x[i], c.x_dot[i], c.theta[i], c.theta_dot[i]] = state;
            (c.beyond[i], c.rng[i], c.elapsed[i]) = (beyond, rng, elapsed);
        }
        c.ep_return.copy_from_slice(&snap.ep_return);
        c.ep_len.copy_from_slice(&snap.ep_len);
        c.obs.copy_from_slice(&snap.obs);
        c.rewards.fill(0.0);
        c.terminated.fill(false);
        c.truncated.fill(false);
        self.any_beyond = c.beyond.iter().any(Option::is_some);
        self.completed.clear();
        Ok(())
    }

    /// Steps everything one environment at a time, as on a CPU without the kernel (for
    /// tests: the results are the same).
    #[cfg(test)]
    fn without_kernel(mut self) -> Self {
        self.kernel = false;
        self
    }
}

/// How a step goes: the four-lane kernel or not, and the time limit.
#[derive(Clone, Copy)]
struct Mode {
    kernel: bool,
    max_episode_steps: Option<u32>,
}

impl Part<'_> {
    /// Steps every environment of the part with its action (already validated).
    #[inline]
    fn step(mut self, actions: &[i64], mode: Mode) {
        self.completed.clear();
        let len = self.rewards.len();
        let groups = if mode.kernel { len / W } else { 0 };
        if groups > 0 {
            lanes::step(&mut self, actions, groups, mode.max_episode_steps);
        }
        for (i, &action) in actions[..len].iter().enumerate().skip(groups * W) {
            self.step_one(i, action, mode.max_episode_steps);
        }
    }

    /// Environment `i` one step, as [`CartPole::step_into`] inside [`TimeLimit`] and
    /// [`crate::VecEnv`]'s bookkeeping do it.
    #[inline]
    fn step_one(&mut self, i: usize, action: i64, max_episode_steps: Option<u32>) {
        let state = [self.x[i], self.x_dot[i], self.theta[i], self.theta_dot[i]];
        let theta = state[2];
        let new = cartpole::next_state(state, cartpole::force_of(action as usize), theta.sin(), theta.cos());
        [self.x[i], self.x_dot[i], self.theta[i], self.theta_dot[i]] = new;
        let terminated = cartpole::is_terminal(&new);
        let reward = cartpole::reward_of(terminated, &mut self.beyond[i]);
        self.obs[i * OBS..][..OBS].copy_from_slice(&new.map(|s| s as f32));
        let truncated = self.count_step(i, max_episode_steps);
        self.rewards[i] = reward as f32;
        self.terminated[i] = terminated;
        self.truncated[i] = truncated;
        self.ep_return[i] += reward;
        self.ep_len[i] += 1;
        if terminated || truncated {
            self.end_episode(i);
        }
    }

    /// The `TimeLimit`'s count: whether this step reaches the limit.
    #[inline(always)]
    fn count_step(&mut self, i: usize, max_episode_steps: Option<u32>) -> bool {
        let elapsed = self.elapsed[i].saturating_add(1);
        self.elapsed[i] = elapsed;
        max_episode_steps.is_some_and(|limit| elapsed >= limit)
    }

    /// Records the episode environment `i` just ended (its flags already set) and starts its
    /// next one (same-step autoreset: the last observation goes to `final_obs`). Called in
    /// environment order, so the part's list stays in that order.
    #[inline(never)]
    fn end_episode(&mut self, i: usize) {
        self.final_obs[i * OBS..][..OBS].copy_from_slice(&self.obs[i * OBS..][..OBS]);
        self.completed.push(EpisodeRecord {
            env: self.offset + i,
            episode_return: self.ep_return[i],
            length: self.ep_len[i],
            truncated: self.truncated[i] && !self.terminated[i],
        });
        self.ep_return[i] = 0.0;
        self.ep_len[i] = 0;
        self.start_episode(i);
    }

    /// A new episode for environment `i` from its generator, as `TimeLimit<CartPole>`'s
    /// `reset_into(None)`: the state drawn, the counters cleared, the observation written.
    fn start_episode(&mut self, i: usize) {
        let state = cartpole::initial_state(&mut self.rng[i]);
        [self.x[i], self.x_dot[i], self.theta[i], self.theta_dot[i]] = state;
        self.beyond[i] = None;
        self.elapsed[i] = 0;
        self.obs[i * OBS..][..OBS].copy_from_slice(&state.map(|s| s as f32));
    }
}

/// The four-lane kernel.
mod lanes {
    use super::Part;

    pub(super) use crate::env::simd::has_avx2_fma as available;

    /// Steps environments `0..4 · groups` of the part, four at a time. Only where
    /// [`available`], and where every `steps_beyond_terminated` of the part is `None`.
    #[inline]
    pub(super) fn step(p: &mut Part<'_>, actions: &[i64], groups: usize, max_episode_steps: Option<u32>) {
        #[cfg(target_arch = "x86_64")]
        {
            assert!(available(), "the CartPole kernel called on a CPU without AVX2 and FMA");
            // SAFETY: the CPU has the features the function is compiled for (checked above).
            unsafe { avx2::step(p, actions, groups, max_episode_steps) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (p, actions, groups, max_episode_steps);
            unreachable!("no kernel on this architecture")
        }
    }

    #[cfg(target_arch = "x86_64")]
    mod avx2 {
        use super::super::{OBS, Part, W};
        use crate::env::cartpole::{force_of, next_state, terminal_lanes};
        use crate::env::simd::Real;
        use crate::env::simd::x86::F64x4;
        use crate::env::trig::{fix_uncertified, sin_cos_x4};

        /// Lanes `i..i + W` of a column (`i` a multiple of `W`).
        #[inline(always)]
        fn lanes(column: &[f64], i: usize) -> &[f64; W] {
            let (registers, _) = column.as_chunks::<W>();
            &registers[i / W]
        }

        /// Lanes `i..i + W` of a column, mutably (`i` a multiple of `W`).
        #[inline(always)]
        fn lanes_mut(column: &mut [f64], i: usize) -> &mut [f64; W] {
            let (registers, _) = column.as_chunks_mut::<W>();
            &mut registers[i / W]
        }

        /// Registers stepped together: four independent dependency chains (each three
        /// divisions long after `sin`/`cos`) for the CPU to overlap.
        const BLOCK: usize = 4;

        /// Environments `0..W · groups` of the part, a block of [`BLOCK`] registers at a
        /// time, the last few registers one by one. (No closures here or in what it inlines:
        /// they would not be compiled with this function's features.)
        #[target_feature(enable = "avx2,fma")]
        pub(super) fn step(p: &mut Part<'_>, actions: &[i64], groups: usize, max_episode_steps: Option<u32>) {
            let mut g = 0;
            while g + BLOCK <= groups {
                block::<BLOCK>(p, actions, g * W, max_episode_steps);
                g += BLOCK;
            }
            while g < groups {
                block::<1>(p, actions, g * W, max_episode_steps);
                g += 1;
            }
        }

        /// `G` registers of environments from `i0`: their states loaded straight from the
        /// columns (one register per field and four environments, no transpose), `sin`/`cos`
        /// certified with the libm's fallback for the lanes that are not, the new state
        /// stored back per field, the termination tests as four comparisons, the
        /// observations transposed into rows; then the flags, rewards and counters lane by
        /// lane, and the episode ends (a few percent of lanes) out of line. The reward is 1
        /// in every lane: with `steps_beyond_terminated` `None` everywhere (the caller's
        /// condition), Gymnasium rewards every step, the terminating one included, and the
        /// terminating one resets.
        #[inline(always)]
        fn block<const G: usize>(
            p: &mut Part<'_>,
            actions: &[i64],
            i0: usize,
            max_episode_steps: Option<u32>,
        ) {
            let zero = F64x4::splat(0.0);
            let mut state = [[zero; 4]; G];
            let mut force = [zero; G];
            let mut sin = [zero; G];
            let mut cos = [zero; G];
            let mut certified = [(0u32, 0u32); G];
            for g in 0..G {
                let i = i0 + g * W;
                state[g] = [
                    F64x4::load(lanes(p.x, i)),
                    F64x4::load(lanes(p.x_dot, i)),
                    F64x4::load(lanes(p.theta, i)),
                    F64x4::load(lanes(p.theta_dot, i)),
                ];
                let a = &actions[i..i + W];
                force[g] = F64x4::load(&[
                    force_of(a[0] as usize),
                    force_of(a[1] as usize),
                    force_of(a[2] as usize),
                    force_of(a[3] as usize),
                ]);
                (sin[g], cos[g], certified[g]) = sin_cos_x4(state[g][2]);
            }
            for g in 0..G {
                if certified[g] != (0b1111, 0b1111) {
                    (sin[g], cos[g]) = fix_uncertified(state[g][2], sin[g], cos[g], certified[g]);
                }
            }
            let mut terminated = 0u32;
            for g in 0..G {
                let i = i0 + g * W;
                let new = next_state(state[g], force[g], sin[g], cos[g]);
                new[0].store(lanes_mut(p.x, i));
                new[1].store(lanes_mut(p.x_dot, i));
                new[2].store(lanes_mut(p.theta, i));
                new[3].store(lanes_mut(p.theta_dot, i));
                terminated |= terminal_lanes(new[0], new[2]) << (g * W);
                let (rows, _) = p.obs[i * OBS..(i + W) * OBS].as_chunks_mut::<OBS>();
                for (row, out) in F64x4::transpose(new).into_iter().zip(rows) {
                    row.store_f32(out);
                }
            }
            let mut ended = terminated;
            for k in 0..G * W {
                let j = i0 + k;
                let elapsed = p.elapsed[j].saturating_add(1);
                p.elapsed[j] = elapsed;
                let truncated = match max_episode_steps {
                    Some(limit) => elapsed >= limit,
                    None => false,
                };
                ended |= u32::from(truncated) << k;
                p.rewards[j] = 1.0;
                p.terminated[j] = terminated & (1 << k) != 0;
                p.truncated[j] = truncated;
                p.ep_return[j] += 1.0;
                p.ep_len[j] += 1;
            }
            while ended != 0 {
                let k = ended.trailing_zeros() as usize;
                ended &= ended - 1;
                p.end_episode(i0 + k);
            }
        }
    }
}

impl VectorEnv for CartPoleVec {
    fn id(&self) -> &str {
        ID
    }
    fn num_envs(&self) -> usize {
        self.n
    }
    fn obs_dim(&self) -> usize {
        OBS
    }
    fn observation_space(&self) -> &Space {
        &self.observation_space
    }
    fn action_space(&self) -> &Space {
        &self.action_space
    }
    fn step(&mut self, actions: Actions<'_>) -> Result<()> {
        CartPoleVec::step(self, actions)
    }
    fn obs(&self) -> &[f32] {
        &self.cols.obs
    }
    fn rewards(&self) -> &[f32] {
        &self.cols.rewards
    }
    fn terminated(&self) -> &[bool] {
        &self.cols.terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.cols.truncated
    }
    fn final_obs_buffer(&self) -> &[f32] {
        &self.cols.final_obs
    }
    fn completed_episodes(&self) -> &[EpisodeRecord] {
        &self.completed
    }
    fn snapshot(&self) -> Result<serde_json::Value> {
        serde_json::to_value(CartPoleVec::snapshot(self)).map_err(|e| HerdError::Snapshot(e.to_string()))
    }
    fn restore(&mut self, snapshot: serde_json::Value) -> Result<()> {
        let snap = serde_json::from_value(snapshot).map_err(|e| HerdError::Snapshot(e.to_string()))?;
        CartPoleVec::restore(self, snap)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use rand::{Rng, SeedableRng};

    use super::*;
    use crate::VecEnv;

    /// Steps a `CartPoleVec` and the generic `VecEnv` of `GymEnv` with the same random
    /// actions and asserts that every buffer they expose is identical at every step.
    fn lockstep(
        fast: &mut CartPoleVec,
        slow: &mut VecEnv<GymEnv>,
        steps: usize,
        rng: &mut impl Rng,
    ) -> usize {
        let n = fast.num_envs();
        let mut episodes = 0;
        for step in 0..steps {
            let a: Vec<i64> = (0..n).map(|_| rng.random_range(0..2)).collect();
            CartPoleVec::step(fast, Actions::Discrete(&a)).unwrap();
            slow.step(Actions::Discrete(&a)).unwrap();
            let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(VectorEnv::obs(fast)), bits(slow.obs()), "obs, step {step}");
            assert_eq!(VectorEnv::rewards(fast), slow.rewards(), "rewards, step {step}");
            assert_eq!(VectorEnv::terminated(fast), slow.terminated(), "terminated, step {step}");
            assert_eq!(VectorEnv::truncated(fast), slow.truncated(), "truncated, step {step}");
            assert_eq!(
                VectorEnv::completed_episodes(fast),
                slow.completed_episodes(),
                "episodes, step {step}"
            );
            for i in 0..n {
                assert_eq!(VectorEnv::final_obs(fast, i), slow.final_obs(i), "final obs {i}, step {step}");
            }
            episodes += slow.completed_episodes().len();
        }
        episodes
    }

    #[test]
    fn every_step_is_the_generic_vec_envs_with_and_without_the_kernel() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(20261224);
        for seeding in [Seeding::Herd, Seeding::Gymnasium] {
            for (n, threads) in [(1, 1), (3, 1), (4, 1), (17, 1), (130, 2), (200, 3), (301, 3), (1024, 2)] {
                for kernel in [true, false] {
                    let mut fast = CartPoleVec::make_seeded(n, 9, threads, seeding).unwrap();
                    if !kernel {
                        fast = fast.without_kernel();
                    }
                    let mut slow = VecEnv::make_seeded(ID, n, 9, threads, seeding).unwrap();
                    assert_eq!(VectorEnv::obs(&fast), slow.obs(), "first observations");
                    let steps = if n >= 1024 { 150 } else { 700 };
                    let episodes = lockstep(&mut fast, &mut slow, steps, &mut rng);
                    assert!(episodes >= n, "{n} environments ended only {episodes} episodes");
                    assert_eq!(
                        serde_json::to_value(fast.snapshot()).unwrap(),
                        serde_json::to_value(slow.snapshot()).unwrap()
                    );
                }
            }
        }
    }

    #[test]
    fn episodes_reach_the_time_limit_with_a_balancing_policy() {
        // Pushing against the pole's lean keeps it up for the 500 steps of the limit.
        let n = 9;
        let mut fast = CartPoleVec::new(n, 3, 1).unwrap();
        let mut slow = VecEnv::make(ID, n, 3, 1).unwrap();
        let mut truncated = 0;
        for _ in 0..1100 {
            let obs = slow.obs().to_vec();
            let a: Vec<i64> = obs.chunks_exact(4).map(|o| i64::from(o[2] + 0.5 * o[3] > 0.0)).collect();
            CartPoleVec::step(&mut fast, Actions::Discrete(&a)).unwrap();
            slow.step(Actions::Discrete(&a)).unwrap();
            assert_eq!(VectorEnv::obs(&fast), slow.obs());
            assert_eq!(VectorEnv::completed_episodes(&fast), slow.completed_episodes());
            truncated += slow.completed_episodes().iter().filter(|e| e.truncated && e.length == 500).count();
        }
        assert!(truncated >= n, "only {truncated} episodes reached the limit");
    }

    #[test]
    fn snapshots_restore_across_the_two_implementations() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
        let mut fast = CartPoleVec::new(37, 1, 1).unwrap();
        let mut slow = VecEnv::make(ID, 37, 1, 1).unwrap();
        lockstep(&mut fast, &mut slow, 53, &mut rng);
        // The generic VecEnv's snapshot, restored into a fresh CartPoleVec through the trait's
        // JSON, continues exactly as the generic one does; and the other way round.
        let mut resumed = CartPoleVec::new(37, 999, 2).unwrap();
        VectorEnv::restore(&mut resumed, VectorEnv::snapshot(&slow).unwrap()).unwrap();
        let mut other = VecEnv::make(ID, 37, 999, 1).unwrap();
        VectorEnv::restore(&mut other, VectorEnv::snapshot(&fast).unwrap()).unwrap();
        let mut rng2 = rng.clone();
        lockstep(&mut resumed, &mut slow, 300, &mut rng);
        lockstep(&mut fast, &mut other, 300, &mut rng2);
        // Resets, seeded and from each environment's own stream, are the generic VecEnv's too.
        resumed.reset_unseeded();
        slow.reset_unseeded();
        assert_eq!(VectorEnv::obs(&resumed), slow.obs());
        lockstep(&mut resumed, &mut slow, 100, &mut rng);
        resumed.reset(77);
        slow.reset(77);
        assert_eq!(VectorEnv::obs(&resumed), slow.obs());
        lockstep(&mut resumed, &mut slow, 100, &mut rng);
    }

    #[test]
    fn restored_edge_states_follow_gymnasiums_rules() {
        // A state past the bound with `steps_beyond_terminated = Some(3)` (as a next-step
        // snapshot can hold after the pending reset was dropped): the next terminal step is
        // rewarded 0, and stepping stays identical to the generic VecEnv's throughout.
        let mut slow = VecEnv::make(ID, 150, 2, 1).unwrap();
        let mut snap = serde_json::to_value(slow.snapshot()).unwrap();
        let cart = &mut snap["envs"][4]["inner"]["CartPole"];
        cart["steps_beyond_terminated"] = 3.into();
        cart["state"][2] = 0.5.into();
        // And one that terminates on the step that reaches the time limit: both flags, and
        // the episode counts as terminated, not truncated.
        snap["envs"][1]["elapsed"] = 499.into();
        snap["envs"][1]["inner"]["CartPole"]["state"][2] = (-0.3).into();
        // The same in the worker's part (two threads: environments 80.. are the worker's).
        let cart = &mut snap["envs"][140]["inner"]["CartPole"];
        cart["steps_beyond_terminated"] = 1.into();
        cart["state"][2] = (-0.5).into();
        let snap: VecEnvSnapshot<GymEnv> = serde_json::from_value(snap).unwrap();
        slow.restore(snap.clone()).unwrap();
        let mut fast = CartPoleVec::new(150, 0, 2).unwrap();
        fast.restore(snap).unwrap();
        assert!(fast.any_beyond);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(8);
        lockstep(&mut fast, &mut slow, 1, &mut rng);
        assert_eq!(VectorEnv::rewards(&fast)[4], 0.0, "no reward after termination");
        assert_eq!(VectorEnv::rewards(&fast)[140], 0.0, "no reward after termination");
        assert!(VectorEnv::terminated(&fast)[1] && VectorEnv::truncated(&fast)[1]);
        let ended = VectorEnv::completed_episodes(&fast).iter().find(|e| e.env == 1).expect("env 1 ended");
        assert!(!ended.truncated && ended.length == 1, "{ended:?}");
        assert!(!fast.any_beyond, "the terminal step reset it");
        lockstep(&mut fast, &mut slow, 200, &mut rng);
    }

    #[test]
    fn every_bound_and_the_time_limit_end_episodes_in_both_paths() {
        // Envs 0–3 cross −x, +x, −θ, +θ on the next step; env 4 crosses θ on the step that
        // reaches the time limit (both flags: terminated, not truncated); env 5 only reaches
        // the limit; envs 6 and 7 go on. Once through the four-lane kernel, once without.
        let (x, x_dot, theta, theta_dot) = (0, 1, 2, 3);
        let edits: [&[(usize, f64)]; 8] = [
            &[(x, -2.39), (x_dot, -2.0)],
            &[(x, 2.39), (x_dot, 2.0)],
            &[(theta, -0.2), (theta_dot, -1.0)],
            &[(theta, 0.2), (theta_dot, 1.0)],
            &[(theta, 0.3)],
            &[],
            &[],
            &[(x, 2.39), (x_dot, -2.0)],
        ];
        let mut snap = serde_json::to_value(VecEnv::make(ID, 8, 4, 1).unwrap().snapshot()).unwrap();
        for (i, edit) in edits.iter().enumerate() {
            for &(k, v) in edit.iter() {
                snap["envs"][i]["inner"]["CartPole"]["state"][k] = v.into();
            }
        }
        snap["envs"][4]["elapsed"] = 499.into();
        snap["envs"][5]["elapsed"] = 499.into();
        let snap: VecEnvSnapshot<GymEnv> = serde_json::from_value(snap).unwrap();
        for kernel in [true, false] {
            let mut slow = VecEnv::make(ID, 8, 0, 1).unwrap();
            slow.restore(snap.clone()).unwrap();
            let mut fast = CartPoleVec::new(8, 0, 1).unwrap();
            if !kernel {
                fast = fast.without_kernel();
            }
            fast.restore(snap.clone()).unwrap();
            let a = [0; 8];
            CartPoleVec::step(&mut fast, Actions::Discrete(&a)).unwrap();
            slow.step(Actions::Discrete(&a)).unwrap();
            let (t, f) = (true, false);
            assert_eq!(VectorEnv::terminated(&fast), [t, t, t, t, t, f, f, f], "kernel {kernel}");
            assert_eq!(VectorEnv::truncated(&fast), [f, f, f, f, t, t, f, f], "kernel {kernel}");
            let truncated: Vec<_> =
                VectorEnv::completed_episodes(&fast).iter().map(|e| (e.env, e.truncated)).collect();
            assert_eq!(truncated, [(0, f), (1, f), (2, f), (3, f), (4, f), (5, t)], "kernel {kernel}");
            assert_eq!(VectorEnv::completed_episodes(&fast), slow.completed_episodes());
            let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
            lockstep(&mut fast, &mut slow, 50, &mut rng);
        }
    }

    #[test]
    fn bad_actions_and_misfit_snapshots_are_errors_that_change_nothing() {
        let mut fast = CartPoleVec::new(5, 0, 1).unwrap();
        let before = serde_json::to_value(fast.snapshot()).unwrap();
        for bad in [vec![0, 1, 2, 0, 1], vec![0, 1], vec![-1, 0, 0, 0, 0]] {
            assert!(CartPoleVec::step(&mut fast, Actions::Discrete(&bad)).is_err());
        }
        assert!(CartPoleVec::step(&mut fast, Actions::Continuous(&[0.0; 5])).is_err());
        assert_eq!(serde_json::to_value(fast.snapshot()).unwrap(), before);
        let pendulum = VecEnv::make("Pendulum-v1", 5, 0, 1).unwrap().snapshot();
        let e = fast.restore(pendulum).unwrap_err().to_string();
        assert!(e.contains("Pendulum-v1"), "{e}");
        let e = fast.restore(VecEnv::make(ID, 4, 0, 1).unwrap().snapshot()).unwrap_err().to_string();
        assert!(e.contains("4 environments"), "{e}");
        let mut waiting = VecEnv::make(ID, 5, 0, 1).unwrap();
        waiting.set_autoreset(crate::AutoReset::NextStep);
        for _ in 0..60 {
            waiting.step(Actions::Discrete(&[1; 5])).unwrap();
        }
        let mut short = waiting.snapshot();
        short.pending_reset.truncate(2);
        let e = fast.restore(short).unwrap_err().to_string();
        assert!(e.contains("2 pending-reset flags"), "{e}");
        let mut snap = waiting.snapshot();
        snap.pending_reset[0] = true;
        let e = fast.restore(snap).unwrap_err().to_string();
        assert!(e.contains("next-step reset"), "{e}");
        assert_eq!(serde_json::to_value(fast.snapshot()).unwrap(), before);
        assert!(CartPoleVec::new(0, 0, 1).is_err() && CartPoleVec::new(3, 0, 0).is_err());
    }
}
