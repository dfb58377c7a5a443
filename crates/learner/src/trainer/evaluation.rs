//! Periodic evaluation (`[eval]`): every `every_env_steps` the trainer hands a copy of the
//! actor weights to an evaluation thread of its own (`herd-eval`), which runs `episodes`
//! episodes on environments seeded apart from the training ones ([`herd_core::evaluate`]) and,
//! every `video_every`-th time, draws the first as a GIF into `videos/`. The trainer collects
//! the results without waiting (a deterministic run waits, so its checkpoints stay
//! byte-identical) and records them: `eval.csv`, TensorBoard's `eval/*`, `Status`, the best
//! policy in `checkpoints/best/`, and with `solve_on = "eval"` the moment the run is solved.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;

use herd_core::policy::Behaviour;
use herd_core::policy::params::write_atomic;

use super::state::EvalState;
use crate::config::{EvalConfig, TrainConfig};
use crate::error::{LearnerError, Result, io_err};

/// The directory of the best evaluated policy: `policy.safetensors`, `config.toml` and
/// `eval.json` (what `herd eval RUN/checkpoints/best` reads).
pub fn best_dir(run_dir: &Path) -> PathBuf {
    super::checkpoint::checkpoints_dir(run_dir).join("best")
}

/// One evaluation to run.
#[derive(Debug)]
struct Job {
    env_steps: u64,
    seconds: f64,
    weights: Vec<u8>,
    video: Option<PathBuf>,
}

/// A finished evaluation.
#[derive(Debug)]
struct Outcome {
    job: Job,
    returns: std::result::Result<Vec<f64>, String>,
    video: Option<std::result::Result<PathBuf, String>>,
}

/// The trainer's side of periodic evaluation.
#[derive(Debug)]
pub(crate) struct Evaluator {
    cfg: EvalConfig,
    run_dir: PathBuf,
    config_toml: String,
    jobs: Option<Sender<Job>>,
    results: Receiver<Outcome>,
    thread: Option<JoinHandle<()>>,
    in_flight: usize,
    csv: std::fs::File,
}

/// What a finished evaluation means for the run.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Recorded {
    /// The env steps of the weights evaluated.
    pub env_steps: u64,
    /// Training seconds when they were handed over.
    pub seconds: f64,
    /// Mean return.
    pub mean: f64,
    /// Standard deviation of the returns.
    pub std: f64,
}

impl Evaluator {
    /// An evaluator for `cfg`'s `[eval]`, or `None` when it is off.
    pub(crate) fn new(cfg: &TrainConfig, run_dir: &Path, config_toml: &str) -> Result<Option<Self>> {
        if cfg.eval.every_env_steps == 0 {
            return Ok(None);
        }
        let path = run_dir.join("eval.csv");
        let fresh = !path.exists();
        let mut csv =
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io_err(&path))?;
        if fresh {
            writeln!(csv, "wall_seconds,env_steps,mean_return,std_return,episodes").map_err(io_err(&path))?;
        }
        let (jobs, inbox) = channel::<Job>();
        let (outbox, results) = channel::<Outcome>();
        let (env_id, episodes, seed, deterministic) =
            (cfg.env_id.clone(), cfg.eval.episodes as usize, cfg.eval_seed(), cfg.eval.deterministic);
        let thread = std::thread::Builder::new()
            .name("herd-eval".into())
            .spawn(move || {
                for job in inbox {
                    let policy = Behaviour::from_bytes(&job.weights, "the evaluated weights");
                    let returns = policy.as_ref().map_err(|e| e.to_string()).and_then(|p| {
                        herd_core::evaluate::evaluate_policy(p, &env_id, episodes, seed, deterministic)
                            .map_err(|e| e.to_string())
                    });
                    let video = match (&job.video, &policy) {
                        (Some(path), Ok(p)) => Some(
                            herd_render::record_episode(p, &env_id, seed)
                                .and_then(|(_, frames)| herd_render::write_gif(path, &frames, &env_id))
                                .map(|()| path.clone())
                                .map_err(|e| e.to_string()),
                        ),
                        _ => None,
                    };
                    if outbox.send(Outcome { job, returns, video }).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| LearnerError::Io { path: "herd-eval thread".into(), source: e })?;
        Ok(Some(Self {
            cfg: cfg.eval.clone(),
            run_dir: run_dir.to_path_buf(),
            config_toml: config_toml.to_string(),
            jobs: Some(jobs),
            results,
            thread: Some(thread),
            in_flight: 0,
            csv,
        }))
    }

    /// Whether evaluations are running (results may be waiting).
    pub(crate) fn in_flight(&self) -> bool {
        self.in_flight > 0
    }

    /// Whether an evaluation is due at `env_steps`.
    pub(crate) fn due(&self, state: &EvalState, env_steps: u64) -> bool {
        env_steps >= self.next_at(state)
    }

    fn next_at(&self, state: &EvalState) -> u64 {
        if state.next_at_env_steps == 0 { self.cfg.every_env_steps } else { state.next_at_env_steps }
    }

    /// Hands `weights` (the actor policy at `env_steps`) to the evaluation thread and moves
    /// `state` on to the next multiple of the interval.
    pub(crate) fn submit(&mut self, state: &mut EvalState, env_steps: u64, seconds: f64, weights: Vec<u8>) {
        let every = self.cfg.every_env_steps;
        state.evaluations += 1;
        state.next_at_env_steps = (env_steps / every + 1) * every;
        let video = (self.cfg.video_every > 0
            && state.evaluations.is_multiple_of(u64::from(self.cfg.video_every)))
        .then(|| self.run_dir.join("videos").join(format!("eval-{env_steps:012}.gif")));
        if let Some(v) = &video
            && let Some(dir) = v.parent()
        {
            let _ = std::fs::create_dir_all(dir);
        }
        if let Some(jobs) = &self.jobs
            && jobs.send(Job { env_steps, seconds, weights, video }).is_ok()
        {
            self.in_flight += 1;
        }
    }

    /// Records every finished evaluation (all of those in flight when `wait`), updating
    /// `state`'s newest and best; returns them in order.
    pub(crate) fn collect(&mut self, state: &mut EvalState, wait: bool) -> Result<Vec<Recorded>> {
        let mut out = Vec::new();
        while self.in_flight > 0 {
            let outcome = if wait {
                match self.results.recv() {
                    Ok(o) => o,
                    Err(_) => break,
                }
            } else {
                match self.results.try_recv() {
                    Ok(o) => o,
                    Err(_) => break,
                }
            };
            self.in_flight -= 1;
            if let Some(r) = self.record(state, outcome)? {
                out.push(r);
            }
        }
        Ok(out)
    }

    fn record(&mut self, state: &mut EvalState, o: Outcome) -> Result<Option<Recorded>> {
        match &o.video {
            Some(Ok(path)) => tracing::info!(video = %path.display(), "evaluation video written"),
            Some(Err(e)) => tracing::warn!("evaluation video: {e}"),
            None => {}
        }
        let returns = match o.returns {
            Ok(r) if !r.is_empty() => r,
            Ok(_) => return Ok(None),
            Err(e) => {
                tracing::warn!(env_steps = o.job.env_steps, "evaluation failed: {e}");
                return Ok(None);
            }
        };
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        let path = self.run_dir.join("eval.csv");
        writeln!(self.csv, "{:.3},{},{mean},{std},{}", o.job.seconds, o.job.env_steps, returns.len())
            .map_err(io_err(&path))?;
        state.last_env_steps = Some(o.job.env_steps);
        state.last_mean_return = Some(mean);
        tracing::info!(env_steps = o.job.env_steps, mean_return = mean, std_return = std, "evaluation");
        if state.best_mean_return.is_none_or(|b| mean > b) {
            state.best_mean_return = Some(mean);
            self.write_best(&o.job, &returns, mean, std)?;
        }
        Ok(Some(Recorded { env_steps: o.job.env_steps, seconds: o.job.seconds, mean, std }))
    }

    /// Replaces `checkpoints/best/` as a whole: written into a temporary directory, the old one
    /// moved aside, the new one renamed into place, the old one removed.
    fn write_best(&self, job: &Job, returns: &[f64], mean: f64, std: f64) -> Result<()> {
        let best = best_dir(&self.run_dir);
        let root = super::checkpoint::checkpoints_dir(&self.run_dir);
        std::fs::create_dir_all(&root).map_err(io_err(&root))?;
        let tmp = root.join(format!(".tmp-best-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir(&tmp).map_err(io_err(&tmp))?;
        write_atomic(&tmp.join(crate::algorithm::files::POLICY_FILE), &job.weights)?;
        write_atomic(&tmp.join("config.toml"), self.config_toml.as_bytes())?;
        let info = serde_json::json!({
            "env_steps": job.env_steps, "wall_seconds": job.seconds, "mean_return": mean,
            "std_return": std, "returns": returns, "deterministic": self.cfg.deterministic,
        });
        write_atomic(&tmp.join("eval.json"), info.to_string().as_bytes())?;
        let old = root.join(format!(".old-best-{}", std::process::id()));
        if best.exists() {
            std::fs::rename(&best, &old).map_err(io_err(&best))?;
        }
        std::fs::rename(&tmp, &best).map_err(io_err(&best))?;
        let _ = std::fs::remove_dir_all(&old);
        if let Ok(d) = std::fs::File::open(&root) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

impl Drop for Evaluator {
    fn drop(&mut self) {
        // Closing the channel ends the thread after the job it is on.
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
