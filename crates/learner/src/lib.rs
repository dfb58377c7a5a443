//! herd-learner: the learner role.
//!
//! The layers, top to bottom (a module never imports from one above it):
//!
//! - [`run`]: wiring only — the run directory, the server on the async runtime, the trainer on
//!   its own thread, shutdown. [`args`]: the role's command line.
//! - [`server`]: thin gRPC handlers ([`server::service`]) and `Join` ([`server::join`]); they
//!   validate at the boundary (`herd_wire::validate`) and enqueue.
//! - [`trainer`]: the synchronous [`trainer::Trainer`] that feeds the algorithm, publishes
//!   weights, writes checkpoints ([`trainer::checkpoint`]) and reports; the run's counters
//!   ([`trainer::state`]) and the state it shares with the server ([`trainer::shared`]).
//! - [`algorithm`]: the [`algorithm::Algorithm`] trait and IMPALA, PPO, DQN and SAC behind it,
//!   synchronous and transport-free; [`algorithm::build`] is the one factory.
//! - [`telemetry`]: TensorBoard event files and the Prometheus endpoint.
//! - [`config`]: the TOML configuration with `--set` overrides, validated at load.

pub mod algorithm;
pub mod args;
pub mod config;
pub mod error;
pub mod run;
pub mod server;
pub mod telemetry;
pub mod trainer;
