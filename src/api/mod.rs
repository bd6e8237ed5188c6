//! The REST service: axum routers per resource, the bearer-key extractor, one [`ApiError`]
//! that answers `application/problem+json`, and the OpenAPI document generated from the
//! handlers' annotations (`GET /openapi.json`, committed as `openapi/openapi.json`).
//!
//! Handlers hold no SQL (that is `store`) and no numbers (that is the pure core): they check
//! what came in, call the store, and shape the answer.

pub mod artifacts;
pub mod error;
pub mod files;
pub mod flights;
pub mod jobs;
pub mod metrics;
pub mod ops;
pub mod sensors;
pub mod time;

pub use error::ApiError;

use crate::store::{Org, Store};
use axum::Router;
use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use utoipa::OpenApi;

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub metrics: Arc<metrics::Metrics>,
    /// Resumable uploads a request is writing to right now (one writer each).
    pub uploads_busy: Arc<Mutex<HashSet<String>>>,
    /// How often the event stream looks at a job (ms).
    pub event_poll_ms: u64,
    /// Turns true when the service stops: event streams end so that shutdown is not held up.
    pub shutdown: tokio::sync::watch::Receiver<bool>,
    /// Where job callbacks may go (checked as a job is created).
    pub callbacks: crate::jobs::callbacks::CallbackPolicy,
    /// Organisations of recently seen keys (by key hash), for [`KEY_CACHE_TTL`].
    keys: Arc<Mutex<HashMap<String, (Org, Instant)>>>,
}

/// How long a key's organisation is remembered before the database is asked again.
pub const KEY_CACHE_TTL: Duration = Duration::from_secs(30);
/// Keys remembered at most (the cache is emptied when full).
const KEY_CACHE_MAX: usize = 10_000;

impl AppState {
    /// `shutdown` turning true ends the event streams; `callbacks` says where job callbacks
    /// may go.
    pub fn new(
        store: Store,
        shutdown: tokio::sync::watch::Receiver<bool>,
        callbacks: crate::jobs::callbacks::CallbackPolicy,
    ) -> AppState {
        AppState {
            store,
            metrics: Arc::new(metrics::Metrics::default()),
            uploads_busy: Arc::new(Mutex::new(HashSet::new())),
            event_poll_ms: 250,
            shutdown,
            callbacks,
            keys: Arc::new(Mutex::new(HashMap::new())),
        }
    }

    /// The organisation of an API key, from the cache or the database.
    pub async fn org_for_key(&self, key: &str) -> Result<Option<Org>, ApiError> {
        let hash = crate::store::sha256_hex(key.as_bytes());
        if let Ok(cache) = self.keys.lock()
            && let Some((org, at)) = cache.get(&hash)
            && at.elapsed() < KEY_CACHE_TTL
        {
            return Ok(Some(org.clone()));
        }
        let found = self.store.org_for_key(key).await?;
        if let (Some(org), Ok(mut cache)) = (&found, self.keys.lock()) {
            if cache.len() >= KEY_CACHE_MAX {
                cache.clear();
            }
            cache.insert(hash, (org.clone(), Instant::now()));
        }
        Ok(found)
    }
}

/// The caller's organisation, from `Authorization: Bearer KEY`.
pub struct Auth(pub Org);

impl FromRequestParts<AppState> for Auth {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let header = parts
            .headers
            .get(axum::http::header::AUTHORIZATION)
            .ok_or_else(|| {
                ApiError::Unauthorized("an Authorization: Bearer KEY header is needed".into())
            })?;
        let text = header
            .to_str()
            .map_err(|_| ApiError::Unauthorized("the Authorization header is not text".into()))?;
        let key = text
            .strip_prefix("Bearer ")
            .or_else(|| text.strip_prefix("bearer "))
            .map(str::trim)
            .ok_or_else(|| {
                ApiError::Unauthorized("the Authorization header must be `Bearer KEY`".into())
            })?;
        match state.org_for_key(key).await? {
            Some(org) => Ok(Auth(org)),
            None => Err(ApiError::Unauthorized("the API key is not known".into())),
        }
    }
}

/// The whole service.
pub fn router(state: AppState) -> Router {
    Router::new()
        .merge(ops::routes())
        .merge(sensors::routes())
        .merge(flights::routes())
        .merge(files::routes())
        .merge(jobs::routes())
        .merge(artifacts::routes())
        .fallback(|| async { ApiError::NotFound("no such route".into()) })
        .method_not_allowed_fallback(|| async {
            ApiError::MethodNotAllowed("this method is not allowed on this path".into())
        })
        .with_state(state)
}

/// `GET /openapi.json`.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "lidarmill",
        description = "Airborne LiDAR georeferencing, boresight calibration and accuracy reports. \
Every /v1 call needs `Authorization: Bearer KEY` (`lidarmill token create --org NAME`); errors are \
`application/problem+json` with a `detail` that says what is wrong. Times are RFC 3339.",
        license(name = "MIT OR Apache-2.0")
    ),
    paths(
        ops::healthz,
        ops::readyz,
        ops::metrics,
        ops::openapi_json,
        ops::organisation,
        sensors::create_sensor,
        sensors::list_sensors,
        sensors::get_sensor,
        sensors::create_calibration,
        sensors::list_calibrations,
        sensors::get_calibration,
        sensors::reprocess,
        flights::create_flight,
        flights::list_flights,
        flights::get_flight,
        flights::delete_flight,
        files::put_file,
        files::create_upload,
        files::patch_upload,
        files::head_upload,
        jobs::create_job,
        jobs::get_job,
        jobs::job_events,
        jobs::cancel_job,
        jobs::retry_job,
        artifacts::list_artifacts,
        artifacts::get_artifact,
    ),
    modifiers(&BearerAuth),
    security(("bearer" = []))
)]
pub struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{Http, HttpAuthScheme, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)),
        );
    }
}

/// The OpenAPI document, pretty JSON with a final newline (as committed).
pub fn openapi_json() -> String {
    let mut s = ApiDoc::openapi()
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}

/// Serves until `shutdown` resolves; requests in flight finish first.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router(state))
        .with_graceful_shutdown(shutdown)
        .await
}

/// A handler's state and organisation, for brevity.
pub type St = State<AppState>;
