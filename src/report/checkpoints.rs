//! Absolute vertical accuracy against surveyed check points.
//!
//! For each check point `(x, y, z)` (output CRS, ellipsoidal height), the lidar surface height
//! at `(x, y)` is the height of a least-squares plane through the points of all strips within a
//! radius of the check point: the smallest radius of [`RADII_M`] holding at least
//! [`MIN_SURFACE_POINTS`] points. `dz = z_surface - z_check`. Then
//!
//! - RMSEz `= sqrt(mean dz^2)`, mean, standard deviation (`n - 1`), largest `|dz|`;
//! - NVA at 95 % confidence `= 1.96 RMSEz` (ASPRS Positional Accuracy Standards, 2014, and the
//!   NSSDA), valid for errors that are normal and unbiased;
//! - the ASPRS Positional Accuracy Standards, Edition 2 (2023) statement: the accuracy class is the
//!   RMSEv itself (rounded up to the centimetre), with the check points' own accuracy added in
//!   quadrature when given (`RMSEv = sqrt(RMSEv_data^2 + RMSEv_checkpoints^2)`), and at least 30
//!   check points ([`ASPRS_2023_MIN_CHECK_POINTS`]); fewer raise a warning.

use super::interswath::{DiffStats, LimitVerdict};
use super::surface::{PlaneFit, PlaneMoments};
use crate::formats::checkpoints::CheckPoint;
use serde::Serialize;
use std::collections::HashMap;

/// Neighbourhood radii tried, smallest first (m).
pub const RADII_M: [f64; 5] = [1.0, 2.0, 4.0, 8.0, 16.0];
/// Points a surface needs.
pub const MIN_SURFACE_POINTS: u32 = 10;
/// ASPRS 2023 (Edition 2): the minimum number of check points for a vertical accuracy test.
pub const ASPRS_2023_MIN_CHECK_POINTS: usize = 30;
/// NSSDA / ASPRS 2014: vertical accuracy at 95 % confidence = 1.96 RMSEz (normal errors).
pub const NVA_95_FACTOR: f64 = 1.96;
/// USGS LBS absolute vertical accuracy, non-vegetated RMSEz limits (m), by quality level.
pub const LBS_NVA_RMSEZ_M: [(&str, f64); 4] =
    [("QL0", 0.05), ("QL1", 0.10), ("QL2", 0.10), ("QL3", 0.20)];

/// Sums of the points near every check point, filled as the points stream by.
#[derive(Clone, Debug)]
pub struct CheckpointAccumulator {
    points: Vec<CheckPoint>,
    /// Per check point, per radius.
    moments: Vec<[PlaneMoments; RADII_M.len()]>,
    /// Check points by cell of the largest radius.
    index: HashMap<(i64, i64), Vec<usize>>,
}

impl CheckpointAccumulator {
    pub fn new(points: Vec<CheckPoint>) -> Self {
        let r = RADII_M[RADII_M.len() - 1];
        let mut index: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
        for (i, p) in points.iter().enumerate() {
            let (ci, cj) = ((p.x_m / r).floor() as i64, (p.y_m / r).floor() as i64);
            for di in -1..=1 {
                for dj in -1..=1 {
                    index.entry((ci + di, cj + dj)).or_default().push(i);
                }
            }
        }
        CheckpointAccumulator {
            moments: vec![[PlaneMoments::default(); RADII_M.len()]; points.len()],
            points,
            index,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    #[inline]
    pub fn add(&mut self, easting_m: f64, northing_m: f64, h_m: f64) {
        let r = RADII_M[RADII_M.len() - 1];
        let key = (
            (easting_m / r).floor() as i64,
            (northing_m / r).floor() as i64,
        );
        let Some(list) = self.index.get(&key) else {
            return;
        };
        for &i in list {
            let p = &self.points[i];
            let (dx, dy) = (easting_m - p.x_m, northing_m - p.y_m);
            let d2 = dx * dx + dy * dy;
            for (k, radius) in RADII_M.iter().enumerate() {
                if d2 <= radius * radius {
                    self.moments[i][k].add(dx, dy, h_m);
                }
            }
        }
    }

    /// The per-point results and the statistics.
    pub fn finish(&self, checkpoint_sigma_m: f64) -> CheckpointReport {
        let mut rows = Vec::with_capacity(self.points.len());
        for (p, m) in self.points.iter().zip(&self.moments) {
            let chosen: Option<(f64, PlaneFit)> = RADII_M
                .iter()
                .zip(m.iter())
                .filter(|(_, m)| m.n >= MIN_SURFACE_POINTS)
                .find_map(|(r, m)| m.fit().map(|f| (*r, f)));
            rows.push(match chosen {
                Some((radius_m, f)) => CheckpointRow {
                    id: p.id.clone(),
                    x_m: p.x_m,
                    y_m: p.y_m,
                    z_m: p.z_m,
                    surface_z_m: Some(f.z0_m),
                    dz_m: Some(f.z0_m - p.z_m),
                    points: f.n,
                    radius_m: Some(radius_m),
                    roughness_m: Some(f.roughness_m),
                },
                None => CheckpointRow {
                    id: p.id.clone(),
                    x_m: p.x_m,
                    y_m: p.y_m,
                    z_m: p.z_m,
                    surface_z_m: None,
                    dz_m: None,
                    points: m[RADII_M.len() - 1].n,
                    radius_m: None,
                    roughness_m: None,
                },
            });
        }
        summarize(rows, checkpoint_sigma_m)
    }
}

/// One check point's row of the table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckpointRow {
    pub id: String,
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
    /// Lidar surface height at the point; absent when too few points are near it.
    pub surface_z_m: Option<f64>,
    pub dz_m: Option<f64>,
    pub points: u32,
    pub radius_m: Option<f64>,
    pub roughness_m: Option<f64>,
}

/// The ASPRS 2023 (Edition 2) statement.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Asprs2023 {
    /// RMSEv including the check points' own accuracy (m).
    pub rmse_v_m: f64,
    /// The vertical accuracy class met: RMSEv rounded up to the centimetre (cm).
    pub accuracy_class_cm: f64,
    pub check_points_used: usize,
    pub minimum_check_points: usize,
    pub enough_check_points: bool,
    pub statement: String,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckpointReport {
    pub check_points: usize,
    /// Check points with a surface (used in the statistics).
    pub used: usize,
    pub stats: DiffStats,
    pub rmse_z_m: f64,
    /// ASPRS 2014 / NSSDA NVA at 95 % confidence: 1.96 RMSEz (m).
    pub nva_95_m: f64,
    /// The check points' own vertical accuracy (1 sigma, m), added in quadrature for ASPRS 2023.
    pub checkpoint_sigma_m: f64,
    pub asprs_2023: Asprs2023,
    pub usgs_lbs_nva: Vec<LimitVerdict>,
    pub warnings: Vec<String>,
    pub rows: Vec<CheckpointRow>,
}

/// Statistics and statements of a check point table.
pub fn summarize(rows: Vec<CheckpointRow>, checkpoint_sigma_m: f64) -> CheckpointReport {
    let dz: Vec<f64> = rows.iter().filter_map(|r| r.dz_m).collect();
    let stats = DiffStats::from_values(&dz);
    let rmse = stats.rms_m;
    let rmse_v = rmse.hypot(checkpoint_sigma_m);
    let class_cm = (rmse_v * 100.0 - 1e-9).ceil().max(1.0);
    let mut warnings = Vec::new();
    let missing = rows.len() - dz.len();
    if missing > 0 {
        warnings.push(format!(
            "{missing} check point(s) have fewer than {MIN_SURFACE_POINTS} lidar points within {} m and are not used",
            RADII_M[RADII_M.len() - 1]
        ));
    }
    let enough = dz.len() >= ASPRS_2023_MIN_CHECK_POINTS;
    if !enough {
        warnings.push(format!(
            "{} check points used; ASPRS Positional Accuracy Standards Edition 2 (2023) require at least {ASPRS_2023_MIN_CHECK_POINTS} for a vertical accuracy test",
            dz.len()
        ));
    }
    let statement = format!(
        "This data set was tested to meet ASPRS Positional Accuracy Standards for Digital Geospatial Data, Edition 2 (2023) for a {class_cm:.0} (cm) RMSEV Vertical Accuracy Class. Actual positional accuracy was found to be RMSEV = {:.1} cm{}.",
        rmse_v * 100.0,
        if enough {
            String::new()
        } else {
            format!(
                " (from {} check points, fewer than the {ASPRS_2023_MIN_CHECK_POINTS} the standard requires)",
                dz.len()
            )
        }
    );
    CheckpointReport {
        check_points: rows.len(),
        used: dz.len(),
        stats,
        rmse_z_m: rmse,
        nva_95_m: NVA_95_FACTOR * rmse,
        checkpoint_sigma_m,
        asprs_2023: Asprs2023 {
            rmse_v_m: rmse_v,
            accuracy_class_cm: class_cm,
            check_points_used: dz.len(),
            minimum_check_points: ASPRS_2023_MIN_CHECK_POINTS,
            enough_check_points: enough,
            statement,
        },
        usgs_lbs_nva: super::interswath::verdicts(
            &LBS_NVA_RMSEZ_M,
            rmse,
            "USGS Lidar Base Specification, absolute vertical accuracy (NVA RMSEz)",
        ),
        warnings,
        rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_surface_5_cm_above_every_check_point_gives_rmsez_5_cm_and_a_warning_under_30() {
        let cps: Vec<CheckPoint> = (0..5)
            .map(|i| CheckPoint {
                id: format!("cp{i}"),
                x_m: 100.0 * i as f64,
                y_m: 50.0,
                z_m: 20.0,
            })
            .collect();
        let mut acc = CheckpointAccumulator::new(cps);
        for i in 0..5 {
            for a in 0..20 {
                for b in 0..20 {
                    let (e, n) = (
                        100.0 * i as f64 + a as f64 * 0.2 - 2.0,
                        48.0 + b as f64 * 0.2,
                    );
                    acc.add(e, n, 20.05 + 0.01 * (e - 100.0 * i as f64));
                }
            }
        }
        let r = acc.finish(0.0);
        assert_eq!(r.used, 5);
        assert!((r.rmse_z_m - 0.05).abs() < 1e-9, "{}", r.rmse_z_m);
        assert!((r.nva_95_m - 0.098).abs() < 1e-9);
        assert_eq!(r.asprs_2023.accuracy_class_cm, 5.0);
        assert!(!r.asprs_2023.enough_check_points);
        assert!(r.warnings.iter().any(|w| w.contains("at least 30")));
        assert_eq!(r.rows[0].radius_m, Some(1.0));
    }

    #[test]
    fn the_checkpoints_own_accuracy_adds_in_quadrature() {
        let rows = vec![CheckpointRow {
            id: "a".into(),
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.0,
            surface_z_m: Some(0.03),
            dz_m: Some(0.03),
            points: 10,
            radius_m: Some(1.0),
            roughness_m: Some(0.0),
        }];
        let r = summarize(rows, 0.04);
        assert!((r.asprs_2023.rmse_v_m - 0.05).abs() < 1e-12);
    }
}
