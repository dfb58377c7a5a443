//! Bad input is rejected with a precise gRPC status and counted, and training goes on: NaN,
//! wrong shape, wrong run id, a version from the future, stale, oversized, missing token.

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

/// A well-formed rollout of this run's shape (T = 32, B = 16, CartPole).
fn good(run_id: &str, version: u64) -> pb::Rollout {
    let (t, b, o) = (32, 16, 4);
    let r = Rollout {
        actor_id: 999,
        sequence: 0,
        policy_version: version,
        t,
        b,
        obs: vec![0.01; (t + 1) * b * o],
        actions: RolloutActions::Discrete(vec![1; t * b]),
        behaviour_log_probs: vec![-0.69; t * b],
        behaviour_logits: vec![0.0; t * b * 2],
        rewards: vec![1.0; t * b],
        terminated: vec![false; t * b],
        truncated: vec![false; t * b],
        truncated_final_obs: vec![],
        episodes: vec![],
        actor_state: vec![],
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

    // A real actor trains meanwhile (with the token).
    let _actor = start_actor(&url, &[("HERD_TOKEN", TOKEN)]);
    let status =
        |c: &mut herd_wire::Client| rt.block_on(c.status(pb::StatusRequest {})).unwrap().into_inner();
    wait_for(Duration::from_secs(60), "training to start", || status(&mut c).env_steps > 5_000);

    // NaN.
    let mut r = good(&run_id, 1);
    r.observations = Some(pb::Tensor::from_f32(&[33, 16, 4], &{
        let mut v = vec![0.0f32; 33 * 16 * 4];
        v[7] = f32::NAN;
        v
    }));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert!(e.message().contains("non_finite") && e.message().contains("observations"), "{}", e.message());

    // Wrong shape.
    let mut r = good(&run_id, 1);
    r.rewards = Some(pb::Tensor::from_f32(&[32, 15], &vec![1.0; 32 * 15]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("rewards") && e.message().contains("shape"), "{}", e.message());

    // Action out of range.
    let mut r = good(&run_id, 1);
    r.actions = Some(pb::Tensor::from_i64(&[32, 16], &vec![2; 32 * 16]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("action_out_of_range"), "{}", e.message());

    // Logits of the wrong width.
    let mut r = good(&run_id, 1);
    r.behaviour_logits = Some(pb::Tensor::from_f32(&[32, 16, 3], &vec![0.0; 32 * 16 * 3]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("behaviour_logits"), "{}", e.message());

    // Wrong run id.
    let e = send(&rt, &mut c, good("some-other-run", 1)).unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);

    // A version the learner never published.
    let e = send(&rt, &mut c, good(&run_id, 1_000_000)).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);

    // Stale: more than max_policy_lag (16) versions behind is dropped, the stream stays usable.
    wait_for(Duration::from_secs(60), "the weights to move past version 20", || {
        status(&mut c).policy_version > 20
    });
    let ack = send(&rt, &mut c, good(&run_id, 1)).unwrap();
    assert!(!ack.accepted && ack.reason == "stale", "{ack:?}");

    // Oversized (limit 256 KiB): OUT_OF_RANGE.
    let mut r = good(&run_id, 1);
    r.observations = Some(pb::Tensor::from_f32(&[33, 16, 4], &vec![0.0; 200_000]));
    let e = send(&rt, &mut c, r).unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "{e}");

    // Each rejection was counted by reason, and training went on.
    let before = status(&mut c).env_steps;
    wait_for(Duration::from_secs(30), "training to continue", || status(&mut c).env_steps > before + 10_000);
    let s = status(&mut c);
    let count = |reason: &str| s.rejected.iter().find(|r| r.reason == reason).map_or(0, |r| r.count);
    assert!(count("unauthenticated") >= 2, "{:?}", s.rejected);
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
