//! The learner and two actors as separate hosts: four network namespaces on one machine, the
//! learner (10.77.0.1), actor hosts A (10.77.0.2) and B (10.77.0.3), each with a veth pair to a
//! bridge in a "switch" namespace. These addresses exist only inside the namespaces. The set-up
//! is the README's for separate machines: TLS with a private CA (`deploy/make-certs.sh`), a
//! bearer token, `herd-learner --listen 0.0.0.0:50051` and `herd-actor --learner https://…`.
//!
//! Then A's cable is pulled (its switch port goes down, so packets vanish and nothing tells
//! either end): A's actor notices within its HTTP/2 keepalive time (ping every 5 s, 10 s
//! timeout), backs off, and the learner drops the dead stream, while B keeps training. The
//! cable goes back in: A's actor joins again and both train on.
//!
//! Skipped (with `SKIPPED:` and the reason) unless root with `ip netns` and `openssl`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
mod deploy_support;
use deploy_support::*;

use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use herd_wire::pb;

const TEST: &str = "separate_hosts";
const LEARNER_IP: &str = "10.77.0.1";
const TOKEN: &str = "separate-hosts-test-token";
/// The actor's keepalive (crates/actor: ping every 5 s, dead after 10 s without an answer),
/// plus one retry's worth of slack.
const DETECT_WITHIN: Duration = Duration::from_secs(5 + 10 + 5);

/// The namespaces, deleted when dropped (after the processes in them, which are dropped first).
struct Hosts {
    switch: String,
    learner: String,
    a: String,
    b: String,
}

impl Hosts {
    fn create() -> Result<Hosts, String> {
        let p = unique("hd");
        let h = Hosts {
            switch: format!("{p}-sw"),
            learner: format!("{p}-l"),
            a: format!("{p}-a"),
            b: format!("{p}-b"),
        };
        for ns in h.all() {
            try_run(Command::new("ip").args(["netns", "add", ns]))?;
            ip(ns, &["link", "set", "lo", "up"])?;
        }
        ip(&h.switch, &["link", "add", "br0", "type", "bridge"])?;
        ip(&h.switch, &["link", "set", "br0", "up"])?;
        for (port, ns, addr) in
            [("pl", &h.learner, LEARNER_IP), ("pa", &h.a, "10.77.0.2"), ("pb", &h.b, "10.77.0.3")]
        {
            ip(&h.switch, &["link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns])?;
            ip(&h.switch, &["link", "set", port, "master", "br0"])?;
            ip(&h.switch, &["link", "set", port, "up"])?;
            ip(ns, &["addr", "add", &format!("{addr}/24"), "dev", "eth0"])?;
            ip(ns, &["link", "set", "eth0", "up"])?;
        }
        Ok(h)
    }

    fn all(&self) -> [&String; 4] {
        [&self.switch, &self.learner, &self.a, &self.b]
    }

    /// A command run on host `ns`.
    fn exec(&self, ns: &str, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(program);
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in self.all() {
            let _ = try_run(Command::new("ip").args(["netns", "del", ns]));
        }
    }
}

fn ip(ns: &str, args: &[&str]) -> Result<String, String> {
    try_run(Command::new("ip").arg("-n").arg(ns).args(args))
}

/// Runs `f` on a thread of its own that has entered network namespace `ns`, as a program on
/// that host would (setns(2) moves only the calling thread).
fn on_host<T: Send + 'static>(ns: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let path = format!("/run/netns/{ns}");
    std::thread::spawn(move || {
        let file = std::fs::File::open(&path).unwrap();
        // SAFETY: setns(2) on an open namespace file; it affects this thread only.
        let rc = unsafe { libc::setns(file.as_raw_fd(), libc::CLONE_NEWNET) };
        assert_eq!(rc, 0, "setns {path}: {}", std::io::Error::last_os_error());
        f()
    })
    .join()
    .unwrap()
}

/// The learner's `Status` over TLS with the token, from the learner's host; `None` when the
/// call fails.
fn status(ns: &str, ca: &Path) -> Option<pb::StatusResponse> {
    let opts = herd_wire::ConnectOptions {
        url: format!("https://{LEARNER_IP}:50051"),
        token: Some(TOKEN.into()),
        tls_ca: Some(ca.to_path_buf()),
        connect_timeout: Some(Duration::from_secs(2)),
        request_timeout: Some(Duration::from_secs(3)),
        ..Default::default()
    };
    on_host(ns, move || {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let mut c = herd_wire::connect(&opts).await.ok()?;
            Some(c.status(pb::StatusRequest {}).await.ok()?.into_inner())
        })
    })
}

fn count(path: &Path, needle: &str) -> usize {
    std::fs::read_to_string(path).unwrap_or_default().lines().filter(|l| l.contains(needle)).count()
}

#[test]
fn actors_on_other_hosts_survive_a_link_cut() {
    if !is_root() {
        return skip(TEST, "network namespaces need root");
    }
    if !succeeds(Command::new("ip").args(["netns", "list"])) {
        return skip(TEST, "`ip netns` (iproute2) is not available");
    }
    if !succeeds(Command::new("openssl").arg("version")) {
        return skip(TEST, "openssl (for deploy/make-certs.sh) is not installed");
    }
    let t_start = Instant::now();
    let hosts = match Hosts::create() {
        Ok(h) => h,
        Err(e) => return skip(TEST, &format!("cannot create network namespaces here: {e}")),
    };
    let dir = common::temp_dir("hosts");
    let certs = dir.join("certs");
    run(Command::new(repo().join("deploy/make-certs.sh"))
        .arg(&certs)
        .args(["learner.herd.test", LEARNER_IP]));
    let ca = certs.join("ca.pem");
    let cfg = common::config(&dir, "total_env_steps = 1000000000\n");

    // The learner's host: the README's command line.
    let learner_bin = common::learner_bin();
    let mut cmd = hosts.exec(&hosts.learner, &learner_bin);
    cmd.arg("--config")
        .arg(&cfg)
        .args(["--listen", "0.0.0.0:50051", "--run-dir"])
        .arg(dir.join("run"))
        .args(["--set", "server.auth_token_env=HERD_TOKEN", "--set"])
        .arg(format!("server.tls_cert={}", certs.join("learner.pem").display()))
        .arg("--set")
        .arg(format!("server.tls_key={}", certs.join("learner-key.pem").display()))
        .args(["--set", "server.metrics_listen=0.0.0.0:9090"])
        .env("HERD_TOKEN", TOKEN)
        .env("NO_COLOR", "1");
    let learner_log = dir.join("learner.log");
    let mut child =
        cmd.stdout(Stdio::piped()).stderr(std::fs::File::create(&learner_log).unwrap()).spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let _learner = common::Proc(child);
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(stdout), &mut line).unwrap();
    assert_eq!(line.trim(), "herd-learner listening on 0.0.0.0:50051", "see {}", learner_log.display());

    // `herd health` from actor host A, across the bridge, over TLS.
    let herd = PathBuf::from(env!("CARGO_BIN_EXE_herd"));
    let health = |ns: &str| {
        let mut c = hosts.exec(ns, &herd);
        c.args(["health", "--addr", &format!("https://{LEARNER_IP}:50051"), "--tls-ca"])
            .arg(&ca)
            .args(["--timeout-seconds", "2"]);
        try_run(&mut c)
    };
    let ok = health(&hosts.a).unwrap_or_else(|e| panic!("health check from host A: {e}"));
    assert!(ok.contains("SERVING"), "{ok}");

    // The actor hosts: the address, the token and the CA, nothing else.
    let actor_bin = common::learner_bin().with_file_name("herd-actor");
    let start_actor = |ns: &str, log: &Path| {
        let mut c = if actor_bin.exists() {
            hosts.exec(ns, &actor_bin)
        } else {
            let mut c = hosts.exec(ns, &herd);
            c.arg("actor");
            c
        };
        c.args(["--learner", &format!("https://{LEARNER_IP}:50051"), "--tls-ca"])
            .arg(&ca)
            .env("HERD_TOKEN", TOKEN)
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap());
        common::Proc(c.spawn().unwrap())
    };
    let (log_a, log_b) = (dir.join("actor-a.log"), dir.join("actor-b.log"));
    let _actor_a = start_actor(&hosts.a, &log_a);
    let _actor_b = start_actor(&hosts.b, &log_b);

    let st = || status(&hosts.learner, &ca);
    wait_until(Duration::from_secs(60), "both remote actors training", || {
        st().filter(|s| s.connected_actors == 2 && s.env_steps > 30_000)
    });
    assert!(count(&learner_log, "actor joined") >= 2, "the learner logs each actor joining");

    // Pull A's cable: its switch port goes down.
    let failures = count(&log_a, "learner unavailable");
    let joins = count(&log_a, "joined");
    ip(&hosts.switch, &["link", "set", "pa", "down"]).unwrap();
    let cut_at = Instant::now();
    wait_until(DETECT_WITHIN + Duration::from_secs(5), "actor A to notice the cut", || {
        (count(&log_a, "learner unavailable") > failures).then_some(())
    });
    let noticed = cut_at.elapsed();
    assert!(noticed <= DETECT_WITHIN, "actor A noticed the cut after {noticed:?}");
    let steps = st().map(|s| s.env_steps).unwrap_or(0);
    // The learner's own keepalive (server.keepalive_*: 10 s + 20 s by default) drops the stream.
    wait_until(Duration::from_secs(45), "the learner to drop A and train on with B", || {
        st().filter(|s| s.connected_actors == 1 && s.env_steps > steps + 20_000)
    });
    let dropped = cut_at.elapsed();
    let err = health(&hosts.a).expect_err("host A cannot reach the learner while cut off");
    assert!(err.contains("herd health"), "a clear message: {err}");
    let retries = count(&log_a, "learner unavailable") - failures;
    assert!(retries >= 2, "actor A kept retrying ({retries} attempts logged)");

    // The cable goes back in.
    ip(&hosts.switch, &["link", "set", "pa", "up"]).unwrap();
    let restored_at = Instant::now();
    wait_until(Duration::from_secs(30), "actor A to join again", || {
        (count(&log_a, "joined") > joins).then_some(())
    });
    let rejoined = restored_at.elapsed();
    let steps = st().map(|s| s.env_steps).unwrap_or(0);
    wait_until(Duration::from_secs(30), "both actors training again", || {
        st().filter(|s| s.connected_actors == 2 && s.env_steps > steps + 30_000)
    });
    eprintln!(
        "[{TEST}] cut: actor A noticed after {noticed:.1?} ({retries} retries), the learner dropped it after \
         {dropped:.1?}; restored: A joined again after {rejoined:.1?}; {:.1?} in all",
        t_start.elapsed()
    );
    drop(_actor_a);
    drop(_actor_b);
    drop(_learner);
    drop(hosts);
    let _ = std::fs::remove_dir_all(&dir);
}
