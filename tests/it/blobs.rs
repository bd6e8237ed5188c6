//! Storage by key in a local folder and in a real S3-compatible server: moto in server mode
//! (`tests/s3/requirements.txt`, installed from PyPI into a venv under the target folder the
//! first time, or the `moto_server` that `LIDARMILL_TEST_MOTO` names), with request
//! authentication on, so that a request whose SigV4 signature is wrong is refused as AWS
//! refuses it. Each test starts its own server on a free port.

use lidarmill::blobs::sigv4::{self, Credentials};
use lidarmill::blobs::{BlobError, Storage, s3};
use sha2::{Digest, Sha256};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The `moto_server` to run: `LIDARMILL_TEST_MOTO`, or the venv's, made if missing.
fn moto_server() -> PathBuf {
    static MADE: Mutex<()> = Mutex::new(());
    if let Ok(p) = std::env::var("LIDARMILL_TEST_MOTO") {
        return PathBuf::from(p);
    }
    let _guard = MADE.lock().unwrap_or_else(|e| e.into_inner());
    let venv = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("s3-venv");
    let bin = venv.join("bin/moto_server");
    let req = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/s3/requirements.txt");
    let stamp = venv.join(".requirements");
    let wanted = std::fs::read_to_string(&req).unwrap_or_else(|e| panic!("{}: {e}", req.display()));
    if bin.exists() && std::fs::read_to_string(&stamp).ok().as_deref() == Some(wanted.as_str()) {
        return bin;
    }
    let _ = std::fs::remove_dir_all(&venv);
    let run = |cmd: &mut Command| {
        let o = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
        assert!(
            o.status.success(),
            "{cmd:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    run(Command::new("python3").args(["-m", "venv"]).arg(&venv));
    run(Command::new(venv.join("bin/pip"))
        .args(["install", "--quiet", "--disable-pip-version-check", "-r"])
        .arg(&req));
    std::fs::write(&stamp, wanted).unwrap_or_else(|e| panic!("{}: {e}", stamp.display()));
    bin
}

/// A moto server with authentication on, an IAM user allowed `s3:*`, and that user's key.
pub(crate) struct S3Server {
    /// `None` for the shared server, which ends with the test process.
    child: Option<Child>,
    pub(crate) endpoint: String,
    pub(crate) credentials: Credentials,
}

impl Drop for S3Server {
    fn drop(&mut self) {
        if let Some(child) = &mut self.child {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Starts `cmd` from a thread that waits for it as long as it runs, with a parent-death
/// signal: the server ends when the test process does, even though no one drops it.
fn spawn_lifelong(mut cmd: Command) {
    use std::os::unix::process::CommandExt;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        // SAFETY: prctl is async-signal-safe and touches no memory of the parent
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        match cmd.spawn() {
            Ok(mut child) => {
                let _ = tx.send(Ok(()));
                let _ = child.wait();
            }
            Err(e) => {
                let _ = tx.send(Err(e));
            }
        }
    });
    match rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => panic!("starting moto: {e}"),
        Err(e) => panic!("starting moto: {e}"),
    }
}

/// The text of the first `<name>` element.
fn tag(xml: &str, name: &str) -> String {
    let open = format!("<{name}>");
    let start = xml
        .find(&open)
        .unwrap_or_else(|| panic!("no {name} in {xml}"))
        + open.len();
    let end = xml[start..]
        .find(&format!("</{name}>"))
        .unwrap_or_else(|| panic!("no {name} in {xml}"))
        + start;
    xml[start..end].to_string()
}

impl S3Server {
    async fn start() -> S3Server {
        S3Server::start_on(None, "127.0.0.1").await
    }

    /// One server for every test of this process that wants a bucket of its own (the
    /// service tests on PostgreSQL, [`crate::service::TestDb`]), started on first use.
    pub(crate) async fn shared() -> &'static S3Server {
        static SHARED: tokio::sync::OnceCell<S3Server> = tokio::sync::OnceCell::const_new();
        SHARED
            .get_or_init(|| S3Server::launch(None, "127.0.0.1", true))
            .await
    }

    /// The server in the network namespace `netns` (when given), listening on `host`.
    pub(crate) async fn start_on(netns: Option<&str>, host: &str) -> S3Server {
        S3Server::launch(netns, host, false).await
    }

    async fn launch(netns: Option<&str>, host: &str, lifelong: bool) -> S3Server {
        let bin = moto_server();
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .unwrap_or_else(|e| panic!("{e}"))
            .port();
        let mut cmd = match netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(&bin);
                c
            }
            None => Command::new(&bin),
        };
        // the first three requests (the IAM setup below) go unchecked, every later one must
        // be signed by a key the server knows, for an action its policy allows
        cmd.args(["-H", host, "-p", &port.to_string()])
            .env("INITIAL_NO_AUTH_ACTION_COUNT", "3")
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        let child = if lifelong {
            spawn_lifelong(cmd);
            None
        } else {
            Some(
                cmd.spawn()
                    .unwrap_or_else(|e| panic!("{}: {e}", bin.display())),
            )
        };
        let endpoint = format!("http://{host}:{port}");
        let mut server = S3Server {
            child,
            endpoint,
            credentials: Credentials {
                access_key_id: String::new(),
                secret_access_key: String::new(),
            },
        };
        let t0 = Instant::now();
        while std::net::TcpStream::connect((host, port)).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "moto did not listen on {port}"
            );
            if let Some(Ok(Some(status))) = server.child.as_mut().map(|c| c.try_wait()) {
                panic!("moto ended: {status}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let setup = Credentials {
            access_key_id: "AKIASETUP".into(),
            secret_access_key: "setup".into(),
        };
        server
            .iam(&setup, "Action=CreateUser&UserName=lidarmill")
            .await;
        let policy = concat!(
            r#"{"Version":"2012-10-17","Statement":"#,
            r#"[{"Effect":"Allow","Action":"s3:*","Resource":"*"}]}"#
        );
        let form: String = form_urlencoded::Serializer::new(String::new())
            .append_pair("Action", "PutUserPolicy")
            .append_pair("UserName", "lidarmill")
            .append_pair("PolicyName", "s3")
            .append_pair("PolicyDocument", policy)
            .finish();
        server.iam(&setup, &form).await;
        let key = server
            .iam(&setup, "Action=CreateAccessKey&UserName=lidarmill")
            .await;
        server.credentials = Credentials {
            access_key_id: tag(&key, "AccessKeyId"),
            secret_access_key: tag(&key, "SecretAccessKey"),
        };
        server
    }

    /// An IAM query-API call (signed for `iam`, so that the server routes it there).
    async fn iam(&self, creds: &Credentials, form: &str) -> String {
        let body = format!("{form}&Version=2010-05-08");
        let payload = lidarmill::store::hex(&Sha256::digest(body.as_bytes()));
        let date = sigv4::amz_date(lidarmill::store::now_ms());
        let host = self.endpoint.trim_start_matches("http://").to_string();
        let headers = vec![
            ("host".to_string(), host),
            (
                "content-type".to_string(),
                "application/x-www-form-urlencoded".to_string(),
            ),
            ("x-amz-content-sha256".to_string(), payload.clone()),
            ("x-amz-date".to_string(), date.clone()),
        ];
        let auth = sigv4::authorization(
            creds,
            &sigv4::Request {
                method: "POST",
                path: "/",
                query: &[],
                headers: &headers,
                payload_sha256: &payload,
            },
            &date,
            "us-east-1",
            "iam",
        );
        let client =
            lidarmill::client::Client::new(&self.endpoint, None).unwrap_or_else(|e| panic!("{e}"));
        let mut extra: Vec<(&str, String)> = headers[1..]
            .iter()
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect();
        extra.push(("authorization", auth));
        let r = client
            .request(
                axum::http::Method::POST,
                "/",
                &extra,
                axum::body::Body::from(body),
            )
            .await
            .unwrap_or_else(|e| panic!("IAM {form}: {e}"));
        let text = String::from_utf8_lossy(&r.body).to_string();
        assert_eq!(r.status, 200, "IAM {form}: {text}");
        text
    }

    fn config(&self, bucket: &str, prefix: &str) -> s3::S3Config {
        s3::S3Config {
            bucket: bucket.into(),
            prefix: prefix.into(),
            endpoint: Some(self.endpoint.clone()),
            region: "us-east-1".into(),
            credentials: self.credentials.clone(),
            session_token: None,
        }
    }

    pub(crate) async fn storage(&self, bucket: &str, prefix: &str) -> Storage {
        let b = s3::Bucket::new(self.config(bucket, prefix)).unwrap_or_else(|e| panic!("{e}"));
        b.create_bucket().await.unwrap_or_else(|e| panic!("{e}"));
        Storage::S3(Box::new(b))
    }
}

fn sha(bytes: &[u8]) -> String {
    lidarmill::store::hex(&Sha256::digest(bytes))
}

/// Bytes that differ at every offset, so that a range read from the wrong place shows.
fn pattern(len: usize, seed: u64) -> Vec<u8> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 56) as u8
        })
        .collect()
}

/// The same sequence on a storage: objects written whole, read back whole and by ranges
/// (across a multipart upload's part boundaries too), listed, downloaded, and deleted.
async fn round_trip(storage: &Storage, scratch: &std::path::Path) {
    let small = pattern(1000, 1);
    let info = storage
        .put_bytes("flights/f1/notes.txt", small.clone().into())
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(info.bytes, 1000);
    let head = storage
        .head("flights/f1/notes.txt")
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("no object"));
    assert_eq!(head.bytes, 1000);
    assert_eq!(
        storage
            .read_range("flights/f1/notes.txt", 100, 50)
            .await
            .unwrap_or_else(|e| panic!("{e}")),
        small[100..150]
    );

    // a key with a space, a plus, a percent sign and non-ASCII letters: signed as encoded
    let odd = "flights/f1/strip 1+2 100% Höhe.las";
    storage
        .put_bytes(odd, small[..10].to_vec().into())
        .await
        .unwrap_or_else(|e| panic!("{odd}: {e}"));
    assert_eq!(
        storage
            .read_range(odd, 0, 10)
            .await
            .unwrap_or_else(|e| panic!("{e}")),
        small[..10]
    );

    // more than two parts of a multipart upload, the last one short
    let big_len = 2 * s3::PART_BYTES + 12345;
    let big = pattern(big_len, 2);
    let file = scratch.join("big.bin");
    std::fs::write(&file, &big).unwrap_or_else(|e| panic!("{e}"));
    let info = storage
        .put_file("flights/f1/big.bin", &file)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(info.bytes, big_len as u64);
    let whole = storage
        .read_range("flights/f1/big.bin", 0, big_len as u64)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(sha(&whole), sha(&big));
    let across = s3::PART_BYTES as u64 - 7;
    assert_eq!(
        storage
            .read_range("flights/f1/big.bin", across, 20)
            .await
            .unwrap_or_else(|e| panic!("{e}")),
        big[across as usize..across as usize + 20]
    );
    let copy = scratch.join("copy.bin");
    let n = storage
        .download("flights/f1/big.bin", &copy)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(n, big_len as u64);
    assert_eq!(
        sha(&std::fs::read(&copy).unwrap_or_else(|e| panic!("{e}"))),
        sha(&big)
    );

    // a range past the end is an error that names the object, not short data
    let past = storage.read_range("flights/f1/notes.txt", 990, 20).await;
    let text = past.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(text.contains("notes.txt"), "{text}");

    // listing: under the prefix only, in key order, with sizes
    storage
        .put_bytes("flights/f10/other", vec![1u8; 3].into())
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let listed = storage
        .list("flights/f1")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let keys: Vec<(&str, u64)> = listed.iter().map(|o| (o.key.as_str(), o.bytes)).collect();
    assert_eq!(
        keys,
        vec![
            ("flights/f1/big.bin", big_len as u64),
            ("flights/f1/notes.txt", 1000),
            (odd, 10),
        ]
    );

    // a missing object: head says none, a read fails naming it, a delete is no error
    assert_eq!(
        storage
            .head("flights/f1/none")
            .await
            .unwrap_or_else(|e| panic!("{e}")),
        None
    );
    let missing = storage.read_range("flights/f1/none", 0, 1).await;
    let text = missing.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(text.contains("flights/f1/none"), "{text}");
    storage
        .delete("flights/f1/none")
        .await
        .unwrap_or_else(|e| panic!("{e}"));

    storage
        .delete("flights/f1/notes.txt")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        storage
            .head("flights/f1/notes.txt")
            .await
            .unwrap_or_else(|e| panic!("{e}")),
        None
    );
    assert_eq!(
        storage
            .delete_prefix("flights/f1")
            .await
            .unwrap_or_else(|e| panic!("{e}")),
        2
    );
    assert!(
        storage
            .list("flights/f1")
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .is_empty()
    );
    // the neighbour whose name shares the prefix's letters is untouched
    assert_eq!(
        storage
            .list("flights/f10")
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .len(),
        1
    );
    // keys that would leave the storage are refused before any request
    assert!(matches!(
        storage.put_bytes("../escape", vec![0u8].into()).await,
        Err(BlobError::Key { .. })
    ));
}

#[tokio::test]
async fn objects_round_trip_in_a_folder_and_in_an_s3_bucket() {
    let dir = crate::temp_dir("blobs-round-trip");
    let local = Storage::Local(dir.join("store"));
    round_trip(&local, &dir).await;

    let server = S3Server::start().await;
    round_trip(&server.storage("lidarmill-test", "").await, &dir).await;
    // under a prefix: the keys come back without it
    let prefixed = server.storage("lidarmill-prefixed", "org/prod").await;
    round_trip(&prefixed, &dir).await;
}

/// A key the server does not know, a wrong secret, and a bucket that does not exist: each
/// refused with S3's own reason and the object's `s3://` location.
#[tokio::test]
async fn requests_the_server_refuses_fail_with_its_reason_and_the_location() {
    let server = S3Server::start().await;
    let good = server.storage("lidarmill-refusals", "p").await;
    good.put_bytes("a", vec![1u8; 4].into())
        .await
        .unwrap_or_else(|e| panic!("{e}"));

    let mut wrong = server.config("lidarmill-refusals", "p");
    wrong.credentials.secret_access_key.push('x');
    let wrong = Storage::S3(Box::new(
        s3::Bucket::new(wrong).unwrap_or_else(|e| panic!("{e}")),
    ));
    let text = wrong
        .put_bytes("a", vec![2u8; 4].into())
        .await
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        text.contains("SignatureDoesNotMatch") && text.contains("s3://lidarmill-refusals/p/a"),
        "{text}"
    );
    // the object is what the good key wrote
    assert_eq!(
        good.read_range("a", 0, 4)
            .await
            .unwrap_or_else(|e| panic!("{e}")),
        vec![1u8; 4]
    );

    let mut unknown = server.config("lidarmill-refusals", "p");
    unknown.credentials.access_key_id = "AKIANOBODY".into();
    let unknown = Storage::S3(Box::new(
        s3::Bucket::new(unknown).unwrap_or_else(|e| panic!("{e}")),
    ));
    let text = unknown
        .head("a")
        .await
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(text.contains("403"), "{text}");

    let absent = Storage::S3(Box::new(
        s3::Bucket::new(server.config("lidarmill-no-such-bucket", ""))
            .unwrap_or_else(|e| panic!("{e}")),
    ));
    let text = absent
        .put_bytes("x", vec![0u8].into())
        .await
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        text.contains("NoSuchBucket") && text.contains("s3://lidarmill-no-such-bucket/x"),
        "{text}"
    );
}

/// A service that ran one georeference job, and what the job gave.
struct Georeferenced {
    running: lidarmill::service::Running,
    client: lidarmill::client::Client,
    flight_id: String,
    job_id: String,
    /// The LAS artifact's name and bytes as downloaded.
    las_name: String,
    las: Vec<u8>,
}

/// A service on `store` with one worker, and a georeference job of the simulated UAV flight
/// run to its end.
async fn georeference_through(
    store: lidarmill::store::Store,
    sim: &crate::service::SimFlight,
) -> Georeferenced {
    use crate::service::{client_for, ok, queue, sensor_and_flight, test_workers, wait_job};
    let callbacks = lidarmill::jobs::callbacks::CallbackPolicy::default();
    let running =
        lidarmill::service::start(store.clone(), "127.0.0.1:0", test_workers(1), callbacks)
            .await
            .unwrap_or_else(|e| panic!("starting the service: {e}"));
    let c = client_for(&store, &running, "survey-co").await;
    let (_sensor, fid) = sensor_and_flight(&c, sim, "s").await;
    let job = queue(&c, &fid, serde_json::json!({ "type": "georeference" })).await;
    let job_id = job["id"].as_str().unwrap_or_default().to_string();
    let done = wait_job(&c, &job_id, Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let arts = ok(
        c.get(&format!("/v1/jobs/{job_id}/artifacts")).await,
        200,
        "artifacts",
    );
    let las = arts["items"]
        .as_array()
        .and_then(|a| {
            a.iter()
                .find(|a| a["name"].as_str().is_some_and(|n| n.ends_with(".las")))
        })
        .cloned()
        .unwrap_or_else(|| panic!("no LAS in {arts}"));
    let name = las["name"].as_str().unwrap_or_default().to_string();
    let whole = c
        .get(&format!("/v1/jobs/{job_id}/artifacts/{name}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(whole.status, 200);
    assert_eq!(sha(&whole.body), las["sha256"].as_str().unwrap_or(""));
    Georeferenced {
        running,
        client: c,
        flight_id: fid,
        job_id,
        las_name: name,
        las: whole.body,
    }
}

/// The service with its artifacts in a bucket (`--storage s3://...`): a georeference job puts
/// them there, not in the data folder; they download whole and by range, byte for byte those
/// of the same job with the artifacts in the data folder; deleting the flight deletes them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_s_artifacts_live_in_the_bucket_and_serve_as_from_the_folder() {
    use crate::service::TestDb;
    let dir = crate::temp_dir("blobs-service");
    let sim = crate::service::simulate_uav(&dir.join("sim"));

    // the reference: artifacts in the data folder
    let local = TestDb::sqlite("blobs-local").await;
    let reference = georeference_through(local.store().await, &sim).await;
    reference.running.shutdown().await;
    let reference = reference.las;
    local.drop_db().await;

    let server = S3Server::start().await;
    let bucket = server.storage("lidarmill-artifacts", "prod").await;
    let db = TestDb::sqlite("blobs-s3").await;
    let store = db.store().await.with_storage(bucket.clone());
    let Georeferenced {
        running,
        client: c,
        flight_id: fid,
        job_id,
        las_name: name,
        las: body,
    } = georeference_through(store, &sim).await;
    assert_eq!(
        sha(&body),
        sha(&reference),
        "the same bytes as from the folder"
    );
    let objects = bucket
        .list(&format!("artifacts/{job_id}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        objects.iter().any(|o| o.key.ends_with(".las")) && objects.len() >= 2,
        "{objects:?}"
    );
    assert!(
        !db.data.join("artifacts").exists(),
        "nothing under the data folder's artifacts/"
    );
    let part = c
        .request(
            axum::http::Method::GET,
            &format!("/v1/jobs/{job_id}/artifacts/{name}"),
            &[("range", "bytes=100-227".into())],
            axum::body::Body::empty(),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(part.status, 206);
    assert_eq!(part.body, body[100..228]);

    let del = c
        .delete(&format!("/v1/flights/{fid}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(del.status, 204, "{}", String::from_utf8_lossy(&del.body));
    let left = bucket
        .list(&format!("artifacts/{job_id}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(left.is_empty(), "{left:?}");
    running.shutdown().await;
    db.drop_db().await;
}

/// `serve --storage s3://...` checks the bucket at its start: a bucket that does not exist
/// stops it with S3's reason and the location, before it takes any request; an existing one
/// lets it serve.
#[tokio::test]
async fn serve_with_a_bucket_that_does_not_answer_stops_at_its_start_naming_it() {
    let server = S3Server::start().await;
    let _ = server.storage("lidarmill-present", "").await;
    let dir = crate::temp_dir("blobs-serve-check");
    let serve = |storage: &str| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_lidarmill"));
        cmd.args([
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--workers",
            "1",
            "--storage",
            storage,
        ])
        .arg("--data")
        .arg(&dir)
        .env("LIDARMILL_S3_ENDPOINT", &server.endpoint)
        .env("AWS_ACCESS_KEY_ID", &server.credentials.access_key_id)
        .env(
            "AWS_SECRET_ACCESS_KEY",
            &server.credentials.secret_access_key,
        )
        .env_remove("AWS_ENDPOINT_URL");
        cmd
    };
    let o = serve("s3://lidarmill-absent/prod")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("NoSuchBucket") && err.contains("s3://lidarmill-absent/prod"),
        "{err}"
    );
    assert!(!err.contains("serving http://"), "{err}");

    let mut ok =
        crate::service_ops::spawn_logged(&mut serve("s3://lidarmill-present/prod"), "serve");
    let base = ok.serving_url().await;
    assert!(base.starts_with("http://127.0.0.1:"), "{base}");
}
