//! The oscillating-mirror line scanner and the forward model of a pulse.
//!
//! # Pulse timing and mirror
//!
//! Strip `k` is scanned from its window's start `t0` (true GPS time) at `pulse_rate_hz`: pulse
//! `i` is emitted at `t_i = t0 + i / pulse_rate_hz`, for `i < floor((t1 - t0) pulse_rate_hz)`.
//! The mirror swings with a triangle wave across `+-fov/2`, starting at nadir, making
//! `scan_rate_hz` sweeps (scan lines) per second, as `sensor.json`'s `scanner.scan_rate_hz`
//! counts them: one full oscillation is two lines.
//!
//! ```text
//! phase = frac(i * (scan_rate_hz / 2) / pulse_rate_hz + 1/4),  theta_mirror = (fov/2) * (4 |phase - 1/2| - 1),  psi = 0
//! ```
//!
//! # Encoder, calibration and what is written
//!
//! With the true calibration (boresight `dr, dp, dh`, lever arm `a_b`, range offset `rho0`,
//! scan-angle scale `k` and offset `theta0`, time offset `dt`), the file holds
//!
//! ```text
//! scan_angle_rad = f32((theta_mirror - theta0) / k)         the encoder reading
//! theta          = k * f64(scan_angle_rad) + theta0         the angle the beam really has
//! time_s         = t_i - dt                                 the scanner's clock
//! range_m        = |X - O| - rho0 + n,   n ~ N(0, sigma)    measured range
//! ```
//!
//! so the angle in the file is exactly the one that was cast, and FORMATS.md section 1 with the
//! true calibration gives back the true point (up to the noise along the beam).
//!
//! # Forward model
//!
//! Exactly the georeferencing equation of FORMATS.md section 1, written independently of
//! `georef`: at the true time `t_i`, with `R_e_b = R_e_n(lat, lon) R_n_b` from
//! [`super::flight::Trajectory::pose`],
//!
//! ```text
//! u_s = [sin psi, cos psi sin theta, cos psi cos theta]
//! R_b_s = Rz(dh) Ry(dp) Rx(dr)
//! O_e = P_e + R_e_b a_b                         scanner origin
//! u_e = R_e_b R_b_s u_s                         beam direction
//! X   = O_e + |X - O_e| u_e                     first intersection with the scene
//! ```
//!
//! The ray is cast in the scene's ENU frame (`O` and `u` rotated there). The aircraft's motion
//! during the pulse's flight time (about 1 mm at 3 km) is not modelled, as the contract's
//! equation does not. A pulse whose ray meets nothing within `max_range_m` is written with
//! range 0 and [`FLAG_NO_RETURN`].
//!
//! Intensity: `65535 * clamp(rho_mat * |cos incidence| * (H_ref / range)^2 * (1 + 0.05 n'), 0,
//! 1)`, `rho_mat` the material's reflectance ([`super::scene::Material`]), `H_ref` the lowest
//! strip's height above ground, `n'` standard normal speckle; at least 1 for a return.
//!
//! # Truth
//!
//! Per pulse the true hit `X` in the output CRS: ECEF to geodetic on the CRS's ellipsoid, then
//! projected; NaN for pulses without return. Its `time_s` is the file's time.
//!
//! Noise is drawn per pulse from [`super::rng::Rng::for_pulse`], so a pulse's values depend on
//! the seed, strip and index only, not on the chunking or the thread count.

use super::SimModelError;
use super::flight::{Pose, StripWindow, Trajectory};
use super::rng::Rng;
use super::scene::{Hit, Scene};
use crate::formats::lmr::{FLAG_NO_RETURN, Pulse};
use crate::geodesy::crs::Crs;
use crate::geodesy::{Ecef, LocalEnu};
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The scanner's pattern and rates, as in `sensor.json`'s `scanner`, plus the range limit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScannerSpec {
    /// Full field of view across track (degrees).
    pub fov_deg: f64,
    pub pulse_rate_hz: f64,
    /// Sweeps (scan lines) per second; a full mirror oscillation is two.
    pub scan_rate_hz: f64,
    /// Longest range with a detectable return (m).
    pub max_range_m: f64,
}

/// The calibration in working units (radians, metres): the georeferencing's own type, used
/// here as plain values.
pub use crate::georef::Calibration;

/// The true position of a pulse's hit in the output CRS (NaN without return) and the file's
/// time of the pulse.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthPoint {
    pub time_s: f64,
    pub easting_m: f64,
    pub northing_m: f64,
    /// Ellipsoidal height on the output CRS's ellipsoid.
    pub h_m: f64,
}

/// The beam direction in the scanner frame, `u_s = [sin psi, cos psi sin theta, cos psi cos theta]`.
pub fn beam_scanner(theta_rad: f64, psi_rad: f64) -> Vector3<f64> {
    let (st, ct) = theta_rad.sin_cos();
    let (sp, cp) = psi_rad.sin_cos();
    Vector3::new(sp, cp * st, cp * ct)
}

/// The scanner origin and the beam's unit direction in ECEF for a pose, calibration and angles.
pub fn beam_ecef(
    pose: &Pose,
    calibration: &Calibration,
    theta_rad: f64,
    psi_rad: f64,
) -> (Ecef, Vector3<f64>) {
    let scanner_to_ecef = pose.body_to_ecef * calibration.scanner_to_body();
    let origin = Ecef(pose.position_ecef.0 + pose.body_to_ecef * calibration.lever_arm_body_m);
    (origin, scanner_to_ecef * beam_scanner(theta_rad, psi_rad))
}

/// The mirror angle (rad) of pulse `index` for a scanner: the triangle wave from nadir.
pub fn mirror_angle_rad(scanner: &ScannerSpec, index: u64) -> f64 {
    let cycles = index as f64 * (0.5 * scanner.scan_rate_hz / scanner.pulse_rate_hz) + 0.25;
    let phase = cycles - cycles.floor();
    0.5 * scanner.fov_deg.to_radians() * (4.0 * (phase - 0.5).abs() - 1.0)
}

/// Everything about one simulated pulse, for tests and diagnostics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PulseDetail {
    pub pulse: Pulse,
    /// True emission time (GPS seconds of week).
    pub true_time_s: f64,
    /// The scan angle that was cast (rad): `scale * f64(pulse.scan_angle_rad) + offset`.
    pub true_scan_angle_rad: f64,
    pub origin_enu_m: Vector3<f64>,
    pub direction_enu: Vector3<f64>,
    pub hit: Option<Hit>,
}

/// The inputs of the forward model shared by all pulses of a run.
pub struct PulseModel<'a> {
    pub scene: &'a Scene,
    pub trajectory: &'a Trajectory,
    pub frame: &'a LocalEnu,
    pub scanner: ScannerSpec,
    pub truth: Calibration,
    pub range_noise_m: f64,
    pub reference_range_m: f64,
}

impl PulseModel<'_> {
    /// Simulates pulse `index` of a strip whose window is `window` (index of the strip `strip`,
    /// for the noise stream).
    pub fn pulse(&self, window: &StripWindow, strip: usize, index: u64, seed: u64) -> PulseDetail {
        let cal = &self.truth;
        let true_time_s = window.t_start_s + index as f64 / self.scanner.pulse_rate_hz;
        let mirror_rad = mirror_angle_rad(&self.scanner, index);
        let encoder_rad = ((mirror_rad - cal.scan_angle_offset_rad) / cal.scan_angle_scale) as f32;
        let theta_rad = cal.scan_angle_scale * f64::from(encoder_rad) + cal.scan_angle_offset_rad;
        let pose = self.trajectory.pose(true_time_s);
        let (origin_ecef, dir_ecef) = beam_ecef(&pose, cal, theta_rad, 0.0);
        let origin_enu_m = self.frame.from_ecef(origin_ecef);
        let direction_enu = self.frame.dir_from_ecef(dir_ecef);
        let hit = self
            .scene
            .cast(origin_enu_m, direction_enu, self.scanner.max_range_m);
        let mut rng = Rng::for_pulse(seed, strip, index);
        let range_noise = rng.normal() * self.range_noise_m;
        let speckle = rng.normal();
        let time_s = true_time_s - cal.time_offset_s;
        let pulse = match hit {
            Some(h) => {
                let cos_incidence = h.normal_enu.dot(&direction_enu).abs();
                let falloff = (self.reference_range_m / h.distance_m).powi(2);
                let level =
                    h.material.reflectance() * cos_incidence * falloff * (1.0 + 0.05 * speckle);
                Pulse {
                    time_s,
                    range_m: h.distance_m - cal.range_offset_m + range_noise,
                    scan_angle_rad: encoder_rad,
                    along_angle_rad: 0.0,
                    intensity: (level.clamp(0.0, 1.0) * 65535.0).round().max(1.0) as u16,
                    return_number: 1,
                    number_of_returns: 1,
                    flags: 0,
                }
            }
            None => Pulse {
                time_s,
                range_m: 0.0,
                scan_angle_rad: encoder_rad,
                along_angle_rad: 0.0,
                intensity: 0,
                return_number: 1,
                number_of_returns: 1,
                flags: FLAG_NO_RETURN,
            },
        };
        PulseDetail {
            pulse,
            true_time_s,
            true_scan_angle_rad: theta_rad,
            origin_enu_m,
            direction_enu,
            hit,
        }
    }
}

/// Pulses of a strip with the truth of each, in the same order.
pub type PulseChunk = (Vec<Pulse>, Vec<TruthPoint>);

/// Pulses per parallel work item.
const BLOCK_PULSES: usize = 8192;

/// Simulates pulses `first .. first + n` of a strip (clipped to its pulse count) in parallel,
/// with the truth in `crs`.
pub fn simulate_pulses(
    model: &PulseModel<'_>,
    crs: &Crs,
    window: &StripWindow,
    strip: usize,
    range: std::ops::Range<u64>,
    seed: u64,
) -> Result<PulseChunk, SimModelError> {
    let ellipsoid = crs.ellipsoid();
    let starts: Vec<u64> = (range.start..range.end).step_by(BLOCK_PULSES).collect();
    let blocks: Vec<Result<PulseChunk, SimModelError>> = starts
        .par_iter()
        .map(|&start| {
            let end = (start + BLOCK_PULSES as u64).min(range.end);
            let mut pulses = Vec::with_capacity((end - start) as usize);
            let mut truth = Vec::with_capacity((end - start) as usize);
            let mut lon_lat_h = Vec::with_capacity((end - start) as usize);
            let mut slots = Vec::with_capacity((end - start) as usize);
            for index in start..end {
                let d = model.pulse(window, strip, index, seed);
                if let Some(hit) = d.hit {
                    let g = ellipsoid.to_geodetic(model.frame.to_ecef(hit.point_enu_m));
                    slots.push(truth.len());
                    lon_lat_h.push((g.lon_rad, g.lat_rad, g.h_m));
                }
                truth.push(TruthPoint {
                    time_s: d.pulse.time_s,
                    easting_m: f64::NAN,
                    northing_m: f64::NAN,
                    h_m: f64::NAN,
                });
                pulses.push(d.pulse);
            }
            crs.project_in_place(&mut lon_lat_h)
                .map_err(|e| SimModelError::Projection {
                    strip,
                    message: e.to_string(),
                })?;
            for (slot, (e, n, h)) in slots.into_iter().zip(lon_lat_h) {
                truth[slot].easting_m = e;
                truth[slot].northing_m = n;
                truth[slot].h_m = h;
            }
            Ok((pulses, truth))
        })
        .collect();
    let count = (range.end - range.start) as usize;
    let mut pulses = Vec::with_capacity(count);
    let mut truth = Vec::with_capacity(count);
    for block in blocks {
        let (p, t) = block?;
        pulses.extend(p);
        truth.extend(t);
    }
    Ok((pulses, truth))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::sbet::SbetRecord;
    use crate::geodesy::ned_to_ecef;
    use crate::sim::flight::wrap_pi;
    use crate::sim::{Scenario, Simulation};
    use nalgebra::Rotation3;

    fn sim(name: &str) -> Simulation {
        let s = Scenario::builtin(name).unwrap_or_else(|e| panic!("{e}"));
        Simulation::new(&s).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn the_mirror_starts_at_nadir_and_sweeps_the_whole_field_of_view() {
        let scanner = ScannerSpec {
            fov_deg: 60.0,
            pulse_rate_hz: 1000.0,
            scan_rate_hz: 20.0,
            max_range_m: 1e4,
        };
        assert!(mirror_angle_rad(&scanner, 0).abs() < 1e-15);
        // 20 lines per second at 1 kHz: 50 pulses a line; half a line later (25 pulses) the
        // mirror is at an edge
        assert!((mirror_angle_rad(&scanner, 25).abs() - 30f64.to_radians()).abs() < 1e-12);
        let max = (0..100)
            .map(|i| mirror_angle_rad(&scanner, i))
            .fold(f64::NEG_INFINITY, f64::max);
        let min = (0..100)
            .map(|i| mirror_angle_rad(&scanner, i))
            .fold(f64::INFINITY, f64::min);
        assert!(
            (max - 30f64.to_radians()).abs() < 1e-12 && (min + 30f64.to_radians()).abs() < 1e-12
        );
    }

    #[test]
    fn a_nadir_pulse_at_zero_attitude_and_boresight_hits_straight_below_at_the_scene_height() {
        let s = sim("tiny");
        let frame = *s.frame();
        // a level pose at 100 m above the origin, heading north
        let p_enu = Vector3::new(3.0, -4.0, 100.0);
        let pose = Pose {
            position_ecef: frame.to_ecef(p_enu),
            body_to_ecef: ned_to_ecef(frame.origin.lat_rad, frame.origin.lon_rad),
        };
        let zero = Calibration {
            boresight_roll_rad: 0.0,
            boresight_pitch_rad: 0.0,
            boresight_heading_rad: 0.0,
            lever_arm_body_m: Vector3::zeros(),
            range_offset_m: 0.0,
            scan_angle_scale: 1.0,
            scan_angle_offset_rad: 0.0,
            time_offset_s: 0.0,
        };
        let (o, u) = beam_ecef(&pose, &zero, 0.0, 0.0);
        let hit = s
            .scene()
            .cast(frame.from_ecef(o), frame.dir_from_ecef(u), 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        let below = Vector3::new(3.0, -4.0, s.scene().surface_height_m(3.0, -4.0));
        assert!(
            (hit.point_enu_m - below).norm() < 1e-9,
            "{:?} vs {below:?}",
            hit.point_enu_m
        );
        assert!((hit.distance_m - (100.0 - below.z)).abs() < 1e-9);
    }

    #[test]
    fn truth_points_lie_on_the_scene_surface_and_ranges_are_distance_minus_offset() {
        let s = sim("tiny").with_range_noise(0.0);
        let model = s.pulse_model();
        let window = s.trajectory().strips()[0];
        let mut hits = 0;
        for index in (0..s.strip_pulse_count(0)).step_by(97) {
            let d = model.pulse(&window, 0, index, 7);
            if let Some(hit) = d.hit {
                hits += 1;
                assert!(s.scene().implicit_m(hit.point_enu_m).abs() < 1e-6);
                let back = (hit.point_enu_m - d.origin_enu_m).norm();
                let rho0 = s.truth_calibration().range_offset_m;
                assert!((d.pulse.range_m + rho0 - back).abs() < 1e-9);
                // the scan angle in the file is what was cast
                let cal = s.truth_calibration();
                let cast = cal.scan_angle_scale * f64::from(d.pulse.scan_angle_rad)
                    + cal.scan_angle_offset_rad;
                assert_eq!(cast, d.true_scan_angle_rad);
            }
        }
        assert!(hits > 300);
    }

    #[test]
    fn a_truth_point_is_the_georeferencing_equation_applied_to_the_file_values() {
        // the equation of FORMATS.md section 1 from the SBET record's angles (not the pose),
        // at the same time: the chain lat/lon -> R_e_n, angles -> R_n_b agrees to the micrometre
        let scenario = Scenario::builtin("tiny-full").unwrap_or_else(|e| panic!("{e}"));
        let s = Simulation::new(&scenario.with_range_noise(0.0)).unwrap_or_else(|e| panic!("{e}"));
        let cal = *s.truth_calibration();
        let (pulses, truth) = s
            .strip_chunk(1, 1000, 50, 3)
            .unwrap_or_else(|e| panic!("{e}"));
        let mut checked = 0;
        for (p, t) in pulses.iter().zip(&truth) {
            if p.flags & FLAG_NO_RETURN != 0 {
                assert!(t.easting_m.is_nan());
                continue;
            }
            let r = s.trajectory().sbet_record(p.time_s + cal.time_offset_s);
            let x = georef_equation(&r, &cal, p);
            let g = s.crs().ellipsoid().to_geodetic(x);
            let (e, n) = s
                .crs()
                .project(g.lat_rad, g.lon_rad)
                .unwrap_or_else(|e| panic!("{e}"));
            assert!(
                (e - t.easting_m).abs() < 1e-6
                    && (n - t.northing_m).abs() < 1e-6
                    && (g.h_m - t.h_m).abs() < 1e-6
            );
            checked += 1;
        }
        assert!(checked > 40);
    }

    /// FORMATS.md section 1, verbatim.
    fn georef_equation(r: &SbetRecord, cal: &Calibration, p: &Pulse) -> Ecef {
        let p_e = crate::geodesy::WGS84.to_ecef(crate::geodesy::Geodetic {
            lat_rad: r.lat_rad,
            lon_rad: r.lon_rad,
            h_m: r.alt_m,
        });
        let r_e_n = ned_to_ecef(r.lat_rad, r.lon_rad);
        let r_n_b = Rotation3::from_euler_angles(
            r.roll_rad,
            r.pitch_rad,
            r.platform_heading_rad - r.wander_rad,
        );
        let theta = cal.scan_angle_scale * f64::from(p.scan_angle_rad) + cal.scan_angle_offset_rad;
        let u_s = beam_scanner(theta, f64::from(p.along_angle_rad));
        let in_body =
            cal.lever_arm_body_m + cal.scanner_to_body() * u_s * (p.range_m + cal.range_offset_m);
        Ecef(p_e.0 + r_e_n * (r_n_b * in_body))
    }

    /// Linear interpolation of two SBET records, angles along the short arc.
    fn interpolate(a: &SbetRecord, b: &SbetRecord, t: f64) -> SbetRecord {
        let w = (t - a.time_s) / (b.time_s - a.time_s);
        let lin = |x: f64, y: f64| x + w * (y - x);
        let ang = |x: f64, y: f64| x + w * wrap_pi(y - x);
        SbetRecord {
            time_s: t,
            lat_rad: lin(a.lat_rad, b.lat_rad),
            lon_rad: lin(a.lon_rad, b.lon_rad),
            alt_m: lin(a.alt_m, b.alt_m),
            roll_rad: ang(a.roll_rad, b.roll_rad),
            pitch_rad: ang(a.pitch_rad, b.pitch_rad),
            platform_heading_rad: ang(a.platform_heading_rad, b.platform_heading_rad),
            wander_rad: ang(a.wander_rad, b.wander_rad),
            ..*a
        }
    }

    #[test]
    fn interpolating_the_200_hz_records_reproduces_the_mars_truth_to_a_few_tenths_of_a_millimetre()
    {
        let scenario = Scenario::builtin("mars-3000").unwrap_or_else(|e| panic!("{e}"));
        let s = Simulation::new(&scenario.with_range_noise(0.0)).unwrap_or_else(|e| panic!("{e}"));
        let cal = *s.truth_calibration();
        let mut worst_m: f64 = 0.0;
        for strip in [0, 4] {
            let count = s.strip_pulse_count(strip);
            let (pulses, truth) = s
                .strip_chunk(strip, count / 3, 4000, 1)
                .unwrap_or_else(|e| panic!("{e}"));
            for (p, t) in pulses.iter().zip(&truth).step_by(7) {
                if p.flags & FLAG_NO_RETURN != 0 {
                    continue;
                }
                let t_true = p.time_s + cal.time_offset_s;
                let k = ((t_true - s.trajectory().t_start_s()) * 200.0).floor() as u64;
                let recs = s.trajectory().sbet_chunk(k, 2, 200.0);
                let r = interpolate(&recs[0], &recs[1], t_true);
                let x = georef_equation(&r, &cal, p);
                let g = s.crs().ellipsoid().to_geodetic(x);
                let (e, n) = s
                    .crs()
                    .project(g.lat_rad, g.lon_rad)
                    .unwrap_or_else(|e| panic!("{e}"));
                let d = Vector3::new(e - t.easting_m, n - t.northing_m, g.h_m - t.h_m).norm();
                worst_m = worst_m.max(d);
            }
        }
        assert!(worst_m < 4e-4, "worst {worst_m} m");
    }

    #[test]
    fn the_same_seed_gives_the_same_pulses_and_another_seed_other_noise() {
        let s = sim("tiny");
        let (a, ta) = s
            .strip_chunk(0, 100, 20_000, 11)
            .unwrap_or_else(|e| panic!("{e}"));
        let (b, tb) = s
            .strip_chunk(0, 100, 20_000, 11)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(a, b);
        assert_eq!(ta.len(), tb.len());
        assert!(
            ta.iter()
                .zip(&tb)
                .all(|(x, y)| x.easting_m.to_bits() == y.easting_m.to_bits())
        );
        // chunking does not matter
        let (c1, _) = s
            .strip_chunk(0, 100, 7_000, 11)
            .unwrap_or_else(|e| panic!("{e}"));
        let (c2, _) = s
            .strip_chunk(0, 7_100, 13_000, 11)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!([c1, c2].concat(), a);
        let (d, td) = s
            .strip_chunk(0, 100, 20_000, 12)
            .unwrap_or_else(|e| panic!("{e}"));
        let differ = a
            .iter()
            .zip(&d)
            .filter(|(x, y)| x.range_m != y.range_m)
            .count();
        assert!(differ > 19_000);
        // the truth does not depend on the noise
        assert!(
            ta.iter()
                .zip(&td)
                .all(|(x, y)| x.easting_m.to_bits() == y.easting_m.to_bits())
        );
    }

    #[test]
    fn range_noise_has_the_scenario_sigma() {
        let s = sim("tiny");
        let clean = sim("tiny").with_range_noise(0.0);
        let (a, _) = s
            .strip_chunk(0, 0, 20_000, 5)
            .unwrap_or_else(|e| panic!("{e}"));
        let (b, _) = clean
            .strip_chunk(0, 0, 20_000, 5)
            .unwrap_or_else(|e| panic!("{e}"));
        let d: Vec<f64> = a
            .iter()
            .zip(&b)
            .filter(|(x, _)| x.flags == 0)
            .map(|(x, y)| x.range_m - y.range_m)
            .collect();
        let rms = (d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt();
        let sigma = s.scenario().range_noise_m;
        assert!((rms - sigma).abs() < 0.03 * sigma, "rms {rms} vs {sigma}");
    }

    #[test]
    fn pulses_beyond_the_strip_are_not_generated() {
        let s = sim("tiny");
        let n = s.strip_pulse_count(1);
        let (p, t) = s
            .strip_chunk(1, n - 10, 1000, 1)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((p.len(), t.len()), (10, 10));
        let (p, _) = s
            .strip_chunk(9, 0, 1000, 1)
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(p.is_empty());
    }
}
