//! Simulate, georeference, compare with the truth: the millimetre claims.

use crate::{simulate_into, temp_dir};
use lidarmill::formats::las::LasFlavor;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::geodesy::crs::CrsSpec;
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::compare::compare_las_with_truth;
use lidarmill::pipeline::demo::georef_and_compare;
use lidarmill::pipeline::georef::{GeorefRequest, OutputFormat, run_georef};
use std::path::Path;

fn true_sensor(input: &Path) -> SensorConfig {
    lidarmill::pipeline::demo::read_true_sensor(&input.join("truth.json"))
        .unwrap_or_else(|e| panic!("{e}"))
}

/// Zero range noise, the true calibration: every point within `tol_m` (3D) of its truth.
fn every_point_within(name: &str, tol_m: f64) {
    let dir = temp_dir(&format!("e2e-{name}"));
    let input = dir.join("input");
    let summary = simulate_into(name, Some(0.0), 7, &input);
    let sensor = true_sensor(&input);
    let (report, stats) = georef_and_compare(
        &input,
        summary.strips.len(),
        sensor,
        &dir.join("out"),
        &mut NoProgress,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let returns: u64 = summary.strips.iter().map(|s| s.returns).sum();
    assert_eq!(
        stats.matched, returns,
        "{name}: every return is a point matched with its truth"
    );
    assert_eq!(stats.unmatched_points, 0);
    assert_eq!(report.points_written, returns);
    assert!(
        stats.max_3d_m < tol_m,
        "{name}: worst point {} m from its truth (RMSE h {} m)",
        stats.max_3d_m,
        stats.rmse_h_m
    );
    eprintln!(
        "{name}: max 3D {:.6} m, RMSE E {:.6} N {:.6} h {:.6} m",
        stats.max_3d_m, stats.rmse_easting_m, stats.rmse_northing_m, stats.rmse_h_m
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn tiny_with_the_true_calibration_puts_every_point_within_2_mm_of_its_truth() {
    every_point_within("tiny", 0.002);
}

#[test]
fn wander_lever_arm_boresight_scan_terms_and_latency_all_come_back_within_2_mm() {
    // tiny-full: nonzero wander, lever arm, boresight, range offset, scan-angle scale and
    // offset, and a time offset, all in truth = belief
    every_point_within("tiny-full", 0.002);
}

#[test]
fn mars_3000_with_the_true_calibration_puts_every_point_within_2_mm_of_its_truth() {
    // 6.3 M pulses from 3000 m and 4000 m, boresight of degrees, heading across +-180 deg
    every_point_within("mars-3000", 0.002);
}

#[test]
fn the_operators_zero_boresight_on_mars_3000_misplaces_points_by_hundreds_of_metres() {
    let dir = temp_dir("e2e-mars-operator");
    let input = dir.join("input");
    // strips 1 and 2 only: enough to see it, half the time
    let summary = simulate_into("mars-3000", Some(0.0), 3, &input);
    assert!(summary.strips.len() >= 2);
    let sensor = SensorConfig::load(&input.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(sensor.boresight_deg.roll, 0.0);
    let req = GeorefRequest {
        sensor,
        calibration: None,
        trajectory_path: input.join("trajectory.sbet"),
        corrected_trajectory_path: None,
        crs: CrsSpec::Auto,
        format: OutputFormat::Las,
        flavor: LasFlavor::Las14Format6,
        out_dir: dir.join("out"),
        scans: vec![input.join("strip_1.lmr")],
        chunk_pulses: 100_000,
        inputs: Default::default(),
    };
    let report = run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
    let acc = compare_las_with_truth(
        Path::new(&report.strips[0].output),
        &input.join("truth_1.bin"),
        0.0,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let s = acc.stats();
    // at 3000 m, 3.2 deg of heading and 2.2 deg of pitch move points by ~100-200 m
    assert!(
        s.rmse_horizontal_m > 50.0 && s.rmse_horizontal_m < 500.0,
        "{s:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
