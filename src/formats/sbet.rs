//! Applanix SBET trajectory files (smoothed best estimate of trajectory), FORMATS.md section 3.
//!
//! Headerless; one 136-byte record per epoch of 17 little-endian `f64`, in this order:
//!
//! | # | field | unit |
//! |---|---|---|
//! | 0 | time, GPS seconds of week | s |
//! | 1, 2 | geodetic latitude, longitude (WGS84) | rad |
//! | 3 | ellipsoidal height | m |
//! | 4..7 | x, y, z velocity (north, east, down in the wander frame) | m/s |
//! | 7, 8 | roll, pitch | rad |
//! | 9 | platform heading (from the wander-azimuth x axis) | rad |
//! | 10 | wander angle | rad |
//! | 11..14 | x, y, z body acceleration | m/s^2 |
//! | 14..17 | x, y, z body angular rate | rad/s |
//!
//! True heading is `platform_heading - wander` ([`SbetRecord::true_heading_rad`]).
//!
//! A file is rejected, naming the file and the byte offset, when its size is not a multiple of
//! 136 bytes, when a value is not finite, when a latitude is outside [-pi/2, pi/2] or a longitude
//! outside [-2 pi, 2 pi], or when the times are not strictly increasing.

use std::f64::consts::{FRAC_PI_2, PI};
use std::io::Write;
use std::path::Path;

use super::records::{
    F64Record, RecordReader, RecordWriter, f64_array, read_records, write_records_to,
};
use super::{FormatError, Place, f64s_from_le, f64s_to_le};

/// Bytes per SBET record: 17 `f64`.
pub const SBET_RECORD_BYTES: usize = 136;

/// Number of `f64` fields per record.
pub const SBET_FIELD_COUNT: usize = 17;

/// The fields' names, in file order, as used in error messages.
pub const SBET_FIELD_NAMES: [&str; SBET_FIELD_COUNT] = [
    "time_s",
    "lat_rad",
    "lon_rad",
    "alt_m",
    "vel_x_mps",
    "vel_y_mps",
    "vel_z_mps",
    "roll_rad",
    "pitch_rad",
    "platform_heading_rad",
    "wander_rad",
    "acc_x_mps2",
    "acc_y_mps2",
    "acc_z_mps2",
    "rate_x_radps",
    "rate_y_radps",
    "rate_z_radps",
];

/// One SBET epoch. `alt_m` is the WGS84 ellipsoidal height.
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize)]
pub struct SbetRecord {
    pub time_s: f64,
    pub lat_rad: f64,
    pub lon_rad: f64,
    pub alt_m: f64,
    pub vel_x_mps: f64,
    pub vel_y_mps: f64,
    pub vel_z_mps: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub platform_heading_rad: f64,
    pub wander_rad: f64,
    pub acc_x_mps2: f64,
    pub acc_y_mps2: f64,
    pub acc_z_mps2: f64,
    pub rate_x_radps: f64,
    pub rate_y_radps: f64,
    pub rate_z_radps: f64,
}

impl SbetRecord {
    /// The fields in file order (see [`SBET_FIELD_NAMES`]).
    pub fn to_array(&self) -> [f64; SBET_FIELD_COUNT] {
        [
            self.time_s,
            self.lat_rad,
            self.lon_rad,
            self.alt_m,
            self.vel_x_mps,
            self.vel_y_mps,
            self.vel_z_mps,
            self.roll_rad,
            self.pitch_rad,
            self.platform_heading_rad,
            self.wander_rad,
            self.acc_x_mps2,
            self.acc_y_mps2,
            self.acc_z_mps2,
            self.rate_x_radps,
            self.rate_y_radps,
            self.rate_z_radps,
        ]
    }

    /// The record with the fields in file order.
    pub fn from_array(v: [f64; SBET_FIELD_COUNT]) -> Self {
        let [
            time_s,
            lat_rad,
            lon_rad,
            alt_m,
            vel_x_mps,
            vel_y_mps,
            vel_z_mps,
            roll_rad,
            pitch_rad,
            platform_heading_rad,
            wander_rad,
            acc_x_mps2,
            acc_y_mps2,
            acc_z_mps2,
            rate_x_radps,
            rate_y_radps,
            rate_z_radps,
        ] = v;
        SbetRecord {
            time_s,
            lat_rad,
            lon_rad,
            alt_m,
            vel_x_mps,
            vel_y_mps,
            vel_z_mps,
            roll_rad,
            pitch_rad,
            platform_heading_rad,
            wander_rad,
            acc_x_mps2,
            acc_y_mps2,
            acc_z_mps2,
            rate_x_radps,
            rate_y_radps,
            rate_z_radps,
        }
    }

    /// Decodes one record, unchecked.
    pub fn from_le_bytes(bytes: &[u8; SBET_RECORD_BYTES]) -> Self {
        Self::from_array(f64s_from_le(bytes))
    }

    /// Encodes one record.
    pub fn to_le_bytes(&self) -> [u8; SBET_RECORD_BYTES] {
        f64s_to_le(&self.to_array())
    }

    /// True heading (rad, clockwise from north): platform heading minus wander angle.
    ///
    /// ```
    /// # use lidarmill::formats::sbet::SbetRecord;
    /// let r = SbetRecord { platform_heading_rad: 1.0, wander_rad: 0.25, ..Default::default() };
    /// assert_eq!(r.true_heading_rad(), 0.75);
    /// ```
    pub fn true_heading_rad(&self) -> f64 {
        self.platform_heading_rad - self.wander_rad
    }
}

impl F64Record for SbetRecord {
    const FIELDS: usize = SBET_FIELD_COUNT;
    const FIELD_NAMES: &'static [&'static str] = &SBET_FIELD_NAMES;

    fn from_le_slice(bytes: &[u8]) -> Self {
        Self::from_array(f64_array(bytes))
    }

    fn append_le(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }

    fn field(&self, i: usize) -> f64 {
        self.to_array()[i]
    }

    /// Latitude within +-pi/2, longitude within +-2 pi.
    fn check(&self, file: &str, offset_bytes: u64) -> Result<(), FormatError> {
        if self.lat_rad.abs() > FRAC_PI_2 {
            return Err(FormatError::OutOfRange {
                file: file.to_string(),
                place: Place::byte_field(offset_bytes, "lat_rad"),
                value: self.lat_rad,
                allowed: "[-pi/2, pi/2] rad".to_string(),
            });
        }
        if self.lon_rad.abs() > 2.0 * PI {
            return Err(FormatError::OutOfRange {
                file: file.to_string(),
                place: Place::byte_field(offset_bytes, "lon_rad"),
                value: self.lon_rad,
                allowed: "[-2*pi, 2*pi] rad".to_string(),
            });
        }
        Ok(())
    }
}

/// Streams an SBET file in checked chunks.
///
/// ```no_run
/// # use lidarmill::formats::sbet::SbetReader;
/// let mut reader = SbetReader::open("flight.sbet".as_ref())?;
/// let mut chunk = Vec::new();
/// while reader.read_chunk(&mut chunk, 100_000)? > 0 {
///     // use chunk
/// }
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub type SbetReader<'a> = RecordReader<'a, SbetRecord>;

/// Writes an SBET file as `<path>.partial`, renamed by `finish`; records are checked with the
/// reader's rules.
pub type SbetWriter = RecordWriter<SbetRecord>;

/// Reads and checks a whole SBET file.
pub fn read_sbet(path: &Path) -> Result<Vec<SbetRecord>, FormatError> {
    read_records(path)
}

/// Encodes records as SBET to any writer, unchecked (for tests and uploads).
pub fn write_sbet_to<W: Write>(w: W, records: &[SbetRecord]) -> std::io::Result<()> {
    write_records_to(w, records)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{temp_file, temp_path, test_data};
    use super::*;

    fn assert_close(actual: f64, expected: f64, tolerance: f64, what: &str) {
        assert!(
            (actual - expected).abs() <= tolerance,
            "{what}: {actual} vs {expected} (tolerance {tolerance})"
        );
    }

    /// A valid record at `time_s`, near the real file's position.
    fn record_at(time_s: f64) -> SbetRecord {
        SbetRecord {
            time_s,
            lat_rad: 0.568,
            lon_rad: -2.04,
            alt_m: 107.7,
            ..Default::default()
        }
    }

    fn sbet_bytes(records: &[SbetRecord]) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_sbet_to(&mut bytes, records).unwrap();
        bytes
    }

    fn error_of(bytes: &[u8]) -> String {
        let path = temp_file("bad.sbet", bytes);
        let result = read_sbet(&path);
        std::fs::remove_file(&path).unwrap();
        match result {
            Ok(records) => panic!("accepted {} records", records.len()),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn the_real_two_point_sbet_reads_with_its_published_values() {
        let records = read_sbet(&test_data("sbet/2-points.sbet")).unwrap();
        assert_eq!(records.len(), 2);
        let r = &records[0];
        assert_close(r.time_s, 151631.002836071, 1e-9, "time_s");
        assert_close(r.lat_rad, 0.5680211852972264, 1e-15, "lat_rad");
        assert_close(r.lon_rad, -2.04165439230394, 1e-15, "lon_rad");
        assert_close(r.alt_m, 107.715295330, 1e-9, "alt_m");
        assert_close(r.roll_rad.to_degrees(), -1.611964, 1e-6, "roll");
        assert_close(r.pitch_rad.to_degrees(), -1.392233, 1e-6, "pitch");
        assert_close(
            r.platform_heading_rad.to_degrees(),
            174.567247,
            1e-6,
            "platform heading",
        );
        assert_close(r.wander_rad.to_degrees(), -1.259599, 1e-6, "wander");
        assert_close(records[1].time_s, 151631.007831864, 1e-9, "time_s");
        assert_close(records[1].alt_m, 107.715142436, 1e-9, "alt_m");
    }

    #[test]
    fn the_record_count_comes_from_the_size() {
        let reader = SbetReader::open(&test_data("sbet/2-points.sbet")).unwrap();
        assert_eq!(reader.record_count(), Some(2));
    }

    #[test]
    fn the_truncated_real_sbet_is_rejected_with_its_size_and_the_partial_record_offset() {
        let path = test_data("sbet/badfile.sbet");
        let e = SbetReader::open(&path).err().unwrap();
        let message = e.to_string();
        assert_eq!(
            message,
            format!(
                "{}: size 271 bytes is not a multiple of the 136-byte record (trailing 135 bytes at byte 136)",
                path.display()
            )
        );
        assert!(matches!(
            e,
            FormatError::PartialRecord {
                offset_bytes: 136,
                trailing_bytes: 135,
                ..
            }
        ));
    }

    #[test]
    fn a_truncated_stream_of_unknown_size_is_rejected_after_its_whole_records() {
        let bytes = std::fs::read(test_data("sbet/badfile.sbet")).unwrap();
        let mut reader =
            SbetReader::from_reader("pipe.sbet", Box::new(std::io::Cursor::new(bytes)), None)
                .unwrap();
        assert_eq!(reader.record_count(), None);
        let mut chunk = Vec::new();
        assert_eq!(reader.read_chunk(&mut chunk, 1).unwrap(), 1);
        let message = reader.read_chunk(&mut chunk, 1).unwrap_err().to_string();
        assert_eq!(
            message,
            "pipe.sbet: size 271 bytes is not a multiple of the 136-byte record (trailing 135 bytes at byte 136)"
        );
    }

    #[test]
    fn a_nan_is_rejected_naming_the_field_and_the_record_offset() {
        let mut bad = record_at(2.0);
        bad.pitch_rad = f64::NAN;
        let message = error_of(&sbet_bytes(&[record_at(1.0), bad]));
        assert!(
            message.ends_with(": byte 136, pitch_rad: NaN is not a finite number"),
            "{message}"
        );
    }

    #[test]
    fn a_time_going_backwards_is_rejected_with_the_record_offset() {
        let message = error_of(&sbet_bytes(&[
            record_at(1.0),
            record_at(2.0),
            record_at(1.5),
        ]));
        assert!(
            message.ends_with(": byte 272: time 1.5 s is not after the previous record's time 2 s"),
            "{message}"
        );
    }

    #[test]
    fn a_repeated_time_is_rejected() {
        let message = error_of(&sbet_bytes(&[record_at(1.0), record_at(1.0)]));
        assert!(
            message.contains("byte 136: time 1 s is not after"),
            "{message}"
        );
    }

    #[test]
    fn a_latitude_of_2_rad_is_rejected() {
        let mut bad = record_at(1.0);
        bad.lat_rad = 2.0;
        let message = error_of(&sbet_bytes(&[bad]));
        assert!(
            message.ends_with(": byte 0, lat_rad: 2 is outside [-pi/2, pi/2] rad"),
            "{message}"
        );
    }

    #[test]
    fn a_longitude_beyond_two_pi_is_rejected() {
        let mut bad = record_at(1.0);
        bad.lon_rad = -7.0;
        let message = error_of(&sbet_bytes(&[bad]));
        assert!(
            message.contains("byte 0, lon_rad: -7 is outside"),
            "{message}"
        );
    }

    #[test]
    fn written_records_read_back_bit_exact_across_chunks() {
        let records: Vec<SbetRecord> = (0..1000)
            .map(|i| {
                let mut values = [0.0; SBET_FIELD_COUNT];
                for (k, v) in values.iter_mut().enumerate() {
                    *v = (i as f64 * 0.37 + k as f64).sin() * 0.1;
                }
                values[0] = 1000.0 + i as f64 * 0.005;
                SbetRecord::from_array(values)
            })
            .collect();
        let path = temp_path("roundtrip.sbet");
        let mut writer = SbetWriter::create(&path).unwrap();
        writer.write(&records[..333]).unwrap();
        writer.write(&records[333..]).unwrap();
        assert_eq!(writer.finish().unwrap(), 1000);

        let mut reader = SbetReader::open(&path).unwrap();
        assert_eq!(reader.record_count(), Some(1000));
        let mut chunk = Vec::new();
        let mut back = Vec::new();
        while reader.read_chunk(&mut chunk, 77).unwrap() > 0 {
            assert!(chunk.len() == 77 || back.len() + chunk.len() == 1000);
            back.extend_from_slice(&chunk);
        }
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back.len(), records.len());
        for (a, b) in back.iter().zip(&records) {
            assert_eq!(a.to_le_bytes(), b.to_le_bytes());
        }
    }

    #[test]
    fn the_writer_refuses_a_record_the_reader_would_reject_and_leaves_no_file() {
        let path = temp_path("refused.sbet");
        let mut writer = SbetWriter::create(&path).unwrap();
        writer.write(&[record_at(1.0)]).unwrap();
        let message = writer.write(&[record_at(0.5)]).unwrap_err().to_string();
        assert!(
            message.contains("byte 136: time 0.5 s is not after"),
            "{message}"
        );
        drop(writer);
        assert!(!path.exists());
        assert!(!super::super::partial_path(&path).exists());
    }
}
