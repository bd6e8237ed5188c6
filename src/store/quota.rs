//! An organisation's storage: what it uses and the quota it may have.
//!
//! What counts: the bytes of its flights' stored files, of its jobs' artifacts, and the declared
//! sizes of its open resumable uploads (reserved when the upload is made, so that an upload that
//! was let start can finish). Uploads are refused past the quota (`507`, see the API's `files`);
//! jobs are not, since what a job writes is not known before it runs: a job may take an
//! organisation over its quota, after which its uploads are refused until files are deleted.

use super::{Result, Store, StoreError, on_db};

/// An organisation's use of storage, in bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StorageUse {
    pub files: i64,
    pub artifacts: i64,
    pub uploads: i64,
    pub quota: Option<i64>,
}

impl StorageUse {
    pub fn used(&self) -> i64 {
        self.files + self.artifacts + self.uploads
    }
}

impl Store {
    /// What the organisation uses, and its quota.
    pub async fn storage_use(&self, org_id: &str) -> Result<StorageUse> {
        // BIGINT on both: PostgreSQL's SUM of a BIGINT is a NUMERIC
        let (files, artifacts, uploads, quota) = on_db!(self, pool => {
            sqlx::query_as::<_, (i64, i64, i64, Option<i64>)>(
                "SELECT \
                   CAST(COALESCE((SELECT SUM(f.bytes) FROM files f JOIN flights fl ON fl.id = f.flight_id \
                                  WHERE fl.org_id = o.id), 0) AS BIGINT), \
                   CAST(COALESCE((SELECT SUM(a.bytes) FROM artifacts a JOIN jobs j ON j.id = a.job_id \
                                  WHERE j.org_id = o.id), 0) AS BIGINT), \
                   CAST(COALESCE((SELECT SUM(u.bytes) FROM uploads u \
                                  WHERE u.org_id = o.id AND u.state = 'open'), 0) AS BIGINT), \
                   o.quota_bytes \
                 FROM organisations o WHERE o.id = $1",
            )
            .bind(org_id)
            .fetch_optional(pool)
            .await?
            .ok_or_else(|| StoreError::Conflict(format!("no organisation {org_id}")))?
        });
        Ok(StorageUse {
            files,
            artifacts,
            uploads,
            quota,
        })
    }

    /// Sets (or with `None` lifts) the organisation's quota. `false`: no such organisation.
    pub async fn set_storage_quota(&self, org_id: &str, quota_bytes: Option<i64>) -> Result<bool> {
        if quota_bytes.is_some_and(|q| q < 0) {
            return Err(StoreError::Conflict(
                "a storage quota is a number of bytes, 0 or more".into(),
            ));
        }
        let done = on_db!(self, pool => {
            sqlx::query("UPDATE organisations SET quota_bytes = $1 WHERE id = $2")
                .bind(quota_bytes)
                .bind(org_id)
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(done == 1)
    }
}
