//! A job's results: the list, and each file with `Range` (206), `ETag` (its SHA-256) and
//! `If-None-Match` (304), streamed from disk.

use super::error::Path;
use super::error::{ApiError, Json};
use super::lists::{CURSOR_DOC, LIMIT_DOC, List, QueryParams};
use super::own::own_job;
use super::{AppState, Auth, St};
use crate::store::Artifact;
use axum::Router;
use axum::body::Body;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Serialize;
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/jobs/{id}/artifacts", get(list_artifacts))
        .route("/v1/jobs/{id}/artifacts/{name}", get(get_artifact))
}

#[derive(Serialize, ToSchema)]
pub struct ArtifactView {
    pub name: String,
    /// point_cloud, calibration, report, plot, summary
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    pub content_type: String,
    /// Where to fetch it.
    pub url: String,
}

fn artifact_view(a: &Artifact) -> ArtifactView {
    ArtifactView {
        name: a.name.clone(),
        kind: a.kind.clone(),
        bytes: a.bytes,
        sha256: a.sha256.clone(),
        content_type: a.content_type.clone(),
        url: format!("/v1/jobs/{}/artifacts/{}", a.job_id, a.name),
    }
}

/// Whether the request's `If-None-Match` names `etag` (quoted; also weakly, or `*`): the
/// client's copy is current, and the answer is `304`.
pub(super) fn if_none_match(headers: &HeaderMap, etag: &str) -> bool {
    headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|inm| {
            inm.split(',').any(|t| {
                let t = t.trim();
                t == "*" || t == etag || t.strip_prefix("W/") == Some(etag)
            })
        })
}

#[utoipa::path(get, path = "/v1/jobs/{id}/artifacts", tag = "artifacts",
    params(("id" = String, Path),
           ("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, description = "the job's outputs, by name", body = List<ArtifactView>)))]
pub async fn list_artifacts(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    q: QueryParams,
) -> Result<Json<List<ArtifactView>>, ApiError> {
    q.only(&["limit", "cursor"])?;
    let job = own_job(&state, &org.id, &id).await?;
    let page = q.page("name", false)?;
    let list = state.store.list_artifacts(&job.id, &page).await?;
    Ok(Json(q.list("name", list, artifact_view)))
}

/// A `Range` that lies outside the file, or does not parse.
#[derive(Debug, PartialEq, Eq)]
pub struct Unsatisfiable;

/// A single `bytes=` range of a file of `len` bytes, inclusive. `Ok(None)`: serve it whole
/// (no header, several ranges, or a unit we do not speak).
pub fn parse_range(text: &str, len: u64) -> Result<Option<(u64, u64)>, Unsatisfiable> {
    let Some(spec) = text.trim().strip_prefix("bytes=") else {
        return Ok(None);
    };
    if spec.contains(',') {
        return Ok(None);
    }
    let (a, b) = spec.split_once('-').ok_or(Unsatisfiable)?;
    let (a, b) = (a.trim(), b.trim());
    let range = if a.is_empty() {
        let n: u64 = b.parse().map_err(|_| Unsatisfiable)?;
        if n == 0 || len == 0 {
            return Err(Unsatisfiable);
        }
        (len.saturating_sub(n), len - 1)
    } else {
        let start: u64 = a.parse().map_err(|_| Unsatisfiable)?;
        let end: u64 = if b.is_empty() {
            len.saturating_sub(1)
        } else {
            b.parse::<u64>()
                .map_err(|_| Unsatisfiable)?
                .min(len.saturating_sub(1))
        };
        if start >= len || end < start {
            return Err(Unsatisfiable);
        }
        (start, end)
    };
    Ok(Some(range))
}

#[utoipa::path(get, path = "/v1/jobs/{id}/artifacts/{name}", tag = "artifacts",
    params(("id" = String, Path), ("name" = String, Path),
           ("Range" = Option<String>, Header, description = "one `bytes=` range"),
           ("If-None-Match" = Option<String>, Header)),
    responses((status = 200, description = "the whole file; `ETag` is its quoted SHA-256"),
              (status = 206, description = "the range asked for, with `Content-Range`"),
              (status = 304, description = "unchanged since the ETag given"),
              (status = 404, body = super::error::Problem),
              (status = 416, description = "the range is outside the file", body = super::error::Problem)))]
pub async fn get_artifact(
    state: St,
    Auth(org): Auth,
    Path((id, name)): Path<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let job = own_job(&state, &org.id, &id).await?;
    if name.chars().any(char::is_control) {
        return Err(ApiError::not_found("artifact", &name));
    }
    let a = state
        .store
        .artifact(&job.id, &name)
        .await?
        .ok_or_else(|| ApiError::not_found("artifact", &name))?;
    let etag = format!("\"{}\"", a.sha256);
    let len = a.bytes.max(0) as u64;
    let mut base = HeaderMap::new();
    if let Ok(v) = HeaderValue::from_str(&etag) {
        base.insert(header::ETAG, v);
    }
    base.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
    base.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("private, max-age=0, must-revalidate"),
    );
    if if_none_match(&headers, &etag) {
        let mut r = StatusCode::NOT_MODIFIED.into_response();
        r.headers_mut().extend(base);
        return Ok(r);
    }
    // If-Range with another validator: the whole file
    let range_allowed = match headers.get(header::IF_RANGE).and_then(|v| v.to_str().ok()) {
        Some(v) => v.trim() == etag,
        None => true,
    };
    let range = match headers.get(header::RANGE).and_then(|v| v.to_str().ok()) {
        Some(r) if range_allowed => parse_range(r, len).map_err(|_| {
            ApiError::RangeNotSatisfiable(
                format!("Range {r:?} is outside the {len} bytes of {name}"),
                len,
            )
        })?,
        _ => None,
    };
    let (status, start, count) = match range {
        Some((s, e)) => (StatusCode::PARTIAL_CONTENT, s, e - s + 1),
        None => (StatusCode::OK, 0, len),
    };
    let stream = state
        .store
        .storage()
        .get_range(&a.path, start, count)
        .await
        .map_err(|e| ApiError::Internal(format!("reading the artifact: {e}")))?;
    let mut r = Response::new(Body::from_stream(stream));
    *r.status_mut() = status;
    let h = r.headers_mut();
    h.extend(base);
    if let Ok(v) = HeaderValue::from_str(&a.content_type) {
        h.insert(header::CONTENT_TYPE, v);
    }
    if let Ok(v) = HeaderValue::from_str(&count.to_string()) {
        h.insert(header::CONTENT_LENGTH, v);
    }
    if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{}\"", a.name)) {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    if status == StatusCode::PARTIAL_CONTENT
        && let Ok(v) =
            HeaderValue::from_str(&format!("bytes {}-{}/{len}", start, start + count - 1))
    {
        h.insert(header::CONTENT_RANGE, v);
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::{Unsatisfiable, parse_range};

    #[test]
    fn byte_ranges_parse_as_http_defines_them() {
        assert_eq!(parse_range("bytes=0-99", 1000), Ok(Some((0, 99))));
        assert_eq!(parse_range("bytes=900-", 1000), Ok(Some((900, 999))));
        assert_eq!(parse_range("bytes=-100", 1000), Ok(Some((900, 999))));
        assert_eq!(parse_range("bytes=990-2000", 1000), Ok(Some((990, 999))));
        assert_eq!(parse_range("bytes=0-1,5-6", 1000), Ok(None));
        assert_eq!(parse_range("items=0-1", 1000), Ok(None));
        assert_eq!(parse_range("bytes=1000-", 1000), Err(Unsatisfiable));
        assert_eq!(parse_range("bytes=5-2", 1000), Err(Unsatisfiable));
        assert_eq!(parse_range("bytes=x-", 1000), Err(Unsatisfiable));
    }
}
