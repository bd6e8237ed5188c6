//! A job's input files by path, wherever their bytes are: a local file, or an object of a
//! mounted [`Storage`] read by byte range, so that a worker on a host that shares no folder
//! with the API reads a flight's uploads straight from the bucket, without copying them first.
//!
//! [`mount`] says that the paths under a local folder (the data folder's `files/`) stand for
//! the objects under a key prefix of a storage (`files/`). [`Input::open`] then opens such a
//! path as an [`ObjectReader`]: `Read + Seek` over the object, reading it by ranges as the
//! reader moves (a seek costs nothing until the next read). The first range after a seek is
//! [`FIRST_RANGE_BYTES`], and each that follows on where the last ended is twice as long, up to
//! [`RANGE_BYTES`], as a kernel's read-ahead grows: a reader that needs only a header (or the
//! last record) fetches little more than that, one that streams the object fetches it in few
//! requests. Every other path
//! is opened as a local file. A symbolic link is followed to where it points first, so that a
//! job's links that name its inputs by their upload names (`inputs/strip_1.lmr`) lead to the
//! objects as they lead to files.
//!
//! The readers are synchronous (they run on the workers' blocking threads and on rayon's); a
//! range is fetched by a task on the runtime that made the mount, and waited for here. A range
//! that fails is tried again up to [`RANGE_TRIES`] times (a dropped connection, a server that
//! is briefly away); then the read fails with an error that names the object.

use super::Storage;
use std::io::{self, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::Duration;

/// The longest range one read of an object fetches (one `GET` with a `Range`).
pub const RANGE_BYTES: u64 = 8 << 20;

/// The range fetched first, and after a seek.
pub const FIRST_RANGE_BYTES: u64 = 64 << 10;

/// How many times a range is asked for before the read fails.
pub const RANGE_TRIES: u32 = 4;

/// Paths under `dir` that stand for objects under `prefix` of `storage`.
#[derive(Clone)]
struct Mount {
    dir: PathBuf,
    prefix: String,
    storage: Arc<Storage>,
    runtime: tokio::runtime::Handle,
}

fn mounts() -> &'static RwLock<Vec<Mount>> {
    static MOUNTS: RwLock<Vec<Mount>> = RwLock::new(Vec::new());
    &MOUNTS
}

/// From now on, a path `dir/REST` opened by [`Input::open`] is the object `prefix/REST` of
/// `storage`. Replaces an earlier mount of the same folder. The ranges are fetched on the
/// runtime of the caller (which must be in one).
pub fn mount(dir: &Path, prefix: &str, storage: Storage) {
    let Ok(runtime) = tokio::runtime::Handle::try_current() else {
        tracing::error!(dir = %dir.display(), "a mount made outside a runtime is not made");
        return;
    };
    let m = Mount {
        dir: dir.to_path_buf(),
        prefix: prefix.trim_matches('/').to_string(),
        storage: Arc::new(storage),
        runtime,
    };
    let mut all = mounts().write().unwrap_or_else(|e| e.into_inner());
    all.retain(|o| o.dir != m.dir);
    all.push(m);
}

/// Forgets the mount of `dir`, if any: its paths are local files again.
pub fn unmount(dir: &Path) {
    let mut all = mounts().write().unwrap_or_else(|e| e.into_inner());
    all.retain(|o| o.dir != dir);
}

/// The mount and the object key that `path` stands for, if it is under a mounted folder.
fn mounted(path: &Path) -> Option<(Mount, String)> {
    let all = mounts().read().unwrap_or_else(|e| e.into_inner());
    all.iter().find_map(|m| {
        let rest = path.strip_prefix(&m.dir).ok()?;
        let parts: Vec<&str> = rest
            .components()
            .map(|c| match c {
                std::path::Component::Normal(p) => p.to_str(),
                _ => None,
            })
            .collect::<Option<_>>()?;
        if parts.is_empty() {
            return None;
        }
        let key = if m.prefix.is_empty() {
            parts.join("/")
        } else {
            format!("{}/{}", m.prefix, parts.join("/"))
        };
        Some((m.clone(), key))
    })
}

/// Where a symbolic link at `path` points (relative targets from its folder), else `path`.
fn followed(path: &Path) -> PathBuf {
    match std::fs::read_link(path) {
        Ok(target) if target.is_absolute() => target,
        Ok(target) => path.parent().unwrap_or(Path::new("")).join(target),
        Err(_) => path.to_path_buf(),
    }
}

/// An input file, opened.
pub enum Input {
    Local(std::fs::File),
    Object(ObjectReader),
}

impl Input {
    /// Opens `path`: the object it stands for when it is under a mount ([`mount`]; a missing
    /// object is [`io::ErrorKind::NotFound`]), else the local file.
    pub fn open(path: &Path) -> io::Result<Input> {
        match mounted(&followed(path)) {
            Some((m, key)) => ObjectReader::open(m, key).map(Input::Object),
            None => std::fs::File::open(path).map(Input::Local),
        }
    }

    /// The whole size in bytes.
    pub fn len(&self) -> io::Result<u64> {
        match self {
            Input::Local(f) => Ok(f.metadata()?.len()),
            Input::Object(o) => Ok(o.len),
        }
    }

    /// Whether the file is empty.
    pub fn is_empty(&self) -> io::Result<bool> {
        self.len().map(|n| n == 0)
    }
}

impl Read for Input {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self {
            Input::Local(f) => f.read(buf),
            Input::Object(o) => o.read(buf),
        }
    }
}

impl Seek for Input {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        match self {
            Input::Local(f) => f.seek(pos),
            Input::Object(o) => o.seek(pos),
        }
    }
}

/// The size of the file or object at `path` ([`Input::open`]'s rules).
pub fn len(path: &Path) -> io::Result<u64> {
    Input::open(path)?.len()
}

/// The whole file or object at `path` as text, at most `limit` bytes of it.
pub fn read_to_string(path: &Path, limit: u64) -> io::Result<String> {
    let mut text = String::new();
    Input::open(path)?.take(limit).read_to_string(&mut text)?;
    Ok(text)
}

/// `Read + Seek` over an object, by ranges.
pub struct ObjectReader {
    mount: Mount,
    key: String,
    len: u64,
    pos: u64,
    /// The bytes fetched last, from `buf_start`.
    buf: Vec<u8>,
    buf_start: u64,
    /// The length of the next range if it follows on from `buf`.
    next_bytes: u64,
    /// Ranges fetched so far, for tests and logs.
    fetches: u64,
}

impl ObjectReader {
    fn open(mount: Mount, key: String) -> io::Result<ObjectReader> {
        let storage = mount.storage.clone();
        let k = key.clone();
        let info = wait_on(&mount.runtime, async move { storage.head(&k).await })?;
        let Some(info) = info else {
            return Err(io::Error::new(
                io::ErrorKind::NotFound,
                format!("{}/{key}: no such object", mount.storage.location()),
            ));
        };
        Ok(ObjectReader {
            mount,
            key,
            len: info.bytes,
            pos: 0,
            buf: Vec::new(),
            buf_start: 0,
            next_bytes: FIRST_RANGE_BYTES,
            fetches: 0,
        })
    }

    /// How many ranges were fetched.
    pub fn fetches(&self) -> u64 {
        self.fetches
    }

    /// `s3://bucket/prefix/key` (or the folder's path and the key).
    pub fn location(&self) -> String {
        format!("{}/{}", self.mount.storage.location(), self.key)
    }

    fn fill(&mut self) -> io::Result<()> {
        let start = self.pos;
        let follows_on = !self.buf.is_empty() && start == self.buf_start + self.buf.len() as u64;
        let want = if follows_on {
            self.next_bytes
        } else {
            FIRST_RANGE_BYTES
        };
        self.next_bytes = (want * 2).min(RANGE_BYTES);
        let n = want.min(self.len - start);
        let mut tries = 0;
        loop {
            tries += 1;
            let storage = self.mount.storage.clone();
            let key = self.key.clone();
            let got = wait_on(&self.mount.runtime, async move {
                storage.read_range(&key, start, n).await
            });
            match got {
                Ok(bytes) if bytes.len() as u64 == n => {
                    self.buf = bytes;
                    self.buf_start = start;
                    self.fetches += 1;
                    return Ok(());
                }
                Ok(bytes) => {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        format!(
                            "{}: {} bytes from byte {start} were asked for, {} came (the object \
                             changed while it was read?)",
                            self.location(),
                            n,
                            bytes.len()
                        ),
                    ));
                }
                Err(e) if tries < RANGE_TRIES => {
                    tracing::warn!(object = %self.location(), start, error = %e, "reading a range again");
                    std::thread::sleep(Duration::from_millis(200 << tries));
                }
                Err(e) => return Err(e),
            }
        }
    }
}

impl Read for ObjectReader {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        if out.is_empty() || self.pos >= self.len {
            return Ok(0);
        }
        let end = self.buf_start + self.buf.len() as u64;
        if self.pos < self.buf_start || self.pos >= end {
            self.fill()?;
        }
        let at = (self.pos - self.buf_start) as usize;
        let k = out.len().min(self.buf.len() - at);
        out[..k].copy_from_slice(&self.buf[at..at + k]);
        self.pos += k as u64;
        Ok(k)
    }
}

impl Seek for ObjectReader {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        let to = match pos {
            SeekFrom::Start(p) => Some(p),
            SeekFrom::End(d) => self.len.checked_add_signed(d),
            SeekFrom::Current(d) => self.pos.checked_add_signed(d),
        };
        match to {
            Some(p) => {
                self.pos = p;
                Ok(p)
            }
            None => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("{}: a seek before the start", self.location()),
            )),
        }
    }
}

/// Runs `fut` on `runtime` and waits for it on this (blocking) thread.
fn wait_on<T, F>(runtime: &tokio::runtime::Handle, fut: F) -> io::Result<T>
where
    F: std::future::Future<Output = Result<T, super::BlobError>> + Send + 'static,
    T: Send + 'static,
{
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    runtime.spawn(async move {
        let _ = tx.send(fut.await);
    });
    match rx.recv() {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(super::BlobError::Io { path, source })) => {
            Err(io::Error::new(source.kind(), format!("{path}: {source}")))
        }
        Ok(Err(e)) => Err(io::Error::other(e.to_string())),
        Err(_) => Err(io::Error::other(
            "the storage's runtime stopped before the read was answered",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A folder mounted over another (a local storage): reads by range, seeks, sizes and
    /// missing objects as a bucket's would be.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_mounted_folder_reads_its_objects_by_range() {
        let base = std::env::temp_dir().join(format!("lm-input-{}", std::process::id()));
        let store_root = base.join("bucket");
        let view = base.join("data/files");
        let _ = std::fs::remove_dir_all(&base);
        std::fs::create_dir_all(store_root.join("files/f1")).unwrap();
        let bytes: Vec<u8> = (0..(RANGE_BYTES as usize * 3 + 1234))
            .map(|i| (i * 7 % 251) as u8)
            .collect();
        std::fs::write(store_root.join("files/f1/a.bin"), &bytes).unwrap();
        mount(&view, "files", Storage::Local(store_root.clone()));
        let path = view.join("f1/a.bin");
        let view_in = view.clone();
        let all = tokio::task::spawn_blocking(move || {
            let view = view_in;
            let mut f = Input::open(&path).unwrap();
            assert_eq!(f.len().unwrap(), bytes.len() as u64);
            // the last bytes first: one range, not the object
            f.seek(SeekFrom::End(-10)).unwrap();
            let mut tail = Vec::new();
            f.read_to_end(&mut tail).unwrap();
            assert_eq!(tail, bytes[bytes.len() - 10..]);
            let fetches = |f: &Input| match f {
                Input::Object(o) => o.fetches(),
                Input::Local(_) => panic!("not an object"),
            };
            assert_eq!(fetches(&f), 1);
            // a header: one short range
            f.seek(SeekFrom::Start(0)).unwrap();
            let mut head = [0u8; 100];
            f.read_exact(&mut head).unwrap();
            assert_eq!(head[..], bytes[..100]);
            assert_eq!(fetches(&f), 2);
            // the whole, in ranges that grow: 64 KiB, 128 KiB, ... 8 MiB, 8 MiB, ...
            f.seek(SeekFrom::Start(0)).unwrap();
            let mut whole = Vec::new();
            f.read_to_end(&mut whole).unwrap();
            assert_eq!(whole, bytes);
            let growing = (FIRST_RANGE_BYTES.trailing_zeros()..=RANGE_BYTES.trailing_zeros())
                .map(|k| 1u64 << k)
                .sum::<u64>();
            // (the header's 64 KiB are read again from what was fetched)
            let expected = 7 + (bytes.len() as u64 - growing).div_ceil(RANGE_BYTES);
            assert_eq!(fetches(&f), 2 + expected);
            // through a link named otherwise, as a job's inputs folder has them
            let link = base.join("strip_1.bin");
            std::os::unix::fs::symlink(view.join("f1/a.bin"), &link).unwrap();
            let mut via = Vec::new();
            Input::open(&link).unwrap().read_to_end(&mut via).unwrap();
            assert_eq!(via.len(), bytes.len());
            let missing = Input::open(&view.join("f1/b.bin")).err().unwrap();
            assert_eq!(missing.kind(), io::ErrorKind::NotFound);
            assert!(missing.to_string().contains("files/f1/b.bin"), "{missing}");
            (whole.len(), base)
        })
        .await
        .unwrap();
        unmount(&view);
        assert_eq!(all.0, RANGE_BYTES as usize * 3 + 1234);
        let _ = std::fs::remove_dir_all(all.1);
    }
}
