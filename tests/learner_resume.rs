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

/// Trains until the run directory holds at least `n` checkpoints, then kills the learner.
fn train_until_checkpoints(cfg: &std::path::Path, run: &std::path::Path, n: usize) {
    let (mut learner, url) = start_learner(cfg, run, "127.0.0.1:0", &[], &[]);
    let rt = rt();
    let mut c = client(&rt, &url);
    let _a = start_actor(&url, &[]);
    wait_for(Duration::from_secs(60), "training and checkpoints", || {
        status(&rt, &mut c).env_steps > 20_000
            && herd_learner::trainer::checkpoint::list(run).unwrap().len() >= n
    });
    learner.0.kill().unwrap();
    learner.0.wait().unwrap();
}

fn env_steps_of(ckpt: &std::path::Path) -> u64 {
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.join("state.json")).unwrap()).unwrap();
    s["env_steps"].as_u64().unwrap()
}

/// The newest checkpoint truncated: `--resume` says so and resumes from the one before; every
/// checkpoint damaged: `--resume` refuses to start, naming each and what is wrong.
#[test]
fn resume_skips_a_damaged_checkpoint_and_refuses_when_none_is_intact() {
    let dir = temp_dir("resume-damaged");
    let cfg = config(
        &dir,
        "total_env_steps = 100000000\n[learner]\ncheckpoint_every_seconds = 0.2\nkeep_checkpoints = 3\n",
    );
    let run = dir.join("run");
    train_until_checkpoints(&cfg, &run, 3);
    let all = herd_learner::trainer::checkpoint::list(&run).unwrap();
    let (newest, previous) = (&all[all.len() - 1], &all[all.len() - 2]);
    let policy = herd_learner::trainer::checkpoint::policy_path(newest);
    let bytes = std::fs::read(&policy).unwrap();
    std::fs::write(&policy, &bytes[..bytes.len() / 2]).unwrap();

    let (learner, url) = start_learner(&cfg, &run, "127.0.0.1:0", &["--resume"], &[]);
    let rt = rt();
    let mut c = client(&rt, &url);
    assert_eq!(status(&rt, &mut c).env_steps, env_steps_of(previous), "resumed from the previous checkpoint");
    drop(learner);
    let log = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("run.learner-"))
        .map(|p| std::fs::read_to_string(p).unwrap())
        .collect::<String>();
    let name = newest.file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        log.lines().any(|l| l.contains("not intact") && l.contains(&name) && l.contains("truncated")),
        "{log}"
    );
    assert!(log.contains("resuming from the newest intact checkpoint"), "{log}");

    // Every checkpoint damaged (one byte of each state.json changed): nothing to resume from.
    for ckpt in herd_learner::trainer::checkpoint::list(&run).unwrap() {
        let p = ckpt.join("state.json");
        let mut b = std::fs::read(&p).unwrap();
        b[0] ^= 0x20;
        std::fs::write(&p, b).unwrap();
    }
    let out = std::process::Command::new(learner_bin())
        .arg("--config")
        .arg(&cfg)
        .args(["--listen", "127.0.0.1:0", "--resume", "--run-dir"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no intact checkpoint to resume from"), "{err}");
    for ckpt in herd_learner::trainer::checkpoint::list(&run).unwrap() {
        assert!(err.contains(&*ckpt.file_name().unwrap().to_string_lossy()), "{err}");
    }
    assert!(err.contains("state.json: its CRC-32C does not match"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A tmpfs mounted for the test, unmounted when dropped.
struct Tmpfs(std::path::PathBuf);

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// The disk fills while the learner trains (its run directory on a 6 MiB tmpfs): periodic
/// checkpoints fail, are logged and counted, leave no temporary files and the earlier
/// checkpoints intact, training goes on; once there is room again checkpoints resume.
#[test]
fn a_full_disk_fails_checkpoints_but_not_the_run() {
    let dir = temp_dir("disk-full");
    let mnt = dir.join("small");
    std::fs::create_dir_all(&mnt).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=6m", "tmpfs"])
        .arg(&mnt)
        .output();
    if !mounted.as_ref().is_ok_and(|o| o.status.success()) {
        eprintln!("SKIPPED: cannot mount a tmpfs here (root is needed): {mounted:?}");
        return;
    }
    let _mount = Tmpfs(mnt.clone());
    let cfg = config(
        &dir,
        "total_env_steps = 100000000\n[learner]\ncheckpoint_every_seconds = 0.2\nkeep_checkpoints = 2\n",
    );
    // The run directory is the tmpfs itself; the learner's log goes beside it (`small.learner-…`).
    let run = mnt.clone();
    let (_learner, url) = start_learner(&cfg, &run, "127.0.0.1:0", &[], &[]);
    let rt = rt();
    let mut c = client(&rt, &url);
    let _a = start_actor(&url, &[]);
    wait_for(Duration::from_secs(60), "training and a checkpoint", || {
        status(&rt, &mut c).env_steps > 10_000
            && !herd_learner::trainer::checkpoint::list(&run).unwrap().is_empty()
    });
    // Fill the disk.
    let filler = mnt.join("filler");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&filler).unwrap();
        let chunk = vec![0u8; 16 << 10];
        while f.write_all(&chunk).is_ok() {}
        let _ = f.sync_all();
    }
    wait_for(Duration::from_secs(30), "checkpoints to fail", || status(&rt, &mut c).checkpoint_failures >= 3);
    let s = status(&rt, &mut c);
    wait_for(Duration::from_secs(30), "training to go on", || {
        status(&rt, &mut c).env_steps > s.env_steps + 10_000
    });
    for ckpt in herd_learner::trainer::checkpoint::list(&run).unwrap() {
        herd_learner::trainer::checkpoint::read(&ckpt).unwrap_or_else(|e| panic!("{e}"));
    }
    let leftovers: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    let newest_before = herd_learner::trainer::checkpoint::list(&run).unwrap().pop().unwrap();
    // Room again: checkpoints resume.
    std::fs::remove_file(&filler).unwrap();
    wait_for(Duration::from_secs(30), "a new checkpoint", || {
        herd_learner::trainer::checkpoint::list(&run).unwrap().pop().unwrap() != newest_before
    });
    let log = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("small.learner-"))
        .map(|p| std::fs::read_to_string(p).unwrap_or_default())
        .collect::<String>();
    assert!(log.contains("checkpoint failed"), "{log}");
    let _ = std::fs::remove_dir_all(&dir);
}
