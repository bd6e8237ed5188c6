//! The service's operations beyond the happy path, over real HTTP on loopback: signed callbacks
//! and their redelivery, a `lidarmill serve` process stopped by SIGTERM, calibration sets and
//! the time they are valid from, flight deletion, retrying a job that failed for want of an
//! input, and the Prometheus text of `/metrics`. Each runs on SQLite and on PostgreSQL
//! (`TEST_DATABASE_URL`, by default the local server; the helpers are `service.rs`'s).

use crate::service::{
    TestDb, create_flight, create_sensor, file_name, flight_files, lidarmill_worker, ok,
    on_both_databases, queue, sensor_and_flight, sha256_file, simulate_uav, stored_bytes,
    stored_keys, upload_files, wait_job, walk,
};
use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, Method, StatusCode};
use lidarmill::client::{Client, read_events};
use lidarmill::jobs::worker::Outcome;
use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::BufRead;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// How often a test looks again at a condition it waits for.
const POLL: Duration = Duration::from_millis(20);

fn id_of(v: &Value) -> String {
    v["id"].as_str().unwrap_or_default().to_string()
}

fn detail(r: &lidarmill::client::Reply) -> String {
    r.json()["detail"].as_str().unwrap_or_default().to_string()
}

// ---------------------------------------------------------------- callbacks

/// One POST the callback receiver got.
struct Delivery {
    at: Instant,
    headers: HeaderMap,
    body: Bytes,
}

/// A callback receiver on a loopback port: each delivery is passed on the channel; the first
/// is answered 500, the later ones 200. Returns the URL to give as `callback_url`.
async fn callback_receiver() -> (String, mpsc::UnboundedReceiver<Delivery>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .unwrap_or_else(|e| panic!("binding the receiver: {e}"));
    let addr = listener.local_addr().unwrap_or_else(|e| panic!("{e}"));
    let (tx, rx) = mpsc::unbounded_channel();
    let seen = Arc::new(AtomicUsize::new(0));
    let hook = move |headers: HeaderMap, body: Bytes| {
        let (tx, seen) = (tx.clone(), seen.clone());
        async move {
            let n = seen.fetch_add(1, Ordering::SeqCst);
            let _ = tx.send(Delivery {
                at: Instant::now(),
                headers,
                body,
            });
            if n == 0 {
                StatusCode::INTERNAL_SERVER_ERROR
            } else {
                StatusCode::OK
            }
        }
    };
    let app = axum::Router::new().route("/hooks/lidarmill", axum::routing::post(hook));
    tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    (format!("http://{addr}/hooks/lidarmill"), rx)
}

async fn next_delivery(rx: &mut mpsc::UnboundedReceiver<Delivery>, limit: Duration) -> Delivery {
    tokio::time::timeout(limit, rx.recv())
        .await
        .unwrap_or_else(|_| panic!("no callback delivery within {limit:?}"))
        .unwrap_or_else(|| panic!("the receiver stopped"))
}

fn header<'a>(d: &'a Delivery, name: &str) -> &'a str {
    d.headers
        .get(name)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_else(|| panic!("no {name} header in {:?}", d.headers))
}

/// `sha256=` and the hexadecimal HMAC-SHA256 of `body` under `secret`, computed with the hmac
/// and sha2 crates directly (not through lidarmill).
fn hmac_sha256_header(secret: &str, body: &[u8]) -> String {
    use hmac::{KeyInit, Mac};
    let mut mac = hmac::Hmac::<sha2::Sha256>::new_from_slice(secret.as_bytes())
        .unwrap_or_else(|e| panic!("{e}"));
    mac.update(body);
    let digest = mac.finalize().into_bytes();
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256={hex}")
}

async fn callbacks(db: &TestDb) {
    let svc = crate::service::service(db, 1).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, fid) = sensor_and_flight(c, &sim, "s").await;

    // not http(s), the metadata address (refused even with allow_private) or a name that does
    // not resolve: refused, naming the field
    for url in [
        "ftp://x",
        "http://169.254.169.254/latest/meta-data/",
        "https://hooks.invalid/lidarmill",
    ] {
        let r = c
            .post(
                &format!("/v1/flights/{fid}/jobs"),
                &json!({ "type": "georeference", "callback_url": url }),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 422, "{url}: {}", r.text());
        assert!(detail(&r).contains("callback_url"), "{url}: {}", r.text());
    }

    let (url, mut deliveries) = callback_receiver().await;
    let job = queue(
        c,
        &fid,
        json!({ "type": "georeference", "callback_url": url }),
    )
    .await;
    let job_id = id_of(&job);
    let flight = ok(c.get(&format!("/v1/flights/{fid}")).await, 200, "flight");
    assert_eq!(
        flight["jobs"].as_array().map(Vec::len),
        Some(1),
        "the refused requests queued nothing: {flight}"
    );
    let done = wait_job(c, &job_id, Duration::from_secs(120)).await;
    assert_eq!(done["state"], "succeeded", "{done}");

    let first = next_delivery(&mut deliveries, Duration::from_secs(30)).await;
    // the receiver answered 500: the next delivery waits the first back-off
    let backoff = Duration::from_millis(lidarmill::jobs::callbacks::backoff_ms(0) as u64);
    let second = next_delivery(&mut deliveries, backoff + Duration::from_secs(20)).await;
    let gap = second.at - first.at;
    assert!(
        gap + Duration::from_millis(100) >= backoff,
        "redelivered after {gap:?}, before the {backoff:?} back-off"
    );

    assert_eq!(
        first.body, second.body,
        "both deliveries carry the same bytes"
    );
    let body: Value = serde_json::from_slice(&first.body)
        .unwrap_or_else(|e| panic!("the body is not JSON ({e}): {:?}", first.body));
    assert_eq!(body["state"], "succeeded", "{body}");
    assert_eq!(body["job_id"], job_id.as_str(), "{body}");
    assert_eq!(body["type"], "georeference", "{body}");
    assert_eq!(body["flight_id"], fid.as_str(), "{body}");
    assert_eq!(body["attempts"], 1, "{body}");
    assert_eq!(header(&first, "content-type"), "application/json");

    let org = ok(c.get("/v1/organisation").await, 200, "organisation");
    let secret = org["callback_secret"].as_str().unwrap_or_default();
    assert!(!secret.is_empty(), "{org}");
    for d in [&first, &second] {
        let sig = header(d, "x-lidarmill-signature");
        assert_eq!(
            sig,
            lidarmill::jobs::callbacks::signature(secret, &d.body),
            "the signature is lidarmill's HMAC of the body"
        );
        assert_eq!(
            sig,
            hmac_sha256_header(secret, &d.body),
            "the signature is HMAC-SHA256 of the exact body bytes under the callback secret"
        );
    }
    let delivery_id = header(&first, "x-lidarmill-delivery");
    assert_eq!(
        delivery_id,
        header(&second, "x-lidarmill-delivery"),
        "a redelivery names the same delivery"
    );

    // the outbox row ends delivered after two attempts (written once the 200 is read)
    let t0 = Instant::now();
    let row = loop {
        let rows = svc
            .store
            .outbox_for_job(&job_id)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(rows.len(), 1, "one callback per job: {rows:?}");
        if rows[0].state != "pending" {
            break rows[0].clone();
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "{rows:?}");
        tokio::time::sleep(POLL).await;
    };
    assert_eq!(row.state, "delivered", "{row:?}");
    assert_eq!(row.attempts, 2, "{row:?}");
    assert_eq!(row.id, delivery_id);
    assert_eq!(row.body.as_bytes(), &first.body[..]);
    assert!(row.delivered_at.is_some(), "{row:?}");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_callback_answered_500_is_redelivered_with_the_same_signed_body_on_sqlite,
    a_callback_answered_500_is_redelivered_with_the_same_signed_body_on_postgres,
    callbacks
);

// ---------------------------------------------------------------- SIGTERM

/// A child process whose stderr is echoed (tagged) and kept, line by line, for
/// [`Logged::wait_line`]. Killed when dropped still running (a test that failed).
pub(crate) struct Logged {
    pub(crate) child: Child,
    lines: mpsc::UnboundedReceiver<String>,
    /// Every line read so far.
    seen: Vec<String>,
}

pub(crate) fn spawn_logged(cmd: &mut Command, tag: &'static str) -> Logged {
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {tag}: {e}"));
    let stderr = child
        .stderr
        .take()
        .unwrap_or_else(|| panic!("{tag}: no stderr"));
    let (tx, lines) = mpsc::unbounded_channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            eprintln!("[{tag}] {line}");
            let _ = tx.send(line);
        }
    });
    Logged {
        child,
        lines,
        seen: Vec::new(),
    }
}

impl Logged {
    /// Every line the process said so far.
    pub(crate) fn drain(&mut self) -> Vec<String> {
        while let Ok(l) = self.lines.try_recv() {
            self.seen.push(l);
        }
        self.seen.clone()
    }

    /// The base URL a `serve` process says it serves at (`serving http://ADDR`, in a text or
    /// JSON line), waiting up to a minute for it.
    pub(crate) async fn serving_url(&mut self) -> String {
        let line = self
            .wait_line("serving http://", Duration::from_secs(60))
            .await;
        line.split("serving ")
            .nth(1)
            .and_then(|rest| rest.split(['"', ' ']).next())
            .filter(|u| !u.is_empty())
            .unwrap_or_else(|| panic!("no address in {line:?}"))
            .to_string()
    }

    /// The first line from now on that contains `needle`.
    pub(crate) async fn wait_line(&mut self, needle: &str, limit: Duration) -> String {
        let deadline = tokio::time::Instant::now() + limit;
        loop {
            match tokio::time::timeout_at(deadline, self.lines.recv()).await {
                Ok(Some(line)) if line.contains(needle) => {
                    self.seen.push(line.clone());
                    return line;
                }
                Ok(Some(line)) => self.seen.push(line),
                Ok(None) => panic!("the process ended without saying {needle:?}"),
                Err(_) => panic!("the process did not say {needle:?} within {limit:?}"),
            }
        }
    }
}

impl Drop for Logged {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn sigterm(child: &Child) {
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap_or_else(|e| panic!("kill: {e}"));
    assert!(status.success(), "kill -TERM {}: {status}", child.id());
}

/// Waits for a child to exit (or panics after `limit`).
async fn wait_exit(child: &mut Child, limit: Duration) -> ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap_or_else(|e| panic!("{e}")) {
            return status;
        }
        assert!(
            t0.elapsed() < limit,
            "process {} still running {limit:?} after SIGTERM",
            child.id()
        );
        tokio::time::sleep(POLL).await;
    }
}

/// `lidarmill token create`: one line on stdout, the key.
pub(crate) fn token_create(db: &TestDb, org: &str) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .args([
            "token",
            "create",
            "--org",
            org,
            "--database",
            &db.url,
            "--data",
        ])
        .arg(&db.data)
        .output()
        .unwrap_or_else(|e| panic!("lidarmill token create: {e}"));
    assert!(
        out.status.success(),
        "lidarmill token create: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "one line on stdout: {stdout:?}");
    assert!(lines[0].starts_with("lm_"), "{stdout:?}");
    lines[0].to_string()
}

/// `lidarmill_upload_bytes_total` of `/metrics`.
async fn upload_bytes_total(c: &Client) -> u64 {
    let text = ok_text(c, "/metrics").await;
    text.lines()
        .find_map(|l| l.strip_prefix("lidarmill_upload_bytes_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no lidarmill_upload_bytes_total in {text}"))
}

async fn ok_text(c: &Client, path: &str) -> String {
    let r = c.get(path).await.unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(r.status, 200, "{path}: {}", r.text());
    r.text()
}

/// SIGTERM to `lidarmill serve` while a `process` job runs: the job is handed back (queued,
/// the attempt not counted) and a `lidarmill worker` completes it later. Two requests are in
/// flight at the signal, each made deterministic by waiting on what the server shows:
/// - a `PUT` of a strip whose body the test holds open, sent on only once the server has
///   counted its first bytes (so its handler is running), has said it is stopping and has
///   closed its listener: it is answered 201 with the whole file stored;
/// - an event stream following the job: it ends cleanly with a `shutdown` event, and does not
///   hold the process up (it would otherwise follow the handed-back job for ever).
///
/// The port is the one the process reports for `--bind 127.0.0.1:0`.
async fn sigterm_mid_job(db: &TestDb) {
    let sim = simulate_uav(&db.data.join("sim"));
    let key = token_create(db, "survey-co");
    let mut serve = spawn_logged(
        Command::new(env!("CARGO_BIN_EXE_lidarmill"))
            .args(["serve", "--bind", "127.0.0.1:0", "--workers", "1"])
            .args(["--lease-secs", "30", "--database", &db.url, "--data"])
            .arg(&db.data)
            .args(db.storage_args())
            .envs(db.storage_env()),
        "serve",
    );
    let base = serve.serving_url().await;
    let c = Client::new(&base, Some(key)).unwrap_or_else(|e| panic!("{e}"));
    let (sensor_id, fid) = sensor_and_flight(&c, &sim, "s").await;
    let other = create_flight(&c, &sensor_id, "second flight", "2026-05-02T10:00:00Z").await;

    let job = queue(
        &c,
        &fid,
        json!({ "type": "process", "params": { "method": "planes" } }),
    )
    .await;
    let job_id = id_of(&job);
    let t0 = Instant::now();
    loop {
        let j = ok(c.get(&format!("/v1/jobs/{job_id}")).await, 200, "job");
        if j["state"] == "running" && j["progress"].as_f64().unwrap_or(0.0) > 0.0 {
            break;
        }
        assert!(
            j["state"] == "queued" || j["state"] == "running",
            "the job ended before the signal: {j}"
        );
        assert!(t0.elapsed() < Duration::from_secs(120), "never ran: {j}");
        tokio::time::sleep(POLL).await;
    }

    // an event stream following the job
    let resp = c
        .send(
            Method::GET,
            &format!("/v1/jobs/{job_id}/events"),
            &[],
            Body::empty(),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(resp.status(), 200);
    let events = tokio::spawn(async move {
        let mut seen: Vec<(String, String)> = Vec::new();
        let end = read_events(resp, |event, data| {
            seen.push((event.to_string(), data.to_string()));
            true
        })
        .await;
        (end, seen)
    });

    // a PUT whose body the test holds open
    let strip = flight_files(&sim.dir)
        .into_iter()
        .find(|(_, kind)| *kind == "scan")
        .map(|(p, _)| p)
        .unwrap_or_else(|| panic!("no strip"));
    let bytes = std::fs::read(&strip).unwrap_or_else(|e| panic!("{e}"));
    let head = 64 * 1024;
    assert!(bytes.len() > 2 * head, "{} bytes", bytes.len());
    let before = upload_bytes_total(&c).await;
    let (body_tx, body_rx) = mpsc::channel::<Result<Bytes, std::io::Error>>(4);
    let body = Body::from_stream(futures_util::stream::unfold(body_rx, |mut rx| async {
        rx.recv().await.map(|chunk| (chunk, rx))
    }));
    let put = {
        let c = c.clone();
        let path = format!("/v1/flights/{other}/files/{}?kind=scan", file_name(&strip));
        tokio::spawn(async move {
            c.request(
                Method::PUT,
                &path,
                &[("content-type", "application/octet-stream".into())],
                body,
            )
            .await
        })
    };
    body_tx
        .send(Ok(Bytes::copy_from_slice(&bytes[..head])))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let t0 = Instant::now();
    while upload_bytes_total(&c).await < before + head as u64 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the server never read the PUT's first bytes"
        );
        tokio::time::sleep(POLL).await;
    }

    sigterm(&serve.child);
    let signalled = Instant::now();
    serve.wait_line("stopping", Duration::from_secs(30)).await;
    // the listener closes at once; the requests in flight go on
    let t0 = Instant::now();
    while tokio::net::TcpStream::connect(&c.authority).await.is_ok() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the server still takes connections after SIGTERM"
        );
        tokio::time::sleep(POLL).await;
    }
    body_tx
        .send(Ok(Bytes::copy_from_slice(&bytes[head..])))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    drop(body_tx);
    let stored = tokio::time::timeout(Duration::from_secs(30), put)
        .await
        .unwrap_or_else(|_| panic!("the PUT in flight at SIGTERM was not answered"))
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|e| panic!("the PUT in flight at SIGTERM was cut: {e}"));
    assert_eq!(stored.status, 201, "{}", stored.text());
    assert_eq!(
        stored.json()["sha256"].as_str(),
        Some(sha256_file(&strip).as_str())
    );
    let (end, seen) = tokio::time::timeout(Duration::from_secs(30), events)
        .await
        .unwrap_or_else(|_| panic!("the event stream was still open 30 s after SIGTERM"))
        .unwrap_or_else(|e| panic!("{e}"));
    end.unwrap_or_else(|e| panic!("the event stream was cut rather than ended: {e}"));
    let names: Vec<&str> = seen.iter().map(|(e, _)| e.as_str()).collect();
    assert_eq!(names.first(), Some(&"job"), "{names:?}");
    assert_eq!(names.last(), Some(&"shutdown"), "{names:?}");

    let status = wait_exit(&mut serve.child, Duration::from_secs(30)).await;
    assert!(
        signalled.elapsed() < Duration::from_secs(30),
        "exited {:?} after SIGTERM",
        signalled.elapsed()
    );
    assert_eq!(status.code(), Some(0), "{status}");

    // handed back: queued, the attempt not counted, nothing of it left
    let store = db.store().await;
    let j = store
        .job_any(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("job {job_id} gone"));
    assert_eq!(j.state, "queued", "{j:?}");
    assert_eq!(j.attempts, 0, "{j:?}");
    assert_eq!(j.lease_owner, None, "{j:?}");
    let attempts = store
        .job_attempts(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(attempts.len(), 1, "{attempts:?}");
    assert_eq!(attempts[0].outcome.as_deref(), Some("handed back"));
    assert!(attempts[0].finished_at.is_some(), "{attempts:?}");
    let artifacts = store
        .artifacts(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(artifacts.is_empty(), "{artifacts:?}");
    let left: Vec<PathBuf> = walk(&db.data.join("artifacts"))
        .into_iter()
        .chain(walk(&db.data.join("work")))
        .collect();
    assert!(left.is_empty(), "the handed-back attempt left {left:?}");
    let left = stored_keys(&store, &format!("artifacts/{job_id}")).await;
    assert!(left.is_empty(), "the handed-back attempt left {left:?}");
    let files = store.files(&other).await.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(files.len(), 1, "{files:?}");
    assert_eq!(files[0].bytes as usize, bytes.len());

    // a worker process takes it up and completes it on the first counted attempt
    let mut worker = lidarmill_worker(db, 30.0);
    let t0 = Instant::now();
    let j = loop {
        let j = store
            .job_any(&job_id)
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .unwrap_or_else(|| panic!("job {job_id} gone"));
        if j.is_terminal() {
            break j;
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "still {j:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(j.state, "succeeded", "{j:?}");
    assert_eq!(j.attempts, 1, "{j:?}");
    let outcomes: Vec<Option<String>> = store
        .job_attempts(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .into_iter()
        .map(|a| a.outcome)
        .collect();
    assert_eq!(
        outcomes,
        vec![
            Some("handed back".to_string()),
            Some("succeeded".to_string())
        ]
    );
    let artifacts = store
        .artifacts(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        artifacts.iter().any(|a| a.name == "report.html"),
        "{artifacts:?}"
    );
    sigterm(&worker);
    let status = wait_exit(&mut worker, Duration::from_secs(30)).await;
    assert_eq!(status.code(), Some(0), "the worker on SIGTERM: {status}");
    store.close().await;
}

on_both_databases!(
    sigterm_hands_the_running_job_back_and_answers_the_requests_in_flight_on_sqlite,
    sigterm_hands_the_running_job_back_and_answers_the_requests_in_flight_on_postgres,
    sigterm_mid_job
);

// ---------------------------------------------------------------- calibration sets

fn boresight_deg(set: &Value) -> [f64; 3] {
    ["roll", "pitch", "heading"].map(|a| {
        set["boresight_deg"][a]
            .as_f64()
            .unwrap_or_else(|| panic!("no boresight {a} in {set}"))
    })
}

/// The boresight (deg) a georeference job applied, from its `georef.json`.
async fn georef_boresight_deg(c: &Client, job_id: &str) -> [f64; 3] {
    let r = c
        .get(&format!("/v1/jobs/{job_id}/artifacts/georef.json"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 200, "{}", r.text());
    let g = r.json();
    ["roll", "pitch", "heading"].map(|a| {
        g["calibration"][format!("boresight_{a}_rad")]
            .as_f64()
            .unwrap_or_else(|| panic!("no boresight {a} in georef.json: {g}"))
            .to_degrees()
    })
}

fn assert_angles_eq(got: [f64; 3], want: [f64; 3], what: &str) {
    // a round trip through radians and JSON
    const TOLERANCE_DEG: f64 = 1e-9;
    for (axis, (g, w)) in ["roll", "pitch", "heading"]
        .iter()
        .zip(got.iter().zip(&want))
    {
        assert!(
            (g - w).abs() < TOLERANCE_DEG,
            "{what}: boresight {axis} {g} deg, expected {w} deg"
        );
    }
}

async fn calibration_sets(db: &TestDb) {
    let svc = crate::service::service(db, 1).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let sensor_id = create_sensor(c, &sim, "s").await;
    let cals = format!("/v1/sensors/{sensor_id}/calibrations");
    let from_config = ok(c.get(&format!("{cals}/1")).await, 200, "set 1");
    let config_deg = boresight_deg(&from_config);
    let march_deg = [0.25, -0.15, 0.4];
    let june_deg = [-0.3, 0.2, -0.5];
    assert!(
        config_deg != march_deg && config_deg != june_deg,
        "{config_deg:?}"
    );
    for (deg, valid_from, version) in [
        (march_deg, "2026-03-01T00:00:00Z", 2),
        (june_deg, "2026-06-01T00:00:00Z", 3),
    ] {
        let set = ok(
            c.post(
                &cals,
                &json!({
                    "boresight_deg": { "roll": deg[0], "pitch": deg[1], "heading": deg[2] },
                    "valid_from": valid_from,
                    "note": format!("from {valid_from}"),
                }),
            )
            .await,
            201,
            "manual calibration set",
        );
        assert_eq!(set["version"], version, "{set}");
        assert_eq!(set["source"], "manual", "{set}");
        assert_eq!(set["method"], "manual", "{set}");
        assert_angles_eq(boresight_deg(&set), deg, "the set as stored");
    }

    // the history, oldest first
    let list = ok(c.get(&cals).await, 200, "calibrations");
    let list = list["items"].as_array().cloned().unwrap_or_default();
    let versions: Vec<i64> = list.iter().filter_map(|s| s["version"].as_i64()).collect();
    assert_eq!(versions, vec![1, 2, 3]);
    let valid_from: Vec<&str> = list
        .iter()
        .filter_map(|s| s["valid_from"].as_str())
        .collect();
    assert_eq!(
        valid_from,
        vec![
            "1970-01-01T00:00:00.000Z",
            "2026-03-01T00:00:00.000Z",
            "2026-06-01T00:00:00.000Z"
        ]
    );
    for (set, deg) in list.iter().zip([config_deg, march_deg, june_deg]) {
        assert_angles_eq(boresight_deg(set), deg, "the listed set");
    }

    // the set valid at a time: the newest valid_from not after it
    let ms = |t: &str| lidarmill::api::time::parse_ms(t).unwrap_or_else(|e| panic!("{e}"));
    for (at, version) in [
        ("2026-02-28T23:59:59.999Z", 1),
        ("2026-03-01T00:00:00Z", 2),
        ("2026-05-31T23:59:59.999Z", 2),
        ("2026-06-01T00:00:00Z", 3),
    ] {
        let set = svc
            .store
            .calibration_valid_at(&sensor_id, ms(at))
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .unwrap_or_else(|| panic!("no set at {at}"));
        assert_eq!(set.version, version, "the set valid at {at}");
    }

    // a flight of mid-April: set 2 by default, set 1 when named
    let fid = create_flight(c, &sensor_id, "april", "2026-04-15T09:30:00Z").await;
    upload_files(c, &fid, &flight_files(&sim.dir)).await;
    let by_date = id_of(&queue(c, &fid, json!({ "type": "georeference" })).await);
    let named = id_of(
        &queue(
            c,
            &fid,
            json!({ "type": "georeference", "params": { "calibration_version": 1 } }),
        )
        .await,
    );
    for (job_id, version, deg) in [(&by_date, 2, march_deg), (&named, 1, config_deg)] {
        let j = wait_job(c, job_id, Duration::from_secs(120)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(
            j["result"]["calibration_source"],
            format!("calibration version {version}"),
            "{}",
            j["result"]
        );
        assert_angles_eq(
            georef_boresight_deg(c, job_id).await,
            deg,
            &format!("georef.json of the job on set {version}"),
        );
    }

    // unknown versions, out-of-range values
    for v in ["99", "0", "latest"] {
        let r = c
            .get(&format!("{cals}/{v}"))
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 404, "{v}: {}", r.text());
        assert!(detail(&r).contains(v), "{v}: {}", r.text());
    }
    let r = c
        .post(
            &cals,
            &json!({
                "boresight_deg": { "roll": 90, "pitch": 0, "heading": 0 },
                "valid_from": "2026-07-01T00:00:00Z",
            }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422, "{}", r.text());
    assert!(detail(&r).contains("boresight_deg.roll"), "{}", r.text());

    // the history is immutable: no method changes or removes a set
    let set2 = ok(c.get(&format!("{cals}/2")).await, 200, "set 2");
    let replacement = json!({
        "boresight_deg": { "roll": 1, "pitch": 1, "heading": 1 },
        "valid_from": "2026-03-01T00:00:00Z",
    });
    for (method, path) in [
        (Method::PUT, format!("{cals}/2")),
        (Method::PATCH, format!("{cals}/2")),
        (Method::DELETE, format!("{cals}/2")),
        (Method::PUT, cals.clone()),
        (Method::DELETE, cals.clone()),
    ] {
        let r = c
            .json(method.clone(), &path, &replacement)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(
            r.status == 404 || r.status == 405,
            "{method} {path}: {} {}",
            r.status,
            r.text()
        );
    }
    assert_eq!(ok(c.get(&format!("{cals}/2")).await, 200, "set 2"), set2);
    let after = ok(c.get(&cals).await, 200, "calibrations");
    assert_eq!(after["items"].as_array().map(Vec::len), Some(3), "{after}");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    jobs_use_the_calibration_set_valid_at_the_flight_time_unless_one_is_named_on_sqlite,
    jobs_use_the_calibration_set_valid_at_the_flight_time_unless_one_is_named_on_postgres,
    calibration_sets
);

// ---------------------------------------------------------------- flight deletion

async fn flight_deletion(db: &TestDb) {
    // no worker loops: jobs stay queued until the test runs a worker step
    let svc = crate::service::service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (sensor_id, fid) = sensor_and_flight(c, &sim, "s").await;

    // a job of the flight with artifacts
    let done = id_of(&queue(c, &fid, json!({ "type": "georeference" })).await);
    let outcomes = crate::service::run_until_idle(&svc.store).await;
    assert_eq!(
        outcomes.last(),
        Some(&Outcome::Ran {
            job_id: done.clone(),
            state: "succeeded".into()
        }),
        "{outcomes:?}"
    );
    let arts = ok(
        c.get(&format!("/v1/jobs/{done}/artifacts")).await,
        200,
        "artifacts",
    );
    assert!(
        arts["items"].as_array().is_some_and(|a| !a.is_empty()),
        "{arts}"
    );
    // an upload in progress
    let upload = id_of(&ok(
        c.post(
            &format!("/v1/flights/{fid}/uploads"),
            &json!({ "name": "late.csv", "kind": "checkpoints", "bytes": 100, "sha256": "0".repeat(64) }),
        )
        .await,
        201,
        "upload",
    ));
    // another flight of the sensor, with a file and a queued job
    let trajectory = sim.dir.join("trajectory.sbet");
    let other = create_flight(c, &sensor_id, "second flight", "2026-05-02T10:00:00Z").await;
    upload_files(c, &other, &[(trajectory.clone(), "trajectory")]).await;
    let other_job = id_of(&queue(c, &other, json!({ "type": "georeference" })).await);

    // refused while a job of the flight is queued, naming how many
    let pending = id_of(&queue(c, &fid, json!({ "type": "georeference" })).await);
    let r = c
        .delete(&format!("/v1/flights/{fid}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 409, "{}", r.text());
    assert!(
        detail(&r).contains("1 queued or running job"),
        "{}",
        r.text()
    );
    let f = ok(c.get(&format!("/v1/flights/{fid}")).await, 200, "flight");
    assert_eq!(f["jobs"].as_array().map(Vec::len), Some(2), "{f}");
    ok(
        c.post(&format!("/v1/jobs/{pending}/cancel"), &json!({}))
            .await,
        202,
        "cancel",
    );

    let flight_dir = db.data.join("files").join(&fid);
    let flight_files = format!("files/{fid}");
    assert!(!stored_keys(&svc.store, &flight_files).await.is_empty());
    let r = c
        .delete(&format!("/v1/flights/{fid}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 204, "{}", r.text());
    assert!(r.body.is_empty());

    // gone over HTTP...
    for path in [
        format!("/v1/flights/{fid}"),
        format!("/v1/jobs/{done}"),
        format!("/v1/jobs/{pending}"),
        format!("/v1/jobs/{done}/artifacts"),
        format!("/v1/jobs/{done}/artifacts/georef.json"),
        format!("/v1/uploads/{upload}"),
    ] {
        let r = c.get(&path).await.unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 404, "{path}: {}", r.text());
    }
    let r = c
        .delete(&format!("/v1/flights/{fid}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 404, "deleting again: {}", r.text());
    let flights = ok(c.get("/v1/flights").await, 200, "flights");
    let ids: Vec<&str> = flights["items"]
        .as_array()
        .map(|a| a.iter().filter_map(|f| f["id"].as_str()).collect())
        .unwrap_or_default();
    assert_eq!(ids, vec![other.as_str()]);
    // ...in the database...
    let s = &svc.store;
    assert!(
        s.files(&fid)
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .is_empty()
    );
    assert!(
        s.jobs_of_flight(&fid)
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .is_empty()
    );
    for job in [&done, &pending] {
        assert!(
            s.job_any(job)
                .await
                .unwrap_or_else(|e| panic!("{e}"))
                .is_none()
        );
        assert!(
            s.artifacts(job)
                .await
                .unwrap_or_else(|e| panic!("{e}"))
                .is_empty()
        );
        assert!(
            s.job_attempts(job)
                .await
                .unwrap_or_else(|e| panic!("{e}"))
                .is_empty()
        );
    }
    // ...and on disk (or in the bucket)
    assert!(
        !flight_dir.exists(),
        "the flight's folder is left: {:?}",
        walk(&flight_dir)
    );
    let left = stored_keys(s, &flight_files).await;
    assert!(left.is_empty(), "the flight's files are left: {left:?}");
    let arts_dir = db.data.join("artifacts").join(&done);
    assert!(!arts_dir.exists(), "{:?}", walk(&arts_dir));
    let left = stored_keys(s, &format!("artifacts/{done}")).await;
    assert!(left.is_empty(), "the job's artifacts are left: {left:?}");
    assert!(!db.data.join(format!("uploads/{upload}.part")).exists());

    // the other flight is untouched
    let f = ok(c.get(&format!("/v1/flights/{other}")).await, 200, "other");
    let files = f["files"].as_array().cloned().unwrap_or_default();
    assert_eq!(files.len(), 1, "{f}");
    assert_eq!(
        files[0]["sha256"].as_str(),
        Some(sha256_file(&trajectory).as_str())
    );
    let on_disk = stored_keys(s, &format!("files/{other}")).await;
    assert_eq!(on_disk.len(), 1, "{on_disk:?}");
    assert_eq!(
        lidarmill::store::hex(&<sha2::Sha256 as sha2::Digest>::digest(
            stored_bytes(s, &on_disk[0]).await
        )),
        sha256_file(&trajectory)
    );
    let j = ok(c.get(&format!("/v1/jobs/{other_job}")).await, 200, "job");
    assert_eq!(j["state"], "queued", "{j}");
    let sensor = ok(c.get(&format!("/v1/sensors/{sensor_id}")).await, 200, "s");
    assert_eq!(sensor["calibration"]["version"], 1, "{sensor}");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_flight_is_deleted_with_its_files_jobs_and_artifacts_once_no_job_is_queued_on_sqlite,
    a_flight_is_deleted_with_its_files_jobs_and_artifacts_once_no_job_is_queued_on_postgres,
    flight_deletion
);

// ---------------------------------------------------------------- retry

async fn retry_after_missing_input(db: &TestDb) {
    let svc = crate::service::service(db, 1).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let sensor_id = create_sensor(c, &sim, "s").await;
    let fid = create_flight(c, &sensor_id, "f", "2026-05-01T10:00:00Z").await;
    let (scans, rest): (Vec<_>, Vec<_>) = flight_files(&sim.dir)
        .into_iter()
        .partition(|(_, kind)| *kind == "scan");
    upload_files(c, &fid, &scans).await;

    let job_id = id_of(&queue(c, &fid, json!({ "type": "georeference" })).await);
    let j = wait_job(c, &job_id, Duration::from_secs(60)).await;
    assert_eq!(j["state"], "failed", "{j}");
    assert_eq!(j["attempts"], 1, "an input error is not retried: {j}");
    let error = j["error"].as_str().unwrap_or_default();
    assert!(error.contains("no trajectory"), "{j}");
    let attempts = svc
        .store
        .job_attempts(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(attempts.len(), 1, "{attempts:?}");
    assert_eq!(attempts[0].outcome.as_deref(), Some("failed"));
    assert_eq!(attempts[0].error.as_deref(), Some(error));

    let trajectory: Vec<_> = rest
        .into_iter()
        .filter(|(_, k)| *k == "trajectory")
        .collect();
    assert_eq!(trajectory.len(), 1);
    upload_files(c, &fid, &trajectory).await;
    let r = ok(
        c.post(&format!("/v1/jobs/{job_id}/retry"), &json!({}))
            .await,
        202,
        "retry",
    );
    assert_eq!(r["state"], "queued", "{r}");
    assert_eq!(r["error"], Value::Null, "{r}");
    let j = wait_job(c, &job_id, Duration::from_secs(120)).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2, "{j}");
    assert_eq!(j["error"], Value::Null, "{j}");
    assert!(
        j["result"]["points_written"].as_u64().unwrap_or(0) > 0,
        "{}",
        j["result"]
    );
    let outcomes: Vec<Option<String>> = svc
        .store
        .job_attempts(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .into_iter()
        .map(|a| a.outcome)
        .collect();
    assert_eq!(
        outcomes,
        vec![Some("failed".to_string()), Some("succeeded".to_string())]
    );
    let r = c
        .post(&format!("/v1/jobs/{job_id}/retry"), &json!({}))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        r.status,
        409,
        "a succeeded job is not retried: {}",
        r.text()
    );
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_job_failed_for_a_missing_trajectory_succeeds_when_retried_after_its_upload_on_sqlite,
    a_job_failed_for_a_missing_trajectory_succeeds_when_retried_after_its_upload_on_postgres,
    retry_after_missing_input
);

// ---------------------------------------------------------------- metrics

/// One sample of the Prometheus text format 0.0.4.
#[derive(Debug)]
struct Sample {
    name: String,
    labels: BTreeMap<String, String>,
    value: f64,
}

fn is_metric_name(s: &str) -> bool {
    let mut chars = s.chars();
    chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_' || c == ':')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':')
}

fn parse_value(s: &str) -> Option<f64> {
    match s {
        "+Inf" => Some(f64::INFINITY),
        "-Inf" => Some(f64::NEG_INFINITY),
        "NaN" => Some(f64::NAN),
        _ if s.starts_with(|c: char| c.is_ascii_digit() || c == '-' || c == '.') => s.parse().ok(),
        _ => None,
    }
}

/// `name{label="value",...} value [timestamp]`.
fn parse_sample(line: &str) -> Result<Sample, String> {
    let end = line.find(['{', ' ']).ok_or("no value")?;
    let name = &line[..end];
    if !is_metric_name(name) {
        return Err(format!("bad metric name {name:?}"));
    }
    let mut rest = &line[end..];
    let mut labels = BTreeMap::new();
    if let Some(inner) = rest.strip_prefix('{') {
        let mut s = inner;
        loop {
            if let Some(after) = s.strip_prefix('}') {
                rest = after;
                break;
            }
            let eq = s.find('=').ok_or("a label without =")?;
            let key = &s[..eq];
            if !is_metric_name(key) || key.contains(':') {
                return Err(format!("bad label name {key:?}"));
            }
            let quoted = s[eq + 1..]
                .strip_prefix('"')
                .ok_or("a label value without quotes")?;
            let mut value = String::new();
            let mut chars = quoted.char_indices();
            let close = loop {
                match chars.next() {
                    None => return Err("an unterminated label value".into()),
                    Some((i, '"')) => break i,
                    Some((_, '\\')) => match chars.next() {
                        Some((_, 'n')) => value.push('\n'),
                        Some((_, c @ ('\\' | '"'))) => value.push(c),
                        other => return Err(format!("a bad escape {other:?}")),
                    },
                    Some((_, c)) => value.push(c),
                }
            };
            if labels.insert(key.to_string(), value).is_some() {
                return Err(format!("label {key} twice"));
            }
            s = &quoted[close + 1..];
            if let Some(after) = s.strip_prefix(',') {
                s = after;
            } else if !s.starts_with('}') {
                return Err("labels not separated by commas".into());
            }
        }
    }
    let fields: Vec<&str> = rest
        .strip_prefix(' ')
        .ok_or("no space before the value")?
        .split(' ')
        .collect();
    let value = match fields.as_slice() {
        [v] => parse_value(v),
        [v, ts] if ts.parse::<i64>().is_ok() => parse_value(v),
        _ => None,
    }
    .ok_or_else(|| format!("not a value: {rest:?}"))?;
    Ok(Sample {
        name: name.to_string(),
        labels,
        value,
    })
}

/// Checks the exposition text line by line; its samples and declared types.
fn parse_exposition(text: &str) -> (Vec<Sample>, HashMap<String, String>) {
    let mut types: HashMap<String, String> = HashMap::new();
    let mut samples: Vec<Sample> = Vec::new();
    let mut seen = HashSet::new();
    for (n, line) in text.lines().enumerate() {
        let at = format!("line {}: {line:?}", n + 1);
        if line.is_empty() {
            continue;
        }
        if let Some(comment) = line.strip_prefix('#') {
            let words: Vec<&str> = comment.split_whitespace().collect();
            match words.as_slice() {
                ["TYPE", name, kind] => {
                    assert!(is_metric_name(name), "{at}");
                    assert!(
                        matches!(
                            *kind,
                            "counter" | "gauge" | "histogram" | "summary" | "untyped"
                        ),
                        "{at}"
                    );
                    assert!(
                        types.insert(name.to_string(), kind.to_string()).is_none(),
                        "{at}: a second TYPE"
                    );
                }
                ["HELP", name, ..] => assert!(is_metric_name(name), "{at}"),
                _ => {} // a plain comment
            }
            continue;
        }
        let s = parse_sample(line).unwrap_or_else(|e| panic!("{at}: {e}"));
        let family = if types.contains_key(&s.name) {
            s.name.clone()
        } else {
            let base = ["_bucket", "_sum", "_count"]
                .iter()
                .find_map(|suffix| s.name.strip_suffix(suffix))
                .unwrap_or(&s.name);
            assert_eq!(
                types.get(base).map(String::as_str),
                Some("histogram"),
                "{at}: no TYPE line before the sample"
            );
            base.to_string()
        };
        assert!(!family.is_empty(), "{at}");
        assert!(
            seen.insert(format!("{}{:?}", s.name, s.labels)),
            "{at}: the same series twice"
        );
        samples.push(s);
    }
    (samples, types)
}

async fn metrics_text(db: &TestDb) {
    let svc = crate::service::service(db, 1).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (sensor_id, fid) = sensor_and_flight(c, &sim, "s").await;
    let ok_job = id_of(&queue(c, &fid, json!({ "type": "georeference" })).await);
    let empty = create_flight(c, &sensor_id, "empty", "2026-05-02T10:00:00Z").await;
    let failing = id_of(&queue(c, &empty, json!({ "type": "georeference" })).await);
    for (id, state) in [(&ok_job, "succeeded"), (&failing, "failed")] {
        let j = wait_job(c, id, Duration::from_secs(120)).await;
        assert_eq!(j["state"], state, "{j}");
    }

    let anon = Client::new(&svc.running.base_url(), None).unwrap_or_else(|e| panic!("{e}"));
    let r = anon.get("/metrics").await.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 200, "{}", r.text());
    let content_type = r.header("content-type").unwrap_or_default();
    assert!(
        content_type.starts_with("text/plain; version=0.0.4"),
        "{content_type}"
    );
    let text = r.text();
    assert!(text.ends_with('\n'), "the last line ends: {text:?}");
    let (samples, types) = parse_exposition(&text);
    assert_eq!(
        types
            .get("lidarmill_job_duration_seconds")
            .map(String::as_str),
        Some("histogram")
    );
    assert_eq!(
        types.get("lidarmill_jobs").map(String::as_str),
        Some("gauge")
    );

    let value = |name: &str, labels: &[(&str, &str)]| -> Option<f64> {
        samples
            .iter()
            .find(|s| {
                s.name == name
                    && s.labels.len() == labels.len()
                    && labels
                        .iter()
                        .all(|(k, v)| s.labels.get(*k).map(String::as_str) == Some(*v))
            })
            .map(|s| s.value)
    };
    for state in ["succeeded", "failed"] {
        assert_eq!(
            value(
                "lidarmill_jobs",
                &[("type", "georeference"), ("state", state)]
            ),
            Some(1.0),
            "{text}"
        );
    }
    let uploaded: u64 = flight_files(&sim.dir)
        .iter()
        .map(|(p, _)| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
        .sum();
    assert_eq!(
        value("lidarmill_upload_bytes_total", &[]),
        Some(uploaded as f64),
        "{text}"
    );

    // every histogram: buckets by rising bound, cumulative, ending at +Inf = _count
    let mut histograms = 0;
    for (family, _) in types.iter().filter(|(_, t)| *t == "histogram") {
        let mut series: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
        for s in samples
            .iter()
            .filter(|s| s.name == format!("{family}_bucket"))
        {
            let mut key = s.labels.clone();
            let le = key
                .remove("le")
                .unwrap_or_else(|| panic!("a bucket without le: {s:?}"));
            let bound = parse_value(&le).unwrap_or_else(|| panic!("le {le:?}"));
            series
                .entry(format!("{key:?}"))
                .or_default()
                .push((bound, s.value));
        }
        for (key, buckets) in &series {
            let what = format!("{family}{key}: {buckets:?}");
            assert!(
                buckets.windows(2).all(|w| w[0].0 < w[1].0),
                "bounds rise: {what}"
            );
            assert!(
                buckets.windows(2).all(|w| w[0].1 <= w[1].1),
                "counts are cumulative: {what}"
            );
            let last = buckets.last().unwrap_or_else(|| panic!("{what}"));
            assert_eq!(last.0, f64::INFINITY, "the last bucket is +Inf: {what}");
            let of = |suffix: &str| {
                samples
                    .iter()
                    .find(|s| {
                        s.name == format!("{family}{suffix}") && format!("{:?}", s.labels) == *key
                    })
                    .map(|s| s.value)
                    .unwrap_or_else(|| panic!("no {family}{suffix} for {key}"))
            };
            assert_eq!(last.1, of("_count"), "+Inf is the count: {what}");
            assert!(of("_sum") >= 0.0, "{what}");
            histograms += 1;
        }
    }
    assert_eq!(
        value(
            "lidarmill_job_duration_seconds_count",
            &[("type", "georeference")]
        ),
        Some(1.0),
        "only the succeeded job is timed: {text}"
    );
    assert!(histograms >= 1, "{text}");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    metrics_are_prometheus_text_with_cumulative_histograms_on_sqlite,
    metrics_are_prometheus_text_with_cumulative_histograms_on_postgres,
    metrics_text
);

// ---------------------------------------------------------------- SQLite under contention

/// Regression: recording an upload (and deleting a flight) read before they wrote in a deferred
/// transaction, which SQLite cannot make wait for the write lock: while a worker's poll held it,
/// an upload answered 500 "database is locked". They must wait under the busy timeout instead.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recording_a_file_or_deleting_a_flight_waits_while_another_connection_writes_on_sqlite() {
    let db = TestDb::sqlite("sqlite-write-lock").await;
    let store = db.store().await;
    let org = store
        .ensure_org("survey-co")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let first = lidarmill::store::NewCalibration {
        valid_from: 0,
        calibration: json!({}),
        source: "sensor".into(),
        source_job_id: None,
        note: None,
    };
    let sensor = store
        .create_sensor(&org.id, "s", &json!({}), &first)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("no sensor"));
    let flight = store
        .create_flight(&org.id, &sensor.id, "f", 0, "auto")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let record = lidarmill::store::FileRecord {
        flight_id: flight.id.clone(),
        name: "trajectory.sbet".into(),
        kind: "trajectory".into(),
        bytes: 1,
        sha256: "0".repeat(64),
        summary: json!({}),
        path: format!("files/{}/x-trajectory.sbet", flight.id),
        created_at: 0,
        trajectory_columns: None,
    };
    let writer = sqlx::SqlitePool::connect(&db.url)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    // how long the other connection holds the write lock; far below the 10 s busy timeout
    let held = Duration::from_millis(500);

    for step in ["put_file", "delete_flight"] {
        let mut lock = writer
            .begin_with("BEGIN IMMEDIATE")
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        sqlx::query("UPDATE organisations SET name = name")
            .execute(&mut *lock)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let mut task = {
            let (store, record, org_id, flight_id) = (
                store.clone(),
                record.clone(),
                org.id.clone(),
                flight.id.clone(),
            );
            tokio::spawn(async move {
                match step {
                    "put_file" => store.put_file(&record).await.map(|_| ()),
                    _ => store.delete_flight(&org_id, &flight_id).await.map(|gone| {
                        assert!(gone, "the flight was there to delete");
                    }),
                }
            })
        };
        let early = tokio::time::timeout(held, &mut task).await;
        assert!(
            early.is_err(),
            "{step} ended while the other connection held the lock: {early:?}"
        );
        lock.commit().await.unwrap_or_else(|e| panic!("{e}"));
        tokio::time::timeout(Duration::from_secs(10), task)
            .await
            .unwrap_or_else(|_| panic!("{step} still waits after the lock was released"))
            .unwrap_or_else(|e| panic!("{e}"))
            .unwrap_or_else(|e| panic!("{step}: {e}"));
    }
    assert!(
        store
            .flight(&org.id, &flight.id)
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .is_none()
    );
    writer.close().await;
    store.close().await;
    db.drop_db().await;
}

/// `lidarmill health` and what it says: stdout, stderr and the exit status.
fn health(url: &str, timeout_secs: &str) -> (Option<i32>, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .args(["health", "--url", url, "--timeout-secs", timeout_secs])
        .output()
        .unwrap_or_else(|e| panic!("lidarmill health: {e}"));
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).trim().to_string(),
        String::from_utf8_lossy(&o.stderr).trim().to_string(),
    )
}

/// `lidarmill health`, the containers' health check (it needs no shell in the image): exit 0
/// and `ready` from a live `serve`; exit 1 with the reason from a server that answers 503, one
/// that accepts the connection and never answers (within its timeout), a closed port, and the
/// stopped service.
#[tokio::test]
async fn the_health_subcommand_tells_a_ready_service_from_one_that_is_not() {
    let db = TestDb::sqlite("health").await;
    let mut serve = spawn_logged(
        Command::new(env!("CARGO_BIN_EXE_lidarmill"))
            .args(["serve", "--bind", "127.0.0.1:0", "--workers", "1"])
            .args(["--database", &db.url, "--data"])
            .arg(&db.data),
        "serve",
    );
    let base = serve.serving_url().await;
    assert_eq!(health(&base, "5"), (Some(0), "ready".into(), String::new()));

    // a server that answers 503 with a problem document
    let unready = std::net::TcpListener::bind("127.0.0.1:0").unwrap_or_else(|e| panic!("{e}"));
    let unready_url = format!(
        "http://{}",
        unready.local_addr().unwrap_or_else(|e| panic!("{e}"))
    );
    std::thread::spawn(move || {
        use std::io::{Read, Write};
        for mut s in unready.incoming().map_while(Result::ok) {
            let mut buf = [0u8; 4096];
            let _ = s.read(&mut buf);
            let body = r#"{"title":"the database does not answer"}"#;
            let _ = write!(
                s,
                "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\n\
                 content-length: {}\r\nconnection: close\r\n\r\n{body}",
                body.len()
            );
        }
    });
    let (code, out, err) = health(&unready_url, "5");
    assert_eq!((code, out.as_str()), (Some(1), ""), "{err}");
    assert!(
        err.contains("answered 503") && err.contains("the database does not answer"),
        "{err}"
    );

    // a server that accepts and never answers
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap_or_else(|e| panic!("{e}"));
    let silent_url = format!(
        "http://{}",
        silent.local_addr().unwrap_or_else(|e| panic!("{e}"))
    );
    let t0 = Instant::now();
    let (code, _, err) = health(&silent_url, "0.5");
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("no answer within 0.5 s"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(20), "{:?}", t0.elapsed());
    drop(silent);

    // the service stopped: nothing listens on its port any more
    sigterm(&serve.child);
    let status = wait_exit(&mut serve.child, Duration::from_secs(60)).await;
    assert!(status.success(), "{status}");
    let (code, _, err) = health(&base, "5");
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains(&format!("{base}/readyz")), "{err}");

    // bad arguments: exit 1 too, naming the argument
    let (code, _, err) = health(&base, "0");
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--timeout-secs"), "{err}");
}
