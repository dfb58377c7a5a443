//! A venv without gymnasium is an error that says which interpreter and venv were searched and
//! how to install it (in a process of its own: there is one interpreter per process).
#![cfg(feature = "python")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use herd_actor::python::{GymOptions, GymProvider};
use herd_core::HerdError;
use herd_core::env::EnvProvider;

#[test]
fn a_venv_without_gymnasium_is_an_error_saying_where_it_looked_and_how_to_install() {
    let dir = std::env::temp_dir().join(format!("herd-empty-venv-{}", std::process::id()));
    for minor in 8..=14 {
        std::fs::create_dir_all(dir.join(format!("lib/python3.{minor}/site-packages"))).unwrap();
    }
    let e = GymProvider::new(GymOptions { venv: Some(dir.clone()), ..GymOptions::default() })
        .describe("gym:CartPole-v1")
        .unwrap_err();
    assert!(matches!(e, HerdError::EnvFailed { .. }), "{e}");
    let e = e.to_string();
    println!("{e}");
    for needle in ["is not importable", "sys.executable", dir.to_str().unwrap(), "pip install gymnasium"] {
        assert!(e.contains(needle), "{needle:?} missing from {e}");
    }
}
