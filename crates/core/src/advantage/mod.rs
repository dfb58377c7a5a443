//! Advantage and return estimators as pure functions over time-major `[T][B]` slices:
//! V-trace ([`vtrace()`]), GAE ([`gae()`]) and n-step returns ([`nstep()`]), and the time-limit
//! bootstrap that the V-trace users apply to their rewards ([`bootstrap_truncated()`]).

pub mod gae;
pub mod nstep;
mod simd;
pub mod truncation;
pub mod vtrace;

pub use gae::{GaeInput, GaeOutput, GaeParams, gae};
pub use nstep::{NStepInput, NStepOutput, NStepParams, nstep};
pub use truncation::{TruncationInput, TruncationParams, bootstrap_truncated};
pub use vtrace::{PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace};
