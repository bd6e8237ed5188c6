//! Calibration targets and check points, exact from the scene.
//!
//! **Targets** (FORMATS.md section 6): one polygon per gable roof, flat surface and pyramid: the
//! footprint (for a pyramid its pad) enlarged on every side by a margin of ground, 20 % of the
//! footprint's longer side but at least 2 m, its corners taken on the terrain plane and given
//! in WGS84 longitude and latitude (degrees), counter-clockwise and closed (RFC 7946).
//!
//! **Check points**: points of the terrain plane on open ground, in the output CRS (easting,
//! northing, ellipsoidal height on the CRS's ellipsoid). Candidates lie on a 25 x 25 grid over
//! the scene's extent (the objects' footprints and the strips' scanned areas, intersected);
//! kept are those at least `max(3 m, 1 % of the lowest flying height)` from every footprint
//! and inside the swaths (90 % of the half width) of at least two strips; of those, the
//! requested number is taken evenly through the list. Heights are exact: the ENU terrain point
//! is converted, not sampled.

use super::SimModelError;
use super::flight::StripWindow;
use super::scene::{Scene, SceneObject};
use crate::geodesy::crs::Crs;
use crate::geodesy::{LocalEnu, WGS84};
use nalgebra::Vector3;
use serde::Serialize;

/// A calibration target polygon.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Target {
    pub id: String,
    /// `gable_roof`, `flat_surface` or `pyramid`.
    pub kind: &'static str,
    /// Closed ring (first = last), counter-clockwise, `[lon_deg, lat_deg]` WGS84.
    pub ring_lon_lat_deg: Vec<[f64; 2]>,
    /// Ridge height above the ground at the centre, slab height, or pyramid height above its pad.
    pub height_m: f64,
    pub azimuth_deg: f64,
    pub length_m: f64,
    pub width_m: f64,
    pub margin_m: f64,
}

/// A surveyed ground point in the output CRS.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckPoint {
    pub id: String,
    pub easting_m: f64,
    pub northing_m: f64,
    /// Ellipsoidal height on the output CRS's ellipsoid.
    pub h_m: f64,
    /// The same point in the scene's ENU frame.
    pub enu_m: [f64; 3],
}

fn lon_lat_deg(frame: &LocalEnu, enu_m: Vector3<f64>) -> [f64; 2] {
    let g = WGS84.to_geodetic(frame.to_ecef(enu_m));
    [g.lon_rad.to_degrees(), g.lat_rad.to_degrees()]
}

/// The target polygons of every object in the scene.
pub fn targets(scene: &Scene, frame: &LocalEnu) -> Vec<Target> {
    scene
        .objects
        .iter()
        .map(|object| {
            let (length_m, width_m) = object.footprint_m();
            let margin_m = (0.2 * length_m.max(width_m)).max(2.0);
            let corners = object.footprint_corners_enu_m(margin_m);
            let mut ring: Vec<[f64; 2]> = corners
                .iter()
                .map(|c| {
                    lon_lat_deg(
                        frame,
                        Vector3::new(c[0], c[1], scene.terrain.height_m(c[0], c[1])),
                    )
                })
                .collect();
            ring.push(ring[0]);
            let height_m = match object {
                SceneObject::GableRoof { ridge_height_m, .. } => *ridge_height_m,
                SceneObject::FlatSurface { height_m, .. }
                | SceneObject::Pyramid { height_m, .. } => *height_m,
            };
            Target {
                id: object.id().to_string(),
                kind: object.kind(),
                ring_lon_lat_deg: ring,
                height_m,
                azimuth_deg: object.azimuth_deg(),
                length_m,
                width_m,
                margin_m,
            }
        })
        .collect()
}

/// How many strips' swaths (90 % of the half width) cover the horizontal point `(x, y)`.
fn coverage(
    strips: &[StripWindow],
    starts: &[[f64; 2]],
    lengths: &[f64],
    half_fov_rad: f64,
    scene: &Scene,
    x: f64,
    y: f64,
) -> usize {
    strips
        .iter()
        .zip(starts)
        .zip(lengths)
        .filter(|((w, s), len)| {
            let (sa, ca) = w.azimuth_deg.to_radians().sin_cos();
            let (dx, dy) = (x - s[0], y - s[1]);
            let along = dx * sa + dy * ca;
            let across = dx * ca - dy * sa;
            let agl = w.altitude_m - scene.terrain.height_m(x, y);
            along >= 0.0 && along <= **len && across.abs() <= 0.9 * agl * half_fov_rad.tan()
        })
        .count()
}

/// Check points on open ground, see the module docs.
#[allow(clippy::too_many_arguments)]
pub fn check_points(
    scene: &Scene,
    frame: &LocalEnu,
    crs: &Crs,
    strips: &[StripWindow],
    starts: &[[f64; 2]],
    lengths: &[f64],
    half_fov_rad: f64,
    count: usize,
) -> Result<Vec<CheckPoint>, SimModelError> {
    if count == 0 || strips.is_empty() {
        return Ok(Vec::new());
    }
    // the scanned area's bounding box
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for ((w, s), len) in strips.iter().zip(starts).zip(lengths) {
        let (sa, ca) = w.azimuth_deg.to_radians().sin_cos();
        let half_m = 0.9 * (w.altitude_m - scene.terrain.z0_m).abs() * half_fov_rad.tan();
        for (a, r) in [
            (0.0, -half_m),
            (0.0, half_m),
            (*len, -half_m),
            (*len, half_m),
        ] {
            let (x, y) = (s[0] + a * sa + r * ca, s[1] + a * ca - r * sa);
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    // shrink to the objects' extent when they occupy less (the survey area)
    if !scene.objects.is_empty() {
        let (mut ox0, mut ox1, mut oy0, mut oy1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for o in &scene.objects {
            for c in o.footprint_corners_enu_m(0.0) {
                ox0 = ox0.min(c[0]);
                ox1 = ox1.max(c[0]);
                oy0 = oy0.min(c[1]);
                oy1 = oy1.max(c[1]);
            }
        }
        let (mx, my) = (0.3 * (ox1 - ox0), 0.3 * (oy1 - oy0));
        x0 = x0.max(ox0 - mx);
        x1 = x1.min(ox1 + mx);
        y0 = y0.max(oy0 - my);
        y1 = y1.min(oy1 + my);
    }
    let lowest_agl_m = strips
        .iter()
        .map(|w| w.altitude_m - scene.terrain.z0_m)
        .fold(f64::INFINITY, f64::min);
    let clearance_m = (0.01 * lowest_agl_m).max(3.0);
    let n = 25;
    let mut candidates = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let x = x0 + (x1 - x0) * (i as f64 + 0.5) / n as f64;
            let y = y0 + (y1 - y0) * (j as f64 + 0.5) / n as f64;
            if scene.clearance_m(x, y) >= clearance_m
                && coverage(strips, starts, lengths, half_fov_rad, scene, x, y) >= 2
            {
                candidates.push((x, y));
            }
        }
    }
    let take = count.min(candidates.len());
    let ellipsoid = crs.ellipsoid();
    (0..take)
        .map(|k| {
            let (x, y) = candidates[k * candidates.len() / take];
            let enu = Vector3::new(x, y, scene.terrain.height_m(x, y));
            let g = ellipsoid.to_geodetic(frame.to_ecef(enu));
            let (easting_m, northing_m) =
                crs.project(g.lat_rad, g.lon_rad)
                    .map_err(|e| SimModelError::Projection {
                        strip: usize::MAX,
                        message: e.to_string(),
                    })?;
            Ok(CheckPoint {
                id: format!("CP{:02}", k + 1),
                easting_m,
                northing_m,
                h_m: g.h_m,
                enu_m: enu.into(),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use crate::sim::{Scenario, Simulation};
    use nalgebra::Vector3;

    fn sim(name: &str) -> Simulation {
        Simulation::new(&Scenario::builtin(name).unwrap_or_else(|e| panic!("{e}")))
            .unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn every_object_becomes_a_closed_counter_clockwise_target_around_its_footprint() {
        for name in ["mars-3000", "uav-120", "tiny"] {
            let s = sim(name);
            let targets = s.targets();
            assert_eq!(targets.len(), s.scene().objects.len());
            for t in &targets {
                let r = &t.ring_lon_lat_deg;
                assert_eq!(r.len(), 5);
                assert_eq!(r[0], r[4]);
                let area2: f64 = (0..4)
                    .map(|i| r[i][0] * r[i + 1][1] - r[i + 1][0] * r[i][1])
                    .sum();
                assert!(area2 > 0.0, "{} runs clockwise", t.id);
            }
            let kinds: Vec<&str> = targets.iter().map(|t| t.kind).collect();
            for kind in ["gable_roof", "flat_surface", "pyramid"] {
                assert!(kinds.contains(&kind), "{name} has no {kind}");
            }
        }
    }

    #[test]
    fn check_points_lie_on_open_terrain_and_convert_exactly() {
        for name in ["mars-3000", "uav-120", "tiny"] {
            let s = sim(name);
            let cps = s.check_points().unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(cps.len(), s.scenario().check_point_count, "{name}");
            for cp in &cps {
                let [x, y, z] = cp.enu_m;
                assert!(
                    (s.scene().surface_height_m(x, y) - z).abs() < 1e-9,
                    "{name} {} is on an object",
                    cp.id
                );
                assert!(s.scene().clearance_m(x, y) >= 3.0);
                // back from the CRS to ENU
                let (lat, lon) = s
                    .crs()
                    .unproject(cp.easting_m, cp.northing_m)
                    .unwrap_or_else(|e| panic!("{e}"));
                let g = crate::geodesy::Geodetic {
                    lat_rad: lat,
                    lon_rad: lon,
                    h_m: cp.h_m,
                };
                let back = s.frame().from_ecef(s.crs().ellipsoid().to_ecef(g));
                assert!(
                    (back - Vector3::new(x, y, z)).norm() < 1e-4,
                    "{name} {}: {back:?}",
                    cp.id
                );
            }
        }
    }
}
