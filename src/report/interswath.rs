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

/// A cell's plane as a strip pair needs it: the cell, the plane's height at the cell's centre
/// and gradient, the points' centroid, and whether the plane meets the criteria.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellPlane {
    /// The cell's column and row: easting and northing over the cell size, floored.
    pub key: (i32, i32),
    /// The plane's height at the cell's centre (m).
    pub z0_m: f64,
    /// dz/d(easting), dz/d(northing) (m/m).
    pub gradient: [f64; 2],
    /// The points' centroid, easting and northing from the cell's centre (m).
    pub centroid_m: [f64; 2],
    pub smooth: bool,
}

/// Bytes of a [`CellPlane`] in a spilled strip: two `i32`, five `f64`, one flag.
const CELL_PLANE_BYTES: usize = 4 + 4 + 5 * 8 + 1;

impl CellPlane {
    fn height_at_m(&self, x_m: f64, y_m: f64) -> f64 {
        self.z0_m + self.gradient[0] * x_m + self.gradient[1] * y_m
    }

    fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.key.0.to_le_bytes());
        out.extend_from_slice(&self.key.1.to_le_bytes());
        for v in [
            self.z0_m,
            self.gradient[0],
            self.gradient[1],
            self.centroid_m[0],
            self.centroid_m[1],
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(u8::from(self.smooth));
    }

    fn read(b: &[u8]) -> CellPlane {
        let i32_at = |k: usize| i32::from_le_bytes([b[k], b[k + 1], b[k + 2], b[k + 3]]);
        let f64_at = |k: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[k..k + 8]);
            f64::from_le_bytes(a)
        };
        CellPlane {
            key: (i32_at(0), i32_at(4)),
            z0_m: f64_at(8),
            gradient: [f64_at(16), f64_at(24)],
            centroid_m: [f64_at(32), f64_at(40)],
            smooth: b[48] != 0,
        }
    }
}

/// The planes of a grid's cells that have one, in the cells' order.
pub fn cell_planes(grid: &CellGrid, criteria: &CellCriteria) -> Vec<CellPlane> {
    let mut keys: Vec<&(i32, i32)> = grid.cells.keys().collect();
    keys.sort_unstable();
    keys.into_iter()
        .filter_map(|k| {
            let f = grid.cells.get(k)?.fit()?;
            Some(CellPlane {
                key: *k,
                z0_m: f.z0_m,
                gradient: f.gradient,
                centroid_m: f.centroid_m,
                smooth: criteria.accepts(&f),
            })
        })
        .collect()
}

/// The overlap of strips `a` and `b` from their planes (each in the cells' order), `None` with
/// fewer than `min_cells` common cells.
fn pair_overlap(
    strips: [usize; 2],
    ids: [&str; 2],
    planes: [&[CellPlane]; 2],
    cell_m: f64,
    min_cells: usize,
) -> Option<PairOverlap> {
    let [pa, pb] = planes;
    let mut cells = Vec::new();
    let mut j = 0;
    for fa in pa {
        while j < pb.len() && pb[j].key < fa.key {
            j += 1;
        }
        let Some(fb) = pb.get(j).filter(|fb| fb.key == fa.key) else {
            continue;
        };
        let x = 0.5 * (fa.centroid_m[0] + fb.centroid_m[0]);
        let y = 0.5 * (fa.centroid_m[1] + fb.centroid_m[1]);
        let dz = fa.height_at_m(x, y) - fb.height_at_m(x, y);
        cells.push(OverlapCell {
            easting_m: (f64::from(fa.key.0) + 0.5) * cell_m,
            northing_m: (f64::from(fa.key.1) + 0.5) * cell_m,
            dz_m: dz,
            smooth: fa.smooth && fb.smooth,
        });
    }
    if cells.len() < min_cells {
        return None;
    }
    let dz: Vec<f64> = cells.iter().filter(|c| c.smooth).map(|c| c.dz_m).collect();
    Some(PairOverlap {
        strips,
        strip_ids: [ids[0].to_string(), ids[1].to_string()],
        overlap_cells: cells.len() as u64,
        stats: DiffStats::from_values(&dz),
        cells,
    })
}

/// Every pair's overlap; pairs with fewer than `min_cells` common cells are left out.
pub fn strip_pairs(
    grids: &[CellGrid],
    ids: &[String],
    criteria: &CellCriteria,
    min_cells: usize,
) -> Vec<PairOverlap> {
    let planes: Vec<Vec<CellPlane>> = grids.iter().map(|g| cell_planes(g, criteria)).collect();
    let mut pairs = Vec::new();
    for a in 0..grids.len() {
        for b in a + 1..grids.len() {
            pairs.extend(pair_overlap(
                [a, b],
                [&ids[a], &ids[b]],
                [&planes[a], &planes[b]],
                grids[a].cell_m,
                min_cells,
            ));
        }
    }
    pairs
}

/// The strips' planes kept in files of a folder of their own, one strip at a time, so that a
/// block of many lines needs in memory only the two strips of the pair it compares (and each
/// strip's tiles of 64 x 64 cells, to tell which pairs can overlap). The folder is removed when
/// this is dropped.
pub struct SpilledStrips {
    dir: std::path::PathBuf,
    cell_m: f64,
    /// Per strip: its tiles (sorted), its plane count.
    strips: Vec<(Vec<(i32, i32)>, usize)>,
}

/// Cells per side of a tile of [`SpilledStrips`] (as a shift).
const TILE_SHIFT: u32 = 6;

impl SpilledStrips {
    /// An empty set in `dir` (made; what was there is replaced).
    pub fn new(dir: &std::path::Path, cell_m: f64) -> std::io::Result<SpilledStrips> {
        let _ = std::fs::remove_dir_all(dir);
        std::fs::create_dir_all(dir)?;
        Ok(SpilledStrips {
            dir: dir.to_path_buf(),
            cell_m,
            strips: Vec::new(),
        })
    }

    fn path(&self, strip: usize) -> std::path::PathBuf {
        self.dir.join(format!("strip-{strip}.planes"))
    }

    /// Adds the next strip's planes ([`cell_planes`]).
    pub fn push(&mut self, planes: &[CellPlane]) -> std::io::Result<()> {
        let mut bytes = Vec::with_capacity(planes.len() * CELL_PLANE_BYTES);
        for p in planes {
            p.write(&mut bytes);
        }
        std::fs::write(self.path(self.strips.len()), &bytes)?;
        let mut tiles: Vec<(i32, i32)> = planes
            .iter()
            .map(|p| (p.key.0 >> TILE_SHIFT, p.key.1 >> TILE_SHIFT))
            .collect();
        tiles.sort_unstable();
        tiles.dedup();
        self.strips.push((tiles, planes.len()));
        Ok(())
    }

    /// The strip's planes, read back.
    pub fn load(&self, strip: usize) -> std::io::Result<Vec<CellPlane>> {
        let bytes = std::fs::read(self.path(strip))?;
        if bytes.len() != self.strips[strip].1 * CELL_PLANE_BYTES {
            return Err(std::io::Error::other(format!(
                "{}: {} bytes, {} planes were written",
                self.path(strip).display(),
                bytes.len(),
                self.strips[strip].1
            )));
        }
        Ok(bytes
            .chunks_exact(CELL_PLANE_BYTES)
            .map(CellPlane::read)
            .collect())
    }

    /// Whether two strips share a tile.
    fn may_overlap(&self, a: usize, b: usize) -> bool {
        let (ta, tb) = (&self.strips[a].0, &self.strips[b].0);
        let (mut i, mut j) = (0, 0);
        while i < ta.len() && j < tb.len() {
            match ta[i].cmp(&tb[j]) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => return true,
            }
        }
        false
    }

    /// Every pair's overlap, in the order of [`strip_pairs`] (which gives the same pairs, bit
    /// for bit), handed to `each` one at a time.
    pub fn pairs(
        &self,
        ids: &[String],
        min_cells: usize,
        mut each: impl FnMut(PairOverlap),
    ) -> std::io::Result<()> {
        for a in 0..self.strips.len() {
            let mut planes_a: Option<Vec<CellPlane>> = None;
            for b in a + 1..self.strips.len() {
                if !self.may_overlap(a, b) {
                    continue;
                }
                if planes_a.is_none() {
                    planes_a = Some(self.load(a)?);
                }
                let planes_b = self.load(b)?;
                if let Some(p) = pair_overlap(
                    [a, b],
                    [&ids[a], &ids[b]],
                    [planes_a.as_deref().unwrap_or(&[]), &planes_b],
                    self.cell_m,
                    min_cells,
                ) {
                    each(p);
                }
            }
        }
        Ok(())
    }
}

impl Drop for SpilledStrips {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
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

    /// The pairs from strips spilled to files are those of the grids in memory, bit for bit,
    /// and strips that share no tile are never compared.
    #[test]
    fn spilled_strips_give_the_pairs_of_the_grids_in_memory() {
        let ids: Vec<String> = (1..=4).map(|i| i.to_string()).collect();
        let mut far = CellGrid::new(2.0);
        for i in 0..100 {
            for j in 0..40 {
                far.add(5000.0 + i as f64 * 0.5, j as f64 * 0.5, 3.0);
            }
        }
        let grids = [grid(0.0, 0.0), grid(0.05, 0.01), far, grid(-0.02, 0.3)];
        let criteria = CellCriteria::default();
        let memory = strip_pairs(&grids, &ids, &criteria, 5);
        let dir = std::env::temp_dir().join(format!("lm-spill-{}", std::process::id()));
        let mut spilled = SpilledStrips::new(&dir, 2.0).unwrap_or_else(|e| panic!("{e}"));
        for g in &grids {
            spilled
                .push(&cell_planes(g, &criteria))
                .unwrap_or_else(|e| panic!("{e}"));
        }
        assert!(!spilled.may_overlap(0, 2) && spilled.may_overlap(0, 3));
        let mut from_files = Vec::new();
        spilled
            .pairs(&ids, 5, |p| from_files.push(p))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(memory.len(), 3, "{memory:?}");
        assert_eq!(from_files, memory);
        drop(spilled);
        assert!(!dir.exists());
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
