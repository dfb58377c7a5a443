//! `kill -9` of an actor mid-run: the learner keeps training on the other one, and a restarted
//! actor joins and contributes.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::*;
use std::time::Duration;

#[test]
fn killed_actor_is_replaced_and_training_goes_on() {
    let dir = temp_dir("crash");
    let metrics_port = free_port();
    let cfg = config(
        &dir,
        &format!("total_env_steps = 100000000\n[server]\nmetrics_listen = \"127.0.0.1:{metrics_port}\"\n"),
    );
    let run = dir.join("run");
    let (learner, url) = start_learner(&cfg, &run, "127.0.0.1:0", &[], &[]);
    let rt = rt();
    let mut c = client(&rt, &url);
    let mut a = start_actor(&url, &[]);
    let _b = start_actor(&url, &[]);
    wait_for(Duration::from_secs(60), "two actors training", || {
        let s = status(&rt, &mut c);
        s.connected_actors == 2 && s.env_steps > 20_000
    });
    a.0.kill().unwrap(); // SIGKILL
    a.0.wait().unwrap();
    wait_for(Duration::from_secs(30), "the learner to see one actor", || {
        status(&rt, &mut c).connected_actors == 1
    });
    let before = status(&rt, &mut c).env_steps;
    wait_for(Duration::from_secs(30), "training to continue with one actor", || {
        status(&rt, &mut c).env_steps > before + 20_000
    });
    let _a2 = start_actor(&url, &[]);
    wait_for(Duration::from_secs(30), "the restarted actor to join", || {
        status(&rt, &mut c).connected_actors == 2
    });
    let s = status(&rt, &mut c);
    let accepted = s.rollouts_accepted;
    wait_for(Duration::from_secs(30), "both actors to contribute", || {
        status(&rt, &mut c).rollouts_accepted > accepted + 20
    });
    assert!(status(&rt, &mut c).rejected.iter().all(|r| r.reason == "stale" || r.reason == "stream_error"));
    // The standard gRPC health service reports SERVING.
    let health = rt.block_on(async {
        let opts = herd_wire::ConnectOptions { url: url.clone(), ..Default::default() };
        let ch = herd_wire::connect::channel(&opts).await.unwrap();
        tonic_health::pb::health_client::HealthClient::new(ch)
            .check(tonic_health::pb::HealthCheckRequest { service: "herd.v1.Learner".into() })
            .await
            .unwrap()
            .into_inner()
    });
    assert_eq!(health.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    // Prometheus /metrics serves the learner's counters and gauges.
    let fetch = || {
        use std::io::{Read, Write};
        let mut tcp = std::net::TcpStream::connect(("127.0.0.1", metrics_port)).unwrap();
        tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
        let mut body = String::new();
        tcp.read_to_string(&mut body).unwrap();
        body
    };
    // The series are refreshed once per second of training.
    wait_for(Duration::from_secs(10), "the first metrics report", || {
        fetch().contains("herd_connected_actors 2")
    });
    let body = fetch();
    assert!(
        body.starts_with("HTTP/1.1 200")
            && body.contains("herd_env_steps_total ")
            && body.contains("herd_connected_actors 2"),
        "{body}"
    );
    // `herd status --json` reads the same figures.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_herd"))
        .args(["status", &url, "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["env_id"], "CartPole-v1");
    assert!(v["env_steps"].as_u64().unwrap() > 0 && v["connected_actors"].as_u64().unwrap() == 2);
    // SIGTERM: final checkpoint, clean exit.
    learner.sigterm();
    let mut learner = learner;
    let st = learner.wait_exit(Duration::from_secs(30)).expect("learner exits on SIGTERM");
    assert!(st.success(), "{st}");
    assert!(!herd_learner::trainer::checkpoint::list(&run).unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}
