//! Jobs: what the service's workers run. [`kinds`] holds the job kinds as synchronous
//! functions over files on disk ([`kinds::run_job`]), with progress and cooperative
//! cancellation through [`kinds::JobControl`]. A worker claims a job, resolves its flight's
//! files to paths and calls `run_job` from a thread of its own, off the async runtime.

pub mod kinds;

pub use kinds::{ArtifactFile, JobControl, JobError, JobInputs, JobOutput, JobSpec, run_job};
