//! Checkpoints: everything a run needs to continue exactly — the algorithm's files
//! (parameters and normalisers, optimiser moments and step, target networks, replay buffer,
//! random generator), the run's counters, the actor state of a deterministic run, and the
//! resolved config. Every file is deterministic, so a checkpoint loaded and written again is
//! byte-identical.
//!
//! Each checkpoint is a directory `checkpoints/ckpt-<updates>` written as a whole into a
//! temporary directory (every file fsynced), then renamed into place and the parent fsynced:
//! a crash leaves either a complete checkpoint or none. The newest `keep` are kept.

use std::path::{Path, PathBuf};

use std::collections::BTreeMap;

use herd_core::policy::params::{read_file, write_atomic};

use super::state::RunState;
use crate::error::{LearnerError, Result, io_err};

const POLICY: &str = crate::algorithm::files::POLICY_FILE;
const STATE: &str = "state.json";
const CONFIG: &str = "config.toml";
/// The actor's state after the last rollout trained on (deterministic mode).
const ACTOR_STATE: &str = "actor_state.json";

/// What a checkpoint holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Contents {
    /// The algorithm's files by name.
    pub files: BTreeMap<String, Vec<u8>>,
    /// The run's counters.
    pub state: RunState,
    /// The deterministic actor's state (empty otherwise).
    pub actor_state: Vec<u8>,
}

/// `run_dir/checkpoints`.
pub fn checkpoints_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints")
}

/// Writes a checkpoint of the algorithm's `files`, `state` and `actor_state`; returns its
/// directory.
pub fn write(
    run_dir: &Path,
    files: &[(String, Vec<u8>)],
    state: &RunState,
    actor_state: &[u8],
    config_toml: &str,
    keep: usize,
) -> Result<PathBuf> {
    let root = checkpoints_dir(run_dir);
    std::fs::create_dir_all(&root).map_err(io_err(&root))?;
    let name = format!("ckpt-{:012}", state.updates);
    let tmp = root.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    std::fs::create_dir(&tmp).map_err(io_err(&tmp))?;
    for (name, bytes) in files {
        if name.contains('/') || [STATE, CONFIG, ACTOR_STATE].contains(&name.as_str()) {
            return Err(LearnerError::Checkpoint {
                path: tmp.display().to_string(),
                detail: format!("invalid file name {name:?}"),
            });
        }
        write_atomic(&tmp.join(name), bytes)?;
    }
    if !actor_state.is_empty() {
        write_atomic(&tmp.join(ACTOR_STATE), actor_state)?;
    }
    let json = serde_json::to_vec_pretty(state)
        .map_err(|e| LearnerError::Checkpoint { path: tmp.display().to_string(), detail: e.to_string() })?;
    write_atomic(&tmp.join(STATE), &json)?;
    write_atomic(&tmp.join(CONFIG), config_toml.as_bytes())?;
    let dest = root.join(&name);
    if dest.exists() {
        // Same update count written twice (a final checkpoint right after a periodic one).
        std::fs::remove_dir_all(&dest).map_err(io_err(&dest))?;
    }
    std::fs::rename(&tmp, &dest).map_err(io_err(&dest))?;
    if let Ok(d) = std::fs::File::open(&root) {
        let _ = d.sync_all();
    }
    prune(&root, keep)?;
    Ok(dest)
}

/// Complete checkpoints, oldest first.
pub fn list(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let root = checkpoints_dir(run_dir);
    if !root.exists() {
        return Ok(Vec::new());
    }
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .map_err(io_err(&root))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("ckpt-")))
        .collect();
    v.sort();
    Ok(v)
}

fn prune(root: &Path, keep: usize) -> Result<()> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(io_err(root))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("ckpt-")))
        .collect();
    v.sort();
    let excess = v.len().saturating_sub(keep.max(1));
    for old in &v[..excess] {
        std::fs::remove_dir_all(old).map_err(io_err(old))?;
    }
    Ok(())
}

/// Reads a checkpoint directory: every algorithm file, the counters and the actor state.
pub fn read(dir: &Path) -> Result<Contents> {
    let src = dir.display().to_string();
    let json = read_file(&dir.join(STATE))?;
    let state: RunState = serde_json::from_slice(&json)
        .map_err(|e| LearnerError::Checkpoint { path: format!("{src}/{STATE}"), detail: e.to_string() })?;
    let mut files = BTreeMap::new();
    let mut actor_state = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let path = entry.map_err(io_err(dir))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_string) else { continue };
        if name == STATE || name == CONFIG || name.starts_with('.') {
            continue;
        }
        let bytes = read_file(&path)?;
        if name == ACTOR_STATE {
            actor_state = bytes;
        } else {
            files.insert(name, bytes);
        }
    }
    Ok(Contents { files, state, actor_state })
}

/// The policy file of a checkpoint directory.
pub fn policy_path(dir: &Path) -> PathBuf {
    dir.join(POLICY)
}
