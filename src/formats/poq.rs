//! RIEGL POQ files (position and orientation quality), the accuracy companion of a RIEGL POF
//! trajectory, as RiPROCESS and the POF/POQ exports of trajectory software write it.
//!
//! Little-endian. A 67-byte header (the layout of tests/data/README.md, checked against the
//! real `poq/sbet_mission_1.poq`):
//!
//! | byte | field | type |
//! |---|---|---|
//! | 0 | id `RIEGL POSITION&ORIENTATION QUALITY` and a NUL | 35 bytes |
//! | 35, 37 | version major, minor (1, 1) | `u16` |
//! | 39 | header size, the offset of the first record (67) | `u32` |
//! | 43 | average interval between records (s) | `f64` |
//! | 51 | largest interval (s) | `f64` |
//! | 59 | deviation of the interval (s) | `f64` |
//!
//! then records of 68 bytes:
//!
//! | byte | field | type |
//! |---|---|---|
//! | 0 | time, GPS seconds of week (as the matching trajectory) | `f64` s |
//! | 8, 16, 24 | north, east, down position sigma | `f64` m |
//! | 32, 40, 48 | roll, pitch, yaw sigma | `f64` deg |
//! | 56 | PDOP | `f64` |
//! | 64, 66 | GPS and GLONASS satellites | `u16` |
//!
//! Only version 1.1 is read: its record size is the one documented and tested; another version
//! is refused naming it. A header size above 67 is honoured (the extra bytes are skipped).
//!
//! A file is rejected, naming the file and the byte offset (and field), when the id is not the
//! POQ id, the header is short or not 1.1, the record area is not a multiple of 68 bytes, a
//! value is not finite, a sigma or the PDOP is negative, or the times are not strictly
//! increasing.
//!
//! [`PoqRecord::to_smrmsg`] gives the [`SmrmsgRecord`] the accuracy report reads: the position
//! sigmas as they are, the attitude sigmas in arc-minutes (yaw is the heading), and NaN for the
//! velocity sigmas, which a POQ does not carry. NaN is "unknown": the report uses no velocity
//! sigma (`report::tpu::TpuSigmas::with_smrmsg` takes position and attitude only, and
//! `SmrmsgTable` interpolates the NaN to NaN), and an SMRMSG writer refuses it rather than
//! write an invented value.

use std::io::{Read, Write};
use std::path::Path;

use serde::Serialize;

use super::smrmsg::SmrmsgRecord;
use super::{BlockReader, FormatError, Place, display_name, invalid, io_error, read_full};

/// The 35 bytes a POQ file starts with.
pub const POQ_ID: &[u8; 35] = b"RIEGL POSITION&ORIENTATION QUALITY\0";

/// Bytes of the version 1.1 header.
pub const POQ_HEADER_BYTES: usize = 67;

/// Bytes per version 1.1 record.
pub const POQ_RECORD_BYTES: usize = 68;

/// The `f64` fields of a record, in file order, as used in error messages.
pub const POQ_FIELD_NAMES: [&str; 8] = [
    "time_s",
    "north_sigma_m",
    "east_sigma_m",
    "down_sigma_m",
    "roll_sigma_deg",
    "pitch_sigma_deg",
    "yaw_sigma_deg",
    "pdop",
];

/// Arc-minutes per degree.
const ARCMIN_PER_DEG: f64 = 60.0;

/// The header of a POQ file.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PoqHeader {
    pub version_major: u16,
    pub version_minor: u16,
    /// Offset of the first record.
    pub header_bytes: u32,
    pub average_interval_s: f64,
    pub max_interval_s: f64,
    pub interval_deviation_s: f64,
}

impl Default for PoqHeader {
    /// A version 1.1 header of a 1 Hz file.
    fn default() -> Self {
        PoqHeader {
            version_major: 1,
            version_minor: 1,
            header_bytes: POQ_HEADER_BYTES as u32,
            average_interval_s: 1.0,
            max_interval_s: 1.0,
            interval_deviation_s: 0.0,
        }
    }
}

impl PoqHeader {
    /// Encodes the 67-byte header (with `header_bytes` as it is).
    pub fn to_le_bytes(&self) -> [u8; POQ_HEADER_BYTES] {
        let mut b = [0u8; POQ_HEADER_BYTES];
        b[..35].copy_from_slice(POQ_ID);
        b[35..37].copy_from_slice(&self.version_major.to_le_bytes());
        b[37..39].copy_from_slice(&self.version_minor.to_le_bytes());
        b[39..43].copy_from_slice(&self.header_bytes.to_le_bytes());
        b[43..51].copy_from_slice(&self.average_interval_s.to_le_bytes());
        b[51..59].copy_from_slice(&self.max_interval_s.to_le_bytes());
        b[59..67].copy_from_slice(&self.interval_deviation_s.to_le_bytes());
        b
    }
}

/// One POQ epoch: one-sigma accuracies of the matching trajectory record.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct PoqRecord {
    pub time_s: f64,
    pub north_sigma_m: f64,
    pub east_sigma_m: f64,
    pub down_sigma_m: f64,
    pub roll_sigma_deg: f64,
    pub pitch_sigma_deg: f64,
    /// The heading's sigma.
    pub yaw_sigma_deg: f64,
    pub pdop: f64,
    pub gps_satellites: u16,
    pub glonass_satellites: u16,
}

impl PoqRecord {
    /// The `f64` fields in file order (see [`POQ_FIELD_NAMES`]).
    pub fn f64_fields(&self) -> [f64; 8] {
        [
            self.time_s,
            self.north_sigma_m,
            self.east_sigma_m,
            self.down_sigma_m,
            self.roll_sigma_deg,
            self.pitch_sigma_deg,
            self.yaw_sigma_deg,
            self.pdop,
        ]
    }

    /// Decodes one record, unchecked.
    pub fn from_le_bytes(b: &[u8; POQ_RECORD_BYTES]) -> Self {
        let f = |i: usize| {
            let mut x = [0u8; 8];
            x.copy_from_slice(&b[8 * i..8 * i + 8]);
            f64::from_le_bytes(x)
        };
        PoqRecord {
            time_s: f(0),
            north_sigma_m: f(1),
            east_sigma_m: f(2),
            down_sigma_m: f(3),
            roll_sigma_deg: f(4),
            pitch_sigma_deg: f(5),
            yaw_sigma_deg: f(6),
            pdop: f(7),
            gps_satellites: u16::from_le_bytes([b[64], b[65]]),
            glonass_satellites: u16::from_le_bytes([b[66], b[67]]),
        }
    }

    /// Encodes one record.
    pub fn to_le_bytes(&self) -> [u8; POQ_RECORD_BYTES] {
        let mut b = [0u8; POQ_RECORD_BYTES];
        for (chunk, v) in b[..64].chunks_exact_mut(8).zip(self.f64_fields()) {
            chunk.copy_from_slice(&v.to_le_bytes());
        }
        b[64..66].copy_from_slice(&self.gps_satellites.to_le_bytes());
        b[66..68].copy_from_slice(&self.glonass_satellites.to_le_bytes());
        b
    }

    /// The SMRMSG record of the same accuracies: position sigmas (m) unchanged, attitude sigmas
    /// from degrees to arc-minutes (yaw as heading), velocity sigmas NaN (a POQ has none; see
    /// the module docs).
    ///
    /// ```
    /// # use lidarmill::formats::poq::PoqRecord;
    /// let r = PoqRecord { time_s: 10.0, roll_sigma_deg: 0.5, ..Default::default() };
    /// let s = r.to_smrmsg();
    /// assert_eq!(s.roll_sigma_arcmin, 30.0);
    /// assert!(s.north_vel_sigma_mps.is_nan());
    /// ```
    pub fn to_smrmsg(&self) -> SmrmsgRecord {
        SmrmsgRecord {
            time_s: self.time_s,
            north_sigma_m: self.north_sigma_m,
            east_sigma_m: self.east_sigma_m,
            down_sigma_m: self.down_sigma_m,
            north_vel_sigma_mps: f64::NAN,
            east_vel_sigma_mps: f64::NAN,
            down_vel_sigma_mps: f64::NAN,
            roll_sigma_arcmin: self.roll_sigma_deg * ARCMIN_PER_DEG,
            pitch_sigma_arcmin: self.pitch_sigma_deg * ARCMIN_PER_DEG,
            heading_sigma_arcmin: self.yaw_sigma_deg * ARCMIN_PER_DEG,
        }
    }
}

/// Whether the bytes a file starts with are the POQ id.
pub fn is_poq(head: &[u8]) -> bool {
    head.starts_with(POQ_ID)
}

/// Streams a POQ file in checked chunks.
pub struct PoqReader<'a> {
    name: String,
    header: PoqHeader,
    blocks: BlockReader<'a>,
    previous_time_s: Option<f64>,
}

impl<'a> PoqReader<'a> {
    /// Opens a file and reads its header; a record area that is not a multiple of 68 bytes is
    /// rejected here, before any record is read.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let file = crate::blobs::input::Input::open(path).map_err(io_error(&name))?;
        let size_bytes = file.len().map_err(io_error(&name))?;
        Self::from_reader(&name, Box::new(file), Some(size_bytes))
    }

    /// Reads from any stream; `total_bytes` is its size when known. `name` is used in messages.
    pub fn from_reader(
        name: &str,
        mut r: Box<dyn Read + Send + 'a>,
        total_bytes: Option<u64>,
    ) -> Result<Self, FormatError> {
        let mut b = [0u8; POQ_HEADER_BYTES];
        let n = read_full(&mut r, &mut b).map_err(io_error(name))?;
        if !is_poq(&b[..n]) {
            let shown: String = b[..n.min(35)]
                .iter()
                .map(|&c| {
                    if c.is_ascii_graphic() || c == b' ' {
                        c as char
                    } else {
                        '.'
                    }
                })
                .collect();
            return Err(invalid(
                name,
                Place::byte(0),
                format!(
                    "{shown:?} is not the POQ id \"RIEGL POSITION&ORIENTATION QUALITY\\0\": not a \
                     RIEGL POQ file"
                ),
            ));
        }
        if n < POQ_HEADER_BYTES {
            return Err(invalid(
                name,
                Place::byte(n as u64),
                format!("the file ends here, inside its {POQ_HEADER_BYTES}-byte header"),
            ));
        }
        let u16_at = |at: usize| u16::from_le_bytes([b[at], b[at + 1]]);
        let f64_at = |at: usize| {
            let mut x = [0u8; 8];
            x.copy_from_slice(&b[at..at + 8]);
            f64::from_le_bytes(x)
        };
        let header = PoqHeader {
            version_major: u16_at(35),
            version_minor: u16_at(37),
            header_bytes: u32::from_le_bytes([b[39], b[40], b[41], b[42]]),
            average_interval_s: f64_at(43),
            max_interval_s: f64_at(51),
            interval_deviation_s: f64_at(59),
        };
        if (header.version_major, header.version_minor) != (1, 1) {
            return Err(invalid(
                name,
                Place::byte_field(35, "version"),
                format!(
                    "version {}.{} is not read (only 1.1, of 68-byte records)",
                    header.version_major, header.version_minor
                ),
            ));
        }
        if (header.header_bytes as usize) < POQ_HEADER_BYTES {
            return Err(FormatError::OutOfRange {
                file: name.to_string(),
                place: Place::byte_field(39, "header_bytes"),
                value: f64::from(header.header_bytes),
                allowed: format!("[{POQ_HEADER_BYTES}, inf) bytes"),
            });
        }
        for (at, field, value) in [
            (43, "average_interval_s", header.average_interval_s),
            (51, "max_interval_s", header.max_interval_s),
            (59, "interval_deviation_s", header.interval_deviation_s),
        ] {
            if !value.is_finite() {
                return Err(FormatError::NonFinite {
                    file: name.to_string(),
                    place: Place::byte_field(at, field),
                    value,
                });
            }
        }
        let extra_bytes = u64::from(header.header_bytes) - POQ_HEADER_BYTES as u64;
        if extra_bytes > 0 {
            let skipped = std::io::copy(&mut r.by_ref().take(extra_bytes), &mut std::io::sink())
                .map_err(io_error(name))?;
            if skipped < extra_bytes {
                return Err(invalid(
                    name,
                    Place::byte(POQ_HEADER_BYTES as u64 + skipped),
                    format!(
                        "the file ends here, inside its {}-byte header",
                        header.header_bytes
                    ),
                ));
            }
        }
        Ok(PoqReader {
            name: name.to_string(),
            header,
            blocks: BlockReader::new(
                name,
                r,
                POQ_RECORD_BYTES,
                u64::from(header.header_bytes),
                total_bytes,
            )?,
            previous_time_s: None,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn header(&self) -> &PoqHeader {
        &self.header
    }

    /// Number of records, when the size is known.
    pub fn record_count(&self) -> Option<u64> {
        self.blocks.record_count
    }

    /// Clears `out` and fills it with up to `max` checked records (fewer only at the end of the
    /// file); returns how many, 0 at the end.
    pub fn read_chunk(
        &mut self,
        out: &mut Vec<PoqRecord>,
        max: usize,
    ) -> Result<usize, FormatError> {
        out.clear();
        while out.len() < max {
            let (offset_bytes, bytes) = self.blocks.next_block(max - out.len())?;
            if bytes.is_empty() {
                break;
            }
            let (records, _) = bytes.as_chunks::<POQ_RECORD_BYTES>();
            for (i, record) in records.iter().enumerate() {
                let r = PoqRecord::from_le_bytes(record);
                let record_offset_bytes = offset_bytes + (i * POQ_RECORD_BYTES) as u64;
                check_record(
                    &self.name,
                    record_offset_bytes,
                    &r,
                    &mut self.previous_time_s,
                )?;
                out.push(r);
            }
        }
        Ok(out.len())
    }
}

/// Finite values, sigmas and PDOP not negative, times strictly increasing.
fn check_record(
    file: &str,
    offset_bytes: u64,
    r: &PoqRecord,
    previous_time_s: &mut Option<f64>,
) -> Result<(), FormatError> {
    for (i, (value, field)) in r.f64_fields().into_iter().zip(POQ_FIELD_NAMES).enumerate() {
        if !value.is_finite() {
            return Err(FormatError::NonFinite {
                file: file.to_string(),
                place: Place::byte_field(offset_bytes, field),
                value,
            });
        }
        if i > 0 && value < 0.0 {
            return Err(FormatError::OutOfRange {
                file: file.to_string(),
                place: Place::byte_field(offset_bytes, field),
                value,
                allowed: "[0, inf) (a sigma or a PDOP is never negative)".to_string(),
            });
        }
    }
    if let Some(previous) = *previous_time_s
        && r.time_s <= previous
    {
        return Err(FormatError::TimeNotIncreasing {
            file: file.to_string(),
            place: Place::byte(offset_bytes),
            time_s: r.time_s,
            previous_time_s: previous,
        });
    }
    *previous_time_s = Some(r.time_s);
    Ok(())
}

/// Reads and checks a whole POQ file.
pub fn read_poq(path: &Path) -> Result<(PoqHeader, Vec<PoqRecord>), FormatError> {
    let mut reader = PoqReader::open(path)?;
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
    Ok((*reader.header(), all))
}

/// Encodes a POQ file to any writer, unchecked (for tests and conversions).
pub fn write_poq_to<W: Write>(
    mut w: W,
    header: &PoqHeader,
    records: &[PoqRecord],
) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(POQ_HEADER_BYTES + records.len() * POQ_RECORD_BYTES);
    buf.extend_from_slice(&header.to_le_bytes());
    for r in records {
        buf.extend_from_slice(&r.to_le_bytes());
    }
    w.write_all(&buf)?;
    w.flush()
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{temp_file, test_data};
    use super::*;
    use crate::formats::sensor::ErrorBudget;
    use crate::report::tpu::{SmrmsgTable, TpuSigmas};

    fn record_at(time_s: f64) -> PoqRecord {
        PoqRecord {
            time_s,
            north_sigma_m: 0.05,
            east_sigma_m: 0.05,
            down_sigma_m: 0.08,
            roll_sigma_deg: 0.005,
            pitch_sigma_deg: 0.005,
            yaw_sigma_deg: 0.02,
            pdop: 1.6,
            gps_satellites: 9,
            glonass_satellites: 6,
        }
    }

    fn poq_bytes(header: &PoqHeader, records: &[PoqRecord]) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_poq_to(&mut bytes, header, records).unwrap();
        bytes
    }

    fn error_of(bytes: &[u8]) -> String {
        let path = temp_file("bad.poq", bytes);
        let result = read_poq(&path);
        std::fs::remove_file(&path).unwrap();
        match result {
            Ok((_, records)) => panic!("accepted {} records", records.len()),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn the_real_poq_reads_with_its_published_values() {
        let path = test_data("poq/sbet_mission_1.poq");
        assert_eq!(PoqReader::open(&path).unwrap().record_count(), Some(5572));
        let (header, records) = read_poq(&path).unwrap();
        assert_eq!((header.version_major, header.version_minor), (1, 1));
        assert_eq!(header.header_bytes, 67);
        assert_eq!(header.average_interval_s, 1.0);
        assert!((header.max_interval_s - 1.0).abs() < 1e-6);
        assert_eq!(records.len(), 5572);
        assert_eq!(records[0].time_s, 53810.0);
        assert_eq!(records[records.len() - 1].time_s, 59381.0);
        // the README prints 4 significant digits: agree to half a unit of the last one
        let r = &records[0];
        for (actual, expected, what) in [
            (r.north_sigma_m, 0.08436, "north"),
            (r.east_sigma_m, 0.09287, "east"),
            (r.down_sigma_m, 0.16836, "down"),
            (r.roll_sigma_deg, 0.006702, "roll"),
            (r.pitch_sigma_deg, 0.006690, "pitch"),
            (r.yaw_sigma_deg, 0.033170, "yaw"),
        ] {
            assert!(
                (actual - expected).abs() <= 5e-6,
                "{what}: {actual} vs {expected}"
            );
        }
        // 1 Hz throughout, to the header's largest interval
        assert!(
            records
                .windows(2)
                .all(|w| (w[1].time_s - w[0].time_s - 1.0).abs() < 1e-6)
        );
    }

    #[test]
    fn poq_sigmas_become_smrmsg_arc_minutes_and_unknown_velocity_sigmas() {
        let (_, records) = read_poq(&test_data("poq/sbet_mission_1.poq")).unwrap();
        let s = records[0].to_smrmsg();
        assert_eq!(s.time_s, 53810.0);
        assert_eq!(s.north_sigma_m, records[0].north_sigma_m);
        assert!((s.roll_sigma_arcmin - 0.006702 * 60.0).abs() < 5e-6 * 60.0);
        assert!((s.heading_sigma_arcmin - 0.033170 * 60.0).abs() < 5e-6 * 60.0);
        assert!(s.north_vel_sigma_mps.is_nan() && s.down_vel_sigma_mps.is_nan());
    }

    #[test]
    fn the_accuracy_report_takes_the_poq_sigmas_and_never_a_velocity_sigma() {
        let (_, records) = read_poq(&test_data("poq/sbet_mission_1.poq")).unwrap();
        let table = SmrmsgTable::new(records.iter().map(PoqRecord::to_smrmsg).collect());
        // halfway between records 0 and 1
        let Some(at) = table.at(53810.5) else {
            panic!("no sigma at 53810.5 s");
        };
        let sigmas = TpuSigmas::from_budget(&ErrorBudget::default(), None).with_smrmsg(&at);
        let mid = |a: f64, b: f64| 0.5 * (a + b);
        let (r0, r1) = (&records[0], &records[1]);
        assert!((sigmas.north_m - mid(r0.north_sigma_m, r1.north_sigma_m)).abs() < 1e-12);
        assert!((sigmas.down_m - mid(r0.down_sigma_m, r1.down_sigma_m)).abs() < 1e-12);
        let roll_rad = mid(r0.roll_sigma_deg, r1.roll_sigma_deg).to_radians();
        let heading_rad = mid(r0.yaw_sigma_deg, r1.yaw_sigma_deg).to_radians();
        assert!((sigmas.roll_rad - roll_rad).abs() < 1e-15);
        assert!((sigmas.heading_rad - heading_rad).abs() < 1e-15);
        let all = [
            sigmas.north_m,
            sigmas.east_m,
            sigmas.down_m,
            sigmas.roll_rad,
            sigmas.pitch_rad,
            sigmas.heading_rad,
        ];
        assert!(all.iter().all(|v| v.is_finite()), "{sigmas:?}");
    }

    #[test]
    fn written_records_read_back_bit_exact() {
        let records: Vec<PoqRecord> = (0..300).map(|i| record_at(1000.0 + i as f64)).collect();
        let path = temp_file("roundtrip.poq", &poq_bytes(&PoqHeader::default(), &records));
        let (header, back) = read_poq(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(header, PoqHeader::default());
        assert_eq!(back, records);
    }

    #[test]
    fn a_longer_header_is_skipped_to_its_stated_size() {
        let header = PoqHeader {
            header_bytes: 80,
            ..Default::default()
        };
        let mut bytes = header.to_le_bytes().to_vec();
        bytes.extend_from_slice(&[0xAA; 13]);
        bytes.extend_from_slice(&record_at(5.0).to_le_bytes());
        let path = temp_file("long-header.poq", &bytes);
        let (_, back) = read_poq(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back, vec![record_at(5.0)]);
    }

    #[test]
    fn a_file_without_the_poq_id_is_refused_at_byte_0() {
        let message = error_of(b"RIEGL POSITION&ORIENTATION FILE\0\0\0\0\0\0\0");
        assert!(
            message.ends_with(
                ": byte 0: \"RIEGL POSITION&ORIENTATION FILE....\" is not the POQ id \
                 \"RIEGL POSITION&ORIENTATION QUALITY\\0\": not a RIEGL POQ file"
            ),
            "{message}"
        );
    }

    #[test]
    fn another_version_is_refused_naming_it() {
        let header = PoqHeader {
            version_minor: 0,
            ..Default::default()
        };
        let message = error_of(&poq_bytes(&header, &[record_at(1.0)]));
        assert!(
            message.ends_with(
                ": byte 35, version: version 1.0 is not read (only 1.1, of 68-byte records)"
            ),
            "{message}"
        );
    }

    #[test]
    fn a_truncated_poq_is_rejected_with_the_partial_record_offset() {
        let mut bytes = std::fs::read(test_data("poq/sbet_mission_1.poq")).unwrap();
        bytes.truncate(67 + 68 * 2 + 10);
        let message = error_of(&bytes);
        assert!(
            message.ends_with(
                ": record area 146 bytes is not a multiple of the 68-byte record (trailing 10 bytes at byte 203)"
            ),
            "{message}"
        );
    }

    #[test]
    fn a_negative_sigma_is_rejected_naming_the_field_and_the_record_offset() {
        let mut bad = record_at(2.0);
        bad.yaw_sigma_deg = -0.01;
        let message = error_of(&poq_bytes(&PoqHeader::default(), &[record_at(1.0), bad]));
        assert!(
            message.ends_with(
                ": byte 135, yaw_sigma_deg: -0.01 is outside [0, inf) (a sigma or a PDOP is never negative)"
            ),
            "{message}"
        );
    }

    #[test]
    fn a_nan_and_a_repeated_time_are_rejected_at_their_records() {
        let mut bad = record_at(2.0);
        bad.pdop = f64::NAN;
        let message = error_of(&poq_bytes(&PoqHeader::default(), &[record_at(1.0), bad]));
        assert!(
            message.ends_with(": byte 135, pdop: NaN is not a finite number"),
            "{message}"
        );
        let message = error_of(&poq_bytes(
            &PoqHeader::default(),
            &[record_at(1.0), record_at(1.0)],
        ));
        assert!(
            message.ends_with(": byte 135: time 1 s is not after the previous record's time 1 s"),
            "{message}"
        );
    }

    #[test]
    fn a_poq_reader_can_move_to_another_thread() {
        fn assert_send<T: Send>() {}
        assert_send::<PoqReader>();
    }
}
