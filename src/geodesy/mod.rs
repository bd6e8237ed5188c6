//! Ellipsoids, geodetic <-> ECEF, local level frames, map projections ([`crs`]), and the
//! geoid's undulation for orthometric heights ([`geoid`]).
//!
//! Geodetic coordinates are `(lat_rad, lon_rad, h_m)`: geodetic latitude and longitude in
//! radians, ellipsoidal height in metres, on an [`Ellipsoid`] (WGS84 unless the output CRS is
//! on another, e.g. CGCS2000's GRS80, whose datum coincides with WGS84 to the centimetre).
//!
//! With `N(lat) = a / sqrt(1 - e^2 sin^2 lat)`, geodetic to ECEF is
//!
//! ```text
//! X = (N + h) cos lat cos lon,  Y = (N + h) cos lat sin lon,  Z = (N (1 - e^2) + h) sin lat
//! ```
//!
//! The inverse is Bowring's (1976) formula, with square roots only
//! ([`Ellipsoid::sin_cos_latitude`]); its error is below 4 micrometres from -500 m to 20 km.
//!
//! The local level frame at a point is north-east-down (NED): [`ned_to_ecef`] has as columns
//! the north, east and down unit vectors in ECEF (FORMATS.md section 1). East-north-up (ENU),
//! used by the simulator's scene, is [`enu_to_ecef`]; the one axis swap between them is
//! [`NED_TO_ENU`].

pub mod crs;
pub mod geoid;
pub mod tmerc;

use nalgebra::{ArrayStorage, Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// A reference ellipsoid: semi-major axis `a_m` (metres) and flattening `f`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ellipsoid {
    pub a_m: f64,
    pub f: f64,
}

/// WGS84 (EPSG:7030): a = 6378137 m, 1/f = 298.257223563.
pub const WGS84: Ellipsoid = Ellipsoid {
    a_m: 6_378_137.0,
    f: 1.0 / 298.257_223_563,
};
/// GRS80 (EPSG:7019), the ellipsoid of CGCS2000 and ETRS89: 1/f = 298.257222101.
pub const GRS80: Ellipsoid = Ellipsoid {
    a_m: 6_378_137.0,
    f: 1.0 / 298.257_222_101,
};

impl Ellipsoid {
    /// Semi-minor axis (m).
    pub fn b_m(&self) -> f64 {
        self.a_m * (1.0 - self.f)
    }
    /// First eccentricity squared.
    pub fn e2(&self) -> f64 {
        self.f * (2.0 - self.f)
    }
    /// Prime vertical radius of curvature `N(lat)` (m).
    pub fn prime_vertical_radius_m(&self, lat_rad: f64) -> f64 {
        let s = lat_rad.sin();
        self.a_m / (1.0 - self.e2() * s * s).sqrt()
    }

    /// Geodetic to ECEF (metres).
    ///
    /// ```
    /// use lidarmill::geodesy::{Geodetic, WGS84};
    /// let p = WGS84.to_ecef(Geodetic::from_degrees(0.0, 0.0, 0.0));
    /// assert!((p.0.x - 6_378_137.0).abs() < 1e-9);
    /// ```
    pub fn to_ecef(&self, g: Geodetic) -> Ecef {
        let (sin_lat, cos_lat) = g.lat_rad.sin_cos();
        let (sin_lon, cos_lon) = g.lon_rad.sin_cos();
        let e2 = self.e2();
        let n_m = self.a_m / (1.0 - e2 * sin_lat * sin_lat).sqrt();
        Ecef(Vector3::new(
            (n_m + g.h_m) * cos_lat * cos_lon,
            (n_m + g.h_m) * cos_lat * sin_lon,
            (n_m * (1.0 - e2) + g.h_m) * sin_lat,
        ))
    }

    /// ECEF to geodetic by Bowring's method (see [`Ellipsoid::sin_cos_latitude`]).
    /// Valid everywhere but within a few kilometres of the earth's centre.
    pub fn to_geodetic(&self, p: Ecef) -> Geodetic {
        let (x, y, z) = (p.0.x, p.0.y, p.0.z);
        let r = (x * x + y * y).sqrt();
        let (sin_lat, cos_lat) = self.sin_cos_latitude(r, z);
        let h_m =
            r * cos_lat + z * sin_lat - self.a_m * (1.0 - self.e2() * sin_lat * sin_lat).sqrt();
        Geodetic {
            lat_rad: sin_lat.atan2(cos_lat),
            lon_rad: y.atan2(x),
            h_m,
        }
    }

    /// Sine and cosine of the geodetic latitude of a point at distance `r_m` from the polar axis
    /// and `z_m` from the equatorial plane, by Bowring's (1976) formula from the parametric
    /// latitude `beta`, with square roots only:
    /// `tan beta = a z / (b r)`, `phi = atan2(z + e'^2 b sin^3 beta, r - e^2 a cos^3 beta)`.
    /// Its error is below 6e-13 rad (4 micrometres) from -500 m to 20 km height at every
    /// latitude (Bowring 1976; tested here against PROJ and by round trips).
    #[inline]
    pub fn sin_cos_latitude(&self, r_m: f64, z_m: f64) -> (f64, f64) {
        let (a, b) = (self.a_m, self.b_m());
        let e2 = self.e2();
        let ep2 = e2 / (1.0 - e2);
        let (sb, cb) = unit(a * z_m, b * r_m);
        unit(z_m + ep2 * b * sb * sb * sb, r_m - e2 * a * cb * cb * cb)
    }
}

/// `(s, c) / |(s, c)|`.
#[inline]
fn unit(s: f64, c: f64) -> (f64, f64) {
    let inv = 1.0 / (s * s + c * c).sqrt();
    (s * inv, c * inv)
}

/// Geodetic coordinates: latitude and longitude in radians, ellipsoidal height in metres.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    pub lat_rad: f64,
    pub lon_rad: f64,
    pub h_m: f64,
}

impl Geodetic {
    pub fn from_degrees(lat_deg: f64, lon_deg: f64, h_m: f64) -> Self {
        Geodetic {
            lat_rad: lat_deg.to_radians(),
            lon_rad: lon_deg.to_radians(),
            h_m,
        }
    }
}

/// Earth-centred, earth-fixed Cartesian coordinates (m).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Ecef(pub Vector3<f64>);

/// The rotation whose columns are the north, east and down unit vectors at `(lat, lon)` in
/// ECEF: `R_e_n` of FORMATS.md section 1, taking NED components to ECEF components.
pub fn ned_to_ecef(lat_rad: f64, lon_rad: f64) -> Rotation3<f64> {
    let (sin_lat, cos_lat) = lat_rad.sin_cos();
    let (sin_lon, cos_lon) = lon_rad.sin_cos();
    let north = Vector3::new(-sin_lat * cos_lon, -sin_lat * sin_lon, cos_lat);
    let east = Vector3::new(-sin_lon, cos_lon, 0.0);
    let down = Vector3::new(-cos_lat * cos_lon, -cos_lat * sin_lon, -sin_lat);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[north, east, down]))
}

/// NED components to ENU components (and back: the matrix is its own inverse).
pub const NED_TO_ENU: Rotation3<f64> = Rotation3::from_matrix_unchecked(
    // column-major storage: the columns are ENU's north, east and down
    Matrix3::from_array_storage(ArrayStorage([
        [0.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0],
    ])),
);

/// The rotation whose columns are the east, north and up unit vectors at `(lat, lon)` in ECEF.
pub fn enu_to_ecef(lat_rad: f64, lon_rad: f64) -> Rotation3<f64> {
    ned_to_ecef(lat_rad, lon_rad) * NED_TO_ENU
}

/// A local east-north-up Cartesian frame with its origin at a geodetic point: the simulator's
/// scene frame.
#[derive(Clone, Copy, Debug)]
pub struct LocalEnu {
    pub origin: Geodetic,
    pub origin_ecef: Ecef,
    pub enu_to_ecef: Rotation3<f64>,
    pub ellipsoid: Ellipsoid,
}

impl LocalEnu {
    pub fn new(ellipsoid: Ellipsoid, origin: Geodetic) -> Self {
        LocalEnu {
            origin,
            origin_ecef: ellipsoid.to_ecef(origin),
            enu_to_ecef: enu_to_ecef(origin.lat_rad, origin.lon_rad),
            ellipsoid,
        }
    }
    /// ENU coordinates (m) to ECEF.
    pub fn to_ecef(&self, enu_m: Vector3<f64>) -> Ecef {
        Ecef(self.origin_ecef.0 + self.enu_to_ecef * enu_m)
    }
    /// ECEF to ENU coordinates (m).
    pub fn from_ecef(&self, p: Ecef) -> Vector3<f64> {
        self.enu_to_ecef.transpose() * (p.0 - self.origin_ecef.0)
    }
    /// An ECEF direction to ENU components.
    pub fn dir_from_ecef(&self, d: Vector3<f64>) -> Vector3<f64> {
        self.enu_to_ecef.transpose() * d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn col(r: &Rotation3<f64>, j: usize) -> Vector3<f64> {
        r.matrix().column(j).into_owned()
    }

    #[test]
    fn geodetic_to_ecef_and_back_stays_below_a_tenth_of_a_millimetre_everywhere() {
        let mut worst_m: f64 = 0.0;
        for lat_i in -90..=90 {
            for &lon_deg in &[-180.0, -135.3, -1e-9, 0.0, 47.2, 179.999_999] {
                for &h_m in &[-500.0, 0.0, 107.7, 3000.0, 12_000.0, 20_000.0] {
                    let g = Geodetic::from_degrees(lat_i as f64, lon_deg, h_m);
                    let e = WGS84.to_ecef(g);
                    let back = WGS84.to_ecef(WGS84.to_geodetic(e));
                    worst_m = worst_m.max((back.0 - e.0).norm());
                    let g2 = WGS84.to_geodetic(e);
                    assert!(
                        (g2.h_m - h_m).abs() < 1e-4,
                        "h at lat {lat_i}: {} vs {h_m}",
                        g2.h_m
                    );
                }
            }
        }
        assert!(worst_m < 1e-4, "worst round trip {worst_m} m");
    }

    #[test]
    fn ned_basis_at_the_equator_and_prime_meridian_points_north_east_down() {
        let r = ned_to_ecef(0.0, 0.0);
        assert!((col(&r, 0) - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-15);
        assert!((col(&r, 1) - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-15);
        assert!((col(&r, 2) - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-15);
    }

    #[test]
    fn enu_up_is_ned_down_reversed() {
        let ned = ned_to_ecef(0.7, -2.1);
        let enu = enu_to_ecef(0.7, -2.1);
        assert!((col(&enu, 0) - col(&ned, 1)).norm() < 1e-15);
        assert!((col(&enu, 1) - col(&ned, 0)).norm() < 1e-15);
        assert!((col(&enu, 2) + col(&ned, 2)).norm() < 1e-15);
    }

    #[test]
    fn local_enu_round_trips_a_point_to_the_micrometre() {
        let frame = LocalEnu::new(WGS84, Geodetic::from_degrees(30.5, 114.3, 25.0));
        let p = Vector3::new(1234.5, -2345.6, 3456.7);
        let back = frame.from_ecef(frame.to_ecef(p));
        assert!((back - p).norm() < 1e-6);
        // the up axis is the ellipsoid normal: a point straight up has the origin's lat/lon
        let up = WGS84.to_geodetic(frame.to_ecef(Vector3::new(0.0, 0.0, 1000.0)));
        assert!((up.h_m - 1025.0).abs() < 1e-6);
        assert!((up.lat_rad - 30.5f64.to_radians()).abs() < 1e-12);
    }
}
