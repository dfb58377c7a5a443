//! The trainer's reporting window, once a second: `metrics.csv`, TensorBoard events, the
//! Prometheus counters and gauges and a `progress` log line.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Instant;

use super::shared::Shared;
use crate::algorithm::LearnMetrics;
use crate::error::{Result, io_err};
use crate::telemetry::prometheus as prom;

/// Where a reporting window goes besides Prometheus: `metrics.csv` and TensorBoard events
/// (the Prometheus series go to the current `metrics` recorder, see [`prom`]).
#[derive(Debug)]
pub(crate) struct Reporter {
    csv: std::fs::File,
    /// `episodes.csv`: one row per finished training episode (buffered; flushed with every
    /// reporting window).
    episodes: std::io::BufWriter<std::fs::File>,
    tb: crate::telemetry::tensorboard::EventWriter,
    pub(crate) last_time: Instant,
    pub(crate) last_steps: u64,
}

impl Reporter {
    /// Opens `metrics.csv` (appending) and a new TensorBoard event file that starts with a
    /// `SessionLog.START` at `start_step`, the global step this session starts from (0, or the
    /// checkpoint's on resume): TensorBoard then purges the points an earlier session logged at
    /// or after it (the ones between its last checkpoint and its crash), as torch's
    /// `SummaryWriter(purge_step=…)` makes it do.
    pub(crate) fn new(run_dir: &Path, start_step: u64) -> Result<Self> {
        let path = run_dir.join("metrics.csv");
        let fresh = !path.exists();
        let mut csv =
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io_err(&path))?;
        if fresh {
            writeln!(csv, "wall_seconds,env_steps,updates,sps,mean_return_last20,episodes,policy_loss,baseline_loss,entropy,grad_norm,learning_rate,policy_lag_mean,queue_depth")
                .map_err(io_err(&path))?;
        }
        let path = run_dir.join("episodes.csv");
        let fresh = !path.exists();
        let mut episodes = std::io::BufWriter::new(
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io_err(&path))?,
        );
        if fresh {
            writeln!(episodes, "wall_seconds,env_steps,episode_return,episode_length")
                .map_err(io_err(&path))?;
        }
        let tb_dir = run_dir.join("tensorboard");
        let mut tb = crate::telemetry::tensorboard::EventWriter::create(&tb_dir).map_err(io_err(&tb_dir))?;
        tb.session_start(start_step as i64).and_then(|()| tb.flush()).map_err(io_err(tb.path()))?;
        Ok(Self { csv, episodes, tb, last_time: Instant::now(), last_steps: start_step })
    }

    /// One scalar point (written out with the next reporting window).
    pub(crate) fn scalar(&mut self, tag: &str, env_steps: u64, value: f64) {
        if value.is_finite() {
            let _ = self.tb.scalar(tag, env_steps as i64, value);
        }
    }

    /// A finished training episode: a row of `episodes.csv` (SB3's `monitor.csv`; what `herd
    /// plot` draws) and one TensorBoard point each of `charts/episodic_return` and
    /// `charts/episodic_length` (as CleanRL logs them), at the global step of the rollout that
    /// ended it; written out with the next reporting window.
    pub(crate) fn episode(&mut self, seconds: f64, env_steps: u64, ret: f64, len: u32) {
        let _ = writeln!(self.episodes, "{seconds:.3},{env_steps},{ret},{len}");
        if ret.is_finite() {
            let _ = self.tb.scalar("charts/episodic_return", env_steps as i64, ret);
        }
        let _ = self.tb.scalar("charts/episodic_length", env_steps as i64, f64::from(len));
    }
}

/// One reporting window: `metrics.csv`, TensorBoard, Prometheus and a log line (and the
/// buffered episode rows and points written out).
pub(crate) fn report(
    reporter: &mut Reporter,
    shared: &Shared,
    metrics: &LearnMetrics,
    env_steps: u64,
    updates: u64,
    dt: f64,
    queue_len: usize,
) {
    let seconds = shared.wall_seconds();
    let sps = (env_steps.saturating_sub(reporter.last_steps)) as f64 / dt.max(1e-9);
    reporter.last_time = Instant::now();
    reporter.last_steps = env_steps;
    let (mean_ret, episodes, accepted, trained, rejected) = {
        let st = shared.snapshot();
        (st.mean_recent_return(), st.episodes, st.rollouts_accepted, st.rollouts_trained, st.rejected)
    };
    let lag_mean = {
        let mut live = shared.live();
        live.sps = sps;
        let m = if live.lag_count == 0 { 0.0 } else { live.lag_sum / live.lag_count as f64 };
        (live.lag_sum, live.lag_count) = (0.0, 0);
        m
    };
    let _ = writeln!(
        reporter.csv,
        "{seconds:.3},{env_steps},{updates},{sps:.1},{mean_ret},{episodes},{},{},{},{},{},{lag_mean:.3},{queue_len}",
        metrics.policy_loss, metrics.baseline_loss, metrics.entropy, metrics.grad_norm, metrics.learning_rate,
    );
    let step = env_steps as i64;
    let scalars = [
        ("charts/mean_return_last20", prom::MEAN_RETURN_LAST20, mean_ret),
        ("charts/sps", prom::SPS, sps),
        ("charts/policy_lag", prom::POLICY_LAG_MEAN, lag_mean),
        ("charts/queue_depth", prom::QUEUE_DEPTH, queue_len as f64),
        ("charts/learning_rate", prom::LEARNING_RATE, metrics.learning_rate),
        ("losses/policy_loss", prom::POLICY_LOSS, metrics.policy_loss),
        ("losses/baseline_loss", prom::BASELINE_LOSS, metrics.baseline_loss),
        ("losses/entropy", prom::ENTROPY, metrics.entropy),
        ("losses/approx_kl", prom::APPROX_KL, metrics.approx_kl),
        ("losses/grad_norm", prom::GRAD_NORM, metrics.grad_norm),
        ("losses/extra", prom::EXTRA, metrics.extra),
    ];
    for (tag, series, v) in scalars {
        if v.is_finite() {
            let _ = reporter.tb.scalar(tag, step, v);
        }
        metrics::gauge!(series.name).set(v);
    }
    let _ = reporter.tb.flush();
    let _ = reporter.episodes.flush();
    metrics::gauge!(prom::CONNECTED_ACTORS.name).set(shared.connected.load(Ordering::Acquire) as f64);
    // The run's counters are absolute and survive resume: a resumed learner exports the true
    // totals, not what it counted since it started.
    metrics::counter!(prom::ENV_STEPS.name).absolute(env_steps);
    metrics::counter!(prom::UPDATES.name).absolute(updates);
    metrics::counter!(prom::EPISODES.name).absolute(episodes);
    metrics::counter!(prom::ROLLOUTS_ACCEPTED.name).absolute(accepted);
    metrics::counter!(prom::ROLLOUTS_TRAINED.name).absolute(trained);
    for (reason, n) in rejected {
        metrics::counter!(prom::ROLLOUTS_REJECTED.name, "reason" => reason).absolute(n);
    }
    let unauthenticated = shared.server_counts().unauthenticated_calls;
    metrics::counter!(prom::UNAUTHENTICATED_CALLS.name).absolute(unauthenticated);
    tracing::info!(env_steps, updates, sps = sps as u64, mean_return = mean_ret, "progress");
}
