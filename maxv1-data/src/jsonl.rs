//! JSON Lines files: the index, prediction files. Written atomically (a temporary file, synced,
//! then renamed: [`crate::durable`]) so an interrupted run never leaves half a file where a good
//! one was.

use std::io::BufRead;
use std::path::Path;

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::{DataError, Result};

/// Writes one JSON object per line, atomically and durably ([`crate::durable`]).
pub fn write_atomic<T: Serialize>(path: &Path, records: &[T]) -> Result<()> {
    crate::durable::write_with(path, |w| {
        for r in records {
            serde_json::to_writer(&mut *w, r)?;
            w.write_all(b"\n")?;
        }
        Ok(())
    })
    .map_err(|e| DataError::io(path, e))
}

/// Reads every non-blank line as a `T`; a line that does not parse is a
/// [`DataError::MalformedJson`] with its 1-based line number.
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<Vec<(usize, T)>> {
    let f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|e| DataError::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        let rec = serde_json::from_str(&line).map_err(|e| DataError::MalformedJson {
            path: path.to_path_buf(),
            line: i + 1,
            column: e.column(),
            message: e.to_string(),
        })?;
        out.push((i + 1, rec));
    }
    Ok(out)
}
