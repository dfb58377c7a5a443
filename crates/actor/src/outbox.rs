//! Where the stepping thread puts finished rollouts: a bounded channel to the session's
//! rollout stream, and a semaphore that keeps at most [`MAX_IN_FLIGHT`] unacknowledged.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use herd_wire::pb;
use tokio::sync::mpsc;

/// Unacknowledged rollouts an actor may have in flight.
pub(crate) const MAX_IN_FLIGHT: usize = 2;

/// Where the stepping thread puts finished rollouts.
pub(crate) struct Outbox {
    pub(crate) tx: mpsc::Sender<pb::Rollout>,
    pub(crate) in_flight: Arc<tokio::sync::Semaphore>,
    pub(crate) rt: tokio::runtime::Handle,
    pub(crate) stop: Arc<AtomicBool>,
}

impl Outbox {
    /// Waits for a free in-flight slot, then queues the rollout; false once the session ended.
    /// Never blocks past the end of the session: a dead connection may keep the stream's
    /// receiver alive (and full) for a while, so the wait rechecks the stop flag.
    pub(crate) fn send(&self, mut r: pb::Rollout) -> bool {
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
