//! What a run shows the outside: TensorBoard event files ([`tensorboard`]) and the Prometheus
//! `/metrics` endpoint ([`prometheus`]).

pub mod prometheus;
pub mod tensorboard;
