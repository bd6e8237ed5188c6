//! The disk full: the data folder and its SQLite database on a small file system of the test's
//! own (a tmpfs mounted for it), filled with a filler file while the service runs. A whole-file
//! upload and a resumable upload's chunk answer 507 with a problem document and leave nothing
//! half-visible; the database's writes answer 507 (never 500) once it finds no room, and what
//! they answered 201 for is kept; a job whose LAS output finds no room fails that attempt with
//! the reason and no artifact; what was stored before reads back byte for byte; and once the
//! filler is gone the same service takes the uploads, runs the job again to the clean run's
//! artifacts, and writes again, with no restart.
//!
//! The same for PostgreSQL: a server of the test's own (as in `outage`) with its data on the
//! small file system, filled while the service writes. Every write answers 201, 507 (the server
//! could not extend a file: SQLSTATE 53100) or 503 (the server stopped itself, as it does when
//! its write-ahead log finds no room), never 500 and never after the pool's timeout; an upload
//! whose row finds no room leaves no file behind; what was answered 201 is kept; once the filler
//! is gone (and the server started again, if it stopped) the same service writes again.
//!
//! Mounting needs root (CI runs as root); elsewhere `LIDARMILL_TEST_SKIP_MOUNT=1` skips the
//! tests, and without it they fail saying so.

use crate::faults::{artifacts, job_body};
use crate::outage::{OwnPostgres, wait_ready};
use crate::service::{TestDb, ok, queue, sensor_and_flight, service, sha256_file, simulate_uav};
use axum::body::Body;
use axum::http::Method;
use lidarmill::client::{Client, Reply};
use serde_json::{Value, json};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A tmpfs mounted for one test, unmounted when dropped.
struct Mount(PathBuf);

impl Mount {
    fn tmpfs(name: &str, mib: u64) -> Option<Mount> {
        if std::env::var("LIDARMILL_TEST_SKIP_MOUNT").is_ok_and(|v| v == "1") {
            eprintln!("LIDARMILL_TEST_SKIP_MOUNT=1: this disk-full test is SKIPPED");
            return None;
        }
        let dir = crate::temp_dir(&format!("mnt-{name}"));
        let out = std::process::Command::new("mount")
            .args([
                "-t",
                "tmpfs",
                "-o",
                &format!("size={mib}m,mode=0755"),
                "tmpfs",
            ])
            .arg(&dir)
            .output()
            .unwrap_or_else(|e| panic!("mount: {e}"));
        assert!(
            out.status.success(),
            "mounting a {mib} MiB tmpfs at {} failed ({}): the disk-full test needs root; \
             LIDARMILL_TEST_SKIP_MOUNT=1 skips it",
            dir.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
        Some(Mount(dir))
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .output();
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Bytes free for an unprivileged writer on the file system of `p`.
fn free_bytes(p: &Path) -> u64 {
    let c =
        std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).unwrap_or_else(|e| panic!("{e}"));
    // SAFETY: a zeroed statvfs is a valid out-parameter, and `c` is a NUL-terminated path
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut s) };
    assert_eq!(rc, 0, "statvfs {}", p.display());
    s.f_bavail as u64 * s.f_frsize as u64
}

/// Fills the file system of `dir` with `filler` until `leave` bytes are free (0: until a write
/// finds no room).
fn fill(filler: &Path, leave: u64) {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(filler)
        .unwrap_or_else(|e| panic!("{}: {e}", filler.display()));
    let dir = filler.parent().unwrap_or(filler);
    let block = vec![0x5au8; 64 << 10];
    loop {
        let free = free_bytes(dir);
        if free <= leave {
            break;
        }
        let n = (free - leave).min(block.len() as u64) as usize;
        if f.write_all(&block[..n]).is_err() {
            break;
        }
    }
    let _ = f.sync_all();
}

fn assert_full(r: &Reply, what: &str) {
    assert_eq!(r.status, 507, "{what}: {}", r.text());
    assert_eq!(
        r.header("content-type"),
        Some("application/problem+json"),
        "{what}"
    );
    let detail = r.json()["detail"].as_str().unwrap_or_default().to_string();
    assert!(detail.contains("disk is full"), "{what}: {detail}");
}

/// The flight's stored files as the API tells them, (name, sha256) sorted, and each checked
/// against its bytes on the disk.
async fn files(c: &Client, db: &TestDb, flight: &str) -> Vec<(String, String)> {
    let f = ok(c.get(&format!("/v1/flights/{flight}")).await, 200, "flight");
    let store = db.store().await;
    let rows = store.files(flight).await.unwrap_or_else(|e| panic!("{e}"));
    store.close().await;
    let mut v: Vec<(String, String)> = f["files"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|x| {
            let name = x["name"].as_str().unwrap_or_default().to_string();
            let sha = x["sha256"].as_str().unwrap_or_default().to_string();
            let row = rows
                .iter()
                .find(|r| r.name == name)
                .unwrap_or_else(|| panic!("{name}: no row"));
            assert_eq!(
                sha256_file(&db.data.join(&row.path)),
                sha,
                "{name} on the disk"
            );
            (name, sha)
        })
        .collect();
    v.sort();
    v
}

fn uploads_left(db: &TestDb) -> Vec<String> {
    std::fs::read_dir(db.data.join("uploads"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("put-"))
        .collect()
}

async fn put(c: &Client, flight: &str, name: &str, bytes: Vec<u8>) -> Reply {
    c.request(
        Method::PUT,
        &format!("/v1/flights/{flight}/files/{name}?kind=checkpoints"),
        &[("content-type", "application/octet-stream".into())],
        Body::from(bytes),
    )
    .await
    .unwrap_or_else(|e| panic!("PUT {name}: {e}"))
}

async fn patch(c: &Client, upload: &str, offset: usize, bytes: &[u8]) -> Reply {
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
    .unwrap_or_else(|e| panic!("PATCH: {e}"))
}

async fn offset(c: &Client, upload: &str) -> usize {
    let r = c
        .request(
            Method::HEAD,
            &format!("/v1/uploads/{upload}"),
            &[],
            Body::empty(),
        )
        .await
        .unwrap_or_else(|e| panic!("HEAD: {e}"));
    r.header("upload-offset")
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no Upload-Offset: {}", r.status))
}

/// A check point file of about `bytes` bytes.
fn checkpoints(tag: u32, bytes: usize) -> Vec<u8> {
    let mut s = String::from("id,x,y,z\n");
    let mut i = 0;
    while s.len() < bytes {
        s.push_str(&format!(
            "cp{tag}-{i},{:.3},{:.3},{:.3}\n",
            500_000.0 + f64::from(i),
            5_000_000.0 + f64::from(tag),
            100.0
        ));
        i += 1;
    }
    s.into_bytes()
}

/// `POST /v1/flights` of flight number `n` of `sensor`: a row in the database and nothing else.
async fn post_flight(c: &Client, sensor: &str, n: usize) -> Reply {
    c.post(
        "/v1/flights",
        &json!({ "name": format!("f{n}"), "sensor_id": sensor,
                 "flown_at": "2026-05-01T10:00:00Z", "crs": "auto" }),
    )
    .await
    .unwrap_or_else(|e| panic!("POST flights: {e}"))
}

/// Every flight in `made` (each answered 201) is listed.
async fn assert_flights_kept(c: &Client, made: &[String]) {
    let list = ok(c.get("/v1/flights?limit=1000").await, 200, "flights");
    let listed: Vec<&str> = list["items"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|f| f["id"].as_str())
        .collect();
    for id in made {
        assert!(
            listed.contains(&id.as_str()),
            "flight {id} answered 201 and is gone"
        );
    }
}

/// How an attempt ended: the job's, or one of its lines' (a job split by line).
#[derive(Debug)]
struct Ended {
    outcome: Option<String>,
    error: Option<String>,
}

async fn wait_attempt_ended(db: &TestDb, job: &str, limit: Duration) -> Ended {
    let store = db.store().await;
    let t0 = Instant::now();
    loop {
        let a = store
            .job_attempts(job)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let lines = store
            .task_attempts(job)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let ended = a
            .into_iter()
            .map(|a| (a.outcome, a.error))
            .chain(lines.into_iter().map(|a| (a.outcome, a.error)))
            .find(|(o, _)| o.is_some());
        if let Some((outcome, error)) = ended {
            store.close().await;
            return Ended { outcome, error };
        }
        assert!(
            t0.elapsed() < limit,
            "job {job}: no attempt ended within {limit:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_answers_507_loses_nothing_and_passes() {
    let Some(m) = Mount::tmpfs("diskfull", 256) else {
        return;
    };
    let db = TestDb::sqlite_at(m.0.join("data"));
    std::fs::create_dir_all(&db.data).unwrap_or_else(|e| panic!("{e}"));
    let svc = service(&db, 1).await;
    let c = &svc.client;
    let sim = simulate_uav(&crate::temp_dir("diskfull-sim"));
    let (sensor, jobs_flight) = sensor_and_flight(c, &sim, "s").await;
    // the uploads go to another flight: a second check point file would stop the jobs
    let flight = crate::service::create_flight(c, &sensor, "uploads", "2026-05-02T10:00:00Z").await;
    let clean_job = queue(c, &jobs_flight, job_body("georeference", None)).await["id"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    let clean = crate::service::wait_job(c, &clean_job, Duration::from_secs(300)).await;
    assert_eq!(clean["state"], "succeeded", "{clean}");
    let clean_artifacts = artifacts(c, &clean_job).await;
    let jobs_files = files(c, &db, &jobs_flight).await;
    let first = checkpoints(1, 4 << 10);
    assert_eq!(put(c, &flight, "cp.csv", first.clone()).await.status, 201);
    let before = files(c, &db, &flight).await;
    let big = checkpoints(2, 2 << 20);
    let up = ok(
        c.post(
            &format!("/v1/flights/{flight}/uploads"),
            &json!({ "name": "r.csv", "kind": "checkpoints", "bytes": big.len(),
                     "sha256": lidarmill::store::sha256_hex(&big) }),
        )
        .await,
        201,
        "upload",
    );
    let upload = up["id"].as_str().unwrap_or_default().to_string();
    let filler = m.0.join("filler");

    // uploads with 64 KiB left: 507, nothing half-visible, the file they replace unchanged
    fill(&filler, 64 << 10);
    assert_full(
        &put(c, &flight, "cp.csv", big.clone()).await,
        "PUT on a full disk",
    );
    assert_full(
        &put(c, &flight, "new.csv", big.clone()).await,
        "PUT of a new name",
    );
    assert_eq!(
        files(c, &db, &flight).await,
        before,
        "the stored files after the 507s"
    );
    assert!(uploads_left(&db).is_empty(), "{:?}", uploads_left(&db));
    assert_full(&patch(c, &upload, 0, &big).await, "PATCH on a full disk");
    let kept = offset(c, &upload).await;
    assert!(
        kept < big.len(),
        "a chunk that found no room was acknowledged whole"
    );

    // the database's writes with no room at all: 201 until one finds none, then 507
    fill(&filler, 0);
    let mut made = Vec::new();
    let t0 = Instant::now();
    let full = loop {
        let r = post_flight(c, &sensor, made.len()).await;
        match r.status {
            201 => made.push(r.json()["id"].as_str().unwrap_or_default().to_string()),
            507 => break r,
            s => panic!("a database write on a full disk answered {s}: {}", r.text()),
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "{} flights made on a full disk and none refused",
            made.len()
        );
    };
    assert_full(&full, "POST /v1/flights on a full disk");
    let h = c.get("/healthz").await.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(h.status, 200);

    // some room for the database, none for a LAS: the attempt fails with the reason
    std::fs::remove_file(&filler).unwrap_or_else(|e| panic!("{e}"));
    fill(&filler, 512 << 10);
    let job = queue(c, &jobs_flight, job_body("georeference", None)).await["id"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    let failed = wait_attempt_ended(&db, &job, Duration::from_secs(300)).await;
    assert!(
        failed
            .outcome
            .as_deref()
            .is_some_and(|o| o.starts_with("failed")),
        "{failed:?}"
    );
    let why = failed.error.clone().unwrap_or_default();
    assert!(
        why.contains("No space left on device") || why.contains("disk is full"),
        "the failed attempt's reason: {why}"
    );
    assert!(
        artifacts(c, &job).await.is_empty(),
        "artifacts of a failed attempt"
    );
    assert_eq!(
        files(c, &db, &flight).await,
        before,
        "the stored files on a full disk"
    );

    // room again: everything passes, with no restart
    std::fs::remove_file(&filler).unwrap_or_else(|e| panic!("{e}"));
    let done = crate::service::wait_job(c, &job, Duration::from_secs(300)).await;
    assert_eq!(
        done["state"], "succeeded",
        "the job after space was freed: {done}"
    );
    assert_eq!(
        artifacts(c, &job).await,
        clean_artifacts,
        "the artifacts after the full disk, byte for byte"
    );
    assert_flights_kept(c, &made).await;
    assert_eq!(put(c, &flight, "cp.csv", big.clone()).await.status, 201);
    let at = offset(c, &upload).await;
    assert_eq!(at, kept, "the offset of the upload");
    assert_eq!(
        patch(c, &upload, at, &big[at..]).await.status,
        200,
        "the last chunk"
    );
    let after: Vec<(String, String)> = files(c, &db, &flight).await;
    let sha_big = lidarmill::store::sha256_hex(&big);
    assert!(
        after.contains(&("cp.csv".into(), sha_big.clone())),
        "{after:?}"
    );
    assert!(after.contains(&("r.csv".into(), sha_big)), "{after:?}");
    assert_eq!(
        files(c, &db, &jobs_flight).await,
        jobs_files,
        "the jobs' flight's files"
    );
    let _: Value = ok(c.get("/readyz").await, 200, "readyz");
    svc.running.shutdown().await;
    drop(m);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_on_a_full_disk_answers_507_or_503_keeps_what_it_acknowledged_and_writes_again() {
    let Some(m) = Mount::tmpfs("pgfull", 192) else {
        return;
    };
    let Some(pg) = OwnPostgres::start_in("pgfull", &m.0) else {
        return;
    };
    let db = TestDb::postgres_on(&pg.admin_url(), "pgfull").await;
    let svc = service(&db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&crate::temp_dir("pgfull-sim"));
    let (sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    let first = checkpoints(1, 4 << 10);
    assert_eq!(put(c, &flight, "cp.csv", first).await.status, 201);
    let before = files(c, &db, &flight).await;

    // the server's file system full: writes answer 201 until one finds no room
    let filler = m.0.join("filler");
    fill(&filler, 0);
    let mut made = Vec::new();
    let mut refusals = Vec::new();
    let t0 = Instant::now();
    while refusals.len() < 3 {
        let sent = Instant::now();
        let r = post_flight(c, &sensor, made.len()).await;
        assert!(
            sent.elapsed() < Duration::from_secs(12),
            "a write on a full disk took {:?}",
            sent.elapsed()
        );
        match r.status {
            201 => made.push(r.json()["id"].as_str().unwrap_or_default().to_string()),
            507 => {
                assert_full(&r, "POST /v1/flights on the server's full disk");
                refusals.push(507);
            }
            503 => {
                assert_eq!(r.header("content-type"), Some("application/problem+json"));
                refusals.push(503);
            }
            s => panic!(
                "a write on the server's full disk answered {s}: {}",
                r.text()
            ),
        }
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "{} flights made on a full disk and none refused",
            made.len()
        );
    }
    // whole-file uploads while the server's disk is full: a row that still fits in its page
    // (a file replaced) may be taken; one that finds no room is refused and leaves no file
    let big = checkpoints(2, 64 << 10);
    let sha_big = lidarmill::store::sha256_hex(&big);
    let mut expected = before.clone();
    let mut uploads = (0, None);
    for k in 0..400 {
        let name = if k == 0 {
            "cp.csv".to_string()
        } else {
            format!("new{k}.csv")
        };
        let r = put(c, &flight, &name, big.clone()).await;
        match r.status {
            201 => {
                expected.retain(|(n, _)| *n != name);
                expected.push((name, sha_big.clone()));
                uploads.0 += 1;
            }
            503 | 507 => {
                uploads.1 = Some(r.status);
                break;
            }
            s => panic!("PUT {name} with the server's disk full: {s} {}", r.text()),
        }
    }
    assert!(uploads.1.is_some(), "400 uploads taken on a full disk");
    expected.sort();
    assert!(uploads_left(&db).is_empty(), "{:?}", uploads_left(&db));
    let h = c.get("/healthz").await.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(h.status, 200);

    // room again; a server that stopped itself is started again, lidarmill is not
    std::fs::remove_file(&filler).unwrap_or_else(|e| panic!("{e}"));
    let restarted = !pg.running();
    if restarted {
        pg.start_again();
    }
    let t1 = Instant::now();
    wait_ready(c, Duration::from_secs(60)).await;
    eprintln!(
        "pgfull: {} writes answered 201 on the full disk, then {refusals:?}; {} uploads \
         taken, then {:?}; the server {}; ready again {:?} after space was freed",
        made.len(),
        uploads.0,
        uploads.1,
        if restarted {
            "had stopped and was started again"
        } else {
            "kept running"
        },
        t1.elapsed()
    );
    assert_eq!(files(c, &db, &flight).await, expected, "the stored files");
    assert_flights_kept(c, &made).await;
    assert_eq!(put(c, &flight, "after.csv", big.clone()).await.status, 201);
    assert!(
        files(c, &db, &flight)
            .await
            .contains(&("after.csv".into(), sha_big)),
        "the upload after space was freed"
    );
    svc.running.shutdown().await;
    db.drop_db().await;
    drop(pg);
    drop(m);
}
