//! Small dense linear algebra for the adjustments: symmetric positive definite solves and
//! inverses (Cholesky, up to a dozen unknowns), the symmetric 3x3 eigenproblem (Jacobi) and
//! weighted plane fits.

use crate::linalg::Vec3;

/// A dense symmetric matrix, row-major `n x n`.
#[derive(Clone, Debug, PartialEq)]
pub struct SymMatrix {
    pub n: usize,
    pub a: Vec<f64>,
}

impl SymMatrix {
    pub fn zeros(n: usize) -> SymMatrix {
        SymMatrix {
            n,
            a: vec![0.0; n * n],
        }
    }
    #[inline]
    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.a[i * self.n + j]
    }
    #[inline]
    pub fn add(&mut self, i: usize, j: usize, v: f64) {
        self.a[i * self.n + j] += v;
    }

    /// The Cholesky factor `L` (row-major, lower) of `A = L L^T`, or `None` when `A` is not
    /// positive definite (a pivot below `1e-14` times the largest diagonal entry).
    pub fn cholesky(&self) -> Option<Vec<f64>> {
        let n = self.n;
        let max_diag = (0..n).map(|i| self.get(i, i).abs()).fold(0.0, f64::max);
        let mut l = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..=i {
                let mut s = self.get(i, j);
                for k in 0..j {
                    s -= l[i * n + k] * l[j * n + k];
                }
                if i == j {
                    if s <= 1e-14 * max_diag || !s.is_finite() {
                        return None;
                    }
                    l[i * n + i] = s.sqrt();
                } else {
                    l[i * n + j] = s / l[j * n + j];
                }
            }
        }
        Some(l)
    }

    /// Solves `A x = b`.
    pub fn solve(&self, b: &[f64]) -> Option<Vec<f64>> {
        let l = self.cholesky()?;
        Some(cholesky_solve(&l, self.n, b))
    }

    /// `A^-1`.
    pub fn inverse(&self) -> Option<SymMatrix> {
        let n = self.n;
        let l = self.cholesky()?;
        let mut inv = SymMatrix::zeros(n);
        let mut e = vec![0.0; n];
        for j in 0..n {
            e.iter_mut().for_each(|v| *v = 0.0);
            e[j] = 1.0;
            let col = cholesky_solve(&l, n, &e);
            for (i, c) in col.iter().enumerate() {
                inv.a[i * n + j] = *c;
            }
        }
        Some(inv)
    }
}

fn cholesky_solve(l: &[f64], n: usize, b: &[f64]) -> Vec<f64> {
    let mut y = b.to_vec();
    for i in 0..n {
        let mut s = y[i];
        for k in 0..i {
            s -= l[i * n + k] * y[k];
        }
        y[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..n {
            s -= l[k * n + i] * y[k];
        }
        y[i] = s / l[i * n + i];
    }
    y
}

/// Eigenvalues (ascending) and unit eigenvectors of a symmetric 3x3 matrix (cyclic Jacobi).
#[allow(clippy::needless_range_loop)] // the rotation's formulas index rows and columns
pub fn sym3_eigen(m: [[f64; 3]; 3]) -> ([f64; 3], [Vec3; 3]) {
    let mut a = m;
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _sweep in 0..50 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        let scale = a[0][0].abs() + a[1][1].abs() + a[2][2].abs();
        if off <= 1e-15 * scale.max(1e-300) {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // A' = J^T A J with J the rotation in the (p, q) plane
            for k in 0..3 {
                let akp = a[k][p];
                let akq = a[k][q];
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            for k in 0..3 {
                let apk = a[p][k];
                let aqk = a[q][k];
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
            for row in v.iter_mut() {
                let vp = row[p];
                let vq = row[q];
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    let vals = [a[idx[0]][idx[0]], a[idx[1]][idx[1]], a[idx[2]][idx[2]]];
    let vecs = idx.map(|j| Vec3::new(v[0][j], v[1][j], v[2][j]));
    (vals, vecs)
}

/// A plane `normal . (p - centroid) = 0`, fitted by weighted total least squares.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// Unit normal, pointing up (positive third component) unless vertical.
    pub normal: Vec3,
    pub centroid_m: Vec3,
    /// Weighted RMS of the orthogonal distances (m).
    pub rmse_m: f64,
    /// The two in-plane directions: largest and middle spread.
    pub axes: [Vec3; 2],
    /// Standard deviations of the points along `axes` (m).
    pub spread_m: [f64; 2],
}

impl Plane {
    /// Signed distance of `p` from the plane (m), positive on the normal's side.
    #[inline]
    pub fn distance_m(&self, p: Vec3) -> f64 {
        self.normal.dot(p - self.centroid_m)
    }
}

/// Fits a plane to points with weights (the smallest eigenvector of the weighted scatter
/// matrix); `None` for fewer than 3 points or zero weight. Coordinates are taken relative to
/// the first point, so large frame coordinates lose no precision.
pub fn fit_plane(points: &[Vec3], weights: Option<&[f64]>) -> Option<Plane> {
    if points.len() < 3 {
        return None;
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let origin = points[0];
    let mut sw = 0.0;
    let mut mean = Vec3::ZERO;
    for (i, p) in points.iter().enumerate() {
        sw += w(i);
        mean += (*p - origin) * w(i);
    }
    if sw <= 0.0 {
        return None;
    }
    mean = mean * (1.0 / sw);
    let mut c = [[0.0; 3]; 3];
    for (i, p) in points.iter().enumerate() {
        let d = (*p - origin - mean).to_array();
        let wi = w(i);
        for a in 0..3 {
            for b in 0..3 {
                c[a][b] += wi * d[a] * d[b];
            }
        }
    }
    for row in c.iter_mut() {
        for v in row.iter_mut() {
            *v /= sw;
        }
    }
    let (vals, vecs) = sym3_eigen(c);
    let mut normal = vecs[0];
    if normal.z < 0.0 {
        normal = -normal;
    }
    Some(Plane {
        normal,
        centroid_m: origin + mean,
        rmse_m: vals[0].max(0.0).sqrt(),
        axes: [vecs[2], vecs[1]],
        spread_m: [vals[2].max(0.0).sqrt(), vals[1].max(0.0).sqrt()],
    })
}

/// RANSAC then least squares: the plane supported by the most points within `tolerance_m`
/// among `trials` planes through three points drawn by a fixed sequence, refitted to its
/// inliers. Returns the plane and the inlier mask.
pub fn ransac_plane(
    points: &[Vec3],
    tolerance_m: f64,
    trials: usize,
    seed: u64,
) -> Option<(Plane, Vec<bool>)> {
    let n = points.len();
    if n < 3 {
        return None;
    }
    let mut state = seed ^ 0x9E37_79B9_7F4A_7C15;
    let mut next = move || {
        // SplitMix64
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (z ^ (z >> 31)) as usize
    };
    let mut best: Option<(usize, Vec3, Vec3)> = None;
    for _ in 0..trials {
        let (i, j, k) = (next() % n, next() % n, next() % n);
        if i == j || j == k || i == k {
            continue;
        }
        let nrm = (points[j] - points[i]).cross(points[k] - points[i]);
        if nrm.norm() < 1e-9 {
            continue;
        }
        let nrm = nrm.normalized();
        let count = points
            .iter()
            .filter(|p| nrm.dot(**p - points[i]).abs() <= tolerance_m)
            .count();
        if best.as_ref().is_none_or(|b| count > b.0) {
            best = Some((count, nrm, points[i]));
        }
    }
    let (_, nrm, p0) = best?;
    let mut mask: Vec<bool> = points
        .iter()
        .map(|p| nrm.dot(*p - p0).abs() <= tolerance_m)
        .collect();
    let mut plane = fit_plane(&select(points, &mask), None)?;
    // one refinement with the least-squares plane
    for _ in 0..2 {
        mask = points
            .iter()
            .map(|p| plane.distance_m(*p).abs() <= tolerance_m)
            .collect();
        plane = fit_plane(&select(points, &mask), None)?;
    }
    Some((plane, mask))
}

fn select(points: &[Vec3], mask: &[bool]) -> Vec<Vec3> {
    points
        .iter()
        .zip(mask)
        .filter(|(_, m)| **m)
        .map(|(p, _)| *p)
        .collect()
}

/// The point nearest in least squares to planes `n_i . x = d_i` (an apex from its faces);
/// `None` when the normals do not span space.
pub fn intersect_planes(planes: &[Plane]) -> Option<Vec3> {
    let mut a = SymMatrix::zeros(3);
    let mut b = [0.0; 3];
    let origin = planes.first()?.centroid_m;
    for p in planes {
        let nn = p.normal.to_array();
        let d = p.normal.dot(p.centroid_m - origin);
        for i in 0..3 {
            for j in 0..3 {
                a.add(i, j, nn[i] * nn[j]);
            }
            b[i] += nn[i] * d;
        }
    }
    let x = a.solve(&b)?;
    Some(origin + Vec3::new(x[0], x[1], x[2]))
}

/// The line where two planes meet: a point on it nearest to both centroids' midpoint, and its
/// unit direction; `None` for (nearly) parallel planes.
pub fn intersect_two_planes(a: &Plane, b: &Plane) -> Option<(Vec3, Vec3)> {
    let dir = a.normal.cross(b.normal);
    if dir.norm() < 1e-6 {
        return None;
    }
    let dir = dir.normalized();
    let mid = (a.centroid_m + b.centroid_m) * 0.5;
    // the point x minimising |x - mid|^2 with n_a.(x - c_a) = 0, n_b.(x - c_b) = 0, dir.(x - mid) = 0
    let third = Plane {
        normal: dir,
        centroid_m: mid,
        rmse_m: 0.0,
        axes: [Vec3::ZERO; 2],
        spread_m: [0.0; 2],
    };
    let x = intersect_planes(&[*a, *b, third])?;
    Some((x, dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn cholesky_solves_and_inverts_a_small_system() {
        let mut m = SymMatrix::zeros(3);
        let vals = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]];
        for (i, row) in vals.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                m.add(i, j, *v);
            }
        }
        let x = m.solve(&[1.0, 2.0, 3.0]).unwrap_or_default();
        for (i, row) in vals.iter().enumerate() {
            let s: f64 = row.iter().zip(&x).map(|(a, b)| a * b).sum();
            assert!((s - [1.0, 2.0, 3.0][i]).abs() < 1e-12);
        }
        let inv = m.inverse().unwrap_or_else(|| SymMatrix::zeros(3));
        for i in 0..3 {
            for j in 0..3 {
                let s: f64 = (0..3).map(|k| vals[i][k] * inv.get(k, j)).sum();
                assert!((s - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        let mut singular = SymMatrix::zeros(2);
        singular.add(0, 0, 1.0);
        singular.add(0, 1, 1.0);
        singular.add(1, 0, 1.0);
        singular.add(1, 1, 1.0);
        assert!(singular.solve(&[1.0, 1.0]).is_none());
    }

    #[test]
    fn a_plane_fit_recovers_a_tilted_plane_and_ransac_ignores_outliers() {
        let normal = Vec3::new(0.3, -0.2, 1.0).normalized();
        let c = Vec3::new(1000.0, 2000.0, 50.0);
        let (e1, e2) = (
            Vec3::new(1.0, 0.0, -0.3).normalized(),
            normal.cross(Vec3::new(1.0, 0.0, -0.3).normalized()),
        );
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let noise = 0.01 * (((i * 7 + j * 13) % 11) as f64 / 5.0 - 1.0);
                pts.push(c + e1 * (i as f64) + e2 * (j as f64) + normal * noise);
            }
        }
        let plane = fit_plane(&pts, None).unwrap_or_else(|| panic!("fit"));
        assert!((plane.normal - normal).norm() < 1e-3);
        assert!(plane.distance_m(c).abs() < 1e-2);
        for k in 0..40 {
            pts.push(c + Vec3::new(k as f64 * 0.5, 3.0, 8.0));
        }
        let (robust, mask) = ransac_plane(&pts, 0.05, 200, 1).unwrap_or_else(|| panic!("ransac"));
        assert!((robust.normal - normal).norm() < 1e-3);
        assert_eq!(mask.iter().filter(|m| **m).count(), 400);
    }

    #[test]
    fn two_roof_planes_meet_in_their_ridge_and_four_faces_in_their_apex() {
        let apex = Vec3::new(10.0, 20.0, 30.0);
        let face = |n: Vec3| Plane {
            normal: n.normalized(),
            centroid_m: apex - Vec3::new(n.x, n.y, 0.0).normalized() * (-5.0)
                + Vec3::new(0.0, 0.0, -5.0 * (n.x * n.x + n.y * n.y).sqrt() / n.z),
            rmse_m: 0.0,
            axes: [Vec3::ZERO; 2],
            spread_m: [0.0; 2],
        };
        // faces through the apex: centroid moved along the face's downhill direction
        let mk = |n: Vec3| {
            let n = n.normalized();
            let down = Vec3::new(n.x, n.y, 0.0).normalized();
            let slope = (n.x * n.x + n.y * n.y).sqrt() / n.z;
            Plane {
                centroid_m: apex + down * 5.0 - Vec3::new(0.0, 0.0, 5.0 * slope),
                ..face(n)
            }
        };
        let faces = [
            mk(Vec3::new(0.6, 0.0, 1.0)),
            mk(Vec3::new(-0.6, 0.0, 1.0)),
            mk(Vec3::new(0.0, 0.6, 1.0)),
            mk(Vec3::new(0.0, -0.6, 1.0)),
        ];
        let x = intersect_planes(&faces).unwrap_or(Vec3::ZERO);
        assert!((x - apex).norm() < 1e-9, "{x:?}");
        let (p, d) = intersect_two_planes(&faces[0], &faces[1]).unwrap_or((Vec3::ZERO, Vec3::ZERO));
        assert!(d.x.abs() < 1e-12 && d.z.abs() < 1e-12);
        assert!((p.x - apex.x).abs() < 1e-9 && (p.z - apex.z).abs() < 1e-9);
    }

    #[test]
    fn jacobi_finds_the_eigenvalues_of_a_symmetric_matrix() {
        let (vals, vecs) = sym3_eigen([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 5.0]]);
        assert!((vals[0] - 1.0).abs() < 1e-12 && (vals[1] - 3.0).abs() < 1e-12);
        assert!((vals[2] - 5.0).abs() < 1e-12);
        assert!((vecs[0].x + vecs[0].y).abs() < 1e-12);
    }
}
