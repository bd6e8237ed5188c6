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
use crate::trajectory::{Cursor, Lookup};
use nalgebra::Vector3;
use rayon::prelude::*;

/// A delivered point: ECEF position (m) and attributes, its time the corrected time in the
/// trajectory's time base (GPS seconds of week).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeliveredPoint {
    pub ecef_m: Vector3<f64>,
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
        let sin_psi = (v_s.x / length_m).clamp(-1.0, 1.0);
        // line scanners: psi is 0 to rounding; asin's series to x^3 is exact to 1e-16 there
        let along_angle_rad = if sin_psi.abs() < 1e-3 {
            sin_psi + sin_psi * sin_psi * sin_psi / 6.0
        } else {
            sin_psi.asin()
        };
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

impl Georeferencer<'_> {
    /// Whether points made with this georeferencer's calibration can be georeferenced with
    /// `target`'s in one pass ([`Georeferencer::regeoreference_parallel`]): the same time
    /// offset (so the same pose) and the same scan-angle terms (so the same beam direction in
    /// the scanner frame).
    pub fn fuses_with(&self, target: &Georeferencer<'_>) -> bool {
        let (a, b) = (&self.calibration, &target.calibration);
        a.time_offset_s == b.time_offset_s
            && a.scan_angle_scale == b.scan_angle_scale
            && a.scan_angle_offset_rad == b.scan_angle_offset_rad
    }

    /// Delivered points made with this georeferencer's calibration, georeferenced again with
    /// `target`'s (same trajectory; [`Georeferencer::fuses_with`] must hold), into `out` (one
    /// point each, in order, projected into `target`'s CRS, with the new scan angle).
    ///
    /// One pass per point: the pose is interpolated once, the measurement recovered as the
    /// unit beam `u_s = v_s / |v_s|` and the range `|v_s| - rho0` (no angle is formed, since the
    /// scan-angle terms are the same), and the forward equation applied with `target`'s
    /// boresight, lever arm and range offset: the same numbers as [`Self::invert_chunk_parallel`]
    /// followed by [`Georeferencer::run_chunk_parallel`], at a third of the cost.
    pub fn regeoreference_parallel(
        &self,
        target: &Georeferencer<'_>,
        points: &[DeliveredPoint],
        out: &mut Vec<super::GeorefPoint>,
    ) -> Result<(), InvertFailure> {
        out.clear();
        out.resize(points.len(), super::GeorefPoint::default());
        out.par_chunks_mut(TASK_POINTS)
            .zip(points.par_chunks(TASK_POINTS))
            .enumerate()
            .try_for_each(|(task, (slots, chunk))| {
                self.regeoreference_range(target, chunk, slots, task * TASK_POINTS)
            })
    }

    fn regeoreference_range(
        &self,
        target: &Georeferencer<'_>,
        points: &[DeliveredPoint],
        out: &mut [super::GeorefPoint],
        first_index: usize,
    ) -> Result<(), InvertFailure> {
        let (src, dst) = (&self.calibration, &target.calibration);
        let body_to_scanner_src = self.scanner_to_body.transpose();
        let range_change_m = dst.range_offset_m - src.range_offset_m;
        let traj = self.trajectory;
        let mut cursor = traj.cursor();
        let mut block = [(0.0f64, 0.0f64, 0.0f64); super::PROJECT_BLOCK];
        let mut start = 0usize;
        let mut skips = super::SkipCounts::default();
        let fail = |k: usize, p: &DeliveredPoint, in_gap: bool| InvertFailure {
            index: first_index + k,
            time_s: p.time_s,
            in_gap,
        };
        for (k, p) in points.iter().enumerate() {
            let (index, fraction) = match cursor.lookup(p.time_s) {
                Lookup::Inside { index, fraction } => (index, fraction),
                other => return Err(fail(k, p, other == Lookup::InGap)),
            };
            let step = traj.interval_step(index, fraction);
            let position = traj.position_at(index, fraction);
            let record_to_ecef = traj.record_body_to_ecef(index);
            let in_record = record_to_ecef.transpose() * (p.ecef_m - position);
            let v_s =
                body_to_scanner_src * (step.apply_transpose(in_record) - src.lever_arm_body_m);
            let length_m = v_s.norm();
            if !length_m.is_finite() || length_m == 0.0 {
                return Err(fail(k, p, false));
            }
            let beam_body = target.scanner_to_body * (v_s * (1.0 / length_m));
            let in_body = dst.lever_arm_body_m + beam_body * (length_m + range_change_m);
            let x = position + *record_to_ecef * step.apply(in_body);
            let down_body = step.apply_transpose(traj.down_body(index));
            out[k] = super::GeorefPoint {
                time_s: p.time_s,
                intensity: p.intensity,
                return_number: p.return_number,
                number_of_returns: p.number_of_returns,
                scan_angle_deg: super::atan2_approx(beam_body.y, beam_body.dot(&down_body))
                    .to_degrees() as f32,
                ..Default::default()
            };
            block[k - start] = (x.x, x.y, x.z);
            if k - start + 1 == super::PROJECT_BLOCK || k + 1 == points.len() {
                let n = k - start + 1;
                if target.project_block(&mut block[..n], &mut out[start..=k], &mut skips) != n {
                    // a point the CRS cannot take: name the first of the block
                    return Err(fail(start, &points[start], false));
                }
                start = k + 1;
            }
        }
        Ok(())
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
            lever_arm_body_m: Vector3::new(0.12, -0.35, 0.21),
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
    fn the_one_pass_regeoreferencing_gives_the_points_of_inverting_then_georeferencing() {
        let traj = trajectory();
        let crs = Crs::from_epsg(EpsgCode(32650)).unwrap_or_else(|e| panic!("{e}"));
        let truth = Georeferencer::new(&traj, calibration(-2.4, 2.205, 3.2), &crs);
        let mut wrong = calibration(0.0, 0.0, 0.0);
        wrong.lever_arm_body_m = Vector3::new(0.3, 0.1, -0.2);
        wrong.range_offset_m = -0.07;
        let operator = Georeferencer::new(&traj, wrong, &crs);
        assert!(operator.fuses_with(&truth));
        let pulses = pulses();
        let vendor = delivered(&operator, &pulses);
        let mut fused = Vec::new();
        operator
            .regeoreference_parallel(&truth, &vendor, &mut fused)
            .unwrap_or_else(|f| panic!("{f:?}"));
        let mut inverted = Vec::new();
        operator
            .invert_chunk_parallel(&vendor, &mut inverted)
            .unwrap_or_else(|f| panic!("{f:?}"));
        let mut two_pass = Vec::new();
        truth.run_chunk_parallel(&inverted, None, &mut two_pass);
        assert_eq!(fused.len(), two_pass.len());
        for (a, b) in fused.iter().zip(&two_pass) {
            let d = ((a.easting_m - b.easting_m).powi(2)
                + (a.northing_m - b.northing_m).powi(2)
                + (a.h_m - b.h_m).powi(2))
            .sqrt();
            // the two-pass path carries the scan angle in f32 (1e-7 rad at 3.5 km: 0.3 mm)
            assert!(d < 5e-4, "{d} m");
            assert!((a.scan_angle_deg - b.scan_angle_deg).abs() < 1e-3);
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
