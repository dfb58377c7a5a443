//! The Gymnasium bridge against herd's native environments and Gymnasium itself.
//!
//! Needs a Python with numpy and gymnasium 1.4: the venv of `HERD_PYTHON_VENV`, else
//! `VIRTUAL_ENV` (e.g. `HERD_PYTHON_VENV=/work/main/.py-venv`), and herd-actor built with
//! `--features python` (`PYO3_PYTHON` naming the interpreter to link).
#![cfg(feature = "python")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use herd_actor::env_check::{compare, random_steps};
use herd_actor::python::{GymOptions, GymProvider, Vectorization, bench_bridge, gym_twin};
use herd_core::env::{EnvProvider, EnvRegistry, VecEnvOptions};
use herd_core::{Actions, HerdError, Space, VecEnv, VectorEnv};

/// Vectorised steps of each exactness comparison (≥ 10 000, many episodes per environment).
const EXACT_STEPS: usize = 10_000;

fn opts() -> GymOptions {
    let venv =
        std::env::var_os("HERD_PYTHON_VENV").or_else(|| std::env::var_os("VIRTUAL_ENV")).map(PathBuf::from);
    GymOptions { venv, ..GymOptions::default() }
}

fn gym(n: usize, seed: u64, id: &str, opts: GymOptions) -> Box<dyn VectorEnv> {
    GymProvider::new(opts).make_vec(id, &VecEnvOptions { num_envs: n, seed, threads: 1 }).unwrap()
}

/// herd's native `id` against Gymnasium's, whose resets replay the native reset states (herd
/// draws them from its own generator, not numpy's: see `gym_twin`).
fn exact(id: &str, n: usize, seed: u64) {
    let mut native = VecEnv::make(id, n, seed, 1).unwrap();
    let mut bridged = gym_twin(id, n, seed, EXACT_STEPS + 1, &opts()).unwrap();
    let report = compare(&mut native, &mut bridged, EXACT_STEPS, seed ^ 0x5eed).unwrap();
    assert!(report.identical(), "{report}");
    assert_eq!(report.steps, EXACT_STEPS);
    println!("{report}");
    assert!(report.episodes >= 20, "too few resets to test autoreset: {report}");
}

#[test]
fn cartpole_through_the_bridge_is_bitwise_the_native_one() {
    exact("CartPole-v1", 8, 42);
}

#[test]
fn the_registrys_struct_of_arrays_cartpole_is_bitwise_gymnasiums() {
    // What the actor steps for CartPole-v1 (`CartPoleVec`), on two threads with a scalar tail:
    // 130 environments, the first 128 in four-lane registers on the calling thread.
    let (n, seed) = (130, 17);
    let opts_n = VecEnvOptions { num_envs: n, seed, threads: 2 };
    let mut native = EnvRegistry::builtin().make_vec("CartPole-v1", &opts_n).unwrap();
    let steps = 2_000;
    let mut bridged = gym_twin("CartPole-v1", n, seed, steps + 1, &opts()).unwrap();
    let report = compare(native.as_mut(), &mut bridged, steps, seed ^ 0x5eed).unwrap();
    assert!(report.identical(), "{report}");
    assert_eq!(report.steps, steps);
    println!("{report}");
    assert!(report.episodes >= 20 * n, "too few resets to test autoreset: {report}");
}

#[test]
fn pendulum_through_the_bridge_is_bitwise_the_native_one() {
    exact("Pendulum-v1", 3, 7);
}

#[test]
fn mountain_car_continuous_through_the_bridge_is_bitwise_the_native_one() {
    exact("MountainCarContinuous-v0", 4, 3);
}

#[test]
fn without_the_replayed_resets_the_comparison_finds_the_first_state_differs() {
    // herd's resets come from its own generator: the same seed is not the same first state.
    let mut native = VecEnv::make("CartPole-v1", 2, 42, 1).unwrap();
    let mut bridged = gym(2, 42, "gym:CartPole-v1", opts());
    let report = compare(&mut native, bridged.as_mut(), 100, 1).unwrap();
    let d = report.difference.clone().unwrap();
    assert_eq!((d.step, d.env, d.field), (0, Some(0), "obs"), "{report}");
    assert!(report.to_string().contains("differ at step 0"), "{report}");
}

#[test]
fn the_bridge_benchmark_runs_and_reports_both_loops() {
    let b = bench_bridge("gym:CartPole-v1", &opts(), &[1, 4], 400, 1).unwrap();
    assert_eq!(b.rows.len(), 2);
    assert!(
        b.rows.iter().all(|r| r.bridge_env_steps_per_s > 0.0 && r.gymnasium_env_steps_per_s > 0.0),
        "{b}"
    );
    assert!(b.to_string().contains("overhead"), "{b}");
}

/// `cargo test … -- --ignored --nocapture bridge_overhead`: the figures of `herd bench bridge`.
#[test]
#[ignore = "a benchmark: run it alone, on a quiet machine"]
fn bridge_overhead() {
    let b = bench_bridge("gym:CartPole-v1", &opts(), &[1, 16, 256], 200_000, 3).unwrap();
    println!("{b}");
}

#[test]
fn gymnasium_seeds_env_i_with_seed_plus_i() {
    let mut a = gym(3, 5, "gym:CartPole-v1", opts());
    let mut b = gym(3, 5, "gym:CartPole-v1", opts());
    let report = compare(a.as_mut(), b.as_mut(), 1000, 9).unwrap();
    assert!(report.identical() && report.episodes > 20, "{report}");
    // Environment 1 of seed 5 is environment 0 of seed 6.
    let (fresh, c) = (gym(3, 5, "gym:CartPole-v1", opts()), gym(1, 6, "gym:CartPole-v1", opts()));
    assert_eq!(&fresh.obs()[4..8], c.obs());
    assert_ne!(&fresh.obs()[..4], &fresh.obs()[4..8]);
}

#[test]
fn describe_reads_spaces_time_limit_and_threshold() {
    let info = GymProvider::new(opts()).describe("gym:CartPole-v1").unwrap();
    let native = herd_core::EnvInfo::builtin("CartPole-v1").unwrap();
    assert_eq!(info.observation_space, native.observation_space);
    assert_eq!(info.action_space, Space::Discrete { n: 2 });
    assert_eq!((info.max_episode_steps, info.solve_threshold), (Some(500), Some(475.0)));
    assert_eq!(info.id, "gym:CartPole-v1");
}

#[test]
fn async_vectorisation_gives_the_sync_trajectories() {
    let mut sync = gym(4, 11, "gym:CartPole-v1", opts());
    let mut asynchronous =
        gym(4, 11, "gym:CartPole-v1", GymOptions { vectorization: Vectorization::Async, ..opts() });
    let report = compare(sync.as_mut(), asynchronous.as_mut(), 2000, 5).unwrap();
    assert!(report.identical() && report.episodes > 50, "{report}");
}

#[test]
fn a_tuple_observation_space_is_refused_with_the_wrapper_to_use() {
    let e = GymProvider::new(opts()).describe("gym:Blackjack-v1").unwrap_err();
    assert!(matches!(e, HerdError::UnsupportedSpace { role: "observation", .. }), "{e}");
    let e = e.to_string();
    assert!(e.contains("Tuple(Discrete(32)") && e.contains("FlattenObservation"), "{e}");
    let e = gym_err(1, "gym:Blackjack-v1", opts());
    assert!(matches!(e, HerdError::UnsupportedSpace { .. }), "{e}");
}

#[test]
fn an_unknown_id_or_module_is_an_env_failed_naming_it() {
    let p = GymProvider::new(opts());
    let e = p.describe("gym:NoSuchEnv-v0").unwrap_err();
    assert!(matches!(e, HerdError::EnvFailed { .. }), "{e}");
    let e = e.to_string();
    assert!(e.contains("NoSuchEnv") && e.contains("doesn't exist"), "{e}");
    let e = GymProvider::new(GymOptions { imports: vec!["no_such_module_herd".into()], ..opts() })
        .describe("gym:CartPole-v1")
        .unwrap_err()
        .to_string();
    assert!(e.contains("ModuleNotFoundError") && e.contains("no_such_module_herd"), "{e}");
}

fn gym_err(n: usize, id: &str, opts: GymOptions) -> HerdError {
    match GymProvider::new(opts).make_vec(id, &VecEnvOptions { num_envs: n, seed: 0, threads: 1 }) {
        Ok(_) => panic!("{id} was made"),
        Err(e) => e,
    }
}

/// A module with an entry-point environment that raises on its fourth step.
fn failing_module() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("herd-gym-bridge-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("herd_failing_env.py");
    std::fs::write(
        &path,
        r#"
import gymnasium as gym
import numpy as np

class Failing(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(3)

    def __init__(self, fail_at=4):
        self.fail_at = fail_at
        self.t = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t == self.fail_at:
            explode_in_step(self.t)
        return np.full(2, 0.5, np.float32), 1.0, False, False, {}

def explode_in_step(t):
    raise RuntimeError(f"boom at step {t}")

def make(fail_at=4):
    return Failing(fail_at)
"#,
    )
    .unwrap();
    path
}

#[test]
fn a_python_exception_in_step_is_env_failed_with_its_traceback() {
    let o = GymOptions {
        imports: vec![failing_module().to_string_lossy().into_owned()],
        kwargs_json: Some(r#"{"fail_at": 4}"#.into()),
        ..opts()
    };
    let info = GymProvider::new(o.clone()).describe("gym:herd_failing_env:make").unwrap();
    assert_eq!((info.action_space, info.max_episode_steps), (Space::Discrete { n: 3 }, None));
    let mut v = gym(2, 0, "gym:herd_failing_env:make", o);
    for _ in 0..3 {
        v.step(Actions::Discrete(&[0, 2])).unwrap();
    }
    assert_eq!(v.obs(), &[0.5; 4]);
    let e = v.step(Actions::Discrete(&[1, 1])).unwrap_err();
    assert!(matches!(&e, HerdError::EnvFailed { env, .. } if env == "gym:herd_failing_env:make"), "{e}");
    let e = e.to_string();
    for needle in ["Traceback (most recent call last)", "explode_in_step", "RuntimeError: boom at step 4"] {
        assert!(e.contains(needle), "{needle:?} missing from {e}");
    }
    // Invalid actions never reach Python.
    let e = v.step(Actions::Discrete(&[3, 0])).unwrap_err();
    assert!(matches!(e, HerdError::ActionOutOfRange { action: 3, n: 3, .. }), "{e}");
    let e = v.step(Actions::Continuous(&[0.0, 0.0])).unwrap_err();
    assert!(matches!(e, HerdError::ActionKind { .. }), "{e}");
}

#[test]
fn python_environments_cannot_be_snapshot() {
    let mut v = gym(1, 0, "gym:CartPole-v1", opts());
    let e = v.snapshot().unwrap_err().to_string();
    assert!(e.contains("cannot be snapshot") && e.contains("native environment"), "{e}");
    assert!(v.restore(serde_json::Value::Null).is_err());
}

#[test]
fn a_discrete_observation_is_one_hot() {
    let mut v = gym(3, 0, "gym:FrozenLake-v1", opts());
    assert_eq!((v.obs_dim(), v.observation_space()), (16, &Space::Discrete { n: 16 }));
    let stats = random_steps(v.as_mut(), 500, 1).unwrap();
    assert!(stats.episodes > 10, "{stats}");
    for row in v.obs().chunks_exact(16) {
        assert_eq!(row.iter().sum::<f32>(), 1.0, "{row:?}");
    }
}

#[test]
fn an_entry_point_with_kwargs_and_a_bool_image_observation_steps() {
    let o = GymOptions {
        kwargs_json: Some(r#"{"game": "breakout", "use_minimal_action_set": true}"#.into()),
        ..opts()
    };
    let info = GymProvider::new(o.clone()).describe("gym:minatar.gym:BaseEnv").unwrap();
    assert!(matches!(&info.observation_space, Space::Box { shape, .. } if shape == &[10, 10, 4]), "{info:?}");
    let mut v = gym(2, 0, "gym:minatar.gym:BaseEnv", o);
    assert_eq!(v.obs_dim(), 400);
    let stats = random_steps(v.as_mut(), 300, 2).unwrap();
    assert!(stats.obs_min == 0.0 && stats.obs_max == 1.0 && stats.episodes > 0, "{stats}");
}

#[test]
fn an_atari_image_observation_is_converted_to_float32_with_its_shape() {
    let o = GymOptions { imports: vec!["ale_py".into()], ..opts() };
    let info = GymProvider::new(o.clone()).describe("gym:ALE/Pong-v5").unwrap();
    assert!(
        matches!(&info.observation_space, Space::Box { shape, .. } if shape == &[210, 160, 3]),
        "{info:?}"
    );
    assert_eq!(info.action_space, Space::Discrete { n: 6 });
    let mut v = gym(2, 0, "gym:ALE/Pong-v5", o);
    let stats = random_steps(v.as_mut(), 50, 4).unwrap();
    assert!(stats.obs_min >= 0.0 && stats.obs_max <= 255.0 && stats.obs_max > 1.0, "{stats}");
}
