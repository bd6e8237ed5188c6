//! Relative vertical accuracy between strips (interswath), USGS Lidar Base Specification style.
//!
//! Each strip's points are gridded into [`CellGrid`] cells. A cell counts for a strip pair when
//! both strips fit a plane in it with at least `min_points` points, a roughness (plane residual
//! RMS) of at most `max_roughness_m` and a slope of at most `max_slope_deg`: smooth, open ground,
//! where the height difference measures the strips' misfit and not the scene. The difference
//! `dz = z_a - z_b` is taken between the two planes at the mean of the two strips' centroids in the
//! cell. Per pair and over all pairs: RMSDz `sqrt(mean dz^2)`, mean, standard deviation and the
//! largest `|dz|`, judged against the LBS's RMSDz limits ([`LBS_INTERSWATH_RMSDZ_M`]).

use super::surface::{CellGrid, PlaneFit};
use serde::Serialize;

/// USGS Lidar Base Specification (2023 rev. of 2.1 and earlier 1.x/2.x, table "Relative vertical
/// accuracy"): swath overlap difference on smooth surfaces, RMSDz limit (m), by quality level.
pub const LBS_INTERSWATH_RMSDZ_M: [(&str, f64); 4] =
    [("QL0", 0.04), ("QL1", 0.08), ("QL2", 0.08), ("QL3", 0.16)];
/// The same table's swath overlap maximum difference (m), by quality level.
pub const LBS_INTERSWATH_MAX_DIFF_M: [(&str, f64); 4] =
    [("QL0", 0.08), ("QL1", 0.16), ("QL2", 0.16), ("QL3", 0.32)];

/// Which cells are smooth and open.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CellCriteria {
    pub min_points: u32,
    pub max_roughness_m: f64,
    pub max_slope_deg: f64,
}

impl Default for CellCriteria {
    fn default() -> Self {
        CellCriteria {
            min_points: 6,
            max_roughness_m: 0.10,
            max_slope_deg: 10.0,
        }
    }
}

impl CellCriteria {
    pub fn accepts(&self, f: &PlaneFit) -> bool {
        f.n >= self.min_points
            && f.roughness_m <= self.max_roughness_m
            && f.slope_deg() <= self.max_slope_deg
    }
}

/// Statistics of a set of differences (m).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DiffStats {
    pub count: u64,
    pub rms_m: f64,
    pub mean_m: f64,
    pub std_m: f64,
    pub max_abs_m: f64,
}

impl DiffStats {
    pub fn from_values(values: &[f64]) -> DiffStats {
        let n = values.len();
        if n == 0 {
            return DiffStats::default();
        }
        let nf = n as f64;
        let mean = values.iter().sum::<f64>() / nf;
        let ms = values.iter().map(|v| v * v).sum::<f64>() / nf;
        let var = if n > 1 {
            values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (nf - 1.0)
        } else {
            0.0
        };
        DiffStats {
            count: n as u64,
            rms_m: ms.sqrt(),
            mean_m: mean,
            std_m: var.sqrt(),
            max_abs_m: values.iter().fold(0.0, |a, v| f64::max(a, v.abs())),
        }
    }
}

/// One quality level's verdict.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LimitVerdict {
    pub quality_level: String,
    pub limit_m: f64,
    pub value_m: f64,
    pub passes: bool,
    pub standard: String,
}

/// Verdicts of `value_m` against a table of limits.
pub fn verdicts(table: &[(&str, f64)], value_m: f64, standard: &str) -> Vec<LimitVerdict> {
    table
        .iter()
        .map(|&(ql, limit_m)| LimitVerdict {
            quality_level: ql.to_string(),
            limit_m,
            value_m,
            passes: value_m <= limit_m,
            standard: standard.to_string(),
        })
        .collect()
}

/// A cell of a pair's overlap.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct OverlapCell {
    pub easting_m: f64,
    pub northing_m: f64,
    pub dz_m: f64,
    /// Both strips' planes met the criteria (the cell is in the statistics).
    pub smooth: bool,
}

/// One strip pair's overlap.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairOverlap {
    /// Indices into the report's strips (0-based).
    pub strips: [usize; 2],
    pub strip_ids: [String; 2],
    /// Cells with a plane in both strips.
    pub overlap_cells: u64,
    pub stats: DiffStats,
    /// The cells, for the swath separation image (not written to report.json).
    #[serde(skip)]
    pub cells: Vec<OverlapCell>,
}

/// Every pair's overlap; pairs with fewer than `min_cells` common cells are left out.
pub fn strip_pairs(
    grids: &[CellGrid],
    ids: &[String],
    criteria: &CellCriteria,
    min_cells: usize,
) -> Vec<PairOverlap> {
    let mut pairs = Vec::new();
    for a in 0..grids.len() {
        for b in a + 1..grids.len() {
            let mut cells = Vec::new();
            let mut keys: Vec<&(i32, i32)> = grids[a].cells.keys().collect();
            keys.sort_unstable();
            for key in keys {
                let (Some(ma), Some(mb)) = (grids[a].cells.get(key), grids[b].cells.get(key))
                else {
                    continue;
                };
                let (Some(fa), Some(fb)) = (ma.fit(), mb.fit()) else {
                    continue;
                };
                let x = 0.5 * (fa.centroid_m[0] + fb.centroid_m[0]);
                let y = 0.5 * (fa.centroid_m[1] + fb.centroid_m[1]);
                let dz = fa.height_at_m(x, y) - fb.height_at_m(x, y);
                let c = grids[a].centre_m(*key);
                cells.push(OverlapCell {
                    easting_m: c[0],
                    northing_m: c[1],
                    dz_m: dz,
                    smooth: criteria.accepts(&fa) && criteria.accepts(&fb),
                });
            }
            if cells.len() < min_cells {
                continue;
            }
            let dz: Vec<f64> = cells.iter().filter(|c| c.smooth).map(|c| c.dz_m).collect();
            pairs.push(PairOverlap {
                strips: [a, b],
                strip_ids: [ids[a].clone(), ids[b].clone()],
                overlap_cells: cells.len() as u64,
                stats: DiffStats::from_values(&dz),
                cells,
            });
        }
    }
    pairs
}

/// Statistics over every pair's smooth cells.
pub fn overall(pairs: &[PairOverlap]) -> DiffStats {
    let dz: Vec<f64> = pairs
        .iter()
        .flat_map(|p| p.cells.iter().filter(|c| c.smooth).map(|c| c.dz_m))
        .collect();
    DiffStats::from_values(&dz)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(offset_m: f64, tilt: f64) -> CellGrid {
        let mut g = CellGrid::new(2.0);
        for i in 0..100 {
            for j in 0..40 {
                let (e, n) = (i as f64 * 0.5, j as f64 * 0.5);
                g.add(e, n, 10.0 + offset_m + tilt * e);
            }
        }
        g
    }

    #[test]
    fn a_constant_offset_between_strips_is_the_rmsdz() {
        let ids = vec!["1".to_string(), "2".to_string()];
        let pairs = strip_pairs(
            &[grid(0.0, 0.0), grid(0.05, 0.0)],
            &ids,
            &CellCriteria::default(),
            5,
        );
        assert_eq!(pairs.len(), 1);
        let s = pairs[0].stats;
        assert_eq!(s.count, 250);
        assert!((s.rms_m - 0.05).abs() < 1e-9 && (s.mean_m + 0.05).abs() < 1e-9);
        assert!(s.std_m < 1e-9);
        let v = verdicts(&LBS_INTERSWATH_RMSDZ_M, s.rms_m, "USGS LBS");
        assert!(!v[0].passes && v[1].passes);
    }

    #[test]
    fn steep_cells_are_left_out_of_the_statistics() {
        let ids = vec!["1".to_string(), "2".to_string()];
        let pairs = strip_pairs(
            &[grid(0.0, 0.5), grid(0.05, 0.5)],
            &ids,
            &CellCriteria::default(),
            5,
        );
        assert_eq!(pairs[0].stats.count, 0);
        assert_eq!(pairs[0].overlap_cells, 250);
    }

    #[test]
    fn diff_stats_of_known_values() {
        let s = DiffStats::from_values(&[1.0, -1.0, 3.0]);
        assert!((s.mean_m - 1.0).abs() < 1e-12);
        assert!((s.rms_m - (11.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((s.std_m - 2.0).abs() < 1e-12);
        assert_eq!(s.max_abs_m, 3.0);
    }
}
