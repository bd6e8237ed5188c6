//! Total propagated uncertainty (TPU): the sensor's error budget carried through the lidar
//! equation by its Jacobian, per point.
//!
//! In the local level frame (NED) at the IMU, with `s_b = a_b + R_b_s rho' u_s(theta', psi)` the
//! scanner-to-point vector in the body frame (`rho' = rho + rho0`, `theta' = k theta + theta0`):
//!
//! ```text
//! X_n = P_n + R_n_b s_b,   R_n_b = Rz(h) Ry(p) Rx(r),   R_b_s = Rz(dh) Ry(dp) Rx(dr)
//! ```
//!
//! The columns of the Jacobian (`e_x, e_y, e_z` the unit axes, `q = rho' u_s`):
//!
//! | input | sigma from | dX_n / d(input) |
//! |---|---|---|
//! | P_N, P_E | `gnss_horizontal_m` per axis (or SMRMSG north/east) | `e_N`, `e_E` |
//! | P_D | `gnss_vertical_m` (or SMRMSG down) | `e_D` |
//! | roll r | `roll_pitch_deg` (or SMRMSG roll) | `R_n_b (e_x x s_b)` |
//! | pitch p | `roll_pitch_deg` (or SMRMSG pitch) | `Rz Ry (e_y x (Rx s_b))` |
//! | heading h | `heading_deg` (or SMRMSG heading) | `e_z x (R_n_b s_b)` |
//! | boresight dr | `boresight_deg` (or the calibration's sigma) | `R_n_b R_b_s (e_x x q)` |
//! | boresight dp | same | `R_n_b Rz(dh) Ry(dp) (e_y x (Rx(dr) q))` |
//! | boresight dh | same | `R_n_b (e_z x (R_b_s q))` |
//! | range rho | `range_m` | `R_n_b R_b_s u_s` |
//! | scan angle theta | `scan_angle_deg` | `k R_n_b R_b_s rho' du/dtheta'` |
//! | beam divergence, across and along | `beam_divergence_mrad / 4` each (Glennie 2007) | `R_n_b R_b_s rho' du/dtheta'`, `R_n_b R_b_s rho' du/dpsi` |
//!
//! with `du/dtheta' = [0, cos psi cos theta', -cos psi sin theta']` and
//! `du/dpsi = [cos psi, -sin psi sin theta', -sin psi cos theta']`. The inputs are independent, so
//! `Sigma_X = sum_k sigma_k^2 J_k J_k^T`. The report gives the horizontal sigma
//! `sqrt(Sigma_NN + Sigma_EE)` (the radial one, as ASPRS's RMSEr) and the vertical sigma
//! `sqrt(Sigma_DD)`. The attitude angles come from the interpolated pose, the local level frame is
//! that of the IMU (the difference to the point's is below 0.02 deg for 2 km of offset).

use crate::formats::sensor::ErrorBudget;
use crate::formats::smrmsg::SmrmsgRecord;
use crate::georef::Calibration;
use crate::linalg::{rot_x, rot_y, rot_z};
use nalgebra::{Rotation3, Vector3};
use serde::Serialize;

/// One-sigma input uncertainties in the equation's units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TpuSigmas {
    pub north_m: f64,
    pub east_m: f64,
    pub down_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub heading_rad: f64,
    pub boresight_rad: [f64; 3],
    pub range_m: f64,
    pub scan_angle_rad: f64,
    /// Beam divergence as an angular uncertainty across and along (rad): a quarter of the full
    /// divergence angle.
    pub divergence_rad: f64,
}

impl TpuSigmas {
    /// From the error budget; `boresight_sigma_deg` (the calibration's) replaces the budget's
    /// boresight sigma when given.
    pub fn from_budget(b: &ErrorBudget, boresight_sigma_deg: Option<[f64; 3]>) -> TpuSigmas {
        TpuSigmas {
            north_m: b.gnss_horizontal_m,
            east_m: b.gnss_horizontal_m,
            down_m: b.gnss_vertical_m,
            roll_rad: b.roll_pitch_deg.to_radians(),
            pitch_rad: b.roll_pitch_deg.to_radians(),
            heading_rad: b.heading_deg.to_radians(),
            boresight_rad: boresight_sigma_deg
                .map(|s| s.map(f64::to_radians))
                .unwrap_or([b.boresight_deg.to_radians(); 3]),
            range_m: b.range_m,
            scan_angle_rad: b.scan_angle_deg.to_radians(),
            divergence_rad: 0.25 * b.beam_divergence_mrad * 1e-3,
        }
    }

    /// The same with the trajectory's sigmas of an SMRMSG record.
    pub fn with_smrmsg(mut self, r: &SmrmsgRecord) -> TpuSigmas {
        self.north_m = r.north_sigma_m;
        self.east_m = r.east_sigma_m;
        self.down_m = r.down_sigma_m;
        [self.roll_rad, self.pitch_rad, self.heading_rad] = r.attitude_sigmas_rad();
        self
    }
}

/// SMRMSG records by time, interpolated linearly (held at the ends).
#[derive(Clone, Debug, Default)]
pub struct SmrmsgTable {
    records: Vec<SmrmsgRecord>,
}

impl SmrmsgTable {
    /// Records in increasing time (as the reader guarantees).
    pub fn new(records: Vec<SmrmsgRecord>) -> Self {
        SmrmsgTable { records }
    }
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }
    pub fn at(&self, time_s: f64) -> Option<SmrmsgRecord> {
        let r = &self.records;
        let first = r.first()?;
        let last = r.last()?;
        if time_s <= first.time_s {
            return Some(*first);
        }
        if time_s >= last.time_s {
            return Some(*last);
        }
        let k = r.partition_point(|x| x.time_s <= time_s).max(1);
        let (a, b) = (&r[k - 1], &r[k]);
        let f = (time_s - a.time_s) / (b.time_s - a.time_s);
        let va = a.to_array();
        let vb = b.to_array();
        let mut v = [0.0; 10];
        for i in 0..10 {
            v[i] = va[i] + f * (vb[i] - va[i]);
        }
        Some(SmrmsgRecord::from_array(v))
    }
}

/// The Jacobian columns of one measurement (see the module docs), NED (m per input unit), in the
/// order N, E, D, roll, pitch, heading, boresight roll, pitch, heading, range, scan angle,
/// divergence across, divergence along.
pub fn jacobian_ned(
    body_to_ned: &Rotation3<f64>,
    calibration: &Calibration,
    range_m: f64,
    scan_angle_rad: f64,
    along_angle_rad: f64,
) -> [Vector3<f64>; 13] {
    // roll, pitch, heading of R_n_b = Rz(h) Ry(p) Rx(r)
    let (r, p, h) = body_to_ned.euler_angles();
    let (rx, ry, rz) = (rot_x(r), rot_y(p), rot_z(h));
    let c = calibration;
    let (bx, by, bz) = (
        rot_x(c.boresight_roll_rad),
        rot_y(c.boresight_pitch_rad),
        rot_z(c.boresight_heading_rad),
    );
    let scanner_to_body = bz * by * bx;
    let theta = c.scan_angle_scale * scan_angle_rad + c.scan_angle_offset_rad;
    let psi = along_angle_rad;
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = psi.sin_cos();
    let u = Vector3::new(sp, cp * st, cp * ct);
    let du_dtheta = Vector3::new(0.0, cp * ct, -cp * st);
    let du_dpsi = Vector3::new(cp, -sp * st, -sp * ct);
    let rho = range_m + c.range_offset_m;
    let q = u * rho;
    let s_b = c.lever_arm_body_m + scanner_to_body * q;
    let ex = Vector3::new(1.0, 0.0, 0.0);
    let ey = Vector3::new(0.0, 1.0, 0.0);
    let ez = Vector3::new(0.0, 0.0, 1.0);
    let b2n = *body_to_ned;
    let s2n = b2n * scanner_to_body;
    [
        ex,
        ey,
        ez,
        b2n * ex.cross(&s_b),
        rz * ry * ey.cross(&(rx * s_b)),
        ez.cross(&(b2n * s_b)),
        s2n * ex.cross(&q),
        b2n * bz * by * ey.cross(&(bx * q)),
        b2n * ez.cross(&(scanner_to_body * q)),
        s2n * u,
        s2n * du_dtheta * (rho * c.scan_angle_scale),
        s2n * du_dtheta * rho,
        s2n * du_dpsi * rho,
    ]
}

/// The covariance of the point (NED, m^2).
pub fn covariance_ned(jacobian: &[Vector3<f64>; 13], s: &TpuSigmas) -> [[f64; 3]; 3] {
    let sig = [
        s.north_m,
        s.east_m,
        s.down_m,
        s.roll_rad,
        s.pitch_rad,
        s.heading_rad,
        s.boresight_rad[0],
        s.boresight_rad[1],
        s.boresight_rad[2],
        s.range_m,
        s.scan_angle_rad,
        s.divergence_rad,
        s.divergence_rad,
    ];
    let mut c = [[0.0; 3]; 3];
    for (j, sg) in jacobian.iter().zip(sig) {
        let v = j;
        let w = sg * sg;
        for a in 0..3 {
            for b in 0..3 {
                c[a][b] += w * v[a] * v[b];
            }
        }
    }
    c
}

/// Horizontal (radial) and vertical sigma (m) of a covariance.
pub fn horizontal_vertical_sigma_m(c: &[[f64; 3]; 3]) -> (f64, f64) {
    ((c[0][0] + c[1][1]).sqrt(), c[2][2].sqrt())
}

/// Sigmas of one measurement (m): horizontal and vertical.
pub fn point_sigma_m(
    body_to_ned: &Rotation3<f64>,
    calibration: &Calibration,
    range_m: f64,
    scan_angle_rad: f64,
    along_angle_rad: f64,
    sigmas: &TpuSigmas,
) -> (f64, f64) {
    let j = jacobian_ned(
        body_to_ned,
        calibration,
        range_m,
        scan_angle_rad,
        along_angle_rad,
    );
    horizontal_vertical_sigma_m(&covariance_ned(&j, sigmas))
}

/// Width of the scan angle bins of the summary (deg).
pub const SCAN_BIN_DEG: f64 = 2.0;

/// Mean sigmas per scan angle bin of one strip.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct TpuCurve {
    pub strip: String,
    /// Mean flying height above the ground of the strip (m).
    pub flying_height_m: f64,
    /// Bin centres (deg of the scanner's angle theta').
    pub scan_angle_deg: Vec<f64>,
    pub sigma_horizontal_m: Vec<f64>,
    pub sigma_vertical_m: Vec<f64>,
    pub points: Vec<u64>,
}

/// Accumulates sigmas per scan angle bin.
#[derive(Clone, Debug, Default)]
pub struct TpuBins {
    /// bin index -> (n, sum sigma_h^2, sum sigma_v^2)
    bins: std::collections::BTreeMap<i32, (u64, f64, f64)>,
    pub points: u64,
    pub sum_h2: f64,
    pub sum_v2: f64,
    pub max_h_m: f64,
    pub max_v_m: f64,
}

impl TpuBins {
    pub fn add(&mut self, scan_angle_deg: f64, sigma_h_m: f64, sigma_v_m: f64) {
        let k = (scan_angle_deg / SCAN_BIN_DEG).floor() as i32;
        let e = self.bins.entry(k).or_default();
        e.0 += 1;
        e.1 += sigma_h_m * sigma_h_m;
        e.2 += sigma_v_m * sigma_v_m;
        self.points += 1;
        self.sum_h2 += sigma_h_m * sigma_h_m;
        self.sum_v2 += sigma_v_m * sigma_v_m;
        self.max_h_m = self.max_h_m.max(sigma_h_m);
        self.max_v_m = self.max_v_m.max(sigma_v_m);
    }

    /// RMS sigmas per bin (the sigma a pooled error of the bin has).
    pub fn curve(&self, strip: &str, flying_height_m: f64) -> TpuCurve {
        let mut c = TpuCurve {
            strip: strip.to_string(),
            flying_height_m,
            ..TpuCurve::default()
        };
        for (&k, &(n, h2, v2)) in &self.bins {
            if n == 0 {
                continue;
            }
            c.scan_angle_deg.push((f64::from(k) + 0.5) * SCAN_BIN_DEG);
            c.sigma_horizontal_m.push((h2 / n as f64).sqrt());
            c.sigma_vertical_m.push((v2 / n as f64).sqrt());
            c.points.push(n);
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lidar equation in NED, written out from the inputs, for finite differences.
    fn point_ned(x: &[f64; 13], cal: &Calibration, att: (f64, f64, f64)) -> Vector3<f64> {
        let b2n = Rotation3::from_euler_angles(att.0 + x[3], att.1 + x[4], att.2 + x[5]);
        let s2b = Rotation3::from_euler_angles(
            cal.boresight_roll_rad + x[6],
            cal.boresight_pitch_rad + x[7],
            cal.boresight_heading_rad + x[8],
        );
        let rho = 100.0 + x[9] + cal.range_offset_m;
        let theta = cal.scan_angle_scale * (0.4 + x[10]) + cal.scan_angle_offset_rad + x[11];
        let psi = 0.02 + x[12];
        let u = Vector3::new(psi.sin(), psi.cos() * theta.sin(), psi.cos() * theta.cos());
        Vector3::new(x[0], x[1], x[2]) + b2n * (cal.lever_arm_body_m + s2b * u * rho)
    }

    #[test]
    fn every_jacobian_column_matches_finite_differences() {
        let cal = Calibration {
            boresight_roll_rad: 0.02,
            boresight_pitch_rad: -0.03,
            boresight_heading_rad: 0.05,
            lever_arm_body_m: Vector3::new(0.1, -0.3, 0.2),
            range_offset_m: 0.05,
            scan_angle_scale: 1.01,
            scan_angle_offset_rad: 0.001,
            time_offset_s: 0.0,
        };
        let att = (0.05, -0.04, 2.5);
        let b2n = Rotation3::from_euler_angles(att.0, att.1, att.2);
        let j = jacobian_ned(&b2n, &cal, 100.0, 0.4, 0.02);
        let h = 1e-6;
        for k in 0..13 {
            let mut xp = [0.0; 13];
            let mut xm = [0.0; 13];
            xp[k] = h;
            xm[k] = -h;
            let fd = (point_ned(&xp, &cal, att) - point_ned(&xm, &cal, att)) * (0.5 / h);
            let err = (fd - j[k]).norm();
            assert!(
                err < 1e-5 * (1.0 + fd.norm()),
                "column {k}: {:?} vs {:?}",
                j[k],
                fd
            );
        }
    }

    #[test]
    fn a_range_only_budget_at_nadir_is_vertical_only() {
        let b = ErrorBudget {
            range_m: 0.02,
            scan_angle_deg: 0.0,
            gnss_horizontal_m: 0.0,
            gnss_vertical_m: 0.0,
            roll_pitch_deg: 0.0,
            heading_deg: 0.0,
            boresight_deg: 0.0,
            beam_divergence_mrad: 0.0,
        };
        let s = TpuSigmas::from_budget(&b, None);
        let (h, v) = point_sigma_m(
            &Rotation3::identity(),
            &Calibration::default(),
            500.0,
            0.0,
            0.0,
            &s,
        );
        assert!(h < 1e-12 && (v - 0.02).abs() < 1e-12);
    }

    #[test]
    fn euler_angles_round_trip() {
        let m = Rotation3::<f64>::from_euler_angles(0.1, -0.2, 3.0);
        let (r, p, h) = m.euler_angles();
        assert!((r - 0.1).abs() < 1e-12 && (p + 0.2).abs() < 1e-12 && (h - 3.0).abs() < 1e-12);
    }

    #[test]
    fn smrmsg_sigmas_interpolate_between_records() {
        let mut a = SmrmsgRecord::default();
        let mut b = SmrmsgRecord::default();
        a.time_s = 10.0;
        b.time_s = 11.0;
        a.north_sigma_m = 0.02;
        b.north_sigma_m = 0.04;
        let t = SmrmsgTable::new(vec![a, b]);
        let r = t.at(10.25).unwrap_or_default();
        assert!((r.north_sigma_m - 0.025).abs() < 1e-12);
        assert_eq!(t.at(20.0).map(|r| r.north_sigma_m), Some(0.04));
    }
}
