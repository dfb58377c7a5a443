//! The learner killed (`kill -9`) and restarted with `--resume` on the same address: the
//! actors reconnect by themselves, the run keeps its id, and the global step continues from
//! the checkpoint instead of restarting from zero.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::*;
use std::time::Duration;

#[test]
fn killed_learner_resumes_from_its_checkpoint() {
    let dir = temp_dir("resume");
    let cfg = config(&dir, "total_env_steps = 100000000\n[learner]\ncheckpoint_every_seconds = 0.2\n");
    let run = dir.join("run");
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let (mut learner, url) = start_learner(&cfg, &run, &listen, &[], &[]);
    let rt = rt();
    let mut c = client(&rt, &url);
    let _a = start_actor(&url, &[]);
    let _b = start_actor(&url, &[]);
    wait_for(Duration::from_secs(60), "training and a checkpoint", || {
        status(&rt, &mut c).env_steps > 30_000
            && herd_learner::trainer::checkpoint::list(&run).unwrap().len() >= 2
    });
    let run_id = status(&rt, &mut c).run_id;
    learner.0.kill().unwrap();
    learner.0.wait().unwrap();
    let newest = herd_learner::trainer::checkpoint::list(&run).unwrap().pop().unwrap();
    let saved: serde_json::Value =
        serde_json::from_slice(&std::fs::read(newest.join("state.json")).unwrap()).unwrap();
    let saved_steps = saved["env_steps"].as_u64().unwrap();
    let saved_updates = saved["updates"].as_u64().unwrap();
    assert!(saved_steps > 0);

    // Without --resume, a learner refuses to start a new run over these checkpoints.
    let out = std::process::Command::new(learner_bin())
        .arg("--config")
        .arg(&cfg)
        .args(["--listen", "127.0.0.1:0", "--run-dir"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--resume"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let (_learner2, url2) = start_learner(&cfg, &run, &listen, &["--resume"], &[]);
    assert_eq!(url, url2);
    let mut c = client(&rt, &url);
    let s = status(&rt, &mut c);
    assert_eq!(s.run_id, run_id, "a resumed run keeps its id");
    assert!(
        s.env_steps >= saved_steps && s.updates >= saved_updates,
        "resumed at {} steps, checkpoint had {saved_steps}",
        s.env_steps
    );
    wait_for(Duration::from_secs(60), "the actors to reconnect and training to continue", || {
        let s = status(&rt, &mut c);
        s.connected_actors == 2 && s.env_steps > saved_steps + 20_000
    });
    let _ = std::fs::remove_dir_all(&dir);
}
