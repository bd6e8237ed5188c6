//! An S3-compatible bucket over HTTP: objects put whole (one `PUT` up to [`PART_BYTES`], a
//! multipart upload above, one part in memory at a time), read by byte range as a stream,
//! listed, and deleted, every request signed with SigV4 ([`super::sigv4`]) and its payload's
//! SHA-256 (so that the server checks the bytes it was sent).
//!
//! Addressing: with an endpoint (`LIDARMILL_S3_ENDPOINT` or `AWS_ENDPOINT_URL`: MinIO, Ceph,
//! moto, a cloud's S3-compatible service) path style, `endpoint/bucket/key`; without one, AWS's
//! virtual-hosted style, `https://bucket.s3.region.amazonaws.com/key`. Requests that fail for
//! the server's sake (500, 502, 503, 504, a broken connection) are tried again up to
//! [`ATTEMPTS`] times with back-off; the others fail at once with S3's error code and message
//! and the object's key.

use super::sigv4::{self, Credentials, EMPTY_SHA256};
use super::{BlobError, ByteStream, ObjectInfo};
use crate::client::{Connector, Egress, Http, http_client, tls_config};
use axum::body::{Body, Bytes};
use axum::http::{HeaderValue, Method, Request, Response};
use futures_util::StreamExt;
use http_body_util::BodyExt;
use hyper::body::Incoming;
use sha2::{Digest, Sha256};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::AsyncReadExt;

/// The size of a multipart upload's parts (S3 wants at least 5 MiB but for the last one), and
/// the largest object put in one request.
pub const PART_BYTES: usize = 8 << 20;

/// Tries of a request that failed for the server's sake.
pub const ATTEMPTS: u32 = 4;

/// The pause before try `attempt` (from 1) of a request: 0.4 s, doubling.
fn retry_delay(attempt: u32) -> Duration {
    Duration::from_millis(200 << attempt)
}

/// How long a request may take to be answered (its headers; a streamed body is not bounded).
const ANSWER_TIMEOUT: Duration = Duration::from_secs(120);

/// Where a bucket is and how to reach it.
#[derive(Clone, Debug)]
pub struct S3Config {
    pub bucket: String,
    /// Key prefix inside the bucket, without leading or trailing `/` (may be empty).
    pub prefix: String,
    /// `http(s)://host:port` of an S3-compatible server; `None` for AWS.
    pub endpoint: Option<String>,
    pub region: String,
    pub credentials: Credentials,
    /// `x-amz-security-token` of temporary credentials.
    pub session_token: Option<String>,
}

impl S3Config {
    /// `s3://bucket[/prefix]`, the rest from the environment: `LIDARMILL_S3_ENDPOINT` (or
    /// `AWS_ENDPOINT_URL`), `AWS_REGION` (or `AWS_DEFAULT_REGION`, else `us-east-1`),
    /// `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY` and `AWS_SESSION_TOKEN`.
    pub fn from_url(
        url: &str,
        env: impl Fn(&str) -> Option<String>,
    ) -> Result<S3Config, BlobError> {
        let bad = |message: String| BlobError::Spec {
            spec: url.to_string(),
            message,
        };
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| bad("an S3 location is s3://bucket/prefix".into()))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        check_bucket_name(bucket).map_err(bad)?;
        let prefix = prefix.trim_matches('/').to_string();
        if prefix.split('/').any(|s| s == "." || s == "..") || prefix.contains("//") {
            return Err(bad(format!(
                "the prefix {prefix:?} has an empty, . or .. part"
            )));
        }
        let get = |names: &[&str]| names.iter().find_map(|n| env(n).filter(|v| !v.is_empty()));
        let endpoint = get(&["LIDARMILL_S3_ENDPOINT", "AWS_ENDPOINT_URL"]);
        if let Some(e) = &endpoint {
            let t = crate::client::parse_url(e).map_err(|e| bad(e.to_string()))?;
            if t.path != "/" {
                return Err(bad(format!(
                    "the endpoint {e} has a path; give scheme://host:port"
                )));
            }
        }
        let access_key_id = get(&["AWS_ACCESS_KEY_ID"])
            .ok_or_else(|| bad("AWS_ACCESS_KEY_ID is not set".into()))?;
        let secret_access_key = get(&["AWS_SECRET_ACCESS_KEY"])
            .ok_or_else(|| bad("AWS_SECRET_ACCESS_KEY is not set".into()))?;
        Ok(S3Config {
            bucket: bucket.to_string(),
            prefix,
            endpoint: endpoint.map(|e| e.trim_end_matches('/').to_string()),
            region: get(&["AWS_REGION", "AWS_DEFAULT_REGION"])
                .unwrap_or_else(|| "us-east-1".into()),
            credentials: Credentials {
                access_key_id,
                secret_access_key,
            },
            session_token: get(&["AWS_SESSION_TOKEN"]),
        })
    }
}

/// S3's rules for a bucket's name: 3 to 63 lower-case letters, digits, `-` and `.`, starting
/// and ending with a letter or digit.
fn check_bucket_name(name: &str) -> Result<(), String> {
    let ok_chars = name
        .bytes()
        .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'.');
    let ends = |b: Option<u8>| b.is_some_and(|b| b.is_ascii_lowercase() || b.is_ascii_digit());
    if (3..=63).contains(&name.len())
        && ok_chars
        && ends(name.bytes().next())
        && ends(name.bytes().last())
    {
        Ok(())
    } else {
        Err(format!(
            "{name:?} is not a bucket name (3 to 63 of a-z, 0-9, - and ., a letter or digit at \
             each end)"
        ))
    }
}

/// A bucket and the client that reaches it.
#[derive(Clone)]
pub struct Bucket {
    config: Arc<S3Config>,
    http: Http,
    /// `scheme://host[:port]` the requests go to.
    origin: String,
    /// `host[:port]` as signed.
    host: String,
    /// `/bucket` in path style, empty in virtual-hosted style.
    path_base: String,
}

impl std::fmt::Debug for Bucket {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Bucket({})", self.location())
    }
}

/// An answer read whole.
struct Answer {
    status: u16,
    headers: axum::http::HeaderMap,
    body: Vec<u8>,
}

impl Bucket {
    pub fn new(config: S3Config) -> Result<Bucket, BlobError> {
        let (origin, path_base) = match &config.endpoint {
            Some(e) => (e.clone(), format!("/{}", config.bucket)),
            None => (
                format!(
                    "https://{}.s3.{}.amazonaws.com",
                    config.bucket, config.region
                ),
                String::new(),
            ),
        };
        let target = crate::client::parse_url(&origin).map_err(|e| BlobError::Spec {
            spec: origin.clone(),
            message: e.to_string(),
        })?;
        let default_port = if target.https { 443 } else { 80 };
        let host = if target.port == default_port {
            target.host.clone()
        } else {
            target.authority.clone()
        };
        let tls = tls_config(&[]).map_err(|e| BlobError::Spec {
            spec: origin.clone(),
            message: e.to_string(),
        })?;
        let connector = Connector {
            egress: Egress::Any,
            connect_timeout: crate::client::CONNECT_TIMEOUT,
        };
        Ok(Bucket {
            config: Arc::new(config),
            http: http_client(connector, Arc::new(tls), 8),
            origin,
            host,
            path_base,
        })
    }

    /// `s3://bucket/prefix`.
    pub fn location(&self) -> String {
        if self.config.prefix.is_empty() {
            format!("s3://{}", self.config.bucket)
        } else {
            format!("s3://{}/{}", self.config.bucket, self.config.prefix)
        }
    }

    /// The object's key in the bucket.
    fn full_key(&self, key: &str) -> String {
        if self.config.prefix.is_empty() {
            key.to_string()
        } else {
            format!("{}/{key}", self.config.prefix)
        }
    }

    fn error(&self, key: &str, message: String) -> BlobError {
        BlobError::Remote {
            location: format!("{}/{key}", self.location()),
            message,
        }
    }

    /// Sends one signed request; the answer's body left to stream.
    async fn send(
        &self,
        method: &Method,
        object: Option<&str>,
        query: &[(String, String)],
        extra: &[(&str, String)],
        body: Bytes,
    ) -> Result<Response<Incoming>, String> {
        let path = match object {
            Some(k) => format!("{}/{}", self.path_base, k),
            None if self.path_base.is_empty() => "/".to_string(),
            None => self.path_base.clone(),
        };
        let payload = if body.is_empty() {
            EMPTY_SHA256.to_string()
        } else {
            crate::store::hex(&Sha256::digest(&body))
        };
        let date = sigv4::amz_date(crate::store::now_ms());
        let mut headers: Vec<(String, String)> = vec![
            ("host".into(), self.host.clone()),
            ("x-amz-content-sha256".into(), payload.clone()),
            ("x-amz-date".into(), date.clone()),
        ];
        if let Some(t) = &self.config.session_token {
            headers.push(("x-amz-security-token".into(), t.clone()));
        }
        for (k, v) in extra {
            headers.push((k.to_string(), v.clone()));
        }
        let auth = sigv4::authorization(
            &self.config.credentials,
            &sigv4::Request {
                method: method.as_str(),
                path: &path,
                query,
                headers: &headers,
                payload_sha256: &payload,
            },
            &date,
            &self.config.region,
            "s3",
        );
        let q = sigv4::canonical_query(query);
        let uri = if q.is_empty() {
            format!("{}{}", self.origin, sigv4::uri_encode(&path, true))
        } else {
            format!("{}{}?{q}", self.origin, sigv4::uri_encode(&path, true))
        };
        let mut req = Request::builder()
            .method(method.clone())
            .uri(&uri)
            .body(Body::from(body.clone()))
            .map_err(|e| e.to_string())?;
        let h = req.headers_mut();
        for (k, v) in headers.iter().filter(|(k, _)| k != "host") {
            let name =
                axum::http::HeaderName::from_bytes(k.as_bytes()).map_err(|e| e.to_string())?;
            h.insert(name, HeaderValue::from_str(v).map_err(|e| e.to_string())?);
        }
        h.insert(
            axum::http::header::AUTHORIZATION,
            HeaderValue::from_str(&auth).map_err(|e| e.to_string())?,
        );
        h.insert(
            axum::http::header::CONTENT_LENGTH,
            HeaderValue::from(body.len() as u64),
        );
        match tokio::time::timeout(ANSWER_TIMEOUT, self.http.request(req)).await {
            Ok(Ok(r)) => Ok(r),
            Ok(Err(e)) => Err(format!(
                "{method} {uri}: {}",
                crate::client::error_causes(&e)
            )),
            Err(_) => Err(format!(
                "{method} {uri}: no answer within {ANSWER_TIMEOUT:?}"
            )),
        }
    }

    /// [`Bucket::send`] tried again on the server's failures; the answer read whole.
    async fn call(
        &self,
        method: Method,
        key: &str,
        object: bool,
        query: &[(String, String)],
        extra: &[(&str, String)],
        body: Bytes,
    ) -> Result<Answer, BlobError> {
        let full = self.full_key(key);
        let object = object.then_some(full.as_str());
        let mut last = String::new();
        for attempt in 0..ATTEMPTS {
            if attempt > 0 {
                tokio::time::sleep(retry_delay(attempt)).await;
            }
            let resp = match self.send(&method, object, query, extra, body.clone()).await {
                Ok(r) => r,
                Err(e) => {
                    last = e;
                    continue;
                }
            };
            let status = resp.status().as_u16();
            let headers = resp.headers().clone();
            let body = match resp.into_body().collect().await {
                Ok(b) => b.to_bytes().to_vec(),
                Err(e) => {
                    last = format!("{method}: reading the answer: {e}");
                    continue;
                }
            };
            if matches!(status, 500 | 502 | 503 | 504) {
                last = describe(status, &body);
                continue;
            }
            return Ok(Answer {
                status,
                headers,
                body,
            });
        }
        Err(self.error(key, format!("{last} (after {ATTEMPTS} tries)")))
    }

    /// Fails with S3's code and message unless the answer is a 2xx.
    fn check(&self, key: &str, what: &str, a: &Answer) -> Result<(), BlobError> {
        if (200..300).contains(&a.status) {
            Ok(())
        } else {
            Err(self.error(key, format!("{what}: {}", describe(a.status, &a.body))))
        }
    }

    /// Checks that the bucket answers and the key may list it (one `ListObjectsV2` of one key
    /// under the prefix), so that a wrong bucket, endpoint or key fails a process at its start
    /// rather than its first job.
    pub async fn check_access(&self) -> Result<(), BlobError> {
        let query = vec![
            ("list-type".to_string(), "2".to_string()),
            ("max-keys".to_string(), "1".to_string()),
            ("prefix".to_string(), self.config.prefix.clone()),
        ];
        let a = self
            .call(Method::GET, "", false, &query, &[], Bytes::new())
            .await?;
        if (200..300).contains(&a.status) {
            Ok(())
        } else {
            Err(BlobError::Remote {
                location: self.location(),
                message: format!("listing the bucket: {}", describe(a.status, &a.body)),
            })
        }
    }

    /// Creates the bucket (an error if it exists and is another's; fine if it is ours).
    pub async fn create_bucket(&self) -> Result<(), BlobError> {
        let body = if self.config.region == "us-east-1" {
            Bytes::new()
        } else {
            Bytes::from(format!(
                "<CreateBucketConfiguration xmlns=\"http://s3.amazonaws.com/doc/2006-03-01/\">\
                 <LocationConstraint>{}</LocationConstraint></CreateBucketConfiguration>",
                self.config.region
            ))
        };
        let a = self.call(Method::PUT, "", false, &[], &[], body).await?;
        if a.status == 409 && error_code(&a.body).as_deref() == Some("BucketAlreadyOwnedByYou") {
            return Ok(());
        }
        self.check("", "creating the bucket", &a)
    }

    /// Puts `bytes` as one object.
    pub async fn put_bytes(&self, key: &str, bytes: Bytes) -> Result<ObjectInfo, BlobError> {
        let len = bytes.len() as u64;
        let a = self.call(Method::PUT, key, true, &[], &[], bytes).await?;
        self.check(key, "putting the object", &a)?;
        Ok(ObjectInfo {
            key: key.to_string(),
            bytes: len,
            etag: etag_of(&a.headers),
            modified_ms: None,
        })
    }

    /// Puts the file at `path` as one object, streamed: one `PUT` up to [`PART_BYTES`], a
    /// multipart upload above (aborted if a part fails, so that no parts are left behind).
    pub async fn put_file(&self, key: &str, path: &Path) -> Result<ObjectInfo, BlobError> {
        let io = |e: std::io::Error| BlobError::Io {
            path: path.display().to_string(),
            source: e,
        };
        let mut file = tokio::fs::File::open(path).await.map_err(io)?;
        let len = file.metadata().await.map_err(io)?.len();
        if len <= PART_BYTES as u64 {
            let mut buf = Vec::with_capacity(len as usize);
            file.read_to_end(&mut buf).await.map_err(io)?;
            if buf.len() as u64 != len {
                return Err(io(std::io::Error::other(
                    "the file changed while it was read",
                )));
            }
            return self.put_bytes(key, Bytes::from(buf)).await;
        }
        let q = |pairs: &[(&str, &str)]| -> Vec<(String, String)> {
            pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        };
        let a = self
            .call(
                Method::POST,
                key,
                true,
                &q(&[("uploads", "")]),
                &[],
                Bytes::new(),
            )
            .await?;
        self.check(key, "starting a multipart upload", &a)?;
        let text = String::from_utf8_lossy(&a.body);
        let upload_id = xml_tag(&text, "UploadId")
            .map(xml_unescape)
            .ok_or_else(|| self.error(key, "the multipart upload has no UploadId".into()))?;
        let parts = self.put_parts(key, &upload_id, &mut file, len).await;
        let parts = match parts {
            Ok(p) => p,
            Err(e) => {
                // best effort: the parts of a failed upload are not kept
                let _ = self
                    .call(
                        Method::DELETE,
                        key,
                        true,
                        &q(&[("uploadId", &upload_id)]),
                        &[],
                        Bytes::new(),
                    )
                    .await;
                return Err(e);
            }
        };
        let mut xml = String::from("<CompleteMultipartUpload>");
        for (n, etag) in parts.iter().enumerate() {
            xml.push_str(&format!(
                "<Part><PartNumber>{}</PartNumber><ETag>{}</ETag></Part>",
                n + 1,
                xml_escape(etag)
            ));
        }
        xml.push_str("</CompleteMultipartUpload>");
        let a = self
            .call(
                Method::POST,
                key,
                true,
                &q(&[("uploadId", &upload_id)]),
                &[],
                Bytes::from(xml),
            )
            .await?;
        self.check(key, "completing the multipart upload", &a)?;
        // S3 may answer 200 with an error in the body
        let text = String::from_utf8_lossy(&a.body);
        if text.contains("<Error>") {
            return Err(self.error(
                key,
                format!(
                    "completing the multipart upload: {}",
                    describe(500, &a.body)
                ),
            ));
        }
        Ok(ObjectInfo {
            key: key.to_string(),
            bytes: len,
            etag: xml_tag(&text, "ETag")
                .map(|e| xml_unescape(e).trim_matches('"').to_string())
                .unwrap_or_default(),
            modified_ms: None,
        })
    }

    async fn put_parts(
        &self,
        key: &str,
        upload_id: &str,
        file: &mut tokio::fs::File,
        len: u64,
    ) -> Result<Vec<String>, BlobError> {
        let mut etags = Vec::new();
        let mut sent = 0u64;
        while sent < len {
            let n = PART_BYTES.min((len - sent) as usize);
            let mut buf = vec![0u8; n];
            file.read_exact(&mut buf).await.map_err(|e| BlobError::Io {
                path: format!("{key} (part {})", etags.len() + 1),
                source: e,
            })?;
            let query = vec![
                ("partNumber".to_string(), (etags.len() + 1).to_string()),
                ("uploadId".to_string(), upload_id.to_string()),
            ];
            let a = self
                .call(Method::PUT, key, true, &query, &[], Bytes::from(buf))
                .await?;
            self.check(key, &format!("putting part {}", etags.len() + 1), &a)?;
            let etag = a
                .headers
                .get(axum::http::header::ETAG)
                .and_then(|v| v.to_str().ok())
                .ok_or_else(|| self.error(key, format!("part {} has no ETag", etags.len() + 1)))?;
            etags.push(etag.to_string());
            sent += n as u64;
        }
        Ok(etags)
    }

    /// The object's size and ETag, `None` when there is none.
    pub async fn head(&self, key: &str) -> Result<Option<ObjectInfo>, BlobError> {
        let a = self
            .call(Method::HEAD, key, true, &[], &[], Bytes::new())
            .await?;
        if a.status == 404 {
            return Ok(None);
        }
        self.check(key, "asking for the object", &a)?;
        let bytes = a
            .headers
            .get(axum::http::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| self.error(key, "the answer has no Content-Length".into()))?;
        Ok(Some(ObjectInfo {
            key: key.to_string(),
            bytes,
            etag: etag_of(&a.headers),
            modified_ms: None,
        }))
    }

    /// `len` bytes from `start` as a stream (the request is tried again while no byte has come).
    pub async fn get_range(
        &self,
        key: &str,
        start: u64,
        len: u64,
    ) -> Result<ByteStream, BlobError> {
        if len == 0 {
            return Ok(Box::pin(futures_util::stream::empty()));
        }
        let full = self.full_key(key);
        let range = format!("bytes={start}-{}", start + len - 1);
        let mut last = String::new();
        for attempt in 0..ATTEMPTS {
            if attempt > 0 {
                tokio::time::sleep(retry_delay(attempt)).await;
            }
            let resp = match self
                .send(
                    &Method::GET,
                    Some(&full),
                    &[],
                    &[("range", range.clone())],
                    Bytes::new(),
                )
                .await
            {
                Ok(r) => r,
                Err(e) => {
                    last = e;
                    continue;
                }
            };
            let status = resp.status().as_u16();
            if status == 206 || (status == 200 && start == 0) {
                let location = format!("{}/{key}", self.location());
                let stream = resp
                    .into_body()
                    .into_data_stream()
                    .map(move |r| r.map_err(|e| std::io::Error::other(format!("{location}: {e}"))));
                return Ok(limit_stream(Box::pin(stream), len));
            }
            let body = resp
                .into_body()
                .collect()
                .await
                .map(|b| b.to_bytes().to_vec())
                .unwrap_or_default();
            last = describe(status, &body);
            if !matches!(status, 500 | 502 | 503 | 504) {
                return Err(self.error(key, format!("reading {range}: {last}")));
            }
        }
        Err(self.error(
            key,
            format!("reading {range}: {last} (after {ATTEMPTS} tries)"),
        ))
    }

    /// Deletes the object (none there is no error).
    pub async fn delete(&self, key: &str) -> Result<(), BlobError> {
        let a = self
            .call(Method::DELETE, key, true, &[], &[], Bytes::new())
            .await?;
        if a.status == 404 {
            return Ok(());
        }
        self.check(key, "deleting the object", &a)
    }

    /// Every object whose key starts with `prefix`, in key order (ListObjectsV2, page by page).
    pub async fn list(&self, prefix: &str) -> Result<Vec<ObjectInfo>, BlobError> {
        let full_prefix = self.full_key(prefix);
        let strip = if self.config.prefix.is_empty() {
            0
        } else {
            self.config.prefix.len() + 1
        };
        let mut out = Vec::new();
        let mut token: Option<String> = None;
        loop {
            let mut query = vec![
                ("list-type".to_string(), "2".to_string()),
                ("prefix".to_string(), full_prefix.clone()),
            ];
            if let Some(t) = &token {
                query.push(("continuation-token".to_string(), t.clone()));
            }
            let a = self
                .call(Method::GET, prefix, false, &query, &[], Bytes::new())
                .await?;
            self.check(prefix, "listing", &a)?;
            let text = String::from_utf8_lossy(&a.body).to_string();
            for item in xml_blocks(&text, "Contents") {
                let Some(k) = xml_tag(item, "Key").map(xml_unescape) else {
                    continue;
                };
                let bytes = xml_tag(item, "Size")
                    .and_then(|s| s.trim().parse().ok())
                    .unwrap_or(0);
                let etag = xml_tag(item, "ETag")
                    .map(|e| xml_unescape(e).trim_matches('"').to_string())
                    .unwrap_or_default();
                let modified_ms = xml_tag(item, "LastModified").and_then(|t| {
                    time::OffsetDateTime::parse(
                        t.trim(),
                        &time::format_description::well_known::Rfc3339,
                    )
                    .ok()
                    .map(|t| (t.unix_timestamp_nanos() / 1_000_000) as i64)
                });
                out.push(ObjectInfo {
                    key: k.get(strip..).unwrap_or_default().to_string(),
                    bytes,
                    etag,
                    modified_ms,
                });
            }
            let truncated = xml_tag(&text, "IsTruncated").is_some_and(|t| t.trim() == "true");
            token = xml_tag(&text, "NextContinuationToken").map(xml_unescape);
            if !truncated || token.is_none() {
                break;
            }
        }
        Ok(out)
    }
}

/// Ends a stream after `len` bytes and fails it if it ends before.
fn limit_stream(inner: ByteStream, len: u64) -> ByteStream {
    Box::pin(futures_util::stream::unfold(
        (inner, len),
        |(mut inner, left)| async move {
            if left == 0 {
                return None;
            }
            match inner.next().await {
                Some(Ok(mut b)) => {
                    if b.len() as u64 > left {
                        b = b.slice(..left as usize);
                    }
                    let n = b.len() as u64;
                    Some((Ok(b), (inner, left - n)))
                }
                Some(Err(e)) => Some((Err(e), (inner, 0))),
                None => Some((
                    Err(std::io::Error::new(
                        std::io::ErrorKind::UnexpectedEof,
                        format!("the object ended {left} bytes short of the range"),
                    )),
                    (inner, 0),
                )),
            }
        },
    ))
}

fn etag_of(h: &axum::http::HeaderMap) -> String {
    h.get(axum::http::header::ETAG)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .trim_matches('"')
        .to_string()
}

fn error_code(body: &[u8]) -> Option<String> {
    xml_tag(&String::from_utf8_lossy(body), "Code").map(xml_unescape)
}

/// `HTTP 403 SignatureDoesNotMatch: message` from an S3 error answer.
fn describe(status: u16, body: &[u8]) -> String {
    let text = String::from_utf8_lossy(body);
    match (xml_tag(&text, "Code"), xml_tag(&text, "Message")) {
        (Some(c), Some(m)) => format!("HTTP {status} {}: {}", xml_unescape(c), xml_unescape(m)),
        (Some(c), None) => format!("HTTP {status} {}", xml_unescape(c)),
        _ => format!("HTTP {status}"),
    }
}

/// The text of the first `<name>...</name>` in `xml`.
fn xml_tag<'a>(xml: &'a str, name: &str) -> Option<&'a str> {
    let open = format!("<{name}>");
    let close = format!("</{name}>");
    let start = xml.find(&open)? + open.len();
    let end = xml[start..].find(&close)? + start;
    Some(&xml[start..end])
}

/// The texts of every `<name>...</name>` in `xml`.
fn xml_blocks<'a>(xml: &'a str, name: &str) -> Vec<&'a str> {
    let open = format!("<{name}>");
    let close = format!("</{name}>");
    let mut out = Vec::new();
    let mut rest = xml;
    while let Some(s) = rest.find(&open) {
        let after = &rest[s + open.len()..];
        let Some(e) = after.find(&close) else { break };
        out.push(&after[..e]);
        rest = &after[e + close.len()..];
    }
    out
}

fn xml_unescape(s: &str) -> String {
    s.replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&#34;", "\"")
        .replace("&#39;", "'")
        .replace("&amp;", "&")
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env<'a>(pairs: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| {
            pairs
                .iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    }

    #[test]
    fn an_s3_location_takes_its_bucket_prefix_and_settings() {
        let e = [
            ("LIDARMILL_S3_ENDPOINT", "http://127.0.0.1:9000/"),
            ("AWS_ACCESS_KEY_ID", "ak"),
            ("AWS_SECRET_ACCESS_KEY", "sk"),
            ("AWS_REGION", "eu-west-1"),
        ];
        let c = S3Config::from_url("s3://survey-data/lidarmill/prod/", env(&e))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(c.bucket, "survey-data");
        assert_eq!(c.prefix, "lidarmill/prod");
        assert_eq!(c.endpoint.as_deref(), Some("http://127.0.0.1:9000"));
        assert_eq!(c.region, "eu-west-1");
        let b = Bucket::new(c).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(b.location(), "s3://survey-data/lidarmill/prod");
        assert_eq!(b.host, "127.0.0.1:9000");
        assert_eq!(b.full_key("files/a"), "lidarmill/prod/files/a");
        // AWS itself: virtual-hosted, the region's host
        let aws =
            S3Config::from_url("s3://survey-data", env(&e[1..])).unwrap_or_else(|e| panic!("{e}"));
        let b = Bucket::new(aws).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(b.origin, "https://survey-data.s3.eu-west-1.amazonaws.com");
        assert_eq!(b.host, "survey-data.s3.eu-west-1.amazonaws.com");
        // no region given: us-east-1
        let plain =
            S3Config::from_url("s3://survey-data", env(&e[1..3])).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(plain.region, "us-east-1");
    }

    #[test]
    fn a_bad_s3_location_is_refused_saying_why() {
        let e = [("AWS_ACCESS_KEY_ID", "ak"), ("AWS_SECRET_ACCESS_KEY", "sk")];
        for (url, why) in [
            ("s3://Upper/x", "not a bucket name"),
            ("s3://ab", "not a bucket name"),
            ("s3://bucket-1/a/../b", ".."),
            ("gs://bucket/x", "s3://bucket/prefix"),
        ] {
            let err = S3Config::from_url(url, env(&e))
                .err()
                .map(|e| e.to_string());
            assert!(
                err.as_deref()
                    .is_some_and(|t| t.contains(why) && t.contains(url)),
                "{url}: {err:?}"
            );
        }
        let err = S3Config::from_url("s3://bucket-1", env(&e[..1]))
            .err()
            .map(|e| e.to_string());
        assert!(err.is_some_and(|t| t.contains("AWS_SECRET_ACCESS_KEY")));
        let with_path = [("AWS_ENDPOINT_URL", "http://h:9000/x"), e[0], e[1]];
        let err = S3Config::from_url("s3://bucket-1", env(&with_path))
            .err()
            .map(|e| e.to_string());
        assert!(err.is_some_and(|t| t.contains("has a path")));
    }

    #[test]
    fn s3_answers_are_read_for_their_code_keys_and_tokens() {
        let body = b"<?xml version=\"1.0\"?><Error><Code>NoSuchKey</Code>\
            <Message>The key &amp; more</Message></Error>";
        assert_eq!(describe(404, body), "HTTP 404 NoSuchKey: The key & more");
        let list = "<ListBucketResult><IsTruncated>true</IsTruncated>\
            <Contents><Key>p/a&amp;b</Key><Size>3</Size><ETag>&quot;e1&quot;</ETag></Contents>\
            <Contents><Key>p/c</Key><Size>5</Size></Contents>\
            <NextContinuationToken>t+1</NextContinuationToken></ListBucketResult>";
        let items = xml_blocks(list, "Contents");
        assert_eq!(items.len(), 2);
        assert_eq!(
            xml_tag(items[0], "Key").map(xml_unescape).as_deref(),
            Some("p/a&b")
        );
        assert_eq!(xml_tag(items[1], "Size"), Some("5"));
        assert_eq!(xml_tag(list, "NextContinuationToken"), Some("t+1"));
        assert_eq!(xml_escape("\"a&b\""), "&quot;a&amp;b&quot;");
    }
}
