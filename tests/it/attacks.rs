//! The attacks a public service meets, each with the answer it must get: every operation of the
//! OpenAPI document without a key (401) and with another organisation's key (404, or only its
//! own data), in one table that fails when an operation is added without an entry; file names
//! that climb out of their folder or hide; ids that are not ids; headers and bodies over their
//! limits (answered before the body is read); uploads racing on one name; keys kept only as
//! hashes; keys and callback secrets never in error texts or logs.

use crate::service::{
    TestDb, client_for, ok, on_both_databases, queue, sensor_and_flight, service, simulate_uav,
    wait_job, walk,
};
use axum::body::Body;
use axum::http::Method;
use lidarmill::client::{Client, Reply};
use lidarmill::jobs::callbacks::CallbackPolicy;
use serde_json::{Value, json};
use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::time::Duration;

/// What another organisation's key must get from an operation.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Other {
    /// A resource of the first organisation: 404, as if it did not exist.
    NotFound,
    /// A collection or the caller's own things: 2xx, and nothing of the first organisation.
    OnlyItsOwn,
    /// Open to anyone: no key needed.
    Public,
}

/// Every operation of `openapi/openapi.json`, with what another organisation gets. A new
/// operation without a line here fails [`every_operation_is_in_the_table`].
const OPERATIONS: &[(&str, &str, Other)] = &[
    ("GET", "/healthz", Other::Public),
    ("GET", "/readyz", Other::Public),
    ("GET", "/metrics", Other::Public),
    ("GET", "/openapi.json", Other::Public),
    ("GET", "/v1/organisation", Other::OnlyItsOwn),
    ("GET", "/v1/keys", Other::OnlyItsOwn),
    ("POST", "/v1/keys", Other::OnlyItsOwn),
    ("GET", "/v1/keys/{id}", Other::NotFound),
    ("POST", "/v1/keys/{id}/revoke", Other::NotFound),
    ("GET", "/v1/sensors", Other::OnlyItsOwn),
    ("POST", "/v1/sensors", Other::OnlyItsOwn),
    ("GET", "/v1/sensors/{id}", Other::NotFound),
    ("GET", "/v1/sensors/{id}/calibrations", Other::NotFound),
    ("POST", "/v1/sensors/{id}/calibrations", Other::NotFound),
    (
        "GET",
        "/v1/sensors/{id}/calibrations/{version}",
        Other::NotFound,
    ),
    ("POST", "/v1/sensors/{id}/reprocess", Other::NotFound),
    ("GET", "/v1/flights", Other::OnlyItsOwn),
    // a flight on the first organisation's sensor
    ("POST", "/v1/flights", Other::NotFound),
    ("GET", "/v1/flights/{id}", Other::NotFound),
    ("DELETE", "/v1/flights/{id}", Other::NotFound),
    ("GET", "/v1/flights/{id}/track", Other::NotFound),
    ("PUT", "/v1/flights/{id}/files/{name}", Other::NotFound),
    ("POST", "/v1/flights/{id}/uploads", Other::NotFound),
    ("GET", "/v1/flights/{id}/jobs", Other::NotFound),
    ("POST", "/v1/flights/{id}/jobs", Other::NotFound),
    ("GET", "/v1/jobs", Other::OnlyItsOwn),
    ("GET", "/v1/jobs/{id}", Other::NotFound),
    ("GET", "/v1/jobs/{id}/events", Other::NotFound),
    ("POST", "/v1/jobs/{id}/cancel", Other::NotFound),
    ("POST", "/v1/jobs/{id}/retry", Other::NotFound),
    ("GET", "/v1/jobs/{id}/lines", Other::NotFound),
    ("GET", "/v1/jobs/{id}/artifacts", Other::NotFound),
    ("GET", "/v1/jobs/{id}/artifacts/{name}", Other::NotFound),
    ("GET", "/v1/uploads/{id}", Other::NotFound),
    ("HEAD", "/v1/uploads/{id}", Other::NotFound),
    ("PATCH", "/v1/uploads/{id}", Other::NotFound),
    ("GET", "/v1/usage", Other::OnlyItsOwn),
];

/// The operations the document lists, as (METHOD, path template).
fn documented_operations() -> BTreeSet<(String, String)> {
    let doc: Value = serde_json::from_str(&lidarmill::api::openapi_json())
        .unwrap_or_else(|e| panic!("the OpenAPI document: {e}"));
    let mut ops = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().into_iter().flatten() {
        for method in item.as_object().into_iter().flatten().map(|(m, _)| m) {
            if ["get", "put", "post", "delete", "patch", "head"].contains(&method.as_str()) {
                ops.insert((method.to_uppercase(), path.clone()));
            }
        }
    }
    ops
}

#[test]
fn every_operation_is_in_the_table() {
    let table: BTreeSet<(String, String)> = OPERATIONS
        .iter()
        .map(|(m, p, _)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(
        table.len(),
        OPERATIONS.len(),
        "an operation is listed twice"
    );
    let documented = documented_operations();
    let missing: Vec<_> = documented.difference(&table).collect();
    let stale: Vec<_> = table.difference(&documented).collect();
    assert!(
        missing.is_empty() && stale.is_empty(),
        "operations without a line in OPERATIONS (say what another organisation gets): \
         {missing:?}; lines for operations the document no longer has: {stale:?}"
    );
}

/// The first organisation's things the table's paths name.
struct Ids {
    sensor: String,
    flight: String,
    job: String,
    artifact: String,
    upload: String,
    key: String,
    /// A sensor.json for sensors the other organisation makes.
    sensor_config: Value,
}

/// The request an operation makes on the first organisation's things.
fn request_for(
    method: &str,
    template: &str,
    ids: &Ids,
) -> (Method, String, Vec<(&'static str, String)>, Body) {
    let id = if template.starts_with("/v1/sensors/") {
        &ids.sensor
    } else if template.starts_with("/v1/flights/") {
        &ids.flight
    } else if template.starts_with("/v1/jobs/") {
        &ids.job
    } else if template.starts_with("/v1/uploads/") {
        &ids.upload
    } else {
        &ids.key
    };
    let path = template
        .replace("{id}", id)
        .replace("{version}", "1")
        .replace(
            "{name}",
            if template.contains("/artifacts/") {
                &ids.artifact
            } else {
                "other.csv"
            },
        );
    let json_body = |v: Value| {
        (
            vec![("content-type", "application/json".to_string())],
            Body::from(v.to_string()),
        )
    };
    let (path, (headers, body)) = match (method, template) {
        ("POST", "/v1/keys") => (path, json_body(json!({ "name": "b's", "scope": "read" }))),
        ("POST", "/v1/sensors") => (
            path,
            json_body(json!({ "name": "b's scanner", "config": ids.sensor_config })),
        ),
        ("POST", "/v1/sensors/{id}/calibrations") => (
            path,
            json_body(json!({
                "boresight_deg": { "roll": 0, "pitch": 0, "heading": 0 },
                "valid_from": "2026-01-01T00:00:00Z"
            })),
        ),
        ("POST", "/v1/sensors/{id}/reprocess") => (
            path,
            json_body(json!({ "from": "2026-01-01T00:00:00Z", "to": "2027-01-01T00:00:00Z" })),
        ),
        ("POST", "/v1/flights") => (
            path,
            json_body(json!({
                "name": "b's flight", "sensor_id": ids.sensor, "flown_at": "2026-05-01T10:00:00Z"
            })),
        ),
        ("PUT", _) => (
            format!("{path}?kind=checkpoints"),
            (
                vec![("content-type", "application/octet-stream".to_string())],
                Body::from("id,x,y,z\nc1,1,2,3\n"),
            ),
        ),
        ("POST", "/v1/flights/{id}/uploads") => (
            path,
            json_body(json!({
                "name": "y.csv", "kind": "checkpoints", "bytes": 1, "sha256": "0".repeat(64)
            })),
        ),
        ("POST", "/v1/flights/{id}/jobs") => (path, json_body(json!({ "type": "georeference" }))),
        ("PATCH", _) => (
            path,
            (
                vec![
                    ("upload-offset", "0".to_string()),
                    (
                        "content-type",
                        "application/offset+octet-stream".to_string(),
                    ),
                ],
                Body::from(vec![b'x'; 10]),
            ),
        ),
        ("POST", _) => (path, json_body(json!({}))),
        _ => (path, (Vec::new(), Body::empty())),
    };
    let method = Method::from_bytes(method.as_bytes()).unwrap_or(Method::GET);
    (method, path, headers, body)
}

async fn send(c: &Client, method: &str, template: &str, ids: &Ids) -> Reply {
    let (method, path, headers, body) = request_for(method, template, ids);
    c.request(method.clone(), &path, &headers, body)
        .await
        .unwrap_or_else(|e| panic!("{method} {path}: {e}"))
}

fn is_problem(r: &Reply) -> bool {
    r.headers
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|t| t.starts_with("application/problem+json"))
}

async fn every_operation_without_a_key_and_with_another_organisations(db: &TestDb) {
    let svc = service(db, 1).await;
    let a = &svc.client;
    let b = client_for(&svc.store, &svc.running, "other-co").await;
    let nobody = Client::new(&svc.running.base_url(), None).unwrap_or_else(|e| panic!("{e}"));
    let sim = simulate_uav(&db.data.join("sim"));
    let (sensor, flight) = sensor_and_flight(a, &sim, "a's scanner").await;
    let job = queue(a, &flight, json!({ "type": "georeference" })).await;
    let job = job["id"].as_str().unwrap_or_default().to_string();
    let done = wait_job(a, &job, Duration::from_secs(120)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let arts = ok(
        a.get(&format!("/v1/jobs/{job}/artifacts")).await,
        200,
        "artifacts",
    );
    let artifact = arts["items"][0]["name"]
        .as_str()
        .unwrap_or_else(|| panic!("no artifact: {arts}"))
        .to_string();
    let up = ok(
        a.post(
            &format!("/v1/flights/{flight}/uploads"),
            &json!({ "name": "x.csv", "kind": "checkpoints", "bytes": 10, "sha256": "0".repeat(64) }),
        )
        .await,
        201,
        "upload",
    );
    let keys = ok(a.get("/v1/keys").await, 200, "a's keys");
    let ids = Ids {
        sensor,
        flight,
        job,
        artifact,
        upload: up["id"].as_str().unwrap_or_default().to_string(),
        key: keys["items"][0]["id"]
            .as_str()
            .unwrap_or_default()
            .to_string(),
        sensor_config: crate::service::sensor_config(&sim),
    };
    let org_a = ok(a.get("/v1/organisation").await, 200, "a's organisation");
    let a_marks = [
        ids.sensor.as_str(),
        ids.flight.as_str(),
        ids.job.as_str(),
        ids.upload.as_str(),
        ids.key.as_str(),
        org_a["id"].as_str().unwrap_or("?"),
        org_a["callback_secret"].as_str().unwrap_or("?"),
    ];

    for &(method, template, other) in OPERATIONS {
        let what = format!("{method} {template}");
        // without a key
        let r = send(&nobody, method, template, &ids).await;
        if other == Other::Public {
            assert!(r.status < 400, "{what} without a key: {}", r.status);
        } else {
            assert_eq!(r.status, 401, "{what} without a key: {}", r.text());
            if method != "HEAD" {
                assert!(is_problem(&r), "{what}: a problem document");
            }
        }
        // with the other organisation's key
        if other == Other::Public {
            continue;
        }
        let r = send(&b, method, template, &ids).await;
        match other {
            Other::NotFound => {
                assert_eq!(
                    r.status,
                    404,
                    "{what} by another organisation: {}",
                    r.text()
                );
                if method != "HEAD" {
                    assert!(is_problem(&r), "{what}: a problem document");
                }
                // and the thing exists: the first organisation reads it (reads only)
                if method == "GET" && !template.ends_with("/events") {
                    let mine = send(a, method, template, &ids).await;
                    assert_eq!(mine.status, 200, "{what} by its owner: {}", mine.text());
                }
            }
            Other::OnlyItsOwn => {
                assert!(
                    (200..300).contains(&r.status),
                    "{what} by another organisation on its own: {} {}",
                    r.status,
                    r.text()
                );
                let text = r.text();
                for mark in a_marks {
                    assert!(
                        !text.contains(mark),
                        "{what} shows {mark} of another organisation: {text}"
                    );
                }
            }
            Other::Public => {}
        }
    }
    // nothing of the first organisation changed
    let f = ok(
        a.get(&format!("/v1/flights/{}", ids.flight)).await,
        200,
        "a's flight",
    );
    assert_eq!(f["id"], ids.flight.as_str());
    let j = ok(
        a.get(&format!("/v1/jobs/{}", ids.job)).await,
        200,
        "a's job",
    );
    assert_eq!(j["state"], "succeeded");
    let k = ok(
        a.get(&format!("/v1/keys/{}", ids.key)).await,
        200,
        "a's key",
    );
    assert!(k["revoked_at"].is_null(), "{k}");
    let u = ok(
        a.get(&format!("/v1/uploads/{}", ids.upload)).await,
        200,
        "a's upload",
    );
    assert_eq!(u["offset"], 0, "{u}");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    every_operation_answers_401_without_a_key_and_404_to_another_organisation_on_sqlite,
    every_operation_answers_401_without_a_key_and_404_to_another_organisation_on_postgres,
    every_operation_without_a_key_and_with_another_organisations
);

// ---------------------------------------------------------------- names and ids

/// Names that must never become a file: climbing out, absolute, hidden, NUL, too long, and
/// look-alikes of plain names (a one-dot leader for the dot, a Cyrillic a, a fullwidth s).
const BAD_NAMES: &[&str] = &[
    "..",
    "%2E%2E",
    "..%2Flidarmill.db",
    "a%2Fb.csv",
    "%2Fetc%2Fpasswd",
    "x%00.csv",
    ".hidden.csv",
    "c%5Cwin.csv",
    "sbet%E2%80%A4csv",
    "%D0%B0.csv",
    "%EF%BD%93.csv",
    "a%20b.csv",
];

async fn names_and_ids(db: &TestDb) {
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    // what is on the disk, and in the bucket when the files are in one
    let everything = || async {
        let mut all: BTreeSet<String> = walk(&db.data)
            .into_iter()
            .map(|p| p.display().to_string())
            .collect();
        if db.bucket.is_some() {
            all.extend(crate::service::stored_keys(&svc.store, "files").await);
        }
        all
    };
    let before = everything().await;
    let long = "a".repeat(201);
    for name in BAD_NAMES.iter().copied().chain([long.as_str()]) {
        let r = c
            .request(
                Method::PUT,
                &format!("/v1/flights/{flight}/files/{name}?kind=checkpoints"),
                &[("content-type", "application/octet-stream".into())],
                Body::from("id,x,y,z\nc1,1,2,3\n"),
            )
            .await
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(r.status, 422, "PUT of the name {name}: {}", r.text());
        assert!(is_problem(&r));
        let detail = r.json()["detail"].as_str().unwrap_or_default().to_string();
        assert!(detail.starts_with("name:"), "{name}: {detail}");
        // the same name in a resumable upload, where it arrives decoded in JSON
        let decoded = form_urlencoded::parse(format!("n={name}").as_bytes())
            .next()
            .map(|(_, v)| v.into_owned())
            .unwrap_or_default();
        let r = c
            .post(
                &format!("/v1/flights/{flight}/uploads"),
                &json!({ "name": decoded, "kind": "checkpoints", "bytes": 18, "sha256": "0".repeat(64) }),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 422, "upload named {decoded:?}: {}", r.text());
    }
    // a name the rules allow is taken
    let r = c
        .request(
            Method::PUT,
            &format!("/v1/flights/{flight}/files/ok-name_1.csv?kind=checkpoints"),
            &[("content-type", "application/octet-stream".into())],
            Body::from("id,x,y,z\nc1,1,2,3\n"),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 201, "{}", r.text());
    // nothing was written anywhere by the refused ones: only the accepted file is new
    let after = everything().await;
    let new: Vec<_> = after.difference(&before).collect();
    assert_eq!(new.len(), 1, "{new:?}");
    assert!(new[0].ends_with("-ok-name_1.csv"), "{new:?}");
    // an artifact name that climbs out of the job's folder is not served
    for name in [
        "..%2F..%2Flidarmill.db",
        "%2E%2E",
        "..%2F..%2F..%2Fetc%2Fpasswd",
    ] {
        let r = c
            .get(&format!(
                "/v1/jobs/{}/artifacts/{name}",
                lidarmill::store::new_id()
            ))
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 404, "{name}: {}", r.text());
    }

    // ids that are not ids: not found, never a server error or another thing
    let long_id = "7".repeat(2000);
    for id in [
        "not-an-id",
        "%27%20OR%20%271%27%3D%271",
        "1%3B%20DROP%20TABLE%20flights",
        "%00",
        "%E2%80%AE",
        long_id.as_str(),
    ] {
        for path in [
            format!("/v1/flights/{id}"),
            format!("/v1/sensors/{id}"),
            format!("/v1/jobs/{id}"),
            format!("/v1/uploads/{id}"),
            format!("/v1/keys/{id}"),
            format!("/v1/jobs/{id}/artifacts"),
        ] {
            let r = c.get(&path).await.unwrap_or_else(|e| panic!("{path}: {e}"));
            assert_eq!(r.status, 404, "{path}: {}", r.text());
            assert!(is_problem(&r), "{path}");
        }
    }
    // the flight is still there, with its files
    let f = ok(c.get(&format!("/v1/flights/{flight}")).await, 200, "flight");
    assert_eq!(f["id"], flight.as_str());
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    bad_file_names_and_ids_that_are_not_ids_are_refused_and_write_nothing_on_sqlite,
    bad_file_names_and_ids_that_are_not_ids_are_refused_and_write_nothing_on_postgres,
    names_and_ids
);

// ---------------------------------------------------------------- limits

/// Sends `head` (request line and headers, without the blank line) and no body; the status
/// line's code and the answer's text, read within `limit`.
fn raw_head_only(authority: &str, head: &str, limit: Duration) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(authority).unwrap_or_else(|e| panic!("{e}"));
    s.set_read_timeout(Some(limit))
        .unwrap_or_else(|e| panic!("{e}"));
    s.write_all(format!("{head}\r\n\r\n").as_bytes())
        .unwrap_or_else(|e| panic!("{e}"));
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    // the answer, up to its body's first bytes: the client never sends the body it announced
    loop {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                got.extend_from_slice(&buf[..n]);
                let text = String::from_utf8_lossy(&got);
                if let Some(at) = text.find("\r\n\r\n")
                    && text.len() > at + 4
                {
                    break;
                }
            }
            Err(e) => panic!("no answer within {limit:?} (the server waits for the body?): {e}"),
        }
    }
    let text = String::from_utf8_lossy(&got).to_string();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {text:?}"));
    (code, text)
}

async fn limits(db: &TestDb) {
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    let key = c.token.clone().unwrap_or_default();
    let authority = c.authority.clone();
    let auth = format!("Authorization: Bearer {key}");
    // a JSON body over the limit (1 MiB), announced and never sent: 413 at once
    let (code, text) = tokio::task::spawn_blocking({
        let (authority, auth) = (authority.clone(), auth.clone());
        move || {
            raw_head_only(
                &authority,
                &format!(
                    "POST /v1/sensors HTTP/1.1\r\nHost: x\r\n{auth}\r\nContent-Type: application/json\r\nContent-Length: 104857600"
                ),
                Duration::from_secs(10),
            )
        }
    })
    .await
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(code, 413, "{text}");
    assert!(text.contains("application/problem+json"), "{text}");
    // a file over its kind's limit (check points: CHECKPOINTS_MAX_BYTES), announced: 413
    // before a byte of it is read
    let (code, text) = tokio::task::spawn_blocking({
        let (authority, auth, flight) = (authority.clone(), auth.clone(), flight.clone());
        move || {
            raw_head_only(
                &authority,
                &format!(
                    "PUT /v1/flights/{flight}/files/big.csv?kind=checkpoints HTTP/1.1\r\nHost: x\r\n{auth}\r\nContent-Type: application/octet-stream\r\nContent-Length: 107374182400"
                ),
                Duration::from_secs(10),
            )
        }
    })
    .await
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(code, 413, "{text}");
    assert!(
        text.contains("big.csv"),
        "the answer names the file: {text}"
    );
    // a header over the limit: 431, and the service goes on
    let (code, text) = tokio::task::spawn_blocking({
        let authority = authority.clone();
        move || {
            raw_head_only(
                &authority,
                &format!(
                    "GET /v1/flights HTTP/1.1\r\nHost: x\r\nX-Padding: {}",
                    "p".repeat(1 << 20)
                ),
                Duration::from_secs(10),
            )
        }
    })
    .await
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(code, 431, "{}", &text[..text.len().min(300)]);
    let r = ok(c.get("/v1/flights").await, 200, "after the attacks");
    assert_eq!(r["items"].as_array().map(Vec::len), Some(1));
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    bodies_and_headers_over_their_limits_are_refused_before_the_body_is_read_on_sqlite,
    bodies_and_headers_over_their_limits_are_refused_before_the_body_is_read_on_postgres,
    limits
);

// ---------------------------------------------------------------- races

async fn racing_uploads(db: &TestDb) {
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    // eight uploads of one name at once, each with other contents
    let bodies: Vec<String> = (0..8)
        .map(|i| format!("id,x,y,z\nc{i},{i},2,3\n"))
        .collect();
    let mut tasks = Vec::new();
    for b in bodies.clone() {
        let c = c.clone();
        let flight = flight.clone();
        tasks.push(tokio::spawn(async move {
            c.request(
                Method::PUT,
                &format!("/v1/flights/{flight}/files/points.csv?kind=checkpoints"),
                &[("content-type", "application/octet-stream".into())],
                Body::from(b),
            )
            .await
        }));
    }
    for t in tasks {
        let r = t
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 201, "{}", r.text());
    }
    // one file of that name is left, whole: one of the eight, and its bytes on disk
    let files = svc
        .store
        .files(&flight)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let kept: Vec<_> = files.iter().filter(|f| f.name == "points.csv").collect();
    assert_eq!(kept.len(), 1, "{kept:?}");
    let bytes = crate::service::stored_bytes(&svc.store, &kept[0].path).await;
    let on_disk = String::from_utf8_lossy(&bytes).to_string();
    assert!(bodies.contains(&on_disk), "{on_disk:?}");
    assert_eq!(
        kept[0].sha256,
        lidarmill::store::hex(&<sha2::Sha256 as sha2::Digest>::digest(&bytes))
    );
    // the seven it replaced are gone from the disk (or the bucket), and nothing half-written
    // is left
    let stored: Vec<_> = crate::service::stored_keys(&svc.store, &format!("files/{flight}"))
        .await
        .into_iter()
        .filter(|p| p.ends_with("-points.csv"))
        .collect();
    assert_eq!(stored.len(), 1, "{stored:?}");
    let temps = walk(&db.data.join("uploads"));
    assert!(temps.is_empty(), "{temps:?}");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    uploads_racing_on_one_name_leave_one_whole_file_and_nothing_else_on_sqlite,
    uploads_racing_on_one_name_leave_one_whole_file_and_nothing_else_on_postgres,
    racing_uploads
);

// ---------------------------------------------------------------- storage quota

async fn put_cp(c: &Client, flight: &str, name: &str, body: Vec<u8>, chunked: bool) -> Reply {
    let body = if chunked {
        // no Content-Length: the length is known only once the body is read
        let frames = futures_util::stream::iter(
            body.chunks(1000)
                .map(|c| Ok::<_, std::io::Error>(axum::body::Bytes::copy_from_slice(c)))
                .collect::<Vec<_>>(),
        );
        Body::from_stream(frames)
    } else {
        Body::from(body)
    };
    c.request(
        Method::PUT,
        &format!("/v1/flights/{flight}/files/{name}?kind=checkpoints"),
        &[("content-type", "application/octet-stream".into())],
        body,
    )
    .await
    .unwrap_or_else(|e| panic!("PUT {name}: {e}"))
}

fn cp_bytes(rows: usize) -> Vec<u8> {
    let mut s = String::from("id,x,y,z\n");
    for i in 0..rows {
        s.push_str(&format!("q{i},{}.000,2.000,3.000\n", 1000 + i));
    }
    s.into_bytes()
}

/// A check point file longer than `above` bytes and at most `at_most`.
fn cp_between(above: i64, at_most: i64) -> Vec<u8> {
    let mut rows = 1;
    loop {
        let b = cp_bytes(rows);
        if b.len() as i64 > above {
            assert!(
                b.len() as i64 <= at_most,
                "no file between {above} and {at_most} bytes"
            );
            return b;
        }
        rows += 1;
    }
}

fn usage_of(v: &Value) -> (i64, Option<i64>) {
    (
        v["used_bytes"].as_i64().unwrap_or(-1),
        v["quota_bytes"].as_i64(),
    )
}

fn assert_over_quota(r: &Reply, used: i64, quota: i64, what: &str) {
    assert_eq!(r.status, 507, "{what}: {}", r.text());
    let p = r.json();
    assert_eq!(
        (p["used_bytes"].as_i64(), p["quota_bytes"].as_i64()),
        (Some(used), Some(quota)),
        "{what}: {p}"
    );
    let detail = p["detail"].as_str().unwrap_or_default();
    assert!(detail.contains("quota"), "{what}: {detail}");
}

async fn quota(db: &TestDb) {
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    let org = svc
        .store
        .org_by_name("survey-co")
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("no organisation"));
    let files_bytes: i64 = svc
        .store
        .files(&flight)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .iter()
        .map(|f| f.bytes)
        .sum();
    let u = ok(c.get("/v1/usage").await, 200, "usage");
    assert_eq!(usage_of(&u), (files_bytes, None), "{u}");
    assert_eq!(u["files_bytes"], files_bytes);

    // room for 10 000 bytes more
    let quota = files_bytes + 10_000;
    assert!(
        svc.store
            .set_storage_quota(&org.id, Some(quota))
            .await
            .unwrap_or_else(|e| panic!("{e}"))
    );
    let small = cp_bytes(100);
    assert!(small.len() < 10_000 && small.len() > 2_000);
    let big = cp_bytes(600);
    assert!(big.len() > 10_000);
    let r = put_cp(c, &flight, "a.csv", small.clone(), false).await;
    assert_eq!(r.status, 201, "{}", r.text());
    let used = files_bytes + small.len() as i64;
    // over the quota, announced: refused before the body is read; chunked: once it is
    for (chunked, what) in [
        (false, "a PUT over the quota"),
        (true, "a chunked PUT over it"),
    ] {
        let r = put_cp(c, &flight, "b.csv", big.clone(), chunked).await;
        assert_over_quota(&r, used, quota, what);
    }
    let names: Vec<String> = svc
        .store
        .files(&flight)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .into_iter()
        .map(|f| f.name)
        .collect();
    assert!(!names.contains(&"b.csv".to_string()), "{names:?}");
    assert!(walk(&db.data.join("uploads")).is_empty());
    // a resumable upload reserves its declared size
    let r = c
        .post(
            &format!("/v1/flights/{flight}/uploads"),
            &json!({ "name": "c.csv", "kind": "checkpoints", "bytes": big.len(),
                     "sha256": lidarmill::store::sha256_hex(&big) }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_over_quota(&r, used, quota, "a resumable upload over the quota");
    let mid = cp_bytes(80);
    let up = ok(
        c.post(
            &format!("/v1/flights/{flight}/uploads"),
            &json!({ "name": "d.csv", "kind": "checkpoints", "bytes": mid.len(),
                     "sha256": lidarmill::store::sha256_hex(&mid) }),
        )
        .await,
        201,
        "a resumable upload within the quota",
    );
    let reserved = used + mid.len() as i64;
    let u = ok(c.get("/v1/usage").await, 200, "usage");
    assert_eq!(usage_of(&u), (reserved, Some(quota)), "{u}");
    assert_eq!(u["uploads_bytes"], mid.len() as i64);
    // what is reserved is counted against the next upload: a file that would fit without it
    let tight = cp_between(quota - reserved, quota - used);
    let r = put_cp(c, &flight, "e.csv", tight, false).await;
    assert_over_quota(&r, reserved, quota, "a PUT past the reservation");
    // the reserved upload finishes
    let uid = up["id"].as_str().unwrap_or_default();
    let r = c
        .request(
            Method::PATCH,
            &format!("/v1/uploads/{uid}"),
            &[
                ("upload-offset", "0".into()),
                ("content-type", "application/offset+octet-stream".into()),
            ],
            Body::from(mid.clone()),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 200, "the last chunk: {}", r.text());
    // a file replaced counts as freed: a.csv again, a little larger, fits
    let now = ok(c.get("/v1/usage").await, 200, "usage")["used_bytes"]
        .as_i64()
        .unwrap_or(-1);
    let a2 = cp_between(quota - now, quota - now + small.len() as i64);
    let r = put_cp(c, &flight, "a.csv", a2.clone(), false).await;
    assert_eq!(
        r.status,
        201,
        "replacing a file within the quota: {}",
        r.text()
    );
    let u = ok(c.get("/v1/usage").await, 200, "usage");
    assert_eq!(
        usage_of(&u).0,
        now - small.len() as i64 + a2.len() as i64,
        "{u}"
    );
    // lifted: the big one goes in
    assert!(
        svc.store
            .set_storage_quota(&org.id, None)
            .await
            .unwrap_or_else(|e| panic!("{e}"))
    );
    let r = put_cp(c, &flight, "b.csv", big, true).await;
    assert_eq!(r.status, 201, "{}", r.text());
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    uploads_past_the_storage_quota_answer_507_with_the_bytes_used_and_allowed_on_sqlite,
    uploads_past_the_storage_quota_answer_507_with_the_bytes_used_and_allowed_on_postgres,
    quota
);

// ---------------------------------------------------------------- secrets

async fn secrets(db: &TestDb) {
    let key = crate::service_ops::token_create(db, "survey-co");
    let mut serve = crate::service_ops::spawn_logged(
        std::process::Command::new(env!("CARGO_BIN_EXE_lidarmill"))
            .args(["serve", "--bind", "127.0.0.1:0", "--workers", "1"])
            .args(["--log-level", "debug", "--log-format", "json"])
            .args(["--callback-allow-private", "--database", &db.url, "--data"])
            .arg(&db.data)
            .args(db.storage_args())
            .envs(db.storage_env()),
        "serve",
    );
    let base = serve.serving_url().await;
    let c = Client::new(&base, Some(key.clone())).unwrap_or_else(|e| panic!("{e}"));
    let org = ok(c.get("/v1/organisation").await, 200, "organisation");
    let callback_secret = org["callback_secret"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(callback_secret.len() >= 16, "{org}");

    // the key is kept as its SHA-256 only, which is what a request's key is looked up by (so
    // no comparison of secrets runs in time that depends on them): the row has the hash, and
    // the SQLite file and its journal hold the key nowhere
    let store = db.store().await;
    let hash = lidarmill::store::sha256_hex(key.as_bytes());
    let q = "SELECT key_hash, prefix FROM api_keys WHERE key_hash = $1";
    let row: (String, String) = if db.url.starts_with("sqlite:") {
        let pool = sqlx::SqlitePool::connect(&db.url)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let row = sqlx::query_as(q).bind(&hash).fetch_one(&pool).await;
        pool.close().await;
        row
    } else {
        let pool = sqlx::PgPool::connect(&db.url)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let row = sqlx::query_as(q).bind(&hash).fetch_one(&pool).await;
        pool.close().await;
        row
    }
    .unwrap_or_else(|e| panic!("the key's row by its hash: {e}"));
    assert_eq!(row.0, hash);
    assert!(
        key.starts_with(&row.1) && row.1.len() < key.len() / 2,
        "{row:?}"
    );
    if db.url.starts_with("sqlite:") {
        for f in walk(&db.data) {
            if f.to_string_lossy().contains("lidarmill.db") {
                let bytes = std::fs::read(&f).unwrap_or_default();
                assert!(
                    !bytes.windows(key.len()).any(|w| w == key.as_bytes()),
                    "{} holds the key",
                    f.display()
                );
            }
        }
    }

    // wrong keys, near and far, and keys in the wrong places: 401, and the key is not echoed
    let mut near = key.clone().into_bytes();
    let last = near.len() - 1;
    near[last] = if near[last] == b'a' { b'b' } else { b'a' };
    let near = String::from_utf8(near).unwrap_or_default();
    let nobody = Client::new(&base, None).unwrap_or_else(|e| panic!("{e}"));
    for (headers, what) in [
        (
            vec![("authorization", format!("Bearer {near}"))],
            "a near key",
        ),
        (
            vec![("authorization", format!("Basic {key}"))],
            "the key as Basic",
        ),
        (
            vec![("authorization", key.clone())],
            "the key without a scheme",
        ),
        (
            vec![("x-api-key", key.clone())],
            "the key in another header",
        ),
    ] {
        let r = nobody
            .request(Method::GET, "/v1/flights", &headers, Body::empty())
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 401, "{what}: {}", r.text());
        let text = format!("{:?} {}", r.headers, r.text());
        assert!(
            !text.contains(&key) && !text.contains(&near),
            "{what} echoed: {text}"
        );
    }
    let r = nobody
        .get(&format!("/v1/flights?api_key={key}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 401);
    assert!(!r.text().contains(&key));
    // a job whose callback URL carries the receiver's token, delivered to a closed port
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(&c, &sim, "s").await;
    let job = queue(
        &c,
        &flight,
        json!({ "type": "georeference", "callback_url": "http://127.0.0.1:9/hook?token=receiver-token-1234" }),
    )
    .await;
    let job = job["id"].as_str().unwrap_or_default().to_string();
    let done = wait_job(&c, &job, Duration::from_secs(120)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    serve
        .wait_line("callback not delivered", Duration::from_secs(30))
        .await;
    let lines = serve.drain();
    assert!(lines.len() > 10, "{lines:?}");
    // and the bucket's secret key, when the files are in one
    let bucket_secret: Vec<String> = db
        .storage_env()
        .into_iter()
        .filter(|(k, _)| k == "AWS_SECRET_ACCESS_KEY")
        .map(|(_, v)| v)
        .collect();
    for l in &lines {
        for secret in [
            key.as_str(),
            near.as_str(),
            callback_secret.as_str(),
            "receiver-token-1234",
        ]
        .into_iter()
        .chain(bucket_secret.iter().map(String::as_str))
        {
            assert!(!l.contains(secret), "a secret in the log: {l}");
        }
    }
    store.close().await;
}

on_both_databases!(
    keys_are_kept_as_hashes_and_no_secret_reaches_an_error_or_a_log_on_sqlite,
    keys_are_kept_as_hashes_and_no_secret_reaches_an_error_or_a_log_on_postgres,
    secrets
);

// ---------------------------------------------------------------- slow clients

/// A connection that sends `bytes` and then nothing.
fn stalled(authority: &str, bytes: &[u8]) -> std::net::TcpStream {
    let mut s = std::net::TcpStream::connect(authority).unwrap_or_else(|e| panic!("{e}"));
    s.write_all(bytes).unwrap_or_else(|e| panic!("{e}"));
    s
}

/// Whether the server closed `s` within `limit` (what it wrote first is read and dropped).
fn closed_within(s: &mut std::net::TcpStream, limit: Duration) -> bool {
    let t0 = std::time::Instant::now();
    let _ = s.set_read_timeout(Some(Duration::from_millis(200)));
    let mut buf = [0u8; 4096];
    while t0.elapsed() < limit {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => return true,
            Err(_) => {}
        }
    }
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_stalled_clients_hold_no_connection_for_long() {
    let db = TestDb::sqlite("slowloris").await;
    let store = db.store().await;
    let api = lidarmill::api::ApiConfig {
        max_connections: 8,
        header_read_timeout: Duration::from_secs(1),
        body_idle_timeout: Duration::from_secs(1),
        ..Default::default()
    };
    let running = lidarmill::service::start_with(
        store.clone(),
        "127.0.0.1:0",
        crate::service::test_workers(0),
        CallbackPolicy::default(),
        api,
    )
    .await
    .unwrap_or_else(|e| panic!("{e}"));
    let c = client_for(&store, &running, "survey-co").await;
    let authority = c.authority.clone();
    let key = c.token.clone().unwrap_or_default();
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(&c, &sim, "s").await;
    let job = queue(&c, &flight, json!({ "type": "georeference" })).await;
    let job = job["id"].as_str().unwrap_or_default().to_string();
    let (mut trickling, mut idle, mut body, events) = tokio::task::spawn_blocking({
        let (authority, key, flight) = (authority.clone(), key.clone(), flight.clone());
        move || {
            // every connection the service takes, held by clients that stall: some in their
            // headers, some idle before their first byte, one in an upload's body, and one
            // reading nothing of the event stream of a job that stays queued
            let trickling: Vec<_> = (0..4)
                .map(|_| stalled(&authority, b"GET /v1/flights HTTP/1.1\r\nHost: x\r\nX-Slow: "))
                .collect();
            let idle: Vec<_> = (0..2).map(|_| stalled(&authority, b"")).collect();
            let body = stalled(
                &authority,
                format!(
                    "PUT /v1/flights/{flight}/files/slow.csv?kind=checkpoints HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\nContent-Length: 1000\r\n\r\nid,x,y,z\n"
                )
                .as_bytes(),
            );
            let events = stalled(
                &authority,
                format!("GET /v1/jobs/{job}/events HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\n\r\n")
                    .as_bytes(),
            );
            (trickling, idle, body, events)
        }
    })
    .await
    .unwrap_or_else(|e| panic!("{e}"));
    // a client that behaves is served once the stalled ones are closed, within a few seconds
    let t0 = std::time::Instant::now();
    let r = tokio::time::timeout(Duration::from_secs(10), c.get("/v1/flights"))
        .await
        .unwrap_or_else(|_| panic!("a good client waited 10 s behind stalled ones"))
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 200);
    assert!(t0.elapsed() < Duration::from_secs(6), "{:?}", t0.elapsed());
    let (trickling, idle, body) = tokio::task::spawn_blocking(move || {
        let t: Vec<bool> = trickling
            .iter_mut()
            .map(|s| closed_within(s, Duration::from_secs(5)))
            .collect();
        let i: Vec<bool> = idle
            .iter_mut()
            .map(|s| closed_within(s, Duration::from_secs(5)))
            .collect();
        // the stalled body: answered, then closed
        let _ = body.set_read_timeout(Some(Duration::from_secs(5)));
        let mut answer = Vec::new();
        let _ = body.read_to_end(&mut answer);
        (t, i, String::from_utf8_lossy(&answer).to_string())
    })
    .await
    .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        trickling.iter().all(|c| *c),
        "trickled headers not cut: {trickling:?}"
    );
    assert!(
        idle.iter().all(|c| *c),
        "idle connections not closed: {idle:?}"
    );
    assert!(body.starts_with("HTTP/1.1 400"), "{body}");
    assert!(body.contains("sent nothing for 1 s"), "{body}");
    // nothing of the abandoned upload was kept
    let f = ok(c.get(&format!("/v1/flights/{flight}")).await, 200, "flight");
    assert!(
        f["files"]
            .as_array()
            .into_iter()
            .flatten()
            .all(|x| x["name"] != "slow.csv"),
        "{f}"
    );
    assert!(walk(&db.data.join("uploads")).is_empty());
    // the unread event stream holds its connection only, and does not hold up the shutdown
    let t0 = std::time::Instant::now();
    tokio::time::timeout(Duration::from_secs(20), running.shutdown())
        .await
        .unwrap_or_else(|_| panic!("the shutdown waited on a stalled client"));
    assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
    drop(events);
    store.close().await;
    db.drop_db().await;
}
