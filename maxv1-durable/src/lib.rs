//! # maxv1-durable
//!
//! Writes that survive a crash or a power loss: the new content goes to a temporary file beside
//! the target, is flushed to the disk (`fsync`), renamed over the target, and the folder's entry
//! is flushed too. A reader sees the old file or the new one, never a mix, and once a function
//! here returns, the new one is on the disk.
//!
//! The errors are plain `std::io::Error`s carrying the path that failed in their message, so each
//! crate wraps them in its own error type. Every maxv1 crate that writes a file the user keeps
//! (indexes, tables, configurations, checkpoints, reports) writes it through here.
#![deny(missing_docs)]

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

fn with_path(path: &Path, e: std::io::Error) -> std::io::Error {
    std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

/// The temporary name used for `path` while it is written: `.NAME.tmp` in the same folder, so
/// the rename never crosses file systems.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}

/// Whether `rel` names something inside the folder it is relative to: not absolute, no `..`,
/// not empty. Paths written in data files (index records, shard names, `latest`) must be, so a
/// file cannot make the program read or write outside the root the user gave.
pub fn stays_inside(rel: &Path) -> bool {
    use std::path::Component;
    rel.components().next().is_some() && rel.components().all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
}

/// Flushes a folder's entries (new, renamed or removed files) to the disk. On systems where a
/// folder cannot be opened for this (Windows), it does nothing.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
        File::open(dir).and_then(|f| f.sync_all()).map_err(|e| with_path(dir, e))
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        Ok(())
    }
}

/// Flushes every file and folder below `dir` (and `dir` itself) to the disk.
pub fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| with_path(dir, e))? {
        let path = entry.map_err(|e| with_path(dir, e))?.path();
        let kind = std::fs::symlink_metadata(&path).map_err(|e| with_path(&path, e))?.file_type();
        if kind.is_dir() {
            sync_tree(&path)?;
        } else if kind.is_file() {
            File::open(&path).and_then(|f| f.sync_all()).map_err(|e| with_path(&path, e))?;
        }
    }
    sync_dir(dir)
}

/// Replaces `path` with what `write` produces, durably (see the module documentation). On an
/// error the target is untouched and the temporary file removed.
pub fn write_with(path: &Path, write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>) -> std::io::Result<()> {
    write_via(path, |tmp| {
        let mut w = BufWriter::new(File::create(tmp)?);
        write(&mut w)?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()
    })
}

/// Replaces `path` with the file `write` creates at the temporary path it is given (for
/// writers that open their own file, such as safetensors'), durably. On an error the target is
/// untouched and the temporary file removed.
pub fn write_via(path: &Path, write: impl FnOnce(&Path) -> std::io::Result<()>) -> std::io::Result<()> {
    let tmp = temp_path(path);
    let result = write(&tmp).and_then(|()| File::open(&tmp)?.sync_all());
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(with_path(&tmp, e));
    }
    std::fs::rename(&tmp, path).map_err(|e| with_path(path, e))?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

/// Replaces `path` with `bytes`, durably.
pub fn write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_with(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("state.json");
        std::fs::write(&p, "old").unwrap();
        write(&p, b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        let names: Vec<String> =
            std::fs::read_dir(d.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        assert_eq!(names, ["state.json"]);
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("metrics.jsonl");
        std::fs::write(&p, "line 1\n").unwrap();
        let e = write_with(&p, |w| {
            w.write_all(b"partial")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(e.to_string().contains(".metrics.jsonl.tmp") && e.to_string().contains("disk full"), "{e}");
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "line 1\n");
        assert!(!temp_path(&p).exists());
    }

    #[test]
    fn relative_paths_that_leave_their_root_are_seen() {
        for inside in ["samples/CAM_FRONT/a.jpg", "./x", "a/./b"] {
            assert!(stays_inside(Path::new(inside)), "{inside}");
        }
        for outside in ["/etc/hostname", "../x", "a/../../b", "a/..", ""] {
            assert!(!stays_inside(Path::new(outside)), "{outside}");
        }
    }

    #[test]
    fn errors_name_the_path() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("no-such-folder").join("x.json");
        let e = write(&p, b"{}").unwrap_err().to_string();
        assert!(e.contains("no-such-folder"), "{e}");
        let e = sync_tree(&d.path().join("absent")).unwrap_err().to_string();
        assert!(e.contains("absent"), "{e}");
    }
}
