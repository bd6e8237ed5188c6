//! The `calibrate` kind: a new calibration set estimated from the operator's, written as
//! `calibrate/calibration.json` with every scan and time term, so that it applies alone. With
//! a strip adjustment ([`StripAdjustment`]) the lines' trajectory corrections are estimated
//! with it: `calibration.json` holds them (`trajectory_corrections`), the corrected SBETs and
//! the corrections table are artifacts, and the set stored for the sensor leaves them out
//! (they belong to the flight, not to the sensor).

use super::{Artifacts, Job, JobError, Meter, StripAdjustment, WHOLE_JOB};
use crate::calib::CalibResult;
use crate::calib::Unknown;
use crate::calib::strip_corrections::{
    COMPONENTS, CorrectionModel, CorrectionOptions, is_significant,
};
use crate::formats::calibration::CalibrationFile;
use crate::formats::sensor::SensorConfig;
use crate::pipeline::calibrate::{
    AdjustOptions, CalibrateOutcome, CalibrateRequest, CorrectedTrajectories,
    DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate, write_calibration,
    write_corrected_trajectories,
};
use serde_json::{Map, Value, json};

/// What the calibrating stage gives the stages after it.
pub(super) struct Calibrated {
    /// The new set, as stored for the sensor.
    pub set: CalibrationFile,
    /// The stage's summary (the job's `result`, or its `calibration`).
    pub summary: Value,
    /// The corrected SBETs and the corrections table of a strip adjustment.
    pub corrected: Option<CorrectedTrajectories>,
}

/// Share of the calibrating stage given to reading the strips.
const CALIBRATE_READ_SHARE: f64 = 0.3;
/// Iterations after which half of the calibrating stage's remaining share is reported done.
const ITERATION_HALF_LIFE: f64 = 10.0;

impl Job<'_> {
    /// The `calibrate` job: the new set and its summary.
    pub(super) fn calibrate_job(
        &self,
        method: Method,
        estimate: &[Unknown],
        adjust: &StripAdjustment,
        artifacts: &mut Artifacts,
    ) -> Result<(CalibrationFile, Value), JobError> {
        let c = self.calibrate(
            method,
            estimate,
            adjust,
            &self.operator(),
            WHOLE_JOB,
            artifacts,
        )?;
        Ok((c.set, c.summary))
    }

    /// Estimates a new set from `operator`; writes `calibrate/calibration.json` and, with a
    /// strip adjustment, `trajectory_corrected.sbet`, `trajectory_line_<strip>.sbet` and
    /// `trajectory_corrections.csv`.
    pub(super) fn calibrate(
        &self,
        method: Method,
        estimate: &[Unknown],
        adjust: &StripAdjustment,
        operator: &SensorConfig,
        [from, to]: [f64; 2],
        artifacts: &mut Artifacts,
    ) -> Result<Calibrated, JobError> {
        if method == Method::Targets && self.inputs.targets.is_none() {
            return Err(JobError::Input(
                "no calibration targets (targets.geojson): the targets method needs them".into(),
            ));
        }
        let req = CalibrateRequest {
            sensor: operator.clone(),
            trajectory_path: self.trajectory()?,
            targets_path: self.inputs.targets.clone(),
            method,
            unknowns: estimate.to_vec(),
            scans: self.inputs.scans.clone(),
            max_measurements: DEFAULT_MAX_MEASUREMENTS,
            adjustment: self.adjust_options(adjust)?,
            inputs: self.scan_options(),
        };
        let middle = from + CALIBRATE_READ_SHARE * (to - from);
        let mut reading = Meter::new(self.control, "calibrating", [from, middle]);
        let mut iterating = Meter::new(self.control, "calibrating", [middle, to]);
        reading.at(0.0);
        let mut iterations = 0u32;
        let outcome = run_calibrate(&req, &mut reading, &mut |_| {
            iterations += 1;
            iterating.at(1.0 - 0.5f64.powf(f64::from(iterations) / ITERATION_HALF_LIFE));
        })?;
        let mut set = complete_set(outcome.file.clone(), operator);
        // the run time is not part of the set, whose bytes repeat (module docs of `kinds`)
        set.extra.remove("timings_s");
        let dir = self.stage_dir("calibrate")?;
        let path = dir.join("calibration.json");
        write_calibration(&path, &set)?;
        artifacts.add(&path, "calibration");
        let corrected = if adjust.model == CorrectionModel::None {
            None
        } else {
            let written = write_corrected_trajectories(
                &req.trajectory_path,
                self.inputs.trajectory_text.as_ref(),
                &outcome.result,
                &outcome.frame,
                &dir,
            )?;
            artifacts.add(&written.flight, "trajectory");
            for line in &written.lines {
                artifacts.add(line, "trajectory_line");
            }
            artifacts.add(&written.table, "trajectory_corrections");
            Some(written)
        };
        // the corrections are the flight's; the sensor's history keeps the calibration
        set.extra.remove("trajectory_corrections");
        iterating.at(1.0);
        tracing::info!(
            stage = "calibrating",
            iterations,
            measurements = outcome.measurements,
            seconds = outcome.total_s,
            "calibration set estimated"
        );
        let summary = calibration_summary(&set, &outcome);
        Ok(Calibrated {
            set,
            summary,
            corrected,
        })
    }

    /// The calibration's strip adjustment: the model and fixed lines of the params, the
    /// a-priori sigmas of the flight's SMRMSG/POQ (the defaults without one), the flight's
    /// check points as control in the flight's CRS.
    fn adjust_options(&self, adjust: &StripAdjustment) -> Result<AdjustOptions, JobError> {
        let n = self.inputs.scans.len();
        if let Some(k) = adjust.fixed_strips.iter().find(|k| **k >= n) {
            return Err(JobError::Params(format!(
                "fix_lines: line {} of a flight of {n} scan files",
                k + 1
            )));
        }
        let control_path = match (adjust.control, &self.inputs.checkpoints) {
            (false, _) => None,
            (true, Some(p)) => Some(p.clone()),
            (true, None) => {
                return Err(JobError::Input(
                    "no check points (checkpoints.csv): control needs them".into(),
                ));
            }
        };
        Ok(AdjustOptions {
            trajectory: CorrectionOptions {
                model: adjust.model,
                fixed_strips: adjust.fixed_strips.clone(),
                ..CorrectionOptions::default()
            },
            smrmsg_path: (adjust.model != CorrectionModel::None)
                .then(|| self.inputs.trajectory_accuracy.clone())
                .flatten(),
            control_path,
            holdout_ids: adjust.holdout.clone(),
            crs: self.flight_crs()?,
            ..AdjustOptions::default()
        })
    }
}

/// `set` with every scan and time term written, so that applying it to the sensor's
/// configuration gives exactly the values it was estimated with, whatever the configuration
/// holds.
pub(super) fn complete_set(mut set: CalibrationFile, operator: &SensorConfig) -> CalibrationFile {
    set.lever_arm_m.get_or_insert(operator.lever_arm_m);
    set.range_offset_m.get_or_insert(operator.range_offset_m);
    set.scan_angle_scale
        .get_or_insert(operator.scan_angle_scale);
    set.scan_angle_offset_deg
        .get_or_insert(operator.scan_angle_offset_deg);
    set.time_offset_s.get_or_insert(operator.time_offset_s);
    set
}

fn calibration_summary(set: &CalibrationFile, outcome: &CalibrateOutcome) -> Value {
    let compact = CalibrationFile {
        correlation: None,
        extra: Map::new(),
        ..set.clone()
    };
    let mut out = match serde_json::to_value(&compact) {
        Ok(Value::Object(m)) => m,
        _ => Map::new(),
    };
    let r = &outcome.result;
    out.insert(
        "estimated".into(),
        json!(r.unknowns.iter().map(|u| u.name()).collect::<Vec<_>>()),
    );
    let sigmas: Map<String, Value> = r
        .unknowns
        .iter()
        .zip(&r.sigmas)
        .map(|(u, s)| (u.name().to_string(), json!(s * u.report_factor())))
        .collect();
    out.insert("sigmas".into(), Value::Object(sigmas));
    out.insert("patches".into(), json!(r.patches));
    out.insert("measurements".into(), json!(outcome.measurements));
    out.insert("warnings".into(), json!(r.warnings));
    if r.trajectory_model != CorrectionModel::None {
        out.insert("trajectory_corrections".into(), corrections_summary(r));
    }
    out.insert("seconds".into(), json!(outcome.total_s));
    Value::Object(out)
}

/// The strip adjustment in a few words: per line whether it was fixed and which of its terms
/// are significant (`"du_m offset"`, `"dheading_deg drift/min"`, `"droll_deg node 3"`).
fn corrections_summary(r: &CalibResult) -> Value {
    let lines: Vec<Value> = r
        .trajectory_corrections
        .iter()
        .map(|l| {
            let mut significant = Vec::new();
            for (k, (c, s)) in l.coefficients.iter().zip(&l.sigmas).enumerate() {
                let which = match (l.model, k) {
                    (CorrectionModel::Offset | CorrectionModel::Linear, 0) => "offset".to_string(),
                    (CorrectionModel::Linear, 1) => "drift/min".to_string(),
                    _ => format!("node {}", k + 1),
                };
                for (i, name) in COMPONENTS.iter().enumerate() {
                    if is_significant(c[i], Some(s[i])) {
                        significant.push(format!("{name} {which}"));
                    }
                }
            }
            json!({"line": l.name, "fixed": l.fixed, "significant": significant})
        })
        .collect();
    json!({
        "model": r.trajectory_model.label(),
        "control_points": r.control_patches,
        "lines": lines,
    })
}
