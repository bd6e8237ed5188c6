//! Jobs: queue one on a flight, follow it (polling or server-sent events), cancel, retry.

use super::error::{ApiError, Json};
use super::flights::own_flight;
use super::time::{format_ms, format_opt};
use super::{AppState, Auth, St};
use crate::store::{Flight, Job, NewJob, Org};
use axum::Router;
use axum::extract::Path;
use axum::http::{HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::routing::{get, post};
use futures_util::stream::Stream;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use std::convert::Infallible;
use std::time::Duration;
use utoipa::ToSchema;

/// Attempts a job gets before it fails for good (transient errors and lost workers).
pub const DEFAULT_MAX_ATTEMPTS: i64 = 3;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/flights/{id}/jobs", post(create_job))
        .route("/v1/jobs/{id}", get(get_job))
        .route("/v1/jobs/{id}/events", get(job_events))
        .route("/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/v1/jobs/{id}/retry", post(retry_job))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewJobRequest {
    /// `georeference`, `calibrate`, `report` or `process`.
    #[serde(rename = "type")]
    pub job_type: String,
    /// georeference: `calibration_version`, `crs`, `format` (las | laz); calibrate: `method`
    /// (planes | targets), `estimate` (list of unknowns); report: `calibration_version`, `tpu`;
    /// process: `method`, `estimate`, `format`, `tpu`.
    #[schema(value_type = Object)]
    #[serde(default)]
    pub params: Value,
    /// POSTed the job's final state, signed `X-Lidarmill-Signature: sha256=HEX`
    /// (HMAC-SHA256 of the body under the organisation's callback secret).
    pub callback_url: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct JobView {
    pub id: String,
    pub flight_id: String,
    #[serde(rename = "type")]
    pub job_type: String,
    #[schema(value_type = Object)]
    pub params: Value,
    /// queued, running, succeeded, failed, canceled
    pub state: String,
    pub stage: Option<String>,
    /// 0 to 1.
    pub progress: f64,
    pub attempts: i64,
    pub max_attempts: i64,
    pub cancel_requested: bool,
    pub error: Option<String>,
    #[schema(value_type = Option<Object>)]
    pub result: Option<Value>,
    pub callback_url: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub updated_at: String,
    /// When a queued job may run next (after a back-off).
    pub run_after: String,
}

pub fn job_view(j: &Job) -> JobView {
    JobView {
        id: j.id.clone(),
        flight_id: j.flight_id.clone(),
        job_type: j.job_type.clone(),
        params: j.params.clone(),
        state: j.state.clone(),
        stage: j.stage.clone(),
        progress: j.progress,
        attempts: j.attempts,
        max_attempts: j.max_attempts,
        cancel_requested: j.cancel_requested,
        error: j.error.clone(),
        result: j.result.clone(),
        callback_url: j.callback_url.clone(),
        created_at: format_ms(j.created_at),
        started_at: format_opt(j.started_at),
        finished_at: format_opt(j.finished_at),
        updated_at: format_ms(j.updated_at),
        run_after: format_ms(j.run_after),
    }
}

/// The job of the caller's organisation, or 404.
pub async fn own_job(state: &AppState, org_id: &str, id: &str) -> Result<Job, ApiError> {
    state
        .store
        .job(org_id, id)
        .await?
        .ok_or_else(|| ApiError::not_found("job", id))
}

/// An `http://` or `https://` URL whose host resolves to addresses callbacks may go to.
async fn check_callback_url(state: &AppState, url: &str) -> Result<(), ApiError> {
    state
        .callbacks
        .check_url(url)
        .await
        .map_err(|why| ApiError::Unprocessable(format!("callback_url: {why}")))
}

/// Checks a job's type and parameters against its flight (the calibration version must exist
/// on the flight's sensor); queues it.
pub async fn enqueue(
    state: &AppState,
    org: &Org,
    flight: &Flight,
    new: NewJob,
) -> Result<(JobView, bool), ApiError> {
    crate::jobs::check_params(&new.job_type, &new.params).map_err(ApiError::Unprocessable)?;
    if let Some(v) = new.params.get("calibration_version") {
        let Some(v) = v.as_i64() else {
            return Err(ApiError::Unprocessable(
                "params.calibration_version: must be an integer".into(),
            ));
        };
        if state
            .store
            .calibration(&flight.sensor_id, v)
            .await?
            .is_none()
        {
            return Err(ApiError::Unprocessable(format!(
                "params.calibration_version: the flight's sensor has no calibration version {v}"
            )));
        }
    }
    if let Some(url) = &new.callback_url {
        check_callback_url(state, url).await?;
    }
    let (job, created) = state.store.create_job(&org.id, &new).await?;
    if !created
        && (job.flight_id != new.flight_id
            || job.job_type != new.job_type
            || job.params != new.params)
    {
        return Err(ApiError::Unprocessable(
            "Idempotency-Key: already used for a different job request".into(),
        ));
    }
    Ok((job_view(&job), created))
}

#[utoipa::path(post, path = "/v1/flights/{id}/jobs", tag = "jobs", request_body = NewJobRequest,
    params(("id" = String, Path), ("Idempotency-Key" = Option<String>, Header,
        description = "the same key returns the same job")),
    responses((status = 201, body = JobView), (status = 200, description = "the job made earlier with this Idempotency-Key", body = JobView),
              (status = 404, body = super::error::Problem), (status = 422, body = super::error::Problem)))]
pub async fn create_job(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    headers: HeaderMap,
    Json(body): Json<NewJobRequest>,
) -> Result<(StatusCode, Json<JobView>), ApiError> {
    let flight = own_flight(&state, &org.id, &id).await?;
    let key = match headers.get("idempotency-key") {
        None => None,
        Some(v) => {
            let k = v
                .to_str()
                .map_err(|_| ApiError::BadRequest("Idempotency-Key: must be text".into()))?
                .trim()
                .to_string();
            if k.is_empty() || k.len() > 255 {
                return Err(ApiError::BadRequest(
                    "Idempotency-Key: must be 1 to 255 characters".into(),
                ));
            }
            Some(k)
        }
    };
    let params = if body.params.is_null() {
        json!({})
    } else {
        body.params
    };
    let new = NewJob {
        flight_id: flight.id.clone(),
        job_type: body.job_type,
        params,
        callback_url: body.callback_url,
        idempotency_key: key,
        max_attempts: DEFAULT_MAX_ATTEMPTS,
    };
    let (view, created) = enqueue(&state, &org, &flight, new).await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(view)))
}

#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs", params(("id" = String, Path)),
    responses((status = 200, body = JobView), (status = 404, body = super::error::Problem)))]
pub async fn get_job(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(job_view(&own_job(&state, &org.id, &id).await?)))
}

#[utoipa::path(get, path = "/v1/jobs/{id}/events", tag = "jobs", params(("id" = String, Path)),
    responses((status = 200, description = "server-sent events: `job` with the job's JSON at each change; \
the stream ends after the final state (or with a `shutdown` event when this instance stops: reconnect)", content_type = "text/event-stream"),
              (status = 404, body = super::error::Problem)))]
pub async fn job_events(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let first = own_job(&state, &org.id, &id).await?;
    let poll = Duration::from_millis(state.event_poll_ms.max(10));
    struct Follow {
        state: AppState,
        org_id: String,
        job_id: String,
        /// `updated_at` of the last state sent: every change of the row moves it.
        sent_ms: Option<i64>,
        current: Option<Job>,
        done: bool,
    }
    let start = Follow {
        state: state.0.clone(),
        org_id: org.id.clone(),
        job_id: first.id.clone(),
        sent_ms: None,
        current: Some(first),
        done: false,
    };
    let stream = futures_util::stream::unfold(start, move |mut f| async move {
        if f.done {
            return None;
        }
        loop {
            let job = match f.current.take() {
                Some(j) => j,
                None => {
                    let mut stop = f.state.shutdown.clone();
                    if *stop.borrow() {
                        return None;
                    }
                    tokio::select! {
                        _ = tokio::time::sleep(poll) => {}
                        _ = stop.changed() => {
                            // the service stops: the client reconnects to another instance
                            f.done = true;
                            let e = Event::default().event("shutdown").data("{}");
                            return Some((Ok(e), f));
                        }
                    }
                    match f.state.store.job(&f.org_id, &f.job_id).await {
                        Ok(Some(j)) => j,
                        Ok(None) => {
                            f.done = true;
                            let e = Event::default().event("gone").data("{}");
                            return Some((Ok(e), f));
                        }
                        Err(_) => continue, // a database hiccup: look again
                    }
                }
            };
            if f.sent_ms != Some(job.updated_at) {
                f.sent_ms = Some(job.updated_at);
                f.done = job.is_terminal();
                let data = serde_json::to_string(&job_view(&job)).unwrap_or_default();
                let e = Event::default().event("job").data(data);
                return Some((Ok(e), f));
            }
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", tag = "jobs", params(("id" = String, Path)),
    responses((status = 202, description = "a queued job is canceled at once, a running one stops at its next chunk", body = JobView),
              (status = 404, body = super::error::Problem), (status = 409, description = "the job has ended", body = super::error::Problem)))]
pub async fn cancel_job(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<JobView>), ApiError> {
    let job = state
        .store
        .cancel_job(&org.id, &id)
        .await?
        .ok_or_else(|| ApiError::not_found("job", &id))?;
    Ok((StatusCode::ACCEPTED, Json(job_view(&job))))
}

#[utoipa::path(post, path = "/v1/jobs/{id}/retry", tag = "jobs", params(("id" = String, Path)),
    responses((status = 202, description = "queued again", body = JobView), (status = 404, body = super::error::Problem),
              (status = 409, description = "the job is not failed or canceled", body = super::error::Problem)))]
pub async fn retry_job(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<JobView>), ApiError> {
    let job = state
        .store
        .retry_job(&org.id, &id, DEFAULT_MAX_ATTEMPTS)
        .await?
        .ok_or_else(|| ApiError::not_found("job", &id))?;
    Ok((StatusCode::ACCEPTED, Json(job_view(&job))))
}
