//! Advantage and return estimators as pure functions over time-major `[T][B]` slices:
//! V-trace ([`vtrace()`]), GAE ([`gae()`]) and n-step returns ([`nstep()`]), and the time-limit
//! bootstrap that the V-trace users apply to their rewards ([`bootstrap_truncated()`]).

pub mod gae;
pub mod nstep;
mod simd;
pub mod truncation;
pub mod vtrace;

pub use gae::{GaeInput, GaeOutput, GaeParams, gae};

use num_traits::Float;

use crate::{HerdError, Result};

/// A discount or trace parameter (γ, λ) of operation `op`, which must lie in [0, 1], converted
/// to `F`: the one check every estimator here makes of them.
pub(crate) fn unit_param<F: Float>(op: &'static str, name: &'static str, x: f64) -> Result<F> {
    match F::from(x) {
        Some(v) if (0.0..=1.0).contains(&x) => Ok(v),
        _ => {
            Err(HerdError::InvalidParameter { op, name, value: x.to_string(), allowed: "0 ≤ value ≤ 1" })
        }
    }
}
pub use nstep::{NStepInput, NStepOutput, NStepParams, nstep};
pub use truncation::{TruncationInput, TruncationParams, bootstrap_truncated};
pub use vtrace::{PgAdvantage, VTraceInput, VTraceOutput, VTraceParams, vtrace};
