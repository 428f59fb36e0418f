//! TensorBoard event files, so `tensorboard --logdir runs/` shows a run's curves.
//!
//! The format is TensorFlow's (`tensorflow/core/util/event.proto`, `summary.proto`, and the
//! TFRecord framing of `tensorflow/core/lib/io/record_writer.cc`): each record is
//! `u64 length (LE) | u32 masked CRC-32C of the length | data | u32 masked CRC-32C of the data`,
//! and each record's data is one `Event` protobuf. Only what scalars need is written:
//! `Event { wall_time = 1 (double), step = 2 (int64), file_version = 3 | summary = 5 |
//! session_log = 7 }`, `Summary { repeated Value value = 1 }`,
//! `Value { tag = 1 (string), simple_value = 2 (float) }`. [`read_scalars`] reads them back.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::error::{Result, TrainError};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as TFRecord checksums its records.
fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { (c >> 1) ^ 0x82F6_3B78 } else { c >> 1 };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    !data.iter().fold(!0u32, |c, &b| TABLE[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8))
}

/// TFRecord's masking, so a CRC of data that holds CRCs stays well distributed.
fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xA282_EAD8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field.
fn bytes_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    varint(out, ((field << 3) | 2) as u64);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// `Event { wall_time, step, <what> }`, `what` already encoded as its field.
fn event(wall_time: f64, step: i64, what: &[u8]) -> Vec<u8> {
    let mut e = Vec::with_capacity(16 + what.len());
    varint(&mut e, (1 << 3) | 1);
    e.extend_from_slice(&wall_time.to_le_bytes());
    varint(&mut e, 2 << 3);
    varint(&mut e, step as u64);
    e.extend_from_slice(what);
    e
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// Appends scalar events to one event file of a run.
pub struct EventWriter {
    path: PathBuf,
    file: std::fs::File,
}

impl EventWriter {
    /// Starts a new event file in `dir` (created if missing). On a resumed run, `resumed_after`
    /// is the step it continues from: a `SessionLog START` at the next step tells TensorBoard
    /// to drop what an earlier file logged past the checkpoint (those steps are logged again).
    pub fn create(dir: &Path, resumed_after: Option<usize>) -> Result<EventWriter> {
        std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        // TensorBoard reads a folder's files in name order: seconds, then a per-process count
        // (two runs in one second, as in tests, still get distinct, ordered names).
        static FILES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = FILES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let secs = now() as u64;
        let path = dir.join(format!("events.out.tfevents.{secs:010}.maxv1.{}.{n:04}", std::process::id()));
        let file = std::fs::File::create_new(&path).map_err(|e| TrainError::io(&path, e))?;
        let mut w = EventWriter { path, file };
        let mut version = Vec::new();
        bytes_field(&mut version, 3, b"brain.Event:2");
        w.record(&event(now(), 0, &version))?;
        if let Some(step) = resumed_after {
            let mut session = Vec::new();
            bytes_field(&mut session, 7, &[1 << 3, 1]); // session_log: SessionLog { status: START }
            w.record(&event(now(), step as i64 + 1, &session))?;
        }
        Ok(w)
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes `(tag, value)` scalars at `step`, as one event, and flushes it.
    pub fn scalars(&mut self, step: usize, values: &[(&str, f64)]) -> Result<()> {
        let mut summary = Vec::new();
        for (tag, v) in values {
            let mut value = Vec::new();
            bytes_field(&mut value, 1, tag.as_bytes());
            varint(&mut value, (2 << 3) | 5);
            value.extend_from_slice(&(*v as f32).to_le_bytes());
            bytes_field(&mut summary, 1, &value);
        }
        let mut what = Vec::new();
        bytes_field(&mut what, 5, &summary);
        self.record(&event(now(), step as i64, &what))
    }

    fn record(&mut self, data: &[u8]) -> Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        let mut r = Vec::with_capacity(data.len() + 16);
        r.extend_from_slice(&len);
        r.extend_from_slice(&masked_crc(&len).to_le_bytes());
        r.extend_from_slice(data);
        r.extend_from_slice(&masked_crc(data).to_le_bytes());
        self.file.write_all(&r).and_then(|_| self.file.flush()).map_err(|e| TrainError::io(&self.path, e))
    }
}

/// One scalar of an event file.
#[derive(Debug, Clone, PartialEq)]
pub struct Scalar {
    /// Step.
    pub step: i64,
    /// Tag (`train/loss`, `val/l2_avg_3s` ...).
    pub tag: String,
    /// Value (stored as f32).
    pub value: f32,
}

/// Reads a varint at `*i`.
fn read_varint(b: &[u8], i: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *b.get(*i)?;
        *i += 1;
        v |= ((byte & 0x7F) as u64) << shift;
        if byte & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

/// The fields of one protobuf message: `(field, wire type, payload)`; varints and fixed values
/// as their bytes.
fn fields(b: &[u8]) -> Option<Vec<(u32, u8, &[u8])>> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let key = read_varint(b, &mut i)?;
        let (field, wire) = ((key >> 3) as u32, (key & 7) as u8);
        let start = i;
        let len = match wire {
            0 => {
                read_varint(b, &mut i)?;
                0
            }
            1 => 8,
            5 => 4,
            2 => read_varint(b, &mut i)? as usize,
            _ => return None,
        };
        let from = if wire == 0 { start } else { i };
        let end = if wire == 0 { i } else { i.checked_add(len)? };
        out.push((field, wire, b.get(from..end)?));
        i = end;
    }
    Some(out)
}

/// Every scalar of the event file `path`, checking each record's framing and CRCs.
pub fn read_scalars(path: &Path) -> Result<Vec<Scalar>> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
    let bad = |at: usize, what: &str| {
        TrainError::io(path, std::io::Error::new(std::io::ErrorKind::InvalidData, format!("byte {at}: {what}")))
    };
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let header = bytes.get(i..i + 12).ok_or_else(|| bad(i, "truncated record header"))?;
        let (len_bytes, len_crc) = header.split_at(8);
        if masked_crc(len_bytes).to_le_bytes() != len_crc {
            return Err(bad(i, "length checksum mismatch"));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let data = bytes.get(i + 12..(i + 12).saturating_add(len)).ok_or_else(|| bad(i, "truncated record"))?;
        let crc = bytes.get(i + 12 + len..i + 16 + len).ok_or_else(|| bad(i, "truncated record checksum"))?;
        if masked_crc(data).to_le_bytes() != crc {
            return Err(bad(i, "data checksum mismatch"));
        }
        let event = fields(data).ok_or_else(|| bad(i, "malformed event"))?;
        let mut step = 0i64;
        let mut i_step = 0;
        for &(f, _, p) in &event {
            if f == 2 {
                step = read_varint(p, &mut i_step).ok_or_else(|| bad(i, "malformed step"))? as i64;
            }
        }
        for &(_, _, summary) in event.iter().filter(|(f, w, _)| *f == 5 && *w == 2) {
            for (_, _, value) in fields(summary).ok_or_else(|| bad(i, "malformed summary"))? {
                let v = fields(value).ok_or_else(|| bad(i, "malformed value"))?;
                let tag = v.iter().find(|x| x.0 == 1).map(|x| String::from_utf8_lossy(x.2).into_owned());
                let val = v
                    .iter()
                    .find(|x| x.0 == 2 && x.1 == 5)
                    .map(|x| f32::from_le_bytes(x.2.try_into().expect("4 bytes")));
                if let (Some(tag), Some(value)) = (tag, val) {
                    out.push(Scalar { step, tag, value });
                }
            }
        }
        i += 16 + len;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_of_the_standard_check_string() {
        // The CRC-32C check value (RFC 3720, appendix B.4 test vectors start from it).
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
    }

    #[test]
    fn scalars_read_back_with_their_steps() {
        let d = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(d.path(), Some(10)).unwrap();
        w.scalars(11, &[("train/loss", 2.5), ("train/lr", 1e-5)]).unwrap();
        w.scalars(12, &[("train/loss", 1.25)]).unwrap();
        let s = read_scalars(w.path()).unwrap();
        assert_eq!(s.len(), 3);
        assert_eq!(s[0], Scalar { step: 11, tag: "train/loss".into(), value: 2.5 });
        assert_eq!((s[1].tag.as_str(), s[1].value), ("train/lr", 1e-5f32));
        assert_eq!((s[2].step, s[2].value), (12, 1.25));
        // The second record tells TensorBoard the run restarted at step 11: Event.session_log
        // (field 7, not the deprecated log_message 6) = SessionLog { status: START (1) }.
        let bytes = std::fs::read(w.path()).unwrap();
        let first = 16 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let len = u64::from_le_bytes(bytes[first..first + 8].try_into().unwrap()) as usize;
        let event = fields(&bytes[first + 12..first + 12 + len]).unwrap();
        assert_eq!(event[1], (2, 0, &[11u8][..]));
        assert_eq!(event[2], (7, 2, &[8u8, 1][..]));
        // A flipped bit is caught by the checksum.
        let mut bytes = std::fs::read(w.path()).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 1;
        std::fs::write(w.path(), bytes).unwrap();
        assert!(read_scalars(w.path()).unwrap_err().to_string().contains("checksum"));
    }
}
