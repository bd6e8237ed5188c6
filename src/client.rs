//! A small HTTP/1.1 client over hyper, for what lidarmill itself calls: the service from
//! `lidarmill demo`, callbacks to integrators, and the tests and benchmarks. `http://` only.

use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, HeaderName, HeaderValue, Method, Request, Response};
use http_body_util::BodyExt;
use hyper::body::Incoming;
use hyper::client::conn::http1::SendRequest;
use hyper_util::rt::TokioIo;
use std::time::Duration;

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
}

/// `http://host:port/path` split.
#[derive(Clone, Debug)]
pub struct Target {
    pub authority: String,
    pub path: String,
}

pub fn parse_url(url: &str) -> Result<Target, ClientError> {
    let rest = url
        .strip_prefix("http://")
        .ok_or_else(|| ClientError::Url {
            url: url.into(),
            message: "only http:// URLs are supported".into(),
        })?;
    let (auth, path) = match rest.find(['/', '?']) {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    if auth.is_empty() {
        return Err(ClientError::Url {
            url: url.into(),
            message: "no host".into(),
        });
    }
    let authority = if auth.contains(':') && !auth.ends_with(']') {
        auth.to_string()
    } else {
        format!("{auth}:80")
    };
    let path = if path.starts_with('?') {
        format!("/{path}")
    } else {
        path.to_string()
    };
    Ok(Target { authority, path })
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

/// One kept-alive connection.
pub struct Conn {
    sender: SendRequest<Body>,
    authority: String,
}

impl Conn {
    pub async fn open(authority: &str) -> Result<Conn, ClientError> {
        let stream = tokio::net::TcpStream::connect(authority)
            .await
            .map_err(|source| ClientError::Connect {
                addr: authority.into(),
                source,
            })?;
        let _ = stream.set_nodelay(true);
        let (sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
            .await
            .map_err(|e| ClientError::Http(e.to_string()))?;
        tokio::spawn(async move {
            let _ = conn.await;
        });
        Ok(Conn {
            sender,
            authority: authority.into(),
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
        let mut req = Request::builder()
            .method(method)
            .uri(path)
            .body(body)
            .map_err(|e| ClientError::Http(e.to_string()))?;
        let h = req.headers_mut();
        if let Ok(v) = HeaderValue::from_str(&self.authority) {
            h.insert(axum::http::header::HOST, v);
        }
        for (k, v) in headers {
            let name = HeaderName::from_bytes(k.as_bytes())
                .map_err(|e| ClientError::Http(e.to_string()))?;
            let value = HeaderValue::from_str(v).map_err(|e| ClientError::Http(e.to_string()))?;
            h.insert(name, value);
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
#[derive(Clone, Debug)]
pub struct Client {
    pub authority: String,
    pub token: Option<String>,
}

impl Client {
    /// `base` is `http://host:port`.
    pub fn new(base: &str, token: Option<String>) -> Result<Client, ClientError> {
        let t = parse_url(base)?;
        Ok(Client {
            authority: t.authority,
            token,
        })
    }

    /// `http://host:port`.
    pub fn base_url(&self) -> String {
        format!("http://{}", self.authority)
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
        let mut conn = Conn::open(&self.authority).await?;
        let h = self.headers(headers);
        let refs: Vec<(&str, String)> = h.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
        conn.send(method, path, &refs, body).await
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
    fn urls_split_into_authority_and_path() {
        let t = parse_url("http://127.0.0.1:8080/hook?x=1").unwrap();
        assert_eq!(t.authority, "127.0.0.1:8080");
        assert_eq!(t.path, "/hook?x=1");
        let t = parse_url("http://example.org").unwrap();
        assert_eq!(t.authority, "example.org:80");
        assert_eq!(t.path, "/");
        assert!(parse_url("https://example.org").is_err());
    }
}
