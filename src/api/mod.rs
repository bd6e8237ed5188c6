//! The REST service: axum routers per resource, the bearer-key extractor, one [`ApiError`]
//! that answers `application/problem+json`, and the OpenAPI document generated from the
//! handlers' annotations (`GET /openapi.json`, committed as `openapi/openapi.json`).
//!
//! Handlers hold no SQL (that is `store`) and no numbers (that is the pure core): they check
//! what came in, call the store, and shape the answer.

pub mod artifacts;
pub mod contract;
pub mod dashboard;
pub mod de;
pub mod error;
pub mod files;
pub mod flights;
pub mod jobs;
pub mod keys;
pub mod lists;
pub mod metrics;
pub mod observe;
pub mod ops;
pub mod own;
pub mod sensors;
pub mod time;
pub mod usage;

pub use error::ApiError;

use crate::store::{ApiKey, Org, Scope, Store};
use axum::Router;
use axum::extract::{DefaultBodyLimit, FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{HeaderName, HeaderValue, Method};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use utoipa::OpenApi;

/// The limits and openings of the API, as `serve` is told them.
#[derive(Clone, Debug)]
pub struct ApiConfig {
    /// Origins whose browsers may call the API (`--cors-origin`); empty: none.
    pub cors_origins: Vec<String>,
    /// Largest JSON request body, bytes.
    pub json_limit_bytes: usize,
    /// Time a request other than a stream (uploads, downloads, event streams) may take.
    pub request_timeout: Duration,
    /// Requests served at once; more are answered 503 at once.
    pub max_concurrent_requests: usize,
    /// Requests per second each key may make on average, and in a burst; 0: no limit.
    pub rate_per_key_per_s: f64,
    pub rate_burst: f64,
    /// Connections open at once; more wait in the listen backlog until one closes.
    pub max_connections: usize,
    /// Time a connection has to send a request's head (line and headers) once it began one,
    /// or to begin the next on a kept-alive connection.
    pub header_read_timeout: Duration,
    /// Time an upload's body may send nothing before it is abandoned.
    pub body_idle_timeout: Duration,
}

impl Default for ApiConfig {
    fn default() -> Self {
        ApiConfig {
            cors_origins: Vec::new(),
            json_limit_bytes: 1 << 20,
            request_timeout: Duration::from_secs(30),
            max_concurrent_requests: 1024,
            rate_per_key_per_s: 50.0,
            rate_burst: 200.0,
            max_connections: 4096,
            header_read_timeout: Duration::from_secs(10),
            body_idle_timeout: Duration::from_secs(60),
        }
    }
}

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub metrics: Arc<metrics::Metrics>,
    pub config: Arc<ApiConfig>,
    /// Resumable uploads a request is writing to right now (one writer each).
    pub uploads_busy: Arc<Mutex<std::collections::HashSet<String>>>,
    /// How often the event stream looks at a job (ms).
    pub event_poll_ms: u64,
    /// Turns true when the service stops: event streams end so that shutdown is not held up.
    pub shutdown: tokio::sync::watch::Receiver<bool>,
    /// Token buckets per key id: (tokens, last refill).
    buckets: Arc<Mutex<HashMap<String, (f64, Instant)>>>,
    /// Where job callbacks may go (checked as a job is created).
    pub callbacks: crate::jobs::callbacks::CallbackPolicy,
}

/// Keys whose buckets are remembered at most (full buckets are dropped first).
const BUCKETS_MAX: usize = 100_000;

impl AppState {
    /// `shutdown` turning true ends the event streams; `callbacks` says where job callbacks
    /// may go.
    pub fn new(
        store: Store,
        shutdown: tokio::sync::watch::Receiver<bool>,
        callbacks: crate::jobs::callbacks::CallbackPolicy,
        config: ApiConfig,
    ) -> AppState {
        AppState {
            store,
            metrics: Arc::new(metrics::Metrics::default()),
            config: Arc::new(config),
            uploads_busy: Arc::new(Mutex::new(Default::default())),
            event_poll_ms: 250,
            shutdown,
            buckets: Arc::new(Mutex::new(HashMap::new())),
            callbacks,
        }
    }

    /// Takes one request from the key's bucket; `Err(seconds)` until one is there again.
    fn take_token(&self, key_id: &str) -> Result<(), u64> {
        let rate = self.config.rate_per_key_per_s;
        if rate <= 0.0 {
            return Ok(());
        }
        let burst = self.config.rate_burst.max(1.0);
        let now = Instant::now();
        let Ok(mut b) = self.buckets.lock() else {
            return Ok(());
        };
        if b.len() >= BUCKETS_MAX && !b.contains_key(key_id) {
            b.retain(|_, (tokens, at)| {
                *tokens + now.duration_since(*at).as_secs_f64() * rate < burst
            });
        }
        let (tokens, at) = b.entry(key_id.to_string()).or_insert((burst, now));
        *tokens = (*tokens + now.duration_since(*at).as_secs_f64() * rate).min(burst);
        *at = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err(((1.0 - *tokens) / rate).ceil().max(1.0) as u64)
        }
    }
}

/// The caller's organisation, from `Authorization: Bearer KEY`, with the key's scope checked
/// against the request: a `read` key may only `GET` and `HEAD`, key management needs `admin`.
/// The key is looked up in the database on every request, so a revoked or expired key fails
/// on its next one.
pub struct Auth(pub Org);

/// The key a request was made with (in the request's extensions after [`Auth`]).
#[derive(Clone)]
pub struct CallerKey(pub ApiKey);

/// The scope a request needs.
fn scope_needed(method: &Method, path: &str) -> Scope {
    if path == "/v1/keys" || path.starts_with("/v1/keys/") {
        Scope::Admin
    } else if method == Method::GET || method == Method::HEAD {
        Scope::Read
    } else {
        Scope::Write
    }
}

/// The bearer key of an `Authorization` header.
fn bearer(parts: &Parts) -> Result<&str, ApiError> {
    let header = parts
        .headers
        .get(axum::http::header::AUTHORIZATION)
        .ok_or_else(|| {
            ApiError::Unauthorized("an Authorization: Bearer KEY header is needed".into())
        })?;
    let text = header
        .to_str()
        .map_err(|_| ApiError::Unauthorized("the Authorization header is not text".into()))?;
    let (scheme, key) = text.split_once(' ').ok_or_else(|| {
        ApiError::Unauthorized("the Authorization header must be `Bearer KEY`".into())
    })?;
    if !scheme.eq_ignore_ascii_case("bearer") || key.trim().is_empty() {
        return Err(ApiError::Unauthorized(
            "the Authorization header must be `Bearer KEY`".into(),
        ));
    }
    Ok(key.trim())
}

impl FromRequestParts<AppState> for Auth {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let secret = bearer(parts)?;
        let Some((key, org)) = state.store.key_for_secret(secret).await? else {
            return Err(ApiError::Unauthorized(
                "the API key is not known, revoked or expired".into(),
            ));
        };
        if let Some(ctx) = parts.extensions.get::<observe::RequestContext>() {
            ctx.set_org(&org.id);
        }
        let needed = scope_needed(&parts.method, parts.uri.path());
        if !key.scope.covers(needed) {
            return Err(ApiError::Forbidden(format!(
                "this key's scope is `{}`; {} {} needs a `{}` key",
                key.scope.as_str(),
                parts.method,
                parts
                    .extensions
                    .get::<axum::extract::MatchedPath>()
                    .map(|p| p.as_str())
                    .unwrap_or(parts.uri.path()),
                needed.as_str()
            )));
        }
        if let Err(secs) = state.take_token(&key.id) {
            return Err(ApiError::TooManyRequests(
                format!(
                    "this key made more than {} requests in a burst; try again in {secs} s",
                    state.config.rate_burst
                ),
                secs,
            ));
        }
        parts.extensions.insert(CallerKey(key));
        Ok(Auth(org))
    }
}

/// Headers a browser on another origin may send, and read.
const CORS_REQUEST_HEADERS: [&str; 8] = [
    "authorization",
    "content-type",
    "idempotency-key",
    "upload-offset",
    "x-request-id",
    "if-none-match",
    "range",
    "last-event-id",
];
const CORS_EXPOSED_HEADERS: [&str; 8] = [
    "upload-offset",
    "etag",
    "location",
    "x-request-id",
    "content-range",
    "retry-after",
    "accept-ranges",
    "content-length",
];

fn cors(origins: &[String]) -> Option<tower_http::cors::CorsLayer> {
    use tower_http::cors::{AllowOrigin, CorsLayer};
    if origins.is_empty() {
        return None;
    }
    let list: Vec<HeaderValue> = origins
        .iter()
        .filter_map(|o| HeaderValue::from_str(o.trim_end_matches('/')).ok())
        .collect();
    fn names(h: &[&'static str]) -> Vec<HeaderName> {
        h.iter().map(|n| HeaderName::from_static(n)).collect()
    }
    Some(
        CorsLayer::new()
            .allow_origin(AllowOrigin::list(list))
            .allow_methods([
                Method::GET,
                Method::HEAD,
                Method::POST,
                Method::PUT,
                Method::PATCH,
                Method::DELETE,
            ])
            .allow_headers(names(&CORS_REQUEST_HEADERS))
            .expose_headers(names(&CORS_EXPOSED_HEADERS))
            .allow_credentials(false)
            .max_age(Duration::from_secs(600)),
    )
}

/// The whole service, with its layers: from the outside in, CORS, the concurrency limit (503
/// when full), the request log, metrics and timeout ([`observe`]), the JSON body limit.
pub fn router(state: AppState) -> Router {
    let config = state.config.clone();
    let app = Router::new()
        .merge(ops::routes())
        .merge(keys::routes())
        .merge(sensors::routes())
        .merge(flights::routes())
        .merge(files::routes())
        .merge(jobs::routes())
        .merge(artifacts::routes())
        .merge(usage::routes())
        .merge(dashboard::routes())
        .fallback(|| async { ApiError::NotFound("no such route".into()) })
        .method_not_allowed_fallback(|| async {
            ApiError::MethodNotAllowed("this method is not allowed on this path".into())
        })
        .layer(DefaultBodyLimit::max(config.json_limit_bytes))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            observe::observe,
        ))
        .with_state(state);
    let app = app.layer(
        tower::ServiceBuilder::new()
            .layer(axum::error_handling::HandleErrorLayer::new(
                observe::overloaded,
            ))
            .load_shed()
            .layer(tower::limit::GlobalConcurrencyLimitLayer::new(
                config.max_concurrent_requests.max(1),
            )),
    );
    match cors(&config.cors_origins) {
        Some(c) => app.layer(c),
        None => app,
    }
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
        keys::create_key,
        keys::list_keys,
        keys::get_key,
        keys::revoke_key,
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
        flights::get_track,
        files::put_file,
        files::create_upload,
        files::patch_upload,
        files::head_upload,
        files::get_upload,
        jobs::create_job,
        jobs::list_jobs,
        jobs::list_flight_jobs,
        jobs::get_job,
        jobs::job_events,
        jobs::cancel_job,
        jobs::retry_job,
        jobs::list_lines,
        artifacts::list_artifacts,
        artifacts::get_artifact,
        usage::get_usage,
    ),
    components(schemas(
        flights::FlightOrderParam,
        jobs::JobOrderParam,
        jobs::JobStateParam,
        jobs::JobTypeParam,
        files::FileKindParam,
        sensors::SensorConfigSchema,
    )),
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
    let doc = serde_json::to_value(ApiDoc::openapi())
        .map(contract::finish)
        .and_then(|d| serde_json::to_string_pretty(&d));
    let mut s = doc.unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}

/// Serves until `shutdown` resolves; requests in flight finish first.
///
/// Slow and stalled clients hold nothing for long: at most `max_connections` connections are
/// open at once (more wait in the listen backlog, costing the service nothing), each has
/// `header_read_timeout` to send a request's head (a client that trickles its headers, or keeps
/// an idle connection, is closed), an upload body that sends nothing for `body_idle_timeout` is
/// abandoned ([`files`]), and every other request has `request_timeout`. A stalled reader of
/// an event stream holds its connection only: the stream is written as the socket takes it,
/// and no job or worker waits for it.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    use tower::ServiceExt;
    let max = state
        .config
        .max_connections
        .clamp(1, tokio::sync::Semaphore::MAX_PERMITS);
    let header_timeout = state.config.header_read_timeout;
    let app = router(state);
    let slots = Arc::new(tokio::sync::Semaphore::new(max));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let slot = tokio::select! {
            s = slots.clone().acquire_owned() => match s {
                Ok(s) => s,
                Err(_) => break,
            },
            _ = &mut shutdown => break,
        };
        let tcp = tokio::select! {
            a = listener.accept() => match a {
                Ok((tcp, _)) => tcp,
                Err(e) => {
                    // out of file descriptors, or a connection reset before it was taken
                    tracing::warn!(target: "lidarmill::http", error = %e, "accepting a connection");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let _ = tcp.set_nodelay(true);
        let app = app.clone();
        let mut stop = stop_rx.clone();
        tokio::spawn(async move {
            let _slot = slot;
            let service =
                hyper::service::service_fn(move |req: hyper::Request<hyper::body::Incoming>| {
                    app.clone().oneshot(req.map(axum::body::Body::new))
                });
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder.timer(TokioTimer::new());
            if !header_timeout.is_zero() {
                builder.header_read_timeout(header_timeout);
            }
            let conn = builder.serve_connection(TokioIo::new(tcp), service);
            let mut conn = std::pin::pin!(conn);
            tokio::select! {
                _ = conn.as_mut() => {}
                _ = async { drop(stop.wait_for(|s| *s).await) } => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.await;
                }
            }
        });
    }
    drop(listener);
    // the connections finish their requests in flight, then close
    let _ = stop_tx.send(true);
    let _ = slots.acquire_many(max as u32).await;
    Ok(())
}

/// A handler's state and organisation, for brevity.
pub type St = State<AppState>;
