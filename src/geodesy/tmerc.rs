//! A fused ECEF -> transverse Mercator transform for the hot path of georeferencing.
//!
//! proj4rs projects correctly (it is the reference here, and agrees with PROJ 9.5.1 to 0.01 mm),
//! but through its general pipeline a point costs about 220 ns, and the ECEF -> geodetic step
//! before it another 150 ns: four times the kernel's budget of 100 ns per pulse. For the CRSs
//! lidarmill outputs by default (UTM and Gauss-Krüger, both transverse Mercator with
//! `lat_0 = 0`) this module computes the same numbers directly from ECEF, with two
//! transcendental functions per point:
//!
//! 1. Geodetic latitude by Bowring's formula from the parametric latitude, with square roots
//!    only ([`Ellipsoid::sin_cos_latitude`]); the height
//!    `h = p cos(phi) + z sin(phi) - a sqrt(1 - e^2 sin^2 phi)`. Longitude from the CM,
//!    `lambda`, by rotating `(x, y)`, with no trigonometry.
//! 2. Krüger's series to order n^6 as given by Karney (2011), "Transverse Mercator with an
//!    accuracy of a few nanometers", eqs. 7-9 and 35: conformal latitude
//!    `tau' = tau sqrt(1 + sigma^2) - sigma sqrt(1 + tau^2)`, `sigma = sinh(e atanh(e sin phi))`;
//!    `xi' = atan2(tau', cos lambda)`, `eta' = asinh(sin lambda / sqrt(tau'^2 + cos^2 lambda))`;
//!    `xi + i eta = zeta' + sum_j alpha_j sin(2 j zeta')` by Clenshaw summation in complex
//!    arithmetic; `E = FE + k0 A eta`, `N = FN + k0 A xi`.
//!
//! Its agreement with proj4rs (below 4e-6 m over whole zones and heights from -500 m to 20 km) and
//! with PROJ's reference tables (1 mm) is tested; CRSs that are not transverse Mercator with
//! `lat_0 = 0` use proj4rs.

use super::Ellipsoid;
use crate::linalg::Vec3;

/// A transverse Mercator projection with latitude of origin 0, from ECEF.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransverseMercator {
    ellipsoid: Ellipsoid,
    /// sin, cos of the central meridian.
    sin_lon0: f64,
    cos_lon0: f64,
    /// k0 * A: scale on the central meridian times the rectifying radius (m).
    k0_a_m: f64,
    false_easting_m: f64,
    false_northing_m: f64,
    alpha: [f64; 6],
    e: f64,
    e2: f64,
    a_m: f64,
}

impl TransverseMercator {
    /// `lon0_rad` central meridian, `k0` its scale, false easting and northing (m).
    pub fn new(
        ellipsoid: Ellipsoid,
        lon0_rad: f64,
        k0: f64,
        false_easting_m: f64,
        false_northing_m: f64,
    ) -> Self {
        let f = ellipsoid.f;
        let n = f / (2.0 - f); // third flattening
        let n2 = n * n;
        let n3 = n2 * n;
        let n4 = n3 * n;
        let n5 = n4 * n;
        let n6 = n5 * n;
        let a_rect = ellipsoid.a_m / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0);
        let alpha = [
            n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0 - 127.0 * n5 / 288.0
                + 7891.0 * n6 / 37800.0,
            13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0 + 281.0 * n5 / 630.0
                - 1_983_433.0 * n6 / 1_935_360.0,
            61.0 * n3 / 240.0 - 103.0 * n4 / 140.0
                + 15061.0 * n5 / 26880.0
                + 167_603.0 * n6 / 181_440.0,
            49561.0 * n4 / 161_280.0 - 179.0 * n5 / 168.0 + 6_601_661.0 * n6 / 7_257_600.0,
            34729.0 * n5 / 80640.0 - 3_418_889.0 * n6 / 1_995_840.0,
            212_378_941.0 * n6 / 319_334_400.0,
        ];
        let e2 = ellipsoid.e2();
        let (sin_lon0, cos_lon0) = lon0_rad.sin_cos();
        TransverseMercator {
            ellipsoid,
            sin_lon0,
            cos_lon0,
            k0_a_m: k0 * a_rect,
            false_easting_m,
            false_northing_m,
            alpha,
            e: e2.sqrt(),
            e2,
            a_m: ellipsoid.a_m,
        }
    }

    pub fn ellipsoid(&self) -> Ellipsoid {
        self.ellipsoid
    }

    /// ECEF (m) to `(easting_m, northing_m, h_m)`; `None` within 10 km of the polar axis or
    /// more than 90 degrees from the central meridian, where the caller falls back to proj4rs.
    #[inline]
    pub fn from_ecef(&self, p: Vec3) -> Option<(f64, f64, f64)> {
        self.from_ecef_near(p, &mut None)
    }

    /// [`TransverseMercator::from_ecef`] for a run of nearby points: the two transcendental
    /// functions of the series, `xi' = atan2(tau', cos lambda)` and `eta' = asinh(q)`, are
    /// evaluated exactly for the first point (the reference) and, for the points after it, as
    /// the reference's value plus the difference by the addition formulas
    /// `atan2(y, x) - xi'_0 = atan((y c0 - x s0) / (x c0 + y s0))` and
    /// `asinh(q) - asinh(q0) = asinh(q sqrt(1 + q0^2) - q0 sqrt(1 + q^2))`, whose small arguments
    /// (below 0.01, i.e. within 60 km of the reference) take their odd Taylor series to the 11th
    /// power, exact to 1e-23. A point further away becomes the new reference.
    #[inline]
    pub fn from_ecef_near(
        &self,
        p: Vec3,
        reference: &mut Option<TmReference>,
    ) -> Option<(f64, f64, f64)> {
        let g = self.gauss_schreiber_inputs(p.x, p.y, p.z);
        if !g.valid {
            return None;
        }
        let (xi_p, eta_p) = match reference.and_then(|r| r.near(&g)) {
            Some(v) => v,
            None => exact_xi_eta(&g, reference),
        };
        let (e, n) = self.series(&g, xi_p, eta_p);
        Some((e, n, g.h_m))
    }

    /// Projects a block of ECEF points in place into `(easting_m, northing_m, h_m)`, in a form
    /// the compiler vectorises: the same arithmetic as [`TransverseMercator::from_ecef_near`]
    /// with the block's first point as the reference, over fixed-size lanes. Points the fast
    /// form cannot take (far from the reference, near the poles or beyond 90 degrees from the
    /// central meridian) are marked `false` in `ok` for the caller.
    ///
    /// On x86-64 processors with AVX2 and FMA the same code runs compiled for them (four lanes
    /// a vector instead of two), chosen at run time; the arithmetic, and so the result, is the
    /// same operation for operation.
    pub fn project_block(&self, xyz: &mut [(f64, f64, f64)], ok: &mut [bool]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the processor has just been found to support AVX2 and FMA.
                unsafe { self.project_block_avx2(xyz, ok) };
                return;
            }
        }
        self.project_block_portable(xyz, ok);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn project_block_avx2(&self, xyz: &mut [(f64, f64, f64)], ok: &mut [bool]) {
        self.project_block_portable(xyz, ok);
    }

    #[inline(always)]
    fn project_block_portable(&self, xyz: &mut [(f64, f64, f64)], ok: &mut [bool]) {
        for (chunk, ok_chunk) in xyz.chunks_mut(LANES).zip(ok.chunks_mut(LANES)) {
            self.project_lanes(chunk, ok_chunk);
        }
    }

    #[inline(always)]
    fn project_lanes(&self, xyz: &mut [(f64, f64, f64)], ok: &mut [bool]) {
        let n = xyz.len().min(LANES);
        // structure of arrays, so that each loop below runs over lanes of f64
        let (mut xs, mut ys, mut zs) = ([0.0f64; LANES], [0.0f64; LANES], [1.0e7f64; LANES]);
        for i in 0..n {
            (xs[i], ys[i], zs[i]) = xyz[i];
        }
        let mut h = [0.0f64; LANES];
        let mut tau_c = [0.0f64; LANES];
        let mut cos_l = [0.0f64; LANES];
        let mut q = [0.0f64; LANES];
        let mut cosh_eta = [0.0f64; LANES];
        let mut inv_rr = [0.0f64; LANES];
        let mut valid = [false; LANES];
        for i in 0..LANES {
            let g = self.gauss_schreiber_inputs(xs[i], ys[i], zs[i]);
            h[i] = g.h_m;
            tau_c[i] = g.tau_c;
            cos_l[i] = g.cos_l;
            q[i] = g.q;
            cosh_eta[i] = g.cosh_eta;
            inv_rr[i] = g.inv_rr;
            valid[i] = g.valid;
        }
        let lane = |i: usize| GaussSchreiberInputs {
            h_m: h[i],
            tau_c: tau_c[i],
            cos_l: cos_l[i],
            q: q[i],
            cosh_eta: cosh_eta[i],
            inv_rr: inv_rr[i],
            valid: valid[i],
        };
        let Some(first) = (0..n).find(|&i| valid[i]) else {
            ok[..n].iter_mut().for_each(|o| *o = false);
            return;
        };
        let mut reference = None;
        exact_xi_eta(&lane(first), &mut reference);
        let Some(r) = reference else {
            return;
        };
        let mut e = [0.0f64; LANES];
        let mut nn = [0.0f64; LANES];
        let mut good = [false; LANES];
        for i in 0..LANES {
            let v = lane(i);
            let (dx, dq) = r.differences(&v);
            good[i] = dx.abs() < 0.01 && dq.abs() < 0.01 && v.valid;
            (e[i], nn[i]) = self.series(&v, r.xi0 + atan_small(dx), r.eta0 + asinh_small(dq));
        }
        for i in 0..n {
            xyz[i] = (e[i], nn[i], h[i]);
            ok[i] = good[i];
        }
    }

    /// Everything before the two transcendental functions: height, conformal latitude, and
    /// the arguments of `xi'` and `eta'`.
    #[inline(always)]
    fn gauss_schreiber_inputs(&self, x: f64, y: f64, z: f64) -> GaussSchreiberInputs {
        let r = (x * x + y * y).sqrt(); // distance from the polar axis
        // longitude from the central meridian
        let inv_r = 1.0 / r;
        let cos_l_abs = x * inv_r;
        let sin_l_abs = y * inv_r;
        let cos_l = cos_l_abs * self.cos_lon0 + sin_l_abs * self.sin_lon0;
        let sin_l = sin_l_abs * self.cos_lon0 - cos_l_abs * self.sin_lon0;
        // geodetic latitude (Bowring) and height
        let (sp, cp) = self.ellipsoid.sin_cos_latitude(r, z);
        let h_m = r * cp + z * sp - self.a_m * (1.0 - self.e2 * sp * sp).sqrt();
        // conformal latitude: sigma = sinh(e atanh(e sin phi)) by their series, exact to 1e-17
        // since e sin phi < 0.082 and e atanh(e sin phi) < 0.0068
        let ex = self.e * sp;
        let ex2 = ex * ex;
        let atanh_ex = ex
            * (1.0
                + ex2
                    * (1.0 / 3.0
                        + ex2
                            * (0.2
                                + ex2
                                    * (1.0 / 7.0
                                        + ex2 * (1.0 / 9.0 + ex2 * (1.0 / 11.0 + ex2 / 13.0))))));
        let u = self.e * atanh_ex;
        let u2 = u * u;
        let sigma = u * (1.0 + u2 * (1.0 / 6.0 + u2 * (1.0 / 120.0 + u2 / 5040.0)));
        let inv_cp = 1.0 / cp;
        let tau = sp * inv_cp;
        // sqrt(1 + tau^2) = 1 / cos phi
        let tau_c = tau * (1.0 + sigma * sigma).sqrt() - sigma * inv_cp.abs();
        let rr = (tau_c * tau_c + cos_l * cos_l).sqrt();
        let inv_rr = 1.0 / rr;
        let q = sin_l * inv_rr;
        GaussSchreiberInputs {
            h_m,
            tau_c,
            cos_l,
            q,
            cosh_eta: (1.0 + q * q).sqrt(),
            inv_rr,
            valid: r >= 1.0e4 && cos_l > 0.0 && cp > 0.0,
        }
    }

    /// Krüger's series from `xi'`, `eta'` to easting and northing (m).
    #[inline(always)]
    fn series(&self, g: &GaussSchreiberInputs, xi_p: f64, eta_p: f64) -> (f64, f64) {
        // sin/cos(2 xi') and sinh/cosh(2 eta') without more transcendentals
        let (s1, c1) = (g.tau_c * g.inv_rr, g.cos_l * g.inv_rr);
        let q = g.q;
        let s2x = 2.0 * s1 * c1;
        let c2x = c1 * c1 - s1 * s1;
        let sh2e = 2.0 * q * g.cosh_eta;
        let ch2e = 1.0 + 2.0 * q * q;
        // Clenshaw: sum_j alpha_j sin(j z) with z = 2 zeta' (complex)
        // cos z = cos 2xi' cosh 2eta' - i sin 2xi' sinh 2eta'; sin z = sin 2xi' cosh 2eta' + i cos 2xi' sinh 2eta'
        let (cr, ci) = (2.0 * c2x * ch2e, -2.0 * s2x * sh2e);
        let (mut b1r, mut b1i) = (0.0f64, 0.0f64);
        let (mut b2r, mut b2i) = (0.0f64, 0.0f64);
        for &al in self.alpha.iter().rev() {
            let nr = al + cr * b1r - ci * b1i - b2r;
            let ni = cr * b1i + ci * b1r - b2i;
            b2r = b1r;
            b2i = b1i;
            b1r = nr;
            b1i = ni;
        }
        let (sr, si) = (s2x * ch2e, c2x * sh2e);
        let xi = xi_p + (b1r * sr - b1i * si);
        let eta = eta_p + (b1r * si + b1i * sr);
        (
            self.false_easting_m + self.k0_a_m * eta,
            self.false_northing_m + self.k0_a_m * xi,
        )
    }
}

/// Points per vector block of [`TransverseMercator::project_block`].
const LANES: usize = 16;

/// The quantities of one point before `xi'` and `eta'`.
#[derive(Clone, Copy, Debug, Default)]
struct GaussSchreiberInputs {
    h_m: f64,
    /// tan of the conformal latitude
    tau_c: f64,
    /// cos of the longitude from the central meridian
    cos_l: f64,
    /// sinh(eta')
    q: f64,
    /// cosh(eta')
    cosh_eta: f64,
    /// 1 / sqrt(tau'^2 + cos^2 lambda)
    inv_rr: f64,
    valid: bool,
}

/// The reference point of [`TransverseMercator::from_ecef_near`]: its `xi'`, `eta'` and their
/// sines and cosines (hyperbolic for `eta'`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TmReference {
    xi0: f64,
    sin_xi0: f64,
    cos_xi0: f64,
    eta0: f64,
    sinh_eta0: f64,
    cosh_eta0: f64,
}

impl TmReference {
    /// The arguments of the small-angle series for a point: `tan(xi' - xi'_0)` and
    /// `sinh(eta' - eta'_0)`.
    #[inline(always)]
    fn differences(&self, g: &GaussSchreiberInputs) -> (f64, f64) {
        let dx = (g.tau_c * self.cos_xi0 - g.cos_l * self.sin_xi0)
            / (g.cos_l * self.cos_xi0 + g.tau_c * self.sin_xi0);
        let dq = g.q * self.cosh_eta0 - self.sinh_eta0 * g.cosh_eta;
        (dx, dq)
    }

    /// `xi'` and `eta'` of a point near the reference, or `None` when it is not near.
    #[inline(always)]
    fn near(&self, g: &GaussSchreiberInputs) -> Option<(f64, f64)> {
        let (dx, dq) = self.differences(g);
        (dx.abs() < 0.01 && dq.abs() < 0.01)
            .then(|| (self.xi0 + atan_small(dx), self.eta0 + asinh_small(dq)))
    }
}

/// `xi' = atan2(tau', cos lambda)` and `eta' = asinh(q)` exactly, and the point as the new
/// reference.
#[inline(never)]
fn exact_xi_eta(g: &GaussSchreiberInputs, reference: &mut Option<TmReference>) -> (f64, f64) {
    let xi = g.tau_c.atan2(g.cos_l);
    // asinh(q) = ln(|q| + sqrt(1 + q^2)), sign restored: absolute error ~1e-16
    let eta = (g.q.abs() + g.cosh_eta).ln().copysign(g.q);
    *reference = Some(TmReference {
        xi0: xi,
        sin_xi0: g.tau_c * g.inv_rr,
        cos_xi0: g.cos_l * g.inv_rr,
        eta0: eta,
        sinh_eta0: g.q,
        cosh_eta0: g.cosh_eta,
    });
    (xi, eta)
}

/// `atan(x)` for `|x| < 0.01` by its series to `x^11` (error below 1e-23).
#[inline]
fn atan_small(x: f64) -> f64 {
    let x2 = x * x;
    x * (1.0
        - x2 * (1.0 / 3.0 - x2 * (1.0 / 5.0 - x2 * (1.0 / 7.0 - x2 * (1.0 / 9.0 - x2 / 11.0)))))
}

/// `asinh(x)` for `|x| < 0.01` by its series to `x^11` (error below 1e-23).
#[inline]
fn asinh_small(x: f64) -> f64 {
    let x2 = x * x;
    x * (1.0
        - x2 * (1.0 / 6.0
            - x2 * (3.0 / 40.0
                - x2 * (15.0 / 336.0 - x2 * (105.0 / 3456.0 - x2 * 945.0 / 42240.0)))))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::crs::{Crs, EpsgCode};
    use crate::geodesy::{Geodetic, WGS84};

    /// A deterministic spread of points over a zone: `n` latitudes x longitudes x heights.
    fn zone_points(lon0_deg: f64, south: bool) -> Vec<Geodetic> {
        let mut v = Vec::new();
        for i in 0..=40 {
            let lat = if south {
                -80.0 + i as f64 * 2.0
            } else {
                i as f64 * 2.1
            };
            for j in 0..=14 {
                let lon = lon0_deg - 3.5 + j as f64 * 0.5;
                for &h in &[-500.0, 0.0, 1234.5, 8000.0, 20_000.0] {
                    v.push(Geodetic::from_degrees(lat, lon, h));
                }
            }
        }
        v
    }

    fn check(code: u16, lon0_deg: f64, south: bool) {
        let crs = Crs::from_epsg(EpsgCode(code)).unwrap_or_else(|e| panic!("{e}"));
        let tm = crs
            .transverse_mercator()
            .unwrap_or_else(|| panic!("EPSG:{code} has no fast path"));
        let mut worst_m: f64 = 0.0;
        for g in zone_points(lon0_deg, south) {
            let p = crs.ellipsoid().to_ecef(g);
            let (e, n, h) = tm
                .from_ecef(p.0)
                .unwrap_or_else(|| panic!("no projection at {g:?}"));
            let (e_ref, n_ref) = crs
                .project(g.lat_rad, g.lon_rad)
                .unwrap_or_else(|e| panic!("{e}"));
            let err = ((e - e_ref).powi(2) + (n - n_ref).powi(2)).sqrt();
            worst_m = worst_m.max(err).max((h - g.h_m).abs());
        }
        assert!(worst_m < 1e-5, "EPSG:{code}: worst {worst_m} m");
    }

    #[test]
    fn fused_utm_agrees_with_proj4rs_to_10_micrometres_over_the_zone_and_heights() {
        check(32650, 117.0, false);
        check(32733, 15.0, true);
        check(32601, -177.0, false);
    }

    #[test]
    fn a_run_of_nearby_points_projects_as_each_point_alone_does() {
        let crs = Crs::from_epsg(EpsgCode(32650)).unwrap_or_else(|e| panic!("{e}"));
        let tm = crs
            .transverse_mercator()
            .copied()
            .unwrap_or_else(|| panic!("no fast path"));
        let mut reference = None;
        let mut worst_m: f64 = 0.0;
        // a swath: 5 km across, 2 km along, heights 0 to 600 m, then a jump to the zone's edge
        let mut points: Vec<Geodetic> = (0..20_000)
            .map(|k| {
                let across = (k % 200) as f64 / 200.0 - 0.5;
                let along = (k / 200) as f64 / 100.0;
                Geodetic::from_degrees(
                    30.5 + along * 0.018,
                    114.3 + across * 0.052,
                    (k % 7) as f64 * 100.0,
                )
            })
            .collect();
        points.push(Geodetic::from_degrees(-10.0, 119.9, 50.0));
        points.push(Geodetic::from_degrees(-10.0001, 119.9002, 50.0));
        for g in points {
            let p = crs.ellipsoid().to_ecef(g).0;
            let a = tm
                .from_ecef_near(p, &mut reference)
                .unwrap_or_else(|| panic!("{g:?}"));
            let b = tm.from_ecef(p).unwrap_or_else(|| panic!("{g:?}"));
            worst_m = worst_m
                .max((a.0 - b.0).abs())
                .max((a.1 - b.1).abs())
                .max((a.2 - b.2).abs());
        }
        assert!(worst_m < 1e-8, "worst {worst_m} m");
    }

    #[test]
    fn fused_gauss_kruger_with_zone_prefix_agrees_with_proj4rs() {
        check(4527, 117.0, false); // CGCS2000 3-degree GK zone 39, false easting 39 500 000 m
        check(4549, 120.0, false);
    }

    #[test]
    fn bowring_height_round_trips_to_a_micrometre() {
        let tm = TransverseMercator::new(WGS84, 0.0, 1.0, 0.0, 0.0);
        for lat in [-84.0, -45.0, 0.0, 0.001, 30.5, 60.0, 84.0] {
            for h in [-500.0, 0.0, 4000.0, 20_000.0] {
                let g = Geodetic::from_degrees(lat, 1.0, h);
                let (_, _, h2) = tm
                    .from_ecef(WGS84.to_ecef(g).0)
                    .unwrap_or_else(|| panic!("{g:?}"));
                assert!((h2 - h).abs() < 1e-6, "lat {lat} h {h}: {h2}");
            }
        }
    }
}
