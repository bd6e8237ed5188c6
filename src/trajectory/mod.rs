//! A time-indexed trajectory: position and attitude of the IMU (the body frame, x forward,
//! y right, z down) against time, with interpolation, gaps and a cursor for sequential lookups.
//!
//! Input samples carry geodetic position on WGS84 (`lat_rad`, `lon_rad`, `h_m` ellipsoidal) and
//! the attitude of FORMATS.md section 1, `R_n_b = Rz(heading) Ry(pitch) Rx(roll)` with the
//! *true* heading (for SBET: `platform_heading - wander`, see [`TrajectorySample::from_sbet`]).
//!
//! For each record `i` the trajectory keeps the ECEF position `P_i` and the body-to-ECEF
//! rotation `R_i = R_e_n(lat_i, lon_i) R_n_b,i`, and for each interval the rotation vector
//! `w_i = log(R_i^T R_{i+1})` (body frame). At a time `t = t_i + f (t_{i+1} - t_i)`:
//!
//! ```text
//! P(t) = P_i + f (P_{i+1} - P_i)
//! R(t) = R_i exp(f [w_i]x)      (slerp: the shorter arc, whatever the Euler angles do)
//! ```
//!
//! This is the slerp that FORMATS.md section 1 allows; the heading wraps at +-180 deg without
//! special cases because no Euler angle is interpolated. `exp` is Rodrigues' formula
//! `I + a [w]x + b [w]x^2` with `a = sin(f|w|)/|w|` and `b = (1 - cos(f|w|))/|w|^2` taken to
//! their series' second terms, `a = f - f^3 |w|^2 / 6`, `b = f^2/2 - f^4 |w|^2 / 24`, whose
//! error `|f w|^5 / 120` is below 1e-15 rad for rotation rates up to 60 deg/s at 200 Hz. Interpolating the position linearly in ECEF
//! instead of in latitude, longitude and height differs by less than 1e-6 m at 200 Hz.
//!
//! Two records further apart than [`MAX_GAP_S`] (0.1 s) bound a *gap*: a time inside it has no
//! trajectory value, as has a time before the first or after the last record. Lookups return
//! which of these applies, so that the caller counts the pulse instead of extrapolating.

use crate::geodesy::{Ecef, Geodetic, WGS84, ned_to_ecef};
use crate::linalg::log_rotation;
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::Serialize;

/// Records further apart than this (s) bound a gap.
pub const MAX_GAP_S: f64 = 0.1;

/// One trajectory record: time (s), geodetic position (WGS84) and attitude (radians).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct TrajectorySample {
    pub time_s: f64,
    pub lat_rad: f64,
    pub lon_rad: f64,
    pub h_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// True heading, clockwise from north.
    pub heading_rad: f64,
}

impl TrajectorySample {
    /// From the SBET's fields: `true heading = platform_heading - wander`.
    #[allow(clippy::too_many_arguments)]
    pub fn from_sbet(
        time_s: f64,
        lat_rad: f64,
        lon_rad: f64,
        alt_m: f64,
        roll_rad: f64,
        pitch_rad: f64,
        platform_heading_rad: f64,
        wander_rad: f64,
    ) -> Self {
        TrajectorySample {
            time_s,
            lat_rad,
            lon_rad,
            h_m: alt_m,
            roll_rad,
            pitch_rad,
            heading_rad: platform_heading_rad - wander_rad,
        }
    }
}

/// Errors building a trajectory.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TrajectoryError {
    #[error("trajectory has {0} records; at least 2 are needed")]
    TooFewRecords(usize),
    #[error("trajectory record {index}: time {time_s} s does not increase from {previous_s} s")]
    TimeNotIncreasing {
        index: usize,
        time_s: f64,
        previous_s: f64,
    },
    #[error("trajectory record {index}: non-finite or out-of-range value")]
    BadValue { index: usize },
}

/// A time span without trajectory (seconds).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct Gap {
    pub start_s: f64,
    pub end_s: f64,
}

/// Where a time falls.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Lookup {
    /// Inside interval `index` (between records `index` and `index + 1`) at `fraction` in [0, 1].
    Inside { index: usize, fraction: f64 },
    /// Before the first record or after the last.
    Outside,
    /// Inside a gap longer than [`MAX_GAP_S`].
    InGap,
}

/// Interpolated pose: ECEF position of the IMU and the body-to-ECEF rotation.
#[derive(Clone, Copy, Debug)]
pub struct Pose {
    pub position_ecef_m: Vector3<f64>,
    pub body_to_ecef: Rotation3<f64>,
}

/// Mean latitude and longitude (degrees) of samples, as [`Trajectory::mean_lat_lon_deg`]
/// (the longitude averaged as a unit vector).
pub fn mean_lat_lon_deg(samples: &[TrajectorySample]) -> (f64, f64) {
    let n = samples.len() as f64;
    let lat = samples.iter().map(|s| s.lat_rad).sum::<f64>() / n;
    let (sx, cx) = samples.iter().fold((0.0, 0.0), |(a, b), s| {
        (a + s.lon_rad.sin(), b + s.lon_rad.cos())
    });
    (lat.to_degrees(), sx.atan2(cx).to_degrees())
}

/// A time-indexed trajectory with precomputed ECEF poses.
#[derive(Clone, Debug)]
pub struct Trajectory {
    samples: Vec<TrajectorySample>,
    position_ecef_m: Vec<Vector3<f64>>,
    body_to_ecef: Vec<Rotation3<f64>>,
    /// Local down (the inward ellipsoid normal) at each record in that record's body frame
    /// (x forward, y right, z down): `R_i^T down_i`.
    down_body: Vec<Vector3<f64>>,
    /// The rotation vector `w_i` of each interval (body frame, rad) and `|w_i|^2` (rad^2).
    interval_rotation: Vec<(Vector3<f64>, f64)>,
    gaps: Vec<Gap>,
}

impl Trajectory {
    /// Builds the trajectory; times must increase strictly.
    pub fn new(samples: Vec<TrajectorySample>) -> Result<Trajectory, TrajectoryError> {
        if samples.len() < 2 {
            return Err(TrajectoryError::TooFewRecords(samples.len()));
        }
        let mut position_ecef_m = Vec::with_capacity(samples.len());
        let mut body_to_ecef = Vec::with_capacity(samples.len());
        let mut down_body = Vec::with_capacity(samples.len());
        for (index, s) in samples.iter().enumerate() {
            let finite = [
                s.time_s,
                s.lat_rad,
                s.lon_rad,
                s.h_m,
                s.roll_rad,
                s.pitch_rad,
                s.heading_rad,
            ]
            .iter()
            .all(|v| v.is_finite());
            if !finite || s.lat_rad.abs() > std::f64::consts::FRAC_PI_2 {
                return Err(TrajectoryError::BadValue { index });
            }
            if index > 0 && s.time_s <= samples[index - 1].time_s {
                return Err(TrajectoryError::TimeNotIncreasing {
                    index,
                    time_s: s.time_s,
                    previous_s: samples[index - 1].time_s,
                });
            }
            let Ecef(p) = WGS84.to_ecef(Geodetic {
                lat_rad: s.lat_rad,
                lon_rad: s.lon_rad,
                h_m: s.h_m,
            });
            position_ecef_m.push(p);
            let body_to_ned = Rotation3::from_euler_angles(s.roll_rad, s.pitch_rad, s.heading_rad);
            let ned = ned_to_ecef(s.lat_rad, s.lon_rad);
            down_body.push(body_to_ned.transpose() * Vector3::new(0.0, 0.0, 1.0));
            body_to_ecef.push(ned * body_to_ned);
        }
        let mut interval_rotation = Vec::with_capacity(samples.len() - 1);
        let mut gaps = Vec::new();
        for i in 0..samples.len() - 1 {
            let relative = body_to_ecef[i].transpose() * body_to_ecef[i + 1];
            let w = log_rotation(&relative);
            interval_rotation.push((w, w.dot(&w)));
            if samples[i + 1].time_s - samples[i].time_s > MAX_GAP_S {
                gaps.push(Gap {
                    start_s: samples[i].time_s,
                    end_s: samples[i + 1].time_s,
                });
            }
        }
        Ok(Trajectory {
            samples,
            position_ecef_m,
            body_to_ecef,
            down_body,
            interval_rotation,
            gaps,
        })
    }

    pub fn samples(&self) -> &[TrajectorySample] {
        &self.samples
    }
    pub fn len(&self) -> usize {
        self.samples.len()
    }
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
    pub fn start_s(&self) -> f64 {
        self.samples[0].time_s
    }
    pub fn end_s(&self) -> f64 {
        self.samples[self.samples.len() - 1].time_s
    }
    pub fn gaps(&self) -> &[Gap] {
        &self.gaps
    }

    /// Mean latitude and longitude (degrees), for choosing a UTM zone. The longitude is averaged
    /// as a unit vector, so a flight across the antimeridian gets +-180, not 0.
    pub fn mean_lat_lon_deg(&self) -> (f64, f64) {
        mean_lat_lon_deg(&self.samples)
    }

    /// Binary search for `t`.
    pub fn lookup(&self, time_s: f64) -> Lookup {
        let n = self.samples.len();
        if !(time_s >= self.samples[0].time_s && time_s <= self.samples[n - 1].time_s) {
            return Lookup::Outside;
        }
        // index of the last record with time <= t, capped at n - 2
        let upper = self.samples.partition_point(|s| s.time_s <= time_s);
        let index = upper.saturating_sub(1).min(n - 2);
        self.classify(index, time_s)
    }

    fn classify(&self, index: usize, time_s: f64) -> Lookup {
        let t0 = self.samples[index].time_s;
        let t1 = self.samples[index + 1].time_s;
        let dt = t1 - t0;
        if dt > MAX_GAP_S {
            // a time exactly on a record bounding the gap is still a record
            if time_s == t0 {
                return Lookup::Inside {
                    index,
                    fraction: 0.0,
                };
            }
            if time_s == t1 {
                return Lookup::Inside {
                    index,
                    fraction: 1.0,
                };
            }
            return Lookup::InGap;
        }
        Lookup::Inside {
            index,
            fraction: (time_s - t0) / dt,
        }
    }

    /// The interpolated pose in interval `index` at `fraction` (see the module docs):
    /// `R_i E(f)` with `E` of [`Trajectory::interval_step`], as a matrix.
    #[inline]
    pub fn pose_at(&self, index: usize, fraction: f64) -> Pose {
        Pose {
            position_ecef_m: self.position_at(index, fraction),
            body_to_ecef: self.body_to_ecef[index]
                * self.interval_step(index, fraction).to_matrix(),
        }
    }

    /// The rotation from record `index`'s body frame to the interpolated one at `fraction`
    /// (`exp(f [w_i]x)` by the series of the module docs), to apply to vectors: the interpolated
    /// pose is `R_i * E`.
    #[inline]
    pub fn interval_step(&self, index: usize, fraction: f64) -> SmallRotation {
        let (w, angle2) = self.interval_rotation[index];
        let f2 = fraction * fraction;
        SmallRotation {
            w,
            a: fraction * (1.0 - f2 * angle2 / 6.0),
            b: f2 * (0.5 - f2 * angle2 / 24.0),
        }
    }

    /// ECEF position (m) at record `index`, `fraction` of the way to the next.
    #[inline]
    pub fn position_at(&self, index: usize, fraction: f64) -> Vector3<f64> {
        let p0 = self.position_ecef_m[index];
        p0 + (self.position_ecef_m[index + 1] - p0) * fraction
    }

    /// Body-to-ECEF rotation of record `index`.
    #[inline]
    pub fn record_body_to_ecef(&self, index: usize) -> &Rotation3<f64> {
        &self.body_to_ecef[index]
    }

    /// The local down direction at record `index` in that record's body frame.
    #[inline]
    pub fn down_body(&self, index: usize) -> Vector3<f64> {
        self.down_body[index]
    }

    /// The pose at `time_s`, or why there is none.
    pub fn pose(&self, time_s: f64) -> Result<Pose, Lookup> {
        match self.lookup(time_s) {
            Lookup::Inside { index, fraction } => Ok(self.pose_at(index, fraction)),
            other => Err(other),
        }
    }

    /// A cursor for lookups at non-decreasing times: O(1) per lookup.
    pub fn cursor(&self) -> Cursor<'_> {
        Cursor {
            trajectory: self,
            index: 0,
        }
    }
}

/// A small rotation `E = I + a [w]x + b [w]x^2` (Rodrigues' form), applied to vectors with two
/// cross products instead of a matrix.
#[derive(Clone, Copy, Debug)]
pub struct SmallRotation {
    w: Vector3<f64>,
    a: f64,
    b: f64,
}

impl SmallRotation {
    /// `E v`.
    #[inline]
    pub fn apply(&self, v: Vector3<f64>) -> Vector3<f64> {
        let wv = self.w.cross(&v);
        v + wv * self.a + self.w.cross(&wv) * self.b
    }
    /// `E` as a matrix, `I + a [w]x + b [w]x^2`.
    pub fn to_matrix(&self) -> Rotation3<f64> {
        let k = self.w.cross_matrix();
        Rotation3::from_matrix_unchecked(Matrix3::identity() + k * self.a + (k * k) * self.b)
    }
    /// `E^T v` (the inverse rotation: `[w]x` is antisymmetric, `[w]x^2` symmetric).
    #[inline]
    pub fn apply_transpose(&self, v: Vector3<f64>) -> Vector3<f64> {
        let wv = self.w.cross(&v);
        v - wv * self.a + self.w.cross(&wv) * self.b
    }
}

/// Sequential lookups: remembers the last interval; falls back to binary search on a jump.
pub struct Cursor<'a> {
    trajectory: &'a Trajectory,
    index: usize,
}

impl Cursor<'_> {
    #[inline]
    pub fn lookup(&mut self, time_s: f64) -> Lookup {
        let s = &self.trajectory.samples;
        let i = self.index;
        let last = s.len() - 2;
        // intervals are half-open [t_i, t_i+1), but for the last, as in `Trajectory::lookup`
        let inside = |j: usize| {
            time_s >= s[j].time_s
                && (time_s < s[j + 1].time_s || j == last && time_s == s[j + 1].time_s)
        };
        if inside(i) {
            return self.trajectory.classify(i, time_s);
        }
        if i < last && inside(i + 1) {
            self.index = i + 1;
            return self.trajectory.classify(i + 1, time_s);
        }
        let result = self.trajectory.lookup(time_s);
        if let Lookup::Inside { index, .. } = result {
            self.index = index;
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn level(time_s: f64, heading_deg: f64) -> TrajectorySample {
        TrajectorySample {
            time_s,
            lat_rad: 0.5,
            lon_rad: 1.9,
            h_m: 1000.0,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            heading_rad: heading_deg.to_radians(),
        }
    }

    /// Heading of an interpolated pose, from `R_n_b = R_e_n^T R_e_b`.
    fn heading_deg(t: &Trajectory, time_s: f64) -> f64 {
        let pose = t
            .pose(time_s)
            .unwrap_or_else(|l| panic!("no pose at {time_s}: {l:?}"));
        let s = t.samples()[0];
        let body_to_ned = ned_to_ecef(s.lat_rad, s.lon_rad).transpose() * pose.body_to_ecef;
        body_to_ned[(1, 0)].atan2(body_to_ned[(0, 0)]).to_degrees()
    }

    #[test]
    fn a_heading_crossing_180_degrees_interpolates_along_the_short_arc() {
        let t = Trajectory::new(vec![level(0.0, 179.9), level(0.005, -179.9)])
            .unwrap_or_else(|e| panic!("{e}"));
        let mid = heading_deg(&t, 0.0025);
        assert!((mid.abs() - 180.0).abs() < 1e-10, "mid heading {mid}");
        let quarter = heading_deg(&t, 0.00125);
        assert!(
            (quarter - 179.95).abs() < 1e-10,
            "quarter heading {quarter}"
        );
    }

    #[test]
    fn sbet_true_heading_is_platform_heading_minus_wander() {
        let s = TrajectorySample::from_sbet(0.0, 0.1, 0.2, 3.0, 0.0, 0.0, 1.0, 0.25);
        assert_eq!(s.heading_rad, 0.75);
    }

    #[test]
    fn interpolated_roll_matches_linear_roll_for_a_roll_only_motion() {
        let mut a = level(10.0, 30.0);
        let mut b = level(10.005, 30.0);
        a.roll_rad = 0.01;
        b.roll_rad = 0.02;
        let t = Trajectory::new(vec![a, b]).unwrap_or_else(|e| panic!("{e}"));
        let pose = t.pose(10.002).unwrap_or_else(|l| panic!("{l:?}"));
        let expect = ned_to_ecef(a.lat_rad, a.lon_rad)
            * Rotation3::from_euler_angles(0.014, 0.0, 30f64.to_radians());
        let worst = (pose.body_to_ecef.matrix() - expect.matrix()).amax();
        assert!(worst < 1e-12, "worst {worst}");
    }

    #[test]
    fn the_interval_step_applied_to_vectors_equals_the_interpolated_pose() {
        let mut a = level(10.0, 30.0);
        let mut b = level(10.005, 30.3);
        a.roll_rad = 0.01;
        b.roll_rad = 0.03;
        b.pitch_rad = -0.02;
        let t = Trajectory::new(vec![a, b]).unwrap_or_else(|e| panic!("{e}"));
        let v = Vector3::new(3.0, -40.0, 2900.0);
        for f in [0.0, 0.3, 0.77, 1.0] {
            let pose = t.pose_at(0, f);
            let e = t.interval_step(0, f);
            let fast = *t.record_body_to_ecef(0) * e.apply(v);
            assert!((fast - pose.body_to_ecef * v).norm() < 1e-9, "f {f}");
            // E^T E = I to the series' order: |f w|^5 / 120 relative, here (a very fast
            // 0.03 rad in 5 ms) 2e-10 of the 2.9 km vector
            let back = e.apply_transpose(e.apply(v));
            assert!((back - v).norm() < 1e-6);
            assert!((t.position_at(0, f) - pose.position_ecef_m).norm() < 1e-9);
            // the body-frame down of the interpolated pose
            let down_e = ned_to_ecef(a.lat_rad, a.lon_rad)
                .matrix()
                .column(2)
                .into_owned();
            let down_b = e.apply_transpose(t.down_body(0));
            assert!((down_b - pose.body_to_ecef.transpose() * down_e).norm() < 1e-12);
        }
    }

    #[test]
    fn times_outside_and_in_gaps_have_no_pose() {
        let t = Trajectory::new(vec![
            level(0.0, 0.0),
            level(0.005, 0.0),
            level(0.5, 0.0),
            level(0.505, 0.0),
        ])
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            t.gaps(),
            &[Gap {
                start_s: 0.005,
                end_s: 0.5
            }]
        );
        assert_eq!(t.lookup(-0.001), Lookup::Outside);
        assert_eq!(t.lookup(0.506), Lookup::Outside);
        assert_eq!(t.lookup(0.2), Lookup::InGap);
        assert!(matches!(t.lookup(0.502), Lookup::Inside { index: 2, .. }));
        assert!(
            matches!(t.lookup(0.505), Lookup::Inside { index: 2, fraction } if fraction == 1.0)
        );
    }

    #[test]
    fn cursor_agrees_with_binary_search_on_sequential_and_jumping_times() {
        let samples: Vec<_> = (0..1000)
            .map(|i| level(i as f64 * 0.005, i as f64 * 0.1))
            .collect();
        let t = Trajectory::new(samples).unwrap_or_else(|e| panic!("{e}"));
        let mut c = t.cursor();
        let times = (0..20000)
            .map(|k| k as f64 * 0.00025)
            .chain([3.0, 0.1, 4.99, 7.0, 0.0]);
        for time_s in times {
            assert_eq!(c.lookup(time_s), t.lookup(time_s), "at {time_s}");
        }
    }

    #[test]
    fn times_that_do_not_increase_are_refused() {
        let e = Trajectory::new(vec![level(1.0, 0.0), level(1.0, 0.0)]);
        assert!(matches!(
            e,
            Err(TrajectoryError::TimeNotIncreasing { index: 1, .. })
        ));
        assert_eq!(
            Trajectory::new(vec![level(1.0, 0.0)]).err(),
            Some(TrajectoryError::TooFewRecords(1))
        );
    }
}
