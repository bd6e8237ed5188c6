//! Around every request: its id (`X-Request-Id`, taken when the client sent a usable one,
//! made otherwise, and returned), one structured log line when it is answered (method, route
//! template, status, duration, request id, organisation: never a key, a query string or a
//! body), its latency in the per-route histogram of `/metrics`, and the request timeout for
//! everything but the streams (uploads, downloads and event streams, which take as long as
//! their bytes do).

use super::{ApiError, AppState};
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderValue, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// What the log line of a request learns while it is handled.
#[derive(Clone, Default)]
pub struct RequestContext {
    pub request_id: String,
    org: Arc<Mutex<Option<String>>>,
}

impl RequestContext {
    /// The caller's organisation, once its key is known.
    pub fn set_org(&self, org_id: &str) {
        if let Ok(mut o) = self.org.lock() {
            *o = Some(org_id.to_string());
        }
    }

    fn org(&self) -> Option<String> {
        self.org.lock().ok().and_then(|o| o.clone())
    }
}

/// Routes whose answers stream for as long as their bytes take: no request timeout.
const STREAM_ROUTES: [(&str, &str); 4] = [
    ("PUT", "/v1/flights/{id}/files/{name}"),
    ("PATCH", "/v1/uploads/{id}"),
    ("GET", "/v1/jobs/{id}/artifacts/{name}"),
    ("GET", "/v1/jobs/{id}/events"),
];

/// A request id the client sent is kept when it is 1 to 128 visible ASCII characters.
fn usable_request_id(v: &HeaderValue) -> Option<String> {
    let s = v.to_str().ok()?;
    (!s.is_empty() && s.len() <= 128 && s.bytes().all(|b| b.is_ascii_graphic()))
        .then(|| s.to_string())
}

pub async fn observe(State(state): State<AppState>, mut req: Request, next: Next) -> Response {
    let started = Instant::now();
    let request_id = req
        .headers()
        .get("x-request-id")
        .and_then(usable_request_id)
        .unwrap_or_else(crate::store::new_id);
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string());
    let method = req.method().clone();
    let ctx = RequestContext {
        request_id: request_id.clone(),
        org: Default::default(),
    };
    req.extensions_mut().insert(ctx.clone());
    let route_label = route.as_deref().unwrap_or("(no route)");
    let streams = STREAM_ROUTES.iter().any(|(m, r)| {
        (method.as_str() == *m || (*m == "GET" && method == Method::HEAD))
            && Some(*r) == route.as_deref()
    });
    let timeout = state.config.request_timeout;
    // a body announced over the JSON limit is refused before a byte of it is read
    let announced = req
        .headers()
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let limit = state.config.json_limit_bytes as u64;
    let mut resp = if let Some(n) = announced.filter(|n| !streams && *n > limit) {
        ApiError::PayloadTooLarge(format!(
            "the body is {n} bytes, more than the {limit} accepted (--json-limit-bytes)"
        ))
        .into_response()
    } else if streams || timeout.is_zero() {
        next.run(req).await
    } else {
        match tokio::time::timeout(timeout, next.run(req)).await {
            Ok(r) => r,
            Err(_) => ApiError::Unavailable(format!(
                "the request took longer than {} s and was abandoned; try again",
                timeout.as_secs_f64()
            ))
            .into_response(),
        }
    };
    if let Ok(v) = HeaderValue::from_str(&request_id) {
        resp.headers_mut().insert("x-request-id", v);
    }
    let status = resp.status().as_u16();
    let secs = started.elapsed().as_secs_f64();
    state
        .metrics
        .observe_request(method.as_str(), route_label, status, secs);
    let org = ctx.org();
    tracing::info!(
        target: "lidarmill::http",
        method = %method,
        route = route_label,
        status,
        duration_ms = (secs * 1e6).round() / 1e3,
        request_id = %request_id,
        org = org.as_deref().unwrap_or("-"),
        "request"
    );
    resp
}

/// The answer when the service is at its concurrency limit (or a layer failed).
pub async fn overloaded(err: tower::BoxError) -> Response {
    if err.is::<tower::load_shed::error::Overloaded>() {
        ApiError::Unavailable(
            "the service is at its limit of concurrent requests; try again".into(),
        )
        .into_response()
    } else {
        ApiError::Internal(format!("request layer: {err}")).into_response()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_ids_from_clients_are_kept_only_when_plain() {
        let ok = HeaderValue::from_static("abc-123_x.y");
        assert_eq!(usable_request_id(&ok).as_deref(), Some("abc-123_x.y"));
        assert_eq!(usable_request_id(&HeaderValue::from_static("a b")), None);
        assert_eq!(usable_request_id(&HeaderValue::from_static("")), None);
        let long = "x".repeat(129);
        assert_eq!(
            usable_request_id(&HeaderValue::from_str(&long).unwrap()),
            None
        );
    }
}
