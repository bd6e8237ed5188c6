//! Synthetic flights with known truth: the scene, the flight, the scanner, and the true point of
//! every pulse, against which the georeferencing and the boresight calibration are tested.
//!
//! The simulator is the georeferencing equation of FORMATS.md section 1 run backwards from the
//! scene: for each pulse it knows where the IMU was and how it was turned (an analytic
//! trajectory), where the mirror pointed, and which surface the beam met first (exact ray
//! casting), and writes what a real system would have recorded: the trajectory as SBET and
//! SMRMSG records, and the raw pulses with their measured range, encoder angle and clock time.
//! It is pure: values in, values out, parallel with rayon only; files are written by
//! `pipeline::simulate`.
//!
//! | module | what |
//! |---|---|
//! | [`scene`] | terrain plane and convex polyhedra (gable roofs, flat slabs, pyramids) in a local ENU frame; Cyrus-Beck ray casting |
//! | [`flight`] | lines and curvature-continuous turns, attitude (crab from wind, oscillations, coordinated bank), SBET/SMRMSG records |
//! | [`scanner`] | oscillating mirror, the forward model with the true calibration, range noise, intensity, truth per pulse |
//! | [`scenario`] | the JSON-loadable description of it all and the built-in scenarios |
//! | [`targets`] | calibration target polygons and check points |
//! | [`drift`] | per-line errors of the recorded trajectory (offsets, drifts, oscillations, jumps between lines) |
//! | [`rng`] | SplitMix64 / xoshiro256++ and Box-Muller, counter-based per pulse |
//!
//! # Built-in scenarios ([`Scenario::builtin`])
//!
//! | name | strips (flying order) | above ground | speed | FOV | pulse rate, lines/s | pulses | density |
//! |---|---|---|---|---|---|---|---|
//! | `mars-3000` | S, N at x = 0; S, N at x = 1300 m (2000 m long); E, W at y = 0 (2300 m) | 3000 m, 4000 m | 60 m/s | 60 deg | 30 kHz, 20 | 6.3 M | 0.144 /m^2, 0.108 /m^2 |
//! | `uav-120` | S, N at x = 0; S, N at x = 60 m; E, W at y = 0 (all 250 m) | 120 m, 90 m | 10 m/s | 70 deg | 16 kHz, 30 | 2.4 M | 9.5 /m^2, 12.7 /m^2 |
//! | `mars-3000-drift`, `uav-120-drift` | as above; the SBET with per-line errors ([`drift`]) | | | | | | |
//! | `tiny`, `tiny-full` | S at x = 0, N at x = 6 m (60 m) | 60 m | 8 m/s | 60 deg | 5 kHz, 24 | 75 k | 9.0 /m^2 |
//!
//! `mars-3000` flies with boresight roll -2.4, pitch 2.205, heading 3.2 deg while its
//! `sensor.json` believes 0; its 100 m pyramid gets about 900 to 1300 returns a pass, at nadir
//! in strips 1, 2, 5, 6 and 23 deg off nadir in strips 3 and 4. `uav-120` has a few hundredths of
//! a degree of boresight. `tiny` has `believed` = `truth` (nonzero boresight, lever arm, range
//! offset), `tiny-full` adds a scan-angle scale and offset and a time offset.
//! `mars-3000-drift` is `mars-3000` with a POS that errs per line (0.01 deg attitude offsets,
//! 0.005 deg/min drifts, 5 cm position offsets, each of zero mean over the lines; 2 cm range
//! noise), `uav-120-drift` is `uav-120` with 0.03 deg offsets, 0.02 deg/min drifts, 3 cm
//! offsets and a 40 s oscillation on three lines; their SMRMSG reports those sizes, and
//! `truth.json` carries the errors (`trajectory_errors`).
//!
//! # Frames and conventions
//!
//! Exactly those of FORMATS.md section 1: scanner and body frames x forward, y right, z down;
//! `u_s = [sin psi, cos psi sin theta, cos psi cos theta]`; `R_b_s = Rz(dh) Ry(dp) Rx(dr)`;
//! `R_n_b = Rz(heading) Ry(pitch) Rx(roll)` with the true heading; `R_e_n` from
//! [`crate::geodesy::ned_to_ecef`] at the IMU's geodetic position on WGS84. The scanner origin is
//! `P_e + R_e_n R_n_b a_b` and the beam `R_e_n R_n_b R_b_s u_s`; the file's range is the true
//! distance minus the range offset (plus noise), its scan angle `theta_file` satisfies
//! `scale * theta_file + offset = theta_true` and its time is `t_true - time_offset_s`.
//! The scene is in the ENU frame of [`crate::geodesy::LocalEnu`] at the scenario's origin; the
//! truth is in the output CRS ([`Crs::utm_for`] of the origin unless the scenario names an EPSG
//! code), ellipsoidal heights on the CRS's ellipsoid.
//!
//! ```
//! use lidarmill::sim::{Scenario, Simulation};
//! let sim = Simulation::new(&Scenario::builtin("tiny").unwrap()).unwrap();
//! let (pulses, truth) = sim.strip_chunk(0, 0, 1000, 42).unwrap();
//! assert_eq!((pulses.len(), truth.len()), (1000, 1000));
//! assert!(truth.iter().all(|t| t.h_m > 0.0 && t.h_m < 40.0)); // ground near the origin's 20 m
//! ```

pub mod drift;
pub mod flight;
pub mod rng;
pub mod scanner;
pub mod scenario;
pub mod scene;
pub mod targets;

pub use flight::{StripWindow, Trajectory};
pub use scanner::{Calibration, PulseChunk, PulseDetail, PulseModel, TruthPoint};
pub use scenario::{CalibrationSpec, Scenario, ScenarioError};
pub use scene::Scene;
pub use targets::{CheckPoint, Target};

use crate::formats::sbet::SbetRecord;
use crate::formats::smrmsg::SmrmsgRecord;
use crate::geodesy::crs::{Crs, EpsgCode};
use crate::geodesy::{Geodetic, LocalEnu, WGS84};

/// SBET records per second.
pub const SBET_RATE_HZ: f64 = 200.0;
/// SMRMSG records per second.
pub const SMRMSG_RATE_HZ: f64 = 1.0;
/// The most pulses a scenario may ask for in all.
pub const MAX_TOTAL_PULSES: u64 = 2_000_000_000;

/// Errors while simulating (after the scenario was accepted).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SimModelError {
    #[error("strip {strip}: a true point cannot be projected: {message}")]
    Projection { strip: usize, message: String },
}

/// A scenario made ready to simulate: scene built, flight planned, CRS resolved.
#[derive(Clone, Debug)]
pub struct Simulation {
    scenario: Scenario,
    scene: Scene,
    trajectory: Trajectory,
    frame: LocalEnu,
    crs: Crs,
    truth: Calibration,
    believed: Calibration,
    pulse_counts: Vec<u64>,
    /// The recorded trajectory's errors, when the scenario has any.
    errors: Option<drift::ErrorModel>,
}

fn invalid(field: &str, message: impl Into<String>) -> ScenarioError {
    ScenarioError::Field {
        file: String::from("scenario"),
        field: field.to_string(),
        message: message.into(),
    }
}

impl Simulation {
    /// Validates the scenario, builds the scene and plans the flight. Errors name the field.
    pub fn new(scenario: &Scenario) -> Result<Simulation, ScenarioError> {
        let o = &scenario.origin;
        if !(o.lat_deg.is_finite() && o.lat_deg.abs() <= 84.0) {
            return Err(invalid(
                "origin.lat_deg",
                format!("{}: must be within +-84 degrees (UTM)", o.lat_deg),
            ));
        }
        if !(o.lon_deg.is_finite() && o.lon_deg.abs() <= 180.0) {
            return Err(invalid(
                "origin.lon_deg",
                format!("{}: must be within +-180 degrees", o.lon_deg),
            ));
        }
        if !(o.h_m.is_finite() && o.h_m.abs() < 1e4) {
            return Err(invalid(
                "origin.h_m",
                format!("{}: must be within +-10 km", o.h_m),
            ));
        }
        let t = &scenario.terrain;
        for (name, v, limit) in [
            ("z0_m", t.z0_m, 1e4),
            ("slope_east", t.slope_east, 1.0),
            ("slope_north", t.slope_north, 1.0),
        ] {
            if !(v.is_finite() && v.abs() <= limit) {
                return Err(invalid(
                    &format!("terrain.{name}"),
                    format!("{v}: must be finite, at most {limit} in size"),
                ));
            }
        }
        let sc = &scenario.scanner;
        let scanner_checks = [
            (
                "fov_deg",
                sc.fov_deg,
                sc.fov_deg > 0.0 && sc.fov_deg < 170.0,
                "must be in (0, 170) degrees",
            ),
            (
                "pulse_rate_hz",
                sc.pulse_rate_hz,
                sc.pulse_rate_hz > 0.0 && sc.pulse_rate_hz <= 1e7,
                "must be in (0, 10 MHz]",
            ),
            (
                "scan_rate_hz",
                sc.scan_rate_hz,
                sc.scan_rate_hz > 0.0 && sc.scan_rate_hz <= sc.pulse_rate_hz / 8.0,
                "must be positive and at most an eighth of the pulse rate",
            ),
            (
                "max_range_m",
                sc.max_range_m,
                sc.max_range_m > 0.0 && sc.max_range_m <= 1e5,
                "must be in (0, 100 km]",
            ),
        ];
        for (name, v, ok, msg) in scanner_checks {
            if !(ok && v.is_finite()) {
                return Err(invalid(&format!("scanner.{name}"), format!("{v}: {msg}")));
            }
        }
        if !(scenario.range_noise_m.is_finite() && (0.0..=100.0).contains(&scenario.range_noise_m))
        {
            return Err(invalid(
                "range_noise_m",
                format!("{}: must be in [0, 100] m", scenario.range_noise_m),
            ));
        }
        let a = &scenario.accuracy;
        for (name, v) in [
            ("horizontal_sigma_m", a.horizontal_sigma_m),
            ("vertical_sigma_m", a.vertical_sigma_m),
            ("velocity_sigma_mps", a.velocity_sigma_mps),
            ("roll_pitch_sigma_deg", a.roll_pitch_sigma_deg),
            ("heading_sigma_deg", a.heading_sigma_deg),
        ] {
            if !(v.is_finite() && (0.0..1e3).contains(&v)) {
                return Err(invalid(
                    &format!("accuracy.{name}"),
                    format!("{v}: must be in [0, 1000)"),
                ));
            }
        }
        if scenario.check_point_count > 10_000 {
            return Err(invalid(
                "check_point_count",
                format!("{}: at most 10000", scenario.check_point_count),
            ));
        }
        scenario.truth.validate_prefixed("truth")?;
        scenario.believed.validate_prefixed("believed")?;
        let scene = Scene::new(scenario.terrain, &scenario.objects).map_err(|e| {
            invalid(
                &format!("objects[{}].{}", e.index, e.field),
                format!("{} ({}): {}", e.value, e.id, e.message),
            )
        })?;
        let frame = LocalEnu::new(WGS84, Geodetic::from_degrees(o.lat_deg, o.lon_deg, o.h_m));
        let trajectory = Trajectory::new(
            frame,
            &scenario.flight,
            &scenario.motion,
            scenario.wander_rad,
            scenario.time.start_sow_s,
        )
        .map_err(|e| match e {
            flight::FlightError::Invalid {
                field,
                value,
                message,
            } => invalid(&field, format!("{value}: {message}")),
            other => invalid("flight.strips", other.to_string()),
        })?;
        let crs = match scenario.crs_epsg {
            None => Crs::utm_for(o.lat_deg, o.lon_deg),
            Some(code) => Crs::from_epsg(EpsgCode(code)),
        }
        .map_err(|e| invalid("crs_epsg", e.to_string()))?;
        // every strip must fly above the ground it scans
        for (i, s) in scenario.flight.strips.iter().enumerate() {
            let [x, y] = s.start_enu_m;
            let (sa, ca) = s.azimuth_deg.to_radians().sin_cos();
            for (px, py) in [(x, y), (x + s.length_m * sa, y + s.length_m * ca)] {
                if s.altitude_m - scene.surface_height_m(px, py) < 1.0 {
                    return Err(invalid(
                        &format!("flight.strips[{i}].altitude_m"),
                        format!("{}: below the ground", s.altitude_m),
                    ));
                }
            }
        }
        // from length and speed, not from the window's end times, which carry the rounding of
        // a second of week (2000 m at 60 m/s and 30 kHz is 1e6 pulses, not 999999)
        let pulse_counts: Vec<u64> = trajectory
            .strips()
            .iter()
            .zip(&scenario.flight.strips)
            .map(|(w, s)| {
                (s.length_m * scenario.scanner.pulse_rate_hz / w.speed_mps + 1e-6)
                    .floor()
                    .max(0.0) as u64
            })
            .collect();
        let total: u64 = pulse_counts.iter().sum();
        if total > MAX_TOTAL_PULSES {
            return Err(invalid(
                "scanner.pulse_rate_hz",
                format!("{total} pulses in all: at most {MAX_TOTAL_PULSES}"),
            ));
        }
        let errors = match &scenario.trajectory_errors {
            Some(spec) => {
                spec.validate(scenario.flight.strips.len())
                    .map_err(|(field, message)| invalid(&field, message))?;
                Some(spec.model(trajectory.strips()))
            }
            None => None,
        };
        let sim = Simulation {
            errors,
            scenario: scenario.clone(),
            scene,
            trajectory,
            frame,
            crs,
            truth: scenario.truth.to_calibration(),
            believed: scenario.believed.to_calibration(),
            pulse_counts,
        };
        // the scanned area must project in the output CRS
        for (i, s) in scenario.flight.strips.iter().enumerate() {
            let g = WGS84.to_geodetic(sim.frame.to_ecef(nalgebra::Vector3::new(
                s.start_enu_m[0],
                s.start_enu_m[1],
                0.0,
            )));
            let ok = sim
                .crs
                .project(g.lat_rad, g.lon_rad)
                .is_ok_and(|(e, n)| e.is_finite() && n.is_finite());
            if !ok {
                return Err(invalid(
                    &format!("flight.strips[{i}]"),
                    format!("does not project in {}", sim.crs.label()),
                ));
            }
        }
        Ok(sim)
    }

    /// The same simulation with another range noise (m).
    pub fn with_range_noise(mut self, sigma_m: f64) -> Simulation {
        self.scenario.range_noise_m = sigma_m.max(0.0);
        self
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }
    pub fn scene(&self) -> &Scene {
        &self.scene
    }
    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }
    pub fn frame(&self) -> &LocalEnu {
        &self.frame
    }
    /// The output CRS of the truth and the check points.
    pub fn crs(&self) -> &Crs {
        &self.crs
    }
    pub fn truth_calibration(&self) -> &Calibration {
        &self.truth
    }
    pub fn believed_calibration(&self) -> &Calibration {
        &self.believed
    }

    pub fn strip_count(&self) -> usize {
        self.pulse_counts.len()
    }
    /// Pulses of strip `strip` (0-based; 0 for a strip that does not exist).
    pub fn strip_pulse_count(&self, strip: usize) -> u64 {
        self.pulse_counts.get(strip).copied().unwrap_or(0)
    }
    pub fn total_pulse_count(&self) -> u64 {
        self.pulse_counts.iter().sum()
    }
    /// The strip's scanned window in true time.
    pub fn strip_window(&self, strip: usize) -> Option<StripWindow> {
        self.trajectory.strips().get(strip).copied()
    }

    /// The forward model with the true calibration.
    pub fn pulse_model(&self) -> PulseModel<'_> {
        let lowest_agl_m = self
            .scenario
            .flight
            .strips
            .iter()
            .map(|s| s.altitude_m - self.scenario.terrain.z0_m)
            .fold(f64::INFINITY, f64::min)
            .max(1.0);
        PulseModel {
            scene: &self.scene,
            trajectory: &self.trajectory,
            frame: &self.frame,
            scanner: self.scenario.scanner,
            truth: self.truth,
            range_noise_m: self.scenario.range_noise_m,
            reference_range_m: lowest_agl_m,
        }
    }

    /// Pulses `first_pulse .. first_pulse + n` of strip `strip` (0-based), clipped to the strip,
    /// with their truth, generated in parallel; the noise comes from `seed`.
    pub fn strip_chunk(
        &self,
        strip: usize,
        first_pulse: u64,
        n: usize,
        seed: u64,
    ) -> Result<PulseChunk, SimModelError> {
        let (Some(window), count) = (self.strip_window(strip), self.strip_pulse_count(strip))
        else {
            return Ok((Vec::new(), Vec::new()));
        };
        let start = first_pulse.min(count);
        let end = first_pulse.saturating_add(n as u64).min(count);
        scanner::simulate_pulses(
            &self.pulse_model(),
            &self.crs,
            &window,
            strip,
            start..end,
            seed,
        )
    }

    /// SBET records at 200 Hz over the whole flight.
    pub fn sbet_record_count(&self) -> u64 {
        self.trajectory.record_count(SBET_RATE_HZ)
    }
    /// SBET records `first .. first + n` (fewer at the end).
    /// With trajectory errors ([`drift`]) these are the recorded, not the true, records.
    pub fn sbet_chunk(&self, first: u64, n: usize) -> Vec<SbetRecord> {
        match &self.errors {
            None => self.trajectory.sbet_chunk(first, n, SBET_RATE_HZ),
            Some(errors) => {
                use rayon::prelude::*;
                let total = self.sbet_record_count();
                let last = first.saturating_add(n as u64).min(total);
                (first.min(last)..last)
                    .into_par_iter()
                    .map(|i| {
                        let tag = self.trajectory.record_time_s(i, SBET_RATE_HZ);
                        errors.recorded(&self.trajectory, tag)
                    })
                    .collect()
            }
        }
    }

    /// The recorded trajectory's errors, resolved per strip; `None` when it is the truth.
    pub fn trajectory_errors(&self) -> Option<&drift::ErrorModel> {
        self.errors.as_ref()
    }
    /// SMRMSG records at 1 Hz over the whole flight.
    pub fn smrmsg_records(&self) -> Vec<SmrmsgRecord> {
        self.trajectory
            .smrmsg_records(&self.scenario.accuracy, SMRMSG_RATE_HZ)
    }

    /// Target polygons of all objects.
    pub fn targets(&self) -> Vec<Target> {
        targets::targets(&self.scene, &self.frame)
    }
    /// Check points on open ground (`scenario.check_point_count` of them where there is room).
    pub fn check_points(&self) -> Result<Vec<CheckPoint>, SimModelError> {
        let strips = &self.scenario.flight.strips;
        let starts: Vec<[f64; 2]> = strips.iter().map(|s| s.start_enu_m).collect();
        let lengths: Vec<f64> = strips.iter().map(|s| s.length_m).collect();
        targets::check_points(
            &self.scene,
            &self.frame,
            &self.crs,
            self.trajectory.strips(),
            &starts,
            &lengths,
            0.5 * self.scenario.scanner.fov_deg.to_radians(),
            self.scenario.check_point_count,
        )
    }
}

impl CalibrationSpec {
    fn validate_prefixed(&self, prefix: &str) -> Result<(), ScenarioError> {
        self.validate_fields(prefix)
            .map_err(|(field, message)| invalid(&field, message))
    }
}
