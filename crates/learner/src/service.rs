//! The learner's gRPC service: thin handlers over the shared run state, the rollout queue and
//! the weights channel. Validation happens once, in `convert`; training happens on the
//! trainer thread, never here.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use herd_core::rollout::Rollout;
use herd_core::wire::{PROTOCOL_VERSION, pb};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::convert::RolloutShape;
use crate::run::Shared;

/// What `Join` answers besides the run id and actor id.
#[derive(Debug, Clone)]
pub struct JoinTemplate {
    pub env_id: String,
    pub num_envs: u32,
    pub unroll_length: u32,
    pub seed: u64,
    pub policy: pb::PolicyArchitecture,
    pub max_policy_lag: u64,
    pub env_threads: u32,
    /// Deterministic mode.
    pub synchronous: bool,
    /// Ape-X exploration (ε, α, actor count) for ε-greedy policies.
    pub exploration: Option<(f64, f64, u32)>,
    /// Replay warm-up: env steps collected with random actions before the first update.
    pub learning_starts: u64,
    /// Actors the run expects (the warm-up is split among them).
    pub actors: u32,
    /// Exploration noise of a continuous policy (sac).
    pub action_noise: herd_core::noise::ActionNoise,
    /// On-policy waiting (sync PPO): rollouts per weights version before the actor waits for
    /// the next (0: never), and the longest wait.
    pub rollouts_per_version: u32,
    pub version_wait_ms: u32,
}

/// Ape-X's per-actor exploration (Horgan et al. 2018, §4.1): ε_i = ε^(1 + α·i/(N−1)) for
/// actor i of N (ε itself for a single actor).
pub fn ape_x_epsilon(epsilon: f64, alpha: f64, i: u64, n: u64) -> f64 {
    if n <= 1 {
        return epsilon;
    }
    epsilon.powf(1.0 + alpha * (i % n) as f64 / (n - 1) as f64)
}

/// The service; cheap to clone.
#[derive(Debug, Clone)]
pub struct LearnerService {
    pub shared: Arc<Shared>,
    pub queue: mpsc::Sender<Rollout>,
    pub weights: watch::Receiver<Arc<pb::Weights>>,
    pub template: Arc<JoinTemplate>,
    pub shape: Arc<RolloutShape>,
}

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerService {
    async fn join(&self, request: Request<pb::JoinRequest>) -> Result<Response<pb::JoinResponse>, Status> {
        let req = request.into_inner();
        if req.protocol_version != PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!(
                "protocol version mismatch: actor speaks {}, learner speaks {PROTOCOL_VERSION}",
                req.protocol_version
            )));
        }
        let actor_id = {
            let mut st = self.shared.state();
            let id = st.next_actor_id;
            st.next_actor_id += 1;
            id
        };
        let t = &self.template;
        let epsilon = t.exploration.map_or(0.0, |(e, a, n)| ape_x_epsilon(e, a, actor_id, n as u64));
        let random_steps = {
            let left = t.learning_starts.saturating_sub(self.shared.state().env_steps);
            let per_step = t.num_envs as u64 * t.actors.max(1) as u64;
            left.div_ceil(per_step.max(1))
        };
        let resume_state = if t.synchronous {
            self.shared.actor_resume.lock().map(|a| a.clone()).unwrap_or_default()
        } else {
            Vec::new()
        };
        tracing::info!(actor_id, build = %req.build, host = %req.hostname, epsilon, random_steps, resumes = !resume_state.is_empty(), "actor joined");
        Ok(Response::new(pb::JoinResponse {
            protocol_version: PROTOCOL_VERSION,
            run_id: self.shape.run_id.clone(),
            actor_id,
            env_id: t.env_id.clone(),
            num_envs: t.num_envs,
            unroll_length: t.unroll_length,
            // Every actor gets its own stream of environment seeds.
            seed: t.seed.wrapping_add(actor_id.wrapping_mul(1_000_003)),
            policy: Some(t.policy.clone()),
            weights_version: self.shared.weights_version.load(Ordering::Acquire),
            max_policy_lag: t.max_policy_lag,
            env_threads: t.env_threads,
            synchronous: t.synchronous,
            epsilon,
            random_steps,
            resume_state,
            resume_sequence: 0,
            action_noise: match t.action_noise {
                herd_core::noise::ActionNoise::White => pb::ActionNoise::White,
                herd_core::noise::ActionNoise::Pink => pb::ActionNoise::Pink,
            } as i32,
            rollouts_per_version: t.rollouts_per_version,
            version_wait_ms: t.version_wait_ms,
        }))
    }

    type StreamRolloutsStream = ReceiverStream<Result<pb::RolloutAck, Status>>;

    async fn stream_rollouts(
        &self,
        request: Request<Streaming<pb::Rollout>>,
    ) -> Result<Response<Self::StreamRolloutsStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(16);
        let svc = self.clone();
        tokio::spawn(async move {
            svc.shared.connected.fetch_add(1, Ordering::AcqRel);
            loop {
                let msg = match inbound.message().await {
                    Ok(Some(m)) => m,
                    Ok(None) => break,
                    Err(status) => {
                        let reason = if status.code() == tonic::Code::OutOfRange {
                            "oversized"
                        } else {
                            "stream_error"
                        };
                        svc.shared.state().reject(reason);
                        tracing::warn!(%status, reason, "rollout stream failed");
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let version = svc.shared.weights_version.load(Ordering::Acquire);
                let finished = svc.shared.budget_reached.load(Ordering::Acquire);
                let stopping = svc.shared.finished.load(Ordering::Acquire);
                let rollout = match svc.shape.validate(&msg) {
                    Ok(r) => r,
                    Err(rej) => {
                        svc.shared.state().reject(rej.reason);
                        tracing::warn!(actor = msg.actor_id, reason = rej.reason, "{}", rej.message);
                        let _ = tx.send(Err(rej.status())).await;
                        break;
                    }
                };
                let ack = |accepted: bool, reason: &str| pb::RolloutAck {
                    sequence: msg.sequence,
                    accepted,
                    reason: reason.to_string(),
                    weights_version: version,
                    run_finished: finished,
                };
                if rollout.policy_version > version {
                    svc.shared.state().reject("future_version");
                    let status = Status::invalid_argument(format!(
                        "rollout policy_version {} is newer than the learner's {version}",
                        rollout.policy_version
                    ));
                    let _ = tx.send(Err(status)).await;
                    break;
                }
                if version - rollout.policy_version > svc.template.max_policy_lag {
                    // Valid but too old to learn from: dropped and counted, the stream goes on.
                    svc.shared.state().reject("stale");
                    if tx.send(Ok(ack(false, "stale"))).await.is_err() {
                        break;
                    }
                    continue;
                }
                // Waits while the queue is full: backpressure on the actor. A closed queue means
                // the trainer is done.
                if finished || stopping || svc.queue.send(rollout).await.is_err() {
                    if svc.shared.budget_reached.load(Ordering::Acquire) {
                        let _ = tx
                            .send(Ok(pb::RolloutAck { run_finished: true, ..ack(false, "finished") }))
                            .await;
                    } else {
                        // Stopped by a signal or an error: the actor retries and reconnects.
                        let _ = tx.send(Err(Status::unavailable("the learner is shutting down"))).await;
                    }
                    break;
                }
                svc.shared.state().rollouts_accepted += 1;
                if tx.send(Ok(ack(true, ""))).await.is_err() {
                    break;
                }
            }
            svc.shared.connected.fetch_sub(1, Ordering::AcqRel);
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type WatchWeightsStream = ReceiverStream<Result<pb::Weights, Status>>;

    async fn watch_weights(
        &self,
        request: Request<pb::WatchWeightsRequest>,
    ) -> Result<Response<Self::WatchWeightsStream>, Status> {
        let req = request.into_inner();
        if req.run_id != self.shape.run_id {
            return Err(Status::failed_precondition(format!(
                "run id {:?} is not this run's ({:?}); join again",
                req.run_id, self.shape.run_id
            )));
        }
        let mut rx = self.weights.clone();
        let (tx, out) = mpsc::channel(1);
        tokio::spawn(async move {
            let mut have = req.have_version;
            loop {
                // The newest version only: a slow reader skips the ones it missed.
                let current = rx.borrow_and_update().clone();
                if current.version > have {
                    have = current.version;
                    if tx.send(Ok((*current).clone())).await.is_err() {
                        break;
                    }
                }
                if rx.changed().await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(out)))
    }

    async fn status(
        &self,
        _request: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::StatusResponse>, Status> {
        Ok(Response::new(self.shared.status()))
    }
}

/// Checks `authorization: Bearer <token>` when a token is configured.
pub fn auth_interceptor(
    token: Option<String>,
    shared: Arc<Shared>,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |req: Request<()>| {
        let Some(token) = &token else { return Ok(req) };
        let ok = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()));
        if ok {
            Ok(req)
        } else {
            shared.state().reject("unauthenticated");
            Err(Status::unauthenticated("missing or invalid bearer token"))
        }
    }
}

/// Compares without an early exit, so the time taken does not reveal the matching prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}
