//! Organisations and keys, sensors and their calibration sets, flights, files, uploads,
//! artifacts. Every read of an organisation's resource filters by that organisation, so an id
//! of another organisation is simply not found.

use super::records::*;
use super::{BeginWrite, Result, Store, StoreError, fill_random, hex, new_id, now_ms, on_db};

fn is_unique_violation(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => d.is_unique_violation(),
        _ => false,
    }
}

impl Store {
    // ----- organisations and keys

    /// The organisation of that name, created when missing.
    pub async fn ensure_org(&self, name: &str) -> Result<Org> {
        if let Some(o) = self.org_by_name(name).await? {
            return Ok(o);
        }
        let mut secret = [0u8; 32];
        fill_random(&mut secret);
        let inserted = on_db!(self, pool => {
            sqlx::query(
                "INSERT INTO organisations (id, name, callback_secret, created_at) VALUES ($1, $2, $3, $4)",
            )
            .bind(new_id())
            .bind(name)
            .bind(hex(&secret))
            .bind(now_ms())
            .execute(pool)
            .await
            .map(|_| ())
        });
        match inserted {
            Ok(_) => {}
            Err(e) if is_unique_violation(&e) => {} // created meanwhile by another process
            Err(e) => return Err(e.into()),
        }
        self.org_by_name(name)
            .await?
            .ok_or_else(|| StoreError::Corrupt(format!("organisation {name:?} vanished")))
    }

    pub async fn org_by_name(&self, name: &str) -> Result<Option<Org>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM organisations WHERE name = $1")
                .bind(name)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Org::from_row).transpose()
        })
    }

    pub async fn org(&self, id: &str) -> Result<Option<Org>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM organisations WHERE id = $1")
                .bind(id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Org::from_row).transpose()
        })
    }

    // ----- sensors and calibration sets

    /// A sensor with its first calibration set (version 1) in one transaction. `None` when
    /// the organisation has a sensor of that name.
    pub async fn create_sensor(
        &self,
        org_id: &str,
        name: &str,
        config: &serde_json::Value,
        first: &NewCalibration,
    ) -> Result<Option<Sensor>> {
        let id = new_id();
        let now = now_ms();
        let res: std::result::Result<(), sqlx::Error> = on_db!(self, pool => {
            async {
                let mut tx = pool.begin().await?;
                sqlx::query("INSERT INTO sensors (id, org_id, name, config, created_at) VALUES ($1, $2, $3, $4, $5)")
                    .bind(&id)
                    .bind(org_id)
                    .bind(name)
                    .bind(config.to_string())
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
                sqlx::query(
                    "INSERT INTO calibration_sets (sensor_id, version, valid_from, calibration, source, source_job_id, note, created_at) \
                     VALUES ($1, 1, $2, $3, $4, $5, $6, $7)",
                )
                .bind(&id)
                .bind(first.valid_from)
                .bind(first.calibration.to_string())
                .bind(&first.source)
                .bind(&first.source_job_id)
                .bind(&first.note)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                tx.commit().await
            }
            .await
        });
        match res {
            Ok(()) => self.sensor(org_id, &id).await,
            Err(e) if is_unique_violation(&e) => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    pub async fn sensor(&self, org_id: &str, id: &str) -> Result<Option<Sensor>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM sensors WHERE id = $1 AND org_id = $2")
                .bind(id)
                .bind(org_id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Sensor::from_row).transpose()
        })
    }

    pub async fn sensors(&self, org_id: &str) -> Result<Vec<Sensor>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM sensors WHERE org_id = $1 ORDER BY created_at, id")
                .bind(org_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(Sensor::from_row).collect()
        })
    }

    /// Appends a version; the number is one more than the newest, retried on a race.
    pub async fn add_calibration(
        &self,
        sensor_id: &str,
        new: &NewCalibration,
    ) -> Result<CalibrationSet> {
        for _ in 0..5 {
            let res = on_db!(self, pool => {
                sqlx::query(
                    "INSERT INTO calibration_sets (sensor_id, version, valid_from, calibration, source, source_job_id, note, created_at) \
                     SELECT $1, COALESCE(MAX(version), 0) + 1, $2, $3, $4, $5, $6, $7 FROM calibration_sets WHERE sensor_id = $1 \
                     RETURNING version",
                )
                .bind(sensor_id)
                .bind(new.valid_from)
                .bind(new.calibration.to_string())
                .bind(&new.source)
                .bind(&new.source_job_id)
                .bind(&new.note)
                .bind(now_ms())
                .fetch_one(pool)
                .await
                .and_then(|r| sqlx::Row::try_get::<i64, _>(&r, "version"))
            });
            match res {
                Ok(version) => {
                    return self
                        .calibration(sensor_id, version)
                        .await?
                        .ok_or_else(|| StoreError::Corrupt("calibration set vanished".into()));
                }
                Err(e) if is_unique_violation(&e) => continue,
                Err(e) => return Err(e.into()),
            }
        }
        Err(StoreError::Conflict(
            "calibration set version contended; try again".into(),
        ))
    }

    pub async fn calibration(
        &self,
        sensor_id: &str,
        version: i64,
    ) -> Result<Option<CalibrationSet>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM calibration_sets WHERE sensor_id = $1 AND version = $2")
                .bind(sensor_id)
                .bind(version)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(CalibrationSet::from_row).transpose()
        })
    }

    /// The history, oldest first.
    pub async fn calibrations(&self, sensor_id: &str) -> Result<Vec<CalibrationSet>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM calibration_sets WHERE sensor_id = $1 ORDER BY version")
                .bind(sensor_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(CalibrationSet::from_row).collect()
        })
    }

    /// The set valid at `at`: the newest `valid_from` not after it (the newest version among
    /// equals); the first version when every set starts later.
    pub async fn calibration_valid_at(
        &self,
        sensor_id: &str,
        at: i64,
    ) -> Result<Option<CalibrationSet>> {
        let found = on_db!(self, pool => {
            let row = sqlx::query(
                "SELECT * FROM calibration_sets WHERE sensor_id = $1 AND valid_from <= $2 \
                 ORDER BY valid_from DESC, version DESC LIMIT 1",
            )
            .bind(sensor_id)
            .bind(at)
            .fetch_optional(pool)
            .await?;
            row.as_ref().map(CalibrationSet::from_row).transpose()?
        });
        match found {
            Some(c) => Ok(Some(c)),
            None => self.calibration(sensor_id, 1).await,
        }
    }

    // ----- flights

    pub async fn create_flight(
        &self,
        org_id: &str,
        sensor_id: &str,
        name: &str,
        flown_at: i64,
        crs: &str,
    ) -> Result<Flight> {
        let id = new_id();
        on_db!(self, pool => {
            sqlx::query(
                "INSERT INTO flights (id, org_id, sensor_id, name, flown_at, crs, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7)",
            )
            .bind(&id)
            .bind(org_id)
            .bind(sensor_id)
            .bind(name)
            .bind(flown_at)
            .bind(crs)
            .bind(now_ms())
            .execute(pool)
            .await?;
        });
        self.flight(org_id, &id)
            .await?
            .ok_or_else(|| StoreError::Corrupt("flight vanished".into()))
    }

    pub async fn flight(&self, org_id: &str, id: &str) -> Result<Option<Flight>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM flights WHERE id = $1 AND org_id = $2")
                .bind(id)
                .bind(org_id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Flight::from_row).transpose()
        })
    }

    pub async fn flights(&self, org_id: &str) -> Result<Vec<Flight>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM flights WHERE org_id = $1 ORDER BY flown_at, id")
                .bind(org_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(Flight::from_row).collect()
        })
    }

    /// The sensor's flights flown in `[from, to)`.
    pub async fn flights_of_sensor(
        &self,
        sensor_id: &str,
        from: i64,
        to: i64,
    ) -> Result<Vec<Flight>> {
        on_db!(self, pool => {
            let rows = sqlx::query(
                "SELECT * FROM flights WHERE sensor_id = $1 AND flown_at >= $2 AND flown_at < $3 ORDER BY flown_at, id",
            )
            .bind(sensor_id)
            .bind(from)
            .bind(to)
            .fetch_all(pool)
            .await?;
            rows.iter().map(Flight::from_row).collect()
        })
    }

    /// Deletes a flight with its files, uploads, jobs and their artifacts (rows, then files on
    /// disk and the artifacts' objects). Refused while one of its jobs is queued or running.
    pub async fn delete_flight(&self, org_id: &str, id: &str) -> Result<bool> {
        let Some(_) = self.flight(org_id, id).await? else {
            return Ok(false);
        };
        let mut paths: Vec<String> = Vec::new();
        let mut artifact_prefixes: Vec<String> = Vec::new();
        let res: std::result::Result<Option<String>, sqlx::Error> = on_db!(self, pool => {
            async {
                // reads, then writes
                let mut tx = pool.begin_write().await?;
                let active: i64 = sqlx::Row::try_get(
                    &sqlx::query("SELECT COUNT(*) AS n FROM jobs WHERE flight_id = $1 AND state IN ('queued', 'running')")
                        .bind(id)
                        .fetch_one(&mut *tx)
                        .await?,
                    "n",
                )?;
                if active > 0 {
                    return Ok(Some(format!(
                        "the flight has {active} queued or running job(s); cancel them first"
                    )));
                }
                for r in sqlx::query("SELECT path FROM files WHERE flight_id = $1").bind(id).fetch_all(&mut *tx).await? {
                    paths.push(sqlx::Row::try_get(&r, "path")?);
                }
                // the folder the flight's files were kept in (files/<flight>/<upload>-<name>)
                paths.push(format!("files/{id}"));
                for r in sqlx::query("SELECT id FROM uploads WHERE flight_id = $1").bind(id).fetch_all(&mut *tx).await? {
                    let uid: String = sqlx::Row::try_get(&r, "id")?;
                    paths.push(format!("uploads/{uid}.part"));
                }
                for r in sqlx::query("SELECT id FROM jobs WHERE flight_id = $1").bind(id).fetch_all(&mut *tx).await? {
                    let jid: String = sqlx::Row::try_get(&r, "id")?;
                    artifact_prefixes.push(format!("artifacts/{jid}"));
                }
                let jobs_of = "SELECT id FROM jobs WHERE flight_id = $1";
                for sql in [
                    format!("DELETE FROM artifacts WHERE job_id IN ({jobs_of})"),
                    format!("DELETE FROM job_attempts WHERE job_id IN ({jobs_of})"),
                    format!("DELETE FROM task_attempts WHERE job_id IN ({jobs_of})"),
                    format!("DELETE FROM job_tasks WHERE job_id IN ({jobs_of})"),
                    "DELETE FROM jobs WHERE flight_id = $1".to_string(),
                    "DELETE FROM files WHERE flight_id = $1".to_string(),
                    "DELETE FROM uploads WHERE flight_id = $1".to_string(),
                    "DELETE FROM flights WHERE id = $1".to_string(),
                ] {
                    sqlx::query(sqlx::AssertSqlSafe(sql)).bind(id).execute(&mut *tx).await?;
                }
                tx.commit().await?;
                Ok(None)
            }
            .await
        });
        if let Some(conflict) = res? {
            return Err(StoreError::Conflict(conflict));
        }
        let mut objects = Vec::new();
        if self.storage_in_data_dir() {
            paths.append(&mut artifact_prefixes);
        } else {
            // the files' bytes are in the storage too; the open uploads' parts are local
            let (files, local): (Vec<String>, Vec<String>) = paths
                .into_iter()
                .partition(|p| p.starts_with(&format!("{}/", super::FILES_FOLDER)));
            objects = files;
            paths = local;
        }
        for p in paths {
            let full = self.path(&p);
            let _ = if full.is_dir() {
                std::fs::remove_dir_all(&full)
            } else {
                std::fs::remove_file(&full)
            };
        }
        // elsewhere (a bucket): the rows are gone, so an object left by a failed delete is
        // never served; it is said in the log
        for key in objects {
            // the flight's own folder of files is a prefix, each file an object
            let done = if key == format!("{}/{id}", super::FILES_FOLDER) {
                self.storage.delete_prefix(&key).await.map(|_| ())
            } else {
                self.storage.delete(&key).await
            };
            if let Err(e) = done {
                tracing::warn!(flight = id, error = %e, "deleting a deleted flight's files");
            }
        }
        for p in artifact_prefixes {
            if let Err(e) = self.storage.delete_prefix(&p).await {
                tracing::warn!(flight = id, error = %e, "deleting a deleted flight's artifacts");
            }
        }
        Ok(true)
    }

    // ----- files

    /// Records a validated file, replacing the row of the same name; returns the path of the
    /// file it replaced, for the caller to delete once the new row is in.
    pub async fn put_file(&self, f: &FileRecord) -> Result<Option<String>> {
        on_db!(self, pool => {
            // reads, then writes
            let mut tx = pool.begin_write().await?;
            let old = sqlx::query("SELECT path FROM files WHERE flight_id = $1 AND name = $2")
                .bind(&f.flight_id)
                .bind(&f.name)
                .fetch_optional(&mut *tx)
                .await?
                .map(|r| sqlx::Row::try_get::<String, _>(&r, "path"))
                .transpose()?;
            sqlx::query(
                "INSERT INTO files (flight_id, name, kind, bytes, sha256, summary, path, created_at, trajectory_columns) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) \
                 ON CONFLICT (flight_id, name) DO UPDATE SET kind = excluded.kind, bytes = excluded.bytes, \
                 sha256 = excluded.sha256, summary = excluded.summary, path = excluded.path, created_at = excluded.created_at, \
                 trajectory_columns = excluded.trajectory_columns",
            )
            .bind(&f.flight_id)
            .bind(&f.name)
            .bind(&f.kind)
            .bind(f.bytes)
            .bind(&f.sha256)
            .bind(f.summary.to_string())
            .bind(&f.path)
            .bind(f.created_at)
            .bind(&f.trajectory_columns)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(old.filter(|p| *p != f.path))
        })
    }

    pub async fn files(&self, flight_id: &str) -> Result<Vec<FileRecord>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM files WHERE flight_id = $1 ORDER BY name")
                .bind(flight_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(FileRecord::from_row).collect()
        })
    }

    // ----- resumable uploads

    pub async fn create_upload(
        &self,
        org_id: &str,
        flight_id: &str,
        spec: &UploadSpec<'_>,
    ) -> Result<Upload> {
        let id = new_id();
        let now = now_ms();
        on_db!(self, pool => {
            sqlx::query(
                "INSERT INTO uploads (id, org_id, flight_id, name, kind, bytes, sha256, received, state, created_at, updated_at, trajectory_columns) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, 0, 'open', $8, $8, $9)",
            )
            .bind(&id)
            .bind(org_id)
            .bind(flight_id)
            .bind(spec.name)
            .bind(spec.kind)
            .bind(spec.bytes)
            .bind(spec.sha256)
            .bind(now)
            .bind(spec.trajectory_columns)
            .execute(pool)
            .await?;
        });
        self.upload(org_id, &id)
            .await?
            .ok_or_else(|| StoreError::Corrupt("upload vanished".into()))
    }

    pub async fn upload(&self, org_id: &str, id: &str) -> Result<Option<Upload>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM uploads WHERE id = $1 AND org_id = $2")
                .bind(id)
                .bind(org_id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Upload::from_row).transpose()
        })
    }

    /// Records the bytes received and the state.
    pub async fn update_upload(
        &self,
        id: &str,
        received: i64,
        state: &str,
        error: Option<&str>,
    ) -> Result<()> {
        on_db!(self, pool => {
            sqlx::query("UPDATE uploads SET received = $1, state = $2, error = $3, updated_at = $4 WHERE id = $5")
                .bind(received)
                .bind(state)
                .bind(error)
                .bind(now_ms())
                .bind(id)
                .execute(pool)
                .await?;
        });
        Ok(())
    }

    // ----- artifacts

    pub async fn artifacts(&self, job_id: &str) -> Result<Vec<Artifact>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM artifacts WHERE job_id = $1 ORDER BY name")
                .bind(job_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(Artifact::from_row).collect()
        })
    }

    pub async fn artifact(&self, job_id: &str, name: &str) -> Result<Option<Artifact>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM artifacts WHERE job_id = $1 AND name = $2")
                .bind(job_id)
                .bind(name)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(Artifact::from_row).transpose()
        })
    }

    // ----- callbacks

    /// Claims one due callback for `lease_ms` (its next attempt moves past the lease, so a
    /// dispatcher that dies leaves it to another).
    pub async fn claim_outbox(&self, lease_ms: i64) -> Result<Option<OutboxItem>> {
        let now = now_ms();
        let sql = match self.db {
            super::Db::Postgres(_) => {
                "UPDATE outbox SET next_attempt_at = $1 WHERE id = (SELECT id FROM outbox WHERE state = 'pending' \
                 AND next_attempt_at <= $2 ORDER BY next_attempt_at LIMIT 1 FOR UPDATE SKIP LOCKED) RETURNING *"
            }
            super::Db::Sqlite(_) => {
                "UPDATE outbox SET next_attempt_at = $1 WHERE id = (SELECT id FROM outbox WHERE state = 'pending' \
                 AND next_attempt_at <= $2 ORDER BY next_attempt_at LIMIT 1) RETURNING *"
            }
        };
        on_db!(self, pool => {
            let row = sqlx::query(sql)
                .bind(now + lease_ms)
                .bind(now)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(OutboxItem::from_row).transpose()
        })
    }

    /// Records a delivery attempt: delivered, or the next attempt's time (`None`: given up).
    pub async fn outbox_attempted(
        &self,
        id: &str,
        delivered: bool,
        next_attempt_at: Option<i64>,
        error: Option<&str>,
    ) -> Result<()> {
        let now = now_ms();
        let (state, next) = match (delivered, next_attempt_at) {
            (true, _) => ("delivered", now),
            (false, Some(t)) => ("pending", t),
            (false, None) => ("failed", now),
        };
        on_db!(self, pool => {
            sqlx::query(
                "UPDATE outbox SET state = $1, attempts = attempts + 1, next_attempt_at = $2, last_error = $3, \
                 delivered_at = CASE WHEN $1 = 'delivered' THEN $4 ELSE NULL END WHERE id = $5",
            )
            .bind(state)
            .bind(next)
            .bind(error)
            .bind(now)
            .bind(id)
            .execute(pool)
            .await?;
        });
        Ok(())
    }

    pub async fn outbox_for_job(&self, job_id: &str) -> Result<Vec<OutboxItem>> {
        on_db!(self, pool => {
            let rows = sqlx::query("SELECT * FROM outbox WHERE job_id = $1 ORDER BY created_at")
                .bind(job_id)
                .fetch_all(pool)
                .await?;
            rows.iter().map(OutboxItem::from_row).collect()
        })
    }
}
