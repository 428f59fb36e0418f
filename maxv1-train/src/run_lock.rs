//! One trainer per run folder. Two runs writing the same checkpoints, `latest` and
//! `metrics.jsonl` corrupt each other, so a trainer holds an exclusive lock on `OUT/.lock`
//! for its whole run, and a second one is refused with the holder's pid. The lock is the
//! operating system's (`flock` on Unix), so it is released when the holder exits in any way,
//! `kill -9` and power loss included: a stale lock file never blocks a resume.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use crate::error::{Result, TrainError};

/// The lock file inside a run folder.
pub const LOCK_FILE: &str = ".lock";

/// Held for as long as the run writes into its folder.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    path: PathBuf,
}

impl RunLock {
    /// Takes the lock of the run folder `dir` (created if missing), or says who holds it.
    pub fn acquire(dir: &Path) -> Result<RunLock> {
        std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        let path = dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| TrainError::io(&path, e))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let holder = file.read_to_string(&mut text).ok().and_then(|_| text.trim().parse().ok());
                return Err(TrainError::Busy { dir: dir.to_path_buf(), holder });
            }
            Err(TryLockError::Error(e)) => return Err(TrainError::io(&path, e)),
        }
        // The pid is for the message of a refused second trainer; the lock itself is the flock.
        file.set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| writeln!(file, "{}", std::process::id()))
            .map_err(|e| TrainError::io(&path, e))?;
        Ok(RunLock { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_pid_until_the_first_lets_go() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("run");
        let first = RunLock::acquire(&run).unwrap();
        let pid = std::process::id();
        assert_eq!(std::fs::read_to_string(first.path()).unwrap().trim(), pid.to_string());
        match RunLock::acquire(&run) {
            Err(e @ TrainError::Busy { holder: Some(h), .. }) => {
                assert_eq!(h, pid);
                let msg = e.to_string();
                assert!(msg.contains(&format!("pid {pid}")) && msg.contains("run"), "{msg}");
            }
            other => panic!("expected Busy, got {other:?}"),
        }
        drop(first);
        RunLock::acquire(&run).expect("free again once the first holder is gone");
    }

    #[test]
    fn a_stale_lock_file_does_not_block() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join(LOCK_FILE), "999999999\n").unwrap();
        let l = RunLock::acquire(d.path()).unwrap();
        assert_eq!(std::fs::read_to_string(l.path()).unwrap().trim(), std::process::id().to_string());
    }
}
