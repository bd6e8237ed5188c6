//! The worker loop: claim a job, resolve its flight's files, run its kind off the async
//! runtime while a heartbeat extends the lease and records progress, then move the artifacts
//! into place and end the job, all under the fence of the claim. A worker claims the lines of
//! split jobs before new jobs; a job split by line is split and joined by `super::split`.
//!
//! [`run_next_job`] is one step (claim, run, finish), for tests that enqueue and drain with
//! no sleeps; [`run_workers`] loops N of them until shutdown, when running jobs stop at their
//! next chunk and are handed back to the queue.
//!
//! Every change of a job's state is one `tracing` event (target `lidarmill::jobs::worker`)
//! with the fields `job`, `flight`, `org`, `attempt`, `stage` and `kind`: claimed, running,
//! each new stage, and the end of the attempt (succeeded; failed with its `error`; failed and
//! queued again after `retry_in_ms`; canceled; lease lost; handed back at shutdown). The job
//! itself runs inside a `job` span with the same fields, so that the kinds' own events carry
//! them too. Neither the job's params nor its callback are logged; installing a subscriber
//! is the binary's business.

use super::kinds::{ArtifactFile, JobControl, JobError, JobInputs, JobOutput, JobSpec, run_job};
use crate::formats::calibration::CalibrationFile;
use crate::formats::sensor::SensorConfig;
use crate::formats::trajtext::TrajTextOptions;
use crate::store::{
    Artifact, ClaimedJob, ClaimedTask, FinishedJob, Job, JobFinish, NewCalibration, Store,
    StoreError, hex, now_ms,
};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::watch;

/// How workers behave.
#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// Jobs run at once by this process.
    pub workers: usize,
    /// A claim holds for this long without a heartbeat.
    pub lease: Duration,
    /// Heartbeat period: lease extension, progress and cancel checks.
    pub heartbeat: Duration,
    /// Wait between looks at an empty queue.
    pub idle_poll: Duration,
    /// This process's name in the job's attempts (`host:pid`).
    pub name: String,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        WorkerConfig {
            workers: 1,
            lease: Duration::from_secs(30),
            heartbeat: Duration::from_secs(1),
            idle_poll: Duration::from_millis(500),
            name: default_worker_name(),
        }
    }
}

/// `host:pid`.
pub fn default_worker_name() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "localhost".into());
    format!("{host}:{}", std::process::id())
}

/// What one step did.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Nothing was due.
    Idle,
    /// The job ended its attempt in this state (`queued` again after a retryable failure or
    /// a hand-back).
    Ran { job_id: String, state: String },
    /// The lease was lost while it ran; another worker has it now.
    Lost { job_id: String },
    /// One line of a split job ended its attempt in this state (`queued` again after a
    /// retryable failure or a hand-back; `lost` when the lease was lost).
    Line {
        job_id: String,
        line: i64,
        state: String,
    },
}

pub(super) const STOP_NONE: u8 = 0;
pub(super) const STOP_USER: u8 = 1;
pub(super) const STOP_SHUTDOWN: u8 = 2;
pub(super) const STOP_LEASE_LOST: u8 = 3;

/// What a job's events say it is: the fields of every state-change event.
#[derive(Clone, Debug)]
pub(super) struct JobTag {
    pub(super) job: String,
    pub(super) flight: String,
    pub(super) org: String,
    pub(super) attempt: i64,
    pub(super) kind: String,
}

impl JobTag {
    pub(super) fn of(job: &Job) -> JobTag {
        JobTag {
            job: job.id.clone(),
            flight: job.flight_id.clone(),
            org: job.org_id.clone(),
            attempt: job.attempts,
            kind: job.job_type.clone(),
        }
    }

    /// The span the job runs in: the kinds' events carry its fields.
    pub(super) fn span(&self) -> tracing::Span {
        tracing::info_span!(
            "job",
            job = %self.job,
            flight = %self.flight,
            org = %self.org,
            attempt = self.attempt,
            kind = %self.kind,
        )
    }
}

/// One event about a job: `job_event!(level, tag, stage, fields..., "message")`.
macro_rules! job_event {
    ($level:ident, $tag:expr, $stage:expr, $($rest:tt)+) => {{
        let tag: &JobTag = $tag;
        tracing::$level!(
            job = %tag.job,
            flight = %tag.flight,
            org = %tag.org,
            attempt = tag.attempt,
            stage = %$stage,
            kind = %tag.kind,
            $($rest)+
        )
    }};
}
pub(super) use job_event;

/// Shared between the blocking job and the heartbeat.
pub(super) struct Control {
    tag: JobTag,
    progress_bits: AtomicU64,
    stage: Mutex<String>,
    /// Why the job should stop ([`STOP_NONE`]: it should not).
    stop: AtomicU8,
}

impl Control {
    fn new(tag: JobTag) -> Control {
        Control {
            tag,
            progress_bits: AtomicU64::new(0f64.to_bits()),
            stage: Mutex::new("starting".into()),
            stop: AtomicU8::new(STOP_NONE),
        }
    }
    fn request_stop(&self, why: u8) {
        // the first reason stands
        let _ = self
            .stop
            .compare_exchange(STOP_NONE, why, Ordering::SeqCst, Ordering::SeqCst);
    }
    fn snapshot(&self) -> (String, f64) {
        let stage = self.stage.lock().map(|s| s.clone()).unwrap_or_default();
        (
            stage,
            f64::from_bits(self.progress_bits.load(Ordering::Relaxed)),
        )
    }
}

impl JobControl for Control {
    fn progress(&self, stage: &str, fraction: f64) {
        if let Ok(mut s) = self.stage.lock()
            && *s != stage
        {
            *s = stage.to_string();
            crate::faults::stage(stage);
            job_event!(
                info,
                &self.tag,
                stage,
                progress = fraction,
                "job stage changed"
            );
        }
        self.progress_bits
            .store(fraction.clamp(0.0, 1.0).to_bits(), Ordering::Relaxed);
        crate::faults::point("job.progress");
    }
    fn cancelled(&self) -> bool {
        self.stop.load(Ordering::Relaxed) != STOP_NONE
    }
}

/// Back-off before retry `attempts + 1`: 10 s doubling, at most 10 minutes.
pub fn retry_backoff_ms(attempts: i64) -> i64 {
    let exp = (attempts - 1).clamp(0, 16) as u32;
    (10_000i64.saturating_mul(1i64 << exp)).min(600_000)
}

/// Why a job could not start: permanent (bad input) or not.
pub(super) struct Unresolved {
    pub(super) message: String,
    pub(super) retryable: bool,
}

fn permanent(message: impl Into<String>) -> Unresolved {
    Unresolved {
        message: message.into(),
        retryable: false,
    }
}

impl From<StoreError> for Unresolved {
    fn from(e: StoreError) -> Self {
        Unresolved {
            message: e.to_string(),
            retryable: true,
        }
    }
}

/// What a claimed job runs on.
pub(super) struct Resolved {
    pub(super) spec: JobSpec,
    pub(super) inputs: JobInputs,
    sensor_id: String,
    /// When the flight was flown (ms since 1970 UTC): a set estimated from it applies from then.
    flown_at_ms: i64,
}

/// The job's spec and inputs from its flight, sensor and calibration set.
pub(super) async fn resolve(store: &Store, job: &Job) -> Result<Resolved, Unresolved> {
    let spec = JobSpec::from_type_and_params(&job.job_type, &job.params)
        .map_err(|e| permanent(e.to_string()))?;
    let flight = store
        .flight(&job.org_id, &job.flight_id)
        .await?
        .ok_or_else(|| permanent(format!("flight {} no longer exists", job.flight_id)))?;
    let sensor = store
        .sensor(&job.org_id, &flight.sensor_id)
        .await?
        .ok_or_else(|| permanent(format!("sensor {} no longer exists", flight.sensor_id)))?;
    let config = SensorConfig::from_json_str(
        &format!("sensor {}", sensor.name),
        &sensor.config.to_string(),
    )
    .map_err(|e| permanent(e.to_string()))?;
    let set = match job
        .params
        .get("calibration_version")
        .and_then(|v| v.as_i64())
    {
        Some(v) => store.calibration(&sensor.id, v).await?.ok_or_else(|| {
            permanent(format!(
                "sensor {} has no calibration version {v}",
                sensor.name
            ))
        })?,
        None => store
            .calibration_valid_at(&sensor.id, flight.flown_at)
            .await?
            .ok_or_else(|| permanent(format!("sensor {} has no calibration set", sensor.name)))?,
    };
    let calibration = CalibrationFile::from_json_str(
        &format!("calibration set {} of sensor {}", set.version, sensor.name),
        &set.calibration.to_string(),
    )
    .map_err(|e| permanent(e.to_string()))?;
    let files = store.files(&flight.id).await?;
    let one = |kind: &str| -> Result<Option<PathBuf>, Unresolved> {
        let of: Vec<_> = files.iter().filter(|f| f.kind == kind).collect();
        match of.as_slice() {
            [] => Ok(None),
            [f] => Ok(Some(store.path(&f.path))),
            many => Err(permanent(format!(
                "the flight has {} {kind} files ({}); keep one",
                many.len(),
                many.iter()
                    .map(|f| f.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    };
    let scans: Vec<_> = files.iter().filter(|f| f.kind == "scan").collect();
    // the column map is checked when the file is uploaded; a stored one that does not parse
    // is a broken input, not a passing failure
    let trajectory_text = files
        .iter()
        .filter(|f| f.kind == "trajectory")
        .find_map(|f| f.trajectory_columns.as_deref())
        .map(|c| {
            c.parse::<TrajTextOptions>()
                .map_err(|e| permanent(format!("the trajectory's columns: {e}")))
        })
        .transpose()?;
    let inputs = JobInputs {
        scans: scans.iter().map(|f| store.path(&f.path)).collect(),
        scan_names: scans.iter().map(|f| f.name.clone()).collect(),
        trajectory: one("trajectory")?,
        trajectory_accuracy: one("trajectory_accuracy")?,
        gnss_base: one("gnss_base")?,
        checkpoints: one("checkpoints")?,
        targets: one("targets")?,
        sensor: config,
        calibration,
        calibration_version: set.version,
        flight_crs: flight.crs.clone(),
        gps_week: Some(gps_week_of_ms(flight.flown_at)),
        trajectory_text,
    };
    Ok(Resolved {
        spec,
        inputs,
        sensor_id: sensor.id,
        flown_at_ms: flight.flown_at,
    })
}

/// The GPS week of a time in milliseconds since 1970 UTC: the week of LAS lines timed in
/// seconds of week. GPS time runs ahead of UTC by the leap seconds since 1980 (18 s since 2017),
/// which matters only within 18 s of the week's start.
pub fn gps_week_of_ms(utc_ms: i64) -> u32 {
    // 1980-01-06 00:00:00 UTC is 315 964 800 s after 1970
    const GPS_EPOCH_UNIX_S: i64 = 315_964_800;
    const LEAP_S: i64 = 18;
    let gps_s = utc_ms.div_euclid(1000) - GPS_EPOCH_UNIX_S + LEAP_S;
    u32::try_from(gps_s.div_euclid(604_800)).unwrap_or(0)
}

/// When a failed attempt runs again: after the back-off if the failure is retryable and an
/// attempt is left, else never.
pub(super) fn retry_at(claim: &ClaimedJob, retryable: bool) -> Option<i64> {
    retry_after(claim.job.attempts, claim.job.max_attempts, retryable)
}

/// When a failure that may pass, at attempt `attempts` of `max_attempts` (a job's or a
/// line's), is tried again: after the back-off, while attempts are left.
pub(super) fn retry_after(attempts: i64, max_attempts: i64, retryable: bool) -> Option<i64> {
    (retryable && attempts < max_attempts).then(|| now_ms() + retry_backoff_ms(attempts))
}

/// Size and SHA-256 of a file, which is made durable on the way (its data and size on the
/// disk when this returns).
fn hash_file(path: &Path) -> std::io::Result<(u64, String)> {
    let mut f = std::fs::File::open(path)?;
    f.sync_all()?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut n = 0u64;
    loop {
        let k = f.read(&mut buf)?;
        if k == 0 {
            break;
        }
        h.update(&buf[..k]);
        n += k as u64;
    }
    Ok((n, hex(&h.finalize())))
}

/// Moves the outputs into `rel_dir` (`artifacts/<job>/<fence>/`, a line's
/// `artifacts/<job>/l<line>-<fence>/`) and describes them: renamed there in the data folder,
/// or each put whole into the artifact storage (a bucket) before the row that names them
/// commits.
pub(super) async fn place_artifacts(
    store: &Store,
    job_id: &str,
    rel_dir: &str,
    files: &[ArtifactFile],
) -> Result<Vec<Artifact>, String> {
    let rel_dir = rel_dir.to_string();
    let in_data_dir = store.storage_in_data_dir();
    if in_data_dir {
        let dir = store.path(&rel_dir);
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    } else {
        store
            .storage()
            .delete_prefix(&rel_dir)
            .await
            .map_err(|e| e.to_string())?;
    }
    let mut list = Vec::with_capacity(files.len());
    for a in files {
        let (bytes, sha256) =
            hash_file(&a.path).map_err(|e| format!("{}: {e}", a.path.display()))?;
        let key = format!("{rel_dir}/{}", a.name);
        crate::faults::point("job.artifacts.moving");
        if in_data_dir {
            let dest = store.path(&key);
            std::fs::rename(&a.path, &dest).map_err(|e| format!("{}: {e}", dest.display()))?;
        } else {
            store
                .storage()
                .put_file(&key, &a.path)
                .await
                .map_err(|e| e.to_string())?;
            // moved, as a rename moves it: the scratch keeps no copy that a crash after the
            // commit would leave behind
            let _ = std::fs::remove_file(&a.path);
        }
        list.push(Artifact {
            job_id: job_id.to_string(),
            name: a.name.clone(),
            kind: a.kind.clone(),
            bytes: bytes as i64,
            sha256,
            content_type: a.content_type.clone(),
            path: key,
            created_at: now_ms(),
        });
    }
    if in_data_dir {
        // the renames, and the folders made for them, survive a power cut before the row
        // commits
        store
            .sync_dirs(&rel_dir)
            .map_err(|e| format!("{rel_dir}: {e}"))?;
    }
    Ok(list)
}

/// Removes an attempt's artifacts that will not be committed (best effort).
pub(super) async fn remove_artifacts(store: &Store, rel_dir: &str) {
    if store.storage_in_data_dir() {
        let _ = std::fs::remove_dir_all(store.path(rel_dir));
    } else if let Err(e) = store.storage().delete_prefix(rel_dir).await {
        tracing::warn!(artifacts = rel_dir, error = %e, "removing an attempt's artifacts");
    }
}

/// Removes what attempts of the job before this one left (a worker killed mid-job leaves its
/// scratch folder and perhaps some artifacts moved before its commit): the job has ended with
/// this attempt, so none of it can be committed any more (fencing), and none of it was ever
/// visible through the API. `keep`: the folders of `artifacts/<job>/` to keep (this attempt's,
/// and those of a split job's lines that succeeded).
async fn remove_earlier_attempts(store: &Store, claim: &ClaimedJob, keep: &[String]) {
    let id = &claim.job.id;
    if store.storage_in_data_dir() {
        if let Ok(dirs) = std::fs::read_dir(store.path(&format!("artifacts/{id}"))) {
            for d in dirs.flatten() {
                if !keep.iter().any(|k| *k == *d.file_name().to_string_lossy()) {
                    let _ = std::fs::remove_dir_all(d.path());
                }
            }
        }
    } else {
        let own: Vec<String> = keep
            .iter()
            .map(|k| format!("artifacts/{id}/{k}/"))
            .collect();
        match store.storage().list(&format!("artifacts/{id}")).await {
            Ok(objects) => {
                for o in objects
                    .iter()
                    .filter(|o| !own.iter().any(|k| o.key.starts_with(k)))
                {
                    let _ = store.storage().delete(&o.key).await;
                }
            }
            Err(e) => tracing::warn!(job = %id, error = %e, "listing earlier attempts' artifacts"),
        }
    }
    let prefix = format!("{id}-");
    if let Ok(dirs) = std::fs::read_dir(store.path("work")) {
        for d in dirs.flatten() {
            if d.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_dir_all(d.path());
            }
        }
    }
}

/// The event of an attempt's end, as the store recorded it (`finished`).
fn log_end(
    tag: &JobTag,
    stage: &str,
    finish: &JobFinish,
    finished: &Result<Option<FinishedJob>, StoreError>,
) {
    match finished {
        Err(e) => job_event!(error, tag, stage, error = %e, "job end not recorded"),
        Ok(None) => job_event!(
            warn,
            tag,
            stage,
            "job lease lost: another worker may hold it"
        ),
        Ok(Some(f)) => match finish {
            JobFinish::Succeeded {
                artifacts,
                calibration,
                ..
            } => job_event!(
                info,
                tag,
                stage,
                artifacts = artifacts.len(),
                new_calibration = calibration.is_some(),
                "job succeeded"
            ),
            JobFinish::Failed {
                error,
                retry_at: Some(at),
            } => job_event!(
                warn,
                tag,
                stage,
                error = %error,
                retry_in_ms = (at - now_ms()).max(0),
                state = %f.job.state,
                "job failed; retried after a back-off"
            ),
            JobFinish::Failed { error, .. } => {
                job_event!(error, tag, stage, error = %error, "job failed")
            }
            JobFinish::Canceled => job_event!(info, tag, stage, "job canceled"),
            JobFinish::HandedBack => {
                job_event!(info, tag, stage, "job handed back to the queue at shutdown")
            }
        },
    }
}

/// Claims and runs one job. `stop` turning true stops it at its next chunk and hands it back.
pub async fn run_next_job(
    store: &Store,
    cfg: &WorkerConfig,
    stop: &watch::Receiver<bool>,
) -> Result<Outcome, StoreError> {
    for job in store.fail_exhausted().await? {
        job_event!(
            error,
            &JobTag::of(&job),
            job.stage.as_deref().unwrap_or("failed"),
            error = "its lease expired on its last attempt",
            "job failed"
        );
    }
    let lease_ms = cfg.lease.as_millis() as i64;
    // the lines of jobs already split come before jobs not started
    if let Some(task) = store.claim_task(&cfg.name, lease_ms).await? {
        return super::split::run_task(store, cfg, stop, task).await;
    }
    let Some(claim) = store.claim_job(&cfg.name, lease_ms).await? else {
        return Ok(Outcome::Idle);
    };
    let job_id = claim.job.id.clone();
    let tag = JobTag::of(&claim.job);
    job_event!(
        info,
        &tag,
        "starting",
        worker = %claim.worker,
        fence = claim.fence,
        max_attempts = claim.job.max_attempts,
        "job claimed"
    );
    crate::faults::point("job.claimed");
    let Resolved {
        spec,
        inputs,
        sensor_id,
        flown_at_ms,
    } = match resolve(store, &claim.job).await {
        Ok(r) => r,
        Err(u) => {
            let finish = JobFinish::Failed {
                retry_at: retry_at(&claim, u.retryable),
                error: u.message,
            };
            let f = store.finish_job(&claim, &finish).await;
            log_end(&tag, "starting", &finish, &f);
            return Ok(match f? {
                Some(f) => Outcome::Ran {
                    job_id,
                    state: f.job.state,
                },
                None => Outcome::Lost { job_id },
            });
        }
    };
    // the check reads the trajectory's first bytes, perhaps from a bucket: off the runtime
    let complete = spec.splits_by_line() && {
        let (spec, inputs) = (spec.clone(), inputs.clone());
        tokio::task::spawn_blocking(move || super::kinds::check_inputs(&spec, &inputs).is_ok())
            .await
            .unwrap_or(false)
    };
    if complete {
        return super::split::split_or_join(store, cfg, claim, spec, inputs, tag).await;
    }
    let art_dir = format!("artifacts/{}/{}", claim.job.id, claim.fence);
    let work_dir = store.path(&format!("work/{}-{}", claim.job.id, claim.fence));
    let _ = std::fs::remove_dir_all(&work_dir);
    if let Err(e) = std::fs::create_dir_all(&work_dir) {
        return Err(StoreError::Io {
            path: work_dir.display().to_string(),
            source: e,
        });
    }

    job_event!(info, &tag, "starting", "job running");
    let (joined, why, stage) = {
        let work_dir = work_dir.clone();
        run_held(store, cfg, stop, Held::Job(&claim), &tag, move |control| {
            run_job(&spec, &inputs, &work_dir, control)
        })
        .await
    };
    let lost = || {
        job_event!(
            warn,
            &tag,
            stage,
            "job lease lost: another worker may hold it"
        )
    };
    let finish = match joined {
        Err(panic) => JobFinish::Failed {
            error: format!("internal error: the job stopped abnormally ({panic})"),
            retry_at: retry_at(&claim, true),
        },
        Ok(Ok(output)) if why == STOP_LEASE_LOST => {
            drop(output);
            let _ = std::fs::remove_dir_all(&work_dir);
            lost();
            return Ok(Outcome::Lost { job_id });
        }
        Ok(Ok(output)) => {
            match place_artifacts(store, &claim.job.id, &art_dir, &output.artifacts).await {
                Ok(artifacts) => JobFinish::Succeeded {
                    result: output.result.clone(),
                    artifacts,
                    calibration: output.new_calibration.as_ref().map(|c| {
                        (
                            sensor_id.clone(),
                            NewCalibration {
                                // the set estimated from a flight applies from that flight on
                                valid_from: flown_at_ms,
                                calibration: serde_json::to_value(c).unwrap_or_default(),
                                source: "job".into(),
                                source_job_id: Some(claim.job.id.clone()),
                                note: Some(format!(
                                    "estimated by {} job {}",
                                    claim.job.job_type, claim.job.id
                                )),
                            },
                        )
                    }),
                },
                Err(e) => JobFinish::Failed {
                    error: format!("storing the artifacts: {e}"),
                    retry_at: retry_at(&claim, true),
                },
            }
        }
        Ok(Err(JobError::Cancelled)) => match why {
            STOP_SHUTDOWN => JobFinish::HandedBack,
            STOP_LEASE_LOST => {
                let _ = std::fs::remove_dir_all(&work_dir);
                lost();
                return Ok(Outcome::Lost { job_id });
            }
            _ => JobFinish::Canceled,
        },
        Ok(Err(e)) => JobFinish::Failed {
            retry_at: retry_at(&claim, e.retryable()),
            error: e.to_string(),
        },
    };
    if matches!(finish, JobFinish::Succeeded { .. }) {
        crate::faults::point("job.artifacts.moved");
    }
    let finished = finish_while_lease_lasts(store, &claim, &finish, lease_ms, &tag, &stage).await;
    if finished.is_ok() {
        crate::faults::point("job.committed");
    }
    let attempt = Attempt {
        claim: &claim,
        tag: &tag,
        stage: &stage,
        work_dir: &work_dir,
        art_dir: &art_dir,
    };
    attempt.close(store, &finish, finished, Vec::new()).await
}

/// An attempt at a job, as its end is tidied up.
pub(super) struct Attempt<'a> {
    pub(super) claim: &'a ClaimedJob,
    pub(super) tag: &'a JobTag,
    pub(super) stage: &'a str,
    pub(super) work_dir: &'a Path,
    /// Its artifacts' folder, `artifacts/<job>/<fence>`.
    pub(super) art_dir: &'a str,
}

impl Attempt<'_> {
    /// After the attempt's end was recorded (or not): its event; its scratch removed; once the
    /// job has ended, what earlier attempts left (but this attempt's artifacts and the folders
    /// of `artifacts/<job>/` in `keep`); when it will not commit, its own artifacts.
    pub(super) async fn close(
        &self,
        store: &Store,
        finish: &JobFinish,
        finished: Result<Option<FinishedJob>, StoreError>,
        mut keep: Vec<String>,
    ) -> Result<Outcome, StoreError> {
        let job_id = self.claim.job.id.clone();
        log_end(self.tag, self.stage, finish, &finished);
        let _ = std::fs::remove_dir_all(self.work_dir);
        if let Ok(Some(_)) = &finished {
            keep.push(self.claim.fence.to_string());
            remove_earlier_attempts(store, self.claim, &keep).await;
        }
        match finished {
            Ok(Some(f)) => Ok(Outcome::Ran {
                job_id,
                state: f.job.state,
            }),
            Ok(None) => {
                remove_artifacts(store, self.art_dir).await;
                Ok(Outcome::Lost { job_id })
            }
            Err(e) => {
                remove_artifacts(store, self.art_dir).await;
                Err(e)
            }
        }
    }
}

/// What a worker holds while it runs: a job, or one line of a split job.
#[derive(Clone, Copy)]
pub(super) enum Held<'a> {
    Job(&'a ClaimedJob),
    Task(&'a ClaimedTask),
}

/// Runs `work` off the async runtime while a heartbeat extends the lease of what is `held`
/// and records its progress: a lost lease, a cancel or `stop` (shutdown) ask `work` to stop at
/// its next chunk. Returns what `work` returned (or its panic), why it was asked to stop
/// ([`STOP_NONE`]: it was not) and the stage it was in.
pub(super) async fn run_held<F>(
    store: &Store,
    cfg: &WorkerConfig,
    stop: &watch::Receiver<bool>,
    held: Held<'_>,
    tag: &JobTag,
    work: F,
) -> (
    Result<Result<JobOutput, JobError>, tokio::task::JoinError>,
    u8,
    String,
)
where
    F: FnOnce(&Control) -> Result<JobOutput, JobError> + Send + 'static,
{
    let lease_ms = cfg.lease.as_millis() as i64;
    let control = Arc::new(Control::new(tag.clone()));
    let task = {
        let control = control.clone();
        let span = tag.span();
        tokio::task::spawn_blocking(move || span.in_scope(|| work(control.as_ref())))
    };
    tokio::pin!(task);
    let mut stop = stop.clone();
    let mut beat = tokio::time::interval(cfg.heartbeat);
    beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let joined = loop {
        tokio::select! {
            r = &mut task => break r,
            _ = beat.tick() => {
                let (stage, progress) = control.snapshot();
                let held_still = match held {
                    Held::Job(claim) => store.heartbeat(claim, lease_ms, &stage, progress).await,
                    Held::Task(claim) => store.task_heartbeat(claim, lease_ms, &stage, progress).await,
                };
                match held_still {
                    Ok(None) => control.request_stop(STOP_LEASE_LOST),
                    Ok(Some(true)) => control.request_stop(STOP_USER),
                    Ok(Some(false)) => {}
                    Err(e) => job_event!(warn, tag, stage, error = %e, "job heartbeat failed"),
                }
            }
            changed = stop.changed() => {
                if changed.is_err() || *stop.borrow() {
                    control.request_stop(STOP_SHUTDOWN);
                }
            }
        }
    };
    let why = control.stop.load(Ordering::SeqCst);
    let stage = control.snapshot().0;
    (joined, why, stage)
}

/// Records the attempt's end; while the database is away (restarting, unreachable), tries again
/// every second for up to a lease's length, so that a job whose work is done is not run again for
/// an outage shorter than its lease. After that the lease has run out and the job is another
/// worker's to claim (the fencing token makes a late record of this attempt a no-op): the
/// error is returned.
pub(super) async fn finish_while_lease_lasts(
    store: &Store,
    claim: &ClaimedJob,
    finish: &JobFinish,
    lease_ms: i64,
    tag: &JobTag,
    stage: &str,
) -> Result<Option<FinishedJob>, StoreError> {
    while_lease_lasts(
        lease_ms,
        || store.finish_job(claim, finish),
        |e| job_event!(warn, tag, stage, error = %e, "job end not recorded yet: the database is away; trying again"),
    )
    .await
}

/// Runs `record` (an attempt's end, a job's or a line's) and, while the database is away,
/// again every second (`waiting` told of each wait) for up to the lease's length less 2 s.
pub(super) async fn while_lease_lasts<T, F, Fut>(
    lease_ms: i64,
    mut record: F,
    waiting: impl Fn(&StoreError),
) -> Result<T, StoreError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, StoreError>>,
{
    let give_up = std::time::Instant::now()
        + Duration::from_millis(u64::try_from(lease_ms).unwrap_or(0))
            .saturating_sub(Duration::from_secs(2));
    loop {
        match record().await {
            Err(e) if e.is_unavailable() && std::time::Instant::now() < give_up => {
                waiting(&e);
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            other => return other,
        }
    }
}

/// Runs `cfg.workers` loops until `stop` turns true; each hands its running job back first.
pub async fn run_workers(store: Store, cfg: WorkerConfig, stop: watch::Receiver<bool>) {
    let mut handles = Vec::new();
    for i in 0..cfg.workers.max(1) {
        let store = store.clone();
        let mut cfg = cfg.clone();
        cfg.name = format!("{}#{i}", cfg.name);
        let stop = stop.clone();
        handles.push(tokio::spawn(
            async move { worker_loop(store, cfg, stop).await },
        ));
    }
    for h in handles {
        let _ = h.await;
    }
}

async fn worker_loop(store: Store, cfg: WorkerConfig, mut stop: watch::Receiver<bool>) {
    loop {
        if *stop.borrow() {
            return;
        }
        let idle = match run_next_job(&store, &cfg, &stop).await {
            Ok(Outcome::Idle) => true,
            Ok(_) => false,
            Err(e) => {
                tracing::error!(worker = %cfg.name, error = %e, "worker step failed");
                true
            }
        };
        if idle {
            tokio::select! {
                _ = tokio::time::sleep(cfg.idle_poll) => {}
                _ = stop.changed() => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::retry_backoff_ms;

    #[test]
    fn retries_back_off_from_ten_seconds_to_ten_minutes() {
        assert_eq!(retry_backoff_ms(1), 10_000);
        assert_eq!(retry_backoff_ms(2), 20_000);
        assert_eq!(retry_backoff_ms(3), 40_000);
        assert_eq!(retry_backoff_ms(12), 600_000);
    }
}
