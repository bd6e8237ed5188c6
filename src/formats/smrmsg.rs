//! Applanix SMRMSG files, the accuracy companion of an SBET (FORMATS.md section 3).
//!
//! Headerless; one 80-byte record per epoch of 10 little-endian `f64`, in this order:
//!
//! | # | field | unit |
//! |---|---|---|
//! | 0 | time, GPS seconds of week | s |
//! | 1..4 | north, east, down position sigma | m |
//! | 4..7 | north, east, down velocity sigma | m/s |
//! | 7..10 | roll, pitch, heading sigma | arc-minutes |
//!
//! A file is rejected, naming the file and the byte offset, when its size is not a multiple of
//! 80 bytes, when a value is not finite, when a sigma is negative, or when the times are not
//! strictly increasing.

use std::io::Write;
use std::path::Path;

use super::records::{
    F64Record, RecordReader, RecordWriter, f64_array, read_records, write_records_to,
};
use super::{FormatError, Place, f64s_from_le, f64s_to_le};

/// Bytes per SMRMSG record: 10 `f64`.
pub const SMRMSG_RECORD_BYTES: usize = 80;

/// Number of `f64` fields per record.
pub const SMRMSG_FIELD_COUNT: usize = 10;

/// The fields' names, in file order, as used in error messages.
pub const SMRMSG_FIELD_NAMES: [&str; SMRMSG_FIELD_COUNT] = [
    "time_s",
    "north_sigma_m",
    "east_sigma_m",
    "down_sigma_m",
    "north_vel_sigma_mps",
    "east_vel_sigma_mps",
    "down_vel_sigma_mps",
    "roll_sigma_arcmin",
    "pitch_sigma_arcmin",
    "heading_sigma_arcmin",
];

/// One SMRMSG epoch: one-sigma accuracies of the matching SBET solution.
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize)]
pub struct SmrmsgRecord {
    pub time_s: f64,
    pub north_sigma_m: f64,
    pub east_sigma_m: f64,
    pub down_sigma_m: f64,
    pub north_vel_sigma_mps: f64,
    pub east_vel_sigma_mps: f64,
    pub down_vel_sigma_mps: f64,
    pub roll_sigma_arcmin: f64,
    pub pitch_sigma_arcmin: f64,
    pub heading_sigma_arcmin: f64,
}

impl SmrmsgRecord {
    /// Roll, pitch and heading sigmas in radians.
    pub fn attitude_sigmas_rad(&self) -> [f64; 3] {
        [
            self.roll_sigma_arcmin,
            self.pitch_sigma_arcmin,
            self.heading_sigma_arcmin,
        ]
        .map(|a| (a / 60.0).to_radians())
    }

    /// The fields in file order (see [`SMRMSG_FIELD_NAMES`]).
    pub fn to_array(&self) -> [f64; SMRMSG_FIELD_COUNT] {
        [
            self.time_s,
            self.north_sigma_m,
            self.east_sigma_m,
            self.down_sigma_m,
            self.north_vel_sigma_mps,
            self.east_vel_sigma_mps,
            self.down_vel_sigma_mps,
            self.roll_sigma_arcmin,
            self.pitch_sigma_arcmin,
            self.heading_sigma_arcmin,
        ]
    }

    /// The record with the fields in file order.
    pub fn from_array(v: [f64; SMRMSG_FIELD_COUNT]) -> Self {
        let [
            time_s,
            north_sigma_m,
            east_sigma_m,
            down_sigma_m,
            north_vel_sigma_mps,
            east_vel_sigma_mps,
            down_vel_sigma_mps,
            roll_sigma_arcmin,
            pitch_sigma_arcmin,
            heading_sigma_arcmin,
        ] = v;
        SmrmsgRecord {
            time_s,
            north_sigma_m,
            east_sigma_m,
            down_sigma_m,
            north_vel_sigma_mps,
            east_vel_sigma_mps,
            down_vel_sigma_mps,
            roll_sigma_arcmin,
            pitch_sigma_arcmin,
            heading_sigma_arcmin,
        }
    }

    /// Decodes one record, unchecked.
    pub fn from_le_bytes(bytes: &[u8; SMRMSG_RECORD_BYTES]) -> Self {
        Self::from_array(f64s_from_le(bytes))
    }

    /// Encodes one record.
    pub fn to_le_bytes(&self) -> [u8; SMRMSG_RECORD_BYTES] {
        f64s_to_le(&self.to_array())
    }
}

impl F64Record for SmrmsgRecord {
    const FIELDS: usize = SMRMSG_FIELD_COUNT;
    const FIELD_NAMES: &'static [&'static str] = &SMRMSG_FIELD_NAMES;

    fn from_le_slice(bytes: &[u8]) -> Self {
        Self::from_array(f64_array(bytes))
    }

    fn append_le(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }

    fn field(&self, i: usize) -> f64 {
        self.to_array()[i]
    }

    /// A sigma is never negative.
    fn check(&self, file: &str, offset_bytes: u64) -> Result<(), FormatError> {
        for (value, field) in self.to_array().into_iter().zip(SMRMSG_FIELD_NAMES).skip(1) {
            if value < 0.0 {
                return Err(FormatError::OutOfRange {
                    file: file.to_string(),
                    place: Place::byte_field(offset_bytes, field),
                    value,
                    allowed: "[0, inf) (a sigma is never negative)".to_string(),
                });
            }
        }
        Ok(())
    }
}

/// Streams an SMRMSG file in checked chunks, like [`super::sbet::SbetReader`].
pub type SmrmsgReader<'a> = RecordReader<'a, SmrmsgRecord>;

/// Writes an SMRMSG file as `<path>.partial`, renamed by `finish`; records are checked with the
/// reader's rules.
pub type SmrmsgWriter = RecordWriter<SmrmsgRecord>;

/// Reads and checks a whole SMRMSG file.
pub fn read_smrmsg(path: &Path) -> Result<Vec<SmrmsgRecord>, FormatError> {
    read_records(path)
}

/// Encodes records as SMRMSG to any writer, unchecked (for tests and uploads).
pub fn write_smrmsg_to<W: Write>(w: W, records: &[SmrmsgRecord]) -> std::io::Result<()> {
    write_records_to(w, records)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{temp_file, temp_path, test_data};
    use super::*;

    fn record_at(time_s: f64) -> SmrmsgRecord {
        SmrmsgRecord::from_array([time_s, 0.05, 0.05, 0.07, 0.006, 0.008, 0.008, 0.2, 0.2, 3.0])
    }

    fn error_of(bytes: &[u8]) -> String {
        let path = temp_file("bad.smrmsg", bytes);
        let result = read_smrmsg(&path);
        std::fs::remove_file(&path).unwrap();
        match result {
            Ok(records) => panic!("accepted {} records", records.len()),
            Err(e) => e.to_string(),
        }
    }

    fn smrmsg_bytes(records: &[SmrmsgRecord]) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_smrmsg_to(&mut bytes, records).unwrap();
        bytes
    }

    #[test]
    fn the_real_smrmsg_reads_with_its_published_values() {
        let path = test_data("smrmsg/smrmsg.smrmsg");
        assert_eq!(
            SmrmsgReader::open(&path).unwrap().record_count(),
            Some(21902)
        );
        let records = read_smrmsg(&path).unwrap();
        assert_eq!(records.len(), 21902);
        // The README prints 6 to 7 significant digits: agree to half a unit of the last one.
        let expected = [
            536258.0, 0.0562790, 0.0577913, 0.0707736, 0.00664246, 0.00803436, 0.00813062,
            0.236985, 0.239420, 3.010802,
        ];
        for ((actual, expected), field) in records[0]
            .to_array()
            .into_iter()
            .zip(expected)
            .zip(SMRMSG_FIELD_NAMES)
        {
            assert!(
                (actual - expected).abs() <= 5e-7,
                "{field}: {actual} vs {expected}"
            );
        }
        assert_eq!(records[records.len() - 1].time_s, 558159.0);
    }

    #[test]
    fn a_truncated_smrmsg_is_rejected_with_the_partial_record_offset() {
        let mut bytes = std::fs::read(test_data("smrmsg/smrmsg.smrmsg")).unwrap();
        bytes.truncate(80 * 3 + 17);
        let message = error_of(&bytes);
        assert!(
            message.ends_with(
                ": size 257 bytes is not a multiple of the 80-byte record (trailing 17 bytes at byte 240)"
            ),
            "{message}"
        );
    }

    #[test]
    fn a_negative_sigma_is_rejected_naming_the_field_and_the_record_offset() {
        let mut bad = record_at(2.0);
        bad.down_sigma_m = -0.01;
        let message = error_of(&smrmsg_bytes(&[record_at(1.0), bad]));
        assert!(
            message.contains(": byte 80, down_sigma_m: -0.01 is outside [0, inf)"),
            "{message}"
        );
    }

    #[test]
    fn an_infinite_sigma_is_rejected() {
        let mut bad = record_at(1.0);
        bad.heading_sigma_arcmin = f64::INFINITY;
        let message = error_of(&smrmsg_bytes(&[bad]));
        assert!(
            message.ends_with(": byte 0, heading_sigma_arcmin: inf is not a finite number"),
            "{message}"
        );
    }

    #[test]
    fn times_not_increasing_are_rejected() {
        let message = error_of(&smrmsg_bytes(&[record_at(5.0), record_at(5.0)]));
        assert!(
            message.contains(": byte 80: time 5 s is not after"),
            "{message}"
        );
    }

    #[test]
    fn written_records_read_back_bit_exact() {
        let records: Vec<SmrmsgRecord> = (0..300).map(|i| record_at(i as f64 * 0.3)).collect();
        let path = temp_path("roundtrip.smrmsg");
        let mut writer = SmrmsgWriter::create(&path).unwrap();
        writer.write(&records).unwrap();
        assert_eq!(writer.finish().unwrap(), 300);
        let back = read_smrmsg(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back, records);
    }
}
