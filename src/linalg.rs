//! The crate's 3-D linear algebra is nalgebra's: `Vector3<f64>` for vectors, `Rotation3<f64>`
//! for the rotations between frames, `Matrix3<f64>` for other 3x3 matrices (Jacobian blocks,
//! covariances). This module holds the few pieces FORMATS.md section 1 fixes beyond that: the
//! elementary rotations, the rotation vector of a rotation, and the `{x, y, z}` form in which
//! serialised vectors are written.
//!
//! Matrices act on column vectors (`R * v`) and are indexed `m[(row, col)]`. A rotation that
//! takes coordinates from frame `a` to frame `b` is named `a_to_b`; they compose right to left:
//! `scanner_to_ecef = ned_to_ecef * body_to_ned * scanner_to_body`.
//!
//! The elementary rotations are the right-handed (active) ones of the contract:
//! `Rx(a) = [[1,0,0],[0,c,-s],[0,s,c]]`, `Ry(a) = [[c,0,s],[0,1,0],[-s,0,c]]`,
//! `Rz(a) = [[c,-s,0],[s,c,0],[0,0,1]]`, angles in radians. The attitude and boresight order
//! `Rz(heading) Ry(pitch) Rx(roll)` is nalgebra's `Rotation3::from_euler_angles(roll, pitch,
//! heading)` (a test below holds the two equal).
//!
//! ```
//! use lidarmill::linalg::{rot_x, rot_y, rot_z};
//! use nalgebra::{Rotation3, Vector3};
//! let (roll_rad, pitch_rad, heading_rad) = (0.01, -0.02, 1.2);
//! let body_to_ned = Rotation3::from_euler_angles(roll_rad, pitch_rad, heading_rad);
//! let product = rot_z(heading_rad) * rot_y(pitch_rad) * rot_x(roll_rad);
//! let v = Vector3::new(1.0, 2.0, 3.0);
//! assert!((body_to_ned * v - product * v).norm() < 1e-15);
//! ```

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// `Rx(angle_rad)`: right-handed rotation about x, its entries exactly `1`, `0`, `+-sin`, `cos`
/// (nalgebra's axis-angle constructor gives `(1 - cos) + cos` on the axis, off by an ulp).
pub fn rot_x(angle_rad: f64) -> Rotation3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c))
}

/// `Ry(angle_rad)`: right-handed rotation about y.
pub fn rot_y(angle_rad: f64) -> Rotation3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Rotation3::from_matrix_unchecked(Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c))
}

/// `Rz(angle_rad)`: right-handed rotation about z.
pub fn rot_z(angle_rad: f64) -> Rotation3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Rotation3::from_matrix_unchecked(Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
}

/// The rotation vector (axis times angle, radians) of a rotation: the inverse of
/// `Rotation3::new`. It goes through the unit quaternion, whose angle nalgebra takes as
/// `2 atan2(|v|, w)`: exact for small angles, where `Rotation3::scaled_axis` (the angle from
/// `acos((trace - 1) / 2)`) returns zero below about 1e-8 rad and loses digits up to about 1e-4
/// rad, the range of the rotation between neighbouring trajectory records.
pub fn log_rotation(r: &Rotation3<f64>) -> Vector3<f64> {
    UnitQuaternion::from_rotation_matrix(r).scaled_axis()
}

/// Serde for a `Vector3<f64>` field as `{"x": .., "y": .., "z": ..}`, the form the crate's
/// JSON files have always had (nalgebra's own serde would write `[x, y, z]`):
/// `#[serde(with = "crate::linalg::xyz")]`.
pub mod xyz {
    use nalgebra::Vector3;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct Xyz {
        x: f64,
        y: f64,
        z: f64,
    }

    pub fn serialize<S: Serializer>(v: &Vector3<f64>, s: S) -> Result<S::Ok, S::Error> {
        Xyz {
            x: v.x,
            y: v.y,
            z: v.z,
        }
        .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vector3<f64>, D::Error> {
        let Xyz { x, y, z } = Xyz::deserialize(d)?;
        Ok(Vector3::new(x, y, z))
    }

    /// The same for a `Vec<Vector3<f64>>`: `[{"x": .., "y": .., "z": ..}, ...]`.
    pub mod vec {
        use super::Xyz;
        use nalgebra::Vector3;
        use serde::{Deserialize, Deserializer, Serializer};

        pub fn serialize<S: Serializer>(v: &[Vector3<f64>], s: S) -> Result<S::Ok, S::Error> {
            s.collect_seq(v.iter().map(|p| Xyz {
                x: p.x,
                y: p.y,
                z: p.z,
            }))
        }

        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vector3<f64>>, D::Error> {
            let v = Vec::<Xyz>::deserialize(d)?;
            Ok(v.into_iter().map(|p| Vector3::new(p.x, p.y, p.z)).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::{Deserialize, Serialize};

    fn max_abs_diff(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
        (a.matrix() - b.matrix()).amax()
    }

    #[test]
    fn elementary_rotations_turn_axes_right_handed() {
        let q = std::f64::consts::FRAC_PI_2;
        // Rz(90 deg) takes x to y, Rx(90 deg) takes y to z, Ry(90 deg) takes z to x.
        let x = rot_z(q) * Vector3::new(1.0, 0.0, 0.0);
        assert!((x - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-15);
        let y = rot_x(q) * Vector3::new(0.0, 1.0, 0.0);
        assert!((y - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-15);
        let z = rot_y(q) * Vector3::new(0.0, 0.0, 1.0);
        assert!((z - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-15);
    }

    #[test]
    fn nalgebra_euler_angles_are_the_contracts_z_y_x_order() {
        for (roll, pitch, heading) in [(0.3, -1.1, 2.9), (-0.04, 0.038, 0.056), (1.0, 0.5, -3.0)] {
            let nalgebra = Rotation3::from_euler_angles(roll, pitch, heading);
            let contract = rot_z(heading) * rot_y(pitch) * rot_x(roll);
            assert!(max_abs_diff(&nalgebra, &contract) < 1e-15);
        }
    }

    #[test]
    fn exp_and_log_of_a_rotation_are_inverse() {
        let r = Rotation3::from_euler_angles(0.01, -0.02, 0.03);
        let w = log_rotation(&r);
        assert!(max_abs_diff(&Rotation3::new(w), &r) < 1e-15);
        // the rotation vector of Rx(a) is (a, 0, 0), also where acos of the trace cannot see it
        for a in [1e-4, 1e-7, 3e-10] {
            let w = log_rotation(&rot_x(a));
            assert!(
                (w - Vector3::new(a, 0.0, 0.0)).norm() < 1e-18 + a * 1e-15,
                "{a}: {w}"
            );
        }
        let tiny = Rotation3::from_euler_angles(1e-10, 2e-10, -3e-10);
        assert!(max_abs_diff(&Rotation3::new(log_rotation(&tiny)), &tiny) < 1e-18);
    }

    #[test]
    fn transpose_of_a_rotation_is_its_inverse() {
        let r = Rotation3::from_euler_angles(0.3, -1.1, 2.9);
        assert!(max_abs_diff(&(r * r.transpose()), &Rotation3::identity()) < 1e-15);
    }

    #[derive(Serialize, Deserialize, PartialEq, Debug)]
    struct Holder {
        #[serde(with = "xyz")]
        lever_arm_body_m: Vector3<f64>,
        #[serde(with = "xyz::vec")]
        corners_m: Vec<Vector3<f64>>,
    }

    #[test]
    fn a_serialised_vector_keeps_its_x_y_z_object_form() {
        let h = Holder {
            lever_arm_body_m: Vector3::new(0.12, -0.35, 0.21),
            corners_m: vec![Vector3::new(1.0, 2.5, -3.0)],
        };
        let json = serde_json::to_string(&h).unwrap_or_default();
        assert_eq!(
            json,
            r#"{"lever_arm_body_m":{"x":0.12,"y":-0.35,"z":0.21},"corners_m":[{"x":1.0,"y":2.5,"z":-3.0}]}"#
        );
        let back: Holder = serde_json::from_str(&json).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, h);
    }
}
