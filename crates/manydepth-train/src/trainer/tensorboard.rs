//! TensorBoard event files (`events.out.tfevents.*`), so `tensorboard --logdir` shows the loss
//! curves: TFRecord framing (length, masked CRC-32C, Event protobuf, masked CRC-32C) with scalar
//! summaries, encoded by hand (two message types do not warrant a protobuf toolchain).

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{IoContext, Result};

/// An open event file.
pub struct EventWriter {
    file: File,
    path: PathBuf,
}

fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field.
fn bytes_field(field: u32, data: &[u8], out: &mut Vec<u8>) {
    varint(((field << 3) | 2) as u64, out);
    varint(data.len() as u64, out);
    out.extend_from_slice(data);
}

/// Event { wall_time = 1 (double), step = 2 (int64), <body> }.
fn event(wall_time: f64, step: i64, body: &[u8]) -> Vec<u8> {
    let mut e = vec![(1 << 3) | 1];
    e.extend_from_slice(&wall_time.to_le_bytes());
    varint((2 << 3) as u64, &mut e);
    varint(step as u64, &mut e);
    e.extend_from_slice(body);
    e
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl EventWriter {
    /// Opens a new event file in `dir` and writes the file-version record.
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).at(dir)?;
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "manydepth".into());
        let path = dir.join(format!("events.out.tfevents.{}.{host}", now() as u64));
        let file = File::create(&path).at(&path)?;
        let mut w = Self { file, path };
        let mut body = vec![];
        bytes_field(3, b"brain.Event:2", &mut body);
        w.record(&event(now(), 0, &body))?;
        Ok(w)
    }

    fn record(&mut self, data: &[u8]) -> Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        let mut rec = Vec::with_capacity(data.len() + 16);
        rec.extend_from_slice(&len);
        rec.extend_from_slice(&masked_crc(&len).to_le_bytes());
        rec.extend_from_slice(data);
        rec.extend_from_slice(&masked_crc(data).to_le_bytes());
        self.file.write_all(&rec).at(&self.path)
    }

    /// Writes scalars `(tag, value)` at `step`.
    pub fn scalars(&mut self, step: usize, values: &[(String, f64)]) -> Result<()> {
        let mut summary = vec![];
        for (tag, v) in values {
            // Summary.Value { tag = 1, simple_value = 2 (float) }
            let mut value = vec![];
            bytes_field(1, tag.as_bytes(), &mut value);
            value.push((2 << 3) | 5);
            value.extend_from_slice(&(*v as f32).to_le_bytes());
            bytes_field(1, &value, &mut summary);
        }
        let mut body = vec![];
        bytes_field(5, &summary, &mut body);
        self.record(&event(now(), step as i64, &body))?;
        self.file.flush().at(&self.path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_value() {
        // The standard check value of CRC-32C.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn records_are_framed() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(3, &[("loss".into(), 0.5)]).unwrap();
        let path = std::fs::read_dir(dir.path())
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        let bytes = std::fs::read(path).unwrap();
        // Walk the records: each length must be followed by its CRC and data.
        let mut at = 0;
        let mut count = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            assert_eq!(
                u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()),
                masked_crc(&bytes[at..at + 8])
            );
            let data = &bytes[at + 12..at + 12 + len];
            assert_eq!(
                u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap()),
                masked_crc(data)
            );
            at += 16 + len;
            count += 1;
        }
        assert_eq!(count, 2);
    }
}
