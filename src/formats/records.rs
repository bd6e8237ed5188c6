//! Headerless files of fixed-size records of little-endian `f64` fields, time first (SBET,
//! SMRMSG): one checked streaming reader and one checked writer for every such format.
//!
//! Every record is checked as it is decoded or encoded: each field finite, the time strictly
//! increasing across the whole file, and the format's own rules ([`F64Record::check`]); the
//! first bad record stops the stream with an error naming the file, the byte offset of the record
//! and the field.

use super::{BlockReader, FormatError, PartialFile, Place, display_name, io_error};
use std::io::{Read, Write};
use std::marker::PhantomData;
use std::path::Path;

/// A record of `FIELDS` little-endian `f64`, the first of them the time (s).
pub trait F64Record: Copy + Sized {
    /// Fields per record; the record is `8 * FIELDS` bytes.
    const FIELDS: usize;
    /// The fields' names in file order, for messages.
    const FIELD_NAMES: &'static [&'static str];
    /// Decodes from exactly `8 * FIELDS` bytes.
    fn from_le_slice(bytes: &[u8]) -> Self;
    /// Appends the encoded record.
    fn append_le(&self, out: &mut Vec<u8>);
    /// The i-th field in file order.
    fn field(&self, i: usize) -> f64;
    /// The format's own rules beyond finite values and increasing times.
    fn check(&self, file: &str, offset_bytes: u64) -> Result<(), FormatError>;
}

/// The first `N` little-endian `f64` of `bytes` (missing ones 0).
pub fn f64_array<const N: usize>(bytes: &[u8]) -> [f64; N] {
    let mut v = [0.0; N];
    for (x, b) in v.iter_mut().zip(bytes.chunks_exact(8)) {
        *x = f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
    }
    v
}

/// The rules every record format shares, with the previous time carried across chunks.
#[derive(Clone, Copy, Debug, Default)]
struct RecordChecker {
    previous_time_s: Option<f64>,
}

impl RecordChecker {
    fn check<R: F64Record>(
        &mut self,
        file: &str,
        offset_bytes: u64,
        r: &R,
    ) -> Result<(), FormatError> {
        for (i, field) in R::FIELD_NAMES.iter().enumerate().take(R::FIELDS) {
            let value = r.field(i);
            if !value.is_finite() {
                return Err(FormatError::NonFinite {
                    file: file.to_string(),
                    place: Place::byte_field(offset_bytes, field),
                    value,
                });
            }
        }
        r.check(file, offset_bytes)?;
        let time_s = r.field(0);
        if let Some(previous_time_s) = self.previous_time_s
            && time_s <= previous_time_s
        {
            return Err(FormatError::TimeNotIncreasing {
                file: file.to_string(),
                place: Place::byte(offset_bytes),
                time_s,
                previous_time_s,
            });
        }
        self.previous_time_s = Some(time_s);
        Ok(())
    }
}

/// Streams a record file in checked chunks.
pub struct RecordReader<'a, R: F64Record> {
    name: String,
    blocks: BlockReader<'a>,
    checker: RecordChecker,
    record: PhantomData<R>,
}

impl<'a, R: F64Record> RecordReader<'a, R> {
    /// Opens a file; rejects a size that is not a multiple of the record before reading.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let file = crate::blobs::input::Input::open(path).map_err(io_error(&name))?;
        let size_bytes = file.len().map_err(io_error(&name))?;
        Self::from_reader(&name, Box::new(file), Some(size_bytes))
    }

    /// Reads from any stream, owned or borrowed (`'a`, e.g. an upload read once); `total_bytes`
    /// is its size when known (else a partial record is found when it is met). `name` is used in
    /// messages.
    pub fn from_reader(
        name: &str,
        r: Box<dyn Read + Send + 'a>,
        total_bytes: Option<u64>,
    ) -> Result<Self, FormatError> {
        Ok(RecordReader {
            name: name.to_string(),
            blocks: BlockReader::new(name, r, 8 * R::FIELDS, 0, total_bytes)?,
            checker: RecordChecker::default(),
            record: PhantomData,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of records, when the size is known.
    pub fn record_count(&self) -> Option<u64> {
        self.blocks.record_count
    }

    /// Clears `out` and fills it with up to `max` checked records (fewer only at the end of the
    /// file); returns how many, 0 at the end.
    pub fn read_chunk(&mut self, out: &mut Vec<R>, max: usize) -> Result<usize, FormatError> {
        out.clear();
        let record_bytes = 8 * R::FIELDS;
        while out.len() < max {
            let (offset_bytes, bytes) = self.blocks.next_block(max - out.len())?;
            if bytes.is_empty() {
                break;
            }
            for (i, bytes) in bytes.chunks_exact(record_bytes).enumerate() {
                let record = R::from_le_slice(bytes);
                self.checker.check(
                    &self.name,
                    offset_bytes + (i * record_bytes) as u64,
                    &record,
                )?;
                out.push(record);
            }
        }
        Ok(out.len())
    }
}

/// Reads and checks a whole record file.
pub fn read_records<R: F64Record>(path: &Path) -> Result<Vec<R>, FormatError> {
    let mut reader = RecordReader::<R>::open(path)?;
    let mut all = Vec::with_capacity(
        reader
            .record_count()
            .and_then(|n| usize::try_from(n).ok())
            .unwrap_or(0),
    );
    let mut chunk = Vec::new();
    while reader.read_chunk(&mut chunk, 1 << 16)? > 0 {
        all.extend_from_slice(&chunk);
    }
    Ok(all)
}

/// Writes a record file as `<path>.partial`, renamed to `<path>` by [`RecordWriter::finish`];
/// records are checked with the reader's rules.
pub struct RecordWriter<R: F64Record> {
    file: PartialFile,
    checker: RecordChecker,
    buf: Vec<u8>,
    records_written: u64,
    record: PhantomData<R>,
}

impl<R: F64Record> RecordWriter<R> {
    pub fn create(path: &Path) -> Result<Self, FormatError> {
        Ok(RecordWriter {
            file: PartialFile::create(path)?,
            checker: RecordChecker::default(),
            buf: Vec::new(),
            records_written: 0,
            record: PhantomData,
        })
    }

    /// Checks and appends a block of records, in one write call.
    pub fn write(&mut self, records: &[R]) -> Result<(), FormatError> {
        let record_bytes = 8 * R::FIELDS as u64;
        self.buf.clear();
        self.buf.reserve(records.len() * 8 * R::FIELDS);
        for (i, r) in records.iter().enumerate() {
            let offset_bytes = (self.records_written + i as u64) * record_bytes;
            self.checker.check(&self.file.name, offset_bytes, r)?;
            r.append_le(&mut self.buf);
        }
        self.file.write_all(&self.buf)?;
        self.records_written += records.len() as u64;
        Ok(())
    }

    /// Syncs and renames the file into place; returns the number of records written.
    pub fn finish(self) -> Result<u64, FormatError> {
        self.file.finish()?;
        Ok(self.records_written)
    }
}

/// Encodes records to any writer, unchecked (for tests and uploads).
pub fn write_records_to<W: Write, R: F64Record>(mut w: W, records: &[R]) -> std::io::Result<()> {
    let mut buf = Vec::new();
    for block in records.chunks(1 << 14) {
        buf.clear();
        for r in block {
            r.append_le(&mut buf);
        }
        w.write_all(&buf)?;
    }
    w.flush()
}
