//! Checkpoints: everything a run needs to continue exactly — the algorithm's files
//! (parameters and normalisers, optimiser moments and step, target networks, replay buffer,
//! random generator), the run's counters, the actor state of a deterministic run, and the
//! resolved config. Every file is deterministic, so a checkpoint loaded and written again is
//! byte-identical.
//!
//! Each checkpoint is a directory `checkpoints/ckpt-<updates>` written as a whole into a
//! temporary directory (every file fsynced), then renamed into place and the parent fsynced:
//! a crash leaves either a complete checkpoint or none. The newest `keep` are kept. A write
//! that fails (a full disk) removes its temporary directory and leaves the older checkpoints
//! as they were.
//!
//! `manifest.json` lists every other file with its length and CRC-32C, and [`read`] checks
//! them: a checkpoint truncated or damaged after it was written is refused with the file and
//! what is wrong, and `--resume` falls back to the newest one that is intact
//! ([`newest_intact`]). Checkpoints of herd versions before the manifest load unchecked.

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
/// Every other file's length and CRC-32C.
const MANIFEST: &str = "manifest.json";

/// One file's entry in the manifest.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct Entry {
    bytes: u64,
    crc32c: u32,
}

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
    let written = write_files(&tmp, files, state, actor_state, config_toml);
    if let Err(e) = written {
        // A full disk: leave nothing half-written behind, and the older checkpoints as they are.
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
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

/// Writes every file of a checkpoint into `tmp`, the manifest last.
fn write_files(
    tmp: &Path,
    files: &[(String, Vec<u8>)],
    state: &RunState,
    actor_state: &[u8],
    config_toml: &str,
) -> Result<()> {
    let mut manifest = BTreeMap::new();
    let mut put = |name: &str, bytes: &[u8]| -> Result<()> {
        write_atomic(&tmp.join(name), bytes)?;
        manifest.insert(name.to_string(), Entry { bytes: bytes.len() as u64, crc32c: crc32c::crc32c(bytes) });
        Ok(())
    };
    for (name, bytes) in files {
        if name.contains('/') || [STATE, CONFIG, ACTOR_STATE, MANIFEST].contains(&name.as_str()) {
            return Err(LearnerError::Checkpoint {
                path: tmp.display().to_string(),
                detail: format!("invalid file name {name:?}"),
            });
        }
        put(name, bytes)?;
    }
    if !actor_state.is_empty() {
        put(ACTOR_STATE, actor_state)?;
    }
    let json = serde_json::to_vec_pretty(state)
        .map_err(|e| LearnerError::Checkpoint { path: tmp.display().to_string(), detail: e.to_string() })?;
    put(STATE, &json)?;
    put(CONFIG, config_toml.as_bytes())?;
    let manifest = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| LearnerError::Checkpoint { path: tmp.display().to_string(), detail: e.to_string() })?;
    write_atomic(&tmp.join(MANIFEST), &manifest)?;
    Ok(())
}

/// Checks every file the manifest of `dir` lists (none: a checkpoint of an older herd).
fn verify(dir: &Path) -> Result<()> {
    let path = dir.join(MANIFEST);
    if !path.exists() {
        return Ok(());
    }
    let bad = |detail: String| LearnerError::Checkpoint { path: dir.display().to_string(), detail };
    let manifest: BTreeMap<String, Entry> =
        serde_json::from_slice(&read_file(&path)?).map_err(|e| bad(format!("{MANIFEST}: {e}")))?;
    for (name, want) in &manifest {
        let bytes = std::fs::read(dir.join(name)).map_err(|e| bad(format!("{name}: {e}")))?;
        if bytes.len() as u64 != want.bytes {
            return Err(bad(format!(
                "{name}: {} bytes, the manifest says {} (truncated?)",
                bytes.len(),
                want.bytes
            )));
        }
        if crc32c::crc32c(&bytes) != want.crc32c {
            return Err(bad(format!("{name}: its CRC-32C does not match the manifest's (damaged)")));
        }
    }
    Ok(())
}

/// The newest checkpoint of `run_dir` that reads back intact, with the checkpoints skipped on
/// the way (each with why); none when there is no checkpoint at all. An error when there are
/// checkpoints but none is intact, naming each and what is wrong with it.
pub fn newest_intact(run_dir: &Path) -> Result<Option<(PathBuf, Contents, Vec<(PathBuf, LearnerError)>)>> {
    let all = list(run_dir)?;
    let mut skipped = Vec::new();
    for dir in all.iter().rev() {
        match read(dir) {
            Ok(c) => return Ok(Some((dir.clone(), c, skipped))),
            Err(e) => skipped.push((dir.clone(), e)),
        }
    }
    if skipped.is_empty() {
        return Ok(None);
    }
    Err(LearnerError::Checkpoint {
        path: checkpoints_dir(run_dir).display().to_string(),
        detail: format!(
            "no intact checkpoint to resume from: {}",
            skipped.iter().map(|(_, e)| e.to_string()).collect::<Vec<_>>().join("; ")
        ),
    })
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

/// Reads a checkpoint directory, after checking it against its manifest: every algorithm
/// file, the counters and the actor state.
pub fn read(dir: &Path) -> Result<Contents> {
    verify(dir)?;
    let src = dir.display().to_string();
    let json = read_file(&dir.join(STATE))?;
    let state: RunState = serde_json::from_slice(&json)
        .map_err(|e| LearnerError::Checkpoint { path: format!("{src}/{STATE}"), detail: e.to_string() })?;
    let mut files = BTreeMap::new();
    let mut actor_state = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let path = entry.map_err(io_err(dir))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_string) else { continue };
        if name == STATE || name == CONFIG || name == MANIFEST || name.starts_with('.') {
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
