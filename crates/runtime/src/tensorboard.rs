//! A small TensorBoard event-file writer (and the reader our tests use).
//!
//! An event file is a sequence of TFRecords: `u64 length`, `u32 masked_crc32c(length)`, `data`,
//! `u32 masked_crc32c(data)`, little endian, where `data` is a serialized `tensorflow.Event`
//! protobuf. We encode the few messages we need by hand:
//! - `Event { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5;
//!   SessionLog session_log = 7; }`
//! - `Summary { repeated Value value = 1; }`, `Value { string tag = 1; float simple_value = 2;
//!   Image image = 4; }`, `Image { int32 height = 1; int32 width = 2; int32 colorspace = 3;
//!   bytes encoded_image_string = 4; }`
//! - `SessionLog { SessionStatus status = 1; }` with START = 1: TensorBoard then drops the
//!   events of higher steps written before, which is what a resumed run wants.
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78).
pub fn crc32c(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, slot) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0x82F6_3B78 ^ (c >> 1) } else { c >> 1 };
            }
            *slot = c;
        }
        t
    });
    let mut crc = !0u32;
    for &b in data {
        crc = table[((crc ^ b as u32) & 0xFF) as usize] ^ (crc >> 8);
    }
    !crc
}

/// TFRecord's masked CRC: rotate right by 15 and add a constant.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    (crc.rotate_right(15)).wrapping_add(0xA282_EAD8)
}

// --- protobuf encoding of the few fields we write ------------------------------------------

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, field: u32, wire: u8) {
    varint(out, ((field as u64) << 3) | wire as u64);
}

fn field_varint(out: &mut Vec<u8>, field: u32, v: u64) {
    key(out, field, 0);
    varint(out, v);
}

fn field_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    key(out, field, 2);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn field_f64(out: &mut Vec<u8>, field: u32, v: f64) {
    key(out, field, 1);
    out.extend_from_slice(&v.to_le_bytes());
}

fn field_f32(out: &mut Vec<u8>, field: u32, v: f32) {
    key(out, field, 5);
    out.extend_from_slice(&v.to_le_bytes());
}

fn event(wall_time: f64, step: i64, body: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut e = Vec::new();
    field_f64(&mut e, 1, wall_time);
    field_varint(&mut e, 2, step as u64);
    body(&mut e);
    e
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Writes one event file in a run's folder.
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates `events.out.tfevents.<secs>.<host>.<pid>.md4all` in `dir`; a new file per process,
    /// as TensorBoard expects (it reads all files of a folder in order).
    pub fn create(dir: &Path) -> io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let secs = now() as u64;
        let host = std::fs::read_to_string("/etc/hostname")
            .map(|h| h.trim().to_string())
            .ok()
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "localhost".into());
        let mut n = 0;
        let path = loop {
            let suffix = if n == 0 { String::new() } else { format!(".{n}") };
            let p =
                dir.join(format!("events.out.tfevents.{secs}.{host}.{}.md4all{suffix}", std::process::id()));
            if !p.exists() {
                break p;
            }
            n += 1;
        };
        let mut w = Self { out: BufWriter::new(File::create(&path)?), path };
        let e = event(now(), 0, |e| field_bytes(e, 3, b"brain.Event:2"));
        w.record(&e)?;
        w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record(&mut self, data: &[u8]) -> io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc32c(&len).to_le_bytes())?;
        self.out.write_all(data)?;
        self.out.write_all(&masked_crc32c(data).to_le_bytes())
    }

    /// Scalars of one step, in one event.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> io::Result<()> {
        let e = event(now(), step, |e| {
            let mut summary = Vec::new();
            for (tag, v) in values {
                let mut value = Vec::new();
                field_bytes(&mut value, 1, tag.as_bytes());
                field_f32(&mut value, 2, *v as f32);
                field_bytes(&mut summary, 1, &value);
            }
            field_bytes(e, 5, &summary);
        });
        self.record(&e)
    }

    /// An image (already PNG-encoded) of `height`×`width` with `channels` (1, 3 or 4).
    pub fn image_png(
        &mut self,
        step: i64,
        tag: &str,
        height: u32,
        width: u32,
        channels: u32,
        png: &[u8],
    ) -> io::Result<()> {
        let e = event(now(), step, |e| {
            let mut image = Vec::new();
            field_varint(&mut image, 1, height as u64);
            field_varint(&mut image, 2, width as u64);
            field_varint(&mut image, 3, channels as u64);
            field_bytes(&mut image, 4, png);
            let mut value = Vec::new();
            field_bytes(&mut value, 1, tag.as_bytes());
            field_bytes(&mut value, 4, &image);
            let mut summary = Vec::new();
            field_bytes(&mut summary, 1, &value);
            field_bytes(e, 5, &summary);
        });
        self.record(&e)
    }

    /// Marks a restart: TensorBoard discards the events written before it whose step is
    /// `step` or higher.
    pub fn session_start(&mut self, step: i64) -> io::Result<()> {
        let e = event(now(), step, |e| {
            let mut log = Vec::new();
            field_varint(&mut log, 1, 1);
            field_bytes(e, 7, &log);
        });
        self.record(&e)
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

// --- reading back (tests, tools) ------------------------------------------------------------

/// A decoded event: what our writer puts in.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Event {
    pub wall_time: f64,
    pub step: i64,
    pub file_version: Option<String>,
    pub scalars: Vec<(String, f32)>,
    /// `(tag, height, width, colorspace, encoded)`.
    pub images: Vec<(String, u32, u32, u32, Vec<u8>)>,
    pub session_start: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("{path}: record {record} at byte {offset}: {what}")]
    Bad { path: PathBuf, record: usize, offset: usize, what: String },
}

struct Proto<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Proto<'a> {
    fn varint(&mut self) -> Option<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self.buf.get(self.pos)?;
            self.pos += 1;
            v |= ((b & 0x7F) as u64) << shift;
            if b < 0x80 {
                return Some(v);
            }
        }
        None
    }
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.buf.get(self.pos..self.pos.checked_add(n)?)?;
        self.pos += n;
        Some(s)
    }
    /// `(field, wire type, varint value or fixed bits, length-delimited bytes)`.
    fn next(&mut self) -> Option<Option<(u32, u64, &'a [u8])>> {
        if self.pos >= self.buf.len() {
            return Some(None);
        }
        let k = self.varint()?;
        let (field, wire) = ((k >> 3) as u32, k & 7);
        Some(Some(match wire {
            0 => (field, self.varint()?, &[][..]),
            1 => (field, u64::from_le_bytes(self.take(8)?.try_into().ok()?), &[][..]),
            2 => {
                let n = self.varint()? as usize;
                (field, 0, self.take(n)?)
            }
            5 => (field, u32::from_le_bytes(self.take(4)?.try_into().ok()?) as u64, &[][..]),
            _ => return None,
        }))
    }
    fn fields(buf: &'a [u8]) -> Option<Vec<(u32, u64, &'a [u8])>> {
        let mut p = Proto { buf, pos: 0 };
        let mut out = Vec::new();
        while let Some(f) = p.next()? {
            out.push(f);
        }
        Some(out)
    }
}

fn decode_event(data: &[u8]) -> Option<Event> {
    let mut e = Event::default();
    for (field, v, bytes) in Proto::fields(data)? {
        match field {
            1 => e.wall_time = f64::from_bits(v),
            2 => e.step = v as i64,
            3 => e.file_version = Some(String::from_utf8_lossy(bytes).into_owned()),
            5 => {
                for (_, _, value) in Proto::fields(bytes)?.into_iter().filter(|f| f.0 == 1) {
                    let fields = Proto::fields(value)?;
                    let tag = fields
                        .iter()
                        .find(|f| f.0 == 1)
                        .map(|f| String::from_utf8_lossy(f.2).into_owned())?;
                    if let Some(f) = fields.iter().find(|f| f.0 == 2) {
                        e.scalars.push((tag.clone(), f32::from_bits(f.1 as u32)));
                    }
                    if let Some(img) = fields.iter().find(|f| f.0 == 4) {
                        let img = Proto::fields(img.2)?;
                        let get = |n| img.iter().find(|f| f.0 == n).map(|f| f.1 as u32).unwrap_or(0);
                        let png = img.iter().find(|f| f.0 == 4).map(|f| f.2.to_vec()).unwrap_or_default();
                        e.images.push((tag.clone(), get(1), get(2), get(3), png));
                    }
                }
            }
            7 => e.session_start = Proto::fields(bytes)?.iter().any(|f| f.0 == 1 && f.1 == 1),
            _ => {}
        }
    }
    Some(e)
}

/// Reads an event file, checking both CRCs of every record.
pub fn read_events(path: &Path) -> Result<Vec<Event>, ReadError> {
    let buf = std::fs::read(path).map_err(|source| ReadError::Io { path: path.into(), source })?;
    let mut events = Vec::new();
    let mut pos = 0;
    while pos < buf.len() {
        let bad = |what: &str| ReadError::Bad {
            path: path.into(),
            record: events.len(),
            offset: pos,
            what: what.into(),
        };
        let header = buf.get(pos..pos + 12).ok_or_else(|| bad("truncated header"))?;
        let len_bytes = &header[..8];
        if masked_crc32c(len_bytes) != u32::from_le_bytes(header[8..12].try_into().unwrap()) {
            return Err(bad("length CRC mismatch"));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let data = buf.get(pos + 12..pos + 12 + len).ok_or_else(|| bad("truncated data"))?;
        let crc = buf.get(pos + 12 + len..pos + 16 + len).ok_or_else(|| bad("truncated data CRC"))?;
        if masked_crc32c(data) != u32::from_le_bytes(crc.try_into().unwrap()) {
            return Err(bad("data CRC mismatch"));
        }
        events.push(decode_event(data).ok_or_else(|| bad("undecodable Event protobuf"))?);
        pos += 16 + len;
    }
    Ok(events)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_values() {
        // RFC 3720 §B.4 and the common "123456789" check value.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xFFu8; 32]), 0x62A8_AB43);
        let ascending: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&ascending), 0x46DD_794E);
    }

    #[test]
    fn written_events_read_back_with_valid_crcs() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(3, &[("loss/total", 0.25), ("lr", 2e-4)]).unwrap();
        w.image_png(3, "samples", 2, 4, 3, b"\x89PNG fake").unwrap();
        w.session_start(2).unwrap();
        w.flush().unwrap();
        let events = read_events(w.path()).unwrap();
        assert_eq!(events.len(), 4);
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        assert_eq!(events[1].step, 3);
        assert_eq!(events[1].scalars, vec![("loss/total".to_string(), 0.25), ("lr".to_string(), 2e-4f32)]);
        assert_eq!(events[2].images, vec![("samples".to_string(), 2, 4, 3, b"\x89PNG fake".to_vec())]);
        assert!(events[3].session_start && events[3].step == 2);
        assert!(events[1].wall_time > 1.6e9);

        // One flipped byte in a record's payload is caught by its CRC.
        let mut bytes = std::fs::read(w.path()).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 0x40;
        let broken = dir.path().join("broken.tfevents");
        std::fs::write(&broken, &bytes).unwrap();
        let e = read_events(&broken).unwrap_err().to_string();
        assert!(e.contains("record 3") && e.contains("CRC mismatch"), "{e}");
    }

    #[test]
    fn first_record_matches_a_hand_encoding() {
        // Event{wall_time=1.5, step=0, file_version="brain.Event:2"} encoded by hand.
        let e = event(1.5, 0, |e| field_bytes(e, 3, b"brain.Event:2"));
        let mut want = vec![0x09];
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.extend_from_slice(&[0x10, 0x00, 0x1A, 13]);
        want.extend_from_slice(b"brain.Event:2");
        assert_eq!(e, want);
    }
}
