//! Checkpoints: everything a run needs to continue exactly — parameters and normalisers,
//! optimiser state (moments, step), the run's counters, and the resolved config.
//!
//! Each checkpoint is a directory `checkpoints/ckpt-<updates>` written as a whole into a
//! temporary directory (every file fsynced), then renamed into place and the parent fsynced:
//! a crash leaves either a complete checkpoint or none. The newest `keep` are kept.

use std::path::{Path, PathBuf};

use herd_core::optim::Optimizer;
use herd_core::policy::params::{read_file, write_atomic};

use crate::error::{LearnerError, Result, io_err};
use crate::impala::ImpalaLearner;
use crate::state::RunState;

const POLICY: &str = "policy.safetensors";
const OPTIMIZER: &str = "optimizer.safetensors";
const STATE: &str = "state.json";
const CONFIG: &str = "config.toml";

/// `run_dir/checkpoints`.
pub fn checkpoints_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints")
}

/// Writes a checkpoint of `learner` and `state`; returns its directory.
pub fn write(
    run_dir: &Path,
    learner: &ImpalaLearner,
    state: &RunState,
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
    write_atomic(&tmp.join(POLICY), &learner.policy.to_bytes()?)?;
    write_atomic(&tmp.join(OPTIMIZER), &learner.optimizer.to_bytes()?)?;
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

/// Loads a checkpoint into `learner` (which must have the same architecture) and returns the
/// run's counters.
pub fn load(dir: &Path, learner: &mut ImpalaLearner) -> Result<RunState> {
    let src = dir.display().to_string();
    learner.policy.load_weights(&read_file(&dir.join(POLICY))?, &format!("{src}/{POLICY}"))?;
    learner.optimizer = Optimizer::from_bytes(
        &read_file(&dir.join(OPTIMIZER))?,
        learner.policy.params(),
        &format!("{src}/{OPTIMIZER}"),
    )?;
    let json = read_file(&dir.join(STATE))?;
    serde_json::from_slice(&json)
        .map_err(|e| LearnerError::Checkpoint { path: format!("{src}/{STATE}"), detail: e.to_string() })
}

/// The policy file of a checkpoint directory.
pub fn policy_path(dir: &Path) -> PathBuf {
    dir.join(POLICY)
}
