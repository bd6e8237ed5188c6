//! `lidarmill demo`: the Mars-LiDAR workflow on a simulated flight, end to end, each result
//! checked against the simulator's truth.
//!
//! 1. simulate the scenario into `DATA/input` (the operator's `sensor.json`, the true
//!    calibration in `truth.json`);
//! 2. georeference with the operator's calibration into `DATA/georef-operator`;
//! 3. calibrate the boresight (`planes`, started from the field method on the targets) into
//!    `DATA/calibration.json`;
//! 4. georeference with the estimated calibration into `DATA/georef-calibrated`;
//! 5. compare every point of both with its true position;
//! 6. write the accuracy report (before and after) into `DATA/report`.

use super::calibrate::{
    CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate, write_calibration,
};
use super::compare::{ErrorAccumulator, ErrorStats, compare_las_with_truth};
use super::georef::{DEFAULT_CHUNK_PULSES, GeorefReport, GeorefRequest, OutputFormat, run_georef};
use super::report::{ReportOptions, ReportRequest, run_report};
use super::simulate::{SimSummary, simulate};
use super::{NoProgress, PipelineError, Progress};
use crate::calib::Unknown;
use crate::formats::calibration::CalibrationFile;
use crate::formats::las::LasFlavor;
use crate::formats::sensor::SensorConfig;
use crate::geodesy::crs::CrsSpec;
use crate::sim::Scenario;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Loads a built-in scenario by name or a scenario JSON file.
pub fn load_scenario(name_or_file: &str) -> Result<Scenario, PipelineError> {
    if Scenario::builtin(name_or_file).is_ok() || !Path::new(name_or_file).exists() {
        return Scenario::builtin(name_or_file).map_err(|e| PipelineError::Input {
            file: name_or_file.to_string(),
            message: format!(
                "{e} (built-in scenarios: {})",
                crate::sim::scenario::BUILTIN_NAMES.join(", ")
            ),
        });
    }
    let text = std::fs::read_to_string(name_or_file).map_err(|source| PipelineError::Io {
        file: name_or_file.to_string(),
        source,
    })?;
    Scenario::from_json_str(name_or_file, &text).map_err(|e| PipelineError::Input {
        file: name_or_file.to_string(),
        message: e.to_string(),
    })
}

/// The true calibration a simulation wrote into its `truth.json`, as a sensor configuration.
pub fn read_true_sensor(truth_path: &Path) -> Result<SensorConfig, PipelineError> {
    let file = truth_path.display().to_string();
    let text = std::fs::read_to_string(truth_path).map_err(|source| PipelineError::Io {
        file: file.clone(),
        source,
    })?;
    let truth: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| PipelineError::Input {
            file: file.clone(),
            message: e.to_string(),
        })?;
    serde_json::from_value(truth["calibration"].clone()).map_err(|e| PipelineError::Input {
        file: format!("{file}: calibration"),
        message: e.to_string(),
    })
}

/// `lidarmill simulate`: a named or file scenario, optionally with another range noise.
pub fn simulate_named(
    name_or_file: &str,
    seed: u64,
    range_noise_m: Option<f64>,
    out_dir: &Path,
    progress: &mut dyn Progress,
) -> Result<String, PipelineError> {
    let mut scenario = load_scenario(name_or_file)?;
    if let Some(sigma_m) = range_noise_m {
        scenario = scenario.with_range_noise(sigma_m);
    }
    let summary = run_simulation(&scenario, seed, out_dir, progress)?;
    Ok(format!(
        "simulated {} (seed {}): {} strips, {} pulses, {} trajectory records, EPSG:{} -> {}",
        summary.scenario,
        summary.seed,
        summary.strips.len(),
        summary.total_pulses,
        summary.sbet_records,
        summary.crs_epsg,
        out_dir.display()
    ))
}

fn run_simulation(
    scenario: &Scenario,
    seed: u64,
    out_dir: &Path,
    progress: &mut dyn Progress,
) -> Result<SimSummary, PipelineError> {
    let mut total_set = false;
    simulate(scenario, seed, out_dir, &mut |done, total| {
        if !total_set {
            progress.set_total(total);
            total_set = true;
        }
        progress.advance(done);
    })
    .map_err(|e| PipelineError::Input {
        file: out_dir.display().to_string(),
        message: e.to_string(),
    })
}

/// The strips' `.lmr` files of a simulation, in order.
fn strip_files(summary_dir: &Path, n: usize) -> Vec<PathBuf> {
    (1..=n)
        .map(|i| summary_dir.join(format!("strip_{i}.lmr")))
        .collect()
}

/// Georeferences a simulated flight with `sensor` and compares every strip with its truth.
pub fn georef_and_compare(
    input: &Path,
    strips: usize,
    sensor: SensorConfig,
    out_dir: &Path,
    progress: &mut dyn Progress,
) -> Result<(GeorefReport, ErrorStats), PipelineError> {
    georef_calibrated_and_compare(input, strips, sensor, None, out_dir, progress)
}

/// [`georef_and_compare`] with a calibration file replacing the sensor's values.
pub fn georef_calibrated_and_compare(
    input: &Path,
    strips: usize,
    sensor: SensorConfig,
    calibration: Option<CalibrationFile>,
    out_dir: &Path,
    progress: &mut dyn Progress,
) -> Result<(GeorefReport, ErrorStats), PipelineError> {
    let req = GeorefRequest {
        sensor,
        calibration,
        trajectory_path: input.join("trajectory.sbet"),
        corrected_trajectory_path: None,
        crs: CrsSpec::Auto,
        format: OutputFormat::Las,
        flavor: LasFlavor::Las14Format6,
        out_dir: out_dir.to_path_buf(),
        scans: strip_files(input, strips),
        chunk_pulses: DEFAULT_CHUNK_PULSES,
        inputs: Default::default(),
    };
    let report = run_georef(&req, progress)?;
    let mut acc = ErrorAccumulator::default();
    for (i, s) in report.strips.iter().enumerate() {
        let truth = input.join(format!("truth_{}.bin", i + 1));
        acc.merge(&compare_las_with_truth(
            Path::new(&s.output),
            &truth,
            report.calibration.time_offset_s,
        )?);
    }
    Ok((report, acc.stats()))
}

/// One line of point-minus-truth statistics, for the demos.
pub fn stats_line(label: &str, s: &ErrorStats) -> String {
    format!(
        "  {label:<28} RMSE E {:>9.4} m  N {:>9.4} m  h {:>9.4} m   max 3D {:>9.4} m   ({} points)",
        s.rmse_easting_m, s.rmse_northing_m, s.rmse_h_m, s.max_3d_m, s.matched
    )
}

/// Runs the demo; `bar(label)` makes a progress display for each stage.
pub fn run_demo(
    scenario_name: &str,
    seed: u64,
    data_dir: &Path,
    bar: &mut dyn FnMut(&str) -> Box<dyn Progress>,
) -> Result<String, PipelineError> {
    let scenario = load_scenario(scenario_name)?;
    let input = data_dir.join("input");
    let summary = {
        let mut p = bar("simulate");
        run_simulation(&scenario, seed, &input, p.as_mut())?
    };
    let operator = SensorConfig::load(&input.join("sensor.json"))?;
    let true_sensor = read_true_sensor(&input.join("truth.json"))?;
    let n = summary.strips.len();
    let scans = strip_files(&input, n);
    let targets = input.join("targets.geojson");

    let (op_report, op_stats) = {
        let mut p = bar("georef (operator)");
        georef_and_compare(
            &input,
            n,
            operator.clone(),
            &data_dir.join("georef-operator"),
            p.as_mut(),
        )?
    };
    let calibrated = {
        let mut p = bar("calibrate");
        p.set_total(1);
        let req = CalibrateRequest {
            sensor: operator.clone(),
            trajectory_path: input.join("trajectory.sbet"),
            targets_path: targets.exists().then(|| targets.clone()),
            method: Method::Planes,
            unknowns: Unknown::BORESIGHT.to_vec(),
            scans: scans.clone(),
            max_measurements: DEFAULT_MAX_MEASUREMENTS,
            adjustment: Default::default(),
            inputs: Default::default(),
        };
        let outcome = run_calibrate(&req, &mut NoProgress, &mut |_| {})?;
        p.advance(1);
        outcome
    };
    let calibration_path = data_dir.join("calibration.json");
    write_calibration(&calibration_path, &calibrated.file)?;
    let (cal_report, cal_stats) = {
        let mut p = bar("georef (calibrated)");
        georef_calibrated_and_compare(
            &input,
            n,
            operator.clone(),
            Some(calibrated.file.clone()),
            &data_dir.join("georef-calibrated"),
            p.as_mut(),
        )?
    };
    let report = {
        let mut p = bar("report");
        let checkpoints = input.join("checkpoints.csv");
        run_report(
            &ReportRequest {
                sensor: operator.clone(),
                sensor_path: input.join("sensor.json"),
                calibration: Some((calibrated.file.clone(), calibration_path.clone())),
                trajectory_path: input.join("trajectory.sbet"),
                corrected_trajectory_path: None,
                trajectory_corrections_path: None,
                smrmsg_path: Some(input.join("trajectory.smrmsg")),
                checkpoints_path: checkpoints.exists().then_some(checkpoints),
                targets_path: targets.exists().then(|| targets.clone()),
                base_path: None,
                tpu_las: false,
                crs: CrsSpec::Auto,
                out_dir: data_dir.join("report"),
                scans,
                chunk_pulses: DEFAULT_CHUNK_PULSES,
                options: ReportOptions::default(),
                inputs: Default::default(),
            },
            p.as_mut(),
        )?
    };

    let mut out = String::new();
    let _ = writeln!(
        out,
        "\nlidarmill demo: scenario {} (seed {seed}), {} strips, {} pulses, {}",
        summary.scenario, n, summary.total_pulses, op_report.crs
    );
    let b = |r: f64, p: f64, h: f64| format!("roll {r:+.5} pitch {p:+.5} heading {h:+.5} deg");
    let small =
        |r: f64, p: f64, h: f64| format!("roll {r:+.1e} pitch {p:+.1e} heading {h:+.1e} deg");
    let (o, t, e) = (
        &operator.boresight_deg,
        &true_sensor.boresight_deg,
        &calibrated.file.boresight_deg,
    );
    let _ = writeln!(
        out,
        "  boresight in sensor.json     {}",
        b(o.roll, o.pitch, o.heading)
    );
    let _ = writeln!(
        out,
        "  estimated (planes)           {}",
        b(e.roll, e.pitch, e.heading)
    );
    let _ = writeln!(
        out,
        "  true                         {}",
        b(t.roll, t.pitch, t.heading)
    );
    let _ = writeln!(
        out,
        "  estimate - truth             {}",
        small(e.roll - t.roll, e.pitch - t.pitch, e.heading - t.heading)
    );
    if let Some(s) = &calibrated.file.sigma_deg {
        let _ = writeln!(
            out,
            "  sigma                        {}",
            small(s.roll, s.pitch, s.heading).replace('+', "")
        );
    }
    let _ = writeln!(out, "points against the truth (point minus truth):");
    let _ = writeln!(out, "{}", stats_line("operator's calibration", &op_stats));
    let _ = writeln!(out, "{}", stats_line("estimated calibration", &cal_stats));
    let a = &report.accuracy;
    let before = report
        .before
        .as_ref()
        .map(|b| b.interswath.overall.rms_m)
        .unwrap_or(f64::NAN);
    let _ = writeln!(
        out,
        "strip to strip (interswath RMSDz): {:.3} m before, {:.3} m after the calibration",
        before, a.interswath.overall.rms_m
    );
    if let Some(c) = &a.checkpoints {
        let _ = writeln!(
            out,
            "check points: RMSEz {:.3} m at {} points",
            c.rmse_z_m, c.used
        );
    }
    let _ = writeln!(
        out,
        "georef throughput: {:.1} M pulses/s; calibration {:.1} s",
        cal_report.pulses_per_second / 1e6,
        calibrated.total_s
    );
    let _ = writeln!(out, "calibration: {}", calibration_path.display());
    let _ = writeln!(
        out,
        "report:      {}",
        data_dir.join("report").join("report.html").display()
    );
    Ok(out)
}
