//! An HTTP/1.1 client, for what lidarmill itself calls: the service from `lidarmill demo`,
//! callbacks to integrators, and the tests and benchmarks. `http://` and `https://`.
//!
//! [`Client`] and callbacks send through hyper-util's client (connections, `Host`, the request
//! target), [`Conn`] holds one connection of hyper's own; both over a [`Connector`]: the host is looked up once, the addresses are checked by
//! [`crate::jobs::egress`] when the caller asks for it, and the connection is opened to those
//! very addresses, each within a connect timeout; for `https://`, hyper-rustls runs TLS over it
//! with rustls (the `ring` provider), the certificate checked against the web PKI roots of
//! `webpki-roots` and any roots given ([`tls_config`]). Redirects are never followed: a 3xx
//! comes back as the answer.
//!
//! Two small parts stay written here: [`read_events`], as neither hyper nor hyper-util reads
//! server-sent events and their framing is a few lines, and [`file_body`], a file streamed as
//! a body in 1 MiB chunks, which otherwise would take tokio-util for one adapter.

use crate::jobs::egress;
use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, HeaderName, HeaderValue, Method, Request, Response, Uri};
use http_body_util::BodyExt;
use hyper::body::Incoming;
use hyper::client::conn::http1::SendRequest;
use hyper_rustls::HttpsConnector;
use hyper_util::client::legacy;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use rustls_pki_types::CertificateDer;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::net::TcpStream;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("{url}: {message}")]
    Url { url: String, message: String },
    #[error("connecting to {addr}: {source}")]
    Connect {
        addr: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Http(String),
    #[error("timed out after {0:?}")]
    Timeout(Duration),
    #[error("TLS roots: {0}")]
    Tls(String),
}

/// Time a connection may take to open, per address.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// A URL split: `https`, `host` (an IPv6 literal in brackets), `port`, `authority` (always
/// `host:port`) and `path` (with the query; `/` when empty).
#[derive(Clone, Debug)]
pub struct Target {
    pub https: bool,
    pub host: String,
    pub port: u16,
    pub authority: String,
    pub path: String,
}

impl Target {
    /// `scheme://host:port`.
    pub fn origin(&self) -> String {
        let scheme = if self.https { "https" } else { "http" };
        format!("{scheme}://{}", self.authority)
    }
}

/// Splits an `http://` or `https://` URL; no user information, no fragment.
pub fn parse_url(url: &str) -> Result<Target, ClientError> {
    let bad = |message: &str| ClientError::Url {
        url: url.into(),
        message: message.into(),
    };
    let uri: Uri = url
        .parse()
        .map_err(|e: axum::http::uri::InvalidUri| bad(&format!("not a URL ({e})")))?;
    let https = match uri.scheme_str() {
        Some("http") => false,
        Some("https") => true,
        _ => return Err(bad("only http:// and https:// URLs are supported")),
    };
    let authority = uri.authority().ok_or_else(|| bad("no host"))?;
    if authority.as_str().contains('@') {
        return Err(bad("user information in the URL is not supported"));
    }
    let host = authority.host();
    if host.is_empty() {
        return Err(bad("no host"));
    }
    if url.contains('#') {
        return Err(bad("a fragment is not sent; leave it out"));
    }
    let port = uri.port_u16().unwrap_or(if https { 443 } else { 80 });
    let path = match uri.path_and_query().map(|p| p.as_str()) {
        None | Some("") => "/".to_string(),
        Some(p) if p.starts_with('?') => format!("/{p}"),
        Some(p) => p.to_string(),
    };
    Ok(Target {
        https,
        host: host.to_string(),
        port,
        authority: format!("{host}:{port}"),
        path,
    })
}

/// Reads PEM certificates (`-----BEGIN CERTIFICATE-----`) from a file, to be trusted as roots.
pub fn read_pem_roots(path: &std::path::Path) -> Result<Vec<CertificateDer<'static>>, ClientError> {
    use rustls_pki_types::pem::PemObject;
    let what =
        |e: rustls_pki_types::pem::Error| ClientError::Tls(format!("{}: {e}", path.display()));
    let certs = CertificateDer::pem_file_iter(path)
        .map_err(what)?
        .collect::<Result<Vec<_>, _>>()
        .map_err(what)?;
    if certs.is_empty() {
        return Err(ClientError::Tls(format!(
            "{}: no PEM certificate in the file",
            path.display()
        )));
    }
    Ok(certs)
}

/// The rustls client configuration: the `ring` provider, its safe protocol versions, the web PKI
/// roots of `webpki-roots` and `extra_roots`, no client certificate.
pub fn tls_config(
    extra_roots: &[CertificateDer<'static>],
) -> Result<rustls::ClientConfig, ClientError> {
    let mut roots = rustls::RootCertStore {
        roots: webpki_roots::TLS_SERVER_ROOTS.to_vec(),
    };
    for cert in extra_roots {
        roots
            .add(cert.clone())
            .map_err(|e| ClientError::Tls(format!("an extra root certificate: {e}")))?;
    }
    // ring has no post-quantum key exchange, hence rustls's deprecation note; aws-lc-rs has,
    // but building it takes cmake and a C toolchain
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    Ok(
        rustls::ClientConfig::builder_with_provider(Arc::new(provider))
            .with_safe_default_protocol_versions()
            .map_err(|e| ClientError::Tls(e.to_string()))?
            .with_root_certificates(roots)
            .with_no_client_auth(),
    )
}

/// The configuration with the web PKI roots alone, made once.
fn web_pki() -> Result<Arc<rustls::ClientConfig>, ClientError> {
    static CONFIG: OnceLock<Arc<rustls::ClientConfig>> = OnceLock::new();
    if let Some(c) = CONFIG.get() {
        return Ok(c.clone());
    }
    let c = Arc::new(tls_config(&[])?);
    Ok(CONFIG.get_or_init(|| c).clone())
}

/// Which addresses a [`Connector`] may open connections to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Egress {
    /// Any (the service's own clients, which are told where the service is).
    Any,
    /// Those [`egress::resolve`] lets through.
    Checked { allow_private: bool },
}

/// Opens TCP connections for hyper-util's client: one lookup of the URI's host, the addresses
/// checked under its [`Egress`], then each address tried in turn within the connect timeout.
#[derive(Clone, Debug)]
pub struct Connector {
    pub egress: Egress,
    pub connect_timeout: Duration,
}

impl Connector {
    async fn connect(self, uri: Uri) -> std::io::Result<TokioIo<TcpStream>> {
        let host = uri
            .host()
            .ok_or_else(|| std::io::Error::other(format!("{uri}: no host")))?;
        let https = uri.scheme_str() == Some("https");
        let port = uri.port_u16().unwrap_or(if https { 443 } else { 80 });
        let addrs: Vec<SocketAddr> = match self.egress {
            Egress::Any => egress::lookup(host, port).await,
            Egress::Checked { allow_private } => egress::resolve(host, port, allow_private).await,
        }
        .map_err(std::io::Error::other)?;
        let mut last = None;
        for addr in addrs {
            match tokio::time::timeout(self.connect_timeout, TcpStream::connect(addr)).await {
                Ok(Ok(stream)) => {
                    let _ = stream.set_nodelay(true);
                    return Ok(TokioIo::new(stream));
                }
                Ok(Err(e)) => last = Some(std::io::Error::new(e.kind(), format!("{addr}: {e}"))),
                Err(_) => {
                    last = Some(std::io::Error::new(
                        std::io::ErrorKind::TimedOut,
                        format!("{addr}: no connection within {:?}", self.connect_timeout),
                    ))
                }
            }
        }
        Err(last.unwrap_or_else(|| std::io::Error::other(format!("{host}: no address"))))
    }
}

impl tower_service::Service<Uri> for Connector {
    type Response = TokioIo<TcpStream>;
    type Error = std::io::Error;
    type Future = Pin<Box<dyn Future<Output = std::io::Result<TokioIo<TcpStream>>> + Send>>;

    fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, uri: Uri) -> Self::Future {
        Box::pin(self.clone().connect(uri))
    }
}

/// hyper-util's client over a [`Connector`] and TLS.
pub type Http = legacy::Client<HttpsConnector<Connector>, Body>;

/// A client over `connector` and `tls`, keeping at most `idle_per_host` idle connections
/// for reuse (0: a connection per request).
pub fn http_client(
    connector: Connector,
    tls: Arc<rustls::ClientConfig>,
    idle_per_host: usize,
) -> Http {
    legacy::Client::builder(TokioExecutor::new())
        .pool_timer(TokioTimer::new())
        .pool_max_idle_per_host(idle_per_host)
        .build(HttpsConnector::from((connector, tls)))
}

/// An error's causes joined by `: `, each said once (a cause whose text an earlier one holds
/// is left out); the error's own text when it has no cause.
pub fn error_causes(e: &dyn std::error::Error) -> String {
    let mut causes: Vec<String> = Vec::new();
    let mut cur = e.source();
    while let Some(c) = cur {
        let text = c.to_string();
        if !causes.iter().any(|t| t.contains(&text)) {
            causes.push(text);
        }
        cur = c.source();
    }
    if causes.is_empty() {
        e.to_string()
    } else {
        causes.join(": ")
    }
}

/// An error of hyper-util's client with its causes (the top one only says which step).
fn client_error(origin: &str, e: legacy::Error) -> ClientError {
    let detail = error_causes(&e);
    if e.is_connect() {
        ClientError::Connect {
            addr: origin.into(),
            source: std::io::Error::other(detail),
        }
    } else {
        ClientError::Http(detail)
    }
}

/// A request to `origin` + `path` with `headers`.
fn build_request(
    method: Method,
    origin: &str,
    path: &str,
    headers: &[(&str, String)],
    body: Body,
) -> Result<Request<Body>, ClientError> {
    let mut req = Request::builder()
        .method(method)
        .uri(format!("{origin}{path}"))
        .body(body)
        .map_err(|e| ClientError::Http(e.to_string()))?;
    let h = req.headers_mut();
    for (k, v) in headers {
        let name =
            HeaderName::from_bytes(k.as_bytes()).map_err(|e| ClientError::Http(e.to_string()))?;
        let value = HeaderValue::from_str(v).map_err(|e| ClientError::Http(e.to_string()))?;
        h.insert(name, value);
    }
    Ok(req)
}

/// Sends `req` through `http`; the answer's body is left to stream.
pub async fn send_request(
    http: &Http,
    origin: &str,
    req: Request<Body>,
) -> Result<Response<Incoming>, ClientError> {
    http.request(req).await.map_err(|e| client_error(origin, e))
}

/// A whole answer.
#[derive(Debug)]
pub struct Reply {
    pub status: u16,
    pub headers: HeaderMap,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or(serde_json::Value::Null)
    }
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }
}

/// One kept-alive connection, opened at once: hyper's connection API over a stream of the
/// [`Connector`], without the pool's bookkeeping per request (the benchmarks hold 200 of them).
pub struct Conn {
    sender: SendRequest<Body>,
    authority: String,
}

impl Conn {
    /// To `http://authority`.
    pub async fn open(authority: &str) -> Result<Conn, ClientError> {
        Conn::open_url(&format!("http://{authority}")).await
    }

    /// To the origin of `url`, `http://` or `https://` (a certificate of the web PKI).
    pub async fn open_url(url: &str) -> Result<Conn, ClientError> {
        let t = parse_url(url)?;
        let connect_error = |e: Box<dyn std::error::Error + Send + Sync>| ClientError::Connect {
            addr: t.authority.clone(),
            source: std::io::Error::other(e),
        };
        let mut connector = HttpsConnector::from((
            Connector {
                egress: Egress::Any,
                connect_timeout: CONNECT_TIMEOUT,
            },
            web_pki()?,
        ));
        let uri: Uri = t
            .origin()
            .parse()
            .map_err(|e: axum::http::uri::InvalidUri| ClientError::Http(e.to_string()))?;
        std::future::poll_fn(|cx| tower_service::Service::poll_ready(&mut connector, cx))
            .await
            .map_err(connect_error)?;
        let io = tower_service::Service::call(&mut connector, uri)
            .await
            .map_err(connect_error)?;
        let (sender, conn) = hyper::client::conn::http1::handshake(io)
            .await
            .map_err(|e| ClientError::Http(e.to_string()))?;
        tokio::spawn(async move {
            let _ = conn.await;
        });
        Ok(Conn {
            sender,
            authority: t.authority,
        })
    }

    /// Sends a request; the answer's body is left to stream.
    pub async fn send(
        &mut self,
        method: Method,
        path: &str,
        headers: &[(&str, String)],
        body: Body,
    ) -> Result<Response<Incoming>, ClientError> {
        let mut req = build_request(method, "", path, headers, body)?;
        if let Ok(v) = HeaderValue::from_str(&self.authority) {
            req.headers_mut().insert(axum::http::header::HOST, v);
        }
        self.sender
            .ready()
            .await
            .map_err(|e| ClientError::Http(e.to_string()))?;
        self.sender
            .send_request(req)
            .await
            .map_err(|e| ClientError::Http(e.to_string()))
    }

    /// Sends a request and reads the whole answer.
    pub async fn request(
        &mut self,
        method: Method,
        path: &str,
        headers: &[(&str, String)],
        body: Body,
    ) -> Result<Reply, ClientError> {
        let resp = self.send(method, path, headers, body).await?;
        collect(resp).await
    }
}

/// Reads a streamed answer whole.
pub async fn collect(resp: Response<Incoming>) -> Result<Reply, ClientError> {
    let status = resp.status().as_u16();
    let headers = resp.headers().clone();
    let body = resp
        .into_body()
        .collect()
        .await
        .map_err(|e| ClientError::Http(e.to_string()))?
        .to_bytes()
        .to_vec();
    Ok(Reply {
        status,
        headers,
        body,
    })
}

/// A client for one service, with its API key; a connection per call.
#[derive(Clone)]
pub struct Client {
    pub authority: String,
    pub token: Option<String>,
    https: bool,
    http: Http,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("base", &self.base_url())
            .field("token", &self.token.as_ref().map(|_| "..."))
            .finish()
    }
}

impl Client {
    /// `base` is `http://host:port` or `https://host:port` (a certificate of the web PKI).
    pub fn new(base: &str, token: Option<String>) -> Result<Client, ClientError> {
        let t = parse_url(base)?;
        let connector = Connector {
            egress: Egress::Any,
            connect_timeout: CONNECT_TIMEOUT,
        };
        Ok(Client {
            authority: t.authority,
            token,
            https: t.https,
            http: http_client(connector, web_pki()?, 0),
        })
    }

    /// `http://host:port` (or `https://`).
    pub fn base_url(&self) -> String {
        let scheme = if self.https { "https" } else { "http" };
        format!("{scheme}://{}", self.authority)
    }

    fn headers(&self, extra: &[(&str, String)]) -> Vec<(String, String)> {
        let mut h: Vec<(String, String)> = extra
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        if let Some(t) = &self.token {
            h.push(("authorization".into(), format!("Bearer {t}")));
        }
        h
    }

    pub async fn send(
        &self,
        method: Method,
        path: &str,
        headers: &[(&str, String)],
        body: Body,
    ) -> Result<Response<Incoming>, ClientError> {
        let h = self.headers(headers);
        let refs: Vec<(&str, String)> = h.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
        let origin = self.base_url();
        let req = build_request(method, &origin, path, &refs, body)?;
        send_request(&self.http, &origin, req).await
    }

    pub async fn request(
        &self,
        method: Method,
        path: &str,
        headers: &[(&str, String)],
        body: Body,
    ) -> Result<Reply, ClientError> {
        collect(self.send(method, path, headers, body).await?).await
    }

    pub async fn get(&self, path: &str) -> Result<Reply, ClientError> {
        self.request(Method::GET, path, &[], Body::empty()).await
    }

    pub async fn delete(&self, path: &str) -> Result<Reply, ClientError> {
        self.request(Method::DELETE, path, &[], Body::empty()).await
    }

    /// A JSON body.
    pub async fn json(
        &self,
        method: Method,
        path: &str,
        body: &serde_json::Value,
    ) -> Result<Reply, ClientError> {
        self.request(
            method,
            path,
            &[("content-type", "application/json".into())],
            Body::from(body.to_string()),
        )
        .await
    }

    pub async fn post(&self, path: &str, body: &serde_json::Value) -> Result<Reply, ClientError> {
        self.json(Method::POST, path, body).await
    }

    /// Uploads a file from disk as the body, read in chunks as it is sent.
    pub async fn put_file(&self, path: &str, file: &std::path::Path) -> Result<Reply, ClientError> {
        let body = file_body(file, 0, u64::MAX).await?;
        self.request(
            Method::PUT,
            path,
            &[("content-type", "application/octet-stream".into())],
            body,
        )
        .await
    }
}

/// `len` bytes of a file from `offset`, streamed in 1 MiB chunks.
pub async fn file_body(file: &std::path::Path, offset: u64, len: u64) -> Result<Body, ClientError> {
    use tokio::io::{AsyncReadExt, AsyncSeekExt};
    let mut f = tokio::fs::File::open(file)
        .await
        .map_err(|e| ClientError::Url {
            url: file.display().to_string(),
            message: e.to_string(),
        })?;
    if offset > 0 {
        f.seek(std::io::SeekFrom::Start(offset))
            .await
            .map_err(|e| ClientError::Http(e.to_string()))?;
    }
    let stream = futures_util::stream::unfold((f, len), |(mut f, left)| async move {
        if left == 0 {
            return None;
        }
        let mut buf = vec![0u8; (1usize << 20).min(left.min(usize::MAX as u64) as usize)];
        match f.read(&mut buf).await {
            Ok(0) => None,
            Ok(n) => {
                buf.truncate(n);
                Some((
                    Ok::<Bytes, std::io::Error>(Bytes::from(buf)),
                    (f, left - n as u64),
                ))
            }
            Err(e) => Some((Err(e), (f, 0))),
        }
    });
    Ok(Body::from_stream(stream))
}

/// Reads server-sent events from an answer, calling `on_event(event, data)` for each until it
/// returns false or the stream ends.
pub async fn read_events(
    resp: Response<Incoming>,
    mut on_event: impl FnMut(&str, &str) -> bool,
) -> Result<(), ClientError> {
    let mut body = resp.into_body();
    let mut buf = String::new();
    let (mut event, mut data) = (String::new(), String::new());
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| ClientError::Http(e.to_string()))?;
        let Ok(chunk) = frame.into_data() else {
            continue;
        };
        buf.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(i) = buf.find('\n') {
            let line = buf[..i].trim_end_matches('\r').to_string();
            buf.drain(..=i);
            if line.is_empty() {
                if !data.is_empty() || !event.is_empty() {
                    let name = if event.is_empty() {
                        "message"
                    } else {
                        event.as_str()
                    };
                    if !on_event(name, &data) {
                        return Ok(());
                    }
                }
                event.clear();
                data.clear();
            } else if let Some(v) = line.strip_prefix("event:") {
                event = v.trim().to_string();
            } else if let Some(v) = line.strip_prefix("data:") {
                if !data.is_empty() {
                    data.push('\n');
                }
                data.push_str(v.strip_prefix(' ').unwrap_or(v));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_url;

    #[test]
    fn urls_split_into_scheme_authority_and_path() {
        let t = parse_url("http://127.0.0.1:8080/hook?x=1").unwrap();
        assert!(!t.https);
        assert_eq!(t.authority, "127.0.0.1:8080");
        assert_eq!(t.path, "/hook?x=1");
        let t = parse_url("http://example.org").unwrap();
        assert_eq!(t.authority, "example.org:80");
        assert_eq!(t.path, "/");
        let t = parse_url("https://example.org?a=b").unwrap();
        assert!(t.https);
        assert_eq!((t.host.as_str(), t.port), ("example.org", 443));
        assert_eq!(t.path, "/?a=b");
        assert_eq!(t.origin(), "https://example.org:443");
        let t = parse_url("https://[2001:db8::1]:8443/h").unwrap();
        assert_eq!(t.host, "[2001:db8::1]");
        assert_eq!(t.authority, "[2001:db8::1]:8443");
        for bad in [
            "ftp://example.org/",
            "example.org/hook",
            "http://",
            "https://user:pw@example.org/",
            "http://example.org/#top",
            "http://exa mple.org/",
        ] {
            assert!(parse_url(bad).is_err(), "{bad}");
        }
    }
}
