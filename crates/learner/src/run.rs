//! Running a learner, wiring only: the run directory and resume, the gRPC server (TLS,
//! token, health, metrics) on the async runtime, the [`Trainer`] on its own thread, the bounded
//! queue between them, and shutdown on SIGTERM/SIGINT or when the step budget is reached.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use herd_core::rollout::Rollout;
use herd_wire::{RolloutShape, pb};
use tokio::sync::{mpsc, watch};
use tonic::transport::{Identity, Server, ServerTlsConfig};

use crate::config::TrainConfig;
use crate::error::{LearnerError, Result, io_err};
use crate::server::connections::ConnectionLimits;
use crate::server::inflight::{InflightBudget, InflightLayer};
use crate::server::{JoinTemplate, LearnerService, RolloutWindow, StreamLimits};
pub use crate::trainer::Summary;
use crate::trainer::checkpoint;
use crate::trainer::state::RunState;
use crate::trainer::{self, Publisher, Shared, Trainer};

/// How to run a learner.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    /// The resolved configuration.
    pub config: TrainConfig,
    /// Where to serve gRPC (port 0: any free port).
    pub listen: SocketAddr,
    /// The run directory (checkpoints, metrics, logs).
    pub run_dir: PathBuf,
    /// Continue from the newest checkpoint in `run_dir`.
    pub resume: bool,
    /// Benchmarks only (`herd bench intake`): the trainer drops every rollout it takes, so the
    /// server's intake (decode, validate, enqueue, acknowledge) is measured alone.
    pub intake_sink: bool,
}

fn new_run_id(seed: u64) -> String {
    let nanos =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("{:016x}", (nanos as u64) ^ seed.rotate_left(32) ^ (std::process::id() as u64) << 17)
}

/// Runs a learner until the budget is reached or a signal arrives. Blocks; builds its own
/// runtime. `on_listening` is called with the bound address once the server accepts calls.
pub fn run_learner(opts: LearnerOptions, on_listening: impl FnOnce(SocketAddr)) -> Result<Summary> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .thread_name("herd-learner-io")
        .build()
        .map_err(|e| LearnerError::Transport(e.to_string()))?;
    rt.block_on(serve(opts, on_listening))
}

async fn serve(opts: LearnerOptions, on_listening: impl FnOnce(SocketAddr)) -> Result<Summary> {
    let cfg = opts.config.clone();
    let run_dir = opts.run_dir.clone();
    std::fs::create_dir_all(&run_dir).map_err(io_err(&run_dir))?;
    let config_toml = cfg.to_toml()?;
    herd_core::policy::params::write_atomic(&run_dir.join("config.toml"), config_toml.as_bytes())?;

    let mut algo = crate::algorithm::build(&cfg)?;
    let mut state = RunState::default();
    let mut actor_state = Vec::new();
    if opts.resume {
        match checkpoint::newest_intact(&run_dir)? {
            Some((dir, c, skipped)) => {
                for (bad, e) in &skipped {
                    tracing::warn!(checkpoint = %bad.display(), "--resume: checkpoint skipped, it is not intact: {e}");
                }
                if !skipped.is_empty() {
                    tracing::warn!(checkpoint = %dir.display(), skipped = skipped.len(), "--resume: resuming from the newest intact checkpoint");
                }
                algo.load(&c.files, &dir.display().to_string())?;
                state = c.state;
                actor_state = c.actor_state;
                tracing::info!(checkpoint = %dir.display(), env_steps = state.env_steps, updates = state.updates, "resumed");
            }
            None => {
                tracing::warn!(run_dir = %run_dir.display(), "--resume: no checkpoint yet, starting a new run")
            }
        }
    }
    if !opts.resume && !checkpoint::list(&run_dir)?.is_empty() {
        return Err(LearnerError::Config(format!(
            "{} already holds checkpoints of another run: pass --resume to continue it, or choose another --run-dir",
            run_dir.display()
        )));
    }
    if state.run_id.is_empty() {
        state.run_id = new_run_id(cfg.seed);
    }
    // Publish the current weights as a new version, so a resumed learner's actors pick them up.
    state.weights_version += 1;
    let progress = state.env_steps as f64 / cfg.total_env_steps as f64;
    let hints = algo.actor_hints(progress);
    let mut first = pb::Weights::new(state.weights_version, algo.actor_weights()?);
    first.exploration_floor = hints.exploration_floor;
    let (publisher, weights_rx) = Publisher::new(first);
    let architecture = algo.architecture();

    let run_id = state.run_id.clone();
    let shared =
        Arc::new(Shared::new(&cfg.env_id, cfg.algo.name(), cfg.learner.max_policy_lag, state, actor_state));

    let (queue_tx, queue_rx) = mpsc::channel::<Rollout>(cfg.learner.queue_capacity as usize);
    let template = JoinTemplate {
        env: cfg.env_description(),
        num_envs: cfg.actors.num_envs,
        unroll_length: cfg.actors.unroll_length,
        seed: cfg.seed,
        policy: architecture.clone(),
        max_policy_lag: cfg.learner.max_policy_lag,
        env_threads: cfg.actors.env_threads,
        synchronous: cfg.learner.deterministic,
        actors: cfg.actors.count,
        hints,
    };
    let shape = RolloutShape {
        run_id: run_id.clone(),
        t: cfg.actors.unroll_length as usize,
        b: cfg.actors.num_envs as usize,
        obs_dim: architecture.obs_dim(),
        obs_dtype: cfg.env_info().observation_dtype,
        action_space: architecture.action_space(),
        observation_bounds: RolloutShape::observation_bounds(&cfg.env_info().observation_space),
        core_hidden: architecture.core_hidden().unwrap_or(0),
    };
    let listener = tokio::net::TcpListener::bind(opts.listen)
        .await
        .map_err(|e| LearnerError::Transport(format!("bind {}: {e}", opts.listen)))?;
    let addr = listener.local_addr().map_err(|e| LearnerError::Transport(e.to_string()))?;
    let srv = &cfg.server;
    let handshake_timeout = Duration::from_secs_f64(srv.handshake_timeout_seconds);
    let (incoming, connections) = crate::server::connections::incoming(
        listener,
        ConnectionLimits { max_connections: srv.max_connections as usize, handshake_timeout },
    );
    let inflight = Arc::new(InflightBudget::new(srv.max_inflight_bytes, srv.max_message_bytes));
    let window = cfg.rollout_window().map_or_else(RolloutWindow::unlimited, RolloutWindow::new);
    if window.size() > 0 {
        tracing::info!(
            rollout_window = window.max(),
            "actors wait for a place beyond this many rollouts under way"
        );
    }
    let service = LearnerService {
        shared: shared.clone(),
        queue: queue_tx,
        weights: weights_rx,
        template: Arc::new(template),
        shape: Arc::new(shape),
        reject_log: Default::default(),
        sessions: Default::default(),
        limits: Arc::new(StreamLimits::new(
            srv.max_rollout_streams as usize,
            Duration::from_secs_f64(srv.first_rollout_timeout_seconds),
            Duration::from_secs_f64(srv.idle_stream_timeout_seconds),
        )),
        connections: Some(connections),
        inflight: Some(inflight.clone()),
        window: window.clone(),
    };

    let token = match &cfg.server.auth_token_env {
        Some(var) => Some(std::env::var(var).map_err(|_| {
            LearnerError::Config(format!(
                "server.auth_token_env = {var:?}: that environment variable is not set"
            ))
        })?),
        None => None,
    };
    let max = cfg.server.max_message_bytes as usize;
    let grpc = pb::learner_server::LearnerServer::new(service)
        .max_decoding_message_size(max)
        .max_encoding_message_size(max.max(64 << 20));
    let on_reject = {
        let shared = shared.clone();
        move || shared.server_counts().unauthenticated_calls += 1
    };
    let grpc = tonic::service::interceptor::InterceptedService::new(
        grpc,
        herd_wire::auth::bearer_interceptor(token, on_reject),
    );
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<pb::learner_server::LearnerServer<LearnerService>>().await;
    // gRPC server reflection (`grpcurl -plaintext HOST:PORT list`, `… describe herd.v1.Learner`):
    // the schema only, which the public proto holds anyway, so it is served without the token.
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| LearnerError::Transport(format!("gRPC reflection: {e}")))?;

    let mut server = Server::builder()
        .max_concurrent_streams(srv.max_streams_per_connection)
        .http2_keepalive_interval(Some(Duration::from_secs_f64(cfg.server.keepalive_interval_seconds)))
        .http2_keepalive_timeout(Some(Duration::from_secs_f64(cfg.server.keepalive_timeout_seconds)));
    if let (Some(cert), Some(key)) = (&cfg.server.tls_cert, &cfg.server.tls_key) {
        let cert_pem = std::fs::read(cert).map_err(io_err(cert))?;
        let key_pem = std::fs::read(key).map_err(io_err(key))?;
        server = server
            .tls_config(
                ServerTlsConfig::new()
                    .identity(Identity::from_pem(cert_pem, key_pem))
                    .timeout(handshake_timeout),
            )
            .map_err(|e| LearnerError::Transport(format!("TLS: {e}")))?;
    }

    // One recorder per learner process, installed only when an endpoint is configured: without
    // one, the trainer's recording is a no-op.
    if let Some(addr) = &cfg.server.metrics_listen {
        crate::telemetry::prometheus::install(addr).await?;
    }
    // Set once, by the trainer (budget reached, or an error) or by a signal.
    let (stop_tx, stop_rx) = watch::channel(false);
    let stop_tx = Arc::new(stop_tx);
    let trainer = Trainer::new(algo, shared.clone(), publisher, cfg.clone(), run_dir.clone())?;
    if opts.intake_sink {
        tracing::warn!("--intake-sink: every rollout is dropped untrained (a benchmark of the intake)");
    }
    let trainer = {
        let (stop, handle, window) = (stop_tx.clone(), tokio::runtime::Handle::current(), window.clone());
        let sink = opts.intake_sink;
        let threads = cfg.learner.threads as usize;
        std::thread::Builder::new()
            .name("herd-trainer".into())
            .spawn(move || {
                herd_core::policy::with_kernel_threads(threads, move || {
                    trainer::run_thread(
                        trainer,
                        queue_rx,
                        stop,
                        handle,
                        move |waited, behind| window.rollout_dequeued(waited, behind),
                        sink,
                    )
                })?
            })
            .map_err(|e| LearnerError::Io { path: "herd-trainer thread".into(), source: e })?
    };

    // Listening for SIGTERM/SIGINT starts here, before the address is announced: a signal that
    // comes before the server first polls its shutdown future is not lost to the default action.
    let signals = herd_wire::signal::Shutdown::listen();
    // On a signal the health service answers NOT_SERVING (the server as a whole and the
    // Learner service) for `server.shutdown_grace_seconds` before the server stops taking calls,
    // so that load balancers and readiness probes see the learner go before it is gone.
    let grace = Duration::from_secs_f64(cfg.server.shutdown_grace_seconds);
    let shutdown = {
        let (stop_tx, mut stop_rx) = (stop_tx.clone(), stop_rx.clone());
        async move {
            tokio::select! {
                _ = signals.recv() => {
                    tracing::info!("signal received: final checkpoint and exit");
                    let _ = stop_tx.send(true);
                    health_reporter.set_not_serving::<pb::learner_server::LearnerServer<LearnerService>>().await;
                    health_reporter.set_service_status("", tonic_health::ServingStatus::NotServing).await;
                    tokio::time::sleep(grace).await;
                }
                _ = stop_rx.wait_for(|s| *s) => {
                    health_reporter.set_not_serving::<pb::learner_server::LearnerServer<LearnerService>>().await;
                    health_reporter.set_service_status("", tonic_health::ServingStatus::NotServing).await;
                }
            }
        }
    };
    // Graceful shutdown waits for open streams; an actor that never hangs up gets 5 s.
    let hard_stop = {
        let mut stop_rx = stop_rx.clone();
        async move {
            let _ = stop_rx.wait_for(|s| *s).await;
            tokio::time::sleep(grace + Duration::from_secs(5)).await;
        }
    };
    // Once training stops, held acknowledgements go at once (they tell the actors the run is
    // over or the learner is leaving).
    {
        let (window, mut stop_rx) = (window.clone(), stop_rx.clone());
        tokio::spawn(async move {
            let _ = stop_rx.wait_for(|s| *s).await;
            window.close();
        });
    }
    on_listening(addr);
    tracing::info!(%addr, run_id = %run_id, "learner listening");
    let serving = server
        .layer(InflightLayer(inflight))
        .add_service(health)
        .add_service(reflection)
        .add_service(grpc)
        .serve_with_incoming_shutdown(incoming, shutdown);
    let served = tokio::select! {
        r = serving => r,
        _ = hard_stop => Ok(()),
    };
    // Whatever ended the server, the trainer stops and writes its final checkpoint.
    shared.finished.store(true, Ordering::Release);
    let _ = stop_tx.send(true);
    let summary = tokio::task::spawn_blocking(move || trainer.join())
        .await
        .map_err(|e| LearnerError::Transport(e.to_string()))?
        .map_err(|_| LearnerError::TrainerPanicked)??;
    served.map_err(|e| LearnerError::Transport(e.to_string()))?;
    Ok(summary)
}
