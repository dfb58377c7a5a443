//! Shared by the reference-vector tests: where the vectors live and how to read them.
//!
//! By default the vectors are the repository's own, in `reference/` at its root: made by
//! `reference/make_reference.py` (independent NumPy float64 implementations of V-trace, SB3's
//! GAE and CleanRL's PPO loss, and trajectories of Gymnasium 1.4.0 itself on numpy 2.4.6; see
//! `reference/README.md` for the conventions, the seeds and how to regenerate them). Setting
//! `$HERD_REFERENCE_DIR` reads another directory of files in the same schema instead (give it
//! as an absolute path: the tests run in `crates/core`), e.g. the shared set made with rlax, SB3,
//! CleanRL and Gymnasium: `HERD_REFERENCE_DIR="$PWD/../shared/reference"` from the repository
//! root. `.ci/run` runs the reference tests against both when that folder exists.
//! A missing file is a test failure, never a skip: the tests must not pass vacuously.

#![allow(clippy::unwrap_used, clippy::expect_used)]
#![allow(dead_code)]

use std::path::PathBuf;

/// Absolute tolerance for V-trace, GAE and PPO (the reference README's suggestion).
pub(crate) const ABS_TOL: f64 = 1e-9;
/// Relative tolerance, always used together with [`ABS_TOL`].
pub(crate) const REL_TOL: f64 = 1e-9;

/// The directory holding the reference JSON files: `$HERD_REFERENCE_DIR` when set, else the
/// repository's `reference/`.
pub(crate) fn reference_dir() -> PathBuf {
    match std::env::var_os("HERD_REFERENCE_DIR") {
        Some(dir) => PathBuf::from(dir),
        // CARGO_MANIFEST_DIR is crates/core; the repository root is two levels up.
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../reference"),
    }
}

/// Reads and parses one reference file, panicking with the path if it is missing.
pub(crate) fn load(file: &str) -> serde_json::Value {
    let path = reference_dir().join(file);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!("reference file {} is missing or unreadable ({e}); set HERD_REFERENCE_DIR", path.display())
    });
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: invalid JSON: {e}", path.display()))
}

/// `|got − want| ≤ ABS_TOL + REL_TOL·|want|`.
pub(crate) fn close(got: f64, want: f64) -> bool {
    (got - want).abs() <= ABS_TOL + REL_TOL * want.abs()
}

/// A JSON array of numbers as `Vec<f64>` (`null` becomes NaN).
pub(crate) fn f64s(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array, got {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::NAN))
        .collect()
}

/// A JSON array of arrays of numbers, flattened row-major, with its row count.
pub(crate) fn f64s_2d(v: &serde_json::Value) -> (Vec<f64>, usize) {
    let rows = v.as_array().unwrap_or_else(|| panic!("expected an array of rows, got {v}"));
    let mut out = Vec::new();
    for r in rows {
        out.extend(f64s(r));
    }
    (out, rows.len())
}

/// A JSON array of booleans.
pub(crate) fn bools(v: &serde_json::Value) -> Vec<bool> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array, got {v}"))
        .iter()
        .map(|x| x.as_bool().unwrap_or_else(|| panic!("expected a bool, got {x}")))
        .collect()
}

/// A JSON array of arrays of booleans, flattened row-major.
pub(crate) fn bools_2d(v: &serde_json::Value) -> Vec<bool> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array of rows, got {v}"))
        .iter()
        .flat_map(bools)
        .collect()
}

/// The list of cases in a reference file: either the top-level array or its `"cases"` field.
pub(crate) fn cases(doc: &serde_json::Value) -> &Vec<serde_json::Value> {
    doc.get("cases")
        .and_then(|c| c.as_array())
        .or_else(|| doc.as_array())
        .unwrap_or_else(|| panic!("reference file has no `cases` array"))
}

/// Fails with every mismatch listed, or passes when there are none.
pub(crate) fn report(failures: &[String], checked: usize) {
    assert!(
        failures.is_empty(),
        "{} mismatches over {checked} cases:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// A tensor of `conv_cases.json` or `conv_layer_cases.json`: `{"shape", "f32"|"f64": base64 of little-endian bytes}`.
pub(crate) fn b64_tensor(v: &serde_json::Value) -> (Vec<usize>, Vec<f64>) {
    use base64::Engine;
    let shape: Vec<usize> =
        v["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
    let (key, width) = if v.get("f32").is_some() { ("f32", 4) } else { ("f64", 8) };
    let bytes = base64::engine::general_purpose::STANDARD.decode(v[key].as_str().unwrap()).unwrap();
    let data: Vec<f64> = bytes
        .chunks_exact(width)
        .map(|c| {
            if width == 4 {
                f64::from(f32::from_le_bytes(c.try_into().unwrap()))
            } else {
                f64::from_le_bytes(c.try_into().unwrap())
            }
        })
        .collect();
    assert_eq!(data.len(), shape.iter().product::<usize>(), "tensor of shape {shape:?}");
    (shape, data)
}
