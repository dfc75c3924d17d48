//! Atomic file writes: every file cknet produces appears whole or not at all.

use std::io::Write;
use std::path::{Path, PathBuf};

/// An io error with the path it happened on: every layer's `Io` variant wraps this one.
// The io error is part of the message, not a `source`, so that chained reports do not repeat it.
#[derive(Debug, thiserror::Error)]
#[error("{}: {error}", path.display())]
pub struct PathError {
    pub path: PathBuf,
    pub error: std::io::Error,
}

/// `map_err(at(path))`: names the path an io error happened on.
pub fn at<E: From<PathError>>(path: &Path) -> impl FnOnce(std::io::Error) -> E + '_ {
    move |error| {
        PathError {
            path: path.to_path_buf(),
            error,
        }
        .into()
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder, fsyncs it and renames it over
/// the target, so a crash or a full disk leaves the previous file (if any) intact.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temp_path(path);
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            // Persist the rename itself; not every filesystem supports syncing a directory.
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// `dir/.name.tmp.<pid>`: hidden, unique per process, on the same filesystem as the target.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    path.with_file_name(format!(".{name}.tmp.{}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_file_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        atomic_write(&p, b"first").unwrap();
        atomic_write(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn unwritable_folder_is_an_error() {
        let p = Path::new("/nonexistent-cknet-dir/x.bin");
        assert!(atomic_write(p, b"x").is_err());
    }
}
