//! A streaming scanner of GNSS observation files (RINEX 2.x, 3.x and 4.x, Hatanaka-compressed
//! CRINEX 1 and 3, each optionally gzip-compressed), for the base-station QC of the report.
//!
//! What it reads: the header (marker, receiver, antenna and its height, approximate position,
//! interval, first observation time and its time system, observation types), then every epoch
//! record's time, event flag and satellite count, and the event records (antenna moved, new site
//! occupation, header information, external event) with the header lines they carry. It does not
//! decode observations: it counts their lines and skips them, so memory stays constant whatever
//! the file's length (a line is refused past 64 KiB, a header past 10,000 lines), and a malformed
//! line is an error naming its 1-based line number (of the decompressed text), never a panic.
//!
//! Epoch records, by version:
//!
//! - RINEX 2: `yy mm dd hh mi ss.sssssss f nnn` then up to 12 satellites (3 characters each) per
//!   line, continued on following lines; each satellite's observations take `ceil(n_obs / 5)`
//!   lines, with `n_obs` from `# / TYPES OF OBSERV`.
//! - RINEX 3 and 4: `> yyyy mm dd hh mi ss.sssssss f nnn`, then one line per satellite.
//! - CRINEX 1 and 3 (Hatanaka): the epoch line is a *text difference* against the previous epoch
//!   line: a space keeps the old character, `&` makes it a space, any other character replaces
//!   it; a line starting with `&` (CRINEX 1) or `>` (CRINEX 3) is written in full. CRINEX 1 puts
//!   all satellites on that one line. A clock-offset line follows, then one line per satellite.
//!   The differences of the observations are skipped, as the report needs none of them.
//!
//! For an event flag 2 to 5 the satellite count is the number of special lines that follow
//! (header lines for flags 3 and 4), and no observations follow.

use std::io::{self, BufRead, BufReader, Cursor, Read};
use std::path::Path;

use serde::Serialize;

use super::{FormatError, Place, display_name, invalid, io_error, read_full};

/// Seconds from 1970-01-01 to the GPS epoch 1980-01-06 (days 3657).
const GPS_EPOCH_UNIX_DAYS: i64 = 3657;
const DAY_S: f64 = 86_400.0;

/// Longest line accepted, in bytes: far above RINEX's longest (a RINEX 3 observation line of 999
/// observation types is 16 kB), and the bound on memory whatever the input.
const MAX_LINE_BYTES: u64 = 1 << 16;

/// Longest header accepted, in lines: far above what writers produce (tens of lines, a few
/// hundred with comments), and with [`MAX_LINE_BYTES`] the bound on the header's memory.
const MAX_HEADER_LINES: u64 = 10_000;

/// Buffer of the file reader and of the gzip decoder.
const STREAM_BUFFER_BYTES: usize = 1 << 16;

/// The first bytes of a gzip member (RFC 1952).
const GZIP_MAGIC: [u8; 2] = [0x1f, 0x8b];

/// The first bytes of a Unix `compress` (`.Z`) file, as old RINEX archives are.
const UNIX_COMPRESS_MAGIC: [u8; 2] = [0x1f, 0x9d];

/// A calendar time as written in the file, in the file's time system.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RinexTime {
    pub year: i32,
    pub month: u32,
    pub day: u32,
    pub hour: u32,
    pub minute: u32,
    pub second: f64,
}

/// Days from 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's `days_from_civil`).
fn days_from_civil(year: i32, month: u32, day: u32) -> i64 {
    let y = i64::from(year) - i64::from(month <= 2);
    let era = if y >= 0 { y } else { y - 399 } / 400;
    let yoe = y - era * 400;
    let m = i64::from(month);
    let doy = (153 * (if m > 2 { m - 3 } else { m + 9 }) + 2) / 5 + i64::from(day) - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

impl RinexTime {
    /// Seconds since the GPS epoch (1980-01-06 00:00:00), reading the calendar time as GPS time.
    ///
    /// ```
    /// # use lidarmill::formats::rinex::RinexTime;
    /// let t = RinexTime { year: 1980, month: 1, day: 13, hour: 0, minute: 0, second: 1.5 };
    /// assert_eq!(t.gps_seconds(), 604_801.5);
    /// ```
    pub fn gps_seconds(&self) -> f64 {
        let days = days_from_civil(self.year, self.month, self.day) - GPS_EPOCH_UNIX_DAYS;
        days as f64 * DAY_S
            + f64::from(self.hour) * 3600.0
            + f64::from(self.minute) * 60.0
            + self.second
    }

    /// `YYYY-MM-DDThh:mm:ss.s`.
    pub fn to_iso(&self) -> String {
        format!(
            "{:04}-{:02}-{:02}T{:02}:{:02}:{:04.1}",
            self.year, self.month, self.day, self.hour, self.minute, self.second
        )
    }
}

/// The header values the QC reports.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RinexHeader {
    /// RINEX version, e.g. 2.10, 3.01, 4.0.
    pub version: f64,
    /// `Some("1.0")` / `Some("3.0")` for a Hatanaka-compressed file.
    pub crinex_version: Option<String>,
    pub gzip: bool,
    /// Satellite system letter of `RINEX VERSION / TYPE` (`G`, `R`, `E`, `M`, ...).
    pub satellite_system: String,
    pub marker_name: String,
    pub marker_number: String,
    pub observer: String,
    pub agency: String,
    pub receiver_number: String,
    pub receiver_type: String,
    pub receiver_version: String,
    pub antenna_number: String,
    pub antenna_type: String,
    /// `ANTENNA: DELTA H/E/N`: height of the antenna reference point above the marker, and the
    /// east and north eccentricities (m).
    pub antenna_delta_hen_m: Option<[f64; 3]>,
    /// `APPROX POSITION XYZ` (ECEF, m).
    pub approx_position_ecef_m: Option<[f64; 3]>,
    pub interval_s: Option<f64>,
    pub time_of_first_obs: Option<RinexTime>,
    pub time_of_last_obs: Option<RinexTime>,
    /// Time system of `TIME OF FIRST OBS` (`GPS` when blank, as the format says for GPS files).
    pub time_system: String,
    /// Observation types per satellite system (RINEX 2: one entry, system `*`).
    pub observation_types: Vec<(String, usize)>,
    /// Lines of the header, the `END OF HEADER` line included.
    pub lines: u64,
}

/// What an epoch record's flag says.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EpochKind {
    /// Flag 0: observations.
    Ok,
    /// Flag 1: power failure between the previous epoch and this one; observations follow.
    PowerFailure,
    /// Flag 2: start of moving antenna.
    AntennaMoving,
    /// Flag 3: new site occupation (end of kinematic data).
    NewSite,
    /// Flag 4: header information follows.
    HeaderInformation,
    /// Flag 5: external event.
    ExternalEvent,
    /// Flag 6: cycle slip records follow (a repeated epoch, not a new one).
    CycleSlips,
}

impl EpochKind {
    fn from_flag(flag: u8) -> Option<EpochKind> {
        Some(match flag {
            0 => EpochKind::Ok,
            1 => EpochKind::PowerFailure,
            2 => EpochKind::AntennaMoving,
            3 => EpochKind::NewSite,
            4 => EpochKind::HeaderInformation,
            5 => EpochKind::ExternalEvent,
            6 => EpochKind::CycleSlips,
            _ => return None,
        })
    }
    /// Flags 2 to 5: special records, not observations.
    pub fn is_event(self) -> bool {
        matches!(
            self,
            EpochKind::AntennaMoving
                | EpochKind::NewSite
                | EpochKind::HeaderInformation
                | EpochKind::ExternalEvent
        )
    }
}

/// One epoch record.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpochRecord {
    /// 1-based line of the epoch line.
    pub line: u64,
    /// Absent where an event record leaves the date blank (allowed for flags 2 to 5).
    pub time: Option<RinexTime>,
    pub kind: EpochKind,
    /// Satellites observed (flags 0, 1, 6) or special lines (flags 2 to 5).
    pub count: usize,
    /// The special lines of an event record, as written.
    pub event_lines: Vec<String>,
}

/// The streaming scanner: [`RinexScanner::open`] reads the header, then
/// [`RinexScanner::next_epoch`] returns the epoch records one by one.
pub struct RinexScanner<'a> {
    name: String,
    reader: Box<dyn BufRead + Send + 'a>,
    line_no: u64,
    buf: Vec<u8>,
    header: RinexHeader,
    /// Observation lines per satellite (RINEX 2).
    lines_per_satellite: usize,
    /// The previous epoch line, for CRINEX differences.
    crinex_previous: String,
}

fn field(line: &str, from: usize, to: usize) -> &str {
    let to = to.min(line.len());
    if from >= to { "" } else { &line[from..to] }
}

fn label(line: &str) -> &str {
    field(line, 60, 80).trim()
}

impl<'a> RinexScanner<'a> {
    /// Opens a file (plain or gzip, recognised by its magic bytes) and reads its header.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let file = BufReader::with_capacity(
            STREAM_BUFFER_BYTES,
            crate::blobs::input::Input::open(path).map_err(io_error(&name))?,
        );
        Self::from_reader(&name, Box::new(file))
    }

    /// Reads the header from any buffered stream, plain text or gzip (recognised by its magic
    /// bytes, as [`RinexScanner::open`] does); `name` names it in messages. The stream may be
    /// borrowed (`'a`), e.g. an upload being read once.
    pub fn from_reader(
        name: &str,
        mut reader: Box<dyn BufRead + Send + 'a>,
    ) -> Result<Self, FormatError> {
        // read, not peeked: a stream may return fewer bytes than asked from any one read
        let mut magic = [0u8; 2];
        let n = read_full(&mut reader, &mut magic).map_err(io_error(name))?;
        let magic = &magic[..n];
        let gzip = magic == GZIP_MAGIC;
        if magic == UNIX_COMPRESS_MAGIC {
            return Err(invalid(
                name,
                Place::byte(0),
                "compressed with Unix compress (.Z), which is not read: decompress it, or \
                 gzip it",
            ));
        }
        let reader = Cursor::new(magic.to_vec()).chain(reader);
        let reader: Box<dyn BufRead + Send + 'a> = if gzip {
            Box::new(BufReader::with_capacity(
                STREAM_BUFFER_BYTES,
                flate2::read::MultiGzDecoder::new(reader),
            ))
        } else {
            Box::new(reader)
        };
        let mut s = RinexScanner {
            name: name.to_string(),
            reader,
            line_no: 0,
            buf: Vec::new(),
            header: RinexHeader {
                gzip,
                ..RinexHeader::default()
            },
            lines_per_satellite: 1,
            crinex_previous: String::new(),
        };
        s.read_header()?;
        Ok(s)
    }

    pub fn header(&self) -> &RinexHeader {
        &self.header
    }

    /// The file's name as given.
    pub fn name(&self) -> &str {
        &self.name
    }

    fn err(&self, message: impl Into<String>) -> FormatError {
        invalid(&self.name, Place::line(self.line_no), message)
    }

    /// The next line without its end-of-line, non-ASCII bytes as `?`; `None` at the end.
    fn next_line(&mut self) -> Result<Option<String>, FormatError> {
        self.buf.clear();
        let read = self
            .reader
            .by_ref()
            .take(MAX_LINE_BYTES + 1)
            .read_until(b'\n', &mut self.buf);
        let n = read.map_err(|e| self.read_error(e))?;
        if n == 0 {
            return Ok(None);
        }
        self.line_no += 1;
        if n as u64 > MAX_LINE_BYTES && self.buf.last() != Some(&b'\n') {
            return Err(self.err(format!(
                "longer than {MAX_LINE_BYTES} bytes: not a RINEX line (is this a text file?)"
            )));
        }
        while matches!(self.buf.last(), Some(b'\n' | b'\r')) {
            self.buf.pop();
        }
        Ok(Some(
            self.buf
                .iter()
                .map(|&b| if b.is_ascii() { b as char } else { '?' })
                .collect(),
        ))
    }

    /// A read error; the gzip decoder's (a corrupt or cut-short stream) is placed at the line of
    /// the decompressed text it stopped before.
    fn read_error(&self, e: io::Error) -> FormatError {
        let from_decoder = matches!(
            e.kind(),
            io::ErrorKind::InvalidInput | io::ErrorKind::InvalidData | io::ErrorKind::UnexpectedEof
        );
        if self.header.gzip && from_decoder {
            invalid(
                &self.name,
                Place::line(self.line_no + 1),
                format!("the gzip data is corrupt or cut short: {e}"),
            )
        } else {
            io_error(&self.name)(e)
        }
    }

    fn require_line(&mut self, what: &str) -> Result<String, FormatError> {
        match self.next_line()? {
            Some(l) => Ok(l),
            None => Err(invalid(
                &self.name,
                Place::line(self.line_no + 1),
                format!("the file ends where {what} was expected"),
            )),
        }
    }

    fn number(&self, text: &str, what: &str) -> Result<f64, FormatError> {
        let t = text.trim();
        // FORTRAN exponents
        let v: Option<f64> = t.replace(['D', 'd'], "E").parse().ok();
        match v {
            Some(v) if v.is_finite() => Ok(v),
            _ => Err(self.err(format!("{what}: {t:?} is not a number"))),
        }
    }

    fn integer(&self, text: &str, what: &str) -> Result<i64, FormatError> {
        let t = text.trim();
        t.parse()
            .map_err(|_| self.err(format!("{what}: {t:?} is not an integer")))
    }

    fn read_header(&mut self) -> Result<(), FormatError> {
        let first = self.require_line("the RINEX VERSION / TYPE line")?;
        let mut line = first;
        if label(&line).starts_with("CRINEX VERS") {
            let v = field(&line, 0, 20).trim().to_string();
            if !(v.starts_with('1') || v.starts_with('3')) {
                return Err(self.err(format!("CRINEX version {v:?} is not supported (1.0, 3.0)")));
            }
            self.header.crinex_version = Some(v);
            let prog = self.require_line("the CRINEX PROG / DATE line")?;
            if !label(&prog).starts_with("CRINEX PROG") {
                return Err(self.err("expected CRINEX PROG / DATE"));
            }
            line = self.require_line("the RINEX VERSION / TYPE line")?;
        }
        if label(&line) != "RINEX VERSION / TYPE" {
            return Err(self.err(format!(
                "expected RINEX VERSION / TYPE, found {:?}",
                label(&line)
            )));
        }
        let version = self.number(field(&line, 0, 9), "RINEX version")?;
        if !(2.0..5.0).contains(&version) {
            return Err(self.err(format!("RINEX version {version} is not supported (2 to 4)")));
        }
        let file_type = field(&line, 20, 21);
        if file_type != "O" {
            return Err(self.err(format!(
                "file type {file_type:?}: not an observation file (O)"
            )));
        }
        self.header.version = version;
        self.header.satellite_system = match field(&line, 40, 41).trim() {
            "" => "G".to_string(),
            s => s.to_string(),
        };
        let mut rinex2_types_left = 0usize;
        loop {
            if self.line_no >= MAX_HEADER_LINES {
                return Err(self.err(format!(
                    "no END OF HEADER in the first {MAX_HEADER_LINES} lines"
                )));
            }
            let line = self.require_line("END OF HEADER")?;
            let lab = label(&line).to_string();
            let h = &mut self.header;
            match lab.as_str() {
                "END OF HEADER" => break,
                "MARKER NAME" => h.marker_name = field(&line, 0, 60).trim().to_string(),
                "MARKER NUMBER" => h.marker_number = field(&line, 0, 20).trim().to_string(),
                "OBSERVER / AGENCY" => {
                    h.observer = field(&line, 0, 20).trim().to_string();
                    h.agency = field(&line, 20, 60).trim().to_string();
                }
                "REC # / TYPE / VERS" => {
                    h.receiver_number = field(&line, 0, 20).trim().to_string();
                    h.receiver_type = field(&line, 20, 40).trim().to_string();
                    h.receiver_version = field(&line, 40, 60).trim().to_string();
                }
                "ANT # / TYPE" => {
                    h.antenna_number = field(&line, 0, 20).trim().to_string();
                    h.antenna_type = field(&line, 20, 40).trim().to_string();
                }
                "APPROX POSITION XYZ" => {
                    self.header.approx_position_ecef_m =
                        Some(self.three_numbers(&line, "APPROX POSITION XYZ")?);
                }
                "ANTENNA: DELTA H/E/N" => {
                    self.header.antenna_delta_hen_m =
                        Some(self.three_numbers(&line, "ANTENNA: DELTA H/E/N")?);
                }
                "INTERVAL" => {
                    let v = self.number(field(&line, 0, 10), "INTERVAL")?;
                    if v <= 0.0 {
                        return Err(self.err(format!("INTERVAL {v} s is not positive")));
                    }
                    self.header.interval_s = Some(v);
                }
                "TIME OF FIRST OBS" | "TIME OF LAST OBS" => {
                    let t = self.header_time(&line, &lab)?;
                    let system = field(&line, 48, 51).trim().to_string();
                    if lab == "TIME OF FIRST OBS" {
                        self.header.time_of_first_obs = Some(t);
                        self.header.time_system = if system.is_empty() {
                            "GPS".to_string()
                        } else {
                            system
                        };
                    } else {
                        self.header.time_of_last_obs = Some(t);
                    }
                }
                "# / TYPES OF OBSERV" => {
                    // RINEX 2: count in columns 1-6, continuation lines leave them blank
                    if field(&line, 0, 6).trim().is_empty() {
                        if rinex2_types_left == 0 {
                            return Err(self.err(
                                "a continuation of # / TYPES OF OBSERV with no count before it",
                            ));
                        }
                    } else {
                        let n = self.integer(field(&line, 0, 6), "# / TYPES OF OBSERV")?;
                        if !(0..=999).contains(&n) {
                            return Err(self.err(format!("{n} observation types")));
                        }
                        let n = n as usize;
                        self.header.observation_types = vec![("*".to_string(), n)];
                        self.lines_per_satellite = n.div_ceil(5).max(1);
                        rinex2_types_left = n;
                    }
                    rinex2_types_left = rinex2_types_left.saturating_sub(9);
                }
                "SYS / # / OBS TYPES" => {
                    let sys = field(&line, 0, 1).trim().to_string();
                    if !sys.is_empty() {
                        let n = self.integer(field(&line, 3, 6), "SYS / # / OBS TYPES count")?;
                        if !(0..=999).contains(&n) {
                            return Err(self.err(format!("{n} observation types")));
                        }
                        self.header.observation_types.push((sys, n as usize));
                    }
                }
                _ => {}
            }
        }
        if self.header.time_system.is_empty() {
            self.header.time_system = "GPS".to_string();
        }
        self.header.lines = self.line_no;
        Ok(())
    }

    /// Three numbers of a header line (format 3F14.4): split at blanks, as some writers do not
    /// keep the columns, else by the columns.
    fn three_numbers(&self, line: &str, what: &str) -> Result<[f64; 3], FormatError> {
        let words: Vec<&str> = field(line, 0, 60).split_whitespace().collect();
        let texts: Vec<&str> = if words.len() == 3 {
            words
        } else {
            vec![field(line, 0, 14), field(line, 14, 28), field(line, 28, 42)]
        };
        let mut v = [0.0; 3];
        for (k, t) in texts.iter().enumerate() {
            v[k] = self.number(t, what)?;
        }
        Ok(v)
    }

    fn header_time(&self, line: &str, what: &str) -> Result<RinexTime, FormatError> {
        let year = self.integer(field(line, 0, 6), what)?;
        let month = self.integer(field(line, 6, 12), what)?;
        let day = self.integer(field(line, 12, 18), what)?;
        let hour = self.integer(field(line, 18, 24), what)?;
        let minute = self.integer(field(line, 24, 30), what)?;
        let second = self.number(field(line, 30, 43), what)?;
        self.checked_time(year, month, day, hour, minute, second, what)
    }

    #[allow(clippy::too_many_arguments)]
    fn checked_time(
        &self,
        year: i64,
        month: i64,
        day: i64,
        hour: i64,
        minute: i64,
        second: f64,
        what: &str,
    ) -> Result<RinexTime, FormatError> {
        let ok = (1900..=2200).contains(&year)
            && (1..=12).contains(&month)
            && (1..=31).contains(&day)
            && (0..=23).contains(&hour)
            && (0..=59).contains(&minute)
            && (0.0..61.0).contains(&second);
        if !ok {
            return Err(self.err(format!(
                "{what}: {year}-{month}-{day} {hour}:{minute}:{second} is not a valid time"
            )));
        }
        Ok(RinexTime {
            year: year as i32,
            month: month as u32,
            day: day as u32,
            hour: hour as u32,
            minute: minute as u32,
            second,
        })
    }

    /// The next epoch record, `None` at the end of the file.
    pub fn next_epoch(&mut self) -> Result<Option<EpochRecord>, FormatError> {
        let mut line = loop {
            match self.next_line()? {
                None => return Ok(None),
                Some(l) if l.trim().is_empty() => continue,
                Some(l) => break l,
            }
        };
        let crinex = self.header.crinex_version.is_some();
        if crinex {
            line = self.crinex_epoch_line(&line)?;
        }
        let epoch_line_no = self.line_no;
        let rinex3 = self.header.version >= 3.0;
        let (time, kind, count) = if rinex3 {
            self.parse_epoch3(&line)?
        } else {
            self.parse_epoch2(&line)?
        };
        let mut event_lines = Vec::new();
        if kind.is_event() {
            for _ in 0..count {
                let l = self.require_line("a special record of the event")?;
                event_lines.push(l.trim_end().to_string());
            }
        } else {
            if crinex {
                // the clock offset line
                self.require_line("the clock offset line of the epoch")?;
            } else if !rinex3 && count > 12 {
                // RINEX 2: satellite list continuation lines
                for _ in 0..(count - 1) / 12 {
                    let l = self.require_line("a continuation of the satellite list")?;
                    if !field(&l, 0, 32).trim().is_empty() {
                        return Err(
                            self.err("expected a satellite list continuation (32 blanks first)")
                        );
                    }
                }
            }
            let per_satellite = if crinex || rinex3 {
                1
            } else {
                self.lines_per_satellite
            };
            for _ in 0..count * per_satellite {
                let l = self.require_line("an observation line")?;
                if rinex3 && !crinex && l.starts_with('>') {
                    return Err(self.err(format!(
                        "an epoch line where the observations of the epoch at line {epoch_line_no} ({count} satellites) were expected"
                    )));
                }
            }
        }
        Ok(Some(EpochRecord {
            line: epoch_line_no,
            time,
            kind,
            count,
            event_lines,
        }))
    }

    /// Recovers a CRINEX epoch line from its difference against the previous one.
    fn crinex_epoch_line(&mut self, diff: &str) -> Result<String, FormatError> {
        let v3 = self.header.version >= 3.0;
        let init = if v3 {
            diff.starts_with('>')
        } else {
            diff.starts_with('&')
        };
        let text = if init {
            if v3 {
                diff.to_string()
            } else {
                format!(" {}", &diff[1..])
            }
        } else {
            if self.crinex_previous.is_empty() {
                return Err(self.err(
                    "a differential CRINEX epoch line before any initialised one ('&' or '>')",
                ));
            }
            let mut old: Vec<u8> = self.crinex_previous.bytes().collect();
            if old.len() < diff.len() {
                old.resize(diff.len(), b' ');
            }
            for (i, c) in diff.bytes().enumerate() {
                match c {
                    b' ' => {}
                    b'&' => old[i] = b' ',
                    c => old[i] = c,
                }
            }
            String::from_utf8_lossy(&old).into_owned()
        };
        self.crinex_previous = text.clone();
        Ok(text)
    }

    fn epoch_fields(
        &self,
        line: &str,
        cols: [(usize, usize); 6],
        flag_col: usize,
        count_cols: (usize, usize),
    ) -> Result<(Option<RinexTime>, EpochKind, usize), FormatError> {
        let flag_text = field(line, flag_col, flag_col + 1).trim();
        let flag = if flag_text.is_empty() {
            0
        } else {
            self.integer(flag_text, "epoch flag")? as u8
        };
        let kind = EpochKind::from_flag(flag)
            .ok_or_else(|| self.err(format!("epoch flag {flag} is not 0 to 6")))?;
        let count_text = field(line, count_cols.0, count_cols.1).trim();
        let count = if count_text.is_empty() {
            0
        } else {
            let n = self.integer(count_text, "number of satellites")?;
            if !(0..=999).contains(&n) {
                return Err(self.err(format!("{n} satellites in an epoch")));
            }
            n as usize
        };
        let date_blank = cols
            .iter()
            .all(|&(a, b)| field(line, a, b).trim().is_empty());
        let time = if date_blank && kind.is_event() {
            None
        } else {
            let mut v = [0i64; 5];
            for (k, &(a, b)) in cols[..5].iter().enumerate() {
                v[k] = self.integer(field(line, a, b), "epoch time")?;
            }
            let second = self.number(field(line, cols[5].0, cols[5].1), "epoch seconds")?;
            let year = if v[0] < 100 {
                if v[0] < 80 { 2000 + v[0] } else { 1900 + v[0] }
            } else {
                v[0]
            };
            Some(self.checked_time(year, v[1], v[2], v[3], v[4], second, "epoch time")?)
        };
        Ok((time, kind, count))
    }

    fn parse_epoch2(
        &self,
        line: &str,
    ) -> Result<(Option<RinexTime>, EpochKind, usize), FormatError> {
        if line.len() < 29 {
            return Err(self.err(format!(
                "a RINEX 2 epoch line needs at least 29 characters: {:?}",
                line.trim_end()
            )));
        }
        self.epoch_fields(
            line,
            [(0, 3), (3, 6), (6, 9), (9, 12), (12, 15), (15, 26)],
            28,
            (29, 32),
        )
    }

    fn parse_epoch3(
        &self,
        line: &str,
    ) -> Result<(Option<RinexTime>, EpochKind, usize), FormatError> {
        if !line.starts_with('>') || line.len() < 32 {
            return Err(self.err(format!(
                "expected an epoch line ('>' and at least 32 characters): {:?}",
                line.trim_end()
            )));
        }
        self.epoch_fields(
            line,
            [(2, 6), (7, 9), (10, 12), (13, 15), (16, 18), (18, 29)],
            31,
            (32, 35),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::test_support::test_data;

    fn scan_all(path: &Path) -> (RinexHeader, Vec<EpochRecord>) {
        let mut s = RinexScanner::open(path).unwrap_or_else(|e| panic!("{e}"));
        let mut epochs = Vec::new();
        while let Some(e) = s.next_epoch().unwrap_or_else(|e| panic!("{e}")) {
            epochs.push(e);
        }
        (s.header().clone(), epochs)
    }

    fn scan_text(text: &str) -> Result<Vec<EpochRecord>, FormatError> {
        let reader: Box<dyn BufRead + Send> =
            Box::new(std::io::Cursor::new(text.as_bytes().to_vec()));
        let mut s = RinexScanner::from_reader("t.obs", reader)?;
        let mut out = Vec::new();
        while let Some(e) = s.next_epoch()? {
            out.push(e);
        }
        Ok(out)
    }

    #[test]
    fn gps_seconds_count_from_1980_01_06() {
        let t = RinexTime {
            year: 1980,
            month: 1,
            day: 6,
            hour: 0,
            minute: 0,
            second: 0.0,
        };
        assert_eq!(t.gps_seconds(), 0.0);
        // 2005-04-02 is GPS week 1316, day 6 (Saturday)
        let t = RinexTime {
            year: 2005,
            month: 4,
            day: 2,
            hour: 0,
            minute: 0,
            second: 0.0,
        };
        assert_eq!(t.gps_seconds(), 1316.0 * 604_800.0 + 6.0 * 86_400.0);
    }

    #[test]
    fn the_rinex_2_base_file_reads_as_its_header_says() {
        let (h, epochs) = scan_all(&test_data("rinex/07590920.05o"));
        assert_eq!(h.version, 2.10);
        assert_eq!(h.marker_name, "0759");
        assert_eq!(h.receiver_type, "TRIMBLE 5700");
        assert_eq!(h.antenna_type, "TRM29659.00");
        assert_eq!(
            h.approx_position_ecef_m,
            Some([-3976219.5082, 3382372.5671, 3652512.9849])
        );
        assert_eq!(h.antenna_delta_hen_m, Some([0.0, 0.0, 0.0]));
        assert_eq!(h.interval_s, Some(30.0));
        assert_eq!(h.observation_types, vec![("*".to_string(), 4)]);
        // three header-information records (a splice comment) among the 120 epochs
        let events = epochs.iter().filter(|e| e.kind.is_event()).count();
        assert_eq!(events, 3);
        let epochs: Vec<EpochRecord> = epochs.into_iter().filter(|e| !e.kind.is_event()).collect();
        assert_eq!(epochs.len(), 120);
        assert!(epochs.iter().all(|e| e.kind == EpochKind::Ok));
        let first = epochs[0].time.unwrap_or_else(|| panic!("no time"));
        let last = epochs[119].time.unwrap_or_else(|| panic!("no time"));
        assert_eq!((first.year, first.month, first.day), (2005, 4, 2));
        // the receiver's clock steers in milliseconds: epochs at 0.004 s past the second
        assert!((last.gps_seconds() - first.gps_seconds() - 119.0 * 30.0).abs() < 0.01);
        assert_eq!(epochs[0].count, 8);
    }

    #[test]
    fn the_rinex_3_demo_file_has_two_epochs() {
        let (h, epochs) = scan_all(&test_data("rinex/demo3.10o"));
        assert_eq!(h.version, 3.01);
        assert_eq!(h.marker_name, "MRKR");
        assert_eq!(
            h.approx_position_ecef_m,
            Some([4789028.4701, 176610.0133, 4195017.031])
        );
        assert_eq!(h.interval_s, Some(30.0));
        let times: Vec<String> = epochs
            .iter()
            .filter_map(|e| e.time.map(|t| t.to_iso()))
            .collect();
        assert_eq!(times, ["2010-03-05T00:00:00.0", "2010-03-05T00:00:30.0"]);
    }

    #[test]
    fn the_crinex_file_decodes_to_the_epochs_of_its_plain_twin() {
        let (hc, crx) = scan_all(&test_data("rinex/sample.crx"));
        let (hp, rnx) = scan_all(&test_data("rinex/sample.rnx"));
        assert_eq!(hc.crinex_version.as_deref(), Some("3.0"));
        assert_eq!(hc.observation_types, hp.observation_types);
        let strip = |v: &[EpochRecord]| -> Vec<(Option<RinexTime>, EpochKind, usize)> {
            v.iter().map(|e| (e.time, e.kind, e.count)).collect()
        };
        assert_eq!(strip(&crx), strip(&rnx));
        assert_eq!(crx.len(), 1);
        assert_eq!(crx[0].count, 8);
    }

    #[test]
    fn a_gzipped_file_reads_like_the_plain_one() {
        use std::io::Write;
        let plain = std::fs::read(test_data("rinex/07590920.05o")).unwrap_or_default();
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        gz.write_all(&plain).unwrap_or_else(|e| panic!("{e}"));
        let bytes = gz.finish().unwrap_or_default();
        let path = crate::formats::test_support::temp_file("base.05o.gz", &bytes);
        let (h, epochs) = scan_all(&path);
        assert!(h.gzip);
        assert_eq!(epochs.len(), 123);
        let _ = std::fs::remove_file(path);
    }

    /// Gives at most `n` bytes per read.
    struct ShortReads<R> {
        inner: R,
        n: usize,
    }

    impl<R: std::io::Read> std::io::Read for ShortReads<R> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = buf.len().min(self.n);
            self.inner.read(&mut buf[..n])
        }
    }

    #[test]
    fn a_gzipped_stream_is_recognised_even_when_read_one_byte_at_a_time() {
        use std::io::Write;
        let plain = std::fs::read(test_data("rinex/sample.rnx")).unwrap_or_default();
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        gz.write_all(&plain).unwrap_or_else(|e| panic!("{e}"));
        let bytes = gz.finish().unwrap_or_default();
        let trickle = ShortReads {
            inner: std::io::Cursor::new(bytes),
            n: 1,
        };
        let reader: Box<dyn BufRead + Send> = Box::new(BufReader::with_capacity(1, trickle));
        let mut s = RinexScanner::from_reader("b.rnx.gz", reader).unwrap_or_else(|e| panic!("{e}"));
        assert!(s.header().gzip);
        assert_eq!(s.header().version, 3.01);
        let mut epochs = 0;
        while s.next_epoch().unwrap_or_else(|e| panic!("{e}")).is_some() {
            epochs += 1;
        }
        assert_eq!(epochs, 1);
    }

    #[test]
    fn a_stream_borrowed_from_the_caller_can_be_scanned() {
        let text = std::fs::read(test_data("rinex/demo3.10o")).unwrap_or_default();
        let mut slice = text.as_slice();
        let mut s = RinexScanner::from_reader("demo3.10o", Box::new(&mut slice))
            .unwrap_or_else(|e| panic!("{e}"));
        while s.next_epoch().unwrap_or_else(|e| panic!("{e}")).is_some() {}
        drop(s);
        assert!(slice.is_empty());
    }

    #[test]
    fn a_line_longer_than_64_kib_is_an_error_naming_its_line_not_a_memory_hog() {
        let mut text = HEADER2.as_bytes().to_vec();
        text.extend(std::iter::repeat_n(b'x', (MAX_LINE_BYTES + 10) as usize));
        let e = scan_text(&String::from_utf8(text).unwrap_or_default())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert_eq!(
            e,
            "t.obs: line 6: longer than 65536 bytes: not a RINEX line (is this a text file?)"
        );
    }

    #[test]
    fn a_header_without_its_end_is_refused_after_10000_lines() {
        let mut text = HEADER2.lines().take(3).collect::<Vec<_>>().join("\n");
        for _ in 0..MAX_HEADER_LINES {
            text.push_str(
                "\nG    3 C1C L1C D1C                                          SYS / # / OBS TYPES",
            );
        }
        let e = scan_text(&text)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert_eq!(
            e,
            "t.obs: line 10000: no END OF HEADER in the first 10000 lines"
        );
    }

    #[test]
    fn a_unix_compressed_file_is_refused_at_byte_0_with_what_to_do() {
        let reader: Box<dyn BufRead + Send> =
            Box::new(std::io::Cursor::new(vec![0x1f, 0x9d, 0x90, 0x20, 0x20]));
        let e = RinexScanner::from_reader("base.05o.Z", reader)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.starts_with("base.05o.Z: byte 0: compressed with Unix compress (.Z)"),
            "{e}"
        );
    }

    #[test]
    fn a_cut_or_corrupt_gzip_stream_is_an_error_naming_the_line_it_stopped_before() {
        use std::io::Write;
        let plain = std::fs::read(test_data("rinex/07590920.05o")).unwrap_or_default();
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        gz.write_all(&plain).unwrap_or_else(|e| panic!("{e}"));
        let bytes = gz.finish().unwrap_or_default();
        let scan = |bytes: Vec<u8>| -> String {
            let reader: Box<dyn BufRead + Send> = Box::new(std::io::Cursor::new(bytes));
            let result = RinexScanner::from_reader("base.05o.gz", reader).and_then(|mut s| {
                while s.next_epoch()?.is_some() {}
                Ok(())
            });
            result.err().map(|e| e.to_string()).unwrap_or_default()
        };
        let mut trailing = bytes.clone();
        trailing.extend_from_slice(b"trailing garbage");
        let e = scan(trailing);
        assert!(
            e.starts_with("base.05o.gz: line 1092: the gzip data is corrupt or cut short: "),
            "{e}"
        );
        let e = scan(bytes[..bytes.len() / 2].to_vec());
        assert!(
            e.starts_with("base.05o.gz: line ")
                && e.contains("the gzip data is corrupt or cut short"),
            "{e}"
        );
    }

    #[test]
    fn a_gzipped_crinex_file_decodes_like_its_plain_twin() {
        use std::io::Write;
        let plain = std::fs::read(test_data("rinex/sample.crx")).unwrap_or_default();
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        gz.write_all(&plain).unwrap_or_else(|e| panic!("{e}"));
        let path = crate::formats::test_support::temp_file(
            "sample.crx.gz",
            &gz.finish().unwrap_or_default(),
        );
        let (h, crx) = scan_all(&path);
        let (_, rnx) = scan_all(&test_data("rinex/sample.rnx"));
        assert!(h.gzip && h.crinex_version.is_some());
        // the same epochs; the CRINEX header is two lines longer
        let strip = |v: &[EpochRecord]| -> Vec<(Option<RinexTime>, EpochKind, usize, u64)> {
            v.iter()
                .map(|e| (e.time, e.kind, e.count, e.line))
                .collect()
        };
        assert_eq!(
            strip(&crx),
            strip(&rnx)
                .into_iter()
                .map(|(t, k, c, l)| (t, k, c, l + 2))
                .collect::<Vec<_>>()
        );
        let _ = std::fs::remove_file(path);
    }

    const HEADER2: &str =
        "     2.11           OBSERVATION DATA    G (GPS)             RINEX VERSION / TYPE
BASE                                                        MARKER NAME
     2    C1    L1                                          # / TYPES OF OBSERV
     1.0000                                                 INTERVAL
                                                            END OF HEADER
";

    #[test]
    fn crinex_1_epoch_differences_and_event_records_are_recovered() {
        let text = format!(
            "1.0                 COMPACT RINEX FORMAT                    CRINEX VERS   / TYPE
RNX2CRX ver.4.0.8                       08-Apr-21 06:56     CRINEX PROG / DATE
{HEADER2}&24  1  2  3  4  5.0000000  0  2G01G02

3&1 3&2
3&1 3&2
{d2}

1 1
1 1
&24  1  2  3  4  7.0000000  3  1
BASE2                                                       MARKER NAME
{d4}

1
",
            d2 = format_args!("{:17}6", ""),
            d4 = format_args!("{:17}8{:10}0{:3}G01", "", "", "")
        );
        let e = scan_text(&text).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(e.len(), 4);
        let secs: Vec<f64> = e.iter().filter_map(|e| e.time.map(|t| t.second)).collect();
        assert_eq!(secs, [5.0, 6.0, 7.0, 8.0]);
        assert_eq!(e[2].kind, EpochKind::NewSite);
        assert_eq!(e[2].event_lines.len(), 1);
        assert!(e[2].event_lines[0].contains("BASE2"));
        assert_eq!(e[3].count, 1);
    }

    #[test]
    fn rinex_2_antenna_moved_and_header_events_are_kept() {
        let text = format!(
            "{HEADER2} 24  1  2  3  4  5.0000000  0  1G01
  1.0             2.0
                            2  1
  0.5           0.0           0.0                           ANTENNA: DELTA H/E/N
 24  1  2  3  4  6.0000000  0  1G01
  1.0             2.0
"
        );
        let e = scan_text(&text).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(e.len(), 3);
        assert_eq!(e[1].kind, EpochKind::AntennaMoving);
        assert_eq!(e[1].time, None);
        assert_eq!(e[1].line, 8);
    }

    #[test]
    fn a_malformed_epoch_line_is_an_error_naming_its_line() {
        let text = format!("{HEADER2} 24  1 xx  3  4  5.0000000  0  1G01\n  1.0\n");
        let e = scan_text(&text)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.starts_with("t.obs: line 6: epoch time"), "{e}");
        let truncated = format!("{HEADER2} 24  1  2  3  4  5.0000000  0  3G01G02G03\n  1.0\n");
        let e = scan_text(&truncated)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("line 8") && e.contains("ends"), "{e}");
        let bad_flag = format!("{HEADER2} 24  1  2  3  4  5.0000000  9  1G01\n  1.0\n");
        let e = scan_text(&bad_flag)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("line 6") && e.contains("flag 9"), "{e}");
        let not_obs =
            "     3.04           NAVIGATION DATA     G                   RINEX VERSION / TYPE\n";
        let e = scan_text(not_obs)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("line 1") && e.contains("not an observation file"),
            "{e}"
        );
    }

    #[test]
    fn a_rinex_4_file_reads_like_rinex_3() {
        let text =
            "     4.01           OBSERVATION DATA    M                   RINEX VERSION / TYPE
BASE4                                                       MARKER NAME
  4000000.0000  1000000.0000  4800000.0000                  APPROX POSITION XYZ
G    2 C1C L1C                                              SYS / # / OBS TYPES
                                                            END OF HEADER
> 2024 05 06 07 08  9.0000000  0  2
G01  20000000.000 100000000.000
G02  21000000.000 110000000.000
> 2024 05 06 07 08 10.0000000  0  1
G01  20000000.000 100000000.000
";
        let reader: Box<dyn BufRead + Send> =
            Box::new(std::io::Cursor::new(text.as_bytes().to_vec()));
        let mut s = RinexScanner::from_reader("b.rnx", reader).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s.header().version, 4.01);
        assert_eq!(s.header().marker_name, "BASE4");
        let mut counts = Vec::new();
        while let Some(e) = s.next_epoch().unwrap_or_else(|e| panic!("{e}")) {
            counts.push(e.count);
        }
        assert_eq!(counts, [2, 1]);
    }

    #[test]
    fn random_garbage_never_panics() {
        let mut state = 12345u64;
        for _ in 0..200 {
            let mut text = String::from(HEADER2);
            for _ in 0..40 {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let c = b" 0123456789.G>&\nxyz-"[(state >> 33) as usize % 20];
                text.push(c as char);
            }
            let _ = scan_text(&text);
        }
    }
}
