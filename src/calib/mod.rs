//! Boresight calibration: two estimators behind one interface.
//!
//! - [`planes`] (the default): rigorous least squares on planar patches found automatically
//!   where strips overlap, boresight (and optionally lever arm, range offset, scan-angle terms,
//!   time offset) estimated jointly with the patches' planes.
//! - [`targets`]: the sequential field method on surveyed calibration targets (gable roofs,
//!   flat surfaces, pyramids).
//!
//! Both take the same [`CalibInput`]: the trajectory, the strips' measurements (pulses with a
//! return, thinned where there are many: [`Measurement`]) and the starting calibration, and
//! return a [`CalibResult`] with the full calibration (not an increment), sigmas, correlations,
//! residuals, warnings and the iteration history. They are pure: values in, values out. Each
//! iteration goes to a callback, which may stop the estimator between iterations by returning
//! [`std::ops::ControlFlow::Break`] ([`CalibError::Stopped`]).
//!
//! # Working frame
//!
//! Everything is computed in one local east-north-up Cartesian frame `l` ([`LocalEnu`] on
//! WGS84 at the trajectory's mean latitude and longitude, height 0): planes stay planes in it,
//! and no map projection enters the adjustment. `R_l_e` is the transpose of `enu_to_ecef`.
//!
//! # Observation equation
//!
//! For a measurement with range `rho` (m), scan angle `theta` and along-track angle `psi` (rad)
//! at time `t` (s, trajectory time), with the calibration `x = (d_roll, d_pitch, d_heading,
//! a_b, rho0, k, theta0, dt)` of FORMATS.md sections 1 and 4:
//!
//! ```text
//! theta' = k theta + theta0                                   (rad)
//! u_s    = [sin psi, cos psi sin theta', cos psi cos theta']   scanner frame (x fwd, y right, z down)
//! R_b_s  = Rz(d_heading) Ry(d_pitch) Rx(d_roll)               scanner -> body
//! X_l    = P_l(t+dt) + R_l_b(t+dt) ( a_b + R_b_s (rho + rho0) u_s )      local ENU (m)
//! ```
//!
//! with `P_l = R_l_e (P_e - O_e)` (the IMU position, `O_e` the frame origin) and `R_l_b = R_l_e
//! R_e_n R_n_b` from [`Trajectory::pose`]. A planar patch `j` is `n_j . (X - c_j) = 0` with unit
//! normal `n_j` and a point `c_j` on it (the weighted centroid of its points). The observation of
//! point `i` in patch `j` is its signed distance
//!
//! ```text
//! r_i = n_j . (X_l,i(x) - c_j)          (m; expected 0, noise ~ range noise times |n . u|)
//! ```
//!
//! # Jacobian
//!
//! `dr_i/dx = n_j . dX_l/dx`, with `q = (rho + rho0)`, `v = R_b_s u_s` (body frame, unit),
//! `R_l_b` and all vectors in the frame their subscript says, `[e]x` the cross-product matrix:
//!
//! ```text
//! dX/d d_roll    = R_l_b Rz Ry Rx [e_x]x u_s  q        (m/rad)
//! dX/d d_pitch   = R_l_b Rz Ry [e_y]x Rx u_s  q        (m/rad)
//! dX/d d_heading = R_l_b Rz [e_z]x Ry Rx u_s  q        (m/rad)
//! dX/d a_b       = R_l_b                               (m/m, columns x fwd, y right, z down)
//! dX/d rho0      = R_l_b v                             (m/m)
//! dX/d k         = R_l_b R_b_s du/dtheta' theta q      (m per unit scale)
//! dX/d theta0    = R_l_b R_b_s du/dtheta'  q           (m/rad)
//! dX/d dt        = dP_l/dt + R_l_b [w]x (a_b + v q)    (m/s)
//! du/dtheta'     = [0, cos psi cos theta', -cos psi sin theta']
//! ```
//!
//! where `dP_l/dt` is the trajectory's velocity (the slope of its linear interpolation) and
//! `w` the body-frame angular rate of the interval (`log(R_i^T R_i+1) / (t_i+1 - t_i)`), exact
//! for the interpolation of [`crate::trajectory`]. Every entry is checked against central
//! finite differences of the equation itself in the tests.
//!
//! # Roll from flat surfaces (the field method's relation)
//!
//! Over flat ground at depth `H` below the scanner, a beam at the true scan angle `theta`
//! meets the ground at range `H / cos theta`. Georeferenced with a roll error `e` (the believed
//! boresight roll minus the true one), the beam is drawn at `theta - e` (`Rx(e)` turns the
//! scanner's y axis towards its z axis), and the point lands at cross-track
//! `y = H (tan theta cos e - sin e)` and depth `z = H (cos e + tan theta sin e)` (`y` to the
//! right of the body's x axis, `z` down). Eliminating `tan theta`, the georeferenced ground is
//! the plane `z cos e - y sin e = H`: tilted by exactly `e` about the flight axis, its right
//! side lowered for `e > 0`, whatever the flying height. Its height slope along the strip's
//! right direction is `-tan e` plus the surface's own slope. The same surface flown in the
//! opposite direction tilts the other way in the map, so with both slopes `s_a`, `s_b` taken
//! along the first strip's right direction the surface's own slope cancels:
//! `s_a - s_b = -2 tan e`, and the roll correction (true minus believed) is
//! `-e = atan((s_a - s_b) / 2)`.
//!
//! # Assumptions
//!
//! The trajectory is right (its errors go into the residuals); surfaces used are planar
//! within the range noise; strips overlap, in opposite directions for pitch and heading; the
//! boresight angles are below a few degrees (the coarse-to-fine search starts with patches of
//! a tenth of the range in size). What cannot be separated is warned about, not hidden.

pub mod linalg;
pub mod planes;
pub mod strip_corrections;
pub mod targets;

use crate::formats::lmr::Pulse;
use crate::geodesy::{Geodetic, LocalEnu, WGS84};
use crate::georef::Calibration;
use crate::linalg::{log_rotation, rot_x, rot_y, rot_z};
use crate::trajectory::{Lookup, Trajectory};
use nalgebra::{Rotation3, Vector3};
use serde::Serialize;

/// One pulse with a return, in trajectory time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measurement {
    /// Index of the strip in [`CalibInput::strips`].
    pub strip: u16,
    /// Pulse time in the trajectory's time (GPS seconds of week), before the time offset (s).
    pub time_s: f64,
    /// Measured range, before the range offset (m).
    pub range_m: f64,
    pub scan_angle_rad: f32,
    pub along_angle_rad: f32,
}

impl Measurement {
    /// From a pulse of strip `strip` whose times are already in trajectory time.
    pub fn from_pulse(strip: u16, p: &Pulse) -> Measurement {
        Measurement {
            strip,
            time_s: p.time_s,
            range_m: p.range_m,
            scan_angle_rad: p.scan_angle_rad,
            along_angle_rad: p.along_angle_rad,
        }
    }
}

/// What an estimator may adjust.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Unknown {
    BoresightRoll,
    BoresightPitch,
    BoresightHeading,
    LeverArmX,
    LeverArmY,
    LeverArmZ,
    RangeOffset,
    ScanAngleScale,
    ScanAngleOffset,
    TimeOffset,
}

impl Unknown {
    /// The boresight angles, always estimated first.
    pub const BORESIGHT: [Unknown; 3] = [
        Unknown::BoresightRoll,
        Unknown::BoresightPitch,
        Unknown::BoresightHeading,
    ];

    /// Parses a `--estimate` list: `boresight`, `lever_arm` (x, y, z), `lever_arm_xy`,
    /// `range_offset`, `scan_angle_scale`, `scan_angle_offset`, `time_offset`, comma-separated.
    /// The boresight is always included and comes first.
    pub fn parse_list(list: &str) -> Result<Vec<Unknown>, CalibError> {
        let mut out = Unknown::BORESIGHT.to_vec();
        for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let add: &[Unknown] = match item {
                "boresight" => &[],
                "lever_arm" => &[Unknown::LeverArmX, Unknown::LeverArmY, Unknown::LeverArmZ],
                "lever_arm_xy" => &[Unknown::LeverArmX, Unknown::LeverArmY],
                "range_offset" => &[Unknown::RangeOffset],
                "scan_angle_scale" => &[Unknown::ScanAngleScale],
                "scan_angle_offset" => &[Unknown::ScanAngleOffset],
                "time_offset" => &[Unknown::TimeOffset],
                other => {
                    return Err(CalibError::BadOption {
                        option: "estimate".into(),
                        message: format!(
                            "unknown term {other:?}; known: boresight, lever_arm, lever_arm_xy, \
                             range_offset, scan_angle_scale, scan_angle_offset, time_offset"
                        ),
                    });
                }
            };
            for u in add {
                if !out.contains(u) {
                    out.push(*u);
                }
            }
        }
        Ok(out)
    }

    /// The name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            Unknown::BoresightRoll => "boresight_roll_deg",
            Unknown::BoresightPitch => "boresight_pitch_deg",
            Unknown::BoresightHeading => "boresight_heading_deg",
            Unknown::LeverArmX => "lever_arm_x_m",
            Unknown::LeverArmY => "lever_arm_y_m",
            Unknown::LeverArmZ => "lever_arm_z_m",
            Unknown::RangeOffset => "range_offset_m",
            Unknown::ScanAngleScale => "scan_angle_scale",
            Unknown::ScanAngleOffset => "scan_angle_offset_deg",
            Unknown::TimeOffset => "time_offset_s",
        }
    }

    /// Factor from the working unit (rad, m, 1, s) to the reported unit (deg, m, 1, s).
    pub fn report_factor(self) -> f64 {
        match self {
            Unknown::BoresightRoll
            | Unknown::BoresightPitch
            | Unknown::BoresightHeading
            | Unknown::ScanAngleOffset => 1f64.to_degrees(),
            _ => 1.0,
        }
    }

    /// The value of this unknown in a calibration (working units).
    pub fn get(self, c: &Calibration) -> f64 {
        match self {
            Unknown::BoresightRoll => c.boresight_roll_rad,
            Unknown::BoresightPitch => c.boresight_pitch_rad,
            Unknown::BoresightHeading => c.boresight_heading_rad,
            Unknown::LeverArmX => c.lever_arm_body_m.x,
            Unknown::LeverArmY => c.lever_arm_body_m.y,
            Unknown::LeverArmZ => c.lever_arm_body_m.z,
            Unknown::RangeOffset => c.range_offset_m,
            Unknown::ScanAngleScale => c.scan_angle_scale,
            Unknown::ScanAngleOffset => c.scan_angle_offset_rad,
            Unknown::TimeOffset => c.time_offset_s,
        }
    }

    /// Adds `delta` (working units) to this unknown of `c`.
    pub fn add(self, c: &mut Calibration, delta: f64) {
        match self {
            Unknown::BoresightRoll => c.boresight_roll_rad += delta,
            Unknown::BoresightPitch => c.boresight_pitch_rad += delta,
            Unknown::BoresightHeading => c.boresight_heading_rad += delta,
            Unknown::LeverArmX => c.lever_arm_body_m.x += delta,
            Unknown::LeverArmY => c.lever_arm_body_m.y += delta,
            Unknown::LeverArmZ => c.lever_arm_body_m.z += delta,
            Unknown::RangeOffset => c.range_offset_m += delta,
            Unknown::ScanAngleScale => c.scan_angle_scale += delta,
            Unknown::ScanAngleOffset => c.scan_angle_offset_rad += delta,
            Unknown::TimeOffset => c.time_offset_s += delta,
        }
    }
}

/// A calibration target of FORMATS.md section 6, its polygon in the working frame.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetPolygon {
    pub id: String,
    pub kind: TargetKind,
    /// Ring vertices (east, north) in the working ENU frame (m); closed or not.
    pub ring_enu_m: Vec<[f64; 2]>,
}

/// The kinds of calibration targets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    GableRoof,
    FlatSurface,
    Pyramid,
}

impl TargetKind {
    pub fn parse(s: &str) -> Option<TargetKind> {
        match s {
            "gable_roof" => Some(TargetKind::GableRoof),
            "flat_surface" => Some(TargetKind::FlatSurface),
            "pyramid" => Some(TargetKind::Pyramid),
            _ => None,
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            TargetKind::GableRoof => "gable_roof",
            TargetKind::FlatSurface => "flat_surface",
            TargetKind::Pyramid => "pyramid",
        }
    }
}

/// Everything an estimator needs.
pub struct CalibInput<'a> {
    pub trajectory: &'a Trajectory,
    /// Strip names (the `.lmr` headers' `strip`), for messages.
    pub strips: &'a [String],
    /// Pulses with a return, each strip's in time order (strips may follow one another).
    pub measurements: &'a [Measurement],
    /// The calibration to start from (the sensor's).
    pub initial: Calibration,
    /// The working frame.
    pub frame: LocalEnu,
    /// One-sigma range noise (m), the sensor's error budget; sets the planarity thresholds.
    pub range_sigma_m: f64,
}

impl CalibInput<'_> {
    /// The working frame for a trajectory: ENU on WGS84 at its mean position, height 0.
    pub fn frame_for(trajectory: &Trajectory) -> LocalEnu {
        let (lat_deg, lon_deg) = trajectory.mean_lat_lon_deg();
        LocalEnu::new(WGS84, Geodetic::from_degrees(lat_deg, lon_deg, 0.0))
    }
}

/// One iteration of an estimator, for the progress line and the history.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct IterationRecord {
    /// Correspondence round (planes) or sweep (targets), from 1.
    pub round: u32,
    pub iteration: u32,
    /// Patch size of the round (planes), 0 for targets.
    pub cell_m: f64,
    pub patches: usize,
    pub observations: usize,
    pub rmse_m: f64,
    pub boresight_deg: [f64; 3],
    /// Largest change of a boresight angle, or of a line's attitude correction, in this
    /// iteration (deg).
    pub step_deg: f64,
}

impl std::fmt::Display for IterationRecord {
    /// One progress line: round, iteration, patch size, counts, residual and the boresight.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "round {} iteration {:>2}  cells {:>7.1} m  {:>6} patches  {:>8} obs  rmse {:.4} m  \
             roll {:+.5} pitch {:+.5} heading {:+.5} deg  step {:.6} deg",
            self.round,
            self.iteration,
            self.cell_m,
            self.patches,
            self.observations,
            self.rmse_m,
            self.boresight_deg[0],
            self.boresight_deg[1],
            self.boresight_deg[2],
            self.step_deg
        )
    }
}

/// One target's measurement in the field method, for the report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TargetMeasurement {
    pub id: String,
    pub kind: TargetKind,
    /// 1-based strip numbers (positions in the input) of the two passes.
    pub strips: [usize; 2],
    /// `ridge_offset_m`, `tilt_difference_rad` or `apex_shift_m`.
    pub quantity: &'static str,
    pub value: f64,
    pub height_m: f64,
    pub cross_track_m: f64,
    pub residual_rmse_m: f64,
    /// The angle correction this target alone gives (deg).
    pub angle_deg: f64,
}

/// What an estimator found.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CalibResult {
    pub method: &'static str,
    /// The full calibration (initial values where not estimated).
    pub calibration: Calibration,
    pub unknowns: Vec<Unknown>,
    /// One-sigma a-posteriori standard deviations, in working units, per unknown.
    pub sigmas: Vec<f64>,
    /// Correlation matrix, in the order of `unknowns`.
    pub correlation: Vec<Vec<f64>>,
    pub observations: u64,
    pub patches: usize,
    pub iterations: u32,
    pub rmse_before_m: f64,
    pub rmse_after_m: f64,
    pub history: Vec<IterationRecord>,
    pub warnings: Vec<String>,
    pub target_measurements: Vec<TargetMeasurement>,
    pub timings: Timings,
    /// The lines' trajectory model (`none` when only the calibration was estimated).
    pub trajectory_model: strip_corrections::CorrectionModel,
    /// Each line's estimated corrections ([`strip_corrections`]); empty for `none`.
    pub trajectory_corrections: Vec<strip_corrections::LineCorrection>,
    /// Control points that entered the adjustment.
    pub control_patches: usize,
}

/// Where an estimator spent its time (s).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Timings {
    /// Georeferencing every measurement with the current calibration, once per round.
    pub georef_s: f64,
    /// Binning and plane fits of the patch (or target) search.
    pub patch_search_s: f64,
    /// Normal equations, solves and trial steps.
    pub adjustment_s: f64,
}

/// Why a calibration could not be estimated; each names what is missing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    #[error("no measurements: {0}")]
    NoData(String),
    #[error(
        "too few planar patches: {found} found where strips overlap, {needed} needed ({detail})"
    )]
    TooFewPatches {
        found: usize,
        needed: usize,
        detail: String,
    },
    #[error("target {id} ({kind}): {message}")]
    Target {
        id: String,
        kind: String,
        message: String,
    },
    #[error("no usable {kind} target: {message}")]
    MissingTargets { kind: String, message: String },
    #[error("the normal equations are singular: {0}")]
    Singular(String),
    #[error("--{option}: {message}")]
    BadOption { option: String, message: String },
    #[error("did not converge: {0}")]
    NoConvergence(String),
    /// The progress callback returned [`std::ops::ControlFlow::Break`].
    #[error("stopped by the caller after {iterations} iteration(s)")]
    Stopped { iterations: u32 },
}

/// A pose in the working frame, with the interval's rates for the time offset's Jacobian.
#[derive(Clone, Copy, Debug)]
pub struct LocalPose {
    pub position_m: Vector3<f64>,
    pub body_to_local: Rotation3<f64>,
    /// Velocity of the IMU in the working frame (m/s).
    pub velocity_mps: Vector3<f64>,
    /// Angular rate in the body frame (rad/s).
    pub rate_body_radps: Vector3<f64>,
    /// The local down direction (the ellipsoid's inward normal) in the working frame, at the
    /// interval's first record: the axis of a heading correction.
    pub down_local: Vector3<f64>,
}

/// Looks up poses in the working frame.
pub struct PoseSource<'a> {
    trajectory: &'a Trajectory,
    ecef_to_local: Rotation3<f64>,
    origin_ecef_m: Vector3<f64>,
    /// The turn of the local level frame per metre moved east and north (rad/m) and the
    /// tangent of the latitude, at the frame's origin.
    level_turn: LevelTurn,
}

/// How the local level frame turns as the IMU moves (the radii of curvature), at one latitude.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LevelTurn {
    /// 1 / N: the turn per metre moved east (rad/m).
    pub rad_per_m_east: f64,
    /// 1 / M: the turn per metre moved north (rad/m).
    pub rad_per_m_north: f64,
    pub tan_lat: f64,
}

impl<'a> PoseSource<'a> {
    pub fn new(trajectory: &'a Trajectory, frame: &LocalEnu) -> Self {
        let lat = frame.origin.lat_rad;
        let e = frame.ellipsoid;
        let n = e.prime_vertical_radius_m(lat);
        let w2 = 1.0 - e.e2() * lat.sin().powi(2);
        let m = n * (1.0 - e.e2()) / w2;
        PoseSource {
            trajectory,
            ecef_to_local: frame.enu_to_ecef.transpose(),
            origin_ecef_m: frame.origin_ecef.0,
            level_turn: LevelTurn {
                rad_per_m_east: 1.0 / n,
                rad_per_m_north: 1.0 / m,
                tan_lat: lat.tan(),
            },
        }
    }

    /// How the local level frame turns as the IMU moves, at the frame's origin.
    pub fn level_turn(&self) -> LevelTurn {
        self.level_turn
    }

    /// The pose at `time_s` (with rates when `rates`), or `None` outside the trajectory.
    pub fn pose(&self, time_s: f64, rates: bool) -> Option<LocalPose> {
        match self.trajectory.lookup(time_s) {
            Lookup::Inside { index, fraction } => Some(self.pose_at(index, fraction, rates)),
            _ => None,
        }
    }

    /// The pose in trajectory interval `index` at `fraction`.
    pub fn pose_at(&self, index: usize, fraction: f64, rates: bool) -> LocalPose {
        let p = self.trajectory.pose_at(index, fraction);
        let (velocity_mps, rate_body_radps) = if rates {
            let s = self.trajectory.samples();
            let dt = s[index + 1].time_s - s[index].time_s;
            let a = self.trajectory.pose_at(index, 0.0);
            let b = self.trajectory.pose_at(index, 1.0);
            let w = log_rotation(&(a.body_to_ecef.transpose() * b.body_to_ecef));
            (
                self.ecef_to_local * (b.position_ecef_m - a.position_ecef_m) * (1.0 / dt),
                w * (1.0 / dt),
            )
        } else {
            (Vector3::zeros(), Vector3::zeros())
        };
        let record = self.trajectory.record_body_to_ecef(index);
        LocalPose {
            position_m: self.ecef_to_local * (p.position_ecef_m - self.origin_ecef_m),
            body_to_local: self.ecef_to_local * p.body_to_ecef,
            velocity_mps,
            rate_body_radps,
            down_local: self.ecef_to_local * (record * self.trajectory.down_body(index)),
        }
    }

    pub fn trajectory(&self) -> &Trajectory {
        self.trajectory
    }
}

/// The calibration terms of the equation, prepared once per calibration.
#[derive(Clone, Copy, Debug)]
pub struct Model {
    pub calibration: Calibration,
    rz: Rotation3<f64>,
    ry: Rotation3<f64>,
    rx: Rotation3<f64>,
    scanner_to_body: Rotation3<f64>,
}

impl Model {
    pub fn new(calibration: Calibration) -> Model {
        let rz = rot_z(calibration.boresight_heading_rad);
        let ry = rot_y(calibration.boresight_pitch_rad);
        let rx = rot_x(calibration.boresight_roll_rad);
        Model {
            calibration,
            rz,
            ry,
            rx,
            scanner_to_body: rz * ry * rx,
        }
    }

    /// `theta'` and `u_s` of a measurement.
    #[inline]
    fn beam(&self, m: &Measurement) -> (f64, Vector3<f64>, Vector3<f64>) {
        let c = &self.calibration;
        let theta = c.scan_angle_scale * f64::from(m.scan_angle_rad) + c.scan_angle_offset_rad;
        let psi = f64::from(m.along_angle_rad);
        let (st, ct) = theta.sin_cos();
        let (sp, cp) = psi.sin_cos();
        (
            theta,
            Vector3::new(sp, cp * st, cp * ct),
            Vector3::new(0.0, cp * ct, -cp * st),
        )
    }

    /// The point in the working frame (m).
    #[inline]
    pub fn point(&self, pose: &LocalPose, m: &Measurement) -> Vector3<f64> {
        let (_, u_s, _) = self.beam(m);
        let q = m.range_m + self.calibration.range_offset_m;
        pose.position_m
            + pose.body_to_local
                * (self.calibration.lever_arm_body_m + self.scanner_to_body * u_s * q)
    }

    /// The point and `dX/dx` for each unknown (module docs), in the working frame.
    #[inline]
    pub fn point_and_jacobian(
        &self,
        pose: &LocalPose,
        m: &Measurement,
        unknowns: &[Unknown],
        out: &mut [Vector3<f64>],
    ) -> Vector3<f64> {
        let c = &self.calibration;
        let (theta, u_s, du) = self.beam(m);
        let q = m.range_m + c.range_offset_m;
        let v = self.scanner_to_body * u_s;
        let r = pose.body_to_local;
        for (k, u) in unknowns.iter().enumerate() {
            out[k] = match u {
                Unknown::BoresightRoll => {
                    r * (self.rz * self.ry * self.rx * Vector3::new(1.0, 0.0, 0.0).cross(&u_s)) * q
                }
                Unknown::BoresightPitch => {
                    r * (self.rz * self.ry * Vector3::new(0.0, 1.0, 0.0).cross(&(self.rx * u_s)))
                        * q
                }
                Unknown::BoresightHeading => {
                    r * (self.rz * Vector3::new(0.0, 0.0, 1.0).cross(&(self.ry * self.rx * u_s)))
                        * q
                }
                Unknown::LeverArmX => r.matrix().column(0).into_owned(),
                Unknown::LeverArmY => r.matrix().column(1).into_owned(),
                Unknown::LeverArmZ => r.matrix().column(2).into_owned(),
                Unknown::RangeOffset => r * v,
                Unknown::ScanAngleScale => {
                    r * (self.scanner_to_body * du) * (q * f64::from(m.scan_angle_rad))
                }
                Unknown::ScanAngleOffset => r * (self.scanner_to_body * du) * q,
                Unknown::TimeOffset => {
                    pose.velocity_mps
                        + r * pose.rate_body_radps.cross(&(c.lever_arm_body_m + v * q))
                }
            };
        }
        let _ = theta;
        pose.position_m + r * (c.lever_arm_body_m + v * q)
    }
}

/// Georeferences measurements into the working frame in parallel (a trajectory cursor per
/// task); `None` where the time is outside the trajectory.
pub fn georeference_all(
    poses: &PoseSource<'_>,
    model: &Model,
    measurements: &[Measurement],
) -> Vec<Option<Vector3<f64>>> {
    use rayon::prelude::*;
    const TASK: usize = 32 * 1024;
    let dt = model.calibration.time_offset_s;
    measurements
        .par_chunks(TASK)
        .flat_map_iter(|chunk| {
            let mut cursor = poses.trajectory().cursor();
            chunk
                .iter()
                .map(|m| match cursor.lookup(m.time_s + dt) {
                    Lookup::Inside { index, fraction } => {
                        let pose = poses.pose_at(index, fraction, false);
                        Some(model.point(&pose, m))
                    }
                    _ => None,
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// The mean flight direction (unit, working frame, horizontal) of each strip.
pub fn strip_directions(
    poses: &PoseSource<'_>,
    strips: usize,
    measurements: &[Measurement],
) -> Vec<Option<[f64; 2]>> {
    let mut first: Vec<Option<f64>> = vec![None; strips];
    let mut last: Vec<Option<f64>> = vec![None; strips];
    for m in measurements {
        let s = m.strip as usize;
        if s < strips {
            first[s] = Some(first[s].map_or(m.time_s, |t: f64| t.min(m.time_s)));
            last[s] = Some(last[s].map_or(m.time_s, |t: f64| t.max(m.time_s)));
        }
    }
    (0..strips)
        .map(|s| {
            let (a, b) = (first[s]?, last[s]?);
            let pa = poses.pose(a, false)?;
            let pb = poses.pose(b, false)?;
            let d = pb.position_m - pa.position_m;
            let n = (d.x * d.x + d.y * d.y).sqrt();
            if n > 0.0 {
                Some([d.x / n, d.y / n])
            } else {
                // a hovering strip: the body's x axis
                let x = pa.body_to_local.matrix().column(0).into_owned();
                let n = (x.x * x.x + x.y * x.y).sqrt().max(1e-12);
                Some([x.x / n, x.y / n])
            }
        })
        .collect()
}

/// Whether some pair of strips flies in opposite directions (within 30 deg).
pub fn has_opposite_strips(directions: &[Option<[f64; 2]>]) -> bool {
    let cos_limit = -(30f64.to_radians().cos());
    directions.iter().enumerate().any(|(i, a)| {
        directions[i + 1..].iter().any(|b| match (a, b) {
            (Some(a), Some(b)) => a[0] * b[0] + a[1] * b[1] < cos_limit,
            _ => false,
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::TrajectorySample;

    pub(crate) fn test_trajectory() -> Trajectory {
        let samples = (0..400)
            .map(|i| {
                let t = 1000.0 + i as f64 * 0.005;
                TrajectorySample {
                    time_s: t,
                    lat_rad: 0.53 + 1e-6 * i as f64,
                    lon_rad: 1.99 + 3e-7 * i as f64,
                    h_m: 3000.0 + 0.1 * i as f64,
                    roll_rad: 0.02 * (t * 0.7).sin(),
                    pitch_rad: 0.03 + 0.01 * (t * 0.5).cos(),
                    heading_rad: 0.4 + 0.02 * (t * 0.3).sin(),
                }
            })
            .collect();
        Trajectory::new(samples).unwrap_or_else(|e| panic!("{e}"))
    }

    const ALL: [Unknown; 10] = [
        Unknown::BoresightRoll,
        Unknown::BoresightPitch,
        Unknown::BoresightHeading,
        Unknown::LeverArmX,
        Unknown::LeverArmY,
        Unknown::LeverArmZ,
        Unknown::RangeOffset,
        Unknown::ScanAngleScale,
        Unknown::ScanAngleOffset,
        Unknown::TimeOffset,
    ];

    #[test]
    fn every_jacobian_entry_matches_central_finite_differences() {
        let traj = test_trajectory();
        let frame = CalibInput::frame_for(&traj);
        let poses = PoseSource::new(&traj, &frame);
        let cal = Calibration {
            boresight_roll_rad: -0.04,
            boresight_pitch_rad: 0.038,
            boresight_heading_rad: 0.056,
            lever_arm_body_m: Vector3::new(0.12, -0.35, 0.21),
            range_offset_m: 0.07,
            scan_angle_scale: 1.001,
            scan_angle_offset_rad: 0.0003,
            time_offset_s: 0.0012,
        };
        for (k, &(theta, psi, range_m)) in [(0.3f32, 0.0f32, 3400.0), (-0.5, 0.02, 3800.0)]
            .iter()
            .enumerate()
        {
            let m = Measurement {
                strip: 0,
                time_s: 1000.5 + 0.1 * k as f64,
                range_m,
                scan_angle_rad: theta,
                along_angle_rad: psi,
            };
            let model = Model::new(cal);
            let pose = poses
                .pose(m.time_s + cal.time_offset_s, true)
                .unwrap_or_else(|| panic!("pose"));
            let mut jac = vec![Vector3::zeros(); ALL.len()];
            let x0 = model.point_and_jacobian(&pose, &m, &ALL, &mut jac);
            assert!((x0 - model.point(&pose, &m)).norm() < 1e-9);
            for (j, u) in ALL.iter().enumerate() {
                let h = match u {
                    Unknown::TimeOffset => 1e-4,
                    Unknown::LeverArmX | Unknown::LeverArmY | Unknown::LeverArmZ => 1e-3,
                    Unknown::RangeOffset => 1e-3,
                    _ => 1e-6,
                };
                let eval = |delta: f64| {
                    let mut c = cal;
                    u.add(&mut c, delta);
                    let p = poses
                        .pose(m.time_s + c.time_offset_s, false)
                        .unwrap_or_else(|| panic!("pose"));
                    Model::new(c).point(&p, &m)
                };
                let fd = (eval(h) - eval(-h)) * (0.5 / h);
                let scale = jac[j].norm().max(1.0);
                assert!(
                    (fd - jac[j]).norm() < 1e-5 * scale,
                    "{u:?}: analytic {:?} finite difference {:?}",
                    jac[j],
                    fd
                );
            }
        }
    }

    #[test]
    fn the_estimate_list_parses_and_rejects_unknown_terms() {
        let u = Unknown::parse_list("boresight,lever_arm,range_offset").unwrap_or_default();
        assert_eq!(u.len(), 7);
        assert_eq!(u[0], Unknown::BoresightRoll);
        assert!(Unknown::parse_list("boresight,yaw").is_err());
    }
}
