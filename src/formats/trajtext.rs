//! Trajectories as text: the CSV and whitespace-separated exports of POSPac ("Export
//! Trajectory", ASCII), Inertial Explorer, StripAlign, LiDAR360 and PDAL's text writer.
//!
//! A file is a preamble followed by records, one a line:
//!
//! - **Preamble.** Everything before the first *data line* (a line whose first field is a
//!   number): blank lines, comment lines (starting with `#`, `%` or `//`), the banner of a
//!   POSPac export (its `POS Export Utility` block of parameter lines; at most 1000 lines in
//!   all), a header line naming the columns and the units lines under it. The header is the
//!   last non-comment line before the data (blank and units lines aside) when it names at least
//!   two known columns; failing that, the last comment line that names a time and a position
//!   (as `# Week ToW (s) Lat (deg) ...`). A units line starts with `(` or `[`: either one bracketed
//!   group per column (`(sec) (deg) (deg) (m)`, Inertial Explorer) or one phrase (`(time in Sec,
//!   ..., lat, long in Degrees, orientation angles and SD in Degrees, ...)`, POSPac).
//! - **Columns.** A header is split at commas (or semicolons) when it has them, else at
//!   whitespace; names may be quoted (PDAL) and carry a unit in brackets or parentheses
//!   (`Lat(deg)`, `Latitude[rad]`, `H-Ell (m)`) or as a suffix (`lat_deg`, `time_s`). Names are
//!   compared in lower case without spaces, `-`, `_` or `.`:
//!
//!   | meaning | names |
//!   |---|---|
//!   | time | `TIME`, `GPSTime`, `Time(s)`, `t`, `SOW`, `ToW`, `CorrTime` |
//!   | GPS week | `Week`, `GPSWeek` |
//!   | latitude, longitude | `LAT`, `Latitude`; `LON`, `LONG`, `Longitude` |
//!   | ellipsoidal height | `H-ELL`, `Height`, `ELLIPSOID HEIGHT`, `EllHgt`, `Altitude`, `h`, `Z` |
//!   | easting, northing | `EASTING`, `GridX`; `NORTHING`, `GridY` |
//!   | `X`, `Y` | easting, northing when a CRS is given; else longitude, latitude (PDAL's SBET dimensions) |
//!   | roll, pitch | `ROLL`, `PITCH` |
//!   | heading | `HEADING`, `YAW`, `Azimuth`, `PlatformHeading` |
//!   | wander angle | `Wander`, `WanderAngle` (then heading is the platform heading) |
//!
//!   Other names are ignored columns (velocities, sigmas, `DISTANCE`). An orthometric height
//!   (`ORTHOMETRIC HEIGHT`) or a UTC time is never taken for the ellipsoidal height or the GPS
//!   time. When a name occurs twice (POSPac's two `ELLIPSOID HEIGHT`) the first is read.
//!   Geodetic latitude and longitude are read when present, else easting and northing.
//! - **Column map.** Instead of a header, [`TrajTextOptions::columns`] names each column:
//!   `time,lat,lon,h,roll,pitch,heading`, with `easting,northing` for a projected position,
//!   `wander`, `week`, and `_` or `skip` for a column to ignore; columns after the last named one
//!   are ignored. A header line in the file is then skipped.
//! - **Records.** Fields are separated by commas, semicolons or whitespace, as the first data line
//!   shows (a POSPac export names its columns with commas and separates its data with spaces).
//!   With a header every line has as many fields as the header names.
//!
//! Units and frames:
//!
//! - Angles (latitude, longitude, roll, pitch, heading, wander) are degrees unless the header's
//!   units or [`TrajTextOptions::angle_unit`] say radians; a header unit that contradicts the
//!   option is an error. Degrees become radians here, once. Heights are WGS84 ellipsoidal, in
//!   metres; roll, pitch and heading are those of FORMATS.md section 1 (`R_n_b = Rz(heading)
//!   Ry(pitch) Rx(roll)`); with a wander column, true heading = heading - wander, as for an SBET.
//! - Easting and northing (m) are in the projected CRS of [`TrajTextOptions::crs`], turned into
//!   latitude and longitude with [`Crs::unproject`] on the CRS's ellipsoid, which is taken as
//!   coincident with WGS84 (docs/conventions.md: CGCS2000 and ETRS89 agree with it to
//!   centimetres; GRS80 and WGS84 differ by 0.1 mm in their semi-minor axis).
//! - Times ([`TimeBase`]) are GPS seconds of week (the default), adjusted standard GPS time (GPS
//!   time - 1e9 s, as LAS writes it) or GPS seconds since 1980-01-06. The last two are turned into
//!   seconds of the GPS week of the first record, continuing past 604800 s when the flight runs
//!   over the week's end; [`TextLayout::gps_week`] reports that week. A `week` column does the
//!   same for seconds of week. Times must strictly increase.
//!
//! Every error names the file, the 1-based line and, where there is one, the column as
//! `column 6 (LATITUDE)`: a non-number, a missing or extra field, a latitude outside +-90 deg,
//! times not increasing, a header that names no time, position or attitude, a unit that is not
//! understood. Memory is bounded: one line (at most 64 KiB) at a time.

use std::f64::consts::{FRAC_PI_2, PI};
use std::fmt;
use std::io::{self, BufRead, BufReader, Read};
use std::path::Path;
use std::str::FromStr;

use serde::Serialize;

use super::{FormatError, Place, display_name, invalid, io_error};
use crate::geodesy::crs::{Crs, CrsError, CrsSpec, EpsgCode};
use crate::trajectory::TrajectorySample;

/// Seconds in a GPS week.
pub const SECONDS_PER_WEEK_S: f64 = 604_800.0;

/// Adjusted standard GPS time is GPS time minus this (s).
pub const ADJUSTED_GPS_OFFSET_S: f64 = 1e9;

/// Longest line accepted, in bytes.
pub const MAX_LINE_BYTES: u64 = 1 << 16;

/// Most lines read before the first data line (POSPac's banner takes about 30).
pub const MAX_PREAMBLE_LINES: u64 = 1000;

const FILE_BUFFER_BYTES: usize = 1 << 16;

/// What a column holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ColumnMeaning {
    Time,
    /// GPS week of the record, for seconds-of-week times.
    Week,
    Latitude,
    Longitude,
    /// Ellipsoidal height.
    Height,
    Easting,
    Northing,
    Roll,
    Pitch,
    /// True heading, or the platform heading when there is a wander column.
    Heading,
    Wander,
    Ignored,
}

impl ColumnMeaning {
    /// The name in a column map.
    pub fn as_str(self) -> &'static str {
        match self {
            ColumnMeaning::Time => "time",
            ColumnMeaning::Week => "week",
            ColumnMeaning::Latitude => "lat",
            ColumnMeaning::Longitude => "lon",
            ColumnMeaning::Height => "h",
            ColumnMeaning::Easting => "easting",
            ColumnMeaning::Northing => "northing",
            ColumnMeaning::Roll => "roll",
            ColumnMeaning::Pitch => "pitch",
            ColumnMeaning::Heading => "heading",
            ColumnMeaning::Wander => "wander",
            ColumnMeaning::Ignored => "_",
        }
    }

    /// The meaning of a column map name (lower case), with its synonyms.
    fn from_map_name(name: &str) -> Option<ColumnMeaning> {
        Some(match name {
            "time" | "t" | "gpstime" | "gps_time" | "sow" => ColumnMeaning::Time,
            "week" | "gps_week" => ColumnMeaning::Week,
            "lat" | "latitude" => ColumnMeaning::Latitude,
            "lon" | "long" | "longitude" => ColumnMeaning::Longitude,
            "h" | "height" | "alt" | "altitude" | "h_ell" | "ellipsoid_height" => {
                ColumnMeaning::Height
            }
            "easting" | "e" => ColumnMeaning::Easting,
            "northing" | "n" => ColumnMeaning::Northing,
            "roll" => ColumnMeaning::Roll,
            "pitch" => ColumnMeaning::Pitch,
            "heading" | "yaw" | "azimuth" => ColumnMeaning::Heading,
            "wander" => ColumnMeaning::Wander,
            "_" | "skip" | "-" => ColumnMeaning::Ignored,
            _ => return None,
        })
    }

    fn is_angle(self) -> bool {
        matches!(
            self,
            ColumnMeaning::Latitude
                | ColumnMeaning::Longitude
                | ColumnMeaning::Roll
                | ColumnMeaning::Pitch
                | ColumnMeaning::Heading
                | ColumnMeaning::Wander
        )
    }

    /// Where a parsed line keeps this column's value.
    fn slot(self) -> Option<usize> {
        Some(match self {
            ColumnMeaning::Time => SLOT_TIME,
            ColumnMeaning::Week => SLOT_WEEK,
            ColumnMeaning::Latitude | ColumnMeaning::Easting => SLOT_POSITION_A,
            ColumnMeaning::Longitude | ColumnMeaning::Northing => SLOT_POSITION_B,
            ColumnMeaning::Height => SLOT_HEIGHT,
            ColumnMeaning::Roll => SLOT_ROLL,
            ColumnMeaning::Pitch => SLOT_PITCH,
            ColumnMeaning::Heading => SLOT_HEADING,
            ColumnMeaning::Wander => SLOT_WANDER,
            ColumnMeaning::Ignored => return None,
        })
    }
}

const SLOT_TIME: usize = 0;
const SLOT_WEEK: usize = 1;
const SLOT_POSITION_A: usize = 2;
const SLOT_POSITION_B: usize = 3;
const SLOT_HEIGHT: usize = 4;
const SLOT_ROLL: usize = 5;
const SLOT_PITCH: usize = 6;
const SLOT_HEADING: usize = 7;
const SLOT_WANDER: usize = 8;
const SLOTS: usize = 9;

/// The unit of the angles of a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AngleUnit {
    Degrees,
    Radians,
}

impl AngleUnit {
    fn as_str(self) -> &'static str {
        match self {
            AngleUnit::Degrees => "deg",
            AngleUnit::Radians => "rad",
        }
    }
}

/// What the time column counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeBase {
    /// GPS seconds of week (`sow`).
    #[default]
    GpsSecondsOfWeek,
    /// Adjusted standard GPS time, GPS seconds since 1980-01-06 minus 1e9 (`adjusted`).
    AdjustedGpsTime,
    /// Standard GPS time, seconds since 1980-01-06 00:00:00 GPS (`gps`).
    GpsTime,
}

impl TimeBase {
    /// The name in options: `sow`, `adjusted`, `gps`.
    pub fn as_str(self) -> &'static str {
        match self {
            TimeBase::GpsSecondsOfWeek => "sow",
            TimeBase::AdjustedGpsTime => "adjusted",
            TimeBase::GpsTime => "gps",
        }
    }
}

/// A column's unit as read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Unit {
    Seconds,
    Metres,
    Degrees,
    Radians,
}

/// How the fields of a data line are separated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Delimiter {
    Comma,
    Semicolon,
    /// Runs of spaces and tabs.
    Whitespace,
}

/// Where the columns' meanings came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ColumnsSource {
    Header,
    ColumnMap,
}

/// How the position is given.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionSource {
    /// Latitude and longitude (WGS84).
    Geodetic,
    /// Easting and northing in [`TextLayout::crs`].
    Projected,
}

/// How the true heading is formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadingSource {
    /// The heading column is the true heading.
    Heading,
    /// True heading = heading (the platform heading) - wander.
    HeadingMinusWander,
}

/// How to read a trajectory text file. The default reads the columns from the header, angles in
/// degrees unless the header says otherwise, times in GPS seconds of week.
///
/// Parsed from a comma-separated list of column names and `key=value` options, in any order:
///
/// ```
/// # use lidarmill::formats::trajtext::{TrajTextOptions, ColumnMeaning, AngleUnit, TimeBase};
/// let o: TrajTextOptions = "time,lat,lon,h,roll,pitch,heading,angles=rad,time_base=adjusted"
///     .parse()
///     .unwrap();
/// assert_eq!(o.columns.as_ref().map(|c| c.len()), Some(7));
/// assert_eq!(o.columns.as_ref().map(|c| c[1]), Some(ColumnMeaning::Latitude));
/// assert_eq!(o.angle_unit, Some(AngleUnit::Radians));
/// assert_eq!(o.time_base, TimeBase::AdjustedGpsTime);
/// let header_driven: TrajTextOptions = "crs=EPSG:32650".parse().unwrap();
/// assert!(header_driven.columns.is_none());
/// ```
///
/// Options: `angles=deg|rad`, `time_base=sow|adjusted|gps`, `crs=EPSG:<code>` (a projected CRS,
/// needed for easting and northing). Column names are those of [`ColumnMeaning::as_str`] with
/// their synonyms (`latitude`, `longitude`, `height`, `yaw`, `skip`...).
#[derive(Clone, Debug, PartialEq, Default)]
pub struct TrajTextOptions {
    /// The meaning of each column, first to last; `None` to read them from the header.
    pub columns: Option<Vec<ColumnMeaning>>,
    /// The unit of every angle; `None` to take the header's units, degrees when it gives none.
    pub angle_unit: Option<AngleUnit>,
    pub time_base: TimeBase,
    /// The projected CRS of easting and northing.
    pub crs: Option<EpsgCode>,
}

/// A trajectory text option string that does not parse.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("trajectory text options {text:?}: {place}: {message}")]
pub struct TrajTextOptionsError {
    /// The whole option string.
    pub text: String,
    /// `item 3 ("latt")`, or `the column map` for a fault of the whole map.
    pub place: String,
    pub message: String,
}

impl FromStr for TrajTextOptions {
    type Err = TrajTextOptionsError;

    /// Parses `name,name,...,key=value,...` (see the type's docs); errors name the item.
    fn from_str(s: &str) -> Result<Self, TrajTextOptionsError> {
        let fail = |place: String, message: String| TrajTextOptionsError {
            text: s.to_string(),
            place,
            message,
        };
        let mut options = TrajTextOptions::default();
        let mut columns = Vec::new();
        if s.trim().is_empty() {
            return Ok(options);
        }
        for (i, item) in s.split(',').enumerate() {
            let text = item.trim();
            let place = || format!("item {} ({text:?})", i + 1);
            if let Some((key, value)) = text.split_once('=') {
                let value = value.trim();
                match key.trim().to_ascii_lowercase().as_str() {
                    "angles" => {
                        options.angle_unit = Some(match value.to_ascii_lowercase().as_str() {
                            "deg" | "degree" | "degrees" => AngleUnit::Degrees,
                            "rad" | "radian" | "radians" => AngleUnit::Radians,
                            _ => return Err(fail(place(), "angles are deg or rad".into())),
                        })
                    }
                    "time_base" => {
                        options.time_base = match value.to_ascii_lowercase().as_str() {
                            "sow" => TimeBase::GpsSecondsOfWeek,
                            "adjusted" => TimeBase::AdjustedGpsTime,
                            "gps" => TimeBase::GpsTime,
                            _ => {
                                return Err(fail(
                                    place(),
                                    "the time base is sow, adjusted or gps".into(),
                                ));
                            }
                        }
                    }
                    "crs" => match value.parse::<CrsSpec>() {
                        Ok(CrsSpec::Epsg(code)) => options.crs = Some(code),
                        Ok(CrsSpec::Auto) => {
                            return Err(fail(
                                place(),
                                "the CRS of easting and northing must be named (EPSG:<code>)"
                                    .into(),
                            ));
                        }
                        Err(e) => return Err(fail(place(), e.to_string())),
                    },
                    _ => {
                        return Err(fail(
                            place(),
                            "unknown option (angles, time_base, crs)".into(),
                        ));
                    }
                }
                continue;
            }
            match ColumnMeaning::from_map_name(&text.to_ascii_lowercase()) {
                Some(meaning) => columns.push((i + 1, meaning)),
                None => {
                    return Err(fail(
                        place(),
                        format!(
                            "not a column name (time, week, lat, lon, h, easting, northing, roll, \
                             pitch, heading, wander, _){}",
                            if text.eq_ignore_ascii_case("x") || text.eq_ignore_ascii_case("y") {
                                ": write easting/northing or lon/lat"
                            } else {
                                ""
                            }
                        ),
                    ));
                }
            }
        }
        if !columns.is_empty() {
            let meanings: Vec<ColumnMeaning> = columns.iter().map(|&(_, m)| m).collect();
            check_column_map(&meanings, &options).map_err(|(index, message)| {
                let place = match index {
                    Some(k) => {
                        let item = columns[k].0;
                        let text = s.split(',').nth(item - 1).unwrap_or("").trim();
                        format!("item {item} ({text:?})")
                    }
                    None => "the column map".to_string(),
                };
                fail(place, message)
            })?;
            options.columns = Some(meanings);
        }
        Ok(options)
    }
}

impl fmt::Display for TrajTextOptions {
    /// The form [`FromStr`] reads back: the column map, then the options that are not defaults.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut items: Vec<String> = Vec::new();
        if let Some(columns) = &self.columns {
            items.extend(columns.iter().map(|c| c.as_str().to_string()));
        }
        if let Some(unit) = self.angle_unit {
            items.push(format!("angles={}", unit.as_str()));
        }
        if self.time_base != TimeBase::default() {
            items.push(format!("time_base={}", self.time_base.as_str()));
        }
        if let Some(code) = self.crs {
            items.push(format!("crs={code}"));
        }
        f.write_str(&items.join(","))
    }
}

/// Checks a column map: each meaning once (but `_`), a time, a position pair, a height and the
/// attitude. On error, the index of the column concerned (if one) and the message.
fn check_column_map(
    columns: &[ColumnMeaning],
    options: &TrajTextOptions,
) -> Result<(), (Option<usize>, String)> {
    for (i, c) in columns.iter().enumerate() {
        if *c != ColumnMeaning::Ignored
            && let Some(first) = columns[..i].iter().position(|d| d == c)
        {
            return Err((
                Some(i),
                format!("{} is already column {}", c.as_str(), first + 1),
            ));
        }
    }
    let has = |m: ColumnMeaning| columns.contains(&m);
    let geodetic = has(ColumnMeaning::Latitude) || has(ColumnMeaning::Longitude);
    let projected = has(ColumnMeaning::Easting) || has(ColumnMeaning::Northing);
    let missing = |m: &[ColumnMeaning]| {
        m.iter()
            .filter(|m| !has(**m))
            .map(|m| m.as_str())
            .collect::<Vec<_>>()
    };
    if geodetic && projected {
        return Err((
            None,
            "both lat/lon and easting/northing: map one pair, skip the other (_)".into(),
        ));
    }
    let position = if projected {
        [ColumnMeaning::Easting, ColumnMeaning::Northing]
    } else {
        [ColumnMeaning::Latitude, ColumnMeaning::Longitude]
    };
    let mut needed = vec![ColumnMeaning::Time];
    needed.extend(position);
    needed.extend([
        ColumnMeaning::Height,
        ColumnMeaning::Roll,
        ColumnMeaning::Pitch,
        ColumnMeaning::Heading,
    ]);
    let absent = missing(&needed);
    if !absent.is_empty() {
        return Err((None, format!("no {} column", absent.join(", "))));
    }
    if projected && options.crs.is_none() {
        return Err((
            None,
            "easting and northing need the CRS they are in (crs=EPSG:<code>)".into(),
        ));
    }
    if has(ColumnMeaning::Week) && options.time_base != TimeBase::GpsSecondsOfWeek {
        return Err((
            columns.iter().position(|c| *c == ColumnMeaning::Week),
            format!(
                "a week column goes with seconds of week, not with time_base={}",
                options.time_base.as_str()
            ),
        ));
    }
    Ok(())
}

/// One column of a file as understood.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TextColumn {
    /// 1-based position in the line.
    pub index: usize,
    /// The header's name as written, or the column map's name.
    pub name: String,
    pub meaning: ColumnMeaning,
    /// The unit values are read in; `None` for ignored and week columns.
    pub unit: Option<Unit>,
}

/// What [`TrajTextReader`] understood of a file.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TextLayout {
    /// Every column named by the header or the map, in order.
    pub columns: Vec<TextColumn>,
    pub columns_from: ColumnsSource,
    /// The 1-based line of the header that was used.
    pub header_line: Option<u64>,
    pub delimiter: Delimiter,
    pub time_base: TimeBase,
    /// The GPS week that the samples' seconds of week count from: the first record's, when the
    /// file's times or a week column tell it.
    pub gps_week: Option<u32>,
    pub position: PositionSource,
    /// `EPSG:<code>` of easting and northing.
    pub crs: Option<String>,
    pub heading: HeadingSource,
    /// The 1-based line of the first record.
    pub first_data_line: u64,
    /// Lines read so far that are neither records nor the header: banner, comment, units and
    /// blank lines.
    pub lines_skipped: u64,
}

/// The lines of a text file, one at a time into a reused buffer.
struct Lines<'a> {
    reader: Box<dyn BufRead + Send + 'a>,
    /// Number of the line in `text` (1-based), 0 before the first.
    line: u64,
    text: String,
}

impl Lines<'_> {
    /// Reads the next line into `self.text`; false at the end.
    fn next(&mut self, file: &str) -> Result<bool, FormatError> {
        self.text.clear();
        let n = self
            .reader
            .by_ref()
            .take(MAX_LINE_BYTES + 1)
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
        if n as u64 > MAX_LINE_BYTES && !self.text.ends_with('\n') {
            return Err(invalid(
                file,
                Place::line(self.line),
                format!("longer than {MAX_LINE_BYTES} bytes"),
            ));
        }
        if self.line == 1 && self.text.starts_with('\u{feff}') {
            self.text.drain(..'\u{feff}'.len_utf8());
        }
        Ok(true)
    }
}

fn is_comment(text: &str) -> bool {
    text.starts_with('#') || text.starts_with('%') || text.starts_with("//")
}

/// The text of a comment line after its marker.
fn comment_body(text: &str) -> &str {
    text.trim_start_matches(['#', '%', '/']).trim()
}

/// Whether a (trimmed, non-comment) line is a record: its first field is a number.
fn is_data_line(text: &str) -> bool {
    let first = text
        .split(|c: char| c == ',' || c == ';' || c.is_whitespace())
        .next()
        .unwrap_or("");
    first
        .chars()
        .next()
        .is_some_and(|c| c.is_ascii_digit() || matches!(c, '-' | '+' | '.'))
        && first.parse::<f64>().is_ok()
}

fn is_units_line(text: &str) -> bool {
    text.starts_with('(') || text.starts_with('[')
}

fn detect_delimiter(text: &str) -> Delimiter {
    if text.contains(',') {
        Delimiter::Comma
    } else if text.contains(';') {
        Delimiter::Semicolon
    } else {
        Delimiter::Whitespace
    }
}

/// The fields of a line (trimmed; a trailing delimiter adds no field).
fn fields(text: &str, delimiter: Delimiter) -> impl Iterator<Item = &str> {
    let text = match delimiter {
        Delimiter::Comma => text.strip_suffix(',').unwrap_or(text),
        Delimiter::Semicolon => text.strip_suffix(';').unwrap_or(text),
        Delimiter::Whitespace => text,
    };
    text.split(move |c: char| match delimiter {
        Delimiter::Comma => c == ',',
        Delimiter::Semicolon => c == ';',
        Delimiter::Whitespace => c.is_whitespace(),
    })
    .map(str::trim)
    .filter(move |f| delimiter != Delimiter::Whitespace || !f.is_empty())
}

/// A piece of a header or units line: a word, or a bracketed group (its inside).
enum Token {
    Word(String),
    Group(String),
}

/// Splits text into words and bracketed groups (`(...)`, `[...]`, nested brackets kept).
fn tokens(text: &str) -> Vec<Token> {
    let mut out = Vec::new();
    let mut word = String::new();
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '(' || c == '[' {
            if !word.is_empty() {
                out.push(Token::Word(std::mem::take(&mut word)));
            }
            let mut depth = 1;
            let mut group = String::new();
            for d in chars.by_ref() {
                match d {
                    '(' | '[' => depth += 1,
                    ')' | ']' => depth -= 1,
                    _ => {}
                }
                if depth == 0 {
                    break;
                }
                group.push(d);
            }
            out.push(Token::Group(group.trim().to_string()));
        } else if c.is_whitespace() {
            if !word.is_empty() {
                out.push(Token::Word(std::mem::take(&mut word)));
            }
        } else {
            word.push(c);
        }
    }
    if !word.is_empty() {
        out.push(Token::Word(word));
    }
    out
}

/// A header column: its name as written and the unit its header gives.
struct HeaderColumn {
    name: String,
    unit: Option<String>,
}

/// Splits a header line into columns (see the module docs).
fn header_columns(text: &str) -> Vec<HeaderColumn> {
    let unquote = |s: &str| s.trim().trim_matches(['"', '\'']).trim().to_string();
    let separator = if text.contains(',') {
        Some(',')
    } else if text.contains(';') {
        Some(';')
    } else if text.contains('\t') {
        Some('\t')
    } else {
        None
    };
    let mut columns = Vec::new();
    match separator {
        Some(sep) => {
            let text = text.strip_suffix(sep).unwrap_or(text);
            for field in text.split(sep) {
                let mut words = Vec::new();
                let mut unit = None;
                for t in tokens(&unquote(field)) {
                    match t {
                        Token::Word(w) => words.push(w),
                        Token::Group(g) => unit = Some(g),
                    }
                }
                columns.push(HeaderColumn {
                    name: unquote(&words.join(" ")),
                    unit,
                });
            }
        }
        None => {
            for t in tokens(text) {
                match t {
                    Token::Word(w) => columns.push(HeaderColumn {
                        name: unquote(&w),
                        unit: None,
                    }),
                    Token::Group(g) => {
                        if let Some(last) = columns.last_mut()
                            && last.unit.is_none()
                        {
                            last.unit = Some(g);
                        }
                    }
                }
            }
        }
    }
    columns
}

/// A header name in lower case without spaces and punctuation.
fn normalised(name: &str) -> String {
    name.chars()
        .filter(|c| c.is_alphanumeric())
        .flat_map(char::to_lowercase)
        .collect()
}

/// What a header name says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum HeaderName {
    Known(ColumnMeaning),
    /// `X` or `Y`: easting or northing with a CRS, else longitude or latitude.
    X,
    Y,
    /// An orthometric height: never taken for the ellipsoidal one.
    Orthometric,
    /// A UTC time: never taken for GPS time.
    Utc,
    Unknown,
}

/// The meaning of a normalised header name.
fn header_name(norm: &str) -> HeaderName {
    use ColumnMeaning as M;
    HeaderName::Known(match norm {
        "time" | "gpstime" | "gpst" | "t" | "sow" | "tow" | "gpssow" | "gpstow" | "corrtime"
        | "secondsofweek" | "timeofweek" | "gpsseconds" => M::Time,
        "week" | "gpsweek" | "wk" => M::Week,
        "lat" | "latitude" => M::Latitude,
        "lon" | "long" | "longitude" | "lng" => M::Longitude,
        "h" | "height" | "hell" | "ellipsoidheight" | "ellipsoidalheight" | "ellhgt" | "ellht"
        | "ellh" | "ellheight" | "heightell" | "hellipsoid" | "ellipsoidhgt" | "altitude"
        | "alt" | "z" | "hght" => M::Height,
        "easting" | "east" | "gridx" => M::Easting,
        "northing" | "north" | "gridy" => M::Northing,
        "roll" => M::Roll,
        "pitch" => M::Pitch,
        "heading" | "yaw" | "azimuth" | "head" | "hdg" | "trueheading" | "platformheading" => {
            M::Heading
        }
        "wander" | "wanderangle" | "wanderazimuth" => M::Wander,
        "x" => return HeaderName::X,
        "y" => return HeaderName::Y,
        "orthometricheight" | "orthoheight" | "orthheight" | "orthohgt" | "hmsl" | "msl"
        | "heightmsl" | "horth" => return HeaderName::Orthometric,
        "utc" | "utctime" | "timeutc" => return HeaderName::Utc,
        _ => return HeaderName::Unknown,
    })
}

/// A header name and its unit: the bracketed unit, else a unit suffix (`lat_deg`, `time_s`).
fn header_name_and_unit(column: &HeaderColumn) -> (HeaderName, Option<String>) {
    let norm = normalised(&column.name);
    let name = header_name(&norm);
    if name != HeaderName::Unknown || column.unit.is_some() {
        return (name, column.unit.clone());
    }
    let lower = column.name.to_ascii_lowercase();
    if let Some((base, suffix)) = lower.rsplit_once('_')
        && matches!(suffix, "deg" | "rad" | "m" | "s")
    {
        let name = header_name(&normalised(base));
        if name != HeaderName::Unknown {
            return (name, Some(suffix.to_string()));
        }
    }
    (name, None)
}

/// A unit as written, classified.
#[derive(Clone, Debug, PartialEq, Eq)]
enum UnitText {
    Seconds,
    Metres,
    Degrees,
    Radians,
    /// Degrees, minutes and seconds in separate fields.
    Dms,
    Other(String),
}

fn classify_unit(text: &str) -> UnitText {
    let t = text.trim().trim_end_matches('.').to_lowercase();
    match t.as_str() {
        "s" | "sec" | "secs" | "second" | "seconds" => UnitText::Seconds,
        "m" | "meter" | "meters" | "metre" | "metres" => UnitText::Metres,
        "deg" | "degs" | "degree" | "degrees" | "d" | "°" | "dd" | "decimal degrees"
        | "dec deg" => UnitText::Degrees,
        "rad" | "rads" | "radian" | "radians" => UnitText::Radians,
        _ if t.replace(' ', "").contains("dms") => UnitText::Dms,
        _ => UnitText::Other(text.trim().to_string()),
    }
}

/// What a phrase of a one-group units line is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Subject {
    Time,
    Latitude,
    Longitude,
    Attitude,
    Position,
}

/// The units of a phrase such as POSPac's `time in Sec, distance in Meters, position in Meters,
/// lat, long in Degrees, orientation angles and SD in Degrees, velocity in Meter/Sec`: each
/// `<subjects> in <unit>` gives the unit to its subject and to the subjects without a unit just
/// before it.
fn phrase_units(text: &str) -> Vec<(Subject, UnitText)> {
    let mut out = Vec::new();
    let mut pending: Vec<String> = Vec::new();
    for phrase in text.split(',') {
        let phrase = phrase.trim().to_lowercase();
        let Some((subject, unit)) = phrase.split_once(" in ") else {
            pending.push(phrase);
            continue;
        };
        pending.push(subject.to_string());
        let unit = classify_unit(unit);
        for s in pending.drain(..) {
            let words: Vec<&str> = s.split_whitespace().collect();
            let has = |w: &str| words.iter().any(|x| x.starts_with(w));
            let subject = if has("time") {
                Subject::Time
            } else if has("lat") {
                Subject::Latitude
            } else if has("lon") {
                Subject::Longitude
            } else if has("orientation") || has("angle") || has("attitude") {
                Subject::Attitude
            } else if has("position") {
                Subject::Position
            } else {
                continue;
            };
            out.push((subject, unit.clone()));
        }
    }
    out
}

/// A column to resolve: its name, meaning and the unit the file gives.
struct ColumnSpec {
    name: String,
    meaning: ColumnMeaning,
    unit: Option<UnitText>,
}

/// How a data line becomes a sample.
#[derive(Clone, Debug)]
struct Plan {
    /// For each column (0-based), the slot it fills.
    slot_of_column: Vec<Option<usize>>,
    /// For each slot, its column (0-based) and the factor to radians, metres or seconds.
    column_of_slot: [Option<(usize, f64)>; SLOTS],
    /// For each slot, whether its angles are degrees (for the messages' ranges).
    degrees: [bool; SLOTS],
    /// The exact number of fields of a line: a header's column count (a column map's lines may
    /// have more fields than it names).
    exact_fields: Option<usize>,
    /// The number of fields a line needs at least.
    min_fields: usize,
    /// `6 (LATITUDE)` for each column.
    labels: Vec<String>,
    projected: bool,
}

impl Plan {
    fn label(&self, column: usize) -> String {
        self.labels
            .get(column)
            .cloned()
            .unwrap_or_else(|| (column + 1).to_string())
    }
}

/// Resolves the columns: each used column's unit and factor, the position kind, the heading.
/// `header_line` places errors (`None` for a column map, placed at `column map`).
fn plan_columns(
    file: &str,
    specs: &[ColumnSpec],
    options: &TrajTextOptions,
    header_line: Option<u64>,
    exact_fields: Option<usize>,
) -> Result<(Plan, Vec<TextColumn>), FormatError> {
    let labels: Vec<String> = specs
        .iter()
        .enumerate()
        .map(|(i, s)| format!("{} ({})", i + 1, s.name))
        .collect();
    let place = |column: Option<usize>| match (header_line, column) {
        (Some(line), Some(c)) => Place::line_column(line, &labels[c]),
        (Some(line), None) => Place::line(line),
        (None, Some(c)) => Place::field(&format!("column map, column {}", labels[c])),
        (None, None) => Place::field("column map"),
    };
    let mut column_of_slot: [Option<(usize, f64)>; SLOTS] = [None; SLOTS];
    let mut degrees = [false; SLOTS];
    let mut slot_of_column = vec![None; specs.len()];
    let mut columns = Vec::with_capacity(specs.len());
    let has = |m: ColumnMeaning| specs.iter().any(|s| s.meaning == m);
    let projected = !(has(ColumnMeaning::Latitude) && has(ColumnMeaning::Longitude))
        && has(ColumnMeaning::Easting)
        && has(ColumnMeaning::Northing);
    for (i, spec) in specs.iter().enumerate() {
        let mut meaning = spec.meaning;
        // the position pair not read, and later duplicates, are ignored
        let unused_pair = if projected {
            matches!(meaning, ColumnMeaning::Latitude | ColumnMeaning::Longitude)
        } else {
            matches!(meaning, ColumnMeaning::Easting | ColumnMeaning::Northing)
        };
        let slot = meaning.slot().filter(|s| column_of_slot[*s].is_none());
        let Some(slot) = slot.filter(|_| !unused_pair) else {
            meaning = ColumnMeaning::Ignored;
            columns.push(TextColumn {
                index: i + 1,
                name: spec.name.clone(),
                meaning,
                unit: None,
            });
            continue;
        };
        let (unit, factor) = if meaning.is_angle() {
            let from_file = match &spec.unit {
                None => None,
                Some(UnitText::Degrees) => Some(AngleUnit::Degrees),
                Some(UnitText::Radians) => Some(AngleUnit::Radians),
                Some(UnitText::Dms) => {
                    return Err(invalid(
                        file,
                        place(Some(i)),
                        "degrees, minutes and seconds are not read: export decimal degrees",
                    ));
                }
                Some(u) => {
                    return Err(invalid(
                        file,
                        place(Some(i)),
                        format!("unit {} is not an angle unit (deg or rad)", unit_name(u)),
                    ));
                }
            };
            let unit = match (from_file, options.angle_unit) {
                (Some(file_unit), Some(option)) if file_unit != option => {
                    return Err(invalid(
                        file,
                        place(Some(i)),
                        format!(
                            "the header gives {}, the options say angles={}",
                            file_unit.as_str(),
                            option.as_str()
                        ),
                    ));
                }
                (Some(u), _) | (None, Some(u)) => u,
                (None, None) => AngleUnit::Degrees,
            };
            degrees[slot] = unit == AngleUnit::Degrees;
            match unit {
                AngleUnit::Degrees => (Some(Unit::Degrees), PI / 180.0),
                AngleUnit::Radians => (Some(Unit::Radians), 1.0),
            }
        } else if meaning == ColumnMeaning::Time {
            match &spec.unit {
                None | Some(UnitText::Seconds) => (Some(Unit::Seconds), 1.0),
                Some(u) => {
                    return Err(invalid(
                        file,
                        place(Some(i)),
                        format!("time in {}: seconds expected", unit_name(u)),
                    ));
                }
            }
        } else if meaning == ColumnMeaning::Week {
            (None, 1.0)
        } else {
            match &spec.unit {
                None | Some(UnitText::Metres) => (Some(Unit::Metres), 1.0),
                Some(u) => {
                    return Err(invalid(
                        file,
                        place(Some(i)),
                        format!("{}: metres expected", unit_name(u)),
                    ));
                }
            }
        };
        column_of_slot[slot] = Some((i, factor));
        slot_of_column[i] = Some(slot);
        columns.push(TextColumn {
            index: i + 1,
            name: spec.name.clone(),
            meaning,
            unit,
        });
    }
    let min_fields = slot_of_column
        .iter()
        .rposition(Option::is_some)
        .map_or(0, |i| i + 1);
    Ok((
        Plan {
            slot_of_column,
            column_of_slot,
            degrees,
            exact_fields,
            min_fields,
            labels,
            projected,
        },
        columns,
    ))
}

fn unit_name(u: &UnitText) -> String {
    match u {
        UnitText::Seconds => "s".into(),
        UnitText::Metres => "m".into(),
        UnitText::Degrees => "deg".into(),
        UnitText::Radians => "rad".into(),
        UnitText::Dms => "d m s".into(),
        UnitText::Other(t) => format!("{t:?}"),
    }
}

/// The columns of a header line, with the units of the units lines under it.
fn header_specs(
    file: &str,
    line: u64,
    text: &str,
    units_lines: &[String],
    options: &TrajTextOptions,
) -> Result<Vec<ColumnSpec>, FormatError> {
    let columns = header_columns(text);
    let names: Vec<(HeaderName, Option<String>)> =
        columns.iter().map(header_name_and_unit).collect();
    let has = |m: ColumnMeaning| names.iter().any(|(n, _)| *n == HeaderName::Known(m));
    let explicit_geodetic = has(ColumnMeaning::Latitude) || has(ColumnMeaning::Longitude);
    let mut specs: Vec<ColumnSpec> = columns
        .iter()
        .zip(&names)
        .map(|(c, (n, unit))| ColumnSpec {
            name: c.name.clone(),
            meaning: match n {
                HeaderName::Known(m) => *m,
                HeaderName::X if options.crs.is_some() => ColumnMeaning::Easting,
                HeaderName::Y if options.crs.is_some() => ColumnMeaning::Northing,
                HeaderName::X if !explicit_geodetic => ColumnMeaning::Longitude,
                HeaderName::Y if !explicit_geodetic => ColumnMeaning::Latitude,
                _ => ColumnMeaning::Ignored,
            },
            unit: unit.as_deref().map(classify_unit),
        })
        .collect();
    for units in units_lines {
        let groups: Vec<String> = tokens(units)
            .into_iter()
            .filter_map(|t| match t {
                Token::Group(g) => Some(g),
                Token::Word(_) => None,
            })
            .collect();
        if groups.len() == specs.len() {
            for (spec, g) in specs.iter_mut().zip(&groups) {
                if spec.unit.is_none() && !g.is_empty() {
                    spec.unit = Some(classify_unit(g));
                }
            }
        } else if let [phrase] = groups.as_slice() {
            for (subject, unit) in phrase_units(phrase) {
                for spec in specs.iter_mut().filter(|s| s.unit.is_none()) {
                    let about = match spec.meaning {
                        ColumnMeaning::Time => Subject::Time,
                        ColumnMeaning::Latitude => Subject::Latitude,
                        ColumnMeaning::Longitude => Subject::Longitude,
                        ColumnMeaning::Roll
                        | ColumnMeaning::Pitch
                        | ColumnMeaning::Heading
                        | ColumnMeaning::Wander => Subject::Attitude,
                        ColumnMeaning::Height
                        | ColumnMeaning::Easting
                        | ColumnMeaning::Northing => Subject::Position,
                        ColumnMeaning::Week | ColumnMeaning::Ignored => continue,
                    };
                    if about == subject {
                        spec.unit = Some(unit.clone());
                    }
                }
            }
        }
    }
    // what the header lacks
    let meanings: Vec<ColumnMeaning> = specs.iter().map(|s| s.meaning).collect();
    let with = |m: ColumnMeaning| meanings.contains(&m);
    let mut lacks = Vec::new();
    if !with(ColumnMeaning::Time) {
        lacks.push(if names.iter().any(|(n, _)| *n == HeaderName::Utc) {
            "GPS time (a UTC time is not read)"
        } else {
            "time"
        });
    }
    let geodetic = with(ColumnMeaning::Latitude) && with(ColumnMeaning::Longitude);
    let projected = with(ColumnMeaning::Easting) && with(ColumnMeaning::Northing);
    if !geodetic && !projected {
        lacks.push("position (latitude and longitude, or easting and northing)");
    }
    if !with(ColumnMeaning::Height) {
        lacks.push(
            if names.iter().any(|(n, _)| *n == HeaderName::Orthometric) {
                "ellipsoidal height (an orthometric height is above the geoid)"
            } else {
                "ellipsoidal height"
            },
        );
    }
    for (m, what) in [
        (ColumnMeaning::Roll, "roll"),
        (ColumnMeaning::Pitch, "pitch"),
        (ColumnMeaning::Heading, "heading"),
    ] {
        if !with(m) {
            lacks.push(what);
        }
    }
    if !lacks.is_empty() {
        return Err(invalid(
            file,
            Place::line(line),
            format!(
                "the header names no {}: give a column map (e.g. time,lat,lon,h,roll,pitch,heading)",
                lacks.join(", no ")
            ),
        ));
    }
    if projected && !geodetic && options.crs.is_none() {
        let column = meanings
            .iter()
            .position(|m| *m == ColumnMeaning::Easting)
            .unwrap_or(0);
        return Err(invalid(
            file,
            Place::line_column(line, &format!("{} ({})", column + 1, specs[column].name)),
            "easting and northing need the CRS they are in (crs=EPSG:<code>)",
        ));
    }
    if with(ColumnMeaning::Week) && options.time_base != TimeBase::GpsSecondsOfWeek {
        return Err(invalid(
            file,
            Place::line(line),
            format!(
                "a week column goes with seconds of week, not with time_base={}",
                options.time_base.as_str()
            ),
        ));
    }
    Ok(specs)
}

/// How many known columns a header candidate names, and whether it names a time and a position.
fn header_score(text: &str) -> (usize, bool) {
    let names: Vec<HeaderName> = header_columns(text)
        .iter()
        .map(|c| header_name_and_unit(c).0)
        .collect();
    let known = names.iter().filter(|n| **n != HeaderName::Unknown).count();
    let has = |m: ColumnMeaning| names.contains(&HeaderName::Known(m));
    let position = (has(ColumnMeaning::Latitude) && has(ColumnMeaning::Longitude))
        || (has(ColumnMeaning::Easting) && has(ColumnMeaning::Northing))
        || (names.contains(&HeaderName::X) && names.contains(&HeaderName::Y));
    (known, has(ColumnMeaning::Time) && position)
}

/// Turns the file's times into seconds of week and checks that they increase.
#[derive(Clone, Debug)]
struct Clock {
    time_base: TimeBase,
    /// `sow = t - offset_s`, set by the first record for GPS and adjusted times.
    offset_s: Option<f64>,
    /// The week of the first record, from its time or a week column.
    first_week: Option<f64>,
    /// The previous record's time as written and as seconds of week.
    previous: Option<(f64, f64)>,
}

impl Clock {
    fn gps_week(&self) -> Option<u32> {
        self.first_week.map(|w| w as u32)
    }
}

/// Streams the records of a trajectory text file as [`TrajectorySample`]s.
///
/// ```no_run
/// # use lidarmill::formats::trajtext::{TrajTextOptions, TrajTextReader};
/// let options: TrajTextOptions = "time,lon,lat,h,roll,pitch,heading".parse().unwrap();
/// let mut reader = TrajTextReader::open("flight.txt".as_ref(), &options)?;
/// println!("{}", serde_json::to_string(&reader.layout()).unwrap());
/// let mut chunk = Vec::new();
/// while reader.read_chunk(&mut chunk, 100_000)? > 0 {
///     // use chunk
/// }
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub struct TrajTextReader<'a> {
    name: String,
    lines: Lines<'a>,
    layout: TextLayout,
    plan: Plan,
    crs: Option<Crs>,
    clock: Clock,
    /// The first record, read by `open`.
    pending: Option<TrajectorySample>,
    records_read: u64,
}

impl<'a> TrajTextReader<'a> {
    /// Opens a file and reads its preamble and first record. Errors: the file cannot be read,
    /// the options' CRS is not a projected CRS, the preamble names no columns (and no map is
    /// given) or lacks a time, a position or the attitude, or the first record is bad.
    pub fn open(path: &Path, options: &TrajTextOptions) -> Result<Self, FormatError> {
        let name = display_name(path);
        let file = crate::blobs::input::Input::open(path).map_err(io_error(&name))?;
        Self::from_reader(
            &name,
            Box::new(BufReader::with_capacity(FILE_BUFFER_BYTES, file)),
            options,
        )
    }

    /// Reads from any stream, owned or borrowed (`'a`); `file` is the name used in messages.
    pub fn from_reader(
        file: &str,
        reader: Box<dyn BufRead + Send + 'a>,
        options: &TrajTextOptions,
    ) -> Result<Self, FormatError> {
        let crs = match options.crs {
            Some(code) => Some(
                Crs::from_epsg(code)
                    .map_err(|e| invalid(file, Place::field("crs"), e.to_string()))?,
            ),
            None => None,
        };
        if let Some(map) = &options.columns {
            check_column_map(map, options).map_err(|(column, message)| {
                let place = match column {
                    Some(c) => Place::field(&format!(
                        "column map, column {} ({})",
                        c + 1,
                        map[c].as_str()
                    )),
                    None => Place::field("column map"),
                };
                invalid(file, place, message)
            })?;
        }
        let mut lines = Lines {
            reader,
            line: 0,
            text: String::new(),
        };
        // the preamble: remember the header candidates and the units lines under the last one
        let mut candidate: Option<(u64, String)> = None;
        let mut units_lines: Vec<String> = Vec::new();
        let mut comment_candidate: Option<(u64, String)> = None;
        loop {
            if !lines.next(file)? {
                return Err(invalid(
                    file,
                    Place::line(lines.line),
                    "no record: no line starts with a number",
                ));
            }
            let text = lines.text.trim();
            if is_data_line(text) {
                break;
            }
            if lines.line > MAX_PREAMBLE_LINES {
                return Err(invalid(
                    file,
                    Place::line(lines.line),
                    format!("no record in the first {MAX_PREAMBLE_LINES} lines"),
                ));
            }
            if text.is_empty() {
                continue;
            }
            if is_comment(text) {
                let body = comment_body(text);
                if header_score(body).1 {
                    comment_candidate = Some((lines.line, body.to_string()));
                }
            } else if is_units_line(text) && candidate.is_some() {
                // a header has one or two units lines under it: keep no more
                if units_lines.len() < 4 {
                    units_lines.push(text.to_string());
                }
            } else {
                candidate = Some((lines.line, text.to_string()));
                units_lines.clear();
            }
        }
        let first_data_line = lines.line;
        let (specs, header_line, exact_fields, columns_from) = match &options.columns {
            Some(map) => {
                // a header line in the file is skipped like a banner line
                let specs = map
                    .iter()
                    .map(|m| ColumnSpec {
                        name: m.as_str().to_string(),
                        meaning: *m,
                        unit: None,
                    })
                    .collect::<Vec<_>>();
                (specs, None, None, ColumnsSource::ColumnMap)
            }
            None => {
                let header = match candidate {
                    Some((line, text)) if header_score(&text).0 >= 2 => {
                        Some((line, text, std::mem::take(&mut units_lines)))
                    }
                    _ => comment_candidate.map(|(line, text)| (line, text, Vec::new())),
                };
                let Some((line, text, units)) = header else {
                    return Err(invalid(
                        file,
                        Place::line(first_data_line),
                        "no header line names the columns and no column map is given \
                         (e.g. time,lat,lon,h,roll,pitch,heading)",
                    ));
                };
                let specs = header_specs(file, line, &text, &units, options)?;
                let count = specs.len();
                (specs, Some(line), Some(count), ColumnsSource::Header)
            }
        };
        let (plan, columns) = plan_columns(file, &specs, options, header_line, exact_fields)?;
        let delimiter = detect_delimiter(lines.text.trim());
        let layout = TextLayout {
            columns,
            columns_from,
            header_line,
            delimiter,
            time_base: options.time_base,
            gps_week: None,
            position: if plan.projected {
                PositionSource::Projected
            } else {
                PositionSource::Geodetic
            },
            crs: if plan.projected {
                options.crs.map(|c| c.to_string())
            } else {
                None
            },
            heading: if plan.column_of_slot[SLOT_WANDER].is_some() {
                HeadingSource::HeadingMinusWander
            } else {
                HeadingSource::Heading
            },
            first_data_line,
            lines_skipped: first_data_line - 1 - u64::from(header_line.is_some()),
        };
        let mut clock = Clock {
            time_base: options.time_base,
            offset_s: None,
            first_week: None,
            previous: None,
        };
        let first = parse_record(
            file,
            &plan,
            crs.as_ref(),
            &mut clock,
            delimiter,
            first_data_line,
            lines.text.trim(),
        )?;
        let mut reader = TrajTextReader {
            name: file.to_string(),
            lines,
            layout,
            plan,
            crs,
            clock,
            pending: Some(first),
            records_read: 0,
        };
        reader.layout.gps_week = reader.clock.gps_week();
        Ok(reader)
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// What was understood of the file: columns, units, delimiter, time base, week, lines
    /// skipped so far.
    pub fn layout(&self) -> TextLayout {
        self.layout.clone()
    }

    /// The GPS week the samples' seconds of week count from, when the file tells it.
    pub fn gps_week(&self) -> Option<u32> {
        self.layout.gps_week
    }

    /// Records returned so far.
    pub fn records_read(&self) -> u64 {
        self.records_read
    }

    /// Clears `out` and fills it with up to `max` checked samples (fewer only at the end of the
    /// file); returns how many, 0 at the end. Times are GPS seconds of week, angles radians,
    /// heading true. Errors name the file, the line and the column.
    pub fn read_chunk(
        &mut self,
        out: &mut Vec<TrajectorySample>,
        max: usize,
    ) -> Result<usize, FormatError> {
        out.clear();
        if max == 0 {
            return Ok(0);
        }
        if let Some(first) = self.pending.take() {
            out.push(first);
        }
        while out.len() < max && self.lines.next(&self.name)? {
            let text = self.lines.text.trim();
            if text.is_empty() || is_comment(text) {
                self.layout.lines_skipped += 1;
                continue;
            }
            let sample = parse_record(
                &self.name,
                &self.plan,
                self.crs.as_ref(),
                &mut self.clock,
                self.layout.delimiter,
                self.lines.line,
                text,
            )?;
            out.push(sample);
        }
        self.records_read += out.len() as u64;
        Ok(out.len())
    }
}

/// Parses and checks one record.
fn parse_record(
    file: &str,
    plan: &Plan,
    crs: Option<&Crs>,
    clock: &mut Clock,
    delimiter: Delimiter,
    line: u64,
    text: &str,
) -> Result<TrajectorySample, FormatError> {
    let place = |column: usize| Place::line_column(line, &plan.label(column));
    let mut values = [0.0f64; SLOTS];
    let mut count = 0;
    for (i, field) in fields(text, delimiter).enumerate() {
        count = i + 1;
        let Some(Some(slot)) = plan.slot_of_column.get(i) else {
            continue;
        };
        let value: f64 = field.parse().map_err(|_| {
            invalid(
                file,
                place(i),
                if field.is_empty() {
                    "empty field where a number is needed".to_string()
                } else {
                    format!("{field:?} is not a number")
                },
            )
        })?;
        if !value.is_finite() {
            return Err(FormatError::NonFinite {
                file: file.to_string(),
                place: place(i),
                value,
            });
        }
        values[*slot] = value;
    }
    match plan.exact_fields {
        Some(exact) if count < exact => {
            return Err(invalid(
                file,
                place(count),
                format!("missing: the line has {count} fields, the header names {exact}"),
            ));
        }
        Some(exact) if count > exact => {
            return Err(invalid(
                file,
                Place::line_column(line, &(exact + 1).to_string()),
                format!(
                    "the line has {count} fields, the header names {exact} (a date, or \
                     degrees, minutes and seconds in separate fields?)"
                ),
            ));
        }
        _ if count < plan.min_fields => {
            let column = plan.slot_of_column[count..]
                .iter()
                .position(Option::is_some)
                .map_or(count, |k| count + k);
            return Err(invalid(
                file,
                place(column),
                format!(
                    "missing: the line has {count} fields, the columns need {}",
                    plan.min_fields
                ),
            ));
        }
        _ => {}
    }
    let get = |slot: usize| -> (f64, f64, usize) {
        match plan.column_of_slot[slot] {
            Some((column, factor)) => (values[slot], factor, column),
            None => (0.0, 1.0, 0),
        }
    };
    // time
    let (time, _, time_column) = get(SLOT_TIME);
    let sow_s = to_seconds_of_week(file, plan, clock, &values, time, line, time_column)?;
    if let Some((previous_time, previous_sow_s)) = clock.previous
        && sow_s <= previous_sow_s
    {
        if clock.time_base == TimeBase::GpsSecondsOfWeek
            && plan.column_of_slot[SLOT_WEEK].is_none()
            && previous_sow_s - sow_s > SECONDS_PER_WEEK_S / 2.0
        {
            return Err(invalid(
                file,
                place(time_column),
                format!(
                    "time {time} s after {previous_time} s: the seconds of week restart at the \
                     week's end; give a week column, or times that continue (time_base=gps or \
                     adjusted)"
                ),
            ));
        }
        return Err(FormatError::TimeNotIncreasing {
            file: file.to_string(),
            place: place(time_column),
            time_s: time,
            previous_time_s: previous_time,
        });
    }
    clock.previous = Some((time, sow_s));
    // position
    let (a, a_factor, a_column) = get(SLOT_POSITION_A);
    let (b, b_factor, b_column) = get(SLOT_POSITION_B);
    let (lat_rad, lon_rad) = if plan.projected {
        let Some(crs) = crs else {
            return Err(invalid(
                file,
                place(a_column),
                "easting and northing need the CRS they are in (crs=EPSG:<code>)",
            ));
        };
        let unprojected = crs.unproject(a, b).map_err(|e| {
            let why = match e {
                CrsError::Projection { message, .. } => message,
                other => other.to_string(),
            };
            invalid(
                file,
                place(a_column),
                format!(
                    "easting {a} m, northing {b} m have no latitude and longitude in {} ({why})",
                    crs.label()
                ),
            )
        })?;
        if !(unprojected.0.is_finite() && unprojected.1.is_finite())
            || unprojected.0.abs() > FRAC_PI_2
        {
            return Err(invalid(
                file,
                place(a_column),
                format!(
                    "easting {a} m, northing {b} m lie outside {} (no latitude and longitude)",
                    crs.label()
                ),
            ));
        }
        unprojected
    } else {
        let (lat_limit, lon_limit, lat_allowed, lon_allowed) = if plan.degrees[SLOT_POSITION_A] {
            (90.0, 360.0, "[-90, 90] deg", "[-360, 360] deg")
        } else {
            (
                FRAC_PI_2,
                2.0 * PI,
                "[-pi/2, pi/2] rad",
                "[-2*pi, 2*pi] rad",
            )
        };
        if a.abs() > lat_limit {
            return Err(FormatError::OutOfRange {
                file: file.to_string(),
                place: place(a_column),
                value: a,
                allowed: lat_allowed.to_string(),
            });
        }
        if b.abs() > lon_limit {
            return Err(FormatError::OutOfRange {
                file: file.to_string(),
                place: place(b_column),
                value: b,
                allowed: lon_allowed.to_string(),
            });
        }
        ((a * a_factor).clamp(-FRAC_PI_2, FRAC_PI_2), b * b_factor)
    };
    let angle = |slot: usize| {
        let (v, factor, _) = get(slot);
        v * factor
    };
    let wander_rad = if plan.column_of_slot[SLOT_WANDER].is_some() {
        angle(SLOT_WANDER)
    } else {
        0.0
    };
    Ok(TrajectorySample {
        time_s: sow_s,
        lat_rad,
        lon_rad,
        h_m: values[SLOT_HEIGHT],
        roll_rad: angle(SLOT_ROLL),
        pitch_rad: angle(SLOT_PITCH),
        heading_rad: angle(SLOT_HEADING) - wander_rad,
    })
}

/// The record's time as GPS seconds of the first record's week.
fn to_seconds_of_week(
    file: &str,
    plan: &Plan,
    clock: &mut Clock,
    values: &[f64; SLOTS],
    time: f64,
    line: u64,
    time_column: usize,
) -> Result<f64, FormatError> {
    let place = |column: usize| Place::line_column(line, &plan.label(column));
    match clock.time_base {
        TimeBase::GpsSecondsOfWeek => {
            if time < 0.0 {
                return Err(FormatError::OutOfRange {
                    file: file.to_string(),
                    place: place(time_column),
                    value: time,
                    allowed: "[0, inf) s (seconds of week)".to_string(),
                });
            }
            let Some((week_column, _)) = plan.column_of_slot[SLOT_WEEK] else {
                return Ok(time);
            };
            let week = values[SLOT_WEEK];
            if week < 0.0 || week.fract() != 0.0 || week > f64::from(u32::MAX) {
                return Err(invalid(
                    file,
                    place(week_column),
                    format!("GPS week {week} is not a whole number of weeks from 0"),
                ));
            }
            let first_week = *clock.first_week.get_or_insert(week);
            Ok(time + (week - first_week) * SECONDS_PER_WEEK_S)
        }
        TimeBase::AdjustedGpsTime | TimeBase::GpsTime => {
            let base_s = if clock.time_base == TimeBase::AdjustedGpsTime {
                ADJUSTED_GPS_OFFSET_S
            } else {
                0.0
            };
            let offset_s = match clock.offset_s {
                Some(offset_s) => offset_s,
                None => {
                    let gps_s = time + base_s;
                    if gps_s < 0.0 {
                        return Err(FormatError::OutOfRange {
                            file: file.to_string(),
                            place: place(time_column),
                            value: time,
                            allowed: format!("[{}, inf) s (from 1980-01-06)", -base_s),
                        });
                    }
                    let week = (gps_s / SECONDS_PER_WEEK_S).floor();
                    clock.first_week = Some(week);
                    // an integer below 2^53: the subtraction below loses nothing of `time`
                    let offset_s = week * SECONDS_PER_WEEK_S - base_s;
                    clock.offset_s = Some(offset_s);
                    offset_s
                }
            };
            Ok(time - offset_s)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::test_data;
    use super::*;
    use std::io::Cursor;

    /// The trajectory the files of `tests/data/trajtext` were written from: time (GPS seconds of
    /// week 2295), latitude and longitude (deg), ellipsoidal height (m), roll, pitch and true
    /// heading (deg); 200 Hz near Hefei (EPSG:32650).
    const KNOWN: [[f64; 7]; 10] = [
        [
            305000.000,
            30.9795602492,
            116.9129065505,
            1523.456,
            1.25,
            2.10,
            12.30,
        ],
        [
            305000.005,
            30.9795627296,
            116.9129071786,
            1523.452,
            1.55,
            2.05,
            12.32,
        ],
        [
            305000.010,
            30.9795652100,
            116.9129078067,
            1523.448,
            1.85,
            2.00,
            12.34,
        ],
        [
            305000.015,
            30.9795676904,
            116.9129084348,
            1523.444,
            2.15,
            1.95,
            12.36,
        ],
        [
            305000.020,
            30.9795701708,
            116.9129090629,
            1523.440,
            2.45,
            1.90,
            12.38,
        ],
        [
            305000.025,
            30.9795726512,
            116.9129096911,
            1523.436,
            2.75,
            1.85,
            12.40,
        ],
        [
            305000.030,
            30.9795751316,
            116.9129103192,
            1523.432,
            3.05,
            1.80,
            12.42,
        ],
        [
            305000.035,
            30.9795776120,
            116.9129109473,
            1523.428,
            3.35,
            1.75,
            12.44,
        ],
        [
            305000.040,
            30.9795800924,
            116.9129115754,
            1523.424,
            3.65,
            1.70,
            12.46,
        ],
        [
            305000.045,
            30.9795825728,
            116.9129122035,
            1523.420,
            3.95,
            1.65,
            12.48,
        ],
    ];

    fn known_samples() -> Vec<TrajectorySample> {
        KNOWN
            .iter()
            .map(|k| TrajectorySample {
                time_s: k[0],
                lat_rad: k[1].to_radians(),
                lon_rad: k[2].to_radians(),
                h_m: k[3],
                roll_rad: k[4].to_radians(),
                pitch_rad: k[5].to_radians(),
                heading_rad: k[6].to_radians(),
            })
            .collect()
    }

    /// Every sample agrees with the known one: time to `time_tol_s`, latitude and longitude to
    /// `position_tol_rad`, height to 1 mm, attitude to 1e-11 rad.
    fn assert_samples_match(
        actual: &[TrajectorySample],
        expected: &[TrajectorySample],
        time_tol_s: f64,
        position_tol_rad: f64,
    ) {
        assert_eq!(actual.len(), expected.len());
        for (i, (a, e)) in actual.iter().zip(expected).enumerate() {
            let checks = [
                ("time_s", a.time_s, e.time_s, time_tol_s),
                ("lat_rad", a.lat_rad, e.lat_rad, position_tol_rad),
                ("lon_rad", a.lon_rad, e.lon_rad, position_tol_rad),
                ("h_m", a.h_m, e.h_m, 1e-3),
                ("roll_rad", a.roll_rad, e.roll_rad, 1e-11),
                ("pitch_rad", a.pitch_rad, e.pitch_rad, 1e-11),
                ("heading_rad", a.heading_rad, e.heading_rad, 1e-11),
            ];
            for (what, x, y, tol) in checks {
                assert!(
                    (x - y).abs() <= tol,
                    "record {i} {what}: {x} vs {y} (tolerance {tol})"
                );
            }
        }
    }

    fn read_all(reader: &mut TrajTextReader) -> Result<Vec<TrajectorySample>, FormatError> {
        let mut all = Vec::new();
        let mut chunk = Vec::new();
        while reader.read_chunk(&mut chunk, 3)? > 0 {
            all.extend_from_slice(&chunk);
        }
        Ok(all)
    }

    fn read_file(
        rel: &str,
        options: &str,
    ) -> Result<(Vec<TrajectorySample>, TextLayout), FormatError> {
        let options: TrajTextOptions = options.parse().unwrap_or_else(|e| panic!("{e}"));
        let mut reader = TrajTextReader::open(&test_data(rel), &options)?;
        let samples = read_all(&mut reader)?;
        Ok((samples, reader.layout()))
    }

    fn read_text(text: &str, options: &str) -> Result<Vec<TrajectorySample>, FormatError> {
        let options: TrajTextOptions = options.parse().unwrap_or_else(|e| panic!("{e}"));
        let mut reader = TrajTextReader::from_reader(
            "t.txt",
            Box::new(Cursor::new(text.as_bytes().to_vec())),
            &options,
        )?;
        read_all(&mut reader)
    }

    fn error_of(text: &str, options: &str) -> String {
        match read_text(text, options) {
            Ok(samples) => panic!("accepted {} samples", samples.len()),
            Err(e) => e.to_string(),
        }
    }

    fn meanings(layout: &TextLayout) -> Vec<(String, ColumnMeaning, Option<Unit>)> {
        layout
            .columns
            .iter()
            .map(|c| (c.name.clone(), c.meaning, c.unit))
            .collect()
    }

    #[test]
    fn the_pospac_export_reads_past_its_banner_with_the_known_samples() {
        let (samples, layout) = read_file("trajtext/pospac_export.txt", "").unwrap();
        // 10 records at 1e-10 deg = 1.7e-12 rad of rounding
        assert_samples_match(&samples, &known_samples(), 1e-9, 2e-12);
        assert_eq!(layout.columns_from, ColumnsSource::Header);
        assert_eq!(layout.header_line, Some(25));
        assert_eq!(layout.first_data_line, 29);
        // 24 banner lines, the blank line, the units line and the blank line under the header
        assert_eq!(layout.lines_skipped, 27);
        assert_eq!(layout.delimiter, Delimiter::Whitespace);
        assert_eq!(layout.position, PositionSource::Geodetic);
        assert_eq!(layout.heading, HeadingSource::Heading);
        assert_eq!(layout.gps_week, None);
        assert_eq!(layout.columns.len(), 20);
        let m = meanings(&layout);
        assert_eq!(
            m[..11],
            [
                ("TIME".into(), ColumnMeaning::Time, Some(Unit::Seconds)),
                ("DISTANCE".into(), ColumnMeaning::Ignored, None),
                ("EASTING".into(), ColumnMeaning::Ignored, None),
                ("NORTHING".into(), ColumnMeaning::Ignored, None),
                (
                    "ELLIPSOID HEIGHT".into(),
                    ColumnMeaning::Height,
                    Some(Unit::Metres)
                ),
                (
                    "LATITUDE".into(),
                    ColumnMeaning::Latitude,
                    Some(Unit::Degrees)
                ),
                (
                    "LONGITUDE".into(),
                    ColumnMeaning::Longitude,
                    Some(Unit::Degrees)
                ),
                ("ELLIPSOID HEIGHT".into(), ColumnMeaning::Ignored, None),
                ("ROLL".into(), ColumnMeaning::Roll, Some(Unit::Degrees)),
                ("PITCH".into(), ColumnMeaning::Pitch, Some(Unit::Degrees)),
                (
                    "HEADING".into(),
                    ColumnMeaning::Heading,
                    Some(Unit::Degrees)
                ),
            ]
        );
        let json = serde_json::to_value(&layout).unwrap();
        assert_eq!(json["columns"][5]["meaning"], "latitude");
        assert_eq!(json["time_base"], "gps_seconds_of_week");
        assert_eq!(json["delimiter"], "whitespace");
    }

    #[test]
    fn a_csv_with_a_radians_header_and_adjusted_gps_time_gives_seconds_of_its_week() {
        let (samples, layout) =
            read_file("trajtext/radians_adjusted.csv", "time_base=adjusted").unwrap();
        // radians to 13 decimals; adjusted times of 3.9e8 s keep 6e-8 s
        assert_samples_match(&samples, &known_samples(), 1e-6, 1e-13);
        assert_eq!(layout.gps_week, Some(2295));
        assert_eq!(layout.delimiter, Delimiter::Comma);
        assert_eq!(layout.header_line, Some(2));
        assert_eq!(layout.lines_skipped, 1);
        let m = meanings(&layout);
        assert_eq!(
            m[1],
            (
                "Latitude".into(),
                ColumnMeaning::Latitude,
                Some(Unit::Radians)
            )
        );
        assert_eq!(
            m[6],
            ("Yaw".into(), ColumnMeaning::Heading, Some(Unit::Radians))
        );
    }

    #[test]
    fn the_headerless_export_of_the_real_sbet_equals_the_sbet_read_directly() {
        let (samples, layout) = read_file(
            "trajtext/sbet_2_points_headerless.txt",
            "time,lat,lon,h,roll,pitch,heading,wander,_",
        )
        .unwrap();
        let sbet = super::super::sbet::read_sbet(&test_data("sbet/2-points.sbet")).unwrap();
        let expected: Vec<TrajectorySample> = sbet
            .iter()
            .map(|r| {
                TrajectorySample::from_sbet(
                    r.time_s,
                    r.lat_rad,
                    r.lon_rad,
                    r.alt_m,
                    r.roll_rad,
                    r.pitch_rad,
                    r.platform_heading_rad,
                    r.wander_rad,
                )
            })
            .collect();
        // 11 decimals of a degree: 1e-13 rad
        assert_samples_match(&samples, &expected, 1e-9, 1e-13);
        assert_eq!(layout.columns_from, ColumnsSource::ColumnMap);
        assert_eq!(layout.heading, HeadingSource::HeadingMinusWander);
        assert_eq!(layout.lines_skipped, 1);
        assert_eq!(layout.columns[8].meaning, ColumnMeaning::Ignored);
        // true heading 174.567247 - (-1.259599) deg, the README's values
        assert!((samples[0].heading_rad.to_degrees() - 175.826846).abs() < 1e-6);
    }

    #[test]
    fn easting_and_northing_in_utm_50_give_the_known_latitudes_and_longitudes() {
        let (samples, layout) =
            read_file("trajtext/utm50_easting_northing.txt", "crs=EPSG:32650").unwrap();
        // easting and northing to 0.1 mm: 2e-11 rad; record 0 is PROJ's 491683.75704,
        // 3427339.95304 of tests/data/utm_reference.csv
        assert_samples_match(&samples, &known_samples(), 1e-9, 5e-11);
        assert_eq!(layout.position, PositionSource::Projected);
        assert_eq!(layout.crs.as_deref(), Some("EPSG:32650"));
        let m = meanings(&layout);
        assert_eq!(
            m[1],
            ("Easting".into(), ColumnMeaning::Easting, Some(Unit::Metres))
        );
        assert_eq!(
            m[3],
            ("H-Ell".into(), ColumnMeaning::Height, Some(Unit::Metres))
        );
    }

    #[test]
    fn easting_and_northing_without_a_crs_are_refused_at_the_header() {
        let options = TrajTextOptions::default();
        let e = TrajTextReader::open(&test_data("trajtext/utm50_easting_northing.txt"), &options)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.ends_with(
                "utm50_easting_northing.txt: line 1, column 2 (Easting): easting and northing \
                 need the CRS they are in (crs=EPSG:<code>)"
            ),
            "{e}"
        );
    }

    #[test]
    fn an_easting_that_cannot_be_unprojected_is_refused_naming_the_line_and_the_column() {
        let text = "time,easting,northing,h,roll,pitch,heading\n\
                    305000,491683.757,3427339.953,1500,0,0,0\n\
                    305001,1e12,3427339.953,1500,0,0,0\n";
        let e = error_of(text, "crs=EPSG:32650");
        assert_eq!(
            e,
            "t.txt: line 3, column 2 (easting): easting 1000000000000 m, northing 3427339.953 m \
             have no latitude and longitude in EPSG:32650 (E 1000000000000 N 3427339.953: \
             Failed to compute inverse projection)"
        );
    }

    #[test]
    fn samples_written_as_text_read_back_to_the_same_samples() {
        let samples = known_samples();
        let mut text = String::from("time_s,lat_deg,lon_deg,h_m,roll_deg,pitch_deg,heading_deg\n");
        for s in &samples {
            text.push_str(&format!(
                "{},{},{},{},{},{},{}\n",
                s.time_s,
                s.lat_rad.to_degrees(),
                s.lon_rad.to_degrees(),
                s.h_m,
                s.roll_rad.to_degrees(),
                s.pitch_rad.to_degrees(),
                s.heading_rad.to_degrees()
            ));
        }
        let back = read_text(&text, "").unwrap();
        // shortest round-trip decimals of degrees: back within a few ulps
        assert_samples_match(&back, &samples, 0.0, 1e-15);
    }

    #[test]
    fn an_inertial_explorer_export_takes_its_units_from_the_line_under_the_header() {
        let text = "\
Project:     0612_flight
Program:     Inertial Explorer Version 8.90
Datum:       WGS84, (processing datum)

  GPSTime      Latitude     Longitude        H-Ell         Roll        Pitch      Heading
    (sec)         (rad)         (rad)          (m)        (rad)        (rad)        (rad)
305000.000  0.5406953271685  2.0405151573827  1523.456  0.021816615650  0.036651914292  0.214675497995
305000.005  0.5406953704596  2.0405151683451  1523.452  0.027052603406  0.035779249666  0.215024563846
";
        let samples = read_text(text, "").unwrap();
        assert_samples_match(&samples, &known_samples()[..2], 1e-9, 1e-13);
    }

    #[test]
    fn a_pdal_dump_of_an_sbet_reads_x_and_y_as_longitude_and_latitude() {
        let text = "\
\"GpsTime\",\"Y\",\"X\",\"Z\",\"Roll\",\"Pitch\",\"Azimuth\",\"WanderAngle\"
305000.000,30.9795602492,116.9129065505,1523.456,1.25,2.1,13.3,1.0
305000.005,30.9795627296,116.9129071786,1523.452,1.55,2.05,13.32,1.0
";
        let samples = read_text(text, "").unwrap();
        assert_samples_match(&samples, &known_samples()[..2], 1e-9, 2e-12);
    }

    #[test]
    fn a_commented_header_is_used_when_no_other_names_the_columns() {
        let text = "\
# Output from a GNSS/INS processor
# ToW (s)  Lat (deg)  Lon (deg)  Hght (m)  Roll(d)  Pitch(d)  Head(d)
#-----------------------------------------------------------------
305000.000 30.9795602492 116.9129065505 1523.456 1.25 2.10 12.30
";
        let samples = read_text(text, "").unwrap();
        assert_samples_match(&samples, &known_samples()[..1], 1e-9, 2e-12);
    }

    #[test]
    fn gps_times_across_the_end_of_a_week_continue_past_604800() {
        // week 2295 ends at GPS time 2296 * 604800 = 1388620800 s
        let text = "\
time,lat,lon,h,roll,pitch,heading
1388620799.995,30.9,116.9,1500,0,0,0
1388620800.000,30.9,116.9,1500,0,0,0
1388620800.005,30.9,116.9,1500,0,0,0
";
        let options: TrajTextOptions = "time_base=gps".parse().unwrap();
        let mut reader = TrajTextReader::from_reader(
            "t.txt",
            Box::new(Cursor::new(text.as_bytes().to_vec())),
            &options,
        )
        .unwrap();
        assert_eq!(reader.gps_week(), Some(2295));
        let samples = read_all(&mut reader).unwrap();
        let times: Vec<f64> = samples.iter().map(|s| s.time_s).collect();
        assert!((times[0] - 604799.995).abs() < 1e-6, "{times:?}");
        assert!((times[1] - 604800.0).abs() < 1e-6, "{times:?}");
        assert!((times[2] - 604800.005).abs() < 1e-6, "{times:?}");
    }

    #[test]
    fn a_week_column_continues_the_seconds_of_week_into_the_next_week() {
        let text = "\
week,sow,lat,lon,h,roll,pitch,heading
2295,604799.5,30.9,116.9,1500,0,0,0
2296,0.0,30.9,116.9,1500,0,0,0
";
        let options = TrajTextOptions::default();
        let mut reader = TrajTextReader::from_reader(
            "t.txt",
            Box::new(Cursor::new(text.as_bytes().to_vec())),
            &options,
        )
        .unwrap();
        assert_eq!(reader.gps_week(), Some(2295));
        let samples = read_all(&mut reader).unwrap();
        assert_eq!(samples[1].time_s, 604800.0);
    }

    #[test]
    fn seconds_of_week_that_restart_are_refused_with_a_hint() {
        let text = "time,lat,lon,h,roll,pitch,heading\n604799.5,30,116,1500,0,0,0\n0.5,30,116,1500,0,0,0\n";
        let e = error_of(text, "");
        assert!(
            e.starts_with("t.txt: line 3, column 1 (time): time 0.5 s after 604799.5 s: the seconds of week restart"),
            "{e}"
        );
    }

    #[test]
    fn options_parse_and_print_back_the_same() {
        for text in [
            "time,lat,lon,h,roll,pitch,heading",
            "time,easting,northing,h,_,roll,pitch,heading,wander,crs=EPSG:32650",
            "angles=rad,time_base=gps",
            "",
        ] {
            let options: TrajTextOptions = text.parse().unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(options.to_string(), text);
        }
        let synonyms: TrajTextOptions =
            "GPSTime, Latitude, Longitude, Height, Roll, Pitch, Yaw, skip"
                .parse()
                .unwrap();
        assert_eq!(synonyms.to_string(), "time,lat,lon,h,roll,pitch,heading,_");
    }

    #[test]
    fn an_unknown_column_name_in_the_map_is_refused_naming_the_item() {
        let e = "time,latt,lon,h,roll,pitch,heading"
            .parse::<TrajTextOptions>()
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with(
                "trajectory text options \"time,latt,lon,h,roll,pitch,heading\": item 2 (\"latt\"): not a column name"
            ),
            "{e}"
        );
        let e = "time,lat,lon,h,roll,pitch"
            .parse::<TrajTextOptions>()
            .unwrap_err();
        assert_eq!(e.place, "the column map");
        assert_eq!(e.message, "no heading column");
        let e = "time,lat,lat,h,roll,pitch,heading"
            .parse::<TrajTextOptions>()
            .unwrap_err();
        assert_eq!(e.place, "item 3 (\"lat\")");
        assert_eq!(e.message, "lat is already column 2");
        let e = "time,easting,northing,h,roll,pitch,heading"
            .parse::<TrajTextOptions>()
            .unwrap_err();
        assert!(e.message.contains("crs=EPSG"), "{e}");
    }

    const HEADER: &str = "time,lat,lon,h,roll,pitch,heading\n";

    #[test]
    fn a_non_number_is_refused_naming_the_line_and_the_column() {
        let text = format!("{HEADER}305000,30.9,116.9,1500,0,0,0\n305001,30.9,abc,1500,0,0,0\n");
        assert_eq!(
            error_of(&text, ""),
            "t.txt: line 3, column 3 (lon): \"abc\" is not a number"
        );
    }

    #[test]
    fn a_missing_column_is_refused_naming_the_line_and_the_column() {
        let text = format!("{HEADER}305000,30.9,116.9,1500,0,0\n");
        assert_eq!(
            error_of(&text, ""),
            "t.txt: line 2, column 7 (heading): missing: the line has 6 fields, the header names 7"
        );
        let map_text = "305000 30.9 116.9 1500 0\n";
        assert_eq!(
            error_of(map_text, "time,lat,lon,h,roll,pitch,heading"),
            "t.txt: line 1, column 6 (pitch): missing: the line has 5 fields, the columns need 7"
        );
    }

    #[test]
    fn a_latitude_out_of_range_is_refused_in_the_unit_of_the_file() {
        let text = format!("{HEADER}305000,95.5,116.9,1500,0,0,0\n");
        assert_eq!(
            error_of(&text, ""),
            "t.txt: line 2, column 2 (lat): 95.5 is outside [-90, 90] deg"
        );
        // degrees taken for radians are out of range too
        let text = format!("{HEADER}305000,30.9,116.9,1500,0,0,0\n");
        assert_eq!(
            error_of(&text, "angles=rad"),
            "t.txt: line 2, column 2 (lat): 30.9 is outside [-pi/2, pi/2] rad"
        );
    }

    #[test]
    fn times_not_increasing_are_refused_naming_the_line_and_the_time_column() {
        let text = format!(
            "{HEADER}305000.010,30.9,116.9,1500,0,0,0\n\n# a comment\n305000.005,30.9,116.9,1500,0,0,0\n"
        );
        assert_eq!(
            error_of(&text, ""),
            "t.txt: line 5, column 1 (time): time 305000.005 s is not after the previous record's time 305000.01 s"
        );
    }

    #[test]
    fn a_header_without_a_time_or_a_position_is_refused_naming_its_line() {
        let text = "# flight 12\nlat,lon,h,roll,pitch,heading\n30.9,116.9,1500,0,0,0\n";
        assert_eq!(
            error_of(text, ""),
            "t.txt: line 2: the header names no time: give a column map (e.g. time,lat,lon,h,roll,pitch,heading)"
        );
        let text = "time,h,roll,pitch,heading\n305000,1500,0,0,0\n";
        assert!(
            error_of(text, "").starts_with(
                "t.txt: line 1: the header names no position (latitude and longitude, or easting and northing)"
            )
        );
        let text = "TIME, LATITUDE, LONGITUDE, ORTHOMETRIC HEIGHT, ROLL, PITCH, HEADING\n305000 30.9 116.9 1500 0 0 0\n";
        assert!(error_of(text, "").contains(
            "the header names no ellipsoidal height (an orthometric height is above the geoid)"
        ));
    }

    #[test]
    fn a_file_without_header_or_map_is_refused_at_its_first_record() {
        let text = "% no names\n305000 30.9 116.9 1500 0 0 0\n";
        assert!(error_of(text, "").starts_with(
            "t.txt: line 2: no header line names the columns and no column map is given"
        ));
    }

    #[test]
    fn a_header_unit_that_contradicts_the_options_is_refused() {
        let text = "time,lat(deg),lon(deg),h,roll,pitch,heading\n305000,30.9,116.9,1500,0,0,0\n";
        assert_eq!(
            error_of(text, "angles=rad"),
            "t.txt: line 1, column 2 (lat): the header gives deg, the options say angles=rad"
        );
    }

    #[test]
    fn degrees_minutes_and_seconds_are_refused_with_a_hint() {
        let text = "\
  GPSTime      Latitude     Longitude        H-Ell         Roll        Pitch      Heading
    (sec)    (+/-D M S)    (+/-D M S)          (m)        (deg)        (deg)        (deg)
305000.000  30 58 46.41690  116 54 46.46358  1523.456  1.25  2.10  12.30
";
        assert_eq!(
            error_of(text, ""),
            "t.txt: line 1, column 2 (Latitude): degrees, minutes and seconds are not read: export decimal degrees"
        );
    }

    #[test]
    fn an_extra_field_under_a_header_is_refused() {
        let text = format!("{HEADER}305000,30.9,116.9,1500,0,0,0,7\n");
        assert!(
            error_of(&text, "")
                .starts_with("t.txt: line 2, column 8: the line has 8 fields, the header names 7"),
        );
    }

    #[test]
    fn a_nan_is_refused_as_not_finite() {
        let text = format!("{HEADER}305000,30.9,116.9,NaN,0,0,0\n");
        assert_eq!(
            error_of(&text, ""),
            "t.txt: line 2, column 4 (h): NaN is not a finite number"
        );
    }

    #[test]
    fn a_file_with_a_header_and_no_record_is_refused() {
        assert_eq!(
            error_of(HEADER, ""),
            "t.txt: line 1: no record: no line starts with a number"
        );
    }
}
