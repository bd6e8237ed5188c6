//! Job callbacks over https and where they may go, over real HTTP on loopback: a receiver
//! behind TLS with a certificate of a test CA given as an extra root gets the signed body; one
//! whose certificate chains to another CA gets nothing and the delivery is retried; a 3xx is
//! not followed; callback URLs at loopback, private, link-local and metadata addresses, or at a
//! name resolving to loopback, are refused at job creation without `allow_private`.

use crate::service::{Svc, TestDb, client_for, create_flight, ok, on_both_databases, test_workers};
use axum::body::Bytes;
use axum::http::{HeaderMap, StatusCode};
use axum::response::IntoResponse;
use lidarmill::client::Client;
use lidarmill::jobs::callbacks::{CallbackPolicy, backoff_ms, signature};
use lidarmill::store::{OutboxItem, Store};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair};
use rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer};
use serde_json::{Value, json};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;

const POLL: Duration = Duration::from_millis(20);

// ---------------------------------------------------------------- certificates

/// A self-signed test CA.
fn test_ca(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap_or_else(|e| panic!("{e}"));
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name.push(DnType::CommonName, name);
    p.key_usages = vec![
        rcgen::KeyUsagePurpose::KeyCertSign,
        rcgen::KeyUsagePurpose::DigitalSignature,
    ];
    let key = KeyPair::generate().unwrap_or_else(|e| panic!("{e}"));
    CertifiedIssuer::self_signed(p, key).unwrap_or_else(|e| panic!("{e}"))
}

/// A server certificate for `localhost` and 127.0.0.1 issued by `ca`, with its key.
fn server_cert(
    ca: &CertifiedIssuer<'static, KeyPair>,
) -> (CertificateDer<'static>, PrivateKeyDer<'static>) {
    let key = KeyPair::generate().unwrap_or_else(|e| panic!("{e}"));
    let p = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()])
        .unwrap_or_else(|e| panic!("{e}"));
    let cert = p.signed_by(&key, ca).unwrap_or_else(|e| panic!("{e}"));
    (
        cert.der().clone(),
        PrivatePkcs8KeyDer::from(key.serialize_der()).into(),
    )
}

// ---------------------------------------------------------------- receivers

/// One POST a receiver got.
pub(crate) struct Delivery {
    pub(crate) path: String,
    pub(crate) headers: HeaderMap,
    pub(crate) body: Bytes,
}

/// A TCP listener whose connections are TLS with one certificate; counts the handshakes
/// tried and those that failed (a client that refused the certificate).
struct TlsListener {
    tcp: TcpListener,
    acceptor: tokio_rustls::TlsAcceptor,
    handshakes: Arc<AtomicUsize>,
    failed: Arc<AtomicUsize>,
}

impl axum::serve::Listener for TlsListener {
    type Io = tokio_rustls::server::TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        loop {
            let Ok((tcp, addr)) = self.tcp.accept().await else {
                continue;
            };
            self.handshakes.fetch_add(1, Ordering::SeqCst);
            match self.acceptor.accept(tcp).await {
                Ok(tls) => return (tls, addr),
                Err(_) => {
                    self.failed.fetch_add(1, Ordering::SeqCst);
                }
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.tcp.local_addr()
    }
}

pub(crate) struct Receiver {
    pub(crate) port: u16,
    pub(crate) deliveries: mpsc::UnboundedReceiver<Delivery>,
    handshakes: Arc<AtomicUsize>,
    failed: Arc<AtomicUsize>,
}

/// Routes that record every POST; `/redirect` answers 307 to `redirect_to`, others 200.
fn recording_app(tx: mpsc::UnboundedSender<Delivery>, redirect_to: String) -> axum::Router {
    let hook = move |uri: axum::http::Uri, headers: HeaderMap, body: Bytes| {
        let (tx, redirect_to) = (tx.clone(), redirect_to.clone());
        async move {
            let path = uri.path().to_string();
            let redirect = path == "/redirect";
            let _ = tx.send(Delivery {
                path,
                headers,
                body,
            });
            if redirect {
                (
                    StatusCode::TEMPORARY_REDIRECT,
                    [(axum::http::header::LOCATION, redirect_to)],
                )
                    .into_response()
            } else {
                StatusCode::OK.into_response()
            }
        }
    };
    axum::Router::new().fallback(axum::routing::post(hook))
}

/// An https receiver on loopback with `cert`.
async fn tls_receiver(cert: (CertificateDer<'static>, PrivateKeyDer<'static>)) -> Receiver {
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .unwrap_or_else(|e| panic!("{e}"))
        .with_no_client_auth()
        .with_single_cert(vec![cert.0], cert.1)
        .unwrap_or_else(|e| panic!("{e}"));
    let tcp = TcpListener::bind("127.0.0.1:0")
        .await
        .unwrap_or_else(|e| panic!("binding the receiver: {e}"));
    let port = tcp.local_addr().unwrap_or_else(|e| panic!("{e}")).port();
    let (handshakes, failed) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let listener = TlsListener {
        tcp,
        acceptor: tokio_rustls::TlsAcceptor::from(Arc::new(config)),
        handshakes: handshakes.clone(),
        failed: failed.clone(),
    };
    let (tx, deliveries) = mpsc::unbounded_channel();
    let app = recording_app(tx, String::new());
    tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    Receiver {
        port,
        deliveries,
        handshakes,
        failed,
    }
}

/// A plain http receiver on loopback; `/redirect` answers 307 to `/target` of the same server.
pub(crate) async fn http_receiver() -> Receiver {
    let tcp = TcpListener::bind("127.0.0.1:0")
        .await
        .unwrap_or_else(|e| panic!("binding the receiver: {e}"));
    let port = tcp.local_addr().unwrap_or_else(|e| panic!("{e}")).port();
    let (tx, deliveries) = mpsc::unbounded_channel();
    let app = recording_app(tx, format!("http://127.0.0.1:{port}/target"));
    tokio::spawn(async move {
        let _ = axum::serve(tcp, app).await;
    });
    Receiver {
        port,
        deliveries,
        handshakes: Arc::new(AtomicUsize::new(0)),
        failed: Arc::new(AtomicUsize::new(0)),
    }
}

// ---------------------------------------------------------------- the service

pub(crate) async fn service_with(db: &TestDb, workers: usize, policy: CallbackPolicy) -> Svc {
    let store = db.store().await;
    let running =
        lidarmill::service::start(store.clone(), "127.0.0.1:0", test_workers(workers), policy)
            .await
            .unwrap_or_else(|e| panic!("starting the service: {e}"));
    let client = client_for(&store, &running, "survey-co").await;
    Svc {
        running,
        client,
        store,
    }
}

/// A flight without files: a job on it fails at once for want of its inputs, and its final
/// state is called back like any other.
async fn empty_flight(c: &Client) -> String {
    let s = lidarmill::sim::Scenario::builtin("uav-120").unwrap_or_else(|e| panic!("{e}"));
    let config = lidarmill::pipeline::simulate::sensor_config(&s, &s.believed).to_json_pretty();
    let config: Value = serde_json::from_str(&config).unwrap_or_else(|e| panic!("{e}"));
    let sensor = ok(
        c.post("/v1/sensors", &json!({ "name": "s", "config": config }))
            .await,
        201,
        "create sensor",
    );
    let sid = sensor["id"].as_str().unwrap_or_default();
    create_flight(c, sid, "f", "2026-05-01T10:00:00Z").await
}

/// Queues a job with `callback_url` on an empty flight; its id once it has failed.
async fn failed_job_calling(c: &Client, fid: &str, url: &str) -> String {
    let job = ok(
        c.post(
            &format!("/v1/flights/{fid}/jobs"),
            &json!({ "type": "georeference", "callback_url": url }),
        )
        .await,
        201,
        "queue job",
    );
    let id = job["id"].as_str().unwrap_or_default().to_string();
    let done = crate::service::wait_job(c, &id, Duration::from_secs(60)).await;
    assert_eq!(done["state"], "failed", "{done}");
    id
}

/// The job's outbox row once `until` holds for it.
async fn outbox_row(
    store: &Store,
    job_id: &str,
    limit: Duration,
    until: impl Fn(&OutboxItem) -> bool,
) -> OutboxItem {
    let t0 = Instant::now();
    loop {
        let rows = store
            .outbox_for_job(job_id)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(rows.len() <= 1, "one callback per job: {rows:?}");
        if let Some(r) = rows.first()
            && until(r)
        {
            return r.clone();
        }
        assert!(t0.elapsed() < limit, "after {limit:?}: {rows:?}");
        tokio::time::sleep(POLL).await;
    }
}

fn header<'a>(d: &'a Delivery, name: &str) -> &'a str {
    d.headers
        .get(name)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_else(|| panic!("no {name} header in {:?}", d.headers))
}

/// `sha256=` and the hexadecimal HMAC-SHA256, with the hmac and sha2 crates directly.
fn hmac_sha256_header(secret: &str, body: &[u8]) -> String {
    use hmac::{KeyInit, Mac};
    let mut mac = hmac::Hmac::<sha2::Sha256>::new_from_slice(secret.as_bytes())
        .unwrap_or_else(|e| panic!("{e}"));
    mac.update(body);
    let hex: String = mac
        .finalize()
        .into_bytes()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    format!("sha256={hex}")
}

/// Loopback receivers allowed, `ca`'s certificate trusted through a PEM file as
/// `--callback-ca` gives it.
fn policy_trusting(db: &TestDb, ca: &CertifiedIssuer<'static, KeyPair>) -> CallbackPolicy {
    let pem = db.data.join("callback-ca.pem");
    std::fs::write(&pem, ca.pem()).unwrap_or_else(|e| panic!("{e}"));
    CallbackPolicy::new(true, Some(&pem)).unwrap_or_else(|e| panic!("{e}"))
}

// ---------------------------------------------------------------- https delivered

async fn https_delivered(db: &TestDb) {
    let ca = test_ca("lidarmill test CA");
    let mut rx = tls_receiver(server_cert(&ca)).await;
    let svc = service_with(db, 1, policy_trusting(db, &ca)).await;
    let c = &svc.client;
    let fid = empty_flight(c).await;
    let url = format!(
        "https://localhost:{}/hooks/lidarmill?org=survey-co",
        rx.port
    );
    let job_id = failed_job_calling(c, &fid, &url).await;

    let d = tokio::time::timeout(Duration::from_secs(30), rx.deliveries.recv())
        .await
        .unwrap_or_else(|_| panic!("no https delivery within 30 s"))
        .unwrap_or_else(|| panic!("the receiver stopped"));
    assert_eq!(d.path, "/hooks/lidarmill");
    let body: Value = serde_json::from_slice(&d.body).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(body["job_id"], job_id.as_str(), "{body}");
    assert_eq!(body["state"], "failed", "{body}");
    assert_eq!(body["flight_id"], fid.as_str(), "{body}");
    assert_eq!(header(&d, "content-type"), "application/json");
    assert_eq!(header(&d, "host"), format!("localhost:{}", rx.port));

    let org = ok(c.get("/v1/organisation").await, 200, "organisation");
    let secret = org["callback_secret"].as_str().unwrap_or_default();
    assert!(!secret.is_empty(), "{org}");
    let sig = header(&d, "x-lidarmill-signature");
    assert_eq!(sig, signature(secret, &d.body));
    assert_eq!(sig, hmac_sha256_header(secret, &d.body));

    let row = outbox_row(&svc.store, &job_id, Duration::from_secs(20), |r| {
        r.state != "pending"
    })
    .await;
    assert_eq!(row.state, "delivered", "{row:?}");
    assert_eq!(row.attempts, 1, "{row:?}");
    assert_eq!(row.id, header(&d, "x-lidarmill-delivery"));
    assert_eq!(rx.failed.load(Ordering::SeqCst), 0);
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    an_https_callback_is_delivered_signed_to_a_receiver_of_an_extra_root_on_sqlite,
    an_https_callback_is_delivered_signed_to_a_receiver_of_an_extra_root_on_postgres,
    https_delivered
);

// ---------------------------------------------------------------- untrusted certificate

async fn untrusted(db: &TestDb) {
    let trusted = test_ca("lidarmill test CA");
    let other = test_ca("some other CA");
    let mut rx = tls_receiver(server_cert(&other)).await;
    let svc = service_with(db, 1, policy_trusting(db, &trusted)).await;
    let c = &svc.client;
    let fid = empty_flight(c).await;
    let url = format!("https://localhost:{}/hooks/lidarmill", rx.port);
    let job_id = failed_job_calling(c, &fid, &url).await;

    // the first attempt and, after the first back-off, the retry both stop at the handshake
    let limit = Duration::from_millis(backoff_ms(0) as u64) + Duration::from_secs(30);
    let row = outbox_row(&svc.store, &job_id, limit, |r| r.attempts >= 2).await;
    assert_eq!(row.state, "pending", "retried, not given up: {row:?}");
    assert!(row.delivered_at.is_none(), "{row:?}");
    let error = row.last_error.clone().unwrap_or_default();
    assert!(
        error.contains("certificate") && error.contains("UnknownIssuer"),
        "{row:?}"
    );
    assert!(rx.failed.load(Ordering::SeqCst) >= 2, "handshakes refused");
    assert_eq!(
        rx.failed.load(Ordering::SeqCst),
        rx.handshakes.load(Ordering::SeqCst),
        "no handshake succeeded"
    );
    assert!(rx.deliveries.try_recv().is_err(), "nothing was delivered");
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_receiver_whose_certificate_is_not_trusted_gets_nothing_and_is_retried_on_sqlite,
    a_receiver_whose_certificate_is_not_trusted_gets_nothing_and_is_retried_on_postgres,
    untrusted
);

// ---------------------------------------------------------------- redirects

async fn redirect_not_followed(db: &TestDb) {
    let mut rx = http_receiver().await;
    let policy = CallbackPolicy {
        allow_private: true,
        ..CallbackPolicy::default()
    };
    let svc = service_with(db, 1, policy).await;
    let c = &svc.client;
    let fid = empty_flight(c).await;
    let url = format!("http://127.0.0.1:{}/redirect", rx.port);
    let job_id = failed_job_calling(c, &fid, &url).await;

    let row = outbox_row(&svc.store, &job_id, Duration::from_secs(30), |r| {
        r.attempts >= 1
    })
    .await;
    assert_eq!(row.state, "pending", "a 3xx is a failed attempt: {row:?}");
    let error = row.last_error.clone().unwrap_or_default();
    assert!(
        error.contains("307") && error.contains("redirect"),
        "{row:?}"
    );
    // the receiver saw the POST to /redirect, and nothing came to the Location
    let first = rx
        .deliveries
        .try_recv()
        .unwrap_or_else(|e| panic!("the redirecting route got nothing: {e}"));
    assert_eq!(first.path, "/redirect");
    tokio::time::sleep(Duration::from_millis(300)).await;
    while let Ok(d) = rx.deliveries.try_recv() {
        assert_eq!(d.path, "/redirect", "the redirect was followed");
    }
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_callback_answered_with_a_redirect_is_not_followed_on_sqlite,
    a_callback_answered_with_a_redirect_is_not_followed_on_postgres,
    redirect_not_followed
);

// ---------------------------------------------------------------- refused at creation

async fn refused_at_creation(db: &TestDb) {
    // the default policy: public addresses only; no workers, the queued job stays queued
    let svc = service_with(db, 0, CallbackPolicy::default()).await;
    let c = &svc.client;
    let fid = empty_flight(c).await;
    for (url, why) in [
        ("http://127.0.0.1:8080/hook", "loopback"),
        ("http://10.0.0.1/hook", "private"),
        ("http://169.254.169.254/latest/meta-data/", "metadata"),
        ("http://[::1]:8080/hook", "loopback"),
        ("https://localhost/hook", "loopback"),
        ("https://localhost:8443/hook", "localhost resolves to"),
        ("http://[::ffff:192.168.1.1]/hook", "private"),
        ("http://[fd00:ec2::254]/", "metadata"),
        ("http://0.0.0.0:8080/", "unspecified"),
        ("ftp://example.org/hook", "http"),
        ("https://user:pw@example.org/hook", "user information"),
    ] {
        let r = c
            .post(
                &format!("/v1/flights/{fid}/jobs"),
                &json!({ "type": "georeference", "callback_url": url }),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 422, "{url}: {}", r.text());
        let detail = r.json()["detail"].as_str().unwrap_or_default().to_string();
        assert!(detail.starts_with("callback_url: "), "{url}: {detail}");
        assert!(detail.contains(why), "{url}: {detail}");
    }
    let flight = ok(c.get(&format!("/v1/flights/{fid}")).await, 200, "flight");
    assert_eq!(
        flight["jobs"].as_array().map(Vec::len),
        Some(0),
        "the refused requests queued nothing: {flight}"
    );
    // a public address literal is taken (nothing is sent before the job ends)
    let r = c
        .post(
            &format!("/v1/flights/{fid}/jobs"),
            &json!({ "type": "georeference", "callback_url": "https://1.1.1.1/hook" }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.status, 201, "{}", r.text());
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    callback_urls_at_private_loopback_and_metadata_addresses_are_refused_on_sqlite,
    callback_urls_at_private_loopback_and_metadata_addresses_are_refused_on_postgres,
    refused_at_creation
);
