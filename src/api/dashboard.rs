//! The dashboard: a page at `/` and its assets under `/ui/`, plain ES modules and CSS from
//! `web/`, embedded in the binary so that nothing is installed beside it.
//!
//! The page is a client of the `/v1` API like any other: it asks for a key once, keeps it in
//! the tab's session storage and sends it in `Authorization`, so these routes need no key and
//! serve nothing of an organisation. Every answer carries a strict
//! `Content-Security-Policy` (scripts, styles, workers and connections from this origin only,
//! no inline script, no framing by other pages), `X-Content-Type-Options: nosniff` and
//! `Referrer-Policy: no-referrer`; the assets are revalidated on each load by their `ETag`
//! (the SHA-256 of the bytes), so a new binary's page is never mixed with an old one's modules.
//!
//! `LIDARMILL_DASHBOARD_DIR=web` makes `serve` read the assets from that folder at each
//! request instead (`Cache-Control: no-store`), to work on the page without rebuilding.

use super::{ApiError, AppState};
use axum::Router;
use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::OnceLock;

/// The policy of every dashboard answer. `img-src data: blob:` is for the report's embedded
/// plots and the downloads the page makes; `style-src` has no `'unsafe-inline'`, so the
/// report's own style sheet reaches its shadow root through the CSSOM.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; \
connect-src 'self'; worker-src 'self'; font-src 'self'; base-uri 'none'; form-action 'none'; \
frame-ancestors 'none'";

/// One embedded file of `web/`.
struct Asset {
    path: &'static str,
    bytes: &'static [u8],
}

macro_rules! asset {
    ($path:literal) => {
        Asset {
            path: $path,
            bytes: include_bytes!(concat!("../../web/", $path)),
        }
    };
}

/// Every file of `web/` the page uses; a file not listed here is not served.
const ASSETS: &[Asset] = &[
    asset!("index.html"),
    asset!("style.css"),
    asset!("icon.svg"),
    asset!("app.js"),
    asset!("api.js"),
    asset!("util.js"),
    asset!("sha256.js"),
    asset!("hash-worker.js"),
    asset!("upload.js"),
    asset!("map.js"),
    asset!("chart.js"),
    asset!("pages/login.js"),
    asset!("pages/flights.js"),
    asset!("pages/flight.js"),
    asset!("pages/job.js"),
    asset!("pages/sensors.js"),
    asset!("pages/sensor.js"),
    asset!("pages/report.js"),
];

/// The content type of a file, by its extension.
fn content_type(path: &str) -> &'static str {
    match path.rsplit_once('.').map(|(_, e)| e) {
        Some("html") => "text/html; charset=utf-8",
        Some("js") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("svg") => "image/svg+xml",
        Some("png") => "image/png",
        Some("json") => "application/json",
        _ => "application/octet-stream",
    }
}

/// A path under `/ui/` is served only when every segment is made of `A-Z a-z 0-9 . _ -` and
/// none starts with a dot: nothing climbs out of the folder or reaches a hidden file.
fn safe_path(path: &str) -> bool {
    !path.is_empty()
        && path.split('/').all(|seg| {
            !seg.is_empty()
                && !seg.starts_with('.')
                && seg
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
        })
}

/// The embedded assets by path: their bytes and ETag.
type Table = HashMap<&'static str, (&'static [u8], String)>;

/// Where the assets come from.
#[derive(Clone)]
enum Source {
    Embedded(&'static Table),
    Folder(PathBuf),
}

impl Source {
    fn from_env() -> Source {
        match std::env::var_os("LIDARMILL_DASHBOARD_DIR") {
            Some(dir) if !dir.is_empty() => Source::Folder(PathBuf::from(dir)),
            _ => Source::Embedded(embedded()),
        }
    }
}

/// The embedded assets, each with its ETag (the quoted SHA-256 of its bytes).
fn embedded() -> &'static Table {
    static TABLE: OnceLock<Table> = OnceLock::new();
    TABLE.get_or_init(|| {
        ASSETS
            .iter()
            .map(|a| {
                let etag = format!("\"{}\"", crate::store::hex(&Sha256::digest(a.bytes)));
                (a.path, (a.bytes, etag))
            })
            .collect()
    })
}

pub fn routes() -> Router<AppState> {
    let source = Source::from_env();
    let index = source.clone();
    Router::new()
        .route(
            "/",
            get(move |headers: HeaderMap| {
                let source = index.clone();
                async move { serve_asset(&source, "index.html", &headers).await }
            }),
        )
        .route(
            "/ui/{*path}",
            get(move |Path(path): Path<String>, headers: HeaderMap| {
                let source = source.clone();
                async move { serve_asset(&source, &path, &headers).await }
            }),
        )
}

fn with_headers(mut resp: Response, path: &str, cache: &'static str) -> Response {
    let h = resp.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(content_type(path)),
    );
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    resp
}

async fn serve_asset(source: &Source, path: &str, headers: &HeaderMap) -> Response {
    let missing = || ApiError::NotFound(format!("no dashboard file {path:?}")).into_response();
    if !safe_path(path) {
        return missing();
    }
    match source {
        Source::Embedded(table) => {
            let Some((bytes, etag)) = table.get(path) else {
                return missing();
            };
            let resp = if super::artifacts::if_none_match(headers, etag) {
                StatusCode::NOT_MODIFIED.into_response()
            } else {
                (StatusCode::OK, *bytes).into_response()
            };
            let mut resp = with_headers(resp, path, "no-cache");
            if let Ok(v) = HeaderValue::from_str(etag) {
                resp.headers_mut().insert(header::ETAG, v);
            }
            resp
        }
        Source::Folder(dir) => match tokio::fs::read(dir.join(path)).await {
            Ok(bytes) => with_headers((StatusCode::OK, bytes).into_response(), path, "no-store"),
            Err(_) => missing(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_that_climb_or_hide_are_not_served() {
        assert!(safe_path("pages/flight.js"));
        assert!(safe_path("index.html"));
        for bad in [
            "",
            "../Cargo.toml",
            "pages/../../x",
            ".env",
            "pages/.x",
            "a//b",
            "a\\b",
        ] {
            assert!(!safe_path(bad), "{bad:?}");
        }
    }

    #[test]
    fn every_embedded_asset_has_a_known_content_type() {
        for a in ASSETS {
            assert_ne!(
                content_type(a.path),
                "application/octet-stream",
                "{}",
                a.path
            );
        }
    }
}
