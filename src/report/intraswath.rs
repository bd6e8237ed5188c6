//! Precision within a strip (intraswath): how well one strip repeats a smooth surface.
//!
//! In every cell where the strip's plane meets the [`CellCriteria`] (smooth, open), the residuals
//! of its points from the plane measure the strip's precision. Reported per strip: the cells
//! used, the pooled residual RMS `sqrt(sum SSR / sum (n - 3))`, and the median and 95th
//! percentile of the cells' RMS. The USGS LBS states its intraswath limit as a maximum difference
//! within a smooth area ([`LBS_INTRASWATH_MAX_DIFF_M`]); the report shows it beside the RMS for
//! reference and does not turn one into the other.

use super::interswath::CellCriteria;
use super::surface::CellGrid;
use serde::Serialize;

/// USGS LBS "smooth surface precision (max diff)" (m), by quality level.
pub const LBS_INTRASWATH_MAX_DIFF_M: [(&str, f64); 4] =
    [("QL0", 0.03), ("QL1", 0.06), ("QL2", 0.06), ("QL3", 0.12)];

#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct IntraswathStats {
    pub cells: u64,
    pub points: u64,
    pub pooled_rms_m: f64,
    pub median_cell_rms_m: f64,
    pub p95_cell_rms_m: f64,
}

/// `q`-quantile (0..1) of sorted values, by the nearest rank.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let k = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[k]
}

pub fn intraswath(grid: &CellGrid, criteria: &CellCriteria) -> IntraswathStats {
    let mut ss = 0.0;
    let mut dof = 0.0;
    let mut points = 0u64;
    let mut rms = Vec::new();
    // in the cells' order, not the map's (which differs from one map to the next): the sums,
    // and so report.json, repeat to the last bit
    let mut keys: Vec<&(i32, i32)> = grid.cells.keys().collect();
    keys.sort_unstable();
    for m in keys.into_iter().filter_map(|k| grid.cells.get(k)) {
        let Some(f) = m.fit() else { continue };
        if !criteria.accepts(&f) {
            continue;
        }
        ss += f.residual_ss_m2;
        dof += f64::from(f.n) - 3.0;
        points += u64::from(f.n);
        rms.push(f.roughness_m);
    }
    rms.sort_by(f64::total_cmp);
    IntraswathStats {
        cells: rms.len() as u64,
        points,
        pooled_rms_m: if dof > 0.0 { (ss / dof).sqrt() } else { 0.0 },
        median_cell_rms_m: quantile_sorted(&rms, 0.5),
        p95_cell_rms_m: quantile_sorted(&rms, 0.95),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pooled_rms_is_the_noise_of_a_noisy_plane() {
        let mut g = CellGrid::new(2.0);
        let mut state = 7u64;
        for i in 0..200 {
            for j in 0..40 {
                // a cheap deterministic +-1 cm noise: uniform has sigma 1/sqrt(3) cm
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0;
                g.add(i as f64 * 0.25, j as f64 * 0.25, 5.0 + 0.01 * u);
            }
        }
        let s = intraswath(&g, &CellCriteria::default());
        let expect = 0.01 / 3f64.sqrt();
        assert!((s.pooled_rms_m - expect).abs() < 0.03 * expect, "{s:?}");
        assert_eq!(s.cells, 125);
    }

    #[test]
    fn the_figures_of_the_same_points_repeat_to_the_last_bit() {
        let points: Vec<(f64, f64, f64)> = (0..4000)
            .map(|k| {
                let (i, j) = (k % 100, k / 100);
                let z = 5.0 + 0.013 * ((k * 7919 % 1000) as f64 / 1000.0 - 0.5);
                (f64::from(i) * 0.4, f64::from(j) * 0.4, z)
            })
            .collect();
        let stats = || {
            let mut g = CellGrid::new(2.0);
            for (x, y, z) in &points {
                g.add(*x, *y, *z);
            }
            intraswath(&g, &CellCriteria::default())
        };
        let first = stats();
        assert!(first.cells > 100);
        // each map hashes with keys of its own, so it walks its cells in an order of its own
        for _ in 0..16 {
            assert_eq!(stats().pooled_rms_m.to_bits(), first.pooled_rms_m.to_bits());
        }
    }

    #[test]
    fn quantiles_by_nearest_rank() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile_sorted(&v, 0.5), 2.0);
        assert_eq!(quantile_sorted(&v, 0.95), 4.0);
    }
}
