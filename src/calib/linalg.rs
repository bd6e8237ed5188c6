//! Small dense linear algebra for the adjustments, on nalgebra: symmetric positive definite
//! solves and inverses (nalgebra's `Cholesky` with the relative pivot floor of [`spd_cholesky`];
//! [`ScaledCholesky`] for normal equations whose unknowns differ in scale by many orders, such as
//! a block's metres and radians), the symmetric 3x3 eigenproblem (`SymmetricEigen`) and weighted
//! plane fits.

use nalgebra::allocator::Allocator;
use nalgebra::{
    Cholesky, DMatrix, DVector, DefaultAllocator, Dim, Dyn, Matrix3, OMatrix, SymmetricEigen,
    Vector3,
};

/// The Cholesky factorisation `A = L L^T` of a symmetric matrix (its lower triangle is read), or
/// `None` when `A` is not positive definite: a pivot `L_ii^2` at or below `1e-14` times the
/// largest diagonal entry, or not finite. nalgebra's own test is a pivot at or below zero; the
/// relative floor also refuses the normal equations of an unknown the data leave undetermined,
/// whose pivot is rounding noise.
pub fn spd_cholesky<D: Dim>(a: OMatrix<f64, D, D>) -> Option<Cholesky<f64, D>>
where
    DefaultAllocator: Allocator<D, D>,
{
    let max_diag = (0..a.nrows()).map(|i| a[(i, i)].abs()).fold(0.0, f64::max);
    let factor = Cholesky::new(a)?;
    let l = factor.l_dirty();
    let floor = 1e-14 * max_diag;
    (0..l.nrows())
        .all(|i| {
            let pivot = l[(i, i)] * l[(i, i)];
            pivot.is_finite() && pivot > floor
        })
        .then_some(factor)
}

/// The Cholesky factorisation of a symmetric positive definite matrix scaled to a unit
/// diagonal: `A = D L L^T D` with `D = diag(A)^(1/2)`.
///
/// The pivot floor of [`spd_cholesky`] is relative to the largest diagonal entry, which suits
/// unknowns of one kind. A block's normal equations mix radians seen from 3 km (diagonal entries
/// near 1e13) with metres held mostly by their priors (entries near 1e-3 at 2 mm range noise): unscaled, a direction
/// the data determine well but the priors hold weakly has a pivot under the floor and is refused,
/// although the system is well conditioned. Scaled to a unit diagonal, the floor becomes a bound
/// on the condition number in the unknowns' own units (Jacobi equilibration), which is what
/// decides whether the solution means anything.
pub struct ScaledCholesky {
    factor: Cholesky<f64, Dyn>,
    /// `1 / sqrt(A_ii)`
    scale: DVector<f64>,
}

impl ScaledCholesky {
    /// `None` when `a` is not positive definite: a diagonal entry at or below zero, or a pivot
    /// of the scaled matrix at or below `1e-14` (or not finite).
    pub fn new(mut a: DMatrix<f64>) -> Option<Self> {
        let n = a.nrows();
        let mut scale = DVector::zeros(n);
        for i in 0..n {
            let d = a[(i, i)];
            if !(d.is_finite() && d > 0.0) {
                return None;
            }
            scale[i] = 1.0 / d.sqrt();
        }
        for j in 0..n {
            for i in 0..n {
                a[(i, j)] *= scale[i] * scale[j];
            }
        }
        spd_cholesky(a).map(|factor| Self { factor, scale })
    }

    /// `x` with `A x = b`.
    pub fn solve(&self, b: &DVector<f64>) -> DVector<f64> {
        let y = self.factor.solve(&b.component_mul(&self.scale));
        y.component_mul(&self.scale)
    }

    /// `A^-1`.
    pub fn inverse(&self) -> DMatrix<f64> {
        let mut inv = self.factor.inverse();
        let n = inv.nrows();
        for j in 0..n {
            for i in 0..n {
                inv[(i, j)] *= self.scale[i] * self.scale[j];
            }
        }
        inv
    }
}

/// Eigenvalues (ascending) and unit eigenvectors of a symmetric 3x3 matrix.
fn sym3_eigen(m: Matrix3<f64>) -> ([f64; 3], [Vector3<f64>; 3]) {
    let e = SymmetricEigen::new(m);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&i, &j| e.eigenvalues[i].total_cmp(&e.eigenvalues[j]));
    let vals = idx.map(|j| e.eigenvalues[j]);
    let vecs = idx.map(|j| e.eigenvectors.column(j).into_owned());
    (vals, vecs)
}

/// A plane `normal . (p - centroid) = 0`, fitted by weighted total least squares.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// Unit normal, pointing up (positive third component) unless vertical.
    pub normal: Vector3<f64>,
    pub centroid_m: Vector3<f64>,
    /// Weighted RMS of the orthogonal distances (m).
    pub rmse_m: f64,
    /// The two in-plane directions: largest and middle spread.
    pub axes: [Vector3<f64>; 2],
    /// Standard deviations of the points along `axes` (m).
    pub spread_m: [f64; 2],
}

impl Plane {
    /// Signed distance of `p` from the plane (m), positive on the normal's side.
    #[inline]
    pub fn distance_m(&self, p: Vector3<f64>) -> f64 {
        self.normal.dot(&(p - self.centroid_m))
    }
}

/// Fits a plane to points with weights (the smallest eigenvector of the weighted scatter
/// matrix); `None` for fewer than 3 points or zero weight. Coordinates are taken relative to
/// the first point, so large frame coordinates lose no precision.
pub fn fit_plane(points: &[Vector3<f64>], weights: Option<&[f64]>) -> Option<Plane> {
    if points.len() < 3 {
        return None;
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let origin = points[0];
    let mut sw = 0.0;
    let mut mean = Vector3::zeros();
    for (i, p) in points.iter().enumerate() {
        sw += w(i);
        mean += (*p - origin) * w(i);
    }
    if sw <= 0.0 {
        return None;
    }
    mean /= sw;
    let mut c = Matrix3::zeros();
    for (i, p) in points.iter().enumerate() {
        let d = *p - origin - mean;
        c += d * d.transpose() * w(i);
    }
    let (vals, vecs) = sym3_eigen(c / sw);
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
    points: &[Vector3<f64>],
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
    let mut best: Option<(usize, Vector3<f64>, Vector3<f64>)> = None;
    for _ in 0..trials {
        let (i, j, k) = (next() % n, next() % n, next() % n);
        if i == j || j == k || i == k {
            continue;
        }
        let nrm = (points[j] - points[i]).cross(&(points[k] - points[i]));
        if nrm.norm() < 1e-9 {
            continue;
        }
        let nrm = nrm.normalize();
        let count = points
            .iter()
            .filter(|p| nrm.dot(&(**p - points[i])).abs() <= tolerance_m)
            .count();
        if best.as_ref().is_none_or(|b| count > b.0) {
            best = Some((count, nrm, points[i]));
        }
    }
    let (_, nrm, p0) = best?;
    let mut mask: Vec<bool> = points
        .iter()
        .map(|p| nrm.dot(&(*p - p0)).abs() <= tolerance_m)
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

fn select(points: &[Vector3<f64>], mask: &[bool]) -> Vec<Vector3<f64>> {
    points
        .iter()
        .zip(mask)
        .filter(|(_, m)| **m)
        .map(|(p, _)| *p)
        .collect()
}

/// The point nearest in least squares to planes `n_i . x = d_i` (an apex from its faces);
/// `None` when the normals do not span space.
pub fn intersect_planes(planes: &[Plane]) -> Option<Vector3<f64>> {
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    let origin = planes.first()?.centroid_m;
    for p in planes {
        let n = p.normal;
        a += n * n.transpose();
        b += n * n.dot(&(p.centroid_m - origin));
    }
    Some(origin + spd_cholesky(a)?.solve(&b))
}

/// The line where two planes meet: a point on it nearest to both centroids' midpoint, and its
/// unit direction; `None` for (nearly) parallel planes.
pub fn intersect_two_planes(a: &Plane, b: &Plane) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let dir = a.normal.cross(&b.normal);
    if dir.norm() < 1e-6 {
        return None;
    }
    let dir = dir.normalize();
    let mid = (a.centroid_m + b.centroid_m) * 0.5;
    // the point x minimising |x - mid|^2 with n_a.(x - c_a) = 0, n_b.(x - c_b) = 0, dir.(x - mid) = 0
    let third = Plane {
        normal: dir,
        centroid_m: mid,
        rmse_m: 0.0,
        axes: [Vector3::zeros(); 2],
        spread_m: [0.0; 2],
    };
    let x = intersect_planes(&[*a, *b, third])?;
    Some((x, dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_and_inverts_a_small_system_and_refuses_a_singular_one() {
        let m = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0]);
        let b = DVector::from_vec(vec![1.0, 2.0, 3.0]);
        let factor = spd_cholesky(m.clone()).unwrap_or_else(|| panic!("positive definite"));
        assert!((&m * factor.solve(&b) - &b).amax() < 1e-12);
        assert!((&m * factor.inverse() - DMatrix::identity(3, 3)).amax() < 1e-12);
        let singular = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0]);
        assert!(spd_cholesky(singular).is_none());
        // a pivot of rounding noise: positive, but 1e-16 of the diagonal
        let nearly = Matrix3::new(1.0, 1.0, 0.0, 1.0, 1.0 + 1e-16 * 4.0, 0.0, 0.0, 0.0, 1.0);
        assert!(spd_cholesky(nearly).is_none());
    }

    /// Unknowns 1e8 apart in scale (radians at 3 km, metres held by a prior): the unscaled
    /// floor refuses the system, the scaled factorisation solves and inverts it to rounding,
    /// and still refuses a singular one.
    #[test]
    fn scaled_cholesky_solves_a_system_of_unknowns_of_different_scales() {
        // a well-conditioned core C, scaled by s: A = S C S
        let c = DMatrix::from_row_slice(3, 3, &[1.0, 0.6, 0.1, 0.6, 1.0, -0.3, 0.1, -0.3, 1.0]);
        let s = [3e6, 1.0, 2e-2];
        let a = DMatrix::from_fn(3, 3, |i, j| s[i] * c[(i, j)] * s[j]);
        assert!(
            spd_cholesky(a.clone()).is_none(),
            "the relative floor refuses it"
        );
        let f = ScaledCholesky::new(a.clone()).unwrap_or_else(|| panic!("well conditioned"));
        let x = DVector::from_vec(vec![2e-6, -0.3, 40.0]);
        let b = &a * &x;
        let solved = f.solve(&b);
        for i in 0..3 {
            assert!(((solved[i] - x[i]) / x[i]).abs() < 1e-12, "{solved} {x}");
        }
        // A^-1 = S^-1 C^-1 S^-1, entry by entry to rounding (A A^-1 itself carries the
        // rounding of its large entries into its small ones)
        let inv = f.inverse();
        let c_inv = c
            .clone()
            .try_inverse()
            .unwrap_or_else(|| panic!("invertible"));
        for i in 0..3 {
            for j in 0..3 {
                let scaled = inv[(i, j)] * s[i] * s[j];
                assert!((scaled - c_inv[(i, j)]).abs() < 1e-12, "{inv} {c_inv}");
            }
        }
        let singular = DMatrix::from_row_slice(2, 2, &[1e12, 1e6, 1e6, 1.0]);
        assert!(ScaledCholesky::new(singular).is_none());
        let negative = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        assert!(ScaledCholesky::new(negative).is_none());
    }

    #[test]
    fn a_plane_fit_recovers_a_tilted_plane_and_ransac_ignores_outliers() {
        let normal = Vector3::new(0.3, -0.2, 1.0).normalize();
        let c = Vector3::new(1000.0, 2000.0, 50.0);
        let (e1, e2) = (
            Vector3::new(1.0, 0.0, -0.3).normalize(),
            normal.cross(&(Vector3::new(1.0, 0.0, -0.3).normalize())),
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
            pts.push(c + Vector3::new(k as f64 * 0.5, 3.0, 8.0));
        }
        let (robust, mask) = ransac_plane(&pts, 0.05, 200, 1).unwrap_or_else(|| panic!("ransac"));
        assert!((robust.normal - normal).norm() < 1e-3);
        assert_eq!(mask.iter().filter(|m| **m).count(), 400);
    }

    #[test]
    fn two_roof_planes_meet_in_their_ridge_and_four_faces_in_their_apex() {
        let apex = Vector3::new(10.0, 20.0, 30.0);
        let face = |n: Vector3<f64>| Plane {
            normal: n.normalize(),
            centroid_m: apex - Vector3::new(n.x, n.y, 0.0).normalize() * (-5.0)
                + Vector3::new(0.0, 0.0, -5.0 * (n.x * n.x + n.y * n.y).sqrt() / n.z),
            rmse_m: 0.0,
            axes: [Vector3::zeros(); 2],
            spread_m: [0.0; 2],
        };
        // faces through the apex: centroid moved along the face's downhill direction
        let mk = |n: Vector3<f64>| {
            let n = n.normalize();
            let down = Vector3::new(n.x, n.y, 0.0).normalize();
            let slope = (n.x * n.x + n.y * n.y).sqrt() / n.z;
            Plane {
                centroid_m: apex + down * 5.0 - Vector3::new(0.0, 0.0, 5.0 * slope),
                ..face(n)
            }
        };
        let faces = [
            mk(Vector3::new(0.6, 0.0, 1.0)),
            mk(Vector3::new(-0.6, 0.0, 1.0)),
            mk(Vector3::new(0.0, 0.6, 1.0)),
            mk(Vector3::new(0.0, -0.6, 1.0)),
        ];
        let x = intersect_planes(&faces).unwrap_or(Vector3::zeros());
        assert!((x - apex).norm() < 1e-9, "{x:?}");
        let (p, d) = intersect_two_planes(&faces[0], &faces[1])
            .unwrap_or((Vector3::zeros(), Vector3::zeros()));
        assert!(d.x.abs() < 1e-12 && d.z.abs() < 1e-12);
        assert!((p.x - apex.x).abs() < 1e-9 && (p.z - apex.z).abs() < 1e-9);
    }

    #[test]
    fn the_eigen_decomposition_finds_the_eigenvalues_of_a_symmetric_matrix() {
        let (vals, vecs) = sym3_eigen(Matrix3::new(2.0, 1.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 5.0));
        assert!((vals[0] - 1.0).abs() < 1e-12 && (vals[1] - 3.0).abs() < 1e-12);
        assert!((vals[2] - 5.0).abs() < 1e-12);
        assert!((vecs[0].x + vecs[0].y).abs() < 1e-12);
    }
}
