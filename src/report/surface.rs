//! Local planes from running sums: the building block of the overlap, precision and check-point
//! measurements. Points stream in once; each cell (or check point neighbourhood) keeps the sums
//! of a least-squares plane `z = z0 + gx x + gy y` in coordinates relative to its own reference
//! point (metres), so memory grows with the area covered, not with the number of points.
//!
//! With `n` points the normal equations are
//!
//! ```text
//! [ n   Sx   Sy  ] [z0]   [Sz ]
//! [ Sx  Sxx  Sxy ] [gx] = [Sxz]
//! [ Sy  Sxy  Syy ] [gy]   [Syz]
//! ```
//!
//! and the residual sum of squares is `Szz - z0 Sz - gx Sxz - gy Syz`; heights are taken
//! relative to the first point's so the sums stay small.

use std::collections::HashMap;

/// Running sums of a plane fit.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlaneMoments {
    pub n: u32,
    /// Height of the first point added (m); every `z` is taken relative to it.
    pub z_ref_m: f64,
    sx: f64,
    sy: f64,
    sz: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    sxz: f64,
    syz: f64,
    szz: f64,
}

/// A fitted plane: height at the reference point, gradient, residuals.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaneFit {
    pub n: u32,
    /// Height at the moments' reference point (x = y = 0), m.
    pub z0_m: f64,
    /// dz/dx, dz/dy (m/m).
    pub gradient: [f64; 2],
    /// RMS of the residuals with `n - 3` degrees of freedom (m).
    pub roughness_m: f64,
    /// Residual sum of squares (m^2).
    pub residual_ss_m2: f64,
    /// Centroid of the points relative to the reference (m).
    pub centroid_m: [f64; 2],
}

impl PlaneFit {
    /// Height of the plane at `(x, y)` relative to the reference point (m).
    pub fn height_at_m(&self, x_m: f64, y_m: f64) -> f64 {
        self.z0_m + self.gradient[0] * x_m + self.gradient[1] * y_m
    }
    /// Slope angle (deg).
    pub fn slope_deg(&self) -> f64 {
        self.gradient[0].hypot(self.gradient[1]).atan().to_degrees()
    }
}

impl PlaneMoments {
    #[inline]
    pub fn add(&mut self, x_m: f64, y_m: f64, z_m: f64) {
        if self.n == 0 {
            self.z_ref_m = z_m;
        }
        let z = z_m - self.z_ref_m;
        self.n += 1;
        self.sx += x_m;
        self.sy += y_m;
        self.sz += z;
        self.sxx += x_m * x_m;
        self.sxy += x_m * y_m;
        self.syy += y_m * y_m;
        self.sxz += x_m * z;
        self.syz += y_m * z;
        self.szz += z * z;
    }

    /// The least-squares plane, if there are at least 4 points not on one line.
    pub fn fit(&self) -> Option<PlaneFit> {
        if self.n < 4 {
            return None;
        }
        let n = f64::from(self.n);
        // centre the coordinates for a well-conditioned solve
        let (mx, my, mz) = (self.sx / n, self.sy / n, self.sz / n);
        let cxx = self.sxx - n * mx * mx;
        let cxy = self.sxy - n * mx * my;
        let cyy = self.syy - n * my * my;
        let cxz = self.sxz - n * mx * mz;
        let cyz = self.syz - n * my * mz;
        let czz = self.szz - n * mz * mz;
        let det = cxx * cyy - cxy * cxy;
        let scale = (cxx + cyy).max(1e-12);
        if det <= 1e-9 * scale * scale {
            return None;
        }
        let gx = (cxz * cyy - cyz * cxy) / det;
        let gy = (cyz * cxx - cxz * cxy) / det;
        let ss = (czz - gx * cxz - gy * cyz).max(0.0);
        let z0 = mz - gx * mx - gy * my + self.z_ref_m;
        Some(PlaneFit {
            n: self.n,
            z0_m: z0,
            gradient: [gx, gy],
            roughness_m: (ss / (n - 3.0)).sqrt(),
            residual_ss_m2: ss,
            centroid_m: [mx, my],
        })
    }
}

/// Plane sums on a square grid of `cell_m` cells in the output CRS (easting, northing); each
/// cell's reference point is its centre.
#[derive(Clone, Debug)]
pub struct CellGrid {
    pub cell_m: f64,
    pub cells: HashMap<(i32, i32), PlaneMoments>,
}

impl CellGrid {
    pub fn new(cell_m: f64) -> Self {
        CellGrid {
            cell_m,
            cells: HashMap::new(),
        }
    }

    /// The cell of a point and the point relative to the cell's centre.
    #[inline]
    pub fn locate(&self, easting_m: f64, northing_m: f64) -> ((i32, i32), f64, f64) {
        let i = (easting_m / self.cell_m).floor();
        let j = (northing_m / self.cell_m).floor();
        let x = easting_m - (i + 0.5) * self.cell_m;
        let y = northing_m - (j + 0.5) * self.cell_m;
        ((i as i32, j as i32), x, y)
    }

    /// The centre of a cell (E, N), m.
    pub fn centre_m(&self, key: (i32, i32)) -> [f64; 2] {
        [
            (f64::from(key.0) + 0.5) * self.cell_m,
            (f64::from(key.1) + 0.5) * self.cell_m,
        ]
    }

    #[inline]
    pub fn add(&mut self, easting_m: f64, northing_m: f64, h_m: f64) {
        let (key, x, y) = self.locate(easting_m, northing_m);
        self.cells.entry(key).or_default().add(x, y, h_m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plane_is_recovered_exactly_from_its_points() {
        let mut m = PlaneMoments::default();
        for i in 0..10 {
            for j in 0..10 {
                let (x, y) = (i as f64 * 0.3 - 1.2, j as f64 * 0.25 - 1.0);
                m.add(x, y, 1234.5 + 0.1 * x - 0.05 * y);
            }
        }
        let f = m.fit().unwrap_or_else(|| panic!("no fit"));
        assert!((f.z0_m - 1234.5).abs() < 1e-9);
        assert!((f.gradient[0] - 0.1).abs() < 1e-9 && (f.gradient[1] + 0.05).abs() < 1e-9);
        assert!(f.roughness_m < 1e-6);
    }

    #[test]
    fn roughness_is_the_residual_rms_of_alternating_heights() {
        let mut m = PlaneMoments::default();
        let mut k = 0;
        for i in 0..20 {
            for j in 0..20 {
                k += 1;
                let dz = if k % 2 == 0 { 0.01 } else { -0.01 };
                m.add(i as f64 * 0.1, j as f64 * 0.1, 50.0 + dz);
            }
        }
        let f = m.fit().unwrap_or_else(|| panic!("no fit"));
        assert!((f.roughness_m - 0.01).abs() < 2e-4, "{}", f.roughness_m);
    }

    #[test]
    fn points_on_a_line_give_no_plane() {
        let mut m = PlaneMoments::default();
        for i in 0..10 {
            m.add(i as f64, 2.0 * i as f64, 1.0);
        }
        assert!(m.fit().is_none());
    }

    #[test]
    fn grid_cells_are_located_around_their_centres() {
        let g = CellGrid::new(2.0);
        let (key, x, y) = g.locate(-0.5, 3.0);
        assert_eq!(key, (-1, 1));
        assert!((x - 0.5).abs() < 1e-12 && (y - 0.0).abs() < 1e-12);
        assert_eq!(g.centre_m(key), [-1.0, 3.0]);
    }
}
