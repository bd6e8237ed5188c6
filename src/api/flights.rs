//! Flights: what was flown, when, with which sensor, and its files and jobs.

use super::error::{ApiError, Json};
use super::jobs::{JobView, job_view};
use super::sensors::own_sensor;
use super::time::{format_ms, parse_ms};
use super::{AppState, Auth, St};
use crate::geodesy::crs::{Crs, CrsSpec};
use crate::store::{FileRecord, Flight};
use axum::Router;
use axum::extract::Path;
use axum::http::StatusCode;
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/flights", post(create_flight).get(list_flights))
        .route("/v1/flights/{id}", get(get_flight).delete(delete_flight))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewFlight {
    pub name: String,
    pub sensor_id: String,
    /// When it was flown (RFC 3339); chooses the calibration set valid then.
    pub flown_at: String,
    /// `auto` (UTM of the flight's mean longitude) or `EPSG:NNNN`; default `auto`.
    pub crs: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct FileView {
    pub name: String,
    /// scan, trajectory, trajectory_accuracy, gnss_base, checkpoints, targets
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    /// What validation found in it (records, time span, ...).
    #[schema(value_type = Object)]
    pub summary: Value,
    /// The column map a trajectory text export was read with, as stored.
    pub columns: Option<String>,
    pub uploaded_at: String,
}

#[derive(Serialize, ToSchema)]
pub struct FlightView {
    pub id: String,
    pub name: String,
    pub sensor_id: String,
    pub flown_at: String,
    pub crs: String,
    pub created_at: String,
}

#[derive(Serialize, ToSchema)]
pub struct FlightDetail {
    #[serde(flatten)]
    pub flight: FlightView,
    pub files: Vec<FileView>,
    pub jobs: Vec<JobView>,
}

pub fn flight_view(f: &Flight) -> FlightView {
    FlightView {
        id: f.id.clone(),
        name: f.name.clone(),
        sensor_id: f.sensor_id.clone(),
        flown_at: format_ms(f.flown_at),
        crs: f.crs.clone(),
        created_at: format_ms(f.created_at),
    }
}

pub fn file_view(f: &FileRecord) -> FileView {
    FileView {
        name: f.name.clone(),
        kind: f.kind.clone(),
        bytes: f.bytes,
        sha256: f.sha256.clone(),
        summary: f.summary.clone(),
        columns: f.trajectory_columns.clone(),
        uploaded_at: format_ms(f.created_at),
    }
}

/// The flight of the caller's organisation, or 404.
pub async fn own_flight(state: &AppState, org_id: &str, id: &str) -> Result<Flight, ApiError> {
    state
        .store
        .flight(org_id, id)
        .await?
        .ok_or_else(|| ApiError::not_found("flight", id))
}

/// `auto` or a supported EPSG code, in its stored form.
pub fn check_crs(field: &str, text: &str) -> Result<String, ApiError> {
    let spec: CrsSpec = text
        .parse()
        .map_err(|e| ApiError::Unprocessable(format!("{field}: {e}")))?;
    if let CrsSpec::Epsg(code) = spec {
        Crs::from_epsg(code).map_err(|e| ApiError::Unprocessable(format!("{field}: {e}")))?;
    }
    Ok(spec.to_string())
}

#[utoipa::path(post, path = "/v1/flights", request_body = NewFlight, tag = "flights",
    responses((status = 201, body = FlightView), (status = 422, body = super::error::Problem)))]
pub async fn create_flight(
    state: St,
    Auth(org): Auth,
    Json(body): Json<NewFlight>,
) -> Result<(StatusCode, Json<FlightView>), ApiError> {
    let name = body.name.trim();
    if name.is_empty() || name.len() > 200 {
        return Err(ApiError::Unprocessable(
            "name: must be 1 to 200 characters".into(),
        ));
    }
    let sensor = match own_sensor(&state, &org.id, &body.sensor_id).await {
        Ok(s) => s,
        Err(ApiError::NotFound(m)) => {
            return Err(ApiError::Unprocessable(format!("sensor_id: {m}")));
        }
        Err(e) => return Err(e),
    };
    let flown_at =
        parse_ms(&body.flown_at).map_err(|e| ApiError::Unprocessable(format!("flown_at: {e}")))?;
    let crs = check_crs("crs", body.crs.as_deref().unwrap_or("auto"))?;
    let flight = state
        .store
        .create_flight(&org.id, &sensor.id, name, flown_at, &crs)
        .await?;
    Ok((StatusCode::CREATED, Json(flight_view(&flight))))
}

#[utoipa::path(get, path = "/v1/flights", tag = "flights",
    responses((status = 200, body = Vec<FlightView>)))]
pub async fn list_flights(state: St, Auth(org): Auth) -> Result<Json<Vec<FlightView>>, ApiError> {
    let flights = state.store.flights(&org.id).await?;
    Ok(Json(flights.iter().map(flight_view).collect()))
}

#[utoipa::path(get, path = "/v1/flights/{id}", tag = "flights", params(("id" = String, Path)),
    responses((status = 200, description = "the flight with its files and jobs", body = FlightDetail),
              (status = 404, body = super::error::Problem)))]
pub async fn get_flight(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Json<FlightDetail>, ApiError> {
    let flight = own_flight(&state, &org.id, &id).await?;
    let files = state.store.files(&flight.id).await?;
    let jobs = state.store.jobs_of_flight(&flight.id).await?;
    Ok(Json(FlightDetail {
        flight: flight_view(&flight),
        files: files.iter().map(file_view).collect(),
        jobs: jobs.iter().map(job_view).collect(),
    }))
}

#[utoipa::path(delete, path = "/v1/flights/{id}", tag = "flights", params(("id" = String, Path)),
    responses((status = 204, description = "deleted with its files, jobs and artifacts"),
              (status = 404, body = super::error::Problem),
              (status = 409, description = "a job of the flight is queued or running", body = super::error::Problem)))]
pub async fn delete_flight(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if state.store.delete_flight(&org.id, &id).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found("flight", &id))
    }
}
