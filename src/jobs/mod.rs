//! Jobs (placeholder until the job kinds land).

/// Checks a job's type and parameters.
pub fn check_params(job_type: &str, params: &serde_json::Value) -> Result<(), String> {
    if !matches!(job_type, "georeference" | "calibrate" | "report" | "process") {
        return Err(format!("type: {job_type:?} is not one of georeference, calibrate, report, process"));
    }
    if !params.is_object() {
        return Err("params: must be an object".into());
    }
    Ok(())
}
pub mod callbacks;
