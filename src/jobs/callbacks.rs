//! Delivery of job callbacks from the outbox.
//!
//! The row is written in the transaction that ends the job, so a callback is never lost to a
//! crash; a dispatcher claims due rows one at a time (for a lease, so two dispatchers never
//! send the same attempt), POSTs the body with `X-Lidarmill-Signature: sha256=HEX`, the
//! HMAC-SHA256 of the exact body bytes under the organisation's callback secret, and on
//! anything but a 2xx answer tries again with exponential back-off (5 s doubling, at most an
//! hour apart) until [`MAX_ATTEMPTS`].
//!
//! URLs are `http://` or `https://`; the TLS certificate is checked against the web PKI roots
//! and the [`CallbackPolicy`]'s extra roots (`--callback-ca`). The host is looked up at every
//! delivery and the connection made to the very addresses [`egress::resolve`] let through
//! (refused: loopback, private, link-local, metadata and the other special-purpose ranges,
//! unless `allow_private`); a refused address is a failed attempt like any other. Redirects are
//! not followed: a 3xx is a failed attempt. A connection gets [`CONNECT_TIMEOUT`], the whole
//! delivery [`DELIVERY_TIMEOUT`]; the receiver's answer body is not read.

use crate::client::{
    ClientError, Connector, Egress, Http, http_client, parse_url, send_request, tls_config,
};
use crate::jobs::egress;
use crate::store::{OutboxItem, Store, hex, now_ms};
use axum::body::Body;
use axum::http::{Method, Request};
use hmac::{KeyInit, Mac};
use rustls_pki_types::CertificateDer;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// Deliveries tried before a callback is given up (about 10 hours of retries).
pub const MAX_ATTEMPTS: i64 = 15;
/// Time a delivery may take, from the lookup to the answer's status line.
pub const DELIVERY_TIMEOUT: Duration = Duration::from_secs(10);
/// Time a connection to the receiver may take to open, per address.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a dispatcher holds a delivery it claimed: a dispatcher that dies mid-delivery
/// leaves it to another after this (`--callback-lease-secs`; more than [`DELIVERY_TIMEOUT`], so
/// that two never deliver at once).
pub const CLAIM_LEASE: Duration = Duration::from_secs(60);

/// Where callbacks may go, for the API's check at job creation and for the dispatcher.
#[derive(Clone, Debug, Default)]
pub struct CallbackPolicy {
    /// Receivers at private, loopback, link-local and reserved addresses are taken
    /// (`--callback-allow-private`); metadata, unspecified, multicast and broadcast never are.
    pub allow_private: bool,
    /// Roots trusted besides the web PKI's, for receivers with a private CA (`--callback-ca`).
    pub extra_roots: Vec<CertificateDer<'static>>,
    /// The dispatchers' hold on a claimed delivery; `None`: [`CLAIM_LEASE`].
    pub claim_lease: Option<Duration>,
    /// This process delivers no callbacks (`--no-callback-dispatch`): other processes on the
    /// database do (an API host without outbound access leaves them to the workers).
    pub no_dispatch: bool,
}

impl CallbackPolicy {
    /// The policy with the PEM roots of `ca_file`, if any, checked to make a TLS configuration.
    pub fn new(
        allow_private: bool,
        ca_file: Option<&std::path::Path>,
    ) -> Result<CallbackPolicy, ClientError> {
        let extra_roots = match ca_file {
            Some(f) => crate::client::read_pem_roots(f)?,
            None => Vec::new(),
        };
        tls_config(&extra_roots)?;
        Ok(CallbackPolicy {
            allow_private,
            extra_roots,
            claim_lease: None,
            no_dispatch: false,
        })
    }

    /// The hold on a claimed delivery (ms).
    fn claim_lease_ms(&self) -> i64 {
        self.claim_lease.unwrap_or(CLAIM_LEASE).as_millis() as i64
    }

    /// The egress rule of deliveries.
    pub fn egress(&self) -> Egress {
        Egress::Checked {
            allow_private: self.allow_private,
        }
    }

    /// Checks a callback URL as a job is created: its form, and the addresses its host
    /// resolves to now. The same check runs again at every delivery.
    pub async fn check_url(&self, url: &str) -> Result<(), String> {
        let t = parse_url(url).map_err(|e| match e {
            ClientError::Url { message, .. } => format!("{url:?}: {message}"),
            other => other.to_string(),
        })?;
        egress::resolve(&t.host, t.port, self.allow_private)
            .await
            .map(|_| ())
            .map_err(|e| format!("{url:?}: {e}"))
    }

    /// The client deliveries go through: checked egress, TLS with the roots, a fresh connection
    /// (and lookup) per delivery.
    pub fn sender(&self) -> Result<Http, ClientError> {
        let connector = Connector {
            egress: self.egress(),
            connect_timeout: CONNECT_TIMEOUT,
        };
        Ok(http_client(
            connector,
            Arc::new(tls_config(&self.extra_roots)?),
            0,
        ))
    }
}

/// The signature header's value for `body` under `secret`.
pub fn signature(secret: &str, body: &[u8]) -> String {
    let mut mac = <hmac::Hmac<sha2::Sha256> as KeyInit>::new_from_slice(secret.as_bytes())
        .unwrap_or_else(|_| unreachable!("HMAC takes a key of any length"));
    mac.update(body);
    format!("sha256={}", hex(&mac.finalize().into_bytes()))
}

/// When attempt `attempts + 1` is due after a failure, in ms from now.
pub fn backoff_ms(attempts: i64) -> i64 {
    let exp = attempts.clamp(0, 20) as u32;
    (5_000i64.saturating_mul(1i64 << exp)).min(3_600_000)
}

/// One POST; the answer's status.
async fn deliver(http: &Http, item: &OutboxItem, secret: &str) -> Result<u16, String> {
    let target = parse_url(&item.url).map_err(|e| e.to_string())?;
    let headers = [
        ("content-type", "application/json".to_string()),
        (
            "user-agent",
            format!("lidarmill/{}", env!("CARGO_PKG_VERSION")),
        ),
        ("x-lidarmill-event", "job.finished".to_string()),
        ("x-lidarmill-delivery", item.id.clone()),
        (
            "x-lidarmill-signature",
            signature(secret, item.body.as_bytes()),
        ),
    ];
    let origin = target.origin();
    let mut req = Request::builder()
        .method(Method::POST)
        .uri(format!("{origin}{}", target.path))
        .body(Body::from(item.body.clone()))
        .map_err(|e| e.to_string())?;
    for (k, v) in headers {
        let value = v
            .parse()
            .map_err(|_| format!("header {k}: not a header value"))?;
        req.headers_mut().insert(k, value);
    }
    // the status is enough: the body is dropped with the connection
    let send = async {
        send_request(http, &origin, req)
            .await
            .map(|resp| resp.status().as_u16())
            .map_err(|e| e.to_string())
    };
    match tokio::time::timeout(DELIVERY_TIMEOUT, send).await {
        Ok(r) => r,
        Err(_) => Err(format!("no answer within {DELIVERY_TIMEOUT:?}")),
    }
}

/// Delivers one due callback through `http` ([`CallbackPolicy::sender`]), if any. `Ok(false)`:
/// none was due.
pub async fn deliver_next(
    http: &Http,
    store: &Store,
    claim_lease_ms: i64,
) -> Result<bool, crate::store::StoreError> {
    let Some(item) = store.claim_outbox(claim_lease_ms).await? else {
        return Ok(false);
    };
    let secret = match store.org(&item.org_id).await? {
        Some(o) => o.callback_secret,
        None => {
            store
                .outbox_attempted(
                    &item.id,
                    false,
                    None,
                    Some("the organisation no longer exists"),
                )
                .await?;
            return Ok(true);
        }
    };
    let outcome = deliver(http, &item, &secret).await;
    crate::faults::point("callback.sent");
    let error = match outcome {
        Ok(s) if (200..300).contains(&s) => None,
        Ok(s) if (300..400).contains(&s) => Some(format!(
            "the receiver answered HTTP {s}, a redirect, which is not followed"
        )),
        Ok(s) => Some(format!("the receiver answered HTTP {s}")),
        Err(e) => Some(e),
    };
    // the URL is not logged: receivers put tokens in their paths and queries
    let attempt = item.attempts + 1;
    match error {
        None => {
            store.outbox_attempted(&item.id, true, None, None).await?;
            crate::faults::point("callback.recorded");
            tracing::info!(target: "lidarmill::callbacks", delivery = %item.id,
                job = %item.job_id, org = %item.org_id, attempt, "callback delivered");
        }
        Some(e) => {
            let next = (attempt < MAX_ATTEMPTS).then(|| now_ms() + backoff_ms(item.attempts));
            store
                .outbox_attempted(&item.id, false, next, Some(&e))
                .await?;
            match next {
                Some(at) => tracing::warn!(target: "lidarmill::callbacks",
                    delivery = %item.id, job = %item.job_id, org = %item.org_id, attempt,
                    error = %e, retry_in_s = (at - now_ms()) / 1000,
                    "callback not delivered; retried later"),
                None => tracing::error!(target: "lidarmill::callbacks",
                    delivery = %item.id, job = %item.job_id, org = %item.org_id, attempt,
                    error = %e, "callback not delivered; given up"),
            }
        }
    }
    Ok(true)
}

/// Delivers callbacks under `policy` until `stop` says so.
pub async fn run_dispatcher(store: Store, policy: CallbackPolicy, mut stop: watch::Receiver<bool>) {
    let http = match policy.sender() {
        Ok(h) => h,
        Err(e) => {
            tracing::error!(target: "lidarmill::callbacks", error = %e,
                "no callback will be delivered");
            return;
        }
    };
    loop {
        if *stop.borrow() {
            return;
        }
        let busy = match deliver_next(&http, &store, policy.claim_lease_ms()).await {
            Ok(b) => b,
            Err(e) => {
                tracing::warn!(target: "lidarmill::callbacks", error = %e,
                    "the callback outbox could not be read");
                false
            }
        };
        if !busy {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                _ = stop.changed() => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_signature_is_rfc_4231_hmac_sha256() {
        // RFC 4231 test case 2
        assert_eq!(
            signature("Jefe", b"what do ya want for nothing?"),
            "sha256=5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
    }

    fn item(url: String) -> OutboxItem {
        OutboxItem {
            id: "d1".into(),
            org_id: "o".into(),
            job_id: "j".into(),
            url,
            body: "{}".into(),
            state: "pending".into(),
            attempts: 0,
            next_attempt_at: 0,
            last_error: None,
            created_at: 0,
            delivered_at: None,
        }
    }

    #[tokio::test]
    async fn a_delivery_to_a_name_resolving_to_loopback_is_refused_before_connecting() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let port = listener
            .local_addr()
            .unwrap_or_else(|e| panic!("{e}"))
            .port();
        let to = item(format!("http://localhost:{port}/hook"));

        let public_only = CallbackPolicy::default()
            .sender()
            .unwrap_or_else(|e| panic!("{e}"));
        let e = deliver(&public_only, &to, "s")
            .await
            .err()
            .unwrap_or_else(|| panic!("delivered to loopback"));
        assert!(
            e.contains("localhost resolves to") && e.contains("loopback"),
            "{e}"
        );
        assert!(
            tokio::time::timeout(Duration::from_millis(200), listener.accept())
                .await
                .is_err(),
            "a connection was opened to the refused address"
        );

        // allowed, the same delivery reaches the listener and reads its status
        let app = axum::Router::new().route(
            "/hook",
            axum::routing::post(|| async { axum::http::StatusCode::ACCEPTED }),
        );
        tokio::spawn(async move {
            let _ = axum::serve(listener, app).await;
        });
        let private_too = CallbackPolicy {
            allow_private: true,
            ..CallbackPolicy::default()
        }
        .sender()
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(deliver(&private_too, &to, "s").await, Ok(202));
    }

    #[test]
    fn back_off_doubles_from_five_seconds_to_an_hour() {
        assert_eq!(backoff_ms(0), 5_000);
        assert_eq!(backoff_ms(1), 10_000);
        assert_eq!(backoff_ms(4), 80_000);
        assert_eq!(backoff_ms(30), 3_600_000);
    }
}
