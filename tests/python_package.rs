//! The `herd` Python package (`crates/py`): maturin builds its wheel, pip installs it into the
//! test venv (`python/requirements.txt`), and pytest runs `crates/py/tests` against it, with
//! `HERD_BIN` naming the `herd` binary of this test build (for `herd.train`).
//!
//! The Python tests check the vector environment against Gymnasium step by step, run
//! Gymnasium's environment checker, train a NumPy policy-gradient loop on it, and train, load
//! and evaluate a policy through `herd.train` / `herd.load_policy` / `herd.eval`.
//!
//! Skipped (`SKIPPED:`) where no suitable CPython exists, unless `HERD_REQUIRE_PYTHON=1`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::Path;
use std::process::Command;

#[test]
fn pytest_passes_on_the_installed_wheel() {
    let Some(venv) = common::python::package("pytest_passes_on_the_installed_wheel") else {
        return;
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = Command::new(venv.join("bin/python"))
        .current_dir(&root)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "crates/py/tests"])
        .env("HERD_BIN", env!("CARGO_BIN_EXE_herd"))
        .output()
        .expect("running pytest");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{text}");
    // pytest's exit status: 0 all passed, 1 some failed, 2–4 interrupted or misused, 5 no tests.
    assert!(out.status.success(), "pytest failed ({}):\n{text}", out.status);
    assert!(text.contains(" passed"), "pytest ran no tests:\n{text}");
    assert!(!text.contains(" skipped"), "a Python test was skipped:\n{text}");
}
