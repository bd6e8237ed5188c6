//! The `calibrate` kind: a new calibration set estimated from the operator's, written as
//! `calibrate/calibration.json` with every scan and time term, so that it applies alone.

use super::{Artifacts, Job, JobError, Meter, WHOLE_JOB};
use crate::calib::Unknown;
use crate::formats::calibration::CalibrationFile;
use crate::formats::sensor::SensorConfig;
use crate::pipeline::calibrate::{
    CalibrateOutcome, CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate,
    write_calibration,
};
use serde_json::{Map, Value, json};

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
        artifacts: &mut Artifacts,
    ) -> Result<(CalibrationFile, Value), JobError> {
        self.calibrate(method, estimate, &self.operator(), WHOLE_JOB, artifacts)
    }

    /// Estimates a new set from `operator`; writes `calibrate/calibration.json`.
    pub(super) fn calibrate(
        &self,
        method: Method,
        estimate: &[Unknown],
        operator: &SensorConfig,
        [from, to]: [f64; 2],
        artifacts: &mut Artifacts,
    ) -> Result<(CalibrationFile, Value), JobError> {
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
            adjustment: Default::default(),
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
        let path = self.stage_dir("calibrate")?.join("calibration.json");
        write_calibration(&path, &set)?;
        artifacts.add(&path, "calibration");
        iterating.at(1.0);
        tracing::info!(
            stage = "calibrating",
            iterations,
            measurements = outcome.measurements,
            seconds = outcome.total_s,
            "calibration set estimated"
        );
        let summary = calibration_summary(&set, &outcome);
        Ok((set, summary))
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
    out.insert("seconds".into(), json!(outcome.total_s));
    Value::Object(out)
}
