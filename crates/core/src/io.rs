//! File helpers every layer uses: atomic writes (checkpoints, policies, summaries) and reads
//! that name the path in their error.

use std::io::Write;
use std::path::Path;

use crate::{HerdError, Result};

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, fsync, rename,
/// then fsync of the directory, so a crash leaves either the old file or the new one, and a
/// failed write (a full disk) leaves the old one and no temporary file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source| HerdError::Io { path: path.display().to_string(), source };
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        // A full disk: no temporary file is left behind.
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    if let Ok(d) = std::fs::File::open(dir) {
        // Persist the rename itself; not every file system supports syncing a directory.
        let _ = d.sync_all();
    }
    Ok(())
}

/// Reads a whole file, with its path in the error.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| HerdError::Io { path: path.display().to_string(), source })
}
