//! The `process` kind: calibrate, georeference with the new set, and report the new set
//! against the operator's, each stage taking its share of the job's progress. After a strip
//! adjustment the georeference and the report's "after" use the corrected SBET, and the
//! report's check points are those not used as control.

use super::{Artifacts, Job, JobError, JobInputs, StripAdjustment};
use crate::calib::Unknown;
use crate::formats::calibration::CalibrationFile;
use crate::formats::checkpoints::parse_checkpoints_csv;
use crate::pipeline::calibrate::Method;
use crate::pipeline::georef::OutputFormat;
use crate::pipeline::georef::write_atomically;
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
        adjust: &StripAdjustment,
        format: OutputFormat,
        tpu: bool,
        artifacts: &mut Artifacts,
    ) -> Result<(CalibrationFile, Value), JobError> {
        let crs = self.flight_crs()?;
        let operator = self.operator();
        let calibrated = self.calibrate(
            method,
            estimate,
            adjust,
            &operator,
            PROCESS_CALIBRATE,
            artifacts,
        )?;
        let (set, calibration) = (calibrated.set, calibrated.summary);
        self.check_cancelled()?;
        let inputs = self.checks_without_control(adjust)?;
        let job = Job {
            inputs: &inputs,
            corrected: calibrated.corrected.as_ref(),
            ..*self
        };
        let new_label = "the new calibration (calibration.json)";
        let georeference = job.georeference(
            &operator,
            &set,
            new_label,
            crs,
            format,
            PROCESS_GEOREFERENCE,
            artifacts,
        )?;
        self.check_cancelled()?;
        let report = job.report(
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

    /// The inputs with the check points that were not control, written as
    /// `calibrate/checkpoints_holdout.csv` (none when every one was).
    fn checks_without_control(&self, adjust: &StripAdjustment) -> Result<JobInputs, JobError> {
        let mut inputs = self.inputs.clone();
        let Some(path) = inputs.checkpoints.as_ref().filter(|_| adjust.control) else {
            return Ok(inputs);
        };
        let io = |source| {
            JobError::from(crate::pipeline::PipelineError::Io {
                file: path.display().to_string(),
                source,
            })
        };
        let text = crate::blobs::input::read_to_string(path, u64::MAX).map_err(io)?;
        let points = parse_checkpoints_csv(&path.display().to_string(), &text)
            .map_err(crate::pipeline::PipelineError::from)?;
        let mut csv = String::from("id,x,y,z\n");
        let mut kept = 0;
        for p in points.iter().filter(|p| adjust.holdout.contains(&p.id)) {
            csv.push_str(&format!("{},{},{},{}\n", p.id, p.x_m, p.y_m, p.z_m));
            kept += 1;
        }
        if kept == 0 {
            inputs.checkpoints = None;
            return Ok(inputs);
        }
        let out = self.stage_dir("calibrate")?.join("checkpoints_holdout.csv");
        write_atomically(&out, csv.as_bytes())?;
        inputs.checkpoints = Some(out);
        Ok(inputs)
    }
}
