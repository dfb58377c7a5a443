//! The example end to end, through real processes: `herd train` with the example's own
//! `catch-actor` binary solves Catch-v0; an actor without Catch-v0 registered stops before
//! joining; an actor whose environment differs from the run's is refused at `Join` and stops.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

fn catch_actor() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_catch-actor"))
}

/// The `herd` binary, which `cargo test --workspace` builds into the same directory.
fn herd() -> PathBuf {
    let p = catch_actor().with_file_name("herd");
    assert!(p.exists(), "{} is not built: run the tests with `cargo test --workspace`", p.display());
    p
}

fn preset() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("catch-impala.toml")
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("herd-catch-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `cmd` to completion (killed after `timeout`); its exit status and stderr.
fn run(cmd: &mut Command, timeout: Duration) -> (ExitStatus, String) {
    let err =
        std::env::temp_dir().join(format!("herd-catch-stderr-{}-{:?}", std::process::id(), Instant::now()));
    let mut child = cmd.stdout(Stdio::null()).stderr(std::fs::File::create(&err).unwrap()).spawn().unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            panic!("{cmd:?} did not finish in {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    let _ = std::fs::remove_file(&err);
    (status, text)
}

#[test]
fn herd_train_with_the_examples_actor_solves_catch() {
    let dir = temp_dir("train");
    let out = run(
        Command::new(herd()).arg("train").arg(preset()).args(["--quiet", "--set", "actors.count=1"]).args([
            "--set",
            "learner.deterministic=true",
            "--set",
            "total_env_steps=80000",
            "--run-dir",
            dir.join("run").to_str().unwrap(),
            "--actor-bin",
            catch_actor().to_str().unwrap(),
        ]),
        Duration::from_secs(300),
    );
    assert!(out.0.success(), "herd train: {}\n{}", out.0, out.1);
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("run/summary.json")).unwrap()).unwrap();
    assert_eq!(s["env_id"], "Catch-v0", "{s}");
    assert_eq!(s["solved"], true, "{s}");
    assert!(s["solved_at_env_steps"].as_u64().unwrap() <= 80_000, "{s}");
    assert!(s["final_mean_return"].as_f64().unwrap() >= 0.8, "{s}");
    // The learner ran no environment code: its resolved config carries the [env] it was told.
    let resolved: toml::Table =
        toml::from_str(&std::fs::read_to_string(dir.join("run/config.toml")).unwrap()).unwrap();
    assert_eq!(resolved["env"]["observation_space"]["shape"].as_array().unwrap().len(), 2, "{resolved}");
    assert_eq!(resolved["env"]["action_space"]["n"].as_integer(), Some(3), "{resolved}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn actors_that_cannot_step_the_runs_environment_stop_with_the_reason() {
    let dir = temp_dir("refused");
    // The stock actor has no Catch-v0: it stops at start, before joining, naming the id.
    let out = run(
        Command::new(herd()).arg("train").arg(preset()).args([
            "--quiet",
            "--set",
            "actors.count=1",
            "--run-dir",
            dir.join("stock").to_str().unwrap(),
        ]),
        Duration::from_secs(60),
    );
    assert!(!out.0.success());
    let actor_log = std::fs::read_to_string(dir.join("stock/logs/actor-0.log")).unwrap();
    assert!(actor_log.contains("unknown environment id \"Catch-v0\""), "{actor_log}");
    assert!(!actor_log.contains("joined"), "{actor_log}");
    assert!(out.1.contains("every actor stopped"), "{}", out.1);

    // The learner is told Catch's board is flat: the example's actor reports [10, 5] and is
    // refused at Join with both spaces named.
    let out = run(
        Command::new(herd()).arg("train").arg(preset()).args([
            "--quiet",
            "--set",
            "actors.count=1",
            "--set",
            "env.observation_space={ kind = \"box\", low = 0.0, high = 1.0, shape = [50] }",
            "--run-dir",
            dir.join("flat").to_str().unwrap(),
            "--actor-bin",
            catch_actor().to_str().unwrap(),
        ]),
        Duration::from_secs(60),
    );
    assert!(!out.0.success());
    let actor_log = std::fs::read_to_string(dir.join("flat/logs/actor-0.log")).unwrap();
    assert!(
        actor_log.contains("observation space mismatch on Catch-v0")
            && actor_log.contains("[10, 5]")
            && actor_log.contains("[50]"),
        "{actor_log}"
    );
    let learner_log = std::fs::read_to_string(dir.join("flat/logs/learner.log")).unwrap();
    assert!(learner_log.contains("join refused"), "{learner_log}");
    let _ = std::fs::remove_dir_all(&dir);
}
