//! The job kinds as synchronous functions: what a worker thread calls once it has claimed a job
//! and resolved the flight's files to paths. [`run_job`] runs one job in a fresh folder and
//! returns its artifacts, a compact result for the dashboard and, for the calibrating kinds,
//! the new calibration set. No async runtime and no database here: the worker calls it from a
//! thread of its own and records what comes back.
//!
//! Every type also takes `calibration_version`: the sensor's calibration set to use (the worker
//! resolves it; by default the set valid at the flight's time).
//!
//! | type | params (all optional) | artifacts |
//! |---|---|---|
//! | `georeference` | `crs` (`"auto"`, `"EPSG:n"` or `n`; the flight's CRS), `format` (`las`, `laz`) | one LAS/LAZ per strip, `georef.json` |
//! | `calibrate` | `method` (`planes`, `targets`), `estimate` (terms of [`Unknown::parse_list`], a list or comma-separated; the boresight), the strip adjustment ([`StripAdjustment`]): `trajectory_model` (`none`, `offset`, `linear`, `spline`, `spline:N`), `fix_lines` (a list of line numbers from 1), `control` (bool: the check points as ground control), `control_holdout` (a list of ids kept as check points) | `calibration.json`; with a model `trajectory_corrected.sbet`, `trajectory_line_<strip>.sbet`, `trajectory_corrections.csv` |
//! | `report` | `tpu` (bool: also `<strip>_tpu.las` with per-point sigmas) | `report.json`, `report.html`, the PNG plots |
//! | `process` | those of `calibrate`, `format`, `tpu` | all of them; after a strip adjustment `checkpoints_holdout.csv` is the report's check points |
//!
//! The calibrations: the job's calibration set applied to the sensor's configuration is "the
//! operator's calibration". `georeference` uses it. `calibrate` starts from it, and its result
//! is a complete set (every scan and time term written, so that applying it to the sensor gives
//! exactly the estimated values). `report` compares the sensor's own values (before) with the
//! set (after), or reports the set alone when it changes nothing. `process` calibrates,
//! georeferences with the new set and reports the new set against the operator's; after a
//! strip adjustment the georeference and the report's "after" use the corrected SBET (the
//! "before" the recorded one), and the report's check points are those held out of the
//! control. The set a strip adjustment returns for the sensor leaves out the flight's
//! `trajectory_corrections`, which `calibration.json` keeps.
//!
//! Files are written only under `work_dir`, a folder per stage (`calibrate/`, `georeference/`,
//! `report/`); artifact names are flat and unique within the job. The scans are read through
//! links named as they were uploaded (`inputs/<name>`, once the inputs are checked, removed
//! when the job ends), so that a delivered line's output and a strip named after its file
//! carry the upload's name. The JSON files name the inputs by their upload names and the
//! outputs by their artifact names, never by the paths the worker read or wrote, and so do
//! error messages. They leave out the run time (`seconds`, `pulses_per_second`, a calibration
//! set's `timings_s`), which the job's result and log keep: the same inputs give a job the same artifacts, byte for byte, however often and
//! however fast it ran (the fault matrix compares a job run again after a crash with a clean run
//! by the artifacts' SHA-256).
//!
//! Inputs the files do not describe come from the flight: LAS times count from its GPS week,
//! LAS lines without CRS are in its `crs` when that is an EPSG code, and a trajectory text is
//! read with the column map stored with its upload ([`JobInputs::trajectory_text`]).
//!
//! Progress is the fraction of the whole job, monotonic, reported at least once per chunk of
//! pulses and per calibration iteration, with the stage's name: `calibrating` (reading the
//! strips is its first 30 %, the iterations the rest, each taking a share of what is left),
//! `georeferencing`, `reporting`. `process` gives them 0-0.35, 0.35-0.7 and 0.7-1. Cancellation
//! is asked after every chunk and every iteration, and stops the job with
//! [`JobError::Cancelled`]; the folder may then hold partial files.
//!
//! # `result`
//!
//! - `georeference`: `{crs, crs_name, format, calibration_source, corrected_trajectory (the
//!   artifact's name, or null), pulses_read, points_written,
//!   seconds, strips: [{name, strip, output, pulses_read, points_written, skipped: {no_return,
//!   outside_trajectory, in_trajectory_gap, projection_failed}, skipped_total}]}`.
//! - `calibrate`: `{method, boresight_deg: {roll, pitch, heading}, sigma_deg, lever_arm_m,
//!   lever_arm_sigma_m, range_offset_m, range_offset_sigma_m, scan_angle_scale,
//!   scan_angle_offset_deg, time_offset_s, estimated: [names], sigmas: {name: value},
//!   residual_rmse_m: {before, after}, observations, iterations, patches, measurements,
//!   warnings, trajectory_corrections: {model, control_points, lines: [{line, fixed,
//!   significant: ["du_m offset", ...]}]}, seconds}` (the `_sigma` keys only for what was
//!   estimated; `trajectory_corrections` only with a strip adjustment).
//! - `report`: the headline numbers of `report.json`: `{crs, strips, pulses, points,
//!   calibration_source, interswath_rmsdz_m: {before, after}, interswath_cells,
//!   usgs_lbs_interswath: [{quality_level, limit_m, passes}], checkpoints: {check_points, used,
//!   rmse_z_m, rmse_z_before_m, nva_95_m, usgs_lbs_nva: [...], asprs_2023_accuracy_class_cm,
//!   enough_check_points} | null, tpu: {points, rms_horizontal_m, rms_vertical_m,
//!   max_horizontal_m, max_vertical_m}, base: {marker, epochs, epochs_expected, epochs_missing,
//!   satellites_min, covered, baseline_max_m, baseline_within_limit, warnings} | null,
//!   comparison: [{metric, before, after, unit}], warnings}`; `before` values are null without
//!   a calibration to compare.
//! - `process`: `{calibration, georeference, report}`, each as above.
//!
//! # Layout
//!
//! This module holds what the kinds share: the params' parsing ([`JobSpec`]), the inputs'
//! checks and links, progress ([`JobControl`] through a stage's `Meter`), artifact naming and
//! the relabelling of paths in messages. Each kind has its file: `georeference.rs`,
//! `calibrate.rs`, `report.rs` and `process.rs` (which runs the other three's stages).

mod calibrate;
mod georeference;
mod process;
mod report;

use crate::calib::strip_corrections::CorrectionModel;
use crate::calib::{CalibError, Unknown};
use crate::formats::FormatError;
use crate::formats::calibration::CalibrationFile;
use crate::formats::las::LasError;
use crate::formats::sensor::SensorConfig;
use crate::formats::trajtext::TrajTextOptions;
use crate::geodesy::crs::{Crs, CrsError, CrsSpec, EpsgCode};
use crate::georef::Calibration;
use crate::pipeline::calibrate::{CorrectedTrajectories, Method};
use crate::pipeline::georef::{OutputFormat, write_atomically};
use crate::pipeline::scans::ScanOptions;
use crate::pipeline::{PipelineError, Progress};
use serde::Serialize;
use serde_json::{Map, Value};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// The job types, as the queue names them.
pub const JOB_TYPES: [&str; 4] = ["georeference", "calibrate", "report", "process"];

/// A stage that is the whole job, as a fraction of it.
const WHOLE_JOB: [f64; 2] = [0.0, 1.0];

/// What a job does, from its type and its JSON params.
#[derive(Clone, Debug, PartialEq)]
pub enum JobSpec {
    /// LAS/LAZ per strip with the job's calibration set; `crs: None` is the flight's CRS.
    Georeference {
        crs: Option<CrsSpec>,
        format: OutputFormat,
    },
    /// A new calibration set, started from the job's set.
    Calibrate {
        method: Method,
        estimate: Vec<Unknown>,
        adjust: StripAdjustment,
    },
    /// The accuracy report of the job's calibration set.
    Report { tpu: bool },
    /// Calibrate, georeference with the new set, and report the new set against the old.
    Process {
        method: Method,
        estimate: Vec<Unknown>,
        adjust: StripAdjustment,
        format: OutputFormat,
        tpu: bool,
    },
}

/// The strip adjustment of a calibrating job (params `trajectory_model`, `fix_lines`,
/// `control`, `control_holdout`; the planes method only).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StripAdjustment {
    /// The lines' trajectory corrections ([`CorrectionModel::parse`]); `None`: the calibration
    /// alone.
    pub model: CorrectionModel,
    /// Lines held as recorded, 0-based positions among the flight's scans (1-based in params).
    pub fixed_strips: Vec<usize>,
    /// The flight's check points are ground control, but those of `holdout`.
    pub control: bool,
    /// Check point ids kept out of the control: the report's check points.
    pub holdout: Vec<String>,
}

/// The params of a calibrating job's strip adjustment.
const ADJUST_PARAMS: [&str; 4] = [
    "trajectory_model",
    "fix_lines",
    "control",
    "control_holdout",
];

impl JobSpec {
    /// Parses a job's params (a JSON object, or null for the defaults; module docs). Unknown
    /// keys are refused, so that a misspelt parameter never silently takes its default.
    ///
    /// Errors: [`JobError::Params`] naming the field (`type` for an unknown job type) and why.
    ///
    /// ```
    /// # use lidarmill::jobs::kinds::{JobError, JobSpec};
    /// # use lidarmill::pipeline::georef::OutputFormat;
    /// let spec = JobSpec::from_type_and_params("georeference", &serde_json::json!({"format": "laz"}));
    /// assert_eq!(spec, Ok(JobSpec::Georeference { crs: None, format: OutputFormat::Laz }));
    /// let e = JobSpec::from_type_and_params("georeference", &serde_json::json!({"format": "tiff"}));
    /// assert!(matches!(e, Err(JobError::Params(m)) if m.starts_with("format: ")));
    /// ```
    pub fn from_type_and_params(job_type: &str, params: &Value) -> Result<JobSpec, JobError> {
        let empty = Map::new();
        let fields = match params {
            Value::Object(m) => m,
            Value::Null => &empty,
            other => {
                return Err(params_error(
                    "params",
                    format!("expected a JSON object, found {}", json_kind(other)),
                ));
            }
        };
        let p = Params { fields };
        match job_type {
            "georeference" => {
                p.only("georeference", &["calibration_version", "crs", "format"])?;
                p.calibration_version()?;
                Ok(JobSpec::Georeference {
                    crs: p.crs()?,
                    format: p.format()?,
                })
            }
            "calibrate" => {
                let mut known = vec!["calibration_version", "method", "estimate"];
                known.extend(ADJUST_PARAMS);
                p.only("calibrate", &known)?;
                p.calibration_version()?;
                let method = p.method()?;
                Ok(JobSpec::Calibrate {
                    method,
                    estimate: p.estimate(method)?,
                    adjust: p.adjustment(method)?,
                })
            }
            "report" => {
                p.only("report", &["calibration_version", "tpu"])?;
                p.calibration_version()?;
                Ok(JobSpec::Report {
                    tpu: p.flag("tpu")?,
                })
            }
            "process" => {
                let mut known = vec!["calibration_version", "method", "estimate", "format", "tpu"];
                known.extend(ADJUST_PARAMS);
                p.only("process", &known)?;
                p.calibration_version()?;
                let method = p.method()?;
                Ok(JobSpec::Process {
                    method,
                    estimate: p.estimate(method)?,
                    adjust: p.adjustment(method)?,
                    format: p.format()?,
                    tpu: p.flag("tpu")?,
                })
            }
            other => Err(params_error(
                "type",
                format!(
                    "unknown job type {other:?}; known: {}",
                    JOB_TYPES.join(", ")
                ),
            )),
        }
    }

    /// The job type, one of [`JOB_TYPES`].
    /// Whether the job runs as one task per line that any worker may claim, joined at the
    /// end ([`run_line`], [`join_lines`]): `georeference`.
    pub fn splits_by_line(&self) -> bool {
        matches!(self, JobSpec::Georeference { .. })
    }

    pub fn type_name(&self) -> &'static str {
        match self {
            JobSpec::Georeference { .. } => "georeference",
            JobSpec::Calibrate { .. } => "calibrate",
            JobSpec::Report { .. } => "report",
            JobSpec::Process { .. } => "process",
        }
    }
}

/// A flight's files, resolved to paths, and the sensor and calibration a job uses.
#[derive(Clone, Debug)]
pub struct JobInputs {
    /// The flight's scan files (one per strip), in name order.
    pub scans: Vec<PathBuf>,
    /// Their upload names, same order: used in messages and in the JSON files for the paths.
    pub scan_names: Vec<String>,
    /// The trajectory: SBET or a text export.
    pub trajectory: Option<PathBuf>,
    /// The trajectory accuracy: SMRMSG or POQ.
    pub trajectory_accuracy: Option<PathBuf>,
    /// RINEX observations of the GNSS base.
    pub gnss_base: Option<PathBuf>,
    pub checkpoints: Option<PathBuf>,
    pub targets: Option<PathBuf>,
    /// The sensor's configuration (`sensor.json`).
    pub sensor: SensorConfig,
    /// The calibration set the job uses; `calibration.apply_to(&sensor)` gives the values.
    pub calibration: CalibrationFile,
    pub calibration_version: i64,
    /// The flight's CRS: `"auto"`, `"EPSG:n"` or `n`.
    pub flight_crs: String,
    /// The GPS week of the flight's date: the week of LAS lines timed in seconds of week.
    pub gps_week: Option<u32>,
    /// How to read a trajectory text export: the column map stored with its upload (`None`:
    /// an SBET, or a text whose header names its columns).
    pub trajectory_text: Option<TrajTextOptions>,
}

/// The worker's side of a running job.
pub trait JobControl: Sync {
    /// `fraction` of the whole job done, in [0, 1] and never decreasing, during `stage`.
    fn progress(&self, stage: &str, fraction: f64);
    /// Whether the job should stop; asked after every chunk and calibration iteration.
    fn cancelled(&self) -> bool;
}

/// A file a job made.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct ArtifactFile {
    /// Flat file name, no `/`, unique within the job.
    pub name: String,
    /// `point_cloud`, `calibration`, `report`, `plot` or `summary`.
    pub kind: String,
    /// `application/vnd.las`, `application/vnd.laszip`, `application/json`, `text/html` or
    /// `image/png`.
    pub content_type: String,
    /// Where the file is, inside the job's `work_dir`.
    pub path: PathBuf,
}

/// What a job made.
#[derive(Clone, Debug)]
pub struct JobOutput {
    pub artifacts: Vec<ArtifactFile>,
    /// The compact summary of the module docs.
    pub result: Value,
    /// The estimated calibration set (`calibrate`, `process`).
    pub new_calibration: Option<CalibrationFile>,
}

/// Why a job did not complete.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JobError {
    /// [`JobControl::cancelled`] said so.
    #[error("cancelled")]
    Cancelled,
    /// The params are wrong: the field and why.
    #[error("invalid params: {0}")]
    Params(String),
    /// An input is missing or bad (permanent: running again gives the same).
    #[error("{0}")]
    Input(String),
    /// I/O and other failures that running again may not meet.
    #[error("{0}")]
    Failed(String),
}

impl JobError {
    /// Whether running the job again may succeed: only for [`JobError::Failed`].
    pub fn retryable(&self) -> bool {
        matches!(self, JobError::Failed(_))
    }

    fn map_message(self, f: impl Fn(&str) -> String) -> JobError {
        match self {
            JobError::Cancelled => JobError::Cancelled,
            JobError::Params(m) => JobError::Params(f(&m)),
            JobError::Input(m) => JobError::Input(f(&m)),
            JobError::Failed(m) => JobError::Failed(f(&m)),
        }
    }
}

impl From<PipelineError> for JobError {
    /// Bad data is permanent ([`JobError::Input`]); the operating system failing to read or
    /// write a file, wherever it surfaces, may pass ([`JobError::Failed`]).
    fn from(e: PipelineError) -> JobError {
        let io = match &e {
            PipelineError::Cancelled | PipelineError::Calib(CalibError::Stopped { .. }) => {
                return JobError::Cancelled;
            }
            PipelineError::Io { .. } => true,
            PipelineError::Format(FormatError::Io { .. }) => true,
            PipelineError::Las(LasError::Io { .. }) => true,
            PipelineError::Las(LasError::Las { source, .. }) => {
                matches!(source, las::Error::Io(_))
            }
            PipelineError::Format(_)
            | PipelineError::Las(_)
            | PipelineError::Calib(_)
            | PipelineError::Crs { .. }
            | PipelineError::Input { .. } => false,
        };
        if io {
            JobError::Failed(e.to_string())
        } else {
            JobError::Input(e.to_string())
        }
    }
}

/// Runs one job: files only under `work_dir` (which should be empty), progress and
/// cancellation through `control`.
///
/// Errors: [`JobError::Input`] for missing inputs (no scans, no trajectory, the targets method
/// without targets) and bad ones, [`JobError::Failed`] for I/O, [`JobError::Cancelled`].
/// Messages name inputs by their upload names or roles (`trajectory (SBET)`), outputs relative
/// to `work_dir`.
pub fn run_job(
    spec: &JobSpec,
    inputs: &JobInputs,
    work_dir: &Path,
    control: &dyn JobControl,
) -> Result<JobOutput, JobError> {
    with_checked_inputs(spec, inputs, work_dir, control, |job| job.run(spec))
}

/// Runs one line of a job that is split by line ([`JobSpec::splits_by_line`]), `line` from 0,
/// in a fresh `work_dir`, as [`run_job`] runs the whole: its artifacts (the line's point
/// cloud) and, as its result, what [`join_lines`] joins.
pub fn run_line(
    spec: &JobSpec,
    inputs: &JobInputs,
    line: usize,
    work_dir: &Path,
    control: &dyn JobControl,
) -> Result<JobOutput, JobError> {
    let JobSpec::Georeference { crs, format } = spec else {
        return Err(JobError::Params(format!(
            "a {} job is not split by line",
            spec.type_name()
        )));
    };
    with_checked_inputs(spec, inputs, work_dir, control, |job| {
        let mut artifacts = Artifacts::default();
        let result = job.georeference_line_job(*crs, *format, line, &mut artifacts)?;
        Ok(JobOutput {
            artifacts: artifacts.files,
            result,
            new_calibration: None,
        })
    })
}

/// Whether the flight has what every job needs (scans, a trajectory): the error
/// [`run_job`] would stop at first, else `Ok`. A job split by line is split only when it has.
pub fn check_inputs(spec: &JobSpec, inputs: &JobInputs) -> Result<(), JobError> {
    let labels = Labels::new(inputs, Path::new(""));
    let job = Job {
        inputs,
        work_dir: Path::new(""),
        control: &NoControl,
        labels: &labels,
        corrected: None,
    };
    job.check_flight(spec.type_name())
        .map_err(|e| e.map_message(|m| labels.text(m)))
}

/// The job's own artifacts (`georef.json`) and result from its lines' results, in line
/// order ([`run_line`]), in a fresh `work_dir`. Reads no input file.
pub fn join_lines(
    spec: &JobSpec,
    inputs: &JobInputs,
    lines: &[Value],
    work_dir: &Path,
) -> Result<JobOutput, JobError> {
    if !spec.splits_by_line() {
        return Err(JobError::Params(format!(
            "a {} job is not split by line",
            spec.type_name()
        )));
    }
    let labels = Labels::new(inputs, work_dir);
    let job = Job {
        inputs,
        work_dir,
        control: &NoControl,
        labels: &labels,
        corrected: None,
    };
    let mut artifacts = Artifacts::default();
    let result = job
        .join_georeference(lines, &mut artifacts)
        .map_err(|e| e.map_message(|m| labels.text(m)))?;
    Ok(JobOutput {
        artifacts: artifacts.files,
        result,
        new_calibration: None,
    })
}

/// The control of what reports no progress and is never cancelled (the checks, the join).
struct NoControl;

impl JobControl for NoControl {
    fn progress(&self, _: &str, _: f64) {}
    fn cancelled(&self) -> bool {
        false
    }
}

/// Checks the flight's inputs and runs `f` on the job with the scans seen under their upload
/// names; messages name the inputs by their labels.
fn with_checked_inputs<T>(
    spec: &JobSpec,
    inputs: &JobInputs,
    work_dir: &Path,
    control: &dyn JobControl,
    f: impl FnOnce(&Job) -> Result<T, JobError>,
) -> Result<T, JobError> {
    // nothing is written before the inputs are checked
    let labels = Labels::new(inputs, work_dir);
    let first = Job {
        inputs,
        work_dir,
        control,
        labels: &labels,
        corrected: None,
    };
    first
        .check_cancelled()
        .and_then(|()| first.check_flight(spec.type_name()))
        .map_err(|e| e.map_message(|m| labels.text(m)))?;
    let inputs = &named_scans(inputs, work_dir)?;
    let labels = Labels::new(inputs, work_dir);
    let job = Job {
        inputs,
        work_dir,
        control,
        labels: &labels,
        corrected: None,
    };
    let outcome = f(&job);
    // the links are a view of the stored files for this run only
    let _ = std::fs::remove_dir_all(work_dir.join(INPUTS_FOLDER));
    outcome.map_err(|e| e.map_message(|m| labels.text(m)))
}

/// One running job.
struct Job<'a> {
    inputs: &'a JobInputs,
    work_dir: &'a Path,
    control: &'a dyn JobControl,
    labels: &'a Labels,
    /// The strip adjustment's outputs (`process` after a calibration with a trajectory
    /// model): the points are georeferenced with its corrected SBET, the report plots its
    /// table.
    corrected: Option<&'a CorrectedTrajectories>,
}

impl Job<'_> {
    fn run(&self, spec: &JobSpec) -> Result<JobOutput, JobError> {
        self.check_cancelled()?;
        self.check_flight(spec.type_name())?;
        let mut artifacts = Artifacts::default();
        let (result, new_calibration) = match spec {
            JobSpec::Georeference { crs, format } => {
                (self.georeference_job(*crs, *format, &mut artifacts)?, None)
            }
            JobSpec::Calibrate {
                method,
                estimate,
                adjust,
            } => {
                let (set, result) =
                    self.calibrate_job(*method, estimate, adjust, &mut artifacts)?;
                (result, Some(set))
            }
            JobSpec::Report { tpu } => (self.report_job(*tpu, &mut artifacts)?, None),
            JobSpec::Process {
                method,
                estimate,
                adjust,
                format,
                tpu,
            } => {
                let (set, result) =
                    self.process_job(*method, estimate, adjust, *format, *tpu, &mut artifacts)?;
                (result, Some(set))
            }
        };
        Ok(JobOutput {
            artifacts: artifacts.files,
            result,
            new_calibration,
        })
    }

    /// The job's calibration set applied to the sensor: "the operator's calibration".
    fn operator(&self) -> SensorConfig {
        self.inputs.calibration.apply_to(&self.inputs.sensor)
    }

    /// How the JSON files name the job's calibration set.
    fn version_label(&self) -> String {
        format!("calibration version {}", self.inputs.calibration_version)
    }

    fn check_cancelled(&self) -> Result<(), JobError> {
        if self.control.cancelled() {
            Err(JobError::Cancelled)
        } else {
            Ok(())
        }
    }

    /// The scans and the trajectory every job needs.
    fn check_flight(&self, job_type: &str) -> Result<(), JobError> {
        let inputs = self.inputs;
        if inputs.scans.is_empty() {
            return Err(JobError::Input(format!(
                "no scan files: a {job_type} job needs the flight's strips"
            )));
        }
        if inputs.scan_names.len() != inputs.scans.len() {
            return Err(JobError::Input(format!(
                "{} scan names for {} scan files",
                inputs.scan_names.len(),
                inputs.scans.len()
            )));
        }
        if inputs.trajectory.is_none() {
            return Err(JobError::Input(format!(
                "no trajectory (SBET): a {job_type} job needs the flight's trajectory"
            )));
        }
        Ok(())
    }

    fn trajectory(&self) -> Result<PathBuf, JobError> {
        self.inputs
            .trajectory
            .clone()
            .ok_or_else(|| JobError::Input("no trajectory (SBET)".into()))
    }

    /// How the flight's inputs are read: LAS lines in seconds of week take the flight's week,
    /// those that carry no CRS the flight's CRS when it is an EPSG code; the calibration the
    /// vendor made delivered lines with is the sensor's configuration (calibration set 1),
    /// whichever set the job georeferences with; a trajectory text export is read with the
    /// column map stored with its upload.
    fn scan_options(&self) -> ScanOptions {
        let las_crs = match parse_crs(&self.inputs.flight_crs) {
            Ok(CrsSpec::Epsg(code)) => Some(code),
            _ => None,
        };
        ScanOptions {
            gps_week: self.inputs.gps_week,
            las_crs,
            source_calibration: Some(Calibration::from(&self.inputs.sensor)),
            trajectory_text: self.inputs.trajectory_text.clone(),
            ..ScanOptions::default()
        }
    }

    fn flight_crs(&self) -> Result<CrsSpec, JobError> {
        parse_crs(&self.inputs.flight_crs)
            .map_err(|e| JobError::Input(format!("the flight's crs: {e}")))
    }

    fn stage_dir(&self, name: &str) -> Result<PathBuf, JobError> {
        let dir = self.work_dir.join(name);
        std::fs::create_dir_all(&dir).map_err(|source| {
            JobError::from(PipelineError::Io {
                file: dir.display().to_string(),
                source,
            })
        })?;
        Ok(dir)
    }
}

/// The params object of one job.
struct Params<'a> {
    fields: &'a Map<String, Value>,
}

impl Params<'_> {
    /// Refuses keys a job type does not know.
    /// `calibration_version`, when given, is a positive integer: the sensor's calibration set
    /// the job starts from (the worker resolves it; default the set valid at the flight time).
    fn calibration_version(&self) -> Result<Option<i64>, JobError> {
        match self.fields.get("calibration_version") {
            None | Some(Value::Null) => Ok(None),
            Some(v) => match v.as_i64() {
                Some(n) if n >= 1 => Ok(Some(n)),
                _ => Err(params_error(
                    "calibration_version",
                    format!("expected a positive integer, found {v}"),
                )),
            },
        }
    }

    fn only(&self, job_type: &str, known: &[&str]) -> Result<(), JobError> {
        match self.fields.keys().find(|k| !known.contains(&k.as_str())) {
            Some(k) => Err(params_error(
                k,
                format!(
                    "is not a parameter of a {job_type} job (known: {})",
                    known.join(", ")
                ),
            )),
            None => Ok(()),
        }
    }

    /// The value of `field`, `None` when absent or null.
    fn get(&self, field: &str) -> Option<&Value> {
        self.fields.get(field).filter(|v| !v.is_null())
    }

    /// One of `choices` (exact, lower case).
    fn choice<'c>(&self, field: &str, choices: &[&'c str]) -> Result<Option<&'c str>, JobError> {
        let Some(v) = self.get(field) else {
            return Ok(None);
        };
        let Some(s) = v.as_str() else {
            return Err(params_error(
                field,
                format!(
                    "expected a string ({}), found {}",
                    choices.join(" or "),
                    json_kind(v)
                ),
            ));
        };
        match choices.iter().find(|c| **c == s) {
            Some(c) => Ok(Some(c)),
            None => Err(params_error(
                field,
                format!("{s:?} is not one of {}", choices.join(", ")),
            )),
        }
    }

    fn format(&self) -> Result<OutputFormat, JobError> {
        Ok(match self.choice("format", &["las", "laz"])? {
            Some("laz") => OutputFormat::Laz,
            _ => OutputFormat::Las,
        })
    }

    fn method(&self) -> Result<Method, JobError> {
        Ok(match self.choice("method", &["planes", "targets"])? {
            Some("targets") => Method::Targets,
            _ => Method::Planes,
        })
    }

    fn flag(&self, field: &str) -> Result<bool, JobError> {
        match self.get(field) {
            None => Ok(false),
            Some(Value::Bool(b)) => Ok(*b),
            Some(v) => Err(params_error(
                field,
                format!("expected true or false, found {}", json_kind(v)),
            )),
        }
    }

    /// A list of terms or a comma-separated string; the boresight always, first.
    fn estimate(&self, method: Method) -> Result<Vec<Unknown>, JobError> {
        let list = match self.get("estimate") {
            None => return Ok(Unknown::BORESIGHT.to_vec()),
            Some(Value::String(s)) => s.clone(),
            Some(Value::Array(items)) => {
                let mut terms = Vec::with_capacity(items.len());
                for (k, item) in items.iter().enumerate() {
                    match item.as_str() {
                        Some(s) => terms.push(s),
                        None => {
                            return Err(params_error(
                                &format!("estimate[{k}]"),
                                format!("expected a string, found {}", json_kind(item)),
                            ));
                        }
                    }
                }
                terms.join(",")
            }
            Some(v) => {
                return Err(params_error(
                    "estimate",
                    format!("expected a list of terms, found {}", json_kind(v)),
                ));
            }
        };
        let unknowns = Unknown::parse_list(&list).map_err(|e| match e {
            CalibError::BadOption { message, .. } => params_error("estimate", message),
            other => params_error("estimate", other.to_string()),
        })?;
        if method == Method::Targets && unknowns.len() > Unknown::BORESIGHT.len() {
            return Err(params_error(
                "estimate",
                "the targets method estimates the boresight only; the planes method estimates \
                 more terms",
            ));
        }
        Ok(unknowns)
    }

    /// A JSON list (empty when absent), each item read by `item` or refused naming it.
    fn list<T>(
        &self,
        field: &str,
        what: &str,
        item: impl Fn(&Value) -> Option<T>,
    ) -> Result<Vec<T>, JobError> {
        match self.get(field) {
            None | Some(Value::Null) => Ok(Vec::new()),
            Some(Value::Array(items)) => items
                .iter()
                .enumerate()
                .map(|(k, v)| {
                    item(v).ok_or_else(|| {
                        params_error(
                            &format!("{field}[{k}]"),
                            format!("expected {what}, found {v}"),
                        )
                    })
                })
                .collect(),
            Some(v) => Err(params_error(
                field,
                format!("expected a list, found {}", json_kind(v)),
            )),
        }
    }

    /// The strip adjustment: a model (`none` by default) for the planes method; lines,
    /// control and held-out ids only with one.
    fn adjustment(&self, method: Method) -> Result<StripAdjustment, JobError> {
        let model = match self.get("trajectory_model") {
            None | Some(Value::Null) => CorrectionModel::None,
            Some(Value::String(s)) => CorrectionModel::parse(s).map_err(|e| match e {
                CalibError::BadOption { message, .. } => params_error("trajectory_model", message),
                other => params_error("trajectory_model", other.to_string()),
            })?,
            Some(v) => {
                return Err(params_error(
                    "trajectory_model",
                    format!(
                        "expected \"none\", \"offset\", \"linear\" or \"spline[:N]\", found {}",
                        json_kind(v)
                    ),
                ));
            }
        };
        // line numbers from 1 (an integral number: JSON Schema's integers include 3.0)
        let fixed_strips = self.list("fix_lines", "a line number from 1", |v| {
            v.as_f64()
                .filter(|x| *x >= 1.0 && x.fract() == 0.0)
                .map(|x| x as usize - 1)
        })?;
        let adjust = StripAdjustment {
            model,
            fixed_strips,
            control: self.flag("control")?,
            holdout: self.list("control_holdout", "a check point id", |v| {
                v.as_str().map(str::to_string)
            })?,
        };
        if model == CorrectionModel::None {
            for (field, given) in [
                ("fix_lines", !adjust.fixed_strips.is_empty()),
                ("control", adjust.control),
                ("control_holdout", !adjust.holdout.is_empty()),
            ] {
                if given {
                    return Err(params_error(
                        field,
                        "only with a trajectory_model (offset, linear, spline)",
                    ));
                }
            }
        } else if method == Method::Targets {
            return Err(params_error(
                "trajectory_model",
                "the strip adjustment is of the planes method",
            ));
        }
        if !adjust.control && !adjust.holdout.is_empty() {
            return Err(params_error("control_holdout", "only with control: true"));
        }
        Ok(adjust)
    }

    /// `"auto"`, `"EPSG:n"`, `"n"` or `n`, of a CRS lidarmill can project to.
    fn crs(&self) -> Result<Option<CrsSpec>, JobError> {
        let spec = match self.get("crs") {
            None => return Ok(None),
            Some(Value::String(s)) => parse_crs(s),
            Some(Value::Number(n)) => match n.as_u64().and_then(|c| u16::try_from(c).ok()) {
                Some(code) => Ok(CrsSpec::Epsg(EpsgCode(code))),
                None => Err(CrsError::Syntax(n.to_string())),
            },
            Some(v) => {
                return Err(params_error(
                    "crs",
                    format!("expected \"auto\" or an EPSG code, found {}", json_kind(v)),
                ));
            }
        };
        let spec = spec.map_err(|e| params_error("crs", e.to_string()))?;
        if let CrsSpec::Epsg(code) = spec {
            Crs::from_epsg(code).map_err(|e| params_error("crs", e.to_string()))?;
        }
        Ok(Some(spec))
    }
}

fn params_error(field: &str, why: impl std::fmt::Display) -> JobError {
    JobError::Params(format!("{field}: {why}"))
}

fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

/// A CRS as the flight or the params give it: `auto`, `EPSG:n` or a bare code.
fn parse_crs(text: &str) -> Result<CrsSpec, CrsError> {
    let t = text.trim();
    if !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit()) {
        return format!("EPSG:{t}").parse();
    }
    t.parse()
}

/// Progress of one stage, as a part of the whole job.
struct Meter<'a> {
    control: &'a dyn JobControl,
    stage: &'static str,
    range: [f64; 2],
    total: u64,
    reached: f64,
}

impl<'a> Meter<'a> {
    fn new(control: &'a dyn JobControl, stage: &'static str, range: [f64; 2]) -> Self {
        Meter {
            control,
            stage,
            range,
            total: 1,
            reached: range[0],
        }
    }

    /// Reports `fraction` of this stage done (clamped, never going back).
    fn at(&mut self, fraction: f64) {
        let [from, to] = self.range;
        let fraction = if fraction.is_finite() {
            fraction.clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.reached = self.reached.max(from + (to - from) * fraction);
        self.control.progress(self.stage, self.reached);
    }
}

impl Progress for Meter<'_> {
    fn set_total(&mut self, total: u64) {
        self.total = total.max(1);
    }
    fn advance(&mut self, done: u64) {
        // totals estimated from file sizes may be exceeded: `at` clamps
        self.at(done as f64 / self.total as f64);
    }
    fn cancelled(&self) -> bool {
        self.control.cancelled()
    }
}

/// The artifacts of a job, with unique names.
#[derive(Default)]
struct Artifacts {
    files: Vec<ArtifactFile>,
    taken: HashSet<String>,
}

impl Artifacts {
    /// Adds the file at `path`; returns its name: the file's name, or `<stem>_<k>.<ext>` when
    /// an earlier artifact has it.
    fn add(&mut self, path: &Path, kind: &str) -> String {
        let file_name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| kind.to_string());
        let (stem, ext) = match file_name.rsplit_once('.') {
            Some((s, e)) if !s.is_empty() => (s.to_string(), format!(".{e}")),
            _ => (file_name.clone(), String::new()),
        };
        let mut name = file_name;
        let mut k = 2;
        while !self.taken.insert(name.clone()) {
            name = format!("{stem}_{k}{ext}");
            k += 1;
        }
        self.files.push(ArtifactFile {
            name: name.clone(),
            kind: kind.to_string(),
            content_type: content_type(&name).to_string(),
            path: path.to_path_buf(),
        });
        name
    }
}

/// A file the job wrote, as the JSON files name it: by its artifact's (file) name.
fn artifact_label(path: &str) -> String {
    Path::new(path)
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.to_string())
}

/// The media type of an artifact, from its extension.
fn content_type(name: &str) -> &'static str {
    let ext = name
        .rsplit_once('.')
        .map(|(_, e)| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "las" => "application/vnd.las",
        "laz" => "application/vnd.laszip",
        "json" => "application/json",
        "html" => "text/html",
        "png" => "image/png",
        _ => "application/octet-stream",
    }
}

/// Folder of the work folder where the scans appear under their upload names while the job
/// runs (removed when it ends).
const INPUTS_FOLDER: &str = "inputs";

/// `inputs` with each scan seen under its upload name: a link `work_dir/inputs/<name>` to the
/// stored file (a symbolic link to its absolute path, else a hard link; the stored path itself
/// when neither can be made or the name is not a plain file name). The pipelines name a
/// delivered line's output, and a CSD file's or an unnumbered line's strip, by the file's
/// name, so that the artifacts carry the names the files were uploaded with.
fn named_scans(inputs: &JobInputs, work_dir: &Path) -> Result<JobInputs, JobError> {
    let dir = work_dir.join(INPUTS_FOLDER);
    std::fs::create_dir_all(&dir).map_err(|source| {
        JobError::from(PipelineError::Io {
            file: dir.display().to_string(),
            source,
        })
    })?;
    let mut named = inputs.clone();
    let mut taken = HashSet::new();
    for (scan, name) in named.scans.iter_mut().zip(&inputs.scan_names) {
        let plain = Path::new(name)
            .file_name()
            .is_some_and(|n| n == name.as_str())
            && name != "."
            && name != "..";
        if !plain || !taken.insert(name.clone()) {
            continue;
        }
        let link = dir.join(name);
        let _ = std::fs::remove_file(&link);
        let target = std::path::absolute(&*scan).unwrap_or_else(|_| scan.clone());
        if std::os::unix::fs::symlink(&target, &link).is_ok()
            || std::fs::hard_link(&target, &link).is_ok()
        {
            *scan = link;
        }
    }
    Ok(named)
}

/// What a trajectory file is called in messages: its role and form, told by its first bytes.
fn trajectory_role(path: &Path) -> &'static str {
    let mut head = vec![0u8; crate::formats::trajectory_file::TEXT_SAMPLE_BYTES];
    let n = crate::blobs::input::Input::open(path)
        .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
        .unwrap_or(0);
    if n > 0 && crate::formats::trajectory_file::is_text(&head[..n]) {
        "trajectory (text)"
    } else {
        "trajectory (SBET)"
    }
}

/// What a trajectory accuracy file is called in messages, told by its first bytes.
fn accuracy_role(path: &Path) -> &'static str {
    let mut head = [0u8; 5];
    let n = crate::blobs::input::Input::open(path)
        .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
        .unwrap_or(0);
    if head[..n] == *b"RIEGL" {
        "trajectory accuracy (POQ)"
    } else {
        "trajectory accuracy (SMRMSG)"
    }
}

/// Paths of the inputs and of the work folder, and what messages and files call them instead.
struct Labels {
    /// (path as displayed, label), longest path first.
    pairs: Vec<(String, String)>,
}

impl Labels {
    fn new(inputs: &JobInputs, work_dir: &Path) -> Labels {
        let mut pairs: Vec<(String, String)> = inputs
            .scans
            .iter()
            .zip(&inputs.scan_names)
            .map(|(p, n)| (p.display().to_string(), n.clone()))
            .collect();
        let trajectory = inputs.trajectory.as_deref().map_or("", trajectory_role);
        let accuracy = inputs
            .trajectory_accuracy
            .as_deref()
            .map_or("", accuracy_role);
        for (path, label) in [
            (&inputs.trajectory, trajectory),
            (&inputs.trajectory_accuracy, accuracy),
            (&inputs.gnss_base, "GNSS base (RINEX)"),
            (&inputs.checkpoints, "check points"),
            (&inputs.targets, "targets"),
        ] {
            if let Some(p) = path {
                pairs.push((p.display().to_string(), label.to_string()));
            }
        }
        // outputs relative to the work folder
        pairs.push((
            format!("{}{}", work_dir.display(), std::path::MAIN_SEPARATOR),
            String::new(),
        ));
        pairs.retain(|(path, _)| !path.is_empty() && path != std::path::MAIN_SEPARATOR_STR);
        pairs.sort_by_key(|(path, _)| std::cmp::Reverse(path.len()));
        Labels { pairs }
    }

    fn text(&self, s: &str) -> String {
        let mut out = s.to_string();
        for (path, label) in &self.pairs {
            if out.contains(path.as_str()) {
                out = out.replace(path.as_str(), label);
            }
        }
        out
    }
}

/// The keys of run time (wall-clock seconds, and rates made from them) in the reports a job
/// writes: at the top and in each of `strips`.
const RUN_TIME_KEYS: [&str; 2] = ["seconds", "pulses_per_second"];

/// Writes a job's JSON artifact without its run time ([`RUN_TIME_KEYS`], which the job's result
/// keeps): a job gives the same bytes from the same inputs, however long it took, so that a job
/// run again after a crash gives the artifacts of a clean run and they can be compared by hash.
fn write_json(path: &Path, value: &impl Serialize) -> Result<(), JobError> {
    let failed = |e: serde_json::Error| JobError::Failed(format!("{}: {e}", path.display()));
    let mut v = serde_json::to_value(value).map_err(failed)?;
    without_run_time(&mut v);
    let text = serde_json::to_string_pretty(&v).map_err(failed)?;
    Ok(write_atomically(path, text.as_bytes())?)
}

fn without_run_time(v: &mut Value) {
    if let Some(o) = v.as_object_mut() {
        for k in RUN_TIME_KEYS {
            o.remove(k);
        }
        if let Some(strips) = o.get_mut("strips").and_then(Value::as_array_mut) {
            for s in strips {
                if let Some(s) = s.as_object_mut() {
                    for k in RUN_TIME_KEYS {
                        s.remove(k);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::calibrate::complete_set;
    use super::*;
    use crate::formats::sensor::{BoresightDeg, ErrorBudget, ScanPattern, ScannerConfig};
    use serde_json::json;
    use std::sync::Mutex;

    fn spec(job_type: &str, params: Value) -> Result<JobSpec, JobError> {
        JobSpec::from_type_and_params(job_type, &params)
    }

    /// The message of a params error, or a panic.
    fn params_message(r: Result<JobSpec, JobError>) -> String {
        match r {
            Err(JobError::Params(m)) => m,
            other => panic!("not a params error: {other:?}"),
        }
    }

    fn sensor() -> SensorConfig {
        SensorConfig {
            name: "test sensor".into(),
            lever_arm_m: [0.1, -0.05, 0.2],
            boresight_deg: BoresightDeg {
                roll: 0.5,
                pitch: -0.3,
                heading: 0.8,
            },
            range_offset_m: 0.05,
            scan_angle_scale: 1.002,
            scan_angle_offset_deg: 0.01,
            time_offset_s: 1e-4,
            scanner: ScannerConfig {
                pattern: ScanPattern::Line,
                fov_deg: 60.0,
                pulse_rate_hz: 5000.0,
                scan_rate_hz: 24.0,
            },
            error_budget: ErrorBudget::default(),
        }
    }

    fn calibration_set() -> CalibrationFile {
        CalibrationFile::from_json_str(
            "set",
            r#"{"method": "planes", "boresight_deg": {"roll": 0.4, "pitch": -0.2, "heading": 0.7}}"#,
        )
        .unwrap_or_else(|e| panic!("{e}"))
    }

    /// Inputs whose files do not exist: enough for everything checked before reading.
    pub(crate) fn inputs() -> JobInputs {
        JobInputs {
            scans: vec![
                PathBuf::from("/store/f1/a81c"),
                PathBuf::from("/store/f1/a81c7"),
            ],
            scan_names: vec!["north.lmr".into(), "south.lmr".into()],
            trajectory: Some(PathBuf::from("/store/f1/0e2d")),
            trajectory_accuracy: None,
            gnss_base: None,
            checkpoints: None,
            targets: None,
            sensor: sensor(),
            calibration: calibration_set(),
            calibration_version: 4,
            flight_crs: "auto".into(),
            gps_week: None,
            trajectory_text: None,
        }
    }

    /// Never cancels; records the progress calls.
    #[derive(Default)]
    struct Recorder {
        calls: Mutex<Vec<(String, f64)>>,
        cancel: bool,
    }

    impl JobControl for Recorder {
        fn progress(&self, stage: &str, fraction: f64) {
            if let Ok(mut c) = self.calls.lock() {
                c.push((stage.to_string(), fraction));
            }
        }
        fn cancelled(&self) -> bool {
            self.cancel
        }
    }

    fn temp_work(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lidarmill-kinds-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn empty_params_give_the_defaults_of_every_kind() {
        assert_eq!(
            spec("georeference", Value::Null),
            Ok(JobSpec::Georeference {
                crs: None,
                format: OutputFormat::Las
            })
        );
        assert_eq!(
            spec("calibrate", json!({})),
            Ok(JobSpec::Calibrate {
                method: Method::Planes,
                estimate: Unknown::BORESIGHT.to_vec(),
                adjust: StripAdjustment::default(),
            })
        );
        assert_eq!(
            spec("report", json!({})),
            Ok(JobSpec::Report { tpu: false })
        );
        assert_eq!(
            spec("process", json!({"format": null})),
            Ok(JobSpec::Process {
                method: Method::Planes,
                estimate: Unknown::BORESIGHT.to_vec(),
                adjust: StripAdjustment::default(),
                format: OutputFormat::Las,
                tpu: false
            })
        );
    }

    #[test]
    fn every_type_name_parses_back_to_its_kind() {
        for t in JOB_TYPES {
            let s = spec(t, Value::Null).unwrap_or_else(|e| panic!("{t}: {e}"));
            assert_eq!(s.type_name(), t);
        }
    }

    #[test]
    fn a_tiff_format_is_a_params_error_naming_format() {
        let m = params_message(spec("georeference", json!({"format": "tiff"})));
        assert_eq!(m, "format: \"tiff\" is not one of las, laz");
        let m = params_message(spec("process", json!({"format": 3})));
        assert_eq!(m, "format: expected a string (las or laz), found a number");
    }

    #[test]
    fn an_unknown_estimate_term_is_a_params_error_naming_estimate() {
        let m = params_message(spec("calibrate", json!({"estimate": ["lever_arm", "rol"]})));
        assert!(
            m.starts_with("estimate: unknown term \"rol\"; known: boresight"),
            "{m}"
        );
        let m = params_message(spec("calibrate", json!({"estimate": ["lever_arm", 2]})));
        assert_eq!(m, "estimate[1]: expected a string, found a number");
    }

    #[test]
    fn an_unknown_job_type_is_a_params_error_naming_type() {
        let m = params_message(spec("classify", json!({})));
        assert_eq!(
            m,
            "type: unknown job type \"classify\"; known: georeference, calibrate, report, process"
        );
    }

    #[test]
    fn calibration_version_is_taken_by_every_kind_as_a_positive_integer() {
        for t in JOB_TYPES {
            assert!(spec(t, json!({"calibration_version": 2})).is_ok(), "{t}");
            let m = params_message(spec(t, json!({"calibration_version": 0})));
            assert!(m.starts_with("calibration_version: "), "{t}: {m}");
            let m = params_message(spec(t, json!({"calibration_version": "2"})));
            assert!(m.starts_with("calibration_version: "), "{t}: {m}");
        }
    }

    #[test]
    fn a_strip_adjustment_is_parsed_for_the_planes_method_and_refused_where_it_has_no_meaning() {
        assert_eq!(
            spec(
                "process",
                json!({"trajectory_model": "spline:20", "fix_lines": [1, 3.0], "control": true,
                       "control_holdout": ["cp1", "cp7"]})
            ),
            Ok(JobSpec::Process {
                method: Method::Planes,
                estimate: Unknown::BORESIGHT.to_vec(),
                adjust: StripAdjustment {
                    model: CorrectionModel::Spline {
                        node_spacing_s: 20.0
                    },
                    fixed_strips: vec![0, 2],
                    control: true,
                    holdout: vec!["cp1".into(), "cp7".into()],
                },
                format: OutputFormat::Las,
                tpu: false,
            })
        );
        for (params, starts) in [
            (
                json!({"trajectory_model": "cubic"}),
                "trajectory_model: \"cubic\"",
            ),
            (json!({"trajectory_model": 3}), "trajectory_model: expected"),
            (
                json!({"fix_lines": [1]}),
                "fix_lines: only with a trajectory_model",
            ),
            (
                json!({"control": true}),
                "control: only with a trajectory_model",
            ),
            (
                json!({"trajectory_model": "linear", "fix_lines": [0]}),
                "fix_lines[0]: expected a line number from 1, found 0",
            ),
            (
                json!({"trajectory_model": "linear", "fix_lines": "1,3"}),
                "fix_lines: expected a list",
            ),
            (
                json!({"trajectory_model": "linear", "control_holdout": ["a"]}),
                "control_holdout: only with control: true",
            ),
            (
                json!({"trajectory_model": "offset", "method": "targets"}),
                "trajectory_model: the strip adjustment is of the planes method",
            ),
        ] {
            let m = params_message(spec("calibrate", params.clone()));
            assert!(m.starts_with(starts), "{params}: {m}");
        }
    }

    #[test]
    fn a_misspelt_parameter_is_refused_by_its_name() {
        let m = params_message(spec("report", json!({"tpus": true})));
        assert_eq!(
            m,
            "tpus: is not a parameter of a report job (known: calibration_version, tpu)"
        );
        let m = params_message(spec("georeference", json!({"method": "planes"})));
        assert!(
            m.starts_with("method: is not a parameter of a georeference job"),
            "{m}"
        );
        let m = params_message(spec("report", json!([true])));
        assert_eq!(m, "params: expected a JSON object, found a list");
    }

    #[test]
    fn estimate_takes_a_list_or_a_comma_separated_string_with_the_boresight_first() {
        let expected = vec![
            Unknown::BoresightRoll,
            Unknown::BoresightPitch,
            Unknown::BoresightHeading,
            Unknown::LeverArmX,
            Unknown::LeverArmY,
            Unknown::RangeOffset,
        ];
        for estimate in [
            json!(["lever_arm_xy", "range_offset"]),
            json!("lever_arm_xy, range_offset"),
            json!(["range_offset", "boresight", "lever_arm_xy"]),
        ] {
            let Ok(JobSpec::Calibrate { estimate: got, .. }) =
                spec("calibrate", json!({ "estimate": estimate }))
            else {
                panic!("{estimate}");
            };
            let mut sorted = got.clone();
            sorted[3..].sort_by_key(|u| u.name());
            assert_eq!(&got[..3], &Unknown::BORESIGHT);
            assert_eq!(sorted, expected, "{estimate}");
        }
    }

    #[test]
    fn the_targets_method_estimates_the_boresight_only() {
        let m = params_message(spec(
            "process",
            json!({"method": "targets", "estimate": ["lever_arm"]}),
        ));
        assert!(m.starts_with("estimate: the targets method"), "{m}");
        assert!(
            spec(
                "calibrate",
                json!({"method": "targets", "estimate": ["boresight"]})
            )
            .is_ok()
        );
        let m = params_message(spec("calibrate", json!({"method": "rigorous"})));
        assert_eq!(m, "method: \"rigorous\" is not one of planes, targets");
    }

    #[test]
    fn crs_takes_auto_an_epsg_string_or_a_bare_code_of_a_known_crs() {
        let crs_of = |v: Value| match spec("georeference", json!({ "crs": v })) {
            Ok(JobSpec::Georeference { crs, .. }) => Ok(crs),
            Err(e) => Err(e),
            Ok(other) => panic!("{other:?}"),
        };
        let utm_50n = Some(CrsSpec::Epsg(EpsgCode(32650)));
        assert_eq!(crs_of(json!("auto")), Ok(Some(CrsSpec::Auto)));
        assert_eq!(crs_of(json!("EPSG:32650")), Ok(utm_50n));
        assert_eq!(crs_of(json!("32650")), Ok(utm_50n));
        assert_eq!(crs_of(json!(32650)), Ok(utm_50n));
        assert_eq!(crs_of(Value::Null), Ok(None));
        let m = params_message(crs_of(json!("EPSG:4326")).map(|_| JobSpec::Report { tpu: false }));
        assert!(m.starts_with("crs: EPSG:4326"), "{m}");
        let m = params_message(crs_of(json!("utm")).map(|_| JobSpec::Report { tpu: false }));
        assert!(m.starts_with("crs: CRS \"utm\""), "{m}");
        let m = params_message(crs_of(json!(-5)).map(|_| JobSpec::Report { tpu: false }));
        assert!(m.starts_with("crs: "), "{m}");
    }

    #[test]
    fn a_tpu_flag_must_be_a_boolean() {
        assert_eq!(
            spec("report", json!({"tpu": true})),
            Ok(JobSpec::Report { tpu: true })
        );
        let m = params_message(spec("report", json!({"tpu": "yes"})));
        assert_eq!(m, "tpu: expected true or false, found a string");
    }

    #[test]
    fn io_errors_are_retryable_and_bad_data_is_not() {
        let io = || std::io::Error::other("disk gone");
        let failed = [
            PipelineError::Io {
                file: "a".into(),
                source: io(),
            },
            PipelineError::Format(FormatError::Io {
                file: "a".into(),
                source: io(),
            }),
            PipelineError::Las(LasError::Io {
                file: "a".into(),
                source: io(),
            }),
            PipelineError::Las(LasError::Las {
                file: "a".into(),
                source: las::Error::Io(io()),
            }),
        ];
        for e in failed {
            let j = JobError::from(e);
            assert!(matches!(j, JobError::Failed(_)) && j.retryable(), "{j:?}");
            assert_eq!(j.to_string(), "a: disk gone");
        }
        let input = [
            PipelineError::Input {
                file: "a".into(),
                message: "no records".into(),
            },
            PipelineError::Calib(CalibError::NoData("none".into())),
            PipelineError::Crs {
                file: "a".into(),
                source: CrsError::Unknown(1),
            },
            PipelineError::Las(LasError::OutOfRange {
                file: "a".into(),
                easting_m: 0.0,
                northing_m: 0.0,
                h_m: 0.0,
            }),
        ];
        for e in input {
            let j = JobError::from(e);
            assert!(matches!(j, JobError::Input(_)) && !j.retryable(), "{j:?}");
        }
        assert_eq!(
            JobError::from(PipelineError::Cancelled),
            JobError::Cancelled
        );
        assert_eq!(
            JobError::from(PipelineError::Calib(CalibError::Stopped { iterations: 3 })),
            JobError::Cancelled
        );
        assert!(!JobError::Params("x: y".into()).retryable());
    }

    #[test]
    fn no_scans_is_an_input_error_that_says_so() {
        let mut i = inputs();
        i.scans.clear();
        i.scan_names.clear();
        let e = run_job(
            &JobSpec::Report { tpu: false },
            &i,
            &temp_work("no-scans"),
            &Recorder::default(),
        );
        assert_eq!(
            e.err(),
            Some(JobError::Input(
                "no scan files: a report job needs the flight's strips".into()
            ))
        );
    }

    #[test]
    fn a_missing_trajectory_is_an_input_error_naming_it() {
        let mut i = inputs();
        i.trajectory = None;
        for spec in [
            JobSpec::Georeference {
                crs: None,
                format: OutputFormat::Laz,
            },
            JobSpec::Process {
                method: Method::Planes,
                estimate: Unknown::BORESIGHT.to_vec(),
                adjust: StripAdjustment::default(),
                format: OutputFormat::Las,
                tpu: false,
            },
        ] {
            let work = temp_work("no-trajectory");
            let e = run_job(&spec, &i, &work, &Recorder::default());
            let message = format!(
                "no trajectory (SBET): a {} job needs the flight's trajectory",
                spec.type_name()
            );
            assert_eq!(e.err(), Some(JobError::Input(message)));
            assert!(
                !work.exists(),
                "nothing is written before the inputs are checked"
            );
        }
    }

    #[test]
    fn the_targets_method_without_targets_is_an_input_error_naming_them() {
        let spec = JobSpec::Calibrate {
            method: Method::Targets,
            estimate: Unknown::BORESIGHT.to_vec(),
            adjust: StripAdjustment::default(),
        };
        let e = run_job(
            &spec,
            &inputs(),
            &temp_work("no-targets"),
            &Recorder::default(),
        );
        let Some(JobError::Input(m)) = e.err() else {
            panic!("not an input error");
        };
        assert!(
            m.starts_with("no calibration targets (targets.geojson)"),
            "{m}"
        );
    }

    #[test]
    fn a_job_cancelled_before_it_starts_does_nothing() {
        let work = temp_work("cancelled-first");
        let control = Recorder {
            cancel: true,
            ..Recorder::default()
        };
        let e = run_job(&JobSpec::Report { tpu: true }, &inputs(), &work, &control);
        assert_eq!(e.err(), Some(JobError::Cancelled));
        assert!(!work.exists());
        assert!(control.calls.lock().map(|c| c.is_empty()).unwrap_or(false));
    }

    #[test]
    fn messages_name_inputs_by_upload_name_and_outputs_relative_to_the_work_folder() {
        let i = inputs();
        let labels = Labels::new(&i, Path::new("/work/job-7"));
        // the longer of two paths sharing a prefix is replaced whole
        assert_eq!(
            labels.text("/store/f1/a81c7: record 3: time goes back; /store/f1/a81c: fine"),
            "south.lmr: record 3: time goes back; north.lmr: fine"
        );
        assert_eq!(
            labels.text("/store/f1/0e2d: no records; /work/job-7/georeference/1.las: full"),
            "trajectory (SBET): no records; georeference/1.las: full"
        );
        let e = JobError::Input("/store/f1/a81c: bad magic".into()).map_message(|m| labels.text(m));
        assert_eq!(e, JobError::Input("north.lmr: bad magic".into()));
    }

    #[test]
    fn progress_is_mapped_into_the_stage_and_never_goes_back() {
        let control = Recorder::default();
        let mut meter = Meter::new(&control, "georeferencing", [0.35, 0.7]);
        meter.set_total(200);
        for done in [0, 100, 50, 200, 260] {
            meter.advance(done);
        }
        meter.at(f64::NAN);
        let calls = control.calls.lock().map(|c| c.clone()).unwrap_or_default();
        let fractions: Vec<f64> = calls.iter().map(|c| c.1).collect();
        let expected = [0.35, 0.525, 0.525, 0.7, 0.7, 0.7];
        assert_eq!(fractions.len(), expected.len());
        for (f, e) in fractions.iter().zip(expected) {
            assert!((f - e).abs() < 1e-12, "{fractions:?}");
        }
        assert!(calls.iter().all(|c| c.0 == "georeferencing"));
        assert!(!meter.cancelled());
    }

    #[test]
    fn artifact_names_stay_unique_and_carry_their_content_type() {
        let mut a = Artifacts::default();
        assert_eq!(
            a.add(Path::new("/w/georeference/1.las"), "point_cloud"),
            "1.las"
        );
        assert_eq!(
            a.add(Path::new("/w/report/1.las"), "point_cloud"),
            "1_2.las"
        );
        assert_eq!(
            a.add(Path::new("/w/report/1.las"), "point_cloud"),
            "1_3.las"
        );
        assert_eq!(a.add(Path::new("/w/x/2.LAZ"), "point_cloud"), "2.LAZ");
        assert_eq!(
            a.add(Path::new("/w/report/report.html"), "report"),
            "report.html"
        );
        let types: Vec<&str> = a.files.iter().map(|f| f.content_type.as_str()).collect();
        assert_eq!(
            types,
            [
                "application/vnd.las",
                "application/vnd.las",
                "application/vnd.las",
                "application/vnd.laszip",
                "text/html"
            ]
        );
        assert_eq!(a.files[1].path, Path::new("/w/report/1.las"));
        assert_eq!(content_type("separation_1_2.png"), "image/png");
        assert_eq!(content_type("georef.json"), "application/json");
    }

    #[test]
    fn a_completed_set_applied_to_the_sensor_gives_the_values_it_was_estimated_with() {
        let raw = sensor();
        // the operator's set overrides the scan terms; the estimate leaves them out
        let mut operator = raw.clone();
        operator.scan_angle_scale = 1.0;
        operator.scan_angle_offset_deg = 0.0;
        operator.time_offset_s = 0.0;
        let estimate = calibration_set();
        assert_ne!(estimate.apply_to(&raw).scan_angle_scale, 1.0);
        let complete = complete_set(estimate.clone(), &operator);
        let mut expected = operator.clone();
        expected.boresight_deg = estimate.boresight_deg.clone();
        assert_eq!(complete.apply_to(&raw), expected);
        assert_eq!(complete.boresight_deg, estimate.boresight_deg);
    }
}
