//! A job split into tasks, one per line, that any worker may claim.
//!
//! A worker that claims a splittable job ([`Store::claim_job`]) makes its tasks
//! ([`Store::split_job`]) and lets the job go: it stays `running`, held by no one (no lease),
//! while workers claim its tasks ([`Store::claim_task`]). A task is claimed as a job is: its
//! `fence` goes up, it holds a lease its worker's heartbeat extends, and every later write of
//! that worker names the fence, so that a worker whose lease ran out can no longer change the
//! task. A task whose worker died is claimed again when its lease runs out, alone: the job's
//! other lines are not run again. When no task of the job is queued or running any more, the
//! job's lease is set to have run out (the job "settles"), and the next worker claims it as it
//! claims any job whose worker went away: it joins the lines' results, or ends the job as
//! failed with the lines' reasons, or as canceled.
//!
//! Tasks keep the job's progress: the mean of theirs, never going back. A cancel reaches every
//! task: queued ones end at once, running ones at their worker's next heartbeat. A retried job
//! keeps the tasks that succeeded and queues the others again; a task made from other inputs
//! (a file replaced, another calibration set) is made again ([`Task::inputs_key`]).

use super::jobs::ClaimedJob;
use super::records::*;
use super::{BeginWrite, Db, Result, Store, StoreError, now_ms, on_db};
use sqlx::Row;

/// A line of a job to be split.
#[derive(Clone, Debug)]
pub struct NewTask {
    /// From 0, in the flight's scan order.
    pub line: i64,
    /// The line's upload name.
    pub name: String,
}

/// A task a worker holds, with the fence its writes must carry, and its job.
#[derive(Clone, Debug)]
pub struct ClaimedTask {
    pub task: Task,
    pub job: Job,
    pub fence: i64,
    pub worker: String,
}

/// How an attempt at a task ended.
#[derive(Clone, Debug)]
pub enum TaskFinish {
    Succeeded {
        result: serde_json::Value,
        /// Artifacts already in place.
        artifacts: Vec<Artifact>,
    },
    /// Failed; queued again at `retry_at` when given, else for good.
    Failed {
        error: String,
        retry_at: Option<i64>,
    },
    Canceled,
    /// Given back (shutdown): queued again, the attempt not counted.
    HandedBack,
}

/// What the error of a task whose last attempt's worker stopped answering says.
const TASK_LEASE_EXPIRED: &str =
    "the worker running it stopped answering on its last attempt (lease expired)";

/// Lets a split job be claimed once none of its tasks is queued or running (inside the
/// transaction that ended the last one): its lease is set to have run out.
macro_rules! settle_split_job {
    ($ex:expr, $job_id:expr, $now:expr) => {
        sqlx::query(
            "UPDATE jobs SET lease_expires_at = 0, updated_at = $2 \
             WHERE id = $1 AND state = 'running' AND lease_expires_at IS NULL \
             AND EXISTS (SELECT 1 FROM job_tasks WHERE job_id = $1) \
             AND NOT EXISTS (SELECT 1 FROM job_tasks WHERE job_id = $1 AND state IN ('queued', 'running'))",
        )
        .bind($job_id)
        .bind($now)
        .execute($ex)
        .await
    };
}
pub(super) use settle_split_job;

/// The job's progress from its tasks' (the mean, never going back), and its stage.
macro_rules! job_progress_from_tasks {
    ($ex:expr, $job_id:expr, $stage:expr, $now:expr) => {
        sqlx::query(
            "UPDATE jobs SET progress = (SELECT CASE WHEN AVG(t.progress) > jobs.progress THEN AVG(t.progress) \
             ELSE jobs.progress END FROM job_tasks t WHERE t.job_id = $1), stage = $2, updated_at = $3 \
             WHERE id = $1 AND state = 'running' AND lease_expires_at IS NULL RETURNING cancel_requested",
        )
        .bind($job_id)
        .bind($stage)
        .bind($now)
        .fetch_optional($ex)
        .await
    };
}

fn protocol(e: StoreError) -> sqlx::Error {
    sqlx::Error::Protocol(e.to_string())
}

impl Store {
    /// The job's tasks, by line (none when it was not split).
    pub async fn tasks(&self, job_id: &str) -> Result<Vec<Task>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM job_tasks WHERE job_id = $1 ORDER BY line")
                .bind(job_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(Task::from_row).collect()
        })
    }

    /// The attempts at the job's tasks, by line and then oldest first.
    pub async fn task_attempts(&self, job_id: &str) -> Result<Vec<TaskAttempt>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM task_attempts WHERE job_id = $1 ORDER BY line, fence")
                .bind(job_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(TaskAttempt::from_row).collect()
        })
    }

    /// Splits the claimed job into `lines` and lets it go (no lease; the claim neither counted
    /// nor kept among the job's attempts). A line's task made from the same `inputs_key` is kept as it is; any
    /// other is queued afresh (its fence goes on rising); tasks beyond the lines are removed.
    /// `Ok(None)` when the fence is stale: nothing was written.
    pub async fn split_job(
        &self,
        claim: &ClaimedJob,
        inputs_key: &str,
        lines: &[NewTask],
    ) -> Result<Option<Job>> {
        let now = now_ms();
        let id = &claim.job.id;
        let res: std::result::Result<Option<Job>, sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin_write().await?;
                let row = sqlx::query(
                    "UPDATE jobs SET lease_owner = NULL, lease_expires_at = NULL, attempts = attempts - 1, \
                     stage = 'georeferencing', updated_at = $1 \
                     WHERE id = $2 AND fence = $3 AND state = 'running' RETURNING *",
                )
                .bind(now)
                .bind(id)
                .bind(claim.fence)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(row) = row else {
                    return Ok(None);
                };
                let job = Job::from_row(&row).map_err(protocol)?;
                // a line made from the same inputs is kept as it is; any other is queued
                // afresh, its fence going on rising
                for t in lines {
                    sqlx::query(
                        "INSERT INTO job_tasks (job_id, line, name, inputs_key, state, progress, attempts, max_attempts, \
                         run_after, fence, updated_at) VALUES ($1, $2, $3, $4, 'queued', 0, 0, $5, $6, 0, $6) \
                         ON CONFLICT (job_id, line) DO UPDATE SET name = excluded.name, inputs_key = excluded.inputs_key, \
                         state = 'queued', progress = 0, attempts = 0, max_attempts = excluded.max_attempts, \
                         run_after = excluded.run_after, lease_owner = NULL, lease_expires_at = NULL, worker = NULL, \
                         error = NULL, result = NULL, artifacts = NULL, started_at = NULL, finished_at = NULL, \
                         updated_at = excluded.updated_at WHERE job_tasks.inputs_key <> excluded.inputs_key",
                    )
                    .bind(id)
                    .bind(t.line)
                    .bind(&t.name)
                    .bind(inputs_key)
                    .bind(job.max_attempts)
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
                }
                let n = i64::try_from(lines.len()).unwrap_or(i64::MAX);
                sqlx::query("DELETE FROM task_attempts WHERE job_id = $1 AND line >= $2")
                    .bind(id)
                    .bind(n)
                    .execute(&mut *tx)
                    .await?;
                sqlx::query("DELETE FROM job_tasks WHERE job_id = $1 AND line >= $2")
                    .bind(id)
                    .bind(n)
                    .execute(&mut *tx)
                    .await?;
                // the split is no attempt at the job: the job's attempts are those that may
                // end it (here, the join), the lines' are their own
                sqlx::query("DELETE FROM job_attempts WHERE job_id = $1 AND fence = $2")
                    .bind(id)
                    .bind(claim.fence)
                    .execute(&mut *tx)
                    .await?;
                // every task may have been kept, ended: the job is then to be joined
                settle_split_job!(&mut *tx, id, now)?;
                tx.commit().await?;
                Ok(Some(job))
            }
            .await
        });
        Ok(res?)
    }

    /// Claims the next task that is due (or whose lease ran out) for `lease_ms`. First ends
    /// the tasks that cannot run again: those whose lease ran out on their last attempt
    /// (failed) and those of a job asked to cancel (canceled).
    pub async fn claim_task(&self, worker: &str, lease_ms: i64) -> Result<Option<ClaimedTask>> {
        let now = now_ms();
        let lock = match self.db {
            Db::Postgres(_) => " FOR UPDATE OF t SKIP LOCKED",
            Db::Sqlite(_) => "",
        };
        let sql = format!(
            "UPDATE job_tasks SET state = 'running', attempts = attempts + 1, fence = fence + 1, lease_owner = $2, \
             lease_expires_at = $3, worker = $2, started_at = COALESCE(started_at, $1), progress = 0, error = NULL, \
             updated_at = $1 WHERE (job_id, line) = (SELECT t.job_id, t.line FROM job_tasks t JOIN jobs j ON j.id = t.job_id \
             WHERE j.state = 'running' AND j.cancel_requested = 0 AND j.lease_expires_at IS NULL \
             AND ((t.state = 'queued' AND t.run_after <= $1) OR (t.state = 'running' AND t.lease_expires_at < $1)) \
             ORDER BY j.created_at, t.job_id, t.line LIMIT 1{lock}) RETURNING *"
        );
        let res: std::result::Result<Option<ClaimedTask>, sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin_write().await?;
                let ended = sqlx::query(
                    "UPDATE job_tasks SET state = CASE WHEN attempts >= max_attempts THEN 'failed' ELSE 'canceled' END, \
                     error = CASE WHEN attempts >= max_attempts THEN $2 ELSE NULL END, \
                     finished_at = $1, updated_at = $1, lease_owner = NULL, lease_expires_at = NULL \
                     WHERE state = 'running' AND lease_expires_at < $1 AND (attempts >= max_attempts \
                     OR job_id IN (SELECT id FROM jobs WHERE cancel_requested = 1)) RETURNING job_id, line, fence, state",
                )
                .bind(now)
                .bind(TASK_LEASE_EXPIRED)
                .fetch_all(&mut *tx)
                .await?;
                for r in &ended {
                    let job_id: String = r.try_get("job_id")?;
                    let state: String = r.try_get("state")?;
                    sqlx::query(
                        "UPDATE task_attempts SET finished_at = $1, outcome = $2 WHERE job_id = $3 AND line = $4 AND fence = $5",
                    )
                    .bind(now)
                    .bind(if state == "failed" { "lease expired" } else { "canceled" })
                    .bind(&job_id)
                    .bind(r.try_get::<i64, _>("line")?)
                    .bind(r.try_get::<i64, _>("fence")?)
                    .execute(&mut *tx)
                    .await?;
                    settle_split_job!(&mut *tx, &job_id, now)?;
                }
                let row = sqlx::query(sqlx::AssertSqlSafe(sql))
                    .bind(now)
                    .bind(worker)
                    .bind(now + lease_ms)
                    .fetch_optional(&mut *tx)
                    .await?;
                let Some(row) = row else {
                    tx.commit().await?;
                    return Ok(None);
                };
                let task = Task::from_row(&row).map_err(protocol)?;
                sqlx::query(
                    "INSERT INTO task_attempts (job_id, line, fence, attempt, worker, started_at) VALUES ($1, $2, $3, $4, $5, $6)",
                )
                .bind(&task.job_id)
                .bind(task.line)
                .bind(task.fence)
                .bind(task.attempts)
                .bind(worker)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                let job_row = sqlx::query("SELECT * FROM jobs WHERE id = $1")
                    .bind(&task.job_id)
                    .fetch_one(&mut *tx)
                    .await?;
                let job = Job::from_row(&job_row).map_err(protocol)?;
                tx.commit().await?;
                Ok(Some(ClaimedTask {
                    fence: task.fence,
                    worker: worker.to_string(),
                    task,
                    job,
                }))
            }
            .await
        });
        Ok(res?)
    }

    /// Extends the task's lease and records its progress, and the job's. `Ok(None)`: the
    /// lease is lost; `Ok(Some(stop))`: held, and whether the job asks its tasks to stop (a
    /// cancel, or the job no longer waiting on them).
    pub async fn task_heartbeat(
        &self,
        claim: &ClaimedTask,
        lease_ms: i64,
        stage: &str,
        progress: f64,
    ) -> Result<Option<bool>> {
        let now = now_ms();
        let res: std::result::Result<Option<bool>, sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin_write().await?;
                let held = sqlx::query(
                    "UPDATE job_tasks SET lease_expires_at = $1, progress = $2, updated_at = $3 \
                     WHERE job_id = $4 AND line = $5 AND fence = $6 AND state = 'running' RETURNING line",
                )
                .bind(now + lease_ms)
                .bind(progress.clamp(0.0, 1.0))
                .bind(now)
                .bind(&claim.task.job_id)
                .bind(claim.task.line)
                .bind(claim.fence)
                .fetch_optional(&mut *tx)
                .await?;
                if held.is_none() {
                    return Ok(None);
                }
                let job = job_progress_from_tasks!(&mut *tx, &claim.task.job_id, stage, now)?;
                tx.commit().await?;
                Ok(Some(match job {
                    Some(r) => r.try_get::<i64, _>("cancel_requested")? != 0,
                    None => true,
                }))
            }
            .await
        });
        Ok(res?)
    }

    /// Ends an attempt at a task, and lets its job be joined when it was the last one to end.
    /// `Ok(None)` when the fence is stale: nothing was written.
    pub async fn finish_task(
        &self,
        claim: &ClaimedTask,
        finish: &TaskFinish,
    ) -> Result<Option<Task>> {
        let now = now_ms();
        let (job_id, line, fence) = (&claim.task.job_id, claim.task.line, claim.fence);
        let (outcome, error_text): (&str, Option<String>) = match finish {
            TaskFinish::Succeeded { .. } => ("succeeded", None),
            TaskFinish::Failed { error, retry_at } => (
                if retry_at.is_some() {
                    "failed, retried"
                } else {
                    "failed"
                },
                Some(error.clone()),
            ),
            TaskFinish::Canceled => ("canceled", None),
            TaskFinish::HandedBack => ("handed back", None),
        };
        let keyed =
            "WHERE job_id = $1 AND line = $2 AND fence = $3 AND state = 'running' RETURNING *";
        let res: std::result::Result<Option<Task>, sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin_write().await?;
                let q = match finish {
                    TaskFinish::Succeeded { result, artifacts } => sqlx::query(sqlx::AssertSqlSafe(format!(
                        "UPDATE job_tasks SET state = 'succeeded', progress = 1, result = $4, artifacts = $5, error = NULL, \
                         finished_at = $6, updated_at = $6, lease_owner = NULL, lease_expires_at = NULL {keyed}"
                    )))
                    .bind(job_id)
                    .bind(line)
                    .bind(fence)
                    .bind(result.to_string())
                    .bind(artifacts_to_json(artifacts).to_string())
                    .bind(now),
                    TaskFinish::Failed { error, retry_at: Some(at) } => sqlx::query(sqlx::AssertSqlSafe(format!(
                        "UPDATE job_tasks SET state = 'queued', error = $4, run_after = $5, updated_at = $6, \
                         lease_owner = NULL, lease_expires_at = NULL {keyed}"
                    )))
                    .bind(job_id)
                    .bind(line)
                    .bind(fence)
                    .bind(error)
                    .bind(*at)
                    .bind(now),
                    TaskFinish::Failed { error, retry_at: None } => sqlx::query(sqlx::AssertSqlSafe(format!(
                        "UPDATE job_tasks SET state = 'failed', error = $4, finished_at = $5, updated_at = $5, \
                         lease_owner = NULL, lease_expires_at = NULL {keyed}"
                    )))
                    .bind(job_id)
                    .bind(line)
                    .bind(fence)
                    .bind(error)
                    .bind(now),
                    TaskFinish::Canceled => sqlx::query(sqlx::AssertSqlSafe(format!(
                        "UPDATE job_tasks SET state = 'canceled', finished_at = $4, updated_at = $4, \
                         lease_owner = NULL, lease_expires_at = NULL {keyed}"
                    )))
                    .bind(job_id)
                    .bind(line)
                    .bind(fence)
                    .bind(now),
                    TaskFinish::HandedBack => sqlx::query(sqlx::AssertSqlSafe(format!(
                        "UPDATE job_tasks SET state = 'queued', attempts = attempts - 1, progress = 0, run_after = $4, \
                         updated_at = $4, lease_owner = NULL, lease_expires_at = NULL {keyed}"
                    )))
                    .bind(job_id)
                    .bind(line)
                    .bind(fence)
                    .bind(now),
                };
                let Some(row) = q.fetch_optional(&mut *tx).await? else {
                    return Ok(None);
                };
                let task = Task::from_row(&row).map_err(protocol)?;
                sqlx::query(
                    "UPDATE task_attempts SET finished_at = $1, outcome = $2, error = $3 WHERE job_id = $4 AND line = $5 AND fence = $6",
                )
                .bind(now)
                .bind(outcome)
                .bind(&error_text)
                .bind(job_id)
                .bind(line)
                .bind(fence)
                .execute(&mut *tx)
                .await?;
                let stage = claim.job.stage.clone().unwrap_or_else(|| "georeferencing".into());
                job_progress_from_tasks!(&mut *tx, job_id, &stage, now)?;
                settle_split_job!(&mut *tx, job_id, now)?;
                tx.commit().await?;
                Ok(Some(task))
            }
            .await
        });
        Ok(res?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_task_s_artifacts_round_trip_through_its_row() {
        let a = Artifact {
            job_id: "j".into(),
            name: "strip_01.las".into(),
            kind: "point_cloud".into(),
            bytes: 1234,
            sha256: "ab".repeat(32),
            content_type: "application/vnd.las".into(),
            path: "artifacts/j/l0-1/strip_01.las".into(),
            created_at: 17,
        };
        let v = artifacts_to_json(std::slice::from_ref(&a));
        let back = artifacts_from_json(&v, "j").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back.len(), 1);
        let b = &back[0];
        assert_eq!(
            (
                &b.job_id,
                &b.name,
                &b.kind,
                b.bytes,
                &b.sha256,
                &b.content_type,
                &b.path,
                b.created_at
            ),
            (
                &a.job_id,
                &a.name,
                &a.kind,
                a.bytes,
                &a.sha256,
                &a.content_type,
                &a.path,
                a.created_at
            )
        );
        let err = artifacts_from_json(&serde_json::json!([{"name": 1}]), "j");
        assert!(matches!(err, Err(StoreError::Corrupt(_))), "{err:?}");
    }
}
