//! Delivery of job callbacks from the outbox.
//!
//! The row is written in the transaction that ends the job, so a callback is never lost to a
//! crash; a dispatcher claims due rows one at a time (for a lease, so two dispatchers never
//! send the same attempt), POSTs the body with `X-Lidarmill-Signature: sha256=HEX`, the
//! HMAC-SHA256 of the exact body bytes under the organisation's callback secret, and on
//! anything but a 2xx answer tries again with exponential back-off (5 s doubling, at most an
//! hour apart) until [`MAX_ATTEMPTS`].

use crate::client::{Conn, parse_url};
use crate::store::{OutboxItem, Store, hex, now_ms};
use axum::body::Body;
use axum::http::Method;
use hmac::{KeyInit, Mac};
use std::time::Duration;
use tokio::sync::watch;

/// Deliveries tried before a callback is given up (about 10 hours of retries).
pub const MAX_ATTEMPTS: i64 = 15;
/// Time a delivery may take.
pub const DELIVERY_TIMEOUT: Duration = Duration::from_secs(10);
const CLAIM_LEASE_MS: i64 = 60_000;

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

/// One POST.
async fn deliver(item: &OutboxItem, secret: &str) -> Result<u16, String> {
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
    let send = async {
        let mut conn = Conn::open(&target.authority)
            .await
            .map_err(|e| e.to_string())?;
        let reply = conn
            .request(
                Method::POST,
                &target.path,
                &headers,
                Body::from(item.body.clone()),
            )
            .await
            .map_err(|e| e.to_string())?;
        Ok::<u16, String>(reply.status)
    };
    match tokio::time::timeout(DELIVERY_TIMEOUT, send).await {
        Ok(r) => r,
        Err(_) => Err(format!("no answer within {DELIVERY_TIMEOUT:?}")),
    }
}

/// Delivers one due callback, if any. `Ok(false)`: none was due.
pub async fn deliver_next(store: &Store) -> Result<bool, crate::store::StoreError> {
    let Some(item) = store.claim_outbox(CLAIM_LEASE_MS).await? else {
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
    let outcome = deliver(&item, &secret).await;
    let error = match outcome {
        Ok(s) if (200..300).contains(&s) => None,
        Ok(s) => Some(format!("the receiver answered HTTP {s}")),
        Err(e) => Some(e),
    };
    match error {
        None => store.outbox_attempted(&item.id, true, None, None).await?,
        Some(e) => {
            let next =
                (item.attempts + 1 < MAX_ATTEMPTS).then(|| now_ms() + backoff_ms(item.attempts));
            store
                .outbox_attempted(&item.id, false, next, Some(&e))
                .await?
        }
    }
    Ok(true)
}

/// Delivers callbacks until `stop` says so.
pub async fn run_dispatcher(store: Store, mut stop: watch::Receiver<bool>) {
    loop {
        if *stop.borrow() {
            return;
        }
        let busy = match deliver_next(&store).await {
            Ok(b) => b,
            Err(e) => {
                eprintln!("lidarmill: callbacks: {e}");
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

    #[test]
    fn back_off_doubles_from_five_seconds_to_an_hour() {
        assert_eq!(backoff_ms(0), 5_000);
        assert_eq!(backoff_ms(1), 10_000);
        assert_eq!(backoff_ms(4), 80_000);
        assert_eq!(backoff_ms(30), 3_600_000);
    }
}
