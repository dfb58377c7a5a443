//! The trainer's reporting window, once a second: `metrics.csv`, TensorBoard events, the
//! Prometheus series and a `progress` log line.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Instant;

use super::shared::Shared;
use crate::algorithm::LearnMetrics;
use crate::error::{Result, io_err};

/// Metrics written once per reporting window: `metrics.csv`, TensorBoard events and the
/// Prometheus gauges.
#[derive(Debug)]
pub(crate) struct Reporter {
    csv: std::fs::File,
    tb: crate::telemetry::tensorboard::EventWriter,
    prom: crate::telemetry::prometheus::MetricsRegistry,
    pub(crate) last_time: Instant,
    pub(crate) last_steps: u64,
}

impl Reporter {
    pub(crate) fn new(run_dir: &Path, prom: crate::telemetry::prometheus::MetricsRegistry) -> Result<Self> {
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
        Ok(Self { csv, tb, prom, last_time: Instant::now(), last_steps: 0 })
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
    let (mean_ret, episodes) = {
        let st = shared.state();
        (st.mean_recent_return(), st.episodes)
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
        ("charts/episodic_return", mean_ret),
        ("charts/sps", sps),
        ("charts/policy_lag", lag_mean),
        ("charts/queue_depth", queue_len as f64),
        ("charts/learning_rate", metrics.learning_rate),
        ("losses/policy_loss", metrics.policy_loss),
        ("losses/baseline_loss", metrics.baseline_loss),
        ("losses/entropy", metrics.entropy),
        ("losses/approx_kl", metrics.approx_kl),
        ("losses/grad_norm", metrics.grad_norm),
        ("losses/extra", metrics.extra),
    ];
    for (tag, v) in scalars {
        if v.is_finite() {
            let _ = reporter.tb.scalar(tag, step, v);
        }
        let name = format!("herd_{}", tag.replace('/', "_"));
        reporter.prom.gauge_set(&name, tag, &[], v);
    }
    let _ = reporter.tb.flush();
    reporter.prom.gauge_set("herd_env_steps", "environment steps trained on", &[], env_steps as f64);
    reporter.prom.gauge_set("herd_updates", "gradient updates applied", &[], updates as f64);
    reporter.prom.gauge_set(
        "herd_connected_actors",
        "actors with an open rollout stream",
        &[],
        shared.connected.load(Ordering::Acquire) as f64,
    );
    let (accepted, trained, rejected) = {
        let st = shared.state();
        (st.rollouts_accepted, st.rollouts_trained, st.rejected.clone())
    };
    reporter.prom.gauge_set(
        "herd_rollouts_accepted",
        "rollouts accepted into the training queue",
        &[],
        accepted as f64,
    );
    reporter.prom.gauge_set(
        "herd_rollouts_trained",
        "rollouts the algorithm trained on",
        &[],
        trained as f64,
    );
    for (reason, n) in rejected {
        reporter.prom.gauge_set(
            "herd_rollouts_rejected",
            "rollouts rejected or dropped, by reason",
            &[("reason", &reason)],
            n as f64,
        );
    }
    tracing::info!(env_steps, updates, sps = sps as u64, mean_return = mean_ret, "progress");
}
