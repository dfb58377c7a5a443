//! Advantage and return estimators as pure functions over time-major `[T][B]` slices:
//! V-trace ([`vtrace()`]), GAE ([`gae()`]) and n-step returns ([`nstep()`]).

pub mod gae;
pub mod nstep;
mod simd;
pub mod vtrace;

pub use gae::{GaeInput, GaeOutput, GaeParams, gae};
pub use nstep::{NStepInput, NStepOutput, NStepParams, nstep};
pub use vtrace::{PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace};
