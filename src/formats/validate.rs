//! Validation of an uploaded file by its kind, in one pass over its bytes.
//!
//! [`validate_stream`] reads a file once, in order, from any [`Read`] (an upload body as it
//! arrives: not seekable, of unknown size), checks it with the reader the jobs later use on it,
//! so that what validates here reads there, and returns a JSON summary of what it holds. Memory
//! stays bounded whatever the size: the streamed kinds go through their reader chunk by chunk
//! into reused buffers; the two kinds parsed whole are refused over [`FileKind::max_bytes`].
//!
//! Within a kind the form is told by the bytes, never by the name: a scan starting `LASF` is
//! LAS or LAZ, one starting with the CSD signature Optech CSD, anything else `.lmr` (binary or
//! CSV, whose reader names what is wrong); a trajectory whose first 4 KiB are text
//! ([`super::trajectory_file::is_text`]) is a text export, else an SBET; an accuracy file
//! starting with the POQ id is a RIEGL POQ, else an SMRMSG.
//!
//! | kind | file | read by | summary, besides `kind` and `bytes` (the file's size) |
//! |---|---|---|---|
//! | `scan` | raw pulses of one strip, binary `.lmr` or CSV | [`PulseReader`] | `format` (`"lmr"` or `"csv"`), `strip`, `sensor`?, `time_system`, `gps_week`?, `pulses`, `returns` (pulses with a return), `time_span_s` `[earliest, latest]` in the header's time system |
//! | `scan` | Optech CSD | [`CsdReader`] | `format` `"csd"`, `strip` (the file's stem), `vendor`, `software_version`, `format_version`, `time_system` `"gps_sow"`, `gps_week`, `pulses` (records), `returns` (records with an echo), `echoes`, `time_span_s`, `boresight_rad` (roll, pitch, heading: misalignment plus IMU mounting angles) |
//! | `scan` | delivered LAS/LAZ line | [`LasLineReader`] | `format` (`"las"` or `"laz"`), `version`, `point_format`, `points`, `compressed`, `time_base` (`adjusted_standard` or `week_seconds`), `gps_week`? (adjusted time: the week of the first point), `time_span_s` in the time base, `time_sorted`, `point_source_ids` (each value met, ascending), `strip` (the line id jobs use), `crs` (its description), `crs_epsg`?, `bounds_m` (`[[min E, N, h], [max E, N, h]]` of the points, metres), `extra_bytes`, `vlrs`, `evlrs`, `generating_software` |
//! | `trajectory` | Applanix SBET | [`super::sbet::SbetReader`] | `format` `"sbet"`, `records`, `start_s`, `end_s` (GPS seconds of week), `rate_hz`, `gaps` |
//! | `trajectory` | trajectory text export | [`TrajTextReader`] with [`ValidateOptions::trajectory_text`] | `format` `"text"`, the same as an SBET (times as the reader gives them: GPS seconds of week), `gps_week`?, `layout` (what the reader understood: [`TextLayout`]) |
//! | `trajectory_accuracy` | Applanix SMRMSG | [`super::smrmsg::SmrmsgReader`] | `format` `"smrmsg"`, the same as an SBET |
//! | `trajectory_accuracy` | RIEGL POQ | [`PoqReader`] | `format` `"poq"`, the same, and `header` (version and the intervals it states) |
//! | `gnss_base` | RINEX 2, 3, 4 observations, CRINEX 1, 3, each plain or gzip | [`RinexScanner`] | `version`, `crinex_version`?, `gzip`, `satellite_system`, `systems`?, `marker`, `marker_number`?, `receiver`?, `antenna`?, `approx_position_xyz_m` (ECEF, null when absent), `time_system`, `first_epoch`, `last_epoch` (ISO calendar times in that system), `interval_s`, `interval_from_header`, `epochs`, `events` |
//! | `checkpoints` | check point CSV `id,x,y,z` | [`super::checkpoints::parse_checkpoints_csv`] | `points` |
//! | `targets` | calibration targets GeoJSON | [`parse_targets`] | `features`, `by_type` (a count per target kind, zeros included) |
//!
//! A key marked `?` is left out when the file does not give it.
//!
//! - **Spacing.** `rate_hz` is `1 / median spacing` of consecutive records (null for a single
//!   record); a RINEX file's `interval_s` is its `INTERVAL` line, else the median spacing of its
//!   observation epochs (`interval_from_header` says which). The median is taken from a histogram
//!   of the spacings with logarithmic bins [`SPACING_BIN_RELATIVE`] (0.1 %) wide, so that memory
//!   does not grow with the number of records: it is the mean of the spacings in the median's bin,
//!   within 0.1 % of the exact median, and exact when those spacings are equal, as a regular
//!   rate gives.
//! - **Gaps.** `gaps` is `{threshold_s, count, listed}`: the spacings longer than `threshold_s`,
//!   how many, and the first [`MAX_LISTED_GAPS`] (20) as `{from_s, to_s, duration_s}`. The
//!   threshold is the trajectory's [`crate::trajectory::MAX_GAP_S`] (0.1 s, a pulse inside has no
//!   pose) for a trajectory, [`ACCURACY_GAP_S`] (2 s) for an accuracy file, whose records come at
//!   1 Hz in the files at hand (so every spacing is over 0.1 s).
//! - **Rules.** Those of each reader (see its module), and these: a file of 0 bytes is refused for
//!   every kind, and so is a file holding nothing a job can use: a scan with no pulse or point, a
//!   RINEX file with no observation epoch, a check point file with no point, a targets file with
//!   no feature. A trajectory's or an accuracy file's times must strictly increase, as their
//!   readers require (a repeated time would make the interpolation divide by zero).
//! - **Delivered lines** are refused as the jobs would refuse them: a point format without GPS
//!   time, a truncated file, a non-finite GPS time, no CRS (unless [`ValidateOptions::las_crs`]
//!   gives one: the service's flight CRS when it is an EPSG code), or a CRS whose heights are
//!   orthometric (uploads take no geoid).
//!
//! **A LAS/LAZ scan is checked in two steps.** A stream cannot be read as LAZ (the decompressor
//! seeks to the chunk table at the file's end), so [`validate_stream`] checks the header in the
//! stream, its VLRs included: the signature, the version, a point format with GPS time, the
//! record length, and the CRS when the VLRs hold it (a LAS 1.4 file with EVLRs may keep it
//! there: then it waits for the second step). It answers [`StreamCheck::LasHeader`], and the
//! caller, once the stream is on disk, reads the whole file with [`validate_las_file`] before
//! keeping it. [`validate_file`] does both.
//!
//! An error is a [`FormatError`] whose message starts with the file's name as given (the
//! upload's name) and the place of the fault: the byte offset in a binary file (of the record,
//! for a record's fault), the 1-based line in a text file (of the decompressed text for a gzip
//! RINEX), the JSON path of a GeoJSON field, the 0-based point of a LAS file. On success the
//! stream has been read to its end; on an error the reading stops where the fault is.

use std::collections::BTreeMap;
use std::fmt;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Cursor, Read};
use std::path::Path;

use serde::Serialize;
use serde_json::Value;

use super::checkpoints::parse_checkpoints_csv;
use super::csd::{CSD_SIGNATURE, CsdReader, CsdRecord};
use super::las_crs::{LasCrs, VerticalDatum, crs_of_las};
use super::las_lines::{LasLineHeader, LasLineReader, LasTimeBase, RecordLayout, line_header};
use super::lmr::{LmrForm, Pulse, PulseReader};
use super::poq::{POQ_ID, PoqHeader, PoqReader, PoqRecord};
use super::records::{F64Record, RecordReader};
use super::rinex::{EpochKind, RinexScanner, RinexTime};
use super::sbet::SbetRecord;
use super::smrmsg::SmrmsgRecord;
use super::targets::{TARGET_KINDS, TargetFeature, parse_targets};
use super::trajectory_file::{TEXT_SAMPLE_BYTES, is_text};
use super::trajtext::{TextLayout, TrajTextOptions, TrajTextReader};
use super::{FormatError, Place, invalid, io_error, read_full};
use crate::formats::las::{ADJUSTED_GPS_OFFSET_S, GPS_WEEK_S};
use crate::geodesy::crs::EpsgCode;
use crate::trajectory::TrajectorySample;

/// Largest check point CSV accepted: 256 MiB, read whole in memory, where the points take about
/// twice the text (measured on a million points): under 800 MiB at the limit.
pub const CHECKPOINTS_MAX_BYTES: u64 = 256 << 20;

/// Largest targets GeoJSON accepted: 64 MiB, read whole in memory, where its JSON tree takes
/// about eight times the text (measured on polygons of 50 vertices): about 600 MiB at the limit,
/// where 256 MiB would take over 2 GiB.
pub const TARGETS_MAX_BYTES: u64 = 64 << 20;

/// Largest LAS header with its VLRs (the bytes before the points) read from a stream: 64 MiB.
/// Delivered lines keep a few KiB there.
pub const LAS_HEADER_MAX_BYTES: u64 = 64 << 20;

/// Gaps listed in a trajectory summary; the rest are counted.
pub const MAX_LISTED_GAPS: usize = 20;

/// A spacing longer than this (s) is a gap of an accuracy file (SMRMSG, POQ): more than one
/// record missing at 1 Hz, the rate of the simulator's SMRMSG and of the real SMRMSG and POQ in
/// `tests/data`.
pub const ACCURACY_GAP_S: f64 = 2.0;

/// Relative width of a bin of the spacing histogram: the median spacing is known to this fraction.
pub const SPACING_BIN_RELATIVE: f64 = 1e-3;

/// Spacings are clamped to this interval (s) before binning, which bounds the histogram to
/// 41,500 bins whatever the file holds.
const SPACING_RANGE_S: [f64; 2] = [1e-9, 1e9];

/// Records per chunk read (1 MiB of pulses, 4.4 MiB of SBET records).
const CHUNK_RECORDS: usize = 1 << 15;

/// LAS points per chunk read.
const LAS_CHUNK_POINTS: usize = 1 << 18;

/// Buffer between the stream and the readers. Block reads of binary records, larger, bypass it.
const STREAM_BUFFER_BYTES: usize = 1 << 16;

/// What an uploaded file is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FileKind {
    /// The pulses of one strip: raw pulses (`.lmr` binary or its CSV form, [`super::lmr`]),
    /// Optech CSD ([`super::csd`]) or a delivered LAS/LAZ line ([`super::las_lines`]).
    Scan,
    /// Applanix SBET ([`super::sbet`]) or a trajectory text export ([`super::trajtext`]).
    Trajectory,
    /// The trajectory's accuracy: Applanix SMRMSG ([`super::smrmsg`]) or RIEGL POQ
    /// ([`super::poq`]).
    TrajectoryAccuracy,
    /// GNSS observations of the base station: RINEX 2 to 4, CRINEX, gzip ([`super::rinex`]).
    GnssBase,
    /// Surveyed check points, CSV `id,x,y,z` ([`super::checkpoints`]).
    Checkpoints,
    /// Calibration targets, GeoJSON ([`super::targets`]).
    Targets,
}

impl FileKind {
    pub const ALL: [FileKind; 6] = [
        FileKind::Scan,
        FileKind::Trajectory,
        FileKind::TrajectoryAccuracy,
        FileKind::GnssBase,
        FileKind::Checkpoints,
        FileKind::Targets,
    ];

    /// The kind named `s` as [`FileKind::as_str`] spells it, `None` for any other name.
    ///
    /// ```
    /// # use lidarmill::formats::validate::FileKind;
    /// assert_eq!(FileKind::parse("gnss_base"), Some(FileKind::GnssBase));
    /// assert_eq!(FileKind::parse("las"), None);
    /// ```
    pub fn parse(s: &str) -> Option<FileKind> {
        FileKind::ALL.into_iter().find(|k| k.as_str() == s)
    }

    /// `"scan"`, `"trajectory"`, `"trajectory_accuracy"`, `"gnss_base"`, `"checkpoints"` or
    /// `"targets"`, as serde spells it.
    pub fn as_str(self) -> &'static str {
        match self {
            FileKind::Scan => "scan",
            FileKind::Trajectory => "trajectory",
            FileKind::TrajectoryAccuracy => "trajectory_accuracy",
            FileKind::GnssBase => "gnss_base",
            FileKind::Checkpoints => "checkpoints",
            FileKind::Targets => "targets",
        }
    }

    /// Largest accepted size in bytes for the kinds parsed whole in memory
    /// ([`CHECKPOINTS_MAX_BYTES`], [`TARGETS_MAX_BYTES`]), `None` for the streamed kinds.
    pub fn max_bytes(self) -> Option<u64> {
        match self {
            FileKind::Checkpoints => Some(CHECKPOINTS_MAX_BYTES),
            FileKind::Targets => Some(TARGETS_MAX_BYTES),
            FileKind::Scan
            | FileKind::Trajectory
            | FileKind::TrajectoryAccuracy
            | FileKind::GnssBase => None,
        }
    }

    /// What a file of this kind is, for messages.
    fn describe(self) -> &'static str {
        match self {
            FileKind::Scan => "a scan file (.lmr binary or CSV, Optech CSD, LAS or LAZ)",
            FileKind::Trajectory => "a trajectory (Applanix SBET or a text export)",
            FileKind::TrajectoryAccuracy => {
                "a trajectory accuracy file (Applanix SMRMSG or RIEGL POQ)"
            }
            FileKind::GnssBase => "a RINEX observation file",
            FileKind::Checkpoints => "a check point CSV (id,x,y,z)",
            FileKind::Targets => "a targets GeoJSON",
        }
    }
}

impl fmt::Display for FileKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a file does not say of itself and a caller knows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ValidateOptions {
    /// How to read a trajectory text export (its column map, angle unit, time base, CRS); the
    /// header's columns when `None`. The service takes it from the upload's `columns`.
    pub trajectory_text: Option<TrajTextOptions>,
    /// The CRS of LAS/LAZ lines that carry none (the service: the flight's CRS when it is an
    /// EPSG code; the command line: `--las-crs`).
    pub las_crs: Option<EpsgCode>,
}

/// What one pass over a stream found.
#[derive(Clone, Debug, PartialEq)]
pub enum StreamCheck {
    /// The file is valid: its summary (the module's table).
    Complete(Value),
    /// A LAS/LAZ scan whose header (VLRs included) is valid: the summary of the header
    /// (`format`, `version`, `point_format`, `points`, `compressed`, `time_base`, `crs` or null
    /// when EVLRs may hold it, `kind`, `bytes`). The file, once on disk, must still pass
    /// [`validate_las_file`], which gives the summary to keep.
    LasHeader(Value),
}

impl StreamCheck {
    /// The summary, of the whole file or of the LAS header.
    pub fn summary(&self) -> &Value {
        match self {
            StreamCheck::Complete(s) | StreamCheck::LasHeader(s) => s,
        }
    }
}

/// A file's summary and its first and last record, each as JSON (null when the file has none
/// or the kind has no records), for `lidarmill info`.
#[derive(Clone, Debug, PartialEq)]
pub struct Examined {
    pub summary: Value,
    pub first: Value,
    pub last: Value,
}

/// Validates a whole stream as a file of `kind` and returns a JSON summary of what it holds (the
/// keys per kind are in the module's table). `file` is the name errors give (the upload's name,
/// e.g. `strip-01.lmr`), not a path; `options` say what the file cannot.
///
/// The stream is read once, in order, in bounded memory, and to its end when the file is valid;
/// on an error, reading stops at the fault. It must be `Send` because the readers are (the jobs
/// move them between threads). A LAS/LAZ scan gives [`StreamCheck::LasHeader`]: its points are
/// checked from the file by [`validate_las_file`].
///
/// # Errors
///
/// A [`FormatError`] naming `file` and the place of the first fault (byte offset, line, or JSON
/// field): an empty file, a file that is not of `kind`, a bad record, a file over
/// [`FileKind::max_bytes`], a file holding no data, or the stream's own read error.
///
/// ```
/// use lidarmill::formats::sbet::{SbetRecord, write_sbet_to};
/// use lidarmill::formats::validate::{FileKind, StreamCheck, validate_stream};
///
/// let records: Vec<SbetRecord> = (0..3)
///     .map(|i| SbetRecord { time_s: 1000.0 + 0.5 * i as f64, ..Default::default() })
///     .collect();
/// let mut bytes = Vec::new();
/// write_sbet_to(&mut bytes, &records)?;
/// let options = Default::default();
/// let checked = validate_stream(FileKind::Trajectory, "flight.sbet", &mut bytes.as_slice(), &options)?;
/// let StreamCheck::Complete(summary) = checked else { panic!("an SBET is checked whole") };
/// assert_eq!(summary["format"], "sbet");
/// assert_eq!(summary["records"], 3);
/// assert_eq!(summary["end_s"], 1001.0);
/// assert_eq!(summary["rate_hz"], 2.0);
///
/// let e = validate_stream(FileKind::Trajectory, "flight.sbet", &mut &bytes[..300], &options)
///     .unwrap_err();
/// assert_eq!(
///     e.to_string(),
///     "flight.sbet: size 300 bytes is not a multiple of the 136-byte record \
///      (trailing 28 bytes at byte 272)"
/// );
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn validate_stream(
    kind: FileKind,
    file: &str,
    reader: &mut (dyn Read + Send),
    options: &ValidateOptions,
) -> Result<StreamCheck, FormatError> {
    let checked = validate_with_limit(kind, file, reader, kind.max_bytes(), options)?;
    Ok(if checked.las_header_only {
        StreamCheck::LasHeader(checked.summary)
    } else {
        StreamCheck::Complete(checked.summary)
    })
}

/// Validates a file on disk as a file of `kind` (both steps for a LAS/LAZ scan) and returns its
/// summary; `file` is the name errors give. Errors: as [`validate_stream`] and
/// [`validate_las_file`].
///
/// ```
/// use lidarmill::formats::validate::{FileKind, validate_file};
///
/// let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/sbet/2-points.sbet");
/// let summary = validate_file(FileKind::Trajectory, path.as_ref(), "2-points.sbet", &Default::default())?;
/// assert_eq!(summary["records"], 2);
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub fn validate_file(
    kind: FileKind,
    path: &Path,
    file: &str,
    options: &ValidateOptions,
) -> Result<Value, FormatError> {
    examine_file(kind, path, file, options).map(|e| e.summary)
}

/// [`validate_file`] with the file's first and last record (pulse, point, trajectory or
/// accuracy record, RINEX epoch, check point, target), for `lidarmill info`.
pub fn examine_file(
    kind: FileKind,
    path: &Path,
    file: &str,
    options: &ValidateOptions,
) -> Result<Examined, FormatError> {
    // unbuffered here: the validator reads through its own buffer
    let mut f = File::open(path).map_err(io_error(file))?;
    if kind == FileKind::Scan {
        let mut head = [0u8; 4];
        let n = read_full(&mut f, &mut head).map_err(io_error(file))?;
        if head[..n] == *b"LASF" {
            // the whole file is read as LAS: the header's checks are the reader's
            return examine_las(path, file, options);
        }
        f = File::open(path).map_err(io_error(file))?;
    }
    let checked = validate_with_limit(kind, file, &mut f, kind.max_bytes(), options)?;
    Ok(Examined {
        summary: checked.summary,
        first: checked.first,
        last: checked.last,
    })
}

/// The second step of a LAS/LAZ scan: reads the whole file at `path` (decompressing a LAZ) with
/// the reader jobs use and returns its summary (the module's table); `file` is the name errors
/// give.
///
/// # Errors
///
/// Those of [`LasLineReader`] (a header the `las` crate refuses, a point format without GPS
/// time, a file shorter than its points, a LAZ chunk that does not decompress, each naming the
/// first point not read), a non-finite GPS time (naming the point), a file with no point, no CRS
/// (neither in the file nor [`ValidateOptions::las_crs`]) or one the CRS reader refuses, and
/// orthometric heights.
pub fn validate_las_file(
    path: &Path,
    file: &str,
    options: &ValidateOptions,
) -> Result<Value, FormatError> {
    examine_las(path, file, options).map(|e| e.summary)
}

/// What a validator found: the summary with `kind` and `bytes`, the first and last records.
struct Checked {
    summary: Value,
    first: Value,
    last: Value,
    /// A LAS/LAZ scan of which only the header was read.
    las_header_only: bool,
}

/// A summary and the records at both ends, before `kind` and `bytes` are added.
struct Found {
    summary: Value,
    ends: [Value; 2],
    las_header_only: bool,
}

impl Found {
    fn new(file: &str, summary: impl Serialize, ends: [Value; 2]) -> Result<Found, FormatError> {
        Ok(Found {
            summary: to_json(file, summary)?,
            ends,
            las_header_only: false,
        })
    }
}

/// [`validate_stream`] with the size limit of the kinds parsed whole given.
fn validate_with_limit(
    kind: FileKind,
    file: &str,
    reader: &mut (dyn Read + Send),
    max_bytes: Option<u64>,
    options: &ValidateOptions,
) -> Result<Checked, FormatError> {
    let mut input = BufReader::with_capacity(
        STREAM_BUFFER_BYTES,
        CountingReader {
            inner: reader,
            bytes: 0,
        },
    );
    if input.fill_buf().map_err(io_error(file))?.is_empty() {
        return Err(invalid(
            file,
            Place::byte(0),
            format!("the file is empty (0 bytes), not {}", kind.describe()),
        ));
    }
    let found = match kind {
        FileKind::Scan => validate_scan(file, &mut input, options)?,
        FileKind::Trajectory => validate_trajectory(file, &mut input, options)?,
        FileKind::TrajectoryAccuracy => validate_accuracy(file, &mut input)?,
        FileKind::GnssBase => validate_rinex(file, &mut input)?,
        FileKind::Checkpoints => {
            let text = read_whole(kind, file, &mut input, max_bytes)?;
            validate_checkpoints(file, &text)?
        }
        FileKind::Targets => {
            let text = read_whole(kind, file, &mut input, max_bytes)?;
            validate_targets(file, &text)?
        }
    };
    let bytes = read_to_end(file, &mut input, found.las_header_only)?;
    let mut summary = found.summary;
    if let Value::Object(map) = &mut summary {
        map.insert("kind".into(), kind.as_str().into());
        map.insert("bytes".into(), bytes.into());
    }
    let [first, last] = found.ends;
    Ok(Checked {
        summary,
        first,
        last,
        las_header_only: found.las_header_only,
    })
}

/// The stream, counting the bytes taken from it; an interrupted read is retried.
struct CountingReader<'r> {
    inner: &'r mut (dyn Read + Send),
    bytes: u64,
}

impl Read for CountingReader<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        loop {
            match self.inner.read(buf) {
                Ok(n) => {
                    self.bytes += n as u64;
                    return Ok(n);
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }
}

type Input<'r> = BufReader<CountingReader<'r>>;

/// Bytes the readers have consumed so far.
fn consumed_bytes(input: &Input<'_>) -> u64 {
    input.get_ref().bytes - input.buffer().len() as u64
}

/// Checks that a reader done with the file left nothing unread (`rest_is_data`: the rest is the
/// file's, as a LAS file's points after the header); returns the file's size.
fn read_to_end(file: &str, input: &mut Input<'_>, rest_is_data: bool) -> Result<u64, FormatError> {
    let end_bytes = consumed_bytes(input);
    let rest_bytes = io::copy(input, &mut io::sink()).map_err(io_error(file))?;
    if rest_bytes > 0 && !rest_is_data {
        return Err(invalid(
            file,
            Place::byte(end_bytes),
            format!("{rest_bytes} bytes follow the end of the data"),
        ));
    }
    Ok(end_bytes + rest_bytes)
}

fn to_json(file: &str, summary: impl Serialize) -> Result<Value, FormatError> {
    // only fails on a map with non-string keys, which no summary has
    serde_json::to_value(summary)
        .map_err(|e| invalid(file, Place::field("(summary)"), e.to_string()))
}

/// Up to `n` first bytes of the stream, taken from it (a reader gives them back with
/// `Cursor::new(head).chain(input)`).
fn read_head(file: &str, input: &mut Input<'_>, n: usize) -> Result<Vec<u8>, FormatError> {
    let mut head = vec![0u8; n];
    let got = read_full(input, &mut head).map_err(io_error(file))?;
    head.truncate(got);
    Ok(head)
}

/// The records at both ends of a stream of records, kept as they pass.
struct Ends<T> {
    first: Option<T>,
    last: Option<T>,
}

impl<T: Clone + Serialize> Ends<T> {
    fn new() -> Self {
        Ends {
            first: None,
            last: None,
        }
    }

    fn see(&mut self, chunk: &[T]) {
        if self.first.is_none() {
            self.first = chunk.first().cloned();
        }
        if let Some(last) = chunk.last() {
            self.last = Some(last.clone());
        }
    }

    fn to_json(&self) -> [Value; 2] {
        let json = |r: &Option<T>| {
            r.as_ref()
                .and_then(|r| serde_json::to_value(r).ok())
                .unwrap_or(Value::Null)
        };
        [json(&self.first), json(&self.last)]
    }
}

/// Inserts `pairs` into a JSON object.
fn with_keys(mut summary: Value, pairs: impl IntoIterator<Item = (&'static str, Value)>) -> Value {
    if let Value::Object(map) = &mut summary {
        for (k, v) in pairs {
            map.insert(k.into(), v);
        }
    }
    summary
}

/// The stem of an upload's name (`line_7` for `line_7.laz`), as jobs name strips by it.
fn file_stem(file: &str) -> String {
    Path::new(file)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| file.to_string())
}

// ---------------------------------------------------------------- scans

/// A scan of any form, told by its first bytes.
fn validate_scan(
    file: &str,
    input: &mut Input<'_>,
    options: &ValidateOptions,
) -> Result<Found, FormatError> {
    let head = read_head(file, input, 8)?;
    if head.starts_with(b"LASF") {
        return validate_las_header(file, &mut Cursor::new(head).chain(&mut *input), options);
    }
    if head.starts_with(&CSD_SIGNATURE) {
        return validate_csd(file, input, head);
    }
    validate_lmr(file, input, head)
}

#[derive(Serialize)]
struct LmrSummary {
    format: &'static str,
    strip: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    sensor: Option<String>,
    time_system: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    gps_week: Option<u32>,
    pulses: u64,
    /// Pulses with a return (flag bit 0 clear).
    returns: u64,
    /// Earliest and latest pulse time, in the header's time system (s).
    time_span_s: [f64; 2],
}

fn validate_lmr(file: &str, input: &mut Input<'_>, head: Vec<u8>) -> Result<Found, FormatError> {
    let mut reader =
        PulseReader::from_reader(file, Box::new(Cursor::new(head).chain(&mut *input)), None)?;
    let mut chunk = Vec::new();
    let mut returns = 0u64;
    let mut time_span_s = [f64::INFINITY, f64::NEG_INFINITY];
    let mut ends = Ends::<Pulse>::new();
    while reader.read_chunk(&mut chunk, CHUNK_RECORDS)? > 0 {
        for pulse in &chunk {
            returns += u64::from(pulse.has_return());
            time_span_s = [
                time_span_s[0].min(pulse.time_s),
                time_span_s[1].max(pulse.time_s),
            ];
        }
        ends.see(&chunk);
    }
    let header = reader.header().clone();
    let form = reader.form();
    let pulses = reader.pulses_read();
    drop(reader);
    if pulses == 0 {
        return Err(invalid(
            file,
            Place::byte(consumed_bytes(input)),
            "the file ends after its header, with no pulse",
        ));
    }
    let summary = LmrSummary {
        format: match form {
            LmrForm::Binary => "lmr",
            LmrForm::Csv => "csv",
        },
        strip: header.strip,
        sensor: header.sensor,
        time_system: header.time_system.as_str(),
        gps_week: header.gps_week,
        pulses,
        returns,
        time_span_s,
    };
    Found::new(file, summary, ends.to_json())
}

#[derive(Serialize)]
struct CsdSummary {
    format: &'static str,
    strip: String,
    vendor: String,
    software_version: String,
    /// As the header writes it (`5.201`).
    format_version: String,
    time_system: &'static str,
    gps_week: u16,
    /// Records: one per pulse.
    pulses: u64,
    /// Pulses with at least one echo.
    returns: u64,
    /// Distinct echoes of all pulses (the pulses jobs read).
    echoes: u64,
    /// Earliest and latest pulse time, GPS seconds of week (s).
    time_span_s: [f64; 2],
    /// Roll, pitch, heading: misalignment plus IMU mounting angles (rad).
    boresight_rad: [f64; 3],
}

fn validate_csd(file: &str, input: &mut Input<'_>, head: Vec<u8>) -> Result<Found, FormatError> {
    let mut reader =
        CsdReader::from_reader(file, Box::new(Cursor::new(head).chain(&mut *input)), None)?;
    let h = reader.header().clone();
    let mut chunk = Vec::new();
    let (mut pulses, mut returns, mut echoes) = (0u64, 0u64, 0u64);
    let mut time_span_s = [f64::INFINITY, f64::NEG_INFINITY];
    let mut ends = Ends::<CsdRecord>::new();
    while reader.read_chunk(&mut chunk, CHUNK_RECORDS)? > 0 {
        for r in &chunk {
            let n = r.echo_count();
            returns += u64::from(n > 0);
            echoes += u64::from(n);
            time_span_s = [
                time_span_s[0].min(r.gps_time_s),
                time_span_s[1].max(r.gps_time_s),
            ];
        }
        pulses += chunk.len() as u64;
        ends.see(&chunk);
    }
    drop(reader);
    if pulses == 0 {
        return Err(invalid(
            file,
            Place::byte(u64::from(h.header_size_bytes)),
            "the file ends after its header, with no pulse record",
        ));
    }
    let summary = CsdSummary {
        format: "csd",
        strip: file_stem(file),
        vendor: h.vendor.clone(),
        software_version: h.software_version.clone(),
        format_version: h.format_version.to_string(),
        time_system: "gps_sow",
        gps_week: h.gps_week,
        pulses,
        returns,
        echoes,
        time_span_s,
        boresight_rad: h.boresight_rad(),
    };
    Found::new(file, summary, ends.to_json())
}

/// The CRS of a delivered line: the file's, else the one given, refused when its heights are
/// orthometric. `file` names the file in errors.
fn line_crs(
    header: &las::Header,
    file: &str,
    options: &ValidateOptions,
) -> Result<LasCrs, FormatError> {
    let crs = match crs_of_las(header, file)? {
        Some(crs) => crs,
        None => match options.las_crs {
            Some(code) => LasCrs::given(code, "given: the file names none")
                .map_err(|e| invalid(file, Place::field("CRS"), e.to_string()))?,
            None => {
                return Err(invalid(
                    file,
                    Place::field("VLRs"),
                    "no CRS record (no WKT VLR, no GeoTIFF keys): give the CRS as the flight's \
                     crs (EPSG:N) in the service, or with --las-crs EPSG:N on the command line",
                ));
            }
        },
    };
    if let VerticalDatum::Orthometric { name, .. } = &crs.vertical {
        return Err(invalid(
            file,
            Place::field("CRS"),
            format!(
                "heights are orthometric ({name}), but lidarmill works on ellipsoidal heights \
                 and an upload takes no geoid yet: deliver the lines with ellipsoidal heights \
                 (on the command line, --geoid converts them)"
            ),
        ));
    }
    Ok(crs)
}

#[derive(Serialize)]
struct LasHeaderSummary {
    format: &'static str,
    version: String,
    point_format: u8,
    points: u64,
    compressed: bool,
    time_base: LasTimeBase,
    /// The CRS's description; `None` when EVLRs (after the points) may hold the CRS.
    crs: Option<String>,
}

/// The header and VLRs of a LAS/LAZ file read from a stream (the first step of the module's
/// two): the `las` crate's header checks, a point format with GPS time, and the CRS when no
/// EVLR may hold it.
fn validate_las_header(
    file: &str,
    reader: &mut dyn Read,
    options: &ValidateOptions,
) -> Result<Found, FormatError> {
    let header_error = |e: las::Error| invalid(file, Place::field("header"), e.to_string());
    let raw = las::raw::Header::read_from(&mut *reader).map_err(header_error)?;
    let header_bytes = u64::from(raw.header_size);
    let points_at_bytes = u64::from(raw.offset_to_point_data);
    if points_at_bytes > LAS_HEADER_MAX_BYTES {
        return Err(invalid(
            file,
            Place::byte_field(96, "offset to point data"),
            format!(
                "{points_at_bytes} bytes of header and VLRs, more than the {LAS_HEADER_MAX_BYTES} \
                 read"
            ),
        ));
    }
    let vlr_count = raw.number_of_variable_length_records;
    let may_have_evlrs = raw.evlr.is_some_and(|e| e.number_of_evlrs > 0);
    let mut builder = las::Builder::new(raw).map_err(header_error)?;
    let mut at_bytes = header_bytes;
    for i in 0..vlr_count {
        let place = Place::byte_field(at_bytes, &format!("VLR {i}"));
        if at_bytes + 54 > points_at_bytes {
            return Err(invalid(
                file,
                place,
                format!(
                    "the header counts {vlr_count} VLRs, but VLR {i} would run past the point \
                     data at byte {points_at_bytes}"
                ),
            ));
        }
        let vlr = las::raw::Vlr::read_from(&mut *reader, false)
            .map(las::Vlr::new)
            .map_err(|e| invalid(file, place, e.to_string()))?;
        at_bytes += vlr.len(false) as u64;
        builder.vlrs.push(vlr);
    }
    if at_bytes > points_at_bytes {
        return Err(invalid(
            file,
            Place::byte_field(96, "offset to point data"),
            format!(
                "the VLRs end at byte {at_bytes}, past the point data at byte {points_at_bytes}"
            ),
        ));
    }
    let header = builder.into_header().map_err(header_error)?;
    let (line, _) = line_header(file, &header)?;
    let crs = if may_have_evlrs {
        None
    } else {
        Some(line_crs(&header, file, options)?.description)
    };
    let summary = LasHeaderSummary {
        format: if line.compressed { "laz" } else { "las" },
        version: line.version,
        point_format: line.point_format,
        points: line.points,
        compressed: line.compressed,
        time_base: line.time_base,
        crs,
    };
    Ok(Found {
        summary: to_json(file, summary)?,
        ends: [Value::Null, Value::Null],
        las_header_only: true,
    })
}

#[derive(Serialize)]
struct LasSummary {
    format: &'static str,
    version: String,
    point_format: u8,
    points: u64,
    compressed: bool,
    time_base: LasTimeBase,
    /// Adjusted standard GPS time: the GPS week of the first point.
    #[serde(skip_serializing_if = "Option::is_none")]
    gps_week: Option<u32>,
    /// Earliest and latest GPS time, in the file's time base (s).
    time_span_s: [f64; 2],
    time_sorted: bool,
    point_source_ids: Vec<u16>,
    strip: String,
    crs: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    crs_epsg: Option<u16>,
    /// `[[min easting, northing, height], [max ...]]` of the points (m).
    bounds_m: [[f64; 3]; 2],
    extra_bytes: u16,
    vlrs: usize,
    evlrs: usize,
    generating_software: String,
    kind: &'static str,
    bytes: u64,
}

/// One point of a delivered line, as `lidarmill info` shows it.
#[derive(Serialize)]
struct LasPoint {
    easting_m: f64,
    northing_m: f64,
    height_m: f64,
    gps_time_s: f64,
    intensity: u16,
    return_number: u8,
    number_of_returns: u8,
    scan_angle_deg: f64,
    point_source_id: u16,
}

/// Decodes the fields every point format shares.
struct PointDecoder<'h> {
    layout: RecordLayout,
    line: &'h LasLineHeader,
    horizontal_unit_m: f64,
    vertical_unit_m: f64,
}

impl PointDecoder<'_> {
    /// The point's coordinates in metres.
    fn coordinates_m(&self, xyz: [i32; 3]) -> [f64; 3] {
        let h = self.line;
        let unit = [
            self.horizontal_unit_m,
            self.horizontal_unit_m,
            self.vertical_unit_m,
        ];
        std::array::from_fn(|i| (f64::from(xyz[i]) * h.scale[i] + h.offset[i]) * unit[i])
    }

    fn point(&self, rec: &[u8]) -> LasPoint {
        let [easting_m, northing_m, height_m] = self.coordinates_m(self.layout.xyz_raw(rec));
        let (return_number, number_of_returns) = self.layout.returns(rec);
        LasPoint {
            easting_m,
            northing_m,
            height_m,
            gps_time_s: self.layout.gps_time_s(rec),
            intensity: self.layout.intensity(rec),
            return_number,
            number_of_returns,
            // the stored units (0.006 deg or whole degrees) to a readable decimal
            scan_angle_deg: (f64::from(self.layout.scan_angle_deg(rec)) * 1e4).round() / 1e4,
            point_source_id: self.layout.point_source_id(rec),
        }
    }
}

/// The second step of a LAS/LAZ scan (module docs), with the first and last point.
fn examine_las(
    path: &Path,
    file: &str,
    options: &ValidateOptions,
) -> Result<Examined, FormatError> {
    let size_bytes = std::fs::metadata(path).map_err(io_error(file))?.len();
    let mut reader = LasLineReader::open_named(path, file)?;
    let crs = line_crs(reader.header(), file, options)?;
    let line = reader.summary().clone();
    let layout = reader.layout();
    let len = layout.record_len;
    let mut chunk = reader.new_chunk();
    let mut span_s: Option<[f64; 2]> = None;
    let mut first_time_s: Option<f64> = None;
    let mut time_sorted = true;
    let mut previous_s = f64::NEG_INFINITY;
    let mut ids = std::collections::BTreeSet::new();
    let mut xyz_min = [i32::MAX; 3];
    let mut xyz_max = [i32::MIN; 3];
    let mut first: Option<Vec<u8>> = None;
    let mut last: Option<Vec<u8>> = None;
    loop {
        let start = reader.points_read();
        if reader.read_chunk(&mut chunk, LAS_CHUNK_POINTS)? == 0 {
            break;
        }
        let bytes = chunk.raw_bytes();
        for (k, rec) in bytes.chunks_exact(len).enumerate() {
            let t = layout.gps_time_s(rec);
            if !t.is_finite() {
                return Err(FormatError::NonFinite {
                    file: file.to_string(),
                    place: Place::field(&format!("point {}, GPS time", start + k as u64)),
                    value: t,
                });
            }
            first_time_s.get_or_insert(t);
            time_sorted &= t >= previous_s;
            previous_s = t;
            span_s = Some(match span_s {
                None => [t, t],
                Some([a, b]) => [a.min(t), b.max(t)],
            });
            ids.insert(layout.point_source_id(rec));
            let xyz = layout.xyz_raw(rec);
            for i in 0..3 {
                xyz_min[i] = xyz_min[i].min(xyz[i]);
                xyz_max[i] = xyz_max[i].max(xyz[i]);
            }
        }
        if first.is_none() {
            first = bytes.get(..len).map(<[u8]>::to_vec);
        }
        if let Some(rec) = bytes.chunks_exact(len).last() {
            last = Some(rec.to_vec());
        }
    }
    let points = reader.points_read();
    drop(reader);
    let (Some(span_s), Some(first_time_s)) = (span_s, first_time_s) else {
        return Err(invalid(
            file,
            Place::field("header"),
            "the line holds no point: nothing to georeference",
        ));
    };
    let decoder = PointDecoder {
        layout,
        line: &line,
        horizontal_unit_m: crs.horizontal_unit_m,
        vertical_unit_m: crs.vertical_unit_m,
    };
    let ids: Vec<u16> = ids.into_iter().collect();
    let strip = match ids.as_slice() {
        [id] if *id != 0 => id.to_string(),
        _ => file_stem(file),
    };
    let point_json = |rec: &Option<Vec<u8>>| {
        rec.as_deref()
            .and_then(|r| serde_json::to_value(decoder.point(r)).ok())
            .unwrap_or(Value::Null)
    };
    let ends = [point_json(&first), point_json(&last)];
    let summary = LasSummary {
        format: if line.compressed { "laz" } else { "las" },
        version: line.version.clone(),
        point_format: line.point_format,
        points,
        compressed: line.compressed,
        time_base: line.time_base,
        gps_week: match line.time_base {
            LasTimeBase::AdjustedStandard => Some(
                ((first_time_s + ADJUSTED_GPS_OFFSET_S) / GPS_WEEK_S)
                    .floor()
                    .max(0.0) as u32,
            ),
            LasTimeBase::WeekSeconds => None,
        },
        time_span_s: span_s,
        time_sorted,
        point_source_ids: ids,
        strip,
        crs_epsg: crs.crs.epsg().map(|c| c.0),
        crs: crs.description.clone(),
        bounds_m: [
            decoder.coordinates_m(xyz_min),
            decoder.coordinates_m(xyz_max),
        ],
        extra_bytes: line.extra_bytes,
        vlrs: line.vlrs,
        evlrs: line.evlrs,
        generating_software: line.generating_software.clone(),
        kind: FileKind::Scan.as_str(),
        bytes: size_bytes,
    };
    let [first, last] = ends;
    Ok(Examined {
        summary: to_json(file, summary)?,
        first,
        last,
    })
}

// ---------------------------------------------------------------- trajectories

#[derive(Serialize)]
struct RecordsSummary {
    records: u64,
    /// Time of the first record (s).
    start_s: f64,
    /// Time of the last record (s).
    end_s: f64,
    /// `1 / median spacing`; `None` with one record.
    rate_hz: Option<f64>,
    gaps: Gaps,
}

#[derive(Serialize)]
struct Gaps {
    threshold_s: f64,
    count: u64,
    /// The first [`MAX_LISTED_GAPS`].
    listed: Vec<Gap>,
}

#[derive(Serialize)]
struct Gap {
    /// Time of the record before the gap (s).
    from_s: f64,
    /// Time of the record after it (s).
    to_s: f64,
    duration_s: f64,
}

/// The times of a stream of records (strictly increasing, as the readers check), summarised as
/// they pass: count, span, median spacing, gaps.
struct TimeSeries {
    records: u64,
    span_s: Option<[f64; 2]>,
    spacing: SpacingMedian,
    gaps: Gaps,
}

impl TimeSeries {
    fn new(gap_threshold_s: f64) -> Self {
        TimeSeries {
            records: 0,
            span_s: None,
            spacing: SpacingMedian::default(),
            gaps: Gaps {
                threshold_s: gap_threshold_s,
                count: 0,
                listed: Vec::new(),
            },
        }
    }

    fn add(&mut self, time_s: f64) {
        if let Some([_, previous_s]) = self.span_s {
            let spacing_s = time_s - previous_s;
            self.spacing.add(spacing_s);
            if spacing_s > self.gaps.threshold_s {
                self.gaps.count += 1;
                if self.gaps.listed.len() < MAX_LISTED_GAPS {
                    self.gaps.listed.push(Gap {
                        from_s: previous_s,
                        to_s: time_s,
                        duration_s: spacing_s,
                    });
                }
            }
        }
        self.span_s = Some([self.span_s.map_or(time_s, |[start_s, _]| start_s), time_s]);
        self.records += 1;
    }

    /// The summary; a stream of no record is refused (a stream of 0 bytes is refused before,
    /// one shorter than a record is a partial record).
    fn finish(self, file: &str, format: &'static str) -> Result<Value, FormatError> {
        let Some([start_s, end_s]) = self.span_s else {
            return Err(invalid(file, Place::byte(0), "no record"));
        };
        let summary = RecordsSummary {
            records: self.records,
            start_s,
            end_s,
            rate_hz: self.spacing.median_s().map(|s| 1.0 / s),
            gaps: self.gaps,
        };
        Ok(with_keys(
            to_json(file, summary)?,
            [("format", format.into())],
        ))
    }
}

/// An SBET or SMRMSG: every record read and checked, the spacings summarised.
fn validate_records<'a, R: F64Record + Serialize>(
    file: &str,
    reader: Box<dyn Read + Send + 'a>,
    format: &'static str,
    gap_threshold_s: f64,
) -> Result<Found, FormatError> {
    let mut reader = RecordReader::<R>::from_reader(file, reader, None)?;
    let mut chunk = Vec::new();
    let mut series = TimeSeries::new(gap_threshold_s);
    let mut ends = Ends::<R>::new();
    while reader.read_chunk(&mut chunk, CHUNK_RECORDS)? > 0 {
        for record in &chunk {
            // the reader has checked the time (field 0) finite and after the previous one
            series.add(record.field(0));
        }
        ends.see(&chunk);
    }
    Ok(Found {
        summary: series.finish(file, format)?,
        ends: ends.to_json(),
        las_header_only: false,
    })
}

/// A trajectory: a text export when its first bytes are text, else an SBET.
fn validate_trajectory(
    file: &str,
    input: &mut Input<'_>,
    options: &ValidateOptions,
) -> Result<Found, FormatError> {
    let head = read_head(file, input, TEXT_SAMPLE_BYTES)?;
    let text = is_text(&head);
    let reader = Cursor::new(head).chain(&mut *input);
    if !text {
        return validate_records::<SbetRecord>(
            file,
            Box::new(reader),
            "sbet",
            crate::trajectory::MAX_GAP_S,
        );
    }
    let text_options = options.trajectory_text.clone().unwrap_or_default();
    let mut reader = TrajTextReader::from_reader(file, Box::new(reader), &text_options)?;
    let mut chunk = Vec::new();
    let mut series = TimeSeries::new(crate::trajectory::MAX_GAP_S);
    let mut ends = Ends::<TrajectorySample>::new();
    while reader.read_chunk(&mut chunk, CHUNK_RECORDS)? > 0 {
        for sample in &chunk {
            series.add(sample.time_s);
        }
        ends.see(&chunk);
    }
    let layout: TextLayout = reader.layout();
    drop(reader);
    let mut summary = series.finish(file, "text")?;
    if let Some(week) = layout.gps_week {
        summary = with_keys(summary, [("gps_week", week.into())]);
    }
    let summary = with_keys(summary, [("layout", to_json(file, layout)?)]);
    Ok(Found {
        summary,
        ends: ends.to_json(),
        las_header_only: false,
    })
}

/// A trajectory accuracy file: a RIEGL POQ when it starts like its id, else an SMRMSG.
fn validate_accuracy(file: &str, input: &mut Input<'_>) -> Result<Found, FormatError> {
    let head = read_head(file, input, POQ_ID.len())?;
    let poq = head.starts_with(b"RIEGL");
    let reader = Cursor::new(head).chain(&mut *input);
    if !poq {
        return validate_records::<SmrmsgRecord>(file, Box::new(reader), "smrmsg", ACCURACY_GAP_S);
    }
    let mut reader = PoqReader::from_reader(file, Box::new(reader), None)?;
    let header: PoqHeader = *reader.header();
    let mut chunk = Vec::new();
    let mut series = TimeSeries::new(ACCURACY_GAP_S);
    let mut ends = Ends::<PoqRecord>::new();
    while reader.read_chunk(&mut chunk, CHUNK_RECORDS)? > 0 {
        for record in &chunk {
            series.add(record.time_s);
        }
        ends.see(&chunk);
    }
    drop(reader);
    let summary = with_keys(
        series.finish(file, "poq")?,
        [("header", to_json(file, header)?)],
    );
    Ok(Found {
        summary,
        ends: ends.to_json(),
        las_header_only: false,
    })
}

/// The median of a stream of positive spacings in bounded memory: per logarithmic bin
/// [`SPACING_BIN_RELATIVE`] wide, the count and the mean of the spacings in it.
#[derive(Default)]
struct SpacingMedian {
    /// Bin `k` holds `[lo (1 + w)^k, lo (1 + w)^(k + 1))`, `lo = SPACING_RANGE_S[0]`.
    bins: BTreeMap<i32, SpacingBin>,
    count: u64,
}

/// The spacings of one bin: their mean is `first_s + sum of (spacing - first_s) / count`, which
/// is `first_s` exactly when they are all equal.
struct SpacingBin {
    count: u64,
    first_s: f64,
    sum_from_first_s: f64,
}

impl SpacingMedian {
    /// Adds a spacing (s); a spacing that is not positive and finite is ignored.
    fn add(&mut self, spacing_s: f64) {
        if spacing_s <= 0.0 || !spacing_s.is_finite() {
            return;
        }
        let [lo_s, hi_s] = SPACING_RANGE_S;
        let bin = ((spacing_s.clamp(lo_s, hi_s) / lo_s).ln() / SPACING_BIN_RELATIVE.ln_1p()).floor()
            as i32;
        let bin = self.bins.entry(bin).or_insert(SpacingBin {
            count: 0,
            first_s: spacing_s,
            sum_from_first_s: 0.0,
        });
        bin.count += 1;
        bin.sum_from_first_s += spacing_s - bin.first_s;
        self.count += 1;
    }

    /// The mean of the spacings in the bin of the (lower) median; `None` with no spacing.
    fn median_s(&self) -> Option<f64> {
        let rank = self.count.checked_sub(1)? / 2;
        let mut below = 0;
        for bin in self.bins.values() {
            below += bin.count;
            if below > rank {
                return Some(bin.first_s + bin.sum_from_first_s / bin.count as f64);
            }
        }
        None
    }
}

#[derive(Serialize)]
struct RinexSummary {
    version: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    crinex_version: Option<String>,
    gzip: bool,
    /// Satellite system letter of `RINEX VERSION / TYPE` (`G`, `R`, `E`, `M`, ...).
    satellite_system: String,
    /// The systems the header lists observation types for (RINEX 3 and 4).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    systems: Vec<String>,
    marker: String,
    #[serde(skip_serializing_if = "String::is_empty")]
    marker_number: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    receiver: Option<Receiver>,
    #[serde(skip_serializing_if = "Option::is_none")]
    antenna: Option<Antenna>,
    /// `APPROX POSITION XYZ`, ECEF (m).
    approx_position_xyz_m: Option<[f64; 3]>,
    time_system: String,
    first_epoch: String,
    last_epoch: String,
    interval_s: Option<f64>,
    interval_from_header: bool,
    /// Observation epochs (flags 0 and 1; flag 6 repeats an epoch).
    epochs: u64,
    /// Event records (flags 2 to 5).
    events: u64,
}

/// An observation epoch of a RINEX file, as `lidarmill info` shows it.
#[derive(Clone, Serialize)]
struct RinexEpoch {
    /// 1-based line of the epoch line (of the decompressed text).
    line: u64,
    /// ISO calendar time in the file's time system.
    time: String,
    /// Flag 1: a power failure before this epoch.
    power_failure: bool,
    satellites: usize,
}

#[derive(Serialize)]
struct Receiver {
    #[serde(rename = "type")]
    kind: String,
    number: String,
    version: String,
}

#[derive(Serialize)]
struct Antenna {
    #[serde(rename = "type")]
    kind: String,
    number: String,
    /// `ANTENNA: DELTA H/E/N`: height above the marker, east and north eccentricities (m).
    delta_hen_m: Option<[f64; 3]>,
}

fn validate_rinex(file: &str, input: &mut Input<'_>) -> Result<Found, FormatError> {
    let mut scanner = RinexScanner::from_reader(file, Box::new(&mut *input))?;
    let mut ends = Ends::<RinexEpoch>::new();
    let mut epochs = 0u64;
    let mut events = 0u64;
    let mut span: Option<[RinexTime; 2]> = None;
    let mut spacing = SpacingMedian::default();
    while let Some(e) = scanner.next_epoch()? {
        if e.kind.is_event() {
            events += 1;
            continue;
        }
        // a cycle slip record repeats an epoch; an observation epoch always has its time
        let (EpochKind::Ok | EpochKind::PowerFailure, Some(time)) = (e.kind, e.time) else {
            continue;
        };
        epochs += 1;
        ends.see(&[RinexEpoch {
            line: e.line,
            time: time.to_iso(),
            power_failure: e.kind == EpochKind::PowerFailure,
            satellites: e.count,
        }]);
        span = Some(match span {
            None => [time, time],
            Some([first, last]) => {
                spacing.add(time.gps_seconds() - last.gps_seconds());
                [first, time]
            }
        });
    }
    let h = scanner.header().clone();
    drop(scanner);
    let Some([first, last]) = span else {
        let after = if events > 0 {
            format!("with only {events} event records and no observation epoch")
        } else {
            "with no observation epoch".to_string()
        };
        return Err(invalid(
            file,
            Place::byte(consumed_bytes(input)),
            format!(
                "the file ends after its header ({} lines), {after}",
                h.lines
            ),
        ));
    };
    let (interval_s, interval_from_header) = match h.interval_s {
        Some(s) => (Some(s), true),
        None => (spacing.median_s(), false),
    };
    let receiver = [&h.receiver_type, &h.receiver_number, &h.receiver_version]
        .iter()
        .any(|s| !s.is_empty())
        .then(|| Receiver {
            kind: h.receiver_type.clone(),
            number: h.receiver_number.clone(),
            version: h.receiver_version.clone(),
        });
    let antenna = (!h.antenna_type.is_empty()
        || !h.antenna_number.is_empty()
        || h.antenna_delta_hen_m.is_some())
    .then(|| Antenna {
        kind: h.antenna_type.clone(),
        number: h.antenna_number.clone(),
        delta_hen_m: h.antenna_delta_hen_m,
    });
    let summary = RinexSummary {
        version: h.version,
        crinex_version: h.crinex_version,
        gzip: h.gzip,
        satellite_system: h.satellite_system,
        systems: h
            .observation_types
            .into_iter()
            .map(|(system, _)| system)
            .filter(|system| system != "*")
            .collect(),
        marker: h.marker_name,
        marker_number: h.marker_number,
        receiver,
        antenna,
        approx_position_xyz_m: h.approx_position_ecef_m,
        time_system: h.time_system,
        first_epoch: first.to_iso(),
        last_epoch: last.to_iso(),
        interval_s,
        interval_from_header,
        epochs,
        events,
    };
    Found::new(file, summary, ends.to_json())
}

/// The whole stream as text, refused over `max_bytes` (no limit: `None`).
fn read_whole(
    kind: FileKind,
    file: &str,
    input: &mut Input<'_>,
    max_bytes: Option<u64>,
) -> Result<String, FormatError> {
    let mut bytes = Vec::new();
    let limit_bytes = max_bytes.unwrap_or(u64::MAX);
    input
        .by_ref()
        .take(limit_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io_error(file))?;
    if bytes.len() as u64 > limit_bytes {
        return Err(invalid(
            file,
            Place::byte(limit_bytes),
            format!(
                "the file is larger than the {limit_bytes} bytes ({} MiB) accepted for {kind}, \
                 which are read whole in memory",
                limit_bytes >> 20
            ),
        ));
    }
    String::from_utf8(bytes).map_err(|e| {
        let at_bytes = e.utf8_error().valid_up_to();
        let line = 1 + e.as_bytes()[..at_bytes]
            .iter()
            .filter(|&&b| b == b'\n')
            .count() as u64;
        invalid(
            file,
            Place::line(line),
            format!("not UTF-8 text (at byte {at_bytes})"),
        )
    })
}

#[derive(Serialize)]
struct CheckpointsSummary {
    points: u64,
}

fn validate_checkpoints(file: &str, text: &str) -> Result<Found, FormatError> {
    let points = parse_checkpoints_csv(file, text)?;
    if points.is_empty() {
        return Err(invalid(
            file,
            Place::line(text.lines().count() as u64),
            "the file ends with no check point after the column line",
        ));
    }
    let mut ends = Ends::new();
    ends.see(&points);
    let summary = CheckpointsSummary {
        points: points.len() as u64,
    };
    Found::new(file, summary, ends.to_json())
}

#[derive(Serialize)]
struct TargetsSummary {
    features: u64,
    by_type: BTreeMap<&'static str, u64>,
}

/// A target as `lidarmill info` shows it.
#[derive(Clone, Serialize)]
struct TargetView {
    id: String,
    kind: String,
    /// Vertices of the outer ring.
    vertices: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    azimuth_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    length_m: Option<f64>,
}

impl From<&TargetFeature> for TargetView {
    fn from(f: &TargetFeature) -> Self {
        TargetView {
            id: f.id.clone(),
            kind: f.kind.clone(),
            vertices: f.ring_lon_lat_deg.len(),
            azimuth_deg: f.azimuth_deg,
            length_m: f.length_m,
        }
    }
}

fn validate_targets(file: &str, text: &str) -> Result<Found, FormatError> {
    let features = parse_targets(file, text)?;
    if features.is_empty() {
        return Err(invalid(
            file,
            Place::field("features"),
            "is empty: no target",
        ));
    }
    let mut by_type: BTreeMap<&'static str, u64> = TARGET_KINDS.iter().map(|&k| (k, 0)).collect();
    for f in &features {
        // parse_targets accepts only the kinds of TARGET_KINDS
        if let Some(n) = TARGET_KINDS
            .iter()
            .find(|&&k| k == f.kind)
            .and_then(|k| by_type.get_mut(k))
        {
            *n += 1;
        }
    }
    let mut ends = Ends::new();
    for end in [features.first(), features.last()].into_iter().flatten() {
        ends.see(&[TargetView::from(end)]);
    }
    let summary = TargetsSummary {
        features: features.len() as u64,
        by_type,
    };
    Found::new(file, summary, ends.to_json())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::lmr::{
        FLAG_NO_RETURN, LmrHeader, Pulse, TimeSystem, write_lmr_csv_to, write_lmr_to,
    };
    use crate::formats::sbet::write_sbet_to;

    /// The bytes of a file of the project's test data, `tests/data/<rel>`.
    macro_rules! test_data {
        ($rel:literal) => {{
            let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/", $rel);
            std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"))
        }};
    }

    fn validate(kind: FileKind, file: &str, bytes: &[u8]) -> Result<Value, FormatError> {
        validate_with(kind, file, bytes, &ValidateOptions::default())
    }

    /// The stream's summary (of the header alone for a LAS file).
    fn validate_with(
        kind: FileKind,
        file: &str,
        bytes: &[u8],
        options: &ValidateOptions,
    ) -> Result<Value, FormatError> {
        validate_stream(kind, file, &mut &bytes[..], options).map(|c| c.summary().clone())
    }

    fn summary(kind: FileKind, file: &str, bytes: &[u8]) -> Value {
        validate(kind, file, bytes).unwrap_or_else(|e| panic!("{e}"))
    }

    fn error(kind: FileKind, file: &str, bytes: &[u8]) -> String {
        match validate(kind, file, bytes) {
            Ok(summary) => panic!("{file} accepted as {kind}: {summary}"),
            Err(e) => e.to_string(),
        }
    }

    /// Returns 1 to 7 bytes per read, in a repeating pattern, and notes the end.
    struct ShortReads<'b> {
        bytes: &'b [u8],
        reads: usize,
        saw_end: bool,
    }

    impl<'b> ShortReads<'b> {
        fn new(bytes: &'b [u8]) -> Self {
            ShortReads {
                bytes,
                reads: 0,
                saw_end: false,
            }
        }
    }

    impl Read for ShortReads<'_> {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            let n = (1 + self.reads % 7).min(buf.len()).min(self.bytes.len());
            self.reads += 1;
            if n == 0 && !buf.is_empty() {
                self.saw_end = true;
            }
            buf[..n].copy_from_slice(&self.bytes[..n]);
            self.bytes = &self.bytes[n..];
            Ok(n)
        }
    }

    fn lmr_header() -> LmrHeader {
        LmrHeader {
            time_system: TimeSystem::GpsSow,
            gps_week: Some(2200),
            strip: "L1".to_string(),
            sensor: Some("Mars-LiDAR SN01".to_string()),
            extra: serde_json::Map::new(),
        }
    }

    /// `n` pulses 100 us apart from t = 1000 s, every 4th without return.
    fn pulses(n: usize) -> Vec<Pulse> {
        (0..n)
            .map(|i| {
                let no_return = i % 4 == 1;
                Pulse {
                    time_s: 1000.0 + i as f64 * 1e-4,
                    range_m: if no_return { f64::NAN } else { 80.0 },
                    scan_angle_rad: 0.1,
                    return_number: 1,
                    number_of_returns: 1,
                    flags: if no_return { FLAG_NO_RETURN } else { 0 },
                    ..Default::default()
                }
            })
            .collect()
    }

    fn lmr_bytes(pulses: &[Pulse]) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_lmr_to(&mut bytes, &lmr_header(), pulses).unwrap_or_else(|e| panic!("{e}"));
        bytes
    }

    fn sbet_at(times_s: &[f64]) -> Vec<u8> {
        let records: Vec<SbetRecord> = times_s
            .iter()
            .map(|&time_s| SbetRecord {
                time_s,
                lat_rad: 0.568,
                lon_rad: -2.04,
                alt_m: 107.7,
                ..Default::default()
            })
            .collect();
        let mut bytes = Vec::new();
        write_sbet_to(&mut bytes, &records).unwrap_or_else(|e| panic!("{e}"));
        bytes
    }

    fn headerless_map() -> TrajTextOptions {
        "time,lat,lon,h,roll,pitch,heading,wander,_"
            .parse()
            .unwrap_or_else(|e| panic!("{e}"))
    }

    fn with_las_crs(code: u16) -> ValidateOptions {
        ValidateOptions {
            las_crs: Some(EpsgCode(code)),
            ..ValidateOptions::default()
        }
    }

    /// A LAS (or, `compress`, LAZ) file of point format `format` written by the las crate:
    /// one point per `(easting_m, northing_m, height_m, gps_time_s, point_source_id)`.
    fn write_las(
        name: &str,
        version: (u8, u8),
        format: u8,
        vlrs: Vec<las::Vlr>,
        points: &[(f64, f64, f64, f64, u16)],
        compress: bool,
    ) -> std::path::PathBuf {
        let path = crate::formats::test_support::temp_path(name);
        let mut b = las::Builder::from(version);
        b.point_format = las::point::Format::new(format).unwrap_or_else(|e| panic!("{e}"));
        b.point_format.is_compressed = compress;
        b.vlrs = vlrs;
        b.transforms = las::Vector {
            x: las::Transform {
                scale: 0.001,
                offset: 500_000.0,
            },
            y: las::Transform {
                scale: 0.001,
                offset: 4_000_000.0,
            },
            z: las::Transform {
                scale: 0.001,
                offset: 0.0,
            },
        };
        let header = b.into_header().unwrap_or_else(|e| panic!("{e}"));
        let mut w = las::Writer::from_path(&path, header).unwrap_or_else(|e| panic!("{e}"));
        for &(x, y, z, t, id) in points {
            w.write_point(las::Point {
                x,
                y,
                z,
                gps_time: Some(t).filter(|_| format != 0 && format != 2),
                point_source_id: id,
                return_number: 1,
                number_of_returns: 1,
                ..Default::default()
            })
            .unwrap_or_else(|e| panic!("{e}"));
        }
        w.close().unwrap_or_else(|e| panic!("{e}"));
        path
    }

    /// GeoTIFF keys of EPSG:32611 (WGS 84 / UTM 11N) with NAVD88 heights (EPSG:5703).
    fn utm11_navd88_keys() -> Vec<las::Vlr> {
        let directory = [
            1, 1, 0, 3, 1024, 0, 1, 1, 3072, 0, 1, 32611, 4096, 0, 1, 5703,
        ];
        crate::formats::las_crs::geotiff_vlrs(&directory, &[], "")
    }

    fn file_summary(kind: FileKind, path: &Path, file: &str, options: &ValidateOptions) -> Value {
        validate_file(kind, path, file, options).unwrap_or_else(|e| panic!("{e}"))
    }

    fn file_error(kind: FileKind, path: &Path, file: &str, options: &ValidateOptions) -> String {
        match validate_file(kind, path, file, options) {
            Ok(s) => panic!("{file} accepted as {kind}: {s}"),
            Err(e) => e.to_string(),
        }
    }

    fn close(v: &Value, expected: f64, tolerance: f64) -> bool {
        v.as_f64()
            .is_some_and(|x| (x - expected).abs() <= tolerance)
    }

    const TARGETS: &str = r#"{"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"id": "roof-1", "kind": "gable_roof"},
         "geometry": {"type": "Polygon", "coordinates": [[[114.3, 30.5], [114.301, 30.5], [114.301, 30.501], [114.3, 30.5]]]}},
        {"type": "Feature", "properties": {"id": "roof-2", "kind": "gable_roof"},
         "geometry": {"type": "Polygon", "coordinates": [[[114.4, 30.5], [114.401, 30.5], [114.401, 30.501], [114.4, 30.5]]]}},
        {"type": "Feature", "properties": {"id": "pyr-1", "kind": "pyramid"},
         "geometry": {"type": "Polygon", "coordinates": [[[114.5, 30.5], [114.501, 30.5], [114.501, 30.501], [114.5, 30.5]]]}}
    ]}"#;

    const CHECKPOINTS: &str = "# survey of 2024-05-02\nid,x,y,z\ncp1,500000.1,4000000.2,101.3\n\ncp2,500100.0,4000050.0,99.9\ncp3,500200,4000100,98.5\n";

    #[test]
    fn file_kinds_read_and_print_as_their_snake_case_names_and_las_is_not_one() {
        for kind in FileKind::ALL {
            assert_eq!(FileKind::parse(kind.as_str()), Some(kind));
            assert_eq!(kind.to_string(), kind.as_str());
            let json = serde_json::to_value(kind).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(json, kind.as_str());
            let back: FileKind = serde_json::from_value(json).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(back, kind);
        }
        assert_eq!(
            FileKind::parse("trajectory_accuracy"),
            Some(FileKind::TrajectoryAccuracy)
        );
        for name in ["las", "laz", "Scan", "sbet", ""] {
            assert_eq!(FileKind::parse(name), None, "{name}");
        }
        assert_eq!(FileKind::Checkpoints.max_bytes(), Some(256 << 20));
        assert_eq!(FileKind::Targets.max_bytes(), Some(64 << 20));
        assert_eq!(FileKind::Scan.max_bytes(), None);
        assert_eq!(FileKind::GnssBase.max_bytes(), None);
    }

    #[test]
    fn a_scan_written_by_the_lmr_writer_validates_with_its_pulse_count() {
        let bytes = lmr_bytes(&pulses(100_000));
        let s = summary(FileKind::Scan, "strip-01.lmr", &bytes);
        assert_eq!(s["kind"], "scan");
        assert_eq!(s["format"], "lmr");
        assert_eq!(s["bytes"], bytes.len() as u64);
        assert_eq!(s["pulses"], 100_000);
        assert_eq!(s["returns"], 75_000);
        assert_eq!(s["strip"], "L1");
        assert_eq!(s["sensor"], "Mars-LiDAR SN01");
        assert_eq!(s["time_system"], "gps_sow");
        assert_eq!(s["gps_week"], 2200);
        assert_eq!(s["time_span_s"][0], 1000.0);
        assert_eq!(s["time_span_s"][1], 1000.0 + 99_999.0 * 1e-4);
    }

    #[test]
    fn a_csv_scan_validates_as_csv_and_leaves_out_what_its_header_does_not_give() {
        let header = LmrHeader {
            time_system: TimeSystem::GpsAdjusted,
            gps_week: None,
            sensor: None,
            ..lmr_header()
        };
        let mut bytes = Vec::new();
        write_lmr_csv_to(&mut bytes, &header, &pulses(10)).unwrap_or_else(|e| panic!("{e}"));
        let s = summary(FileKind::Scan, "strip-01.csv", &bytes);
        assert_eq!(s["format"], "csv");
        assert_eq!(
            (s["pulses"].as_u64(), s["returns"].as_u64()),
            (Some(10), Some(7))
        );
        assert_eq!(s["time_system"], "gps_adjusted");
        assert!(
            s.get("gps_week").is_none() && s.get("sensor").is_none(),
            "{s}"
        );
    }

    #[test]
    fn a_scan_truncated_mid_record_is_rejected_with_the_offset_of_the_partial_record() {
        let bytes = lmr_bytes(&pulses(10));
        let records_start = bytes.len() - 10 * 32;
        let cut = &bytes[..records_start + 3 * 32 + 5];
        assert_eq!(
            error(FileKind::Scan, "strip-01.lmr", cut),
            format!(
                "strip-01.lmr: record area 101 bytes is not a multiple of the 32-byte record \
                 (trailing 5 bytes at byte {})",
                records_start + 96
            )
        );
    }

    #[test]
    fn a_scan_with_a_garbage_header_is_rejected_naming_the_byte() {
        let e = error(
            FileKind::Scan,
            "strip-01.lmr",
            b"\x00\x01garbage\xff\xfe more",
        );
        assert!(
            e.starts_with("strip-01.lmr: byte 0: magic 00 01 67 61 72 62 61 67 is not LMRAW01"),
            "{e}"
        );
        let mut bytes = b"LMRAW01\n".to_vec();
        bytes.extend_from_slice(&7u32.to_le_bytes());
        bytes.extend_from_slice(b"{broken");
        let e = error(FileKind::Scan, "strip-01.lmr", &bytes);
        assert!(
            e.starts_with("strip-01.lmr: byte 12: the header is not valid JSON"),
            "{e}"
        );
    }

    #[test]
    fn a_scan_with_a_header_and_no_pulse_is_rejected_at_its_end() {
        let bytes = lmr_bytes(&[]);
        assert_eq!(
            error(FileKind::Scan, "strip-01.lmr", &bytes),
            format!(
                "strip-01.lmr: byte {}: the file ends after its header, with no pulse",
                bytes.len()
            )
        );
    }

    #[test]
    fn the_real_two_point_sbet_validates_with_its_times_and_its_200_hz() {
        let s = summary(
            FileKind::Trajectory,
            "2-points.sbet",
            &test_data!("sbet/2-points.sbet"),
        );
        assert_eq!(s["kind"], "trajectory");
        assert_eq!(s["bytes"], 272);
        assert_eq!(s["records"], 2);
        let close = |key: &str, expected_s: f64| {
            let actual_s = s[key].as_f64().unwrap_or_default();
            assert!((actual_s - expected_s).abs() < 1e-9, "{key}: {actual_s}");
        };
        close("start_s", 151631.002836071);
        close("end_s", 151631.007831864);
        let rate_hz = s["rate_hz"].as_f64().unwrap_or_default();
        assert!((rate_hz - 1.0 / 0.004995793).abs() < 1e-3, "{rate_hz}");
        assert_eq!(
            s["gaps"],
            serde_json::json!({"threshold_s": 0.1, "count": 0, "listed": []})
        );
    }

    #[test]
    fn the_truncated_real_sbet_is_rejected_naming_its_size_and_the_partial_record() {
        assert_eq!(
            error(
                FileKind::Trajectory,
                "badfile.sbet",
                &test_data!("sbet/badfile.sbet")
            ),
            "badfile.sbet: size 271 bytes is not a multiple of the 136-byte record \
             (trailing 135 bytes at byte 136)"
        );
    }

    #[test]
    fn an_sbet_whose_time_goes_back_is_rejected_naming_the_record_offset() {
        let bytes = sbet_at(&[10.0, 10.005, 10.01, 10.002, 10.02]);
        assert_eq!(
            error(FileKind::Trajectory, "flight.sbet", &bytes),
            "flight.sbet: byte 408: time 10.002 s is not after the previous record's time 10.01 s"
        );
    }

    #[test]
    fn an_sbet_with_an_infinite_height_is_rejected_naming_the_field() {
        let mut bytes = sbet_at(&[10.0, 10.005]);
        bytes[136 + 24..136 + 32].copy_from_slice(&f64::INFINITY.to_le_bytes());
        assert_eq!(
            error(FileKind::Trajectory, "flight.sbet", &bytes),
            "flight.sbet: byte 136, alt_m: inf is not a finite number"
        );
    }

    #[test]
    fn gaps_over_a_tenth_of_a_second_are_all_counted_and_the_first_20_listed() {
        // 200 Hz, with a 0.5 s gap after every 10th record (30 gaps) and one spacing of 0.099 s,
        // which is not a gap
        let mut times_s = vec![0.0];
        for i in 1..=400 {
            let previous_s = times_s[times_s.len() - 1];
            let spacing_s = match i {
                _ if i % 10 == 0 && i <= 300 => 0.5,
                305 => 0.099,
                _ => 0.005,
            };
            times_s.push(previous_s + spacing_s);
        }
        let s = summary(FileKind::Trajectory, "flight.sbet", &sbet_at(&times_s));
        assert_eq!(s["records"], 401);
        assert_eq!(s["gaps"]["count"], 30);
        let listed = s["gaps"]["listed"].as_array().cloned().unwrap_or_default();
        assert_eq!(listed.len(), MAX_LISTED_GAPS);
        assert_eq!(listed[0]["from_s"], times_s[9]);
        assert_eq!(listed[0]["to_s"], times_s[10]);
        assert!((listed[0]["duration_s"].as_f64().unwrap_or_default() - 0.5).abs() < 1e-9);
        assert_eq!(listed[19]["to_s"], times_s[200]);
        let rate_hz = s["rate_hz"].as_f64().unwrap_or_default();
        assert!((rate_hz - 200.0).abs() < 1e-6, "{rate_hz}");
    }

    #[test]
    fn the_median_spacing_ignores_a_minority_of_long_spacings() {
        let mut m = SpacingMedian::default();
        assert_eq!(m.median_s(), None);
        for _ in 0..51 {
            m.add(0.005);
        }
        for _ in 0..49 {
            m.add(1.0);
        }
        m.add(0.0);
        m.add(f64::NAN);
        assert_eq!(m.median_s(), Some(0.005));
        m.add(30.0);
        m.add(30.0);
        // 102 spacings: the lower median, the 51st, is still 0.005 s
        assert_eq!(m.median_s(), Some(0.005));
        m.add(30.0);
        assert_eq!(m.median_s(), Some(1.0));
    }

    #[test]
    fn the_real_smrmsg_validates_with_its_21902_records_at_1_hz() {
        let s = summary(
            FileKind::TrajectoryAccuracy,
            "smrmsg.smrmsg",
            &test_data!("smrmsg/smrmsg.smrmsg"),
        );
        assert_eq!(s["kind"], "trajectory_accuracy");
        assert_eq!(s["bytes"], 21902 * 80);
        assert_eq!(s["records"], 21902);
        assert_eq!(s["start_s"], 536258.0);
        assert_eq!(s["end_s"], 558159.0);
        assert_eq!(s["rate_hz"], 1.0);
        assert_eq!(s["gaps"]["threshold_s"], ACCURACY_GAP_S);
        assert_eq!(s["gaps"]["count"], 0);
    }

    #[test]
    fn the_real_rinex_2_base_file_validates_with_its_120_epochs() {
        let s = summary(
            FileKind::GnssBase,
            "07590920.05o",
            &test_data!("rinex/07590920.05o"),
        );
        assert_eq!(s["kind"], "gnss_base");
        assert_eq!(s["bytes"], 68266);
        assert_eq!(s["version"], 2.1);
        assert_eq!(s["gzip"], false);
        assert_eq!(s["satellite_system"], "G");
        assert!(s.get("systems").is_none() && s.get("crinex_version").is_none());
        assert_eq!(s["marker"], "0759");
        assert_eq!(
            s["receiver"],
            serde_json::json!({"type": "TRIMBLE 5700", "number": "00000", "version": "1.24"})
        );
        assert_eq!(s["antenna"]["type"], "TRM29659.00");
        assert_eq!(
            s["approx_position_xyz_m"],
            serde_json::json!([-3976219.5082, 3382372.5671, 3652512.9849])
        );
        assert_eq!(s["time_system"], "GPS");
        assert_eq!(s["first_epoch"], "2005-04-02T00:00:00.0");
        assert_eq!(s["last_epoch"], "2005-04-02T00:59:30.0");
        assert_eq!(s["interval_s"], 30.0);
        assert_eq!(s["interval_from_header"], true);
        assert_eq!(s["epochs"], 120);
        assert_eq!(s["events"], 3);
    }

    #[test]
    fn the_crinex_sample_validates_with_its_systems_and_its_one_epoch() {
        let s = summary(
            FileKind::GnssBase,
            "sample.crx",
            &test_data!("rinex/sample.crx"),
        );
        assert_eq!(s["crinex_version"], "3.0");
        assert_eq!(s["version"], 3.01);
        assert_eq!(s["satellite_system"], "M");
        assert_eq!(s["systems"], serde_json::json!(["G", "R", "S"]));
        assert_eq!(s["epochs"], 1);
        assert_eq!(s["first_epoch"], s["last_epoch"]);
        // no INTERVAL line, and one epoch: no spacing to take it from
        assert_eq!(s["interval_s"], Value::Null);
        assert_eq!(s["interval_from_header"], false);
        assert_eq!(s["approx_position_xyz_m"], Value::Null);
    }

    #[test]
    fn a_gzipped_rinex_validates_like_the_plain_one() {
        use std::io::Write;
        let plain = test_data!("rinex/07590920.05o");
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        gz.write_all(&plain).unwrap_or_else(|e| panic!("{e}"));
        let bytes = gz.finish().unwrap_or_else(|e| panic!("{e}"));
        let s = summary(FileKind::GnssBase, "07590920.05o.gz", &bytes);
        assert_eq!(s["gzip"], true);
        assert_eq!(s["bytes"], bytes.len() as u64);
        assert_eq!(
            (s["epochs"].as_u64(), s["events"].as_u64()),
            (Some(120), Some(3))
        );
    }

    #[test]
    fn a_rinex_header_with_no_epoch_is_rejected() {
        let text = test_data!("rinex/07590920.05o");
        let header_end = text
            .windows(13)
            .position(|w| w == b"END OF HEADER")
            .map(|i| i + 14)
            .unwrap_or_else(|| panic!("no END OF HEADER"));
        assert_eq!(
            error(FileKind::GnssBase, "base.05o", &text[..header_end]),
            format!(
                "base.05o: byte {header_end}: the file ends after its header (17 lines), with no \
                 observation epoch"
            )
        );
    }

    #[test]
    fn a_las_file_is_refused_as_a_trajectory_or_a_base_file() {
        let las = test_data!("las/simple.las");
        // read as a stream of unknown size, its second 136 bytes are a record out of range
        let e = error(FileKind::Trajectory, "simple.las", &las);
        assert!(
            e.starts_with("simple.las: byte 136, lat_rad: -4.16")
                && e.ends_with("e160 is outside [-pi/2, pi/2] rad"),
            "{e}"
        );
        let e = error(FileKind::GnssBase, "simple.las", &las);
        assert!(e.starts_with("simple.las: line 1: "), "{e}");
    }

    #[test]
    fn an_empty_file_is_rejected_for_every_kind() {
        for kind in FileKind::ALL {
            let e = error(kind, "upload.bin", b"");
            assert!(
                e.starts_with("upload.bin: byte 0: the file is empty (0 bytes), not "),
                "{kind}: {e}"
            );
        }
    }

    #[test]
    fn a_checkpoint_csv_validates_with_its_point_count() {
        let s = summary(FileKind::Checkpoints, "cp.csv", CHECKPOINTS.as_bytes());
        assert_eq!(s["kind"], "checkpoints");
        assert_eq!(s["points"], 3);
        assert_eq!(s["bytes"], CHECKPOINTS.len() as u64);
    }

    #[test]
    fn a_bad_check_point_names_its_line_and_a_csv_with_no_point_is_rejected() {
        let e = error(
            FileKind::Checkpoints,
            "cp.csv",
            b"id,x,y,z\ncp1,1,2,3\ncp2,1,2,high\n",
        );
        assert_eq!(
            e,
            "cp.csv: line 3: column z: \"high\" is not a finite number"
        );
        let e = error(
            FileKind::Checkpoints,
            "cp.csv",
            b"# nothing yet\nid,x,y,z\n",
        );
        assert_eq!(
            e,
            "cp.csv: line 2: the file ends with no check point after the column line"
        );
        let e = error(FileKind::Checkpoints, "cp.csv", b"id,x,y,z\ncp\xe9,1,2,3\n");
        assert_eq!(e, "cp.csv: line 2: not UTF-8 text (at byte 11)");
    }

    #[test]
    fn an_oversize_checkpoints_stream_is_refused_at_the_limit_naming_the_byte() {
        let limit_bytes = 1 << 20;
        let mut bytes = CHECKPOINTS.as_bytes().to_vec();
        while bytes.len() <= limit_bytes {
            bytes.extend_from_slice(b"cp,500000.0,4000000.0,100.0\n");
        }
        let e = validate_with_limit(
            FileKind::Checkpoints,
            "cp.csv",
            &mut &bytes[..],
            Some(limit_bytes as u64),
            &ValidateOptions::default(),
        )
        .map(|s| s.summary.to_string())
        .unwrap_or_else(|e| e.to_string());
        assert_eq!(
            e,
            "cp.csv: byte 1048576: the file is larger than the 1048576 bytes (1 MiB) accepted \
             for checkpoints, which are read whole in memory"
        );
        // at the limit exactly, it is read
        bytes.truncate(limit_bytes);
        let cut = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        let s = validate_with_limit(
            FileKind::Checkpoints,
            "cp.csv",
            &mut &bytes[..cut],
            Some(cut as u64),
            &ValidateOptions::default(),
        )
        .map(|c| c.summary)
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(s["points"].as_u64().unwrap_or_default() > 30_000, "{s}");
    }

    #[test]
    fn a_targets_file_validates_with_its_counts_by_type() {
        let s = summary(FileKind::Targets, "targets.geojson", TARGETS.as_bytes());
        assert_eq!(s["kind"], "targets");
        assert_eq!(s["features"], 3);
        assert_eq!(
            s["by_type"],
            serde_json::json!({"gable_roof": 2, "flat_surface": 0, "pyramid": 1})
        );
    }

    #[test]
    fn a_bad_target_names_its_feature_and_a_collection_with_no_feature_is_rejected() {
        let bad = TARGETS.replace("\"pyramid\"", "\"chimney\"");
        let e = error(FileKind::Targets, "targets.geojson", bad.as_bytes());
        assert!(
            e.starts_with("targets.geojson: features[2].properties.kind: \"chimney\" is not"),
            "{e}"
        );
        let e = error(
            FileKind::Targets,
            "targets.geojson",
            br#"{"type": "FeatureCollection", "features": []}"#,
        );
        assert_eq!(e, "targets.geojson: features: is empty: no target");
        let e = error(FileKind::Targets, "targets.geojson", b"{\"type\":\n [");
        assert!(e.starts_with("targets.geojson: line 2, column "), "{e}");
    }

    #[test]
    fn reads_of_1_to_7_bytes_give_the_same_summaries_as_whole_reads() {
        let mut csv = Vec::new();
        write_lmr_csv_to(&mut csv, &lmr_header(), &pulses(300)).unwrap_or_else(|e| panic!("{e}"));
        let none = ValidateOptions::default();
        let headerless = ValidateOptions {
            trajectory_text: Some(headerless_map()),
            ..ValidateOptions::default()
        };
        let utm = ValidateOptions {
            las_crs: Some(EpsgCode(32617)),
            ..ValidateOptions::default()
        };
        let files: [(FileKind, &str, Vec<u8>, &ValidateOptions); 13] = [
            (FileKind::Scan, "strip.lmr", lmr_bytes(&pulses(3000)), &none),
            (FileKind::Scan, "strip.csv", csv, &none),
            (
                FileKind::Scan,
                "sample.csd",
                test_data!("optech/sample.csd"),
                &none,
            ),
            (
                FileKind::Scan,
                "simple.las",
                test_data!("las/simple.las"),
                &utm,
            ),
            (
                FileKind::Trajectory,
                "2-points.sbet",
                test_data!("sbet/2-points.sbet"),
                &none,
            ),
            (
                FileKind::Trajectory,
                "two.txt",
                test_data!("trajtext/sbet_2_points_headerless.txt"),
                &headerless,
            ),
            (
                FileKind::TrajectoryAccuracy,
                "smrmsg.smrmsg",
                test_data!("smrmsg/smrmsg.smrmsg"),
                &none,
            ),
            (
                FileKind::TrajectoryAccuracy,
                "mission.poq",
                test_data!("poq/sbet_mission_1.poq"),
                &none,
            ),
            (
                FileKind::GnssBase,
                "07590920.05o",
                test_data!("rinex/07590920.05o"),
                &none,
            ),
            (
                FileKind::GnssBase,
                "sample.crx",
                test_data!("rinex/sample.crx"),
                &none,
            ),
            (
                FileKind::Checkpoints,
                "cp.csv",
                CHECKPOINTS.as_bytes().to_vec(),
                &none,
            ),
            (
                FileKind::Targets,
                "targets.geojson",
                TARGETS.as_bytes().to_vec(),
                &none,
            ),
            (
                FileKind::Trajectory,
                "pospac.txt",
                test_data!("trajtext/pospac_export.txt"),
                &none,
            ),
        ];
        for (kind, file, bytes, options) in &files {
            let mut trickle = ShortReads::new(bytes);
            let s = validate_stream(*kind, file, &mut trickle, options)
                .map(|c| c.summary().clone())
                .unwrap_or_else(|e| panic!("{e}"));
            let whole =
                validate_with(*kind, file, bytes, options).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(s, whole, "{file}");
            assert!(
                trickle.reads > bytes.len() / 7,
                "{file}: {} reads",
                trickle.reads
            );
            assert!(trickle.saw_end, "{file} was not read to its end");
        }
        // and a fault is still found, at the same place
        let bad = test_data!("sbet/badfile.sbet");
        let e = validate_stream(
            FileKind::Trajectory,
            "badfile.sbet",
            &mut ShortReads::new(&bad),
            &ValidateOptions::default(),
        )
        .map(|s| s.summary().to_string())
        .unwrap_or_else(|e| e.to_string());
        assert!(e.contains("trailing 135 bytes at byte 136"), "{e}");
    }

    #[test]
    fn a_file_on_disk_validates_and_a_missing_one_is_an_io_error_naming_it() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/rinex/demo3.10o");
        let s = validate_file(
            FileKind::GnssBase,
            path.as_ref(),
            "demo3.10o",
            &ValidateOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (s["marker"].as_str(), s["epochs"].as_u64()),
            (Some("MRKR"), Some(2))
        );
        let e = validate_file(
            FileKind::GnssBase,
            "/nonexistent/base.10o".as_ref(),
            "base.10o",
            &ValidateOptions::default(),
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(e.starts_with("base.10o: "), "{e}");
    }

    #[test]
    fn a_read_error_of_the_stream_is_reported_with_the_file_name() {
        struct Failing;
        impl Read for Failing {
            fn read(&mut self, _: &mut [u8]) -> io::Result<usize> {
                Err(io::Error::new(
                    io::ErrorKind::ConnectionReset,
                    "client went away",
                ))
            }
        }
        let e = validate_stream(
            FileKind::Trajectory,
            "flight.sbet",
            &mut Failing,
            &ValidateOptions::default(),
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert_eq!(e, "flight.sbet: client went away");
    }

    #[test]
    fn a_las_line_validates_from_its_file_with_its_points_times_crs_and_bounds() {
        let path = crate::formats::test_support::test_data("las/simple.las");
        let s = file_summary(FileKind::Scan, &path, "simple.las", &with_las_crs(32617));
        assert_eq!(s["kind"], "scan");
        assert_eq!(s["bytes"], 36437);
        assert_eq!(s["format"], "las");
        assert_eq!(
            (s["version"].as_str(), s["point_format"].as_u64()),
            (Some("1.2"), Some(3))
        );
        assert_eq!(s["points"], 1065);
        assert_eq!(s["compressed"], false);
        assert_eq!(s["crs_epsg"], 32617);
        assert!(
            s["crs"].as_str().is_some_and(|c| c.contains("32617")),
            "{s}"
        );
        // the README's extents of simple.las
        let b = &s["bounds_m"];
        for (k, expected) in [
            (0, [635619.85, 848899.70, 406.59]),
            (1, [638982.55, 853535.43, 586.38]),
        ] {
            for (i, e) in expected.iter().enumerate() {
                assert!(
                    close(&b[k][i], *e, 0.006),
                    "bounds_m[{k}][{i}]: {}",
                    b[k][i]
                );
            }
        }
        let [t0, t1] = [&s["time_span_s"][0], &s["time_span_s"][1]];
        assert!(t0.as_f64() <= t1.as_f64(), "{s}");
        assert!(s["point_source_ids"].is_array(), "{s}");
    }

    #[test]
    fn the_stream_checks_a_las_header_and_leaves_its_points_to_the_file() {
        let las = test_data!("las/simple.las");
        let checked = validate_stream(
            FileKind::Scan,
            "simple.las",
            &mut &las[..],
            &with_las_crs(32617),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let StreamCheck::LasHeader(s) = checked else {
            panic!("a LAS stream is not validated whole: {checked:?}");
        };
        assert_eq!(
            (s["points"].as_u64(), s["bytes"].as_u64()),
            (Some(1065), Some(36437))
        );
        assert!(
            s["crs"].as_str().is_some_and(|c| c.contains("32617")),
            "{s}"
        );
        // without a CRS given, the file names none: refused in the stream already
        assert_eq!(
            error(FileKind::Scan, "simple.las", &las),
            "simple.las: VLRs: no CRS record (no WKT VLR, no GeoTIFF keys): give the CRS as the \
             flight's crs (EPSG:N) in the service, or with --las-crs EPSG:N on the command line"
        );
    }

    #[test]
    fn a_las_file_without_gps_time_is_refused_in_the_stream_naming_its_point_format() {
        let path = write_las(
            "no-time.las",
            (1, 2),
            0,
            Vec::new(),
            &[(500_000.0, 4_000_000.0, 10.0, 0.0, 1)],
            false,
        );
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{e}"));
        let _ = std::fs::remove_file(&path);
        assert_eq!(
            error(FileKind::Scan, "no-time.las", &bytes),
            "no-time.las: byte 104, point data record format: point data record format 0 has no \
             GPS time; a delivered line needs the time of every point (formats 1, 3, 4, 5, 6 to 10)"
        );
    }

    #[test]
    fn a_truncated_las_passes_the_stream_step_and_fails_the_file_step_naming_the_point() {
        let las = test_data!("las/simple.las");
        let cut = &las[..las.len() - 5000];
        let options = with_las_crs(32617);
        assert!(validate_with(FileKind::Scan, "cut.las", cut, &options).is_ok());
        let path = crate::formats::test_support::temp_file("cut.las", cut);
        let e = file_error(FileKind::Scan, &path, "cut.las", &options);
        let _ = std::fs::remove_file(&path);
        // 5000 bytes of 34-byte records: the file ends inside point 1065 - 148 = 917
        assert!(
            e.starts_with("cut.las: byte ") && e.contains("point 917") && e.contains("1065 points"),
            "{e}"
        );
    }

    #[test]
    fn a_laz_line_validates_like_its_las_and_a_truncated_one_is_refused_naming_it() {
        let las_path = crate::formats::test_support::test_data("las/simple.las");
        let laz_path = crate::formats::test_support::temp_path("simple.laz");
        {
            let mut reader = LasLineReader::open(&las_path).unwrap_or_else(|e| panic!("{e}"));
            let mut writer =
                crate::formats::las_lines::LasLineWriter::create(&laz_path, reader.header(), true)
                    .unwrap_or_else(|e| panic!("{e}"));
            let mut chunk = reader.new_chunk();
            while reader
                .read_chunk(&mut chunk, 400)
                .unwrap_or_else(|e| panic!("{e}"))
                > 0
            {
                writer.write(&chunk).unwrap_or_else(|e| panic!("{e}"));
            }
            writer.finish().unwrap_or_else(|e| panic!("{e}"));
        }
        let options = with_las_crs(32617);
        let las = file_summary(FileKind::Scan, &las_path, "simple.las", &options);
        let laz = file_summary(FileKind::Scan, &laz_path, "simple.laz", &options);
        assert_eq!(
            (laz["format"].as_str(), laz["compressed"].as_bool()),
            (Some("laz"), Some(true))
        );
        for key in [
            "points",
            "time_span_s",
            "point_source_ids",
            "bounds_m",
            "time_base",
        ] {
            assert_eq!(laz[key], las[key], "{key}");
        }
        let bytes = std::fs::read(&laz_path).unwrap_or_else(|e| panic!("{e}"));
        let _ = std::fs::remove_file(&laz_path);
        // the header of a cut LAZ reads from the stream: only the file step can tell
        let cut = &bytes[..bytes.len() * 2 / 3];
        let stream = validate_stream(FileKind::Scan, "cut.laz", &mut &cut[..], &options)
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(matches!(stream, StreamCheck::LasHeader(_)), "{stream:?}");
        let path = crate::formats::test_support::temp_file("cut.laz", cut);
        let e = file_error(FileKind::Scan, &path, "cut.laz", &options);
        let _ = std::fs::remove_file(&path);
        assert!(e.starts_with("cut.laz: "), "{e}");
    }

    #[test]
    fn orthometric_heights_are_refused_saying_that_uploads_take_no_geoid() {
        let path = write_las(
            "navd88.las",
            (1, 2),
            1,
            utm11_navd88_keys(),
            &[(500_000.0, 4_000_000.0, 10.0, 1000.0, 1)],
            false,
        );
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{e}"));
        let from_file = file_error(
            FileKind::Scan,
            &path,
            "navd88.las",
            &ValidateOptions::default(),
        );
        let _ = std::fs::remove_file(&path);
        let e = error(FileKind::Scan, "navd88.las", &bytes);
        assert!(
            e.starts_with("navd88.las: CRS: heights are orthometric (NAVD88 height")
                && e.contains("an upload takes no geoid yet"),
            "{e}"
        );
        assert_eq!(from_file, e);
    }

    #[test]
    fn a_crs_in_an_evlr_waits_for_the_file_step() {
        // laspy's simple1_4.las keeps its WKT (a geographic CRS, refused) in an EVLR
        let bytes = test_data!("las/simple1_4.las");
        let stream = validate_stream(
            FileKind::Scan,
            "simple1_4.las",
            &mut &bytes[..],
            &ValidateOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(stream.summary()["crs"], Value::Null, "{stream:?}");
        let path = crate::formats::test_support::test_data("las/simple1_4.las");
        let e = file_error(
            FileKind::Scan,
            &path,
            "simple1_4.las",
            &ValidateOptions::default(),
        );
        assert!(
            e.starts_with("simple1_4.las: OGC WKT VLR (LASF_Projection 2112), GEOGCS: "),
            "{e}"
        );
    }

    #[test]
    fn a_non_finite_gps_time_is_refused_naming_its_point_and_the_strip_is_the_one_source_id() {
        let p = |t: f64, id: u16| (500_000.0, 4_000_000.0, 10.0, t, id);
        let path = write_las(
            "ids.las",
            (1, 2),
            1,
            Vec::new(),
            &[p(1.0, 7), p(2.0, 7)],
            false,
        );
        let s = file_summary(FileKind::Scan, &path, "line_7.las", &with_las_crs(32611));
        let _ = std::fs::remove_file(&path);
        assert_eq!(s["strip"], "7");
        assert_eq!(s["point_source_ids"], serde_json::json!([7]));
        assert_eq!(s["time_span_s"], serde_json::json!([1.0, 2.0]));
        assert_eq!(s["time_base"], "week_seconds");
        let path = write_las(
            "mixed.las",
            (1, 2),
            1,
            Vec::new(),
            &[p(1.0, 7), p(2.0, 8)],
            false,
        );
        let s = file_summary(FileKind::Scan, &path, "line_7.las", &with_las_crs(32611));
        let _ = std::fs::remove_file(&path);
        assert_eq!(s["strip"], "line_7");
        assert_eq!(s["point_source_ids"], serde_json::json!([7, 8]));
        let path = write_las(
            "nan.las",
            (1, 2),
            1,
            Vec::new(),
            &[p(1.0, 7), p(2.0, 7), p(f64::NAN, 7)],
            false,
        );
        let e = file_error(FileKind::Scan, &path, "nan.las", &with_las_crs(32611));
        let _ = std::fs::remove_file(&path);
        assert_eq!(e, "nan.las: point 2, GPS time: NaN is not a finite number");
    }

    #[test]
    fn the_real_csd_validates_with_its_week_its_1000_pulses_and_their_echoes() {
        let s = summary(
            FileKind::Scan,
            "sample.csd",
            &test_data!("optech/sample.csd"),
        );
        assert_eq!(s["format"], "csd");
        assert_eq!(s["bytes"], 71048);
        assert_eq!(s["strip"], "sample");
        assert_eq!(s["gps_week"], 1660);
        assert_eq!(s["pulses"], 1000);
        assert_eq!(s["format_version"], "5.201");
        assert_eq!(s["vendor"], "Optech Incorporated");
        let echoes = s["echoes"].as_u64().unwrap_or_default();
        let returns = s["returns"].as_u64().unwrap_or_default();
        // two pulses have a fourth echo beyond the third (tests/data/README.md)
        assert!(returns <= 1000 && echoes >= returns + 2, "{s}");
        assert!(close(&s["time_span_s"][0], 575644.744845639, 1e-9), "{s}");
        assert!(close(&s["time_span_s"][1], 575644.758831877, 1e-9), "{s}");
        // misalignment plus IMU mounting angles
        for (i, expected) in [
            0.028 + 0.002250602070446688,
            0.014 - 0.0021128955924643355,
            0.002 + 0.005485220773167779,
        ]
        .iter()
        .enumerate()
        {
            assert!(close(&s["boresight_rad"][i], *expected, 1e-12), "{s}");
        }
    }

    #[test]
    fn a_csd_cut_inside_a_record_or_followed_by_bytes_is_refused_naming_the_byte() {
        let csd = test_data!("optech/sample.csd");
        let e = error(FileKind::Scan, "sample.csd", &csd[..2048 + 69 * 10 + 5]);
        assert!(e.starts_with("sample.csd: ") && e.contains("2738"), "{e}");
        let mut longer = csd.clone();
        longer.extend_from_slice(&[0u8; 7]);
        assert_eq!(
            error(FileKind::Scan, "sample.csd", &longer),
            "sample.csd: byte 71048: 7 bytes follow the end of the data"
        );
    }

    #[test]
    fn a_headerless_trajectory_text_validates_with_its_column_map_and_not_without() {
        let text = test_data!("trajtext/sbet_2_points_headerless.txt");
        let options = ValidateOptions {
            trajectory_text: Some(headerless_map()),
            ..ValidateOptions::default()
        };
        let s = validate_with(FileKind::Trajectory, "two.txt", &text, &options)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (s["format"].as_str(), s["records"].as_u64()),
            (Some("text"), Some(2))
        );
        // the SBET the text was written from (README): 151631.002836071 to 151631.007831864 s
        assert!(close(&s["start_s"], 151631.002836071, 1e-9), "{s}");
        assert!(close(&s["end_s"], 151631.007831864, 1e-9), "{s}");
        assert_eq!(s["layout"]["columns_from"], "column_map");
        let e = error(FileKind::Trajectory, "two.txt", &text);
        assert!(e.starts_with("two.txt: line "), "{e}");
    }

    #[test]
    fn a_pospac_export_validates_from_its_header_at_200_hz() {
        let s = summary(
            FileKind::Trajectory,
            "pospac.txt",
            &test_data!("trajtext/pospac_export.txt"),
        );
        assert_eq!(
            (s["format"].as_str(), s["records"].as_u64()),
            (Some("text"), Some(10))
        );
        assert!(close(&s["rate_hz"], 200.0, 1e-6), "{s}");
        assert_eq!(s["layout"]["header_line"], 25);
        assert_eq!(s["layout"]["first_data_line"], 29);
        assert_eq!(s["gaps"]["count"], 0);
    }

    #[test]
    fn an_adjusted_time_text_gives_seconds_of_its_gps_week() {
        let options = ValidateOptions {
            trajectory_text: Some(
                "time_base=adjusted"
                    .parse()
                    .unwrap_or_else(|e| panic!("{e}")),
            ),
            ..ValidateOptions::default()
        };
        let s = validate_with(
            FileKind::Trajectory,
            "adjusted.csv",
            &test_data!("trajtext/radians_adjusted.csv"),
            &options,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s["gps_week"], 2295);
        assert!(close(&s["start_s"], 305000.0, 1e-6), "{s}");
        assert!(close(&s["end_s"], 305000.045, 1e-6), "{s}");
    }

    #[test]
    fn the_real_poq_validates_with_its_5572_records_at_1_hz() {
        let poq = test_data!("poq/sbet_mission_1.poq");
        let s = summary(FileKind::TrajectoryAccuracy, "mission.poq", &poq);
        assert_eq!(s["format"], "poq");
        assert_eq!(s["records"], 5572);
        assert_eq!(
            (s["start_s"].as_f64(), s["end_s"].as_f64()),
            (Some(53810.0), Some(59381.0))
        );
        assert!(close(&s["rate_hz"], 1.0, 1e-9), "{s}");
        assert_eq!(s["gaps"]["threshold_s"], ACCURACY_GAP_S);
        assert_eq!(s["header"]["version_minor"], 1);
        let e = error(
            FileKind::TrajectoryAccuracy,
            "mission.poq",
            &poq[..67 + 68 * 3 + 10],
        );
        assert_eq!(
            e,
            "mission.poq: record area 214 bytes is not a multiple of the 68-byte record \
             (trailing 10 bytes at byte 271)"
        );
    }

    #[test]
    fn the_first_and_last_records_come_with_the_summary() {
        let path = crate::formats::test_support::test_data("sbet/2-points.sbet");
        let e = examine_file(
            FileKind::Trajectory,
            &path,
            "2-points.sbet",
            &ValidateOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(
            close(&e.first["time_s"], 151631.002836071, 1e-9),
            "{:?}",
            e.first
        );
        assert!(
            close(&e.first["lat_rad"], 0.5680211852972264, 1e-15),
            "{:?}",
            e.first
        );
        assert!(close(&e.last["alt_m"], 107.715142436, 1e-9), "{:?}", e.last);
        let path = crate::formats::test_support::test_data("las/simple.las");
        let e = examine_file(FileKind::Scan, &path, "simple.las", &with_las_crs(32617))
            .unwrap_or_else(|e| panic!("{e}"));
        for end in [&e.first, &e.last] {
            assert!(
                end["easting_m"]
                    .as_f64()
                    .is_some_and(|x| (635619.0..638983.0).contains(&x)),
                "{end}"
            );
            assert!(end["gps_time_s"].is_number(), "{end}");
        }
        assert_eq!(e.summary["points"], 1065);
    }
}
