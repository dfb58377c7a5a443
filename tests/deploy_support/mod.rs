//! Helpers for the deployment tests (`deploy_compose`, `separate_hosts`, `deploy_k8s`):
//! skipping with a reason where a tool or privilege is missing, running commands with their
//! output in the failure message, and the static binaries the container image is built from.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The repository root.
pub(crate) fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

/// Says why a test does not run. Written to stderr directly rather than with `eprintln!`, which
/// the test harness captures and, for a passing test, never shows.
pub(crate) fn skip(test: &str, why: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED: {test}: {why}");
}

/// Runs `cmd` to completion; `Ok` with its stdout when it exits 0, `Err` with everything it
/// printed otherwise.
pub(crate) fn try_run(cmd: &mut Command) -> Result<String, String> {
    let out = output(cmd);
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(format!(
            "{cmd:?} exited with {}\n--- stdout\n{}\n--- stderr\n{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ))
    }
}

/// Runs `cmd`, failing the test with its output unless it exits 0; returns stdout.
pub(crate) fn run(cmd: &mut Command) -> String {
    try_run(cmd).unwrap_or_else(|e| panic!("{e}"))
}

fn output(cmd: &mut Command) -> Output {
    cmd.stdin(Stdio::null()).output().unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"))
}

/// Whether `cmd` runs and exits 0 (output discarded).
pub(crate) fn succeeds(cmd: &mut Command) -> bool {
    cmd.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

/// Whether we are root (network namespaces and `docker` need it here).
pub(crate) fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// A name no other run of these tests uses at the same time: pid and clock.
pub(crate) fn unique(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos();
    format!("{prefix}{}x{:x}", std::process::id(), nanos % 0x10000)
}

/// Polls `cond` every 100 ms until it returns `Some`, failing after `timeout` with `what`.
pub(crate) fn wait_until<T>(timeout: Duration, what: &str, mut cond: impl FnMut() -> Option<T>) -> T {
    let end = Instant::now() + timeout;
    loop {
        if let Some(v) = cond() {
            return v;
        }
        assert!(Instant::now() < end, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The directory holding statically linked `herd`, `herd-learner` and `herd-actor` for the
/// `scratch` image: `$HERD_STATIC_BIN_DIR` when set (`.ci/run` builds them before the tests),
/// otherwise built here into `target/static` (a target directory of its own, so this nested
/// cargo never waits on the lock of the `cargo test` that runs it).
pub(crate) fn static_bin_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("HERD_STATIC_BIN_DIR") {
        let d = PathBuf::from(d);
        for b in ["herd", "herd-learner", "herd-actor"] {
            assert!(d.join(b).is_file(), "HERD_STATIC_BIN_DIR={}: {b} is missing", d.display());
        }
        return d;
    }
    let target_dir = repo().join("target/static");
    let triple = "x86_64-unknown-linux-gnu";
    let started = Instant::now();
    eprintln!("building the static binaries into {} (once; minutes)", target_dir.display());
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let status = Command::new(cargo)
        .current_dir(repo())
        .args(["build", "--release", "--locked", "--target", triple, "--bins"])
        .env("CARGO_TARGET_DIR", &target_dir)
        .env_remove("CARGO_ENCODED_RUSTFLAGS")
        .env("RUSTFLAGS", "-C target-feature=+crt-static")
        .stdin(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "the static build failed ({status})");
    eprintln!("static binaries ready in {:.0?}", started.elapsed());
    target_dir.join(triple).join("release")
}

/// `docker compose` (the plugin) where it exists, else `docker-compose` (Compose 1.x); `None`
/// when neither runs.
pub(crate) fn compose_command() -> Option<Vec<String>> {
    if succeeds(Command::new("docker").args(["compose", "version"])) {
        return Some(vec!["docker".into(), "compose".into()]);
    }
    if succeeds(Command::new("docker-compose").arg("version")) {
        return Some(vec!["docker-compose".into()]);
    }
    None
}

/// `GET path` over plain HTTP/1.0; the body, or `None` when nothing answers.
pub(crate) fn http_get(addr: &str, path: &str) -> Option<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut buf = String::new();
    s.read_to_string(&mut buf).ok()?;
    buf.split_once("\r\n\r\n").map(|(_, body)| body.to_string())
}
