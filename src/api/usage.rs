//! The caller's organisation's use of storage and its quota (`store::StorageUse`): what a
//! dashboard shows before an upload is refused with `507`.

use super::error::{ApiError, Json};
use super::lists::QueryParams;
use super::{AppState, Auth, St};
use axum::Router;
use axum::routing::get;
use serde::Serialize;
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new().route("/v1/usage", get(get_usage))
}

/// Bytes of storage the organisation uses, and may use.
#[derive(Serialize, ToSchema)]
pub struct Usage {
    /// Everything that counts against the quota: the three below together.
    pub used_bytes: i64,
    /// Its flights' stored files.
    pub files_bytes: i64,
    /// Its jobs' artifacts.
    pub artifacts_bytes: i64,
    /// The declared sizes of its open resumable uploads, reserved until they finish.
    pub uploads_bytes: i64,
    /// The most `used_bytes` may reach before uploads are refused (`507`); null: no quota.
    pub quota_bytes: Option<i64>,
}

#[utoipa::path(get, path = "/v1/usage", tag = "usage",
    responses((status = 200, description = "the organisation's storage and its quota", body = Usage)))]
pub async fn get_usage(
    state: St,
    Auth(org): Auth,
    q: QueryParams,
) -> Result<Json<Usage>, ApiError> {
    q.only(&[])?;
    let u = state.store.storage_use(&org.id).await?;
    Ok(Json(Usage {
        used_bytes: u.used(),
        files_bytes: u.files,
        artifacts_bytes: u.artifacts,
        uploads_bytes: u.uploads,
        quota_bytes: u.quota,
    }))
}
