//! TensorBoard event files, written directly: TFRecord framing (length, masked
//! CRC-32C of the length, the `Event` protobuf, masked CRC-32C of the data) around
//! hand-encoded `Event { wall_time, step, summary { value { tag, simple_value } } }`
//! messages. The first record is the `brain.Event:2` file version, as TensorFlow
//! writes it. No TensorFlow or protobuf dependency is needed for scalars.

use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli), bitwise; event records are small and few.
pub fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in data {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0x82F6_3B78 & mask);
        }
    }
    !crc
}

fn masked(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(0xA282_EAD8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn field_bytes(field: u32, bytes: &[u8], out: &mut Vec<u8>) {
    varint(u64::from(field << 3 | 2), out);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

/// The `Event` of one scalar.
fn scalar_event(wall_time: f64, step: i64, tag: &str, value: f32) -> Vec<u8> {
    let mut val = Vec::new();
    field_bytes(1, tag.as_bytes(), &mut val); // Summary.Value.tag
    val.push(2 << 3 | 5); // Summary.Value.simple_value (fixed32)
    val.extend_from_slice(&value.to_le_bytes());
    let mut summary = Vec::new();
    field_bytes(1, &val, &mut summary); // Summary.value
    let mut event = Vec::new();
    event.push(1 << 3 | 1); // Event.wall_time (fixed64)
    event.extend_from_slice(&wall_time.to_le_bytes());
    varint(2 << 3, &mut event); // Event.step (varint)
    varint(step as u64, &mut event);
    field_bytes(5, &summary, &mut event); // Event.summary
    event
}

fn version_event(wall_time: f64) -> Vec<u8> {
    let mut event = Vec::new();
    event.push(1 << 3 | 1);
    event.extend_from_slice(&wall_time.to_le_bytes());
    field_bytes(3, b"brain.Event:2", &mut event); // Event.file_version
    event
}

/// Frames `data` as one TFRecord.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked(crc32c(&len)).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked(crc32c(data)).to_le_bytes());
    out
}

/// Reads back the records of an event file, checking both checksums of each.
pub fn read_records(bytes: &[u8]) -> Result<Vec<Vec<u8>>, String> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        let header = bytes.get(at..at + 12).ok_or("truncated record header")?;
        let len_bytes: [u8; 8] = header[..8].try_into().map_err(|_| "bad header")?;
        let len = u64::from_le_bytes(len_bytes) as usize;
        let crc = u32::from_le_bytes(header[8..12].try_into().map_err(|_| "bad header")?);
        if crc != masked(crc32c(&len_bytes)) {
            return Err(format!("length checksum mismatch at byte {at}"));
        }
        let data = bytes
            .get(at + 12..at + 12 + len)
            .ok_or("truncated record")?;
        let crc_bytes = bytes
            .get(at + 12 + len..at + 16 + len)
            .ok_or("truncated checksum")?;
        let crc = u32::from_le_bytes(crc_bytes.try_into().map_err(|_| "bad checksum")?);
        if crc != masked(crc32c(data)) {
            return Err(format!("data checksum mismatch at byte {at}"));
        }
        out.push(data.to_vec());
        at += 16 + len;
    }
    Ok(out)
}

/// An event file of scalars.
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// Creates `events.out.tfevents.<seconds>.delayrl` in `dir` (appending if it exists).
    pub fn create(dir: &Path) -> io::Result<Self> {
        let wall = now();
        let path = dir.join(format!("events.out.tfevents.{}.delayrl", wall as u64));
        let fresh = !path.exists();
        let file = OpenOptions::new().create(true).append(true).open(&path)?;
        let mut writer = Self {
            path,
            out: BufWriter::new(file),
        };
        if fresh {
            writer.out.write_all(&record(&version_event(wall)))?;
        }
        Ok(writer)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one scalar.
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> io::Result<()> {
        self.out.write_all(&record(&scalar_event(
            now(),
            step as i64,
            tag,
            value as f32,
        )))
    }

    /// Flushes to the file.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_known_values() {
        // RFC 3720 test vectors.
        assert_eq!(crc32c(b""), 0);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn records_round_trip_and_detect_corruption() {
        let a = record(b"hello");
        let b = record(&scalar_event(1.5, 42, "losses/critic", 0.25));
        let bytes = [a.clone(), b].concat();
        let back = read_records(&bytes).expect("valid records");
        assert_eq!(back.len(), 2);
        assert_eq!(back[0], b"hello");
        let event = &back[1];
        assert!(event.windows(13).any(|w| w == b"losses/critic"));
        assert!(event.windows(4).any(|w| w == 0.25f32.to_le_bytes()));
        let mut bad = bytes.clone();
        bad[14] ^= 1;
        assert!(read_records(&bad).is_err());
    }
}
