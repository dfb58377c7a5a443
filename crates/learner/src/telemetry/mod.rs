//! What a run shows the outside: TensorBoard event files ([`tensorboard`]) and the Prometheus
//! series and their `/metrics` endpoint ([`prometheus`]).

pub mod prometheus;
pub mod tensorboard;
