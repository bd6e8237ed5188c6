//! Health, readiness, metrics, the OpenAPI document, and the caller's organisation.

use super::error::{ApiError, Json};
use super::time::format_ms;
use super::{AppState, Auth, St};
use axum::Router;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Serialize;
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi_json))
        .route("/v1/organisation", get(organisation))
}

#[derive(Serialize, ToSchema)]
pub struct Health {
    pub status: String,
}

#[utoipa::path(get, path = "/healthz", tag = "operations", security(()),
    responses((status = 200, description = "the process answers", body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

#[utoipa::path(get, path = "/readyz", tag = "operations", security(()),
    responses((status = 200, description = "the database answers", body = Health),
              (status = 503, body = super::error::Problem)))]
pub async fn readyz(state: St) -> Result<Json<Health>, ApiError> {
    state
        .store
        .ping()
        .await
        .map_err(|e| ApiError::Unavailable(format!("the database does not answer: {e}")))?;
    Ok(Json(Health {
        status: "ready".into(),
    }))
}

#[utoipa::path(get, path = "/metrics", tag = "operations", security(()),
    responses((status = 200, description = "Prometheus text format 0.0.4", content_type = "text/plain")))]
pub async fn metrics(state: St) -> Result<Response, ApiError> {
    let text = super::metrics::render(&state.store, &state.metrics).await?;
    let mut r = (StatusCode::OK, text).into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    Ok(r)
}

#[utoipa::path(get, path = "/openapi.json", tag = "operations", security(()),
    responses((status = 200, description = "this document", content_type = "application/json")))]
pub async fn openapi_json() -> Response {
    let mut r = (StatusCode::OK, super::openapi_json()).into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    r
}

#[derive(Serialize, ToSchema)]
pub struct OrganisationView {
    pub id: String,
    pub name: String,
    /// Key of the HMAC-SHA256 that signs callbacks (`X-Lidarmill-Signature: sha256=HEX`).
    pub callback_secret: String,
    pub created_at: String,
}

#[utoipa::path(get, path = "/v1/organisation", tag = "operations",
    responses((status = 200, description = "the caller's organisation", body = OrganisationView)))]
pub async fn organisation(Auth(org): Auth) -> Json<OrganisationView> {
    Json(OrganisationView {
        id: org.id,
        name: org.name,
        callback_secret: org.callback_secret,
        created_at: format_ms(org.created_at),
    })
}
