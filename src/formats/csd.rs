//! Optech CSD files (Corrected Sensor Data, written by Optech's DASHMap): one record per laser
//! pulse with its ranges, its scan angle and the pose of the sensor at the pulse, after a header
//! that carries the sensor's angular calibration.
//!
//! # Layout
//!
//! Little-endian and packed (no padding). The layout is PDAL's reading of the format
//! (`io/OptechCommon.hpp`, `io/OptechReader.cpp`), checked field by field against the real
//! file `tests/data/optech/sample.csd` (format 5.201).
//!
//! Header, [`CSD_HEADER_BYTES`] (2048) bytes as DASHMap writes it; the records start at
//! `header_size_bytes`:
//!
//! | bytes | type | field ([`CsdHeader`]) |
//! |---|---|---|
//! | 0..4 | `char[4]` | `signature`, `"CSD\0"` |
//! | 4..68 | `char[64]` | `vendor`, NUL-terminated (`"Optech Incorporated"`) |
//! | 68..100 | `char[32]` | `software_version`, NUL-terminated (`"DASHMap"`) |
//! | 100 | `f32` | `format_version` (5.201) |
//! | 104 | `u16` | `header_size_bytes`: offset of the first record |
//! | 106 | `u16` | `gps_week` |
//! | 108 | `f64` | `min_time_s`, GPS seconds of week |
//! | 116 | `f64` | `max_time_s`, GPS seconds of week |
//! | 124 | `u32` | `record_count` |
//! | 128 | `u16` | `strip_count` (at most 256) |
//! | 130..1154 | `u32[256]` | `strip_pointers`; only the first `strip_count` are meaningful (the sample's other slots hold leftover memory) |
//! | 1154..1178 | `f64[3]` | `misalignment_rad`: roll, pitch, heading (rad) |
//! | 1178..1202 | `f64[3]` | `imu_offsets_rad`: roll, pitch, heading (rad) |
//! | 1202 | `f64` | `temperature_deg_c` |
//! | 1210 | `f64` | `pressure_mbar` |
//! | 1218..header size | | free space (zeros), skipped |
//!
//! Record, [`CSD_RECORD_BYTES`] (69) bytes:
//!
//! | offset | type | field ([`CsdRecord`]) |
//! |---|---|---|
//! | 0 | `f64` | `gps_time_s`, GPS seconds of week |
//! | 8 | `u8` | `return_count` (0 to 4; see *Returns*) |
//! | 9 | `f32[4]` | `ranges_m`: first, second, third and last echo (m; 0 = none) |
//! | 25 | `u16[4]` | `intensities`, of the same four echoes |
//! | 33 | `f32` | `scan_angle_rad` |
//! | 37, 41, 45 | `f32` | `roll_rad`, `pitch_rad`, `heading_rad` |
//! | 49, 57 | `f64` | `lat_rad`, `lon_rad` (WGS84, geodetic) |
//! | 65 | `f32` | `elevation_m` |
//!
//! The file's longitudes need not be normalised: the sample's are about -7.724 rad, 2 pi below
//! -82.55 deg. The reader accepts them within [-4 pi, 4 pi] and normalises them to (-pi, pi].
//!
//! # Conventions, mapped to FORMATS.md section 1
//!
//! CSD's frames, as PDAL's georeferencing (`pdal/util/Georeference.cpp`) uses them: the scanner
//! and body axes are x right (starboard), y forward, z up; the local level frame is east,
//! north, up at the record's position. The beam of range `rho` is
//! `(rho sin(scan), 0, -rho cos(scan))` in the scanner frame; the attitude `(r, p, h)` and the
//! boresight angles build, in those axes and with the contract's right-handed rotations,
//!
//! ```text
//! M(r, p, h) = Rz(-h) Rx(p) Ry(r)        (PDAL: Optech's "R3(heading) R1(-pitch) R2(-roll)")
//! v_enu      = M(roll, pitch, heading) M(d_roll, d_pitch, d_heading) (rho sin scan, 0, -rho cos scan)
//! ```
//!
//! so `r` turns about the forward axis (starboard wing down for `r > 0`), `p` about the
//! starboard axis (nose up for `p > 0`) and `h` clockwise about up from north (a forward vector
//! points at east `sin h`, north `cos h`).
//!
//! The axis swap `T = [[0,1,0],[1,0,0],[0,0,-1]]` takes right-forward-up components to
//! forward-right-down ones and east-north-up to north-east-down ([`crate::geodesy::NED_TO_ENU`]
//! is the same matrix). It is a proper rotation (a half turn about `(1,1,0)/sqrt 2`) and its own
//! inverse, and it sends the forward axis to x, the starboard axis to y and up to -z, so
//! `T Ry(a) T = Rx(a)`, `T Rx(a) T = Ry(a)`, `T Rz(a) T = Rz(-a)` and
//!
//! ```text
//! T M(r, p, h) T = Rz(h) Ry(p) Rx(r)
//! T (rho sin scan, 0, -rho cos scan) = rho (0, sin scan, cos scan) = rho u_s(theta = scan, psi = 0)
//! ```
//!
//! Hence, with no conversion at all:
//!
//! - **Attitude**: CSD's roll, pitch and heading are the contract's `R_n_b` angles; the heading
//!   is the true heading (PDAL turns it about the local up at the record's own position; the
//!   sample's heading, -42.3 deg, agrees with its track over ground, -43 deg).
//! - **Scan angle**: `theta = scan_angle_rad`, positive to starboard; `psi = 0` (a line scanner).
//! - **Boresight**: `R_b_s = Rz(d_heading) Ry(d_pitch) Rx(d_roll)` with, per axis,
//!   `d = misalignment + imu_offset`. The "IMU offsets" are angles, not a lever arm: PDAL adds them
//!   to the misalignment angles, and the header's values (0.0023, -0.0021, 0.0055: 0.13, -0.12,
//!   0.31 deg) are plausible mounting angles but not an IMU-to-scanner lever arm (2 to 5 mm).
//!   Only this reading reproduces PDAL's published point 0 (to 3 nm, once PDAL's flat-earth step
//!   is applied); taking them as a lever arm in metres moves that point by 1.85 m. Summing Euler
//!   angles is not composing rotations: for the sample the sum differs from
//!   `M(misalignment) M(imu)` by 1.8e-4 rad and from `M(imu) M(misalignment)` by 3.2e-5 rad
//!   (15 cm and 5 mm at 827 m). Lacking Optech's own definition, the sum is kept, as PDAL does.
//! - **Position and lever arm**: the record's latitude, longitude and elevation are the scanner's
//!   origin: PDAL adds the beam to them directly, and the header has no lever arm. A trajectory
//!   built from CSD records ([`CsdRecord::trajectory_sample`]) is therefore the scanner's, and
//!   [`CsdHeader::calibration`] has `a_b = 0`: `P_e + R_e_b (0 + R_b_s rho u_s)` is then the
//!   contract's equation exactly, its reference point placed at the scanner. There is nothing to
//!   convert to the IMU's position, and nothing to convert it with; such a trajectory must not be
//!   combined with another sensor's lever arm.
//! - **Height**: `elevation_m` is taken as the WGS84 ellipsoidal height, as PDAL (EPSG:4326) does;
//!   the file does not say.
//! - **Time**: GPS seconds of week of the header's `gps_week`, the time base of SBET and of
//!   `.lmr`'s `gps_sow`.
//!
//! # PDAL's flat-earth step
//!
//! PDAL does not convert `v_enu` through ECEF. It adds it to the record's position as
//!
//! ```text
//! lat = lat0 + v_north / M(lat0),   lon = lon0 + v_east / (N(lat0) cos lat0),   h = h0 + v_up
//! ```
//!
//! with `N` and `M` the prime vertical and meridian radii of curvature on the ellipsoid (height
//! 0). That treats the earth as flat over the beam's horizontal offset and scales it at the
//! ellipsoid rather than at the point's height. For the sample's point 0 (827 m range, 226 m
//! horizontal offset, ground at 345 m) PDAL's point lies 14.3 mm from the rigorous
//! `X_e = P_e + R_e_n v_ned`: 13.8 mm horizontally (12 mm of it the radii's scale error,
//! 226 m x 345 m / 6378 km) and 4.0 mm in height (the curvature drop `d^2 / 2R` of the 226 m
//! offset). The horizontal part grows with the offset and the ground's height, the vertical with
//! the square of the offset. lidarmill computes the rigorous point; the tests apply and undo
//! PDAL's step to compare with its published point.
//!
//! # Returns
//!
//! The four range slots are the first, second and third echo and the last echo, measured by
//! separate detectors: the last slot repeats the final echo of the others unless the pulse had
//! more echoes. In the sample, 998 of 1000 pulses have a last slot within 0.11 m of the final
//! earlier echo and with its very intensity; two have a fourth echo 3.8 and 4.7 m beyond the third.
//! [`CsdRecord::echo_count`] and [`CsdRecord::pulses`] therefore take the nonzero slots 0 to 2 in
//! order, and the last slot as one more echo only when it lies more than
//! [`CSD_LAST_ECHO_SEPARATE_BEYOND_M`] (1 m) beyond them (or is the only one). The byte PDAL
//! reads as the number of returns is 1 on every pulse of the sample, even those with four
//! echoes, so it is not used to count them; a pulse whose byte is 0 has no echo, as in PDAL.
//!
//! # Validation
//!
//! The header is refused, naming the file, the byte and the field, when its signature is not
//! `"CSD\0"`, when `header_size_bytes` is smaller than the 1218 bytes of fields, larger than the
//! file, or leaves a record area that is not a multiple of 69 bytes (when the file's size fits
//! the records announced after a 2048-byte header: otherwise the file is taken as truncated and
//! its trailing partial record is named), when the record area does not hold `record_count`
//! records, when `strip_count` exceeds 256, or when a time or an angle is not finite or an angle
//! is beyond 45 deg.
//! A record is refused, naming the byte offset of the record and the field, when a value is not
//! finite or outside its range (below), or when its time is more than
//! [`TIME_BACKWARDS_TOLERANCE_S`] (1 ms) before the latest earlier time.
//!
//! | field | accepted |
//! |---|---|
//! | `return_count` | 0 to 4 |
//! | `ranges_m` | [0, 100 km] |
//! | `scan_angle_rad`, `pitch_rad`, `lat_rad` | [-pi/2, pi/2] |
//! | `roll_rad` | [-pi, pi] |
//! | `heading_rad` | [-2 pi, 2 pi] |
//! | `lon_rad` (as stored) | [-4 pi, 4 pi] |
//! | `elevation_m` | [-10 km, 100 km] |

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI, TAU};
use std::io::{self, Read};
use std::path::Path;

use super::lmr::{Pulse, TIME_BACKWARDS_TOLERANCE_S};
use super::{BlockReader, FormatError, Place, display_name, invalid, io_error, read_full};
use crate::georef::Calibration;
use crate::trajectory::TrajectorySample;
use nalgebra::Vector3;

/// The header's first four bytes.
pub const CSD_SIGNATURE: [u8; 4] = *b"CSD\0";

/// Bytes of the header's fields (up to and including `pressure_mbar`); the free space follows.
pub const CSD_HEADER_FIXED_BYTES: usize = 1218;

/// The header size DASHMap writes (fields and free space).
pub const CSD_HEADER_BYTES: u64 = 2048;

/// Bytes per pulse record.
pub const CSD_RECORD_BYTES: usize = 69;

/// Strip pointer slots in the header.
pub const CSD_STRIP_SLOTS: usize = 256;

/// Range slots per record (first, second, third, last echo).
pub const CSD_RANGE_SLOTS: usize = 4;

/// The last echo slot counts as an echo of its own only beyond this distance past the final
/// earlier echo (m); nearer, it is the same echo seen by the last-echo detector.
pub const CSD_LAST_ECHO_SEPARATE_BEYOND_M: f64 = 1.0;

/// Largest range accepted, a guard against garbage (m).
const MAX_RANGE_M: f64 = 100_000.0;

/// Heights accepted for the sensor, a guard against garbage (m).
const ELEVATION_RANGE_M: (f64, f64) = (-10_000.0, 100_000.0);

/// Byte offsets of the header's fields.
mod header_at {
    pub const SIGNATURE: usize = 0;
    pub const VENDOR: usize = 4;
    pub const SOFTWARE_VERSION: usize = 68;
    pub const FORMAT_VERSION: usize = 100;
    pub const HEADER_SIZE: usize = 104;
    pub const GPS_WEEK: usize = 106;
    pub const MIN_TIME: usize = 108;
    pub const MAX_TIME: usize = 116;
    pub const RECORD_COUNT: usize = 124;
    pub const STRIP_COUNT: usize = 128;
    pub const STRIP_POINTERS: usize = 130;
    pub const MISALIGNMENT: usize = 1154;
    pub const IMU_OFFSETS: usize = 1178;
    pub const TEMPERATURE: usize = 1202;
    pub const PRESSURE: usize = 1210;
}

/// Byte offsets of a record's fields.
mod record_at {
    pub const GPS_TIME: usize = 0;
    pub const RETURN_COUNT: usize = 8;
    pub const RANGES: usize = 9;
    pub const INTENSITIES: usize = 25;
    pub const SCAN_ANGLE: usize = 33;
    pub const ROLL: usize = 37;
    pub const PITCH: usize = 41;
    pub const HEADING: usize = 45;
    pub const LAT: usize = 49;
    pub const LON: usize = 57;
    pub const ELEVATION: usize = 65;
}

/// The CSD header, every field decoded (see the module's table).
#[derive(Clone, Debug, PartialEq)]
pub struct CsdHeader {
    /// `"CSD"`.
    pub signature: String,
    /// `"Optech Incorporated"` in DASHMap's files.
    pub vendor: String,
    /// The writing software (`"DASHMap"`).
    pub software_version: String,
    pub format_version: f32,
    /// Offset of the first record (bytes).
    pub header_size_bytes: u16,
    pub gps_week: u16,
    /// First and last pulse time, GPS seconds of week (s).
    pub min_time_s: f64,
    pub max_time_s: f64,
    pub record_count: u32,
    pub strip_count: u16,
    /// The first `strip_count` strip pointers (the sample's single strip has 0).
    pub strip_pointers: Vec<u32>,
    /// Boresight misalignment angles roll, pitch, heading (rad).
    pub misalignment_rad: [f64; 3],
    /// IMU mounting angles roll, pitch, heading (rad), added to the misalignment angles.
    pub imu_offsets_rad: [f64; 3],
    pub temperature_deg_c: f64,
    pub pressure_mbar: f64,
}

impl CsdHeader {
    /// Decodes and checks the header's fields (not those that depend on the file's size).
    ///
    /// # Errors
    /// A bad signature, a header size below [`CSD_HEADER_FIXED_BYTES`], more than 256 strips,
    /// or a non-finite time or angle, or an angle beyond 45 deg, naming `file`, the byte and the
    /// field.
    pub fn from_le_bytes(
        file: &str,
        bytes: &[u8; CSD_HEADER_FIXED_BYTES],
    ) -> Result<CsdHeader, FormatError> {
        use header_at as at;
        let signature = &bytes[at::SIGNATURE..at::SIGNATURE + 4];
        if signature != CSD_SIGNATURE {
            return Err(invalid(
                file,
                Place::byte_field(at::SIGNATURE as u64, "signature"),
                format!(
                    "bytes {} are not the CSD signature 43 53 44 00 (\"CSD\")",
                    hex(signature)
                ),
            ));
        }
        let header_size_bytes = u16_at(bytes, at::HEADER_SIZE);
        if usize::from(header_size_bytes) < CSD_HEADER_FIXED_BYTES {
            return Err(invalid(
                file,
                Place::byte_field(at::HEADER_SIZE as u64, "header_size_bytes"),
                format!(
                    "{header_size_bytes} bytes is smaller than the header's {CSD_HEADER_FIXED_BYTES} bytes of fields"
                ),
            ));
        }
        let strip_count = u16_at(bytes, at::STRIP_COUNT);
        if usize::from(strip_count) > CSD_STRIP_SLOTS {
            return Err(invalid(
                file,
                Place::byte_field(at::STRIP_COUNT as u64, "strip_count"),
                format!("{strip_count} strips is more than the header's {CSD_STRIP_SLOTS} slots"),
            ));
        }
        let header = CsdHeader {
            signature: c_string(&bytes[at::SIGNATURE..at::VENDOR]),
            vendor: c_string(&bytes[at::VENDOR..at::SOFTWARE_VERSION]),
            software_version: c_string(&bytes[at::SOFTWARE_VERSION..at::FORMAT_VERSION]),
            format_version: f32_at(bytes, at::FORMAT_VERSION),
            header_size_bytes,
            gps_week: u16_at(bytes, at::GPS_WEEK),
            min_time_s: f64_at(bytes, at::MIN_TIME),
            max_time_s: f64_at(bytes, at::MAX_TIME),
            record_count: u32_at(bytes, at::RECORD_COUNT),
            strip_count,
            strip_pointers: (0..usize::from(strip_count))
                .map(|i| u32_at(bytes, at::STRIP_POINTERS + 4 * i))
                .collect(),
            misalignment_rad: [0, 1, 2].map(|i| f64_at(bytes, at::MISALIGNMENT + 8 * i)),
            imu_offsets_rad: [0, 1, 2].map(|i| f64_at(bytes, at::IMU_OFFSETS + 8 * i)),
            temperature_deg_c: f64_at(bytes, at::TEMPERATURE),
            pressure_mbar: f64_at(bytes, at::PRESSURE),
        };
        for (at, field, value) in [
            (at::MIN_TIME, "min_time_s", header.min_time_s),
            (at::MAX_TIME, "max_time_s", header.max_time_s),
        ] {
            check_finite(file, at as u64, field, value)?;
        }
        const AXES: [&str; 3] = ["roll", "pitch", "heading"];
        for (i, axis) in AXES.iter().enumerate() {
            for (at, name, value) in [
                (at::MISALIGNMENT, "misalignment", header.misalignment_rad[i]),
                (at::IMU_OFFSETS, "imu_offsets", header.imu_offsets_rad[i]),
            ] {
                let field = format!("{name}_rad[{i}] ({axis})");
                check_within(
                    file,
                    (at + 8 * i) as u64,
                    &field,
                    value,
                    FRAC_PI_4,
                    "[-pi/4, pi/4] rad",
                )?;
            }
        }
        Ok(header)
    }

    /// The boresight angles roll, pitch, heading (rad) of FORMATS.md section 1: the misalignment
    /// angles plus the IMU offsets, axis by axis (see the module's *Conventions*).
    pub fn boresight_rad(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.misalignment_rad[i] + self.imu_offsets_rad[i])
    }

    /// The sensor's calibration in lidarmill's convention: the boresight of
    /// [`CsdHeader::boresight_rad`], a zero lever arm (the records' positions are the scanner's),
    /// no range, scan-angle or time corrections.
    ///
    /// ```
    /// # use lidarmill::formats::csd::CsdReader;
    /// # let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/optech/sample.csd");
    /// let reader = CsdReader::open(&path)?;
    /// let calibration = reader.header().calibration();
    /// assert!((calibration.boresight_roll_rad - (0.028 + 0.002250602070446688)).abs() < 1e-15);
    /// assert_eq!(calibration.lever_arm_body_m.norm(), 0.0);
    /// # Ok::<(), lidarmill::formats::FormatError>(())
    /// ```
    pub fn calibration(&self) -> Calibration {
        let [roll_rad, pitch_rad, heading_rad] = self.boresight_rad();
        Calibration {
            boresight_roll_rad: roll_rad,
            boresight_pitch_rad: pitch_rad,
            boresight_heading_rad: heading_rad,
            lever_arm_body_m: Vector3::zeros(),
            ..Calibration::default()
        }
    }
}

/// One pulse record. Angles in radians, the longitude normalised to (-pi, pi].
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct CsdRecord {
    /// GPS seconds of week (s).
    pub gps_time_s: f64,
    /// The byte read as the number of returns (0 = no echo; see the module's *Returns*).
    pub return_count: u8,
    /// First, second, third and last echo (m); 0 where there is none.
    pub ranges_m: [f32; CSD_RANGE_SLOTS],
    pub intensities: [u16; CSD_RANGE_SLOTS],
    /// Across-track scan angle, positive to starboard: the contract's `theta`.
    pub scan_angle_rad: f32,
    pub roll_rad: f32,
    pub pitch_rad: f32,
    /// True heading, clockwise from north.
    pub heading_rad: f32,
    /// Geodetic latitude and longitude (WGS84) of the scanner's origin.
    pub lat_rad: f64,
    pub lon_rad: f64,
    /// WGS84 ellipsoidal height of the scanner's origin (m).
    pub elevation_m: f32,
}

impl CsdRecord {
    /// Decodes one record, unchecked, normalising the longitude to (-pi, pi].
    pub fn from_le_bytes(bytes: &[u8; CSD_RECORD_BYTES]) -> CsdRecord {
        let mut record = Self::decode_as_stored(bytes);
        record.lon_rad = normalized_lon_rad(record.lon_rad);
        record
    }

    /// Decodes one record with the longitude as stored.
    fn decode_as_stored(bytes: &[u8; CSD_RECORD_BYTES]) -> CsdRecord {
        use record_at as at;
        CsdRecord {
            gps_time_s: f64_at(bytes, at::GPS_TIME),
            return_count: bytes[at::RETURN_COUNT],
            ranges_m: [0, 1, 2, 3].map(|i| f32_at(bytes, at::RANGES + 4 * i)),
            intensities: [0, 1, 2, 3].map(|i| u16_at(bytes, at::INTENSITIES + 2 * i)),
            scan_angle_rad: f32_at(bytes, at::SCAN_ANGLE),
            roll_rad: f32_at(bytes, at::ROLL),
            pitch_rad: f32_at(bytes, at::PITCH),
            heading_rad: f32_at(bytes, at::HEADING),
            lat_rad: f64_at(bytes, at::LAT),
            lon_rad: f64_at(bytes, at::LON),
            elevation_m: f32_at(bytes, at::ELEVATION),
        }
    }

    /// The record's range slots that are distinct echoes, in order, and how many there are
    /// (see the module's *Returns*).
    fn echo_slots(&self) -> ([usize; CSD_RANGE_SLOTS], usize) {
        let mut slots = [0; CSD_RANGE_SLOTS];
        let mut n = 0;
        if self.return_count == 0 {
            return (slots, 0);
        }
        for (slot, &range_m) in self.ranges_m.iter().enumerate().take(CSD_RANGE_SLOTS - 1) {
            if range_m > 0.0 {
                slots[n] = slot;
                n += 1;
            }
        }
        let last_m = f64::from(self.ranges_m[CSD_RANGE_SLOTS - 1]);
        let separate = match n.checked_sub(1) {
            None => last_m > 0.0,
            Some(k) => {
                last_m - f64::from(self.ranges_m[slots[k]]) > CSD_LAST_ECHO_SEPARATE_BEYOND_M
            }
        };
        if separate {
            slots[n] = CSD_RANGE_SLOTS - 1;
            n += 1;
        }
        (slots, n)
    }

    /// Number of distinct echoes of the pulse, 0 to 4.
    pub fn echo_count(&self) -> u8 {
        self.echo_slots().1 as u8
    }

    /// Appends one [`Pulse`] per distinct echo: time = GPS seconds of week, the echo's range
    /// (m) and intensity, the scan angle unchanged (lidarmill's `theta`, positive to starboard),
    /// along-track angle 0, return `k` of `n` (1-based), no flags. Nothing for a pulse without
    /// echo.
    pub fn pulses(&self, out: &mut Vec<Pulse>) {
        let (slots, n) = self.echo_slots();
        for (k, &slot) in slots[..n].iter().enumerate() {
            out.push(Pulse {
                time_s: self.gps_time_s,
                range_m: f64::from(self.ranges_m[slot]),
                scan_angle_rad: self.scan_angle_rad,
                along_angle_rad: 0.0,
                intensity: self.intensities[slot],
                return_number: k as u8 + 1,
                number_of_returns: n as u8,
                flags: 0,
            });
        }
    }

    /// The pose of FORMATS.md section 1 at the pulse: time (GPS seconds of week), the
    /// scanner's geodetic position (WGS84, ellipsoidal height) and the attitude, whose angles
    /// are the contract's unchanged (true heading). The position is the scanner's, not the
    /// IMU's: use it with [`CsdHeader::calibration`]'s zero lever arm.
    pub fn trajectory_sample(&self) -> TrajectorySample {
        TrajectorySample {
            time_s: self.gps_time_s,
            lat_rad: self.lat_rad,
            lon_rad: self.lon_rad,
            h_m: f64::from(self.elevation_m),
            roll_rad: f64::from(self.roll_rad),
            pitch_rad: f64::from(self.pitch_rad),
            heading_rad: f64::from(self.heading_rad),
        }
    }

    /// Checks a record decoded with its longitude as stored (`offset_bytes`: the record's).
    fn check(&self, file: &str, offset_bytes: u64) -> Result<(), FormatError> {
        check_finite(file, offset_bytes, "gps_time_s", self.gps_time_s)?;
        if usize::from(self.return_count) > CSD_RANGE_SLOTS {
            return Err(FormatError::OutOfRange {
                file: file.to_string(),
                place: Place::byte_field(offset_bytes, "return_count"),
                value: f64::from(self.return_count),
                allowed: "[0, 4]".to_string(),
            });
        }
        for (i, &range_m) in self.ranges_m.iter().enumerate() {
            let field = format!("ranges_m[{i}]");
            let range_m = f64::from(range_m);
            check_finite(file, offset_bytes, &field, range_m)?;
            if !(0.0..=MAX_RANGE_M).contains(&range_m) {
                return Err(FormatError::OutOfRange {
                    file: file.to_string(),
                    place: Place::byte_field(offset_bytes, &field),
                    value: range_m,
                    allowed: "[0, 100000] m".to_string(),
                });
            }
        }
        for (field, value, limit, allowed) in [
            (
                "scan_angle_rad",
                f64::from(self.scan_angle_rad),
                FRAC_PI_2,
                "[-pi/2, pi/2] rad",
            ),
            ("roll_rad", f64::from(self.roll_rad), PI, "[-pi, pi] rad"),
            (
                "pitch_rad",
                f64::from(self.pitch_rad),
                FRAC_PI_2,
                "[-pi/2, pi/2] rad",
            ),
            (
                "heading_rad",
                f64::from(self.heading_rad),
                TAU,
                "[-2*pi, 2*pi] rad",
            ),
            ("lat_rad", self.lat_rad, FRAC_PI_2, "[-pi/2, pi/2] rad"),
            ("lon_rad", self.lon_rad, 2.0 * TAU, "[-4*pi, 4*pi] rad"),
        ] {
            check_within(file, offset_bytes, field, value, limit, allowed)?;
        }
        let elevation_m = f64::from(self.elevation_m);
        check_finite(file, offset_bytes, "elevation_m", elevation_m)?;
        if !(ELEVATION_RANGE_M.0..=ELEVATION_RANGE_M.1).contains(&elevation_m) {
            return Err(FormatError::OutOfRange {
                file: file.to_string(),
                place: Place::byte_field(offset_bytes, "elevation_m"),
                value: elevation_m,
                allowed: "[-10000, 100000] m".to_string(),
            });
        }
        Ok(())
    }
}

/// `lon_rad` in (-pi, pi]: the stored longitude less whole turns.
///
/// ```
/// # use lidarmill::formats::csd::normalized_lon_rad;
/// let lon_rad = normalized_lon_rad(-7.7239893089919);
/// assert!((lon_rad - (-7.7239893089919 + std::f64::consts::TAU)).abs() < 1e-15);
/// assert_eq!(normalized_lon_rad(-std::f64::consts::PI), std::f64::consts::PI);
/// ```
pub fn normalized_lon_rad(lon_rad: f64) -> f64 {
    let turns = (lon_rad / TAU).round();
    let lon_rad = lon_rad - turns * TAU;
    if lon_rad <= -PI {
        lon_rad + TAU
    } else if lon_rad > PI {
        lon_rad - TAU
    } else {
        lon_rad
    }
}

/// Streams a CSD file in checked chunks of records.
///
/// ```
/// # use lidarmill::formats::csd::CsdReader;
/// # let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/optech/sample.csd");
/// let mut reader = CsdReader::open(&path)?;
/// assert_eq!(reader.header().gps_week, 1660);
/// let mut chunk = Vec::new();
/// let mut pulses = Vec::new();
/// while reader.read_chunk(&mut chunk, 100_000)? > 0 {
///     for record in &chunk {
///         record.pulses(&mut pulses);
///     }
/// }
/// assert_eq!(pulses.len(), 1137);
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub struct CsdReader<'a> {
    name: String,
    header: CsdHeader,
    blocks: BlockReader<'a>,
    latest_time_s: Option<f64>,
}

impl<'a> CsdReader<'a> {
    /// Opens a file and reads its header.
    ///
    /// # Errors
    /// The file cannot be read, or its header is refused (see the module's *Validation*).
    pub fn open(path: &Path) -> Result<CsdReader<'static>, FormatError> {
        let name = display_name(path);
        let file = crate::blobs::input::Input::open(path).map_err(io_error(&name))?;
        let size_bytes = file.len().map_err(io_error(&name))?;
        CsdReader::from_reader(&name, Box::new(file), Some(size_bytes))
    }

    /// Reads the header from any stream, owned or borrowed (`'a`, e.g. an upload read once);
    /// `total_bytes` is the stream's whole size when known, so that a wrong header size or a
    /// truncated file is refused before any record is read (otherwise when met; a stream longer
    /// than its `record_count` records is read up to them). `name` is used in messages.
    ///
    /// # Errors
    /// The stream cannot be read, or its header is refused (see the module's *Validation*).
    pub fn from_reader(
        name: &str,
        mut r: Box<dyn Read + Send + 'a>,
        total_bytes: Option<u64>,
    ) -> Result<CsdReader<'a>, FormatError> {
        let mut fixed = [0u8; CSD_HEADER_FIXED_BYTES];
        let got_bytes = read_full(&mut r, &mut fixed).map_err(io_error(name))?;
        if got_bytes < CSD_HEADER_FIXED_BYTES {
            return Err(invalid(
                name,
                Place::byte(got_bytes as u64),
                format!(
                    "the file ends inside the {CSD_HEADER_FIXED_BYTES} bytes of the CSD header's fields"
                ),
            ));
        }
        let header = CsdHeader::from_le_bytes(name, &fixed)?;
        let header_bytes = u64::from(header.header_size_bytes);
        let record_count = u64::from(header.record_count);
        if let Some(total_bytes) = total_bytes {
            check_sizes(name, &header, total_bytes)?;
        }
        let free_bytes = header_bytes - CSD_HEADER_FIXED_BYTES as u64;
        let skipped_bytes =
            io::copy(&mut r.by_ref().take(free_bytes), &mut io::sink()).map_err(io_error(name))?;
        if skipped_bytes < free_bytes {
            return Err(invalid(
                name,
                Place::byte(CSD_HEADER_FIXED_BYTES as u64 + skipped_bytes),
                format!("the file ends inside its {header_bytes}-byte header"),
            ));
        }
        let mut blocks = BlockReader::new(name, r, CSD_RECORD_BYTES, header_bytes, total_bytes)?;
        blocks.record_count = Some(record_count);
        blocks.remaining_records = Some(record_count);
        Ok(CsdReader {
            name: name.to_string(),
            header,
            blocks,
            latest_time_s: None,
        })
    }

    /// The file's name as given.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn header(&self) -> &CsdHeader {
        &self.header
    }

    /// Clears `out` and fills it with up to `max` checked records (fewer only at the end of the
    /// file); returns how many, 0 at the end.
    ///
    /// # Errors
    /// The stream cannot be read, ends before the header's `record_count` records, or a record
    /// is refused (see the module's *Validation*), naming the record's byte offset and field.
    pub fn read_chunk(
        &mut self,
        out: &mut Vec<CsdRecord>,
        max: usize,
    ) -> Result<usize, FormatError> {
        out.clear();
        while out.len() < max {
            let (offset_bytes, bytes) = self.blocks.next_block(max - out.len())?;
            if bytes.is_empty() {
                break;
            }
            let (records, _) = bytes.as_chunks::<CSD_RECORD_BYTES>();
            for (i, bytes) in records.iter().enumerate() {
                let record_offset_bytes = offset_bytes + (i * CSD_RECORD_BYTES) as u64;
                let mut record = CsdRecord::decode_as_stored(bytes);
                record.check(&self.name, record_offset_bytes)?;
                check_time(
                    &self.name,
                    &mut self.latest_time_s,
                    record_offset_bytes,
                    record.gps_time_s,
                )?;
                record.lon_rad = normalized_lon_rad(record.lon_rad);
                out.push(record);
            }
        }
        Ok(out.len())
    }
}

/// Reads and checks a whole CSD file: its header and every record.
///
/// # Errors
/// As [`CsdReader::open`] and [`CsdReader::read_chunk`].
pub fn read_csd(path: &Path) -> Result<(CsdHeader, Vec<CsdRecord>), FormatError> {
    let mut reader = CsdReader::open(path)?;
    let mut all = Vec::with_capacity(usize::try_from(reader.header.record_count).unwrap_or(0));
    let mut chunk = Vec::new();
    while reader.read_chunk(&mut chunk, 1 << 16)? > 0 {
        all.extend_from_slice(&chunk);
    }
    Ok((reader.header, all))
}

/// A time may fall at most [`TIME_BACKWARDS_TOLERANCE_S`] behind the latest earlier time,
/// `latest_time_s`, which it updates.
fn check_time(
    file: &str,
    latest_time_s: &mut Option<f64>,
    offset_bytes: u64,
    time_s: f64,
) -> Result<(), FormatError> {
    match *latest_time_s {
        Some(latest_s) if latest_s - time_s > TIME_BACKWARDS_TOLERANCE_S => {
            Err(FormatError::TimeBackwards {
                file: file.to_string(),
                place: Place::byte(offset_bytes),
                time_s,
                latest_time_s: latest_s,
                tolerance_s: TIME_BACKWARDS_TOLERANCE_S,
            })
        }
        Some(latest_s) if latest_s >= time_s => Ok(()),
        _ => {
            *latest_time_s = Some(time_s);
            Ok(())
        }
    }
}

/// The header's size against the file's: the records must fill the file after the header.
fn check_sizes(file: &str, header: &CsdHeader, total_bytes: u64) -> Result<(), FormatError> {
    let header_bytes = u64::from(header.header_size_bytes);
    let record_bytes = CSD_RECORD_BYTES as u64;
    let count = u64::from(header.record_count);
    let size_place = || Place::byte_field(header_at::HEADER_SIZE as u64, "header_size_bytes");
    if header_bytes > total_bytes {
        return Err(invalid(
            file,
            size_place(),
            format!("{header_bytes} bytes is larger than the whole file ({total_bytes} bytes)"),
        ));
    }
    let area_bytes = total_bytes - header_bytes;
    if !area_bytes.is_multiple_of(record_bytes) {
        let fits_dashmap_header =
            total_bytes.checked_sub(count * record_bytes) == Some(CSD_HEADER_BYTES);
        if fits_dashmap_header {
            return Err(invalid(
                file,
                size_place(),
                format!(
                    "{header_bytes} bytes leaves a record area of {area_bytes} bytes, not a multiple of the {record_bytes}-byte record; the file's {total_bytes} bytes hold the {count} records announced after a {CSD_HEADER_BYTES}-byte header"
                ),
            ));
        }
        // Otherwise the file is taken as truncated (or extended): the record area's partial
        // record is the error, as the block reader words it.
        return BlockReader::new(
            file,
            Box::new(io::empty()),
            CSD_RECORD_BYTES,
            header_bytes,
            Some(total_bytes),
        )
        .map(|_| ());
    }
    let held = area_bytes / record_bytes;
    if held != count {
        return Err(invalid(
            file,
            Place::byte_field(header_at::RECORD_COUNT as u64, "record_count"),
            format!(
                "the header announces {count} records, but the record area from byte {header_bytes} to the end of the file at byte {total_bytes} holds {held}"
            ),
        ));
    }
    Ok(())
}

fn check_finite(file: &str, offset_bytes: u64, field: &str, value: f64) -> Result<(), FormatError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(FormatError::NonFinite {
            file: file.to_string(),
            place: Place::byte_field(offset_bytes, field),
            value,
        })
    }
}

/// `value` finite and within `[-limit, limit]`.
fn check_within(
    file: &str,
    offset_bytes: u64,
    field: &str,
    value: f64,
    limit: f64,
    allowed: &str,
) -> Result<(), FormatError> {
    check_finite(file, offset_bytes, field, value)?;
    if value.abs() > limit {
        return Err(FormatError::OutOfRange {
            file: file.to_string(),
            place: Place::byte_field(offset_bytes, field),
            value,
            allowed: allowed.to_string(),
        });
    }
    Ok(())
}

/// A NUL-terminated string field (lossy UTF-8).
fn c_string(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

fn hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02X}"))
        .collect::<Vec<_>>()
        .join(" ")
}

fn le_array<const N: usize>(bytes: &[u8], at: usize) -> [u8; N] {
    let mut b = [0u8; N];
    b.copy_from_slice(&bytes[at..at + N]);
    b
}

fn f64_at(bytes: &[u8], at: usize) -> f64 {
    f64::from_le_bytes(le_array(bytes, at))
}

fn f32_at(bytes: &[u8], at: usize) -> f32 {
    f32::from_le_bytes(le_array(bytes, at))
}

fn u32_at(bytes: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(le_array(bytes, at))
}

fn u16_at(bytes: &[u8], at: usize) -> u16 {
    u16::from_le_bytes(le_array(bytes, at))
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{temp_file, test_data};
    use super::*;
    use crate::geodesy::crs::Crs;
    use crate::geodesy::{Ecef, Geodetic, NED_TO_ENU, WGS84, ned_to_ecef};
    use crate::georef::Georeferencer;
    use crate::linalg::{rot_x, rot_y, rot_z};
    use crate::trajectory::Trajectory;
    use nalgebra::Rotation3;

    /// PDAL's point 0 of the sample (EPSG:4326), from its reader's test, written as the shortest
    /// literals of the published `f64`s (-82.554028877408555, 36.534611447321907).
    const PDAL_POINT_0_LON_DEG: f64 = -82.55402887740856;
    const PDAL_POINT_0_LAT_DEG: f64 = 36.53461144732191;
    const PDAL_POINT_0_H_M: f64 = 344.80889224602356;

    fn sample_path() -> std::path::PathBuf {
        test_data("optech/sample.csd")
    }

    fn sample_bytes() -> Vec<u8> {
        std::fs::read(sample_path()).unwrap()
    }

    fn assert_close(actual: f64, expected: f64, tolerance: f64, what: &str) {
        assert!(
            (actual - expected).abs() <= tolerance,
            "{what}: {actual} vs {expected} (tolerance {tolerance})"
        );
    }

    /// The error reading `bytes` as a file, with the file's name.
    fn error_of(name: &str, bytes: &[u8]) -> (String, String) {
        let path = temp_file(name, bytes);
        let result = read_csd(&path);
        std::fs::remove_file(&path).unwrap();
        match result {
            Ok((_, records)) => panic!("accepted {} records", records.len()),
            Err(e) => (path.display().to_string(), e.to_string()),
        }
    }

    /// The sample's header with its first `count` records, the header's count set to match.
    fn small_file(count: usize) -> Vec<u8> {
        let bytes = sample_bytes();
        let mut small = bytes[..2048 + count * CSD_RECORD_BYTES].to_vec();
        small[124..128].copy_from_slice(&(count as u32).to_le_bytes());
        small
    }

    fn distance_m(a: Geodetic, b: Geodetic) -> f64 {
        (WGS84.to_ecef(a).0 - WGS84.to_ecef(b).0).norm()
    }

    /// Meridian and prime vertical radii of curvature of WGS84 at `lat_rad` (m).
    fn radii_m(lat_rad: f64) -> (f64, f64) {
        let e2 = WGS84.e2();
        let w2 = 1.0 - e2 * lat_rad.sin().powi(2);
        (
            WGS84.a_m * (1.0 - e2) / (w2 * w2.sqrt()),
            WGS84.a_m / w2.sqrt(),
        )
    }

    /// PDAL's flat-earth step: a NED offset (m) added to a geodetic position through the radii
    /// of curvature at the position's latitude on the ellipsoid.
    fn flat_earth_step(origin: Geodetic, ned_m: Vector3<f64>) -> Geodetic {
        let (meridian_m, prime_vertical_m) = radii_m(origin.lat_rad);
        Geodetic {
            lat_rad: origin.lat_rad + ned_m.x / meridian_m,
            lon_rad: origin.lon_rad + ned_m.y / (prime_vertical_m * origin.lat_rad.cos()),
            h_m: origin.h_m - ned_m.z,
        }
    }

    /// The NED offset (m) that [`flat_earth_step`] turns into `point` from `origin`.
    fn flat_earth_step_undone(origin: Geodetic, point: Geodetic) -> Vector3<f64> {
        let (meridian_m, prime_vertical_m) = radii_m(origin.lat_rad);
        Vector3::new(
            (point.lat_rad - origin.lat_rad) * meridian_m,
            (point.lon_rad - origin.lon_rad) * prime_vertical_m * origin.lat_rad.cos(),
            origin.h_m - point.h_m,
        )
    }

    fn sample_trajectory(records: &[CsdRecord]) -> Trajectory {
        Trajectory::new(records.iter().map(CsdRecord::trajectory_sample).collect()).unwrap()
    }

    #[test]
    fn the_sample_header_reads_with_pdals_published_values() {
        let reader = CsdReader::open(&sample_path()).unwrap();
        let h = reader.header();
        assert_eq!(h.signature, "CSD");
        assert_eq!(h.vendor, "Optech Incorporated");
        assert_eq!(h.software_version, "DASHMap");
        assert_eq!(h.format_version, 5.201_f32);
        assert_eq!(h.header_size_bytes, 2048);
        assert_eq!(h.gps_week, 1660);
        assert_eq!(h.min_time_s, 575_644.744_845_639);
        assert_eq!(h.max_time_s, 575_644.758_831_877);
        assert_eq!(h.record_count, 1000);
        assert_eq!(h.strip_count, 1);
        assert_eq!(h.strip_pointers, vec![0]);
        assert_eq!(h.misalignment_rad, [0.028, 0.014, 0.002]);
        assert_eq!(
            h.imu_offsets_rad,
            [
                0.002250602070446688,
                -0.0021128955924643355,
                0.005485220773167779
            ]
        );
        assert_eq!(h.temperature_deg_c, 13.0);
        assert_eq!(h.pressure_mbar, 1026.75);
    }

    #[test]
    fn the_calibration_sums_misalignment_and_imu_offsets_with_no_lever_arm() {
        let reader = CsdReader::open(&sample_path()).unwrap();
        let c = reader.header().calibration();
        assert_eq!(c.boresight_roll_rad, 0.028 + 0.002250602070446688);
        assert_eq!(c.boresight_pitch_rad, 0.014 - 0.0021128955924643355);
        assert_eq!(c.boresight_heading_rad, 0.002 + 0.005485220773167779);
        assert_eq!(c.lever_arm_body_m, Vector3::zeros());
        assert_eq!(c.range_offset_m, 0.0);
        assert_eq!(c.scan_angle_scale, 1.0);
        assert_eq!(c.scan_angle_offset_rad, 0.0);
        assert_eq!(c.time_offset_s, 0.0);
    }

    #[test]
    fn pulse_0_has_the_published_ranges_scan_angle_intensity_and_a_normalised_longitude() {
        let (_, records) = read_csd(&sample_path()).unwrap();
        let r = &records[0];
        assert_eq!(r.gps_time_s, 575_644.744_845_639);
        assert_eq!(r.return_count, 1);
        assert_close(f64::from(r.ranges_m[0]), 827.3567, 5e-5, "range 0");
        assert_eq!(f64::from(r.ranges_m[0]), 827.356689453125);
        assert_eq!(r.ranges_m[1], 0.0);
        assert_eq!(r.ranges_m[2], 0.0);
        assert_close(f64::from(r.ranges_m[3]), 827.3723, 5e-5, "range 3");
        assert_eq!(r.intensities, [384, 0, 0, 384]);
        assert_close(f64::from(r.scan_angle_rad), -0.254035, 5e-7, "scan angle");
        // PDAL's scan angle rank of point 0 (deg), which PDAL multiplies by 180 in `f32`.
        assert_close(
            f64::from(r.scan_angle_rad).to_degrees(),
            -14.555161476135254,
            2e-6,
            "scan angle deg",
        );
        // Stored as -7.7239893089919 rad, 2 pi below -82.552 deg.
        assert_close(r.lon_rad, -7.7239893089919 + TAU, 1e-15, "lon");
        assert_close(r.lon_rad.to_degrees(), -82.551988409405, 1e-9, "lon deg");
        assert_close(r.lat_rad, 0.637670279561355, 1e-15, "lat");
        assert_close(
            f64::from(r.elevation_m),
            1140.5926513671875,
            0.0,
            "elevation",
        );
    }

    #[test]
    fn all_1000_records_read_in_chunks_from_the_first_to_the_last_header_time() {
        let mut reader = CsdReader::open(&sample_path()).unwrap();
        let mut chunk = Vec::new();
        let mut all = Vec::new();
        while reader.read_chunk(&mut chunk, 77).unwrap() > 0 {
            assert!(chunk.len() == 77 || all.len() + chunk.len() == 1000);
            all.extend_from_slice(&chunk);
        }
        assert_eq!(all.len(), 1000);
        assert_eq!(all[0].gps_time_s, reader.header().min_time_s);
        assert_eq!(all[999].gps_time_s, reader.header().max_time_s);
        assert!(all.iter().all(|r| r.lon_rad.abs() <= PI));
        assert_eq!(reader.read_chunk(&mut chunk, 77).unwrap(), 0);
    }

    #[test]
    fn the_last_echo_slot_adds_an_echo_only_beyond_the_others() {
        let (_, records) = read_csd(&sample_path()).unwrap();
        let mut pulses = Vec::new();
        for r in &records {
            let before = pulses.len();
            r.pulses(&mut pulses);
            assert_eq!(pulses.len() - before, usize::from(r.echo_count()));
        }
        // 895 pulses of one echo, 75 of two, 28 of three and 2 of four.
        assert_eq!(pulses.len(), 895 + 2 * 75 + 3 * 28 + 4 * 2);

        let mut out = Vec::new();
        records[0].pulses(&mut out);
        assert_eq!(out.len(), 1);
        let p = out[0];
        assert_eq!(p.time_s, records[0].gps_time_s);
        assert_eq!(p.range_m, 827.356689453125);
        assert_eq!(p.scan_angle_rad, records[0].scan_angle_rad);
        assert_eq!(p.along_angle_rad, 0.0);
        assert_eq!(p.intensity, 384);
        assert_eq!((p.return_number, p.number_of_returns, p.flags), (1, 1, 0));

        // Pulse 2: 824.11 m (52) and 827.59 m (191); the last slot, 827.66 m (191), is the
        // second echo again.
        out.clear();
        records[2].pulses(&mut out);
        let echoes: Vec<_> = out
            .iter()
            .map(|p| {
                (
                    p.range_m as f32,
                    p.intensity,
                    p.return_number,
                    p.number_of_returns,
                )
            })
            .collect();
        assert_eq!(
            echoes,
            vec![(824.1077, 52, 1, 2), (827.5908, 191, 2, 2)],
            "{out:?}"
        );

        // Pulse 16: the last slot is a fourth echo, 3.8 m beyond the third.
        out.clear();
        records[16].pulses(&mut out);
        let ranges_m: Vec<f32> = out.iter().map(|p| p.range_m as f32).collect();
        assert_eq!(ranges_m, records[16].ranges_m.to_vec());
        assert_eq!(out[3].return_number, 4);
        assert_eq!(out[3].number_of_returns, 4);
        assert_eq!(out[3].intensity, 68);
    }

    #[test]
    fn a_pulse_without_echo_or_with_a_zero_count_yields_no_pulse() {
        let mut out = Vec::new();
        let empty = CsdRecord {
            return_count: 1,
            ..Default::default()
        };
        empty.pulses(&mut out);
        assert!(out.is_empty());
        let zero_count = CsdRecord {
            return_count: 0,
            ranges_m: [800.0, 0.0, 0.0, 800.01],
            ..Default::default()
        };
        zero_count.pulses(&mut out);
        assert!(out.is_empty());
        let last_only = CsdRecord {
            return_count: 1,
            ranges_m: [0.0, 0.0, 0.0, 800.0],
            intensities: [0, 0, 0, 7],
            ..Default::default()
        };
        last_only.pulses(&mut out);
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].range_m, out[0].intensity), (800.0, 7));
    }

    #[test]
    fn csd_attitude_and_beam_are_lidarmills_after_the_axis_swap() {
        // The CSD frames: body x right, y forward, z up; local level east, north, up.
        // M(r, p, h) = Rz(-h) Rx(p) Ry(r) there.
        let csd_body_to_enu = |r: f64, p: f64, h: f64| rot_z(-h) * rot_x(p) * rot_y(r);
        let forward = Vector3::new(0.0, 1.0, 0.0);
        let starboard = Vector3::new(1.0, 0.0, 0.0);
        // Heading clockwise from north, pitch nose up, roll starboard wing down.
        let h_enu = csd_body_to_enu(0.0, 0.0, 0.5) * forward;
        assert!((h_enu - Vector3::new(0.5f64.sin(), 0.5f64.cos(), 0.0)).norm() < 1e-15);
        assert!((csd_body_to_enu(0.0, 0.1, 0.0) * forward).z > 0.09);
        assert!((csd_body_to_enu(0.1, 0.0, 0.0) * starboard).z < -0.09);
        let swap = NED_TO_ENU;
        for (r, p, h) in [
            (0.1, -0.2, 2.9),
            (-0.0087, 0.0164, -0.7388),
            (0.5, 0.3, -3.0),
        ] {
            let lidarmill = Rotation3::from_euler_angles(r, p, h);
            let swapped = swap * csd_body_to_enu(r, p, h) * swap;
            assert!((swapped.matrix() - lidarmill.matrix()).amax() < 1e-15);
        }
        let scan_rad: f64 = -0.254;
        let beam_csd = Vector3::new(scan_rad.sin(), 0.0, -scan_rad.cos());
        let beam_lidarmill = Vector3::new(0.0, scan_rad.sin(), scan_rad.cos());
        assert!((swap * beam_csd - beam_lidarmill).norm() < 1e-16);
    }

    #[test]
    fn point_0_georeferenced_rigorously_is_pdals_point_without_its_flat_earth_step() {
        let (header, records) = read_csd(&sample_path()).unwrap();
        let trajectory = sample_trajectory(&records);
        let crs = Crs::utm_for(36.53, -82.55).unwrap();
        let georef = Georeferencer::new(&trajectory, header.calibration(), &crs);
        let r = records[0];
        let pose = trajectory.pose(r.gps_time_s).unwrap();
        let (Ecef(rigorous_m), _) = georef.measurement_to_ecef(
            &pose,
            f64::from(r.ranges_m[0]),
            f64::from(r.scan_angle_rad),
            0.0,
        );
        let scanner = Geodetic {
            lat_rad: r.lat_rad,
            lon_rad: r.lon_rad,
            h_m: f64::from(r.elevation_m),
        };
        let ned_to_ecef_0 = ned_to_ecef(scanner.lat_rad, scanner.lon_rad);
        let pdal =
            Geodetic::from_degrees(PDAL_POINT_0_LAT_DEG, PDAL_POINT_0_LON_DEG, PDAL_POINT_0_H_M);

        // lidarmill's offset with PDAL's step applied is PDAL's point.
        let ned_m = ned_to_ecef_0.transpose() * (rigorous_m - pose.position_ecef_m);
        let with_step = flat_earth_step(scanner, ned_m);
        let with_step_m = distance_m(with_step, pdal);
        assert!(with_step_m < 1e-6, "{with_step_m} m");

        // PDAL's point with its step undone is lidarmill's rigorous point.
        let pdal_ned_m = flat_earth_step_undone(scanner, pdal);
        let undone_m = (pose.position_ecef_m + ned_to_ecef_0 * pdal_ned_m - rigorous_m).norm();
        assert!(undone_m < 1e-6, "{undone_m} m");

        // As published, PDAL's point is 14.3 mm from the rigorous one: 4.0 mm in height
        // (curvature over the 226 m horizontal offset), 13.8 mm across.
        let rigorous = WGS84.to_geodetic(Ecef(rigorous_m));
        let total_m = distance_m(rigorous, pdal);
        let vertical_m = rigorous.h_m - pdal.h_m;
        let horizontal_m = (total_m * total_m - vertical_m * vertical_m).sqrt();
        let offset_m = (ned_m.x * ned_m.x + ned_m.y * ned_m.y).sqrt();
        assert_close(total_m, 0.0143, 0.0002, "rigorous to PDAL");
        assert_close(vertical_m, 0.0040, 0.0002, "height");
        assert_close(horizontal_m, 0.0138, 0.0002, "across");
        assert_close(offset_m, 226.4, 0.1, "horizontal offset");
        assert_close(
            vertical_m,
            offset_m * offset_m / (2.0 * radii_m(scanner.lat_rad).1),
            0.0002,
            "curvature drop",
        );
    }

    #[test]
    fn reading_the_imu_offsets_as_a_lever_arm_misses_pdals_point_by_metres() {
        let (header, records) = read_csd(&sample_path()).unwrap();
        let trajectory = sample_trajectory(&records);
        let crs = Crs::utm_for(36.53, -82.55).unwrap();
        let [roll_rad, pitch_rad, heading_rad] = header.misalignment_rad;
        let lever_arm = Calibration {
            boresight_roll_rad: roll_rad,
            boresight_pitch_rad: pitch_rad,
            boresight_heading_rad: heading_rad,
            // The IMU offsets as metres, right-forward-up swapped to forward-right-down.
            lever_arm_body_m: NED_TO_ENU * Vector3::from(header.imu_offsets_rad),
            ..Calibration::default()
        };
        let georef = Georeferencer::new(&trajectory, lever_arm, &crs);
        let r = records[0];
        let pose = trajectory.pose(r.gps_time_s).unwrap();
        let (point, _) = georef.measurement_to_ecef(
            &pose,
            f64::from(r.ranges_m[0]),
            f64::from(r.scan_angle_rad),
            0.0,
        );
        let pdal =
            Geodetic::from_degrees(PDAL_POINT_0_LAT_DEG, PDAL_POINT_0_LON_DEG, PDAL_POINT_0_H_M);
        let miss_m = distance_m(WGS84.to_geodetic(point), pdal);
        assert!(miss_m > 1.8, "{miss_m} m");
    }

    #[test]
    fn every_echo_of_the_sample_georeferences_at_its_range_below_the_scanner() {
        let (header, records) = read_csd(&sample_path()).unwrap();
        let trajectory = sample_trajectory(&records);
        let crs = Crs::utm_for(36.53, -82.55).unwrap();
        let georef = Georeferencer::new(&trajectory, header.calibration(), &crs);
        let mut pulses = Vec::new();
        let mut checked = 0;
        for r in &records {
            pulses.clear();
            r.pulses(&mut pulses);
            let scanner_m = WGS84
                .to_ecef(Geodetic {
                    lat_rad: r.lat_rad,
                    lon_rad: r.lon_rad,
                    h_m: f64::from(r.elevation_m),
                })
                .0;
            for p in &pulses {
                let point = georef.georeference_ecef(p).unwrap();
                assert!(point.0.iter().all(|c| c.is_finite()));
                let distance_m = (point.0 - scanner_m).norm();
                assert_close(distance_m, p.range_m, 1e-6, "distance to the scanner");
                // Off nadir by at most the scan angle (<= 0.26 rad), roll, pitch and boresight.
                let drop_m = f64::from(r.elevation_m) - WGS84.to_geodetic(point).h_m;
                assert!(
                    drop_m > p.range_m * 0.95 && drop_m < p.range_m,
                    "drop {drop_m} m at range {} m",
                    p.range_m
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 1137);
    }

    #[test]
    fn a_truncated_file_is_refused_naming_its_trailing_partial_record() {
        let bytes = sample_bytes();
        let (file, message) = error_of("truncated.csd", &bytes[..bytes.len() - 30]);
        assert_eq!(
            message,
            format!(
                "{file}: record area 68970 bytes is not a multiple of the 69-byte record (trailing 39 bytes at byte 70979)"
            )
        );
    }

    #[test]
    fn a_file_cut_after_a_whole_record_is_refused_naming_the_record_count() {
        let bytes = sample_bytes();
        let (file, message) = error_of("cut.csd", &bytes[..bytes.len() - 69]);
        assert_eq!(
            message,
            format!(
                "{file}: byte 124, record_count: the header announces 1000 records, but the record area from byte 2048 to the end of the file at byte 70979 holds 999"
            )
        );
    }

    #[test]
    fn a_truncated_stream_is_refused_where_it_ends() {
        let bytes = sample_bytes();
        let read_all = |bytes: Vec<u8>| {
            let mut reader =
                CsdReader::from_reader("pipe.csd", Box::new(std::io::Cursor::new(bytes)), None)
                    .unwrap();
            let mut chunk = Vec::new();
            let mut n = 0;
            loop {
                match reader.read_chunk(&mut chunk, 100) {
                    Ok(0) => panic!("accepted {n} records"),
                    Ok(k) => n += k,
                    Err(e) => return (n, e.to_string()),
                }
            }
        };
        // The chunk that meets the end is the error: 9 chunks of 100 came before it.
        let (n, message) = read_all(bytes[..bytes.len() - 69].to_vec());
        assert_eq!(n, 900);
        assert_eq!(
            message,
            "pipe.csd: byte 70979: the data ends here, before the 71048 bytes announced"
        );
        let (n, message) = read_all(bytes[..bytes.len() - 30].to_vec());
        assert_eq!(n, 900);
        assert_eq!(
            message,
            "pipe.csd: record area 68970 bytes is not a multiple of the 69-byte record (trailing 39 bytes at byte 70979)"
        );
    }

    #[test]
    fn wrong_header_sizes_are_refused_naming_the_header_size_field() {
        let with_header_size = |header_size_bytes: u16| {
            let mut bytes = small_file(2);
            bytes[104..106].copy_from_slice(&header_size_bytes.to_le_bytes());
            error_of("size.csd", &bytes)
        };
        let (file, message) = with_header_size(1000);
        assert_eq!(
            message,
            format!(
                "{file}: byte 104, header_size_bytes: 1000 bytes is smaller than the header's 1218 bytes of fields"
            )
        );
        let (file, message) = with_header_size(4096);
        assert_eq!(
            message,
            format!(
                "{file}: byte 104, header_size_bytes: 4096 bytes is larger than the whole file (2186 bytes)"
            )
        );
        let (file, message) = with_header_size(2047);
        assert_eq!(
            message,
            format!(
                "{file}: byte 104, header_size_bytes: 2047 bytes leaves a record area of 139 bytes, not a multiple of the 69-byte record; the file's 2186 bytes hold the 2 records announced after a 2048-byte header"
            )
        );
        // A whole record off: the count no longer fits.
        let (file, message) = with_header_size(2048 + 69);
        assert_eq!(
            message,
            format!(
                "{file}: byte 124, record_count: the header announces 2 records, but the record area from byte 2117 to the end of the file at byte 2186 holds 1"
            )
        );
    }

    #[test]
    fn a_file_shorter_than_the_header_fields_or_not_csd_is_refused() {
        let bytes = sample_bytes();
        let (file, message) = error_of("short.csd", &bytes[..1000]);
        assert_eq!(
            message,
            format!(
                "{file}: byte 1000: the file ends inside the 1218 bytes of the CSD header's fields"
            )
        );
        let mut sbet_like = small_file(1);
        sbet_like[..4].copy_from_slice(b"LAS\0");
        let (file, message) = error_of("not.csd", &sbet_like);
        assert_eq!(
            message,
            format!(
                "{file}: byte 0, signature: bytes 4C 41 53 00 are not the CSD signature 43 53 44 00 (\"CSD\")"
            )
        );
        let mut bad_angle = small_file(1);
        bad_angle[1186..1194].copy_from_slice(&f64::NAN.to_le_bytes());
        let (file, message) = error_of("angle.csd", &bad_angle);
        assert_eq!(
            message,
            format!("{file}: byte 1186, imu_offsets_rad[1] (pitch): NaN is not a finite number")
        );
        let mut many_strips = small_file(1);
        many_strips[128..130].copy_from_slice(&257u16.to_le_bytes());
        let (file, message) = error_of("strips.csd", &many_strips);
        assert_eq!(
            message,
            format!(
                "{file}: byte 128, strip_count: 257 strips is more than the header's 256 slots"
            )
        );
    }

    #[test]
    fn a_header_size_above_2048_skips_its_free_space() {
        let small = small_file(2);
        let mut bytes = small[..2048].to_vec();
        bytes.extend_from_slice(&[0u8; 100]);
        bytes.extend_from_slice(&small[2048..]);
        bytes[104..106].copy_from_slice(&2148u16.to_le_bytes());
        let path = temp_file("large-header.csd", &bytes);
        let read = read_csd(&path);
        std::fs::remove_file(&path).unwrap();
        let (header, records) = read.unwrap();
        assert_eq!(header.header_size_bytes, 2148);
        assert_eq!(records.len(), 2);
        assert_eq!(f64::from(records[0].ranges_m[0]), 827.356689453125);
    }

    #[test]
    fn bad_records_are_refused_naming_the_record_offset_and_the_field() {
        // Record 1 starts at byte 2048 + 69 = 2117.
        let with_record_1 = |at: usize, value: &[u8]| {
            let mut bytes = small_file(3);
            bytes[2117 + at..2117 + at + value.len()].copy_from_slice(value);
            error_of("bad.csd", &bytes)
        };
        let (file, message) = with_record_1(8, &[7]);
        assert_eq!(
            message,
            format!("{file}: byte 2117, return_count: 7 is outside [0, 4]")
        );
        let (file, message) = with_record_1(13, &f32::NAN.to_le_bytes());
        assert_eq!(
            message,
            format!("{file}: byte 2117, ranges_m[1]: NaN is not a finite number")
        );
        let (file, message) = with_record_1(21, &(-1.5f32).to_le_bytes());
        assert_eq!(
            message,
            format!("{file}: byte 2117, ranges_m[3]: -1.5 is outside [0, 100000] m")
        );
        let (file, message) = with_record_1(49, &2.0f64.to_le_bytes());
        assert_eq!(
            message,
            format!("{file}: byte 2117, lat_rad: 2 is outside [-pi/2, pi/2] rad")
        );
        let (file, message) = with_record_1(57, &13.0f64.to_le_bytes());
        assert_eq!(
            message,
            format!("{file}: byte 2117, lon_rad: 13 is outside [-4*pi, 4*pi] rad")
        );
        let (file, message) = with_record_1(0, &f64::INFINITY.to_le_bytes());
        assert_eq!(
            message,
            format!("{file}: byte 2117, gps_time_s: inf is not a finite number")
        );
        let (file, message) = with_record_1(65, &1e9f32.to_le_bytes());
        assert_eq!(
            message,
            format!("{file}: byte 2117, elevation_m: 1000000000 is outside [-10000, 100000] m")
        );
        // 10 ms before record 0.
        let (file, message) = with_record_1(0, &575_644.734_845_639_f64.to_le_bytes());
        assert_eq!(
            message,
            format!(
                "{file}: byte 2117: time 575644.734845639 s goes back 0.01 s from the latest earlier time 575644.744845639 s (more than 1 ms)"
            )
        );
    }

    #[test]
    fn a_time_going_back_less_than_a_millisecond_is_accepted() {
        let mut bytes = small_file(3);
        let time_s = 575644.744845639 - 0.0005;
        bytes[2117..2125].copy_from_slice(&f64::to_le_bytes(time_s));
        let path = temp_file("jitter.csd", &bytes);
        let read = read_csd(&path);
        std::fs::remove_file(&path).unwrap();
        assert_eq!(read.unwrap().1[1].gps_time_s, time_s);
    }

    #[test]
    fn longitudes_normalise_into_minus_pi_to_pi() {
        for (stored_rad, expected_rad) in [
            (0.5, 0.5),
            (PI, PI),
            (-PI, PI),
            (3.0 * PI / 2.0, -PI / 2.0),
            (-7.7239893089919, -7.7239893089919 + TAU),
            (4.0 * PI - 0.25, -0.25),
            (-4.0 * PI + 0.25, 0.25),
        ] {
            assert_close(normalized_lon_rad(stored_rad), expected_rad, 1e-14, "lon");
        }
    }

    #[test]
    fn the_reader_can_move_to_another_thread() {
        fn assert_send<T: Send>() {}
        assert_send::<CsdReader>();
    }
}
