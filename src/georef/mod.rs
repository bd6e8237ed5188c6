//! The lidar equation of FORMATS.md section 1, over chunks of pulses.
//!
//! For a pulse with measured range `rho` (m), scan angle `theta` and along-track angle `psi`
//! (rad) at pulse time `t` (s):
//!
//! ```text
//! t'      = t + time_offset_s                          (scanner latency against the POS clock)
//! theta'  = scan_angle_scale * theta + scan_angle_offset
//! u_s     = [sin psi, cos psi sin theta', cos psi cos theta']          scanner frame (x fwd, y right, z down)
//! R_b_s   = Rz(d_heading) Ry(d_pitch) Rx(d_roll)                       boresight, scanner -> body
//! X_e     = P_e(t') + R_e_b(t') ( a_b + R_b_s (rho + rho0) u_s )        ECEF (m)
//! ```
//!
//! with `R_e_b = R_e_n(lat, lon) R_n_b(roll, pitch, true heading)` and `P_e` the IMU position,
//! both interpolated at `t'` by [`Trajectory`] (linear position, slerp attitude), `a_b` the lever
//! arm (m, body frame, IMU centre to scanner origin) and `rho0` the range offset (m). `X_e` is
//! converted to geodetic coordinates on the output CRS's ellipsoid and projected
//! ([`Crs::project_in_place`]); heights stay ellipsoidal.
//!
//! A pulse is not georeferenced, and is counted in [`SkipCounts`] by reason, when it is flagged
//! as having no return, when `t'` is outside the trajectory or inside a gap, or when its point
//! cannot be projected. Nothing is extrapolated.
//!
//! The LAS scan angle of a point ([`GeorefPoint::scan_angle_deg`]) is the beam's angle from the
//! local vertical in the plane of the vertical and the body's y (right) axis, positive to
//! starboard: it includes the aircraft's roll, as the LAS specification asks.

pub mod invert;

use crate::formats::lmr::{FLAG_NO_RETURN, Pulse};
use crate::geodesy::Ecef;
use crate::geodesy::crs::Crs;
use crate::trajectory::{Lookup, Pose, Trajectory};
use nalgebra::{Rotation3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::ops::AddAssign;

/// The sensor's calibration, in the units the equation uses.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub boresight_roll_rad: f64,
    pub boresight_pitch_rad: f64,
    pub boresight_heading_rad: f64,
    #[serde(with = "crate::linalg::xyz")]
    pub lever_arm_body_m: Vector3<f64>,
    pub range_offset_m: f64,
    pub scan_angle_scale: f64,
    pub scan_angle_offset_rad: f64,
    pub time_offset_s: f64,
}

impl Default for Calibration {
    fn default() -> Self {
        Calibration {
            boresight_roll_rad: 0.0,
            boresight_pitch_rad: 0.0,
            boresight_heading_rad: 0.0,
            lever_arm_body_m: Vector3::zeros(),
            range_offset_m: 0.0,
            scan_angle_scale: 1.0,
            scan_angle_offset_rad: 0.0,
            time_offset_s: 0.0,
        }
    }
}

impl Calibration {
    /// `R_b_s = Rz(d_heading) Ry(d_pitch) Rx(d_roll)`.
    pub fn scanner_to_body(&self) -> Rotation3<f64> {
        Rotation3::from_euler_angles(
            self.boresight_roll_rad,
            self.boresight_pitch_rad,
            self.boresight_heading_rad,
        )
    }
}

/// A georeferenced point.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GeorefPoint {
    pub easting_m: f64,
    pub northing_m: f64,
    /// Ellipsoidal height on the CRS's ellipsoid.
    pub h_m: f64,
    /// Pulse time corrected by the time offset, in the pulse file's time system (s).
    pub time_s: f64,
    pub intensity: u16,
    pub return_number: u8,
    pub number_of_returns: u8,
    /// Off-nadir angle including roll, positive to starboard (deg).
    pub scan_angle_deg: f32,
    /// The mirror moves towards starboard (scan angle increasing).
    pub scan_direction_positive: bool,
    /// The pulse is the last before the mirror turns.
    pub edge_of_flight_line: bool,
}

/// Pulses not georeferenced, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SkipCounts {
    /// Flagged by the scanner as having no valid return.
    pub no_return: u64,
    /// Pulse time (after the time offset) before the first or after the last trajectory record.
    pub outside_trajectory: u64,
    /// Pulse time inside a trajectory gap longer than 0.1 s.
    pub in_trajectory_gap: u64,
    /// The point could not be projected into the output CRS (far outside its zone).
    pub projection_failed: u64,
}

impl SkipCounts {
    pub fn total(&self) -> u64 {
        self.no_return + self.outside_trajectory + self.in_trajectory_gap + self.projection_failed
    }
}

impl AddAssign for SkipCounts {
    fn add_assign(&mut self, o: SkipCounts) {
        self.no_return += o.no_return;
        self.outside_trajectory += o.outside_trajectory;
        self.in_trajectory_gap += o.in_trajectory_gap;
        self.projection_failed += o.projection_failed;
    }
}

/// `atan2(y, x)` to within 1e-5 rad (0.0006 deg, a tenth of the LAS 1.4 scan angle's
/// 0.006 deg step), four times cheaper than the exact one: an odd polynomial for atan on
/// [0, 1] (Abramowitz and Stegun 4.4.49's form, refitted) and the octant reduction.
#[inline]
pub fn atan2_approx(y: f64, x: f64) -> f64 {
    let (ax, ay) = (x.abs(), y.abs());
    let (num, den) = if ay > ax { (ax, ay) } else { (ay, ax) };
    if den == 0.0 {
        return 0.0;
    }
    let a = num / den;
    let s = a * a;
    let mut r = a
        * (0.999_977_26
            + s * (-0.332_623_47
                + s * (0.193_543_46
                    + s * (-0.116_432_87 + s * (0.052_653_32 + s * -0.011_721_20)))));
    if ay > ax {
        r = std::f64::consts::FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = std::f64::consts::PI - r;
    }
    r.copysign(y)
}

/// Points projected together from a buffer on the stack.
const PROJECT_BLOCK: usize = 256;

/// Pulses per parallel task: large enough to amortise scheduling, small enough to balance.
const TASK_PULSES: usize = 16 * 1024;

/// Georeferences pulses against one trajectory, calibration and output CRS.
pub struct Georeferencer<'a> {
    trajectory: &'a Trajectory,
    crs: &'a Crs,
    calibration: Calibration,
    scanner_to_body: Rotation3<f64>,
}

impl<'a> Georeferencer<'a> {
    pub fn new(trajectory: &'a Trajectory, calibration: Calibration, crs: &'a Crs) -> Self {
        Georeferencer {
            trajectory,
            crs,
            calibration,
            scanner_to_body: calibration.scanner_to_body(),
        }
    }

    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The beam direction in the scanner frame after the scan-angle terms.
    #[inline]
    fn beam_scanner(&self, scan_angle_rad: f64, along_angle_rad: f64) -> Vector3<f64> {
        let c = &self.calibration;
        let theta = c.scan_angle_scale * scan_angle_rad + c.scan_angle_offset_rad;
        let psi = along_angle_rad;
        let (sin_theta, cos_theta) = theta.sin_cos();
        if psi == 0.0 {
            Vector3::new(0.0, sin_theta, cos_theta)
        } else {
            let (sin_psi, cos_psi) = psi.sin_cos();
            Vector3::new(sin_psi, cos_psi * sin_theta, cos_psi * cos_theta)
        }
    }

    /// The lidar equation for one pulse at a known pose: ECEF point (m), and the beam direction
    /// in ECEF.
    #[inline]
    pub fn pulse_to_ecef(&self, pose: &Pose, pulse: &Pulse) -> (Ecef, Vector3<f64>) {
        self.measurement_to_ecef(
            pose,
            pulse.range_m,
            pulse.scan_angle_rad as f64,
            pulse.along_angle_rad as f64,
        )
    }

    /// The lidar equation for a measurement given in `f64`: range (m), scan and along-track
    /// angles (rad) as measured, before the calibration's corrections.
    #[inline]
    pub fn measurement_to_ecef(
        &self,
        pose: &Pose,
        range_m: f64,
        scan_angle_rad: f64,
        along_angle_rad: f64,
    ) -> (Ecef, Vector3<f64>) {
        let (beam_body, imu_to_point_body) =
            self.body_vectors(range_m, scan_angle_rad, along_angle_rad);
        let point = pose.position_ecef_m + pose.body_to_ecef * imu_to_point_body;
        (Ecef(point), pose.body_to_ecef * beam_body)
    }

    /// The measurement in the body frame (x forward, y right, z down): the beam's unit
    /// direction `R_b_s u_s` and the vector from the IMU to the point,
    /// `a_b + R_b_s (rho + rho0) u_s` (m).
    #[inline]
    fn body_vectors(
        &self,
        range_m: f64,
        scan_angle_rad: f64,
        along_angle_rad: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let c = &self.calibration;
        let beam_body = self.scanner_to_body * self.beam_scanner(scan_angle_rad, along_angle_rad);
        (
            beam_body,
            c.lever_arm_body_m + beam_body * (range_m + c.range_offset_m),
        )
    }

    /// Georeferences one pulse at its own time (no projection): the ECEF point, or why not.
    pub fn georeference_ecef(&self, pulse: &Pulse) -> Result<Ecef, Lookup> {
        let pose = self
            .trajectory
            .pose(pulse.time_s + self.calibration.time_offset_s)?;
        Ok(self.pulse_to_ecef(&pose, pulse).0)
    }

    /// Georeferences a chunk of consecutive pulses of one strip, appending to `out` in order.
    /// `previous` is the pulse before the chunk, if any, for the scan direction flag.
    pub fn run_chunk(
        &self,
        pulses: &[Pulse],
        previous: Option<&Pulse>,
        out: &mut Vec<GeorefPoint>,
    ) -> SkipCounts {
        let start = out.len();
        out.resize(start + pulses.len(), GeorefPoint::default());
        let (n, skips) = self.run_range(pulses, 0..pulses.len(), previous, &mut out[start..]);
        out.truncate(start + n);
        skips
    }

    /// Georeferences `pulses[range]` into the front of `out` (at least `range.len()` long) and
    /// returns how many points it wrote; the neighbours outside the range still set the scan
    /// direction and edge flags. Points are projected in blocks of [`PROJECT_BLOCK`] from a
    /// buffer on the stack, so nothing is allocated.
    fn run_range(
        &self,
        pulses: &[Pulse],
        range: std::ops::Range<usize>,
        previous: Option<&Pulse>,
        out: &mut [GeorefPoint],
    ) -> (usize, SkipCounts) {
        let mut skips = SkipCounts::default();
        let mut cursor = self.trajectory.cursor();
        let mut block = [(0.0f64, 0.0f64, 0.0f64); PROJECT_BLOCK];
        let mut in_block = 0usize;
        let mut written = 0usize;
        for k in range {
            let pulse = &pulses[k];
            if pulse.flags & FLAG_NO_RETURN != 0 {
                skips.no_return += 1;
                continue;
            }
            let time_s = pulse.time_s + self.calibration.time_offset_s;
            let (index, fraction) = match cursor.lookup(time_s) {
                Lookup::Inside { index, fraction } => (index, fraction),
                Lookup::Outside => {
                    skips.outside_trajectory += 1;
                    continue;
                }
                Lookup::InGap => {
                    skips.in_trajectory_gap += 1;
                    continue;
                }
            };
            // the equation with the interpolated pose applied to vectors:
            // X = P(f) + R_i E(f) (a_b + R_b_s (rho + rho0) u_s), E the small step of slerp
            let step = self.trajectory.interval_step(index, fraction);
            let (beam_body, in_body) = self.body_vectors(
                pulse.range_m,
                pulse.scan_angle_rad as f64,
                pulse.along_angle_rad as f64,
            );
            let point = self.trajectory.position_at(index, fraction)
                + *self.trajectory.record_body_to_ecef(index) * step.apply(in_body);
            block[in_block] = (point.x, point.y, point.z);
            in_block += 1;

            // scan angle: beam against the local vertical in the body's y-z plane, in the body
            // frame (the beam's component along body y is its y, rotations keep dot products)
            let down_body = step.apply_transpose(self.trajectory.down_body(index));
            let scan_angle_deg =
                atan2_approx(beam_body.y, beam_body.dot(&down_body)).to_degrees() as f32;
            let theta = pulse.scan_angle_rad;
            let prev_theta = if k > 0 {
                Some(pulses[k - 1].scan_angle_rad)
            } else {
                previous.map(|p| p.scan_angle_rad)
            };
            let next_theta = pulses.get(k + 1).map(|p| p.scan_angle_rad);
            let scan_direction_positive = match (prev_theta, next_theta) {
                (Some(p), _) if p != theta => theta > p,
                (_, Some(n)) => n > theta,
                _ => true,
            };
            let edge_of_flight_line = match (prev_theta, next_theta) {
                (Some(p), Some(n)) => (theta - p) * (n - theta) < 0.0,
                _ => false,
            };
            out[written + in_block - 1] = GeorefPoint {
                easting_m: 0.0,
                northing_m: 0.0,
                h_m: 0.0,
                time_s,
                intensity: pulse.intensity,
                return_number: pulse.return_number,
                number_of_returns: pulse.number_of_returns,
                scan_angle_deg,
                scan_direction_positive,
                edge_of_flight_line,
            };
            if in_block == PROJECT_BLOCK {
                written += self.project_block(
                    &mut block,
                    &mut out[written..written + in_block],
                    &mut skips,
                );
                in_block = 0;
            }
        }
        if in_block > 0 {
            written += self.project_block(
                &mut block[..in_block],
                &mut out[written..written + in_block],
                &mut skips,
            );
        }
        (written, skips)
    }

    /// Projects a block of ECEF points into its points; drops (compacts away) the ones that
    /// cannot be projected and returns how many remain.
    fn project_block(
        &self,
        xyz: &mut [(f64, f64, f64)],
        points: &mut [GeorefPoint],
        skips: &mut SkipCounts,
    ) -> usize {
        let failed = self.crs.project_ecef_in_place(xyz);
        for (p, v) in points.iter_mut().zip(xyz.iter()) {
            (p.easting_m, p.northing_m, p.h_m) = *v;
        }
        if failed == 0 {
            return points.len();
        }
        skips.projection_failed += failed;
        let mut w = 0;
        for r in 0..points.len() {
            if points[r].easting_m.is_finite() {
                points[w] = points[r];
                w += 1;
            }
        }
        w
    }

    /// [`Georeferencer::run_chunk`] in parallel over tasks of 16 k pulses (rayon); the output
    /// order is the input order.
    pub fn run_chunk_parallel(
        &self,
        pulses: &[Pulse],
        previous: Option<&Pulse>,
        out: &mut Vec<GeorefPoint>,
    ) -> SkipCounts {
        if pulses.len() <= TASK_PULSES {
            return self.run_chunk(pulses, previous, out);
        }
        // each task writes into its own slice of the output, then the slices are compacted
        let start = out.len();
        out.resize(start + pulses.len(), GeorefPoint::default());
        let results: Vec<(usize, SkipCounts)> = out[start..]
            .par_chunks_mut(TASK_PULSES)
            .enumerate()
            .map(|(i, slot)| {
                let range = i * TASK_PULSES..(i * TASK_PULSES + slot.len());
                self.run_range(pulses, range, previous, slot)
            })
            .collect();
        let mut skips = SkipCounts::default();
        let mut w = start;
        for (i, (n, s)) in results.into_iter().enumerate() {
            let from = start + i * TASK_PULSES;
            if from != w {
                out.copy_within(from..from + n, w);
            }
            w += n;
            skips += s;
        }
        out.truncate(w);
        skips
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_calibration_serialises_as_report_json_has_always_held_it() {
        let c = Calibration {
            boresight_roll_rad: 0.008719645817877241,
            lever_arm_body_m: Vector3::new(0.12, -0.35, 0.21),
            range_offset_m: 0.05,
            ..Calibration::default()
        };
        let json = serde_json::to_string(&c).unwrap_or_default();
        assert_eq!(
            json,
            concat!(
                r#"{"boresight_roll_rad":0.008719645817877241,"boresight_pitch_rad":0.0,"#,
                r#""boresight_heading_rad":0.0,"lever_arm_body_m":{"x":0.12,"y":-0.35,"z":0.21},"#,
                r#""range_offset_m":0.05,"scan_angle_scale":1.0,"scan_angle_offset_rad":0.0,"#,
                r#""time_offset_s":0.0}"#
            )
        );
        let back: Calibration = serde_json::from_str(&json).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, c);
    }

    #[test]
    fn the_approximate_atan2_stays_within_1e_5_rad_all_round() {
        let mut worst: f64 = 0.0;
        for k in 0..100_000 {
            let a = -std::f64::consts::PI + k as f64 * (2.0 * std::f64::consts::PI / 100_000.0);
            let (y, x) = (a.sin() * 3.7, a.cos() * 3.7);
            worst = worst.max((atan2_approx(y, x) - y.atan2(x)).abs());
        }
        assert!(worst < 1e-5, "worst {worst} rad");
    }
}
