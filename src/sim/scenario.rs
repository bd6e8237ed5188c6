//! Scenarios: everything a simulated flight is made of, as one JSON-loadable value, and the
//! built-in ones.
//!
//! A scenario holds the scene (geodetic origin of the ENU frame, terrain plane, objects), the
//! flight plan (strips in flying order, speeds, wind, turn limits), the attitude motion, the
//! wander angle, the time (GPS week and the first record's second of week), the scanner, the
//! range noise, the trajectory accuracy the SMRMSG reports, and two calibrations: `believed`
//! (what the operator's `sensor.json` says) and `truth` (what the simulator flies with). Angles
//! are in degrees where a person types them (`*_deg`), radians where the files carry radians
//! (`wander_rad`).
//!
//! [`Scenario::from_json_str`] refuses unknown keys and bad values with the file and the field
//! (`flight.strips[2].length_m`); it never panics.
//!
//! Built-ins ([`Scenario::builtin`]): `mars-3000` (medium-range system at 3000 and 4000 m above
//! ground), `uav-120` (small UAV at 120 and 90 m), `tiny` (tests: two opposite strips, about 75
//! thousand pulses, `believed` = `truth`) and `tiny-full` (`tiny` with a scan-angle scale and
//! offset and a time offset in both calibrations as well); `mars-3000-drift` and
//! `uav-120-drift` are the first two with per-line trajectory errors ([`super::drift`]).

use super::drift::{LineErrors, Oscillation, TrajectoryErrors};
use super::flight::{AccuracySpec, FlightSpec, MotionSpec, StripSpec, WindSpec};
use super::scanner::{Calibration, ScannerSpec};
use super::scene::{SceneObject, TerrainSpec};
use nalgebra::Vector3;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Why a scenario cannot be used.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ScenarioError {
    /// Not JSON at all.
    #[error("{file}: line {line}, column {column}: {message}")]
    Syntax {
        file: String,
        line: usize,
        column: usize,
        message: String,
    },
    /// A field is missing, unknown, of the wrong type or out of range.
    #[error("{file}: {field}: {message}")]
    Field {
        file: String,
        field: String,
        message: String,
    },
    #[error("no built-in scenario {name:?}; there are {known}")]
    UnknownBuiltin { name: String, known: String },
}

/// The geodetic origin of the scene's ENU frame (WGS84 degrees, ellipsoidal height in metres).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OriginSpec {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub h_m: f64,
}

/// GPS time of the flight.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeSpec {
    pub gps_week: u32,
    /// Second of week of the first trajectory record.
    pub start_sow_s: f64,
}

/// Boresight angles (degrees), the convention of FORMATS.md section 1.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoresightSpec {
    pub roll: f64,
    pub pitch: f64,
    pub heading: f64,
}

fn one() -> f64 {
    1.0
}
fn is_one(v: &f64) -> bool {
    *v == 1.0
}
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// A calibration as `sensor.json` carries it (FORMATS.md section 4).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationSpec {
    pub boresight_deg: BoresightSpec,
    pub lever_arm_m: [f64; 3],
    pub range_offset_m: f64,
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub scan_angle_scale: f64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub scan_angle_offset_deg: f64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub time_offset_s: f64,
}

impl CalibrationSpec {
    /// In radians and metres.
    pub fn to_calibration(&self) -> Calibration {
        Calibration {
            boresight_roll_rad: self.boresight_deg.roll.to_radians(),
            boresight_pitch_rad: self.boresight_deg.pitch.to_radians(),
            boresight_heading_rad: self.boresight_deg.heading.to_radians(),
            lever_arm_body_m: Vector3::from(self.lever_arm_m),
            range_offset_m: self.range_offset_m,
            scan_angle_scale: self.scan_angle_scale,
            scan_angle_offset_rad: self.scan_angle_offset_deg.to_radians(),
            time_offset_s: self.time_offset_s,
        }
    }

    pub(super) fn validate_fields(&self, prefix: &str) -> Result<(), (String, String)> {
        let b = &self.boresight_deg;
        let l = &self.lever_arm_m;
        let norm_m = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
        if norm_m >= 10.0 {
            return Err((
                format!("{prefix}.lever_arm_m"),
                format!("length {norm_m} m: must be under 10 m"),
            ));
        }
        // the limits of formats::sensor, so that `believed` always makes a valid sensor.json
        let checks: [(&str, f64, bool, &str); 10] = [
            (
                "boresight_deg.roll",
                b.roll,
                b.roll.abs() <= 45.0,
                "must be within +-45 degrees",
            ),
            (
                "boresight_deg.pitch",
                b.pitch,
                b.pitch.abs() <= 45.0,
                "must be within +-45 degrees",
            ),
            (
                "boresight_deg.heading",
                b.heading,
                b.heading.abs() <= 45.0,
                "must be within +-45 degrees",
            ),
            (
                "lever_arm_m[0]",
                l[0],
                l[0].abs() < 10.0,
                "must be within +-10 m",
            ),
            (
                "lever_arm_m[1]",
                l[1],
                l[1].abs() < 10.0,
                "must be within +-10 m",
            ),
            (
                "lever_arm_m[2]",
                l[2],
                l[2].abs() < 10.0,
                "must be within +-10 m",
            ),
            (
                "range_offset_m",
                self.range_offset_m,
                self.range_offset_m.abs() < 100.0,
                "must be within +-100 m",
            ),
            (
                "scan_angle_scale",
                self.scan_angle_scale,
                self.scan_angle_scale > 0.5 && self.scan_angle_scale < 1.5,
                "must be in (0.5, 1.5)",
            ),
            (
                "scan_angle_offset_deg",
                self.scan_angle_offset_deg,
                self.scan_angle_offset_deg.abs() <= 10.0,
                "must be within +-10 degrees",
            ),
            (
                "time_offset_s",
                self.time_offset_s,
                self.time_offset_s.abs() <= 10.0,
                "must be within +-10 s",
            ),
        ];
        for (name, v, ok, msg) in checks {
            if !(ok && v.is_finite()) {
                return Err((format!("{prefix}.{name}"), format!("{v}: {msg}")));
            }
        }
        Ok(())
    }
}

fn default_check_points() -> usize {
    36
}

/// A simulated flight, complete. See the module docs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub origin: OriginSpec,
    /// Output CRS; `None` is the WGS84 / UTM zone of the origin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crs_epsg: Option<u16>,
    pub terrain: TerrainSpec,
    pub objects: Vec<SceneObject>,
    pub flight: FlightSpec,
    pub motion: MotionSpec,
    /// Wander angle at the origin's longitude (rad).
    pub wander_rad: f64,
    pub time: TimeSpec,
    pub scanner: ScannerSpec,
    /// Standard deviation of the range noise (m).
    pub range_noise_m: f64,
    #[serde(default)]
    pub accuracy: AccuracySpec,
    /// The sensor's name in `sensor.json` and the raw files.
    pub sensor_name: String,
    /// What the operator's `sensor.json` says.
    pub believed: CalibrationSpec,
    /// What the simulator flies with.
    pub truth: CalibrationSpec,
    /// How many check points to place on open ground.
    #[serde(default = "default_check_points")]
    pub check_point_count: usize,
    /// Errors of the recorded trajectory ([`super::drift`]); none by default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory_errors: Option<TrajectoryErrors>,
}

/// Names of the built-in scenarios.
pub const BUILTIN_NAMES: [&str; 6] = [
    "mars-3000",
    "mars-3000-drift",
    "uav-120",
    "uav-120-drift",
    "tiny",
    "tiny-full",
];

fn field_error(file: &str, field: &str, message: impl Into<String>) -> ScenarioError {
    ScenarioError::Field {
        file: file.to_string(),
        field: field.to_string(),
        message: message.into(),
    }
}

/// Deserializes `v` as a `T`, naming `path` on failure.
fn try_as<T: DeserializeOwned>(v: &Value, path: &str) -> Result<T, (String, String)> {
    T::deserialize(v).map_err(|e| (path.to_string(), e.to_string()))
}

/// Finds which field of a scenario object fails to deserialize (the whole-object error of
/// serde does not say where), walking into the arrays.
fn locate_error(v: &Value) -> Option<(String, String)> {
    let obj = v.as_object()?;
    macro_rules! field {
        ($key:literal, $ty:ty) => {
            if let Some(x) = obj.get($key) {
                if let Err(e) = try_as::<$ty>(x, $key) {
                    return Some(e);
                }
            }
        };
    }
    if let Some(Value::Array(items)) = obj.get("objects") {
        for (i, item) in items.iter().enumerate() {
            if let Err(e) = try_as::<SceneObject>(item, &format!("objects[{i}]")) {
                return Some(e);
            }
        }
    }
    if let Some(flight) = obj.get("flight").and_then(Value::as_object) {
        if let Some(Value::Array(items)) = flight.get("strips") {
            for (i, item) in items.iter().enumerate() {
                if let Err(e) = try_as::<StripSpec>(item, &format!("flight.strips[{i}]")) {
                    return Some(e);
                }
            }
        }
        if let Some(w) = flight.get("wind")
            && let Err(e) = try_as::<WindSpec>(w, "flight.wind")
        {
            return Some(e);
        }
    }
    field!("name", String);
    field!("description", String);
    field!("origin", OriginSpec);
    field!("crs_epsg", Option<u16>);
    field!("terrain", TerrainSpec);
    field!("objects", Vec<SceneObject>);
    field!("flight", FlightSpec);
    field!("motion", MotionSpec);
    field!("wander_rad", f64);
    field!("time", TimeSpec);
    field!("scanner", ScannerSpec);
    field!("range_noise_m", f64);
    field!("accuracy", AccuracySpec);
    field!("sensor_name", String);
    field!("believed", CalibrationSpec);
    field!("truth", CalibrationSpec);
    field!("check_point_count", usize);
    field!("trajectory_errors", Option<TrajectoryErrors>);
    None
}

impl Scenario {
    /// Parses and validates a scenario. `file` names the source in errors.
    ///
    /// ```
    /// use lidarmill::sim::Scenario;
    /// let tiny = Scenario::builtin("tiny").unwrap();
    /// let text = tiny.to_json_pretty();
    /// assert_eq!(Scenario::from_json_str("tiny.json", &text).unwrap(), tiny);
    /// let bad = text.replace("\"pulse_rate_hz\": 5000.0", "\"pulse_rate_hz\": -1.0");
    /// let err = Scenario::from_json_str("bad.json", &bad).unwrap_err().to_string();
    /// assert!(err.contains("bad.json") && err.contains("scanner.pulse_rate_hz"), "{err}");
    /// ```
    pub fn from_json_str(file: &str, text: &str) -> Result<Scenario, ScenarioError> {
        let value: Value = serde_json::from_str(text).map_err(|e| ScenarioError::Syntax {
            file: file.to_string(),
            line: e.line(),
            column: e.column(),
            message: e.to_string(),
        })?;
        let scenario = Scenario::deserialize(&value).map_err(|e| match locate_error(&value) {
            Some((field, message)) => field_error(file, &field, message),
            None => field_error(file, "(scenario)", e.to_string()),
        })?;
        scenario.validate_as(file)?;
        Ok(scenario)
    }

    /// Checks every value (building the scene and planning the flight); errors name `file`.
    pub fn validate_as(&self, file: &str) -> Result<(), ScenarioError> {
        super::Simulation::new(self)
            .map(|_| ())
            .map_err(|e| match e {
                ScenarioError::Field { field, message, .. } => field_error(file, &field, message),
                other => other,
            })
    }

    /// The scenario as pretty-printed JSON (what `scenario.json` holds).
    pub fn to_json_pretty(&self) -> String {
        // a struct of plain numbers and strings always serializes
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }

    /// The same scenario with another range noise sigma (m); 0 for noise-free ranges.
    pub fn with_range_noise(mut self, sigma_m: f64) -> Scenario {
        self.range_noise_m = sigma_m;
        self
    }

    /// A built-in scenario by name (see [`BUILTIN_NAMES`]).
    pub fn builtin(name: &str) -> Result<Scenario, ScenarioError> {
        match name {
            "mars-3000" => Ok(mars_3000()),
            "mars-3000-drift" => Ok(mars_3000_drift()),
            "uav-120" => Ok(uav_120()),
            "uav-120-drift" => Ok(uav_120_drift()),
            "tiny" => Ok(tiny()),
            "tiny-full" => Ok(tiny_full()),
            _ => Err(ScenarioError::UnknownBuiltin {
                name: name.to_string(),
                known: BUILTIN_NAMES.join(", "),
            }),
        }
    }
}

fn strip(x_m: f64, y_m: f64, azimuth_deg: f64, length_m: f64, altitude_m: f64) -> StripSpec {
    StripSpec {
        start_enu_m: [x_m, y_m],
        azimuth_deg,
        length_m,
        altitude_m,
        speed_mps: None,
    }
}

#[allow(clippy::too_many_arguments)]
fn gable(
    id: &str,
    x: f64,
    y: f64,
    az: f64,
    length_m: f64,
    width_m: f64,
    eave_m: f64,
    ridge_m: f64,
) -> SceneObject {
    SceneObject::GableRoof {
        id: id.into(),
        center_enu_m: [x, y],
        azimuth_deg: az,
        length_m,
        width_m,
        eave_height_m: eave_m,
        ridge_height_m: ridge_m,
    }
}

fn flat(
    id: &str,
    x: f64,
    y: f64,
    az: f64,
    length_m: f64,
    width_m: f64,
    height_m: f64,
) -> SceneObject {
    SceneObject::FlatSurface {
        id: id.into(),
        center_enu_m: [x, y],
        azimuth_deg: az,
        length_m,
        width_m,
        height_m,
    }
}

fn pyramid(
    id: &str,
    x: f64,
    y: f64,
    az: f64,
    base_m: f64,
    height_m: f64,
    pad_m: f64,
) -> SceneObject {
    SceneObject::Pyramid {
        id: id.into(),
        center_enu_m: [x, y],
        azimuth_deg: az,
        base_m,
        height_m,
        pad_m,
        pad_height_m: 0.3,
    }
}

/// A medium-range system (like Mars-LiDAR) over a town near Wuhan: two N-S / S-N pairs at
/// 3000 m, 1300 m apart, so the pyramid at the origin is seen near nadir by the first pair and
/// at 23 degrees off nadir by the second; a W-E / E-W pair at 4000 m.
fn mars_3000() -> Scenario {
    Scenario {
        name: "mars-3000".into(),
        description:
            "Medium-range LiDAR at 3000 and 4000 m above ground; boresight to be calibrated \
                      from gable roofs, flat lots and a pyramid calibrator"
                .into(),
        origin: OriginSpec {
            lat_deg: 30.5,
            lon_deg: 114.3,
            h_m: 20.0,
        },
        crs_epsg: None,
        terrain: TerrainSpec {
            z0_m: 0.0,
            slope_east: 0.008,
            slope_north: -0.006,
        },
        objects: vec![
            pyramid("pyramid-1", 0.0, 0.0, 0.0, 100.0, 30.0, 130.0),
            gable("roof-1", -350.0, 250.0, 0.0, 50.0, 30.0, 8.0, 16.0),
            gable("roof-2", 300.0, -300.0, 90.0, 60.0, 35.0, 10.0, 18.0),
            gable("roof-3", -300.0, -350.0, 45.0, 40.0, 30.0, 6.0, 13.0),
            gable("roof-4", 450.0, 350.0, 135.0, 45.0, 30.0, 7.0, 14.0),
            gable("roof-5", 150.0, 450.0, 30.0, 55.0, 32.0, 9.0, 17.0),
            flat("lot-1", -450.0, -50.0, 0.0, 150.0, 90.0, 0.2),
            flat("lot-2", 500.0, 0.0, 90.0, 140.0, 80.0, 0.2),
            flat("lot-3", 50.0, -500.0, 20.0, 120.0, 100.0, 0.15),
        ],
        flight: FlightSpec {
            speed_mps: 60.0,
            strips: vec![
                strip(0.0, 1000.0, 180.0, 2000.0, 3000.0),
                strip(0.0, -1000.0, 0.0, 2000.0, 3000.0),
                strip(1300.0, 1000.0, 180.0, 2000.0, 3000.0),
                strip(1300.0, -1000.0, 0.0, 2000.0, 3000.0),
                strip(-1000.0, 0.0, 90.0, 2300.0, 4000.0),
                strip(1300.0, 0.0, 270.0, 2300.0, 4000.0),
            ],
            line_extension_m: 600.0,
            max_bank_deg: 25.0,
            max_climb_angle_deg: 6.0,
            wind: WindSpec {
                speed_mps: 7.0,
                from_deg: 355.0,
            },
        },
        motion: MotionSpec {
            roll_amplitude_deg: 1.5,
            roll_period_s: 10.0,
            pitch_amplitude_deg: 0.7,
            pitch_period_s: 13.0,
            heading_amplitude_deg: 0.8,
            heading_period_s: 11.0,
            pitch_trim_deg: 2.0,
        },
        wander_rad: 0.3,
        time: TimeSpec {
            gps_week: 2280,
            start_sow_s: 302_400.0,
        },
        scanner: ScannerSpec {
            fov_deg: 60.0,
            pulse_rate_hz: 30_000.0,
            scan_rate_hz: 20.0,
            max_range_m: 8000.0,
        },
        range_noise_m: 0.02,
        accuracy: AccuracySpec::default(),
        sensor_name: "Mars-LiDAR SN01".into(),
        believed: CalibrationSpec {
            boresight_deg: BoresightSpec {
                roll: 0.0,
                pitch: 0.0,
                heading: 0.0,
            },
            lever_arm_m: [0.12, -0.35, 0.21],
            range_offset_m: 0.0,
            scan_angle_scale: 1.0,
            scan_angle_offset_deg: 0.0,
            time_offset_s: 0.0,
        },
        truth: CalibrationSpec {
            boresight_deg: BoresightSpec {
                roll: -2.4,
                pitch: 2.205,
                heading: 3.2,
            },
            lever_arm_m: [0.12, -0.35, 0.21],
            range_offset_m: 0.0,
            scan_angle_scale: 1.0,
            scan_angle_offset_deg: 0.0,
            time_offset_s: 0.0,
        },
        check_point_count: 36,
        trajectory_errors: None,
    }
}

/// A small UAV system at 120 m (two N-S / S-N pairs 60 m apart) and 90 m (a W-E / E-W pair)
/// over a few houses near Zurich.
fn uav_120() -> Scenario {
    Scenario {
        name: "uav-120".into(),
        description: "Small UAV LiDAR at 120 and 90 m above ground over houses, a parking lot and a 5 m pyramid".into(),
        origin: OriginSpec { lat_deg: 47.4, lon_deg: 8.5, h_m: 450.0 },
        crs_epsg: None,
        terrain: TerrainSpec { z0_m: 0.0, slope_east: 0.006, slope_north: 0.008 },
        objects: vec![
            pyramid("pyramid-1", 0.0, 0.0, 0.0, 5.0, 2.0, 7.0),
            gable("house-1", -40.0, 30.0, 0.0, 12.0, 8.0, 3.0, 5.5),
            gable("house-2", 35.0, -35.0, 90.0, 10.0, 8.0, 3.0, 5.0),
            gable("house-3", 40.0, 45.0, 45.0, 11.0, 9.0, 3.2, 5.8),
            gable("house-4", -45.0, -10.0, 120.0, 9.0, 8.0, 2.8, 4.9),
            flat("parking-1", -35.0, -45.0, 0.0, 30.0, 20.0, 0.12),
        ],
        flight: FlightSpec {
            speed_mps: 10.0,
            strips: vec![
                strip(0.0, 125.0, 180.0, 250.0, 120.0),
                strip(0.0, -125.0, 0.0, 250.0, 120.0),
                strip(60.0, 125.0, 180.0, 250.0, 120.0),
                strip(60.0, -125.0, 0.0, 250.0, 120.0),
                strip(-125.0, 0.0, 90.0, 250.0, 90.0),
                strip(125.0, 0.0, 270.0, 250.0, 90.0),
            ],
            line_extension_m: 30.0,
            max_bank_deg: 25.0,
            max_climb_angle_deg: 15.0,
            wind: WindSpec { speed_mps: 1.2, from_deg: 30.0 },
        },
        motion: MotionSpec {
            roll_amplitude_deg: 1.0,
            roll_period_s: 5.0,
            pitch_amplitude_deg: 0.5,
            pitch_period_s: 6.0,
            heading_amplitude_deg: 0.5,
            heading_period_s: 7.0,
            pitch_trim_deg: 1.0,
        },
        wander_rad: -0.7,
        time: TimeSpec { gps_week: 2300, start_sow_s: 302_400.0 },
        scanner: ScannerSpec { fov_deg: 70.0, pulse_rate_hz: 16_000.0, scan_rate_hz: 30.0, max_range_m: 400.0 },
        range_noise_m: 0.01,
        accuracy: AccuracySpec {
            horizontal_sigma_m: 0.02,
            vertical_sigma_m: 0.03,
            velocity_sigma_mps: 0.01,
            roll_pitch_sigma_deg: 0.008,
            heading_sigma_deg: 0.02,
        },
        sensor_name: "UAV-LiDAR SN07".into(),
        believed: CalibrationSpec {
            boresight_deg: BoresightSpec { roll: 0.0, pitch: 0.0, heading: 0.0 },
            lever_arm_m: [0.052, -0.031, 0.087],
            range_offset_m: 0.0,
            scan_angle_scale: 1.0,
            scan_angle_offset_deg: 0.0,
            time_offset_s: 0.0,
        },
        truth: CalibrationSpec {
            boresight_deg: BoresightSpec { roll: 0.035, pitch: -0.042, heading: 0.051 },
            lever_arm_m: [0.052, -0.031, 0.087],
            range_offset_m: 0.0,
            scan_angle_scale: 1.0,
            scan_angle_offset_deg: 0.0,
            time_offset_s: 0.0,
        },
        check_point_count: 30,
        trajectory_errors: None,
    }
}

/// Six lines' errors: position offsets of `p` m, attitude offsets of `a` deg and attitude
/// drifts of `d` deg/min, with signs such that every component sums to zero over the six
/// (the datum of a block without control keeps the mean, module docs of [`super::drift`]).
fn zero_mean_lines(p: f64, a: f64, d: f64) -> Vec<LineErrors> {
    let signs: [([f64; 3], [f64; 3], [f64; 3]); 6] = [
        ([1., -1., 1.], [1., -1., 1.], [1., 1., -1.]),
        ([-1., 1., 1.], [-1., 1., 1.], [1., -1., 1.]),
        ([1., 1., -1.], [1., 1., -1.], [-1., 1., 1.]),
        ([-1., -1., -1.], [-1., -1., -1.], [-1., -1., -1.]),
        ([-1., 1., 1.], [1., 1., 1.], [1., -1., -1.]),
        ([1., -1., -1.], [-1., -1., -1.], [-1., 1., 1.]),
    ];
    signs
        .iter()
        .map(|(sp, sa, sd)| LineErrors {
            offset_enu_m: sp.map(|s| s * p),
            offset_rph_deg: sa.map(|s| s * a),
            drift_rph_deg_per_min: sd.map(|s| s * d),
            ..LineErrors::default()
        })
        .collect()
}

/// `mars-3000` flown with a POS that errs per line: 0.01 deg attitude offsets, 0.005 deg/min
/// attitude drifts and 5 cm position offsets (each of zero mean over the six lines, module docs
/// of [`super::drift`]), 2 cm range noise, and an SMRMSG that says so.
fn mars_3000_drift() -> Scenario {
    let mut s = mars_3000();
    s.name = "mars-3000-drift".into();
    s.description = "mars-3000 with per-line trajectory errors: 0.01 deg attitude offsets, \
                     0.005 deg/min drifts, 5 cm position offsets"
        .into();
    s.trajectory_errors = Some(TrajectoryErrors {
        lines: zero_mean_lines(0.05, 0.01, 0.005),
        random: None,
        time_offset_s: 0.0,
    });
    s.accuracy = AccuracySpec {
        horizontal_sigma_m: 0.05,
        vertical_sigma_m: 0.05,
        velocity_sigma_mps: 0.005,
        roll_pitch_sigma_deg: 0.01,
        heading_sigma_deg: 0.01,
    };
    s.with_range_noise(0.02)
}

/// `uav-120` with a small UAV's POS: 0.03 deg attitude offsets, 0.02 deg/min drifts, 3 cm
/// position offsets and, on three lines, a slow oscillation (40 s, 0.015 deg and 2 cm, odd
/// about each line's middle); the smooth corrections of the `spline` model follow it.
fn uav_120_drift() -> Scenario {
    let mut s = uav_120();
    s.name = "uav-120-drift".into();
    s.description = "uav-120 with per-line trajectory errors: offsets, drifts and a slow \
                     oscillation"
        .into();
    let osc = |phase_rad: f64| Oscillation {
        period_s: 40.0,
        phase_rad,
        enu_m: [0.0, 0.0, 0.02],
        rph_deg: [0.015, 0.015, 0.0],
    };
    let mut lines = zero_mean_lines(0.03, 0.03, 0.02);
    // phases 0 and pi: each line's oscillation averages to zero over its window, so the
    // block's mean correction is zero (the datum of an adjustment without control)
    for (i, phase) in [(0, 0.0), (3, std::f64::consts::PI), (4, 0.0)] {
        lines[i].oscillation = Some(osc(phase));
    }
    s.trajectory_errors = Some(TrajectoryErrors {
        lines,
        random: None,
        time_offset_s: 0.0,
    });
    s.accuracy = AccuracySpec {
        horizontal_sigma_m: 0.03,
        vertical_sigma_m: 0.03,
        velocity_sigma_mps: 0.01,
        roll_pitch_sigma_deg: 0.03,
        heading_sigma_deg: 0.03,
    };
    s.with_range_noise(0.01)
}

/// For tests: two opposite strips at 60 m, about 75 thousand pulses, `believed` = `truth`.
fn tiny() -> Scenario {
    let truth = CalibrationSpec {
        boresight_deg: BoresightSpec {
            roll: 0.5,
            pitch: -0.3,
            heading: 0.8,
        },
        lever_arm_m: [0.1, -0.05, 0.2],
        range_offset_m: 0.05,
        scan_angle_scale: 1.0,
        scan_angle_offset_deg: 0.0,
        time_offset_s: 0.0,
    };
    Scenario {
        name: "tiny".into(),
        description:
            "Test flight: two opposite strips over a gable roof, a flat lot and a pyramid; \
                      sensor.json holds the true calibration"
                .into(),
        origin: OriginSpec {
            lat_deg: 30.5,
            lon_deg: 114.3,
            h_m: 20.0,
        },
        crs_epsg: None,
        terrain: TerrainSpec {
            z0_m: 0.0,
            slope_east: 0.008,
            slope_north: -0.006,
        },
        objects: vec![
            gable("roof-1", -12.0, 8.0, 20.0, 10.0, 7.0, 3.0, 5.0),
            flat("lot-1", 14.0, -10.0, 0.0, 15.0, 10.0, 0.1),
            pyramid("pyramid-1", 4.0, 16.0, 0.0, 4.0, 2.0, 6.0),
        ],
        flight: FlightSpec {
            speed_mps: 8.0,
            strips: vec![
                strip(0.0, 30.0, 180.0, 60.0, 60.0),
                strip(6.0, -30.0, 0.0, 60.0, 60.0),
            ],
            line_extension_m: 10.0,
            max_bank_deg: 25.0,
            max_climb_angle_deg: 10.0,
            // along the strips: no crab, so the south strip's heading swings across +-180 deg
            wind: WindSpec {
                speed_mps: 1.0,
                from_deg: 0.0,
            },
        },
        motion: MotionSpec {
            roll_amplitude_deg: 1.0,
            roll_period_s: 4.0,
            pitch_amplitude_deg: 0.5,
            pitch_period_s: 5.0,
            heading_amplitude_deg: 0.6,
            heading_period_s: 3.5,
            pitch_trim_deg: 1.0,
        },
        wander_rad: 0.45,
        time: TimeSpec {
            gps_week: 2300,
            start_sow_s: 302_400.0,
        },
        scanner: ScannerSpec {
            fov_deg: 60.0,
            pulse_rate_hz: 5000.0,
            scan_rate_hz: 24.0,
            max_range_m: 300.0,
        },
        range_noise_m: 0.005,
        accuracy: AccuracySpec::default(),
        sensor_name: "tiny-sensor".into(),
        believed: truth,
        truth,
        check_point_count: 12,
        trajectory_errors: None,
    }
}

/// `tiny` with every calibration term nonzero: scan-angle scale and offset and a time offset.
fn tiny_full() -> Scenario {
    let mut s = tiny();
    s.name = "tiny-full".into();
    s.description =
        "tiny with a scan-angle scale and offset and a time offset in the calibration".into();
    s.truth.scan_angle_scale = 1.0004;
    s.truth.scan_angle_offset_deg = -0.012;
    s.truth.time_offset_s = 0.0015;
    s.believed = s.truth;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_round_trips_through_json_and_validates() {
        for name in BUILTIN_NAMES {
            let s = Scenario::builtin(name).unwrap_or_else(|e| panic!("{e}"));
            let back = Scenario::from_json_str(name, &s.to_json_pretty())
                .unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(back, s);
        }
        assert!(matches!(
            Scenario::builtin("nope"),
            Err(ScenarioError::UnknownBuiltin { .. })
        ));
    }

    fn tiny_value() -> Value {
        serde_json::to_value(Scenario::builtin("tiny").unwrap_or_else(|e| panic!("{e}")))
            .unwrap_or(Value::Null)
    }

    fn error_of(v: &Value) -> String {
        match Scenario::from_json_str("s.json", &v.to_string()) {
            Ok(_) => String::from("accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn a_wrong_type_deep_inside_is_reported_with_its_path() {
        let mut v = tiny_value();
        v["flight"]["strips"][1]["length_m"] = Value::String("long".into());
        let e = error_of(&v);
        assert!(
            e.starts_with("s.json: flight.strips[1]:") && e.contains("invalid type"),
            "{e}"
        );
        let mut v = tiny_value();
        v["objects"][2]["base_m"] = Value::Null;
        assert!(
            error_of(&v).starts_with("s.json: objects[2]:"),
            "{}",
            error_of(&v)
        );
    }

    #[test]
    fn missing_and_unknown_fields_are_named() {
        let mut v = tiny_value();
        if let Some(o) = v["scanner"].as_object_mut() {
            o.remove("fov_deg");
        }
        let e = error_of(&v);
        assert!(e.contains("scanner") && e.contains("fov_deg"), "{e}");
        let mut v = tiny_value();
        v["truth"]["boresight_deg"]["yaw"] = Value::from(1.0);
        let e = error_of(&v);
        assert!(e.contains("truth") && e.contains("yaw"), "{e}");
    }

    #[test]
    fn out_of_range_values_are_refused_with_the_field_named() {
        let cases: [(&str, &str, Value, &str); 6] = [
            ("scanner", "fov_deg", Value::from(200.0), "scanner.fov_deg"),
            (
                "scanner",
                "scan_rate_hz",
                Value::from(0.0),
                "scanner.scan_rate_hz",
            ),
            (
                "truth",
                "range_offset_m",
                Value::from(1e9),
                "truth.range_offset_m",
            ),
            ("origin", "lat_deg", Value::from(95.0), "origin.lat_deg"),
            (
                "time",
                "start_sow_s",
                Value::from(700_000.0),
                "time.start_sow_s",
            ),
            ("flight", "speed_mps", Value::from(-3.0), "flight.speed_mps"),
        ];
        for (outer, inner, value, field) in cases {
            let mut v = tiny_value();
            v[outer][inner] = value;
            let e = error_of(&v);
            assert!(e.contains(field), "{field}: {e}");
        }
        let mut v = tiny_value();
        v["range_noise_m"] = Value::from(-1.0);
        assert!(error_of(&v).contains("range_noise_m"));
        let mut v = tiny_value();
        v["objects"][0]["ridge_height_m"] = Value::from(1.0);
        assert!(error_of(&v).contains("objects[0]"), "{}", error_of(&v));
    }

    #[test]
    fn garbage_never_panics() {
        for text in [
            "",
            "[]",
            "{}",
            "null",
            "{\"name\": 3}",
            "{\"objects\": [{\"kind\": \"tower\"}]}",
            "\u{0}",
        ] {
            assert!(Scenario::from_json_str("g.json", text).is_err());
        }
        let e = Scenario::from_json_str("g.json", "{\n  \"name\": }").map_err(|e| e.to_string());
        assert!(e.is_err_and(|m| m.starts_with("g.json: line 2")));
    }

    #[test]
    fn an_absurd_pulse_count_is_refused() {
        let mut v = tiny_value();
        v["scanner"]["pulse_rate_hz"] = Value::from(1e7);
        v["flight"]["strips"][0]["length_m"] = Value::from(1e5);
        v["flight"]["strips"][1]["length_m"] = Value::from(1e5);
        v["terrain"]["slope_east"] = Value::from(0.0);
        v["terrain"]["slope_north"] = Value::from(0.0);
        let e = error_of(&v);
        assert!(e.contains("pulses"), "{e}");
    }
}
