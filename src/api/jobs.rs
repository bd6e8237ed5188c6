//! Jobs: queue one on a flight, follow it (polling or server-sent events), cancel, retry.

use super::error::Path;
use super::error::{ApiError, Json};
use super::lists::{CURSOR_DOC, LIMIT_DOC, List, QueryParams};
use super::own::{JobView, job_view, own_flight, own_job};
use super::{AppState, Auth, St};
use crate::store::{Flight, Job, JobFilter, NewJob, Org};
use axum::Router;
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
        .route("/v1/jobs", get(list_jobs))
        .route(
            "/v1/flights/{id}/jobs",
            post(create_job).get(list_flight_jobs),
        )
        .route("/v1/jobs/{id}", get(get_job))
        .route("/v1/jobs/{id}/events", get(job_events))
        .route("/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/v1/jobs/{id}/retry", post(retry_job))
        .route("/v1/jobs/{id}/lines", get(list_lines))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewJobRequest {
    /// `georeference`, `calibrate`, `report` or `process`.
    #[serde(rename = "type")]
    #[schema(value_type = JobTypeParam)]
    pub job_type: String,
    /// georeference: `calibration_version`, `crs`, `format` (las | laz); calibrate: `method`
    /// (planes | targets), `estimate` (list of unknowns), the strip adjustment's
    /// `trajectory_model` (none | offset | linear | spline[:N]), `fix_lines`, `control`,
    /// `control_holdout`; report: `calibration_version`, `tpu`; process: those of calibrate,
    /// `format`, `tpu`. The schema per type is in `NewJobRequest`'s `oneOf`.
    #[schema(value_type = Object)]
    #[serde(default)]
    pub params: Value,
    /// POSTed the job's final state, signed `X-Lidarmill-Signature: sha256=HEX`
    /// (HMAC-SHA256 of the body under the organisation's callback secret).
    #[schema(pattern = "^https?://", max_length = 2000)]
    pub callback_url: Option<String>,
}

/// An `http://` or `https://` URL of at most 2000 characters whose host resolves to addresses
/// callbacks may go to.
pub async fn check_callback_url(state: &AppState, url: &str) -> Result<(), ApiError> {
    if url.chars().count() > 2000 {
        return Err(ApiError::Unprocessable(
            "callback_url: must be at most 2000 characters".into(),
        ));
    }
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
    let mut new = new;
    super::de::integers_as_integers(&mut new.params);
    crate::jobs::check_params(&new.job_type, &new.params).map_err(ApiError::Unprocessable)?;
    if let Some(v) = new
        .params
        .get("calibration_version")
        .filter(|v| !v.is_null())
    {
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
) -> Result<super::own::Created<JobView>, ApiError> {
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
    let location = format!("/v1/jobs/{}", view.id);
    Ok(super::own::created(status, location, view))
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

/// A line of a job split by line (`georeference`): any worker may run it, and it is run
/// again alone when its worker stops answering.
#[derive(Serialize, ToSchema)]
pub struct LineView {
    /// From 1, in the flight's scan order.
    pub line: i64,
    /// The scan file's upload name.
    pub name: String,
    /// queued, running, succeeded, failed, canceled
    pub state: String,
    /// 0 to 1.
    pub progress: f64,
    pub attempts: i64,
    pub max_attempts: i64,
    pub error: Option<String>,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// The line's files, once it succeeded (served with the job's when the job succeeds).
    pub artifacts: Vec<LineArtifactView>,
    /// Its attempts, oldest first.
    pub log: Vec<LineAttemptView>,
}

#[derive(Serialize, ToSchema)]
pub struct LineArtifactView {
    pub name: String,
    pub bytes: i64,
    pub sha256: String,
}

#[derive(Serialize, ToSchema)]
pub struct LineAttemptView {
    pub attempt: i64,
    pub started_at: String,
    pub finished_at: Option<String>,
    /// succeeded, "failed, retried", failed, canceled, "handed back", "lease expired"; null
    /// while it runs, or when its worker stopped answering and the line was claimed again.
    pub outcome: Option<String>,
    pub error: Option<String>,
}

/// The lines of a job, in order.
#[derive(Serialize, ToSchema)]
pub struct LinesView {
    pub items: Vec<LineView>,
}

#[utoipa::path(get, path = "/v1/jobs/{id}/lines", tag = "jobs", params(("id" = String, Path)),
    responses((status = 200, description = "the lines of a job split by line (a `georeference` job, once a worker \
has split it); none for other jobs", body = LinesView),
              (status = 404, body = super::error::Problem)))]
pub async fn list_lines(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    q: QueryParams,
) -> Result<Json<LinesView>, ApiError> {
    q.only(&[])?;
    let job = own_job(&state, &org.id, &id).await?;
    let tasks = state.store.tasks(&job.id).await?;
    let attempts = state.store.task_attempts(&job.id).await?;
    let format_opt = |t: Option<i64>| t.map(crate::api::time::format_ms);
    let items = tasks
        .iter()
        .map(|t| LineView {
            line: t.line + 1,
            name: t.name.clone(),
            state: t.state.clone(),
            progress: t.progress,
            attempts: t.attempts,
            max_attempts: t.max_attempts,
            error: t.error.clone(),
            started_at: format_opt(t.started_at),
            finished_at: format_opt(t.finished_at),
            artifacts: t
                .artifacts
                .iter()
                .map(|a| LineArtifactView {
                    name: a.name.clone(),
                    bytes: a.bytes,
                    sha256: a.sha256.clone(),
                })
                .collect(),
            log: attempts
                .iter()
                .filter(|a| a.line == t.line)
                .map(|a| LineAttemptView {
                    attempt: a.attempt,
                    started_at: crate::api::time::format_ms(a.started_at),
                    finished_at: format_opt(a.finished_at),
                    outcome: a.outcome.clone(),
                    error: a.error.clone(),
                })
                .collect(),
        })
        .collect();
    Ok(Json(LinesView { items }))
}

/// Job states, as filters take them.
pub const JOB_STATES: [&str; 5] = ["queued", "running", "succeeded", "failed", "canceled"];
/// Job types.
pub const JOB_TYPES: [&str; 4] = ["georeference", "calibrate", "report", "process"];
const JOB_ORDERS: [&str; 2] = ["created_at", "-created_at"];

/// `state` of a job filter.
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStateParam {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

/// `type` of a job filter.
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobTypeParam {
    Georeference,
    Calibrate,
    Report,
    Process,
}

/// `order` of a list of jobs.
#[derive(Serialize, ToSchema)]
pub enum JobOrderParam {
    #[serde(rename = "created_at")]
    CreatedAt,
    #[serde(rename = "-created_at")]
    CreatedAtDesc,
}

/// A page of jobs after the filters of the query (`flight` fixed for a flight's jobs).
async fn jobs_page(
    state: &AppState,
    org: &Org,
    q: &QueryParams,
    flight_id: Option<String>,
) -> Result<List<JobView>, ApiError> {
    let mut known = vec![
        "state",
        "type",
        "sensor_id",
        "created_from",
        "created_to",
        "order",
        "limit",
        "cursor",
    ];
    if flight_id.is_none() {
        known.push("flight_id");
    }
    q.only(&known)?;
    let order = q.one("order")?.unwrap_or("created_at");
    if !JOB_ORDERS.contains(&order) {
        return Err(ApiError::BadRequest(format!(
            "query parameter order: {order:?} is not one of {}",
            JOB_ORDERS.join(", ")
        )));
    }
    let filter = JobFilter {
        states: q.any_of("state", &JOB_STATES)?,
        types: q.any_of("type", &JOB_TYPES)?,
        flight_id: match flight_id {
            Some(f) => Some(f),
            None => q.text("flight_id", 200)?,
        },
        sensor_id: q.text("sensor_id", 200)?,
        created_from: q.time("created_from")?,
        created_to: q.time("created_to")?,
    };
    let page = q.page(order, order.starts_with('-'))?;
    let jobs = state.store.list_jobs(&org.id, &filter, &page).await?;
    Ok(q.list(order, jobs, job_view))
}

#[utoipa::path(get, path = "/v1/jobs", tag = "jobs",
    params(("state" = Option<Vec<JobStateParam>>, Query, explode = true, description = "any of these states (repeat the parameter)"),
           ("type" = Option<Vec<JobTypeParam>>, Query, explode = true, description = "any of these types"),
           ("flight_id" = Option<String>, Query, min_length = 1, max_length = 200, description = "jobs of this flight"),
           ("sensor_id" = Option<String>, Query, min_length = 1, max_length = 200, description = "jobs of flights of this sensor"),
           ("created_from" = Option<String>, Query, format = DateTime, description = "made at or after (RFC 3339)"),
           ("created_to" = Option<String>, Query, format = DateTime, description = "made before (RFC 3339)"),
           ("order" = Option<JobOrderParam>, Query, description = "default `created_at`, oldest first"),
           ("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, description = "the organisation's jobs across its flights", body = List<JobView>)))]
pub async fn list_jobs(
    state: St,
    Auth(org): Auth,
    q: QueryParams,
) -> Result<Json<List<JobView>>, ApiError> {
    Ok(Json(jobs_page(&state, &org, &q, None).await?))
}

#[utoipa::path(get, path = "/v1/flights/{id}/jobs", tag = "jobs",
    params(("id" = String, Path),
           ("state" = Option<Vec<JobStateParam>>, Query, explode = true, description = "any of these states (repeat the parameter)"),
           ("type" = Option<Vec<JobTypeParam>>, Query, explode = true, description = "any of these types"),
           ("sensor_id" = Option<String>, Query, min_length = 1, max_length = 200, description = "jobs of flights of this sensor"),
           ("created_from" = Option<String>, Query, format = DateTime, description = "made at or after (RFC 3339)"),
           ("created_to" = Option<String>, Query, format = DateTime, description = "made before (RFC 3339)"),
           ("order" = Option<JobOrderParam>, Query, description = "default `created_at`, oldest first"),
           ("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, description = "the flight's jobs", body = List<JobView>)))]
pub async fn list_flight_jobs(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    q: QueryParams,
) -> Result<Json<List<JobView>>, ApiError> {
    let flight = own_flight(&state, &org.id, &id).await?;
    Ok(Json(jobs_page(&state, &org, &q, Some(flight.id)).await?))
}
