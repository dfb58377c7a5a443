//! Checkpoints on disk: what is written is read back exactly, the newest `keep` are kept, and
//! a damaged checkpoint is an error that names the file.

#![allow(clippy::unwrap_used)]

use herd_learner::trainer::checkpoint;
use herd_learner::trainer::state::RunState;

fn temp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("herd-ckpt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn state(updates: u64) -> RunState {
    let mut s = RunState { run_id: "abc".into(), updates, env_steps: 512 * updates, ..Default::default() };
    s.record_episode(17.0, 475.0, 100, 0.5);
    s.reject("stale");
    s
}

#[test]
fn a_checkpoint_reads_back_as_written() {
    let run = temp("roundtrip");
    let files = vec![
        ("policy.safetensors".to_string(), vec![1, 2, 3]),
        ("ppo_state.json".to_string(), b"{}".to_vec()),
    ];
    let dir = checkpoint::write(&run, &files, &state(7), b"{\"actor\":1}", "algo = \"ppo\"\n", 3).unwrap();
    assert!(dir.ends_with("ckpt-000000000007"), "{}", dir.display());
    let c = checkpoint::read(&dir).unwrap();
    assert_eq!(c.state, state(7));
    assert_eq!(c.actor_state, b"{\"actor\":1}");
    assert_eq!(c.files.get("policy.safetensors").unwrap(), &vec![1, 2, 3]);
    assert_eq!(c.files.get("ppo_state.json").unwrap(), b"{}");
    assert_eq!(checkpoint::policy_path(&dir), dir.join("policy.safetensors"));
    assert_eq!(std::fs::read_to_string(dir.join("config.toml")).unwrap(), "algo = \"ppo\"\n");
    let _ = std::fs::remove_dir_all(&run);
}

#[test]
fn only_the_newest_keep_checkpoints_remain_in_order() {
    let run = temp("keep");
    let files = vec![("policy.safetensors".to_string(), vec![0])];
    for u in [1, 2, 10, 11, 100] {
        checkpoint::write(&run, &files, &state(u), b"", "", 2).unwrap();
    }
    let names: Vec<String> = checkpoint::list(&run)
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["ckpt-000000000011", "ckpt-000000000100"]);
    let _ = std::fs::remove_dir_all(&run);
}

#[test]
fn a_damaged_checkpoint_names_the_file() {
    let run = temp("damaged");
    let dir = checkpoint::write(&run, &[("policy.safetensors".to_string(), vec![0])], &state(3), b"", "", 2)
        .unwrap();
    std::fs::write(dir.join("state.json"), b"{ not json").unwrap();
    let e = checkpoint::read(&dir).unwrap_err().to_string();
    assert!(e.contains("state.json"), "{e}");
    std::fs::remove_file(dir.join("state.json")).unwrap();
    let e = checkpoint::read(&dir).unwrap_err().to_string();
    assert!(e.contains("state.json"), "{e}");
    let _ = std::fs::remove_dir_all(&run);
}
