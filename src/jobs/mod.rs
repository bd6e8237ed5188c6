//! Jobs: what the service's workers run. [`kinds`] holds the job kinds as synchronous
//! functions over files on disk ([`kinds::run_job`]), with progress and cooperative
//! cancellation through [`kinds::JobControl`]. [`worker`] claims a job, resolves its flight's
//! files to paths and calls `run_job` from a blocking thread, off the async runtime, while a
//! heartbeat holds the lease; a job split by line (`georeference`) is split into one task per
//! line that any worker claims and then joined (`split`); [`callbacks`] delivers the final
//! states to integrators, to the addresses [`egress`] lets them go to.

pub mod callbacks;
pub mod egress;
pub mod kinds;
mod split;
pub mod worker;

pub use kinds::{ArtifactFile, JobControl, JobError, JobInputs, JobOutput, JobSpec, run_job};

/// Checks a job's type and parameters as the worker will read them.
pub fn check_params(job_type: &str, params: &serde_json::Value) -> Result<(), String> {
    JobSpec::from_type_and_params(job_type, params)
        .map(|_| ())
        .map_err(|e| e.to_string())
}
