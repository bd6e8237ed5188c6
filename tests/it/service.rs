//! The REST service over real HTTP on loopback, on SQLite and on PostgreSQL (each test makes
//! its own database on the server of `TEST_DATABASE_URL`, by default the local one; a server
//! that does not answer fails the test unless `LIDARMILL_TEST_SKIP_POSTGRES=1`).

use lidarmill::client::{Client, Reply, read_events};
use lidarmill::jobs::callbacks::CallbackPolicy;
use lidarmill::jobs::worker::WorkerConfig;
use lidarmill::service::{Running, start};
use lidarmill::store::Store;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::Method;

/// A database of one test: a SQLite file in its folder, or a PostgreSQL database made for it
/// (dropped at the end).
pub struct TestDb {
    pub url: String,
    pub data: PathBuf,
    admin_url: Option<String>,
    pg_name: Option<String>,
    /// The bucket of the files and artifacts, when not the data folder.
    pub bucket: Option<TestBucket>,
}

/// A bucket of one test on the shared S3 server ([`crate::blobs::S3Server::shared`]).
pub struct TestBucket {
    pub storage: lidarmill::blobs::Storage,
    /// `s3://NAME`, for `--storage`.
    pub spec: String,
    /// The settings a process needs to reach it (endpoint, keys).
    pub env: Vec<(String, String)>,
}

impl TestBucket {
    /// A new bucket of its own on the shared server.
    pub async fn new(name: &str) -> TestBucket {
        let server = crate::blobs::S3Server::shared().await;
        let stem: String = name
            .to_ascii_lowercase()
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
            .take(40)
            .collect();
        let bucket = format!(
            "{}-{}",
            stem.trim_matches('-'),
            &lidarmill::store::new_id()[24..]
        );
        let storage = server.storage(&bucket, "").await;
        TestBucket {
            storage,
            spec: format!("s3://{bucket}"),
            env: vec![
                ("LIDARMILL_S3_ENDPOINT".into(), server.endpoint.clone()),
                (
                    "AWS_ACCESS_KEY_ID".into(),
                    server.credentials.access_key_id.clone(),
                ),
                (
                    "AWS_SECRET_ACCESS_KEY".into(),
                    server.credentials.secret_access_key.clone(),
                ),
            ],
        }
    }
}

/// Whether the PostgreSQL variants keep the files and artifacts in a bucket (the default), so
/// that every service test runs once on SQLite with the data folder and once on PostgreSQL
/// with an S3 server; `LIDARMILL_TEST_STORAGE=folder` keeps them in the folder.
pub fn postgres_with_bucket() -> bool {
    std::env::var("LIDARMILL_TEST_STORAGE").map_or(true, |v| v != "folder")
}

impl TestDb {
    pub async fn sqlite(name: &str) -> TestDb {
        Self::sqlite_at(crate::temp_dir(&format!("svc-{name}-sqlite")))
    }

    /// A SQLite database in the data folder `data` (which exists).
    pub fn sqlite_at(data: PathBuf) -> TestDb {
        TestDb {
            url: lidarmill::store::default_database_url(&data),
            data,
            admin_url: None,
            pg_name: None,
            bucket: None,
        }
    }

    /// A PostgreSQL database of the test's own on the server of `TEST_DATABASE_URL`, or of
    /// [`DEFAULT_TEST_DATABASE_URL`] when that is unset. A server that does not answer fails the
    /// test, loudly: only `LIDARMILL_TEST_SKIP_POSTGRES=1` skips the PostgreSQL variants (`None`,
    /// and a line that says so).
    pub async fn postgres(name: &str) -> Option<TestDb> {
        let mut db = Self::postgres_on(&postgres_admin_url()?, name).await;
        if postgres_with_bucket() {
            db.bucket = Some(TestBucket::new(name).await);
        }
        Some(db)
    }

    /// `--storage s3://...` for a `lidarmill` process of this test (none when the files are
    /// in the data folder), with [`TestDb::storage_env`].
    pub fn storage_args(&self) -> Vec<String> {
        match &self.bucket {
            Some(b) => vec!["--storage".into(), b.spec.clone()],
            None => Vec::new(),
        }
    }

    /// The bucket's settings (endpoint, keys) for a `lidarmill` process of this test.
    pub fn storage_env(&self) -> Vec<(String, String)> {
        self.bucket
            .as_ref()
            .map(|b| b.env.clone())
            .unwrap_or_default()
    }

    /// A PostgreSQL database of the test's own on the server of the admin URL `admin`.
    pub async fn postgres_on(admin: &str, name: &str) -> TestDb {
        let admin = admin.to_string();
        // PostgreSQL cuts names at 63 bytes: keep the random part within them, so that the
        // database of a long test name left by a failed run does not stop the next one
        let stem: String = name.replace('-', "_").chars().take(40).collect();
        let db = format!("lidarmill_{stem}_{}", &lidarmill::store::new_id()[..8]);
        let pool = sqlx::PgPool::connect(&admin).await.unwrap_or_else(|e| {
            panic!(
                "PostgreSQL at {admin} does not answer ({e}): start it, point TEST_DATABASE_URL \
                     at one, or set LIDARMILL_TEST_SKIP_POSTGRES=1 to skip the PostgreSQL tests"
            )
        });
        // PostgreSQL refuses a CREATE DATABASE while another copies the template: try again
        let mut tries = 0;
        loop {
            match sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {db}")))
                .execute(&pool)
                .await
            {
                Ok(_) => break,
                Err(e) if tries < 50 && e.to_string().contains("being accessed by other users") => {
                    tries += 1;
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                Err(e) => panic!("creating {db}: {e}"),
            }
        }
        pool.close().await;
        let base = match admin.rfind('/') {
            Some(i) if admin[..i].ends_with(|c: char| c != '/') => admin[..i].to_string(),
            _ => admin.clone(),
        };
        let data = crate::temp_dir(&format!("svc-{name}-pg"));
        TestDb {
            url: format!("{base}/{db}"),
            data,
            admin_url: Some(admin),
            pg_name: Some(db),
            bucket: None,
        }
    }

    pub async fn store(&self) -> Store {
        let store = Store::open(&self.url, &self.data)
            .await
            .unwrap_or_else(|e| panic!("{}: {e}", self.url));
        match &self.bucket {
            Some(b) => store.with_storage(b.storage.clone()),
            None => store,
        }
    }

    pub async fn drop_db(self) {
        if let (Some(admin), Some(db)) = (&self.admin_url, &self.pg_name)
            && let Ok(pool) = sqlx::PgPool::connect(admin).await
        {
            let _ = sqlx::query(sqlx::AssertSqlSafe(format!(
                "DROP DATABASE IF EXISTS {db} WITH (FORCE)"
            )))
            .execute(&pool)
            .await;
            pool.close().await;
        }
        let _ = std::fs::remove_dir_all(&self.data);
        if let Some(b) = &self.bucket {
            // the shared server keeps its objects in memory
            for prefix in ["files", "artifacts"] {
                let _ = b.storage.delete_prefix(prefix).await;
            }
            lidarmill::blobs::input::unmount(&self.data.join(lidarmill::store::FILES_FOLDER));
        }
    }
}

/// The keys of what is stored under `prefix` (`files/<flight>`), in the data folder or the
/// bucket, in key order.
pub async fn stored_keys(store: &Store, prefix: &str) -> Vec<String> {
    store
        .storage()
        .list(prefix)
        .await
        .unwrap_or_else(|e| panic!("listing {prefix}: {e}"))
        .into_iter()
        .map(|o| o.key)
        .collect()
}

/// The bytes stored at `key` (a file's row's path), from the data folder or the bucket.
pub async fn stored_bytes(store: &Store, key: &str) -> Vec<u8> {
    let storage = store.storage();
    let info = storage
        .head(key)
        .await
        .unwrap_or_else(|e| panic!("{key}: {e}"))
        .unwrap_or_else(|| panic!("{key}: not stored"));
    storage
        .read_range(key, 0, info.bytes)
        .await
        .unwrap_or_else(|e| panic!("{key}: {e}"))
}

/// The server the PostgreSQL tests use when `TEST_DATABASE_URL` is unset: the local one
/// that the README's setup (and CI) runs.
pub const DEFAULT_TEST_DATABASE_URL: &str = "postgres://postgres@127.0.0.1:5432/test";

/// The PostgreSQL tests' admin URL; `None` only when `LIDARMILL_TEST_SKIP_POSTGRES=1`.
pub fn postgres_admin_url() -> Option<String> {
    if std::env::var("LIDARMILL_TEST_SKIP_POSTGRES").is_ok_and(|v| v == "1") {
        eprintln!("LIDARMILL_TEST_SKIP_POSTGRES=1: this PostgreSQL test is SKIPPED");
        return None;
    }
    Some(
        std::env::var("TEST_DATABASE_URL")
            .unwrap_or_else(|_| DEFAULT_TEST_DATABASE_URL.to_string()),
    )
}

/// Runs an async test body on SQLite and on PostgreSQL ([`TestDb::postgres`]).
macro_rules! on_both_databases {
    ($sqlite:ident, $postgres:ident, $body:path) => {
        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn $sqlite() {
            let db = $crate::service::TestDb::sqlite(stringify!($sqlite)).await;
            $body(&db).await;
            db.drop_db().await;
        }

        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn $postgres() {
            if let Some(db) = $crate::service::TestDb::postgres(stringify!($postgres)).await {
                $body(&db).await;
                db.drop_db().await;
            }
        }
    };
}
pub(crate) use on_both_databases;

/// Quick workers for tests.
pub fn test_workers(workers: usize) -> WorkerConfig {
    WorkerConfig {
        workers,
        lease: Duration::from_secs(5),
        heartbeat: Duration::from_millis(100),
        idle_poll: Duration::from_millis(50),
        ..Default::default()
    }
}

/// Runs worker steps of one worker until nothing is due: a job split by line is split, its
/// lines run and the job joined. The outcomes, in order.
pub async fn run_until_idle(store: &Store) -> Vec<lidarmill::jobs::worker::Outcome> {
    use lidarmill::jobs::worker::{Outcome, run_next_job};
    let (_stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut outcomes = Vec::new();
    loop {
        let o = run_next_job(store, &test_workers(1), &stop_rx)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        if o == Outcome::Idle {
            return outcomes;
        }
        outcomes.push(o);
        assert!(
            outcomes.len() < 1000,
            "the worker steps do not end: {outcomes:?}"
        );
    }
}

/// A service on a loopback port with a key for one organisation.
pub struct Svc {
    pub running: Running,
    pub client: Client,
    pub store: Store,
}

pub async fn service(db: &TestDb, workers: usize) -> Svc {
    let store = db.store().await;
    // the tests' callback receivers listen on loopback
    let callbacks = CallbackPolicy {
        allow_private: true,
        ..CallbackPolicy::default()
    };
    let running = start(
        store.clone(),
        "127.0.0.1:0",
        test_workers(workers),
        callbacks,
    )
    .await
    .unwrap_or_else(|e| panic!("starting the service: {e}"));
    let client = client_for(&store, &running, "survey-co").await;
    Svc {
        running,
        client,
        store,
    }
}

/// A client with a new key of organisation `org`.
pub async fn client_for(store: &Store, running: &Running, org: &str) -> Client {
    let o = store
        .ensure_org(org)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let key = store
        .create_api_key(&o.id, "tests", lidarmill::store::Scope::Admin, None)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .secret;
    Client::new(&running.base_url(), Some(key)).unwrap_or_else(|e| panic!("{e}"))
}

pub fn ok(reply: Result<Reply, lidarmill::client::ClientError>, status: u16, what: &str) -> Value {
    let r = reply.unwrap_or_else(|e| panic!("{what}: {e}"));
    assert_eq!(r.status, status, "{what}: {}", r.text());
    r.json()
}

/// A simulated flight on disk: the sparse uav-120 (its boresight wrong by a known amount).
pub struct SimFlight {
    pub dir: PathBuf,
    pub truth: lidarmill::formats::sensor::SensorConfig,
}

pub fn simulate_uav(dir: &Path) -> SimFlight {
    let mut s = lidarmill::sim::Scenario::builtin("uav-120").unwrap_or_else(|e| panic!("{e}"));
    s.name = "uav-120-sparse".into();
    s.scanner.pulse_rate_hz = 6000.0;
    let s = s.with_range_noise(0.02);
    lidarmill::pipeline::simulate::simulate(&s, 3, dir, &mut |_, _| {})
        .unwrap_or_else(|e| panic!("{e}"));
    let truth = lidarmill::pipeline::demo::read_true_sensor(&dir.join("truth.json"))
        .unwrap_or_else(|e| panic!("{e}"));
    SimFlight {
        dir: dir.to_path_buf(),
        truth,
    }
}

/// The flight's files with their kinds: strips, SBET, SMRMSG, targets, check points.
pub fn flight_files(dir: &Path) -> Vec<(PathBuf, &'static str)> {
    lidarmill::service::demo::flight_files(dir).unwrap_or_else(|e| panic!("{e}"))
}

/// The last component of a path.
pub fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The sensor.json the simulator wrote for the operator (its boresight off by a known amount).
pub fn sensor_config(sim: &SimFlight) -> Value {
    serde_json::from_str(
        &std::fs::read_to_string(sim.dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}")),
    )
    .unwrap_or_else(|e| panic!("{e}"))
}

/// Creates a sensor with the operator's sensor.json; its id.
pub async fn create_sensor(client: &Client, sim: &SimFlight, name: &str) -> String {
    let sensor = ok(
        client
            .post(
                "/v1/sensors",
                &json!({ "name": name, "config": sensor_config(sim) }),
            )
            .await,
        201,
        "create sensor",
    );
    sensor["id"].as_str().unwrap_or_default().to_string()
}

/// Creates a flight of the sensor flown at `flown_at` (RFC 3339); its id.
pub async fn create_flight(client: &Client, sensor_id: &str, name: &str, flown_at: &str) -> String {
    let flight = ok(
        client
            .post(
                "/v1/flights",
                &json!({ "name": name, "sensor_id": sensor_id, "flown_at": flown_at, "crs": "auto" }),
            )
            .await,
        201,
        "create flight",
    );
    flight["id"].as_str().unwrap_or_default().to_string()
}

/// Uploads files to a flight with one `PUT` each, checking the stored SHA-256.
pub async fn upload_files(client: &Client, flight_id: &str, files: &[(PathBuf, &str)]) {
    for (path, kind) in files {
        let name = file_name(path);
        let v = ok(
            client
                .put_file(
                    &format!("/v1/flights/{flight_id}/files/{name}?kind={kind}"),
                    path,
                )
                .await,
            201,
            &format!("upload {name}"),
        );
        assert_eq!(
            v["sha256"].as_str(),
            Some(sha256_file(path).as_str()),
            "{name}: the stored SHA-256 is the file's"
        );
    }
}

/// The file system of `dir` takes `O_DIRECT` writes (probed with a file of its own).
pub fn takes_direct_writes(dir: &Path) -> bool {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let probe = dir.join("direct-probe");
    let ok = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .custom_flags(libc::O_DIRECT)
        .open(&probe)
        .and_then(|mut f| {
            // an aligned block: the address, the length and the offset all at 4096
            let buf = vec![0u8; 8192];
            let at = buf.as_ptr().align_offset(4096);
            f.write_all(&buf[at..at + 4096])
        })
        .is_ok();
    let _ = std::fs::remove_file(&probe);
    ok
}

/// Creates the sensor (with the operator's sensor.json), a flight, and uploads the files.
pub async fn sensor_and_flight(client: &Client, sim: &SimFlight, name: &str) -> (String, String) {
    let sensor_id = create_sensor(client, sim, name).await;
    let flight_id = create_flight(
        client,
        &sensor_id,
        &format!("{name} flight"),
        "2026-05-01T10:00:00Z",
    )
    .await;
    upload_files(client, &flight_id, &flight_files(&sim.dir)).await;
    (sensor_id, flight_id)
}

pub fn sha256_file(p: &Path) -> String {
    lidarmill::store::sha256_hex(
        &std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
}

/// Polls a job until it ends (or panics after `limit`).
pub async fn wait_job(client: &Client, job_id: &str, limit: Duration) -> Value {
    let t0 = Instant::now();
    loop {
        let j = ok(
            client.get(&format!("/v1/jobs/{job_id}")).await,
            200,
            "get job",
        );
        if matches!(
            j["state"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        ) {
            return j;
        }
        assert!(
            t0.elapsed() < limit,
            "job {job_id} still {} after {limit:?}: {j}",
            j["state"]
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

pub async fn queue(client: &Client, flight_id: &str, body: Value) -> Value {
    ok(
        client
            .post(&format!("/v1/flights/{flight_id}/jobs"), &body)
            .await,
        201,
        "queue job",
    )
}

// ---------------------------------------------------------------- the whole flow

async fn whole_flow(db: &TestDb) {
    let svc = service(db, 1).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (sensor_id, flight_id) = sensor_and_flight(c, &sim, "uav scanner").await;

    let flight = ok(
        c.get(&format!("/v1/flights/{flight_id}")).await,
        200,
        "get flight",
    );
    let kinds: Vec<&str> = flight["files"]
        .as_array()
        .unwrap_or_else(|| panic!("{flight}"))
        .iter()
        .filter_map(|f| f["kind"].as_str())
        .collect();
    assert!(
        kinds.contains(&"scan") && kinds.contains(&"trajectory"),
        "{kinds:?}"
    );

    // follow the process job through its event stream while it runs
    let job = queue(
        c,
        &flight_id,
        json!({ "type": "process", "params": { "method": "planes" } }),
    )
    .await;
    let job_id = job["id"].as_str().unwrap_or_default().to_string();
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
    assert_eq!(
        resp.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok()),
        Some("text/event-stream")
    );
    let mut states = Vec::new();
    let mut progress = Vec::new();
    tokio::time::timeout(
        Duration::from_secs(300),
        read_events(resp, |event, data| {
            assert_eq!(event, "job");
            let v: Value = serde_json::from_str(data).unwrap_or_else(|e| panic!("{e}: {data}"));
            states.push(v["state"].as_str().unwrap_or_default().to_string());
            progress.push(v["progress"].as_f64().unwrap_or(-1.0));
            !matches!(
                v["state"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            )
        }),
    )
    .await
    .unwrap_or_else(|_| panic!("the event stream did not end"))
    .unwrap_or_else(|e| panic!("{e}"));
    let job = ok(c.get(&format!("/v1/jobs/{job_id}")).await, 200, "get job");
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(
        states.last().map(String::as_str),
        Some("succeeded"),
        "{states:?}"
    );
    assert!(states.iter().any(|s| s == "running"), "{states:?}");
    assert!(
        progress.windows(2).all(|w| w[1] >= w[0] - 1e-12),
        "progress only grows: {progress:?}"
    );
    assert_eq!(job["attempts"], 1);

    // a new calibration set from the job, close to the truth
    let sets = ok(
        c.get(&format!("/v1/sensors/{sensor_id}/calibrations"))
            .await,
        200,
        "calibrations",
    );
    let sets = sets["items"].as_array().cloned().unwrap_or_default();
    assert_eq!(sets.len(), 2, "{sets:?}");
    assert_eq!(sets[0]["source"], "sensor");
    assert_eq!(sets[1]["source"], "job");
    assert_eq!(sets[1]["source_job_id"], job_id.as_str());
    assert_eq!(sets[1]["valid_from"], "2026-05-01T10:00:00.000Z");
    let t = &sim.truth.boresight_deg;
    for (axis, truth) in [("roll", t.roll), ("pitch", t.pitch), ("heading", t.heading)] {
        let est = sets[1]["boresight_deg"][axis].as_f64().unwrap_or(f64::NAN);
        let before = sets[0]["boresight_deg"][axis].as_f64().unwrap_or(f64::NAN);
        assert!(
            (est - truth).abs() < 0.01,
            "{axis}: {est} against the true {truth}"
        );
        if (before - truth).abs() > 0.02 {
            assert!(
                (est - truth).abs() < (before - truth).abs() / 3.0,
                "{axis} improved"
            );
        }
    }
    let one = ok(
        c.get(&format!("/v1/sensors/{sensor_id}/calibrations/2"))
            .await,
        200,
        "calibration 2",
    );
    assert_eq!(one["version"], 2);

    // artifacts: point clouds, the report; Range and ETag
    let arts = ok(
        c.get(&format!("/v1/jobs/{job_id}/artifacts")).await,
        200,
        "artifacts",
    );
    let arts = arts["items"].as_array().cloned().unwrap_or_default();
    let names: Vec<&str> = arts.iter().filter_map(|a| a["name"].as_str()).collect();
    assert!(names.contains(&"report.html"), "{names:?}");
    assert!(names.contains(&"calibration.json"), "{names:?}");
    let las = arts
        .iter()
        .find(|a| a["name"].as_str().is_some_and(|n| n.ends_with(".las")))
        .unwrap_or_else(|| panic!("no LAS in {names:?}"));
    let las_name = las["name"].as_str().unwrap_or_default();
    let whole = c
        .get(&format!("/v1/jobs/{job_id}/artifacts/{las_name}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(whole.status, 200);
    assert_eq!(whole.body.len() as u64, las["bytes"].as_u64().unwrap_or(0));
    assert_eq!(
        lidarmill::store::sha256_hex(&whole.body),
        las["sha256"].as_str().unwrap_or("")
    );
    assert_eq!(&whole.body[..4], b"LASF");
    let etag = whole.header("etag").unwrap_or_default().to_string();
    assert_eq!(
        etag,
        format!("\"{}\"", las["sha256"].as_str().unwrap_or(""))
    );
    let part = c
        .request(
            Method::GET,
            &format!("/v1/jobs/{job_id}/artifacts/{las_name}"),
            &[("range", "bytes=100-227".into())],
            Body::empty(),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(part.status, 206);
    assert_eq!(part.body, whole.body[100..228]);
    assert_eq!(
        part.header("content-range"),
        Some(format!("bytes 100-227/{}", whole.body.len()).as_str())
    );
    let tail = c
        .request(
            Method::GET,
            &format!("/v1/jobs/{job_id}/artifacts/{las_name}"),
            &[("range", "bytes=-10".into())],
            Body::empty(),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(tail.status, 206);
    assert_eq!(tail.body, whole.body[whole.body.len() - 10..]);
    let outside = c
        .request(
            Method::GET,
            &format!("/v1/jobs/{job_id}/artifacts/{las_name}"),
            &[("range", format!("bytes={}-", whole.body.len()))],
            Body::empty(),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(outside.status, 416);
    let cached = c
        .request(
            Method::GET,
            &format!("/v1/jobs/{job_id}/artifacts/{las_name}"),
            &[("if-none-match", etag.clone())],
            Body::empty(),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(cached.status, 304);
    assert!(cached.body.is_empty());

    // the result carries the numbers a dashboard shows
    assert!(
        job["result"]["calibration"].is_object(),
        "{}",
        job["result"]
    );
    assert!(job["result"]["report"].is_object(), "{}", job["result"]);
    assert_eq!(job["result"]["calibration_version"], 2);

    // metrics count it
    let m = c.get("/metrics").await.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(m.status, 200);
    let text = m.text();
    assert!(
        text.contains("lidarmill_jobs{type=\"process\",state=\"succeeded\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("lidarmill_job_duration_seconds_count{type=\"process\"} 1"),
        "{text}"
    );
    let uploaded: u64 = flight_files(&sim.dir)
        .iter()
        .map(|(p, _)| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
        .sum();
    assert!(
        text.contains(&format!("lidarmill_upload_bytes_total {uploaded}")),
        "{uploaded} bytes uploaded: {text}"
    );
    // every file went to the disk through the writer the file system allows: O_DIRECT where
    // it takes direct writes (ext4, xfs, tmpfs since Linux 6.6), the page cache elsewhere
    let files = flight_files(&sim.dir).len();
    let (used, unused) = if takes_direct_writes(&db.data) {
        ("direct", "buffered")
    } else {
        ("buffered", "direct")
    };
    for (writer, n) in [(used, files), (unused, 0)] {
        let line = format!("lidarmill_upload_files_written_total{{writer=\"{writer}\"}} {n}");
        assert!(text.contains(&line), "{line} not in {text}");
    }

    // reprocessing queues a georeference job per flight in the window, with the set named
    let rep = ok(
        c.post(
            &format!("/v1/sensors/{sensor_id}/reprocess"),
            &json!({ "from": "2026-05-01T00:00:00Z", "to": "2026-05-02T00:00:00Z", "calibration_version": 2 }),
        )
        .await,
        202,
        "reprocess",
    );
    let jobs = rep["jobs"].as_array().cloned().unwrap_or_default();
    assert_eq!(jobs.len(), 1, "{rep}");
    assert_eq!(jobs[0]["type"], "georeference");
    assert_eq!(jobs[0]["params"]["calibration_version"], 2);
    let none = ok(
        c.post(
            &format!("/v1/sensors/{sensor_id}/reprocess"),
            &json!({ "from": "2026-06-01T00:00:00Z", "to": "2026-07-01T00:00:00Z" }),
        )
        .await,
        202,
        "reprocess elsewhen",
    );
    assert_eq!(none["jobs"].as_array().map(Vec::len), Some(0));
    let rj = wait_job(
        c,
        jobs[0]["id"].as_str().unwrap_or_default(),
        Duration::from_secs(120),
    )
    .await;
    assert_eq!(rj["state"], "succeeded", "{rj}");

    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    the_whole_flow_runs_over_http_on_sqlite,
    the_whole_flow_runs_over_http_on_postgres,
    whole_flow
);

// ---------------------------------------------------------------- operations and errors

async fn health_and_errors(db: &TestDb) {
    let svc = service(db, 0).await;
    let anon = Client::new(&svc.running.base_url(), None).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        ok(anon.get("/healthz").await, 200, "healthz")["status"],
        "ok"
    );
    assert_eq!(
        ok(anon.get("/readyz").await, 200, "readyz")["status"],
        "ready"
    );
    let r = anon
        .get("/v1/sensors")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 401);
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    assert!(
        r.json()["detail"]
            .as_str()
            .unwrap_or("")
            .contains("Authorization"),
        "{}",
        r.text()
    );
    let bad = Client::new(&svc.running.base_url(), Some("lm_nope".into()))
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        bad.get("/v1/sensors").await.map(|r| r.status).ok(),
        Some(401)
    );

    let c = &svc.client;
    // a malformed body and an invalid configuration say what is wrong
    let r = c
        .request(
            Method::POST,
            "/v1/sensors",
            &[("content-type", "application/json".into())],
            Body::from("{\"name\": "),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 400, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    let r = c
        .post(
            "/v1/sensors",
            &json!({ "name": "x", "config": { "name": "x" } }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422, "{}", r.text());
    assert!(
        r.json()["detail"].as_str().unwrap_or("").contains("config"),
        "{}",
        r.text()
    );
    let r = c
        .post(
            "/v1/flights",
            &json!({ "name": "f", "sensor_id": "nope", "flown_at": "2026-05-01T10:00:00Z" }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 404, "an unknown sensor is not found");
    assert!(
        r.json()["detail"]
            .as_str()
            .unwrap_or("")
            .contains("sensor_id"),
        "{}",
        r.text()
    );

    // unknown paths and methods answer problem documents too
    let r = c
        .get("/v1/nothing-here")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 404);
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    let r = c
        .request(Method::PUT, "/v1/sensors", &[], Body::empty())
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 405);
    assert_eq!(r.header("content-type"), Some("application/problem+json"));

    // the served OpenAPI document is the committed one
    let doc = anon
        .get("/openapi.json")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(doc.status, 200);
    let v = doc.json();
    assert_eq!(v["openapi"], "3.1.0");
    assert!(v["paths"]["/v1/flights/{id}/jobs"]["post"].is_object());
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    health_auth_and_errors_answer_as_documented_on_sqlite,
    health_auth_and_errors_answer_as_documented_on_postgres,
    health_and_errors
);

/// The committed document is what the code generates (regenerate with
/// `cargo run -- openapi > openapi/openapi.json`).
#[test]
fn the_committed_openapi_document_is_the_generated_one() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    let committed =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let generated = lidarmill::api::openapi_json();
    assert!(
        committed == generated,
        "openapi/openapi.json differs from the code; regenerate it with `cargo run -- openapi > openapi/openapi.json`"
    );
}

// ---------------------------------------------------------------- uploads

async fn uploads(db: &TestDb) {
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let config = sensor_config(&sim);
    let sensor = ok(
        c.post("/v1/sensors", &json!({ "name": "s", "config": config }))
            .await,
        201,
        "sensor",
    );
    let flight = ok(
        c.post(
            "/v1/flights",
            &json!({ "name": "f", "sensor_id": sensor["id"], "flown_at": "2026-05-01T10:00:00Z" }),
        )
        .await,
        201,
        "flight",
    );
    let fid = flight["id"].as_str().unwrap_or_default().to_string();

    // a good SBET, then a corrupt one of the same name: 422, the good one stays
    let sbet = crate::test_data("sbet/2-points.sbet");
    ok(
        c.put_file(
            &format!("/v1/flights/{fid}/files/traj.sbet?kind=trajectory"),
            &sbet,
        )
        .await,
        201,
        "good sbet",
    );
    let bad = crate::test_data("sbet/badfile.sbet");
    let r = c
        .put_file(
            &format!("/v1/flights/{fid}/files/traj.sbet?kind=trajectory"),
            &bad,
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    let detail = r.json()["detail"].as_str().unwrap_or("").to_string();
    assert!(
        detail.contains("traj.sbet") && detail.contains("271"),
        "{detail}"
    );
    let r = c
        .put_file(
            &format!("/v1/flights/{fid}/files/other.sbet?kind=trajectory"),
            &bad,
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422);
    let f = ok(c.get(&format!("/v1/flights/{fid}")).await, 200, "flight");
    let files = f["files"].as_array().cloned().unwrap_or_default();
    assert_eq!(files.len(), 1, "only the good file is kept: {files:?}");
    assert_eq!(
        files[0]["sha256"].as_str(),
        Some(sha256_file(&sbet).as_str())
    );
    // nothing of the rejected uploads is left on disk
    let left: Vec<_> = walk(&db.data.join("uploads"));
    assert!(left.is_empty(), "{left:?}");
    let kept = stored_keys(&svc.store, "files").await;
    assert_eq!(kept.len(), 1, "{kept:?}");
    // kinds and names are checked (a missing kind too, as a problem document)
    let r = c
        .put_file(&format!("/v1/flights/{fid}/files/x.sbet"), &sbet)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    let r = c
        .put_file(&format!("/v1/flights/{fid}/files/x.bin?kind=photo"), &sbet)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422);
    assert!(
        r.json()["detail"].as_str().unwrap_or("").contains("kind"),
        "{}",
        r.text()
    );

    // resumable: a strip in three chunks, with a wrong offset and a dropped connection
    let strip = flight_files(&sim.dir)
        .into_iter()
        .find(|(_, k)| *k == "scan")
        .map(|(p, _)| p)
        .unwrap_or_else(|| panic!("no strip"));
    let bytes = std::fs::read(&strip).unwrap_or_else(|e| panic!("{e}"));
    let n = bytes.len();
    let up = ok(
        c.post(
            &format!("/v1/flights/{fid}/uploads"),
            &json!({ "name": "strip-a.lmr", "kind": "scan", "bytes": n, "sha256": sha256_file(&strip) }),
        )
        .await,
        201,
        "create upload",
    );
    let uid = up["id"].as_str().unwrap_or_default().to_string();
    let patch = |offset: usize, chunk: Vec<u8>| {
        let c = c.clone();
        let uid = uid.clone();
        async move {
            c.request(
                Method::PATCH,
                &format!("/v1/uploads/{uid}"),
                &[
                    ("upload-offset", offset.to_string()),
                    ("content-type", "application/offset+octet-stream".into()),
                ],
                Body::from(chunk),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"))
        }
    };
    let first = n / 3;
    let r = patch(0, bytes[..first].to_vec()).await;
    assert_eq!(r.status, 204, "{}", r.text());
    assert_eq!(r.header("upload-offset"), Some(first.to_string().as_str()));
    // a chunk at the wrong offset: 409, and the offset to resume from
    // (a short chunk: the server answers without reading a body it will not take, so a long
    // one may see its connection closed before the answer, and then asks HEAD)
    let r = patch(first + 10, bytes[first + 10..first + 4096].to_vec()).await;
    assert_eq!(r.status, 409, "{}", r.text());
    assert_eq!(r.header("upload-offset"), Some(first.to_string().as_str()));
    // a connection that drops half way through its chunk keeps what arrived
    let sent = {
        let second = &bytes[first..2 * first];
        let half = second.len() / 2;
        let key = c.token.clone().unwrap_or_default();
        let mut s = tokio::net::TcpStream::connect(&c.authority)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        use tokio::io::AsyncWriteExt;
        let head = format!(
            "PATCH /v1/uploads/{uid} HTTP/1.1\r\nhost: {}\r\nauthorization: Bearer {key}\r\nupload-offset: {first}\r\ncontent-length: {}\r\n\r\n",
            c.authority,
            second.len()
        );
        s.write_all(head.as_bytes())
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        s.write_all(&second[..half])
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        s.flush().await.unwrap_or_else(|e| panic!("{e}"));
        tokio::time::sleep(Duration::from_millis(300)).await;
        drop(s);
        half
    };
    // the server notices the broken body and records the bytes it got
    let mut resume = 0usize;
    for _ in 0..100 {
        let h = c
            .request(
                Method::HEAD,
                &format!("/v1/uploads/{uid}"),
                &[],
                Body::empty(),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(h.status, 200);
        resume = h
            .header("upload-offset")
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        if resume == first + sent {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(
        resume,
        first + sent,
        "HEAD gives the offset after the dropped chunk"
    );
    // the broken request's handler may still be closing: a 409 "being written" says retry
    let mut r = patch(resume, bytes[resume..].to_vec()).await;
    for _ in 0..50 {
        if r.status != 409 {
            break;
        }
        assert!(r.text().contains("being written"), "{}", r.text());
        tokio::time::sleep(Duration::from_millis(50)).await;
        r = patch(resume, bytes[resume..].to_vec()).await;
    }
    assert_eq!(r.status, 200, "{}", r.text());
    let done = r.json();
    assert_eq!(done["state"], "complete");
    assert_eq!(
        done["file"]["sha256"].as_str(),
        Some(sha256_file(&strip).as_str())
    );
    assert!(done["file"]["summary"].is_object());
    let again = patch(n, vec![1, 2, 3]).await;
    assert_eq!(again.status, 409, "a complete upload takes no more bytes");

    // a resumable upload whose bytes do not match the declared SHA-256 is not kept
    let up = ok(
        c.post(
            &format!("/v1/flights/{fid}/uploads"),
            &json!({ "name": "strip-b.lmr", "kind": "scan", "bytes": n, "sha256": "0".repeat(64) }),
        )
        .await,
        201,
        "create upload",
    );
    let uid2 = up["id"].as_str().unwrap_or_default().to_string();
    let r = c
        .request(
            Method::PATCH,
            &format!("/v1/uploads/{uid2}"),
            &[("upload-offset", "0".into())],
            Body::from(bytes.clone()),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422, "{}", r.text());
    assert!(
        r.json()["detail"]
            .as_str()
            .unwrap_or("")
            .contains("SHA-256"),
        "{}",
        r.text()
    );
    let f = ok(c.get(&format!("/v1/flights/{fid}")).await, 200, "flight");
    let names: Vec<&str> = f["files"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x["name"].as_str()).collect())
        .unwrap_or_default();
    assert_eq!(names, vec!["strip-a.lmr", "traj.sbet"]);

    // a PUT goes to the disk in aligned direct blocks and a buffered tail: byte for byte
    assert!(
        n > 4 << 20 && n % 4096 != 0,
        "the strip ({n} bytes) exercises both paths"
    );
    ok(
        c.put_file(
            &format!("/v1/flights/{fid}/files/strip-c.lmr?kind=scan"),
            &strip,
        )
        .await,
        201,
        "put strip",
    );
    let on_disk: Vec<String> = stored_keys(&svc.store, "files")
        .await
        .into_iter()
        .filter(|p| p.ends_with("-strip-c.lmr") || p.ends_with("-strip-a.lmr"))
        .collect();
    assert_eq!(on_disk.len(), 2, "{on_disk:?}");
    for p in &on_disk {
        assert_eq!(stored_bytes(&svc.store, p).await, bytes, "{p}");
    }
    svc.running.shutdown().await;
    svc.store.close().await;
}

/// Every file under `dir`, recursively (none when it does not exist).
pub fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

on_both_databases!(
    uploads_resume_after_a_wrong_offset_and_a_dropped_connection_and_bad_files_are_not_kept_on_sqlite,
    uploads_resume_after_a_wrong_offset_and_a_dropped_connection_and_bad_files_are_not_kept_on_postgres,
    uploads
);

// ---------------------------------------------------------------- organisations

async fn cross_org(db: &TestDb) {
    let svc = service(db, 0).await;
    let a = &svc.client;
    let b = client_for(&svc.store, &svc.running, "other-co").await;
    let sim = simulate_uav(&db.data.join("sim"));
    let (sensor_id, flight_id) = sensor_and_flight(a, &sim, "a's scanner").await;
    let job = queue(a, &flight_id, json!({ "type": "georeference" })).await;
    let job_id = job["id"].as_str().unwrap_or_default().to_string();
    let up = ok(
        a.post(
            &format!("/v1/flights/{flight_id}/uploads"),
            &json!({ "name": "x.csv", "kind": "checkpoints", "bytes": 10, "sha256": "0".repeat(64) }),
        )
        .await,
        201,
        "upload",
    );
    let uid = up["id"].as_str().unwrap_or_default().to_string();
    let sbet = crate::test_data("sbet/2-points.sbet");

    let calls: Vec<(Method, String, Option<Value>)> = vec![
        (Method::GET, format!("/v1/sensors/{sensor_id}"), None),
        (
            Method::GET,
            format!("/v1/sensors/{sensor_id}/calibrations"),
            None,
        ),
        (
            Method::GET,
            format!("/v1/sensors/{sensor_id}/calibrations/1"),
            None,
        ),
        (
            Method::POST,
            format!("/v1/sensors/{sensor_id}/calibrations"),
            Some(
                json!({ "boresight_deg": { "roll": 0, "pitch": 0, "heading": 0 }, "valid_from": "2026-01-01T00:00:00Z" }),
            ),
        ),
        (
            Method::POST,
            format!("/v1/sensors/{sensor_id}/reprocess"),
            Some(json!({ "from": "2026-01-01T00:00:00Z", "to": "2027-01-01T00:00:00Z" })),
        ),
        (Method::GET, format!("/v1/flights/{flight_id}"), None),
        (Method::DELETE, format!("/v1/flights/{flight_id}"), None),
        (
            Method::POST,
            format!("/v1/flights/{flight_id}/jobs"),
            Some(json!({ "type": "georeference" })),
        ),
        (
            Method::POST,
            format!("/v1/flights/{flight_id}/uploads"),
            Some(
                json!({ "name": "y.csv", "kind": "checkpoints", "bytes": 1, "sha256": "0".repeat(64) }),
            ),
        ),
        (Method::GET, format!("/v1/jobs/{job_id}"), None),
        (Method::GET, format!("/v1/jobs/{job_id}/events"), None),
        (Method::POST, format!("/v1/jobs/{job_id}/cancel"), None),
        (Method::POST, format!("/v1/jobs/{job_id}/retry"), None),
        (Method::GET, format!("/v1/jobs/{job_id}/artifacts"), None),
        (
            Method::GET,
            format!("/v1/jobs/{job_id}/artifacts/georef.json"),
            None,
        ),
        (Method::GET, format!("/v1/uploads/{uid}"), None),
        (Method::HEAD, format!("/v1/uploads/{uid}"), None),
    ];
    for (method, path, body) in calls {
        let r = match &body {
            Some(v) => b.json(method.clone(), &path, v).await,
            None => b.request(method.clone(), &path, &[], Body::empty()).await,
        }
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            r.status,
            404,
            "{method} {path} by another organisation: {}",
            r.text()
        );
    }
    let r = b
        .request(
            Method::PATCH,
            &format!("/v1/uploads/{uid}"),
            &[("upload-offset", "0".into())],
            Body::from(vec![0u8; 10]),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 404);
    let r = b
        .put_file(
            &format!("/v1/flights/{flight_id}/files/t.sbet?kind=trajectory"),
            &sbet,
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 404);
    // lists show only one's own
    assert_eq!(
        ok(b.get("/v1/sensors").await, 200, "b sensors")["items"]
            .as_array()
            .map(Vec::len),
        Some(0)
    );
    assert_eq!(
        ok(b.get("/v1/flights").await, 200, "b flights")["items"]
            .as_array()
            .map(Vec::len),
        Some(0)
    );
    assert_eq!(
        ok(a.get("/v1/sensors").await, 200, "a sensors")["items"]
            .as_array()
            .map(Vec::len),
        Some(1)
    );
    // b cannot attach a flight to a's sensor
    let r = b
        .post(
            "/v1/flights",
            &json!({ "name": "f", "sensor_id": sensor_id, "flown_at": "2026-05-01T10:00:00Z" }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        r.status, 404,
        "a sensor of another organisation is not found"
    );
    // and a's things are untouched
    let j = ok(a.get(&format!("/v1/jobs/{job_id}")).await, 200, "a's job");
    assert_eq!(j["state"], "queued");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    another_organisation_gets_404_on_every_resource_on_sqlite,
    another_organisation_gets_404_on_every_resource_on_postgres,
    cross_org
);

// ---------------------------------------------------------------- idempotency and cancel

async fn idempotency_and_cancel(db: &TestDb) {
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, fid) = sensor_and_flight(c, &sim, "s").await;
    let send = |key: &str, body: Value| {
        let c = c.clone();
        let key = key.to_string();
        let fid = fid.clone();
        async move {
            c.request(
                Method::POST,
                &format!("/v1/flights/{fid}/jobs"),
                &[
                    ("content-type", "application/json".into()),
                    ("idempotency-key", key),
                ],
                Body::from(body.to_string()),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"))
        }
    };
    let body = json!({ "type": "georeference", "params": { "format": "laz" } });
    let first = send("nightly-2026-05-01", body.clone()).await;
    assert_eq!(first.status, 201, "{}", first.text());
    let second = send("nightly-2026-05-01", body.clone()).await;
    assert_eq!(second.status, 200, "{}", second.text());
    assert_eq!(first.json()["id"], second.json()["id"]);
    let other = send("nightly-2026-05-02", body.clone()).await;
    assert_eq!(other.status, 201);
    assert_ne!(other.json()["id"], first.json()["id"]);
    let clash = send("nightly-2026-05-01", json!({ "type": "report" })).await;
    assert_eq!(clash.status, 422, "{}", clash.text());
    // bad parameters are refused before queueing, naming the field
    let r = c
        .post(
            &format!("/v1/flights/{fid}/jobs"),
            &json!({ "type": "georeference", "params": { "format": "tiff" } }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422);
    assert!(
        r.json()["detail"].as_str().unwrap_or("").contains("format"),
        "{}",
        r.text()
    );
    let r = c
        .post(
            &format!("/v1/flights/{fid}/jobs"),
            &json!({ "type": "georeference", "params": { "calibration_version": 9 } }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 422);

    // a queued job is canceled at once; canceling again is a conflict; retry queues it again
    let id = first.json()["id"].as_str().unwrap_or_default().to_string();
    let r = ok(
        c.post(&format!("/v1/jobs/{id}/cancel"), &json!({})).await,
        202,
        "cancel",
    );
    assert_eq!(r["state"], "canceled");
    let r = c
        .post(&format!("/v1/jobs/{id}/cancel"), &json!({}))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 409);
    let r = ok(
        c.post(&format!("/v1/jobs/{id}/retry"), &json!({})).await,
        202,
        "retry",
    );
    assert_eq!(r["state"], "queued");

    // a running job stops at its next chunk. The job is held on a worker process as it first
    // reports progress (`LIDARMILL_FAULTS` hold), canceled while it is held, and let go after
    // the worker's heartbeats (at most 1 s apart) had time to see the cancel: it must end
    // canceled, whatever the speed of the machine
    let other_id = other.json()["id"].as_str().unwrap_or_default().to_string();
    let _ = ok(
        c.post(&format!("/v1/jobs/{id}/cancel"), &json!({})).await,
        202,
        "cancel again",
    );
    let go = db.data.join("hold-georeferencing");
    let mut reached = go.as_os_str().to_owned();
    reached.push(".reached");
    let reached = PathBuf::from(reached);
    let mut worker = lidarmill_worker_with_faults(
        db,
        5.0,
        &format!("stage:georeferencing=hold:{}", go.display()),
    );
    let t0 = Instant::now();
    while !reached.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the job never reached its first stage"
        );
        assert!(
            worker.try_wait().ok().flatten().is_none(),
            "the worker exited"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let j = ok(c.get(&format!("/v1/jobs/{other_id}")).await, 200, "job");
    assert_eq!(j["state"], "running", "{j}");
    let r = ok(
        c.post(&format!("/v1/jobs/{other_id}/cancel"), &json!({}))
            .await,
        202,
        "cancel running",
    );
    assert_eq!(r["cancel_requested"], true, "{r}");
    assert_eq!(r["state"], "running", "{r}");
    tokio::time::sleep(Duration::from_millis(2500)).await;
    std::fs::write(&go, b"").unwrap_or_else(|e| panic!("{e}"));
    let j = wait_job(c, &other_id, Duration::from_secs(120)).await;
    assert_eq!(
        j["state"], "canceled",
        "the cancel of a running job lands: {j}"
    );
    let arts = ok(
        c.get(&format!("/v1/jobs/{other_id}/artifacts")).await,
        200,
        "artifacts",
    );
    assert_eq!(
        arts["items"].as_array().map(Vec::len),
        Some(0),
        "a canceled job leaves no artifacts"
    );
    let _ = worker.kill();
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    idempotency_keys_return_the_same_job_and_jobs_cancel_on_sqlite,
    idempotency_keys_return_the_same_job_and_jobs_cancel_on_postgres,
    idempotency_and_cancel
);

// ---------------------------------------------------------------- worker processes

/// A `lidarmill worker` process with one job slot on the test's database.
/// A `lidarmill worker` process, killed when dropped, so that a test that fails does not
/// leave it running.
pub struct WorkerProcess(std::process::Child);

impl std::ops::Deref for WorkerProcess {
    type Target = std::process::Child;
    fn deref(&self) -> &std::process::Child {
        &self.0
    }
}

impl std::ops::DerefMut for WorkerProcess {
    fn deref_mut(&mut self) -> &mut std::process::Child {
        &mut self.0
    }
}

impl Drop for WorkerProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn lidarmill_worker(db: &TestDb, lease_secs: f64) -> WorkerProcess {
    lidarmill_worker_with_faults(db, lease_secs, "")
}

/// A `lidarmill worker` process whose fault points are armed by `faults`
/// (`LIDARMILL_FAULTS`, see `lidarmill::faults`).
pub fn lidarmill_worker_with_faults(db: &TestDb, lease_secs: f64, faults: &str) -> WorkerProcess {
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .env(lidarmill::faults::ENV, faults)
        .args(["worker", "--database", &db.url, "--data"])
        .arg(&db.data)
        .args(db.storage_args())
        .envs(db.storage_env())
        .args(["--workers", "1", "--lease-secs", &lease_secs.to_string()])
        // the tests' callback receivers are on loopback; a delivery a killed worker claimed
        // goes to another after 11 s
        .args(["--callback-allow-private", "--callback-lease-secs", "11"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("starting the worker: {e}"));
    WorkerProcess(child)
}

fn artifact_sha(store_arts: &Value, suffix: &str) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = store_arts["items"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or(&[])
        .iter()
        .filter(|a| a["name"].as_str().is_some_and(|n| n.ends_with(suffix)))
        .map(|a| {
            (
                a["name"].as_str().unwrap_or("").to_string(),
                a["sha256"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect();
    v.sort();
    v
}

async fn killed_worker(db: &TestDb) {
    // the API alone; the work is done by separate processes
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, fid) = sensor_and_flight(c, &sim, "s").await;
    let clean = queue(c, &fid, json!({ "type": "georeference" })).await;
    let clean_id = clean["id"].as_str().unwrap_or_default().to_string();
    let mut w = lidarmill_worker(db, 2.0);
    let done = wait_job(c, &clean_id, Duration::from_secs(120)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let clean_arts = artifact_sha(
        &ok(
            c.get(&format!("/v1/jobs/{clean_id}/artifacts")).await,
            200,
            "a",
        ),
        ".las",
    );
    assert!(!clean_arts.is_empty());

    // the same job again, its worker killed (SIGKILL) in the middle of its third line: the
    // kill falls within the job, not in a race with its end
    w.kill().unwrap_or_else(|e| panic!("{e}"));
    let _ = w.wait();
    let job = queue(c, &fid, json!({ "type": "georeference" })).await;
    let job_id = job["id"].as_str().unwrap_or_default().to_string();
    let mut w = lidarmill_worker_with_faults(db, 2.0, "stage:georeferencing=kill@3");
    let t0 = Instant::now();
    while w.try_wait().ok().flatten().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the worker was never killed"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let j = ok(c.get(&format!("/v1/jobs/{job_id}")).await, 200, "job");
    if j["state"] == "running" {
        // a new worker claims it when the dead one's lease expires
        let mut w2 = lidarmill_worker(db, 2.0);
        let done = wait_job(c, &job_id, Duration::from_secs(120)).await;
        let _ = w2.kill();
        let _ = w2.wait();
        assert_eq!(done["state"], "succeeded", "{done}");
        // the kill fell on the job's split or on one of its lines: that attempt alone never
        // ended, the job ended once, and every line once
        let attempts = svc
            .store
            .job_attempts(&job_id)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let lines = svc
            .store
            .task_attempts(&job_id)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(done["attempts"], attempts.len(), "{done}");
        let unended = attempts.iter().filter(|a| a.outcome.is_none()).count()
            + lines.iter().filter(|a| a.outcome.is_none()).count();
        assert_eq!(
            unended, 1,
            "the killed attempt never ended: {attempts:?} {lines:?}"
        );
        assert_eq!(
            attempts.last().and_then(|a| a.outcome.as_deref()),
            Some("succeeded")
        );
        let tasks = svc
            .store
            .tasks(&job_id)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        for t in &tasks {
            let ended: Vec<_> = lines
                .iter()
                .filter(|a| a.line == t.line && a.outcome.is_some())
                .collect();
            assert_eq!(ended.len(), 1, "line {}: {lines:?}", t.line + 1);
        }
        let arts = artifact_sha(
            &ok(
                c.get(&format!("/v1/jobs/{job_id}/artifacts")).await,
                200,
                "a",
            ),
            ".las",
        );
        assert_eq!(
            arts, clean_arts,
            "the rerun's point clouds are the clean run's, byte for byte"
        );
        // nothing of the killed attempt is left behind but its scratch folder, removed on retry
        let listed: Vec<_> = svc
            .store
            .artifacts(&job_id)
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .into_iter()
            .map(|a| a.path)
            .collect();
        let leftovers: Vec<_> = stored_keys(&svc.store, &format!("artifacts/{job_id}"))
            .await
            .into_iter()
            .filter(|p| !listed.contains(p))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    } else {
        panic!(
            "the job finished before the kill ({}): make the flight larger",
            j["state"]
        );
    }
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_worker_killed_mid_job_loses_nothing_and_the_rerun_matches_a_clean_run_on_sqlite,
    a_worker_killed_mid_job_loses_nothing_and_the_rerun_matches_a_clean_run_on_postgres,
    killed_worker
);

/// Two worker processes on one PostgreSQL never run the same job twice.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_worker_processes_on_postgres_never_run_the_same_job_twice() {
    let Some(db) = TestDb::postgres("two_workers").await else {
        return;
    };
    let svc = service(&db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, fid) = sensor_and_flight(c, &sim, "s").await;
    let mut ids = Vec::new();
    for _ in 0..12 {
        let j = queue(
            c,
            &fid,
            json!({ "type": "georeference", "params": { "format": "laz" } }),
        )
        .await;
        ids.push(j["id"].as_str().unwrap_or_default().to_string());
    }
    let mut w1 = lidarmill_worker(&db, 10.0);
    let mut w2 = lidarmill_worker(&db, 10.0);
    for id in &ids {
        let j = wait_job(c, id, Duration::from_secs(300)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    let _ = (w1.kill(), w2.kill());
    let _ = (w1.wait(), w2.wait());
    let mut workers = std::collections::HashSet::new();
    for id in &ids {
        let attempts = svc
            .store
            .job_attempts(id)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            attempts.len(),
            1,
            "job {id} ran {} times: {attempts:?}",
            attempts.len()
        );
        workers.insert(
            attempts[0]
                .worker
                .split('#')
                .next()
                .unwrap_or("")
                .to_string(),
        );
    }
    assert_eq!(workers.len(), 2, "both processes took jobs: {workers:?}");
    svc.running.shutdown().await;
    svc.store.close().await;
    db.drop_db().await;
}
