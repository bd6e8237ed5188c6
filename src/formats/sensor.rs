//! Sensor configuration (`sensor.json`), FORMATS.md section 4.
//!
//! ```json
//! {
//!   "name": "Mars-LiDAR SN01",
//!   "lever_arm_m": [0.12, -0.35, 0.21],
//!   "boresight_deg": {"roll": 0.0, "pitch": 0.0, "heading": 0.0},
//!   "range_offset_m": 0.0,
//!   "scanner": {"pattern": "line", "fov_deg": 60, "pulse_rate_hz": 100000, "scan_rate_hz": 50},
//!   "error_budget": {"range_m": 0.02, "scan_angle_deg": 0.001, "gnss_horizontal_m": 0.05,
//!                    "gnss_vertical_m": 0.08, "roll_pitch_deg": 0.005, "heading_deg": 0.008,
//!                    "boresight_deg": 0.002, "beam_divergence_mrad": 0.3}
//! }
//! ```
//!
//! The calibration terms, in the georeferencing equation of FORMATS.md section 1
//! (`X_e = P_e + R_e_n R_n_b (a_b + R_b_s (rho + rho0) u_s)`):
//!
//! - `lever_arm_m` = `a_b`, body frame (x forward, y right, z down), from the IMU centre to the
//!   scanner origin (m);
//! - `boresight_deg` = (`d_roll`, `d_pitch`, `d_heading`), `R_b_s = Rz(d_heading) Ry(d_pitch)
//!   Rx(d_roll)` (degrees here, radians once read);
//! - `range_offset_m` = `rho0`, added to every measured range (m);
//! - `scan_angle_scale`, `scan_angle_offset_deg`: `theta' = scale * theta + offset` (defaults 1
//!   and 0);
//! - `time_offset_s`: added to every pulse time before the trajectory is looked up (default 0).
//!
//! Unknown top-level keys are ignored (forward compatibility); unknown keys inside `scanner`,
//! `boresight_deg` and `error_budget` are rejected, so a misspelt key never silently defaults.
//! [`SensorConfig::validate`] checks the ranges below, naming the field path.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{FormatError, Place, display_name, invalid, io_error, json_error};

/// Largest lever arm component and norm accepted (m, exclusive).
pub const MAX_LEVER_ARM_M: f64 = 10.0;
/// Largest boresight angle magnitude accepted (deg, inclusive).
pub const MAX_BORESIGHT_DEG: f64 = 45.0;
/// Largest range offset magnitude accepted (m, exclusive).
pub const MAX_RANGE_OFFSET_M: f64 = 100.0;
/// Scan angle scale accepted: the open interval (0.5, 1.5).
pub const SCAN_ANGLE_SCALE_RANGE: (f64, f64) = (0.5, 1.5);
/// Largest scan angle offset magnitude accepted (deg, inclusive).
pub const MAX_SCAN_ANGLE_OFFSET_DEG: f64 = 45.0;

/// Scanner installation angles relative to the IMU (deg), `R_b_s = Rz(heading) Ry(pitch)
/// Rx(roll)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoresightDeg {
    pub roll: f64,
    pub pitch: f64,
    pub heading: f64,
}

impl BoresightDeg {
    /// (roll, pitch, heading) in radians.
    pub fn to_rad(&self) -> [f64; 3] {
        [
            self.roll.to_radians(),
            self.pitch.to_radians(),
            self.heading.to_radians(),
        ]
    }
}

/// How the scanner sweeps its beam. Only `"line"` is supported.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", try_from = "String")]
pub enum ScanPattern {
    /// One across-track line per sweep (`along_angle_rad` = 0).
    Line,
}

/// The `pattern` values this version supports.
pub const SUPPORTED_SCAN_PATTERNS: [&str; 1] = ["line"];

impl TryFrom<String> for ScanPattern {
    type Error = String;

    fn try_from(s: String) -> Result<Self, String> {
        match s.as_str() {
            "line" => Ok(ScanPattern::Line),
            _ => Err(format!(
                "scan pattern {s:?} is not supported (supported: {})",
                SUPPORTED_SCAN_PATTERNS.join(", ")
            )),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScannerConfig {
    pub pattern: ScanPattern,
    /// Full field of view across track (deg), in (0, 180).
    pub fov_deg: f64,
    pub pulse_rate_hz: f64,
    /// Sweeps (lines) per second.
    pub scan_rate_hz: f64,
}

/// One-sigma uncertainties of the measurements, for the propagated-uncertainty report.
///
/// Defaults (FORMATS.md section 4's example, used for a missing `error_budget` or missing keys
/// in it): `range_m` 0.02, `scan_angle_deg` 0.001, `gnss_horizontal_m` 0.05, `gnss_vertical_m`
/// 0.08, `roll_pitch_deg` 0.005, `heading_deg` 0.008, `boresight_deg` 0.002,
/// `beam_divergence_mrad` 0.3.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ErrorBudget {
    pub range_m: f64,
    pub scan_angle_deg: f64,
    pub gnss_horizontal_m: f64,
    pub gnss_vertical_m: f64,
    pub roll_pitch_deg: f64,
    pub heading_deg: f64,
    pub boresight_deg: f64,
    /// Full-angle beam divergence (mrad).
    pub beam_divergence_mrad: f64,
}

impl Default for ErrorBudget {
    fn default() -> Self {
        ErrorBudget {
            range_m: 0.02,
            scan_angle_deg: 0.001,
            gnss_horizontal_m: 0.05,
            gnss_vertical_m: 0.08,
            roll_pitch_deg: 0.005,
            heading_deg: 0.008,
            boresight_deg: 0.002,
            beam_divergence_mrad: 0.3,
        }
    }
}

fn one() -> f64 {
    1.0
}

/// A sensor's configuration and current calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorConfig {
    pub name: String,
    /// Body frame (x forward, y right, z down), IMU centre to scanner origin (m).
    pub lever_arm_m: [f64; 3],
    pub boresight_deg: BoresightDeg,
    /// Added to every measured range (m).
    pub range_offset_m: f64,
    #[serde(default = "one")]
    pub scan_angle_scale: f64,
    #[serde(default)]
    pub scan_angle_offset_deg: f64,
    /// Added to every pulse time before the trajectory is looked up (s).
    #[serde(default)]
    pub time_offset_s: f64,
    pub scanner: ScannerConfig,
    #[serde(default)]
    pub error_budget: ErrorBudget,
}

impl SensorConfig {
    /// Parses and validates; `file` names the source in messages. A syntax or type error gives
    /// the line and column, a validation error the field path.
    ///
    /// ```
    /// # use lidarmill::formats::sensor::SensorConfig;
    /// let json = r#"{"name": "s", "lever_arm_m": [0, 0, 0],
    ///   "boresight_deg": {"roll": 0, "pitch": 0, "heading": 0}, "range_offset_m": 0,
    ///   "scanner": {"pattern": "line", "fov_deg": 190, "pulse_rate_hz": 1e5, "scan_rate_hz": 50}}"#;
    /// let e = SensorConfig::from_json_str("sensor.json", json).unwrap_err();
    /// assert_eq!(e.to_string(), "sensor.json: scanner.fov_deg: 190 is outside (0, 180)");
    /// ```
    pub fn from_json_str(file: &str, s: &str) -> Result<Self, FormatError> {
        let config: SensorConfig = serde_json::from_str(s).map_err(|e| json_error(file, &e))?;
        config.validate(file)?;
        Ok(config)
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let text = std::fs::read_to_string(path).map_err(io_error(&name))?;
        Self::from_json_str(&name, &text)
    }

    /// Checks every number is finite and in range: `scanner.fov_deg` in (0, 180), the rates > 0,
    /// lever arm components and norm under 10 m, boresight angles within +-45 deg,
    /// `|range_offset_m|` < 100, `scan_angle_scale` in (0.5, 1.5), `|scan_angle_offset_deg|` <= 45,
    /// error budget values >= 0.
    pub fn validate(&self, file: &str) -> Result<(), FormatError> {
        check_lever_arm(file, "lever_arm_m", &self.lever_arm_m)?;
        check_boresight(file, "boresight_deg", &self.boresight_deg)?;
        check_range_offset(file, "range_offset_m", self.range_offset_m)?;
        check_scan_terms(
            file,
            self.scan_angle_scale,
            self.scan_angle_offset_deg,
            self.time_offset_s,
        )?;
        let s = &self.scanner;
        check(
            file,
            "scanner.fov_deg",
            s.fov_deg,
            |v| v > 0.0 && v < 180.0,
            "(0, 180)",
        )?;
        check(
            file,
            "scanner.pulse_rate_hz",
            s.pulse_rate_hz,
            |v| v > 0.0,
            "(0, inf)",
        )?;
        check(
            file,
            "scanner.scan_rate_hz",
            s.scan_rate_hz,
            |v| v > 0.0,
            "(0, inf)",
        )?;
        let b = &self.error_budget;
        for (field, value) in [
            ("range_m", b.range_m),
            ("scan_angle_deg", b.scan_angle_deg),
            ("gnss_horizontal_m", b.gnss_horizontal_m),
            ("gnss_vertical_m", b.gnss_vertical_m),
            ("roll_pitch_deg", b.roll_pitch_deg),
            ("heading_deg", b.heading_deg),
            ("boresight_deg", b.boresight_deg),
            ("beam_divergence_mrad", b.beam_divergence_mrad),
        ] {
            check_sigma(file, &format!("error_budget.{field}"), value)?;
        }
        Ok(())
    }

    /// Pretty-printed JSON, as read by [`SensorConfig::from_json_str`].
    pub fn to_json_pretty(&self) -> String {
        // Cannot fail: every map key is a string and every value a plain number or string.
        serde_json::to_string_pretty(self).expect("a SensorConfig serializes to JSON")
    }
}

/// `value` is finite and `ok`, else an error at `path` saying the `allowed` interval.
pub(super) fn check(
    file: &str,
    path: &str,
    value: f64,
    ok: impl Fn(f64) -> bool,
    allowed: &str,
) -> Result<(), FormatError> {
    if !value.is_finite() {
        return Err(FormatError::NonFinite {
            file: file.to_string(),
            place: Place::field(path),
            value,
        });
    }
    if !ok(value) {
        return Err(FormatError::OutOfRange {
            file: file.to_string(),
            place: Place::field(path),
            value,
            allowed: allowed.to_string(),
        });
    }
    Ok(())
}

/// A finite number (no range).
pub(super) fn check_finite(file: &str, path: &str, value: f64) -> Result<(), FormatError> {
    check(file, path, value, |_| true, "")
}

/// A one-sigma value: finite and >= 0.
pub(super) fn check_sigma(file: &str, path: &str, value: f64) -> Result<(), FormatError> {
    check(file, path, value, |v| v >= 0.0, "[0, inf)")
}

pub(super) fn check_lever_arm(
    file: &str,
    path: &str,
    lever_arm_m: &[f64; 3],
) -> Result<(), FormatError> {
    for (i, &component_m) in lever_arm_m.iter().enumerate() {
        check(
            file,
            &format!("{path}[{i}]"),
            component_m,
            |v| v.abs() < MAX_LEVER_ARM_M,
            "(-10, 10) m",
        )?;
    }
    let norm_m = lever_arm_m.iter().map(|c| c * c).sum::<f64>().sqrt();
    if norm_m >= MAX_LEVER_ARM_M {
        return Err(invalid(
            file,
            Place::field(path),
            format!("length {norm_m} m is not under {MAX_LEVER_ARM_M} m"),
        ));
    }
    Ok(())
}

pub(super) fn check_boresight(file: &str, path: &str, b: &BoresightDeg) -> Result<(), FormatError> {
    for (axis, angle_deg) in [("roll", b.roll), ("pitch", b.pitch), ("heading", b.heading)] {
        check(
            file,
            &format!("{path}.{axis}"),
            angle_deg,
            |v| v.abs() <= MAX_BORESIGHT_DEG,
            "[-45, 45] deg",
        )?;
    }
    Ok(())
}

pub(super) fn check_range_offset(
    file: &str,
    path: &str,
    range_offset_m: f64,
) -> Result<(), FormatError> {
    check(
        file,
        path,
        range_offset_m,
        |v| v.abs() < MAX_RANGE_OFFSET_M,
        "(-100, 100) m",
    )
}

pub(super) fn check_scan_terms(
    file: &str,
    scan_angle_scale: f64,
    scan_angle_offset_deg: f64,
    time_offset_s: f64,
) -> Result<(), FormatError> {
    let (low, high) = SCAN_ANGLE_SCALE_RANGE;
    check(
        file,
        "scan_angle_scale",
        scan_angle_scale,
        |v| v > low && v < high,
        "(0.5, 1.5)",
    )?;
    check(
        file,
        "scan_angle_offset_deg",
        scan_angle_offset_deg,
        |v| v.abs() <= MAX_SCAN_ANGLE_OFFSET_DEG,
        "[-45, 45] deg",
    )?;
    check_finite(file, "time_offset_s", time_offset_s)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::temp_file;
    use super::*;

    /// FORMATS.md section 4, verbatim.
    const EXAMPLE: &str = r#"{
  "name": "Mars-LiDAR SN01",
  "lever_arm_m": [0.12, -0.35, 0.21],
  "boresight_deg": {"roll": 0.0, "pitch": 0.0, "heading": 0.0},
  "range_offset_m": 0.0,
  "scanner": {"pattern": "line", "fov_deg": 60, "pulse_rate_hz": 100000, "scan_rate_hz": 50},
  "error_budget": {"range_m": 0.02, "scan_angle_deg": 0.001, "gnss_horizontal_m": 0.05,
                   "gnss_vertical_m": 0.08, "roll_pitch_deg": 0.005, "heading_deg": 0.008,
                   "boresight_deg": 0.002, "beam_divergence_mrad": 0.3}
}"#;

    fn example() -> SensorConfig {
        SensorConfig::from_json_str("sensor.json", EXAMPLE).unwrap()
    }

    fn error_with(edit: impl Fn(&mut SensorConfig)) -> String {
        let mut c = example();
        edit(&mut c);
        c.validate("sensor.json").unwrap_err().to_string()
    }

    #[test]
    fn the_formats_example_parses_with_its_values_and_defaults() {
        let c = example();
        assert_eq!(c.name, "Mars-LiDAR SN01");
        assert_eq!(c.lever_arm_m, [0.12, -0.35, 0.21]);
        assert_eq!(
            c.boresight_deg,
            BoresightDeg {
                roll: 0.0,
                pitch: 0.0,
                heading: 0.0
            }
        );
        assert_eq!(c.range_offset_m, 0.0);
        assert_eq!(c.scan_angle_scale, 1.0);
        assert_eq!(c.scan_angle_offset_deg, 0.0);
        assert_eq!(c.time_offset_s, 0.0);
        assert_eq!(c.scanner.pattern, ScanPattern::Line);
        assert_eq!(c.scanner.fov_deg, 60.0);
        assert_eq!(c.scanner.pulse_rate_hz, 100000.0);
        assert_eq!(c.scanner.scan_rate_hz, 50.0);
        assert_eq!(c.error_budget.gnss_vertical_m, 0.08);
        assert_eq!(c.error_budget.beam_divergence_mrad, 0.3);
    }

    #[test]
    fn the_default_error_budget_is_the_formats_example() {
        assert_eq!(example().error_budget, ErrorBudget::default());
        let without: serde_json::Value = {
            let mut v: serde_json::Value = serde_json::from_str(EXAMPLE).unwrap();
            v.as_object_mut().unwrap().remove("error_budget");
            v
        };
        let c = SensorConfig::from_json_str("s.json", &without.to_string()).unwrap();
        assert_eq!(c.error_budget, ErrorBudget::default());
        let partial = EXAMPLE.replace(r#""range_m": 0.02,"#, r#""range_m": 0.05,"#);
        let partial = partial.replace(r#""scan_angle_deg": 0.001, "#, "");
        let c = SensorConfig::from_json_str("s.json", &partial).unwrap();
        assert_eq!(c.error_budget.range_m, 0.05);
        assert_eq!(c.error_budget.scan_angle_deg, 0.001);
    }

    #[test]
    fn the_config_round_trips_through_pretty_json_and_a_file() {
        let mut c = example();
        c.time_offset_s = 1.5e-5;
        c.scan_angle_scale = 1.001;
        let path = temp_file("sensor.json", c.to_json_pretty().as_bytes());
        let back = SensorConfig::load(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn each_validation_rule_is_rejected_with_its_field_path() {
        type Edit = fn(&mut SensorConfig);
        let cases: [(Edit, &str); 13] = [
            (
                |c| c.scanner.fov_deg = 190.0,
                "scanner.fov_deg: 190 is outside (0, 180)",
            ),
            (
                |c| c.scanner.fov_deg = 0.0,
                "scanner.fov_deg: 0 is outside (0, 180)",
            ),
            (
                |c| c.scanner.pulse_rate_hz = 0.0,
                "scanner.pulse_rate_hz: 0 is outside (0, inf)",
            ),
            (
                |c| c.scanner.scan_rate_hz = -5.0,
                "scanner.scan_rate_hz: -5 is outside (0, inf)",
            ),
            (
                |c| c.lever_arm_m[1] = -10.5,
                "lever_arm_m[1]: -10.5 is outside (-10, 10) m",
            ),
            (
                |c| c.boresight_deg.heading = 46.0,
                "boresight_deg.heading: 46 is outside [-45, 45] deg",
            ),
            (
                |c| c.range_offset_m = -100.0,
                "range_offset_m: -100 is outside (-100, 100) m",
            ),
            (
                |c| c.scan_angle_scale = 1.5,
                "scan_angle_scale: 1.5 is outside (0.5, 1.5)",
            ),
            (
                |c| c.scan_angle_offset_deg = 50.0,
                "scan_angle_offset_deg: 50 is outside [-45, 45] deg",
            ),
            (
                |c| c.time_offset_s = f64::NAN,
                "time_offset_s: NaN is not a finite number",
            ),
            (
                |c| c.boresight_deg.roll = f64::INFINITY,
                "boresight_deg.roll: inf is not a finite number",
            ),
            (
                |c| c.error_budget.heading_deg = -0.1,
                "error_budget.heading_deg: -0.1 is outside [0, inf)",
            ),
            (
                |c| c.error_budget.beam_divergence_mrad = f64::NAN,
                "error_budget.beam_divergence_mrad: NaN is not a finite number",
            ),
        ];
        for (edit, expected) in cases {
            assert_eq!(error_with(edit), format!("sensor.json: {expected}"));
        }
        // Every component under 10 m, the length over.
        assert_eq!(
            error_with(|c| c.lever_arm_m = [7.0, 7.5, 0.0]),
            "sensor.json: lever_arm_m: length 10.259142264341596 m is not under 10 m"
        );
    }

    #[test]
    fn validation_runs_when_parsing() {
        let text = EXAMPLE.replace(r#""fov_deg": 60"#, r#""fov_deg": 190"#);
        let e = SensorConfig::from_json_str("sensor.json", &text).unwrap_err();
        assert_eq!(
            e.to_string(),
            "sensor.json: scanner.fov_deg: 190 is outside (0, 180)"
        );
    }

    #[test]
    fn a_syntax_error_gives_the_line_and_column() {
        let text = EXAMPLE.replace(r#""range_offset_m": 0.0,"#, r#""range_offset_m": 0.0"#);
        let e = SensorConfig::from_json_str("sensor.json", &text).unwrap_err();
        assert_eq!(
            e.to_string(),
            "sensor.json: line 6, column 3: expected `,` or `}`"
        );
    }

    #[test]
    fn an_unsupported_scan_pattern_is_rejected_listing_the_supported_ones() {
        let text = EXAMPLE.replace(r#""pattern": "line""#, r#""pattern": "palmer""#);
        let message = SensorConfig::from_json_str("sensor.json", &text)
            .unwrap_err()
            .to_string();
        assert!(
            message.starts_with(
                "sensor.json: line 6, column 33: scan pattern \"palmer\" is not supported (supported: line)"
            ),
            "{message}"
        );
    }

    #[test]
    fn a_misspelt_nested_key_is_rejected_but_an_unknown_top_level_key_is_ignored() {
        let text = EXAMPLE.replace(r#""fov_deg""#, r#""fov""#);
        let message = SensorConfig::from_json_str("sensor.json", &text)
            .unwrap_err()
            .to_string();
        assert!(message.contains("unknown field `fov`"), "{message}");
        let text = EXAMPLE.replace(r#""heading": 0.0}"#, r#""yaw": 0.0}"#);
        assert!(SensorConfig::from_json_str("sensor.json", &text).is_err());
        let text = EXAMPLE.replace(r#""range_m": 0.02"#, r#""range": 0.02"#);
        assert!(SensorConfig::from_json_str("sensor.json", &text).is_err());
        let text = EXAMPLE.replacen('{', r#"{"serial": "A-17", "future": {"x": 1},"#, 1);
        assert_eq!(
            SensorConfig::from_json_str("sensor.json", &text).unwrap(),
            example()
        );
    }

    #[test]
    fn a_missing_required_key_is_rejected() {
        let text = EXAMPLE.replace(r#""range_offset_m": 0.0,"#, "");
        let message = SensorConfig::from_json_str("sensor.json", &text)
            .unwrap_err()
            .to_string();
        assert!(
            message.contains("missing field `range_offset_m`"),
            "{message}"
        );
    }
}
