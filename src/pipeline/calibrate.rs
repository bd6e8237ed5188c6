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
use crate::calib::planes::{ControlPoint, PlanesOptions, calibrate_planes};
use crate::calib::strip_corrections::{
    COMPONENTS, CorrectionOptions, LineCorrection, correct_sbet_record, correction_at,
    is_significant, report_factor,
};
use crate::calib::targets::{TargetsOptions, calibrate_targets};
use crate::calib::{
    CalibError, CalibInput, CalibResult, IterationRecord, Measurement, TargetKind, TargetPolygon,
    Unknown,
};
use crate::formats::calibration::{CalibrationFile, ResidualRmse};
use crate::formats::sensor::{BoresightDeg, SensorConfig};
use crate::formats::trajtext::TrajTextOptions;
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
    /// The strip adjustment: per-line trajectory corrections and ground control.
    pub adjustment: AdjustOptions,
}

/// The strip adjustment's settings (the planes method only).
#[derive(Clone, Debug)]
pub struct AdjustOptions {
    /// The lines' correction model, fixed lines and a-priori sigmas.
    pub trajectory: CorrectionOptions,
    /// An SMRMSG (or POQ) file: its mean sigmas become the a-priori sigmas of the corrections.
    pub smrmsg_path: Option<PathBuf>,
    /// Check points used as ground control (CSV `id,x,y,z` in the output CRS, FORMATS.md).
    pub control_path: Option<PathBuf>,
    /// Ids of that file kept out of the control: check points for the report.
    pub holdout_ids: Vec<String>,
    /// One-sigma of a control point's height (m).
    pub control_sigma_m: f64,
    /// The CRS of the control points.
    pub crs: CrsSpec,
}

impl Default for AdjustOptions {
    /// No corrections, no control; control points of 2 cm when there are some.
    fn default() -> Self {
        AdjustOptions {
            trajectory: CorrectionOptions::default(),
            smrmsg_path: None,
            control_path: None,
            holdout_ids: Vec::new(),
            control_sigma_m: 0.02,
            crs: CrsSpec::Auto,
        }
    }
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
    /// The working frame of the estimate (for the corrected trajectories).
    pub frame: LocalEnu,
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
            let mut trajectory_options = req.adjustment.trajectory.clone();
            if let Some(p) = &req.adjustment.smrmsg_path {
                apply_smrmsg_sigmas(p, &mut trajectory_options)?;
            }
            let control = match &req.adjustment.control_path {
                Some(p) => read_control(p, &req.adjustment, &trajectory, &frame)?,
                None => Vec::new(),
            };
            let options = PlanesOptions {
                unknowns: req.unknowns.clone(),
                trajectory: trajectory_options,
                control,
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
        frame,
    })
}

/// The mean sigmas of an SMRMSG or POQ file as the corrections' a-priori sigmas (at least
/// 1 mm and 0.1 microradian).
fn apply_smrmsg_sigmas(path: &Path, options: &mut CorrectionOptions) -> Result<(), PipelineError> {
    let records = crate::formats::trajectory_file::read_trajectory_accuracy(path)?;
    if records.is_empty() {
        return Err(input_error(path, "no records"));
    }
    let n = records.len() as f64;
    let mut sums = [0.0; 6];
    for r in &records {
        let [roll, pitch, heading] = r.attitude_sigmas_rad();
        let v = [
            r.east_sigma_m,
            r.north_sigma_m,
            r.down_sigma_m,
            roll,
            pitch,
            heading,
        ];
        for (s, x) in sums.iter_mut().zip(v) {
            *s += x;
        }
    }
    let mean = |c: usize, min: f64| {
        let v = sums[c] / n;
        if v.is_finite() && v > min { v } else { min }
    };
    options.position_sigma_m = [mean(0, 1e-3), mean(1, 1e-3), mean(2, 1e-3)];
    options.attitude_sigma_rad = [mean(3, 1e-7), mean(4, 1e-7), mean(5, 1e-7)];
    Ok(())
}

/// Reads the control points (all of the file but the held-out ids) into the working frame.
pub fn read_control(
    path: &Path,
    adjust: &AdjustOptions,
    trajectory: &Trajectory,
    frame: &LocalEnu,
) -> Result<Vec<ControlPoint>, PipelineError> {
    let text = crate::blobs::input::read_to_string(path, u64::MAX)
        .map_err(|e| input_error(path, e.to_string()))?;
    let points =
        crate::formats::checkpoints::parse_checkpoints_csv(&path.display().to_string(), &text)?;
    let (lat, lon) = trajectory.mean_lat_lon_deg();
    let crs = crate::geodesy::crs::Crs::resolve(adjust.crs, lat, lon)
        .map_err(|e| input_error(path, e.to_string()))?;
    if !(adjust.control_sigma_m.is_finite() && adjust.control_sigma_m > 0.0) {
        return Err(input_error(
            path,
            format!(
                "control sigma {} m: must be positive",
                adjust.control_sigma_m
            ),
        ));
    }
    let sigma_m = adjust.control_sigma_m;
    // a held-out id the file lacks is a typing error, not a check point
    if let Some(id) = adjust
        .holdout_ids
        .iter()
        .find(|id| !points.iter().any(|p| &p.id == *id))
    {
        return Err(input_error(
            path,
            format!("held-out id {id:?} is not a point of the file"),
        ));
    }
    let mut out = Vec::new();
    for p in points {
        if adjust.holdout_ids.contains(&p.id) {
            continue;
        }
        let (lat_rad, lon_rad) = crs
            .unproject(p.x_m, p.y_m)
            .map_err(|e| input_error(path, format!("{}: {e}", p.id)))?;
        let ecef = crs.ellipsoid().to_ecef(crate::geodesy::Geodetic {
            lat_rad,
            lon_rad,
            h_m: p.z_m,
        });
        out.push(ControlPoint {
            id: p.id,
            position_m: frame.from_ecef(ecef),
            sigma_m,
        });
    }
    if out.is_empty() {
        return Err(input_error(
            path,
            "no control point left after the held-out ones",
        ));
    }
    Ok(out)
}

/// The corrected trajectories a strip adjustment writes.
#[derive(Clone, Debug, PartialEq)]
pub struct CorrectedTrajectories {
    /// The whole flight, every line's span corrected, the turns as recorded.
    pub flight: PathBuf,
    /// One per line: the records within its span.
    pub lines: Vec<PathBuf>,
    /// The corrections at 1 s steps, CSV.
    pub table: PathBuf,
}

/// Writes the corrected SBETs and the corrections table into `out_dir` (module docs of
/// [`crate::calib::strip_corrections`]), streaming the recorded trajectory. An SBET keeps
/// every field but the corrected position and attitude; a text export (read with
/// `text_options`, or its header's columns) becomes an SBET of its samples with no wander,
/// velocities, accelerations or rates (zeros), which no georeferencing reads.
pub fn write_corrected_trajectories(
    trajectory: &Path,
    text_options: Option<&TrajTextOptions>,
    result: &CalibResult,
    frame: &LocalEnu,
    out_dir: &Path,
) -> Result<CorrectedTrajectories, PipelineError> {
    use crate::formats::sbet::{SbetReader, SbetRecord, SbetWriter};
    use crate::formats::trajectory_file::{TrajectoryFormat, TrajectoryReader};
    std::fs::create_dir_all(out_dir).map_err(|e| input_error(out_dir, e.to_string()))?;
    let lines = &result.trajectory_corrections;
    let name = |l: &LineCorrection| super::georef::output_name(&l.name, l.strip + 1, "sbet");
    let flight = out_dir.join("trajectory_corrected.sbet");
    let mut whole = SbetWriter::create(&flight)?;
    let mut per_line: Vec<(PathBuf, SbetWriter)> = Vec::new();
    for l in lines {
        let p = out_dir.join(format!("trajectory_line_{}", name(l)));
        per_line.push((p.clone(), SbetWriter::create(&p)?));
    }
    // an SBET is read as records (every field kept), a text export as samples
    let mut text = TrajectoryReader::open(trajectory, text_options)?;
    let mut sbet = match text.format() {
        TrajectoryFormat::Sbet => Some(SbetReader::open(trajectory)?),
        TrajectoryFormat::Text(_) => None,
    };
    let mut samples = Vec::new();
    let mut chunk = Vec::new();
    let mut out = Vec::new();
    loop {
        let n = match sbet.as_mut() {
            Some(reader) => reader.read_chunk(&mut chunk, 1 << 16)?,
            None => {
                text.read_chunk(&mut samples, 1 << 16)?;
                chunk.clear();
                chunk.extend(samples.iter().map(|s| SbetRecord {
                    time_s: s.time_s,
                    lat_rad: s.lat_rad,
                    lon_rad: s.lon_rad,
                    alt_m: s.h_m,
                    roll_rad: s.roll_rad,
                    pitch_rad: s.pitch_rad,
                    platform_heading_rad: s.heading_rad,
                    ..SbetRecord::default()
                }));
                chunk.len()
            }
        };
        if n == 0 {
            break;
        }
        out.clear();
        for r in &chunk {
            out.push(match correction_at(lines, r.time_s) {
                Some(c) => correct_sbet_record(r, frame, &c),
                None => *r,
            });
        }
        whole.write(&out)?;
        for (l, (_, w)) in lines.iter().zip(per_line.iter_mut()) {
            let mine: Vec<_> = out.iter().filter(|r| l.covers(r.time_s)).copied().collect();
            if !mine.is_empty() {
                w.write(&mine)?;
            }
        }
    }
    whole.finish()?;
    let mut line_paths = Vec::new();
    for (p, w) in per_line {
        w.finish()?;
        line_paths.push(p);
    }
    let table = out_dir.join("trajectory_corrections.csv");
    let mut csv = String::from("line,time_s");
    for c in COMPONENTS {
        csv.push_str(&format!(",{c}"));
    }
    for c in COMPONENTS {
        csv.push_str(&format!(",sigma_{c}"));
    }
    csv.push('\n');
    for l in lines {
        let steps = (l.t_end_s - l.t_start_s).ceil().max(0.0) as usize;
        for k in 0..=steps {
            let t = (l.t_start_s + k as f64).min(l.t_end_s);
            let v = l.value(t);
            let s = l.value_sigma(t).unwrap_or([f64::NAN; 6]);
            csv.push_str(&format!("{},{t:.3}", l.name));
            for (c, x) in v.iter().enumerate() {
                csv.push_str(&format!(",{:.6}", x * report_factor(c)));
            }
            for (c, x) in s.iter().enumerate() {
                csv.push_str(&format!(",{:.6}", x * report_factor(c)));
            }
            csv.push('\n');
        }
    }
    write_atomically(&table, csv.as_bytes())?;
    Ok(CorrectedTrajectories {
        flight,
        lines: line_paths,
        table,
    })
}

/// The lines' corrections as `calibration.json` carries them (`trajectory_corrections`): per
/// line the model, span, and each coefficient with its sigma in m and deg (drifts per minute),
/// and whether it is significant (beyond 3 sigma).
pub fn corrections_json(result: &CalibResult) -> Value {
    let lines: Vec<Value> = result
        .trajectory_corrections
        .iter()
        .map(|l| {
            let terms: Vec<Value> = l
                .coefficients
                .iter()
                .enumerate()
                .map(|(k, c)| {
                    let mut m = serde_json::Map::new();
                    for (i, name) in COMPONENTS.iter().enumerate() {
                        let v = c[i] * report_factor(i);
                        let s = l.sigmas.get(k).map(|s| s[i] * report_factor(i));
                        m.insert(
                            (*name).to_string(),
                            json!({
                                "value": v,
                                "sigma": s,
                                "significant": is_significant(v, s),
                            }),
                        );
                    }
                    Value::Object(m)
                })
                .collect();
            json!({
                "line": l.name,
                "model": l.model.label(),
                "fixed": l.fixed,
                "t_start_s": l.t_start_s,
                "t_end_s": l.t_end_s,
                "t_ref_s": l.t_ref_s,
                "terms": terms,
            })
        })
        .collect();
    json!({
        "model": result.trajectory_model.label(),
        "control_points": result.control_patches,
        "lines": lines,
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
    if !r.trajectory_corrections.is_empty() {
        extra.insert("trajectory_corrections".into(), corrections_json(r));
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
