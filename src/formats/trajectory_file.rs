//! One opener for any trajectory file, and one for its accuracy file.
//!
//! [`TrajectoryReader`] reads an Applanix SBET ([`super::sbet`]) or a trajectory text export
//! ([`super::trajtext`]) into [`TrajectorySample`]s (GPS seconds of week, WGS84 radians, true
//! heading), whichever the file is. The format is told by the bytes, not the name
//! ([`detect_trajectory_format`]):
//!
//! - **text** when the first 4 KiB are UTF-8 (a character cut at the end of the sample aside)
//!   without control characters other than tab, line feed, carriage return and form feed;
//! - else an **SBET**: binary, its size a multiple of 136 bytes, and its first records (up to 8)
//!   plausible: every value finite, latitude within +-pi/2, longitude within +-2 pi, times
//!   strictly increasing. An SBET record is never text: its doubles carry bytes outside ASCII's
//!   printable range (a latitude of 0.57 rad starts `0x3F 0xE2`), so the text test comes first.
//!
//! [`read_trajectory_accuracy`] reads an Applanix SMRMSG ([`super::smrmsg`]) or a RIEGL POQ
//! ([`super::poq`], told by its 35-byte id) as [`SmrmsgRecord`]s; a POQ's velocity sigmas are
//! NaN (unknown), which the accuracy report never reads.

use std::io::{BufReader, Cursor, Read};
use std::path::Path;

use super::poq::{POQ_ID, PoqReader, PoqRecord};
use super::sbet::{SBET_FIELD_NAMES, SBET_RECORD_BYTES, SbetReader, SbetRecord};
use super::smrmsg::{SmrmsgReader, SmrmsgRecord};
use super::trajtext::{TextLayout, TrajTextOptions, TrajTextReader};
use super::{
    FormatError, Place, display_name, invalid, io_error, partial_record, read_full, readable_number,
};
use crate::trajectory::TrajectorySample;

/// Bytes looked at to tell text from binary.
pub const TEXT_SAMPLE_BYTES: usize = 4096;

/// SBET records checked for plausibility.
pub const SBET_PLAUSIBLE_RECORDS: usize = 8;

const TEXT_BUFFER_BYTES: usize = 1 << 16;

/// The form of a trajectory file.
#[derive(Clone, Debug, PartialEq)]
pub enum TrajectoryFormat {
    /// Applanix SBET, binary.
    Sbet,
    /// Trajectory text, read with these options.
    Text(TrajTextOptions),
}

impl TrajectoryFormat {
    /// `sbet` or `text`.
    pub fn as_str(&self) -> &'static str {
        match self {
            TrajectoryFormat::Sbet => "sbet",
            TrajectoryFormat::Text(_) => "text",
        }
    }
}

/// Whether a file's first bytes (up to [`TEXT_SAMPLE_BYTES`] are looked at) are text: UTF-8
/// without control characters other than tab, line feed, carriage return and form feed (see the
/// module docs).
pub fn is_text(head: &[u8]) -> bool {
    let sample = &head[..head.len().min(TEXT_SAMPLE_BYTES)];
    let text = match std::str::from_utf8(sample) {
        Ok(text) => text,
        // a character cut by the end of the sample
        Err(e) if e.error_len().is_none() && sample.len() == TEXT_SAMPLE_BYTES => {
            match std::str::from_utf8(&sample[..e.valid_up_to()]) {
                Ok(text) => text,
                Err(_) => return false,
            }
        }
        Err(_) => return false,
    };
    text.chars()
        .all(|c| !c.is_control() || matches!(c, '\t' | '\n' | '\r' | '\x0c'))
}

/// Tells the format of a trajectory file from its first bytes `head` (at least
/// [`TEXT_SAMPLE_BYTES`], or the whole file when shorter) and its size when known;
/// `text_options` are the options a text file is read with (the defaults when `None`).
///
/// Errors, naming the file and the byte: an empty file; a binary file whose size is not a
/// multiple of 136 bytes; a binary file whose first records are not plausible SBET records.
pub fn detect_trajectory_format(
    file: &str,
    head: &[u8],
    size_bytes: Option<u64>,
    text_options: Option<&TrajTextOptions>,
) -> Result<TrajectoryFormat, FormatError> {
    if head.is_empty() {
        return Err(invalid(file, Place::byte(0), "the file is empty"));
    }
    if is_text(head) {
        return Ok(TrajectoryFormat::Text(
            text_options.cloned().unwrap_or_default(),
        ));
    }
    let record_bytes = SBET_RECORD_BYTES as u64;
    let size = size_bytes.unwrap_or(head.len() as u64);
    if !size.is_multiple_of(record_bytes) && size_bytes.is_some() {
        let trailing = size % record_bytes;
        return Err(partial_record(
            file,
            SBET_RECORD_BYTES,
            0,
            size - trailing,
            trailing,
        ));
    }
    let (records, _) = head.as_chunks::<SBET_RECORD_BYTES>();
    if records.is_empty() {
        return Err(invalid(
            file,
            Place::byte(0),
            format!(
                "neither text nor an SBET: {} bytes of binary, less than one 136-byte record",
                head.len()
            ),
        ));
    }
    let mut previous_time_s: Option<f64> = None;
    for (i, bytes) in records.iter().take(SBET_PLAUSIBLE_RECORDS).enumerate() {
        let offset_bytes = (i * SBET_RECORD_BYTES) as u64;
        let r = SbetRecord::from_le_bytes(bytes);
        let values = r.to_array();
        let implausible = |field: usize, why: String| {
            invalid(
                file,
                Place::byte_field(offset_bytes + 8 * field as u64, SBET_FIELD_NAMES[field]),
                format!("neither text nor a plausible SBET: {why}"),
            )
        };
        if let Some(k) = values.iter().position(|v| !v.is_finite()) {
            return Err(implausible(k, format!("{} is not finite", values[k])));
        }
        if r.lat_rad.abs() > std::f64::consts::FRAC_PI_2 {
            return Err(implausible(
                1,
                format!(
                    "latitude {} rad is outside +-pi/2",
                    readable_number(r.lat_rad)
                ),
            ));
        }
        if r.lon_rad.abs() > 2.0 * std::f64::consts::PI {
            return Err(implausible(
                2,
                format!(
                    "longitude {} rad is outside +-2 pi",
                    readable_number(r.lon_rad)
                ),
            ));
        }
        if let Some(previous) = previous_time_s
            && r.time_s <= previous
        {
            return Err(implausible(
                0,
                format!(
                    "time {} s is not after the previous record's {previous} s",
                    r.time_s
                ),
            ));
        }
        previous_time_s = Some(r.time_s);
    }
    Ok(TrajectoryFormat::Sbet)
}

enum Source<'a> {
    Sbet {
        reader: Box<SbetReader<'a>>,
        records: Vec<SbetRecord>,
    },
    Text(Box<TrajTextReader<'a>>),
}

/// Streams the samples of a trajectory file, SBET or text.
///
/// ```no_run
/// # use lidarmill::formats::trajectory_file::TrajectoryReader;
/// let mut reader = TrajectoryReader::open("flight_trajectory.txt".as_ref(), None)?;
/// println!("{} of GPS week {:?}", reader.format().as_str(), reader.gps_week());
/// let mut chunk = Vec::new();
/// while reader.read_chunk(&mut chunk, 100_000)? > 0 {
///     // use chunk
/// }
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub struct TrajectoryReader<'a> {
    name: String,
    format: TrajectoryFormat,
    source: Source<'a>,
}

impl<'a> TrajectoryReader<'a> {
    /// Opens a trajectory file, SBET or text (see [`detect_trajectory_format`]);
    /// `text_options` say how to read a text file (its header's columns when `None`). Errors:
    /// those of the detection and of the SBET or text reader.
    pub fn open(path: &Path, text_options: Option<&TrajTextOptions>) -> Result<Self, FormatError> {
        let name = display_name(path);
        let file = crate::blobs::input::Input::open(path).map_err(io_error(&name))?;
        let size_bytes = file.len().map_err(io_error(&name))?;
        Self::from_reader(&name, Box::new(file), Some(size_bytes), text_options)
    }

    /// Reads from any stream; `total_bytes` is its size when known. `name` is used in messages.
    pub fn from_reader(
        name: &str,
        mut r: Box<dyn Read + Send + 'a>,
        total_bytes: Option<u64>,
        text_options: Option<&TrajTextOptions>,
    ) -> Result<Self, FormatError> {
        let sample_bytes = TEXT_SAMPLE_BYTES.max(SBET_PLAUSIBLE_RECORDS * SBET_RECORD_BYTES);
        let mut head = vec![0u8; sample_bytes];
        let n = read_full(&mut r, &mut head).map_err(io_error(name))?;
        head.truncate(n);
        let format = detect_trajectory_format(name, &head, total_bytes, text_options)?;
        let rest: Box<dyn Read + Send + 'a> = Box::new(Cursor::new(head).chain(r));
        let source = match &format {
            TrajectoryFormat::Sbet => Source::Sbet {
                reader: Box::new(SbetReader::from_reader(name, rest, total_bytes)?),
                records: Vec::new(),
            },
            TrajectoryFormat::Text(options) => Source::Text(Box::new(TrajTextReader::from_reader(
                name,
                Box::new(BufReader::with_capacity(TEXT_BUFFER_BYTES, rest)),
                options,
            )?)),
        };
        Ok(TrajectoryReader {
            name: name.to_string(),
            format,
            source,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The format the file was read as, with the text options used.
    pub fn format(&self) -> &TrajectoryFormat {
        &self.format
    }

    /// The GPS week the samples' seconds of week count from, when the file tells it (a text
    /// file with GPS or adjusted times, or a week column); `None` for an SBET.
    pub fn gps_week(&self) -> Option<u32> {
        match &self.source {
            Source::Sbet { .. } => None,
            Source::Text(reader) => reader.gps_week(),
        }
    }

    /// What was understood of a text file; `None` for an SBET.
    pub fn text_layout(&self) -> Option<TextLayout> {
        match &self.source {
            Source::Sbet { .. } => None,
            Source::Text(reader) => Some(reader.layout()),
        }
    }

    /// Clears `out` and fills it with up to `max` checked samples (fewer only at the end of the
    /// file); returns how many, 0 at the end. SBET records become samples with
    /// [`TrajectorySample::from_sbet`] (true heading = platform heading - wander).
    pub fn read_chunk(
        &mut self,
        out: &mut Vec<TrajectorySample>,
        max: usize,
    ) -> Result<usize, FormatError> {
        match &mut self.source {
            Source::Sbet { reader, records } => {
                out.clear();
                reader.read_chunk(records, max)?;
                out.extend(records.iter().map(|r| {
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
                }));
                Ok(out.len())
            }
            Source::Text(reader) => reader.read_chunk(out, max),
        }
    }
}

/// Reads a whole trajectory accuracy file, Applanix SMRMSG or RIEGL POQ (told by its id), as
/// SMRMSG records: time (s), N/E/D position sigmas (m), N/E/D velocity sigmas (m/s; NaN for a
/// POQ, which has none), roll/pitch/heading sigmas (arc-minutes). Errors: those of the SMRMSG or
/// POQ reader, naming the file and the byte.
pub fn read_trajectory_accuracy(path: &Path) -> Result<Vec<SmrmsgRecord>, FormatError> {
    let name = display_name(path);
    let mut file = crate::blobs::input::Input::open(path).map_err(io_error(&name))?;
    let size_bytes = file.len().map_err(io_error(&name))?;
    let mut head = vec![0u8; POQ_ID.len()];
    let n = read_full(&mut file, &mut head).map_err(io_error(&name))?;
    head.truncate(n);
    let is_poq = head.as_slice() == POQ_ID.as_slice();
    let rest: Box<dyn Read + Send> = Box::new(Cursor::new(head).chain(file));
    let mut all = Vec::new();
    if is_poq {
        let mut reader = PoqReader::from_reader(&name, rest, Some(size_bytes))?;
        let mut chunk: Vec<PoqRecord> = Vec::new();
        while reader.read_chunk(&mut chunk, 1 << 16)? > 0 {
            all.extend(chunk.iter().map(PoqRecord::to_smrmsg));
        }
    } else {
        let mut reader = SmrmsgReader::from_reader(&name, rest, Some(size_bytes))?;
        let mut chunk = Vec::new();
        while reader.read_chunk(&mut chunk, 1 << 16)? > 0 {
            all.extend_from_slice(&chunk);
        }
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::super::sbet::{read_sbet, write_sbet_to};
    use super::super::test_support::{temp_file, test_data};
    use super::*;

    fn read_all(reader: &mut TrajectoryReader) -> Vec<TrajectorySample> {
        let mut all = Vec::new();
        let mut chunk = Vec::new();
        loop {
            match reader.read_chunk(&mut chunk, 4) {
                Ok(0) => break,
                Ok(_) => all.extend_from_slice(&chunk),
                Err(e) => panic!("{e}"),
            }
        }
        all
    }

    fn open_error(path: &Path) -> String {
        match TrajectoryReader::open(path, None) {
            Ok(_) => panic!("{} opened", path.display()),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn the_real_sbet_is_detected_and_reads_as_its_records() {
        let path = test_data("sbet/2-points.sbet");
        let mut reader = TrajectoryReader::open(&path, None).unwrap();
        assert_eq!(reader.format(), &TrajectoryFormat::Sbet);
        assert_eq!(reader.gps_week(), None);
        assert!(reader.text_layout().is_none());
        let samples = read_all(&mut reader);
        let records = read_sbet(&path).unwrap();
        assert_eq!(samples.len(), 2);
        for (s, r) in samples.iter().zip(&records) {
            assert_eq!(s.time_s, r.time_s);
            assert_eq!(s.lat_rad, r.lat_rad);
            assert_eq!(s.h_m, r.alt_m);
            assert_eq!(s.heading_rad, r.platform_heading_rad - r.wander_rad);
        }
    }

    #[test]
    fn a_text_export_is_detected_and_reads_with_the_options_given() {
        let path = test_data("trajtext/radians_adjusted.csv");
        let options: TrajTextOptions = "time_base=adjusted".parse().unwrap();
        let mut reader = TrajectoryReader::open(&path, Some(&options)).unwrap();
        assert_eq!(reader.format(), &TrajectoryFormat::Text(options.clone()));
        assert_eq!(reader.gps_week(), Some(2295));
        let samples = read_all(&mut reader);
        assert_eq!(samples.len(), 10);
        assert!((samples[0].time_s - 305000.0).abs() < 1e-6);
        assert!((samples[9].lat_rad - 30.9795825728f64.to_radians()).abs() < 1e-13);
        let layout = reader.text_layout().unwrap();
        assert_eq!(layout.header_line, Some(2));
    }

    #[test]
    fn a_pospac_export_is_detected_as_text_without_options() {
        let mut reader =
            TrajectoryReader::open(&test_data("trajtext/pospac_export.txt"), None).unwrap();
        assert_eq!(
            reader.format(),
            &TrajectoryFormat::Text(TrajTextOptions::default())
        );
        assert_eq!(read_all(&mut reader).len(), 10);
    }

    #[test]
    fn the_truncated_real_sbet_is_refused_for_its_size() {
        let path = test_data("sbet/badfile.sbet");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: size 271 bytes is not a multiple of the 136-byte record (trailing 135 bytes at byte 136)",
                path.display()
            )
        );
    }

    #[test]
    fn a_binary_file_of_implausible_records_is_neither_text_nor_sbet() {
        let mut records = read_sbet(&test_data("sbet/2-points.sbet")).unwrap();
        records[1].lat_rad = 3.0;
        let mut bytes = Vec::new();
        write_sbet_to(&mut bytes, &records).unwrap();
        let path = temp_file("implausible.sbet", &bytes);
        let message = open_error(&path);
        std::fs::remove_file(&path).unwrap();
        assert!(
            message.ends_with(
                ": byte 144, lat_rad: neither text nor a plausible SBET: latitude 3 rad is outside +-pi/2"
            ),
            "{message}"
        );
    }

    #[test]
    fn an_empty_file_is_refused() {
        let path = temp_file("empty.traj", b"");
        let message = open_error(&path);
        std::fs::remove_file(&path).unwrap();
        assert!(
            message.ends_with(": byte 0: the file is empty"),
            "{message}"
        );
    }

    #[test]
    fn text_is_told_from_binary_by_its_bytes() {
        assert!(is_text(b"\xEF\xBB\xBFtime,lat\r\n1,2\r\n"));
        assert!(is_text("Breite (°)\tLänge (°)\n".as_bytes()));
        assert!(!is_text(b"time\0lat"));
        let sbet = std::fs::read(test_data("sbet/2-points.sbet")).unwrap();
        assert!(!is_text(&sbet));
        // a multi-byte character cut by the end of the sample is still text
        let mut long = vec![b'a'; TEXT_SAMPLE_BYTES - 1];
        long.extend_from_slice("°".as_bytes());
        assert!(is_text(&long));
    }

    #[test]
    fn a_poq_accuracy_file_reads_as_smrmsg_records() {
        let records = read_trajectory_accuracy(&test_data("poq/sbet_mission_1.poq")).unwrap();
        assert_eq!(records.len(), 5572);
        let r = &records[0];
        assert_eq!(r.time_s, 53810.0);
        assert!((r.north_sigma_m - 0.08436).abs() <= 5e-6);
        assert!((r.pitch_sigma_arcmin - 0.006690 * 60.0).abs() <= 5e-6 * 60.0);
        assert!(r.east_vel_sigma_mps.is_nan());
        assert_eq!(records[5571].time_s, 59381.0);
    }

    #[test]
    fn an_smrmsg_accuracy_file_reads_as_its_records() {
        let records = read_trajectory_accuracy(&test_data("smrmsg/smrmsg.smrmsg")).unwrap();
        assert_eq!(records.len(), 21902);
        assert_eq!(records[0].time_s, 536258.0);
        assert!((records[0].heading_sigma_arcmin - 3.010802).abs() <= 5e-7);
    }

    #[test]
    fn a_trajectory_reader_can_move_to_another_thread() {
        fn assert_send<T: Send>() {}
        assert_send::<TrajectoryReader>();
        assert_send::<TrajTextReader>();
    }
}
