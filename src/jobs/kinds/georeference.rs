//! The `georeference` kind: every strip to LAS/LAZ with the job's calibration set, in the
//! params' CRS or the flight's, and `georeference/georef.json`. The job runs split by line
//! (`crate::store::Store::split_job`): each line's task makes its strip's file and report
//! ([`Job::georeference_line_job`]), and the job joins the reports into `georef.json`
//! ([`Job::join_georeference`]), the same files as one run of the whole makes.

use super::{Artifacts, Job, JobError, Meter, WHOLE_JOB, artifact_label, write_json};
use crate::formats::calibration::CalibrationFile;
use crate::formats::las::LasFlavor;
use crate::formats::sensor::SensorConfig;
use crate::geodesy::crs::CrsSpec;
use crate::pipeline::georef::{
    DEFAULT_CHUNK_PULSES, GeorefReport, GeorefRequest, OutputFormat, run_georef, run_georef_line,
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
        let req = self.georef_request(sensor, calibration, crs, format)?;
        let mut meter = Meter::new(self.control, "georeferencing", range);
        meter.at(0.0);
        let mut report = run_georef(&req, &mut meter)?;
        self.label(&mut report, 0, calibration_label, artifacts);
        let summary = self.write_georef_json(&req.out_dir, &report, artifacts)?;
        meter.at(1.0);
        Ok(summary)
    }

    /// One line of the `georeference` job (`line` from 0), as the whole job makes it: its
    /// LAS/LAZ file, and its report (with the run times) for [`Job::join_georeference`].
    pub(super) fn georeference_line_job(
        &self,
        crs: Option<CrsSpec>,
        format: OutputFormat,
        line: usize,
        artifacts: &mut Artifacts,
    ) -> Result<Value, JobError> {
        let crs = match crs {
            Some(c) => c,
            None => self.flight_crs()?,
        };
        let req =
            self.georef_request(&self.inputs.sensor, &self.inputs.calibration, crs, format)?;
        let mut meter = Meter::new(self.control, "georeferencing", WHOLE_JOB);
        meter.at(0.0);
        let mut report = run_georef_line(&req, line, &mut meter)?;
        self.label(&mut report, line, &self.version_label(), artifacts);
        meter.at(1.0);
        serde_json::to_value(&report)
            .map_err(|e| JobError::Failed(format!("line {}: its report: {e}", line + 1)))
    }

    /// The `georeference` job's `georef.json` and result from its lines' reports, in line
    /// order: the same as the whole job's.
    pub(super) fn join_georeference(
        &self,
        lines: &[Value],
        artifacts: &mut Artifacts,
    ) -> Result<Value, JobError> {
        let mut parsed = Vec::with_capacity(lines.len());
        for (k, v) in lines.iter().enumerate() {
            let r: GeorefReport = serde_json::from_value(v.clone())
                .map_err(|e| JobError::Failed(format!("line {}: its stored report: {e}", k + 1)))?;
            parsed.push(r);
        }
        let report =
            GeorefReport::join(parsed).ok_or_else(|| JobError::Input("no lines to join".into()))?;
        let dir = self.stage_dir("georeference")?;
        self.write_georef_json(&dir, &report, artifacts)
    }

    /// The request that georeferences the flight's strips with `calibration` on `sensor`
    /// into `georeference/`.
    fn georef_request(
        &self,
        sensor: &SensorConfig,
        calibration: &CalibrationFile,
        crs: CrsSpec,
        format: OutputFormat,
    ) -> Result<GeorefRequest, JobError> {
        Ok(GeorefRequest {
            sensor: sensor.clone(),
            calibration: Some(calibration.clone()),
            trajectory_path: self.trajectory()?,
            corrected_trajectory_path: self.corrected.map(|c| c.flight.clone()),
            crs,
            format,
            flavor: LasFlavor::Las14Format6,
            out_dir: self.stage_dir("georeference")?,
            scans: self.inputs.scans.clone(),
            chunk_pulses: DEFAULT_CHUNK_PULSES,
            inputs: self.scan_options(),
        })
    }

    /// Names the report's strips (from line `first` on) by their artifacts and uploads, its
    /// trajectories by their roles and artifacts, its calibration by `calibration_label`.
    fn label(
        &self,
        report: &mut GeorefReport,
        first: usize,
        calibration_label: &str,
        artifacts: &mut Artifacts,
    ) {
        for (strip, name) in report
            .strips
            .iter_mut()
            .zip(self.inputs.scan_names.iter().skip(first))
        {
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
    }

    /// Writes `georef.json` into `dir`; the job's summary of the report.
    fn write_georef_json(
        &self,
        dir: &Path,
        report: &GeorefReport,
        artifacts: &mut Artifacts,
    ) -> Result<Value, JobError> {
        let json_path = dir.join("georef.json");
        write_json(&json_path, report)?;
        artifacts.add(&json_path, "summary");
        tracing::info!(
            stage = "georeferencing",
            strips = report.strips.len(),
            pulses_read = report.pulses_read,
            points_written = report.points_written,
            seconds = report.seconds,
            "strips georeferenced"
        );
        Ok(georeference_summary(report, &self.inputs.scan_names))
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
