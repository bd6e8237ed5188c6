//! The lidar equation against 12 pulses georeferenced independently (numpy + PROJ 9.5.1),
//! tests/data/georef_vectors.json.

use crate::test_data;
use lidarmill::geodesy::crs::{Crs, EpsgCode};
use lidarmill::georef::{Calibration, Georeferencer};
use lidarmill::trajectory::{Trajectory, TrajectorySample};
use nalgebra::Vector3;
use serde_json::Value;

fn f(v: &Value, path: &[&str]) -> f64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_f64()
        .unwrap_or_else(|| panic!("no number at {path:?}"))
}

#[test]
fn single_pulses_agree_with_the_independent_vectors_to_a_tenth_of_a_millimetre() {
    let text =
        std::fs::read_to_string(test_data("georef_vectors.json")).unwrap_or_else(|e| panic!("{e}"));
    let doc: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    let vectors = doc["vectors"]
        .as_array()
        .unwrap_or_else(|| panic!("no vectors"));
    assert_eq!(vectors.len(), 12);
    // any projected CRS will do: the comparison is in ECEF
    let crs = Crs::from_epsg(EpsgCode(32650)).unwrap_or_else(|e| panic!("{e}"));
    for (i, v) in vectors.iter().enumerate() {
        let t = &v["trajectory"];
        let sample = TrajectorySample::from_sbet(
            0.0,
            f(t, &["lat_deg"]).to_radians(),
            f(t, &["lon_deg"]).to_radians(),
            f(t, &["h_m"]),
            f(t, &["roll_deg"]).to_radians(),
            f(t, &["pitch_deg"]).to_radians(),
            f(t, &["platform_heading_deg"]).to_radians(),
            f(t, &["wander_deg"]).to_radians(),
        );
        let mut next = sample;
        next.time_s = 0.005;
        let trajectory = Trajectory::new(vec![sample, next]).unwrap_or_else(|e| panic!("{e}"));
        let c = &v["calibration"];
        let lever: Vec<f64> = (0..3)
            .map(|k| c["lever_arm_m"][k].as_f64().unwrap_or(f64::NAN))
            .collect();
        let calibration = Calibration {
            boresight_roll_rad: f(c, &["boresight_deg", "roll"]).to_radians(),
            boresight_pitch_rad: f(c, &["boresight_deg", "pitch"]).to_radians(),
            boresight_heading_rad: f(c, &["boresight_deg", "heading"]).to_radians(),
            lever_arm_body_m: Vector3::new(lever[0], lever[1], lever[2]),
            range_offset_m: f(c, &["range_offset_m"]),
            ..Calibration::default()
        };
        let g = Georeferencer::new(&trajectory, calibration, &crs);
        let p = &v["pulse"];
        let pose = trajectory.pose_at(0, 0.0);
        let (x, _) = g.measurement_to_ecef(
            &pose,
            f(p, &["range_m"]),
            f(p, &["scan_angle_rad"]),
            f(p, &["along_angle_rad"]),
        );
        let e = &v["expected"]["ecef_m"];
        let expected = Vector3::new(
            e[0].as_f64().unwrap_or(f64::NAN),
            e[1].as_f64().unwrap_or(f64::NAN),
            e[2].as_f64().unwrap_or(f64::NAN),
        );
        let err_m = (x.0 - expected).norm();
        assert!(err_m < 1e-4, "vector {i}: off by {err_m} m");
        let geo = lidarmill::geodesy::WGS84.to_geodetic(x);
        assert!(
            (geo.h_m - f(&v["expected"], &["h_m"])).abs() < 1e-4,
            "vector {i}: h"
        );
    }
}
