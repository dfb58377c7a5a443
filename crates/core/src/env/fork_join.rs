//! A tiny fork-join pool for [`crate::VecEnv`] and [`crate::env::CartPoleVec`]: persistent
//! workers that wait for the next step by spinning briefly and then parking;
//! [`SplitChooser`], which decides from measured step times whether a step is split at all; and
//! [`Splitter`], the pool and that decision together, which is what the vector envs hold.
//!
//! A vectorised step of 1024 CartPoles takes ~10–35 µs on one core, so the fork and the join
//! must cost well under a microsecond to be worth splitting. rayon's pool parks idle workers at
//! once and a cross-pool `install` wakes them through a condition variable, which costs more
//! than the work itself here. These workers spin for up to [`SPIN`] after each job (the next
//! step usually arrives within that), then park; nothing is allocated per job.

use std::cell::UnsafeCell;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::*};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

/// How long an idle worker spins before it parks.
const SPIN: Duration = Duration::from_micros(50);

/// Fewer environments than this per part are all stepped on the calling thread: below it, the
/// fork and join cost more than they save.
pub(crate) const MIN_ENVS_PER_THREAD: usize = 64;

/// A job: called once with each part index `0..parts`.
type Job<'a> = dyn Fn(usize) + Sync + 'a;

struct Shared {
    /// Bumped by [`ForkJoin::run`] to hand out a new job.
    epoch: AtomicU64,
    /// Workers that have not yet finished the current job.
    remaining: AtomicUsize,
    /// Set when a worker's part panicked.
    panicked: AtomicBool,
    stop: AtomicBool,
    /// Per worker: it is parked (or about to), so `run` must unpark it.
    parked: Vec<AtomicBool>,
    /// The current job; valid from the epoch bump until `remaining` reaches 0.
    job: UnsafeCell<*const Job<'static>>,
}

// SAFETY: `job` is written only by `run` while no worker reads it (before the epoch bump,
// after `remaining` reached 0) and read by workers only in between; the atomics order both.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

/// `workers` background threads plus the calling thread.
pub(crate) struct ForkJoin {
    shared: Arc<Shared>,
    handles: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for ForkJoin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ForkJoin({} workers)", self.handles.len())
    }
}

impl ForkJoin {
    /// Starts `workers` threads named `{name}-{i}`.
    pub(crate) fn new(workers: usize, name: &str) -> std::io::Result<Self> {
        let noop: &'static Job<'static> = &|_| {};
        let shared = Arc::new(Shared {
            epoch: AtomicU64::new(0),
            remaining: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            parked: (0..workers).map(|_| AtomicBool::new(false)).collect(),
            job: UnsafeCell::new(noop as *const Job<'static>),
        });
        let handles = (0..workers)
            .map(|w| {
                let shared = Arc::clone(&shared);
                thread::Builder::new().name(format!("{name}-{w}")).spawn(move || worker(&shared, w))
            })
            .collect::<std::io::Result<_>>()?;
        Ok(Self { shared, handles })
    }

    /// Number of parts a job is split into: the workers plus the caller.
    pub(crate) fn parts(&self) -> usize {
        self.handles.len() + 1
    }

    /// Runs `job(0)` on the calling thread and `job(1..parts)` on the workers, and returns
    /// when all have finished. A panic in any part is re-raised here.
    pub(crate) fn run(&self, job: &Job<'_>) {
        let s = &*self.shared;
        // SAFETY: no worker reads `job` now (the previous run waited for all of them), and the
        // pointer is used only until `remaining` is back to 0, before `job` goes out of scope.
        let job: &'static Job<'static> =
            unsafe { std::mem::transmute::<&Job<'_>, &'static Job<'static>>(job) };
        unsafe { *s.job.get() = job as *const Job<'static> };
        s.remaining.store(self.handles.len(), Relaxed);
        s.epoch.fetch_add(1, SeqCst);
        for (flag, h) in s.parked.iter().zip(&self.handles) {
            if flag.load(SeqCst) {
                h.thread().unpark();
            }
        }
        let mine = catch_unwind(AssertUnwindSafe(|| job(0)));
        let mut spins = 0u32;
        while s.remaining.load(Acquire) != 0 {
            spins += 1;
            if spins < 1 << 16 {
                std::hint::spin_loop();
            } else {
                thread::yield_now();
            }
        }
        if let Err(p) = mine {
            std::panic::resume_unwind(p);
        }
        if s.panicked.swap(false, AcqRel) {
            panic!("a VecEnv worker thread panicked while stepping its environments");
        }
    }
}

fn worker(s: &Shared, w: usize) {
    let mut seen = 0u64;
    loop {
        let mut idle_since: Option<Instant> = None;
        let mut spins = 0u32;
        loop {
            if s.stop.load(Acquire) {
                return;
            }
            let e = s.epoch.load(Acquire);
            if e != seen {
                seen = e;
                break;
            }
            spins = spins.wrapping_add(1);
            if !spins.is_multiple_of(64) {
                std::hint::spin_loop();
                continue;
            }
            let since = *idle_since.get_or_insert_with(Instant::now);
            if since.elapsed() < SPIN {
                std::hint::spin_loop();
                continue;
            }
            // Announce the park, then re-check: `run` bumps the epoch before reading the flag
            // (both SeqCst), so either it sees the flag and unparks us, or we see the epoch.
            s.parked[w].store(true, SeqCst);
            if s.epoch.load(SeqCst) == seen && !s.stop.load(SeqCst) {
                thread::park_timeout(Duration::from_millis(100));
            }
            s.parked[w].store(false, SeqCst);
        }
        // SAFETY: the epoch bump (Acquire above) happened after `run` stored a job that stays
        // alive until we decrement `remaining`.
        let job = unsafe { &**s.job.get() };
        if catch_unwind(AssertUnwindSafe(|| job(w + 1))).is_err() {
            s.panicked.store(true, Release);
        }
        s.remaining.fetch_sub(1, Release);
    }
}

impl Drop for ForkJoin {
    fn drop(&mut self) {
        self.shared.stop.store(true, SeqCst);
        for h in &self.handles {
            h.thread().unpark();
        }
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

/// Steps between two probes of the mode not in use (milliseconds to seconds: the machine's
/// state changes over minutes, and each probe moves the environments' data between caches).
const PROBE_EVERY: u32 = 4096;
/// Steps of one probe.
const PROBE_STEPS: u32 = 8;
/// The first steps of a probe, not counted: they move the environments' data between the
/// cores' caches (and may wake a parked worker).
const PROBE_WARMUP: u32 = 2;
/// Weight of a new measurement in a mode's running average.
const WEIGHT: f64 = 0.25;

/// Whether a vectorised step goes to the [`ForkJoin`] pool or stays on the calling thread,
/// chosen from the steps' own measured times: both are measured for a few steps at the start,
/// the faster is used, and every [`PROBE_EVERY`] steps the other is measured again for a few
/// steps. The results are the same either way (every environment is stepped on its own); only
/// the speed differs. Splitting pays only where a part's work well exceeds the fork and the
/// join, whose cost on a virtual machine varies from about 0.3 to 1.5 µs from minute to minute
/// (BENCHMARKS.md): a fixed threshold is right in one state and wrong in the other, so more
/// threads never make stepping much slower than one.
#[derive(Debug, Clone)]
pub(crate) struct SplitChooser {
    /// Running averages of the seconds per step, `[on the calling thread, split]`; NaN until
    /// measured.
    average: [f64; 2],
    /// Steps taken in the chosen mode since the last probe.
    since_probe: u32,
    /// Steps left of the current probe (or of the first measurements), and its mode.
    probe: (u32, bool),
    /// The mode chosen: `true` to split.
    chosen: bool,
}

impl SplitChooser {
    /// Measures splitting first, then the calling thread alone, then chooses.
    pub(crate) fn new() -> Self {
        Self { average: [f64::NAN; 2], since_probe: 0, probe: (PROBE_STEPS, true), chosen: true }
    }

    /// Whether the next step should be split.
    pub(crate) fn split(&self) -> bool {
        if self.probe.0 > 0 { self.probe.1 } else { self.chosen }
    }

    /// Records that a step taken as [`SplitChooser::split`] said took `seconds`.
    pub(crate) fn record(&mut self, seconds: f64) {
        let split = self.split();
        if self.probe.0 > 0 {
            if self.probe.0 <= PROBE_STEPS - PROBE_WARMUP {
                self.average_in(split, seconds);
            }
            self.probe.0 -= 1;
            if self.probe.0 == 0 {
                if self.average[usize::from(!split)].is_nan() {
                    self.probe = (PROBE_STEPS, !split);
                } else {
                    self.chosen = self.average[1] < self.average[0];
                }
            }
            return;
        }
        self.average_in(split, seconds);
        self.since_probe += 1;
        if self.since_probe >= PROBE_EVERY {
            self.since_probe = 0;
            self.probe = (PROBE_STEPS, !self.chosen);
        }
    }

    fn average_in(&mut self, split: bool, seconds: f64) {
        let a = &mut self.average[usize::from(split)];
        *a = if a.is_nan() { seconds } else { *a + WEIGHT * (seconds - *a) };
    }
}

/// The environments of part `part` of `parts` of `0..n`: whole blocks of `align` spread evenly,
/// the last part ending at `n`, so that no block a vector kernel steps together is cut.
pub(crate) fn part_range(n: usize, parts: usize, part: usize, align: usize) -> std::ops::Range<usize> {
    let blocks = n.div_ceil(align);
    let at = |p: usize| (p * blocks / parts * align).min(n);
    at(part)..at(part + 1)
}

/// A vector env's workers and the choice to use them for a step: a [`ForkJoin`] pool of
/// `threads − 1` workers (none for one thread), split into only where every part gets at least
/// [`MIN_ENVS_PER_THREAD`] environments and the [`SplitChooser`] measures splitting faster.
#[derive(Debug)]
pub(crate) struct Splitter {
    pool: Option<ForkJoin>,
    chooser: SplitChooser,
}

impl Splitter {
    /// `threads − 1` workers named `{name}-{i}`; `threads` is at least 1.
    pub(crate) fn new(threads: usize, name: &str) -> std::io::Result<Self> {
        let pool = if threads > 1 { Some(ForkJoin::new(threads - 1, name)?) } else { None };
        Ok(Self { pool, chooser: SplitChooser::new() })
    }

    /// The parts a split step has: the workers and the calling thread; 0 without workers.
    pub(crate) fn parts(&self) -> usize {
        self.pool.as_ref().map_or(0, ForkJoin::parts)
    }

    /// Runs one vectorised step of `n` environments: `step(Some(pool))` to split it across
    /// the pool (each of its [`ForkJoin::parts`] taking its own range), `step(None)` to take it
    /// on the calling thread. Where both are possible the step is timed for the chooser.
    pub(crate) fn step<R>(&mut self, n: usize, step: impl FnOnce(Option<&ForkJoin>) -> R) -> R {
        let Some(pool) = self.pool.as_ref().filter(|p| n >= MIN_ENVS_PER_THREAD * p.parts()) else {
            return step(None);
        };
        let started = Instant::now();
        let out = step(self.chooser.split().then_some(pool));
        self.chooser.record(started.elapsed().as_secs_f64());
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn every_part_runs_once_per_job() {
        let pool = ForkJoin::new(3, "test").unwrap();
        let counts: Vec<AtomicUsize> = (0..4).map(|_| AtomicUsize::new(0)).collect();
        for round in 0..2000 {
            if round % 500 == 0 {
                // Let the workers park, to exercise the unpark path.
                thread::sleep(Duration::from_millis(2));
            }
            pool.run(&|i| {
                counts[i].fetch_add(1, Relaxed);
            });
        }
        assert!(counts.iter().all(|c| c.load(Relaxed) == 2000));
    }

    /// Drives a chooser whose steps take `alone` or `split` seconds; returns how many of `steps`
    /// steps it split.
    fn drive(c: &mut SplitChooser, steps: usize, alone: f64, split: f64) -> usize {
        (0..steps)
            .filter(|_| {
                let s = c.split();
                c.record(if s { split } else { alone });
                s
            })
            .count()
    }

    /// Without workers, or below the floor of environments a part, a step always stays on the
    /// calling thread and the chooser is not fed; above it the chooser decides, measuring the
    /// split mode first.
    #[test]
    fn the_splitter_splits_only_with_workers_and_enough_environments() {
        let mut one = Splitter::new(1, "test").unwrap();
        assert_eq!(one.parts(), 0);
        assert!((0..10).all(|_| one.step(1 << 20, |p| p.is_none())));
        let mut two = Splitter::new(2, "test").unwrap();
        assert_eq!(two.parts(), 2);
        let below = 2 * MIN_ENVS_PER_THREAD - 1;
        assert!((0..100).all(|_| two.step(below, |p| p.is_none())));
        assert_eq!(two.chooser.probe, (PROBE_STEPS, true), "steps that cannot split are not timed");
        let parts = two.step(2 * MIN_ENVS_PER_THREAD, |p| p.map(ForkJoin::parts));
        assert_eq!(parts, Some(2), "the first measurements are of the split mode");
        assert_eq!(two.chooser.probe, (PROBE_STEPS - 1, true));
    }

    #[test]
    fn the_chooser_follows_the_faster_mode_and_keeps_probing_the_other() {
        let mut c = SplitChooser::new();
        // Splitting is faster: after the first measurements it splits, but for the probes.
        let (every, probe) = (PROBE_EVERY as usize, PROBE_STEPS as usize);
        let steps = 4 * every;
        let split = drive(&mut c, steps, 2e-6, 1e-6);
        assert!(c.split() || c.probe.0 > 0);
        let probes = (steps / every) * probe;
        assert!(split >= steps - probes - 2 * probe, "split {split} of {steps}");
        assert!(split < steps, "the calling thread alone was measured too");
        // The machine changes: splitting becomes slower. Within a probe or two it stops.
        let split = drive(&mut c, steps, 1e-6, 3e-6);
        assert!(split <= 2 * every + probes + probe, "split {split} of {steps}");
        let last = drive(&mut c, 2 * every, 1e-6, 3e-6);
        assert!(last <= 3 * probe, "still splitting {last} of {} steps", 2 * every);
        assert!(last > 0, "the split mode is still probed");
    }

    #[test]
    fn a_panicking_part_is_reported_and_the_pool_survives() {
        let pool = ForkJoin::new(1, "test").unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| pool.run(&|i| assert!(i != 1, "boom"))));
        assert!(r.is_err());
        let hits = AtomicUsize::new(0);
        pool.run(&|_| {
            hits.fetch_add(1, Relaxed);
        });
        assert_eq!(hits.load(Relaxed), 2);
    }
}
