//! The `georeference` kind: every strip to LAS/LAZ with the job's calibration set, in the
//! params' CRS or the flight's, and `georeference/georef.json`.

use super::{Artifacts, Job, JobError, Meter, WHOLE_JOB, artifact_label, write_json};
use crate::formats::calibration::CalibrationFile;
use crate::formats::las::LasFlavor;
use crate::formats::sensor::SensorConfig;
use crate::geodesy::crs::CrsSpec;
use crate::pipeline::georef::{
    DEFAULT_CHUNK_PULSES, GeorefReport, GeorefRequest, OutputFormat, run_georef,
};
use serde_json::{Value, json};
use std::path::Path;

impl Job<'_> {
    /// The `georeference` job: the operator's calibration on the sensor, `crs` or the flight's.
    pub(super) fn georeference_job(
        &self,
        crs: Option<CrsSpec>,
        format: OutputFormat,
        artifacts: &mut Artifacts,
    ) -> Result<Value, JobError> {
        let crs = match crs {
            Some(c) => c,
            None => self.flight_crs()?,
        };
        self.georeference(
            &self.inputs.sensor,
            &self.inputs.calibration,
            &self.version_label(),
            crs,
            format,
            WHOLE_JOB,
            artifacts,
        )
    }

    /// Georeferences every strip with `calibration` on `sensor`; writes `georeference/`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn georeference(
        &self,
        sensor: &SensorConfig,
        calibration: &CalibrationFile,
        calibration_label: &str,
        crs: CrsSpec,
        format: OutputFormat,
        range: [f64; 2],
        artifacts: &mut Artifacts,
    ) -> Result<Value, JobError> {
        let dir = self.stage_dir("georeference")?;
        let req = GeorefRequest {
            sensor: sensor.clone(),
            calibration: Some(calibration.clone()),
            trajectory_path: self.trajectory()?,
            corrected_trajectory_path: self.corrected.map(|c| c.flight.clone()),
            crs,
            format,
            flavor: LasFlavor::Las14Format6,
            out_dir: dir.clone(),
            scans: self.inputs.scans.clone(),
            chunk_pulses: DEFAULT_CHUNK_PULSES,
            inputs: self.scan_options(),
        };
        let mut meter = Meter::new(self.control, "georeferencing", range);
        meter.at(0.0);
        let mut report = run_georef(&req, &mut meter)?;
        for (strip, name) in report.strips.iter_mut().zip(&self.inputs.scan_names) {
            strip.output = artifacts.add(Path::new(&strip.output), "point_cloud");
            strip.input = name.clone();
        }
        report.trajectory.file = self.labels.text(&report.trajectory.file);
        // by its artifact's name
        report.corrected_trajectory = report
            .corrected_trajectory
            .take()
            .map(|f| artifact_label(&f));
        report.calibration_source = calibration_label.to_string();
        let json_path = dir.join("georef.json");
        write_json(&json_path, &report)?;
        artifacts.add(&json_path, "summary");
        meter.at(1.0);
        tracing::info!(
            stage = "georeferencing",
            strips = report.strips.len(),
            pulses_read = report.pulses_read,
            points_written = report.points_written,
            seconds = report.seconds,
            "strips georeferenced"
        );
        Ok(georeference_summary(&report, &self.inputs.scan_names))
    }
}

fn georeference_summary(r: &GeorefReport, scan_names: &[String]) -> Value {
    let strips: Vec<Value> = r
        .strips
        .iter()
        .zip(scan_names)
        .map(|(s, name)| {
            json!({
                "name": name,
                "strip": s.strip,
                "output": s.output,
                "pulses_read": s.pulses_read,
                "points_written": s.points_written,
                "skipped": s.pulses_skipped,
                "skipped_total": s.pulses_skipped.total(),
            })
        })
        .collect();
    json!({
        "crs": r.crs,
        "crs_name": r.crs_name,
        "format": r.format,
        "calibration_source": r.calibration_source,
        "corrected_trajectory": r.corrected_trajectory,
        "pulses_read": r.pulses_read,
        "points_written": r.points_written,
        "seconds": r.seconds,
        "strips": strips,
    })
}
