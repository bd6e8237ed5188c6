//! The lidar equation inverted: a delivered point back into the measurement that made it.
//!
//! A LAS line delivered by the vendor's software holds points `X_e` (ECEF once unprojected) made
//! by the equation of the module above with the vendor's ("source") calibration and the
//! trajectory. At the point's corrected time `t' = t_las` (the LAS GPS time is the corrected
//! time, FORMATS.md section 4) the pose `P_e(t')`, `R_e_b(t')` is interpolated as for
//! georeferencing, and
//!
//! ```text
//! v_b     = R_e_b(t')^T (X_e - P_e(t')) - a_b              IMU-to-point less the lever arm, body frame
//! v_s     = R_b_s^T v_b                                    scanner frame (x fwd, y right, z down)
//! rho     = |v_s| - rho0                                   measured range (m)
//! psi     = asin(v_s.x / |v_s|)                            along-track angle (rad)
//! theta'  = atan2(v_s.y, v_s.z),  theta = (theta' - scan_angle_offset) / scan_angle_scale
//! t       = t' - time_offset_s                             the pulse's own time
//! ```
//!
//! which is the forward equation solved for `(rho, theta, psi, t)`: `u_s = [sin psi, cos psi sin
//! theta', cos psi cos theta']` has `|u_s| = 1`, so `|v_s| = rho + rho0` and the angles follow
//! from its direction. Georeferencing the pulse again with the same calibration gives `X_e`
//! back to rounding (about 1e-9 m); with another calibration it gives the point that
//! calibration would have made.
//!
//! Precision: the delivered coordinates are rounded to the LAS scale `s` (typically 1 mm), so
//! each coordinate is off by up to `s/2` (uniform: `s/sqrt(12)` rms). The range inherits that
//! along the beam (0.3 mm rms at 1 mm scale), the angles across it, `s/sqrt(12)/rho` (7e-8 rad,
//! 0.000004 deg at 4 km): far below any boresight that matters. The pulse's `f32` scan angle adds
//! 3e-8 rad at most.
//!
//! A point whose time has no trajectory (outside it, or in a gap) cannot be inverted: it is
//! refused, never extrapolated, since the vendor made it with a trajectory that the one given
//! does not cover.

use super::Georeferencer;
use crate::formats::lmr::Pulse;
use crate::linalg::Vec3;
use crate::trajectory::{Cursor, Lookup};
use rayon::prelude::*;

/// A delivered point: ECEF position (m) and attributes, its time the corrected time in the
/// trajectory's time base (GPS seconds of week).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeliveredPoint {
    pub ecef_m: Vec3,
    pub time_s: f64,
    pub intensity: u16,
    pub return_number: u8,
    pub number_of_returns: u8,
}

/// Why a point could not be inverted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InvertFailure {
    /// Index of the point in the chunk.
    pub index: usize,
    /// Its corrected time (s).
    pub time_s: f64,
    /// Inside a trajectory gap (else outside the trajectory, or a non-finite position).
    pub in_gap: bool,
}

/// Points per parallel task.
const TASK_POINTS: usize = 16 * 1024;

impl Georeferencer<'_> {
    /// The measurement behind one delivered point, with this georeferencer's calibration as the
    /// one that made it.
    #[inline]
    pub fn invert_point(
        &self,
        cursor: &mut Cursor<'_>,
        point: &DeliveredPoint,
    ) -> Result<Pulse, Lookup> {
        let c = &self.calibration;
        let (index, fraction) = match cursor.lookup(point.time_s) {
            Lookup::Inside { index, fraction } => (index, fraction),
            other => return Err(other),
        };
        let step = self.trajectory.interval_step(index, fraction);
        let imu_to_point_ecef = point.ecef_m - self.trajectory.position_at(index, fraction);
        // R(t)^T = E^T R_i^T
        let record_to_ecef = self.trajectory.record_body_to_ecef(index);
        let in_record = record_to_ecef.transpose() * imu_to_point_ecef;
        let scanner_origin_to_point_body = step.apply_transpose(in_record) - c.lever_arm_body_m;
        let v_s = self.scanner_to_body.transpose() * scanner_origin_to_point_body;
        let length_m = v_s.norm();
        if !length_m.is_finite() || length_m == 0.0 {
            return Err(Lookup::Outside);
        }
        let along_angle_rad = (v_s.x / length_m).clamp(-1.0, 1.0).asin();
        let theta = v_s.y.atan2(v_s.z);
        let scan_angle_rad = (theta - c.scan_angle_offset_rad) / c.scan_angle_scale;
        Ok(Pulse {
            time_s: point.time_s - c.time_offset_s,
            range_m: length_m - c.range_offset_m,
            scan_angle_rad: scan_angle_rad as f32,
            along_angle_rad: along_angle_rad as f32,
            intensity: point.intensity,
            return_number: point.return_number,
            number_of_returns: point.number_of_returns,
            flags: 0,
        })
    }

    /// Inverts a chunk of delivered points (in parallel, order kept) into `out`, replacing its
    /// contents; the first point that cannot be inverted stops it.
    pub fn invert_chunk_parallel(
        &self,
        points: &[DeliveredPoint],
        out: &mut Vec<Pulse>,
    ) -> Result<(), InvertFailure> {
        out.clear();
        out.resize(points.len(), Pulse::default());
        out.par_chunks_mut(TASK_POINTS)
            .zip(points.par_chunks(TASK_POINTS))
            .enumerate()
            .try_for_each(|(task, (slots, chunk))| {
                let mut cursor = self.trajectory.cursor();
                for (k, (slot, p)) in slots.iter_mut().zip(chunk).enumerate() {
                    *slot = self
                        .invert_point(&mut cursor, p)
                        .map_err(|why| InvertFailure {
                            index: task * TASK_POINTS + k,
                            time_s: p.time_s,
                            in_gap: why == Lookup::InGap,
                        })?;
                }
                Ok(())
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::crs::{Crs, EpsgCode};
    use crate::georef::Calibration;
    use crate::trajectory::{Trajectory, TrajectorySample};

    fn trajectory() -> Trajectory {
        // a line flown north-east at 60 m/s and 3000 m, rolling and yawing a little, 200 Hz
        let samples = (0..2000)
            .map(|i| {
                let t = 100_000.0 + i as f64 * 0.005;
                let s = t - 100_000.0;
                TrajectorySample {
                    time_s: t,
                    lat_rad: (30.0f64 + s * 60.0 * 0.7 / 111_000.0).to_radians(),
                    lon_rad: (114.0f64 + s * 60.0 * 0.7 / 96_000.0).to_radians(),
                    h_m: 3000.0 + (s * 0.3).sin() * 5.0,
                    roll_rad: (2.0f64 * (s * 0.9).sin()).to_radians(),
                    pitch_rad: (1.5f64 + 0.5 * (s * 0.4).cos()).to_radians(),
                    heading_rad: (45.0f64 + 3.0 * (s * 0.2).sin()).to_radians(),
                }
            })
            .collect();
        Trajectory::new(samples).unwrap_or_else(|e| panic!("{e}"))
    }

    fn calibration(roll_deg: f64, pitch_deg: f64, heading_deg: f64) -> Calibration {
        Calibration {
            boresight_roll_rad: roll_deg.to_radians(),
            boresight_pitch_rad: pitch_deg.to_radians(),
            boresight_heading_rad: heading_deg.to_radians(),
            lever_arm_body_m: Vec3::new(0.12, -0.35, 0.21),
            range_offset_m: 0.04,
            scan_angle_scale: 1.0002,
            scan_angle_offset_rad: 0.0003,
            time_offset_s: 0.0011,
        }
    }

    fn pulses() -> Vec<Pulse> {
        (0..5000)
            .map(|k| {
                let t = 100_001.0 + k as f64 * 0.001;
                let phase = (k as f64 * 0.37).sin();
                Pulse {
                    time_s: t,
                    range_m: 3100.0 + 400.0 * phase.abs(),
                    scan_angle_rad: (0.5 * phase) as f32,
                    along_angle_rad: if k % 3 == 0 { 0.01 } else { 0.0 },
                    intensity: k as u16,
                    return_number: 1,
                    number_of_returns: 1 + (k % 2) as u8,
                    flags: 0,
                }
            })
            .collect()
    }

    fn delivered(g: &Georeferencer, pulses: &[Pulse]) -> Vec<DeliveredPoint> {
        pulses
            .iter()
            .map(|p| DeliveredPoint {
                ecef_m: g
                    .georeference_ecef(p)
                    .unwrap_or_else(|_| panic!("pulse at {} s", p.time_s))
                    .0,
                time_s: p.time_s + g.calibration().time_offset_s,
                intensity: p.intensity,
                return_number: p.return_number,
                number_of_returns: p.number_of_returns,
            })
            .collect()
    }

    #[test]
    fn inverting_a_georeferenced_pulse_gives_back_its_measurement() {
        let traj = trajectory();
        let crs = Crs::from_epsg(EpsgCode(32650)).unwrap_or_else(|e| panic!("{e}"));
        let g = Georeferencer::new(&traj, calibration(-2.4, 2.205, 3.2), &crs);
        let pulses = pulses();
        let points = delivered(&g, &pulses);
        let mut back = Vec::new();
        g.invert_chunk_parallel(&points, &mut back)
            .unwrap_or_else(|f| panic!("{f:?}"));
        assert_eq!(back.len(), pulses.len());
        for (a, b) in pulses.iter().zip(&back) {
            assert!((a.time_s - b.time_s).abs() < 1e-9);
            assert!(
                (a.range_m - b.range_m).abs() < 1e-6,
                "{} {}",
                a.range_m,
                b.range_m
            );
            assert!((a.scan_angle_rad - b.scan_angle_rad).abs() < 2e-7);
            assert!((a.along_angle_rad - b.along_angle_rad).abs() < 2e-7);
            assert_eq!(
                (a.intensity, a.number_of_returns),
                (b.intensity, b.number_of_returns)
            );
        }
    }

    #[test]
    fn a_pulse_inverted_with_one_calibration_lands_where_another_would_put_it() {
        let traj = trajectory();
        let crs = Crs::from_epsg(EpsgCode(32650)).unwrap_or_else(|e| panic!("{e}"));
        let truth = Georeferencer::new(&traj, calibration(-2.4, 2.205, 3.2), &crs);
        let operator = Georeferencer::new(&traj, calibration(0.0, 0.0, 0.0), &crs);
        let pulses = pulses();
        // the vendor's points, made with the operator's (wrong) calibration
        let vendor = delivered(&operator, &pulses);
        let mut inverted = Vec::new();
        operator
            .invert_chunk_parallel(&vendor, &mut inverted)
            .unwrap_or_else(|f| panic!("{f:?}"));
        for (p, q) in pulses.iter().zip(&inverted) {
            let want = truth
                .georeference_ecef(p)
                .unwrap_or_else(|_| panic!("truth"));
            let got = truth
                .georeference_ecef(q)
                .unwrap_or_else(|_| panic!("inverted"));
            // f32 scan angles: 3e-8 rad at 3.5 km
            assert!(
                (want.0 - got.0).norm() < 5e-4,
                "{}",
                (want.0 - got.0).norm()
            );
        }
    }

    #[test]
    fn a_point_outside_the_trajectory_is_refused_with_its_index() {
        let traj = trajectory();
        let crs = Crs::from_epsg(EpsgCode(32650)).unwrap_or_else(|e| panic!("{e}"));
        let g = Georeferencer::new(&traj, calibration(0.0, 0.0, 0.0), &crs);
        let mut points = delivered(&g, &pulses()[..100]);
        points[42].time_s = 99_000.0;
        let mut out = Vec::new();
        let failure = g.invert_chunk_parallel(&points, &mut out).err();
        assert_eq!(
            failure,
            Some(InvertFailure {
                index: 42,
                time_s: 99_000.0,
                in_gap: false
            })
        );
    }
}
