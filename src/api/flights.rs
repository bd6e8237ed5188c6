//! Flights: what was flown, when, with which sensor, and its files and jobs.

use super::error::Path;
use super::error::{ApiError, Json};
use super::lists::{CURSOR_DOC, LIMIT_DOC, List, QueryParams};
use super::own::{
    FileView, FlightView, JobView, check_display_name, file_view, flight_view, job_view,
    own_flight, own_sensor,
};
use super::time::parse_ms;
use super::{AppState, Auth, St};
use crate::geodesy::crs::{Crs, CrsSpec};
use crate::store::{FlightFilter, FlightOrder};
use axum::Router;
use axum::http::StatusCode;
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/flights", post(create_flight).get(list_flights))
        .route("/v1/flights/{id}", get(get_flight).delete(delete_flight))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewFlight {
    /// 1 to 200 characters, not only spaces.
    #[schema(min_length = 1, max_length = 200, pattern = r"\S")]
    pub name: String,
    /// A sensor of the organisation (404 when there is none of this id).
    #[schema(min_length = 1, max_length = 200)]
    pub sensor_id: String,
    /// When it was flown (RFC 3339); chooses the calibration set valid then.
    #[schema(format = DateTime)]
    pub flown_at: String,
    /// `auto` (UTM of the flight's mean longitude) or `EPSG:N` of a projected CRS in metres
    /// in the embedded EPSG table (422 for any other); default `auto`.
    #[schema(pattern = r"^(auto|EPSG:[1-9][0-9]{0,5})$")]
    pub crs: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct FlightDetail {
    #[serde(flatten)]
    pub flight: FlightView,
    pub files: Vec<FileView>,
    pub jobs: Vec<JobView>,
}

/// `auto` or a supported EPSG code, in its stored form.
pub fn check_crs(field: &str, text: &str) -> Result<String, ApiError> {
    let digits = text.strip_prefix("EPSG:").unwrap_or("");
    let well_formed = text == "auto"
        || (!digits.is_empty()
            && digits.len() <= 6
            && !digits.starts_with('0')
            && digits.bytes().all(|b| b.is_ascii_digit()));
    if !well_formed {
        return Err(ApiError::Unprocessable(format!(
            "{field}: {text:?} is neither `auto` nor `EPSG:N`"
        )));
    }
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
) -> Result<super::own::Created<FlightView>, ApiError> {
    let name = check_display_name("name", &body.name, 200)?;
    let sensor = match own_sensor(&state, &org.id, &body.sensor_id).await {
        Ok(s) => s,
        Err(ApiError::NotFound(m)) => {
            return Err(ApiError::NotFound(format!("sensor_id: {m}")));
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
    Ok(super::own::created(
        StatusCode::CREATED,
        format!("/v1/flights/{}", flight.id),
        flight_view(&flight),
    ))
}

/// The orders a list of flights can be in.
pub const FLIGHT_ORDERS: [&str; 4] = ["flown_at", "-flown_at", "created_at", "-created_at"];

#[utoipa::path(get, path = "/v1/flights", tag = "flights",
    params(("sensor_id" = Option<String>, Query, min_length = 1, max_length = 200, description = "flights of this sensor"),
           ("flown_from" = Option<String>, Query, format = DateTime, description = "flown at or after (RFC 3339)"),
           ("flown_to" = Option<String>, Query, format = DateTime, description = "flown before (RFC 3339)"),
           ("q" = Option<String>, Query, min_length = 1, max_length = 200, description = "the name contains this, case-insensitively"),
           ("order" = Option<FlightOrderParam>, Query, description = "`-` for descending; default `flown_at`"),
           ("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, body = List<FlightView>)))]
pub async fn list_flights(
    state: St,
    Auth(org): Auth,
    q: QueryParams,
) -> Result<Json<List<FlightView>>, ApiError> {
    q.only(&[
        "sensor_id",
        "flown_from",
        "flown_to",
        "q",
        "order",
        "limit",
        "cursor",
    ])?;
    let order = q.one("order")?.unwrap_or("flown_at");
    if !FLIGHT_ORDERS.contains(&order) {
        return Err(ApiError::BadRequest(format!(
            "query parameter order: {order:?} is not one of {}",
            FLIGHT_ORDERS.join(", ")
        )));
    }
    let descending = order.starts_with('-');
    let by = if order.ends_with("flown_at") {
        FlightOrder::FlownAt
    } else {
        FlightOrder::CreatedAt
    };
    let filter = FlightFilter {
        sensor_id: q.text("sensor_id", 200)?,
        flown_from: q.time("flown_from")?,
        flown_to: q.time("flown_to")?,
        name_contains: q.text("q", 200)?,
    };
    let page = q.page(order, descending)?;
    let flights = state
        .store
        .list_flights(&org.id, &filter, by, &page)
        .await?;
    Ok(Json(q.list(order, flights, flight_view)))
}

/// `order` of `GET /v1/flights`.
#[derive(Serialize, ToSchema)]
pub enum FlightOrderParam {
    #[serde(rename = "flown_at")]
    FlownAt,
    #[serde(rename = "-flown_at")]
    FlownAtDesc,
    #[serde(rename = "created_at")]
    CreatedAt,
    #[serde(rename = "-created_at")]
    CreatedAtDesc,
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
