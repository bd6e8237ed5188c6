//! Small fixed-size linear algebra: 3-vectors, 3x3 matrices and the elementary rotations of
//! FORMATS.md section 1.
//!
//! Matrices are row-major (`m[row][col]`) and act on column vectors (`R * v`). A matrix that
//! takes coordinates from frame `a` to frame `b` is named `a_to_b`; they compose right to left:
//! `scanner_to_ecef = ned_to_ecef * body_to_ned * scanner_to_body`.
//!
//! The elementary rotations are the right-handed (active) ones of the contract:
//! `Rx(a) = [[1,0,0],[0,c,-s],[0,s,c]]`, `Ry(a) = [[c,0,s],[0,1,0],[-s,0,c]]`,
//! `Rz(a) = [[c,-s,0],[s,c,0],[0,0,1]]`, angles in radians.

use serde::{Deserialize, Serialize};
use std::ops::{Add, AddAssign, Mul, Neg, Sub};

/// A 3-vector of `f64`; what frame and unit it holds is said by the name of the binding.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vec3 {
    pub const ZERO: Vec3 = Vec3 {
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };

    #[inline]
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Vec3 { x, y, z }
    }
    #[inline]
    pub const fn from_array(a: [f64; 3]) -> Self {
        Vec3 {
            x: a[0],
            y: a[1],
            z: a[2],
        }
    }
    #[inline]
    pub const fn to_array(self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
    #[inline]
    pub fn dot(self, o: Vec3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    #[inline]
    pub fn cross(self, o: Vec3) -> Vec3 {
        Vec3::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }
    #[inline]
    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }
    /// The unit vector along `self`; a zero vector stays zero.
    #[inline]
    pub fn normalized(self) -> Vec3 {
        let n = self.norm();
        if n > 0.0 { self * (1.0 / n) } else { self }
    }
    #[inline]
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}

impl Add for Vec3 {
    type Output = Vec3;
    #[inline]
    fn add(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl AddAssign for Vec3 {
    #[inline]
    fn add_assign(&mut self, o: Vec3) {
        *self = *self + o;
    }
}
impl Sub for Vec3 {
    type Output = Vec3;
    #[inline]
    fn sub(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl Mul<f64> for Vec3 {
    type Output = Vec3;
    #[inline]
    fn mul(self, s: f64) -> Vec3 {
        Vec3::new(self.x * s, self.y * s, self.z * s)
    }
}
impl Neg for Vec3 {
    type Output = Vec3;
    #[inline]
    fn neg(self) -> Vec3 {
        Vec3::new(-self.x, -self.y, -self.z)
    }
}

/// A 3x3 matrix, row-major.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mat3 {
    pub m: [[f64; 3]; 3],
}

impl Default for Mat3 {
    fn default() -> Self {
        Mat3::IDENTITY
    }
}

impl Mat3 {
    pub const IDENTITY: Mat3 = Mat3 {
        m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };

    /// The matrix whose columns are `c0`, `c1`, `c2`.
    pub fn from_cols(c0: Vec3, c1: Vec3, c2: Vec3) -> Mat3 {
        Mat3 {
            m: [[c0.x, c1.x, c2.x], [c0.y, c1.y, c2.y], [c0.z, c1.z, c2.z]],
        }
    }
    pub fn col(&self, j: usize) -> Vec3 {
        Vec3::new(self.m[0][j], self.m[1][j], self.m[2][j])
    }
    pub fn row(&self, i: usize) -> Vec3 {
        Vec3::from_array(self.m[i])
    }
    pub fn transpose(&self) -> Mat3 {
        let m = &self.m;
        Mat3 {
            m: [
                [m[0][0], m[1][0], m[2][0]],
                [m[0][1], m[1][1], m[2][1]],
                [m[0][2], m[1][2], m[2][2]],
            ],
        }
    }
    /// `Rx(angle_rad)`: right-handed rotation about x.
    pub fn rot_x(angle_rad: f64) -> Mat3 {
        let (s, c) = angle_rad.sin_cos();
        Mat3 {
            m: [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
        }
    }
    /// `Ry(angle_rad)`: right-handed rotation about y.
    pub fn rot_y(angle_rad: f64) -> Mat3 {
        let (s, c) = angle_rad.sin_cos();
        Mat3 {
            m: [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        }
    }
    /// `Rz(angle_rad)`: right-handed rotation about z.
    pub fn rot_z(angle_rad: f64) -> Mat3 {
        let (s, c) = angle_rad.sin_cos();
        Mat3 {
            m: [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
        }
    }
    /// `Rz(z_rad) * Ry(y_rad) * Rx(x_rad)`: the aerospace order used for attitude
    /// (roll x, pitch y, heading z) and for the boresight.
    pub fn from_euler_zyx(x_rad: f64, y_rad: f64, z_rad: f64) -> Mat3 {
        Mat3::rot_z(z_rad) * Mat3::rot_y(y_rad) * Mat3::rot_x(x_rad)
    }
    /// The skew-symmetric matrix `[w]x` with `[w]x * v = w x v`.
    pub fn skew(w: Vec3) -> Mat3 {
        Mat3 {
            m: [[0.0, -w.z, w.y], [w.z, 0.0, -w.x], [-w.y, w.x, 0.0]],
        }
    }
    /// The rotation vector (axis times angle, radians) of a rotation matrix: the inverse of
    /// [`Mat3::exp`]. Accurate for angles well below pi, which is all it is used for (the
    /// rotation between two neighbouring trajectory records).
    pub fn log_rotation(&self) -> Vec3 {
        let m = &self.m;
        let trace = m[0][0] + m[1][1] + m[2][2];
        let cos_angle = ((trace - 1.0) * 0.5).clamp(-1.0, 1.0);
        let angle = cos_angle.acos();
        let v = Vec3::new(m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]);
        // v = 2 sin(angle) * axis
        let sin_angle = (1.0 - cos_angle * cos_angle).max(0.0).sqrt();
        if sin_angle < 1e-9 {
            // angle ~ 0: log(R) = (R - R^T)/2 to first order, exact to O(angle^3)
            v * 0.5
        } else {
            v * (angle / (2.0 * sin_angle))
        }
    }
    /// The rotation matrix of a rotation vector `w` (Rodrigues' formula).
    pub fn exp(w: Vec3) -> Mat3 {
        let angle = w.norm();
        let k = Mat3::skew(w);
        let k2 = k * k;
        let (a, b) = if angle < 1e-6 {
            (1.0 - angle * angle / 6.0, 0.5 - angle * angle / 24.0)
        } else {
            (angle.sin() / angle, (1.0 - angle.cos()) / (angle * angle))
        };
        Mat3::IDENTITY + k.scale(a) + k2.scale(b)
    }
    pub fn scale(&self, s: f64) -> Mat3 {
        let mut out = *self;
        for row in out.m.iter_mut() {
            for v in row.iter_mut() {
                *v *= s;
            }
        }
        out
    }
    pub fn is_finite(&self) -> bool {
        self.m.iter().flatten().all(|v| v.is_finite())
    }
}

impl Add for Mat3 {
    type Output = Mat3;
    fn add(self, o: Mat3) -> Mat3 {
        let mut out = self;
        for (i, row) in out.m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += o.m[i][j];
            }
        }
        out
    }
}

impl Mul for Mat3 {
    type Output = Mat3;
    #[inline]
    fn mul(self, o: Mat3) -> Mat3 {
        let a = &self.m;
        let b = &o.m;
        let mut m = [[0.0; 3]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
            }
        }
        Mat3 { m }
    }
}

impl Mul<Vec3> for Mat3 {
    type Output = Vec3;
    #[inline]
    fn mul(self, v: Vec3) -> Vec3 {
        let m = &self.m;
        Vec3::new(
            m[0][0] * v.x + m[0][1] * v.y + m[0][2] * v.z,
            m[1][0] * v.x + m[1][1] * v.y + m[1][2] * v.z,
            m[2][0] * v.x + m[2][1] * v.y + m[2][2] * v.z,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs_diff(a: &Mat3, b: &Mat3) -> f64 {
        a.m.iter()
            .flatten()
            .zip(b.m.iter().flatten())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn elementary_rotations_turn_axes_right_handed() {
        let q = std::f64::consts::FRAC_PI_2;
        // Rz(90 deg) takes x to y, Rx(90 deg) takes y to z, Ry(90 deg) takes z to x.
        let x = Mat3::rot_z(q) * Vec3::new(1.0, 0.0, 0.0);
        assert!((x - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-15);
        let y = Mat3::rot_x(q) * Vec3::new(0.0, 1.0, 0.0);
        assert!((y - Vec3::new(0.0, 0.0, 1.0)).norm() < 1e-15);
        let z = Mat3::rot_y(q) * Vec3::new(0.0, 0.0, 1.0);
        assert!((z - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-15);
    }

    #[test]
    fn exp_and_log_of_a_rotation_are_inverse() {
        let r = Mat3::from_euler_zyx(0.01, -0.02, 0.03);
        let w = r.log_rotation();
        assert!(max_abs_diff(&Mat3::exp(w), &r) < 1e-15);
        let tiny = Mat3::from_euler_zyx(1e-10, 2e-10, -3e-10);
        assert!(max_abs_diff(&Mat3::exp(tiny.log_rotation()), &tiny) < 1e-18);
    }

    #[test]
    fn transpose_of_a_rotation_is_its_inverse() {
        let r = Mat3::from_euler_zyx(0.3, -1.1, 2.9);
        assert!(max_abs_diff(&(r * r.transpose()), &Mat3::IDENTITY) < 1e-15);
    }
}
