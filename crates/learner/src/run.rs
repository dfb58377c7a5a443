//! Running a learner: the gRPC server on the async runtime, the trainer on its own thread,
//! the bounded queue between them, periodic and final checkpoints, metrics, and shutdown on
//! SIGTERM/SIGINT or when the step budget is reached.

use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use herd_core::policy::PolicySpec;
use herd_core::rollout::Rollout;
use herd_core::wire::pb;
use tokio::sync::{mpsc, watch};
use tonic::transport::{Identity, Server, ServerTlsConfig};

use crate::algo::{Algorithm, Intake, RolloutAge};
use crate::checkpoint;
use crate::config::{ActivationName, TrainConfig};
use crate::convert::RolloutShape;
use crate::error::{LearnerError, Result, io_err};
use crate::service::{JoinTemplate, LearnerService, auth_interceptor};
use crate::state::{LiveStats, RunState};

/// State shared by the service, the trainer and `Status`.
#[derive(Debug, Default)]
pub struct Shared {
    state: Mutex<RunState>,
    live: Mutex<LiveStats>,
    pub weights_version: AtomicU64,
    pub connected: AtomicU32,
    /// Training has stopped (budget reached, error or signal): no rollout is taken.
    pub finished: AtomicBool,
    /// The step budget is reached: actors are told the run is over. A learner stopped any
    /// other way (a signal) closes the streams as unavailable instead, so actors retry and
    /// reconnect to its successor.
    pub budget_reached: AtomicBool,
    pub env_id: String,
    pub algo: String,
    started: Mutex<Option<Instant>>,
    /// Deterministic mode: the actor state after the last rollout trained on, handed back to
    /// an actor that joins (so a resumed run continues exactly).
    pub actor_resume: Mutex<Vec<u8>>,
}

impl Shared {
    /// The run's counters (never held across an `.await`).
    pub fn state(&self) -> MutexGuard<'_, RunState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn live(&self) -> MutexGuard<'_, LiveStats> {
        self.live.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Seconds trained, summed over resumes.
    pub fn wall_seconds(&self) -> f64 {
        let before = self.state().wall_seconds_before;
        let started = *self.started.lock().unwrap_or_else(|p| p.into_inner());
        before + started.map_or(0.0, |s| s.elapsed().as_secs_f64())
    }

    /// The `Status` answer.
    pub fn status(&self) -> pb::StatusResponse {
        let wall = self.wall_seconds();
        let st = self.state().clone();
        let live = self.live().clone();
        pb::StatusResponse {
            run_id: st.run_id.clone(),
            env_id: self.env_id.clone(),
            algo: self.algo.clone(),
            env_steps: st.env_steps,
            sps: live.sps,
            updates: st.updates,
            policy_version: self.weights_version.load(Ordering::Acquire),
            connected_actors: self.connected.load(Ordering::Acquire),
            policy_lag_mean: if live.lag_count == 0 { 0.0 } else { live.lag_sum / live.lag_count as f64 },
            policy_lag_max: live.lag_max,
            rollouts_accepted: st.rollouts_accepted,
            rollouts_trained: st.rollouts_trained,
            rejected: st
                .rejected
                .iter()
                .map(|(k, v)| pb::ReasonCount { reason: k.clone(), count: *v })
                .collect(),
            mean_return_last20: st.mean_recent_return(),
            episodes: st.episodes,
            queue_depth: live.queue_depth,
            wall_seconds: wall,
            finished: self.budget_reached.load(Ordering::Acquire),
        }
    }
}

/// How to run a learner.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    pub config: TrainConfig,
    pub listen: SocketAddr,
    pub run_dir: PathBuf,
    pub resume: bool,
}

/// What a finished run reports (also written as `summary.json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    pub run_id: String,
    pub env_id: String,
    pub algo: String,
    pub env_steps: u64,
    pub updates: u64,
    pub wall_seconds: f64,
    pub sps: f64,
    pub solved: bool,
    pub solved_at_env_steps: Option<u64>,
    pub solved_at_seconds: Option<f64>,
    pub final_mean_return: Option<f64>,
    pub episodes: u64,
    pub rollouts_accepted: u64,
    #[serde(default)]
    pub rollouts_trained: u64,
    pub rejected: std::collections::BTreeMap<String, u64>,
}

/// The longest an on-policy actor waits for new weights before collecting anyway (a lost
/// actor must not stall the others: without its share the batch fills with their extra ones).
const VERSION_WAIT_MS: u32 = 1000;

/// The policy architecture a config asks for on its environment.
pub fn policy_spec(cfg: &TrainConfig) -> Result<PolicySpec> {
    let env = herd_core::make(&cfg.env_id, 0)?;
    use herd_core::Env;
    let mut spec = PolicySpec::new(env.obs_dim(), env.action_space());
    spec.hidden = cfg.policy.hidden.clone();
    spec.activation = match cfg.policy.activation {
        ActivationName::Tanh => herd_core::policy::Activation::Tanh,
        ActivationName::Relu => herd_core::policy::Activation::Relu,
    };
    spec.shared_torso = cfg.policy.shared_torso;
    Ok(spec)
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

    let mut algo = crate::algo::build(&cfg)?;
    let mut state = RunState::default();
    let mut actor_state = Vec::new();
    if opts.resume {
        match checkpoint::list(&run_dir)?.last() {
            Some(dir) => {
                let c = checkpoint::read(dir)?;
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
    let mut first = pb::Weights::new(state.weights_version, algo.actor_weights()?);
    first.exploration_floor = exploration_floor(&cfg, progress);
    let (weights_tx, weights_rx) = watch::channel(Arc::new(first));
    let spec = policy_spec(&cfg)?;

    let shared = Arc::new(Shared {
        weights_version: AtomicU64::new(state.weights_version),
        env_id: cfg.env_id.clone(),
        algo: cfg.algo.name().into(),
        actor_resume: Mutex::new(actor_state),
        ..Default::default()
    });
    let run_id = state.run_id.clone();
    *shared.state() = state;
    *shared.started.lock().unwrap_or_else(|p| p.into_inner()) = Some(Instant::now());

    let (queue_tx, queue_rx) = mpsc::channel::<Rollout>(cfg.learner.queue_capacity as usize);
    let template = JoinTemplate {
        env_id: cfg.env_id.clone(),
        num_envs: cfg.actors.num_envs,
        unroll_length: cfg.actors.unroll_length,
        seed: cfg.seed,
        policy: algo.architecture(),
        max_policy_lag: cfg.learner.max_policy_lag,
        env_threads: cfg.actors.env_threads,
        synchronous: cfg.learner.deterministic,
        exploration: (cfg.algo == crate::config::Algo::Dqn).then(|| {
            let d = cfg.dqn();
            (d.epsilon, d.epsilon_alpha, cfg.actors.count)
        }),
        learning_starts: match cfg.algo {
            crate::config::Algo::Dqn | crate::config::Algo::Sac => cfg.replay().learning_starts,
            _ => 0,
        },
        actors: cfg.actors.count,
        action_noise: match cfg.algo {
            crate::config::Algo::Sac => cfg.sac().action_noise,
            _ => herd_core::noise::ActionNoise::White,
        },
        // Sync PPO trains on `batch_rollouts` rollouts of the current version: each of the
        // expected actors brings its share, then waits for the update instead of collecting
        // rollouts that would arrive stale.
        rollouts_per_version: match cfg.ppo() {
            p if cfg.algo == crate::config::Algo::Ppo
                && p.mode == crate::config::PpoMode::Sync
                && !cfg.learner.deterministic =>
            {
                p.batch_rollouts.div_ceil(cfg.actors.count.max(1))
            }
            _ => 0,
        },
        version_wait_ms: VERSION_WAIT_MS,
    };
    let shape = RolloutShape {
        run_id: run_id.clone(),
        t: cfg.actors.unroll_length as usize,
        b: cfg.actors.num_envs as usize,
        obs_dim: spec.obs_dim,
        action_space: spec.action_space.clone(),
    };
    let service = LearnerService {
        shared: shared.clone(),
        queue: queue_tx,
        weights: weights_rx,
        template: Arc::new(template),
        shape: Arc::new(shape),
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
    let grpc =
        tonic::service::interceptor::InterceptedService::new(grpc, auth_interceptor(token, shared.clone()));
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<pb::learner_server::LearnerServer<LearnerService>>().await;

    let listener = tokio::net::TcpListener::bind(opts.listen)
        .await
        .map_err(|e| LearnerError::Transport(format!("bind {}: {e}", opts.listen)))?;
    let addr = listener.local_addr().map_err(|e| LearnerError::Transport(e.to_string()))?;

    let mut server = Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs_f64(cfg.server.keepalive_interval_seconds)))
        .http2_keepalive_timeout(Some(Duration::from_secs_f64(cfg.server.keepalive_timeout_seconds)));
    if let (Some(cert), Some(key)) = (&cfg.server.tls_cert, &cfg.server.tls_key) {
        let cert_pem = std::fs::read(cert).map_err(io_err(cert))?;
        let key_pem = std::fs::read(key).map_err(io_err(key))?;
        server = server
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert_pem, key_pem)))
            .map_err(|e| LearnerError::Transport(format!("TLS: {e}")))?;
    }

    let prom = crate::prometheus::MetricsRegistry::new();
    if let Some(addr) = &cfg.server.metrics_listen {
        let l = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| LearnerError::Transport(format!("metrics bind {addr}: {e}")))?;
        tracing::info!(addr = %l.local_addr().map(|a| a.to_string()).unwrap_or_default(), "Prometheus metrics on /metrics");
        let reg = prom.clone();
        tokio::spawn(async move {
            if let Err(e) = crate::prometheus::serve_metrics(l, reg, std::future::pending()).await {
                tracing::warn!("metrics endpoint stopped: {e}");
            }
        });
    }
    // Set once, by the trainer (budget reached, or an error) or by a signal.
    let (stop_tx, stop_rx) = watch::channel(false);
    let stop_tx = Arc::new(stop_tx);
    let trainer = {
        let (shared, stop, cfg, run_dir, toml) =
            (shared.clone(), stop_tx.clone(), cfg.clone(), run_dir.clone(), config_toml.clone());
        let stop_rx = stop_rx.clone();
        let handle = tokio::runtime::Handle::current();
        std::thread::Builder::new()
            .name("herd-trainer".into())
            .spawn(move || {
                trainer_loop(
                    algo,
                    queue_rx,
                    weights_tx,
                    shared,
                    (stop, stop_rx),
                    cfg,
                    run_dir,
                    toml,
                    handle,
                    prom,
                )
            })
            .map_err(|e| LearnerError::Transport(e.to_string()))?
    };

    let shutdown = {
        let (stop_tx, mut stop_rx) = (stop_tx.clone(), stop_rx.clone());
        async move {
            tokio::select! {
                _ = herd_actor::shutdown_signal() => {
                    tracing::info!("signal received: final checkpoint and exit");
                    let _ = stop_tx.send(true);
                }
                _ = stop_rx.wait_for(|s| *s) => {}
            }
        }
    };
    // Graceful shutdown waits for open streams; an actor that never hangs up gets 5 s.
    let hard_stop = {
        let mut stop_rx = stop_rx.clone();
        async move {
            let _ = stop_rx.wait_for(|s| *s).await;
            tokio::time::sleep(Duration::from_secs(5)).await;
        }
    };
    on_listening(addr);
    tracing::info!(%addr, run_id = %run_id, "learner listening");
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
    let serving =
        server.add_service(health).add_service(grpc).serve_with_incoming_shutdown(incoming, shutdown);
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
        .map_err(|_| LearnerError::Transport("the trainer thread panicked".into()))??;
    served.map_err(|e| LearnerError::Transport(e.to_string()))?;
    Ok(summary)
}

/// Metrics written once per reporting window: `metrics.csv`, TensorBoard events and the
/// Prometheus gauges.
struct Reporter {
    csv: std::fs::File,
    tb: crate::tensorboard::EventWriter,
    prom: crate::prometheus::MetricsRegistry,
    last_time: Instant,
    last_steps: u64,
}

impl Reporter {
    fn new(run_dir: &Path, prom: crate::prometheus::MetricsRegistry) -> Result<Self> {
        let path = run_dir.join("metrics.csv");
        let fresh = !path.exists();
        let mut csv =
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io_err(&path))?;
        if fresh {
            writeln!(csv, "wall_seconds,env_steps,updates,sps,mean_return_last20,episodes,policy_loss,baseline_loss,entropy,grad_norm,learning_rate,policy_lag_mean,queue_depth")
                .map_err(io_err(&path))?;
        }
        let tb_dir = run_dir.join("tensorboard");
        let tb = crate::tensorboard::EventWriter::create(&tb_dir).map_err(io_err(&tb_dir))?;
        Ok(Self { csv, tb, prom, last_time: Instant::now(), last_steps: 0 })
    }
}

/// ε floor of ε-greedy actors at `progress`: linear from 1 to 0 over
/// `dqn.exploration_fraction` of the run (0 for other algorithms).
pub fn exploration_floor(cfg: &TrainConfig, progress: f64) -> f64 {
    if cfg.algo != crate::config::Algo::Dqn {
        return 0.0;
    }
    let f = cfg.dqn().exploration_fraction;
    if f <= 0.0 { 0.0 } else { (1.0 - progress / f).max(0.0) }
}

/// The state a checkpoint takes: the counters and the actor state as of the last boundary.
#[derive(Debug, Clone, Default)]
struct Boundary {
    state: RunState,
    actor_state: Vec<u8>,
}

#[allow(clippy::too_many_arguments)] // the trainer's whole world, moved into its thread once
fn trainer_loop(
    mut algo: Box<dyn Algorithm>,
    mut queue: mpsc::Receiver<Rollout>,
    weights: watch::Sender<Arc<pb::Weights>>,
    shared: Arc<Shared>,
    (stop, mut stop_rx): (Arc<watch::Sender<bool>>, watch::Receiver<bool>),
    cfg: TrainConfig,
    run_dir: PathBuf,
    config_toml: String,
    rt: tokio::runtime::Handle,
    prom: crate::prometheus::MetricsRegistry,
) -> Result<Summary> {
    // However this thread ends (an error, even a panic), the server is told to stop, so the
    // learner process never outlives its trainer.
    struct StopOnDrop(Arc<watch::Sender<bool>>, Arc<Shared>);
    impl Drop for StopOnDrop {
        fn drop(&mut self) {
            self.1.finished.store(true, Ordering::Release);
            let _ = self.0.send(true);
        }
    }
    let _guard = StopOnDrop(stop.clone(), shared.clone());
    let threshold = cfg.solve_threshold();
    let keep = cfg.learner.keep_checkpoints as usize;
    let deterministic = cfg.learner.deterministic;
    let mut reporter = Reporter::new(&run_dir, prom)?;
    reporter.last_steps = shared.state().env_steps;
    let mut last_ckpt = Instant::now();
    let mut boundary = Boundary {
        state: shared.state().clone(),
        actor_state: shared.actor_resume.lock().unwrap_or_else(|p| p.into_inner()).clone(),
    };
    // Version of the newest weights that differ from the ones before (an update happened).
    let mut last_update_version = shared.weights_version.load(Ordering::Acquire);
    let mut metrics = crate::algo::LearnMetrics::default();
    let outcome: Result<()> = (|| {
        loop {
            if shared.finished.load(Ordering::Acquire) {
                return Ok(());
            }
            let next = rt.block_on(async {
                tokio::select! {
                    r = queue.recv() => r,
                    _ = stop_rx.wait_for(|s| *s) => None,
                }
            });
            let Some(r) = next else { return Ok(()) };
            let version = shared.weights_version.load(Ordering::Acquire);
            let lag = version.saturating_sub(r.policy_version);
            if lag > cfg.learner.max_policy_lag {
                shared.state().reject("stale");
                continue;
            }
            let age = RolloutAge {
                versions_behind: lag,
                before_last_update: r.policy_version < last_update_version,
            };
            let steps = r.env_steps();
            let episodes = r.episodes.clone();
            let actor_state = if deterministic { Some(r.actor_state.clone()) } else { None };
            match algo.offer(r, age)? {
                Intake::Dropped(reason) => {
                    shared.state().reject(reason);
                    if !deterministic {
                        continue;
                    }
                }
                Intake::Used => {
                    {
                        let mut live = shared.live();
                        live.lag_sum += lag as f64;
                        live.lag_count += 1;
                        live.lag_max = live.lag_max.max(lag);
                        live.queue_depth = queue.len() as u32;
                    }
                    let seconds = shared.wall_seconds();
                    let mut st = shared.state();
                    st.env_steps += steps;
                    st.rollouts_trained += 1;
                    let now = st.env_steps;
                    for (ret, _) in episodes {
                        if st.record_episode(ret, threshold, now, seconds) {
                            tracing::info!(
                                env_steps = now,
                                seconds,
                                "solved: mean of the last 20 returns reached {threshold}"
                            );
                        }
                    }
                    drop(st);
                    if let Some(a) = actor_state {
                        *shared.actor_resume.lock().unwrap_or_else(|p| p.into_inner()) = a;
                    }
                }
            }
            // Every update that is now due.
            let progress = (shared.state().env_steps as f64 / cfg.total_env_steps as f64).min(1.0);
            let trained = match algo.train(progress) {
                Ok(t) => t,
                Err(LearnerError::Core(herd_core::HerdError::InvalidParameter {
                    name: "gradients", ..
                })) => {
                    // Finite but extreme inputs (a reward near f32::MAX) overflowed the
                    // gradients: the update was skipped; count it and go on.
                    tracing::warn!("non-finite gradients: update skipped");
                    shared.state().reject("non_finite_gradients");
                    None
                }
                Err(e) => return Err(e),
            };
            let (updates, env_steps, done) = {
                let mut st = shared.state();
                if let Some(t) = &trained {
                    st.updates += t.updates;
                }
                (st.updates, st.env_steps, st.env_steps >= cfg.total_env_steps)
            };
            if let Some(t) = &trained {
                metrics = t.metrics;
                shared.live().last = metrics;
            }
            let publish = match &trained {
                Some(t) => {
                    t.updates > 0
                        && (updates.is_multiple_of(cfg.learner.publish_every as u64)
                            || t.updates >= cfg.learner.publish_every as u64
                            || done)
                }
                None => false,
            };
            // A deterministic actor waits for a new version after every rollout.
            if publish || deterministic {
                let version = shared.weights_version.load(Ordering::Acquire) + 1;
                let mut w = pb::Weights::new(version, algo.actor_weights()?);
                w.exploration_floor = exploration_floor(&cfg, progress);
                w.run_finished = done;
                shared.state().weights_version = version;
                shared.weights_version.store(version, Ordering::Release);
                if trained.is_some_and(|t| t.updates > 0) {
                    last_update_version = version;
                }
                let _ = weights.send(Arc::new(w));
            }
            if algo.at_boundary() {
                boundary.state = shared.state().clone();
                boundary.actor_state = shared.actor_resume.lock().unwrap_or_else(|p| p.into_inner()).clone();
            }
            let dt = reporter.last_time.elapsed().as_secs_f64();
            if dt >= 1.0 || done {
                report(&mut reporter, &shared, &metrics, env_steps, updates, dt, queue.len());
            }
            if algo.at_boundary() && last_ckpt.elapsed().as_secs_f64() >= cfg.learner.checkpoint_every_seconds
            {
                save(&shared, &*algo, &boundary, &run_dir, &config_toml, keep)?;
                last_ckpt = Instant::now();
            }
            if done {
                shared.budget_reached.store(true, Ordering::Release);
                shared.finished.store(true, Ordering::Release);
                return Ok(());
            }
        }
    })();
    // No more rollouts are accepted once training stopped; senders see a closed queue.
    queue.close();
    // Final checkpoint whatever happened (as of the last boundary), then stop the server.
    let saved = save(&shared, &*algo, &boundary, &run_dir, &config_toml, keep);
    shared.finished.store(true, Ordering::Release);
    let _ = stop.send(true);
    outcome?;
    saved?;
    let summary = summarize(&shared);
    let path = run_dir.join("summary.json");
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| LearnerError::Config(e.to_string()))?;
    herd_core::policy::params::write_atomic(&path, &json)?;
    Ok(summary)
}

/// One reporting window: `metrics.csv`, TensorBoard, Prometheus and a log line.
fn report(
    reporter: &mut Reporter,
    shared: &Shared,
    metrics: &crate::algo::LearnMetrics,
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

fn save(
    shared: &Shared,
    algo: &dyn Algorithm,
    boundary: &Boundary,
    run_dir: &Path,
    toml: &str,
    keep: usize,
) -> Result<()> {
    let mut st = boundary.state.clone();
    st.wall_seconds_before = shared.wall_seconds();
    // Counters that only grow (rejections, accepted rollouts) are taken as of now.
    {
        let now = shared.state();
        st.rejected = now.rejected.clone();
        st.rollouts_accepted = now.rollouts_accepted;
        st.next_actor_id = now.next_actor_id;
        st.weights_version = now.weights_version;
    }
    let dir = checkpoint::write(run_dir, &algo.save()?, &st, &boundary.actor_state, toml, keep)?;
    tracing::info!(checkpoint = %dir.display(), "checkpoint written");
    Ok(())
}

fn summarize(shared: &Shared) -> Summary {
    let wall = shared.wall_seconds();
    let st = shared.state().clone();
    Summary {
        run_id: st.run_id.clone(),
        env_id: shared.env_id.clone(),
        algo: shared.algo.clone(),
        env_steps: st.env_steps,
        updates: st.updates,
        wall_seconds: wall,
        sps: st.env_steps as f64 / wall.max(1e-9),
        solved: st.solved_at_env_steps.is_some(),
        solved_at_env_steps: st.solved_at_env_steps,
        solved_at_seconds: st.solved_at_seconds,
        final_mean_return: (!st.recent_returns.is_empty()).then(|| st.mean_recent_return()),
        episodes: st.episodes,
        rollouts_accepted: st.rollouts_accepted,
        rollouts_trained: st.rollouts_trained,
        rejected: st.rejected.clone(),
    }
}
