//! Boresight calibration against the simulator's truth.

use lidarmill::calib::{IterationRecord, Unknown};
use lidarmill::formats::calibration::CalibrationFile;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::calibrate::{
    CalibrateOutcome, CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate,
};
use lidarmill::pipeline::compare::{ErrorAccumulator, ErrorStats, compare_las_with_truth};
use lidarmill::pipeline::georef::{DEFAULT_CHUNK_PULSES, GeorefRequest, OutputFormat, run_georef};
use lidarmill::pipeline::simulate::simulate;
use lidarmill::sim::Scenario;
use std::path::{Path, PathBuf};

fn temp_dir(name: &str) -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    std::env::temp_dir().join(format!(
        "lidarmill-calib-{name}-{}-{nanos}",
        std::process::id()
    ))
}

/// A simulated flight on disk, removed when dropped.
struct Flight {
    dir: PathBuf,
    strips: usize,
    sensor: SensorConfig,
    truth: SensorConfig,
}

impl Drop for Flight {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn fly(name: &str, scenario: &Scenario, seed: u64) -> Flight {
    let dir = temp_dir(name);
    let summary = simulate(scenario, seed, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let truth_json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("truth.json")).unwrap_or_default(),
    )
    .unwrap_or(serde_json::Value::Null);
    let truth: SensorConfig = serde_json::from_value(truth_json["calibration"].clone())
        .unwrap_or_else(|e| panic!("{e}"));
    Flight {
        dir,
        strips: summary.strips.len(),
        sensor,
        truth,
    }
}

impl Flight {
    fn scans(&self) -> Vec<PathBuf> {
        (1..=self.strips)
            .map(|i| self.dir.join(format!("strip_{i}.lmr")))
            .collect()
    }

    fn calibrate(&self, method: Method, unknowns: Vec<Unknown>, targets: bool) -> CalibrateOutcome {
        let req = CalibrateRequest {
            sensor: self.sensor.clone(),
            trajectory_path: self.dir.join("trajectory.sbet"),
            targets_path: targets.then(|| self.dir.join("targets.geojson")),
            method,
            unknowns,
            scans: self.scans(),
            max_measurements: DEFAULT_MAX_MEASUREMENTS,
        };
        let mut show = |r: &IterationRecord| {
            eprintln!(
                "round {} it {} cell {:.1} m: {} patches, {} obs, rmse {:.4} m, boresight {:.5} {:.5} {:.5} step {:.6}",
                r.round, r.iteration, r.cell_m, r.patches, r.observations, r.rmse_m,
                r.boresight_deg[0], r.boresight_deg[1], r.boresight_deg[2], r.step_deg
            )
        };
        run_calibrate(&req, &mut show).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Georeferences with a calibration and compares every point with its truth.
    fn check(&self, calibration: &CalibrationFile) -> ErrorStats {
        let out = self.dir.join("georef-calibrated");
        let req = GeorefRequest {
            sensor: self.sensor.clone(),
            calibration: Some(calibration.clone()),
            trajectory_path: self.dir.join("trajectory.sbet"),
            crs: lidarmill::geodesy::crs::CrsSpec::Auto,
            format: OutputFormat::Las,
            flavor: lidarmill::formats::las::LasFlavor::Las14Format6,
            out_dir: out.clone(),
            scans: self.scans(),
            chunk_pulses: DEFAULT_CHUNK_PULSES,
        };
        let report = run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
        let mut acc = ErrorAccumulator::default();
        for (i, s) in report.strips.iter().enumerate() {
            acc.merge(
                &compare_las_with_truth(
                    Path::new(&s.output),
                    &self.dir.join(format!("truth_{}.bin", i + 1)),
                    report.calibration.time_offset_s,
                )
                .unwrap_or_else(|e| panic!("{e}")),
            );
        }
        let _ = std::fs::remove_dir_all(&out);
        acc.stats()
    }
}

fn angle_errors_deg(c: &CalibrationFile, truth: &SensorConfig) -> [f64; 3] {
    [
        c.boresight_deg.roll - truth.boresight_deg.roll,
        c.boresight_deg.pitch - truth.boresight_deg.pitch,
        c.boresight_deg.heading - truth.boresight_deg.heading,
    ]
}

#[test]
fn planes_recovers_the_mars_3000_boresight_from_zero_within_two_thousandths_of_a_degree() {
    let scenario = Scenario::builtin("mars-3000").unwrap_or_else(|e| panic!("{e}"));
    let flight = fly("mars-planes", &scenario, 7);
    let out = flight.calibrate(Method::Planes, Unknown::BORESIGHT.to_vec(), false);
    let err = angle_errors_deg(&out.file, &flight.truth);
    eprintln!("planes mars-3000: {:?} errors {err:?} sigmas {:?} timings {:?}", out.file.boresight_deg, out.file.sigma_deg, out.result.timings);
    for e in err {
        assert!(e.abs() < 0.002, "{err:?}");
    }
    let stats = flight.check(&out.file);
    eprintln!("{stats:?}");
    assert!(stats.rmse_horizontal_m < 0.05 && stats.rmse_h_m < 0.03, "{stats:?}");
}

#[test]
fn targets_recovers_the_mars_3000_boresight_from_zero_within_a_hundredth_of_a_degree() {
    let scenario = Scenario::builtin("mars-3000").unwrap_or_else(|e| panic!("{e}"));
    let flight = fly("mars-targets", &scenario, 8);
    let out = flight.calibrate(Method::Targets, Unknown::BORESIGHT.to_vec(), true);
    let err = angle_errors_deg(&out.file, &flight.truth);
    eprintln!(
        "targets mars-3000: {:?} errors {err:?} sigmas {:?} warnings {:?}",
        out.file.boresight_deg, out.file.sigma_deg, out.result.warnings
    );
    for m in &out.result.target_measurements {
        eprintln!("{m:?}");
    }
    for e in err {
        assert!(e.abs() < 0.01, "{err:?}");
    }
    assert!(out.file.extra.contains_key("target_measurements"));
}
