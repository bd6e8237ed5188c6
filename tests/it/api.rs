//! The API as its clients use it: keys and scopes, lists, browsers on other origins, request
//! ids, limits.

use crate::service::{TestDb, client_for, ok, service, test_workers};
use axum::body::Body;
use axum::http::Method;
use lidarmill::api::ApiConfig;
use lidarmill::client::{Client, Reply};
use lidarmill::jobs::callbacks::CallbackPolicy;
use lidarmill::service::start_with;
use lidarmill::store::{NewJob, Store};
use serde_json::{Value, json};
use std::collections::HashSet;
use std::time::Duration;

/// A minimal valid sensor.json.
fn sensor_json() -> Value {
    json!({
        "name": "VQ-780",
        "lever_arm_m": [0.1, 0.0, -0.2],
        "boresight_deg": {"roll": 0.0, "pitch": 0.0, "heading": 0.0},
        "range_offset_m": 0.0,
        "scanner": {"pattern": "line", "fov_deg": 60.0, "pulse_rate_hz": 100000.0, "scan_rate_hz": 50.0}
    })
}

async fn call(client: &Client, method: Method, path: &str, body: Option<Value>) -> Reply {
    let (headers, body) = match body {
        Some(v) => (
            vec![("content-type", "application/json".to_string())],
            Body::from(v.to_string()),
        ),
        None => (vec![], Body::empty()),
    };
    client
        .request(method.clone(), path, &headers, body)
        .await
        .unwrap_or_else(|e| panic!("{method} {path}: {e}"))
}

/// Every operation of the served document: (method, path template).
fn operations() -> Vec<(Method, String)> {
    let doc: Value = serde_json::from_str(&lidarmill::api::openapi_json()).unwrap();
    let mut ops = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            let m = Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
            ops.push((m, path.clone()));
        }
    }
    assert!(ops.len() > 30, "{ops:?}");
    ops
}

/// A path with its ids filled in.
fn fill(template: &str, id: &str) -> String {
    template
        .replace("{id}", id)
        .replace("{name}", "strip_1.lmr")
        .replace("{version}", "1")
}

async fn make_key(admin: &Client, scope: &str, expires_at: Option<String>) -> (String, String) {
    let mut body = json!({"name": format!("{scope} key"), "scope": scope});
    if let Some(t) = expires_at {
        body["expires_at"] = json!(t);
    }
    let made = ok(admin.post("/v1/keys", &body).await, 201, "make key");
    assert_eq!(made["scope"], scope);
    assert_eq!(made["active"], true);
    let secret = made["key"].as_str().unwrap().to_string();
    assert!(secret.starts_with(made["prefix"].as_str().unwrap()));
    (made["id"].as_str().unwrap().to_string(), secret)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_read_key_reads_everything_and_changes_nothing() {
    let db = TestDb::sqlite("read-key").await;
    let svc = service(&db, 0).await;
    let admin = &svc.client;
    let sensor = ok(
        admin
            .post(
                "/v1/sensors",
                &json!({"name": "s1", "config": sensor_json()}),
            )
            .await,
        201,
        "sensor",
    );
    let sensor_id = sensor["id"].as_str().unwrap();
    let flight = ok(
        admin
            .post(
                "/v1/flights",
                &json!({"name": "f1", "sensor_id": sensor_id, "flown_at": "2026-05-01T10:00:00Z"}),
            )
            .await,
        201,
        "flight",
    );
    let flight_id = flight["id"].as_str().unwrap();
    let (_, secret) = make_key(admin, "read", None).await;
    let reader = Client::new(&svc.running.base_url(), Some(secret)).unwrap();
    let listed = ok(reader.get("/v1/flights").await, 200, "read key lists");
    assert_eq!(listed["items"][0]["id"], flight_id);
    ok(
        reader.get(&format!("/v1/sensors/{sensor_id}")).await,
        200,
        "read key reads",
    );
    ok(reader.get("/v1/jobs").await, 200, "read key lists jobs");
    // every operation that is not a read, as the document lists them (a new route is tried
    // without this test changing), is refused before anything is looked at
    let mut tried = 0;
    for (method, template) in operations() {
        if method == Method::GET || method == Method::HEAD || !template.starts_with("/v1/") {
            continue;
        }
        let id = if template.starts_with("/v1/sensors") {
            sensor_id
        } else {
            flight_id
        };
        let path = fill(&template, id);
        let r = call(&reader, method.clone(), &path, Some(json!({}))).await;
        assert_eq!(r.status, 403, "{method} {path}: {}", r.text());
        assert!(r.text().contains("`read`"), "{}", r.text());
        tried += 1;
    }
    assert!(tried >= 12, "only {tried} write operations");
    // nothing was made: one sensor, one flight, no job, the admin's and the read key
    let sensors = ok(admin.get("/v1/sensors").await, 200, "sensors");
    assert_eq!(sensors["items"].as_array().unwrap().len(), 1);
    let flights = ok(admin.get("/v1/flights").await, 200, "flights");
    assert_eq!(flights["items"].as_array().unwrap().len(), 1);
    let jobs = ok(admin.get("/v1/jobs").await, 200, "jobs");
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0);
    let calibrations = ok(
        admin
            .get(&format!("/v1/sensors/{sensor_id}/calibrations"))
            .await,
        200,
        "calibrations",
    );
    assert_eq!(calibrations["items"].as_array().unwrap().len(), 1);
    svc.running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_v1_operation_needs_a_key() {
    let db = TestDb::sqlite("no-key").await;
    let svc = service(&db, 0).await;
    let anonymous = Client::new(&svc.running.base_url(), None).unwrap();
    let wrong = Client::new(&svc.running.base_url(), Some("lm_0000".into())).unwrap();
    for (method, template) in operations() {
        if !template.starts_with("/v1/") {
            continue;
        }
        let path = fill(&template, "01a2931c-bf0d-7611-bc3b-e53539e56e1b");
        for client in [&anonymous, &wrong] {
            let r = call(client, method.clone(), &path, None).await;
            assert_eq!(r.status, 401, "{method} {path}: {}", r.text());
            assert_eq!(r.header("www-authenticate"), Some("Bearer"));
            assert_eq!(r.header("content-type"), Some("application/problem+json"));
        }
    }
    svc.running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_are_made_listed_and_revoked_and_fail_at_once() {
    let db = TestDb::sqlite("keys").await;
    let svc = service(&db, 0).await;
    let admin = &svc.client;
    let (write_id, write_secret) = make_key(admin, "write", None).await;
    let writer = Client::new(&svc.running.base_url(), Some(write_secret.clone())).unwrap();
    ok(
        writer
            .post(
                "/v1/sensors",
                &json!({"name": "w", "config": sensor_json()}),
            )
            .await,
        201,
        "a write key writes",
    );
    // a write key does not manage keys
    let r = writer
        .post("/v1/keys", &json!({"name": "x", "scope": "admin"}))
        .await
        .unwrap();
    assert_eq!(r.status, 403, "{}", r.text());
    // listed, without secrets
    let list = ok(admin.get("/v1/keys").await, 200, "list keys");
    let text = list.to_string();
    assert!(
        !text.contains(&write_secret),
        "a listed key shows its secret"
    );
    assert!(text.contains(&write_id));
    // revoked: refused on its very next request
    let revoked = ok(
        admin
            .post(&format!("/v1/keys/{write_id}/revoke"), &json!({}))
            .await,
        200,
        "revoke",
    );
    assert_eq!(revoked["active"], false);
    assert!(revoked["revoked_at"].is_string());
    let r = writer.get("/v1/sensors").await.unwrap();
    assert_eq!(r.status, 401, "a revoked key still works: {}", r.text());
    // a key does not revoke itself
    let me = ok(admin.get("/v1/keys").await, 200, "keys")["items"]
        .as_array()
        .unwrap()
        .iter()
        .find(|k| k["name"] == "tests")
        .map(|k| k["id"].as_str().unwrap().to_string())
        .unwrap();
    let r = admin
        .post(&format!("/v1/keys/{me}/revoke"), &json!({}))
        .await
        .unwrap();
    assert_eq!(r.status, 409, "{}", r.text());
    // another organisation's key id is not found
    let other = client_for(&svc.store, &svc.running, "other-co").await;
    let r = other
        .post(&format!("/v1/keys/{write_id}/revoke"), &json!({}))
        .await
        .unwrap();
    assert_eq!(r.status, 404, "{}", r.text());
    // an expiring key works until its time, then fails
    let soon = lidarmill::api::time::format_ms(lidarmill::store::now_ms() + 1500);
    let (_, secret) = make_key(admin, "read", Some(soon)).await;
    let short = Client::new(&svc.running.base_url(), Some(secret)).unwrap();
    ok(short.get("/v1/flights").await, 200, "before expiry");
    tokio::time::sleep(Duration::from_millis(1700)).await;
    let r = short.get("/v1/flights").await.unwrap();
    assert_eq!(r.status, 401, "an expired key still works");
    // an expiry in the past is refused
    let r = admin
        .post(
            "/v1/keys",
            &json!({"name": "late", "scope": "read", "expires_at": "2001-01-01T00:00:00Z"}),
        )
        .await
        .unwrap();
    assert_eq!(r.status, 422, "{}", r.text());
    svc.running.shutdown().await;
}

async fn queue_direct(store: &Store, org_id: &str, flight_id: &str, job_type: &str) -> String {
    let (job, created) = store
        .create_job(
            org_id,
            &NewJob {
                flight_id: flight_id.to_string(),
                job_type: job_type.to_string(),
                params: json!({}),
                callback_url: None,
                idempotency_key: None,
                max_attempts: 3,
            },
        )
        .await
        .unwrap();
    assert!(created);
    job.id
}

/// Follows `next` links from `first`; the items' ids in order.
async fn page_through(client: &Client, first: &str) -> (Vec<Value>, usize) {
    let mut items = Vec::new();
    let mut pages = 0;
    let mut next = Some(first.to_string());
    while let Some(path) = next {
        let page = ok(client.get(&path).await, 200, &path);
        pages += 1;
        items.extend(page["items"].as_array().unwrap().iter().cloned());
        next = page["next"].as_str().map(str::to_string);
        assert_eq!(next.is_some(), page["next_cursor"].is_string());
    }
    (items, pages)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_thousand_jobs_page_in_a_stable_order_while_jobs_are_added() {
    let db = TestDb::sqlite("pages").await;
    let svc = service(&db, 0).await;
    let client = &svc.client;
    let sensor = ok(
        client
            .post(
                "/v1/sensors",
                &json!({"name": "s", "config": sensor_json()}),
            )
            .await,
        201,
        "sensor",
    );
    let mut flights = Vec::new();
    for (name, at) in [
        ("north block", "2026-05-01T10:00:00Z"),
        ("south block", "2026-06-01T10:00:00Z"),
    ] {
        let f = ok(
            client
                .post(
                    "/v1/flights",
                    &json!({"name": name, "sensor_id": sensor["id"], "flown_at": at}),
                )
                .await,
            201,
            "flight",
        );
        flights.push(f["id"].as_str().unwrap().to_string());
    }
    let org = svc.store.org_by_name("survey-co").await.unwrap().unwrap();
    let mut first = Vec::new();
    for i in 0..10_000 {
        let t = if i % 4 == 0 {
            "calibrate"
        } else {
            "georeference"
        };
        first.push(queue_direct(&svc.store, &org.id, &flights[i % 2], t).await);
    }
    // more jobs arrive while a client pages through
    let store = svc.store.clone();
    let (org_id, flight0) = (org.id.clone(), flights[0].clone());
    let adder = tokio::spawn(async move {
        let mut later = Vec::new();
        for _ in 0..1500 {
            later.push(queue_direct(&store, &org_id, &flight0, "report").await);
        }
        later
    });
    let (items, pages) = page_through(client, "/v1/jobs?limit=700").await;
    let later = adder.await.unwrap();
    let ids: Vec<&str> = items.iter().map(|j| j["id"].as_str().unwrap()).collect();
    let unique: HashSet<&str> = ids.iter().copied().collect();
    assert_eq!(unique.len(), ids.len(), "a job was listed twice");
    for id in &first {
        assert!(unique.contains(id.as_str()), "job {id} was skipped");
    }
    assert!(pages >= 15, "{pages} pages");
    // in creation order: (created_at, id) never goes back
    let keys: Vec<(String, &str)> = items
        .iter()
        .map(|j| {
            (
                j["created_at"].as_str().unwrap().to_string(),
                j["id"].as_str().unwrap(),
            )
        })
        .collect();
    assert!(keys.windows(2).all(|w| w[0] < w[1]), "the order went back");
    // jobs added behind the pages' end were listed when they came after the cursor: at least
    // those made after the last page began are not lost on a second pass
    let (again, _) = page_through(client, "/v1/jobs?limit=1000").await;
    assert_eq!(again.len(), first.len() + later.len());
    // descending, filtered by flight and state and type
    let (desc, _) = page_through(
        client,
        &format!(
            "/v1/jobs?order=-created_at&limit=999&flight_id={}&state=queued&type=calibrate",
            flights[0]
        ),
    )
    .await;
    assert_eq!(desc.len(), 2500);
    assert!(
        desc.iter()
            .all(|j| j["type"] == "calibrate" && j["flight_id"] == flights[0].as_str())
    );
    let times: Vec<&str> = desc
        .iter()
        .map(|j| j["created_at"].as_str().unwrap())
        .collect();
    assert!(times.windows(2).all(|w| w[0] >= w[1]));
    // a flight's jobs, by type
    let (reports, _) = page_through(
        client,
        &format!("/v1/flights/{}/jobs?type=report&limit=1000", flights[0]),
    )
    .await;
    assert_eq!(reports.len(), 1500);
    // a cursor of another order is refused
    let page = ok(client.get("/v1/jobs?limit=1").await, 200, "one");
    let cursor = page["next_cursor"].as_str().unwrap();
    let r = client
        .get(&format!("/v1/jobs?order=-created_at&cursor={cursor}"))
        .await
        .unwrap();
    assert_eq!(r.status, 400, "{}", r.text());
    for bad in [
        "limit=0",
        "limit=1001",
        "state=done",
        "order=name",
        "colour=red",
    ] {
        let r = client.get(&format!("/v1/jobs?{bad}")).await.unwrap();
        assert_eq!(r.status, 400, "{bad}: {}", r.text());
    }
    svc.running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flights_filter_by_sensor_time_and_name() {
    let db = TestDb::sqlite("flight-filters").await;
    let svc = service(&db, 0).await;
    let client = &svc.client;
    let mut sensors = Vec::new();
    for name in ["a", "b"] {
        let s = ok(
            client
                .post(
                    "/v1/sensors",
                    &json!({"name": name, "config": sensor_json()}),
                )
                .await,
            201,
            "sensor",
        );
        sensors.push(s["id"].as_str().unwrap().to_string());
    }
    for (i, (name, at)) in [
        ("Block 7 north", "2026-03-01T10:00:00Z"),
        ("block 7 south", "2026-04-01T10:00:00Z"),
        ("Harbour_50%", "2026-05-01T10:00:00Z"),
        ("dam", "2026-06-01T10:00:00Z"),
    ]
    .iter()
    .enumerate()
    {
        ok(
            client
                .post(
                    "/v1/flights",
                    &json!({"name": name, "sensor_id": sensors[i % 2], "flown_at": at}),
                )
                .await,
            201,
            "flight",
        );
    }
    let names = |v: &Value| -> Vec<String> {
        v["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["name"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(
        names(&ok_get(client, "/v1/flights?q=block%207").await),
        ["Block 7 north", "block 7 south"]
    );
    assert_eq!(
        names(&ok_get(client, "/v1/flights?q=50%25").await),
        ["Harbour_50%"]
    );
    assert_eq!(
        names(&ok_get(client, "/v1/flights?q=k_7").await),
        Vec::<String>::new()
    );
    assert_eq!(
        names(&ok_get(client, &format!("/v1/flights?sensor_id={}", sensors[1])).await),
        ["block 7 south", "dam"]
    );
    assert_eq!(
        names(
            &ok_get(
                client,
                "/v1/flights?flown_from=2026-04-01T10:00:00Z&flown_to=2026-06-01T10:00:00Z"
            )
            .await
        ),
        ["block 7 south", "Harbour_50%"]
    );
    assert_eq!(
        names(&ok_get(client, "/v1/flights?order=-flown_at&limit=2").await),
        ["dam", "Harbour_50%"]
    );
    svc.running.shutdown().await;
}

async fn ok_get(client: &Client, path: &str) -> Value {
    ok(client.get(path).await, 200, path)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browsers_of_configured_origins_may_call_and_read_the_headers() {
    let db = TestDb::sqlite("cors").await;
    let store = db.store().await;
    let api = ApiConfig {
        cors_origins: vec!["https://dashboard.example.com".into()],
        ..Default::default()
    };
    let running = start_with(
        store.clone(),
        "127.0.0.1:0",
        test_workers(0),
        CallbackPolicy::default(),
        api,
    )
    .await
    .unwrap();
    let client = client_for(&store, &running, "survey-co").await;
    let preflight = [
        ("origin", "https://dashboard.example.com".to_string()),
        ("access-control-request-method", "PATCH".to_string()),
        (
            "access-control-request-headers",
            "authorization, upload-offset, content-type".to_string(),
        ),
    ];
    let r = client
        .request(Method::OPTIONS, "/v1/uploads/x", &preflight, Body::empty())
        .await
        .unwrap();
    assert!(
        r.status == 200 || r.status == 204,
        "{} {}",
        r.status,
        r.text()
    );
    assert_eq!(
        r.header("access-control-allow-origin"),
        Some("https://dashboard.example.com")
    );
    let methods = r.header("access-control-allow-methods").unwrap_or("");
    assert!(methods.contains("PATCH"), "{methods}");
    let allowed = r
        .header("access-control-allow-headers")
        .unwrap_or("")
        .to_lowercase();
    assert!(
        allowed.contains("upload-offset") && allowed.contains("authorization"),
        "{allowed}"
    );
    assert_eq!(r.header("access-control-allow-credentials"), None);
    // a real request from that origin: the answer names it and exposes the headers
    let r = client
        .request(
            Method::GET,
            "/v1/flights",
            &[("origin", "https://dashboard.example.com".to_string())],
            Body::empty(),
        )
        .await
        .unwrap();
    assert_eq!(r.status, 200);
    let exposed = r
        .header("access-control-expose-headers")
        .unwrap_or("")
        .to_lowercase();
    for h in ["upload-offset", "etag", "location", "x-request-id"] {
        assert!(exposed.contains(h), "{h} not in {exposed}");
    }
    // another origin is not let in
    let r = client
        .request(
            Method::GET,
            "/v1/flights",
            &[("origin", "https://evil.example.net".to_string())],
            Body::empty(),
        )
        .await
        .unwrap();
    assert_eq!(r.header("access-control-allow-origin"), None);
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_carry_an_id_and_land_in_the_route_histogram() {
    let db = TestDb::sqlite("request-id").await;
    let svc = service(&db, 0).await;
    let r = svc
        .client
        .request(
            Method::GET,
            "/v1/flights",
            &[("x-request-id", "trace-abc-123".to_string())],
            Body::empty(),
        )
        .await
        .unwrap();
    assert_eq!(r.header("x-request-id"), Some("trace-abc-123"));
    let r = svc.client.get("/v1/flights/nope").await.unwrap();
    let made = r.header("x-request-id").unwrap_or("");
    assert_eq!(made.len(), 36, "{made}");
    let metrics = svc.client.get("/metrics").await.unwrap().text();
    let line = r#"lidarmill_http_request_duration_seconds_count{method="GET",route="/v1/flights",status="2xx"} 1"#;
    assert!(metrics.contains(line), "{line} not in\n{metrics}");
    assert!(metrics.contains(r#"route="/v1/flights/{id}",status="4xx""#));
    svc.running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_key_over_its_rate_and_a_body_over_its_limit_are_told_so() {
    let db = TestDb::sqlite("limits").await;
    let store = db.store().await;
    let api = ApiConfig {
        rate_per_key_per_s: 0.5,
        rate_burst: 3.0,
        json_limit_bytes: 2000,
        ..Default::default()
    };
    let running = start_with(
        store.clone(),
        "127.0.0.1:0",
        test_workers(0),
        CallbackPolicy::default(),
        api,
    )
    .await
    .unwrap();
    let client = client_for(&store, &running, "survey-co").await;
    let big = json!({"name": "x".repeat(3000), "config": sensor_json()});
    let r = client.post("/v1/sensors", &big).await.unwrap();
    assert_eq!(r.status, 413, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    // a body announced over the limit is refused before the key is looked at, and costs the
    // key nothing: the whole burst is left
    for _ in 0..3 {
        ok(client.get("/v1/flights").await, 200, "within the burst");
    }
    let r = client.get("/v1/flights").await.unwrap();
    assert_eq!(r.status, 429, "{}", r.text());
    let retry: u64 = r.header("retry-after").unwrap().parse().unwrap();
    assert!((1..=2).contains(&retry), "{retry}");
    // another key has its own bucket
    let other = client_for(&store, &running, "survey-co").await;
    ok(other.get("/v1/flights").await, 200, "another key");
    running.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn what_is_made_answers_with_a_location_that_reads_it_back() {
    let db = TestDb::sqlite("location").await;
    let svc = service(&db, 0).await;
    let c = &svc.client;
    let back = |r: Reply, what: &str| {
        assert_eq!(r.status, 201, "{what}: {}", r.text());
        let location = r
            .header("location")
            .unwrap_or_else(|| panic!("{what}: no Location"))
            .to_string();
        (location, r.json())
    };
    let mut made = Vec::new();
    let (at, sensor) = back(
        c.post(
            "/v1/sensors",
            &json!({"name": "s", "config": sensor_json()}),
        )
        .await
        .unwrap(),
        "sensor",
    );
    let sensor_id = sensor["id"].as_str().unwrap().to_string();
    made.push((at, sensor));
    let (at, flight) = back(
        c.post(
            "/v1/flights",
            &json!({"name": "f", "sensor_id": sensor_id, "flown_at": "2026-05-01T10:00:00Z"}),
        )
        .await
        .unwrap(),
        "flight",
    );
    let flight_id = flight["id"].as_str().unwrap().to_string();
    made.push((at, flight));
    made.push(back(
        c.post(
            &format!("/v1/flights/{flight_id}/jobs"),
            &json!({"type": "georeference"}),
        )
        .await
        .unwrap(),
        "job",
    ));
    made.push(back(
        c.post(
            &format!("/v1/sensors/{sensor_id}/calibrations"),
            &json!({"boresight_deg": {"roll": 0.1, "pitch": 0.0, "heading": 0.0},
                    "valid_from": "2026-06-01T00:00:00Z"}),
        )
        .await
        .unwrap(),
        "calibration set",
    ));
    made.push(back(
        c.post("/v1/keys", &json!({"name": "k", "scope": "read"}))
            .await
            .unwrap(),
        "key",
    ));
    for (at, view) in made {
        let read = ok(c.get(&at).await, 200, &at);
        for field in ["id", "version"] {
            assert_eq!(read[field], view[field], "{at} {field}");
        }
        assert!(
            read["id"].is_string() || read["version"].is_i64(),
            "{at}: {read}"
        );
    }
    svc.running.shutdown().await;
}
