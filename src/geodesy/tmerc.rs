//! A fused ECEF <-> transverse Mercator transform for the hot paths of georeferencing and of
//! re-georeferencing delivered point clouds.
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
//!
//! The inverse, `(E, N, h)` -> ECEF ([`TransverseMercator::to_ecef`],
//! [`TransverseMercator::unproject_block`]), is Karney's (2011) too:
//!
//! 1. `xi = (N - FN) / (k0 A)`, `eta = (E - FE) / (k0 A)`, and
//!    `zeta' = zeta - sum_j beta_j sin(2 j zeta)` (the `beta_j` to n^6 of eq. 36), by
//!    the same complex Clenshaw summation.
//! 2. From the Gauss-Schreiber `xi'`, `eta'`: `tan lambda = sinh eta' / cos xi'` and
//!    `tau' = sin xi' / sqrt(sinh^2 eta' + cos^2 xi')`, as sines and cosines.
//! 3. The geodetic `tau = tan phi` from the conformal `tau'` by Newton's method on `tau`, with
//!    Karney's derivative `d tau / d tau' = (1 + (1 - e^2) tau^2) / ((1 - e^2) sqrt(1 + tau^2)
//!    sqrt(1 + tau'^2))` and `sigma` by its series as in the forward.
//! 4. Geodetic to ECEF from `tau` directly: `N cos phi = a / sqrt(1 + (1 - e^2) tau^2)`,
//!    `cos phi = 1 / sqrt(1 + tau^2)`, `X = (N + h) cos phi cos lon`,
//!    `Y = (N + h) cos phi sin lon`, `Z = (N (1 - e^2) + h) cos phi tau`.
//!
//! One point costs four transcendental functions (`sin_cos` and `exp`, twice); a block of
//! points none but at a reference point now and then, the rest by addition formulas and short
//! series from it (see [`TransverseMercator::unproject_block`]). The inverse agrees with
//! proj4rs's inverse followed by geodetic -> ECEF to 5 nanometres over whole zones and heights
//! from -500 m to 20 km, and a point projected then unprojected comes back to 5 nanometres (the
//! forward's Bowring latitude adds up to 3.5 micrometres at 20 km height; tested).

use super::Ellipsoid;
use nalgebra::Vector3;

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
    /// 1 / (k0 A) (1/m).
    inv_k0_a_m: f64,
    /// Krüger's coefficients from `zeta'` to `zeta` (forward) and back (inverse).
    alpha: [f64; 6],
    beta: [f64; 6],
    /// 1 / (1 - e^2)
    inv_e2m: f64,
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
        // Karney (2011), eq. 36
        let beta = [
            n / 2.0 - 2.0 * n2 / 3.0 + 37.0 * n3 / 96.0 - n4 / 360.0 - 81.0 * n5 / 512.0
                + 96199.0 * n6 / 604_800.0,
            n2 / 48.0 + n3 / 15.0 - 437.0 * n4 / 1440.0 + 46.0 * n5 / 105.0
                - 1_118_711.0 * n6 / 3_870_720.0,
            17.0 * n3 / 480.0 - 37.0 * n4 / 840.0 - 209.0 * n5 / 4480.0 + 5569.0 * n6 / 90720.0,
            4397.0 * n4 / 161_280.0 - 11.0 * n5 / 504.0 - 830_251.0 * n6 / 7_257_600.0,
            4583.0 * n5 / 161_280.0 - 108_847.0 * n6 / 3_991_680.0,
            20_648_693.0 * n6 / 638_668_800.0,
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
            inv_k0_a_m: 1.0 / (k0 * a_rect),
            alpha,
            beta,
            inv_e2m: 1.0 / (1.0 - e2),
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
    pub fn from_ecef(&self, p: Vector3<f64>) -> Option<(f64, f64, f64)> {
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
        p: Vector3<f64>,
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
        let sigma = conformal_sigma(self.e, sp);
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
        let (dxi, deta) = clenshaw_sin(&self.alpha, s2x, c2x, sh2e, ch2e);
        let xi = xi_p + dxi;
        let eta = eta_p + deta;
        (
            self.false_easting_m + self.k0_a_m * eta,
            self.false_northing_m + self.k0_a_m * xi,
        )
    }

    /// `(easting_m, northing_m, h_m)`, `h_m` ellipsoidal on this projection's ellipsoid, to ECEF
    /// (m), with Karney's inverse series (see the module docs). `None` for a non-finite input,
    /// a northing beyond a pole, an easting more than `2.6234 k0 A` (about 16 700 km) from the
    /// central meridian (where PROJ refuses too), or a point within 0.8 degrees of a pole
    /// (`|tau'| > 70`), where the caller falls back to proj4rs.
    ///
    /// ```
    /// use lidarmill::geodesy::{GRS80, Geodetic};
    /// use lidarmill::geodesy::tmerc::TransverseMercator;
    /// let tm = TransverseMercator::new(GRS80, 120f64.to_radians(), 1.0, 500_000.0, 0.0);
    /// // on the central meridian at the equator: (a + h, 0, 0) rotated to 120 degrees east
    /// let p = tm.to_ecef(500_000.0, 0.0, 100.0);
    /// let q = GRS80.to_ecef(Geodetic::from_degrees(0.0, 120.0, 100.0)).0;
    /// assert!(p.is_some_and(|p| (p - q).norm() < 1e-9));
    /// assert!(tm.to_ecef(f64::NAN, 0.0, 0.0).is_none());
    /// ```
    #[inline]
    pub fn to_ecef(&self, easting_m: f64, northing_m: f64, h_m: f64) -> Option<Vector3<f64>> {
        let xi = (northing_m - self.false_northing_m) * self.inv_k0_a_m;
        let eta = (easting_m - self.false_easting_m) * self.inv_k0_a_m;
        if !(in_inverse_domain(xi, eta) && h_m.is_finite()) {
            return None;
        }
        let (s1, c1) = xi.sin_cos();
        // sinh and cosh from one exponential: their absolute error, 1e-16, is what counts here
        let exp_eta = eta.exp();
        let (sh1, ch1) = (
            0.5 * (exp_eta - 1.0 / exp_eta),
            0.5 * (exp_eta + 1.0 / exp_eta),
        );
        let (dxi, deta) = self.inverse_correction(s1, c1, sh1, ch1);
        let (sin_xip, cos_xip) = (xi - dxi).sin_cos();
        let exp_etap = (eta - deta).exp();
        let (sinh_etap, cosh_etap) = (
            0.5 * (exp_etap - 1.0 / exp_etap),
            0.5 * (exp_etap + 1.0 / exp_etap),
        );
        let (p, valid) = self.conformal_to_ecef(sin_xip, cos_xip, sinh_etap, cosh_etap, h_m);
        valid.then_some(p)
    }

    /// Turns a block of `(easting_m, northing_m, h_m)` into ECEF `(x_m, y_m, z_m)` in place:
    /// the arithmetic of [`TransverseMercator::to_ecef`] over lanes of 16 points, in a form the
    /// compiler vectorises, with no transcendental function but at a reference point. The
    /// reference is the first point of a run of 16 and serves the runs after it while their
    /// first point is within 0.005 rad (30 km) of it; it is computed exactly, and the other
    /// points take from it, within 0.01 rad (60 km):
    ///
    /// - `sin xi`, `cos xi`, `sinh eta`, `cosh eta` by the addition formulas and the
    ///   small-angle series of the difference, and `xi'`, `eta'` from `xi`, `eta` the same way
    ///   (the series' correction is below 0.01 within 7000 km of the central meridian);
    /// - Newton's method for `tau` starting from the reference's `tau` plus the difference in
    ///   `tau'` times its derivative there, within 1e-8 rad of the latitude, so that one step,
    ///   with its derivative to first order, takes it to full precision (tested at the reach's
    ///   edge at every latitude).
    ///
    /// `ok` has an entry per point (a shorter `ok` leaves the points past its end alone). A
    /// point the fast form cannot take (beyond the reference's reach, or where `to_ecef` gives
    /// `None`) is marked `false` and left as it was, for the caller to take elsewhere.
    ///
    /// On x86-64 processors with AVX2 and FMA the same code runs compiled for them, chosen at
    /// run time, as in [`TransverseMercator::project_block`].
    pub fn unproject_block(&self, enh: &mut [(f64, f64, f64)], ok: &mut [bool]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the processor has just been found to support AVX2 and FMA.
                unsafe { self.unproject_block_avx2(enh, ok) };
                return;
            }
        }
        self.unproject_block_portable(enh, ok);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn unproject_block_avx2(&self, enh: &mut [(f64, f64, f64)], ok: &mut [bool]) {
        self.unproject_block_portable(enh, ok);
    }

    #[inline(always)]
    fn unproject_block_portable(&self, enh: &mut [(f64, f64, f64)], ok: &mut [bool]) {
        let mut reference = None;
        for (chunk, ok_chunk) in enh.chunks_mut(LANES).zip(ok.chunks_mut(LANES)) {
            self.unproject_lanes(chunk, ok_chunk, &mut reference);
        }
    }

    #[inline(always)]
    fn unproject_lanes(
        &self,
        enh: &mut [(f64, f64, f64)],
        ok: &mut [bool],
        reference: &mut Option<InverseReference>,
    ) {
        let n = enh.len().min(ok.len()).min(LANES);
        let (mut xi, mut eta, mut h) = ([0.0f64; LANES], [0.0f64; LANES], [0.0f64; LANES]);
        for i in 0..n {
            let (e_m, n_m, h_m) = enh[i];
            xi[i] = (n_m - self.false_northing_m) * self.inv_k0_a_m;
            eta[i] = (e_m - self.false_easting_m) * self.inv_k0_a_m;
            h[i] = h_m;
        }
        let Some(first) = (0..n).find(|&i| in_inverse_domain(xi[i], eta[i])) else {
            ok[..n].iter_mut().for_each(|o| *o = false);
            return;
        };
        // the previous lanes' reference while the lanes' first point is within half the
        // series' reach of it, else that point
        let r = match *reference {
            Some(r)
                if (xi[first] - r.xi0).abs() < 0.5 * SMALL_RAD
                    && (eta[first] - r.eta0).abs() < 0.5 * SMALL_RAD =>
            {
                r
            }
            _ => {
                let r = self.inverse_reference(xi[first], eta[first]);
                *reference = Some(r);
                r
            }
        };
        // Stage by stage over all lanes, so that the lanes' long chains of dependent square roots
        // and divisions overlap.
        let (mut taup, mut sec_chi) = ([0.0f64; LANES], [0.0f64; LANES]);
        let (mut sin_lon, mut cos_lon) = ([0.0f64; LANES], [0.0f64; LANES]);
        let mut good = [false; LANES];
        for i in 0..LANES {
            let (dxi, deta) = (xi[i] - r.xi0, eta[i] - r.eta0);
            let (sd, cd) = sin_cos_small(dxi);
            let (shd, chd) = sinh_cosh_small(deta);
            let s1 = r.sin_xi0 * cd + r.cos_xi0 * sd;
            let c1 = r.cos_xi0 * cd - r.sin_xi0 * sd;
            let sh1 = r.sinh_eta0 * chd + r.cosh_eta0 * shd;
            let ch1 = r.cosh_eta0 * chd + r.sinh_eta0 * shd;
            let (cx, ce) = self.inverse_correction(s1, c1, sh1, ch1);
            // xi' = xi - cx, eta' = eta - ce
            let (scx, ccx) = sin_cos_small(cx);
            let (shce, chce) = sinh_cosh_small(ce);
            let sin_xip = s1 * ccx - c1 * scx;
            let cos_xip = c1 * ccx + s1 * scx;
            let sinh_etap = sh1 * chce - ch1 * shce;
            let cosh_etap = ch1 * chce - sh1 * shce;
            let c = self.conformal_of_gauss_schreiber(sin_xip, cos_xip, sinh_etap, cosh_etap);
            (taup[i], sec_chi[i], sin_lon[i], cos_lon[i]) =
                (c.taup, c.sec_chi, c.sin_lon, c.cos_lon);
            let valid = c.valid;
            good[i] = valid
                & (dxi.abs() < SMALL_RAD)
                & (deta.abs() < SMALL_RAD)
                & (cx.abs() < SMALL_RAD)
                & (ce.abs() < SMALL_RAD)
                & ((taup[i] - r.taup0).abs() < r.taup_reach)
                & h[i].is_finite();
        }
        // tau from the reference's by its derivative, then one Newton step (see
        // InverseReference)
        let (mut tau, mut sec) = ([0.0f64; LANES], [0.0f64; LANES]);
        for i in 0..LANES {
            let guess = r.tau0 + (taup[i] - r.taup0) * r.dtau_dtaup0;
            let (next, sec_guess, sin_phi_guess) =
                self.newton_step_near(taup[i], sec_chi[i], guess);
            tau[i] = next;
            // sqrt(1 + tau^2) at the new tau to first order in the step: the step is below
            // 2e-8 (1 + tau^2), so the second-order term is below 2e-16 of it
            sec[i] = sec_guess + sin_phi_guess * (next - guess);
        }
        let (mut x, mut y, mut z) = ([0.0f64; LANES], [0.0f64; LANES], [0.0f64; LANES]);
        for i in 0..LANES {
            let p = self.geodetic_to_ecef(tau[i], sec[i], sin_lon[i], cos_lon[i], h[i]);
            (x[i], y[i], z[i]) = (p.x, p.y, p.z);
        }
        for i in 0..n {
            if good[i] {
                enh[i] = (x[i], y[i], z[i]);
            }
            ok[i] = good[i];
        }
    }

    /// The reference of [`TransverseMercator::unproject_block`]'s lanes at `(xi0, eta0)`, all
    /// computed exactly.
    #[inline(never)]
    fn inverse_reference(&self, xi0: f64, eta0: f64) -> InverseReference {
        let (sin_xi0, cos_xi0) = xi0.sin_cos();
        let (sinh_eta0, cosh_eta0) = (eta0.sinh(), eta0.cosh());
        let (cx, ce) = self.inverse_correction(sin_xi0, cos_xi0, sinh_eta0, cosh_eta0);
        let (sin_xip, cos_xip) = (xi0 - cx).sin_cos();
        let etap0 = eta0 - ce;
        let taup0 = self
            .conformal_of_gauss_schreiber(sin_xip, cos_xip, etap0.sinh(), etap0.cosh())
            .taup;
        let mut tau0 = taup0 * self.inv_e2m;
        for _ in 0..NEWTON_STEPS {
            tau0 = self.newton_step(taup0, tau0).0;
        }
        let e2m = 1.0 - self.e2;
        // d tau / d tau' = (1 + (1 - e^2) tau^2) / ((1 - e^2) sqrt(1 + tau^2) sqrt(1 + tau'^2))
        let dtau_dtaup0 = (1.0 + e2m * tau0 * tau0)
            / (e2m * (1.0 + tau0 * tau0).sqrt() * (1.0 + taup0 * taup0).sqrt());
        InverseReference {
            xi0,
            sin_xi0,
            cos_xi0,
            eta0,
            sinh_eta0,
            cosh_eta0,
            taup0,
            tau0,
            dtau_dtaup0,
            taup_reach: TAUP_REACH * (1.0 + taup0 * taup0),
        }
    }

    /// `sum_j beta_j sin(2 j zeta)`, real and imaginary parts: `zeta' = zeta - sum`, from the
    /// sine and cosine of `xi` and the hyperbolic sine and cosine of `eta`.
    #[inline(always)]
    fn inverse_correction(&self, s1: f64, c1: f64, sh1: f64, ch1: f64) -> (f64, f64) {
        let s2x = 2.0 * s1 * c1;
        let c2x = c1 * c1 - s1 * s1;
        let sh2e = 2.0 * sh1 * ch1;
        let ch2e = ch1 * ch1 + sh1 * sh1;
        clenshaw_sin(&self.beta, s2x, c2x, sh2e, ch2e)
    }

    /// From the Gauss-Schreiber coordinates (`sin xi'`, `cos xi'`, `sinh eta'`, `cosh eta'`) to
    /// the conformal latitude and the longitude: `lambda = atan2(sinh eta', cos xi')` and
    /// `tau' = sin xi' / r` with `r = sqrt(sinh^2 eta' + cos^2 xi')` (Karney 2011),
    /// as sines and cosines with no transcendental function; `sqrt(1 + tau'^2) = cosh eta' / r`
    /// (since `r^2 + sin^2 xi' = cosh^2 eta'`). Not valid beyond a pole (`cos xi' <= 0`) and
    /// for `|tau'| > 70`, where [`NEWTON_STEPS`] steps from `tau' / (1 - e^2)` are not enough.
    #[inline(always)]
    fn conformal_of_gauss_schreiber(
        &self,
        sin_xip: f64,
        cos_xip: f64,
        sinh_etap: f64,
        cosh_etap: f64,
    ) -> Conformal {
        let inv_r = 1.0 / (sinh_etap * sinh_etap + cos_xip * cos_xip).sqrt();
        let taup = sin_xip * inv_r;
        // longitude from the central meridian, then from Greenwich
        let (sin_l, cos_l) = (sinh_etap * inv_r, cos_xip * inv_r);
        Conformal {
            taup,
            sec_chi: cosh_etap * inv_r,
            sin_lon: self.sin_lon0 * cos_l + self.cos_lon0 * sin_l,
            cos_lon: self.cos_lon0 * cos_l - self.sin_lon0 * sin_l,
            valid: (cos_xip > 0.0) & (taup.abs() <= TAUP_MAX),
        }
    }

    /// One step of Newton's method for `tau = tan phi` from the conformal `tau'`, as Karney
    /// (2011) gives it; returns the new `tau` and, at the old one, `sqrt(1 + tau^2)` and
    /// `sin phi`:
    /// `tau_{i+1} = tau_i + (tau' - tau'(tau_i)) (1 + (1 - e^2) tau_i^2)
    /// / ((1 - e^2) sqrt(1 + tau_i^2) sqrt(1 + tau'(tau_i)^2))`, with
    /// `tau'(tau) = tau sqrt(1 + sigma^2) - sigma sqrt(1 + tau^2)` and `sigma` as
    /// [`conformal_sigma`]. From `tau_0 = tau' / (1 - e^2)`, two steps reach the full double
    /// precision for `|tau'| <= 70` (Karney: one suffices below 3.35 degrees of latitude, two
    /// everywhere else), so two are always taken, without a test, for the vector lanes.
    /// `sqrt(1 + sigma^2)` is its series: `sigma < 0.0068`, so the terms to `sigma^6` are exact
    /// to 1e-18.
    #[inline(always)]
    fn newton_step(&self, taup: f64, tau: f64) -> (f64, f64, f64) {
        let e2m = 1.0 - self.e2;
        let sec = (1.0 + tau * tau).sqrt(); // 1 / cos phi
        let sin_phi = tau * (1.0 / sec);
        let sigma = conformal_sigma(self.e, sin_phi);
        let s2 = sigma * sigma;
        let hyp_sigma = 1.0 + s2 * (0.5 - s2 * (0.125 - s2 * 0.0625));
        let taupa = tau * hyp_sigma - sigma * sec;
        let next = tau
            + (taup - taupa) * (1.0 + e2m * tau * tau) / (e2m * sec * (1.0 + taupa * taupa).sqrt());
        (next, sec, sin_phi)
    }

    /// [`TransverseMercator::newton_step`] from a guess within 1e-8 rad of the latitude (the
    /// reference's, [`InverseReference`]), with one square root fewer: Newton's derivative
    /// takes `sqrt(1 + tau'(tau)^2)` as `sqrt(1 + tau'^2) + tau' (tau'(tau) - tau') / sqrt(1 +
    /// tau'^2)`, to first order in `tau'(tau) - tau'` (below 2e-8 of `1 + tau'^2`, so the
    /// derivative is exact to 4e-16, and the step, below 2e-8, to 1e-23). `sec_chi` is
    /// `sqrt(1 + tau'^2)`.
    #[inline(always)]
    fn newton_step_near(&self, taup: f64, sec_chi: f64, tau: f64) -> (f64, f64, f64) {
        let e2m = 1.0 - self.e2;
        let sec = (1.0 + tau * tau).sqrt(); // 1 / cos phi
        let sin_phi = tau * (1.0 / sec);
        let sigma = conformal_sigma(self.e, sin_phi);
        let s2 = sigma * sigma;
        let hyp_sigma = 1.0 + s2 * (0.5 - s2 * (0.125 - s2 * 0.0625));
        let taupa = tau * hyp_sigma - sigma * sec;
        // (1 + e2m tau^2) / (e2m sec sqrt(1 + taupa^2)), the square root to first order:
        // sqrt(1 + taupa^2) = (sec_chi^2 + taup (taupa - taup)) / sec_chi
        let next = tau
            + (taup - taupa) * (1.0 + e2m * tau * tau) * sec_chi
                / (e2m * sec * (1.0 + taup * taup + taup * (taupa - taup)));
        (next, sec, sin_phi)
    }

    /// `tau = tan phi` (with `sec = sqrt(1 + tau^2)`), the longitude's sine and cosine and the
    /// height to ECEF: with
    /// `N = a / sqrt(1 - e^2 sin^2 phi)`, `X = (N + h) cos phi cos lon`,
    /// `Y = (N + h) cos phi sin lon`, `Z = (N (1 - e^2) + h) sin phi`, where in terms of `tau`
    /// `N cos phi = a / sqrt(1 + (1 - e^2) tau^2)` and `cos phi = 1 / sqrt(1 + tau^2)` (one
    /// division for both reciprocals).
    #[inline(always)]
    fn geodetic_to_ecef(
        &self,
        tau: f64,
        sec: f64,
        sin_lon: f64,
        cos_lon: f64,
        h_m: f64,
    ) -> Vector3<f64> {
        let tau2 = tau * tau;
        let w = (1.0 + (1.0 - self.e2) * tau2).sqrt(); // sqrt(1 - e^2 sin^2 phi) / cos phi
        let inv_sec_w = 1.0 / (sec * w);
        let cos_phi = w * inv_sec_w;
        let n_cos_phi_m = self.a_m * sec * inv_sec_w;
        let r_m = n_cos_phi_m + h_m * cos_phi; // (N + h) cos phi
        Vector3::new(
            r_m * cos_lon,
            r_m * sin_lon,
            ((1.0 - self.e2) * n_cos_phi_m + h_m * cos_phi) * tau,
        )
    }

    /// [`TransverseMercator::conformal_of_gauss_schreiber`], Newton's method and
    /// [`TransverseMercator::geodetic_to_ecef`] for one point.
    #[inline(always)]
    fn conformal_to_ecef(
        &self,
        sin_xip: f64,
        cos_xip: f64,
        sinh_etap: f64,
        cosh_etap: f64,
        h_m: f64,
    ) -> (Vector3<f64>, bool) {
        let c = self.conformal_of_gauss_schreiber(sin_xip, cos_xip, sinh_etap, cosh_etap);
        let mut tau = c.taup * self.inv_e2m;
        for _ in 0..NEWTON_STEPS {
            tau = self.newton_step(c.taup, tau).0;
        }
        let sec = (1.0 + tau * tau).sqrt();
        (
            self.geodetic_to_ecef(tau, sec, c.sin_lon, c.cos_lon, h_m),
            c.valid,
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
        - x2 * (1.0 / 3.0
            - x2 * (1.0 / 5.0 - x2 * (1.0 / 7.0 - x2 * (1.0 / 9.0 - x2 * (1.0 / 11.0))))))
}

/// `asinh(x)` for `|x| < 0.01` by its series to `x^11` (error below 1e-23).
#[inline]
fn asinh_small(x: f64) -> f64 {
    let x2 = x * x;
    x * (1.0
        - x2 * (1.0 / 6.0
            - x2 * (3.0 / 40.0
                - x2 * (15.0 / 336.0 - x2 * (105.0 / 3456.0 - x2 * (945.0 / 42240.0))))))
}

/// `|eta|` beyond which the inverse refuses a point, as PROJ's does (about 150 degrees of
/// longitude on the sphere).
const ETA_MAX: f64 = 2.623_395_162_778;
/// `|tau'|` beyond which two Newton steps may not reach full precision (latitudes within
/// 0.82 degrees of a pole).
const TAUP_MAX: f64 = 70.0;
/// Newton steps from `tau' / (1 - e^2)` to `tau` ([`TransverseMercator::newton_step`]).
const NEWTON_STEPS: usize = 2;
/// Reach of the reference's guess for `tau`, in conformal latitude (rad): see
/// [`InverseReference`].
const TAUP_REACH: f64 = 0.015;
/// Largest argument of the small-angle series [`sin_cos_small`] and [`sinh_cosh_small`].
const SMALL_RAD: f64 = 0.01;

/// Whether `(xi, eta)` is a point the inverse takes: finite, `|xi| < pi/2`, `|eta| <= ETA_MAX`.
#[inline(always)]
fn in_inverse_domain(xi: f64, eta: f64) -> bool {
    (xi.abs() < std::f64::consts::FRAC_PI_2) & (eta.abs() <= ETA_MAX)
}

/// The conformal latitude and the longitude of a point
/// ([`TransverseMercator::conformal_of_gauss_schreiber`]).
#[derive(Clone, Copy, Debug)]
struct Conformal {
    /// `tau' = tan chi`, chi the conformal latitude
    taup: f64,
    /// `sqrt(1 + tau'^2)`
    sec_chi: f64,
    /// sine and cosine of the longitude from Greenwich
    sin_lon: f64,
    cos_lon: f64,
    /// see [`TransverseMercator::conformal_of_gauss_schreiber`]
    valid: bool,
}

/// The reference point of [`TransverseMercator::unproject_block`]'s lanes, computed exactly:
/// `xi`, `eta` and their sines and cosines (hyperbolic for `eta`), the conformal `tau'`, the
/// geodetic `tau` and its derivative `d tau / d tau'`. A point near it starts Newton's method
/// from `tau0 + (tau' - tau'0) d tau / d tau'`: within `|tau' - tau'0| < 0.015 (1 + tau'0^2)`
/// (0.015 rad of conformal latitude, 95 km, more than the lanes' 0.01 rad box in `xi`) that
/// guess is within 1e-8 rad of the latitude at every latitude, and one Newton step takes it
/// to full precision (tested).
#[derive(Clone, Copy, Debug)]
struct InverseReference {
    xi0: f64,
    sin_xi0: f64,
    cos_xi0: f64,
    eta0: f64,
    sinh_eta0: f64,
    cosh_eta0: f64,
    taup0: f64,
    tau0: f64,
    dtau_dtaup0: f64,
    /// `TAUP_REACH (1 + tau'0^2)`: how far in `tau'` the guess is good.
    taup_reach: f64,
}

/// `sigma = sinh(e atanh(e sin phi))` (Karney 2011, eq. 9) by the series of `atanh` and
/// `sinh`, exact to 1e-17 since `e sin phi < 0.082` and `e atanh(e sin phi) < 0.0068`.
#[inline(always)]
fn conformal_sigma(e: f64, sin_phi: f64) -> f64 {
    let ex = e * sin_phi;
    let ex2 = ex * ex;
    let atanh_ex = ex
        * (1.0
            + ex2
                * (1.0 / 3.0
                    + ex2
                        * (0.2
                            + ex2
                                * (1.0 / 7.0
                                    + ex2
                                        * (1.0 / 9.0 + ex2 * (1.0 / 11.0 + ex2 * (1.0 / 13.0)))))));
    let u = e * atanh_ex;
    let u2 = u * u;
    u * (1.0 + u2 * (1.0 / 6.0 + u2 * (1.0 / 120.0 + u2 * (1.0 / 5040.0))))
}

/// `sum_j c_j sin(2 j zeta)` for complex `zeta = xi + i eta`, given `sin 2xi`, `cos 2xi`,
/// `sinh 2eta`, `cosh 2eta`, by Clenshaw's summation in complex arithmetic with
/// `z = 2 zeta`: `b_k = c_k + 2 cos(z) b_{k+1} - b_{k+2}`, sum `= b_1 sin z`, where
/// `cos z = cos 2xi cosh 2eta - i sin 2xi sinh 2eta` and
/// `sin z = sin 2xi cosh 2eta + i cos 2xi sinh 2eta`. Returns (real, imaginary).
#[inline(always)]
fn clenshaw_sin(c: &[f64; 6], s2x: f64, c2x: f64, sh2e: f64, ch2e: f64) -> (f64, f64) {
    let (cr, ci) = (2.0 * c2x * ch2e, -2.0 * s2x * sh2e);
    let (mut b1r, mut b1i) = (0.0f64, 0.0f64);
    let (mut b2r, mut b2i) = (0.0f64, 0.0f64);
    for &ck in c.iter().rev() {
        let nr = ck + cr * b1r - ci * b1i - b2r;
        let ni = cr * b1i + ci * b1r - b2i;
        b2r = b1r;
        b2i = b1i;
        b1r = nr;
        b1i = ni;
    }
    let (sr, si) = (s2x * ch2e, c2x * sh2e);
    (b1r * sr - b1i * si, b1r * si + b1i * sr)
}

/// `(sin x, cos x)` for `|x| < 0.01` by their series to `x^7` and `x^8` (error below 1e-23).
#[inline(always)]
fn sin_cos_small(x: f64) -> (f64, f64) {
    let x2 = x * x;
    let s = x * (1.0 - x2 * (1.0 / 6.0 - x2 * (1.0 / 120.0 - x2 * (1.0 / 5040.0))));
    let c = 1.0 - x2 * (0.5 - x2 * (1.0 / 24.0 - x2 * (1.0 / 720.0 - x2 * (1.0 / 40320.0))));
    (s, c)
}

/// `(sinh x, cosh x)` for `|x| < 0.01` by their series to `x^7` and `x^8` (error below 1e-23).
#[inline(always)]
fn sinh_cosh_small(x: f64) -> (f64, f64) {
    let x2 = x * x;
    let s = x * (1.0 + x2 * (1.0 / 6.0 + x2 * (1.0 / 120.0 + x2 * (1.0 / 5040.0))));
    let c = 1.0 + x2 * (0.5 + x2 * (1.0 / 24.0 + x2 * (1.0 / 720.0 + x2 * (1.0 / 40320.0))));
    (s, c)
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

    fn crs_and_tm(code: u16) -> (Crs, TransverseMercator) {
        let crs = Crs::from_epsg(EpsgCode(code)).unwrap_or_else(|e| panic!("{e}"));
        let tm = crs
            .transverse_mercator()
            .copied()
            .unwrap_or_else(|| panic!("EPSG:{code} has no fast path"));
        (crs, tm)
    }

    fn distance_m(a: (f64, f64, f64), b: Vector3<f64>) -> f64 {
        ((a.0 - b.x).powi(2) + (a.1 - b.y).powi(2) + (a.2 - b.z).powi(2)).sqrt()
    }

    /// Projects a zone's points with proj4rs, then compares the fast inverse, one point and
    /// in blocks, with proj4rs's inverse followed by geodetic -> ECEF; returns the worst (m).
    fn check_inverse(code: u16, lon0_deg: f64, south: bool) -> f64 {
        let (crs, tm) = crs_and_tm(code);
        let ell = crs.ellipsoid();
        let mut enh = Vec::new();
        let mut truth = Vec::new();
        for g in zone_points(lon0_deg, south) {
            let (e, n) = crs
                .project(g.lat_rad, g.lon_rad)
                .unwrap_or_else(|e| panic!("{e}"));
            let (lat, lon) = crs.unproject(e, n).unwrap_or_else(|e| panic!("{e}"));
            enh.push((e, n, g.h_m));
            truth.push(
                ell.to_ecef(Geodetic {
                    lat_rad: lat,
                    lon_rad: lon,
                    h_m: g.h_m,
                })
                .0,
            );
        }
        let mut worst_m: f64 = 0.0;
        for (&(e, n, h), &t) in enh.iter().zip(&truth) {
            let p = tm
                .to_ecef(e, n, h)
                .unwrap_or_else(|| panic!("EPSG:{code}: no inverse at {e} {n}"));
            worst_m = worst_m.max((p - t).norm());
        }
        let mut block = enh.clone();
        let mut ok = vec![false; block.len()];
        tm.unproject_block(&mut block, &mut ok);
        let mut taken = 0;
        for ((b, &t), &k) in block.iter().zip(&truth).zip(&ok) {
            if k {
                worst_m = worst_m.max(distance_m(*b, t));
                taken += 1;
            }
        }
        // the zone's points are 0.5 deg apart, 55 km: most are within 0.01 rad of their block's first
        assert!(
            taken > block.len() / 2,
            "EPSG:{code}: block took {taken} of {}",
            block.len()
        );
        let mut all = enh;
        assert_eq!(crs.unproject_to_ecef_in_place(&mut all), 0);
        for (a, &t) in all.iter().zip(&truth) {
            worst_m = worst_m.max(distance_m(*a, t));
        }
        worst_m
    }

    #[test]
    fn inverse_agrees_with_proj4rs_in_ecef_to_a_tenth_of_a_micrometre_over_whole_zones_and_heights()
    {
        for (code, lon0_deg, south) in [
            (32650, 117.0, false),
            (32733, 15.0, true),
            (32601, -177.0, false),
            (4549, 120.0, false), // CGCS2000 3-degree Gauss-Krüger, CM 120E, on GRS80
            (4527, 117.0, false), // with the zone prefix in the false easting
        ] {
            let worst_m = check_inverse(code, lon0_deg, south);
            eprintln!("EPSG:{code}: inverse against proj4rs, worst {worst_m:e} m");
            assert!(worst_m < 1e-7, "EPSG:{code}: worst {worst_m} m");
        }
    }

    #[test]
    fn forward_then_inverse_returns_to_the_same_ecef_point_within_a_micrometre() {
        for (code, lon0_deg, south) in [
            (32650, 117.0, false),
            (32733, 15.0, true),
            (4549, 120.0, false),
        ] {
            let (crs, tm) = crs_and_tm(code);
            let ell = crs.ellipsoid();
            let zone = zone_points(lon0_deg, south);
            // Easting and northing projected from the point on the ellipsoid, where the forward's
            // Bowring latitude is exact to 1e-15 rad, then unprojected at the point's height: the
            // inverse alone.
            let mut worst_m: f64 = 0.0;
            for g in &zone {
                let ground = ell.to_ecef(Geodetic { h_m: 0.0, ..*g }).0;
                let (e, n, _) = tm.from_ecef(ground).unwrap_or_else(|| panic!("{g:?}"));
                let p = tm.to_ecef(e, n, g.h_m).unwrap_or_else(|| panic!("{e} {n}"));
                worst_m = worst_m.max((p - ell.to_ecef(*g).0).norm());
            }
            eprintln!("EPSG:{code}: forward on the ellipsoid then inverse, worst {worst_m:e} m");
            assert!(
                worst_m < 2e-8,
                "EPSG:{code}: inverse alone, worst {worst_m} m"
            );
            // The whole round trip from ECEF at every height, in blocks and one by one: here
            // the forward's Bowring latitude adds its error, which grows as h^2 to 5.5e-13 rad
            // (3.5 micrometres) at 20 km and stays below 1e-6 m up to 8 km.
            let points: Vec<Vector3<f64>> = zone.iter().map(|&g| ell.to_ecef(g).0).collect();
            let mut enh: Vec<(f64, f64, f64)> = points
                .iter()
                .map(|&p| tm.from_ecef(p).unwrap_or_else(|| panic!("{p:?}")))
                .collect();
            let one_by_one: Vec<Vector3<f64>> = enh
                .iter()
                .map(|&(e, n, h)| tm.to_ecef(e, n, h).unwrap_or_else(|| panic!("{e} {n}")))
                .collect();
            assert_eq!(crs.unproject_to_ecef_in_place(&mut enh), 0);
            for ((g, p), (single, block)) in
                zone.iter().zip(&points).zip(one_by_one.iter().zip(&enh))
            {
                let err_m = (*single - *p).norm().max(distance_m(*block, *p));
                let bound_m = if g.h_m <= 8000.0 { 1e-6 } else { 4e-6 };
                assert!(err_m < bound_m, "EPSG:{code} {g:?}: off by {err_m} m");
            }
        }
    }

    /// The rows of a reference table in tests/data: `epsg,lat_deg,lon_deg,easting_m,northing_m`.
    fn reference_rows(name: &str) -> Vec<(u16, f64, f64, f64, f64)> {
        let path = format!("{}/tests/data/{name}", env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
        text.lines()
            .filter(|l| !l.starts_with('#') && !l.starts_with("epsg"))
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                let num = |i: usize| -> f64 {
                    f[i].trim()
                        .parse()
                        .unwrap_or_else(|e| panic!("{path}: {l}: {e}"))
                };
                (num(0) as u16, num(1), num(2), num(3), num(4))
            })
            .collect()
    }

    #[test]
    fn proj_reference_tables_invert_to_their_geodetic_points_within_a_tenth_of_a_millimetre() {
        // the tables round easting and northing to 0.01 mm and latitude and longitude to 1e-10
        // degrees (0.01 mm)
        for (name, rows_expected) in [("utm_reference.csv", 120), ("cgcs2000_gk_reference.csv", 0)]
        {
            let rows = reference_rows(name);
            if rows_expected > 0 {
                assert_eq!(rows.len(), rows_expected, "{name}");
            }
            assert!(rows.len() >= 10, "{name}");
            let mut worst_m: f64 = 0.0;
            for (code, lat_deg, lon_deg, e, n) in rows {
                let (crs, tm) = crs_and_tm(code);
                for h_m in [0.0, 3000.0] {
                    let truth = crs
                        .ellipsoid()
                        .to_ecef(Geodetic::from_degrees(lat_deg, lon_deg, h_m))
                        .0;
                    let p = tm
                        .to_ecef(e, n, h_m)
                        .unwrap_or_else(|| panic!("{code} {e} {n}"));
                    let mut block = [(e, n, h_m)];
                    let mut ok = [false];
                    tm.unproject_block(&mut block, &mut ok);
                    assert!(ok[0], "{name}: EPSG:{code} {e} {n} not taken by the block");
                    let err_m = (p - truth).norm().max(distance_m(block[0], truth));
                    assert!(
                        err_m < 1e-4,
                        "{name}: EPSG:{code} {e} {n}: off by {err_m} m"
                    );
                    worst_m = worst_m.max(err_m);
                }
            }
            eprintln!("{name} inverted: worst {worst_m:e} m");
        }
    }

    #[test]
    fn a_block_unprojects_as_each_point_alone_does_and_leaves_what_it_cannot_take() {
        let (_, tm) = crs_and_tm(32650);
        // a swath 5 km across and 2 km along, then points a block's first cannot reach
        let mut enh: Vec<(f64, f64, f64)> = (0..20_000)
            .map(|k| {
                let across_m = (k % 200) as f64 * 25.0 - 2500.0;
                let along_m = (k / 200) as f64 * 20.0;
                (
                    230_000.0 + across_m,
                    3_375_000.0 + along_m,
                    (k % 7) as f64 * 100.0,
                )
            })
            .collect();
        let far = [
            (230_000.0, 3_375_000.0, 10.0),
            (790_000.0, 9_300_000.0, 10.0), // 500 km east and 6000 km north of the one before
            (f64::NAN, 3_375_000.0, 10.0),
            (230_000.0, 3_375_000.0, f64::INFINITY),
            (500_000.0, 10_500_000.0, 0.0), // beyond the pole
        ];
        enh.extend_from_slice(&far);
        let mut block = enh.clone();
        let mut ok = vec![false; block.len()];
        tm.unproject_block(&mut block, &mut ok);
        let mut worst_m: f64 = 0.0;
        for ((&(e, n, h), b), &k) in enh.iter().zip(&block).zip(&ok).take(20_000) {
            assert!(k, "{e} {n} {h} not taken");
            let p = tm.to_ecef(e, n, h).unwrap_or_else(|| panic!("{e} {n}"));
            worst_m = worst_m.max(distance_m(*b, p));
        }
        assert!(worst_m < 1e-8, "worst {worst_m} m");
        let tail = 20_000..enh.len();
        assert_eq!(ok[tail.clone()], [true, false, false, false, false]);
        for i in tail.skip(1) {
            let (a, b) = (enh[i], block[i]);
            assert!(
                a.0.to_bits() == b.0.to_bits()
                    && a.1.to_bits() == b.1.to_bits()
                    && a.2.to_bits() == b.2.to_bits(),
                "point {i} was changed"
            );
        }
        // the far point on its own is within the domain
        assert!(tm.to_ecef(far[1].0, far[1].1, far[1].2).is_some());
        assert!(tm.to_ecef(far[2].0, far[2].1, far[2].2).is_none());
        assert!(tm.to_ecef(far[3].0, far[3].1, far[3].2).is_none());
        assert!(tm.to_ecef(far[4].0, far[4].1, far[4].2).is_none());
    }

    #[test]
    fn points_the_fast_inverse_refuses_go_through_proj4rs_or_become_nan() {
        let (crs, _) = crs_and_tm(32633);
        let near_pole = Geodetic::from_degrees(89.6, 20.0, 150.0);
        let (e, n) = crs
            .project(near_pole.lat_rad, near_pole.lon_rad)
            .unwrap_or_else(|e| panic!("{e}"));
        let truth = crs.ellipsoid().to_ecef(near_pole).0;
        let mut points = [
            (e, n, 150.0),
            (f64::NAN, n, 0.0),
            (500_000.0, 5e6, f64::NAN),
            (1e9, 0.0, 0.0),
        ];
        assert_eq!(crs.unproject_to_ecef_in_place(&mut points), 3);
        assert!(
            distance_m(points[0], truth) < 1e-5,
            "{:?} vs {truth:?}",
            points[0]
        );
        for p in &points[1..] {
            assert!(p.0.is_nan() && p.1.is_nan() && p.2.is_nan(), "{p:?}");
        }
    }

    #[test]
    fn a_crs_without_the_fast_path_unprojects_through_proj4rs() {
        // RGF93 / Lambert-93: a Lambert conformal conic on GRS80
        let crs = Crs::from_epsg(EpsgCode(2154)).unwrap_or_else(|e| panic!("{e}"));
        assert!(crs.transverse_mercator().is_none());
        let g = Geodetic::from_degrees(46.5, 3.0, 420.0);
        let (e, n) = crs
            .project(g.lat_rad, g.lon_rad)
            .unwrap_or_else(|e| panic!("{e}"));
        let mut points = [(e, n, g.h_m), (f64::NAN, f64::NAN, 0.0)];
        assert_eq!(crs.unproject_to_ecef_in_place(&mut points), 1);
        let truth = crs.ellipsoid().to_ecef(g).0;
        assert!(
            distance_m(points[0], truth) < 1e-6,
            "{:?} vs {truth:?}",
            points[0]
        );
        assert!(points[1].0.is_nan());
    }

    #[test]
    fn two_newton_steps_recover_the_geodetic_latitude_to_full_precision() {
        let tm = TransverseMercator::new(WGS84, 0.0, 1.0, 0.0, 0.0);
        let e2 = WGS84.e2();
        let e = e2.sqrt();
        let mut worst_rad: f64 = 0.0;
        for i in 0..=1780 {
            let lat_rad = (i as f64 * 0.05 - 89.0).to_radians() * 0.999_9;
            let tau = lat_rad.tan();
            let sigma = (e * (e * lat_rad.sin()).atanh()).sinh();
            let taup = tau * (1.0 + sigma * sigma).sqrt() - sigma * (1.0 + tau * tau).sqrt();
            let mut tau_n = taup / (1.0 - e2);
            for _ in 0..NEWTON_STEPS {
                tau_n = tm.newton_step(taup, tau_n).0;
            }
            let back = tau_n.atan();
            worst_rad = worst_rad.max((back - lat_rad).abs());
        }
        // two units in the last place of a latitude near 1.5 rad, 3 nanometres
        assert!(worst_rad < 5e-16, "worst {worst_rad} rad");
    }

    #[test]
    fn points_up_to_the_reach_of_the_block_reference_unproject_as_alone_at_every_latitude() {
        // the block's first point at each latitude, then points 0.0095 rad (60 km) from it
        // north, south, east and west and diagonally: Newton's one step from the reference's
        // guess has to land where two steps from scratch do
        let (_, tm) = crs_and_tm(32650);
        let k0_a_m = 0.9996 * 6_367_449.145_8;
        let mut worst_m: f64 = 0.0;
        for lat_i in -14..=14 {
            let lat_deg = lat_i as f64 * 6.0;
            let (e0, n0, _) = tm
                .from_ecef(WGS84.to_ecef(Geodetic::from_degrees(lat_deg, 117.5, 0.0)).0)
                .unwrap_or_else(|| panic!("{lat_deg}"));
            let d_m = 0.0095 * k0_a_m;
            let mut enh = vec![(e0, n0, 300.0)];
            for (de, dn) in [
                (0.0, 1.0),
                (0.0, -1.0),
                (1.0, 0.0),
                (-1.0, 0.0),
                (0.7, 0.7),
                (-0.7, -0.7),
            ] {
                enh.push((e0 + de * d_m, n0 + dn * d_m, 300.0));
            }
            let mut block = enh.clone();
            let mut ok = vec![false; block.len()];
            tm.unproject_block(&mut block, &mut ok);
            for ((&(e, n, h), b), &k) in enh.iter().zip(&block).zip(&ok) {
                let p = tm.to_ecef(e, n, h).unwrap_or_else(|| panic!("{e} {n}"));
                assert!(k, "lat {lat_deg}: {e} {n} not taken");
                worst_m = worst_m.max(distance_m(*b, p));
            }
        }
        assert!(worst_m < 1e-8, "worst {worst_m} m");
    }
}
