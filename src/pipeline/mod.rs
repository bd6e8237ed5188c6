//! The offline jobs: files in, files out, streaming through the pure core. The command line
//! runs these; the service's workers will run the same functions.
//!
//! - [`georef`]: raw pulse files + SBET + sensor (+ calibration) -> LAS/LAZ per strip and
//!   `georef.json`.
//! - [`simulate`]: a scenario -> the files a flight would deliver, plus the truth.
//! - [`vendor_las`]: a simulated flight -> its lines as a vendor delivers LAS 1.4 and 1.2.
//! - [`calibrate`]: raw pulse files + SBET + sensor (+ targets) -> `calibration.json`.
//! - [`compare`]: georeferenced points against the simulator's truth.
//! - [`demo`]: the whole chain on a simulated flight.
//! - [`report`]: the accuracy and QC report (`report.json`, `report.html`, PNG plots).

pub mod calibrate;
pub mod compare;
pub mod demo;
pub mod georef;
pub mod report;
pub mod scans;
pub mod simulate;
pub mod vendor_las;

use crate::calib::CalibError;
use crate::formats::FormatError;
use crate::formats::las::LasError;
use crate::geodesy::crs::CrsError;

/// Why a job failed; every message names the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error(transparent)]
    Las(#[from] LasError),
    #[error(transparent)]
    Calib(#[from] CalibError),
    #[error("{file}: {source}")]
    Crs { file: String, source: CrsError },
    #[error("{file}: {message}")]
    Input { file: String, message: String },
    #[error("{file}: {source}")]
    Io {
        file: String,
        source: std::io::Error,
    },
    /// [`Progress::cancelled`] said to stop; what was written so far is incomplete.
    #[error("cancelled")]
    Cancelled,
}

/// Progress of a job, for a progress bar: work done out of a total, in the job's own unit.
///
/// The pipelines ask [`Progress::cancelled`] after every chunk of pulses (and the calibration
/// after every iteration) and return [`PipelineError::Cancelled`] when it says so.
pub trait Progress {
    fn set_total(&mut self, total: u64);
    fn advance(&mut self, done: u64);
    fn message(&mut self, _text: &str) {}
    /// Whether the job should stop as soon as it can; never, unless overridden.
    fn cancelled(&self) -> bool {
        false
    }
}

/// No progress shown.
pub struct NoProgress;

impl Progress for NoProgress {
    fn set_total(&mut self, _total: u64) {}
    fn advance(&mut self, _done: u64) {}
}
