//! Helpers for the integration tests: real `herd-learner` and `herd-actor` processes on
//! 127.0.0.1, readiness by retrying connections (never a bare sleep), and cleanup.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use herd_wire::pb;

pub(crate) mod python;

/// The `herd` binary cargo built for these tests (they belong to herd-cli, its package).
pub(crate) fn herd_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_herd"))
}

/// The `herd-learner` binary, which `cargo test --workspace` builds beside `herd` (it is
/// herd-learner's, so `-p herd-cli` alone does not build it).
pub(crate) fn learner_bin() -> PathBuf {
    let p = herd_bin().with_file_name("herd-learner");
    assert!(p.exists(), "{} is not built: run the tests with `cargo test --workspace`", p.display());
    p
}

/// The actor command: the `herd-actor` binary, which `cargo test --workspace` builds into the
/// same directory; with `-p herd-cli` alone it is not built, and `herd actor` (the same
/// `run_actor` code) stands in.
pub(crate) fn actor_command() -> Command {
    let p = herd_bin().with_file_name("herd-actor");
    if p.exists() {
        Command::new(p)
    } else {
        let mut c = Command::new(env!("CARGO_BIN_EXE_herd"));
        c.arg("actor");
        c
    }
}

/// A fresh temporary directory.
pub(crate) fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("herd-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A port that was free a moment ago (for a learner that must come back on the same address).
pub(crate) fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A child process killed (SIGKILL) when dropped.
pub(crate) struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Proc {
    pub(crate) fn sigterm(&self) {
        // SAFETY: kill(2) on our child's pid.
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM);
        }
    }

    /// Waits for exit, up to `timeout`.
    pub(crate) fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Some(s) = self.0.try_wait().unwrap() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

/// Starts a learner; returns it and its URL once it prints its address.
pub(crate) fn start_learner(
    config: &Path,
    run_dir: &Path,
    listen: &str,
    extra: &[&str],
    envs: &[(&str, &str)],
) -> (Proc, String) {
    let mut cmd = Command::new(learner_bin());
    cmd.arg("--config").arg(config).arg("--listen").arg(listen).arg("--run-dir").arg(run_dir);
    cmd.args(extra);
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let log = std::fs::File::create(run_dir.with_extension(format!("learner-{}.log", free_port()))).unwrap();
    let mut child = cmd.stdout(Stdio::piped()).stderr(log).spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    let addr = line
        .trim()
        .strip_prefix("herd-learner listening on ")
        .unwrap_or_else(|| panic!("learner did not start: {line:?}"));
    (Proc(child), format!("http://{addr}"))
}

/// Starts an actor against `url`.
pub(crate) fn start_actor(url: &str, envs: &[(&str, &str)]) -> Proc {
    let mut cmd = actor_command();
    cmd.arg("--learner").arg(url);
    for (k, v) in envs {
        cmd.env(k, v);
    }
    Proc(cmd.stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap())
}

/// A single-threaded runtime for gRPC calls from a test.
pub(crate) fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

/// A client, retrying the connection until the learner accepts (readiness), up to 30 s.
pub(crate) fn client(rt: &tokio::runtime::Runtime, url: &str) -> herd_wire::Client {
    client_with(rt, url, None)
}

/// A client whose calls carry `token`, through herd's one connector, retrying the connection
/// until the learner accepts (readiness), up to 30 s.
pub(crate) fn client_with(rt: &tokio::runtime::Runtime, url: &str, token: Option<&str>) -> herd_wire::Client {
    let opts = herd_wire::ConnectOptions {
        url: url.to_string(),
        token: token.map(str::to_string),
        ..Default::default()
    };
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        match rt.block_on(herd_wire::connect(&opts)) {
            Ok(c) => return c,
            Err(e) if Instant::now() < end => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => panic!("cannot connect to {url}: {e}"),
        }
    }
}

/// The learner's status.
pub(crate) fn status(rt: &tokio::runtime::Runtime, c: &mut herd_wire::Client) -> pb::StatusResponse {
    rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner()
}

/// Polls `cond` every 50 ms until it holds, failing after `timeout` with `what`.
pub(crate) fn wait_for(timeout: Duration, what: &str, cond: impl FnMut() -> bool) {
    wait_for_every(Duration::from_millis(50), timeout, what, cond)
}

/// Polls `cond` every `interval` until it holds, failing after `timeout` with `what`.
pub(crate) fn wait_for_every(
    interval: Duration,
    timeout: Duration,
    what: &str,
    mut cond: impl FnMut() -> bool,
) {
    let end = Instant::now() + timeout;
    while !cond() {
        assert!(Instant::now() < end, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(interval);
    }
}

/// Writes a config file for tests: the CartPole preset with overrides appended as TOML.
pub(crate) fn config(dir: &Path, extra: &str) -> PathBuf {
    config_from(dir, "cartpole-impala", extra)
}

/// Writes a config file for tests: the preset `configs/<preset>.toml` with overrides (TOML).
pub(crate) fn config_from(dir: &Path, preset: &str, extra: &str) -> PathBuf {
    let path = format!("{}/../../configs/{preset}.toml", env!("CARGO_MANIFEST_DIR"));
    let base = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let mut doc: toml::Table = toml::from_str(&base).unwrap();
    let over: toml::Table = toml::from_str(extra).unwrap();
    merge(&mut doc, over);
    let p = dir.join("config.input.toml");
    std::fs::write(&p, toml::to_string(&doc).unwrap()).unwrap();
    p
}

fn merge(a: &mut toml::Table, b: toml::Table) {
    for (k, v) in b {
        match (a.get_mut(&k), v) {
            (Some(toml::Value::Table(x)), toml::Value::Table(y)) => merge(x, y),
            (_, v) => {
                a.insert(k, v);
            }
        }
    }
}
