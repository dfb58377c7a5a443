//! TensorBoard event files: writing scalar summaries, and reading them back, without Python.
//!
//! An event file is a sequence of TFRecords (`tensorflow/core/lib/io/record_writer.cc`), each
//!
//! ```text
//! u64 LE  length
//! u32 LE  masked CRC-32C of the 8 length bytes
//! [u8]    data (length bytes): one serialized `Event` protobuf
//! u32 LE  masked CRC-32C of data
//! ```
//!
//! where `masked(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8` (wrapping). The messages are the
//! subset of `tensorboard/compat/proto/event.proto` and `summary.proto` that scalars need, written
//! by hand as prost structs with the real field numbers. The first record of a file is an `Event`
//! whose `file_version` is `"brain.Event:2"`; TensorBoard identifies event files by the
//! `tfevents` in their name and merges all of them in a run directory, so a resumed run simply
//! starts a new file next to the old ones.

use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;

/// `file_version` of the first event in every file; the version TensorFlow 2 writes.
const FILE_VERSION: &str = "brain.Event:2";

/// Added to the rotated CRC by TFRecord's masking (`tensorflow/core/lib/hash/crc32c.h`).
const CRC_MASK_DELTA: u32 = 0xa282_ead8;

/// `Event` from `event.proto`; only the fields herd writes.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    /// Seconds since the Unix epoch when the event was written.
    #[prost(double, tag = "1")]
    wall_time: f64,
    /// Global step: the x axis of TensorBoard's charts.
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5, 7")]
    what: Option<What>,
}

/// `Event.what` oneof from `event.proto`.
#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    /// Identifies the file format; set in the first event only.
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
    /// A session started (or stopped): what TensorBoard purges orphaned points by.
    #[prost(message, tag = "7")]
    SessionLog(SessionLog),
}

/// `SessionLog` from `event.proto`.
#[derive(Clone, PartialEq, prost::Message)]
struct SessionLog {
    /// `SessionLog.SessionStatus`: 1 is `START`.
    #[prost(int32, tag = "1")]
    status: i32,
    #[prost(string, tag = "2")]
    checkpoint_path: String,
    #[prost(string, tag = "3")]
    msg: String,
}

/// `SessionLog.SessionStatus.START`.
const SESSION_START: i32 = 1;

/// `Summary` from `summary.proto`.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `Summary.Value` from `summary.proto`.
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    /// Series name, e.g. `loss/policy`.
    #[prost(string, tag = "1")]
    tag: String,
    /// The real proto has `simple_value` inside the `value` oneof; modelling the oneof keeps
    /// field presence, so a scalar of exactly 0.0 is still written (a plain proto3 float
    /// field would be elided and TensorBoard would drop the point).
    #[prost(oneof = "ValueKind", tags = "2")]
    value: Option<ValueKind>,
}

/// `Summary.Value.value` oneof; only the scalar case.
#[derive(Clone, PartialEq, prost::Oneof)]
enum ValueKind {
    #[prost(float, tag = "2")]
    SimpleValue(f32),
}

/// TFRecord's masked CRC-32C, which guards against CRCs of data that itself contains CRCs.
fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    // `(crc >> 15) | (crc << 17)` in the reference implementation.
    crc.rotate_right(15).wrapping_add(CRC_MASK_DELTA)
}

/// Frames `data` as one TFRecord, handed to `out` in one `write_all`: a `BufWriter` then
/// only ever flushes whole records, so a writer killed between flushes leaves none cut short.
fn write_record(out: &mut impl Write, data: &[u8]) -> io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    let mut record = Vec::with_capacity(data.len() + 16);
    record.extend_from_slice(&len);
    record.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    record.extend_from_slice(data);
    record.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out.write_all(&record)
}

/// Reads one TFRecord; `Ok(None)` at a clean end of input (no byte of a new record).
///
/// Errors: `UnexpectedEof` for a record cut short (e.g. a writer killed mid-record),
/// `InvalidData` for a CRC mismatch.
fn read_record(input: &mut impl Read) -> io::Result<Option<Vec<u8>>> {
    let mut header = [0u8; 12];
    let got = read_full(input, &mut header)?;
    if got == 0 {
        return Ok(None);
    }
    if got < header.len() {
        return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "TFRecord header cut short"));
    }
    let (len_bytes, len_crc) = header.split_at(8);
    if masked_crc32c(len_bytes) != u32::from_le_bytes([len_crc[0], len_crc[1], len_crc[2], len_crc[3]]) {
        return Err(io::Error::new(io::ErrorKind::InvalidData, "TFRecord length CRC mismatch"));
    }
    let len = u64::from_le_bytes(
        len_bytes.try_into().map_err(|_| io::Error::other("TFRecord header split at 8 bytes"))?,
    );
    // `take` + `read_to_end` instead of allocating `len` bytes up front: the length is only as
    // trustworthy as a 32-bit CRC, and a bogus one must not allocate gigabytes.
    let mut data = Vec::new();
    input.take(len).read_to_end(&mut data)?;
    if (data.len() as u64) < len {
        return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "TFRecord data cut short"));
    }
    let mut data_crc = [0u8; 4];
    if read_full(input, &mut data_crc)? < data_crc.len() {
        return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "TFRecord data CRC cut short"));
    }
    if masked_crc32c(&data) != u32::from_le_bytes(data_crc) {
        return Err(io::Error::new(io::ErrorKind::InvalidData, "TFRecord data CRC mismatch"));
    }
    Ok(Some(data))
}

/// Like `read_exact`, but returns how many bytes were read before end of input.
fn read_full(input: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match input.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// Reads and decodes every event of a file, validating both CRCs of every record.
fn read_events(path: &Path) -> io::Result<Vec<Event>> {
    read_events_from(path, false)
}

/// The events of a file; with `tolerate_cut`, a last record cut short ends the file instead of
/// failing (TensorBoard reads a file being written, or left by a killed writer, this way).
fn read_events_from(path: &Path, tolerate_cut: bool) -> io::Result<Vec<Event>> {
    let mut input = BufReader::new(File::open(path)?);
    let mut events = Vec::new();
    loop {
        let data = match read_record(&mut input) {
            Ok(Some(d)) => d,
            Ok(None) => break,
            Err(e) if tolerate_cut && e.kind() == io::ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(e),
        };
        let event = Event::decode(data.as_slice())
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("bad Event protobuf: {e}")))?;
        events.push(event);
    }
    Ok(events)
}

/// Every scalar (`simple_value`) in the event file at `path`, as `(tag, step, value)` in file
/// order. Events of other kinds (file version, graphs, images, tensors) are skipped.
///
/// Both CRCs of every record are checked: a mismatch is `InvalidData`, a file whose last record
/// is cut short (its writer died mid-write) is `UnexpectedEof`.
pub fn read_scalars(path: &Path) -> io::Result<Vec<(String, i64, f32)>> {
    let mut scalars = Vec::new();
    for event in read_events(path)? {
        if let Some(What::Summary(summary)) = event.what {
            for value in summary.value {
                if let Some(ValueKind::SimpleValue(v)) = value.value {
                    scalars.push((value.tag, event.step, v));
                }
            }
        }
    }
    Ok(scalars)
}

/// The global steps of the `SessionLog.START` events in the file at `path`, in file order (a
/// last record cut short ends the file, as in [`read_run_scalars`]).
pub fn read_session_starts(path: &Path) -> io::Result<Vec<i64>> {
    Ok(read_events_from(path, true)?
        .into_iter()
        .filter_map(|e| match e.what {
            Some(What::SessionLog(l)) if l.status == SESSION_START => Some(e.step),
            _ => None,
        })
        .collect())
}

/// The scalars of every event file (`*tfevents*`) in `dir`, as TensorBoard shows them: files
/// in name order (their names start with the creation time), a last record cut short (a
/// writer killed, or still writing) ending its file, and at each `SessionLog.START`
/// at step `s` every point read so far at a step ≥ `s` dropped (TensorBoard's
/// `EventAccumulator._Purge`: a restarted session's points replace the crashed one's).
pub fn read_run_scalars(dir: &Path) -> io::Result<Vec<(String, i64, f32)>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.contains("tfevents")))
        .collect();
    files.sort();
    let mut scalars: Vec<(String, i64, f32)> = Vec::new();
    for file in files {
        for event in read_events_from(&file, true)? {
            match event.what {
                Some(What::SessionLog(l)) if l.status == SESSION_START => {
                    scalars.retain(|(_, step, _)| *step < event.step);
                }
                Some(What::Summary(summary)) => {
                    for value in summary.value {
                        if let Some(ValueKind::SimpleValue(v)) = value.value {
                            scalars.push((value.tag, event.step, v));
                        }
                    }
                }
                _ => {}
            }
        }
    }
    Ok(scalars)
}

/// Writes one TensorBoard event file of scalar summaries.
///
/// Records go through a buffer: call [`EventWriter::flush`] to make them visible to a reader
/// (dropping the writer flushes too, but cannot report an error).
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates `dir` if needed and a new event file in it named
    /// `events.out.tfevents.{unix_secs}.{hostname}.{pid}.herd`, whose first record is the
    /// `file_version` event. An existing file is never overwritten: if the name is taken (a
    /// second writer of this process in the same second) a `.1`, `.2`, ... suffix is added,
    /// which still sorts after the first file and still contains `tfevents`.
    pub fn create(dir: &Path) -> io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
        let base =
            format!("events.out.tfevents.{}.{}.{}.herd", now.as_secs(), hostname(), std::process::id());
        let mut attempt = 0u32;
        let (path, file) = loop {
            let name = if attempt == 0 { base.clone() } else { format!("{base}.{attempt}") };
            let path = dir.join(name);
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(file) => break (path, file),
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists && attempt < 1000 => attempt += 1,
                Err(e) => return Err(e),
            }
        };
        let mut writer = EventWriter { path, out: BufWriter::new(file) };
        writer.write_event(&Event {
            wall_time: now.as_secs_f64(),
            step: 0,
            what: Some(What::FileVersion(FILE_VERSION.to_owned())),
        })?;
        Ok(writer)
    }

    /// The path of the file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one scalar `value` of series `tag` at global step `step`, stamped with the
    /// current wall time. TensorBoard stores scalars as `f32`, so `value` is rounded to it.
    pub fn scalar(&mut self, tag: &str, step: i64, value: f64) -> io::Result<()> {
        let wall_time = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_secs_f64();
        self.write_event(&Event {
            wall_time,
            step,
            what: Some(What::Summary(Summary {
                value: vec![SummaryValue {
                    tag: tag.to_owned(),
                    value: Some(ValueKind::SimpleValue(value as f32)),
                }],
            })),
        })
    }

    /// Appends a `SessionLog.START` at global step `step`: TensorBoard drops the points it
    /// has read at steps ≥ `step` (from earlier files of the run), so a run resumed from a
    /// checkpoint does not show the crashed session's points past that checkpoint.
    pub fn session_start(&mut self, step: i64) -> io::Result<()> {
        let wall_time = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_secs_f64();
        self.write_event(&Event {
            wall_time,
            step,
            what: Some(What::SessionLog(SessionLog {
                status: SESSION_START,
                checkpoint_path: String::new(),
                msg: String::new(),
            })),
        })
    }

    /// Writes buffered records to the file (no fsync: a crash of the machine may still lose
    /// them, a crash of the process after this returns does not).
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    fn write_event(&mut self, event: &Event) -> io::Result<()> {
        write_record(&mut self.out, &event.encode_to_vec())
    }
}

/// This machine's host name, restricted to characters that are safe in a file name; TensorBoard
/// only uses it to tell files apart, so a fallback name is harmless.
fn hostname() -> String {
    let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let name: String = raw
        .trim()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' })
        .collect();
    if name.is_empty() { "localhost".to_owned() } else { name }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh, empty directory under the system temp dir, removed when dropped.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            let dir = std::env::temp_dir().join(format!("herd-tb-{}-{name}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn masked_crc_matches_python_crc32c() {
        // Reference values from the PyPI package `crc32c` 2.9.post0:
        // masked = (((crc32c(s) >> 15) | (crc32c(s) << 17)) + 0xa282ead8) & 0xffffffff.
        // The unmasked CRC-32C of "123456789" is the standard check value 0xe3069283.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc32c(b"123456789"), 0xc78a_b0e5);
        assert_eq!(masked_crc32c(b""), 0xa282_ead8);
        assert_eq!(masked_crc32c(b"herd"), 0x4064_ad95);
        assert_eq!(masked_crc32c(&24u64.to_le_bytes()), 0x224b_7fa3);
    }

    #[test]
    fn record_bytes_match_tensorboard_record_writer() {
        // Produced by TensorBoard 2.22.0 (PyPI, protobuf 7.37.0):
        //   ev = event_pb2.Event(wall_time=1.5, step=3, summary=summary_pb2.Summary(
        //       value=[summary_pb2.Summary.Value(tag="loss", simple_value=0.25)]))
        //   RecordWriter(buf).write(ev.SerializeToString())
        // with `tensorboard.compat.proto` and `tensorboard.summary.writer.record_writer`.
        const EXPECTED: [u8; 42] = [
            0x1a, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x12, 0x9b, 0xd8, 0x2d, 0x09, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0xf8, 0x3f, 0x10, 0x03, 0x2a, 0x0d, 0x0a, 0x0b, 0x0a, 0x04, 0x6c, 0x6f, 0x73,
            0x73, 0x15, 0x00, 0x00, 0x80, 0x3e, 0xd0, 0x54, 0xb2, 0x55,
        ];
        let event = Event {
            wall_time: 1.5,
            step: 3,
            what: Some(What::Summary(Summary {
                value: vec![SummaryValue { tag: "loss".into(), value: Some(ValueKind::SimpleValue(0.25)) }],
            })),
        };
        let mut out = Vec::new();
        write_record(&mut out, &event.encode_to_vec()).unwrap();
        assert_eq!(out, EXPECTED);
        assert_eq!(read_record(&mut EXPECTED.as_slice()).unwrap(), Some(event.encode_to_vec()));
    }

    #[test]
    fn zero_scalar_is_encoded_with_presence() {
        // From the same TensorBoard protos: Event(wall_time=1.5, step=0,
        // summary=Summary(value=[Value(tag="z", simple_value=0.0)])).SerializeToString().
        // The trailing 0x15 0 0 0 0 is simple_value = 0.0, kept because it sits in a oneof.
        const EXPECTED: [u8; 21] = [
            0x09, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf8, 0x3f, 0x2a, 0x0a, 0x0a, 0x08, 0x0a, 0x01, 0x7a,
            0x15, 0x00, 0x00, 0x00, 0x00,
        ];
        let event = Event {
            wall_time: 1.5,
            step: 0,
            what: Some(What::Summary(Summary {
                value: vec![SummaryValue { tag: "z".into(), value: Some(ValueKind::SimpleValue(0.0)) }],
            })),
        };
        assert_eq!(event.encode_to_vec(), EXPECTED);
    }

    #[test]
    fn session_start_is_encoded_as_tensorboard_does() {
        // From TensorBoard 2.20's protos: e = event_pb2.Event(wall_time=1.5, step=7);
        // e.session_log.status = event_pb2.SessionLog.START; list(e.SerializeToString()).
        const EXPECTED: [u8; 15] = [9, 0, 0, 0, 0, 0, 0, 248, 63, 16, 7, 58, 2, 8, 1];
        let event = Event {
            wall_time: 1.5,
            step: 7,
            what: Some(What::SessionLog(SessionLog {
                status: SESSION_START,
                checkpoint_path: String::new(),
                msg: String::new(),
            })),
        };
        assert_eq!(event.encode_to_vec(), EXPECTED);
    }

    #[test]
    fn a_session_start_purges_the_points_at_and_after_its_step() {
        let dir = TempDir::new("purge");
        let mut crashed = EventWriter::create(&dir.0).unwrap();
        crashed.session_start(0).unwrap();
        for step in [0, 10, 20, 30] {
            crashed.scalar("r", step, step as f64).unwrap();
        }
        crashed.flush().unwrap();
        // The resumed session writes the later file (a later name sorts after).
        let mut resumed = EventWriter::create(&dir.0).unwrap();
        resumed.session_start(20).unwrap();
        resumed.scalar("r", 20, -20.0).unwrap();
        resumed.scalar("r", 40, -40.0).unwrap();
        resumed.flush().unwrap();
        assert_eq!(read_session_starts(resumed.path()).unwrap(), [20]);
        let steps: Vec<(i64, f32)> =
            read_run_scalars(&dir.0).unwrap().into_iter().map(|(_, s, v)| (s, v)).collect();
        assert_eq!(steps, [(0, 0.0), (10, 10.0), (20, -20.0), (40, -40.0)]);
    }

    #[test]
    fn written_file_reads_back() {
        let dir = TempDir::new("roundtrip");
        let mut writer = EventWriter::create(&dir.0).unwrap();
        writer.scalar("loss/policy", 0, 0.0).unwrap();
        writer.scalar("loss/policy", 10, -1.25).unwrap();
        writer.scalar("fps", 10, 12345.0).unwrap();
        writer.scalar("big_step", i64::MAX, 1e-3).unwrap();
        writer.flush().unwrap();

        let name = writer.path().file_name().unwrap().to_str().unwrap().to_owned();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        assert!(name.ends_with(&format!(".{}.herd", std::process::id())), "{name}");

        let events = read_events(writer.path()).unwrap();
        assert_eq!(events[0].what, Some(What::FileVersion("brain.Event:2".into())));
        assert!(events.iter().all(|e| e.wall_time > 1.0e9), "wall times are Unix seconds");

        let scalars = read_scalars(writer.path()).unwrap();
        assert_eq!(
            scalars,
            vec![
                ("loss/policy".to_owned(), 0, 0.0),
                ("loss/policy".to_owned(), 10, -1.25),
                ("fps".to_owned(), 10, 12345.0),
                ("big_step".to_owned(), i64::MAX, 1e-3_f64 as f32),
            ]
        );
    }

    #[test]
    fn second_writer_in_same_dir_gets_its_own_file() {
        let dir = TempDir::new("two-writers");
        let mut first = EventWriter::create(&dir.0).unwrap();
        let mut second = EventWriter::create(&dir.0).unwrap();
        assert_ne!(first.path(), second.path());
        first.scalar("a", 1, 1.0).unwrap();
        second.scalar("a", 2, 2.0).unwrap();
        first.flush().unwrap();
        second.flush().unwrap();
        assert_eq!(read_scalars(first.path()).unwrap(), vec![("a".to_owned(), 1, 1.0)]);
        assert_eq!(read_scalars(second.path()).unwrap(), vec![("a".to_owned(), 2, 2.0)]);
    }

    #[test]
    fn corruption_and_truncation_are_reported() {
        let dir = TempDir::new("corrupt");
        let mut writer = EventWriter::create(&dir.0).unwrap();
        writer.scalar("x", 1, 3.0).unwrap();
        writer.flush().unwrap();
        let good = std::fs::read(writer.path()).unwrap();
        let path = dir.0.join("events.out.tfevents.corrupt");

        // The last record is the scalar; flip one byte of its data (the tag's last byte sits
        // just before the 5-byte simple_value field and the 4-byte data CRC).
        let mut bad = good.clone();
        let at = bad.len() - 4 - 5 - 1;
        bad[at] ^= 0x01;
        std::fs::write(&path, &bad).unwrap();
        assert_eq!(read_scalars(&path).unwrap_err().kind(), io::ErrorKind::InvalidData);

        // Corrupt the length of the first record: its length CRC no longer matches.
        let mut bad = good.clone();
        bad[0] ^= 0x01;
        std::fs::write(&path, &bad).unwrap();
        assert_eq!(read_scalars(&path).unwrap_err().kind(), io::ErrorKind::InvalidData);

        // Cut the file inside the last record, as a killed writer leaves it.
        for cut in [1, 4, 10] {
            std::fs::write(&path, &good[..good.len() - cut]).unwrap();
            assert_eq!(read_scalars(&path).unwrap_err().kind(), io::ErrorKind::UnexpectedEof, "cut {cut}");
        }

        std::fs::write(&path, b"").unwrap();
        assert_eq!(read_scalars(&path).unwrap(), vec![]);
    }
}
