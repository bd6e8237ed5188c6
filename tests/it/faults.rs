//! The fault matrix: `worker` and `serve` processes killed with SIGKILL at named moments
//! (`LIDARMILL_FAULTS`, see `lidarmill::faults`) across the stages of every job kind (claim,
//! each stage, within a stage, between the moves of the artifacts, before and after the commit),
//! the delivery of a callback, and the chunks and commit of uploads, streamed and resumable.
//! After each: the job ends exactly once, its artifacts are the clean run's byte for byte,
//! nothing partial is visible through the API or left on the disk, a calibrating job adds one
//! calibration set, a callback is delivered at least once under one delivery id, and no
//! acknowledged upload is lost while the file it was to replace stays whole until it is.
//!
//! Each moment runs once in `cargo test`; `LIDARMILL_FAULT_ROUNDS=N` runs the matrix N times
//! with the passes of `job.progress` drawn at random (the long version, RELIABILITY.md).

use crate::callbacks::{http_receiver, service_with};
use crate::service::{
    TestDb, WorkerProcess, lidarmill_worker_with_faults, ok, on_both_databases, queue,
    sensor_and_flight, simulate_uav, walk,
};
use crate::service_ops::{Logged, spawn_logged, token_create};
use axum::body::Body;
use axum::http::Method;
use lidarmill::client::Client;
use lidarmill::jobs::callbacks::CallbackPolicy;
use lidarmill::store::Store;
use serde_json::{Value, json};
use std::os::unix::process::ExitStatusExt;
use std::time::{Duration, Instant};

/// The moments a worker is killed at: the job kind, and the point armed.
const WORKER_MOMENTS: &[(&str, &str)] = &[
    ("georeference", "job.claimed=kill"),
    ("georeference", "stage:georeferencing=kill"),
    ("georeference", "job.progress=kill@2"),
    ("georeference", "job.progress=kill@5"),
    ("georeference", "job.artifacts.moving=kill"),
    ("georeference", "job.artifacts.moving=kill@2"),
    ("georeference", "job.artifacts.moved=kill"),
    ("georeference", "job.committed=kill"),
    ("georeference", "task.claimed=kill@2"),
    ("georeference", "task.committed=kill@3"),
    ("calibrate", "stage:calibrating=kill"),
    ("calibrate", "job.progress=kill@3"),
    ("calibrate", "job.artifacts.moved=kill"),
    ("calibrate", "job.committed=kill"),
    ("report", "stage:reporting=kill"),
    ("report", "job.artifacts.moving=kill@2"),
    ("process", "stage:georeferencing=kill"),
    ("process", "stage:reporting=kill"),
];

/// The kinds, each run once cleanly for the artifacts every killed run must end with.
const KINDS: [&str; 4] = ["georeference", "calibrate", "report", "process"];

/// A job of `kind` on calibration set 1 (pinned, so that a set a calibrating job adds does not
/// change what the next jobs start from).
pub(crate) fn job_body(kind: &str, callback: Option<&str>) -> Value {
    let mut params = json!({ "calibration_version": 1 });
    if kind == "calibrate" || kind == "process" {
        params["method"] = "planes".into();
    }
    let mut body = json!({ "type": kind, "params": params });
    if let Some(url) = callback {
        body["callback_url"] = url.into();
    }
    body
}

/// (name, SHA-256) of a job's artifacts, sorted.
pub(crate) async fn artifacts(c: &Client, job: &str) -> Vec<(String, String)> {
    let v = ok(
        c.get(&format!("/v1/jobs/{job}/artifacts")).await,
        200,
        "artifacts",
    );
    let mut out: Vec<(String, String)> = v["items"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or(&[])
        .iter()
        .map(|a| {
            (
                a["name"].as_str().unwrap_or("").to_string(),
                a["sha256"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect();
    out.sort();
    out
}

/// Waits for a process armed to die; its status must be death by SIGKILL.
fn wait_killed(child: &mut std::process::Child, what: &str, limit: Duration) {
    let t0 = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(status)) => {
                assert_eq!(
                    status.signal(),
                    Some(libc::SIGKILL),
                    "{what}: the process ended without reaching its fault point ({status})"
                );
                return;
            }
            Ok(None) => {}
            Err(e) => panic!("{what}: {e}"),
        }
        assert!(
            t0.elapsed() < limit,
            "{what}: still alive after {limit:?}: the point was never reached"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn worker(db: &TestDb, faults: &str) -> WorkerProcess {
    lidarmill_worker_with_faults(db, 2.0, faults)
}

/// The job's final state, run by `w`, which must not exit before it.
async fn finished_by(c: &Client, job: &str, w: &mut WorkerProcess, limit: Duration) -> Value {
    let t0 = Instant::now();
    loop {
        let j = ok(c.get(&format!("/v1/jobs/{job}")).await, 200, "job");
        if matches!(
            j["state"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        ) {
            return j;
        }
        if let Ok(Some(status)) = w.try_wait() {
            panic!("the worker exited ({status}) before job {job} ended: {j}");
        }
        assert!(
            t0.elapsed() < limit,
            "job {job} not done after {limit:?}: {j}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn id_of(v: &Value) -> String {
    v["id"].as_str().unwrap_or_default().to_string()
}

/// What is stored under the job's artifacts (in the data folder or the bucket), and the files
/// of its scratch folders.
async fn job_files(
    db: &TestDb,
    store: &Store,
    job: &str,
) -> (Vec<String>, Vec<std::path::PathBuf>) {
    let arts = crate::service::stored_keys(store, &format!("artifacts/{job}")).await;
    let scratch: Vec<_> = walk(&db.data.join("work"))
        .into_iter()
        .filter(|p| p.to_string_lossy().contains(job))
        .collect();
    (arts, scratch)
}

/// What every killed run is checked against.
struct Clean {
    kind: &'static str,
    artifacts: Vec<(String, String)>,
}

async fn sets(store: &Store, sensor: &str) -> usize {
    store
        .calibrations(sensor)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .len()
}

/// One job of `kind`, its worker killed at `fault`, finished by a clean worker.
async fn worker_moment(
    db: &TestDb,
    svc: &crate::service::Svc,
    flight: &str,
    sensor: &str,
    clean: &Clean,
    fault: &str,
) {
    let c = &svc.client;
    let kind = clean.kind;
    let what = format!("{kind} killed at {fault}");
    let sets_before = sets(&svc.store, sensor).await;
    let job = id_of(&queue(c, flight, job_body(kind, None)).await);
    let mut w = worker(db, fault);
    wait_killed(&mut w, &what, Duration::from_secs(180));
    let j = ok(c.get(&format!("/v1/jobs/{job}")).await, 200, "job");
    let committed = fault.starts_with("job.committed");
    // nothing half-done is visible: no artifact before the commit, all of them after
    if committed {
        assert_eq!(j["state"], "succeeded", "{what}: {j}");
        assert_eq!(artifacts(c, &job).await, clean.artifacts, "{what}");
    } else {
        assert_eq!(j["state"], "running", "{what}: {j}");
        assert!(
            artifacts(c, &job).await.is_empty(),
            "{what}: artifacts before the commit"
        );
    }
    // a clean worker takes it when the dead one's lease runs out
    let mut w2 = worker(db, "");
    let done = finished_by(c, &job, &mut w2, Duration::from_secs(180)).await;
    // the job has ended, but the clean worker's tidying after its commit may still run: give
    // it the time of a heartbeat before it is stopped
    tokio::time::sleep(Duration::from_millis(500)).await;
    let _ = w2.kill();
    let _ = w2.wait();
    assert_eq!(done["state"], "succeeded", "{what}: {done}");
    let attempts = svc
        .store
        .job_attempts(&job)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    // a georeference job is split by line (the split is no attempt at the job: its attempts
    // are those that may end it, the join); a kill between them is on a line
    let split = kind == "georeference";
    let ended: Vec<_> = attempts.iter().filter(|a| a.outcome.is_some()).collect();
    assert_eq!(
        ended.len(),
        1,
        "{what}: the job ends exactly once: {attempts:?}"
    );
    assert_eq!(ended[0].outcome.as_deref(), Some("succeeded"), "{what}");
    let on_job = ["job.claimed", "job.artifacts.moved", "job.committed"]
        .iter()
        .any(|p| fault.starts_with(p));
    let expected = match (committed, split && !on_job) {
        (true, _) => 1,
        // killed on a line: the job's one attempt is the join
        (false, true) => 1,
        (false, false) => 2,
    };
    assert_eq!(attempts.len(), expected, "{what}: {attempts:?}");
    if split {
        // every line ends once; the one killed on is run again, alone
        let tasks = svc
            .store
            .tasks(&job)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let line_attempts = svc
            .store
            .task_attempts(&job)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(tasks.len() > 1, "{what}: {tasks:?}");
        for t in &tasks {
            assert_eq!(t.state, "succeeded", "{what}: {t:?}");
            let of_line: Vec<_> = line_attempts.iter().filter(|a| a.line == t.line).collect();
            let succeeded = of_line
                .iter()
                .filter(|a| a.outcome.as_deref() == Some("succeeded"))
                .count();
            assert_eq!(succeeded, 1, "{what}: line {}: {of_line:?}", t.line);
        }
        // a line killed after its commit is not run again
        let redone = !on_job && !fault.starts_with("task.committed");
        assert_eq!(
            line_attempts.len(),
            tasks.len() + usize::from(redone),
            "{what}: {line_attempts:?}"
        );
    }
    assert_eq!(
        artifacts(c, &job).await,
        clean.artifacts,
        "{what}: the artifacts are the clean run's, byte for byte"
    );
    // on the disk: the artifacts of the attempt that succeeded, and no scratch
    let (arts, scratch) = job_files(db, &svc.store, &job).await;
    assert_eq!(arts.len(), clean.artifacts.len(), "{what}: {arts:?}");
    for (name, want) in &clean.artifacts {
        let on_disk: Vec<_> = arts
            .iter()
            .filter(|k| k.rsplit('/').next() == Some(name.as_str()))
            .collect();
        assert_eq!(on_disk.len(), 1, "{what}: {name}: {arts:?}");
        let bytes = crate::service::stored_bytes(&svc.store, on_disk[0]).await;
        assert_eq!(&sha(&bytes), want, "{what}: {name} on the disk");
    }
    assert!(scratch.is_empty(), "{what}: scratch left: {scratch:?}");
    // a calibrating job adds one set, however often it ran
    let added = sets(&svc.store, sensor).await - sets_before;
    let calibrates = kind == "calibrate" || kind == "process";
    assert_eq!(
        added,
        usize::from(calibrates),
        "{what}: calibration sets added"
    );
}

/// A worker killed on its second line: that line alone runs again, on another worker, which
/// runs the lines still queued; the first line is not run again; the job's files are a clean
/// run's byte for byte, and the lines' log shows it to the API's clients.
async fn killed_on_a_line(db: &TestDb) {
    let policy = CallbackPolicy {
        allow_private: true,
        no_dispatch: true,
        ..CallbackPolicy::default()
    };
    let svc = service_with(db, 0, policy).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    let limit = Duration::from_secs(300);
    let clean_job = id_of(&queue(c, &flight, job_body("georeference", None)).await);
    let mut w = worker(db, "");
    let done = finished_by(c, &clean_job, &mut w, limit).await;
    let _ = w.kill();
    let _ = w.wait();
    assert_eq!(done["state"], "succeeded", "clean: {done}");
    let clean = artifacts(c, &clean_job).await;

    let job = id_of(&queue(c, &flight, job_body("georeference", None)).await);
    let mut a = worker(db, "stage:georeferencing=kill@2");
    wait_killed(&mut a, "killed on its second line", limit);
    let mut b = worker(db, "");
    let done = finished_by(c, &job, &mut b, limit).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let _ = b.kill();
    let _ = b.wait();
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(
        done["attempts"], 1,
        "the lines' attempts are theirs: {done}"
    );
    assert_eq!(artifacts(c, &job).await, clean, "the clean run's files");

    let log = svc
        .store
        .task_attempts(&job)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let of = |line: i64| -> Vec<_> { log.iter().filter(|a| a.line == line).collect() };
    let first = of(0);
    assert_eq!(first.len(), 1, "line 1 ran once: {log:?}");
    assert_eq!(first[0].outcome.as_deref(), Some("succeeded"));
    let killed_worker = first[0].worker.clone();
    let second = of(1);
    assert_eq!(second.len(), 2, "line 2 ran again: {log:?}");
    assert_eq!(second[0].worker, killed_worker);
    assert_eq!(second[0].outcome, None, "the killed attempt never ended");
    assert_eq!(second[1].outcome.as_deref(), Some("succeeded"));
    assert_ne!(
        second[1].worker, killed_worker,
        "another worker ran it again"
    );
    let lines = svc
        .store
        .tasks(&job)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(lines.len(), 6, "uav-120 flies six lines");
    for line in 2..6 {
        let rest = of(line);
        assert_eq!(rest.len(), 1, "line {}: {log:?}", line + 1);
        assert_eq!(rest[0].outcome.as_deref(), Some("succeeded"));
        assert_ne!(rest[0].worker, killed_worker, "line {}", line + 1);
    }

    // the API's view of the lines: their states, attempts and the killed one's log
    let view = ok(c.get(&format!("/v1/jobs/{job}/lines")).await, 200, "lines");
    let items = view["items"]
        .as_array()
        .unwrap_or_else(|| panic!("no items in {view}"));
    assert_eq!(items.len(), 6, "{view}");
    for (k, l) in items.iter().enumerate() {
        assert_eq!(l["line"], k + 1, "{l}");
        assert_eq!(l["state"], "succeeded", "{l}");
        assert_eq!(l["progress"], 1.0, "{l}");
        assert_eq!(l["attempts"], if k == 1 { 2 } else { 1 }, "{l}");
        assert!(l["name"].as_str().is_some_and(|n| !n.is_empty()), "{l}");
        let outputs = l["artifacts"].as_array().map(Vec::len);
        assert_eq!(outputs, Some(1), "{l}");
    }
    let log = items[1]["log"].as_array().cloned().unwrap_or_default();
    assert_eq!(log.len(), 2, "{}", items[1]);
    assert_eq!(log[0]["outcome"], Value::Null);
    assert_eq!(log[1]["outcome"], "succeeded");
    assert!(
        !view.to_string().contains(&killed_worker),
        "workers are the service's, not the organisation's: {view}"
    );
    let missing = c
        .get("/v1/jobs/00000000-0000-0000-0000-000000000000/lines")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(missing.status, 404);
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_worker_killed_on_a_line_loses_that_line_alone_on_sqlite,
    a_worker_killed_on_a_line_loses_that_line_alone_on_postgres,
    killed_on_a_line
);

/// A job whose callback's dispatcher is killed at `fault`; a clean worker delivers the rest.
async fn callback_moment(
    db: &TestDb,
    store: &Store,
    c: &Client,
    flight: &str,
    rx: &mut crate::callbacks::Receiver,
    fault: &str,
) {
    let what = format!("callback killed at {fault}");
    let url = format!("http://127.0.0.1:{}/hook", rx.port);
    let job = id_of(&queue(c, flight, job_body("georeference", Some(&url))).await);
    let mut w = worker(db, fault);
    wait_killed(&mut w, &what, Duration::from_secs(180));
    let j = ok(c.get(&format!("/v1/jobs/{job}")).await, 200, "job");
    assert_eq!(j["state"], "succeeded", "{what}: {j}");
    let first = tokio::time::timeout(Duration::from_secs(5), rx.deliveries.recv())
        .await
        .unwrap_or_else(|_| panic!("{what}: the killed dispatcher had delivered nothing"))
        .unwrap_or_else(|| panic!("{what}: the receiver stopped"));
    let id = |d: &crate::callbacks::Delivery| {
        d.headers
            .get("x-lidarmill-delivery")
            .and_then(|v| v.to_str().ok())
            .unwrap_or_default()
            .to_string()
    };
    assert!(!id(&first).is_empty(), "{what}: a delivery id");
    let mut w2 = worker(db, "");
    if fault.starts_with("callback.sent") {
        // the delivery was made and not recorded: made again, once the claim's lease (11 s
        // here) has run out, under the same delivery id and with the same body
        let again = tokio::time::timeout(Duration::from_secs(40), rx.deliveries.recv())
            .await
            .unwrap_or_else(|_| panic!("{what}: never delivered again"))
            .unwrap_or_else(|| panic!("{what}: the receiver stopped"));
        assert_eq!(id(&again), id(&first), "{what}: one delivery id");
        assert_eq!(again.body, first.body, "{what}");
        // the clean worker records it before it is stopped: killed between its POST and its
        // record, it would leave the delivery to be made a third time by a later worker
        let t0 = std::time::Instant::now();
        loop {
            let items = store
                .outbox_for_job(&job)
                .await
                .unwrap_or_else(|e| panic!("{e}"));
            if items.iter().any(|i| i.delivered_at.is_some()) {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "{what}: the second delivery never recorded: {items:?}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    } else {
        // recorded before the kill: never made again
        let again = tokio::time::timeout(Duration::from_secs(3), rx.deliveries.recv()).await;
        assert!(again.is_err(), "{what}: delivered twice");
    }
    let _ = w2.kill();
    let _ = w2.wait();
}

/// A `lidarmill serve` process on the test's database with `faults` armed; its client.
async fn serve(db: &TestDb, key: &str, faults: &str) -> (Logged, Client) {
    let mut p = spawn_logged(
        std::process::Command::new(env!("CARGO_BIN_EXE_lidarmill"))
            .env(lidarmill::faults::ENV, faults)
            .args(["serve", "--bind", "127.0.0.1:0", "--workers", "0"])
            .args(["--no-callback-dispatch", "--database", &db.url, "--data"])
            .arg(&db.data)
            .args(db.storage_args())
            .envs(db.storage_env()),
        "serve",
    );
    let base = p.serving_url().await;
    let c = Client::new(&base, Some(key.to_string())).unwrap_or_else(|e| panic!("{e}"));
    (p, c)
}

/// A check point file of `rows` rows, unlike any other of the test.
fn checkpoints(tag: u32, rows: u32) -> Vec<u8> {
    let mut s = String::from("id,x,y,z\n");
    for i in 0..rows {
        s.push_str(&format!(
            "p{tag}_{i},{}.25,{}.5,{}.125\n",
            1000 + i,
            2000 + tag,
            30 + i
        ));
    }
    s.into_bytes()
}

/// The stored file `name` of the flight: its SHA-256 by the API, and its bytes on the disk.
async fn stored(c: &Client, store: &Store, flight: &str, name: &str) -> Option<(String, Vec<u8>)> {
    let f = ok(c.get(&format!("/v1/flights/{flight}")).await, 200, "flight");
    let file = f["files"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|x| x["name"] == name)?
        .clone();
    let rows = store.files(flight).await.unwrap_or_else(|e| panic!("{e}"));
    let row = rows.iter().find(|r| r.name == name)?;
    let bytes = crate::service::stored_bytes(store, &row.path).await;
    Some((
        file["sha256"].as_str().unwrap_or_default().to_string(),
        bytes,
    ))
}

fn sha(b: &[u8]) -> String {
    lidarmill::store::sha256_hex(b)
}

async fn put(c: &Client, flight: &str, name: &str, bytes: &[u8]) -> Result<u16, String> {
    c.request(
        Method::PUT,
        &format!("/v1/flights/{flight}/files/{name}?kind=checkpoints"),
        &[("content-type", "application/octet-stream".into())],
        Body::from(bytes.to_vec()),
    )
    .await
    .map(|r| r.status)
    .map_err(|e| e.to_string())
}

async fn patch(c: &Client, upload: &str, offset: usize, bytes: &[u8]) -> Result<u16, String> {
    c.request(
        Method::PATCH,
        &format!("/v1/uploads/{upload}"),
        &[
            ("upload-offset", offset.to_string()),
            ("content-type", "application/offset+octet-stream".into()),
        ],
        Body::from(bytes.to_vec()),
    )
    .await
    .map(|r| r.status)
    .map_err(|e| e.to_string())
}

/// The upload moments, on `serve` processes killed at each and started again.
async fn upload_moments(db: &TestDb, store: &Store, flight: &str) {
    let key = token_create(db, "survey-co");
    // a whole-file upload killed after its file is in place and before its row commits: the
    // file it was to replace is whole and still the one served
    let a = checkpoints(1, 50);
    let (_p, c) = serve(db, &key, "").await;
    assert_eq!(put(&c, flight, "cp.csv", &a).await, Ok(201));
    drop(_p);
    let b = checkpoints(2, 60);
    let (mut p, c) = serve(db, &key, "upload.stored=kill").await;
    let r = put(&c, flight, "cp.csv", &b).await;
    assert!(
        r != Ok(201),
        "an upload killed before its commit was acknowledged: {r:?}"
    );
    wait_killed(
        &mut p.child,
        "PUT killed at upload.stored",
        Duration::from_secs(30),
    );
    let (_p, c) = serve(db, &key, "").await;
    let (sha_now, bytes) = stored(&c, store, flight, "cp.csv")
        .await
        .unwrap_or_else(|| panic!("the earlier cp.csv is gone"));
    assert_eq!(
        (sha_now.as_str(), bytes.as_slice()),
        (sha(&a).as_str(), a.as_slice())
    );
    drop(_p);
    // killed after the row commits: the new file is the one served, whole
    let (mut p, c) = serve(db, &key, "upload.committed=kill").await;
    let _ = put(&c, flight, "cp.csv", &b).await;
    wait_killed(
        &mut p.child,
        "PUT killed at upload.committed",
        Duration::from_secs(30),
    );
    let (_p, c) = serve(db, &key, "").await;
    let (sha_now, bytes) = stored(&c, store, flight, "cp.csv")
        .await
        .unwrap_or_else(|| panic!("cp.csv is gone"));
    assert_eq!(
        (sha_now.as_str(), bytes.as_slice()),
        (sha(&b).as_str(), b.as_slice())
    );
    drop(_p);

    // resumable uploads killed between a chunk's synced bytes and its offset's row, and after
    for (fault, tag, name) in [
        ("upload.chunk.written=kill", 3, "r1.csv"),
        ("upload.chunk.committed=kill", 4, "r2.csv"),
    ] {
        let what = format!("PATCH killed at {fault}");
        let bytes = checkpoints(tag, 400);
        let half = bytes.len() / 2;
        let (_p, c) = serve(db, &key, "").await;
        let up = ok(
            c.post(
                &format!("/v1/flights/{flight}/uploads"),
                &json!({ "name": name, "kind": "checkpoints", "bytes": bytes.len(), "sha256": sha(&bytes) }),
            )
            .await,
            201,
            "upload",
        );
        let uid = id_of(&up);
        drop(_p);
        let (mut p, c) = serve(db, &key, fault).await;
        let _ = patch(&c, &uid, 0, &bytes[..half]).await;
        wait_killed(&mut p.child, &what, Duration::from_secs(30));
        let (_p, c) = serve(db, &key, "").await;
        let head = c
            .request(
                Method::HEAD,
                &format!("/v1/uploads/{uid}"),
                &[],
                Body::empty(),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let offset: usize = head
            .headers
            .get("upload-offset")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{what}: no Upload-Offset"));
        // the part file is the authority: a chunk synced before the crash is kept, whether or
        // not its offset's row committed, and nothing beyond it is told
        assert_eq!(offset, half, "{what}");
        assert_eq!(
            patch(&c, &uid, offset, &bytes[offset..]).await,
            Ok(200),
            "{what}"
        );
        let (sha_now, on_disk) = stored(&c, store, flight, name)
            .await
            .unwrap_or_else(|| panic!("{what}: {name} not stored"));
        assert_eq!(sha_now, sha(&bytes), "{what}");
        assert_eq!(on_disk, bytes, "{what}");
    }
    sweep_after_kills(store, flight).await;
}

/// The kills above left files no row names (the one renamed in at `upload.stored`, the one
/// replaced at `upload.committed`): a sweep keeps them while they are recent, then removes them
/// and nothing else, and every stored file reads whole after it.
async fn sweep_after_kills(store: &Store, flight: &str) {
    // in the data folder or the bucket
    let prefix = format!("files/{flight}");
    let on_disk = || crate::service::stored_keys(store, &prefix);
    let rows = store.files(flight).await.unwrap_or_else(|e| panic!("{e}"));
    let mut named: Vec<String> = rows.iter().map(|r| r.path.clone()).collect();
    named.sort();
    let before = on_disk().await;
    let leftovers = before.iter().filter(|p| !named.contains(p)).count();
    assert!(leftovers >= 2, "the kills left no leftover: {before:?}");
    let kept = store
        .sweep_leftovers(Duration::from_secs(3600))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(kept.files, 0, "a recent leftover was swept");
    assert_eq!(on_disk().await, before);
    let swept = store
        .sweep_leftovers(Duration::ZERO)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(swept.files >= leftovers as u64, "{swept:?}, {before:?}");
    assert!(swept.bytes > 0);
    assert_eq!(
        on_disk().await,
        named,
        "the sweep removed a named file or left a leftover"
    );
    for r in &rows {
        let bytes = crate::service::stored_bytes(store, &r.path).await;
        assert_eq!(sha(&bytes), r.sha256, "{} after the sweep", r.name);
    }
}

async fn kill_matrix(db: &TestDb) {
    let rounds: usize = std::env::var("LIDARMILL_FAULT_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    // the API in the test; jobs and callbacks only in the worker processes
    let policy = CallbackPolicy {
        allow_private: true,
        no_dispatch: true,
        ..CallbackPolicy::default()
    };
    let svc = service_with(db, 0, policy).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    // each kind once, cleanly
    let mut clean = Vec::new();
    for kind in KINDS {
        let job = id_of(&queue(c, &flight, job_body(kind, None)).await);
        let mut w = worker(db, "");
        let done = finished_by(c, &job, &mut w, Duration::from_secs(300)).await;
        let _ = w.kill();
        let _ = w.wait();
        assert_eq!(done["state"], "succeeded", "clean {kind}: {done}");
        let artifacts = artifacts(c, &job).await;
        assert!(!artifacts.is_empty(), "clean {kind}");
        clean.push(Clean { kind, artifacts });
    }
    let clean_of = |kind: &str| {
        clean
            .iter()
            .find(|c| c.kind == kind)
            .unwrap_or_else(|| panic!("{kind}"))
    };
    // the uploads go to a flight of their own: their check points would make the jobs' flight
    // hold two check point files
    let uploads_flight =
        crate::service::create_flight(c, &sensor, "uploads", "2026-05-02T10:00:00Z").await;
    let mut rx = http_receiver().await;
    let mut survived = 0;
    for round in 0..rounds {
        for (i, (kind, fault)) in WORKER_MOMENTS.iter().enumerate() {
            // later rounds draw the pass of a progress point anew
            let fault = match fault.strip_prefix("job.progress=kill@") {
                Some(n) if round > 0 => {
                    let n: u64 = n.parse().unwrap_or(1);
                    let draw =
                        1 + (lidarmill::store::new_id().as_bytes()[35] as u64 + i as u64) % (2 * n);
                    format!("job.progress=kill@{draw}")
                }
                _ => fault.to_string(),
            };
            worker_moment(db, &svc, &flight, &sensor, clean_of(kind), &fault).await;
            survived += 1;
        }
        for fault in ["callback.sent=kill", "callback.recorded=kill"] {
            callback_moment(db, &svc.store, c, &flight, &mut rx, fault).await;
            survived += 1;
        }
        upload_moments(db, &svc.store, &uploads_flight).await;
        survived += 4;
    }
    eprintln!(
        "fault matrix on {}: {survived} kills survived in {rounds} round(s); jobs lost 0, partial artifacts 0, acknowledged uploads lost 0",
        svc.store.backend()
    );
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    processes_killed_at_every_moment_lose_nothing_on_sqlite,
    processes_killed_at_every_moment_lose_nothing_on_postgres,
    kill_matrix
);
