//! Calibration results (`calibration.json`), FORMATS.md section 5.
//!
//! ```json
//! {
//!   "method": "planes",
//!   "boresight_deg": {"roll": -2.4, "pitch": 2.205, "heading": 3.2},
//!   "sigma_deg": {"roll": 0.0004, "pitch": 0.0006, "heading": 0.0011},
//!   "correlation": [[1, 0.1, 0.0], [0.1, 1, 0.2], [0.0, 0.2, 1]],
//!   "lever_arm_m": [0.12, -0.35, 0.21],
//!   "range_offset_m": 0.0,
//!   "observations": 18234,
//!   "iterations": 6,
//!   "residual_rmse_m": {"before": 0.84, "after": 0.031}
//! }
//! ```
//!
//! `boresight_deg` is the full boresight (not an increment) in the convention of FORMATS.md
//! section 1, ready to become the sensor's next calibration set; [`CalibrationFile::apply_to`]
//! makes that set. Sigmas are one-sigma. `correlation` is the correlation matrix of the
//! estimated parameters, boresight roll, pitch and heading first (then any extras, in an order
//! the method documents): square, at least 3x3, symmetric, unit diagonal, entries in [-1, 1].
//! Keys this version does not know (`warnings`, `history`, ...) are kept in
//! [`CalibrationFile::extra`] and written back.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::sensor::{
    BoresightDeg, SensorConfig, check, check_boresight, check_lever_arm, check_range_offset,
    check_scan_terms, check_sigma,
};
use super::{FormatError, Place, display_name, invalid, io_error, json_error};

/// Tolerance on the correlation matrix's unit diagonal, symmetry and [-1, 1] bounds.
const CORRELATION_TOLERANCE: f64 = 1e-9;

/// RMS of the residuals before and after the adjustment (m).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResidualRmse {
    #[serde(rename = "before")]
    pub before_m: f64,
    #[serde(rename = "after")]
    pub after_m: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    /// How the values were estimated, e.g. `"planes"`.
    pub method: String,
    pub boresight_deg: BoresightDeg,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_deg: Option<BoresightDeg>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub correlation: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lever_arm_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lever_arm_sigma_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_offset_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_offset_sigma_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan_angle_scale: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan_angle_offset_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_offset_s: Option<f64>,
    /// Number of observations (e.g. point-to-plane distances) in the adjustment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observations: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterations: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_rmse_m: Option<ResidualRmse>,
    /// Keys this version does not know, kept as they were.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

impl CalibrationFile {
    /// Parses and validates; `file` names the source in messages.
    pub fn from_json_str(file: &str, s: &str) -> Result<Self, FormatError> {
        let c: CalibrationFile = serde_json::from_str(s).map_err(|e| json_error(file, &e))?;
        c.validate(file)?;
        Ok(c)
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &Path) -> Result<Self, FormatError> {
        let name = display_name(path);
        let text = std::fs::read_to_string(path).map_err(io_error(&name))?;
        Self::from_json_str(&name, &text)
    }

    /// Checks the values with the sensor configuration's ranges (see
    /// [`SensorConfig::validate`]), sigmas and RMS values >= 0, and the correlation matrix.
    pub fn validate(&self, file: &str) -> Result<(), FormatError> {
        if self.method.trim().is_empty() {
            return Err(invalid(file, Place::field("method"), "is empty"));
        }
        check_boresight(file, "boresight_deg", &self.boresight_deg)?;
        if let Some(s) = &self.sigma_deg {
            check_sigma(file, "sigma_deg.roll", s.roll)?;
            check_sigma(file, "sigma_deg.pitch", s.pitch)?;
            check_sigma(file, "sigma_deg.heading", s.heading)?;
        }
        if let Some(m) = &self.correlation {
            check_correlation(file, m)?;
        }
        if let Some(a) = &self.lever_arm_m {
            check_lever_arm(file, "lever_arm_m", a)?;
        }
        if let Some(s) = &self.lever_arm_sigma_m {
            for (i, &sigma_m) in s.iter().enumerate() {
                check_sigma(file, &format!("lever_arm_sigma_m[{i}]"), sigma_m)?;
            }
        }
        if let Some(r) = self.range_offset_m {
            check_range_offset(file, "range_offset_m", r)?;
        }
        if let Some(s) = self.range_offset_sigma_m {
            check_sigma(file, "range_offset_sigma_m", s)?;
        }
        check_scan_terms(
            file,
            self.scan_angle_scale.unwrap_or(1.0),
            self.scan_angle_offset_deg.unwrap_or(0.0),
            self.time_offset_s.unwrap_or(0.0),
        )?;
        if let Some(r) = &self.residual_rmse_m {
            check_sigma(file, "residual_rmse_m.before", r.before_m)?;
            check_sigma(file, "residual_rmse_m.after", r.after_m)?;
        }
        Ok(())
    }

    /// Pretty-printed JSON, extra keys included.
    pub fn to_json_pretty(&self) -> String {
        // Cannot fail: every map key is a string and every value plain JSON.
        serde_json::to_string_pretty(self).expect("a CalibrationFile serializes to JSON")
    }

    /// The sensor's next calibration set: `sensor` with the boresight replaced, and the lever
    /// arm, range offset, scan angle scale and offset and time offset replaced where this file
    /// has them. Everything else (name, scanner, error budget) is kept.
    pub fn apply_to(&self, sensor: &SensorConfig) -> SensorConfig {
        let mut next = sensor.clone();
        next.boresight_deg = self.boresight_deg.clone();
        if let Some(a) = self.lever_arm_m {
            next.lever_arm_m = a;
        }
        if let Some(r) = self.range_offset_m {
            next.range_offset_m = r;
        }
        if let Some(s) = self.scan_angle_scale {
            next.scan_angle_scale = s;
        }
        if let Some(o) = self.scan_angle_offset_deg {
            next.scan_angle_offset_deg = o;
        }
        if let Some(t) = self.time_offset_s {
            next.time_offset_s = t;
        }
        next
    }
}

fn check_correlation(file: &str, m: &[Vec<f64>]) -> Result<(), FormatError> {
    let n = m.len();
    if n < 3 {
        return Err(invalid(
            file,
            Place::field("correlation"),
            format!("{n} rows; expected a square matrix of 3x3 or larger"),
        ));
    }
    for (i, row) in m.iter().enumerate() {
        if row.len() != n {
            return Err(invalid(
                file,
                Place::field(&format!("correlation[{i}]")),
                format!("{} values in a row of a {n}x{n} matrix", row.len()),
            ));
        }
    }
    for (i, row) in m.iter().enumerate() {
        for (j, &r) in row.iter().enumerate() {
            let path = format!("correlation[{i}][{j}]");
            if i == j {
                check(
                    file,
                    &path,
                    r,
                    |v| (v - 1.0).abs() <= CORRELATION_TOLERANCE,
                    "1 +- 1e-9 (a unit diagonal)",
                )?;
            } else {
                check(
                    file,
                    &path,
                    r,
                    |v| v.abs() <= 1.0 + CORRELATION_TOLERANCE,
                    "[-1, 1]",
                )?;
                let mirror = m[j][i];
                if (r - mirror).abs() > CORRELATION_TOLERANCE {
                    return Err(invalid(
                        file,
                        Place::field(&path),
                        format!(
                            "{r} differs from correlation[{j}][{i}] = {mirror}: the matrix must \
                             be symmetric"
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::sensor::{ErrorBudget, ScanPattern, ScannerConfig};
    use super::super::test_support::temp_file;
    use super::*;

    /// FORMATS.md section 5, verbatim.
    const EXAMPLE: &str = r#"{
  "method": "planes",
  "boresight_deg": {"roll": -2.4, "pitch": 2.205, "heading": 3.2},
  "sigma_deg": {"roll": 0.0004, "pitch": 0.0006, "heading": 0.0011},
  "correlation": [[1, 0.1, 0.0], [0.1, 1, 0.2], [0.0, 0.2, 1]],
  "lever_arm_m": [0.12, -0.35, 0.21],
  "range_offset_m": 0.0,
  "observations": 18234,
  "iterations": 6,
  "residual_rmse_m": {"before": 0.84, "after": 0.031}
}"#;

    fn example() -> CalibrationFile {
        CalibrationFile::from_json_str("calibration.json", EXAMPLE).unwrap()
    }

    fn sensor() -> SensorConfig {
        SensorConfig {
            name: "Mars-LiDAR SN01".to_string(),
            lever_arm_m: [0.1, -0.3, 0.2],
            boresight_deg: BoresightDeg {
                roll: 0.1,
                pitch: -0.2,
                heading: 0.3,
            },
            range_offset_m: 0.05,
            scan_angle_scale: 1.002,
            scan_angle_offset_deg: 0.01,
            time_offset_s: 2e-5,
            scanner: ScannerConfig {
                pattern: ScanPattern::Line,
                fov_deg: 60.0,
                pulse_rate_hz: 100000.0,
                scan_rate_hz: 50.0,
            },
            error_budget: ErrorBudget::default(),
        }
    }

    fn error_of(text: &str) -> String {
        CalibrationFile::from_json_str("calibration.json", text)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn the_formats_example_parses_with_its_values() {
        let c = example();
        assert_eq!(c.method, "planes");
        assert_eq!(
            c.boresight_deg,
            BoresightDeg {
                roll: -2.4,
                pitch: 2.205,
                heading: 3.2
            }
        );
        assert_eq!(c.sigma_deg.as_ref().map(|s| s.heading), Some(0.0011));
        assert_eq!(c.correlation.as_ref().map(|m| m[1][2]), Some(0.2));
        assert_eq!(c.lever_arm_m, Some([0.12, -0.35, 0.21]));
        assert_eq!(c.lever_arm_sigma_m, None);
        assert_eq!(c.range_offset_m, Some(0.0));
        assert_eq!(c.scan_angle_scale, None);
        assert_eq!(c.time_offset_s, None);
        assert_eq!(c.observations, Some(18234));
        assert_eq!(c.iterations, Some(6));
        assert_eq!(
            c.residual_rmse_m,
            Some(ResidualRmse {
                before_m: 0.84,
                after_m: 0.031
            })
        );
        assert!(c.extra.is_empty());
    }

    #[test]
    fn apply_to_replaces_exactly_the_boresight_lever_arm_and_range_offset_of_the_example() {
        let before = sensor();
        let after = example().apply_to(&before);
        let mut expected = before.clone();
        expected.boresight_deg = BoresightDeg {
            roll: -2.4,
            pitch: 2.205,
            heading: 3.2,
        };
        expected.lever_arm_m = [0.12, -0.35, 0.21];
        expected.range_offset_m = 0.0;
        assert_eq!(after, expected);
    }

    #[test]
    fn apply_to_replaces_the_scan_and_time_terms_where_present() {
        let mut c = example();
        c.scan_angle_scale = Some(0.998);
        c.scan_angle_offset_deg = Some(-0.02);
        c.time_offset_s = Some(-1e-4);
        c.lever_arm_m = None;
        c.range_offset_m = None;
        let after = c.apply_to(&sensor());
        assert_eq!(after.scan_angle_scale, 0.998);
        assert_eq!(after.scan_angle_offset_deg, -0.02);
        assert_eq!(after.time_offset_s, -1e-4);
        assert_eq!(after.lever_arm_m, sensor().lever_arm_m);
        assert_eq!(after.range_offset_m, sensor().range_offset_m);
        assert_eq!(after.boresight_deg, example().boresight_deg);
    }

    #[test]
    fn unknown_keys_are_kept_and_written_back() {
        let text = EXAMPLE.replacen(
            '{',
            r#"{"warnings": ["few gable roofs in strip 3"], "history": [{"run": 1}],"#,
            1,
        );
        let c = CalibrationFile::from_json_str("calibration.json", &text).unwrap();
        assert_eq!(c.extra["warnings"][0], "few gable roofs in strip 3");
        let path = temp_file("calibration.json", c.to_json_pretty().as_bytes());
        let back = CalibrationFile::load(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back, c);
        assert_eq!(back.extra.len(), 2);
    }

    #[test]
    fn out_of_range_values_are_rejected_with_their_field_path() {
        for (from, to, expected) in [
            (
                r#""roll": -2.4"#,
                r#""roll": -50"#,
                "calibration.json: boresight_deg.roll: -50 is outside [-45, 45] deg",
            ),
            (
                r#""pitch": 0.0006"#,
                r#""pitch": -0.0006"#,
                "calibration.json: sigma_deg.pitch: -0.0006 is outside [0, inf)",
            ),
            (
                r#"[0.12, -0.35, 0.21]"#,
                r#"[0.12, -12, 0.21]"#,
                "calibration.json: lever_arm_m[1]: -12 is outside (-10, 10) m",
            ),
            (
                r#""range_offset_m": 0.0"#,
                r#""range_offset_m": 120"#,
                "calibration.json: range_offset_m: 120 is outside (-100, 100) m",
            ),
            (
                r#""after": 0.031"#,
                r#""after": -1"#,
                "calibration.json: residual_rmse_m.after: -1 is outside [0, inf)",
            ),
            (
                r#""method": "planes""#,
                r#""method": "", "scan_angle_scale": 2"#,
                "calibration.json: method: is empty",
            ),
            (
                r#""method": "planes""#,
                r#""method": "planes", "scan_angle_scale": 2"#,
                "calibration.json: scan_angle_scale: 2 is outside (0.5, 1.5)",
            ),
        ] {
            assert!(EXAMPLE.contains(from), "{from}");
            assert_eq!(error_of(&EXAMPLE.replace(from, to)), expected);
        }
    }

    #[test]
    fn a_bad_correlation_matrix_is_rejected() {
        let matrix = "[[1, 0.1, 0.0], [0.1, 1, 0.2], [0.0, 0.2, 1]]";
        for (to, expected) in [
            (
                "[[1, 0.1], [0.1, 1]]",
                "correlation: 2 rows; expected a square matrix of 3x3 or larger",
            ),
            (
                "[[1, 0.1, 0.0], [0.1, 1], [0.0, 0.2, 1]]",
                "correlation[1]: 2 values in a row of a 3x3 matrix",
            ),
            (
                "[[1, 0.1, 0.0], [0.1, 0.9, 0.2], [0.0, 0.2, 1]]",
                "correlation[1][1]: 0.9 is outside 1 +- 1e-9 (a unit diagonal)",
            ),
            (
                "[[1, 1.2, 0.0], [1.2, 1, 0.2], [0.0, 0.2, 1]]",
                "correlation[0][1]: 1.2 is outside [-1, 1]",
            ),
            (
                "[[1, 0.1, 0.0], [0.1, 1, 0.2], [0.0, 0.3, 1]]",
                "correlation[1][2]: 0.2 differs from correlation[2][1] = 0.3: the matrix must be symmetric",
            ),
        ] {
            let message = error_of(&EXAMPLE.replace(matrix, to));
            assert_eq!(message, format!("calibration.json: {expected}"));
        }
        let larger = "[[1, 0.1, 0, 0], [0.1, 1, 0.2, 0], [0, 0.2, 1, -0.5], [0, 0, -0.5, 1]]";
        assert!(CalibrationFile::from_json_str("c.json", &EXAMPLE.replace(matrix, larger)).is_ok());
    }

    #[test]
    fn a_syntax_error_gives_the_line() {
        let message = error_of(&EXAMPLE.replace(r#""iterations": 6,"#, r#""iterations": 6,,"#));
        assert!(
            message.starts_with("calibration.json: line 9, column "),
            "{message}"
        );
    }

    #[test]
    fn a_missing_boresight_is_rejected() {
        let text = EXAMPLE.replace(
            r#""boresight_deg": {"roll": -2.4, "pitch": 2.205, "heading": 3.2},"#,
            "",
        );
        assert!(error_of(&text).contains("missing field `boresight_deg`"));
    }
}
