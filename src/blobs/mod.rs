//! Bytes by key, behind one interface: a local folder (the embedded default) or an
//! S3-compatible bucket ([`s3`]), so that the service's files (uploads, artifacts) can live
//! where several hosts reach them.
//!
//! [`Storage::open`] takes a folder or `s3://bucket/prefix` (endpoint and keys from the
//! environment, [`s3::S3Config::from_url`]). Keys are `/`-separated relative paths with no
//! empty, `.` or `..` part ([`check_key`]); under a folder a key is the file at that relative
//! path. An object is written whole or not at all: to a temporary file renamed into place (and
//! synced) in a folder, by one `PUT` or a completed multipart upload in a bucket, so a reader
//! never sees half an object. Reads are by byte range, streamed, so that a worker or a
//! download takes what it needs without copying the object first.

pub mod input;
pub mod s3;
pub mod sigv4;

use axum::body::Bytes;
use futures_util::StreamExt;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use tokio::io::{AsyncReadExt, AsyncSeekExt, AsyncWriteExt};

/// Why a storage operation failed; the message names the object or file.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{location}: {message}")]
    Remote { location: String, message: String },
    #[error("storage {spec:?}: {message}")]
    Spec { spec: String, message: String },
    #[error("bad key {key:?}: {message}")]
    Key { key: String, message: String },
}

/// An object's key, size and ETag (the server's; a local file's is its size and time).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ObjectInfo {
    pub key: String,
    pub bytes: u64,
    pub etag: String,
    /// When it was last written (ms since 1970), where known: a listing's `LastModified`, a
    /// local file's time.
    pub modified_ms: Option<i64>,
}

/// Bytes as they arrive.
pub type ByteStream =
    Pin<Box<dyn futures_util::Stream<Item = Result<Bytes, std::io::Error>> + Send>>;

/// Where objects live.
#[derive(Clone, Debug)]
pub enum Storage {
    Local(PathBuf),
    S3(Box<s3::Bucket>),
}

/// Refuses a key that is not a relative `/`-separated path of plain parts.
pub fn check_key(key: &str) -> Result<(), BlobError> {
    let bad = |message: &str| BlobError::Key {
        key: key.to_string(),
        message: message.to_string(),
    };
    if key.is_empty() || key.len() > 900 {
        return Err(bad("a key has 1 to 900 bytes"));
    }
    if key
        .split('/')
        .any(|p| p.is_empty() || p == "." || p == "..")
    {
        return Err(bad("a key's parts are not empty, . or .."));
    }
    if key.chars().any(|c| c.is_control() || c == '\\') {
        return Err(bad("a key has no control characters or backslashes"));
    }
    Ok(())
}

/// A local range is read in pieces of this size.
const READ_CHUNK_BYTES: usize = 1 << 20;

impl Storage {
    /// A folder, or `s3://bucket/prefix` with its settings from the environment.
    pub fn open(spec: &str) -> Result<Storage, BlobError> {
        if spec.starts_with("s3://") {
            let c = s3::S3Config::from_url(spec, |k| std::env::var(k).ok())?;
            return Ok(Storage::S3(Box::new(s3::Bucket::new(c)?)));
        }
        if spec.contains("://") {
            return Err(BlobError::Spec {
                spec: spec.to_string(),
                message: "a storage is a folder or s3://bucket/prefix".into(),
            });
        }
        Ok(Storage::Local(PathBuf::from(spec)))
    }

    /// Checks that the storage can be used: a folder is made if missing, a bucket must answer
    /// a listing ([`s3::Bucket::check_access`]).
    pub async fn check(&self) -> Result<(), BlobError> {
        match self {
            Storage::Local(root) => tokio::fs::create_dir_all(root)
                .await
                .map_err(|e| io_error(root, e)),
            Storage::S3(b) => b.check_access().await,
        }
    }

    /// The folder's path or the bucket's `s3://` location.
    pub fn location(&self) -> String {
        match self {
            Storage::Local(root) => root.display().to_string(),
            Storage::S3(b) => b.location(),
        }
    }

    /// The file of `key` (checked by the caller) under `root`.
    fn local_path(root: &Path, key: &str) -> PathBuf {
        root.join(key)
    }

    /// Writes `bytes` as the object `key`, whole.
    pub async fn put_bytes(&self, key: &str, bytes: Bytes) -> Result<ObjectInfo, BlobError> {
        check_key(key)?;
        match self {
            Storage::Local(root) => {
                let path = Self::local_path(root, key);
                let len = bytes.len() as u64;
                write_whole(&path, |tmp| async move {
                    let mut f = tokio::fs::File::create(&tmp).await?;
                    f.write_all(&bytes).await?;
                    f.sync_all().await
                })
                .await?;
                local_info(key, &path)
                    .await
                    .map(|i| ObjectInfo { bytes: len, ..i })
            }
            Storage::S3(b) => b.put_bytes(key, bytes).await,
        }
    }

    /// Writes the file at `path` as the object `key`, whole, streamed from the file.
    pub async fn put_file(&self, key: &str, path: &Path) -> Result<ObjectInfo, BlobError> {
        check_key(key)?;
        match self {
            Storage::Local(root) => {
                let dest = Self::local_path(root, key);
                let src = path.to_path_buf();
                write_whole(&dest, |tmp| async move {
                    tokio::fs::copy(&src, &tmp).await?;
                    tokio::fs::File::open(&tmp).await?.sync_all().await
                })
                .await?;
                local_info(key, &dest).await
            }
            Storage::S3(b) => b.put_file(key, path).await,
        }
    }

    /// The object's size and ETag, `None` when there is none.
    pub async fn head(&self, key: &str) -> Result<Option<ObjectInfo>, BlobError> {
        check_key(key)?;
        match self {
            Storage::Local(root) => {
                let path = Self::local_path(root, key);
                match tokio::fs::metadata(&path).await {
                    Ok(m) if m.is_file() => local_info(key, &path).await.map(Some),
                    Ok(_) => Ok(None),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(io_error(&path, e)),
                }
            }
            Storage::S3(b) => b.head(key).await,
        }
    }

    /// `len` bytes of the object from `start`, streamed; an error if the object is shorter.
    pub async fn get_range(
        &self,
        key: &str,
        start: u64,
        len: u64,
    ) -> Result<ByteStream, BlobError> {
        check_key(key)?;
        match self {
            Storage::Local(root) => file_range(&Self::local_path(root, key), start, len).await,
            Storage::S3(b) => b.get_range(key, start, len).await,
        }
    }

    /// The range read whole into memory.
    pub async fn read_range(&self, key: &str, start: u64, len: u64) -> Result<Vec<u8>, BlobError> {
        let mut s = self.get_range(key, start, len).await?;
        let mut out = Vec::with_capacity(len.min(64 << 20) as usize);
        while let Some(b) = s.next().await {
            out.extend_from_slice(&b.map_err(|e| BlobError::Io {
                path: format!("{}/{key}", self.location()),
                source: e,
            })?);
        }
        Ok(out)
    }

    /// The whole object copied to the local file `dest` (written whole, then renamed into
    /// place); its size.
    pub async fn download(&self, key: &str, dest: &Path) -> Result<u64, BlobError> {
        let info = self.head(key).await?.ok_or_else(|| BlobError::Remote {
            location: format!("{}/{key}", self.location()),
            message: "no such object".into(),
        })?;
        let mut s = self.get_range(key, 0, info.bytes).await?;
        let location = self.location();
        write_whole(dest, |tmp| async move {
            let mut f = tokio::fs::File::create(&tmp).await?;
            while let Some(b) = s.next().await {
                f.write_all(&b.map_err(|e| {
                    std::io::Error::new(e.kind(), format!("{location}/{key}: {e}"))
                })?)
                .await?;
            }
            f.sync_all().await
        })
        .await?;
        Ok(info.bytes)
    }

    /// Deletes the object; none there is no error.
    pub async fn delete(&self, key: &str) -> Result<(), BlobError> {
        check_key(key)?;
        match self {
            Storage::Local(root) => {
                let path = Self::local_path(root, key);
                match tokio::fs::remove_file(&path).await {
                    Ok(()) => Ok(()),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
                    Err(e) => Err(io_error(&path, e)),
                }
            }
            Storage::S3(b) => b.delete(key).await,
        }
    }

    /// Every object under the folder-like `prefix` (`a/b` lists `a/b/...`), in key order.
    pub async fn list(&self, prefix: &str) -> Result<Vec<ObjectInfo>, BlobError> {
        check_key(prefix)?;
        match self {
            Storage::Local(root) => {
                let base = Self::local_path(root, prefix);
                let mut out = Vec::new();
                let mut stack = vec![(base, prefix.to_string())];
                while let Some((dir, key)) = stack.pop() {
                    let mut rd = match tokio::fs::read_dir(&dir).await {
                        Ok(rd) => rd,
                        Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                        Err(e) => return Err(io_error(&dir, e)),
                    };
                    while let Some(entry) = rd.next_entry().await.map_err(|e| io_error(&dir, e))? {
                        let name = entry.file_name().to_string_lossy().to_string();
                        if name.starts_with(".tmp-") {
                            continue;
                        }
                        let k = format!("{key}/{name}");
                        let t = entry.file_type().await.map_err(|e| io_error(&dir, e))?;
                        if t.is_dir() {
                            stack.push((entry.path(), k));
                        } else if t.is_file() {
                            out.push(local_info(&k, &entry.path()).await?);
                        }
                    }
                }
                out.sort_by(|a, b| a.key.cmp(&b.key));
                Ok(out)
            }
            Storage::S3(b) => b.list(&format!("{prefix}/")).await,
        }
    }

    /// Deletes every object under `prefix`; how many there were.
    pub async fn delete_prefix(&self, prefix: &str) -> Result<usize, BlobError> {
        let objects = self.list(prefix).await?;
        for o in &objects {
            self.delete(&o.key).await?;
        }
        if let Storage::Local(root) = self {
            let dir = Self::local_path(root, prefix);
            match tokio::fs::remove_dir_all(&dir).await {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io_error(&dir, e)),
            }
        }
        Ok(objects.len())
    }
}

/// `len` bytes of the file at `path` from `start`, streamed in pieces of [`READ_CHUNK_BYTES`]; the
/// stream fails, naming the file, if the file is shorter.
pub async fn file_range(path: &Path, start: u64, len: u64) -> Result<ByteStream, BlobError> {
    let mut file = tokio::fs::File::open(path)
        .await
        .map_err(|e| io_error(path, e))?;
    if start > 0 {
        file.seek(std::io::SeekFrom::Start(start))
            .await
            .map_err(|e| io_error(path, e))?;
    }
    let shown = path.display().to_string();
    Ok(Box::pin(futures_util::stream::unfold(
        (file, len, shown),
        |(mut file, left, shown)| async move {
            if left == 0 {
                return None;
            }
            let mut buf = vec![0u8; READ_CHUNK_BYTES.min(left as usize)];
            match file.read(&mut buf).await {
                Ok(0) => Some((
                    Err(std::io::Error::new(
                        std::io::ErrorKind::UnexpectedEof,
                        format!("{shown}: {left} bytes short of the range"),
                    )),
                    (file, 0, shown),
                )),
                Ok(n) => {
                    buf.truncate(n);
                    Some((Ok(Bytes::from(buf)), (file, left - n as u64, shown)))
                }
                Err(e) => Some((
                    Err(std::io::Error::new(e.kind(), format!("{shown}: {e}"))),
                    (file, 0, shown),
                )),
            }
        },
    )))
}

fn io_error(path: &Path, e: std::io::Error) -> BlobError {
    BlobError::Io {
        path: path.display().to_string(),
        source: e,
    }
}

async fn local_info(key: &str, path: &Path) -> Result<ObjectInfo, BlobError> {
    let m = tokio::fs::metadata(path)
        .await
        .map_err(|e| io_error(path, e))?;
    let mtime = m
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    Ok(ObjectInfo {
        key: key.to_string(),
        bytes: m.len(),
        etag: format!("{:x}-{mtime:x}", m.len()),
        modified_ms: Some((mtime / 1_000_000) as i64),
    })
}

/// Writes `dest` whole: `write` fills a temporary file beside it, which is then renamed over
/// `dest` and the folder synced; the temporary file is removed if anything fails.
async fn write_whole<F, Fut>(dest: &Path, write: F) -> Result<(), BlobError>
where
    F: FnOnce(PathBuf) -> Fut,
    Fut: std::future::Future<Output = std::io::Result<()>>,
{
    let dir = dest.parent().unwrap_or(Path::new("."));
    tokio::fs::create_dir_all(dir)
        .await
        .map_err(|e| io_error(dir, e))?;
    let name = dest
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let tmp = dir.join(format!(".tmp-{}-{name}", uuid::Uuid::now_v7().simple()));
    let result = async {
        write(tmp.clone()).await?;
        tokio::fs::rename(&tmp, dest).await?;
        tokio::fs::File::open(dir).await?.sync_all().await
    }
    .await;
    if let Err(e) = result {
        let _ = tokio::fs::remove_file(&tmp).await;
        return Err(io_error(dest, e));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_plain_relative_paths() {
        for good in ["files/f1/u-a.las", "a", "artifacts/j/3/points.laz"] {
            assert!(check_key(good).is_ok(), "{good}");
        }
        for bad in ["", "/abs", "a//b", "a/../b", "./a", "a/", "a\\b", "a\nb"] {
            assert!(check_key(bad).is_err(), "{bad:?}");
        }
        let long = "a".repeat(901);
        assert!(check_key(&long).is_err());
    }

    #[test]
    fn a_storage_is_a_folder_or_an_s3_location() {
        assert!(matches!(
            Storage::open("/var/lib/lidarmill"),
            Ok(Storage::Local(_))
        ));
        let e = Storage::open("gs://bucket/x").err().map(|e| e.to_string());
        assert!(e.is_some_and(|t| t.contains("s3://bucket/prefix")));
    }
}
