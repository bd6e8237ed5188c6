//! Raw pulse files (`.lmr`, lidarmill raw, version 1), FORMATS.md section 2: one file per strip,
//! as written by the vendor decoder.
//!
//! Binary form, little-endian throughout:
//!
//! | bytes | content |
//! |---|---|
//! | 0..8 | magic [`LMR_MAGIC`] `LMRAW01\n` |
//! | 8..12 | `u32` length `L` of the JSON header |
//! | 12..12+L | UTF-8 JSON header, an object ([`LmrHeader`]) |
//! | 12+L.. | 32-byte records ([`Pulse`]) until the end of the file |
//!
//! Record: `time` f64 (s, in the header's time system), `range_m` f64 (measured range, before the
//! sensor's range offset), `scan_angle_rad` f32 (across-track angle, positive to starboard),
//! `along_angle_rad` f32 (positive forward, 0 for line scanners), `intensity` u16,
//! `return_number` u8 (1-based), `number_of_returns` u8, `flags` u32 (bit 0 [`FLAG_NO_RETURN`]:
//! no valid return, skip the pulse; the other bits are reserved and must be 0).
//!
//! CSV form, for small hand-made data: `#key=value` lines carrying the header's keys (a value is
//! taken as JSON when it parses as JSON, else as a string: `#gps_week=2200` is a number,
//! `#strip=L1` a string; `strip`, `sensor`, `time_system` and `format` are always strings, so
//! `#strip=12` is the string "12"; `#format` and `#version` may be left out), then the column line
//! `time,range_m,scan_angle_rad,along_angle_rad,intensity,return_number,number_of_returns`
//! with an optional 8th column `flags`, then one pulse per line. Blank lines are skipped.
//!
//! Rules, checked as the file streams by; a break names the file and the byte offset (binary) or
//! the line and column (CSV):
//!
//! - magic, header length, header JSON, `format` = `"lidarmill-raw"`, `version` = 1,
//!   `time_system` = `"gps_sow"` or `"gps_adjusted"`, `gps_week` (required with `gps_sow`),
//!   `strip` (a non-empty string);
//! - the record area is a whole number of records;
//! - `time` is finite and never more than [`TIME_BACKWARDS_TOLERANCE_S`] (1 ms) before the latest
//!   earlier time in the file (the running maximum, so a slow drift backwards is caught too);
//! - on a pulse with a return (bit 0 clear), `range_m`, `scan_angle_rad` and `along_angle_rad`
//!   are finite; a pulse without return may carry anything there (NaN is usual);
//! - reserved flag bits are 0.

use std::io::{self, BufRead, BufReader, Cursor, Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::{
    BlockReader, FormatError, PartialFile, Place, display_name, f64_at, invalid, io_error,
    read_full,
};

/// The first 8 bytes of a binary raw pulse file.
pub const LMR_MAGIC: &[u8; 8] = b"LMRAW01\n";

/// Bytes per pulse record.
pub const LMR_RECORD_BYTES: usize = 32;

/// Offset of the JSON header: after the magic and the `u32` header length.
pub const LMR_HEADER_OFFSET_BYTES: u64 = 12;

/// Largest JSON header accepted (a guard against a corrupt length), in bytes.
pub const LMR_MAX_HEADER_BYTES: u32 = 16 << 20;

/// The header's `format` value.
pub const LMR_FORMAT: &str = "lidarmill-raw";

/// The header's `version` value this module reads and writes.
pub const LMR_VERSION: u64 = 1;

/// Flag bit 0: the pulse has no valid return and is skipped.
pub const FLAG_NO_RETURN: u32 = 1;

/// How far a pulse time may fall behind the latest earlier time in its file (s).
pub const TIME_BACKWARDS_TOLERANCE_S: f64 = 1e-3;

/// The CSV column line; the 8th column, `flags`, is optional.
pub const LMR_CSV_COLUMNS: [&str; 8] = [
    "time",
    "range_m",
    "scan_angle_rad",
    "along_angle_rad",
    "intensity",
    "return_number",
    "number_of_returns",
    "flags",
];

/// Longest CSV line accepted, in bytes.
const MAX_CSV_LINE_BYTES: u64 = 1 << 16;

/// Buffer of the file reader behind [`PulseReader::open`]; block reads larger than this bypass it.
const FILE_BUFFER_BYTES: usize = 1 << 16;

/// One emitted pulse (one return of it, for multi-return scanners).
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct Pulse {
    /// Time in the header's time system (s).
    pub time_s: f64,
    /// Measured range, before the sensor's range offset (m).
    pub range_m: f64,
    /// Across-track scan angle `theta`, positive to starboard (rad).
    pub scan_angle_rad: f32,
    /// Along-track angle `psi`, positive forward; 0 for line scanners (rad).
    pub along_angle_rad: f32,
    pub intensity: u16,
    /// 1-based.
    pub return_number: u8,
    pub number_of_returns: u8,
    /// Bit 0: [`FLAG_NO_RETURN`]; the other bits are reserved (0).
    pub flags: u32,
}

impl Pulse {
    /// Whether the pulse has a valid return ([`FLAG_NO_RETURN`] clear).
    pub fn has_return(&self) -> bool {
        self.flags & FLAG_NO_RETURN == 0
    }

    /// Decodes one record, unchecked.
    pub fn from_le_bytes(b: &[u8; LMR_RECORD_BYTES]) -> Self {
        Pulse {
            time_s: f64_at(b, 0),
            range_m: f64_at(b, 8),
            scan_angle_rad: f32::from_le_bytes([b[16], b[17], b[18], b[19]]),
            along_angle_rad: f32::from_le_bytes([b[20], b[21], b[22], b[23]]),
            intensity: u16::from_le_bytes([b[24], b[25]]),
            return_number: b[26],
            number_of_returns: b[27],
            flags: u32::from_le_bytes([b[28], b[29], b[30], b[31]]),
        }
    }

    /// Encodes one record.
    pub fn to_le_bytes(&self) -> [u8; LMR_RECORD_BYTES] {
        let mut b = [0u8; LMR_RECORD_BYTES];
        b[0..8].copy_from_slice(&self.time_s.to_le_bytes());
        b[8..16].copy_from_slice(&self.range_m.to_le_bytes());
        b[16..20].copy_from_slice(&self.scan_angle_rad.to_le_bytes());
        b[20..24].copy_from_slice(&self.along_angle_rad.to_le_bytes());
        b[24..26].copy_from_slice(&self.intensity.to_le_bytes());
        b[26] = self.return_number;
        b[27] = self.number_of_returns;
        b[28..32].copy_from_slice(&self.flags.to_le_bytes());
        b
    }
}

/// The time system of the pulse times.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeSystem {
    /// GPS seconds of week (as in SBET); the header's `gps_week` says which week.
    GpsSow,
    /// GPS standard time minus 1e9 s (LAS "adjusted standard GPS time").
    GpsAdjusted,
}

impl TimeSystem {
    /// The header's spelling: `"gps_sow"` or `"gps_adjusted"`.
    pub fn as_str(self) -> &'static str {
        match self {
            TimeSystem::GpsSow => "gps_sow",
            TimeSystem::GpsAdjusted => "gps_adjusted",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s {
            "gps_sow" => Some(TimeSystem::GpsSow),
            "gps_adjusted" => Some(TimeSystem::GpsAdjusted),
            _ => None,
        }
    }
}

/// The JSON header of a raw pulse file.
#[derive(Clone, Debug, PartialEq)]
pub struct LmrHeader {
    pub time_system: TimeSystem,
    /// Full GPS week number (not modulo 1024); required with [`TimeSystem::GpsSow`].
    pub gps_week: Option<u32>,
    /// Id of the flight line.
    pub strip: String,
    pub sensor: Option<String>,
    /// Keys this version does not know, kept as they were.
    pub extra: Map<String, Value>,
}

/// A header key and what is wrong with it (`key` empty: the header as a whole).
struct HeaderProblem {
    key: &'static str,
    message: String,
}

fn problem(key: &'static str, message: impl Into<String>) -> HeaderProblem {
    HeaderProblem {
        key,
        message: message.into(),
    }
}

/// JSON's name for a value's type, for messages.
fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "boolean",
        Value::Number(_) => "number",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "object",
    }
}

impl LmrHeader {
    /// The header as JSON: `format`, `version`, `time_system`, `gps_week` (if any), `strip`,
    /// `sensor` (if any) and the extra keys.
    pub fn to_json(&self) -> Value {
        let mut map = self.extra.clone();
        map.insert("format".into(), LMR_FORMAT.into());
        map.insert("version".into(), LMR_VERSION.into());
        map.insert("time_system".into(), self.time_system.as_str().into());
        match self.gps_week {
            Some(week) => map.insert("gps_week".into(), week.into()),
            None => map.remove("gps_week"),
        };
        map.insert("strip".into(), self.strip.clone().into());
        match &self.sensor {
            Some(sensor) => map.insert("sensor".into(), sensor.clone().into()),
            None => map.remove("sensor"),
        };
        Value::Object(map)
    }

    /// Reads and checks a header; errors name the key, e.g. `strip.lmr: gps_week: missing; ...`.
    pub fn from_json(file: &str, v: &Value) -> Result<Self, FormatError> {
        header_from_json(v).map_err(|p| {
            let place = if p.key.is_empty() {
                Place::field("(header)")
            } else {
                Place::field(p.key)
            };
            invalid(file, place, p.message)
        })
    }

    /// The header, checked as the readers check it, without a file name.
    fn check(&self) -> Result<(), HeaderProblem> {
        header_from_json(&self.to_json()).map(|_| ())
    }
}

fn header_from_json(v: &Value) -> Result<LmrHeader, HeaderProblem> {
    let Value::Object(map) = v else {
        return Err(problem(
            "",
            format!("the header is a JSON {}, not an object", json_kind(v)),
        ));
    };
    match map.get("format") {
        Some(Value::String(s)) if s == LMR_FORMAT => {}
        Some(other) => {
            return Err(problem(
                "format",
                format!("{other} is not \"{LMR_FORMAT}\""),
            ));
        }
        None => return Err(problem("format", format!("missing (\"{LMR_FORMAT}\")"))),
    }
    match map.get("version") {
        Some(v) if v.as_u64() == Some(LMR_VERSION) => {}
        Some(other) => {
            return Err(problem(
                "version",
                format!("{other} is not supported (this reader knows version {LMR_VERSION})"),
            ));
        }
        None => return Err(problem("version", format!("missing ({LMR_VERSION})"))),
    }
    let time_system = match map.get("time_system") {
        Some(Value::String(s)) => TimeSystem::parse(s),
        Some(_) => None,
        None => {
            return Err(problem(
                "time_system",
                "missing (\"gps_sow\" or \"gps_adjusted\")",
            ));
        }
    };
    let Some(time_system) = time_system else {
        let value = map.get("time_system").cloned().unwrap_or_default();
        return Err(problem(
            "time_system",
            format!("{value} is not \"gps_sow\" or \"gps_adjusted\""),
        ));
    };
    let gps_week = match map.get("gps_week") {
        None | Some(Value::Null) => None,
        Some(v) => match v.as_u64().and_then(|w| u32::try_from(w).ok()) {
            Some(week) => Some(week),
            None => {
                return Err(problem(
                    "gps_week",
                    format!("{v} is not a GPS week number (a non-negative integer)"),
                ));
            }
        },
    };
    if time_system == TimeSystem::GpsSow && gps_week.is_none() {
        return Err(problem(
            "gps_week",
            "missing; it is required with time_system \"gps_sow\"",
        ));
    }
    let strip = match map.get("strip") {
        Some(Value::String(s)) if !s.trim().is_empty() => s.clone(),
        Some(Value::String(_)) => return Err(problem("strip", "is empty")),
        Some(other) => {
            return Err(problem(
                "strip",
                format!("{other} is a {}, not a string", json_kind(other)),
            ));
        }
        None => return Err(problem("strip", "missing (the flight line's id)")),
    };
    let sensor = match map.get("sensor") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(other) => {
            return Err(problem(
                "sensor",
                format!("{other} is a {}, not a string", json_kind(other)),
            ));
        }
    };
    let mut extra = map.clone();
    for key in [
        "format",
        "version",
        "time_system",
        "gps_week",
        "strip",
        "sensor",
    ] {
        extra.remove(key);
    }
    Ok(LmrHeader {
        time_system,
        gps_week,
        strip,
        sensor,
        extra,
    })
}

/// Something wrong with one pulse; `field` is the record field (CSV column) concerned.
enum PulseProblem {
    NonFinite { field: &'static str, value: f64 },
    ReservedFlags(u32),
    TimeBackwards { time_s: f64, latest_time_s: f64 },
}

/// The per-pulse rules, carrying the latest time across chunks.
#[derive(Default)]
struct PulseChecker {
    latest_time_s: Option<f64>,
}

impl PulseChecker {
    fn check(&mut self, p: &Pulse) -> Result<(), PulseProblem> {
        if !p.time_s.is_finite() {
            return Err(PulseProblem::NonFinite {
                field: "time",
                value: p.time_s,
            });
        }
        if p.flags & !FLAG_NO_RETURN != 0 {
            return Err(PulseProblem::ReservedFlags(p.flags));
        }
        if p.has_return() {
            for (field, value) in [
                ("range_m", p.range_m),
                ("scan_angle_rad", f64::from(p.scan_angle_rad)),
                ("along_angle_rad", f64::from(p.along_angle_rad)),
            ] {
                if !value.is_finite() {
                    return Err(PulseProblem::NonFinite { field, value });
                }
            }
        }
        match self.latest_time_s {
            Some(latest_time_s) if latest_time_s - p.time_s > TIME_BACKWARDS_TOLERANCE_S => {
                return Err(PulseProblem::TimeBackwards {
                    time_s: p.time_s,
                    latest_time_s,
                });
            }
            Some(latest_time_s) if latest_time_s >= p.time_s => {}
            _ => self.latest_time_s = Some(p.time_s),
        }
        Ok(())
    }
}

/// The error for a pulse problem; `place` gives the place of a field (`Some`) or of the record.
fn pulse_error(
    file: &str,
    problem: PulseProblem,
    place: impl Fn(Option<&str>) -> Place,
) -> FormatError {
    match problem {
        PulseProblem::NonFinite { field, value } => FormatError::NonFinite {
            file: file.to_string(),
            place: place(Some(field)),
            value,
        },
        PulseProblem::ReservedFlags(flags) => invalid(
            file,
            place(Some("flags")),
            format!("{flags:#010x} sets reserved bits (only bit 0, no return, is defined)"),
        ),
        PulseProblem::TimeBackwards {
            time_s,
            latest_time_s,
        } => FormatError::TimeBackwards {
            file: file.to_string(),
            place: place(None),
            time_s,
            latest_time_s,
            tolerance_s: TIME_BACKWARDS_TOLERANCE_S,
        },
    }
}

/// Which form a raw pulse file is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LmrForm {
    Binary,
    Csv,
}

enum Source<'a> {
    Binary(BlockReader<'a>),
    Csv(CsvLines<'a>),
}

/// The lines of a CSV raw pulse file, one at a time into a reused buffer.
struct CsvLines<'a> {
    reader: Box<dyn BufRead + Send + 'a>,
    /// Number of the line in `text` (1-based), 0 before the first.
    line: u64,
    text: String,
    has_flags: bool,
}

impl CsvLines<'_> {
    /// Reads the next line into `self.text`; false at the end.
    fn next(&mut self, file: &str) -> Result<bool, FormatError> {
        self.text.clear();
        let n = self
            .reader
            .by_ref()
            .take(MAX_CSV_LINE_BYTES + 1)
            .read_line(&mut self.text)
            .map_err(|e| {
                if e.kind() == io::ErrorKind::InvalidData {
                    invalid(file, Place::line(self.line + 1), "not UTF-8 text")
                } else {
                    io_error(file)(e)
                }
            })?;
        if n == 0 {
            return Ok(false);
        }
        self.line += 1;
        if n as u64 > MAX_CSV_LINE_BYTES && !self.text.ends_with('\n') {
            return Err(invalid(
                file,
                Place::line(self.line),
                format!("longer than {MAX_CSV_LINE_BYTES} bytes"),
            ));
        }
        if self.line == 1 && self.text.starts_with('\u{feff}') {
            self.text.drain(..'\u{feff}'.len_utf8());
        }
        Ok(true)
    }
}

/// Header keys whose CSV value is a string even when it would parse as another JSON value.
const STRING_KEYS: [&str; 4] = ["format", "time_system", "strip", "sensor"];

/// A CSV `#key=value` value: JSON when it parses (a JSON string, for the string keys), else the
/// text itself.
fn csv_header_value(key: &str, text: &str) -> Value {
    match serde_json::from_str::<Value>(text) {
        Ok(Value::String(s)) => Value::String(s),
        Ok(v) if !STRING_KEYS.contains(&key) => v,
        _ => Value::String(text.to_string()),
    }
}

/// Parses one CSV row; on error, the column (if one) and the message.
fn parse_csv_row(text: &str, has_flags: bool) -> Result<Pulse, (Option<&'static str>, String)> {
    let expected = if has_flags { 8 } else { 7 };
    let mut fields = [""; 8];
    let mut count = 0;
    for field in text.split(',') {
        if count < fields.len() {
            fields[count] = field.trim();
        }
        count += 1;
    }
    if count != expected {
        return Err((None, format!("{count} fields, expected {expected}")));
    }
    fn number<T: std::str::FromStr>(
        fields: &[&str; 8],
        i: usize,
        what: &str,
    ) -> Result<T, (Option<&'static str>, String)> {
        fields[i].parse().map_err(|_| {
            (
                Some(LMR_CSV_COLUMNS[i]),
                format!("{:?} is not {what}", fields[i]),
            )
        })
    }
    Ok(Pulse {
        time_s: number(&fields, 0, "a number")?,
        range_m: number(&fields, 1, "a number")?,
        scan_angle_rad: number(&fields, 2, "a number")?,
        along_angle_rad: number(&fields, 3, "a number")?,
        intensity: number(&fields, 4, "an integer in 0..=65535")?,
        return_number: number(&fields, 5, "an integer in 0..=255")?,
        number_of_returns: number(&fields, 6, "an integer in 0..=255")?,
        flags: if has_flags {
            number(&fields, 7, "an integer in 0..=4294967295")?
        } else {
            0
        },
    })
}

/// Streams the pulses of a raw pulse file, binary or CSV, in checked chunks.
///
/// ```no_run
/// # use lidarmill::formats::lmr::PulseReader;
/// let mut reader = PulseReader::open("strip_1.lmr".as_ref())?;
/// println!("strip {}: {:?} pulses", reader.header().strip, reader.pulse_count());
/// let mut chunk = Vec::new();
/// while reader.read_chunk(&mut chunk, 1 << 16)? > 0 {
///     // georeference chunk
/// }
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub struct PulseReader<'a> {
    name: String,
    header: LmrHeader,
    source: Source<'a>,
    checker: PulseChecker,
    pulses_read: u64,
}

impl<'a> PulseReader<'a> {
    /// Opens a file: binary when it starts with [`LMR_MAGIC`], CSV when it starts with text.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let file = crate::blobs::input::Input::open(path).map_err(io_error(&name))?;
        let size_bytes = file.len().map_err(io_error(&name))?;
        let reader = BufReader::with_capacity(FILE_BUFFER_BYTES, file);
        Self::from_reader(&name, Box::new(reader), Some(size_bytes))
    }

    /// Reads from any stream, owned or borrowed (`'a`, e.g. an upload read once); `total_bytes`
    /// is its whole size when known (then a partial record at the end is rejected before any
    /// pulse is read). `name` is used in messages.
    pub fn from_reader(
        name: &str,
        mut r: Box<dyn BufRead + Send + 'a>,
        total_bytes: Option<u64>,
    ) -> Result<Self, FormatError> {
        let mut first = [0u8; 8];
        let n = read_full(&mut r, &mut first).map_err(io_error(name))?;
        let first = &first[..n];
        if first == LMR_MAGIC {
            return Self::open_binary(name, r, total_bytes);
        }
        let text_like = first
            .iter()
            .all(|&b| b >= 0x20 && b != 0x7f || matches!(b, b'\t' | b'\n' | b'\r'));
        // the CSV form starts with `#key=value` lines or the column line (after an optional
        // byte-order mark and blank lines): anything else is a binary file with a bad magic
        let body = first
            .strip_prefix(b"\xEF\xBB\xBF".as_slice())
            .unwrap_or(first);
        let body: &[u8] = match body.iter().position(|b| !b.is_ascii_whitespace()) {
            Some(i) => &body[i..],
            None => &[],
        };
        let csv_like =
            body.is_empty() || body[0] == b'#' || b"time".starts_with(&body[..body.len().min(4)]);
        if !text_like || !csv_like || first.starts_with(b"LM") {
            let hex: Vec<String> = first.iter().map(|b| format!("{b:02X}")).collect();
            return Err(invalid(
                name,
                Place::byte(0),
                format!(
                    "magic {} is not LMRAW01\\n (4C 4D 52 41 57 30 31 0A): not a lidarmill raw \
                     file of version 1 (nor its CSV form, which starts with #key=value lines or \
                     the column line)",
                    hex.join(" ")
                ),
            ));
        }
        let r: Box<dyn BufRead + Send + 'a> = Box::new(Cursor::new(first.to_vec()).chain(r));
        Self::open_csv(name, r)
    }

    fn open_binary(
        name: &str,
        mut r: Box<dyn BufRead + Send + 'a>,
        total_bytes: Option<u64>,
    ) -> Result<Self, FormatError> {
        let mut length = [0u8; 4];
        if read_full(&mut r, &mut length).map_err(io_error(name))? < length.len() {
            return Err(invalid(
                name,
                Place::byte(8),
                "the file ends inside the header length",
            ));
        }
        let header_bytes = u32::from_le_bytes(length);
        let header_end_bytes = LMR_HEADER_OFFSET_BYTES + u64::from(header_bytes);
        let past_end = |size_bytes: u64| {
            invalid(
                name,
                Place::byte(8),
                format!(
                    "header length {header_bytes} bytes runs past the end of the file \
                     ({size_bytes} bytes)"
                ),
            )
        };
        if let Some(total_bytes) = total_bytes
            && header_end_bytes > total_bytes
        {
            return Err(past_end(total_bytes));
        }
        if header_bytes > LMR_MAX_HEADER_BYTES {
            return Err(invalid(
                name,
                Place::byte(8),
                format!(
                    "header length {header_bytes} bytes is over the {LMR_MAX_HEADER_BYTES}-byte limit"
                ),
            ));
        }
        let mut json = Vec::new();
        r.by_ref()
            .take(u64::from(header_bytes))
            .read_to_end(&mut json)
            .map_err(io_error(name))?;
        if json.len() < header_bytes as usize {
            return Err(past_end(LMR_HEADER_OFFSET_BYTES + json.len() as u64));
        }
        let text = std::str::from_utf8(&json).map_err(|e| {
            invalid(
                name,
                Place::byte(LMR_HEADER_OFFSET_BYTES + e.valid_up_to() as u64),
                "the header is not valid UTF-8",
            )
        })?;
        let value: Value = serde_json::from_str(text).map_err(|e| {
            let message = e.to_string();
            let suffix = format!(" at line {} column {}", e.line(), e.column());
            invalid(
                name,
                Place::byte(LMR_HEADER_OFFSET_BYTES),
                format!(
                    "the header is not valid JSON: {} (header line {}, column {})",
                    message.strip_suffix(&suffix).unwrap_or(&message),
                    e.line(),
                    e.column()
                ),
            )
        })?;
        let header = header_from_json(&value).map_err(|p| {
            let place = if p.key.is_empty() {
                Place::byte(LMR_HEADER_OFFSET_BYTES)
            } else {
                Place::byte_field(LMR_HEADER_OFFSET_BYTES, &format!("header.{}", p.key))
            };
            invalid(name, place, p.message)
        })?;
        let blocks = BlockReader::new(
            name,
            Box::new(r),
            LMR_RECORD_BYTES,
            header_end_bytes,
            total_bytes,
        )?;
        Ok(PulseReader {
            name: name.to_string(),
            header,
            source: Source::Binary(blocks),
            checker: PulseChecker::default(),
            pulses_read: 0,
        })
    }

    fn open_csv(name: &str, reader: Box<dyn BufRead + Send + 'a>) -> Result<Self, FormatError> {
        let mut lines = CsvLines {
            reader,
            line: 0,
            text: String::new(),
            has_flags: false,
        };
        let mut map = Map::new();
        let mut key_lines: Vec<(String, u64)> = Vec::new();
        let mut header_bytes = 0u64;
        loop {
            if !lines.next(name)? {
                return Err(invalid(
                    name,
                    Place::line(lines.line + 1),
                    format!(
                        "the file ends before the column line {}",
                        LMR_CSV_COLUMNS[..7].join(",")
                    ),
                ));
            }
            let text = lines.text.trim();
            if text.is_empty() {
                continue;
            }
            let Some(key_value) = text.strip_prefix('#') else {
                lines.has_flags = check_csv_columns(name, lines.line, text)?;
                break;
            };
            // the binary header's bound, so that memory stays bounded whatever the input
            header_bytes += text.len() as u64;
            if header_bytes > u64::from(LMR_MAX_HEADER_BYTES) {
                return Err(invalid(
                    name,
                    Place::line(lines.line),
                    format!(
                        "the #key=value lines pass the {LMR_MAX_HEADER_BYTES}-byte limit of a \
                         header before the column line"
                    ),
                ));
            }
            let Some((key, value)) = key_value.split_once('=') else {
                return Err(invalid(
                    name,
                    Place::line(lines.line),
                    "expected #key=value (a header key and its value)",
                ));
            };
            let (key, value) = (key.trim(), value.trim());
            if key.is_empty() {
                return Err(invalid(name, Place::line(lines.line), "empty header key"));
            }
            if let Some((_, first_line)) = key_lines.iter().find(|(k, _)| k == key) {
                return Err(invalid(
                    name,
                    Place::line(lines.line),
                    format!("#{key} is given twice (first on line {first_line})"),
                ));
            }
            map.insert(key.to_string(), csv_header_value(key, value));
            key_lines.push((key.to_string(), lines.line));
        }
        map.entry("format").or_insert(LMR_FORMAT.into());
        map.entry("version").or_insert(LMR_VERSION.into());
        let header = header_from_json(&Value::Object(map)).map_err(|p| {
            let line = key_lines
                .iter()
                .find(|(k, _)| k == p.key)
                .map_or(lines.line, |(_, line)| *line);
            invalid(
                name,
                Place::line(line),
                format!("#{}: {}", p.key, p.message),
            )
        })?;
        Ok(PulseReader {
            name: name.to_string(),
            header,
            source: Source::Csv(lines),
            checker: PulseChecker::default(),
            pulses_read: 0,
        })
    }

    pub fn header(&self) -> &LmrHeader {
        &self.header
    }

    /// The file's name, as used in messages.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn form(&self) -> LmrForm {
        match self.source {
            Source::Binary(_) => LmrForm::Binary,
            Source::Csv(_) => LmrForm::Csv,
        }
    }

    /// Number of pulses of a binary file of known size, `(size - 12 - L) / 32`; `None` for CSV
    /// or a stream of unknown size.
    pub fn pulse_count(&self) -> Option<u64> {
        match &self.source {
            Source::Binary(blocks) => blocks.record_count,
            Source::Csv(_) => None,
        }
    }

    /// Pulses returned so far.
    pub fn pulses_read(&self) -> u64 {
        self.pulses_read
    }

    /// Clears `out` and fills it with up to `max_pulses` checked pulses (fewer only at the end
    /// of the file); returns how many, 0 at the end.
    pub fn read_chunk(
        &mut self,
        out: &mut Vec<Pulse>,
        max_pulses: usize,
    ) -> Result<usize, FormatError> {
        out.clear();
        let name = self.name.as_str();
        let checker = &mut self.checker;
        match &mut self.source {
            Source::Binary(blocks) => {
                while out.len() < max_pulses {
                    let (offset_bytes, bytes) = blocks.next_block(max_pulses - out.len())?;
                    if bytes.is_empty() {
                        break;
                    }
                    let (records, _) = bytes.as_chunks::<LMR_RECORD_BYTES>();
                    out.reserve(records.len());
                    for (i, record) in records.iter().enumerate() {
                        let pulse = Pulse::from_le_bytes(record);
                        if let Err(problem) = checker.check(&pulse) {
                            let record_offset_bytes = offset_bytes + (i * LMR_RECORD_BYTES) as u64;
                            return Err(pulse_error(name, problem, |field| match field {
                                Some(field) => Place::byte_field(record_offset_bytes, field),
                                None => Place::byte(record_offset_bytes),
                            }));
                        }
                        out.push(pulse);
                    }
                }
            }
            Source::Csv(lines) => {
                while out.len() < max_pulses && lines.next(name)? {
                    let text = lines.text.trim();
                    if text.is_empty() {
                        continue;
                    }
                    let line = lines.line;
                    if text.starts_with('#') {
                        return Err(invalid(
                            name,
                            Place::line(line),
                            "#key=value lines must come before the column line",
                        ));
                    }
                    let pulse =
                        parse_csv_row(text, lines.has_flags).map_err(|(column, message)| {
                            let place = match column {
                                Some(column) => Place::line_column(line, column),
                                None => Place::line(line),
                            };
                            invalid(name, place, message)
                        })?;
                    checker.check(&pulse).map_err(|problem| {
                        pulse_error(name, problem, |field| match field {
                            Some(field) => Place::line_column(line, field),
                            None => Place::line(line),
                        })
                    })?;
                    out.push(pulse);
                }
            }
        }
        self.pulses_read += out.len() as u64;
        Ok(out.len())
    }
}

/// Checks the CSV column line; returns whether it has the `flags` column.
fn check_csv_columns(file: &str, line: u64, text: &str) -> Result<bool, FormatError> {
    let columns: Vec<&str> = text.split(',').map(str::trim).collect();
    let all = LMR_CSV_COLUMNS.join(",");
    if columns.len() < 7 || columns.len() > 8 {
        return Err(invalid(
            file,
            Place::line(line),
            format!(
                "{} columns; the column line is {} with an optional 8th column flags",
                columns.len(),
                LMR_CSV_COLUMNS[..7].join(",")
            ),
        ));
    }
    for (i, (column, expected)) in columns.iter().zip(LMR_CSV_COLUMNS).enumerate() {
        if *column != expected {
            return Err(invalid(
                file,
                Place::line(line),
                format!(
                    "column {} is {column:?}, expected {expected:?} (the column line is {all}, \
                     flags optional)",
                    i + 1
                ),
            ));
        }
    }
    Ok(columns.len() == 8)
}

/// Reads and checks a whole raw pulse file.
pub fn read_lmr(path: &Path) -> Result<(LmrHeader, Vec<Pulse>), FormatError> {
    let mut reader = PulseReader::open(path)?;
    let mut all = Vec::with_capacity(
        reader
            .pulse_count()
            .and_then(|n| usize::try_from(n).ok())
            .unwrap_or(0),
    );
    let mut chunk = Vec::new();
    while reader.read_chunk(&mut chunk, 1 << 16)? > 0 {
        all.extend_from_slice(&chunk);
    }
    Ok((reader.header, all))
}

/// Magic, header length and header JSON of a binary file.
fn encode_header(header: &LmrHeader) -> Result<Vec<u8>, String> {
    let json = header.to_json().to_string();
    let length = u32::try_from(json.len())
        .ok()
        .filter(|&l| l <= LMR_MAX_HEADER_BYTES)
        .ok_or_else(|| {
            format!(
                "the header is {} bytes, over the {LMR_MAX_HEADER_BYTES}-byte limit",
                json.len()
            )
        })?;
    let mut bytes = Vec::with_capacity(12 + json.len());
    bytes.extend_from_slice(LMR_MAGIC);
    bytes.extend_from_slice(&length.to_le_bytes());
    bytes.extend_from_slice(json.as_bytes());
    Ok(bytes)
}

/// Writes a binary raw pulse file as `<path>.partial`, renamed to `<path>` by
/// [`LmrWriter::finish`]. The header and the pulses are checked with the reader's rules.
pub struct LmrWriter {
    file: PartialFile,
    records_start_bytes: u64,
    checker: PulseChecker,
    buf: Vec<u8>,
    pulses_written: u64,
}

impl LmrWriter {
    pub fn create(path: &Path, header: &LmrHeader) -> Result<Self, FormatError> {
        let name = display_name(path);
        header
            .check()
            .map_err(|p| invalid(&name, Place::field(&format!("header.{}", p.key)), p.message))?;
        let header_bytes = encode_header(header).map_err(|m| invalid(&name, Place::byte(8), m))?;
        let mut file = PartialFile::create(path)?;
        file.write_all(&header_bytes)?;
        Ok(LmrWriter {
            file,
            records_start_bytes: header_bytes.len() as u64,
            checker: PulseChecker::default(),
            buf: Vec::new(),
            pulses_written: 0,
        })
    }

    /// Checks and appends a block of pulses, encoded into a reused buffer and written in one call.
    pub fn write(&mut self, pulses: &[Pulse]) -> Result<(), FormatError> {
        self.buf.clear();
        self.buf.reserve(pulses.len() * LMR_RECORD_BYTES);
        for (i, pulse) in pulses.iter().enumerate() {
            if let Err(problem) = self.checker.check(pulse) {
                let offset_bytes = self.records_start_bytes
                    + (self.pulses_written + i as u64) * LMR_RECORD_BYTES as u64;
                return Err(pulse_error(&self.file.name, problem, |field| match field {
                    Some(field) => Place::byte_field(offset_bytes, field),
                    None => Place::byte(offset_bytes),
                }));
            }
            self.buf.extend_from_slice(&pulse.to_le_bytes());
        }
        self.file.write_all(&self.buf)?;
        self.pulses_written += pulses.len() as u64;
        Ok(())
    }

    /// Syncs and renames the file into place; returns the number of pulses written.
    pub fn finish(self) -> Result<u64, FormatError> {
        self.file.finish()?;
        Ok(self.pulses_written)
    }
}

/// Encodes a binary raw pulse file to any writer, header and pulses as given, unchecked (for
/// tests and uploads).
pub fn write_lmr_to<W: Write>(mut w: W, header: &LmrHeader, pulses: &[Pulse]) -> io::Result<()> {
    let header_bytes =
        encode_header(header).map_err(|m| io::Error::new(io::ErrorKind::InvalidInput, m))?;
    w.write_all(&header_bytes)?;
    let mut buf = Vec::new();
    for block in pulses.chunks(1 << 15) {
        buf.clear();
        for pulse in block {
            buf.extend_from_slice(&pulse.to_le_bytes());
        }
        w.write_all(&buf)?;
    }
    w.flush()
}

/// Encodes the CSV form to any writer: every header key as `#key=<JSON value>`, the column line
/// with `flags`, then one row per pulse with numbers in Rust's shortest round-trip form, so the
/// pulses read back bit for bit.
pub fn write_lmr_csv_to<W: Write>(
    mut w: W,
    header: &LmrHeader,
    pulses: &[Pulse],
) -> io::Result<()> {
    let Value::Object(map) = header.to_json() else {
        return Err(io::Error::other("the header is not a JSON object"));
    };
    // `format` and `version` first, then the rest in the map's order.
    let keys = ["format", "version"].into_iter().chain(
        map.keys()
            .map(String::as_str)
            .filter(|k| !matches!(*k, "format" | "version")),
    );
    let mut text = String::new();
    for key in keys {
        if key.is_empty() || key.contains(['=', '\n', '\r']) || key.trim() != key {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("header key {key:?} cannot be written as #key=value"),
            ));
        }
        if let Some(value) = map.get(key) {
            text.push_str(&format!("#{key}={value}\n"));
        }
    }
    text.push_str(&LMR_CSV_COLUMNS.join(","));
    text.push('\n');
    w.write_all(text.as_bytes())?;
    for block in pulses.chunks(1 << 12) {
        text.clear();
        for p in block {
            text.push_str(&format!(
                "{},{},{},{},{},{},{},{}\n",
                p.time_s,
                p.range_m,
                p.scan_angle_rad,
                p.along_angle_rad,
                p.intensity,
                p.return_number,
                p.number_of_returns,
                p.flags
            ));
        }
        w.write_all(text.as_bytes())?;
    }
    w.flush()
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{temp_file, temp_path};
    use super::*;

    fn header() -> LmrHeader {
        LmrHeader {
            time_system: TimeSystem::GpsSow,
            gps_week: Some(2200),
            strip: "L1".to_string(),
            sensor: Some("Mars-LiDAR SN01".to_string()),
            extra: Map::new(),
        }
    }

    /// `n` pulses 100 us apart from t = 1000 s, every 7th without return (NaN range).
    fn pulses(n: usize) -> Vec<Pulse> {
        (0..n)
            .map(|i| {
                let x = i as f64;
                let no_return = i % 7 == 3;
                Pulse {
                    time_s: 1000.0 + x * 1e-4,
                    range_m: if no_return {
                        f64::NAN
                    } else {
                        80.0 + (x * 0.37).sin()
                    },
                    scan_angle_rad: (x * 0.011).sin() as f32 * 0.5,
                    along_angle_rad: (x * 0.003).cos() as f32 * 0.01,
                    intensity: (i * 37 % 65536) as u16,
                    return_number: 1 + (i % 3) as u8,
                    number_of_returns: 3,
                    flags: if no_return { FLAG_NO_RETURN } else { 0 },
                }
            })
            .collect()
    }

    fn lmr_bytes(header: &LmrHeader, pulses: &[Pulse]) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_lmr_to(&mut bytes, header, pulses).unwrap();
        bytes
    }

    fn records_start(header: &LmrHeader) -> u64 {
        encode_header(header).unwrap().len() as u64
    }

    fn read_bytes(bytes: &[u8], known_size: bool) -> Result<(LmrHeader, Vec<Pulse>), FormatError> {
        let total_bytes = known_size.then_some(bytes.len() as u64);
        let mut reader = PulseReader::from_reader(
            "strip_1.lmr",
            Box::new(Cursor::new(bytes.to_vec())),
            total_bytes,
        )?;
        let mut all = Vec::new();
        let mut chunk = Vec::new();
        while reader.read_chunk(&mut chunk, 1000)? > 0 {
            all.extend_from_slice(&chunk);
        }
        Ok((reader.header().clone(), all))
    }

    fn error_of(bytes: &[u8]) -> String {
        match read_bytes(bytes, true) {
            Ok((_, pulses)) => panic!("accepted {} pulses", pulses.len()),
            Err(e) => e.to_string(),
        }
    }

    fn assert_bit_exact(a: &[Pulse], b: &[Pulse]) {
        assert_eq!(a.len(), b.len());
        for (i, (a, b)) in a.iter().zip(b).enumerate() {
            assert_eq!(a.to_le_bytes(), b.to_le_bytes(), "pulse {i}");
        }
    }

    #[test]
    fn a_binary_file_written_then_read_back_is_bit_exact() {
        let path = temp_path("roundtrip.lmr");
        let written = pulses(2500);
        let mut writer = LmrWriter::create(&path, &header()).unwrap();
        writer.write(&written[..1000]).unwrap();
        writer.write(&written[1000..]).unwrap();
        assert_eq!(writer.finish().unwrap(), 2500);
        let reader = PulseReader::open(&path).unwrap();
        assert_eq!(reader.form(), LmrForm::Binary);
        assert_eq!(reader.pulse_count(), Some(2500));
        let (read_header, read) = read_lmr(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(read_header, header());
        assert_bit_exact(&read, &written);
    }

    #[test]
    fn a_csv_file_written_then_read_back_is_bit_exact() {
        let mut h = header();
        h.strip = "12".to_string();
        h.extra.insert("operator".into(), "Ann".into());
        h.extra.insert("pulse_rate_hz".into(), 300000.into());
        let written = pulses(500);
        let mut bytes = Vec::new();
        write_lmr_csv_to(&mut bytes, &h, &written).unwrap();
        let path = temp_file("roundtrip.csv", &bytes);
        let reader = PulseReader::open(&path).unwrap();
        assert_eq!(reader.form(), LmrForm::Csv);
        assert_eq!(reader.pulse_count(), None);
        let (read_header, read) = read_lmr(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(read_header, h);
        assert_bit_exact(&read, &written);
    }

    #[test]
    fn chunked_reading_across_chunk_boundaries_gives_the_same_pulses() {
        let written = pulses(10_000);
        let bytes = lmr_bytes(&header(), &written);
        for total_bytes in [Some(bytes.len() as u64), None] {
            let mut reader = PulseReader::from_reader(
                "strip_1.lmr",
                Box::new(Cursor::new(bytes.clone())),
                total_bytes,
            )
            .unwrap();
            let mut chunk = Vec::new();
            let mut read = Vec::new();
            loop {
                let n = reader.read_chunk(&mut chunk, 777).unwrap();
                assert_eq!(n, chunk.len());
                if n == 0 {
                    break;
                }
                assert!(n == 777 || read.len() + n == 10_000, "short chunk of {n}");
                read.extend_from_slice(&chunk);
            }
            assert_eq!(reader.pulses_read(), 10_000);
            assert_bit_exact(&read, &written);
        }
    }

    #[test]
    fn csv_is_read_in_chunks_too() {
        let written = pulses(2000);
        let mut bytes = Vec::new();
        write_lmr_csv_to(&mut bytes, &header(), &written).unwrap();
        let mut reader =
            PulseReader::from_reader("strip.csv", Box::new(Cursor::new(bytes)), None).unwrap();
        let mut chunk = Vec::new();
        let mut read = Vec::new();
        while reader.read_chunk(&mut chunk, 777).unwrap() > 0 {
            read.extend_from_slice(&chunk);
        }
        assert_bit_exact(&read, &written);
    }

    #[test]
    fn a_bad_magic_is_rejected_at_byte_0() {
        let mut bytes = lmr_bytes(&header(), &pulses(3));
        bytes[0] = 0x00;
        let message = error_of(&bytes);
        assert!(
            message.starts_with("strip_1.lmr: byte 0: magic 00 4D 52 41 57 30 31 0A is not"),
            "{message}"
        );
        let mut bytes = lmr_bytes(&header(), &pulses(3));
        bytes[6] = b'2';
        assert!(error_of(&bytes).contains("byte 0: magic 4C 4D 52 41 57 30 32 0A is not"));
    }

    #[test]
    fn a_magic_corrupted_into_printable_text_is_still_a_bad_magic_not_a_csv_error() {
        // regression: `LMRXW01\n` passed the text test and was reported as a CSV column error
        let mut bytes = lmr_bytes(&header(), &pulses(3));
        bytes[3] = b'X';
        assert!(error_of(&bytes).contains("byte 0: magic 4C 4D 52 58 57 30 31 0A is not"));
        let mut bytes = lmr_bytes(&header(), &pulses(3));
        bytes[0..3].copy_from_slice(b"abc");
        assert!(error_of(&bytes).contains("byte 0: magic"));
    }

    #[test]
    fn a_truncated_record_area_is_rejected_at_open_with_the_partial_record_offset() {
        let h = header();
        let mut bytes = lmr_bytes(&h, &pulses(3));
        bytes.truncate(bytes.len() - 5);
        let start = records_start(&h);
        let message = error_of(&bytes);
        assert_eq!(
            message,
            format!(
                "strip_1.lmr: record area 91 bytes is not a multiple of the 32-byte record \
                 (trailing 27 bytes at byte {})",
                start + 64
            )
        );
    }

    #[test]
    fn a_truncated_stream_of_unknown_size_is_rejected_when_the_partial_record_is_met() {
        let h = header();
        let mut bytes = lmr_bytes(&h, &pulses(3));
        bytes.truncate(bytes.len() - 5);
        let mut reader =
            PulseReader::from_reader("pipe.lmr", Box::new(Cursor::new(bytes)), None).unwrap();
        let mut chunk = Vec::new();
        assert_eq!(reader.read_chunk(&mut chunk, 2).unwrap(), 2);
        let e = reader.read_chunk(&mut chunk, 2).unwrap_err();
        assert!(matches!(
            e,
            FormatError::PartialRecord { offset_bytes, trailing_bytes: 27, .. }
                if offset_bytes == records_start(&h) + 64
        ));
    }

    #[test]
    fn a_time_going_back_more_than_1_ms_is_rejected_with_the_record_offset() {
        let h = header();
        let mut ps = pulses(3);
        ps[0].time_s = 10.0;
        ps[1].time_s = 10.7;
        ps[2].time_s = 10.5;
        let message = error_of(&lmr_bytes(&h, &ps));
        assert_eq!(
            message,
            format!(
                "strip_1.lmr: byte {}: time 10.5 s goes back 0.2 s from the latest earlier \
                 time 10.7 s (more than 1 ms)",
                records_start(&h) + 64
            )
        );
    }

    #[test]
    fn a_time_going_back_is_caught_across_chunk_boundaries() {
        let mut ps = pulses(3);
        ps[2].time_s = ps[1].time_s - 0.002;
        let bytes = lmr_bytes(&header(), &ps);
        let mut reader =
            PulseReader::from_reader("s.lmr", Box::new(Cursor::new(bytes)), None).unwrap();
        let mut chunk = Vec::new();
        assert_eq!(reader.read_chunk(&mut chunk, 2).unwrap(), 2);
        let e = reader.read_chunk(&mut chunk, 2).unwrap_err();
        assert!(matches!(e, FormatError::TimeBackwards { .. }), "{e}");
    }

    #[test]
    fn times_going_back_within_1_ms_are_accepted_but_not_a_slow_drift_beyond_it() {
        let mut ps = pulses(4);
        ps[0].time_s = 10.0;
        ps[1].time_s = 9.9995;
        ps[2].time_s = 9.9991;
        ps[3].time_s = 10.2;
        let (_, read) = read_bytes(&lmr_bytes(&header(), &ps), true).unwrap();
        assert_eq!(read.len(), 4);
        ps[3].time_s = 9.9985;
        let message = error_of(&lmr_bytes(&header(), &ps));
        assert!(message.contains("goes back 0.0015 s from the latest earlier time 10 s"));
    }

    #[test]
    fn a_missing_gps_week_with_gps_sow_is_rejected() {
        let mut h = header();
        h.gps_week = None;
        let message = error_of(&lmr_bytes(&h, &pulses(1)));
        assert_eq!(
            message,
            "strip_1.lmr: byte 12, header.gps_week: missing; it is required with time_system \
             \"gps_sow\""
        );
        // ... and the writer refuses to write it.
        let e = LmrWriter::create(&temp_path("noweek.lmr"), &h)
            .err()
            .unwrap();
        assert!(e.to_string().contains("header.gps_week: missing"));
        // With adjusted GPS time the week is not needed.
        h.time_system = TimeSystem::GpsAdjusted;
        assert!(read_bytes(&lmr_bytes(&h, &pulses(1)), true).is_ok());
    }

    fn raw_file(header_json: &[u8], records: &[u8]) -> Vec<u8> {
        let mut bytes = LMR_MAGIC.to_vec();
        bytes.extend_from_slice(&(header_json.len() as u32).to_le_bytes());
        bytes.extend_from_slice(header_json);
        bytes.extend_from_slice(records);
        bytes
    }

    #[test]
    fn a_header_that_is_not_json_is_rejected_at_byte_12() {
        let message = error_of(&raw_file(b"{\"format\": lidarmill", &[]));
        assert!(
            message.starts_with("strip_1.lmr: byte 12: the header is not valid JSON: "),
            "{message}"
        );
        let message = error_of(&raw_file(b"[1, 2]", &[]));
        assert_eq!(
            message,
            "strip_1.lmr: byte 12: the header is a JSON array, not an object"
        );
        let message = error_of(&raw_file(b"{\"a\": \"\xff\"}", &[]));
        assert_eq!(
            message,
            "strip_1.lmr: byte 19: the header is not valid UTF-8"
        );
    }

    #[test]
    fn a_header_length_past_the_end_is_rejected_at_byte_8() {
        let mut bytes = raw_file(b"{}", &[]);
        bytes[8] = 200;
        let message = error_of(&bytes);
        assert_eq!(
            message,
            "strip_1.lmr: byte 8: header length 200 bytes runs past the end of the file (14 bytes)"
        );
        // Without a known size, the end is found while reading.
        let e = read_bytes(&bytes, false).unwrap_err();
        assert!(
            e.to_string()
                .contains("byte 8: header length 200 bytes runs past")
        );
    }

    #[test]
    fn a_wrong_format_version_or_time_system_is_rejected() {
        for (json, expected) in [
            (
                r#"{"format":"las","version":1,"time_system":"gps_adjusted","strip":"a"}"#,
                "header.format: \"las\" is not \"lidarmill-raw\"",
            ),
            (
                r#"{"format":"lidarmill-raw","version":2,"time_system":"gps_adjusted","strip":"a"}"#,
                "header.version: 2 is not supported",
            ),
            (
                r#"{"format":"lidarmill-raw","version":1,"time_system":"utc","strip":"a"}"#,
                "header.time_system: \"utc\" is not \"gps_sow\" or \"gps_adjusted\"",
            ),
            (
                r#"{"format":"lidarmill-raw","version":1,"time_system":"gps_adjusted"}"#,
                "header.strip: missing",
            ),
        ] {
            let message = error_of(&raw_file(json.as_bytes(), &[]));
            assert!(message.contains(expected), "{message}");
        }
    }

    #[test]
    fn unknown_header_keys_are_kept() {
        let json = br#"{"format":"lidarmill-raw","version":1,"time_system":"gps_sow",
            "gps_week":2200,"strip":"L7","operator":"Ann","vendor":{"fw":"1.2"}}"#;
        let (h, read) = read_bytes(&raw_file(json, &pulses(2)[0].to_le_bytes()), true).unwrap();
        assert_eq!(read.len(), 1);
        assert_eq!(h.extra["operator"], "Ann");
        assert_eq!(h.extra["vendor"]["fw"], "1.2");
        assert_eq!(h.extra.len(), 2);
        assert_eq!(h.to_json()["operator"], "Ann");
        assert_eq!(LmrHeader::from_json("x", &h.to_json()).unwrap(), h);
    }

    #[test]
    fn a_nan_range_is_rejected_on_a_return_but_not_on_a_pulse_without_one() {
        let h = header();
        let mut ps = pulses(2);
        ps[1].flags = 0;
        ps[1].range_m = f64::NAN;
        let message = error_of(&lmr_bytes(&h, &ps));
        assert_eq!(
            message,
            format!(
                "strip_1.lmr: byte {}, range_m: NaN is not a finite number",
                records_start(&h) + 32
            )
        );
        ps[1].flags = FLAG_NO_RETURN;
        assert!(read_bytes(&lmr_bytes(&h, &ps), true).is_ok());
    }

    #[test]
    fn a_non_finite_time_and_reserved_flag_bits_are_rejected() {
        let mut ps = pulses(1);
        ps[0].time_s = f64::INFINITY;
        assert!(error_of(&lmr_bytes(&header(), &ps)).contains(", time: inf is not a finite"));
        let mut ps = pulses(1);
        ps[0].flags = 0b101;
        assert!(
            error_of(&lmr_bytes(&header(), &ps)).contains(", flags: 0x00000005 sets reserved bits")
        );
    }

    #[test]
    fn the_writer_refuses_a_time_going_backwards_and_leaves_no_file() {
        let path = temp_path("backwards.lmr");
        let mut ps = pulses(3);
        ps[2].time_s = ps[0].time_s - 1.0;
        let mut writer = LmrWriter::create(&path, &header()).unwrap();
        let e = writer.write(&ps).unwrap_err();
        assert!(matches!(e, FormatError::TimeBackwards { .. }), "{e}");
        drop(writer);
        assert!(!path.exists());
        assert!(!super::super::partial_path(&path).exists());
    }

    const HAND_MADE_CSV: &str = "\
#strip=L1
#time_system=gps_sow
#gps_week=2200

time,range_m,scan_angle_rad,along_angle_rad,intensity,return_number,number_of_returns
151631.0, 80.25, -0.5, 0, 120, 1, 1
151631.0001,81.5,-0.49,0,130,1,2
";

    #[test]
    fn a_hand_made_csv_reads_with_typed_header_values_and_default_format() {
        let path = temp_file("hand.csv", HAND_MADE_CSV.as_bytes());
        let (h, ps) = read_lmr(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(h.gps_week, Some(2200));
        assert_eq!(h.strip, "L1");
        assert_eq!(h.time_system, TimeSystem::GpsSow);
        assert_eq!(h.sensor, None);
        assert!(h.extra.is_empty());
        assert_eq!(ps.len(), 2);
        assert_eq!(ps[0].range_m, 80.25);
        assert_eq!(ps[0].scan_angle_rad, -0.5);
        assert_eq!(ps[1].number_of_returns, 2);
        assert_eq!(ps[1].flags, 0);
    }

    fn csv_error_of(text: &str) -> String {
        match read_bytes(text.as_bytes(), true) {
            Ok((_, ps)) => panic!("accepted {} pulses", ps.len()),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn csv_errors_name_the_line_and_the_column() {
        let bad = HAND_MADE_CSV.replace("130,1,2", "70000,1,2");
        assert_eq!(
            csv_error_of(&bad),
            "strip_1.lmr: line 7, column intensity: \"70000\" is not an integer in 0..=65535"
        );
        let bad = HAND_MADE_CSV.replace("81.5,", "eighty,");
        assert!(csv_error_of(&bad).starts_with("strip_1.lmr: line 7, column range_m:"));
        let bad = HAND_MADE_CSV.replace("81.5,-0.49,", "81.5,");
        assert_eq!(
            csv_error_of(&bad),
            "strip_1.lmr: line 7: 6 fields, expected 7"
        );
        let bad = HAND_MADE_CSV.replace("151631.0001", "151630.0");
        assert!(csv_error_of(&bad).starts_with("strip_1.lmr: line 7: time 151630 s goes back 1 s"));
        let bad = HAND_MADE_CSV.replace("81.5", "NaN");
        assert_eq!(
            csv_error_of(&bad),
            "strip_1.lmr: line 7, column range_m: NaN is not a finite number"
        );
    }

    #[test]
    fn csv_header_errors_name_the_line() {
        let bad = HAND_MADE_CSV.replace("#gps_week=2200\n", "");
        assert_eq!(
            csv_error_of(&bad),
            "strip_1.lmr: line 4: #gps_week: missing; it is required with time_system \"gps_sow\""
        );
        let bad = HAND_MADE_CSV.replace("#gps_week=2200", "#gps_week=-3");
        assert!(csv_error_of(&bad).starts_with("strip_1.lmr: line 3: #gps_week: -3 is not"));
        let bad = HAND_MADE_CSV.replace("scan_angle_rad,", "scan_angle,");
        assert!(csv_error_of(&bad).starts_with(
            "strip_1.lmr: line 5: column 3 is \"scan_angle\", expected \"scan_angle_rad\""
        ),);
        let bad = HAND_MADE_CSV.replace("#strip=L1", "# made by hand");
        assert!(csv_error_of(&bad).starts_with("strip_1.lmr: line 1: expected #key=value"));
        let bad = HAND_MADE_CSV.replace("#gps_week=2200", "#strip=L2");
        assert!(csv_error_of(&bad).contains("line 3: #strip is given twice (first on line 1)"));
        assert!(csv_error_of("").starts_with("strip_1.lmr: line 1: the file ends before"));
    }

    #[test]
    fn csv_key_lines_past_the_header_limit_are_refused_naming_the_line() {
        let value = "x".repeat(60_000);
        let mut text = String::new();
        for i in 0..300 {
            text.push_str(&format!("#note_{i}={value}\n"));
        }
        let e = csv_error_of(&text);
        // 280 lines of 60,008 or 60,009 characters pass 16 MiB
        assert_eq!(
            e,
            "strip_1.lmr: line 280: the #key=value lines pass the 16777216-byte limit of a header \
             before the column line"
        );
    }

    #[test]
    fn a_numeric_looking_strip_id_in_csv_stays_a_string() {
        let text = HAND_MADE_CSV.replace("#strip=L1", "#strip=12");
        let (h, _) = read_bytes(text.as_bytes(), false).unwrap();
        assert_eq!(h.strip, "12");
    }

    #[test]
    fn a_csv_with_a_flags_column_reads_the_flags() {
        let text = HAND_MADE_CSV
            .replace("number_of_returns\n", "number_of_returns,flags\n")
            .replace(", 1, 1\n", ", 1, 1, 1\n")
            .replace(",1,2\n", ",1,2,0\n");
        let (_, ps) = read_bytes(text.as_bytes(), false).unwrap();
        assert_eq!(ps[0].flags, FLAG_NO_RETURN);
        assert_eq!(ps[1].flags, 0);
    }

    #[test]
    fn header_json_round_trips_and_from_json_names_the_key() {
        let h = header();
        assert_eq!(LmrHeader::from_json("h.json", &h.to_json()).unwrap(), h);
        let mut v = h.to_json();
        v["gps_week"] = Value::from("2200");
        let e = LmrHeader::from_json("h.json", &v).unwrap_err();
        assert_eq!(
            e.to_string(),
            "h.json: gps_week: \"2200\" is not a GPS week number (a non-negative integer)"
        );
    }

    #[test]
    fn garbage_of_any_length_is_rejected_without_panicking() {
        let good = lmr_bytes(&header(), &pulses(3));
        for len in 0..good.len() {
            let _ = read_bytes(&good[..len], true);
            let _ = read_bytes(&good[..len], false);
        }
        let mut state = 12345u64;
        for _ in 0..200 {
            let mut bytes = good.clone();
            for _ in 0..4 {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let i = (state >> 33) as usize % bytes.len();
                bytes[i] = (state >> 17) as u8;
            }
            let _ = read_bytes(&bytes, true);
            let _ = read_bytes(&bytes, false);
        }
    }
}
