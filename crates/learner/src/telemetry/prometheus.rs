//! Prometheus: the series the learner exports, their help texts, and the `/metrics` scrape
//! endpoint, through the [`metrics`] facade and `metrics-exporter-prometheus`.
//!
//! The trainer records with `metrics::counter!`, `gauge!` and `histogram!`, which go to the
//! current recorder. [`install`] makes a Prometheus recorder the process's global one and serves
//! it over HTTP; the learner calls it once, when `server.metrics_listen` is set. Without it no
//! recorder is installed and recording is a no-op. Tests build their own recorder with
//! [`builder`], record under `metrics::with_local_recorder` and read the text from its handle,
//! so they never touch the global one.
//!
//! Names follow <https://prometheus.io/docs/practices/naming/>: counters end in `_total`, units
//! are in the name (`_seconds`) or, where the name cannot carry them, in the help text. The
//! window gauges mirror the TensorBoard tags one to one (`charts/sps` is `herd_charts_sps`).

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};

use crate::error::{LearnerError, Result};

/// One exported series: its name and its help text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Series {
    /// The Prometheus name.
    pub name: &'static str,
    /// The `# HELP` text: what it counts or measures, with its unit.
    pub help: &'static str,
}

const fn series(name: &'static str, help: &'static str) -> Series {
    Series { name, help }
}

// Counters: the run's totals, set with `absolute` from the run state (which survives resume),
// so a resumed learner reports the true totals rather than counts since its start.

/// Environment steps trained on.
pub const ENV_STEPS: Series = series(
    "herd_env_steps_total",
    "Environment steps trained on, over the whole run (resumes included), in steps.",
);
/// Gradient updates applied.
pub const UPDATES: Series = series(
    "herd_updates_total",
    "Gradient updates (optimiser steps) applied, over the whole run (resumes included).",
);
/// Completed training episodes.
pub const EPISODES: Series = series(
    "herd_episodes_total",
    "Training episodes completed by the actors, over the whole run (resumes included).",
);
/// Rollouts accepted into the training queue.
pub const ROLLOUTS_ACCEPTED: Series =
    series("herd_rollouts_accepted_total", "Rollouts accepted into the training queue, over the whole run.");
/// Rollouts the algorithm trained on.
pub const ROLLOUTS_TRAINED: Series = series(
    "herd_rollouts_trained_total",
    "Rollouts the algorithm trained on, over the whole run: the accepted ones less those dropped when their turn came.",
);
/// Rejected or dropped rollouts (and skipped updates), labelled `reason`.
pub const ROLLOUTS_REJECTED: Series = series(
    "herd_rollouts_rejected_total",
    "Rollouts rejected at the boundary or dropped by the trainer, and updates skipped for non-finite gradients, by reason, over the whole run.",
);

/// Calls refused for a missing or wrong bearer token.
pub const UNAUTHENTICATED_CALLS: Series = series(
    "herd_unauthenticated_calls_total",
    "Calls of any RPC refused for a missing or wrong bearer token, since this learner process started.",
);

/// Every counter.
pub const COUNTERS: [Series; 7] = [
    ENV_STEPS,
    UPDATES,
    EPISODES,
    ROLLOUTS_ACCEPTED,
    ROLLOUTS_TRAINED,
    ROLLOUTS_REJECTED,
    UNAUTHENTICATED_CALLS,
];

// Gauges, set once per reporting window (about a second).

/// Actors with an open rollout stream.
pub const CONNECTED_ACTORS: Series = series("herd_connected_actors", "Actors with an open rollout stream.");
/// `charts/mean_return_last20`.
pub const MEAN_RETURN_LAST20: Series = series(
    "herd_charts_mean_return_last20",
    "Mean return of the last 20 training episodes (NaN before the first).",
);
/// `charts/sps`.
pub const SPS: Series = series(
    "herd_charts_sps",
    "Environment steps trained on per second over the last reporting window, in steps/s.",
);
/// `charts/policy_lag`.
pub const POLICY_LAG_MEAN: Series = series(
    "herd_charts_policy_lag",
    "Mean policy lag of the rollouts trained on in the last reporting window, in weights versions.",
);
/// `charts/queue_depth`.
pub const QUEUE_DEPTH: Series = series(
    "herd_charts_queue_depth",
    "Rollouts waiting in the training queue at the end of the reporting window.",
);
/// `charts/learning_rate`.
pub const LEARNING_RATE: Series = series("herd_charts_learning_rate", "Learning rate of the last update.");
/// `losses/policy_loss`.
pub const POLICY_LOSS: Series = series(
    "herd_losses_policy_loss",
    "Policy loss of the last update (the surrogate's for PPO, the actor's for SAC).",
);
/// `losses/baseline_loss`.
pub const BASELINE_LOSS: Series = series(
    "herd_losses_baseline_loss",
    "Value-side loss of the last update: the V-trace/GAE baseline loss (IMPALA, PPO), the TD loss (DQN, SAC critics).",
);
/// `losses/entropy`.
pub const ENTROPY: Series = series("herd_losses_entropy", "Policy entropy of the last update, in nats.");
/// `losses/approx_kl`.
pub const APPROX_KL: Series = series(
    "herd_losses_approx_kl",
    "Estimate of KL(behaviour || policy) of the last update (IMPALA, PPO), in nats.",
);
/// `losses/grad_norm`.
pub const GRAD_NORM: Series =
    series("herd_losses_grad_norm", "Global L2 norm of the last update's gradients, before clipping.");
/// `losses/extra`.
pub const EXTRA: Series = series(
    "herd_losses_extra",
    "SAC's temperature alpha, DQN's mean Q, of the last update (0 for IMPALA and PPO).",
);

/// Every gauge.
pub const GAUGES: [Series; 12] = [
    CONNECTED_ACTORS,
    MEAN_RETURN_LAST20,
    SPS,
    POLICY_LAG_MEAN,
    QUEUE_DEPTH,
    LEARNING_RATE,
    POLICY_LOSS,
    BASELINE_LOSS,
    ENTROPY,
    APPROX_KL,
    GRAD_NORM,
    EXTRA,
];

// Histograms, recorded by the trainer as things happen.

/// Seconds per `Algorithm::train` call that applied updates.
pub const UPDATE_DURATION: Series = series(
    "herd_update_duration_seconds",
    "Wall time of one Algorithm::train call that applied at least one gradient update (a call may apply several), in seconds.",
);
/// Policy lag of each rollout trained on.
pub const ROLLOUT_POLICY_LAG: Series = series(
    "herd_rollout_policy_lag",
    "Policy lag of each rollout trained on, when its turn came: weights versions between its policy and the newest.",
);

/// Bucket bounds of [`UPDATE_DURATION`], 2 to 2.5x apart: from 0.5 ms (the CartPole preset's
/// MLP updates in about 1.5 ms on CPU) to 10 s.
pub const UPDATE_DURATION_BUCKETS: [f64; 14] =
    [0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0];
/// Bucket bounds of [`ROLLOUT_POLICY_LAG`], in versions: every lag up to 4, then wider, past
/// the default `learner.max_policy_lag` of 16.
pub const ROLLOUT_POLICY_LAG_BUCKETS: [f64; 11] = [0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0, 64.0];

/// Every histogram, with its bucket bounds.
pub const HISTOGRAMS: [(Series, &[f64]); 2] =
    [(UPDATE_DURATION, &UPDATE_DURATION_BUCKETS), (ROLLOUT_POLICY_LAG, &ROLLOUT_POLICY_LAG_BUCKETS)];

/// A Prometheus builder that renders [`HISTOGRAMS`] as histograms with their buckets (the
/// exporter's default would be summaries). No listener: [`install`] adds it.
pub fn builder() -> Result<PrometheusBuilder> {
    HISTOGRAMS.iter().try_fold(PrometheusBuilder::new(), |builder, (series, buckets)| {
        builder
            .set_buckets_for_metric(Matcher::Full(series.name.to_owned()), buckets)
            .map_err(|e| LearnerError::Transport(format!("metrics buckets of {}: {e}", series.name)))
    })
}

/// Gives every series its help text, on the current recorder (call it after installing one).
pub fn describe() {
    for s in COUNTERS {
        metrics::describe_counter!(s.name, s.help);
    }
    for s in GAUGES {
        metrics::describe_gauge!(s.name, s.help);
    }
    for (s, _) in HISTOGRAMS {
        metrics::describe_histogram!(s.name, s.help);
    }
}

/// Installs a Prometheus recorder as this process's global one and serves it on `addr`
/// (`host:port`; the first address it resolves to): `GET /metrics` answers the text format
/// (the exporter answers it on every path but `/health`, which answers `OK`).
///
/// Must run on a tokio runtime, which then runs the listener (and the exporter's upkeep of its
/// histograms). Fails if `addr` does not resolve or cannot be bound, or if a recorder is
/// already installed: one endpoint per process.
pub async fn install(addr: &str) -> Result<()> {
    let fail = |detail: String| LearnerError::Transport(format!("metrics endpoint {addr}: {detail}"));
    let socket = tokio::net::lookup_host(addr)
        .await
        .map_err(|e| fail(e.to_string()))?
        .next()
        .ok_or_else(|| fail("resolves to no address".into()))?;
    let (recorder, exporter) =
        builder()?.with_http_listener(socket).build().map_err(|e| fail(e.to_string()))?;
    metrics::set_global_recorder(recorder)
        .map_err(|_| fail("a metrics recorder is already installed in this process".into()))?;
    describe();
    tokio::spawn(async move {
        if let Err(e) = exporter.await {
            tracing::warn!(error = ?e, "metrics endpoint stopped");
        }
    });
    tracing::info!(addr = %socket, "Prometheus metrics on /metrics");
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// The one test that installs the process's global recorder (every other test records under
    /// a local one, which takes precedence on its thread).
    #[tokio::test]
    async fn install_serves_the_text_format_once_per_process() {
        // The exporter binds by address, not by listener: take a free port and hand it over.
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        install(&format!("127.0.0.1:{port}")).await.unwrap();
        metrics::counter!(ENV_STEPS.name).absolute(7);

        // Bound by `install`, so the connection queues until the listener task accepts it.
        let mut stream = tokio::net::TcpStream::connect(("127.0.0.1", port)).await.unwrap();
        stream.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
        let mut response = String::new();
        stream.read_to_string(&mut response).await.unwrap();
        assert!(response.starts_with("HTTP/1.1 200 OK\r\n"), "{response}");
        assert!(response.contains("\r\ncontent-type: text/plain\r\n"), "{response}");
        for line in [
            &format!("# HELP {} {}", ENV_STEPS.name, ENV_STEPS.help),
            "# TYPE herd_env_steps_total counter",
            "herd_env_steps_total 7",
        ] {
            assert!(response.lines().any(|l| l == line), "{line}:\n{response}");
        }

        let again = install("127.0.0.1:0").await.unwrap_err().to_string();
        assert!(again.contains("already installed"), "{again}");
    }
}
