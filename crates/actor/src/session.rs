//! One session with a learner: connect, `Join`, watch the weights, start the stepping thread,
//! stream its rollouts out and read the acknowledgements, until the run finishes, the link
//! fails or the learner goes away.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use herd_core::Space;
use herd_wire::{ConnectOptions, PROTOCOL_VERSION, pb};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;

use crate::ActorOptions;
use crate::collector::stepping_loop;
use crate::error::{ActorError, Result};
use crate::outbox::{MAX_IN_FLIGHT, Outbox};

/// Why a session with the learner ended.
pub(crate) enum SessionEnd {
    /// The run reached its budget: exit.
    Finished,
    /// SIGTERM/SIGINT: exit.
    Shutdown,
}

async fn connect(opts: &ActorOptions) -> Result<herd_wire::Client> {
    let c = ConnectOptions {
        url: opts.learner.clone(),
        token: opts.token.clone(),
        tls_ca: opts.tls_ca.clone(),
        tls_domain: None,
        connect_timeout: Some(Duration::from_secs(5)),
        request_timeout: None,
        keepalive: Some((Duration::from_secs(5), Duration::from_secs(10))),
    };
    Ok(herd_wire::connect(&c).await?)
}

pub(crate) async fn session(opts: &ActorOptions) -> Result<SessionEnd> {
    let mut client = connect(opts).await?;
    let join = client
        .join(pb::JoinRequest {
            protocol_version: PROTOCOL_VERSION,
            build: format!("herd-actor {}", env!("CARGO_PKG_VERSION")),
            hostname: std::env::var("HOSTNAME").unwrap_or_else(|_| "unknown".into()),
        })
        .await
        .map_err(|status| ActorError::Call { call: "join", status })?
        .into_inner();
    let arch = join.policy.as_ref().ok_or(ActorError::Join("no policy architecture"))?;
    let space = Space::try_from(arch.action_space.as_ref().ok_or(ActorError::Join("no action space"))?)?;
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
        .map_err(|status| ActorError::Call { call: "watch weights", status })?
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
        .map_err(|_| ActorError::SessionEnded("the weights stream ended before the first weights"))?;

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
        std::thread::Builder::new()
            .name("herd-actor-step".into())
            .spawn(move || {
                let outbox = Outbox { tx: rtx, in_flight, rt, stop: stop.clone() };
                stepping_loop(&join, (obs_dim, space), threads, wrx, outbox, &stop)
            })
            .map_err(ActorError::Start)?
    };
    let result = async {
        let mut acks = client
            .stream_rollouts(ReceiverStream::new(rrx))
            .await
            .map_err(|status| ActorError::Call { call: "stream rollouts", status })?
            .into_inner();
        let mut finished = wrx.clone();
        loop {
            let msg = tokio::select! {
                m = acks.message() => m,
                w = finished.wait_for(|w| w.as_ref().is_some_and(|w| w.run_finished)) => match w {
                    Ok(_) => return Ok(SessionEnd::Finished),
                    // The weights stream ended (the learner or the link went away): reconnect.
                    Err(_) => return Err(ActorError::SessionEnded("the weights stream ended")),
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
                Ok(None) => return Err(ActorError::SessionEnded("the learner closed the rollout stream")),
                Err(status) => return Err(ActorError::Call { call: "rollout stream", status }),
            }
        }
    }
    .await;
    stop.store(true, Ordering::Release);
    in_flight.close();
    watcher.abort();
    let stepped = tokio::task::spawn_blocking(move || stepper.join())
        .await
        .map_err(|_| ActorError::SteppingPanicked)?;
    match stepped {
        Ok(Ok(())) => {}
        // A failure of the stepping thread is the real cause of whatever ended the stream.
        Ok(Err(e)) => return Err(ActorError::Stepping(Box::new(e))),
        Err(_) => return Err(ActorError::SteppingPanicked),
    }
    result
}
