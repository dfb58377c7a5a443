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
    tb: crate::telemetry::tensorboard::EventWriter,
    pub(crate) last_time: Instant,
    pub(crate) last_steps: u64,
}

impl Reporter {
    pub(crate) fn new(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join("metrics.csv");
        let fresh = !path.exists();
        let mut csv =
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io_err(&path))?;
        if fresh {
            writeln!(csv, "wall_seconds,env_steps,updates,sps,mean_return_last20,episodes,policy_loss,baseline_loss,entropy,grad_norm,learning_rate,policy_lag_mean,queue_depth")
                .map_err(io_err(&path))?;
        }
        let tb_dir = run_dir.join("tensorboard");
        let tb = crate::telemetry::tensorboard::EventWriter::create(&tb_dir).map_err(io_err(&tb_dir))?;
        Ok(Self { csv, tb, last_time: Instant::now(), last_steps: 0 })
    }
}

/// One reporting window: `metrics.csv`, TensorBoard, Prometheus and a log line.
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
        ("charts/episodic_return", prom::EPISODIC_RETURN, mean_ret),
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
    tracing::info!(env_steps, updates, sps = sps as u64, mean_return = mean_ret, "progress");
}
