//! Boresight calibration against the simulator's truth.

use lidarmill::calib::{IterationRecord, Unknown};
use lidarmill::formats::calibration::CalibrationFile;
use lidarmill::formats::checkpoints::CheckPoint;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::calibrate::{
    CalibrateOutcome, CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate,
};
use lidarmill::pipeline::compare::{ErrorAccumulator, ErrorStats, compare_las_with_truth};
use lidarmill::pipeline::georef::{DEFAULT_CHUNK_PULSES, GeorefRequest, OutputFormat, run_georef};
use lidarmill::pipeline::simulate::simulate;
use lidarmill::report::checkpoints::{CheckpointAccumulator, CheckpointReport};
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
pub(crate) struct Flight {
    pub(crate) dir: PathBuf,
    pub(crate) strips: usize,
    pub(crate) sensor: SensorConfig,
    pub(crate) truth: SensorConfig,
}

impl Drop for Flight {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

pub(crate) fn fly(name: &str, scenario: &Scenario, seed: u64) -> Flight {
    let dir = temp_dir(name);
    let summary = simulate(scenario, seed, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let truth_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).unwrap_or_default())
            .unwrap_or(serde_json::Value::Null);
    let truth: SensorConfig =
        serde_json::from_value(truth_json["calibration"].clone()).unwrap_or_else(|e| panic!("{e}"));
    Flight {
        dir,
        strips: summary.strips.len(),
        sensor,
        truth,
    }
}

impl Flight {
    pub(crate) fn scans(&self) -> Vec<PathBuf> {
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
            adjustment: Default::default(),
            inputs: Default::default(),
        };
        let mut show = |r: &IterationRecord| eprintln!("{r}");
        run_calibrate(&req, &mut NoProgress, &mut show).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Georeferences with a calibration and compares every point with its truth.
    fn check(&self, calibration: &CalibrationFile) -> ErrorStats {
        self.check_with(calibration, &self.dir.join("trajectory.sbet"))
    }

    /// The same with another trajectory (a corrected one).
    pub(crate) fn check_with(
        &self,
        calibration: &CalibrationFile,
        trajectory: &Path,
    ) -> ErrorStats {
        self.check_points_with(calibration, trajectory, &[]).0
    }

    /// [`Self::check_with`], and the check points' RMSEz (`points`: none when empty) against
    /// the strips' surface as the report finds it.
    pub(crate) fn check_points_with(
        &self,
        calibration: &CalibrationFile,
        trajectory: &Path,
        points: &[CheckPoint],
    ) -> (ErrorStats, CheckpointReport) {
        let out = self.dir.join("georef-calibrated");
        let req = GeorefRequest {
            sensor: self.sensor.clone(),
            calibration: Some(calibration.clone()),
            trajectory_path: trajectory.to_path_buf(),
            corrected_trajectory_path: None,
            crs: lidarmill::geodesy::crs::CrsSpec::Auto,
            format: OutputFormat::Las,
            flavor: lidarmill::formats::las::LasFlavor::Las14Format6,
            out_dir: out.clone(),
            scans: self.scans(),
            chunk_pulses: DEFAULT_CHUNK_PULSES,
            inputs: Default::default(),
        };
        let report = run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
        let mut acc = ErrorAccumulator::default();
        let mut surface = CheckpointAccumulator::new(points.to_vec());
        for (i, s) in report.strips.iter().enumerate() {
            acc.merge(
                &compare_las_with_truth(
                    Path::new(&s.output),
                    &self.dir.join(format!("truth_{}.bin", i + 1)),
                    report.calibration.time_offset_s,
                )
                .unwrap_or_else(|e| panic!("{e}")),
            );
            if !points.is_empty() {
                let mut reader =
                    las::Reader::from_path(&s.output).unwrap_or_else(|e| panic!("{e}"));
                loop {
                    let data = reader
                        .read_points(1 << 20)
                        .unwrap_or_else(|e| panic!("{e}"));
                    if data.is_empty() {
                        break;
                    }
                    for ((x, y), z) in data.x().zip(data.y()).zip(data.z()) {
                        surface.add(x, y, z);
                    }
                }
            }
        }
        let _ = std::fs::remove_dir_all(&out);
        (acc.stats(), surface.finish(0.0))
    }
}

fn angle_errors_deg(c: &CalibrationFile, truth: &SensorConfig) -> [f64; 3] {
    [
        c.boresight_deg.roll - truth.boresight_deg.roll,
        c.boresight_deg.pitch - truth.boresight_deg.pitch,
        c.boresight_deg.heading - truth.boresight_deg.heading,
    ]
}

/// One mars-3000 flight for both methods, each starting from sensor.json's zero boresight.
#[test]
fn mars_3000_planes_recovers_the_boresight_within_0_002_deg_and_targets_within_0_01_deg() {
    let scenario = Scenario::builtin("mars-3000").unwrap_or_else(|e| panic!("{e}"));
    let flight = fly("mars", &scenario, 7);
    let out = flight.calibrate(Method::Planes, Unknown::BORESIGHT.to_vec(), false);
    let err = angle_errors_deg(&out.file, &flight.truth);
    eprintln!(
        "planes mars-3000: {:?} errors {err:?} sigmas {:?} timings {:?}",
        out.file.boresight_deg, out.file.sigma_deg, out.result.timings
    );
    for e in err {
        assert!(e.abs() < 0.002, "{err:?}");
    }
    // the file written is a valid calibration set that georef reads back
    let path = flight.dir.join("calibration.json");
    lidarmill::pipeline::calibrate::write_calibration(&path, &out.file)
        .unwrap_or_else(|e| panic!("{e}"));
    let back = CalibrationFile::load(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(back.boresight_deg, out.file.boresight_deg);
    assert!(back.extra.contains_key("history") && back.extra.contains_key("warnings"));
    let stats = flight.check(&back);
    eprintln!("{stats:?}");
    assert!(
        stats.rmse_horizontal_m < 0.05 && stats.rmse_h_m < 0.03,
        "{stats:?}"
    );

    // the field method on the same flight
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
    let stats = flight.check(&out.file);
    eprintln!("targets: {stats:?}");
    assert!(
        stats.rmse_horizontal_m < 0.05 && stats.rmse_h_m < 0.03,
        "{stats:?}"
    );
}

#[test]
fn planes_recovers_the_small_uav_120_boresight_within_a_thousandth_of_a_degree() {
    let scenario = Scenario::builtin("uav-120").unwrap_or_else(|e| panic!("{e}"));
    let flight = fly("uav-planes", &scenario, 3);
    let out = flight.calibrate(Method::Planes, Unknown::BORESIGHT.to_vec(), false);
    let err = angle_errors_deg(&out.file, &flight.truth);
    eprintln!(
        "planes uav-120: {:?} errors {err:?} sigmas {:?}",
        out.file.boresight_deg, out.file.sigma_deg
    );
    for e in err {
        assert!(e.abs() < 0.001, "{err:?}");
    }
    let r =
        out.file
            .residual_rmse_m
            .clone()
            .unwrap_or(lidarmill::formats::calibration::ResidualRmse {
                before_m: 0.0,
                after_m: 1.0,
            });
    assert!(r.after_m < r.before_m && r.after_m < 0.015, "{r:?}");
}

/// uav-120 with a quarter of the pulses and 2 cm range noise: fast, and noisy enough that the
/// errors are mostly noise.
fn sparse_uav() -> Scenario {
    let mut s = Scenario::builtin("uav-120").unwrap_or_else(|e| panic!("{e}"));
    s.name = "uav-120-sparse".into();
    s.scanner.pulse_rate_hz = 6000.0;
    s.with_range_noise(0.02)
}

#[test]
fn with_range_noise_the_errors_stay_within_three_sigma_over_several_seeds() {
    let scenario = sparse_uav();
    let mut normalized = Vec::new();
    for seed in [1, 2, 3] {
        let flight = fly(&format!("uav-seed-{seed}"), &scenario, seed);
        let out = flight.calibrate(Method::Planes, Unknown::BORESIGHT.to_vec(), false);
        let err = angle_errors_deg(&out.file, &flight.truth);
        let s = out
            .file
            .sigma_deg
            .clone()
            .unwrap_or_else(|| panic!("no sigmas"));
        let z = [err[0] / s.roll, err[1] / s.pitch, err[2] / s.heading];
        eprintln!("seed {seed}: errors {err:?} deg, sigmas {s:?}, error/sigma {z:?}");
        normalized.extend(z);
    }
    for z in &normalized {
        assert!(z.abs() < 3.0, "{normalized:?}");
    }
}

#[test]
fn lever_arm_and_range_offset_are_recovered_within_two_centimetres_on_a_flight_at_two_heights() {
    let mut scenario = sparse_uav();
    scenario.name = "uav-120-lever".into();
    // the operator believes the old lever arm and no range offset
    scenario.truth.lever_arm_m = [0.082, -0.051, 0.102];
    scenario.truth.range_offset_m = 0.04;
    let flight = fly("uav-lever", &scenario, 5);
    let unknowns = Unknown::parse_list("lever_arm,range_offset").unwrap_or_else(|e| panic!("{e}"));
    let out = flight.calibrate(Method::Planes, unknowns, false);
    let r = &out.result;
    let c = &r.calibration;
    let truth = &flight.truth;
    eprintln!(
        "lever arm {:?} (truth {:?}), range offset {} (truth {}), sigmas {:?}, warnings {:?}",
        c.lever_arm_body_m,
        truth.lever_arm_m,
        c.range_offset_m,
        truth.range_offset_m,
        r.sigmas,
        r.warnings
    );
    let dx = c.lever_arm_body_m.x - truth.lever_arm_m[0];
    let dy = c.lever_arm_body_m.y - truth.lever_arm_m[1];
    let dz = c.lever_arm_body_m.z - truth.lever_arm_m[2];
    let dr = c.range_offset_m - truth.range_offset_m;
    assert!(
        dx.abs() < 0.02 && dy.abs() < 0.02 && dr.abs() < 0.02,
        "{dx} {dy} {dr}"
    );
    // the vertical lever arm moves every strip alike: planes see it only through attitude
    // changes, and say so by its sigma
    assert!(
        dz.abs() < 3.0 * r.sigmas[5],
        "{dz} vs sigma {}",
        r.sigmas[5]
    );
    assert!(out.file.lever_arm_sigma_m.is_some() && out.file.range_offset_sigma_m.is_some());
    let err = angle_errors_deg(&out.file, truth);
    for e in err {
        assert!(e.abs() < 0.005, "{err:?}");
    }
}

#[test]
fn a_single_strip_or_a_target_seen_once_is_an_error_that_says_what_is_missing() {
    let mut scenario = Scenario::builtin("tiny").unwrap_or_else(|e| panic!("{e}"));
    scenario.believed.boresight_deg.roll = 0.0;
    let flight = fly("tiny-errors", &scenario, 1);
    let one = CalibrateRequest {
        sensor: flight.sensor.clone(),
        trajectory_path: flight.dir.join("trajectory.sbet"),
        targets_path: None,
        method: Method::Planes,
        unknowns: Unknown::BORESIGHT.to_vec(),
        scans: vec![flight.dir.join("strip_1.lmr")],
        max_measurements: DEFAULT_MAX_MEASUREMENTS,
        adjustment: Default::default(),
        inputs: Default::default(),
    };
    let e = run_calibrate(&one, &mut NoProgress, &mut |_| {})
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        e.contains("1 strip(s)") && e.contains("overlapping strips"),
        "{e}"
    );
    // tiny's pyramid is seen at nadir by both strips, never from the side
    let targets = CalibrateRequest {
        method: Method::Targets,
        targets_path: Some(flight.dir.join("targets.geojson")),
        scans: flight.scans(),
        ..one
    };
    let e = run_calibrate(&targets, &mut NoProgress, &mut |_| {})
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("pyramid") && e.contains("pyramid-1"), "{e}");
}

#[test]
fn a_scan_angle_scale_and_a_time_offset_are_recovered_with_the_boresight() {
    let mut scenario = sparse_uav();
    scenario.name = "uav-120-scan".into();
    scenario.scanner.pulse_rate_hz = 3000.0;
    scenario.truth.scan_angle_scale = 1.0005;
    scenario.truth.time_offset_s = 0.002;
    let flight = fly("uav-scan", &scenario, 2);
    let unknowns =
        Unknown::parse_list("scan_angle_scale,time_offset").unwrap_or_else(|e| panic!("{e}"));
    let out = flight.calibrate(Method::Planes, unknowns, false);
    let c = &out.result.calibration;
    eprintln!(
        "scale {} time offset {} s, sigmas {:?}",
        c.scan_angle_scale, c.time_offset_s, out.result.sigmas
    );
    assert!(
        (c.scan_angle_scale - 1.0005).abs() < 1e-4,
        "{}",
        c.scan_angle_scale
    );
    assert!(
        (c.time_offset_s - 0.002).abs() < 5e-4,
        "{}",
        c.time_offset_s
    );
    assert_eq!(out.file.scan_angle_scale, Some(c.scan_angle_scale));
    assert_eq!(out.file.time_offset_s, Some(c.time_offset_s));
}

#[test]
fn planes_with_targets_too_sparse_for_the_field_method_starts_from_the_sensor_and_says_so() {
    use lidarmill::pipeline::calibrate::{
        CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate,
    };
    let dir = crate::temp_dir("calib-sparse-targets");
    let input = dir.join("in");
    crate::simulate_into("tiny", None, 2, &input);
    let req = CalibrateRequest {
        sensor: lidarmill::formats::sensor::SensorConfig::load(&input.join("sensor.json"))
            .unwrap_or_else(|e| panic!("{e}")),
        trajectory_path: input.join("trajectory.sbet"),
        targets_path: Some(input.join("targets.geojson")),
        method: Method::Planes,
        unknowns: lidarmill::calib::Unknown::BORESIGHT.to_vec(),
        scans: vec![input.join("strip_1.lmr"), input.join("strip_2.lmr")],
        max_measurements: DEFAULT_MAX_MEASUREMENTS,
        adjustment: Default::default(),
        inputs: Default::default(),
    };
    let outcome =
        run_calibrate(&req, &mut NoProgress, &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        outcome
            .result
            .warnings
            .iter()
            .any(|w| w.contains("field method could not give a starting value")),
        "{:?}",
        outcome.result.warnings
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_callback_returning_break_stops_the_planes_method_after_that_iteration() {
    use lidarmill::calib::planes::{PlanesOptions, calibrate_planes};
    use lidarmill::calib::{CalibError, CalibInput};
    use lidarmill::georef::Calibration;
    use std::ops::ControlFlow;
    let mut scenario = Scenario::builtin("tiny").unwrap_or_else(|e| panic!("{e}"));
    scenario.believed.boresight_deg.roll = 0.0;
    let flight = fly("tiny-stopped", &scenario, 4);
    let initial = Calibration::from(&flight.sensor);
    let (trajectory, names, measurements, _) = lidarmill::pipeline::calibrate::read_flight(
        &flight.dir.join("trajectory.sbet"),
        &flight.scans(),
        &Default::default(),
        DEFAULT_MAX_MEASUREMENTS,
        &initial,
        &mut NoProgress,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let input = CalibInput {
        trajectory: &trajectory,
        strips: &names,
        measurements: &measurements,
        initial,
        frame: CalibInput::frame_for(&trajectory),
        range_sigma_m: flight.sensor.error_budget.range_m,
    };
    let mut seen = 0;
    let e = calibrate_planes(&input, &PlanesOptions::default(), &mut |_| {
        seen += 1;
        if seen == 2 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    });
    assert_eq!(e.err(), Some(CalibError::Stopped { iterations: 2 }));
    assert_eq!(seen, 2);
}
