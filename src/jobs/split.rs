//! A job split by line across workers ([`JobSpec::splits_by_line`], the store's side in
//! `crate::store::tasks`).
//!
//! The worker that claims such a job makes one task per line and lets the job go
//! ([`split_or_join`]); any worker then claims a line ([`run_task`]), runs it
//! ([`super::kinds::run_line`]) in `work/<job>-l<line>-<fence>/` under the line's own lease and
//! fence, puts its files whole in `artifacts/<job>/l<line>-<fence>/` and records them with the
//! line's report before the line's row commits. When every line has ended, a worker claims the
//! job again and joins them ([`super::kinds::join_lines`]): the job's artifacts are the lines'
//! files, in line order, and its own `georef.json`, committed together as one job's are; or it
//! fails with each failed line's reason, or ends as canceled. A worker killed on a line loses
//! that line's attempt alone; the lines that succeeded are kept, and also when the job is
//! retried on the same inputs.

use super::kinds::{JobError, JobInputs, JobSpec, join_lines, run_line};
use super::worker::{
    Attempt, Held, JobTag, Outcome, STOP_LEASE_LOST, STOP_SHUTDOWN, WorkerConfig,
    finish_while_lease_lasts, job_event, place_artifacts, remove_artifacts, resolve, retry_after,
    retry_at, run_held, while_lease_lasts,
};
use crate::store::{
    ClaimedJob, ClaimedTask, JobFinish, NewTask, Store, StoreError, Task, TaskFinish, hex, now_ms,
};
use sha2::{Digest, Sha256};
use tokio::sync::watch;

/// What a line's tasks are made from: the job's type and params and every input (files by
/// their stored paths relative to the data folder, which a replaced file changes, the sensor
/// and the calibration set). A line made from other inputs is made again. The paths are taken
/// relative to the data folder of the worker that reads them: workers on other hosts have
/// other data folders (their own, or a shared one mounted elsewhere), and the same inputs.
fn inputs_key(spec: &JobSpec, inputs: &JobInputs, data_dir: &std::path::Path) -> String {
    let relative = |p: &mut std::path::PathBuf| {
        if let Ok(rest) = p.strip_prefix(data_dir) {
            *p = rest.to_path_buf();
        }
    };
    let mut inputs = inputs.clone();
    inputs.scans.iter_mut().for_each(relative);
    for p in [
        &mut inputs.trajectory,
        &mut inputs.trajectory_accuracy,
        &mut inputs.gnss_base,
        &mut inputs.checkpoints,
        &mut inputs.targets,
    ]
    .into_iter()
    .flatten()
    {
        relative(p);
    }
    let mut h = Sha256::new();
    h.update(format!("{spec:?}\n{inputs:?}").as_bytes());
    hex(&h.finalize())
}

/// The folder of `artifacts/<job>/` a key is in.
fn artifact_folder(job_id: &str, key: &str) -> Option<String> {
    let rest = key.strip_prefix(&format!("artifacts/{job_id}/"))?;
    rest.split_once('/').map(|(dir, _)| dir.to_string())
}

/// Splits the claimed job into its lines, or, once every line has ended, joins them and ends
/// the job.
pub(super) async fn split_or_join(
    store: &Store,
    cfg: &WorkerConfig,
    claim: ClaimedJob,
    spec: JobSpec,
    inputs: JobInputs,
    tag: JobTag,
) -> Result<Outcome, StoreError> {
    let job_id = claim.job.id.clone();
    let key = inputs_key(&spec, &inputs, store.data_dir());
    let lines: Vec<NewTask> = inputs
        .scan_names
        .iter()
        .enumerate()
        .map(|(k, name)| NewTask {
            line: k as i64,
            name: name.clone(),
        })
        .collect();
    let tasks = store.tasks(&job_id).await?;
    let joinable =
        tasks.len() == lines.len() && tasks.iter().all(|t| t.inputs_key == key && t.is_terminal());
    if !joinable {
        let kept = tasks
            .iter()
            .filter(|t| t.inputs_key == key && t.state == "succeeded")
            .count();
        return Ok(match store.split_job(&claim, &key, &lines).await? {
            Some(_) => {
                job_event!(
                    info,
                    &tag,
                    "georeferencing",
                    lines = lines.len(),
                    kept = kept,
                    "job split into line tasks"
                );
                Outcome::Ran {
                    job_id,
                    state: "running".into(),
                }
            }
            None => {
                job_event!(
                    warn,
                    &tag,
                    "starting",
                    "job lease lost: another worker may hold it"
                );
                Outcome::Lost { job_id }
            }
        });
    }
    // every line has ended: the folders of those that succeeded stay, whatever the job's end
    let keep_lines: Vec<String> = tasks
        .iter()
        .filter(|t| t.state == "succeeded")
        .flat_map(|t| t.artifacts.iter())
        .filter_map(|a| artifact_folder(&job_id, &a.path))
        .collect();
    let art_dir = format!("artifacts/{}/{}", job_id, claim.fence);
    let work_dir = store.path(&format!("work/{}-{}", job_id, claim.fence));
    let finish = if claim.job.cancel_requested {
        JobFinish::Canceled
    } else if let Some(error) = failed_lines(&tasks) {
        // each line had its attempts; a retry of the job runs the failed ones again
        JobFinish::Failed {
            error,
            retry_at: None,
        }
    } else {
        join(
            store, &claim, spec, inputs, &tasks, &art_dir, &work_dir, &tag,
        )
        .await
    };
    if matches!(finish, JobFinish::Succeeded { .. }) {
        crate::faults::point("job.artifacts.moved");
    }
    let lease_ms = cfg.lease.as_millis() as i64;
    let stage = "joining";
    let finished = finish_while_lease_lasts(store, &claim, &finish, lease_ms, &tag, stage).await;
    if finished.is_ok() {
        crate::faults::point("job.committed");
    }
    let attempt = Attempt {
        claim: &claim,
        tag: &tag,
        stage,
        work_dir: &work_dir,
        art_dir: &art_dir,
    };
    attempt.close(store, &finish, finished, keep_lines).await
}

/// The job's error when lines did not succeed: each with its reason.
fn failed_lines(tasks: &[Task]) -> Option<String> {
    let failed: Vec<String> = tasks
        .iter()
        .filter(|t| t.state != "succeeded")
        .map(|t| {
            format!(
                "line {} ({}): {}",
                t.line + 1,
                t.name,
                t.error.as_deref().unwrap_or(t.state.as_str())
            )
        })
        .collect();
    (!failed.is_empty()).then(|| {
        format!(
            "{} of {} lines did not succeed: {}",
            failed.len(),
            tasks.len(),
            failed.join("; ")
        )
    })
}

/// The job's end from its lines that all succeeded: their files, in line order, then the
/// job's own (`georef.json`) put in `art_dir`.
#[allow(clippy::too_many_arguments)]
async fn join(
    store: &Store,
    claim: &ClaimedJob,
    spec: JobSpec,
    inputs: JobInputs,
    tasks: &[Task],
    art_dir: &str,
    work_dir: &std::path::Path,
    tag: &JobTag,
) -> JobFinish {
    let mut results = Vec::with_capacity(tasks.len());
    for t in tasks {
        match &t.result {
            Some(r) => results.push(r.clone()),
            None => {
                return JobFinish::Failed {
                    error: format!("line {} ({}) succeeded with no report", t.line + 1, t.name),
                    retry_at: None,
                };
            }
        }
    }
    let _ = std::fs::remove_dir_all(work_dir);
    if let Err(e) = std::fs::create_dir_all(work_dir) {
        return JobFinish::Failed {
            error: format!("{}: {e}", work_dir.display()),
            retry_at: retry_at(claim, true),
        };
    }
    let joined = {
        let work_dir = work_dir.to_path_buf();
        let span = tag.span();
        tokio::task::spawn_blocking(move || {
            span.in_scope(|| join_lines(&spec, &inputs, &results, &work_dir))
        })
        .await
    };
    let out = match joined {
        Ok(Ok(out)) => out,
        Ok(Err(e)) => {
            return JobFinish::Failed {
                retry_at: retry_at(claim, e.retryable()),
                error: e.to_string(),
            };
        }
        Err(panic) => {
            return JobFinish::Failed {
                error: format!("internal error: joining the lines stopped abnormally ({panic})"),
                retry_at: retry_at(claim, true),
            };
        }
    };
    match place_artifacts(store, &claim.job.id, art_dir, &out.artifacts).await {
        Ok(own) => {
            let mut artifacts: Vec<_> = tasks.iter().flat_map(|t| t.artifacts.clone()).collect();
            artifacts.extend(own);
            JobFinish::Succeeded {
                result: out.result,
                artifacts,
                calibration: None,
            }
        }
        Err(e) => JobFinish::Failed {
            error: format!("storing the artifacts: {e}"),
            retry_at: retry_at(claim, true),
        },
    }
}

/// When a line's failure that may pass is tried again: after the back-off, while the line
/// has attempts left.
fn line_retry_at(claim: &ClaimedTask, retryable: bool) -> Option<i64> {
    retry_after(claim.task.attempts, claim.task.max_attempts, retryable)
}

/// Runs one claimed line and records its end.
pub(super) async fn run_task(
    store: &Store,
    cfg: &WorkerConfig,
    stop: &watch::Receiver<bool>,
    claim: ClaimedTask,
) -> Result<Outcome, StoreError> {
    let job_id = claim.job.id.clone();
    let line = claim.task.line;
    let tag = JobTag {
        attempt: claim.task.attempts,
        ..JobTag::of(&claim.job)
    };
    job_event!(
        info,
        &tag,
        "starting",
        line = line + 1,
        name = %claim.task.name,
        worker = %claim.worker,
        fence = claim.fence,
        "line claimed"
    );
    crate::faults::point("task.claimed");
    let lease_ms = cfg.lease.as_millis() as i64;
    let art_dir = format!("artifacts/{job_id}/l{line}-{}", claim.fence);
    let work_dir = store.path(&format!("work/{job_id}-l{line}-{}", claim.fence));
    let finish = match resolve(store, &claim.job).await {
        Err(u) => TaskFinish::Failed {
            retry_at: line_retry_at(&claim, u.retryable),
            error: u.message,
        },
        Ok(r) => {
            let _ = std::fs::remove_dir_all(&work_dir);
            if let Err(e) = std::fs::create_dir_all(&work_dir) {
                return Err(StoreError::Io {
                    path: work_dir.display().to_string(),
                    source: e,
                });
            }
            let (spec, inputs) = (r.spec, r.inputs);
            let (joined, why, _stage) = {
                let work_dir = work_dir.clone();
                let k = usize::try_from(line).unwrap_or(usize::MAX);
                run_held(store, cfg, stop, Held::Task(&claim), &tag, move |control| {
                    run_line(&spec, &inputs, k, &work_dir, control)
                })
                .await
            };
            match joined {
                Err(panic) => TaskFinish::Failed {
                    error: format!("internal error: the line stopped abnormally ({panic})"),
                    retry_at: line_retry_at(&claim, true),
                },
                Ok(_) if why == STOP_LEASE_LOST => {
                    let _ = std::fs::remove_dir_all(&work_dir);
                    job_event!(
                        warn,
                        &tag,
                        "georeferencing",
                        line = line + 1,
                        "line lease lost: another worker may hold it"
                    );
                    return Ok(Outcome::Line {
                        job_id,
                        line,
                        state: "lost".into(),
                    });
                }
                Ok(Ok(output)) => {
                    match place_artifacts(store, &job_id, &art_dir, &output.artifacts).await {
                        Ok(artifacts) => TaskFinish::Succeeded {
                            result: output.result,
                            artifacts,
                        },
                        Err(e) => TaskFinish::Failed {
                            error: format!("storing the artifacts: {e}"),
                            retry_at: line_retry_at(&claim, true),
                        },
                    }
                }
                Ok(Err(JobError::Cancelled)) if why == STOP_SHUTDOWN => TaskFinish::HandedBack,
                Ok(Err(JobError::Cancelled)) => TaskFinish::Canceled,
                Ok(Err(e)) => TaskFinish::Failed {
                    retry_at: line_retry_at(&claim, e.retryable()),
                    error: e.to_string(),
                },
            }
        }
    };
    let finished = finish_line_while_lease_lasts(store, &claim, &finish, lease_ms, &tag).await;
    if finished.is_ok() {
        crate::faults::point("task.committed");
    }
    let _ = std::fs::remove_dir_all(&work_dir);
    let state = match &finished {
        Ok(Some(t)) => {
            log_line_end(&tag, line, &finish, &t.state);
            t.state.clone()
        }
        Ok(None) | Err(_) => {
            remove_artifacts(store, &art_dir).await;
            "lost".to_string()
        }
    };
    match finished {
        Err(e) => {
            job_event!(error, &tag, "georeferencing", line = line + 1, error = %e, "line end not recorded");
            Err(e)
        }
        Ok(_) => Ok(Outcome::Line {
            job_id,
            line,
            state,
        }),
    }
}

/// Records the line's end, trying again while the database is away for up to a lease's
/// length (as a job's end is).
async fn finish_line_while_lease_lasts(
    store: &Store,
    claim: &ClaimedTask,
    finish: &TaskFinish,
    lease_ms: i64,
    tag: &JobTag,
) -> Result<Option<Task>, StoreError> {
    while_lease_lasts(
        lease_ms,
        || store.finish_task(claim, finish),
        |e| {
            job_event!(warn, tag, "georeferencing", line = claim.task.line + 1, error = %e,
            "line end not recorded yet: the database is away; trying again")
        },
    )
    .await
}

/// The event of a line's end, as the store recorded it.
fn log_line_end(tag: &JobTag, line: i64, finish: &TaskFinish, state: &str) {
    let line = line + 1;
    match finish {
        TaskFinish::Succeeded { artifacts, .. } => job_event!(
            info,
            tag,
            "georeferencing",
            line = line,
            artifacts = artifacts.len(),
            "line succeeded"
        ),
        TaskFinish::Failed { error, retry_at } => job_event!(
            warn,
            tag,
            "georeferencing",
            line = line,
            error = %error,
            retry_in_ms = retry_at.map(|at| (at - now_ms()).max(0)),
            state = %state,
            "line failed"
        ),
        TaskFinish::Canceled => {
            job_event!(info, tag, "georeferencing", line = line, "line canceled")
        }
        TaskFinish::HandedBack => job_event!(
            info,
            tag,
            "georeferencing",
            line = line,
            "line handed back to the queue at shutdown"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_s_artifact_folder_is_read_off_its_key() {
        assert_eq!(
            artifact_folder("j1", "artifacts/j1/l3-2/strip_04.las").as_deref(),
            Some("l3-2")
        );
        assert_eq!(
            artifact_folder("j1", "artifacts/j1/7/georef.json").as_deref(),
            Some("7")
        );
        assert_eq!(artifact_folder("j1", "artifacts/j2/7/georef.json"), None);
        assert_eq!(artifact_folder("j1", "artifacts/j1/georef.json"), None);
    }

    /// Workers whose data folders differ (hosts of a cluster) make the same key of the same
    /// inputs, so that a join on another host does not run the lines again; a replaced file
    /// (another stored path) changes it.
    #[test]
    fn the_inputs_key_does_not_depend_on_the_worker_s_data_folder() {
        let spec = JobSpec::Georeference {
            crs: None,
            format: crate::pipeline::georef::OutputFormat::Las,
        };
        let on = |root: &str, upload: &str| {
            let mut i = crate::jobs::kinds::tests::inputs();
            i.scans = vec![std::path::PathBuf::from(format!(
                "{root}/files/f1/{upload}-a.lmr"
            ))];
            i.trajectory = Some(std::path::PathBuf::from(format!(
                "{root}/files/f1/u2-t.sbet"
            )));
            inputs_key(&spec, &i, std::path::Path::new(root))
        };
        assert_eq!(on("/srv/host1", "u1"), on("/var/lib/host2", "u1"));
        assert_ne!(on("/srv/host1", "u1"), on("/srv/host1", "u3"));
    }
}
