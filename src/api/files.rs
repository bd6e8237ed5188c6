//! A flight's files: a whole upload in one `PUT`, or a resumable upload in chunks.
//!
//! A body is never held in memory: its chunks go through a bounded channel to a blocking
//! thread that writes them to a temporary file, hashes them, and hands them to the validator
//! of the file's kind as it reads, so a file is written, hashed and validated in one pass.
//! Only a file that validates is moved into the flight's folder and recorded, replacing a file
//! of the same name; an invalid one answers 422 and leaves nothing behind.
//!
//! A LAS/LAZ scan is validated in two steps (`formats::validate`): its header as it streams
//! in, then the whole file from the disk once written (a LAZ cannot be decompressed from a
//! stream), both before it is kept, after a `PUT` as after the last `PATCH` of a resumable
//! upload. What the file does not say comes from the upload and the flight: a trajectory text
//! export's column map (`columns`, kept with the file for the jobs), and the CRS of LAS lines
//! that carry none (the flight's `crs` when it is an EPSG code).

use super::error::{ApiError, Json};
use super::error::{Path, Query};
use super::own::{FileView, file_view, own_flight};
use super::time::format_ms;
use super::{AppState, Auth, St};
use crate::formats::trajtext::TrajTextOptions;
use crate::formats::validate::{
    FileKind, StreamCheck, ValidateOptions, validate_las_file, validate_stream,
};
use crate::geodesy::crs::CrsSpec;
use crate::store::{FileRecord, Flight, Upload, UploadSpec, hex, new_id, now_ms};
use axum::Router;
use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{patch, post, put};
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::io::{Read, Write};
use std::path::PathBuf;
use tokio::sync::mpsc;
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/flights/{id}/files/{name}", put(put_file))
        .route("/v1/flights/{id}/uploads", post(create_upload))
        .route(
            "/v1/uploads/{id}",
            patch(patch_upload).head(head_upload).get(get_upload),
        )
}

/// Chunks in flight between the connection and the writer.
const CHANNEL_CHUNKS: usize = 16;
/// Write buffer of the temporary file.
const WRITE_BUFFER_BYTES: usize = 1 << 20;

#[derive(Deserialize, ToSchema, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct KindQuery {
    /// scan (.lmr binary or CSV, Optech CSD, LAS, LAZ), trajectory (SBET or a text export),
    /// trajectory_accuracy (SMRMSG or POQ), gnss_base, checkpoints, targets
    #[param(value_type = FileKindParam)]
    pub kind: String,
    /// For a trajectory text export whose header does not name its columns: the column map,
    /// e.g. `time,lat,lon,h,roll,pitch,heading` (also `easting,northing`, `wander`, `week`,
    /// `_` to skip), with `angles=deg|rad`, `time_base=sow|adjusted|gps`, `crs=EPSG:N`. Kept
    /// with the file for the jobs.
    pub columns: Option<String>,
}

/// The query as read: a missing kind is our 422, not the extractor's plain-text 400.
#[derive(Deserialize)]
pub struct KindParam {
    pub kind: Option<String>,
    pub columns: Option<String>,
}

/// The kinds of file a flight takes.
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FileKindParam {
    Scan,
    Trajectory,
    TrajectoryAccuracy,
    GnssBase,
    Checkpoints,
    Targets,
}

/// A file as stored.
#[derive(Serialize, ToSchema)]
pub struct StoredFile {
    pub name: String,
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    #[schema(value_type = Object)]
    pub summary: serde_json::Value,
    /// The column map a trajectory text export was read with, as stored.
    pub columns: Option<String>,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewUpload {
    /// 1 to 200 of `A-Z a-z 0-9 . _ -`, not starting with a dot.
    #[schema(pattern = r"^[A-Za-z0-9_-][A-Za-z0-9._-]{0,199}$")]
    pub name: String,
    #[schema(value_type = FileKindParam)]
    pub kind: String,
    /// The whole file's size, bytes.
    #[serde(deserialize_with = "super::de::int")]
    #[schema(minimum = 1, maximum = 1_099_511_627_776_i64)]
    pub bytes: i64,
    /// The whole file's SHA-256, hexadecimal; checked when the last chunk arrives.
    #[schema(pattern = r"^[0-9A-Fa-f]{64}$")]
    pub sha256: String,
    /// For a trajectory text export: its column map, as for `PUT` (`?columns=`).
    pub columns: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct UploadView {
    pub id: String,
    pub flight_id: String,
    pub name: String,
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    /// The column map given for a trajectory text export.
    pub columns: Option<String>,
    /// Bytes received: where the next chunk starts.
    pub offset: i64,
    /// open, complete or failed
    pub state: String,
    pub error: Option<String>,
    pub created_at: String,
    /// Present once complete.
    pub file: Option<FileView>,
}

fn parse_kind(text: &str) -> Result<FileKind, ApiError> {
    FileKind::parse(text).ok_or_else(|| {
        let all: Vec<&str> = FileKind::ALL.iter().map(|k| k.as_str()).collect();
        ApiError::Unprocessable(format!("kind: {text:?} is not one of {}", all.join(", ")))
    })
}

/// A trajectory text export's column map, parsed; only a trajectory takes one.
fn parse_columns(
    kind: FileKind,
    columns: Option<&str>,
) -> Result<Option<TrajTextOptions>, ApiError> {
    let Some(text) = columns.filter(|c| !c.trim().is_empty()) else {
        return Ok(None);
    };
    if kind != FileKind::Trajectory {
        return Err(ApiError::Unprocessable(format!(
            "columns: only a trajectory (a text export) takes a column map, not a {kind} file"
        )));
    }
    text.parse::<TrajTextOptions>()
        .map(Some)
        .map_err(|e| ApiError::Unprocessable(format!("columns: {e}")))
}

/// What validation takes from the upload and the flight: the column map, and the flight's CRS
/// for LAS lines that carry none when it is an EPSG code.
fn validate_options(flight: &Flight, trajectory_text: Option<TrajTextOptions>) -> ValidateOptions {
    let las_crs = match flight.crs.parse::<CrsSpec>() {
        Ok(CrsSpec::Epsg(code)) => Some(code),
        _ => None,
    };
    ValidateOptions {
        trajectory_text,
        las_crs,
    }
}

/// The column map to keep with a file: the one given, for a file read as a text export.
fn columns_to_keep(options: &ValidateOptions, summary: &serde_json::Value) -> Option<String> {
    options
        .trajectory_text
        .as_ref()
        .filter(|_| summary["format"] == "text")
        .map(|o| o.to_string())
}

/// The second step of a LAS/LAZ scan's validation, from the file on disk, off the runtime:
/// its summary, or the complaint.
async fn check_las_on_disk(
    path: PathBuf,
    name: &str,
    options: &ValidateOptions,
) -> Result<Result<serde_json::Value, String>, ApiError> {
    let name = name.to_string();
    let options = options.clone();
    tokio::task::spawn_blocking(move || {
        validate_las_file(&path, &name, &options).map_err(|e| e.to_string())
    })
    .await
    .map_err(|e| ApiError::Internal(format!("upload checker: {e}")))
}

/// The summary of a file that passed its stream check: the stream's, or for a LAS/LAZ scan the
/// whole file's from `path`.
async fn whole_summary(
    validation: Result<StreamCheck, String>,
    path: &std::path::Path,
    name: &str,
    options: &ValidateOptions,
) -> Result<Result<serde_json::Value, String>, ApiError> {
    match validation {
        Ok(StreamCheck::Complete(summary)) => Ok(Ok(summary)),
        Ok(StreamCheck::LasHeader(_)) => check_las_on_disk(path.to_path_buf(), name, options).await,
        Err(message) => Ok(Err(message)),
    }
}

/// A file name: 1 to 200 of `A-Z a-z 0-9 . _ -`, not starting with a dot.
pub fn check_name(name: &str) -> Result<(), ApiError> {
    let ok = !name.is_empty()
        && name.len() <= 200
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(ApiError::Unprocessable(format!(
            "name: {name:?} must be 1 to 200 characters of A-Z a-z 0-9 . _ - and not start with a dot"
        )))
    }
}

fn io_internal(what: &str, path: &std::path::Path, e: std::io::Error) -> ApiError {
    disk_error(&format!("{what} {}", path.display()), e)
}

/// Refuses an upload of `adding` bytes named `name` that would take the organisation over its
/// storage quota (`store::StorageUse`); the stored file of that name, which it would replace,
/// counts as freed. Uploads running at the same time are each checked against what is stored,
/// so together they may pass the quota by what they carry.
async fn check_quota(
    state: &AppState,
    org: &crate::store::Org,
    flight_id: &str,
    name: &str,
    adding: u64,
) -> Result<(), ApiError> {
    if org.quota_bytes.is_none() {
        return Ok(());
    }
    let usage = state.store.storage_use(&org.id).await?;
    let Some(quota) = usage.quota else {
        return Ok(());
    };
    let replaced = state
        .store
        .files(flight_id)
        .await?
        .iter()
        .find(|f| f.name == name)
        .map_or(0, |f| f.bytes);
    let used = usage.used();
    let adding = i64::try_from(adding).unwrap_or(i64::MAX);
    let after = used.saturating_sub(replaced).saturating_add(adding);
    if after > quota {
        return Err(ApiError::OverQuota {
            detail: format!(
                "{name}: {adding} bytes would take the organisation's storage to {after} bytes, \
                 over its quota of {quota} bytes ({used} bytes used now); nothing was kept: \
                 delete flights, or ask for a larger quota"
            ),
            used,
            quota,
        });
    }
    Ok(())
}

/// A failed write of the data folder: 507 when the disk (or the user's disk quota) is full,
/// telling that nothing of the request was kept; otherwise ours (500, logged).
fn disk_error(what: &str, e: std::io::Error) -> ApiError {
    if super::error::is_disk_full(&e) {
        ApiError::InsufficientStorage(format!(
            "{what}: the service's disk is full ({e}); nothing of this request was kept, and \
             what was stored before is unchanged: try again when space has been freed"
        ))
    } else {
        ApiError::Internal(format!("{what}: {e}"))
    }
}

/// Bytes between two nudges of the disk (64 MiB).
const SYNC_EVERY_BYTES: u64 = 64 << 20;
/// Body frames are gathered into chunks of this size before crossing to the writer thread.
const GATHER_BYTES: usize = 1 << 20;

/// A file written through a buffer, whose write-back to the disk starts while it is being
/// written: every [`SYNC_EVERY_BYTES`] bytes a flusher thread syncs what has been written so far, so
/// the disk works alongside the network instead of after it, and the final sync has little
/// left to do.
struct DurableWriter {
    out: std::io::BufWriter<std::fs::File>,
    written: u64,
    last_nudge: u64,
    nudge: Option<std::sync::mpsc::SyncSender<()>>,
    flusher: Option<std::thread::JoinHandle<std::io::Result<()>>>,
}

impl DurableWriter {
    fn new(file: std::fs::File) -> std::io::Result<DurableWriter> {
        let twin = file.try_clone()?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<()>(1);
        let flusher = std::thread::Builder::new()
            .name("upload-sync".into())
            .spawn(move || {
                while rx.recv().is_ok() {
                    twin.sync_data()?;
                }
                Ok(())
            })?;
        Ok(DurableWriter {
            out: std::io::BufWriter::with_capacity(WRITE_BUFFER_BYTES, file),
            written: 0,
            last_nudge: 0,
            nudge: Some(tx),
            flusher: Some(flusher),
        })
    }

    fn write_all(&mut self, b: &[u8]) -> std::io::Result<()> {
        self.out.write_all(b)?;
        self.written += b.len() as u64;
        if self.written - self.last_nudge >= SYNC_EVERY_BYTES {
            self.last_nudge = self.written;
            self.out.flush()?;
            if let Some(tx) = &self.nudge {
                // a sync still running takes this one with it
                let _ = tx.try_send(());
            }
        }
        Ok(())
    }

    /// Flushes and syncs; the file is on disk when this returns.
    fn finish(mut self) -> std::io::Result<std::fs::File> {
        self.out.flush()?;
        self.nudge = None;
        if let Some(f) = self.flusher.take() {
            f.join()
                .map_err(|_| std::io::Error::other("the upload's sync thread stopped"))??;
        }
        let file = self.out.into_inner().map_err(|e| e.into_error())?;
        file.sync_data()?;
        Ok(file)
    }
}

/// Bytes a direct write hands to the disk at once.
const DIRECT_BLOCK_BYTES: usize = 4 << 20;
/// Alignment of direct writes (buffer address, length and file offset).
const DIRECT_ALIGN_BYTES: usize = 4096;

/// A new file written with `O_DIRECT`: the bytes go from an aligned buffer to the disk without
/// passing through the page cache, so the disk's speed is the limit rather than the
/// cache's write-back (a third of it on the virtual disks measured in BENCHMARKS.md). The last
/// bytes that do not fill an aligned block are written through the cache, then the file is
/// synced.
struct DirectWriter {
    direct: std::fs::File,
    path: PathBuf,
    buf: Vec<u8>,
    start: usize,
    len: usize,
    written: u64,
}

impl DirectWriter {
    /// `Err` when the file system does not take direct writes (the caller writes buffered).
    fn create(path: &std::path::Path) -> std::io::Result<DirectWriter> {
        use std::os::unix::fs::OpenOptionsExt;
        let direct = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .custom_flags(libc::O_DIRECT)
            .open(path)?;
        let buf = vec![0u8; DIRECT_BLOCK_BYTES + DIRECT_ALIGN_BYTES];
        let start = buf.as_ptr().align_offset(DIRECT_ALIGN_BYTES);
        Ok(DirectWriter {
            direct,
            path: path.to_path_buf(),
            buf,
            start,
            len: 0,
            written: 0,
        })
    }

    fn write_all(&mut self, mut b: &[u8]) -> std::io::Result<()> {
        while !b.is_empty() {
            let n = (DIRECT_BLOCK_BYTES - self.len).min(b.len());
            let at = self.start + self.len;
            self.buf[at..at + n].copy_from_slice(&b[..n]);
            self.len += n;
            b = &b[n..];
            if self.len == DIRECT_BLOCK_BYTES {
                self.direct
                    .write_all(&self.buf[self.start..self.start + DIRECT_BLOCK_BYTES])?;
                self.written += DIRECT_BLOCK_BYTES as u64;
                self.len = 0;
            }
        }
        Ok(())
    }

    fn finish(self) -> std::io::Result<()> {
        use std::io::Seek;
        let whole = self.len / DIRECT_ALIGN_BYTES * DIRECT_ALIGN_BYTES;
        let mut direct = self.direct;
        if whole > 0 {
            direct.write_all(&self.buf[self.start..self.start + whole])?;
        }
        drop(direct);
        let mut f = std::fs::OpenOptions::new().write(true).open(&self.path)?;
        let tail = &self.buf[self.start + whole..self.start + self.len];
        if !tail.is_empty() {
            f.seek(std::io::SeekFrom::Start(self.written + whole as u64))?;
            f.write_all(tail)?;
        }
        // the data, and the size and extents that make it readable
        f.sync_all()
    }
}

/// Where an upload's bytes go: direct to the disk when the file system allows, else through
/// the page cache with early write-back.
enum Sink {
    Direct(DirectWriter),
    Buffered(DurableWriter),
}

impl Sink {
    fn create(path: &std::path::Path) -> std::io::Result<Sink> {
        match DirectWriter::create(path) {
            Ok(d) => Ok(Sink::Direct(d)),
            Err(_) => Ok(Sink::Buffered(DurableWriter::new(std::fs::File::create(
                path,
            )?)?)),
        }
    }

    fn write_all(&mut self, b: &[u8]) -> std::io::Result<()> {
        match self {
            Sink::Direct(d) => d.write_all(b),
            Sink::Buffered(w) => w.write_all(b),
        }
    }

    /// The writer's name, as `/metrics` counts it.
    fn name(&self) -> &'static str {
        match self {
            Sink::Direct(_) => "direct",
            Sink::Buffered(_) => "buffered",
        }
    }

    fn finish(self) -> std::io::Result<()> {
        match self {
            Sink::Direct(d) => d.finish(),
            Sink::Buffered(w) => w.finish().map(|_| ()),
        }
    }
}

/// Why the byte stream a validator read from stopped early.
#[derive(Debug)]
enum StreamFault {
    /// The client's body broke off (dropped connection).
    Body(String),
    TooLarge(u64),
    Disk(std::io::Error),
}

/// A `Read` over body chunks that writes each chunk to `out` and hashes it as it arrives.
struct Tee {
    rx: mpsc::Receiver<Result<Bytes, String>>,
    chunk: Bytes,
    pos: usize,
    out: Option<Sink>,
    hasher: Sha256,
    bytes: u64,
    limit: Option<u64>,
    fault: Option<StreamFault>,
}

impl Tee {
    fn fail(&mut self, f: StreamFault) -> std::io::Error {
        let e = std::io::Error::other(format!("{f:?}"));
        self.fault = Some(f);
        e
    }

    /// Reads whatever is left, still writing and hashing.
    fn drain(&mut self) -> std::io::Result<()> {
        let mut buf = vec![0u8; 256 * 1024];
        while self.read(&mut buf)? > 0 {}
        Ok(())
    }
}

impl Read for Tee {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if let Some(f) = &self.fault {
            return Err(std::io::Error::other(format!("{f:?}")));
        }
        while self.pos >= self.chunk.len() {
            match self.rx.blocking_recv() {
                None => return Ok(0),
                Some(Err(e)) => return Err(self.fail(StreamFault::Body(e))),
                Some(Ok(c)) => {
                    self.bytes += c.len() as u64;
                    if let Some(limit) = self.limit
                        && self.bytes > limit
                    {
                        return Err(self.fail(StreamFault::TooLarge(limit)));
                    }
                    self.hasher.update(&c);
                    if let Some(out) = &mut self.out
                        && let Err(e) = out.write_all(&c)
                    {
                        return Err(self.fail(StreamFault::Disk(e)));
                    }
                    self.chunk = c;
                    self.pos = 0;
                }
            }
        }
        let n = (self.chunk.len() - self.pos).min(buf.len());
        buf[..n].copy_from_slice(&self.chunk[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

/// What one pass over a stream found.
struct Ingested {
    bytes: u64,
    sha256: String,
    /// Which writer wrote the file (`direct` or `buffered`), when it was written.
    writer: Option<&'static str>,
    /// The validator's summary, or its complaint.
    validation: Result<StreamCheck, String>,
}

/// Feeds the body's chunks to `tx`, counting bytes for the metrics; a broken body is passed on
/// as an error.
async fn pump(body: Body, tx: mpsc::Sender<Result<Bytes, String>>, state: &AppState) {
    let mut stream = body.into_data_stream();
    // small frames are gathered so that the writer thread wakes once a megabyte
    let mut gathered: Vec<u8> = Vec::new();
    let idle = state.config.body_idle_timeout;
    loop {
        let item = match tokio::time::timeout(idle, stream.next()).await {
            Ok(Some(item)) => item,
            Ok(None) => break,
            Err(_) => {
                if !gathered.is_empty() {
                    let _ = tx
                        .send(Ok(Bytes::from(std::mem::take(&mut gathered))))
                        .await;
                }
                let _ = tx
                    .send(Err(format!(
                        "the request body sent nothing for {} s and was abandoned",
                        idle.as_secs_f64()
                    )))
                    .await;
                return;
            }
        };
        match item {
            Ok(b) => {
                state.metrics.add_upload_bytes(b.len() as u64);
                let out = if gathered.is_empty() && b.len() >= GATHER_BYTES / 4 {
                    b
                } else {
                    if gathered.capacity() == 0 {
                        gathered.reserve_exact(GATHER_BYTES);
                    }
                    gathered.extend_from_slice(&b);
                    if gathered.len() < GATHER_BYTES {
                        continue;
                    }
                    Bytes::from(std::mem::take(&mut gathered))
                };
                if tx.send(Ok(out)).await.is_err() {
                    return; // the reader stopped (a fault)
                }
            }
            Err(e) => {
                if !gathered.is_empty() {
                    // what arrived before the break is kept (resumable uploads)
                    let _ = tx
                        .send(Ok(Bytes::from(std::mem::take(&mut gathered))))
                        .await;
                }
                let _ = tx
                    .send(Err(format!("the request body broke off: {e}")))
                    .await;
                return;
            }
        }
    }
    if !gathered.is_empty() {
        let _ = tx.send(Ok(Bytes::from(gathered))).await;
    }
}

/// Writes the stream to `out` (when given) while hashing and validating it as `kind`.
fn ingest_blocking(
    rx: mpsc::Receiver<Result<Bytes, String>>,
    out: Option<PathBuf>,
    kind: FileKind,
    name: &str,
    options: &ValidateOptions,
) -> Result<Ingested, StreamFault> {
    let mut tee = Tee {
        rx,
        chunk: Bytes::new(),
        pos: 0,
        out: match out.as_deref().map(Sink::create).transpose() {
            Ok(o) => o,
            Err(e) => return Err(StreamFault::Disk(e)),
        },
        hasher: Sha256::new(),
        bytes: 0,
        limit: kind.max_bytes(),
        fault: None,
    };
    let validation = validate_stream(kind, name, &mut tee, options).map_err(|e| e.to_string());
    if let Some(f) = tee.fault.take() {
        return Err(f);
    }
    // the validator may stop early (an error, or a format that ends before the data does)
    if let Err(e) = tee.drain() {
        return Err(tee.fault.take().unwrap_or(StreamFault::Body(e.to_string())));
    }
    let writer = tee.out.as_ref().map(Sink::name);
    if let Some(out) = tee.out.take() {
        out.finish().map_err(StreamFault::Disk)?;
    }
    Ok(Ingested {
        writer,
        bytes: tee.bytes,
        sha256: hex(&tee.hasher.finalize()),
        validation,
    })
}

fn fault_error(name: &str, f: StreamFault) -> ApiError {
    match f {
        StreamFault::Body(e) => ApiError::BadRequest(format!("{name}: {e}")),
        StreamFault::TooLarge(limit) => ApiError::PayloadTooLarge(format!(
            "{name}: larger than the {limit} bytes accepted for this kind"
        )),
        StreamFault::Disk(e) => disk_error(&format!("{name}: writing the upload"), e),
    }
}

/// A file that validated: its size, hash, summary and column map.
struct Checked {
    bytes: u64,
    sha256: String,
    summary: serde_json::Value,
    trajectory_columns: Option<String>,
}

/// Moves a validated file into the flight's folder and records it; deletes the file it replaced.
async fn keep_file(
    state: &AppState,
    flight_id: &str,
    name: &str,
    kind: FileKind,
    from: &std::path::Path,
    checked: Checked,
) -> Result<FileRecord, ApiError> {
    let Checked {
        bytes,
        sha256,
        summary,
        trajectory_columns,
    } = checked;
    let folder = format!("{}/{flight_id}", crate::store::FILES_FOLDER);
    let rel = format!("{folder}/{}-{name}", new_id());
    let storage = state.store.storage();
    let local = state.store.storage_in_data_dir();
    if local {
        let dest = state.store.path(&rel);
        if let Some(dir) = dest.parent() {
            std::fs::create_dir_all(dir).map_err(|e| io_internal("creating", dir, e))?;
        }
        std::fs::rename(from, &dest).map_err(|e| io_internal("moving the upload to", &dest, e))?;
        // the rename, and the folder made for it, survive a power cut before the row commits
        state
            .store
            .sync_dirs(&folder)
            .map_err(|e| io_internal("syncing the folder of", &dest, e))?;
    } else {
        // whole in the storage (a multipart upload for a large file) before the row names it
        let put = storage.put_file(&rel, from).await;
        let _ = std::fs::remove_file(from);
        put.map_err(|e| ApiError::Internal(format!("storing {name}: {e}")))?;
    }
    crate::faults::point("upload.stored");
    let record = FileRecord {
        flight_id: flight_id.to_string(),
        name: name.to_string(),
        kind: kind.as_str().to_string(),
        bytes: bytes as i64,
        sha256,
        summary,
        path: rel.clone(),
        created_at: now_ms(),
        trajectory_columns,
    };
    let put = state.store.put_file(&record).await;
    if put.is_ok() {
        crate::faults::point("upload.committed");
    }
    let remove = |key: String| async move {
        if local {
            let _ = std::fs::remove_file(state.store.path(&key));
        } else if let Err(e) = storage.delete(&key).await {
            tracing::warn!(object = %key, error = %e, "deleting a file's bytes that no row names");
        }
    };
    match put {
        Ok(Some(old)) => remove(old).await,
        Ok(None) => {}
        Err(e) => {
            remove(rel).await;
            return Err(e.into());
        }
    }
    state
        .metrics
        .uploads_accepted
        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    Ok(record)
}

fn stored(r: &FileRecord) -> StoredFile {
    StoredFile {
        name: r.name.clone(),
        kind: r.kind.clone(),
        bytes: r.bytes,
        sha256: r.sha256.clone(),
        summary: r.summary.clone(),
        columns: r.trajectory_columns.clone(),
    }
}

fn reject(state: &AppState, name: &str, message: String) -> ApiError {
    state
        .metrics
        .uploads_rejected
        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let detail = if message.starts_with(name) {
        message
    } else {
        format!("{name}: {message}")
    };
    ApiError::Unprocessable(format!("{detail} (the file was not kept)"))
}

#[utoipa::path(put, path = "/v1/flights/{id}/files/{name}", tag = "files",
    params(("id" = String, Path), ("name" = String, Path), KindQuery),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "the file's bytes"),
    responses((status = 201, description = "validated and stored", body = StoredFile),
              (status = 404, body = super::error::Problem),
              (status = 413, body = super::error::Problem),
              (status = 422, description = "invalid; not kept, a file of the same name is unchanged", body = super::error::Problem)))]
pub async fn put_file(
    state: St,
    Auth(org): Auth,
    Path((id, name)): Path<(String, String)>,
    Query(q): Query<KindParam>,
    headers: HeaderMap,
    body: Body,
) -> Result<(StatusCode, Json<StoredFile>), ApiError> {
    let checked = async {
        let flight = own_flight(&state, &org.id, &id).await?;
        check_name(&name)?;
        let kind = q.kind.as_deref().ok_or_else(|| {
            ApiError::Unprocessable("kind: the ?kind= parameter is needed".into())
        })?;
        let kind = parse_kind(kind)?;
        let announced = headers
            .get(axum::http::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<u64>().ok());
        if let (Some(max), Some(len)) = (kind.max_bytes(), announced)
            && len > max
        {
            return Err(ApiError::PayloadTooLarge(format!(
                "{name}: {len} bytes announced, larger than the {max} bytes accepted for this kind"
            )));
        }
        if let Some(len) = announced {
            check_quota(&state, &org, &flight.id, &name, len).await?;
        }
        let columns = parse_columns(kind, q.columns.as_deref())?;
        let options = validate_options(&flight, columns);
        Ok::<_, ApiError>((flight, kind, options))
    }
    .await;
    let (flight, kind, options) = match checked {
        Ok(v) => v,
        // a body announced too large, or over the quota, is not read at all: the connection
        // closes after the answer
        Err(e @ (ApiError::PayloadTooLarge(_) | ApiError::OverQuota { .. })) => return Err(e),
        Err(e) => {
            // read a short body whole, so that the client hears the answer
            discard(body).await;
            return Err(e);
        }
    };
    let tmp_rel = format!("uploads/put-{}.tmp", new_id());
    let tmp = state.store.path(&tmp_rel);
    if let Some(dir) = tmp.parent() {
        std::fs::create_dir_all(dir).map_err(|e| io_internal("creating", dir, e))?;
    }
    let (tx, rx) = mpsc::channel(CHANNEL_CHUNKS);
    let worker_name = name.clone();
    let out = tmp.clone();
    let worker_options = options.clone();
    let worker = tokio::task::spawn_blocking(move || {
        ingest_blocking(rx, Some(out), kind, &worker_name, &worker_options)
    });
    pump(body, tx, &state).await;
    let outcome = worker
        .await
        .map_err(|e| ApiError::Internal(format!("upload writer: {e}")));
    let ingested = match outcome {
        Ok(Ok(i)) => i,
        Ok(Err(fault)) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(fault_error(&name, fault));
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    let summary = match whole_summary(ingested.validation, &tmp, &name, &options).await {
        Ok(Ok(s)) => s,
        Ok(Err(message)) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(reject(&state, &name, message));
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    // a body of no announced length is counted now that its length is known
    if let Err(e) = check_quota(&state, &org, &flight.id, &name, ingested.bytes).await {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    let trajectory_columns = columns_to_keep(&options, &summary);
    if let Some(writer) = ingested.writer {
        state.metrics.count_upload_writer(writer);
    }
    let record = keep_file(
        &state,
        &flight.id,
        &name,
        kind,
        &tmp,
        Checked {
            bytes: ingested.bytes,
            sha256: ingested.sha256,
            summary,
            trajectory_columns,
        },
    )
    .await?;
    Ok((StatusCode::CREATED, Json(stored(&record))))
}

fn upload_view(u: &Upload, file: Option<FileView>) -> UploadView {
    UploadView {
        id: u.id.clone(),
        flight_id: u.flight_id.clone(),
        name: u.name.clone(),
        kind: u.kind.clone(),
        bytes: u.bytes,
        sha256: u.sha256.clone(),
        columns: u.trajectory_columns.clone(),
        offset: u.received,
        state: u.state.clone(),
        error: u.error.clone(),
        created_at: format_ms(u.created_at),
        file,
    }
}

fn offset_headers(resp: &mut Response, offset: i64, length: i64) {
    let h = resp.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&offset.to_string()) {
        h.insert("upload-offset", v);
    }
    if let Ok(v) = HeaderValue::from_str(&length.to_string()) {
        h.insert("upload-length", v);
    }
    h.insert("cache-control", HeaderValue::from_static("no-store"));
}

#[utoipa::path(post, path = "/v1/flights/{id}/uploads", tag = "files",
    params(("id" = String, Path)), request_body = NewUpload,
    responses((status = 201, description = "send the bytes with PATCH /v1/uploads/{id}", body = UploadView),
              (status = 404, body = super::error::Problem), (status = 422, body = super::error::Problem)))]
pub async fn create_upload(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    Json(body): Json<NewUpload>,
) -> Result<Response, ApiError> {
    let flight = own_flight(&state, &org.id, &id).await?;
    check_name(&body.name)?;
    let kind = parse_kind(&body.kind)?;
    let columns = parse_columns(kind, body.columns.as_deref())?.map(|o| o.to_string());
    if body.bytes <= 0 {
        return Err(ApiError::Unprocessable("bytes: must be positive".into()));
    }
    if let Some(limit) = kind.max_bytes()
        && body.bytes as u64 > limit
    {
        return Err(ApiError::PayloadTooLarge(format!(
            "bytes: {} is more than the {limit} accepted for {}",
            body.bytes,
            kind.as_str()
        )));
    }
    let sha = body.sha256.to_ascii_lowercase();
    if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(ApiError::Unprocessable(
            "sha256: must be 64 hexadecimal digits".into(),
        ));
    }
    // the declared size is reserved from here on: an upload let start can finish
    check_quota(&state, &org, &flight.id, &body.name, body.bytes as u64).await?;
    let upload = state
        .store
        .create_upload(
            &org.id,
            &flight.id,
            &UploadSpec {
                name: &body.name,
                kind: kind.as_str(),
                bytes: body.bytes,
                sha256: &sha,
                trajectory_columns: columns.as_deref(),
            },
        )
        .await?;
    let part = state.store.path(&upload.part_path());
    if let Some(dir) = part.parent() {
        std::fs::create_dir_all(dir).map_err(|e| io_internal("creating", dir, e))?;
    }
    std::fs::File::create(&part).map_err(|e| io_internal("creating", &part, e))?;
    let mut resp = (StatusCode::CREATED, Json(upload_view(&upload, None))).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/uploads/{}", upload.id)) {
        resp.headers_mut().insert("location", v);
    }
    offset_headers(&mut resp, 0, upload.bytes);
    Ok(resp)
}

async fn own_upload(state: &AppState, org_id: &str, id: &str) -> Result<Upload, ApiError> {
    state
        .store
        .upload(org_id, id)
        .await?
        .ok_or_else(|| ApiError::not_found("upload", id))
}

/// Bytes gathered so far: the part file's length, the one authority (a chunk cut off by a
/// dropped connection keeps what arrived).
fn received(state: &AppState, u: &Upload) -> Result<i64, ApiError> {
    if u.state != "open" {
        return Ok(u.received);
    }
    let p = state.store.path(&u.part_path());
    let len = std::fs::metadata(&p)
        .map_err(|e| io_internal("reading", &p, e))?
        .len() as i64;
    Ok(len.min(u.bytes))
}

#[utoipa::path(head, path = "/v1/uploads/{id}", tag = "files", params(("id" = String, Path)),
    responses((status = 200, description = "`Upload-Offset`: where to resume; `Upload-Length`: the whole size"),
              (status = 404, description = "no such upload")))]
pub async fn head_upload(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let u = own_upload(&state, &org.id, &id).await?;
    let offset = received(&state, &u)?;
    let mut resp = StatusCode::OK.into_response();
    offset_headers(&mut resp, offset, u.bytes);
    if let Ok(v) = HeaderValue::from_str(&u.state) {
        resp.headers_mut().insert("upload-state", v);
    }
    Ok(resp)
}

#[utoipa::path(get, path = "/v1/uploads/{id}", tag = "files", params(("id" = String, Path)),
    responses((status = 200, description = "the upload, with its offset and, once complete, its file", body = UploadView)))]
pub async fn get_upload(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let mut u = own_upload(&state, &org.id, &id).await?;
    u.received = received(&state, &u)?;
    let file = if u.state == "complete" {
        state
            .store
            .files(&u.flight_id)
            .await?
            .iter()
            .find(|f| f.name == u.name)
            .map(file_view)
    } else {
        None
    };
    let mut resp = Json(upload_view(&u, file)).into_response();
    offset_headers(&mut resp, u.received, u.bytes);
    Ok(resp)
}

/// Why a chunk is not taken: an error, or an answer with headers (the offset to resume from).
enum Refusal {
    Error(ApiError),
    Answer(Response),
}

impl From<ApiError> for Refusal {
    fn from(e: ApiError) -> Self {
        Refusal::Error(e)
    }
}

/// The upload, open, with the chunk at its offset, and its writer slot taken (freed by the
/// caller's [`Busy`]).
async fn patch_checks(
    state: &AppState,
    org_id: &str,
    id: &str,
    headers: &HeaderMap,
) -> Result<(Upload, i64), Refusal> {
    let u = own_upload(state, org_id, id).await?;
    let claimed: i64 = headers
        .get("upload-offset")
        .ok_or_else(|| ApiError::BadRequest("an Upload-Offset header is needed".into()))?
        .to_str()
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .ok_or_else(|| ApiError::BadRequest("Upload-Offset: must be a byte count".into()))?;
    if u.state != "open" {
        return Err(ApiError::Conflict(format!(
            "the upload is {}{}",
            u.state,
            u.error
                .as_deref()
                .map(|e| format!(": {e}"))
                .unwrap_or_default()
        ))
        .into());
    }
    {
        let mut busy = state
            .uploads_busy
            .lock()
            .map_err(|_| ApiError::Internal("upload lock poisoned".into()))?;
        if !busy.insert(u.id.clone()) {
            return Err(
                ApiError::Conflict("another chunk of this upload is being written".into()).into(),
            );
        }
    }
    let offset = match received(state, &u) {
        Ok(o) => o,
        Err(e) => {
            release(state, &u.id);
            return Err(e.into());
        }
    };
    if claimed != offset {
        release(state, &u.id);
        let mut resp = ApiError::Conflict(format!(
            "Upload-Offset {claimed} is not the upload's offset {offset}; resume from {offset}"
        ))
        .into_response();
        offset_headers(&mut resp, offset, u.bytes);
        return Err(Refusal::Answer(resp));
    }
    Ok((u, offset))
}

fn release(state: &AppState, id: &str) {
    if let Ok(mut set) = state.uploads_busy.lock() {
        set.remove(id);
    }
}

/// Bytes of a refused body read and dropped before answering: a client still sending a short
/// body then reads the answer instead of a closed connection.
const DISCARD_LIMIT_BYTES: usize = 1 << 20;

/// Reads and drops up to [`DISCARD_LIMIT_BYTES`] bytes of a body (for at most a second).
async fn discard(body: Body) {
    let mut stream = body.into_data_stream();
    let mut seen = 0usize;
    let _ = tokio::time::timeout(std::time::Duration::from_secs(1), async {
        while let Some(Ok(b)) = stream.next().await {
            seen += b.len();
            if seen > DISCARD_LIMIT_BYTES {
                break;
            }
        }
    })
    .await;
}

/// Frees the upload's writer slot when dropped.
struct Busy<'a> {
    state: &'a AppState,
    id: String,
}

impl Drop for Busy<'_> {
    fn drop(&mut self) {
        release(self.state, &self.id);
    }
}

#[utoipa::path(patch, path = "/v1/uploads/{id}", tag = "files",
    params(("id" = String, Path), ("Upload-Offset" = i64, Header, description = "where this chunk starts: the upload's current offset")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "the next bytes (any content type: `application/offset+octet-stream` as the tus protocol sends, too)"),
    responses((status = 204, description = "appended; `Upload-Offset` is the new offset"),
              (status = 200, description = "the last chunk: the file validated and is stored", body = UploadView),
              (status = 404, body = super::error::Problem),
              (status = 409, description = "Upload-Offset is not the current offset (which the answer's Upload-Offset gives), the upload has ended, or another chunk is being written", body = super::error::Problem),
              (status = 422, description = "complete but invalid or with another SHA-256: not kept", body = super::error::Problem)))]
pub async fn patch_upload(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let (u, offset) = match patch_checks(&state, &org.id, &id, &headers).await {
        Ok(v) => v,
        Err(refusal) => {
            // read a short chunk whole, so that the client hears the answer
            discard(body).await;
            return match refusal {
                Refusal::Error(e) => Err(e),
                Refusal::Answer(r) => Ok(r),
            };
        }
    };
    let _busy = Busy {
        state: &state,
        id: u.id.clone(),
    };
    let part = state.store.path(&u.part_path());
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(&part)
        .map_err(|e| io_internal("opening", &part, e))?;
    // a longer file (an over-long chunk cut short) is trimmed to what was accepted
    file.set_len(offset as u64)
        .and_then(|_| std::io::Seek::seek(&mut file, std::io::SeekFrom::Start(offset as u64)))
        .map_err(|e| io_internal("positioning", &part, e))?;
    let room = (u.bytes - offset) as u64;
    let (tx, rx) = mpsc::channel(CHANNEL_CHUNKS);
    let appender = tokio::task::spawn_blocking(move || append_blocking(rx, file, room));
    pump(body, tx, &state).await;
    let appended = appender
        .await
        .map_err(|e| ApiError::Internal(format!("upload writer: {e}")))?;
    let now_at = offset + appended.written as i64;
    crate::faults::point("upload.chunk.written");
    state
        .store
        .update_upload(&u.id, now_at, "open", None)
        .await?;
    crate::faults::point("upload.chunk.committed");
    if let Some(fault) = appended.fault {
        let mut resp = fault_error(&u.name, fault).into_response();
        offset_headers(&mut resp, now_at, u.bytes);
        return Ok(resp);
    }
    if now_at < u.bytes {
        let mut resp = StatusCode::NO_CONTENT.into_response();
        offset_headers(&mut resp, now_at, u.bytes);
        return Ok(resp);
    }
    complete_upload(&state, u, part).await
}

struct Appended {
    written: u64,
    fault: Option<StreamFault>,
}

/// Appends the chunk's bytes, at most `room` of them; keeps what arrived when the body breaks.
fn append_blocking(
    mut rx: mpsc::Receiver<Result<Bytes, String>>,
    file: std::fs::File,
    room: u64,
) -> Appended {
    let mut out = match DurableWriter::new(file) {
        Ok(o) => o,
        Err(e) => {
            return Appended {
                written: 0,
                fault: Some(StreamFault::Disk(e)),
            };
        }
    };
    let mut written = 0u64;
    let mut fault = None;
    while let Some(msg) = rx.blocking_recv() {
        match msg {
            Err(e) => {
                fault = Some(StreamFault::Body(e));
                break;
            }
            Ok(c) => {
                let take = (c.len() as u64).min(room - written) as usize;
                if let Err(e) = out.write_all(&c[..take]) {
                    fault = Some(StreamFault::Disk(e));
                    break;
                }
                written += take as u64;
                if take < c.len() {
                    fault = Some(StreamFault::TooLarge(room));
                    break;
                }
            }
        }
    }
    if let Err(e) = out.finish() {
        // what was written may not be on the disk: none of it is acknowledged (the next
        // chunk's offset trims the file back)
        written = 0;
        fault = Some(StreamFault::Disk(e));
    }
    if let Some(StreamFault::TooLarge(_)) = fault {
        fault = Some(StreamFault::Body(format!(
            "the chunk runs past the upload's declared {room} remaining bytes; the bytes up to the declared size were kept"
        )));
    }
    Appended { written, fault }
}

/// The last chunk is in: hash and validate the whole file in one pass, then keep or discard it.
async fn complete_upload(state: &AppState, u: Upload, part: PathBuf) -> Result<Response, ApiError> {
    let kind = parse_kind(&u.kind)?;
    let flight = own_flight(state, &u.org_id, &u.flight_id).await?;
    // stored as parsed when the upload was created
    let columns = parse_columns(kind, u.trajectory_columns.as_deref())?;
    let options = validate_options(&flight, columns);
    let name = u.name.clone();
    let path = part.clone();
    let (tx, rx) = mpsc::channel::<Result<Bytes, String>>(CHANNEL_CHUNKS);
    let reader = tokio::task::spawn_blocking(move || {
        let f = std::fs::File::open(&path);
        let mut f = match f {
            Ok(f) => f,
            Err(e) => {
                let _ = tx.blocking_send(Err(format!("reading {}: {e}", path.display())));
                return;
            }
        };
        loop {
            let mut buf = vec![0u8; WRITE_BUFFER_BYTES];
            match f.read(&mut buf) {
                Ok(0) => return,
                Ok(n) => {
                    buf.truncate(n);
                    if tx.blocking_send(Ok(Bytes::from(buf))).is_err() {
                        return;
                    }
                }
                Err(e) => {
                    let _ = tx.blocking_send(Err(format!("reading {}: {e}", path.display())));
                    return;
                }
            }
        }
    });
    let checker_options = options.clone();
    let checker = tokio::task::spawn_blocking(move || {
        ingest_blocking(rx, None, kind, &name, &checker_options)
    });
    let _ = reader.await;
    let outcome = checker
        .await
        .map_err(|e| ApiError::Internal(format!("upload checker: {e}")))?;
    let ingested = match outcome {
        Ok(i) => i,
        Err(StreamFault::Body(e)) => {
            return Err(ApiError::Internal(format!("{}: {e}", u.name)));
        }
        Err(StreamFault::Disk(e)) => return Err(disk_error(&u.name, e)),
        Err(StreamFault::TooLarge(limit)) => {
            return fail_upload(
                state,
                &u,
                &part,
                format!("larger than the {limit} bytes accepted for this kind"),
            )
            .await;
        }
    };
    if ingested.sha256 != u.sha256 {
        let message = format!(
            "the received bytes have SHA-256 {}, not the declared {}",
            ingested.sha256, u.sha256
        );
        return fail_upload(state, &u, &part, message).await;
    }
    let summary = match whole_summary(ingested.validation, &part, &u.name, &options).await? {
        Ok(s) => s,
        Err(message) => return fail_upload(state, &u, &part, message).await,
    };
    let trajectory_columns = columns_to_keep(&options, &summary);
    let record = keep_file(
        state,
        &u.flight_id,
        &u.name,
        kind,
        &part,
        Checked {
            bytes: ingested.bytes,
            sha256: ingested.sha256,
            summary,
            trajectory_columns,
        },
    )
    .await?;
    state
        .store
        .update_upload(&u.id, u.bytes, "complete", None)
        .await?;
    let mut done = u.clone();
    done.state = "complete".into();
    done.received = u.bytes;
    let mut resp = (
        StatusCode::OK,
        Json(upload_view(&done, Some(file_view(&record)))),
    )
        .into_response();
    offset_headers(&mut resp, u.bytes, u.bytes);
    Ok(resp)
}

/// A complete upload that did not validate: its bytes are deleted, the row says why.
async fn fail_upload(
    state: &AppState,
    u: &Upload,
    part: &std::path::Path,
    message: String,
) -> Result<Response, ApiError> {
    let _ = std::fs::remove_file(part);
    state
        .store
        .update_upload(&u.id, u.bytes, "failed", Some(&message))
        .await?;
    Err(reject(state, &u.name, message))
}
