//! The `process` kind: calibrate, georeference with the new set, and report the new set
//! against the operator's, each stage taking its share of the job's progress.

use super::{Artifacts, Job, JobError};
use crate::calib::Unknown;
use crate::formats::calibration::CalibrationFile;
use crate::pipeline::calibrate::Method;
use crate::pipeline::georef::OutputFormat;
use serde_json::{Value, json};

/// The process job's stages, as fractions of the whole job.
const PROCESS_CALIBRATE: [f64; 2] = [0.0, 0.35];
const PROCESS_GEOREFERENCE: [f64; 2] = [0.35, 0.7];
const PROCESS_REPORT: [f64; 2] = [0.7, 1.0];

impl Job<'_> {
    /// The `process` job: the new set and the three stages' summaries.
    pub(super) fn process_job(
        &self,
        method: Method,
        estimate: &[Unknown],
        format: OutputFormat,
        tpu: bool,
        artifacts: &mut Artifacts,
    ) -> Result<(CalibrationFile, Value), JobError> {
        let crs = self.flight_crs()?;
        let operator = self.operator();
        let (set, calibration) =
            self.calibrate(method, estimate, &operator, PROCESS_CALIBRATE, artifacts)?;
        self.check_cancelled()?;
        let new_label = "the new calibration (calibration.json)";
        let georeference = self.georeference(
            &operator,
            &set,
            new_label,
            crs,
            format,
            PROCESS_GEOREFERENCE,
            artifacts,
        )?;
        self.check_cancelled()?;
        let report = self.report(
            &operator,
            Some((&set, new_label)),
            tpu,
            crs,
            PROCESS_REPORT,
            artifacts,
        )?;
        let result = json!({
            "calibration": calibration,
            "georeference": georeference,
            "report": report,
        });
        Ok((set, result))
    }
}
