//! The flight plan and the analytic trajectory.
//!
//! # Path
//!
//! The aircraft flies in the scene's local ENU frame (`x` east, `y` north, `z` up, metres; see
//! [`super::scene`]). A flight is a sequence of *legs*: for each strip a straight, level *line*
//! from `line_extension_m` before the strip's start to as far beyond its end (the scanner
//! records only on the strip proper), and between consecutive lines a *turn*. A turn is a
//! curvature-continuous Dubins-like path `[straight e] arc(d1) straight(l) arc(d2)`: each arc
//! turns the course `chi` (clockwise from north) by `d` along a length `L = 2|d| / k_max` with
//! the curvature profile
//!
//! ```text
//! chi(u) = chi_in + d * (u - sin(2 pi u) / (2 pi)),   k(u) = (d / L) * (1 - cos(2 pi u)),   u = s / L in [0, 1]
//! ```
//!
//! so the curvature, and with it the bank angle, rises smoothly from zero to its peak `k_max =
//! g tan(max_bank) / v^2` and back: no step in roll anywhere. The position along an arc is
//! `p(s) = p_in + L * integral_0^u (sin chi(u'), cos chi(u')) du'`, evaluated by 20-point
//! Gauss-Legendre quadrature (exact to rounding for arcs up to 1.8 pi). The turn's `d1` and `l`
//! are solved so that it ends exactly at the next line's start with its course (a 1-D root
//! search over `d1`, the straight's length `l >= 0` following linearly); the optional run-out `e`
//! along the old course grows until a solution exists and the turn is long enough for the
//! altitude change. The height follows `z = z1 + (z2 - z1) * h5(s / S)` over the turn's length
//! `S`, `h5(u) = 10u^3 - 15u^4 + 6u^5` (zero slope and curvature at both ends), with the flight
//! path angle at most `max_climb_angle_deg` (peak slope `1.875 (z2 - z1) / S`). Along a turn the
//! ground speed blends from the old strip's speed `v1` to the new one's `v2` as
//! `v(tau) = v1 + (v2 - v1) h5(tau)`, `tau = (t - t_turn) / T`, `T = 2 S / (v1 + v2)`.
//!
//! Position, velocity and acceleration are analytic (`v = s' * (sin chi, cos chi, dz/ds)`,
//! horizontal acceleration `s'' * tangent + s'^2 k * right`, vertical `s'' dz/ds + s'^2 d2z/ds2`).
//!
//! # Attitude
//!
//! The body's orientation is first built against the NED axes at the scene origin
//! (`R_ned0_b = Rz(heading0) Ry(pitch0) Rx(roll0)`):
//!
//! - `heading0` = the course of the air-relative velocity `v_ground - v_wind` (so the crab angle
//!   follows from the wind, a few degrees per strip) plus a yaw oscillation;
//! - `roll0` = the coordinated-turn bank `atan(v^2 k / g)` plus a roll oscillation
//!   `A_r (0.8 sin(2 pi t / P_r + 0.3) + 0.2 sin(2 pi 1.7 t / P_r + 1.1))`;
//! - `pitch0` = trim + flight path angle `atan(dz/ds)` plus `A_p sin(2 pi t / P_p + 0.7)`.
//!
//! The body-to-ECEF rotation is `R_e_b = R_e_enu0 * NED_TO_ENU * R_ned0_b`, and the SBET
//! angles are those of `R_n_b = R_e_n(lat, lon)^T R_e_b` against the local NED frame at the
//! aircraft's own position, so they carry the meridian convergence of the position, as a real
//! INS does (`R_e_n R_n_b` is the same rotation `R_e_b` to rounding, which a test checks).
//!
//! # SBET fields
//!
//! Position: WGS84 geodetic of the IMU centre. Angles wrapped to `(-pi, pi]`; platform heading
//! = true heading + wander, the wander angle `alpha = alpha0 - (lon - lon0) sin(lat0)` (a
//! wander-azimuth mechanization's slow drift). Velocities are the earth-relative velocity in the
//! wander frame (`x` at azimuth `-alpha`, `y` 90 degrees clockwise of it, `z` down):
//! `vx = vN cos alpha - vE sin alpha`, `vy = vN sin alpha + vE cos alpha`, `vz = vD`.
//! Accelerations are the earth-relative kinematic acceleration in body axes (gravity not
//! included); angular rates are the body's rate against the local level frame in body axes, by
//! central differences over 1 ms of `R_n_b`. None of these three enters the georeferencing.
//!
//! Interpolating the 200 Hz records linearly (as FORMATS.md section 1 prescribes) deviates from
//! this analytic motion by at most `|angle''| dt^2 / 8`: with `mars-3000`'s roll (1.5 deg, 10 s
//! period, plus a 0.2 share at 1.7 times the frequency) that is 4.5e-8 rad, 0.2 mm at the
//! 4.6 km slant range of the swath edge; see the tests of [`super::scanner`].

use crate::formats::sbet::SbetRecord;
use crate::formats::smrmsg::SmrmsgRecord;
use crate::geodesy::{Ecef, Geodetic, LocalEnu, NED_TO_ENU, WGS84, ned_to_ecef};
use crate::linalg::log_rotation;
use nalgebra::{Rotation3, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};
use std::sync::OnceLock;

/// Standard gravity (m/s^2), for the bank angle of a coordinated turn.
pub const STANDARD_GRAVITY_MPS2: f64 = 9.806_65;

/// One flight line as planned: horizontal start in scene ENU metres, course (clockwise from
/// north, degrees), length (m), altitude (ENU z above the scene origin's ellipsoid tangent
/// plane, m), and optionally its own ground speed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StripSpec {
    pub start_enu_m: [f64; 2],
    pub azimuth_deg: f64,
    pub length_m: f64,
    pub altitude_m: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_mps: Option<f64>,
}

/// The wind: speed (m/s) and the direction it blows from (degrees clockwise from north).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindSpec {
    pub speed_mps: f64,
    pub from_deg: f64,
}

/// How the aircraft flies between and along its lines.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightSpec {
    /// Ground speed of strips without their own (m/s).
    pub speed_mps: f64,
    pub strips: Vec<StripSpec>,
    /// Straight flight before each strip's start and after its end (m).
    pub line_extension_m: f64,
    /// Peak bank in turns (degrees).
    pub max_bank_deg: f64,
    /// Steepest flight path angle when changing altitude in a turn (degrees).
    pub max_climb_angle_deg: f64,
    pub wind: WindSpec,
}

/// Attitude oscillations (amplitudes in degrees, periods in seconds) and the pitch trim.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionSpec {
    pub roll_amplitude_deg: f64,
    pub roll_period_s: f64,
    pub pitch_amplitude_deg: f64,
    pub pitch_period_s: f64,
    pub heading_amplitude_deg: f64,
    pub heading_period_s: f64,
    /// Nose-up attitude in level flight (degrees).
    pub pitch_trim_deg: f64,
}

/// The trajectory's accuracy as the SMRMSG companion reports it (1 sigma).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccuracySpec {
    pub horizontal_sigma_m: f64,
    pub vertical_sigma_m: f64,
    pub velocity_sigma_mps: f64,
    pub roll_pitch_sigma_deg: f64,
    pub heading_sigma_deg: f64,
}

impl Default for AccuracySpec {
    fn default() -> Self {
        AccuracySpec {
            horizontal_sigma_m: 0.03,
            vertical_sigma_m: 0.05,
            velocity_sigma_mps: 0.005,
            roll_pitch_sigma_deg: 0.005,
            heading_sigma_deg: 0.008,
        }
    }
}

/// Why a flight plan cannot be flown.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum FlightError {
    #[error("{field} = {value}: {message}")]
    Invalid {
        field: String,
        value: f64,
        message: &'static str,
    },
    #[error(
        "no turn from strip {from} to strip {to} within {max_bank_deg} deg of bank and \
         {max_climb_angle_deg} deg of climb: move the strips apart or lengthen line_extension_m"
    )]
    NoTurn {
        from: usize,
        to: usize,
        max_bank_deg: f64,
        max_climb_angle_deg: f64,
    },
}

/// `a` wrapped into `(-pi, pi]`.
pub fn wrap_pi(a: f64) -> f64 {
    let w = a - TAU * (a / TAU).round();
    if w <= -PI {
        w + TAU
    } else if w > PI {
        w - TAU
    } else {
        w
    }
}

/// `h5(u) = 10u^3 - 15u^4 + 6u^5` with its first two derivatives.
fn smoothstep5(u: f64) -> (f64, f64, f64) {
    let u2 = u * u;
    let u3 = u2 * u;
    (
        u3 * (10.0 - 15.0 * u + 6.0 * u2),
        30.0 * u2 * (1.0 - u) * (1.0 - u),
        60.0 * u * (1.0 - u) * (1.0 - 2.0 * u),
    )
}

/// `integral_0^u h5 = 2.5u^4 - 3u^5 + u^6`.
fn smoothstep5_integral(u: f64) -> f64 {
    let u4 = u * u * u * u;
    u4 * (2.5 - 3.0 * u + u * u)
}

fn heading_dir(chi_rad: f64) -> [f64; 2] {
    let (s, c) = chi_rad.sin_cos();
    [s, c]
}

fn cross2(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Nodes and weights of 20-point Gauss-Legendre quadrature on `[-1, 1]`.
fn gauss_legendre() -> &'static [(f64, f64); 20] {
    static TABLE: OnceLock<[(f64, f64); 20]> = OnceLock::new();
    TABLE.get_or_init(|| {
        let n = 20usize;
        let mut out = [(0.0, 0.0); 20];
        for (i, slot) in out.iter_mut().enumerate() {
            let mut x = (PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
            let mut dp = 1.0;
            for _ in 0..100 {
                // Legendre recurrence: p_k = ((2k-1) x p_{k-1} - (k-1) p_{k-2}) / k
                let (mut p0, mut p1) = (1.0, x);
                for k in 2..=n {
                    let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                    p0 = p1;
                    p1 = p2;
                }
                dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
                let dx = p1 / dp;
                x -= dx;
                if dx.abs() < 1e-16 {
                    break;
                }
            }
            *slot = (x, 2.0 / ((1.0 - x * x) * dp * dp));
        }
        out
    })
}

/// A horizontal piece of a leg.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Piece {
    Straight {
        start: [f64; 2],
        chi_rad: f64,
        length_m: f64,
    },
    /// Course change `delta_rad` over `length_m` with the smooth curvature profile.
    Arc {
        start: [f64; 2],
        chi_in_rad: f64,
        delta_rad: f64,
        length_m: f64,
    },
}

/// Where a piece puts the aircraft: horizontal position, course, curvature (1/m, positive
/// turning right).
#[derive(Clone, Copy, Debug)]
struct HorizontalState {
    xy: [f64; 2],
    chi_rad: f64,
    curvature_per_m: f64,
}

/// Course along an arc at fraction `u`.
fn arc_course(chi_in_rad: f64, delta_rad: f64, u: f64) -> f64 {
    chi_in_rad + delta_rad * (u - (TAU * u).sin() / TAU)
}

/// `L * integral_0^u (sin chi, cos chi) du'` by Gauss-Legendre.
fn arc_offset(chi_in_rad: f64, delta_rad: f64, length_m: f64, u: f64) -> [f64; 2] {
    let half = 0.5 * u;
    let mut acc = [0.0, 0.0];
    for &(x, w) in gauss_legendre() {
        let d = heading_dir(arc_course(chi_in_rad, delta_rad, half * (x + 1.0)));
        acc[0] += w * d[0];
        acc[1] += w * d[1];
    }
    [acc[0] * half * length_m, acc[1] * half * length_m]
}

impl Piece {
    fn length_m(&self) -> f64 {
        match self {
            Piece::Straight { length_m, .. } | Piece::Arc { length_m, .. } => *length_m,
        }
    }
    fn at(&self, s_m: f64) -> HorizontalState {
        match *self {
            Piece::Straight { start, chi_rad, .. } => {
                let d = heading_dir(chi_rad);
                HorizontalState {
                    xy: [start[0] + s_m * d[0], start[1] + s_m * d[1]],
                    chi_rad,
                    curvature_per_m: 0.0,
                }
            }
            Piece::Arc {
                start,
                chi_in_rad,
                delta_rad,
                length_m,
            } => {
                let u = (s_m / length_m).clamp(0.0, 1.0);
                let off = arc_offset(chi_in_rad, delta_rad, length_m, u);
                HorizontalState {
                    xy: [start[0] + off[0], start[1] + off[1]],
                    chi_rad: arc_course(chi_in_rad, delta_rad, u),
                    curvature_per_m: delta_rad / length_m * (1.0 - (TAU * u).cos()),
                }
            }
        }
    }
    fn end(&self) -> ([f64; 2], f64) {
        let st = self.at(self.length_m());
        (st.xy, st.chi_rad)
    }
}

/// A leg: horizontal pieces, a height profile, and how speed runs along it.
#[derive(Clone, Debug, PartialEq)]
struct Leg {
    pieces: Vec<Piece>,
    length_m: f64,
    z_start_m: f64,
    z_end_m: f64,
    speed_start_mps: f64,
    speed_end_mps: f64,
    /// Seconds after the trajectory's first record.
    t_start_rel_s: f64,
    duration_s: f64,
}

impl Leg {
    fn new(pieces: Vec<Piece>, z: (f64, f64), speed: (f64, f64)) -> Leg {
        let length_m = pieces.iter().map(Piece::length_m).sum();
        let duration_s = 2.0 * length_m / (speed.0 + speed.1);
        Leg {
            pieces,
            length_m,
            z_start_m: z.0,
            z_end_m: z.1,
            speed_start_mps: speed.0,
            speed_end_mps: speed.1,
            t_start_rel_s: 0.0,
            duration_s,
        }
    }

    /// Arc length (m), speed (m/s) and along-path acceleration (m/s^2) at leg time `dt_s`
    /// (may lie outside the leg for the first and last line, which extrapolate straight).
    fn progress(&self, dt_s: f64) -> (f64, f64, f64) {
        let (v1, v2) = (self.speed_start_mps, self.speed_end_mps);
        if v1 == v2 || self.duration_s <= 0.0 {
            return (v1 * dt_s, v1, 0.0);
        }
        let t = self.duration_s;
        let tau = (dt_s / t).clamp(0.0, 1.0);
        let (h, dh, _) = smoothstep5(tau);
        let extra_s = dt_s - tau * t; // beyond the ends: constant speed
        let v = v1 + (v2 - v1) * h;
        let s = t * (v1 * tau + (v2 - v1) * smoothstep5_integral(tau)) + v * extra_s;
        let a = if extra_s == 0.0 {
            (v2 - v1) * dh / t
        } else {
            0.0
        };
        (s, v, a)
    }

    /// Horizontal state at arc length `s_m` (straight extrapolation before and after).
    fn horizontal(&self, s_m: f64) -> HorizontalState {
        let mut rest = s_m;
        for (i, p) in self.pieces.iter().enumerate() {
            let last = i + 1 == self.pieces.len();
            if rest <= p.length_m() || last {
                if rest < 0.0 || rest > p.length_m() {
                    // extrapolate along the tangent at the nearer end
                    let at_end = rest > 0.0;
                    let base = p.at(if at_end { p.length_m() } else { 0.0 });
                    let ds = if at_end { rest - p.length_m() } else { rest };
                    let d = heading_dir(base.chi_rad);
                    return HorizontalState {
                        xy: [base.xy[0] + ds * d[0], base.xy[1] + ds * d[1]],
                        chi_rad: base.chi_rad,
                        curvature_per_m: 0.0,
                    };
                }
                return p.at(rest);
            }
            rest -= p.length_m();
        }
        HorizontalState {
            xy: [0.0, 0.0],
            chi_rad: 0.0,
            curvature_per_m: 0.0,
        }
    }

    /// Height (m), dz/ds and d2z/ds2 at arc length `s_m`.
    fn vertical(&self, s_m: f64) -> (f64, f64, f64) {
        let dz = self.z_end_m - self.z_start_m;
        if dz == 0.0 || self.length_m <= 0.0 {
            return (self.z_start_m, 0.0, 0.0);
        }
        let u = (s_m / self.length_m).clamp(0.0, 1.0);
        let (h, dh, ddh) = smoothstep5(u);
        (
            self.z_start_m + dz * h,
            dz * dh / self.length_m,
            dz * ddh / (self.length_m * self.length_m),
        )
    }
}

/// The kinematic state at one instant, in scene ENU.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KinematicState {
    pub position_enu_m: Vector3<f64>,
    pub velocity_enu_mps: Vector3<f64>,
    pub acceleration_enu_mps2: Vector3<f64>,
    /// Course over ground (clockwise from north at the scene origin, rad).
    pub course_rad: f64,
    /// Horizontal path curvature (1/m, positive turning right).
    pub curvature_per_m: f64,
}

/// The IMU's pose at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub position_ecef: Ecef,
    /// Body (x forward, y right, z down) to ECEF: `R_e_n(lat, lon) * R_n_b`.
    pub body_to_ecef: Rotation3<f64>,
}

/// A strip's scanned time window (true time, GPS seconds of week) and geometry.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StripWindow {
    pub t_start_s: f64,
    pub t_end_s: f64,
    pub azimuth_deg: f64,
    pub altitude_m: f64,
    pub speed_mps: f64,
}

/// The whole flight as an analytic function of time.
#[derive(Clone, Debug)]
pub struct Trajectory {
    frame: LocalEnu,
    legs: Vec<Leg>,
    /// Index into `legs` of each strip's line.
    strip_legs: Vec<usize>,
    strips: Vec<StripWindow>,
    t0_s: f64,
    duration_s: f64,
    wind_enu_mps: Vector3<f64>,
    motion: MotionSpec,
    wander0_rad: f64,
}

fn invalid(field: String, value: f64, message: &'static str) -> FlightError {
    FlightError::Invalid {
        field,
        value,
        message,
    }
}

fn check(field: &str, value: f64, ok: bool, message: &'static str) -> Result<(), FlightError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(invalid(field.to_string(), value, message))
    }
}

/// Displacement of a whole arc (`u = 1`) of course change `delta` with peak curvature `k_max`.
fn arc_length_m(delta_rad: f64, k_max_per_m: f64) -> f64 {
    2.0 * delta_rad.abs() / k_max_per_m
}

/// The shortest `arc(d1) straight(l) arc(d2)` from `(q1, chi1)` to `(p2, chi2)`, as
/// `(d1, l, d2, total length)`.
fn solve_csc(
    q1: [f64; 2],
    chi1: f64,
    p2: [f64; 2],
    chi2: f64,
    k_max: f64,
) -> Option<(f64, f64, f64, f64)> {
    let delta0 = wrap_pi(chi2 - chi1);
    let limit = 1.8 * PI;
    let target = [p2[0] - q1[0], p2[1] - q1[1]];
    // residual across the straight's direction, and the straight's length, for a given d1
    let eval = |total: f64, d1: f64| -> Option<(f64, f64)> {
        let d2 = total - d1;
        if d2.abs() > limit {
            return None;
        }
        let l1 = arc_length_m(d1, k_max);
        let l2 = arc_length_m(d2, k_max);
        let a1 = if l1 > 0.0 {
            arc_offset(chi1, d1, l1, 1.0)
        } else {
            [0.0, 0.0]
        };
        let chi_mid = chi1 + d1;
        let a2 = if l2 > 0.0 {
            arc_offset(chi_mid, d2, l2, 1.0)
        } else {
            [0.0, 0.0]
        };
        let r = [target[0] - a1[0] - a2[0], target[1] - a1[1] - a2[1]];
        let w = heading_dir(chi_mid);
        Some((cross2(w, r), w[0] * r[0] + w[1] * r[1]))
    };
    let mut best: Option<(f64, f64, f64, f64)> = None;
    let steps = 1440;
    for total in [delta0, delta0 - TAU, delta0 + TAU] {
        if total.abs() > 2.0 * limit {
            continue;
        }
        let grid = |i: usize| -limit + 2.0 * limit * i as f64 / steps as f64;
        let mut prev: Option<(f64, f64)> = None;
        for i in 0..=steps {
            let d1 = grid(i);
            let cur = eval(total, d1).map(|(g, _)| (d1, g));
            if let (Some((da, ga)), Some((db, gb))) = (prev, cur)
                && ga * gb <= 0.0
            {
                // bisection on the sign change
                let (mut lo, mut hi, mut glo) = (da, db, ga);
                for _ in 0..80 {
                    let mid = 0.5 * (lo + hi);
                    let Some((gm, _)) = eval(total, mid) else {
                        break;
                    };
                    if (gm <= 0.0) == (glo <= 0.0) {
                        lo = mid;
                        glo = gm;
                    } else {
                        hi = mid;
                    }
                }
                let d1 = 0.5 * (lo + hi);
                if let Some((g, l)) = eval(total, d1)
                    && l >= 0.0
                    && g.abs() < 1e-6
                {
                    let d2 = total - d1;
                    let len = arc_length_m(d1, k_max) + l + arc_length_m(d2, k_max);
                    if best.is_none_or(|b| len < b.3) {
                        best = Some((d1, l, d2, len));
                    }
                }
            }
            prev = cur;
        }
    }
    best
}

/// A turn from the end of one line to the start of the next: pieces and total length.
fn plan_turn(
    from: ([f64; 2], f64),
    to: ([f64; 2], f64),
    k_max: f64,
    min_length_m: f64,
    step_m: f64,
) -> Option<Vec<Piece>> {
    let (p1, chi1) = from;
    let (p2, chi2) = to;
    let mut run_out_m: f64 = 0.0;
    for _ in 0..200 {
        let d = heading_dir(chi1);
        let q1 = [p1[0] + run_out_m * d[0], p1[1] + run_out_m * d[1]];
        match solve_csc(q1, chi1, p2, chi2, k_max) {
            None => run_out_m += step_m,
            Some((d1, l, d2, len)) => {
                let total = run_out_m + len;
                if total + 1e-9 < min_length_m {
                    run_out_m += (0.5 * (min_length_m - total)).max(0.05 * step_m);
                    continue;
                }
                let mut pieces = Vec::new();
                if run_out_m > 0.0 {
                    pieces.push(Piece::Straight {
                        start: p1,
                        chi_rad: chi1,
                        length_m: run_out_m,
                    });
                }
                let mut at = (q1, chi1);
                for (delta, straight) in [(d1, None), (0.0, Some(l)), (d2, None)] {
                    let piece = match straight {
                        Some(length_m) => Piece::Straight {
                            start: at.0,
                            chi_rad: at.1,
                            length_m,
                        },
                        None => Piece::Arc {
                            start: at.0,
                            chi_in_rad: at.1,
                            delta_rad: delta,
                            length_m: arc_length_m(delta, k_max),
                        },
                    };
                    if piece.length_m() > 0.0 {
                        at = piece.end();
                        pieces.push(piece);
                    }
                }
                if pieces.is_empty() {
                    // the next line starts where this one ends: a turn of no length
                    pieces.push(Piece::Straight {
                        start: p1,
                        chi_rad: chi1,
                        length_m: 0.0,
                    });
                }
                return Some(pieces);
            }
        }
    }
    None
}

impl Trajectory {
    /// Plans the flight: lines for the strips in order, joined by turns; the first record is at
    /// `t0_s` (GPS seconds of week) at the start of the first line's extension.
    pub fn new(
        frame: LocalEnu,
        flight: &FlightSpec,
        motion: &MotionSpec,
        wander0_rad: f64,
        t0_s: f64,
    ) -> Result<Trajectory, FlightError> {
        check(
            "flight.speed_mps",
            flight.speed_mps,
            flight.speed_mps > 0.0 && flight.speed_mps < 400.0,
            "must be in (0, 400) m/s",
        )?;
        check(
            "flight.line_extension_m",
            flight.line_extension_m,
            flight.line_extension_m >= 0.0 && flight.line_extension_m < 1e5,
            "must be in [0, 100 km)",
        )?;
        check(
            "flight.max_bank_deg",
            flight.max_bank_deg,
            flight.max_bank_deg > 1.0 && flight.max_bank_deg <= 60.0,
            "must be in (1, 60] degrees",
        )?;
        check(
            "flight.max_climb_angle_deg",
            flight.max_climb_angle_deg,
            flight.max_climb_angle_deg > 0.1 && flight.max_climb_angle_deg <= 30.0,
            "must be in (0.1, 30] degrees",
        )?;
        check(
            "flight.wind.speed_mps",
            flight.wind.speed_mps,
            flight.wind.speed_mps >= 0.0,
            "must be >= 0",
        )?;
        check(
            "flight.wind.from_deg",
            flight.wind.from_deg,
            flight.wind.from_deg.abs() <= 720.0,
            "must be finite",
        )?;
        check(
            "wander_rad",
            wander0_rad,
            wander0_rad.abs() <= TAU,
            "must be within +-2 pi",
        )?;
        check(
            "time.start_sow_s",
            t0_s,
            (0.0..604_800.0).contains(&t0_s),
            "must be in [0, 604800) s",
        )?;
        for (name, v, ok) in [
            (
                "motion.roll_amplitude_deg",
                motion.roll_amplitude_deg,
                (0.0..=20.0).contains(&motion.roll_amplitude_deg),
            ),
            (
                "motion.pitch_amplitude_deg",
                motion.pitch_amplitude_deg,
                (0.0..=20.0).contains(&motion.pitch_amplitude_deg),
            ),
            (
                "motion.heading_amplitude_deg",
                motion.heading_amplitude_deg,
                (0.0..=20.0).contains(&motion.heading_amplitude_deg),
            ),
            (
                "motion.roll_period_s",
                motion.roll_period_s,
                motion.roll_period_s >= 0.5,
            ),
            (
                "motion.pitch_period_s",
                motion.pitch_period_s,
                motion.pitch_period_s >= 0.5,
            ),
            (
                "motion.heading_period_s",
                motion.heading_period_s,
                motion.heading_period_s >= 0.5,
            ),
            (
                "motion.pitch_trim_deg",
                motion.pitch_trim_deg,
                motion.pitch_trim_deg.abs() <= 20.0,
            ),
        ] {
            check(
                name,
                v,
                ok,
                "amplitudes must be in [0, 20] deg, periods at least 0.5 s",
            )?;
        }
        if flight.strips.is_empty() {
            return Err(invalid(
                "flight.strips".into(),
                0.0,
                "needs at least one strip",
            ));
        }
        let ext = flight.line_extension_m;
        let mut lines = Vec::with_capacity(flight.strips.len());
        for (i, s) in flight.strips.iter().enumerate() {
            let f = |name: &str| format!("flight.strips[{i}].{name}");
            check(
                &f("start_enu_m[0]"),
                s.start_enu_m[0],
                s.start_enu_m[0].abs() < 1e6,
                "must be within 1000 km",
            )?;
            check(
                &f("start_enu_m[1]"),
                s.start_enu_m[1],
                s.start_enu_m[1].abs() < 1e6,
                "must be within 1000 km",
            )?;
            check(
                &f("azimuth_deg"),
                s.azimuth_deg,
                s.azimuth_deg.abs() <= 720.0,
                "must be finite",
            )?;
            check(
                &f("length_m"),
                s.length_m,
                s.length_m > 0.0 && s.length_m < 1e6,
                "must be in (0, 1000 km)",
            )?;
            check(
                &f("altitude_m"),
                s.altitude_m,
                s.altitude_m.abs() < 2e4,
                "must be within 20 km",
            )?;
            let speed = s.speed_mps.unwrap_or(flight.speed_mps);
            check(
                &f("speed_mps"),
                speed,
                speed > 0.0 && speed < 400.0,
                "must be in (0, 400) m/s",
            )?;
            let chi = s.azimuth_deg.to_radians();
            let d = heading_dir(chi);
            let start = [s.start_enu_m[0] - ext * d[0], s.start_enu_m[1] - ext * d[1]];
            let piece = Piece::Straight {
                start,
                chi_rad: chi,
                length_m: s.length_m + 2.0 * ext,
            };
            lines.push((piece, s.altitude_m, speed));
        }
        let mut legs: Vec<Leg> = Vec::new();
        let mut strip_legs = Vec::new();
        for (i, (piece, z, speed)) in lines.iter().enumerate() {
            if i > 0 {
                let (prev_piece, prev_z, prev_speed) = lines[i - 1];
                let from = prev_piece.end();
                let to = match piece {
                    Piece::Straight { start, chi_rad, .. } => (*start, *chi_rad),
                    Piece::Arc {
                        start, chi_in_rad, ..
                    } => (*start, *chi_in_rad),
                };
                let v_max = prev_speed.max(*speed);
                let k_max = STANDARD_GRAVITY_MPS2 * flight.max_bank_deg.to_radians().tan()
                    / (v_max * v_max);
                let min_len =
                    1.875 * (z - prev_z).abs() / flight.max_climb_angle_deg.to_radians().tan();
                let pieces = plan_turn(from, to, k_max, min_len, 0.5 / k_max).ok_or(
                    FlightError::NoTurn {
                        from: i,
                        to: i + 1,
                        max_bank_deg: flight.max_bank_deg,
                        max_climb_angle_deg: flight.max_climb_angle_deg,
                    },
                )?;
                legs.push(Leg::new(pieces, (prev_z, *z), (prev_speed, *speed)));
            }
            strip_legs.push(legs.len());
            legs.push(Leg::new(vec![*piece], (*z, *z), (*speed, *speed)));
        }
        let mut t_rel = 0.0;
        for leg in legs.iter_mut() {
            leg.t_start_rel_s = t_rel;
            t_rel += leg.duration_s;
        }
        if t0_s + t_rel >= 604_800.0 || t_rel > 86_400.0 {
            return Err(invalid(
                "flight".into(),
                t_rel,
                "the flight must last under a day and end within its GPS week",
            ));
        }
        let strips = flight
            .strips
            .iter()
            .zip(&strip_legs)
            .map(|(s, &leg)| {
                let speed = s.speed_mps.unwrap_or(flight.speed_mps);
                let t_start_s = t0_s + legs[leg].t_start_rel_s + ext / speed;
                StripWindow {
                    t_start_s,
                    t_end_s: t_start_s + s.length_m / speed,
                    azimuth_deg: s.azimuth_deg,
                    altitude_m: s.altitude_m,
                    speed_mps: speed,
                }
            })
            .collect();
        let (ws, wc) = flight.wind.from_deg.to_radians().sin_cos();
        // the air moves towards from_deg + 180
        let wind_enu_mps = Vector3::new(-ws, -wc, 0.0) * flight.wind.speed_mps;
        for (i, &(_, _, speed)) in lines.iter().enumerate() {
            if flight.wind.speed_mps >= 0.5 * speed {
                return Err(invalid(
                    format!("flight.strips[{i}].speed_mps"),
                    speed,
                    "must be more than twice the wind speed",
                ));
            }
        }
        Ok(Trajectory {
            frame,
            legs,
            strip_legs,
            strips,
            t0_s,
            duration_s: t_rel,
            wind_enu_mps,
            motion: *motion,
            wander0_rad,
        })
    }

    /// Time of the first record (GPS seconds of week).
    pub fn t_start_s(&self) -> f64 {
        self.t0_s
    }
    /// Time of the last record's end (GPS seconds of week).
    pub fn t_end_s(&self) -> f64 {
        self.t0_s + self.duration_s
    }
    pub fn strips(&self) -> &[StripWindow] {
        &self.strips
    }
    pub fn frame(&self) -> &LocalEnu {
        &self.frame
    }
    /// Index among the flight's legs (lines and turns, in flying order) of a strip's line.
    pub fn strip_leg(&self, strip: usize) -> Option<usize> {
        self.strip_legs.get(strip).copied()
    }

    fn leg_at(&self, t_rel_s: f64) -> &Leg {
        let i = self.legs.partition_point(|l| l.t_start_rel_s <= t_rel_s);
        &self.legs[i.saturating_sub(1).min(self.legs.len() - 1)]
    }

    /// Position, velocity and acceleration at GPS time `t_s` (straight extrapolation before the
    /// first and after the last record).
    pub fn kinematics(&self, t_s: f64) -> KinematicState {
        let t_rel = t_s - self.t0_s;
        let leg = self.leg_at(t_rel);
        let (s_m, v_mps, a_mps2) = leg.progress(t_rel - leg.t_start_rel_s);
        let h = leg.horizontal(s_m);
        let (z_m, dz_ds, d2z_ds2) = leg.vertical(s_m);
        let d = heading_dir(h.chi_rad);
        let tangent = Vector3::new(d[0], d[1], 0.0);
        let right = Vector3::new(d[1], -d[0], 0.0);
        let velocity = Vector3::new(d[0] * v_mps, d[1] * v_mps, dz_ds * v_mps);
        let acceleration = tangent * a_mps2
            + right * (v_mps * v_mps * h.curvature_per_m)
            + Vector3::new(0.0, 0.0, a_mps2 * dz_ds + v_mps * v_mps * d2z_ds2);
        KinematicState {
            position_enu_m: Vector3::new(h.xy[0], h.xy[1], z_m),
            velocity_enu_mps: velocity,
            acceleration_enu_mps2: acceleration,
            course_rad: h.chi_rad,
            curvature_per_m: h.curvature_per_m,
        }
    }

    /// Roll, pitch and heading (rad) against the NED axes at the scene origin.
    fn design_attitude(&self, t_s: f64, k: &KinematicState) -> (f64, f64, f64) {
        let m = &self.motion;
        let t = t_s - self.t0_s;
        let v = k.velocity_enu_mps;
        let v_h = v.x.hypot(v.y);
        let air = v - self.wind_enu_mps;
        let heading = air.x.atan2(air.y)
            + m.heading_amplitude_deg.to_radians() * (TAU * t / m.heading_period_s + 2.1).sin();
        let bank = (v_h * v_h * k.curvature_per_m / STANDARD_GRAVITY_MPS2).atan();
        let wr = TAU * t / m.roll_period_s;
        let roll = bank
            + m.roll_amplitude_deg.to_radians()
                * (0.8 * (wr + 0.3).sin() + 0.2 * (1.7 * wr + 1.1).sin());
        let gamma = v.z.atan2(v_h);
        let pitch = m.pitch_trim_deg.to_radians()
            + gamma
            + m.pitch_amplitude_deg.to_radians() * (TAU * t / m.pitch_period_s + 0.7).sin();
        (roll, pitch, heading)
    }

    /// Body to ECEF rotation and the IMU's ECEF position at `t_s`: the forward model's pose.
    pub fn pose(&self, t_s: f64) -> Pose {
        let k = self.kinematics(t_s);
        let (roll, pitch, heading) = self.design_attitude(t_s, &k);
        let body_to_ned0 = Rotation3::from_euler_angles(roll, pitch, heading);
        Pose {
            position_ecef: self.frame.to_ecef(k.position_enu_m),
            body_to_ecef: self.frame.enu_to_ecef * NED_TO_ENU * body_to_ned0,
        }
    }

    /// Geodetic position (WGS84) and `R_n_b` against the local NED frame at `t_s`.
    pub fn local_attitude(&self, t_s: f64) -> (Geodetic, Rotation3<f64>) {
        let pose = self.pose(t_s);
        let g = WGS84.to_geodetic(pose.position_ecef);
        let body_to_ned = ned_to_ecef(g.lat_rad, g.lon_rad).transpose() * pose.body_to_ecef;
        (g, body_to_ned)
    }

    /// The wander angle at a longitude (rad, unwrapped).
    pub fn wander_rad(&self, lon_rad: f64) -> f64 {
        let o = self.frame.origin;
        self.wander0_rad - (lon_rad - o.lon_rad) * o.lat_rad.sin()
    }

    /// The SBET record at `t_s`.
    pub fn sbet_record(&self, t_s: f64) -> SbetRecord {
        let k = self.kinematics(t_s);
        let (g, body_to_ned) = self.local_attitude(t_s);
        // R_n_b = Rz(heading) Ry(pitch) Rx(roll), pitch in [-pi/2, pi/2]
        let (roll, pitch, heading) = body_to_ned.euler_angles();
        let wander = self.wander_rad(g.lon_rad);
        let ned_to_ecef_m = ned_to_ecef(g.lat_rad, g.lon_rad);
        let v_ned = ned_to_ecef_m.transpose() * (self.frame.enu_to_ecef * k.velocity_enu_mps);
        let (sa, ca) = wander.sin_cos();
        let body_to_ecef = ned_to_ecef_m * body_to_ned;
        let acc_body =
            body_to_ecef.transpose() * (self.frame.enu_to_ecef * k.acceleration_enu_mps2);
        let dt = 1e-3;
        let r_minus = self.local_attitude(t_s - dt).1;
        let r_plus = self.local_attitude(t_s + dt).1;
        let rate = log_rotation(&(r_minus.transpose() * r_plus)) * (0.5 / dt);
        SbetRecord {
            time_s: t_s,
            lat_rad: g.lat_rad,
            lon_rad: g.lon_rad,
            alt_m: g.h_m,
            vel_x_mps: v_ned.x * ca - v_ned.y * sa,
            vel_y_mps: v_ned.x * sa + v_ned.y * ca,
            vel_z_mps: v_ned.z,
            roll_rad: wrap_pi(roll),
            pitch_rad: pitch,
            platform_heading_rad: wrap_pi(heading + wander),
            wander_rad: wrap_pi(wander),
            acc_x_mps2: acc_body.x,
            acc_y_mps2: acc_body.y,
            acc_z_mps2: acc_body.z,
            rate_x_radps: rate.x,
            rate_y_radps: rate.y,
            rate_z_radps: rate.z,
        }
    }

    /// Number of SBET records at `rate_hz` covering the flight (both ends included).
    pub fn record_count(&self, rate_hz: f64) -> u64 {
        (self.duration_s * rate_hz).floor() as u64 + 1
    }

    /// Time of record `index` at `rate_hz`.
    pub fn record_time_s(&self, index: u64, rate_hz: f64) -> f64 {
        self.t0_s + index as f64 / rate_hz
    }

    /// SBET records `first .. first + n` at `rate_hz` (fewer at the end of the flight).
    pub fn sbet_chunk(&self, first: u64, n: usize, rate_hz: f64) -> Vec<SbetRecord> {
        use rayon::prelude::*;
        let total = self.record_count(rate_hz);
        let last = (first.saturating_add(n as u64)).min(total);
        (first.min(last)..last)
            .into_par_iter()
            .map(|i| self.sbet_record(self.record_time_s(i, rate_hz)))
            .collect()
    }

    /// SMRMSG records at `rate_hz` over the flight, the sigmas of `accuracy` varying slowly
    /// (+-20 %, the way a smoothed solution's accuracy breathes with the satellite geometry).
    pub fn smrmsg_records(&self, accuracy: &AccuracySpec, rate_hz: f64) -> Vec<SmrmsgRecord> {
        let n = self.record_count(rate_hz);
        (0..n)
            .map(|i| {
                let t = self.record_time_s(i, rate_hz);
                let tr = t - self.t0_s;
                let f = |period_s: f64, phase: f64| 1.0 + 0.2 * (TAU * tr / period_s + phase).sin();
                let arcmin = 60.0;
                SmrmsgRecord {
                    time_s: t,
                    north_sigma_m: accuracy.horizontal_sigma_m * f(600.0, 0.0),
                    east_sigma_m: accuracy.horizontal_sigma_m * f(700.0, 1.0),
                    down_sigma_m: accuracy.vertical_sigma_m * f(650.0, 2.0),
                    north_vel_sigma_mps: accuracy.velocity_sigma_mps * f(500.0, 0.5),
                    east_vel_sigma_mps: accuracy.velocity_sigma_mps * f(550.0, 1.5),
                    down_vel_sigma_mps: accuracy.velocity_sigma_mps * f(520.0, 2.5),
                    roll_sigma_arcmin: accuracy.roll_pitch_sigma_deg * arcmin * f(800.0, 0.2),
                    pitch_sigma_arcmin: accuracy.roll_pitch_sigma_deg * arcmin * f(820.0, 1.2),
                    heading_sigma_arcmin: accuracy.heading_sigma_deg * arcmin * f(900.0, 2.2),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> LocalEnu {
        LocalEnu::new(WGS84, Geodetic::from_degrees(30.5, 114.3, 20.0))
    }

    fn motion() -> MotionSpec {
        MotionSpec {
            roll_amplitude_deg: 1.5,
            roll_period_s: 8.0,
            pitch_amplitude_deg: 0.7,
            pitch_period_s: 11.0,
            heading_amplitude_deg: 0.8,
            heading_period_s: 9.0,
            pitch_trim_deg: 2.0,
        }
    }

    fn flight() -> FlightSpec {
        let strip = |x: f64, y: f64, az: f64, alt: f64| StripSpec {
            start_enu_m: [x, y],
            azimuth_deg: az,
            length_m: 2000.0,
            altitude_m: alt,
            speed_mps: None,
        };
        FlightSpec {
            speed_mps: 60.0,
            strips: vec![
                strip(0.0, -1000.0, 0.0, 3000.0),
                strip(0.0, 1000.0, 180.0, 3000.0),
                strip(-1000.0, 200.0, 90.0, 3500.0),
            ],
            line_extension_m: 300.0,
            max_bank_deg: 25.0,
            max_climb_angle_deg: 6.0,
            wind: WindSpec {
                speed_mps: 7.0,
                from_deg: 355.0,
            },
        }
    }

    fn trajectory() -> Trajectory {
        Trajectory::new(frame(), &flight(), &motion(), 0.3, 302_400.0)
            .unwrap_or_else(|e| panic!("{e}"))
    }

    fn records(t: &Trajectory, from_s: f64, to_s: f64) -> Vec<SbetRecord> {
        let first = ((from_s - t.t_start_s()) * 200.0).ceil().max(0.0) as u64;
        let n = ((to_s - from_s) * 200.0) as usize;
        t.sbet_chunk(first, n, 200.0)
    }

    #[test]
    fn wrap_pi_maps_into_the_half_open_interval() {
        assert_eq!(wrap_pi(PI), PI);
        assert_eq!(wrap_pi(-PI), PI);
        assert!((wrap_pi(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-15);
        assert!((wrap_pi(-7.0) - (-7.0 + TAU)).abs() < 1e-15);
    }

    #[test]
    fn gauss_legendre_integrates_a_high_degree_polynomial_exactly() {
        let integral: f64 = gauss_legendre().iter().map(|&(x, w)| w * x.powi(38)).sum();
        assert!((integral - 2.0 / 39.0).abs() < 1e-14);
        let weights: f64 = gauss_legendre().iter().map(|&(_, w)| w).sum();
        assert!((weights - 2.0).abs() < 1e-14);
    }

    #[test]
    fn a_north_strip_heads_at_its_crab_angle() {
        let t = trajectory();
        let w = t.strips()[0];
        let recs = records(&t, w.t_start_s, w.t_end_s);
        // wind 7 m/s from 355 deg blows towards 175 deg, (+0.61, -6.97) m/s; the nose points
        // along the air velocity, ground minus wind = (-0.61, 66.97): crab ~ -0.52 deg
        let crab = (-7.0 * 5f64.to_radians().sin()).atan2(60.0 + 7.0 * 5f64.to_radians().cos());
        for r in &recs {
            let heading = wrap_pi(r.platform_heading_rad - r.wander_rad);
            // within the yaw oscillation (0.8 deg) and the meridian convergence
            assert!(
                (heading - crab).abs() < 0.85f64.to_radians(),
                "heading {}",
                heading.to_degrees()
            );
        }
        let mean = recs
            .iter()
            .map(|r| wrap_pi(r.platform_heading_rad - r.wander_rad))
            .sum::<f64>()
            / recs.len() as f64;
        assert!(
            (mean - crab).abs() < 0.2f64.to_radians(),
            "mean heading {} deg",
            mean.to_degrees()
        );
    }

    #[test]
    fn a_south_strip_heads_near_180_deg_with_records_on_both_sides_of_pi() {
        let t = trajectory();
        let w = t.strips()[1];
        let recs = records(&t, w.t_start_s, w.t_end_s);
        let headings: Vec<f64> = recs
            .iter()
            .map(|r| wrap_pi(r.platform_heading_rad - r.wander_rad))
            .collect();
        assert!(headings.iter().all(|h| h.abs() > 178f64.to_radians()));
        assert!(headings.iter().any(|&h| h > 0.0) && headings.iter().any(|&h| h < 0.0));
        assert!(
            recs.iter()
                .all(|r| r.platform_heading_rad > -PI && r.platform_heading_rad <= PI)
        );
    }

    #[test]
    fn the_wander_angle_is_nonzero_and_drifts_with_longitude() {
        let t = trajectory();
        let w = t.strips()[2]; // the east-going strip
        let recs = records(&t, w.t_start_s, w.t_end_s);
        let first = recs.first().map(|r| r.wander_rad).unwrap_or(f64::NAN);
        let last = recs.last().map(|r| r.wander_rad).unwrap_or(f64::NAN);
        assert!((first - 0.3).abs() < 1e-3 && first != 0.3);
        // about 2 km east: -dlon sin(lat0)
        let dlon = recs.last().map(|r| r.lon_rad).unwrap_or(0.0)
            - recs.first().map(|r| r.lon_rad).unwrap_or(0.0);
        assert!(((last - first) + dlon * 30.5f64.to_radians().sin()).abs() < 1e-12);
        assert!(dlon > 2.5e-4);
    }

    #[test]
    fn the_flight_is_continuous_across_turns() {
        let t = trajectory();
        let n = t.record_count(200.0);
        let recs = t.sbet_chunk(0, n as usize, 200.0);
        assert_eq!(recs.len() as u64, n);
        let mut prev: Option<Ecef> = None;
        let mut max_step_m: f64 = 0.0;
        let mut max_roll_step_rad: f64 = 0.0;
        let mut max_bank_rad: f64 = 0.0;
        for (i, r) in recs.iter().enumerate() {
            let p = WGS84.to_ecef(Geodetic {
                lat_rad: r.lat_rad,
                lon_rad: r.lon_rad,
                h_m: r.alt_m,
            });
            if let Some(q) = prev {
                max_step_m = max_step_m.max((p.0 - q.0).norm());
                max_roll_step_rad =
                    max_roll_step_rad.max(wrap_pi(r.roll_rad - recs[i - 1].roll_rad).abs());
            }
            max_bank_rad = max_bank_rad.max(r.roll_rad.abs());
            prev = Some(p);
        }
        assert!(
            max_step_m < 60.0 * 0.005 * 1.5,
            "largest step {max_step_m} m"
        );
        // bank rises smoothly: never more than 0.05 deg per record
        assert!(
            max_roll_step_rad < 0.05f64.to_radians(),
            "roll step {} deg",
            max_roll_step_rad.to_degrees()
        );
        assert!(max_bank_rad < 27f64.to_radians() && max_bank_rad > 20f64.to_radians());
        // the climb to 3500 m happened
        let top = recs
            .iter()
            .map(|r| r.alt_m)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(top > 3500.0 && top < 3530.0);
    }

    #[test]
    fn lines_start_and_end_where_planned_and_turns_join_them_exactly() {
        let t = trajectory();
        for (i, s) in flight().strips.iter().enumerate() {
            let w = t.strips()[i];
            let a = t.kinematics(w.t_start_s).position_enu_m;
            assert!(
                (a - Vector3::new(s.start_enu_m[0], s.start_enu_m[1], s.altitude_m)).norm() < 1e-6,
                "strip {i}: {a:?}"
            );
            let d = heading_dir(s.azimuth_deg.to_radians());
            let b = t.kinematics(w.t_end_s).position_enu_m;
            let end = Vector3::new(
                s.start_enu_m[0] + 2000.0 * d[0],
                s.start_enu_m[1] + 2000.0 * d[1],
                s.altitude_m,
            );
            assert!((b - end).norm() < 1e-6);
        }
        // at each leg boundary the position is the same from both sides
        for leg in t.legs.iter().skip(1) {
            let tb = t.t0_s + leg.t_start_rel_s;
            let before = t.kinematics(tb - 1e-7).position_enu_m;
            let after = t.kinematics(tb + 1e-7).position_enu_m;
            assert!((before - after).norm() < 1e-4);
        }
    }

    #[test]
    fn velocity_and_acceleration_are_the_derivatives_of_position() {
        let t = trajectory();
        let mid_turn = t.t0_s + t.legs[1].t_start_rel_s + 0.4 * t.legs[1].duration_s;
        let climb = t.t0_s + t.legs[3].t_start_rel_s + 0.5 * t.legs[3].duration_s;
        for ts in [mid_turn, climb, t.strips()[0].t_start_s + 3.0] {
            let h = 1e-3;
            let p = |x: f64| t.kinematics(x).position_enu_m;
            let v_fd = (p(ts + h) - p(ts - h)) * (0.5 / h);
            let a_fd = (p(ts + h) - p(ts) * 2.0 + p(ts - h)) * (1.0 / (h * h));
            let k = t.kinematics(ts);
            assert!(
                (v_fd - k.velocity_enu_mps).norm() < 1e-6,
                "{v_fd:?} vs {:?}",
                k.velocity_enu_mps
            );
            assert!(
                (a_fd - k.acceleration_enu_mps2).norm() < 1e-2,
                "{a_fd:?} vs {:?}",
                k.acceleration_enu_mps2
            );
        }
    }

    #[test]
    fn sbet_angles_rebuild_the_body_to_ecef_rotation() {
        let t = trajectory();
        for ts in [t.strips()[0].t_start_s + 5.0, t.strips()[2].t_end_s - 1.0] {
            let r = t.sbet_record(ts);
            let heading = r.platform_heading_rad - r.wander_rad;
            let rebuilt = ned_to_ecef(r.lat_rad, r.lon_rad)
                * Rotation3::from_euler_angles(r.roll_rad, r.pitch_rad, heading);
            let pose = t.pose(ts);
            let diff = (rebuilt.matrix() - pose.body_to_ecef.matrix()).amax();
            assert!(diff < 1e-14);
        }
    }

    #[test]
    fn body_rates_match_the_attitude_oscillation_on_a_line() {
        let t = trajectory();
        let ts = t.strips()[0].t_start_s + 10.0;
        let r = t.sbet_record(ts);
        // roll rate by finite difference of the SBET roll
        let dr = (t.sbet_record(ts + 1e-3).roll_rad - t.sbet_record(ts - 1e-3).roll_rad) / 2e-3;
        // with small pitch, the body x rate is the roll rate minus sin(pitch) * heading rate
        let dh = wrap_pi(
            t.sbet_record(ts + 1e-3).platform_heading_rad
                - t.sbet_record(ts - 1e-3).platform_heading_rad,
        ) / 2e-3;
        assert!((r.rate_x_radps - (dr - r.pitch_rad.sin() * dh)).abs() < 1e-6);
    }

    #[test]
    fn a_plan_without_strips_or_with_a_nan_is_refused_with_the_field_named() {
        let mut f = flight();
        f.strips[1].length_m = f64::NAN;
        let e = Trajectory::new(frame(), &f, &motion(), 0.3, 302_400.0)
            .err()
            .map(|e| e.to_string());
        assert!(e.is_some_and(|m| m.contains("flight.strips[1].length_m")));
        f.strips.clear();
        assert!(Trajectory::new(frame(), &f, &motion(), 0.3, 302_400.0).is_err());
    }
}
