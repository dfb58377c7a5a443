//! herd-actor: a stateless actor. It needs only the learner's address (and a token, and a
//! thread count); everything else comes from `Join`.
//!
//! The environments and the policy run on their own thread (one batched forward pass per
//! vectorised step, sampling on the actor, behaviour log-probs recorded); the async runtime only
//! moves bytes: a rollout stream out, acknowledgements and weights in. New weights are swapped
//! in between unrolls; the actor waits for them only where the learner asks it to at `Join`:
//! in deterministic mode after every rollout, and for sync PPO after its share of a batch (at
//! most `version_wait_ms`). Continuous policies draw their ε from white or pink noise
//! (`action_noise`). When the learner goes away the actor
//! reconnects with exponential backoff and jitter, joins again (a restarted learner may have a
//! new run id) and carries on, losing at most the rollout in flight.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use herd_core::env::GymEnv;
use herd_core::noise::{DEFAULT_OCTAVES, PinkNoise};
use herd_core::policy::{ActBatch, Behaviour, random_actions};
use herd_core::rollout::{Actions as RolloutActions, Rollout, to_wire};
use herd_core::vec_env::{Actions, VecEnv, VecEnvSnapshot};
use herd_core::wire::{PROTOCOL_VERSION, pb};
use herd_core::{HerdRng, Space};
use rand::{Rng, SeedableRng};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// How to run an actor.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// The learner's URL, `http://host:port` (or `https://` with TLS).
    pub learner: String,
    /// Bearer token sent with every call.
    pub token: Option<String>,
    /// PEM CA certificate that signed the learner's certificate (TLS).
    pub tls_ca: Option<PathBuf>,
    /// Environment threads (overrides the learner's suggestion when set).
    pub env_threads: Option<u32>,
    /// Give up after this many consecutive failed connection attempts (None: never).
    pub max_attempts: Option<u32>,
}

/// The actor's command-line arguments (`herd-actor` and `herd actor`).
#[derive(Debug, clap::Args)]
pub struct ActorArgs {
    /// The learner's URL, e.g. http://10.0.0.5:50051 (https:// with --tls-ca).
    #[arg(long, env = "HERD_LEARNER")]
    pub learner: String,
    /// Environment variable holding the bearer token (if the learner requires one).
    #[arg(long, default_value = "HERD_TOKEN")]
    pub token_env: String,
    /// PEM CA certificate for a TLS learner.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Environment threads (default: what the learner suggests).
    #[arg(long)]
    pub env_threads: Option<u32>,
}

impl ActorArgs {
    /// The options these arguments describe (the token read from its variable).
    pub fn options(self) -> ActorOptions {
        ActorOptions {
            learner: self.learner,
            token: std::env::var(&self.token_env).ok(),
            tls_ca: self.tls_ca,
            env_threads: self.env_threads,
            max_attempts: None,
        }
    }
}

/// Why a session with the learner ended.
enum SessionEnd {
    /// The run reached its budget: exit.
    Finished,
    /// SIGTERM/SIGINT: exit.
    Shutdown,
}

/// Runs the actor until the run finishes or a signal arrives.
pub fn run_actor(opts: ActorOptions) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .thread_name("herd-actor-io")
        .build()?;
    rt.block_on(actor_main(opts))
}

async fn actor_main(opts: ActorOptions) -> Result<()> {
    let mut delay = Duration::from_millis(100);
    let mut failures = 0u32;
    let mut rng = rand::rngs::SmallRng::seed_from_u64(std::process::id() as u64);
    loop {
        let started = Instant::now();
        let outcome = tokio::select! {
            r = session(&opts) => r,
            _ = shutdown_signal() => Ok(SessionEnd::Shutdown),
        };
        match outcome {
            Ok(SessionEnd::Finished) => {
                tracing::info!("the run is finished; exiting");
                return Ok(());
            }
            Ok(SessionEnd::Shutdown) => {
                tracing::info!("signal received; exiting");
                return Ok(());
            }
            Err(e) => {
                if started.elapsed() > Duration::from_secs(10) {
                    // The session worked for a while: start the backoff over.
                    delay = Duration::from_millis(100);
                    failures = 0;
                }
                failures += 1;
                if opts.max_attempts.is_some_and(|m| failures >= m) {
                    return Err(e.context(format!("giving up after {failures} attempts")));
                }
                // Full jitter (AWS architecture blog, "Exponential Backoff and Jitter").
                let sleep = delay.mul_f64(rng.random_range(0.5..1.0));
                tracing::warn!("learner unavailable ({e:#}); retrying in {sleep:.2?}");
                tokio::select! {
                    _ = tokio::time::sleep(sleep) => {}
                    _ = shutdown_signal() => return Ok(()),
                }
                delay = (delay * 2).min(Duration::from_secs(10));
            }
        }
    }
}

/// Resolves on SIGTERM or SIGINT (Ctrl-C elsewhere); shared by both roles.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let (Ok(mut term), Ok(mut int)) =
            (signal(SignalKind::terminate()), signal(SignalKind::interrupt()))
        {
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

type Client = pb::learner_client::LearnerClient<
    tonic::service::interceptor::InterceptedService<Channel, TokenInterceptor>,
>;

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Clone)]
struct TokenInterceptor(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for TokenInterceptor {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

async fn connect(opts: &ActorOptions) -> Result<Client> {
    let mut ep = Endpoint::from_shared(opts.learner.clone())
        .with_context(|| format!("invalid learner URL {:?}", opts.learner))?
        .connect_timeout(Duration::from_secs(5))
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(10))
        .keep_alive_while_idle(true);
    if let Some(ca) = &opts.tls_ca {
        let pem = std::fs::read(ca).with_context(|| format!("reading {}", ca.display()))?;
        ep = ep.tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)))?;
    }
    let channel = ep.connect().await.with_context(|| format!("connecting to {}", opts.learner))?;
    let token = match &opts.token {
        Some(t) => Some(format!("Bearer {t}").parse().context("the token is not valid ASCII metadata")?),
        None => None,
    };
    Ok(pb::learner_client::LearnerClient::with_interceptor(channel, TokenInterceptor(token))
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20))
}

async fn session(opts: &ActorOptions) -> Result<SessionEnd> {
    let mut client = connect(opts).await?;
    let join = client
        .join(pb::JoinRequest {
            protocol_version: PROTOCOL_VERSION,
            build: format!("herd-actor {}", env!("CARGO_PKG_VERSION")),
            hostname: std::env::var("HOSTNAME").unwrap_or_else(|_| "unknown".into()),
        })
        .await
        .context("join")?
        .into_inner();
    let arch = join.policy.as_ref().ok_or_else(|| anyhow!("join: no policy architecture"))?;
    let space = Space::try_from(arch.action_space.as_ref().ok_or_else(|| anyhow!("join: no action space"))?)?;
    let obs_dim = arch.obs_dim as usize;
    tracing::info!(
        actor_id = join.actor_id,
        run_id = %join.run_id,
        env = %join.env_id,
        epsilon = join.epsilon,
        synchronous = join.synchronous,
        "joined"
    );

    let (wtx, mut wrx) = watch::channel::<Option<Arc<pb::Weights>>>(None);
    let mut weights_stream = client
        .watch_weights(pb::WatchWeightsRequest { run_id: join.run_id.clone(), have_version: 0 })
        .await
        .context("watch weights")?
        .into_inner();
    let watcher = tokio::spawn(async move {
        while let Some(w) = weights_stream.message().await? {
            if w.checksum_ok() {
                let _ = wtx.send(Some(Arc::new(w)));
            } else {
                tracing::warn!(version = w.version, "weights with a bad checksum ignored");
            }
        }
        Ok::<_, tonic::Status>(())
    });
    // The first weights, before acting.
    wrx.wait_for(|w| w.is_some())
        .await
        .map_err(|_| anyhow!("weights stream ended before the first weights"))?;

    let (rtx, rrx) = mpsc::channel::<pb::Rollout>(1);
    let stop = Arc::new(AtomicBool::new(false));
    // Rollouts sent but not yet acknowledged. Without this bound, HTTP/2's flow-control windows
    // would buffer dozens of rollouts and the actor would run ever further ahead of the
    // learner's weights (measured: over half the rollouts arrived too stale to train on).
    let in_flight = Arc::new(tokio::sync::Semaphore::new(MAX_IN_FLIGHT));
    let stepper = {
        let (stop, join, wrx, in_flight) = (stop.clone(), join.clone(), wrx.clone(), in_flight.clone());
        let threads = opts.env_threads.unwrap_or(join.env_threads).max(1);
        let rt = tokio::runtime::Handle::current();
        std::thread::Builder::new().name("herd-actor-step".into()).spawn(move || {
            let outbox = Outbox { tx: rtx, in_flight, rt, stop: stop.clone() };
            stepping_loop(&join, (obs_dim, space), threads, wrx, outbox, &stop)
        })?
    };
    let result = async {
        let mut acks =
            client.stream_rollouts(ReceiverStream::new(rrx)).await.context("stream rollouts")?.into_inner();
        let mut finished = wrx.clone();
        loop {
            let msg = tokio::select! {
                m = acks.message() => m,
                w = finished.wait_for(|w| w.as_ref().is_some_and(|w| w.run_finished)) => match w {
                    Ok(_) => return Ok(SessionEnd::Finished),
                    // The weights stream ended (the learner or the link went away): reconnect.
                    Err(_) => bail!("the weights stream ended"),
                },
            };
            if let Ok(Some(_)) = &msg {
                in_flight.add_permits(1);
            }
            match msg {
                Ok(Some(ack)) if ack.run_finished => return Ok(SessionEnd::Finished),
                Ok(Some(ack)) if !ack.accepted => {
                    tracing::debug!(seq = ack.sequence, reason = %ack.reason, "rollout dropped")
                }
                Ok(Some(_)) => {}
                Ok(None) => bail!("the learner closed the rollout stream"),
                Err(status) => return Err(anyhow!(status).context("rollout stream")),
            }
        }
    }
    .await;
    stop.store(true, Ordering::Release);
    in_flight.close();
    watcher.abort();
    let stepped = tokio::task::spawn_blocking(move || stepper.join()).await?;
    match stepped {
        Ok(Ok(())) => {}
        // A failure of the stepping thread is the real cause of whatever ended the stream.
        Ok(Err(e)) => return Err(e.context("stepping environments")),
        Err(_) => bail!("the stepping thread panicked"),
    }
    result
}

/// Unacknowledged rollouts an actor may have in flight.
const MAX_IN_FLIGHT: usize = 2;

/// Where the stepping thread puts finished rollouts.
struct Outbox {
    tx: mpsc::Sender<pb::Rollout>,
    in_flight: Arc<tokio::sync::Semaphore>,
    rt: tokio::runtime::Handle,
    stop: Arc<AtomicBool>,
}

impl Outbox {
    /// Waits for a free in-flight slot, then queues the rollout; false once the session ended.
    /// Never blocks past the end of the session: a dead connection may keep the stream's
    /// receiver alive (and full) for a while, so the wait rechecks the stop flag.
    fn send(&self, mut r: pb::Rollout) -> bool {
        match self.rt.block_on(self.in_flight.acquire()) {
            Ok(permit) => permit.forget(),
            Err(_) => return false,
        }
        loop {
            match self.rt.block_on(self.tx.send_timeout(r, Duration::from_millis(200))) {
                Ok(()) => return true,
                Err(mpsc::error::SendTimeoutError::Timeout(back)) => {
                    if self.stop.load(Ordering::Acquire) {
                        return false;
                    }
                    r = back;
                }
                Err(mpsc::error::SendTimeoutError::Closed(_)) => return false,
            }
        }
    }
}

/// Everything a deterministic actor needs to continue exactly (sent with every rollout in
/// deterministic mode, handed back by a resumed learner).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct ActorSnapshot {
    venv: VecEnvSnapshot<GymEnv>,
    rng: HerdRng,
    random_steps_left: u64,
    next_sequence: u64,
    /// The pink-noise generator's state (pink exploration only).
    #[serde(default)]
    noise: Option<PinkNoise>,
}

/// Collects rollouts until told to stop or the session ends.
fn stepping_loop(
    join: &pb::JoinResponse,
    (o, space): (usize, Space),
    threads: u32,
    mut weights: watch::Receiver<Option<Arc<pb::Weights>>>,
    out: Outbox,
    stop: &AtomicBool,
) -> Result<()> {
    let (t, b) = (join.unroll_length as usize, join.num_envs as usize);
    let mut venv = VecEnv::make(&join.env_id, b, join.seed, threads as usize)?;
    if venv.obs_dim() != o || *venv.action_space() != space {
        bail!("the learner's policy does not fit {}", join.env_id);
    }
    let mut rng = HerdRng::seed_from_u64(join.seed ^ 0x9e37_79b9_7f4a_7c15);
    let mut random_steps_left = join.random_steps;
    let mut sequence = 0u64;
    // Pink exploration: one 1/f stream per environment and action dimension.
    let mut pink = (join.action_noise() == pb::ActionNoise::Pink && space.is_continuous())
        .then(|| PinkNoise::new(b * space.flat_dim(), DEFAULT_OCTAVES, &mut rng));
    if !join.resume_state.is_empty() {
        let snap: ActorSnapshot =
            serde_json::from_slice(&join.resume_state).context("the learner's resume state")?;
        venv.restore(snap.venv)?;
        rng = snap.rng;
        random_steps_left = snap.random_steps_left;
        sequence = snap.next_sequence;
        if snap.noise.is_some() {
            pink = snap.noise;
        }
        tracing::info!(sequence, "restored the deterministic actor state");
    }
    let first = weights.borrow_and_update().clone().ok_or_else(|| anyhow!("no weights"))?;
    let mut policy = Behaviour::from_bytes(&first.safetensors, &format!("weights v{}", first.version))?;
    if policy.obs_dim() != o {
        bail!("the weights do not fit {}", join.env_id);
    }
    let mut version = first.version;
    let mut floor = first.exploration_floor;
    let continuous = space.is_continuous();
    let a_dim = space.flat_dim();
    let n_logits = match space {
        Space::Discrete { n } => n,
        Space::Box { .. } => 0,
    };
    let mut act = ActBatch::default();
    // One set of buffers, cleared for each unroll (no allocation per rollout once warm).
    let mut r = Rollout {
        actor_id: join.actor_id,
        sequence,
        policy_version: 0,
        t,
        b,
        obs: Vec::with_capacity((t + 1) * b * o),
        actions: if continuous {
            RolloutActions::Continuous(Vec::with_capacity(t * b * a_dim))
        } else {
            RolloutActions::Discrete(Vec::with_capacity(t * b))
        },
        behaviour_log_probs: Vec::with_capacity(t * b),
        behaviour_logits: Vec::with_capacity(t * b * n_logits),
        rewards: Vec::with_capacity(t * b),
        terminated: Vec::with_capacity(t * b),
        truncated: Vec::with_capacity(t * b),
        truncated_final_obs: Vec::new(),
        episodes: Vec::new(),
        actor_state: Vec::new(),
    };
    let mut first_unroll = true;
    // Rollouts sent with the current weights version (on-policy waiting).
    let mut sent_this_version = 0u32;
    while !stop.load(Ordering::Acquire) {
        let on_policy_wait = join.rollouts_per_version > 0 && sent_this_version >= join.rollouts_per_version;
        if (join.synchronous && !first_unroll) || on_policy_wait {
            // Deterministic mode: the next unroll uses the weights that trained on the last
            // (waiting as long as it takes). Sync PPO: this actor brought its share of the
            // batch; wait for the update, but not past `version_wait_ms`.
            let have = version;
            let deadline = (!join.synchronous)
                .then(|| Instant::now() + Duration::from_millis(join.version_wait_ms.into()));
            loop {
                if stop.load(Ordering::Acquire) {
                    return Ok(());
                }
                if deadline.is_some_and(|d| Instant::now() >= d) {
                    break;
                }
                let slice = Duration::from_millis(200);
                let slice =
                    deadline.map_or(slice, |d| d.saturating_duration_since(Instant::now()).min(slice));
                let waited = out.rt.block_on(async {
                    tokio::time::timeout(
                        slice,
                        weights.wait_for(|w| w.as_ref().is_some_and(|w| w.version > have)),
                    )
                    .await
                });
                match waited {
                    Ok(Ok(_)) => break,
                    Ok(Err(_)) => return Ok(()),
                    Err(_) => continue,
                }
            }
        }
        first_unroll = false;
        // Swap in the newest weights between unrolls.
        let newest = weights.borrow_and_update().clone();
        if let Some(w) = newest.filter(|w| w.version > version) {
            policy.load_weights(&w.safetensors, &format!("weights v{}", w.version))?;
            version = w.version;
            floor = w.exploration_floor;
            sent_this_version = 0;
        }
        let epsilon = join.epsilon.max(floor);
        r.policy_version = version;
        r.sequence = sequence;
        r.obs.clear();
        match &mut r.actions {
            RolloutActions::Discrete(a) => a.clear(),
            RolloutActions::Continuous(a) => a.clear(),
        }
        r.behaviour_log_probs.clear();
        r.behaviour_logits.clear();
        r.rewards.clear();
        r.terminated.clear();
        r.truncated.clear();
        r.truncated_final_obs.clear();
        r.episodes.clear();
        for _ in 0..t {
            r.obs.extend_from_slice(venv.obs());
            let noise = match &mut pink {
                Some(p) => Some(p.next(&mut rng)),
                None => None,
            };
            if random_steps_left > 0 {
                random_actions(&space, b, &mut rng, noise, &mut act)?;
                random_steps_left -= 1;
            } else {
                policy.act(venv.obs(), epsilon, &mut rng, false, noise, &mut act)?;
            }
            r.behaviour_log_probs.extend_from_slice(&act.log_probs);
            if matches!(policy, Behaviour::ActorCritic(_)) && !continuous {
                if act.head.len() == b * n_logits {
                    r.behaviour_logits.extend_from_slice(&act.head);
                } else {
                    // A random warm-up step of an actor-critic: uniform logits.
                    r.behaviour_logits.extend(std::iter::repeat_n(0.0, b * n_logits));
                }
            }
            match &mut r.actions {
                RolloutActions::Discrete(a) => {
                    a.extend_from_slice(&act.discrete);
                    venv.step(Actions::Discrete(&act.discrete))?;
                }
                RolloutActions::Continuous(a) => {
                    a.extend_from_slice(&act.continuous);
                    venv.step(Actions::Continuous(&act.continuous))?;
                }
            }
            r.rewards.extend_from_slice(venv.rewards());
            r.terminated.extend_from_slice(venv.terminated());
            r.truncated.extend_from_slice(venv.truncated());
            for i in 0..b {
                if venv.truncated()[i]
                    && !venv.terminated()[i]
                    && let Some(f) = venv.final_obs(i)
                {
                    r.truncated_final_obs.extend_from_slice(f);
                }
            }
            r.episodes.extend(venv.completed_episodes().iter().map(|e| (e.episode_return, e.length)));
        }
        r.obs.extend_from_slice(venv.obs());
        sequence += 1;
        r.actor_state = if join.synchronous {
            let snap = ActorSnapshot {
                venv: venv.snapshot(),
                rng: rng.clone(),
                random_steps_left,
                next_sequence: sequence,
                noise: pink.clone(),
            };
            serde_json::to_vec(&snap)?
        } else {
            Vec::new()
        };
        if !out.send(to_wire(&r, &join.run_id, o)) {
            return Ok(());
        }
        sent_this_version += 1;
    }
    Ok(())
}
