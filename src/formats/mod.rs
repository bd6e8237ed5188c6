//! Readers and writers for the files lidarmill consumes and produces (FORMATS.md sections 2 to 5).
//!
//! | module | file | form |
//! |---|---|---|
//! | [`lmr`] | raw pulses of one strip (`.lmr`) | binary (`LMRAW01\n`, JSON header, 32-byte records) or CSV |
//! | [`sbet`] | Applanix trajectory (`.sbet`) | headerless, 17 little-endian `f64` per 136-byte record |
//! | [`smrmsg`] | Applanix trajectory accuracy (`.smrmsg`) | headerless, 10 little-endian `f64` per 80-byte record |
//! | [`csd`] | Optech corrected sensor data (`.csd`, DASHMap): pulses with the scanner's pose | 2048-byte header, 69-byte little-endian records |
//! | [`trajtext`] | trajectory text exports (POSPac, Inertial Explorer, StripAlign, LiDAR360, PDAL) | CSV or whitespace text, a header or a column map |
//! | [`poq`] | RIEGL trajectory accuracy (`.poq`) | 67-byte header (`RIEGL POSITION&ORIENTATION QUALITY`), 68-byte records |
//! | [`trajectory_file`] | any trajectory (SBET or text) and any accuracy file (SMRMSG or POQ) | told by the bytes |
//! | [`sensor`] | sensor configuration (`sensor.json`) | JSON |
//! | [`calibration`] | calibration result (`calibration.json`) | JSON |
//! | [`rinex`] | GNSS observations of the base station (RINEX 2-4, CRINEX 1/3, gzip) | text, scanned as a stream |
//! | [`targets`] | calibration targets (`targets.geojson`) | GeoJSON |
//! | [`checkpoints`] | surveyed check points (`checkpoints.csv`) | CSV `id,x,y,z` |
//!
//! [`validate`] checks an uploaded flight file by its kind (scan: `.lmr`, CSD, LAS, LAZ;
//! trajectory: SBET, text; accuracy: SMRMSG, POQ; RINEX; check points; targets) in one pass over
//! a stream, with the readers here, and summarises what it holds. [`info`] tells any file's kind
//! from its bytes and describes it with the same summary (`lidarmill info`).
//!
//! Conventions shared by every format here:
//!
//! - Binary files are little-endian. Readers stream them in large blocks (a few MiB per `read`
//!   call, decoded with `from_le_bytes`) into a buffer the caller reuses: `read_chunk(&mut out,
//!   max)` clears `out`, fills it with up to `max` records and returns how many, 0 at the end.
//! - Every record is validated as it is decoded; the first bad one stops the stream with a
//!   [`FormatError`] naming the file (the path as given) and the [`Place`]: the byte offset of the
//!   record in a binary file, the 1-based line (and column) in a text file, the field path in JSON.
//! - Writers write to `<path>.partial` and rename it to `<path>` in `finish()`, after an `fsync`,
//!   so a reader never sees half a file; a writer dropped without `finish()` removes its partial
//!   file. Writers check records with the same rules as the readers, so what they write reads back.
//! - Nothing here panics on any input.

use std::fmt;
use std::fs::File;
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};

pub mod calibration;
pub mod checkpoints;
pub mod csd;
pub mod info;
pub mod las;
pub mod las_crs;
pub mod las_lines;
mod laz_checks;
pub mod lmr;
pub mod poq;
pub mod records;
pub mod rinex;
pub mod sbet;
pub mod sensor;
pub mod smrmsg;
pub mod targets;
pub mod trajectory_file;
pub mod trajtext;
pub mod validate;

/// Where in a file a problem is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Place {
    /// Byte offset from the start of a binary file (of the record, for a record's problem), with
    /// the record or header field concerned where there is one. Shown as `byte 136, lat_rad`.
    Byte {
        offset_bytes: u64,
        field: Option<String>,
    },
    /// 1-based line of a text file, with the column (a CSV column name, or JSON's 1-based
    /// character column) where known. Shown as `line 7, column range_m`.
    Line { line: u64, column: Option<String> },
    /// Path of a JSON field, e.g. `scanner.fov_deg` or `correlation[1][2]`.
    Field(String),
}

impl Place {
    pub fn byte(offset_bytes: u64) -> Self {
        Place::Byte {
            offset_bytes,
            field: None,
        }
    }

    pub fn byte_field(offset_bytes: u64, field: &str) -> Self {
        Place::Byte {
            offset_bytes,
            field: Some(field.to_string()),
        }
    }

    pub fn line(line: u64) -> Self {
        Place::Line { line, column: None }
    }

    pub fn line_column(line: u64, column: &str) -> Self {
        Place::Line {
            line,
            column: Some(column.to_string()),
        }
    }

    pub fn field(path: &str) -> Self {
        Place::Field(path.to_string())
    }
}

impl fmt::Display for Place {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Place::Byte {
                offset_bytes,
                field: None,
            } => write!(f, "byte {offset_bytes}"),
            Place::Byte {
                offset_bytes,
                field: Some(field),
            } => write!(f, "byte {offset_bytes}, {field}"),
            Place::Line { line, column: None } => write!(f, "line {line}"),
            Place::Line {
                line,
                column: Some(column),
            } => write!(f, "line {line}, column {column}"),
            Place::Field(path) => f.write_str(path),
        }
    }
}

/// Every way reading or writing one of these files can fail. The message is one line that starts
/// with the file's name and the place, e.g.
/// `strip_1.lmr: byte 1052: time 10.5 s goes back 0.2 s from the latest earlier time 10.7 s (more than 1 ms)`.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// The operating system failed to open, read, write or rename the file.
    #[error("{file}: {source}")]
    Io {
        file: String,
        #[source]
        source: io::Error,
    },

    /// The record area (the whole file for SBET and SMRMSG) ends in part of a record.
    #[error(
        "{file}: {area} {size_bytes} bytes is not a multiple of the {record_bytes}-byte record (trailing {trailing_bytes} bytes at byte {offset_bytes})"
    )]
    PartialRecord {
        file: String,
        /// `"size"` when the records start at byte 0, else `"record area"`.
        area: &'static str,
        size_bytes: u64,
        record_bytes: usize,
        trailing_bytes: u64,
        /// Offset of the trailing partial record.
        offset_bytes: u64,
    },

    /// A NaN or an infinity where a number is required.
    #[error("{file}: {place}: {value} is not a finite number")]
    NonFinite {
        file: String,
        place: Place,
        value: f64,
    },

    /// A number outside its allowed interval, written as e.g. `(0, 180)` or `[-pi/2, pi/2]`.
    #[error("{file}: {place}: {} is outside {allowed}", readable_number(*value))]
    OutOfRange {
        file: String,
        place: Place,
        value: f64,
        allowed: String,
    },

    /// A pulse time earlier than the latest time before it by more than the tolerance.
    #[error(
        "{file}: {place}: time {} s goes back {} s from the latest earlier time {} s (more than {} ms)",
        readable_number(*time_s),
        short_number(latest_time_s - time_s),
        readable_number(*latest_time_s),
        short_number(tolerance_s * 1e3)
    )]
    TimeBackwards {
        file: String,
        place: Place,
        time_s: f64,
        latest_time_s: f64,
        tolerance_s: f64,
    },

    /// A trajectory record whose time is not after the previous record's.
    #[error(
        "{file}: {place}: time {} s is not after the previous record's time {} s",
        readable_number(*time_s),
        readable_number(*previous_time_s)
    )]
    TimeNotIncreasing {
        file: String,
        place: Place,
        time_s: f64,
        previous_time_s: f64,
    },

    /// Anything else: bad magic, a bad header, bad JSON or CSV syntax, an unsupported value.
    #[error("{file}: {place}: {message}")]
    Invalid {
        file: String,
        place: Place,
        message: String,
    },
}

impl FormatError {
    /// The file's display name, as given to the reader or writer.
    pub fn file(&self) -> &str {
        match self {
            FormatError::Io { file, .. }
            | FormatError::PartialRecord { file, .. }
            | FormatError::NonFinite { file, .. }
            | FormatError::OutOfRange { file, .. }
            | FormatError::TimeBackwards { file, .. }
            | FormatError::TimeNotIncreasing { file, .. }
            | FormatError::Invalid { file, .. } => file,
        }
    }
}

/// `x` as Rust writes it (the shortest form that reads back), in exponent form when that would
/// take more than 15 digits before or 6 zeros after the point: a garbage value reads
/// `-4.161495263808408e160`, not 161 digits.
fn readable_number(x: f64) -> String {
    if x.is_finite() && x != 0.0 && !(1e-6..1e15).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        x.to_string()
    }
}

/// `x` with at most 6 decimals and no trailing zeros, for differences in messages (`0.2`, not
/// `0.19999999999999929`); in exponent form from 1e15.
fn short_number(x: f64) -> String {
    if x.is_finite() && x.abs() >= 1e15 {
        return format!("{x:e}");
    }
    let s = format!("{x:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

fn invalid(file: &str, place: Place, message: impl Into<String>) -> FormatError {
    FormatError::Invalid {
        file: file.to_string(),
        place,
        message: message.into(),
    }
}

fn io_error(file: &str) -> impl FnOnce(io::Error) -> FormatError + '_ {
    move |source| FormatError::Io {
        file: file.to_string(),
        source,
    }
}

/// The name errors use for a file: the path as given.
fn display_name(path: &Path) -> String {
    path.display().to_string()
}

/// The error for a `serde_json` failure, placed at its line and column.
fn json_error(file: &str, e: &serde_json::Error) -> FormatError {
    let message = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    let message = message
        .strip_suffix(&suffix)
        .unwrap_or(&message)
        .to_string();
    let place = if e.line() == 0 {
        Place::field("(document)")
    } else {
        Place::line_column(e.line() as u64, &e.column().to_string())
    };
    invalid(file, place, message)
}

/// Reads until `buf` is full or the reader ends; returns the number of bytes read.
fn read_full(r: &mut dyn Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// Size of one block read of a binary record area.
const BLOCK_TARGET_BYTES: usize = 4 << 20;

/// Fixed-size records from a stream, read in large blocks, tracking byte offsets and detecting
/// a trailing partial record. Shared by the LMR, SBET and SMRMSG readers.
struct BlockReader<'a> {
    name: String,
    reader: Box<dyn Read + Send + 'a>,
    record_bytes: usize,
    area_start_bytes: u64,
    next_offset_bytes: u64,
    record_count: Option<u64>,
    remaining_records: Option<u64>,
    buf: Vec<u8>,
    at_end: bool,
    pending: Option<FormatError>,
}

impl<'a> BlockReader<'a> {
    /// `total_bytes` is the size of the whole stream (header included) when known: then a record
    /// area that is not a multiple of the record is rejected here, before any record is read.
    fn new(
        name: &str,
        reader: Box<dyn Read + Send + 'a>,
        record_bytes: usize,
        area_start_bytes: u64,
        total_bytes: Option<u64>,
    ) -> Result<Self, FormatError> {
        let mut record_count = None;
        if let Some(total_bytes) = total_bytes {
            let area_bytes = total_bytes.saturating_sub(area_start_bytes);
            let trailing_bytes = area_bytes % record_bytes as u64;
            if trailing_bytes != 0 {
                return Err(partial_record(
                    name,
                    record_bytes,
                    area_start_bytes,
                    total_bytes - trailing_bytes,
                    trailing_bytes,
                ));
            }
            record_count = Some(area_bytes / record_bytes as u64);
        }
        Ok(BlockReader {
            name: name.to_string(),
            reader,
            record_bytes,
            area_start_bytes,
            next_offset_bytes: area_start_bytes,
            record_count,
            remaining_records: record_count,
            buf: Vec::new(),
            at_end: false,
            pending: None,
        })
    }

    /// Reads the next block of at most `max_records` whole records. Returns the byte offset of
    /// its first record and its bytes, empty at the end of the stream.
    fn next_block(&mut self, max_records: usize) -> Result<(u64, &[u8]), FormatError> {
        if let Some(e) = self.pending.take() {
            return Err(e);
        }
        let offset_bytes = self.next_offset_bytes;
        if self.at_end || max_records == 0 {
            return Ok((offset_bytes, &[]));
        }
        let mut n = max_records.min((BLOCK_TARGET_BYTES / self.record_bytes).max(1));
        if let Some(remaining) = self.remaining_records {
            n = n.min(usize::try_from(remaining).unwrap_or(usize::MAX));
        }
        let want_bytes = n * self.record_bytes;
        self.buf.resize(want_bytes, 0);
        let got_bytes = read_full(&mut self.reader, &mut self.buf[..want_bytes])
            .map_err(io_error(&self.name))?;
        let whole_bytes = got_bytes - got_bytes % self.record_bytes;
        if got_bytes < want_bytes {
            self.at_end = true;
            let end_bytes = offset_bytes + got_bytes as u64;
            if got_bytes != whole_bytes {
                self.pending = Some(partial_record(
                    &self.name,
                    self.record_bytes,
                    self.area_start_bytes,
                    offset_bytes + whole_bytes as u64,
                    (got_bytes - whole_bytes) as u64,
                ));
            } else if let Some(count) = self.record_count {
                let expected_bytes = self.area_start_bytes + count * self.record_bytes as u64;
                self.pending = Some(invalid(
                    &self.name,
                    Place::byte(end_bytes),
                    format!("the data ends here, before the {expected_bytes} bytes announced"),
                ));
            }
        }
        if whole_bytes == 0
            && let Some(e) = self.pending.take()
        {
            return Err(e);
        }
        let whole_records = (whole_bytes / self.record_bytes) as u64;
        if let Some(remaining) = self.remaining_records.as_mut() {
            *remaining -= whole_records.min(*remaining);
            if *remaining == 0 {
                self.at_end = true;
            }
        }
        self.next_offset_bytes += whole_bytes as u64;
        Ok((offset_bytes, &self.buf[..whole_bytes]))
    }
}

fn partial_record(
    file: &str,
    record_bytes: usize,
    area_start_bytes: u64,
    offset_bytes: u64,
    trailing_bytes: u64,
) -> FormatError {
    FormatError::PartialRecord {
        file: file.to_string(),
        area: if area_start_bytes == 0 {
            "size"
        } else {
            "record area"
        },
        size_bytes: offset_bytes + trailing_bytes - area_start_bytes,
        record_bytes,
        trailing_bytes,
        offset_bytes,
    }
}

/// Little-endian `f64` at byte `at` of a record.
fn f64_at<const N: usize>(record: &[u8; N], at: usize) -> f64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&record[at..at + 8]);
    f64::from_le_bytes(b)
}

/// `N` little-endian `f64`s from a record of `8 * N` bytes (SBET, SMRMSG).
fn f64s_from_le<const N: usize, const B: usize>(record: &[u8; B]) -> [f64; N] {
    const { assert!(B == 8 * N) };
    let mut values = [0.0; N];
    for (i, v) in values.iter_mut().enumerate() {
        *v = f64_at(record, 8 * i);
    }
    values
}

/// The inverse of [`f64s_from_le`].
fn f64s_to_le<const N: usize, const B: usize>(values: &[f64; N]) -> [u8; B] {
    const { assert!(B == 8 * N) };
    let mut record = [0u8; B];
    for (chunk, v) in record.chunks_exact_mut(8).zip(values) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
    record
}

/// `<path>.partial`, the name a writer uses until `finish()`.
fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

/// A file written as `<path>.partial` and renamed to `<path>` by [`PartialFile::finish`];
/// removed if dropped unfinished.
struct PartialFile {
    name: String,
    final_path: PathBuf,
    partial_path: PathBuf,
    file: Option<File>,
    finished: bool,
}

impl PartialFile {
    fn create(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let partial_path = partial_path(path);
        let file = File::create(&partial_path).map_err(io_error(&name))?;
        Ok(PartialFile {
            name,
            final_path: path.to_path_buf(),
            partial_path,
            file: Some(file),
            finished: false,
        })
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), FormatError> {
        match self.file.as_mut() {
            Some(file) => file.write_all(bytes).map_err(io_error(&self.name)),
            None => Err(invalid(
                &self.name,
                Place::byte(0),
                "write after the file was finished",
            )),
        }
    }

    fn finish(mut self) -> Result<(), FormatError> {
        if let Some(file) = self.file.take() {
            file.sync_all().map_err(io_error(&self.name))?;
        }
        std::fs::rename(&self.partial_path, &self.final_path).map_err(io_error(&self.name))?;
        self.finished = true;
        Ok(())
    }
}

impl Drop for PartialFile {
    fn drop(&mut self) {
        if !self.finished {
            self.file = None;
            // Best effort: the error that made us drop the writer is the one to report.
            let _ = std::fs::remove_file(&self.partial_path);
        }
    }
}

#[cfg(test)]
mod test_support {
    use std::path::{Path, PathBuf};
    use std::sync::atomic::{AtomicU64, Ordering};

    /// A file of the project's test data, `tests/data/<rel>` of the crate being tested.
    pub fn test_data(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data")
            .join(rel)
    }

    /// A path in the system's temporary directory that no other test uses.
    pub fn temp_path(name: &str) -> PathBuf {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir().join(format!(
            "lidarmill-formats-{}-{n}-{name}",
            std::process::id()
        ))
    }

    /// Writes `bytes` to a fresh temporary file and returns its path.
    pub fn temp_file(name: &str, bytes: &[u8]) -> PathBuf {
        let path = temp_path(name);
        if let Err(e) = std::fs::write(&path, bytes) {
            panic!("cannot write {}: {e}", path.display());
        }
        path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_numbers_drop_float_noise_and_trailing_zeros() {
        assert_eq!(short_number(10.7 - 10.5), "0.2");
        assert_eq!(short_number(1.0), "1");
        assert_eq!(short_number(0.0012346), "0.001235");
        assert_eq!(short_number(-0.0000001), "0");
    }

    #[test]
    fn garbage_numbers_in_messages_take_the_exponent_form() {
        assert_eq!(
            readable_number(-4.161495263808408e160),
            "-4.161495263808408e160"
        );
        assert_eq!(readable_number(5e-324), "5e-324");
        assert_eq!(readable_number(151631.002836071), "151631.002836071");
        assert_eq!(readable_number(-0.01), "-0.01");
        assert_eq!(readable_number(0.0), "0");
        assert_eq!(readable_number(f64::NAN), "NaN");
        assert_eq!(short_number(3e200), "3e200");
        let e = FormatError::OutOfRange {
            file: "f.sbet".into(),
            place: Place::byte_field(136, "lat_rad"),
            value: -4.161495263808408e160,
            allowed: "[-pi/2, pi/2] rad".into(),
        };
        assert_eq!(
            e.to_string(),
            "f.sbet: byte 136, lat_rad: -4.161495263808408e160 is outside [-pi/2, pi/2] rad"
        );
    }

    #[test]
    fn places_read_as_byte_line_or_field() {
        assert_eq!(Place::byte(12).to_string(), "byte 12");
        assert_eq!(
            Place::byte_field(136, "lat_rad").to_string(),
            "byte 136, lat_rad"
        );
        assert_eq!(Place::line(7).to_string(), "line 7");
        assert_eq!(
            Place::line_column(7, "range_m").to_string(),
            "line 7, column range_m"
        );
        assert_eq!(
            Place::field("scanner.fov_deg").to_string(),
            "scanner.fov_deg"
        );
    }

    #[test]
    fn readers_and_writers_can_move_to_another_thread() {
        fn assert_send<T: Send>() {}
        assert_send::<lmr::PulseReader>();
        assert_send::<lmr::LmrWriter>();
        assert_send::<sbet::SbetReader>();
        assert_send::<sbet::SbetWriter>();
        assert_send::<smrmsg::SmrmsgReader>();
        assert_send::<smrmsg::SmrmsgWriter>();
        assert_send::<FormatError>();
    }

    #[test]
    fn a_partial_file_is_renamed_on_finish_and_removed_when_dropped() {
        let path = test_support::temp_path("partial.bin");
        let mut f = PartialFile::create(&path).unwrap();
        f.write_all(b"abc").unwrap();
        assert!(partial_path(&path).exists());
        assert!(!path.exists());
        f.finish().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"abc");
        assert!(!partial_path(&path).exists());
        std::fs::remove_file(&path).unwrap();

        let dropped = test_support::temp_path("dropped.bin");
        let f = PartialFile::create(&dropped).unwrap();
        drop(f);
        assert!(!partial_path(&dropped).exists());
        assert!(!dropped.exists());
    }
}
