//! Validation of an uploaded file by its kind, in one pass over its bytes.
//!
//! [`validate_stream`] reads a file once, in order, from any [`Read`] (an upload body as it
//! arrives: not seekable, of unknown size), checks it with the reader the jobs later use on it,
//! so that what validates here reads there, and returns a JSON summary of what it holds. Memory
//! stays bounded whatever the size: the streamed kinds go through their reader chunk by chunk
//! into reused buffers; the two kinds parsed whole are refused over [`FileKind::max_bytes`].
//!
//! | kind | file | read by | summary, besides `kind` and `bytes` (the file's size) |
//! |---|---|---|---|
//! | `scan` | raw pulses of one strip, binary `.lmr` or CSV | [`PulseReader`] | `format` (`"lmr"` or `"csv"`), `strip`, `sensor`?, `time_system`, `gps_week`?, `pulses`, `returns` (pulses with a return), `time_span_s` `[earliest, latest]` in the header's time system |
//! | `trajectory` | Applanix SBET | [`super::sbet::SbetReader`] | `records`, `start_s`, `end_s` (GPS seconds of week), `rate_hz`, `gaps` |
//! | `trajectory_accuracy` | Applanix SMRMSG | [`super::smrmsg::SmrmsgReader`] | the same as `trajectory` |
//! | `gnss_base` | RINEX 2, 3, 4 observations, CRINEX 1, 3, each plain or gzip | [`RinexScanner`] | `version`, `crinex_version`?, `gzip`, `satellite_system`, `systems`?, `marker`, `marker_number`?, `receiver`?, `antenna`?, `approx_position_xyz_m` (ECEF, null when absent), `time_system`, `first_epoch`, `last_epoch` (ISO calendar times in that system), `interval_s`, `interval_from_header`, `epochs`, `events` |
//! | `checkpoints` | check point CSV `id,x,y,z` | [`crate::report::checkpoints::parse_checkpoints_csv`] | `points` |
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
//!   pose) for an SBET, [`SMRMSG_GAP_S`] (2 s) for an SMRMSG, whose records come at 1 Hz in the
//!   files at hand (so every spacing is over 0.1 s).
//! - **Rules.** Those of each reader (see its module), and these: a file of 0 bytes is refused for
//!   every kind, and so is a file holding nothing a job can use: a scan with no pulse, a RINEX
//!   file with no observation epoch, a check point file with no point, a targets file with no
//!   feature. An SBET's or SMRMSG's times must strictly increase, as their reader requires (a
//!   repeated time would make the interpolation divide by zero).
//!
//! An error is a [`FormatError`] whose message starts with the file's name as given (the
//! upload's name) and the place of the fault: the byte offset in a binary file (of the record,
//! for a record's fault), the 1-based line in a text file (of the decompressed text for a gzip
//! RINEX), the JSON path of a GeoJSON field. On success the stream has been read to its end; on
//! an error the reading stops where the fault is.

use std::collections::BTreeMap;
use std::fmt;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Read};
use std::path::Path;

use serde::Serialize;
use serde_json::Value;

use super::lmr::{LmrForm, PulseReader};
use super::records::{F64Record, RecordReader};
use super::rinex::{EpochKind, RinexScanner, RinexTime};
use super::sbet::SbetRecord;
use super::smrmsg::SmrmsgRecord;
use super::targets::{TARGET_KINDS, parse_targets};
use super::{FormatError, Place, invalid, io_error};
use crate::report::ReportError;
use crate::report::checkpoints::parse_checkpoints_csv;

/// Largest check point CSV accepted: 256 MiB, read whole in memory, where the points take about
/// twice the text (measured on a million points): under 800 MiB at the limit.
pub const CHECKPOINTS_MAX_BYTES: u64 = 256 << 20;

/// Largest targets GeoJSON accepted: 64 MiB, read whole in memory, where its JSON tree takes
/// about eight times the text (measured on polygons of 50 vertices): about 600 MiB at the limit,
/// where 256 MiB would take over 2 GiB.
pub const TARGETS_MAX_BYTES: u64 = 64 << 20;

/// Gaps listed in a trajectory summary; the rest are counted.
pub const MAX_LISTED_GAPS: usize = 20;

/// A spacing longer than this (s) is a gap of an SMRMSG file: more than one record missing at
/// 1 Hz, the rate of the simulator's SMRMSG and of the real one in `tests/data`.
pub const SMRMSG_GAP_S: f64 = 2.0;

/// Relative width of a bin of the spacing histogram: the median spacing is known to this fraction.
pub const SPACING_BIN_RELATIVE: f64 = 1e-3;

/// Spacings are clamped to this interval (s) before binning, which bounds the histogram to
/// 41,500 bins whatever the file holds.
const SPACING_RANGE_S: [f64; 2] = [1e-9, 1e9];

/// Records per chunk read (1 MiB of pulses, 4.4 MiB of SBET records).
const CHUNK_RECORDS: usize = 1 << 15;

/// Buffer between the stream and the readers. Block reads of binary records, larger, bypass it.
const STREAM_BUFFER_BYTES: usize = 1 << 16;

/// What an uploaded file is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FileKind {
    /// Raw pulses of one strip, `.lmr` binary or its CSV form ([`super::lmr`]).
    Scan,
    /// Applanix SBET ([`super::sbet`]).
    Trajectory,
    /// Applanix SMRMSG, the SBET's accuracy ([`super::smrmsg`]).
    TrajectoryAccuracy,
    /// GNSS observations of the base station: RINEX 2 to 4, CRINEX, gzip ([`super::rinex`]).
    GnssBase,
    /// Surveyed check points, CSV `id,x,y,z` ([`crate::report::checkpoints`]).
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
            FileKind::Scan => "a raw pulse file (.lmr, binary or CSV)",
            FileKind::Trajectory => "an Applanix SBET trajectory",
            FileKind::TrajectoryAccuracy => "an Applanix SMRMSG trajectory accuracy file",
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

/// Validates a whole stream as a file of `kind` and returns a JSON summary of what it holds (the
/// keys per kind are in the module's table). `file` is the name errors give (the upload's name,
/// e.g. `strip-01.lmr`), not a path.
///
/// The stream is read once, in order, in bounded memory, and to its end when the file is valid;
/// on an error, reading stops at the fault. It must be `Send` because the readers are (the jobs
/// move them between threads).
///
/// # Errors
///
/// A [`FormatError`] naming `file` and the place of the first fault (byte offset, line, or JSON
/// field): an empty file, a file that is not of `kind`, a bad record, a file over
/// [`FileKind::max_bytes`], a file holding no data, or the stream's own read error.
///
/// ```
/// use lidarmill::formats::sbet::{SbetRecord, write_sbet_to};
/// use lidarmill::formats::validate::{FileKind, validate_stream};
///
/// let records: Vec<SbetRecord> = (0..3)
///     .map(|i| SbetRecord { time_s: 1000.0 + 0.5 * i as f64, ..Default::default() })
///     .collect();
/// let mut bytes = Vec::new();
/// write_sbet_to(&mut bytes, &records)?;
/// let summary = validate_stream(FileKind::Trajectory, "flight.sbet", &mut bytes.as_slice())?;
/// assert_eq!(summary["records"], 3);
/// assert_eq!(summary["end_s"], 1001.0);
/// assert_eq!(summary["rate_hz"], 2.0);
///
/// let e = validate_stream(FileKind::Trajectory, "flight.sbet", &mut &bytes[..300]).unwrap_err();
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
) -> Result<Value, FormatError> {
    validate_with_limit(kind, file, reader, kind.max_bytes())
}

/// [`validate_stream`] on a file on disk, opened and read through a buffer; `file` is the name
/// errors give.
///
/// ```
/// use lidarmill::formats::validate::{FileKind, validate_file};
///
/// let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/sbet/2-points.sbet");
/// let summary = validate_file(FileKind::Trajectory, path.as_ref(), "2-points.sbet")?;
/// assert_eq!(summary["records"], 2);
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub fn validate_file(kind: FileKind, path: &Path, file: &str) -> Result<Value, FormatError> {
    // unbuffered here: `validate_stream` reads through its own buffer
    let mut f = File::open(path).map_err(io_error(file))?;
    validate_stream(kind, file, &mut f)
}

/// [`validate_stream`] with the size limit of the kinds parsed whole given.
fn validate_with_limit(
    kind: FileKind,
    file: &str,
    reader: &mut (dyn Read + Send),
    max_bytes: Option<u64>,
) -> Result<Value, FormatError> {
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
    let mut summary = match kind {
        FileKind::Scan => to_json(file, validate_scan(file, &mut input)?)?,
        FileKind::Trajectory => to_json(
            file,
            validate_records::<SbetRecord>(file, &mut input, crate::trajectory::MAX_GAP_S)?,
        )?,
        FileKind::TrajectoryAccuracy => to_json(
            file,
            validate_records::<SmrmsgRecord>(file, &mut input, SMRMSG_GAP_S)?,
        )?,
        FileKind::GnssBase => to_json(file, validate_rinex(file, &mut input)?)?,
        FileKind::Checkpoints => {
            let text = read_whole(kind, file, &mut input, max_bytes)?;
            to_json(file, validate_checkpoints(file, &text)?)?
        }
        FileKind::Targets => {
            let text = read_whole(kind, file, &mut input, max_bytes)?;
            to_json(file, validate_targets(file, &text)?)?
        }
    };
    let bytes = read_to_end(file, &mut input)?;
    if let Value::Object(map) = &mut summary {
        map.insert("kind".into(), kind.as_str().into());
        map.insert("bytes".into(), bytes.into());
    }
    Ok(summary)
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

/// Checks that a reader done with the file left nothing unread; returns the file's size.
fn read_to_end(file: &str, input: &mut Input<'_>) -> Result<u64, FormatError> {
    let end_bytes = consumed_bytes(input);
    let rest_bytes = io::copy(input, &mut io::sink()).map_err(io_error(file))?;
    if rest_bytes > 0 {
        return Err(invalid(
            file,
            Place::byte(end_bytes),
            format!("{rest_bytes} bytes follow the end of the data"),
        ));
    }
    Ok(end_bytes)
}

fn to_json(file: &str, summary: impl Serialize) -> Result<Value, FormatError> {
    // only fails on a map with non-string keys, which no summary has
    serde_json::to_value(summary)
        .map_err(|e| invalid(file, Place::field("(summary)"), e.to_string()))
}

#[derive(Serialize)]
struct ScanSummary {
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

fn validate_scan(file: &str, input: &mut Input<'_>) -> Result<ScanSummary, FormatError> {
    let mut reader = PulseReader::from_reader(file, Box::new(&mut *input), None)?;
    let mut chunk = Vec::new();
    let mut returns = 0u64;
    let mut time_span_s = [f64::INFINITY, f64::NEG_INFINITY];
    while reader.read_chunk(&mut chunk, CHUNK_RECORDS)? > 0 {
        for pulse in &chunk {
            returns += u64::from(pulse.has_return());
            time_span_s = [
                time_span_s[0].min(pulse.time_s),
                time_span_s[1].max(pulse.time_s),
            ];
        }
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
    Ok(ScanSummary {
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
    })
}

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

/// An SBET or SMRMSG: every record read and checked, the spacings summarised.
fn validate_records<R: F64Record>(
    file: &str,
    input: &mut Input<'_>,
    gap_threshold_s: f64,
) -> Result<RecordsSummary, FormatError> {
    let mut reader = RecordReader::<R>::from_reader(file, Box::new(&mut *input), None)?;
    let mut chunk = Vec::new();
    let mut records = 0u64;
    let mut span_s: Option<[f64; 2]> = None;
    let mut spacing = SpacingMedian::default();
    let mut gaps = Gaps {
        threshold_s: gap_threshold_s,
        count: 0,
        listed: Vec::new(),
    };
    while reader.read_chunk(&mut chunk, CHUNK_RECORDS)? > 0 {
        for record in &chunk {
            // the reader has checked the time (field 0) finite and after the previous one
            let time_s = record.field(0);
            if let Some([_, previous_s]) = span_s {
                let spacing_s = time_s - previous_s;
                spacing.add(spacing_s);
                if spacing_s > gap_threshold_s {
                    gaps.count += 1;
                    if gaps.listed.len() < MAX_LISTED_GAPS {
                        gaps.listed.push(Gap {
                            from_s: previous_s,
                            to_s: time_s,
                            duration_s: spacing_s,
                        });
                    }
                }
            }
            span_s = Some([span_s.map_or(time_s, |[start_s, _]| start_s), time_s]);
        }
        records += chunk.len() as u64;
    }
    // a stream of 0 bytes is refused before; one of fewer than one record is a partial record
    let Some([start_s, end_s]) = span_s else {
        return Err(invalid(file, Place::byte(0), "no record"));
    };
    Ok(RecordsSummary {
        records,
        start_s,
        end_s,
        rate_hz: spacing.median_s().map(|s| 1.0 / s),
        gaps,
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

fn validate_rinex(file: &str, input: &mut Input<'_>) -> Result<RinexSummary, FormatError> {
    let mut scanner = RinexScanner::from_reader(file, Box::new(&mut *input))?;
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
    Ok(RinexSummary {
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
    })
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

fn validate_checkpoints(file: &str, text: &str) -> Result<CheckpointsSummary, FormatError> {
    let points = parse_checkpoints_csv(file, text).map_err(|e| match e {
        ReportError::Line {
            file,
            line,
            message,
        } => FormatError::Invalid {
            file,
            place: Place::line(line),
            message,
        },
        ReportError::Field {
            file,
            field,
            message,
        } => FormatError::Invalid {
            file,
            place: Place::Field(field),
            message,
        },
    })?;
    if points.is_empty() {
        return Err(invalid(
            file,
            Place::line(text.lines().count() as u64),
            "the file ends with no check point after the column line",
        ));
    }
    Ok(CheckpointsSummary {
        points: points.len() as u64,
    })
}

#[derive(Serialize)]
struct TargetsSummary {
    features: u64,
    by_type: BTreeMap<&'static str, u64>,
}

fn validate_targets(file: &str, text: &str) -> Result<TargetsSummary, FormatError> {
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
    Ok(TargetsSummary {
        features: features.len() as u64,
        by_type,
    })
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
        validate_stream(kind, file, &mut &bytes[..])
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
        assert_eq!(s["gaps"]["threshold_s"], SMRMSG_GAP_S);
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
    fn a_las_file_is_refused_as_a_scan_a_trajectory_or_a_base_file() {
        let las = test_data!("las/simple.las");
        let e = error(FileKind::Scan, "simple.las", &las);
        assert!(
            e.starts_with("simple.las: byte 0: magic 4C 41 53 46 ") && e.contains("not LMRAW01"),
            "{e}"
        );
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
        )
        .map(|s| s.to_string())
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
        )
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
        let files: [(FileKind, &str, Vec<u8>); 8] = [
            (FileKind::Scan, "strip.lmr", lmr_bytes(&pulses(3000))),
            (FileKind::Scan, "strip.csv", csv),
            (
                FileKind::Trajectory,
                "2-points.sbet",
                test_data!("sbet/2-points.sbet"),
            ),
            (
                FileKind::TrajectoryAccuracy,
                "smrmsg.smrmsg",
                test_data!("smrmsg/smrmsg.smrmsg"),
            ),
            (
                FileKind::GnssBase,
                "07590920.05o",
                test_data!("rinex/07590920.05o"),
            ),
            (
                FileKind::GnssBase,
                "sample.crx",
                test_data!("rinex/sample.crx"),
            ),
            (
                FileKind::Checkpoints,
                "cp.csv",
                CHECKPOINTS.as_bytes().to_vec(),
            ),
            (
                FileKind::Targets,
                "targets.geojson",
                TARGETS.as_bytes().to_vec(),
            ),
        ];
        for (kind, file, bytes) in &files {
            let mut trickle = ShortReads::new(bytes);
            let s = validate_stream(*kind, file, &mut trickle).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(s, summary(*kind, file, bytes), "{file}");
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
        )
        .map(|s| s.to_string())
        .unwrap_or_else(|e| e.to_string());
        assert!(e.contains("trailing 135 bytes at byte 136"), "{e}");
    }

    #[test]
    fn a_file_on_disk_validates_and_a_missing_one_is_an_io_error_naming_it() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/rinex/demo3.10o");
        let s = validate_file(FileKind::GnssBase, path.as_ref(), "demo3.10o")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (s["marker"].as_str(), s["epochs"].as_u64()),
            (Some("MRKR"), Some(2))
        );
        let e = validate_file(
            FileKind::GnssBase,
            "/nonexistent/base.10o".as_ref(),
            "base.10o",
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
        let e = validate_stream(FileKind::Trajectory, "flight.sbet", &mut Failing)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert_eq!(e, "flight.sbet: client went away");
    }
}
