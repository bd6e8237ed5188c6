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

use std::fs::File;
use std::io::{Read, Write};
use std::path::Path;

use super::{
    BlockReader, FormatError, PartialFile, Place, display_name, f64s_from_le, f64s_to_le, io_error,
};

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
#[derive(Clone, Copy, Debug, PartialEq, Default)]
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

/// The per-record rules, carrying the previous time across chunks.
#[derive(Default)]
struct SmrmsgChecker {
    previous_time_s: Option<f64>,
}

impl SmrmsgChecker {
    fn check(
        &mut self,
        file: &str,
        offset_bytes: u64,
        r: &SmrmsgRecord,
    ) -> Result<(), FormatError> {
        let values = r.to_array();
        for (value, field) in values.into_iter().zip(SMRMSG_FIELD_NAMES) {
            if !value.is_finite() {
                return Err(FormatError::NonFinite {
                    file: file.to_string(),
                    place: Place::byte_field(offset_bytes, field),
                    value,
                });
            }
        }
        for (value, field) in values.into_iter().zip(SMRMSG_FIELD_NAMES).skip(1) {
            if value < 0.0 {
                return Err(FormatError::OutOfRange {
                    file: file.to_string(),
                    place: Place::byte_field(offset_bytes, field),
                    value,
                    allowed: "[0, inf) (a sigma is never negative)".to_string(),
                });
            }
        }
        if let Some(previous_time_s) = self.previous_time_s
            && r.time_s <= previous_time_s
        {
            return Err(FormatError::TimeNotIncreasing {
                file: file.to_string(),
                place: Place::byte(offset_bytes),
                time_s: r.time_s,
                previous_time_s,
            });
        }
        self.previous_time_s = Some(r.time_s);
        Ok(())
    }
}

/// Streams an SMRMSG file in checked chunks, like [`super::sbet::SbetReader`].
pub struct SmrmsgReader {
    name: String,
    blocks: BlockReader,
    checker: SmrmsgChecker,
}

impl SmrmsgReader {
    /// Opens a file; rejects a size that is not a multiple of 80 bytes before reading.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let file = File::open(path).map_err(io_error(&name))?;
        let size_bytes = file.metadata().map_err(io_error(&name))?.len();
        Self::from_reader(&name, Box::new(file), Some(size_bytes))
    }

    /// Reads from any stream; `total_bytes` is its size when known. `name` is used in messages.
    pub fn from_reader(
        name: &str,
        r: Box<dyn Read + Send>,
        total_bytes: Option<u64>,
    ) -> Result<Self, FormatError> {
        Ok(SmrmsgReader {
            name: name.to_string(),
            blocks: BlockReader::new(name, r, SMRMSG_RECORD_BYTES, 0, total_bytes)?,
            checker: SmrmsgChecker::default(),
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
    pub fn read_chunk(
        &mut self,
        out: &mut Vec<SmrmsgRecord>,
        max: usize,
    ) -> Result<usize, FormatError> {
        out.clear();
        while out.len() < max {
            let (offset_bytes, bytes) = self.blocks.next_block(max - out.len())?;
            if bytes.is_empty() {
                break;
            }
            let (records, _) = bytes.as_chunks::<SMRMSG_RECORD_BYTES>();
            for (i, bytes) in records.iter().enumerate() {
                let record = SmrmsgRecord::from_le_bytes(bytes);
                let record_offset_bytes = offset_bytes + (i * SMRMSG_RECORD_BYTES) as u64;
                self.checker
                    .check(&self.name, record_offset_bytes, &record)?;
                out.push(record);
            }
        }
        Ok(out.len())
    }
}

/// Reads and checks a whole SMRMSG file.
pub fn read_smrmsg(path: &Path) -> Result<Vec<SmrmsgRecord>, FormatError> {
    let mut reader = SmrmsgReader::open(path)?;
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

/// Writes an SMRMSG file as `<path>.partial`, renamed to `<path>` by [`SmrmsgWriter::finish`].
/// Records are checked with the reader's rules.
pub struct SmrmsgWriter {
    file: PartialFile,
    checker: SmrmsgChecker,
    buf: Vec<u8>,
    records_written: u64,
}

impl SmrmsgWriter {
    pub fn create(path: &Path) -> Result<Self, FormatError> {
        Ok(SmrmsgWriter {
            file: PartialFile::create(path)?,
            checker: SmrmsgChecker::default(),
            buf: Vec::new(),
            records_written: 0,
        })
    }

    /// Checks and appends a block of records, in one write call.
    pub fn write(&mut self, records: &[SmrmsgRecord]) -> Result<(), FormatError> {
        self.buf.clear();
        self.buf.reserve(records.len() * SMRMSG_RECORD_BYTES);
        for (i, r) in records.iter().enumerate() {
            let offset_bytes = (self.records_written + i as u64) * SMRMSG_RECORD_BYTES as u64;
            self.checker.check(&self.file.name, offset_bytes, r)?;
            self.buf.extend_from_slice(&r.to_le_bytes());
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

/// Encodes records as SMRMSG to any writer, unchecked (for tests and uploads).
pub fn write_smrmsg_to<W: Write>(mut w: W, records: &[SmrmsgRecord]) -> std::io::Result<()> {
    for block in records.chunks(1 << 14) {
        let mut buf = Vec::with_capacity(block.len() * SMRMSG_RECORD_BYTES);
        for r in block {
            buf.extend_from_slice(&r.to_le_bytes());
        }
        w.write_all(&buf)?;
    }
    w.flush()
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
