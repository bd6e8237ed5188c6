//! Per-line trajectory corrections: the time functions a strip adjustment estimates for each
//! line, and the corrected trajectory they make.
//!
//! # What is corrected
//!
//! A line `s` (one strip) has the correction `c_s(t) = (dE, dN, dU, droll, dpitch, dheading)`,
//! added to the recorded trajectory within the line's span (its first to its last measurement,
//! [`SPAN_MARGIN_S`] either side):
//!
//! ```text
//! corrected position = recorded + R_e_l (dE, dN, dU)      (ENU axes of the working frame, m)
//! corrected roll     = roll + droll, pitch + dpitch, true heading + dheading     (rad)
//! ```
//!
//! with the Euler angles of FORMATS.md section 1 (`R_n_b = Rz(heading) Ry(pitch) Rx(roll)`).
//! Outside every line's span (turns) the trajectory is left as recorded. A simulated error
//! `e(t)` ([`crate::sim::drift`]) is undone by `c(t) = -e(t)`.
//!
//! # Models
//!
//! `c_s(t) = sum_k phi_k(t) x_{s,k}` with one six-vector `x_{s,k}` per basis function:
//!
//! | model | basis | unknowns per line |
//! |---|---|---|
//! | `none` | | 0 |
//! | `offset` | `1` | 6 |
//! | `linear` | `1`, `(t - t_ref) / 60 s` (the drift per minute; `t_ref` the span's middle) | 12 |
//! | `spline` | uniform cubic B-splines on nodes every `N` s (`spline:N`, default 10) over the span, `m + 3` for `m` intervals | `6 (m + 3)` |
//!
//! The spline's interval is the span divided into `m = ceil(span / N)` equal parts; outside the
//! span the correction is held at its end value. At most four basis functions are non-zero at
//! any time, which keeps the normal equations sparse within a line.
//!
//! # Jacobian
//!
//! For a point `X = P + R_l_b w` (`w = a_b + R_b_s u_s q`, body frame), the derivatives with
//! respect to the six components at time `t` are exact for the Euler angles:
//!
//! ```text
//! dX/d(dE, dN, dU) = e_E, e_N, e_U
//! dX/d droll       = (R_l_b e_x) x (R_l_b w)        rotation about the body's x axis
//! dX/d dpitch      = a_p x (R_l_b w),  a_p = d x (R_l_b e_x) / |d x (R_l_b e_x)|   (about the heading frame's y axis)
//! dX/d dheading    = d x (R_l_b w)                  rotation about the local down d
//! ```
//!
//! each times `phi_k(t)`.

use super::CalibError;
use crate::formats::sbet::SbetRecord;
use crate::geodesy::{Ecef, Geodetic, LocalEnu, WGS84};
use crate::trajectory::{Trajectory, TrajectoryError, TrajectorySample};
use nalgebra::Vector3;
use serde::Serialize;

/// Time each side of a line's measurements that its correction covers (s).
pub const SPAN_MARGIN_S: f64 = 1.0;

/// The six components' names, in the reported units (m and deg).
pub const COMPONENTS: [&str; 6] = [
    "de_m",
    "dn_m",
    "du_m",
    "droll_deg",
    "dpitch_deg",
    "dheading_deg",
];

/// A correction term (or value) is significant beyond this many of its sigmas.
pub const SIGNIFICANCE_SIGMAS: f64 = 3.0;

/// Whether `value` is significant against `sigma` (a missing or zero sigma never is).
pub fn is_significant(value: f64, sigma: Option<f64>) -> bool {
    sigma.is_some_and(|s| s.is_finite() && s > 0.0 && value.abs() > SIGNIFICANCE_SIGMAS * s)
}

/// Factor from the working unit (m, rad) to the reported unit (m, deg) of component `c`.
pub fn report_factor(c: usize) -> f64 {
    if c < 3 { 1.0 } else { 1f64.to_degrees() }
}

/// The time model of the corrections (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CorrectionModel {
    #[default]
    None,
    Offset,
    Linear,
    Spline {
        node_spacing_s: f64,
    },
}

impl CorrectionModel {
    /// `none`, `offset`, `linear`, `spline` or `spline:N` (nodes every `N` s, 1 to 600).
    pub fn parse(s: &str) -> Result<CorrectionModel, CalibError> {
        let bad = |message: String| CalibError::BadOption {
            option: "trajectory-model".into(),
            message,
        };
        match s.trim() {
            "none" => Ok(CorrectionModel::None),
            "offset" => Ok(CorrectionModel::Offset),
            "linear" => Ok(CorrectionModel::Linear),
            "spline" => Ok(CorrectionModel::Spline {
                node_spacing_s: 10.0,
            }),
            other => match other.strip_prefix("spline:") {
                Some(n) => match n.parse::<f64>() {
                    Ok(v) if (1.0..=600.0).contains(&v) => {
                        Ok(CorrectionModel::Spline { node_spacing_s: v })
                    }
                    _ => Err(bad(format!(
                        "{other:?}: the node spacing must be a number of seconds from 1 to 600"
                    ))),
                },
                None => Err(bad(format!(
                    "{other:?}: known models are none, offset, linear, spline, spline:N"
                ))),
            },
        }
    }

    /// The name as parsed (`spline:10`).
    pub fn label(&self) -> String {
        match self {
            CorrectionModel::None => "none".into(),
            CorrectionModel::Offset => "offset".into(),
            CorrectionModel::Linear => "linear".into(),
            CorrectionModel::Spline { node_spacing_s } => format!("spline:{node_spacing_s}"),
        }
    }
}

/// How the lines' corrections are estimated.
#[derive(Clone, Debug, PartialEq)]
pub struct CorrectionOptions {
    pub model: CorrectionModel,
    /// Lines (0-based strip indices) held as recorded: references of the block.
    pub fixed_strips: Vec<usize>,
    /// A-priori one-sigma of a line's position correction, E N U (m): the POS's accuracy.
    pub position_sigma_m: [f64; 3],
    /// A-priori one-sigma of a line's attitude correction, roll pitch heading (rad).
    pub attitude_sigma_rad: [f64; 3],
}

impl Default for CorrectionOptions {
    fn default() -> Self {
        CorrectionOptions {
            model: CorrectionModel::None,
            fixed_strips: Vec::new(),
            position_sigma_m: [0.05, 0.05, 0.05],
            attitude_sigma_rad: [0.01f64.to_radians(); 3],
        }
    }
}

impl CorrectionOptions {
    /// The a-priori sigmas of the six components (working units).
    pub fn sigmas(&self) -> [f64; 6] {
        let p = self.position_sigma_m;
        let a = self.attitude_sigma_rad;
        [p[0], p[1], p[2], a[0], a[1], a[2]]
    }
}

/// One line's correction function and its estimate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LineCorrection {
    /// 0-based strip index.
    pub strip: usize,
    /// The strip's name (its scan file's `strip`).
    pub name: String,
    /// First and last measurement of the line (trajectory time, s).
    pub t_start_s: f64,
    pub t_end_s: f64,
    /// The linear model's reference time: the span's middle (s).
    pub t_ref_s: f64,
    pub model: CorrectionModel,
    /// Spline intervals over the span (1 for the other models).
    pub intervals: usize,
    /// Held as recorded (a reference line).
    pub fixed: bool,
    /// One six-vector per basis function (m, rad; drifts per minute).
    pub coefficients: Vec<[f64; 6]>,
    /// Their one-sigma a-posteriori standard deviations (same units), when estimated: the
    /// roots of `covariance`'s diagonal.
    pub sigmas: Vec<[f64; 6]>,
    /// The a-posteriori covariance of the coefficients, `6 k + c` by `6 k + c` (row-major),
    /// when estimated.
    #[serde(skip)]
    pub covariance: Vec<f64>,
}

impl LineCorrection {
    pub fn new(strip: usize, t_start_s: f64, t_end_s: f64, model: CorrectionModel) -> Self {
        let intervals = match model {
            CorrectionModel::Spline { node_spacing_s } => {
                (((t_end_s - t_start_s) / node_spacing_s).ceil() as usize).max(1)
            }
            _ => 1,
        };
        let mut l = LineCorrection {
            strip,
            name: (strip + 1).to_string(),
            t_start_s,
            t_end_s,
            t_ref_s: 0.5 * (t_start_s + t_end_s),
            model,
            intervals,
            fixed: false,
            coefficients: Vec::new(),
            sigmas: Vec::new(),
            covariance: Vec::new(),
        };
        l.coefficients = vec![[0.0; 6]; l.basis_count()];
        l
    }

    /// Number of basis functions.
    pub fn basis_count(&self) -> usize {
        match self.model {
            CorrectionModel::None => 0,
            CorrectionModel::Offset => 1,
            CorrectionModel::Linear => 2,
            CorrectionModel::Spline { .. } => self.intervals + 3,
        }
    }

    /// Whether trajectory time `t_s` is within the line's span and margins.
    pub fn covers(&self, t_s: f64) -> bool {
        t_s >= self.t_start_s - SPAN_MARGIN_S && t_s <= self.t_end_s + SPAN_MARGIN_S
    }

    /// The basis functions non-zero at `t_s`: `(index, value)`, `n` of them.
    pub fn basis(&self, t_s: f64) -> ([(usize, f64); 4], usize) {
        let mut out = [(0usize, 0.0f64); 4];
        match self.model {
            CorrectionModel::None => (out, 0),
            CorrectionModel::Offset => {
                out[0] = (0, 1.0);
                (out, 1)
            }
            CorrectionModel::Linear => {
                out[0] = (0, 1.0);
                out[1] = (1, (t_s - self.t_ref_s) / 60.0);
                (out, 2)
            }
            CorrectionModel::Spline { .. } => {
                let span = (self.t_end_s - self.t_start_s).max(1e-9);
                let x = ((t_s - self.t_start_s) / span).clamp(0.0, 1.0) * self.intervals as f64;
                let j = (x.floor() as usize).min(self.intervals - 1);
                let u = x - j as f64;
                let (u2, u3) = (u * u, u * u * u);
                let w = [
                    (1.0 - u).powi(3) / 6.0,
                    (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0,
                    (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0,
                    u3 / 6.0,
                ];
                for (k, wk) in w.iter().enumerate() {
                    out[k] = (j + k, *wk);
                }
                (out, 4)
            }
        }
    }

    /// The correction at `t_s` (m, rad).
    pub fn value(&self, t_s: f64) -> [f64; 6] {
        let (b, n) = self.basis(t_s);
        let mut c = [0.0; 6];
        for &(k, phi) in &b[..n] {
            for (ci, x) in c.iter_mut().zip(&self.coefficients[k]) {
                *ci += phi * x;
            }
        }
        c
    }

    /// Sets the coefficients' covariance (`6 k + c` by `6 k + c`, row-major) and their sigmas.
    pub fn set_covariance(&mut self, covariance: Vec<f64>) {
        let dim = 6 * self.coefficients.len();
        self.sigmas = (0..self.coefficients.len())
            .map(|k| std::array::from_fn(|c| covariance[(6 * k + c) * (dim + 1)].max(0.0).sqrt()))
            .collect();
        self.covariance = covariance;
    }

    /// One-sigma of the correction at `t_s` from the coefficients' covariance, when estimated.
    pub fn value_sigma(&self, t_s: f64) -> Option<[f64; 6]> {
        let dim = 6 * self.coefficients.len();
        if dim == 0 || self.covariance.len() != dim * dim {
            return None;
        }
        let (b, n) = self.basis(t_s);
        let mut v = [0.0; 6];
        for (c, vc) in v.iter_mut().enumerate() {
            for &(k, pk) in &b[..n] {
                for &(l, pl) in &b[..n] {
                    *vc += pk * pl * self.covariance[(6 * k + c) * dim + 6 * l + c];
                }
            }
        }
        Some(v.map(|x| x.max(0.0).sqrt()))
    }
}

/// `dX/d(dE, dN, dU, droll, dpitch, dheading)` of the point `x` seen from `pose` (module docs),
/// with `turn` the local level frame's turn per metre moved (the attitude refers to it).
#[inline]
pub fn correction_jacobian(
    pose: &super::LocalPose,
    x: &Vector3<f64>,
    turn: &super::LevelTurn,
) -> [Vector3<f64>; 6] {
    let rw = x - pose.position_m;
    let x_axis = pose.body_to_local.matrix().column(0).into_owned();
    let down = pose.down_local;
    let pitch_axis = down.cross(&x_axis).normalize();
    // a metre east turns the level frame about north by 1/N and about up by tan(lat)/N (the
    // meridians converge); a metre north turns it about west by 1/M: rotation vectors per
    // metre on the working frame's E, N, U axes
    let east_turn = Vector3::new(0.0, turn.rad_per_m_east, turn.rad_per_m_east * turn.tan_lat);
    let north_turn = Vector3::new(-turn.rad_per_m_north, 0.0, 0.0);
    [
        Vector3::new(1.0, 0.0, 0.0) + east_turn.cross(&rw),
        Vector3::new(0.0, 1.0, 0.0) + north_turn.cross(&rw),
        Vector3::new(0.0, 0.0, 1.0),
        x_axis.cross(&rw),
        pitch_axis.cross(&rw),
        down.cross(&rw),
    ]
}

/// The correction at trajectory time `t_s`: that of the line covering it, if any.
pub fn correction_at(lines: &[LineCorrection], t_s: f64) -> Option<[f64; 6]> {
    lines.iter().find(|l| l.covers(t_s)).map(|l| l.value(t_s))
}

/// Moves a geodetic position by `d` (E, N, U of the working frame, m).
fn moved(frame: &LocalEnu, lat_rad: f64, lon_rad: f64, h_m: f64, d: &[f64; 6]) -> Geodetic {
    let p = WGS84.to_ecef(Geodetic {
        lat_rad,
        lon_rad,
        h_m,
    });
    WGS84.to_geodetic(Ecef(
        p.0 + frame.enu_to_ecef * Vector3::new(d[0], d[1], d[2]),
    ))
}

/// A trajectory sample with correction `c` (module docs).
pub fn correct_sample(s: &TrajectorySample, frame: &LocalEnu, c: &[f64; 6]) -> TrajectorySample {
    let g = moved(frame, s.lat_rad, s.lon_rad, s.h_m, c);
    TrajectorySample {
        time_s: s.time_s,
        lat_rad: g.lat_rad,
        lon_rad: g.lon_rad,
        h_m: g.h_m,
        roll_rad: s.roll_rad + c[3],
        pitch_rad: s.pitch_rad + c[4],
        heading_rad: s.heading_rad + c[5],
    }
}

/// An SBET record with correction `c`: position and attitude; velocities, accelerations and
/// rates as recorded.
pub fn correct_sbet_record(r: &SbetRecord, frame: &LocalEnu, c: &[f64; 6]) -> SbetRecord {
    let g = moved(frame, r.lat_rad, r.lon_rad, r.alt_m, c);
    SbetRecord {
        lat_rad: g.lat_rad,
        lon_rad: g.lon_rad,
        alt_m: g.h_m,
        roll_rad: r.roll_rad + c[3],
        pitch_rad: r.pitch_rad + c[4],
        platform_heading_rad: r.platform_heading_rad + c[5],
        ..*r
    }
}

/// The trajectory with every line's correction applied (unchanged outside the spans, which
/// must not overlap).
pub fn corrected_trajectory(
    base: &Trajectory,
    frame: &LocalEnu,
    lines: &[LineCorrection],
) -> Result<Trajectory, TrajectoryError> {
    use rayon::prelude::*;
    let mut samples = base.samples().to_vec();
    for l in lines {
        if l.coefficients.iter().all(|c| *c == [0.0; 6]) {
            continue;
        }
        let first = samples.partition_point(|s| s.time_s < l.t_start_s - SPAN_MARGIN_S);
        let end = samples.partition_point(|s| s.time_s <= l.t_end_s + SPAN_MARGIN_S);
        samples[first..end]
            .par_iter_mut()
            .for_each(|s| *s = correct_sample(s, frame, &l.value(s.time_s)));
    }
    Trajectory::new(samples)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::{CalibInput, Measurement, Model, PoseSource};
    use crate::georef::Calibration;

    #[test]
    fn the_correction_jacobian_matches_central_finite_differences_of_the_corrected_trajectory() {
        let traj = super::super::tests::test_trajectory();
        let frame = CalibInput::frame_for(&traj);
        let cal = Calibration {
            boresight_roll_rad: -0.04,
            boresight_pitch_rad: 0.038,
            boresight_heading_rad: 0.056,
            lever_arm_body_m: Vector3::new(0.12, -0.35, 0.21),
            ..Calibration::default()
        };
        let model = Model::new(cal);
        for kind in [
            CorrectionModel::Linear,
            CorrectionModel::Spline {
                node_spacing_s: 0.5,
            },
        ] {
            let mut line = LineCorrection::new(0, 1000.2, 1001.8, kind);
            for (k, c) in line.coefficients.iter_mut().enumerate() {
                *c = [0.03, -0.02, 0.05, 2e-4, -3e-4, 4e-4].map(|v| v * (1.0 + 0.3 * k as f64));
            }
            let m = Measurement {
                strip: 0,
                time_s: 1001.3137,
                range_m: 3400.0,
                scan_angle_rad: 0.4,
                along_angle_rad: 0.01,
            };
            let point = |l: &LineCorrection| {
                let t = corrected_trajectory(&traj, &frame, std::slice::from_ref(l))
                    .unwrap_or_else(|e| panic!("{e}"));
                let poses = PoseSource::new(&t, &frame);
                let pose = poses
                    .pose(m.time_s, false)
                    .unwrap_or_else(|| panic!("pose"));
                (model.point(&pose, &m), pose)
            };
            let (x, pose) = point(&line);
            let turn = PoseSource::new(&traj, &frame).level_turn();
            let jac = correction_jacobian(&pose, &x, &turn);
            let (basis, n) = line.basis(m.time_s);
            for &(k, phi) in &basis[..n] {
                for c in 0..6 {
                    let h = if c < 3 { 1e-3 } else { 1e-6 };
                    let mut plus = line.clone();
                    plus.coefficients[k][c] += h;
                    let mut minus = line.clone();
                    minus.coefficients[k][c] -= h;
                    let fd = (point(&plus).0 - point(&minus).0) / (2.0 * h);
                    let analytic = jac[c] * phi;
                    // the pose interpolates the corrections linearly between records 5 ms
                    // apart, while the basis is taken at the pulse's time: for a cubic on
                    // nodes 0.4 s apart that is up to phi'' dt^2 / 8 = 2e-5 of the component's
                    // whole sensitivity (the linear model is exact)
                    let allowed = match kind {
                        CorrectionModel::Spline { .. } => 5e-5,
                        _ => 1e-5,
                    };
                    assert!(
                        (fd - analytic).norm() < allowed * jac[c].norm().max(1.0),
                        "{kind:?} basis {k} {}: analytic {analytic:?} finite difference {fd:?}",
                        COMPONENTS[c]
                    );
                }
            }
        }
    }

    #[test]
    fn the_spline_basis_sums_to_one_and_reproduces_a_straight_line() {
        let mut l = LineCorrection::new(
            0,
            100.0,
            135.0,
            CorrectionModel::parse("spline:10").unwrap_or_default(),
        );
        assert_eq!((l.intervals, l.basis_count()), (4, 7));
        for i in 0..=70 {
            let t = 100.0 + 0.5 * i as f64;
            let (b, n) = l.basis(t);
            let s: f64 = b[..n].iter().map(|x| x.1).sum();
            assert!((s - 1.0).abs() < 1e-12, "{t}: {s}");
        }
        // control points on a line give that line (B-splines reproduce degree 1)
        let h = 35.0 / 4.0;
        for k in 0..l.basis_count() {
            let node_t = 100.0 + (k as f64 - 1.0) * h;
            l.coefficients[k] = [0.0, 0.0, 0.01 * (node_t - 100.0), 0.0, 0.0, 0.0];
        }
        for t in [100.0, 107.3, 120.0, 135.0] {
            assert!((l.value(t)[2] - 0.01 * (t - 100.0)).abs() < 1e-12, "{t}");
        }
    }

    #[test]
    fn models_parse_and_unknown_ones_are_refused() {
        assert_eq!(
            CorrectionModel::parse("linear").ok(),
            Some(CorrectionModel::Linear)
        );
        assert_eq!(
            CorrectionModel::parse("spline:20").ok(),
            Some(CorrectionModel::Spline {
                node_spacing_s: 20.0
            })
        );
        assert!(CorrectionModel::parse("spline:0").is_err());
        assert!(CorrectionModel::parse("quadratic").is_err());
        let l = LineCorrection::new(1, 0.0, 60.0, CorrectionModel::Linear);
        assert_eq!(l.basis(30.0).0[1].1, 0.0);
        assert_eq!(l.basis(90.0).0[1].1, 1.0);
        assert!(l.covers(60.5) && !l.covers(61.5));
    }
}
