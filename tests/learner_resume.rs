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

    // TensorBoard: each session's event file opens with a SessionLog.START at the step it
    // started from — the resumed one at the checkpoint's — so TensorBoard purges the points the
    // killed session logged past its last checkpoint. Read as TensorBoard reads a run, every
    // series then moves forward only, one point per episode.
    use herd_learner::telemetry::tensorboard::{read_run_scalars, read_session_starts};
    let tb = run.join("tensorboard");
    wait_for(Duration::from_secs(30), "the resumed session's first reporting window", || {
        read_run_scalars(&tb).unwrap().iter().any(|(t, s, _)| t == "charts/sps" && *s > saved_steps as i64)
    });
    let mut files: Vec<_> = std::fs::read_dir(&tb).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    assert_eq!(files.len(), 2, "{files:?}");
    assert_eq!(read_session_starts(&files[0]).unwrap(), [0]);
    assert_eq!(read_session_starts(&files[1]).unwrap(), [saved_steps as i64]);
    let scalars = read_run_scalars(&tb).unwrap();
    for tag in ["charts/episodic_return", "charts/episodic_length", "charts/mean_return_last20", "charts/sps"]
    {
        let steps: Vec<i64> = scalars.iter().filter(|(t, _, _)| t == tag).map(|(_, s, _)| *s).collect();
        assert!(!steps.is_empty(), "{tag}: no points");
        assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{tag} goes back: {steps:?}");
    }
    let count = |tag: &str| scalars.iter().filter(|(t, _, _)| t == tag).count();
    let (episodes, windows) = (count("charts/episodic_return"), count("charts/mean_return_last20"));
    assert!(
        episodes > 10 * windows.max(1),
        "{episodes} episode points in {windows} windows: one per episode"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
