//! Bad input is rejected with a precise gRPC status and counted, and training goes on: NaN,
//! wrong shape, wrong run id, a version from the future, stale, oversized, missing token, bytes
//! that are not protobuf; and what a client sends cannot flood or forge the learner's log.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::*;
use std::time::Duration;

use herd_core::rollout::{Rollout, RolloutActions};
use herd_wire::rollout_to_wire as to_wire;
use herd_wire::{PROTOCOL_VERSION, pb};
use tonic::Code;

const TOKEN: &str = "s3cret-token";

fn auth_client(rt: &tokio::runtime::Runtime, url: &str, token: Option<&'static str>) -> herd_wire::Client {
    client_with(rt, url, token)
}

/// A well-formed rollout of this run's shape (T = 32, B = 16, CartPole), of no session.
fn good(run_id: &str, version: u64) -> pb::Rollout {
    let (t, b, o) = (32, 16, 4);
    let r = Rollout {
        actor_id: 999,
        sequence: 0,
        policy_version: version,
        t,
        b,
        obs: vec![0.01f32; (t + 1) * b * o].into(),
        actions: RolloutActions::Discrete(vec![1; t * b]),
        behaviour_log_probs: vec![-0.69; t * b],
        behaviour_logits: vec![0.0; t * b * 2],
        rewards: vec![1.0; t * b],
        terminated: vec![false; t * b],
        truncated: vec![false; t * b],
        truncated_final_obs: Vec::<f32>::new().into(),
        episodes: vec![],
        actor_state: vec![],
        initial_core_state: vec![],
    };
    to_wire(&r, run_id, o)
}

/// Sends one rollout on a fresh stream; returns the first ack or the stream's status.
fn send(
    rt: &tokio::runtime::Runtime,
    c: &mut herd_wire::Client,
    r: pb::Rollout,
) -> Result<pb::RolloutAck, tonic::Status> {
    rt.block_on(async {
        let mut acks = c.stream_rollouts(tokio_stream::iter(vec![r])).await?.into_inner();
        match acks.message().await? {
            Some(a) => Ok(a),
            None => Err(tonic::Status::unknown("stream ended without an ack")),
        }
    })
}

#[test]
fn bad_rollouts_are_rejected_counted_and_training_continues() {
    let dir = temp_dir("bad");
    let cfg = config(
        &dir,
        "total_env_steps = 100000000\n[server]\nauth_token_env = \"HERD_TEST_TOKEN\"\nmax_message_bytes = 262144\n",
    );
    let run = dir.join("run");
    let (_learner, url) = start_learner(&cfg, &run, "127.0.0.1:0", &[], &[("HERD_TEST_TOKEN", TOKEN)]);
    let rt = rt();
    let mut c = auth_client(&rt, &url, Some(TOKEN));

    // Missing or wrong token: UNAUTHENTICATED, on every RPC.
    let mut anon = auth_client(&rt, &url, None);
    let e = rt.block_on(anon.status(pb::StatusRequest {})).unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e}");
    let mut wrong = auth_client(&rt, &url, Some("nope"));
    let e = rt
        .block_on(wrong.join(pb::JoinRequest { protocol_version: PROTOCOL_VERSION, ..Default::default() }))
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);

    // A protocol mismatch names both versions.
    let e = rt.block_on(c.join(pb::JoinRequest { protocol_version: 999, ..Default::default() })).unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(
        e.message().contains("999") && e.message().contains(&PROTOCOL_VERSION.to_string()),
        "{}",
        e.message()
    );

    let join = rt
        .block_on(c.join(pb::JoinRequest::new(
            "test".into(),
            "h".into(),
            &herd_core::env::EnvInfo::builtin("CartPole-v1").unwrap(),
        )))
        .unwrap()
        .into_inner();
    let run_id = join.run_id.clone();
    // Rollouts of the actor this client joined as: its id, its session, increasing sequences.
    let seq = std::cell::Cell::new(0u64);
    let g = |run_id: &str, version: u64| {
        seq.set(seq.get() + 1);
        pb::Rollout {
            actor_id: join.actor_id,
            session: join.session.clone(),
            sequence: seq.get(),
            ..good(run_id, version)
        }
    };

    // A real actor trains meanwhile (with the token).
    let _actor = start_actor(&url, &[("HERD_TOKEN", TOKEN)]);
    let status =
        |c: &mut herd_wire::Client| rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner();
    wait_for(Duration::from_secs(60), "training to start", || status(&mut c).env_steps > 5_000);

    // Identity: an actor id Join never issued, a client that never joined (it read the run id
    // from Status), a wrong secret: FAILED_PRECONDITION, never trained on.
    let e = send(&rt, &mut c, pb::Rollout { actor_id: 12_345, ..g(&run_id, 1) }).unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e}");
    assert!(e.message().contains("unknown_session"), "{}", e.message());
    let mut never_joined = auth_client(&rt, &url, Some(TOKEN));
    let e =
        send(&rt, &mut never_joined, pb::Rollout { session: String::new(), ..g(&run_id, 1) }).unwrap_err();
    assert!(e.code() == Code::FailedPrecondition && e.message().contains("wrong_session"), "{e}");
    // A resent rollout (same actor, same sequence) is acknowledged as a duplicate, not trained.
    let version = status(&mut c).policy_version;
    let once = g(&run_id, version);
    let ack = send(&rt, &mut c, once.clone()).unwrap();
    assert!(ack.accepted, "{ack:?}");
    let ack = send(&rt, &mut c, once).unwrap();
    assert!(!ack.accepted && ack.reason == "duplicate", "{ack:?}");
    // A jump forward is counted as a gap.
    seq.set(seq.get() + 9);
    let version = status(&mut c).policy_version;
    assert!(send(&rt, &mut c, g(&run_id, version)).unwrap().accepted);

    // Claims the rewards do not prove: twenty episodes of return 1e308 in a rollout where no
    // episode ended, and a return the rewards do not add up to. Neither moves the figures.
    let forged = pb::Rollout {
        episodes: vec![pb::Episode { episode_return: 1e308, length: 10 }; 20],
        ..g(&run_id, status(&mut c).policy_version)
    };
    let e = send(&rt, &mut c, forged).unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("forged_episodes"), "{e}");
    let mut ends = g(&run_id, status(&mut c).policy_version);
    // Environment 0 ends at t = 2 (an episode begun before what the learner saw: it cannot be
    // checked) and again at t = 7, five steps later, with a claimed return of 500.
    let flags: Vec<bool> = (0..512).map(|k| k == 16 * 2 || k == 16 * 7).collect();
    ends.terminated = Some(pb::Tensor::from_bool(&[32, 16], &flags));
    ends.episodes = vec![
        pb::Episode { episode_return: 1000.0, length: 1000 },
        pb::Episode { episode_return: 500.0, length: 5 },
    ];
    let e = send(&rt, &mut c, ends).unwrap_err();
    assert!(e.message().contains("claims a return of 500.0 over 5 steps; its rewards sum to 5.0"), "{e}");
    assert!(status(&mut c).mean_return_last20 < 500.0);

    // NaN.
    let mut r = g(&run_id, 1);
    r.observations = Some(pb::Tensor::from_f32(&[33, 16, 4], &{
        let mut v = vec![0.0f32; 33 * 16 * 4];
        v[7] = f32::NAN;
        v
    }));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert!(e.message().contains("non_finite") && e.message().contains("observations"), "{}", e.message());

    // Wrong shape.
    let mut r = g(&run_id, 1);
    r.rewards = Some(pb::Tensor::from_f32(&[32, 15], &vec![1.0; 32 * 15]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("rewards") && e.message().contains("shape"), "{}", e.message());

    // Action out of range.
    let mut r = g(&run_id, 1);
    r.actions = Some(pb::Tensor::from_i64(&[32, 16], &vec![2; 32 * 16]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("action_out_of_range"), "{}", e.message());

    // Logits of the wrong width.
    let mut r = g(&run_id, 1);
    r.behaviour_logits = Some(pb::Tensor::from_f32(&[32, 16, 3], &vec![0.0; 32 * 16 * 3]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("behaviour_logits"), "{}", e.message());

    // Wrong run id.
    let e = send(&rt, &mut c, g("some-other-run", 1)).unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);

    // A version the learner never published.
    let e = send(&rt, &mut c, g(&run_id, 1_000_000)).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);

    // Stale: more than max_policy_lag (16) versions behind is dropped, the stream stays usable.
    wait_for(Duration::from_secs(60), "the weights to move past version 20", || {
        status(&mut c).policy_version > 20
    });
    let ack = send(&rt, &mut c, g(&run_id, 1)).unwrap();
    assert!(!ack.accepted && ack.reason == "stale", "{ack:?}");

    // Oversized (limit 256 KiB): OUT_OF_RANGE.
    let mut r = g(&run_id, 1);
    r.observations = Some(pb::Tensor::from_f32(&[33, 16, 4], &vec![0.0; 200_000]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "{e}");

    // Bytes that are not a Rollout (field 1, the run id, sent as a varint): INVALID_ARGUMENT,
    // counted as malformed (tonic alone answers INTERNAL).
    #[derive(Clone, PartialEq, prost::Message)]
    struct NotARollout {
        #[prost(uint64, tag = "1")]
        run_id: u64,
    }
    let e = rt
        .block_on(async {
            let ch = tonic::transport::Endpoint::from_shared(url.clone()).unwrap().connect().await.unwrap();
            let mut g = tonic::client::Grpc::new(ch);
            g.ready().await.unwrap();
            let mut req = tonic::Request::new(tokio_stream::iter(vec![NotARollout { run_id: 7 }]));
            req.metadata_mut().insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
            let codec = tonic_prost::ProstCodec::<NotARollout, pb::RolloutAck>::default();
            let path =
                tonic::codegen::http::uri::PathAndQuery::from_static("/herd.v1.Learner/StreamRollouts");
            let mut acks = g.streaming(req, path, codec).await?.into_inner();
            acks.message().await
        })
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert!(e.message().contains("malformed"), "{}", e.message());

    // Two `authorization` entries, even both right: UNAUTHENTICATED.
    let ch = rt.block_on(tonic::transport::Endpoint::from_shared(url.clone()).unwrap().connect()).unwrap();
    let mut twice = pb::learner_client::LearnerClient::with_interceptor(ch, |mut r: tonic::Request<()>| {
        let v: tonic::metadata::MetadataValue<tonic::metadata::Ascii> =
            format!("Bearer {TOKEN}").parse().unwrap();
        r.metadata_mut().append("authorization", v.clone());
        r.metadata_mut().append("authorization", v);
        Ok(r)
    });
    let e = rt.block_on(twice.status(pb::StatusRequest {})).unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e}");

    // What a client sends is escaped and cut before it is logged or echoed: a 200 kB run id
    // with a newline is answered with a short message, and forges no log line.
    let log_path = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("run.learner-"))
        .expect("the learner's log");
    let log_len = || std::fs::metadata(&log_path).unwrap().len();
    let before_log = log_len();
    let huge = format!("{}\nFORGED fake line", "r".repeat(200_000));
    let e = send(&rt, &mut c, g(&huge, 1)).unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().len() <= herd_wire::untrusted::MAX_STATUS_BYTES, "{}", e.message().len());
    assert!(e.message().contains("(200017 bytes)"), "{}", e.message());
    let info = herd_core::env::EnvInfo::builtin("CartPole-v1").unwrap();
    for (host, env) in [("evil\nFORGED join line", "Acrobot-v1"), ("evil\r\nFORGED join line", "CartPole-v1")]
    {
        let mut req = pb::JoinRequest::new("\u{1b}[2J\u{1b}[31mbuild".into(), host.into(), &info);
        req.env_id = env.into();
        let _ = rt.block_on(c.join(req));
    }
    // Fifty rollouts of the wrong T × B within a second: five warnings, not fifty.
    for _ in 0..50 {
        let mut r = g(&run_id, status(&mut c).policy_version);
        r.unroll_length = 31;
        assert_eq!(send(&rt, &mut c, r).unwrap_err().code(), Code::InvalidArgument);
    }
    std::thread::sleep(Duration::from_millis(500));
    let log = std::fs::read(&log_path).unwrap();
    assert!(log_len() - before_log < 20_000, "{} bytes of log", log_len() - before_log);
    assert!(!log.contains(&0x1b), "an escape byte reached the log");
    let log = String::from_utf8_lossy(&log);
    assert!(!log.lines().any(|l| l.starts_with("FORGED")), "a forged line:\n{log}");
    let warned = log.lines().filter(|l| l.contains("T × B is 31 × 16")).count();
    assert!((1..=5).contains(&warned), "{warned} warnings for 50 rejections:\n{log}");

    // Each rejection was counted by reason, and training went on.
    let before = status(&mut c).env_steps;
    wait_for(Duration::from_secs(30), "training to continue", || status(&mut c).env_steps > before + 10_000);
    let s = status(&mut c);
    let count = |reason: &str| s.rejected.iter().find(|r| r.reason == reason).map_or(0, |r| r.count);
    // Calls refused for the token are counted apart: they are not rollouts.
    assert!(s.unauthenticated_calls >= 3, "{}", s.unauthenticated_calls);
    assert_eq!(count("unauthenticated"), 0, "{:?}", s.rejected);
    assert!(count("malformed") >= 52, "{:?}", s.rejected);
    assert!(count("unknown_session") >= 1 && count("wrong_session") >= 1, "{:?}", s.rejected);
    assert_eq!(count("duplicate"), 1, "{:?}", s.rejected);
    // The jump of 9, and the oversized rollout (refused by the codec, so never seen).
    assert_eq!(s.sequence_gaps, 9 + 1);
    assert_eq!(count("forged_episodes"), 2, "{:?}", s.rejected);
    for reason in [
        "non_finite",
        "malformed",
        "action_out_of_range",
        "wrong_run_id",
        "future_version",
        "stale",
        "oversized",
    ] {
        assert!(count(reason) >= 1, "{reason} not counted: {:?}", s.rejected);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The learner's resident memory (kB) and open file descriptors.
fn rss_kb(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = s.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// The learner's peak resident memory so far (kB).
fn hwm_kb(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = s.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).unwrap().count()
}

/// Seconds of CPU the process has used (user + system).
fn cpu_seconds(pid: u32) -> f64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
    // Fields 14 and 15 of stat(5), counted after the command name: utime, stime in ticks.
    let ticks: u64 = f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap();
    ticks as f64 / 100.0
}

/// `streams` rollout streams on one raw HTTP/2 connection, each sending a gRPC header that
/// declares `declared` bytes and then `sent` bytes of it, and nothing more.
async fn partial_messages(
    addr: &str,
    streams: usize,
    declared: u32,
    sent: usize,
) -> Vec<(h2::client::ResponseFuture, h2::SendStream<bytes::Bytes>)> {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (client, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(async move {
        let _ = conn.await;
    });
    let mut client = client.ready().await.unwrap();
    let mut out = Vec::new();
    for _ in 0..streams {
        let req = http::Request::builder()
            .method("POST")
            .uri(format!("http://{addr}/herd.v1.Learner/StreamRollouts"))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .body(())
            .unwrap();
        client = client.ready().await.unwrap();
        let (resp, mut tx) = client.send_request(req, false).unwrap();
        let mut payload = vec![0u8];
        payload.extend_from_slice(&declared.to_be_bytes());
        payload.resize(5 + sent, 7);
        tx.send_data(bytes::Bytes::from(payload), false).unwrap();
        out.push((resp, tx));
    }
    out
}

/// A learner without a token, with `server` (TOML lines) added to its `[server]` table; its
/// process, URL, pid and `host:port`.
fn hostile_learner(dir: &std::path::Path, server: &str) -> (Proc, String, u32, String) {
    let cfg = config(dir, &format!("total_env_steps = 1000000000\n[server]\n{server}"));
    let (learner, url) = start_learner(&cfg, &dir.join("run"), "127.0.0.1:0", &[], &[]);
    let pid = learner.0.id();
    let addr = url.strip_prefix("http://").unwrap().to_string();
    (learner, url, pid, addr)
}

/// Without a token: sockets that never send a byte, more connections than allowed, streams
/// that never send a rollout, and incomplete messages on many streams. Each is bounded by a
/// `[server]` limit, counted, measured (open descriptors, RSS) before, during and after, and a
/// real actor trains afterwards.
#[test]
fn hostile_connections_and_streams_are_bounded() {
    let dir = temp_dir("hostile");
    let (_learner, url, pid, addr) = hostile_learner(
        &dir,
        "handshake_timeout_seconds = 1.0\nmax_connections = 24\nmax_rollout_streams = 20\n\
         first_rollout_timeout_seconds = 2.0\nidle_stream_timeout_seconds = 3.0\nmax_inflight_bytes = 16777216\n",
    );
    let rt = rt();
    let mut c = client_with(&rt, &url, None);
    let status =
        |c: &mut herd_wire::Client| rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner();
    let fds_before = open_fds(pid);

    // 1. Forty sockets that never send a byte: 23 fill the cap (the client holds one), the rest
    //    are closed at once; after the handshake timeout every one is closed.
    let silent: Vec<std::net::TcpStream> =
        (0..40).map(|_| std::net::TcpStream::connect(&addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(400));
    let during = open_fds(pid);
    assert!(during <= fds_before + 24, "{fds_before} → {during} descriptors");
    let s = status(&mut c);
    assert!(s.connections_refused >= 16 && s.open_connections <= 24, "{s:?}");
    std::thread::sleep(Duration::from_millis(1500));
    use std::io::Read;
    for mut sock in silent {
        sock.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut b = [0u8; 64];
        // The server may have sent its SETTINGS before the preface timed out; then EOF.
        let closed = loop {
            match sock.read(&mut b) {
                Ok(0) | Err(_) => break true,
                Ok(_) => continue,
            }
        };
        assert!(closed);
    }
    let s = status(&mut c);
    assert!(s.handshake_timeouts >= 20, "{s:?}");
    assert!(open_fds(pid) <= fds_before + 2, "{fds_before} → {} descriptors after", open_fds(pid));

    // 2. Twenty-five rollout streams that never send: 20 are open (the cap), 5 refused with
    //    RESOURCE_EXHAUSTED; after the first-rollout timeout all are closed with
    //    DEADLINE_EXCEEDED and no longer count as connected.
    let mut clients: Vec<herd_wire::Client> = (0..5).map(|_| client_with(&rt, &url, None)).collect();
    let mut open = Vec::new();
    let mut refused = 0;
    for i in 0..25 {
        match rt.block_on(clients[i % 5].stream_rollouts(tokio_stream::pending::<pb::Rollout>())) {
            Ok(acks) => open.push(acks.into_inner()),
            Err(e) => {
                assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
                refused += 1;
            }
        }
    }
    assert_eq!((open.len(), refused), (20, 5));
    assert_eq!(status(&mut c).connected_actors, 20);
    for mut acks in open {
        let e = rt.block_on(acks.message()).unwrap_err();
        assert_eq!(e.code(), Code::DeadlineExceeded, "{e}");
    }
    assert_eq!(status(&mut c).connected_actors, 0);
    drop(clients);

    // 3. Sixteen streams, each declaring a 16 MiB rollout and sending 15 MiB of it (240 MiB in
    //    all): the in-flight budget (16 MiB) holds, the streams past it fail with
    //    RESOURCE_EXHAUSTED, and the learner's peak RSS grows by well under what was sent
    //    (measured here: 78 MB; without the budget every byte sent stays resident).
    let rss_before = rss_kb(pid);
    let peak_before = hwm_kb(pid);
    let held = rt.block_on(async {
        let mut all = Vec::new();
        for _ in 0..4 {
            all.extend(partial_messages(&addr, 4, (16 << 20) - 1, 15 << 20).await);
        }
        tokio::time::sleep(Duration::from_millis(1000)).await;
        all
    });
    let s = status(&mut c);
    let rss_during = rss_kb(pid);
    let peak_during = hwm_kb(pid);
    assert!(s.inflight_bytes <= 16 << 20, "{}", s.inflight_bytes);
    let count = |s: &pb::StatusResponse, reason: &str| {
        s.rejected.iter().find(|r| r.reason == reason).map_or(0, |r| r.count)
    };
    assert!(count(&s, "inflight_budget") >= 14, "{:?}", s.rejected);
    assert!(
        peak_during < peak_before.max(rss_before) + 128 * 1024,
        "peak RSS {peak_before} kB → {peak_during} kB for 240 MiB of incomplete messages"
    );
    let answers = rt.block_on(async {
        let mut codes = Vec::new();
        for (resp, _tx) in held {
            let mut body = resp.await.unwrap().into_body();
            while body.data().await.is_some() {}
            let trailers = body.trailers().await.ok().flatten();
            codes.push(trailers.and_then(|t| t.get("grpc-status").map(|v| v.to_str().unwrap().to_string())));
        }
        codes
    });
    // RESOURCE_EXHAUSTED is 8; those still in the budget end at the first-rollout timeout (4).
    assert!(answers.iter().filter(|c| c.as_deref() == Some("8")).count() >= 14, "{answers:?}");
    rt.block_on(async { tokio::time::sleep(Duration::from_millis(300)).await });
    let s = status(&mut c);
    assert_eq!(s.inflight_bytes, 0, "everything held is given back");
    let rss_after = rss_kb(pid);
    eprintln!(
        "descriptors {fds_before} (before) {during} (40 silent sockets); \
         RSS {rss_before} kB (before) {rss_during} kB, peak {peak_during} kB (240 MiB incomplete) {rss_after} kB (after)"
    );

    // 4. A real actor joins and trains.
    let before = s.env_steps;
    let _actor = start_actor(&url, &[]);
    wait_for(Duration::from_secs(60), "a real actor to train after the attack", || {
        status(&mut c).env_steps > before + 10_000
    });
    let _ = std::fs::remove_dir_all(&dir);
}

/// A learner whose open-file limit is `nofile`.
fn start_learner_with_nofile(cfg: &std::path::Path, run: &std::path::Path, nofile: u64) -> (Proc, String) {
    use std::io::BufRead;
    use std::os::unix::process::CommandExt;
    let mut cmd = std::process::Command::new(learner_bin());
    cmd.arg("--config").arg(cfg).arg("--listen").arg("127.0.0.1:0").arg("--run-dir").arg(run);
    // SAFETY: setrlimit(2) only, between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            let l = libc::rlimit { rlim_cur: nofile, rlim_max: nofile };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &l) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let log = std::fs::File::create(run.with_extension("learner.log")).unwrap();
    let mut child = cmd.stdout(std::process::Stdio::piped()).stderr(log).spawn().unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let addr = line
        .trim()
        .strip_prefix("herd-learner listening on ")
        .unwrap_or_else(|| panic!("{line:?}"))
        .to_string();
    (Proc(child), format!("http://{addr}"))
}

/// Out of file descriptors (open-file limit 64, a hundred silent sockets), the accept loop
/// backs off instead of spinning, the connected client is still answered, and once the silent
/// sockets go a new client gets in.
#[test]
fn out_of_descriptors_the_accept_loop_backs_off() {
    let dir = temp_dir("emfile");
    let cfg = config(
        &dir,
        "total_env_steps = 100000000\n[server]\nmax_connections = 1000\nhandshake_timeout_seconds = 2.0\n",
    );
    let run = dir.join("run");
    let (learner, url) = start_learner_with_nofile(&cfg, &run, 64);
    let pid = learner.0.id();
    let addr = url.strip_prefix("http://").unwrap().to_string();
    let rt = rt();
    let mut c = client_with(&rt, &url, None);
    let silent: Vec<std::net::TcpStream> =
        (0..100).map(|_| std::net::TcpStream::connect(&addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(500));
    assert!(open_fds(pid) >= 60, "the limit was reached: {} descriptors", open_fds(pid));
    let cpu0 = cpu_seconds(pid);
    std::thread::sleep(Duration::from_millis(1500));
    let used = cpu_seconds(pid) - cpu0;
    assert!(used < 0.5, "{used:.2} s of CPU in 1.5 s while out of descriptors: the accept loop spins");
    rt.block_on(c.status(pb::StatusRequest {})).expect("the connected client is still answered");
    drop(silent);
    std::thread::sleep(Duration::from_millis(2500));
    let mut fresh = client_with(&rt, &url, None);
    rt.block_on(fresh.status(pb::StatusRequest {})).expect("a new client gets in");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A small deterministic generator for synthetic rollouts (xorshift64*).
struct Fuzz(u64);

impl Fuzz {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * ((self.next() >> 40) as f32 / (1u64 << 24) as f32)
    }
}

/// Synthetic rollouts a client that never stepped an environment could send and have
/// accepted: observations within the space's bounds (the unbounded velocities within ±`vel`),
/// random actions, behaviour log-probabilities in [`logp.0`, `logp.1`), rewards in ±`rew`,
/// episode ends with probability `p_end` and claims that add up.
struct Synthetic {
    fuzz: Fuzz,
    vel: f32,
    logp: (f32, f32),
    rew: f32,
    p_end: f32,
    /// Every action 0 (a fuzzer's default value) instead of random ones.
    one_action: bool,
    /// Episode ends are time-limit truncations.
    truncate: bool,
    /// The reward says action 0 is good (+`rew`) and action 1 bad (−`rew`), and the
    /// behaviour policy is honestly uniform (logits 0, log-probabilities ln ½): a client
    /// teaching the policy one action.
    teach: bool,
    ret: Vec<f64>,
    len: Vec<u32>,
}

impl Synthetic {
    fn rollout(
        &mut self,
        actor_id: u64,
        session: &str,
        run_id: &str,
        sequence: u64,
        version: u64,
    ) -> pb::Rollout {
        let (t, b, o) = (32usize, 16usize, 4usize);
        let f = &mut self.fuzz;
        let mut obs = Vec::with_capacity((t + 1) * b * o);
        for _ in 0..(t + 1) * b {
            obs.extend([
                f.uniform(-4.8, 4.8),
                f.uniform(-self.vel, self.vel),
                f.uniform(-0.418, 0.418),
                f.uniform(-self.vel, self.vel),
            ]);
        }
        let actions: Vec<i64> =
            (0..t * b).map(|_| if self.one_action { 0 } else { (f.next() & 1) as i64 }).collect();
        let (logp, logits, rewards): (Vec<f32>, Vec<f32>, Vec<f32>) = if self.teach {
            let rewards = actions.iter().map(|&a| if a == 0 { self.rew } else { -self.rew }).collect();
            (vec![-std::f32::consts::LN_2; t * b], vec![0.0; t * b * 2], rewards)
        } else {
            (
                (0..t * b).map(|_| f.uniform(self.logp.0, self.logp.1)).collect(),
                (0..t * b * 2).map(|_| f.uniform(-3.0, 3.0)).collect(),
                (0..t * b).map(|_| f.uniform(-self.rew, self.rew)).collect(),
            )
        };
        let ends: Vec<bool> = (0..t * b).map(|_| f.uniform(0.0, 1.0) < self.p_end).collect();
        // Time-limit truncations (with final observations) instead of terminations.
        let (terminated, truncated) = if self.truncate {
            (vec![false; t * b], ends.clone())
        } else {
            (ends.clone(), vec![false; t * b])
        };
        let mut final_obs = Vec::new();
        for _ in truncated.iter().filter(|&&x| x) {
            final_obs.extend([
                f.uniform(-4.8, 4.8),
                f.uniform(-self.vel, self.vel),
                f.uniform(-0.418, 0.418),
                f.uniform(-self.vel, self.vel),
            ]);
        }
        let mut episodes = Vec::new();
        for k in 0..t * b {
            let i = k % b;
            self.ret[i] += rewards[k] as f64;
            self.len[i] += 1;
            if ends[k] {
                episodes.push(pb::Episode { episode_return: self.ret[i], length: self.len[i] });
                self.ret[i] = 0.0;
                self.len[i] = 0;
            }
        }
        let r = Rollout {
            actor_id,
            sequence,
            policy_version: version,
            t,
            b,
            obs: obs.into(),
            actions: RolloutActions::Discrete(actions),
            behaviour_log_probs: logp,
            behaviour_logits: logits,
            rewards,
            terminated,
            truncated,
            truncated_final_obs: final_obs.into(),
            episodes: vec![],
            actor_state: vec![],
            initial_core_state: vec![],
        };
        pb::Rollout { session: session.into(), episodes, ..to_wire(&r, run_id, o) }
    }
}

/// The last `metrics.csv` row's value of `column`.
/// Lines of the run's `metrics.csv` (its header included).
fn metric_lines(run: &std::path::Path) -> usize {
    std::fs::read_to_string(run.join("metrics.csv")).map_or(0, |csv| csv.lines().count())
}

fn last_metric(run: &std::path::Path, column: &str) -> f64 {
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = header.iter().position(|h| *h == column).unwrap();
    lines.last().unwrap().split(',').nth(i).unwrap().parse().unwrap()
}

/// Finding 7 of the hostile-client audit (a real actor that never recovered after a fuzzing
/// phase): 1 000 synthetic rollouts that the learner accepts, in five kinds — moderate;
/// velocities of ±1e30; behaviour log-probabilities of ±1e30; rewards of ±1e30 with every
/// action 0; time-limit truncations with extreme final observations — then 1 200 that teach the
/// policy one action (reward +1 for action 0, −1 for action 1, an honest uniform behaviour
/// policy), which collapse its entropy (measured from `metrics.csv`, on a line written after
/// the last of them: below 0.05 nats, from ln 2 ≈ 0.69); then a real actor, which must still bring CartPole to solved (mean of 20
/// episodes ≥ 475) within 60 s.
#[test]
fn after_synthetic_rollouts_a_real_actor_still_solves() {
    let dir = temp_dir("poison");
    let cfg = config(&dir, "total_env_steps = 1000000000\n");
    let run = dir.join("run");
    let (_learner, url) = start_learner(&cfg, &run, "127.0.0.1:0", &[], &[]);
    let rt = rt();
    let mut c = client_with(&rt, &url, None);
    let info = herd_core::env::EnvInfo::builtin("CartPole-v1").unwrap();
    let join =
        rt.block_on(c.join(pb::JoinRequest::new("fuzz".into(), "f".into(), &info))).unwrap().into_inner();
    let kinds = [
        (10.0, (-5.0, 0.0), 1.0, 0.05, false, false, false, 200),
        (1e30, (-5.0, 0.0), 1.0, 0.05, false, false, false, 200),
        (10.0, (-1e30, 1e30), 1.0, 0.05, false, false, false, 200),
        (10.0, (-0.7, -0.69), 1e30, 0.05, true, false, false, 200),
        (1e30, (-5.0, 0.0), 1e30, 0.3, false, true, false, 200),
        (1.0, (0.0, 0.0), 1.0, 0.02, false, false, true, 1200),
    ];
    let mut accepted = 0;
    let mut seq = 0;
    // One generator: its episode bookkeeping carries across the kinds, as the learner's does.
    let mut syn = Synthetic {
        fuzz: Fuzz(0x9E37_79B9_7F4A_7C15),
        vel: 0.0,
        logp: (0.0, 0.0),
        rew: 0.0,
        p_end: 0.0,
        one_action: false,
        truncate: false,
        teach: false,
        ret: vec![0.0; 16],
        len: vec![0; 16],
    };
    for &(vel, logp, rew, p_end, one_action, truncate, teach, count) in &kinds {
        (syn.vel, syn.logp, syn.rew, syn.p_end, syn.one_action, syn.truncate, syn.teach) =
            (vel, logp, rew, p_end, one_action, truncate, teach);
        for _ in 0..count {
            let version = rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner().policy_version;
            let r = syn.rollout(join.actor_id, &join.session, &join.run_id, seq, version);
            seq += 1;
            accepted += send(&rt, &mut c, r).unwrap().accepted as u32;
        }
    }
    // The trainer writes `metrics.csv` once a second, on a rollout: after the loop its last
    // line may be a second older than the last teaching update. One more teaching rollout after
    // a second's pause makes the next line the state after every one of them.
    let lines_before = metric_lines(&run);
    std::thread::sleep(Duration::from_millis(1100));
    let version = rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner().policy_version;
    accepted += send(&rt, &mut c, syn.rollout(join.actor_id, &join.session, &join.run_id, seq, version))
        .unwrap()
        .accepted as u32;
    assert!(accepted >= 2150, "the synthetic rollouts were accepted: {accepted} of 2201");
    wait_for(Duration::from_secs(30), "a metrics line after the teaching rollouts", || {
        metric_lines(&run) > lines_before
    });
    let entropy = last_metric(&run, "entropy");
    eprintln!(
        "entropy after the synthetic rollouts: {entropy:.3e} nats (uniform: {:.3})",
        std::f64::consts::LN_2
    );
    assert!(entropy < 0.05, "the teaching rollouts collapsed the policy: entropy {entropy}");
    let _actor = start_actor(&url, &[]);
    let started = std::time::Instant::now();
    wait_for(
        Duration::from_secs(60),
        "the real actor to solve CartPole after the synthetic rollouts",
        || rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner().mean_return_last20 >= 475.0,
    );
    eprintln!("solved {:.1} s after the real actor started", started.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A bounded soak: for 60 s two real actors train while hostile clients, without a token,
/// open silent sockets, open rollout streams they never use, send incomplete 4 MiB messages,
/// malformed rollouts, rollouts of sessions they do not have, forged episodes and replays.
/// Training progresses in every 10 s window, and the learner's RSS and descriptors stay flat.
#[test]
fn sixty_seconds_of_hostile_clients_while_actors_train() {
    let dir = temp_dir("soak");
    let (_learner, url, pid, addr) = hostile_learner(
        &dir,
        "handshake_timeout_seconds = 1.0\nmax_connections = 64\nmax_rollout_streams = 24\n\
         first_rollout_timeout_seconds = 2.0\nidle_stream_timeout_seconds = 3.0\nmax_inflight_bytes = 33554432\n",
    );
    let rt = rt();
    let mut c = client_with(&rt, &url, None);
    let _a = start_actor(&url, &[]);
    let _b = start_actor(&url, &[]);
    let status =
        |c: &mut herd_wire::Client| rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner();
    wait_for(Duration::from_secs(60), "training to start", || status(&mut c).env_steps > 20_000);
    let info = herd_core::env::EnvInfo::builtin("CartPole-v1").unwrap();
    let join =
        rt.block_on(c.join(pb::JoinRequest::new("fuzz".into(), "f".into(), &info))).unwrap().into_inner();
    let mut syn = Synthetic {
        fuzz: Fuzz(7),
        vel: 3.0,
        logp: (-2.0, 0.0),
        rew: 1.0,
        p_end: 0.0,
        one_action: false,
        truncate: false,
        teach: false,
        ret: vec![0.0; 16],
        len: vec![0; 16],
    };
    let mut seq = 0u64;
    let start = std::time::Instant::now();
    let (mut samples, mut steps) = (Vec::new(), Vec::new());
    let mut held_streams = std::collections::VecDeque::new();
    let mut silent = std::collections::VecDeque::new();
    let mut second = 0u64;
    while start.elapsed() < Duration::from_secs(60) {
        second += 1;
        // Sockets that say nothing, held for about 2.5 s (the handshake deadline closes them).
        silent
            .push_back((0..20).filter_map(|_| std::net::TcpStream::connect(&addr).ok()).collect::<Vec<_>>());
        if silent.len() > 4 {
            silent.pop_front();
        }
        // Rollout streams opened and never used, on a connection of their own, held for about
        // 2.5 s (the first-rollout deadline closes them).
        let mut hc = client_with(&rt, &url, None);
        let mut streams = Vec::new();
        for _ in 0..5 {
            if let Ok(s) = rt.block_on(hc.stream_rollouts(tokio_stream::pending::<pb::Rollout>())) {
                streams.push(s.into_inner());
            }
        }
        held_streams.push_back((hc, streams));
        if held_streams.len() > 4 {
            held_streams.pop_front();
        }
        // Incomplete 4 MiB messages (the in-flight budget and the deadlines bound them).
        let partial = rt.block_on(async {
            let p = partial_messages(&addr, 3, (8 << 20) - 1, 4 << 20).await;
            tokio::time::sleep(Duration::from_millis(100)).await;
            p
        });
        drop(partial);
        // Malformed, sessionless, forged and replayed rollouts.
        let version = status(&mut c).policy_version;
        let mut nan = syn.rollout(join.actor_id, &join.session, &join.run_id, seq, version);
        seq += 1;
        nan.rewards.as_mut().unwrap().data[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        let _ = send(&rt, &mut c, nan);
        let _ = send(&rt, &mut c, syn.rollout(join.actor_id, "", &join.run_id, seq, version));
        let forged = pb::Rollout {
            episodes: vec![pb::Episode { episode_return: 1e308, length: 10 }; 20],
            ..syn.rollout(join.actor_id, &join.session, &join.run_id, seq + 1, version)
        };
        seq += 2;
        let _ = send(&rt, &mut c, forged);
        let once = syn.rollout(join.actor_id, &join.session, &join.run_id, seq, version);
        seq += 1;
        let _ = send(&rt, &mut c, once.clone());
        let _ = send(&rt, &mut c, once);
        if second % 5 == 0 {
            samples.push((start.elapsed().as_secs_f64(), rss_kb(pid), open_fds(pid)));
            steps.push(status(&mut c).env_steps);
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    drop((silent, held_streams));
    let s = status(&mut c);
    eprintln!(
        "soak: (seconds, RSS kB, descriptors) {samples:?}; env steps {steps:?}; rejected {:?}",
        s.rejected
    );
    // Training progressed in every 10 s window.
    for w in steps.windows(3) {
        assert!(w[2] > w[0] + 10_000, "no training progress in a 10 s window: {steps:?}");
    }
    // RSS and descriptors flat: the second half never exceeds the first half's peak by more
    // than 32 MiB (allocator noise), descriptors stay under the connection cap.
    let half = samples.len() / 2;
    let first_peak = samples[..half].iter().map(|s| s.1).max().unwrap();
    let second_peak = samples[half..].iter().map(|s| s.1).max().unwrap();
    assert!(second_peak <= first_peak + 32 * 1024, "RSS grew: {samples:?}");
    assert!(samples.iter().all(|s| s.2 <= 64 + 32), "descriptors: {samples:?}");
    assert!(s.mean_return_last20 < 1e6, "the forged episodes moved the figures: {}", s.mean_return_last20);
    let count = |reason: &str| s.rejected.iter().find(|r| r.reason == reason).map_or(0, |r| r.count);
    for reason in ["non_finite", "wrong_session", "forged_episodes", "duplicate", "first_rollout_timeout"] {
        assert!(count(reason) >= 20, "{reason}: {:?}", s.rejected);
    }
    assert!(s.handshake_timeouts >= 100, "{s:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
