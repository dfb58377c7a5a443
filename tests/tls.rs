//! TLS (rustls): a learner serving with a certificate, an actor that trusts it through
//! `--tls-ca` and an `https://` URL, training over the encrypted channel, and a plaintext
//! client refused.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::*;
use std::time::Duration;

use herd_wire::pb;

#[test]
fn actor_trains_over_tls() {
    let dir = temp_dir("tls");
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
    let cfg = config(
        &dir,
        &format!(
            "total_env_steps = 100000000\n[server]\ntls_cert = {:?}\ntls_key = {:?}\n",
            cert.display().to_string(),
            key.display().to_string()
        ),
    );
    let run = dir.join("run");
    let port = free_port();
    let (_learner, _) = start_learner(&cfg, &run, &format!("127.0.0.1:{port}"), &[], &[]);
    let url = format!("https://localhost:{port}");
    let mut actor_cmd = actor_command();
    actor_cmd.arg("--learner").arg(&url).arg("--tls-ca").arg(&cert);
    let _actor = Proc(
        actor_cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap(),
    );

    let rt = rt();
    let tls = herd_wire::ConnectOptions {
        url: url.clone(),
        tls_ca: Some(cert.clone()),
        tls_domain: Some("localhost".into()),
        ..Default::default()
    };
    let mut c = {
        let mut ch = None;
        wait_for(Duration::from_secs(30), "the TLS learner to accept", || {
            ch = rt.block_on(herd_wire::connect(&tls)).ok();
            ch.is_some()
        });
        ch.unwrap()
    };
    wait_for(Duration::from_secs(60), "training over TLS", || {
        let s = rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner();
        s.connected_actors == 1 && s.env_steps > 20_000
    });
    // By IP address, the certificate (issued for `localhost` only) verifies only when the
    // actor is told the name to check: `--tls-domain`.
    let by_ip = format!("https://127.0.0.1:{port}");
    let mut actor_cmd = actor_command();
    actor_cmd.arg("--learner").arg(&by_ip).arg("--tls-ca").arg(&cert).args(["--tls-domain", "localhost"]);
    let _second = Proc(
        actor_cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap(),
    );
    wait_for(Duration::from_secs(60), "the actor connecting by IP with --tls-domain", || {
        rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner().connected_actors == 2
    });
    // `herd status` over TLS: with the CA and the name it answers; without the name, it says
    // why it cannot (the certificate is not valid for 127.0.0.1), naming the address.
    let status = |extra: &[&str]| {
        std::process::Command::new(herd_bin())
            .args(["status", &by_ip, "--json", "--tls-ca"])
            .arg(&cert)
            .args(extra)
            .output()
            .unwrap()
    };
    let out = status(&["--tls-domain", "localhost"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["connected_actors"], 2, "{v}");
    let out = status(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.starts_with("error: ") && err.contains(&by_ip), "{err}");
    assert!(err.to_lowercase().contains("certificate"), "the cause, not just \"transport error\": {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    // Plaintext HTTP/2 to a TLS port fails.
    let plain = rt.block_on(async {
        let opts = herd_wire::ConnectOptions {
            url: format!("http://127.0.0.1:{port}"),
            connect_timeout: Some(Duration::from_secs(2)),
            ..Default::default()
        };
        let mut c = herd_wire::connect(&opts).await?;
        Ok::<_, Box<dyn std::error::Error>>(c.status(pb::StatusRequest {}).await?)
    });
    assert!(plain.is_err(), "a plaintext call to the TLS port must fail");
    let _ = std::fs::remove_dir_all(&dir);
}
