//! `lidarmill calibrate`: raw pulse files, the trajectory and the sensor (and, for the field
//! method, the targets) to `calibration.json` (FORMATS.md section 5).
//!
//! The strips are read like `georef` reads them (their time spans first, the trajectory within
//! them, times shifted to GPS seconds of week), keeping the pulses with a return; when the
//! strips hold more than [`CalibrateRequest::max_measurements`] pulses, every `k`-th is kept.
//! The estimators of [`crate::calib`] do the rest. The result is written to a temporary name
//! and renamed.
//!
//! `calibration.json` holds the full calibration in the sensor's convention: every value of
//! FORMATS.md section 4 (estimated or carried over from the sensor), sigmas and correlations
//! of what was estimated, and under extra keys: `unknowns` (the order of `correlation`),
//! `sigmas` (every unknown, by name, in degrees, metres, 1 or seconds), `patches`, `warnings`,
//! `history` (one entry per iteration), `timings_s`, and for the field method
//! `target_measurements`.

use super::georef::{prepare_flight, write_atomically};
use super::scans::{PulseStream, ScanFile, ScanOptions};
use super::{PipelineError, Progress};
use crate::calib::planes::{PlanesOptions, calibrate_planes};
use crate::calib::targets::{TargetsOptions, calibrate_targets};
use crate::calib::{
    CalibError, CalibInput, CalibResult, IterationRecord, Measurement, TargetKind, TargetPolygon,
    Unknown,
};
use crate::formats::calibration::{CalibrationFile, ResidualRmse};
use crate::formats::sensor::{BoresightDeg, SensorConfig};
use crate::geodesy::crs::CrsSpec;
use crate::geodesy::{LocalEnu, WGS84};
use crate::georef::Calibration;
use crate::trajectory::Trajectory;
use serde_json::{Value, json};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which estimator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Method {
    #[default]
    Planes,
    Targets,
}

/// What `lidarmill calibrate` was asked to do.
#[derive(Clone, Debug)]
pub struct CalibrateRequest {
    pub sensor: SensorConfig,
    pub trajectory_path: PathBuf,
    pub targets_path: Option<PathBuf>,
    pub method: Method,
    /// What to estimate ([`Unknown::parse_list`]); the field method estimates the boresight.
    pub unknowns: Vec<Unknown>,
    pub scans: Vec<PathBuf>,
    /// Most pulses kept over all strips (every k-th beyond).
    pub max_measurements: usize,
    /// How to read scan files other than `.lmr` (LAS lines, CSD).
    pub inputs: ScanOptions,
}

/// Pulses kept by default: enough for every method, 40 MB of records.
pub const DEFAULT_MAX_MEASUREMENTS: usize = 8_000_000;

/// What was read and how long it took.
#[derive(Clone, Debug)]
pub struct CalibrateOutcome {
    pub file: CalibrationFile,
    pub result: CalibResult,
    pub measurements: usize,
    pub stride: usize,
    pub read_s: f64,
    pub total_s: f64,
}

fn input_error(file: &Path, message: impl Into<String>) -> PipelineError {
    PipelineError::Input {
        file: file.display().to_string(),
        message: message.into(),
    }
}

/// Reads the strips and the trajectory: the trajectory, the strip names and the kept
/// measurements (times in seconds of week), and the stride. `progress` counts the pulses read;
/// when it says it is cancelled, reading stops after the chunk with
/// [`PipelineError::Cancelled`].
pub fn read_flight(
    trajectory_path: &Path,
    scans: &[PathBuf],
    inputs: &ScanOptions,
    max_measurements: usize,
    calibration: &Calibration,
    progress: &mut dyn Progress,
) -> Result<(Trajectory, Vec<String>, Vec<Measurement>, usize), PipelineError> {
    if scans.is_empty() {
        return Err(PipelineError::Input {
            file: "calibrate".into(),
            message: "no scan files given".into(),
        });
    }
    let scans = ScanFile::open_all(scans, inputs)?;
    let source = inputs.source_calibration.unwrap_or(*calibration);
    let pad = Calibration {
        time_offset_s: calibration
            .time_offset_s
            .abs()
            .max(source.time_offset_s.abs()),
        ..*calibration
    };
    let flight = prepare_flight(
        &scans,
        trajectory_path,
        inputs.trajectory_text.as_ref(),
        CrsSpec::Auto,
        &pad,
    )?;
    let traj_file = super::georef::trajectory_label(trajectory_path, &scans);
    let total: u64 = super::georef::pulse_count_estimate(&scans);
    progress.set_total(total.max(1));
    let mut done = 0u64;
    let trajectory = flight.trajectory;
    let stride = (total as usize).div_ceil(max_measurements.max(1)).max(1);
    let mut names = Vec::with_capacity(scans.len());
    let mut measurements = Vec::with_capacity((total as usize / stride).min(max_measurements));
    let mut buf = Vec::new();
    for (k, scan) in scans.iter().enumerate() {
        if progress.cancelled() {
            return Err(PipelineError::Cancelled);
        }
        let strip = u16::try_from(k)
            .map_err(|_| input_error(&scan.path, "more than 65535 strips in one calibration"))?;
        let mut reader = PulseStream::open(scan, &trajectory, source, &traj_file)?;
        names.push(scan.strip.clone());
        let mut index = 0usize;
        while reader.read_chunk(&mut buf, 1 << 19)? > 0 {
            for p in &buf {
                if index.is_multiple_of(stride) && p.has_return() {
                    measurements.push(Measurement::from_pulse(strip, p));
                }
                index += 1;
            }
            done += buf.len() as u64;
            progress.advance(done);
            if progress.cancelled() {
                return Err(PipelineError::Cancelled);
            }
        }
    }
    Ok((trajectory, names, measurements, stride))
}

/// Reads `targets.geojson` (FORMATS.md section 6) into polygons in the working frame.
pub fn read_targets(path: &Path, frame: &LocalEnu) -> Result<Vec<TargetPolygon>, PipelineError> {
    let mut out = Vec::new();
    for f in crate::formats::targets::read_targets(path)? {
        let kind = TargetKind::parse(&f.kind).ok_or_else(|| {
            input_error(
                path,
                format!(
                    "{}: kind {:?} is not a calibration target kind",
                    f.id, f.kind
                ),
            )
        })?;
        let ring_enu_m = f
            .ring_lon_lat_deg
            .iter()
            .map(|&[lon_deg, lat_deg]| {
                let p = frame.from_ecef(WGS84.to_ecef(crate::geodesy::Geodetic::from_degrees(
                    lat_deg, lon_deg, 0.0,
                )));
                [p.x, p.y]
            })
            .collect();
        out.push(TargetPolygon {
            id: f.id,
            kind,
            ring_enu_m,
        });
    }
    Ok(out)
}

/// Runs the calibration: `progress` counts the pulses read, `on_iteration` sees every
/// iteration of the estimators.
///
/// Stops with [`PipelineError::Cancelled`] after the chunk of pulses or the iteration after
/// which `progress` says it is cancelled.
pub fn run_calibrate(
    req: &CalibrateRequest,
    progress: &mut dyn Progress,
    on_iteration: &mut dyn FnMut(&IterationRecord),
) -> Result<CalibrateOutcome, PipelineError> {
    let started = Instant::now();
    let initial = Calibration::from(&req.sensor);
    let (trajectory, names, measurements, stride) = read_flight(
        &req.trajectory_path,
        &req.scans,
        &req.inputs,
        req.max_measurements,
        &initial,
        progress,
    )?;
    let mut each_iteration = |record: &IterationRecord| {
        on_iteration(record);
        if progress.cancelled() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let each_iteration = &mut each_iteration;
    let read_s = started.elapsed().as_secs_f64();
    let frame = CalibInput::frame_for(&trajectory);
    let input = CalibInput {
        trajectory: &trajectory,
        strips: &names,
        measurements: &measurements,
        initial,
        frame,
        range_sigma_m: req.sensor.error_budget.range_m,
    };
    let targets = match &req.targets_path {
        Some(p) => Some(read_targets(p, &frame)?),
        None => None,
    };
    let result = match req.method {
        Method::Targets => {
            let Some(targets) = &targets else {
                return Err(PipelineError::Input {
                    file: "calibrate".into(),
                    message: "--method targets needs --targets targets.geojson".into(),
                });
            };
            calibrate_targets(&input, targets, &TargetsOptions::default(), each_iteration)
                .map_err(stopped_is_cancelled)?
        }
        Method::Planes => {
            // with targets, start from the field method's answer; targets too few or too
            // sparse for it leave the start at the sensor's values, said in a warning
            let mut start_warning = None;
            let start = match &targets {
                Some(t) => {
                    match calibrate_targets(&input, t, &TargetsOptions::default(), each_iteration) {
                        Ok(r) => Some(r.calibration),
                        Err(CalibError::Stopped { .. }) => return Err(PipelineError::Cancelled),
                        Err(e) => {
                            start_warning = Some(format!(
                                "the field method could not give a starting value ({e}); started from the sensor's values"
                            ));
                            None
                        }
                    }
                }
                None => None,
            };
            let input = CalibInput {
                initial: start.unwrap_or(initial),
                ..input
            };
            let options = PlanesOptions {
                unknowns: req.unknowns.clone(),
                ..PlanesOptions::default()
            };
            let mut r =
                calibrate_planes(&input, &options, each_iteration).map_err(stopped_is_cancelled)?;
            r.warnings.extend(start_warning);
            r
        }
    };
    let file = calibration_file(&req.sensor, &result);
    Ok(CalibrateOutcome {
        file,
        result,
        measurements: measurements.len(),
        stride,
        read_s,
        total_s: started.elapsed().as_secs_f64(),
    })
}

/// An estimator stopped by the progress callback is a cancelled job.
fn stopped_is_cancelled(e: CalibError) -> PipelineError {
    match e {
        CalibError::Stopped { .. } => PipelineError::Cancelled,
        e => PipelineError::Calib(e),
    }
}

/// Writes `calibration.json` atomically.
pub fn write_calibration(path: &Path, file: &CalibrationFile) -> Result<(), PipelineError> {
    write_atomically(path, file.to_json_pretty().as_bytes())
}

/// The calibration set of a result (module docs).
pub fn calibration_file(sensor: &SensorConfig, r: &CalibResult) -> CalibrationFile {
    let c = &r.calibration;
    let sigma = |u: Unknown| {
        r.unknowns
            .iter()
            .position(|x| *x == u)
            .map(|k| r.sigmas[k] * u.report_factor())
    };
    let has = |u: Unknown| r.unknowns.contains(&u);
    let lever_arm_sigma_m = match (
        sigma(Unknown::LeverArmX),
        sigma(Unknown::LeverArmY),
        sigma(Unknown::LeverArmZ),
    ) {
        (None, None, None) => None,
        (x, y, z) => Some([x.unwrap_or(0.0), y.unwrap_or(0.0), z.unwrap_or(0.0)]),
    };
    let mut extra = serde_json::Map::new();
    extra.insert(
        "unknowns".into(),
        json!(r.unknowns.iter().map(|u| u.name()).collect::<Vec<_>>()),
    );
    let mut sigmas = serde_json::Map::new();
    for (u, s) in r.unknowns.iter().zip(&r.sigmas) {
        sigmas.insert(u.name().into(), json!(s * u.report_factor()));
    }
    extra.insert("sigmas".into(), Value::Object(sigmas));
    extra.insert("patches".into(), json!(r.patches));
    extra.insert("warnings".into(), json!(r.warnings));
    extra.insert("history".into(), json!(r.history));
    extra.insert("timings_s".into(), json!(r.timings));
    if !r.target_measurements.is_empty() {
        extra.insert("target_measurements".into(), json!(r.target_measurements));
    }
    let bs = |u: Unknown| sigma(u).unwrap_or(0.0);
    CalibrationFile {
        method: r.method.to_string(),
        boresight_deg: BoresightDeg {
            roll: c.boresight_roll_rad.to_degrees(),
            pitch: c.boresight_pitch_rad.to_degrees(),
            heading: c.boresight_heading_rad.to_degrees(),
        },
        sigma_deg: Some(BoresightDeg {
            roll: bs(Unknown::BoresightRoll),
            pitch: bs(Unknown::BoresightPitch),
            heading: bs(Unknown::BoresightHeading),
        }),
        correlation: (r.correlation.len() >= 3).then(|| r.correlation.clone()),
        lever_arm_m: Some(c.lever_arm_body_m.into()),
        lever_arm_sigma_m,
        range_offset_m: Some(c.range_offset_m),
        range_offset_sigma_m: sigma(Unknown::RangeOffset),
        scan_angle_scale: (has(Unknown::ScanAngleScale) || sensor.scan_angle_scale != 1.0)
            .then_some(c.scan_angle_scale),
        scan_angle_offset_deg: (has(Unknown::ScanAngleOffset)
            || sensor.scan_angle_offset_deg != 0.0)
            .then(|| c.scan_angle_offset_rad.to_degrees()),
        time_offset_s: (has(Unknown::TimeOffset) || sensor.time_offset_s != 0.0)
            .then_some(c.time_offset_s),
        observations: Some(r.observations),
        iterations: Some(r.iterations),
        residual_rmse_m: Some(ResidualRmse {
            before_m: r.rmse_before_m,
            after_m: r.rmse_after_m,
        }),
        extra,
    }
}
