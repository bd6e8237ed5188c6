//! The `report` kind: the accuracy report of the job's calibration set (against the sensor's
//! own values when the set changes them), `report/report.json`, `report.html` and the plots.

use super::{Artifacts, Job, JobError, Meter, WHOLE_JOB, artifact_label, write_json};
use crate::formats::calibration::CalibrationFile;
use crate::formats::sensor::SensorConfig;
use crate::geodesy::crs::CrsSpec;
use crate::pipeline::PipelineError;
use crate::pipeline::georef::{DEFAULT_CHUNK_PULSES, write_atomically};
use crate::pipeline::report::{ReportOptions, ReportRequest, run_report};
use crate::report::Report;
use crate::report::interswath::LimitVerdict;
use crate::report::render::html::render_html;
use serde_json::{Value, json};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

impl Job<'_> {
    /// The `report` job: the sensor's own values are the "before" unless the set changes
    /// nothing.
    pub(super) fn report_job(
        &self,
        tpu: bool,
        artifacts: &mut Artifacts,
    ) -> Result<Value, JobError> {
        let inputs = self.inputs;
        let crs = self.flight_crs()?;
        let version_label = self.version_label();
        let after = (self.operator() != inputs.sensor)
            .then_some((&inputs.calibration, version_label.as_str()));
        self.report(&inputs.sensor, after, tpu, crs, WHOLE_JOB, artifacts)
    }

    /// The report of `after` (or of `before` alone) on `before`; writes `report/`.
    pub(super) fn report(
        &self,
        before: &SensorConfig,
        after: Option<(&CalibrationFile, &str)>,
        tpu: bool,
        crs: CrsSpec,
        range: [f64; 2],
        artifacts: &mut Artifacts,
    ) -> Result<Value, JobError> {
        let dir = self.stage_dir("report")?;
        let inputs = self.inputs;
        let req = ReportRequest {
            sensor: before.clone(),
            // names only: the report shows them, nothing reads them
            sensor_path: PathBuf::from("sensor.json"),
            calibration: after.map(|(c, label)| (c.clone(), PathBuf::from(label))),
            trajectory_path: self.trajectory()?,
            corrected_trajectory_path: self.corrected.map(|c| c.flight.clone()),
            trajectory_corrections_path: self.corrected.map(|c| c.table.clone()),
            smrmsg_path: inputs.trajectory_accuracy.clone(),
            checkpoints_path: inputs.checkpoints.clone(),
            targets_path: inputs.targets.clone(),
            base_path: inputs.gnss_base.clone(),
            tpu_las: tpu,
            crs,
            out_dir: dir.clone(),
            scans: inputs.scans.clone(),
            chunk_pulses: DEFAULT_CHUNK_PULSES,
            options: ReportOptions::default(),
            inputs: self.scan_options(),
        };
        let mut meter = Meter::new(self.control, "reporting", range);
        meter.at(0.0);
        let mut report = run_report(&req, &mut meter)?;

        let json_path = dir.join("report.json");
        let html_path = dir.join("report.html");
        artifacts.add(&json_path, "report");
        artifacts.add(&html_path, "report");
        let mut pngs = HashMap::new();
        for plot in &report.plots {
            let path = dir.join(&plot.file);
            let bytes = std::fs::read(&path).map_err(|source| PipelineError::Io {
                file: path.display().to_string(),
                source,
            })?;
            pngs.insert(plot.file.clone(), bytes);
            artifacts.add(&path, "plot");
        }
        let tpu_names: Vec<String> = report
            .tpu
            .las_files
            .iter()
            .map(|f| artifacts.add(Path::new(f), "point_cloud"))
            .collect();
        self.relabel_report(&mut report, tpu_names);
        write_json(&json_path, &report)?;
        // the page without its run time, as report.json (the module docs of `kinds`); the
        // result keeps it
        let seconds = std::mem::take(&mut report.seconds);
        write_atomically(&html_path, render_html(&report, &pngs).as_bytes())?;
        report.seconds = seconds;
        meter.at(1.0);
        tracing::info!(
            stage = "reporting",
            strips = report.flight.strips.len(),
            points = report.flight.points,
            "accuracy report written"
        );
        Ok(report_summary(&report))
    }

    /// The report's file paths as upload names, roles and artifact names.
    fn relabel_report(&self, r: &mut Report, tpu_names: Vec<String>) {
        let text = |s: &str| self.labels.text(s);
        let inputs = &mut r.inputs;
        inputs.trajectory = text(&inputs.trajectory);
        inputs.corrected_trajectory = inputs
            .corrected_trajectory
            .take()
            .map(|f| artifact_label(&f));
        if let Some(c) = r.trajectory_corrections.as_mut() {
            c.file = artifact_label(&c.file);
        }
        for file in [
            &mut inputs.smrmsg,
            &mut inputs.checkpoints,
            &mut inputs.targets,
            &mut inputs.base,
        ]
        .into_iter()
        .flatten()
        {
            *file = text(file);
        }
        inputs.scans = self.inputs.scan_names.clone();
        for (row, name) in r.flight.strips.iter_mut().zip(&self.inputs.scan_names) {
            row.file = name.clone();
        }
        r.flight.trajectory.file = text(&r.flight.trajectory.file);
        r.tpu.las_files = tpu_names;
        if let Some(b) = r.base.as_mut() {
            b.file = text(&b.file);
        }
        for w in r.warnings.iter_mut() {
            *w = text(w);
        }
    }
}

fn verdicts(v: &[LimitVerdict]) -> Value {
    json!(
        v.iter()
            .map(|v| json!({
                "quality_level": v.quality_level,
                "limit_m": v.limit_m,
                "passes": v.passes,
            }))
            .collect::<Vec<_>>()
    )
}

fn report_summary(r: &Report) -> Value {
    let a = &r.accuracy;
    let checkpoints = a.checkpoints.as_ref().map(|c| {
        json!({
            "check_points": c.check_points,
            "used": c.used,
            "rmse_z_m": c.rmse_z_m,
            "rmse_z_before_m": r
                .before
                .as_ref()
                .and_then(|b| b.checkpoints.as_ref())
                .map(|b| b.rmse_z_m),
            "nva_95_m": c.nva_95_m,
            "usgs_lbs_nva": verdicts(&c.usgs_lbs_nva),
            "asprs_2023_accuracy_class_cm": c.asprs_2023.accuracy_class_cm,
            "enough_check_points": c.asprs_2023.enough_check_points,
        })
    });
    let base = r.base.as_ref().map(|b| {
        json!({
            "marker": b.header.marker_name,
            "epochs": b.epochs,
            "epochs_expected": b.epochs_expected,
            "epochs_missing": b.epochs_missing,
            "satellites_min": b.satellites_min,
            "covered": b.coverage.as_ref().map(|c| c.covered),
            "baseline_max_m": b.baseline.as_ref().map(|x| x.max_m),
            "baseline_within_limit": b.baseline.as_ref().map(|x| x.within_limit),
            "warnings": b.warnings,
        })
    });
    let t = &r.tpu;
    json!({
        "crs": r.crs,
        "strips": r.flight.strips.len(),
        "pulses": r.flight.pulses,
        "points": r.flight.points,
        "calibration_source": a.source,
        "interswath_rmsdz_m": {
            "before": r.before.as_ref().map(|b| b.interswath.overall.rms_m),
            "after": a.interswath.overall.rms_m,
        },
        "interswath_cells": a.interswath.overall.count,
        "usgs_lbs_interswath": verdicts(&a.interswath.usgs_lbs),
        "checkpoints": checkpoints,
        "tpu": {
            "points": t.points,
            "rms_horizontal_m": t.rms_horizontal_m,
            "rms_vertical_m": t.rms_vertical_m,
            "max_horizontal_m": t.max_horizontal_m,
            "max_vertical_m": t.max_vertical_m,
        },
        "base": base,
        "comparison": r.calibration.as_ref().map_or(&[][..], |c| c.comparison.as_slice()),
        "warnings": r.warnings,
    })
}
