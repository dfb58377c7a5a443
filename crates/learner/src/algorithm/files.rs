//! The files an algorithm's checkpoint holds: the names every algorithm shares and the helpers
//! that read them back.

use std::collections::BTreeMap;

use crate::error::{LearnerError, Result};

/// The actor policy's file (what `herd eval` and the actors load).
pub const POLICY_FILE: &str = "policy.safetensors";
/// The optimiser state of the main network.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// Reads a file of a checkpoint by name, or says which one is missing.
pub fn file<'a>(files: &'a BTreeMap<String, Vec<u8>>, name: &str, source: &str) -> Result<&'a [u8]> {
    files.get(name).map(Vec::as_slice).ok_or_else(|| LearnerError::Checkpoint {
        path: source.to_string(),
        detail: format!("{name} is missing"),
    })
}

/// Writes a serialisable value as pretty JSON (deterministic for our types: structs and
/// `BTreeMap`s only, floats written to round-trip).
pub fn json_bytes<T: serde::Serialize>(v: &T, what: &str) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(v)
        .map_err(|e| LearnerError::Checkpoint { path: what.to_string(), detail: e.to_string() })
}

/// Reads JSON written by [`json_bytes`].
pub fn from_json<T: serde::de::DeserializeOwned>(b: &[u8], source: &str) -> Result<T> {
    serde_json::from_slice(b)
        .map_err(|e| LearnerError::Checkpoint { path: source.to_string(), detail: e.to_string() })
}
