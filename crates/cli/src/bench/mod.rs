//! `herd bench`: the micro-benchmarks behind BENCHMARKS.md ([`micro`]: environments, advantage
//! maths, policy, end to end) and the learning benchmark over seeds ([`learning`], with its
//! statistics in [`stats`]).

pub mod learning;
pub mod micro;
pub mod stats;

pub use micro::{BenchOptions, run_suite};
