//! A venv made with another Python than the embedded one is refused at set-up (in a process of
//! its own: there is one interpreter per process, set up once).
#![cfg(feature = "python")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use herd_actor::python::{GymOptions, GymProvider};
use herd_core::HerdError;
use herd_core::env::EnvProvider;

#[test]
fn a_venv_of_another_python_is_refused_naming_the_versions() {
    let dir = std::env::temp_dir().join(format!("herd-py32-venv-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lib/python3.2/site-packages")).unwrap();
    let e = GymProvider::new(GymOptions { venv: Some(dir.clone()), ..GymOptions::default() })
        .describe("gym:CartPole-v1")
        .unwrap_err();
    assert!(matches!(e, HerdError::EnvFailed { .. }), "{e}");
    let e = e.to_string();
    assert!(e.contains("python3.2") && e.contains("-m venv"), "{e}");
    // The set-up failed once and stays failed in this process (one interpreter per process).
    let again = GymProvider::new(GymOptions { venv: Some(dir.clone()), ..GymOptions::default() })
        .describe("gym:CartPole-v1")
        .unwrap_err()
        .to_string();
    assert_eq!(again, e);
}
