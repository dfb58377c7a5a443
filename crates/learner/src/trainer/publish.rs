//! Publishing the actors' weights: a new version on the watch channel that every
//! `WatchWeights` stream reads (newest version only).

use std::sync::Arc;
use std::sync::atomic::Ordering;

use herd_wire::pb;
use tokio::sync::watch;

use super::shared::Shared;

/// The sending side of the weights channel.
#[derive(Debug)]
pub struct Publisher {
    tx: watch::Sender<Arc<pb::Weights>>,
}

impl Publisher {
    /// A publisher whose first weights are `first`; the receiver is what `WatchWeights` clones.
    pub fn new(first: pb::Weights) -> (Self, watch::Receiver<Arc<pb::Weights>>) {
        let (tx, rx) = watch::channel(Arc::new(first));
        (Self { tx }, rx)
    }

    /// Publishes `safetensors` as the next version (with the ε floor and whether the run is
    /// over) and returns that version.
    pub fn publish(
        &self,
        shared: &Shared,
        safetensors: Vec<u8>,
        exploration_floor: f64,
        run_finished: bool,
    ) -> u64 {
        let version = shared.weights_version.load(Ordering::Acquire) + 1;
        let mut w = pb::Weights::new(version, safetensors);
        w.exploration_floor = exploration_floor;
        w.run_finished = run_finished;
        shared.state().weights_version = version;
        shared.weights_version.store(version, Ordering::Release);
        let _ = self.tx.send(Arc::new(w));
        version
    }
}
