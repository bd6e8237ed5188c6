//! Calibration targets seen by the strips: the points inside each target polygon, per strip,
//! and what the Mars-LiDAR field method measures on them.
//!
//! - Gable roof: the cross-section across the ridge. The profile coordinate of a point is its
//!   distance across the ridge from the polygon's centre, `d = (p - c) . n` with
//!   `n = (cos az, -sin az)` (E, N) for a ridge at azimuth `az`; points within a quarter of the
//!   roof's length of the centre along the ridge are kept, away from the gable ends. The ridge
//!   position of a strip is where the two roof faces meet: a line `h = a + b d` fitted to each
//!   side of the highest point (iterated once on the first estimate), and their intersection.
//!   The ridge offset between two opposite strips is the field method's `D`
//!   (`d_pitch = D / 2H` for a ridge across the flight direction).
//! - Pyramid: the apex estimate of a strip is the centroid of its highest 5 % of returns in the
//!   polygon (at least 3); the apex shift between two strips is the horizontal distance of their
//!   estimates (the field method's `S`, `d_heading = S / D`).

use serde::Serialize;

/// A target polygon in the output CRS.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TargetPolygon {
    pub id: String,
    pub kind: String,
    /// Vertices (E, N), m.
    pub ring_m: Vec<[f64; 2]>,
    /// Ridge azimuth (deg from north) when the file gives one; else from the longest edge.
    pub azimuth_deg: f64,
    /// Length along the ridge (m), when known; else from the polygon.
    pub length_m: f64,
    pub bbox_m: [f64; 4],
}

impl TargetPolygon {
    pub fn new(
        id: String,
        kind: String,
        ring_m: Vec<[f64; 2]>,
        azimuth_deg: Option<f64>,
        length_m: Option<f64>,
    ) -> TargetPolygon {
        let mut bbox = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in &ring_m {
            bbox = [
                bbox[0].min(p[0]),
                bbox[1].min(p[1]),
                bbox[2].max(p[0]),
                bbox[3].max(p[1]),
            ];
        }
        // the longest edge gives the ridge direction of a rectangle
        let mut best = (0.0, 0.0);
        for w in ring_m.windows(2) {
            let (de, dn) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
            let len = de.hypot(dn);
            if len > best.0 {
                best = (len, de.atan2(dn).to_degrees());
            }
        }
        TargetPolygon {
            id,
            kind,
            azimuth_deg: azimuth_deg.unwrap_or(best.1),
            length_m: length_m.unwrap_or(best.0),
            ring_m,
            bbox_m: bbox,
        }
    }

    pub fn centre_m(&self) -> [f64; 2] {
        [
            0.5 * (self.bbox_m[0] + self.bbox_m[2]),
            0.5 * (self.bbox_m[1] + self.bbox_m[3]),
        ]
    }

    /// Even-odd rule.
    pub fn contains(&self, e: f64, n: f64) -> bool {
        if e < self.bbox_m[0] || e > self.bbox_m[2] || n < self.bbox_m[1] || n > self.bbox_m[3] {
            return false;
        }
        let r = &self.ring_m;
        let mut inside = false;
        let mut j = r.len().saturating_sub(1);
        for i in 0..r.len() {
            let (a, b) = (r[i], r[j]);
            if (a[1] > n) != (b[1] > n) && e < (b[0] - a[0]) * (n - a[1]) / (b[1] - a[1]) + a[0] {
                inside = !inside;
            }
            j = i;
        }
        inside
    }

    /// Profile coordinates (across the ridge, along it) of a point (m).
    pub fn ridge_coordinates_m(&self, e: f64, n: f64) -> (f64, f64) {
        let c = self.centre_m();
        let (s, co) = self.azimuth_deg.to_radians().sin_cos();
        let (de, dn) = (e - c[0], n - c[1]);
        (de * co - dn * s, de * s + dn * co)
    }
}

/// A line fit `h = a + b d`.
fn line_fit(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = points.len() as f64;
    if points.len() < 3 {
        return None;
    }
    let (sd, sh) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p.0, b + p.1));
    let (md, mh) = (sd / n, sh / n);
    let (mut sdd, mut sdh) = (0.0, 0.0);
    for p in points {
        sdd += (p.0 - md).powi(2);
        sdh += (p.0 - md) * (p.1 - mh);
    }
    if sdd <= 1e-12 {
        return None;
    }
    let b = sdh / sdd;
    Some((mh - b * md, b))
}

/// The ridge of a cross-section `(d, h)`: across-ridge position and height where the two faces
/// meet.
pub fn ridge_of_profile(profile: &[(f64, f64)]) -> Option<(f64, f64)> {
    let top = profile.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1))?;
    let mut split = top.0;
    let mut result = None;
    for _ in 0..2 {
        let left: Vec<(f64, f64)> = profile.iter().copied().filter(|p| p.0 < split).collect();
        let right: Vec<(f64, f64)> = profile.iter().copied().filter(|p| p.0 >= split).collect();
        let (Some((a1, b1)), Some((a2, b2))) = (line_fit(&left), line_fit(&right)) else {
            return result;
        };
        if (b1 - b2).abs() < 1e-6 {
            return result;
        }
        let d = (a2 - a1) / (b1 - b2);
        result = Some((d, a1 + b1 * d));
        split = d;
    }
    result
}

/// The apex of a pyramid (E, N, h): the intersection of its face planes
/// ([`crate::calib::targets::pyramid_apex`]); where fewer than three faces can be found, the
/// centroid of the highest 5 % of points.
pub fn apex_of_points(points: &[[f64; 3]]) -> Option<[f64; 3]> {
    if points.len() < 3 {
        return None;
    }
    let v: Vec<nalgebra::Vector3<f64>> =
        points.iter().map(|p| nalgebra::Vector3::from(*p)).collect();
    if let Ok((apex, _)) = crate::calib::targets::pyramid_apex(&v) {
        return Some(apex.into());
    }
    let mut sorted: Vec<[f64; 3]> = points.to_vec();
    sorted.sort_by(|a, b| b[2].total_cmp(&a[2]));
    let k = (sorted.len() / 20).max(3);
    let top = &sorted[..k];
    let n = k as f64;
    Some([
        top.iter().map(|p| p[0]).sum::<f64>() / n,
        top.iter().map(|p| p[1]).sum::<f64>() / n,
        top.iter().map(|p| p[2]).sum::<f64>() / n,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sparsely_sampled_pyramid_has_its_apex_where_its_faces_meet() {
        // 100 m base, 30 m high, sampled every 3 m as from 3000 m: the highest returns sit
        // metres below the apex, the faces' intersection does not
        let (e0, n0, h0) = (241_000.0, 3_376_000.0, 20.0);
        let mut points = Vec::new();
        for i in -17..=17 {
            for j in -17..=17 {
                let (x, y) = (i as f64 * 3.0 + 0.7, j as f64 * 3.0 - 0.4);
                let r = x.abs().max(y.abs());
                if r < 50.0 {
                    points.push([e0 + x, n0 + y, h0 + 30.0 * (1.0 - r / 50.0)]);
                }
            }
        }
        let apex = apex_of_points(&points).unwrap_or_else(|| panic!("no apex"));
        let err = ((apex[0] - e0).powi(2) + (apex[1] - n0).powi(2) + (apex[2] - h0 - 30.0).powi(2))
            .sqrt();
        assert!(err < 0.05, "apex {apex:?} is {err} m off");
    }

    #[test]
    fn a_symmetric_roof_has_its_ridge_where_the_faces_meet() {
        let profile: Vec<(f64, f64)> = (0..200)
            .map(|i| {
                let d = -5.0 + i as f64 * 0.05;
                (d, 10.0 - 0.6 * (d - 0.3).abs())
            })
            .collect();
        let (d, h) = ridge_of_profile(&profile).unwrap_or_default();
        assert!((d - 0.3).abs() < 1e-6 && (h - 10.0).abs() < 1e-6, "{d} {h}");
    }

    #[test]
    fn polygons_contain_their_inside() {
        let t = TargetPolygon::new(
            "a".into(),
            "gable_roof".into(),
            vec![[0.0, 0.0], [0.0, 10.0], [4.0, 10.0], [4.0, 0.0], [0.0, 0.0]],
            None,
            None,
        );
        assert!(t.contains(2.0, 5.0) && !t.contains(5.0, 5.0));
        assert!((t.length_m - 10.0).abs() < 1e-12);
        // a ridge along north: across is easting
        let (across, along) = t.ridge_coordinates_m(3.0, 5.0);
        assert!((across - 1.0).abs() < 1e-9 && along.abs() < 1e-9);
    }

    #[test]
    fn the_apex_is_the_top_of_a_cone_of_points() {
        let mut pts = Vec::new();
        for i in 0..100 {
            for j in 0..100 {
                let (e, n) = (i as f64 * 0.1 - 5.0 + 100.0, j as f64 * 0.1 - 5.0 + 200.0);
                let r = (e - 100.2f64).abs().max((n - 200.1f64).abs());
                pts.push([e, n, 6.0 - r]);
            }
        }
        let a = apex_of_points(&pts).unwrap_or_default();
        assert!(
            (a[0] - 100.2).abs() < 0.15 && (a[1] - 200.1).abs() < 0.15,
            "{a:?}"
        );
    }
}
