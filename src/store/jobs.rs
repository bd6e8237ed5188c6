//! The job queue in the database.
//!
//! A job is claimed by one worker at a time: the claim sets `state = 'running'`, bumps the
//! `fence` and sets a lease that the worker's heartbeat extends. Every later write by that
//! worker names the fence it was given, so a worker whose lease expired (and whose job another
//! worker claimed, with a higher fence) can no longer change the job, its artifacts or its
//! calibration sets. Expired leases are claimed like queued jobs: a killed worker loses
//! nothing but the attempt it was on.

use super::records::*;
use super::{BeginWrite, Db, Result, Store, StoreError, new_id, now_ms, on_db};
use sqlx::Row;

/// A job a worker holds, with the fence its writes must carry.
#[derive(Clone, Debug)]
pub struct ClaimedJob {
    pub job: Job,
    pub fence: i64,
    pub worker: String,
}

/// How an attempt ended.
#[derive(Clone, Debug)]
pub enum JobFinish {
    Succeeded {
        result: serde_json::Value,
        /// Artifacts already moved to their final paths.
        artifacts: Vec<Artifact>,
        /// A calibration set to add to the flight's sensor, its source this job.
        calibration: Option<(String, NewCalibration)>,
    },
    /// Failed; queued again at `retry_at` when given, else for good.
    Failed {
        error: String,
        retry_at: Option<i64>,
    },
    Canceled,
    /// Given back unstarted (shutdown): queued again, the attempt not counted.
    HandedBack,
}

/// What a finished attempt changed.
#[derive(Clone, Debug)]
pub struct FinishedJob {
    pub job: Job,
    pub calibration_version: Option<i64>,
}

const CLAIMABLE: &str =
    "(state = 'queued' AND run_after <= $1) OR (state = 'running' AND lease_expires_at < $1)";

/// Records the start of an attempt (inside the claim's transaction).
macro_rules! record_attempt_start {
    ($ex:expr, $job:expr, $worker:expr, $now:expr) => {
        sqlx::query(
            "INSERT INTO job_attempts (job_id, fence, attempt, worker, started_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&$job.id)
        .bind($job.fence)
        .bind($job.attempts)
        .bind($worker)
        .bind($now)
        .execute($ex)
        .await
    };
}

/// Queues the callback of a job that ended: its final state, as `GET /v1/jobs/{id}` shows
/// its core (inside the transaction that ends it).
macro_rules! enqueue_callback {
    ($ex:expr, $job:expr, $url:expr, $calibration_version:expr, $now:expr) => {
        sqlx::query(
            "INSERT INTO outbox (id, org_id, job_id, url, body, state, attempts, next_attempt_at, created_at) \
             VALUES ($1, $2, $3, $4, $5, 'pending', 0, $6, $6)",
        )
        .bind(new_id())
        .bind(&$job.org_id)
        .bind(&$job.id)
        .bind($url)
        .bind(callback_body(&$job, $calibration_version, $now))
        .bind($now)
        .execute($ex)
        .await
    };
}

impl Store {
    /// Queues a job. With an idempotency key already used by the organisation, returns the
    /// job made then and `false`.
    pub async fn create_job(&self, org_id: &str, new: &NewJob) -> Result<(Job, bool)> {
        if let Some(key) = &new.idempotency_key
            && let Some(j) = self.job_by_idempotency_key(org_id, key).await?
        {
            return Ok((j, false));
        }
        let id = new_id();
        let now = now_ms();
        let res = on_db!(self, pool => {
            sqlx::query(
                "INSERT INTO jobs (id, org_id, flight_id, type, params, state, progress, attempts, max_attempts, run_after, \
                 fence, cancel_requested, callback_url, idempotency_key, created_at, updated_at) \
                 VALUES ($1, $2, $3, $4, $5, 'queued', 0, 0, $6, $7, 0, 0, $8, $9, $7, $7)",
            )
            .bind(&id)
            .bind(org_id)
            .bind(&new.flight_id)
            .bind(&new.job_type)
            .bind(new.params.to_string())
            .bind(new.max_attempts)
            .bind(now)
            .bind(&new.callback_url)
            .bind(&new.idempotency_key)
            .execute(pool)
            .await
            .map(|_| ())
        });
        match res {
            Ok(_) => {}
            Err(sqlx::Error::Database(d)) if d.is_unique_violation() => {
                // the same key, sent twice at once: the other request won
                if let Some(key) = &new.idempotency_key
                    && let Some(j) = self.job_by_idempotency_key(org_id, key).await?
                {
                    return Ok((j, false));
                }
                return Err(StoreError::Conflict("job id collision".into()));
            }
            Err(e) => return Err(e.into()),
        }
        let job = self
            .job_any(&id)
            .await?
            .ok_or_else(|| StoreError::Corrupt("job vanished".into()))?;
        Ok((job, true))
    }

    async fn job_by_idempotency_key(&self, org_id: &str, key: &str) -> Result<Option<Job>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM jobs WHERE org_id = $1 AND idempotency_key = $2")
                .bind(org_id)
                .bind(key)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Job::from_row).transpose()
        })
    }

    /// A job of the organisation.
    pub async fn job(&self, org_id: &str, id: &str) -> Result<Option<Job>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM jobs WHERE id = $1 AND org_id = $2")
                .bind(id)
                .bind(org_id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Job::from_row).transpose()
        })
    }

    /// A job whatever its organisation (workers, tests).
    pub async fn job_any(&self, id: &str) -> Result<Option<Job>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Job::from_row).transpose()
        })
    }

    pub async fn jobs_of_flight(&self, flight_id: &str) -> Result<Vec<Job>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM jobs WHERE flight_id = $1 ORDER BY created_at, id")
                .bind(flight_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(Job::from_row).collect()
        })
    }

    /// The attempts made at a job, oldest first.
    pub async fn job_attempts(&self, job_id: &str) -> Result<Vec<JobAttempt>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM job_attempts WHERE job_id = $1 ORDER BY fence")
                .bind(job_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(JobAttempt::from_row).collect()
        })
    }

    /// Claims the next job that is due (or whose lease expired) for `lease_ms`.
    pub async fn claim_job(&self, worker: &str, lease_ms: i64) -> Result<Option<ClaimedJob>> {
        let now = now_ms();
        // a split job whose lines have all ended (held by no one, its lease set to have run
        // out: `tasks::settle_split_job`) is claimed to be joined, its progress kept
        let set = "SET state = 'running', attempts = attempts + 1, fence = fence + 1, lease_owner = $2, \
                   lease_expires_at = $3, started_at = COALESCE(started_at, $1), updated_at = $1, \
                   stage = CASE WHEN lease_owner IS NULL AND lease_expires_at = 0 THEN 'joining' ELSE 'starting' END, \
                   progress = CASE WHEN lease_owner IS NULL AND lease_expires_at = 0 THEN progress ELSE 0 END, error = NULL";
        // PostgreSQL: other claimers skip the locked row; SQLite: the transaction holds the
        // write lock from its BEGIN IMMEDIATE, so claims are one at a time
        let lock = match self.db {
            Db::Postgres(_) => " FOR UPDATE SKIP LOCKED",
            Db::Sqlite(_) => "",
        };
        let sql = format!(
            "UPDATE jobs {set} WHERE id = (SELECT id FROM jobs WHERE {CLAIMABLE} \
             ORDER BY run_after, created_at LIMIT 1{lock}) RETURNING *"
        );
        let job = on_db!(self, pool => {
            let mut tx = pool.begin_write().await?;
            let row = sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(now)
                .bind(worker)
                .bind(now + lease_ms)
                .fetch_optional(&mut *tx)
                .await?;
            let job = row.as_ref().map(Job::from_row).transpose()?;
            if let Some(j) = &job {
                record_attempt_start!(&mut *tx, j, worker, now)?;
            }
            tx.commit().await?;
            job
        });
        Ok(job.map(|job| ClaimedJob {
            fence: job.fence,
            worker: worker.to_string(),
            job,
        }))
    }

    /// Extends the lease and records progress. `Ok(None)`: the lease is lost (another worker
    /// holds the job, or it ended); `Ok(Some(cancel))`: held, and whether a cancel was asked.
    pub async fn heartbeat(
        &self,
        claim: &ClaimedJob,
        lease_ms: i64,
        stage: &str,
        progress: f64,
    ) -> Result<Option<bool>> {
        let now = now_ms();
        on_db!(self, pool => {
            let row = sqlx::query(
                "UPDATE jobs SET lease_expires_at = $1, stage = $2, progress = $3, updated_at = $4 \
                 WHERE id = $5 AND fence = $6 AND state = 'running' RETURNING cancel_requested",
            )
            .bind(now + lease_ms)
            .bind(stage)
            .bind(progress.clamp(0.0, 1.0))
            .bind(now)
            .bind(&claim.job.id)
            .bind(claim.fence)
            .fetch_optional(pool)
            .await?;
            match row {
                None => Ok(None),
                Some(r) => Ok(Some(r.try_get::<i64, _>("cancel_requested")? != 0)),
            }
        })
    }

    /// Ends an attempt. `Ok(None)` when the fence is stale: nothing was written.
    pub async fn finish_job(
        &self,
        claim: &ClaimedJob,
        finish: &JobFinish,
    ) -> Result<Option<FinishedJob>> {
        let now = now_ms();
        let id = &claim.job.id;
        let (outcome, error_text): (&str, Option<String>) = match finish {
            JobFinish::Succeeded { .. } => ("succeeded", None),
            JobFinish::Failed { error, retry_at } => (
                if retry_at.is_some() {
                    "failed, retried"
                } else {
                    "failed"
                },
                Some(error.clone()),
            ),
            JobFinish::Canceled => ("canceled", None),
            JobFinish::HandedBack => ("handed back", None),
        };
        let res: std::result::Result<Option<FinishedJob>, sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin_write().await?;
                // a stale fence rolls this back with the rest
                let mut calibration_version = None;
                if let JobFinish::Succeeded { calibration: Some((sensor_id, c)), .. } = finish {
                    let r = sqlx::query(
                        "INSERT INTO calibration_sets (sensor_id, version, valid_from, calibration, source, source_job_id, note, created_at) \
                         SELECT $1, COALESCE(MAX(version), 0) + 1, $2, $3, $4, $5, $6, $7 FROM calibration_sets WHERE sensor_id = $1 \
                         RETURNING version",
                    )
                    .bind(sensor_id)
                    .bind(c.valid_from)
                    .bind(c.calibration.to_string())
                    .bind(&c.source)
                    .bind(&c.source_job_id)
                    .bind(&c.note)
                    .bind(now)
                    .fetch_one(&mut *tx)
                    .await?;
                    calibration_version = Some(r.try_get::<i64, _>("version")?);
                }
                let result_text = match finish {
                    JobFinish::Succeeded { result, .. } => {
                        let mut r = result.clone();
                        if let (Some(v), Some(m)) = (calibration_version, r.as_object_mut()) {
                            m.insert("calibration_version".into(), serde_json::json!(v));
                        }
                        r.to_string()
                    }
                    _ => String::new(),
                };
                let fence = claim.fence;
                let q = match finish {
                    JobFinish::Succeeded { .. } => sqlx::query(
                        "UPDATE jobs SET state = 'succeeded', stage = 'done', progress = 1, result = $1, error = NULL, \
                         finished_at = $2, updated_at = $2, lease_owner = NULL, lease_expires_at = NULL \
                         WHERE id = $3 AND fence = $4 AND state = 'running' RETURNING *",
                    )
                    .bind(&result_text)
                    .bind(now)
                    .bind(id)
                    .bind(fence),
                    JobFinish::Failed { error, retry_at: Some(at) } => sqlx::query(
                        "UPDATE jobs SET state = 'queued', stage = 'waiting to retry', error = $1, run_after = $5, \
                         updated_at = $2, lease_owner = NULL, lease_expires_at = NULL \
                         WHERE id = $3 AND fence = $4 AND state = 'running' RETURNING *",
                    )
                    .bind(error)
                    .bind(now)
                    .bind(id)
                    .bind(fence)
                    .bind(*at),
                    JobFinish::Failed { error, retry_at: None } => sqlx::query(
                        "UPDATE jobs SET state = 'failed', stage = 'failed', error = $1, finished_at = $2, updated_at = $2, \
                         lease_owner = NULL, lease_expires_at = NULL \
                         WHERE id = $3 AND fence = $4 AND state = 'running' RETURNING *",
                    )
                    .bind(error)
                    .bind(now)
                    .bind(id)
                    .bind(fence),
                    JobFinish::Canceled => sqlx::query(
                        "UPDATE jobs SET state = 'canceled', stage = 'canceled', finished_at = $1, updated_at = $1, \
                         lease_owner = NULL, lease_expires_at = NULL \
                         WHERE id = $2 AND fence = $3 AND state = 'running' RETURNING *",
                    )
                    .bind(now)
                    .bind(id)
                    .bind(fence),
                    JobFinish::HandedBack => sqlx::query(
                        "UPDATE jobs SET state = 'queued', stage = 'queued', attempts = attempts - 1, run_after = $1, \
                         updated_at = $1, lease_owner = NULL, lease_expires_at = NULL \
                         WHERE id = $2 AND fence = $3 AND state = 'running' RETURNING *",
                    )
                    .bind(now)
                    .bind(id)
                    .bind(fence),
                };
                let Some(row) = q.fetch_optional(&mut *tx).await? else {
                    return Ok(None);
                };
                let job = Job::from_row(&row).map_err(|e| sqlx::Error::Protocol(e.to_string()))?;
                if let JobFinish::Succeeded { artifacts, .. } = finish {
                    for a in artifacts {
                        sqlx::query(
                            "INSERT INTO artifacts (job_id, name, kind, bytes, sha256, content_type, path, created_at) \
                             VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
                        )
                        .bind(id)
                        .bind(&a.name)
                        .bind(&a.kind)
                        .bind(a.bytes)
                        .bind(&a.sha256)
                        .bind(&a.content_type)
                        .bind(&a.path)
                        .bind(now)
                        .execute(&mut *tx)
                        .await?;
                    }
                }
                sqlx::query(
                    "UPDATE job_attempts SET finished_at = $1, outcome = $2, error = $3 WHERE job_id = $4 AND fence = $5",
                )
                .bind(now)
                .bind(outcome)
                .bind(&error_text)
                .bind(id)
                .bind(claim.fence)
                .execute(&mut *tx)
                .await?;
                if job.is_terminal()
                    && let Some(url) = &job.callback_url
                {
                    enqueue_callback!(&mut *tx, job, url, calibration_version, now)?;
                }
                tx.commit().await?;
                Ok(Some(FinishedJob { job, calibration_version }))
            }
            .await
        });
        Ok(res?)
    }

    /// Ends, for good, running jobs whose lease expired with no attempt left.
    pub async fn fail_exhausted(&self) -> Result<Vec<Job>> {
        let now = now_ms();
        let res: std::result::Result<Vec<Job>, sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin_write().await?;
                let rows = sqlx::query(
                    "UPDATE jobs SET state = 'failed', stage = 'failed', \
                     error = 'the worker running it stopped answering on its last attempt (lease expired)', \
                     finished_at = $1, updated_at = $1, lease_owner = NULL, lease_expires_at = NULL \
                     WHERE state = 'running' AND lease_expires_at < $1 AND attempts >= max_attempts RETURNING *",
                )
                .bind(now)
                .fetch_all(&mut *tx)
                .await?;
                let mut jobs = Vec::new();
                for r in &rows {
                    let job = Job::from_row(r).map_err(|e| sqlx::Error::Protocol(e.to_string()))?;
                    sqlx::query(
                        "UPDATE job_attempts SET finished_at = $1, outcome = 'lease expired' WHERE job_id = $2 AND fence = $3",
                    )
                    .bind(now)
                    .bind(&job.id)
                    .bind(job.fence)
                    .execute(&mut *tx)
                    .await?;
                    if let Some(url) = &job.callback_url {
                        enqueue_callback!(&mut *tx, job, url, None::<i64>, now)?;
                    }
                    jobs.push(job);
                }
                tx.commit().await?;
                Ok(jobs)
            }
            .await
        });
        Ok(res?)
    }

    /// Cancels a queued job at once, or asks a running one to stop. `Err(Conflict)` when the
    /// job has ended.
    pub async fn cancel_job(&self, org_id: &str, id: &str) -> Result<Option<Job>> {
        let now = now_ms();
        let Some(job) = self.job(org_id, id).await? else {
            return Ok(None);
        };
        if job.is_terminal() {
            return Err(StoreError::Conflict(format!(
                "the job has already {}",
                job.state
            )));
        }
        let res: std::result::Result<(), sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin_write().await?;
                let row = sqlx::query(
                    "UPDATE jobs SET state = 'canceled', stage = 'canceled', finished_at = $1, updated_at = $1, cancel_requested = 1 \
                     WHERE id = $2 AND state = 'queued' RETURNING *",
                )
                .bind(now)
                .bind(id)
                .fetch_optional(&mut *tx)
                .await?;
                match row {
                    Some(r) => {
                        let job = Job::from_row(&r).map_err(|e| sqlx::Error::Protocol(e.to_string()))?;
                        if let Some(url) = &job.callback_url {
                            enqueue_callback!(&mut *tx, job, url, None::<i64>, now)?;
                        }
                    }
                    None => {
                        sqlx::query(
                            "UPDATE jobs SET cancel_requested = 1, updated_at = $1 WHERE id = $2 AND state = 'running'",
                        )
                        .bind(now)
                        .bind(id)
                        .execute(&mut *tx)
                        .await?;
                        // a split job's queued lines end at once, its running ones at their
                        // next heartbeat; with none running, it is to be ended now
                        sqlx::query(
                            "UPDATE job_tasks SET state = 'canceled', finished_at = $1, updated_at = $1 \
                             WHERE job_id = $2 AND state = 'queued'",
                        )
                        .bind(now)
                        .bind(id)
                        .execute(&mut *tx)
                        .await?;
                        super::tasks::settle_split_job!(&mut *tx, id, now)?;
                    }
                }
                tx.commit().await
            }
            .await
        });
        res?;
        self.job(org_id, id).await
    }

    /// Queues a failed or canceled job again, with `extra_attempts` more attempts.
    pub async fn retry_job(
        &self,
        org_id: &str,
        id: &str,
        extra_attempts: i64,
    ) -> Result<Option<Job>> {
        let now = now_ms();
        let Some(job) = self.job(org_id, id).await? else {
            return Ok(None);
        };
        let n = on_db!(self, pool => {
            let mut tx = pool.begin_write().await?;
            let n = sqlx::query(
                "UPDATE jobs SET state = 'queued', stage = 'queued', progress = 0, error = NULL, result = NULL, \
                 cancel_requested = 0, run_after = $1, finished_at = NULL, updated_at = $1, max_attempts = attempts + $2 \
                 WHERE id = $3 AND org_id = $4 AND state IN ('failed', 'canceled')",
            )
            .bind(now)
            .bind(extra_attempts)
            .bind(id)
            .bind(org_id)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            // a split job's lines that did not succeed run again, with as many attempts;
            // those that did are kept
            sqlx::query(
                "UPDATE job_tasks SET state = 'queued', progress = 0, attempts = 0, max_attempts = $2, error = NULL, \
                 run_after = $1, finished_at = NULL, updated_at = $1 \
                 WHERE job_id = $3 AND state IN ('failed', 'canceled') AND $4 > 0",
            )
            .bind(now)
            .bind(extra_attempts)
            .bind(id)
            .bind(i64::try_from(n).unwrap_or(0))
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            n
        });
        if n == 0 {
            return Err(StoreError::Conflict(format!(
                "only a failed or canceled job can be retried; this one is {}",
                job.state
            )));
        }
        self.job(org_id, id).await
    }

    /// Jobs by type and state (for metrics).
    pub async fn job_counts(&self) -> Result<Vec<(String, String, i64)>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT type, state, COUNT(*) AS n FROM jobs GROUP BY type, state ORDER BY type, state")
                .fetch_all(pool)
                .await?;
            rows.iter()
                .map(|r| Ok((r.try_get("type")?, r.try_get("state")?, r.try_get("n")?)))
                .collect::<std::result::Result<Vec<_>, sqlx::Error>>()
                .map_err(StoreError::from)
        })
    }

    /// Run time (s) of succeeded jobs, per type: counts at or below each bound, sum, count.
    pub async fn job_duration_histogram(
        &self,
        bounds_s: &[f64],
    ) -> Result<Vec<(String, Vec<i64>, f64, i64)>> {
        let mut cols = String::new();
        for (i, b) in bounds_s.iter().enumerate() {
            let ms = (b * 1000.0).round() as i64;
            cols.push_str(&format!(
                "SUM(CASE WHEN finished_at - started_at <= {ms} THEN 1 ELSE 0 END) AS b{i}, "
            ));
        }
        let sql = format!(
            "SELECT type, {cols} SUM(finished_at - started_at) AS total_ms, COUNT(*) AS n FROM jobs \
             WHERE state = 'succeeded' AND started_at IS NOT NULL AND finished_at IS NOT NULL GROUP BY type ORDER BY type"
        );
        let sql = match self.db {
            // PostgreSQL sums BIGINTs as NUMERIC
            Db::Postgres(_) => sql
                .replace("ELSE 0 END)", "ELSE 0 END)::BIGINT")
                .replace("started_at) AS total_ms", "started_at)::BIGINT AS total_ms"),
            Db::Sqlite(_) => sql,
        };
        on_db!(self, pool => {
            let rows = sqlx::query(sqlx::AssertSqlSafe(sql)).fetch_all(pool).await?;
            let mut out = Vec::new();
            for r in &rows {
                let mut counts = Vec::new();
                for i in 0..bounds_s.len() {
                    counts.push(r.try_get::<i64, _>(format!("b{i}").as_str())?);
                }
                let total: i64 = r.try_get("total_ms")?;
                out.push((r.try_get("type")?, counts, total as f64 / 1000.0, r.try_get("n")?));
            }
            Ok(out)
        })
    }
}

fn callback_body(job: &Job, calibration_version: Option<i64>, now: i64) -> String {
    serde_json::json!({
        "event": "job.finished",
        "job_id": job.id,
        "flight_id": job.flight_id,
        "type": job.job_type,
        "state": job.state,
        "attempts": job.attempts,
        "error": job.error,
        "result": job.result,
        "calibration_version": calibration_version,
        "finished_at": crate::api::time::format_ms(job.finished_at.unwrap_or(now)),
    })
    .to_string()
}
