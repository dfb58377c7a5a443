//! The learner's gRPC service: thin handlers over the shared run state, the rollout queue and
//! the weights channel. Validation happens once, in `herd_wire::validate`; training happens on
//! the trainer thread, never here.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use herd_core::rollout::Rollout;
use herd_wire::pb;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use herd_wire::RolloutShape;

use super::join::{self, JoinTemplate};
use crate::trainer::{Age, Shared};

/// The service; cheap to clone.
#[derive(Debug, Clone)]
pub struct LearnerService {
    /// The run's shared state.
    pub shared: Arc<Shared>,
    /// The bounded queue to the trainer.
    pub queue: mpsc::Sender<Rollout>,
    /// The newest weights.
    pub weights: watch::Receiver<Arc<pb::Weights>>,
    /// What `Join` answers.
    pub template: Arc<JoinTemplate>,
    /// What a rollout of this run must look like.
    pub shape: Arc<RolloutShape>,
}

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerService {
    async fn describe(
        &self,
        request: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::DescribeResponse>, Status> {
        join::describe(&self.template, &self.shape.run_id, request.get_ref()).map(Response::new)
    }

    async fn join(&self, request: Request<pb::JoinRequest>) -> Result<Response<pb::JoinResponse>, Status> {
        join::join(&self.shared, &self.template, &self.shape.run_id, request.into_inner()).map(Response::new)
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
            // The actor of the stream (from its first rollout), for the departure's log line.
            let mut actor_of_stream: Option<u64> = None;
            loop {
                let msg = match inbound.message().await {
                    Ok(Some(m)) => m,
                    Ok(None) => {
                        if let Some(actor) = actor_of_stream {
                            tracing::info!(actor, "actor left (its rollout stream closed)");
                        }
                        break;
                    }
                    Err(status) if svc.shared.budget_reached.load(Ordering::Acquire) => {
                        // Told the run is over, an actor drops its stream (a reset, not a
                        // clean close): that is a departure, not a failure to count.
                        tracing::debug!(actor = ?actor_of_stream, %status, "actor left after the run finished");
                        break;
                    }
                    Err(status) => {
                        let reason = if status.code() == tonic::Code::OutOfRange {
                            "oversized"
                        } else {
                            "stream_error"
                        };
                        svc.shared.server_counts().reject(reason);
                        tracing::warn!(actor = ?actor_of_stream, %status, reason, "actor left: its rollout stream failed");
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let version = svc.shared.weights_version.load(Ordering::Acquire);
                let finished = svc.shared.budget_reached.load(Ordering::Acquire);
                let stopping = svc.shared.finished.load(Ordering::Acquire);
                let (sequence, actor) = (msg.sequence, msg.actor_id);
                actor_of_stream.get_or_insert(actor);
                let rollout = match svc.shape.validate(msg) {
                    Ok(r) => r,
                    Err(rej) => {
                        svc.shared.server_counts().reject(rej.reason);
                        tracing::warn!(actor, reason = rej.reason, "{}", rej.message);
                        let _ = tx.send(Err(rej.status())).await;
                        break;
                    }
                };
                let ack = |accepted: bool, reason: &str| pb::RolloutAck {
                    sequence,
                    accepted,
                    reason: reason.to_string(),
                    weights_version: version,
                    run_finished: finished,
                };
                match svc.shared.age(rollout.policy_version) {
                    Age::Fresh { .. } => {}
                    Age::Future { newest } => {
                        svc.shared.server_counts().reject("future_version");
                        let status = Status::invalid_argument(format!(
                            "rollout policy_version {} is newer than the learner's {newest}",
                            rollout.policy_version
                        ));
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                    Age::Stale => {
                        // Valid but too old to learn from: dropped and counted, the stream goes on.
                        svc.shared.server_counts().reject("stale");
                        if tx.send(Ok(ack(false, "stale"))).await.is_err() {
                            break;
                        }
                        continue;
                    }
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
                svc.shared.server_counts().rollouts_accepted += 1;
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
        Ok(Response::new(status_response(&self.shared)))
    }
}

/// The `Status` answer.
pub fn status_response(shared: &Shared) -> pb::StatusResponse {
    let wall = shared.wall_seconds();
    let st = shared.snapshot();
    let live = shared.live().clone();
    pb::StatusResponse {
        run_id: st.run_id.clone(),
        env_id: shared.env_id.clone(),
        algo: shared.algo.clone(),
        env_steps: st.env_steps,
        sps: live.sps,
        updates: st.updates,
        policy_version: shared.weights_version.load(Ordering::Acquire),
        connected_actors: shared.connected.load(Ordering::Acquire),
        policy_lag_mean: if live.lag_count == 0 { 0.0 } else { live.lag_sum / live.lag_count as f64 },
        policy_lag_max: live.lag_max,
        rollouts_accepted: st.rollouts_accepted,
        rollouts_trained: st.rollouts_trained,
        rejected: st.rejected.iter().map(|(k, v)| pb::ReasonCount { reason: k.clone(), count: *v }).collect(),
        mean_return_last20: st.mean_recent_return(),
        episodes: st.episodes,
        queue_depth: live.queue_depth,
        wall_seconds: wall,
        finished: shared.budget_reached.load(Ordering::Acquire),
        eval_mean_return: st.eval.last_mean_return.unwrap_or(f64::NAN),
        eval_env_steps: st.eval.last_env_steps.unwrap_or(0),
        best_eval_return: st.eval.best_mean_return.unwrap_or(f64::NAN),
    }
}
