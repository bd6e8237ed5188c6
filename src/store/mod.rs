//! The service's state: rows in SQLite or PostgreSQL, files under the data folder.
//!
//! One [`Store`] serves both databases. Every query is written once, with `$1`-style
//! parameters that both drivers bind by number, and runs on whichever pool the store holds
//! (the [`on_db!`] dispatch compiles each body once per backend). Only the job claim differs:
//! `FOR UPDATE SKIP LOCKED` on PostgreSQL, an `UPDATE ... RETURNING` in a `BEGIN IMMEDIATE`
//! transaction on SQLite. Column types are the portable subset: TEXT, BIGINT (INTEGER on
//! SQLite), REAL/DOUBLE PRECISION; times are milliseconds since 1970 UTC; JSON is TEXT.
//!
//! Files live under the data folder at paths stored relative to it:
//! `files/<flight>/<upload>-<name>` (validated uploads), `uploads/<id>.part` (resumable uploads
//! in progress), `work/<job>-<fence>/` (a job attempt's scratch; `work/<job>-l<line>-<fence>/`
//! a line task's), `artifacts/<job>/<fence>/` (a succeeded attempt's outputs, moved there whole
//! before the row that names them commits; `artifacts/<job>/l<line>-<fence>/` a line task's,
//! before the task's row commits).
//! The artifacts may live in an S3-compatible bucket instead ([`Store::with_storage`],
//! `--storage s3://bucket/prefix`), under the same keys, each put whole before its row commits.

mod jobs;
mod keys;
mod lists;
mod migrate;
mod quota;
mod records;
mod resources;
mod sweep;
mod tasks;

pub use jobs::{ClaimedJob, FinishedJob, JobFinish};
pub use keys::NewKey;
pub use lists::{
    Cursor, DEFAULT_PAGE, FlightFilter, FlightOrder, JobFilter, MAX_PAGE, Page, PageRequest,
};
pub use quota::StorageUse;
pub use records::*;
pub use sweep::Swept;
pub use tasks::{ClaimedTask, NewTask, TaskFinish};

use sqlx::postgres::{PgConnectOptions, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{PgPool, SqlitePool};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

/// Why a store operation failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("bad database URL {url:?}: {message}")]
    Url { url: String, message: String },
    #[error("{0}")]
    Conflict(String),
    #[error("stored row is corrupt: {0}")]
    Corrupt(String),
    #[error("storage: {0}")]
    Blob(#[from] crate::blobs::BlobError),
}

/// How long a call waits for a PostgreSQL connection before it fails as unavailable.
pub const PG_ACQUIRE_TIMEOUT: Duration = Duration::from_secs(5);

impl StoreError {
    /// Whether the write found no room: SQLite's `SQLITE_FULL` (13), PostgreSQL's
    /// `disk_full` (53100), or a file of the store that could not be written for it.
    pub fn is_disk_full(&self) -> bool {
        match self {
            StoreError::Db(sqlx::Error::Database(d)) => {
                matches!(d.code().as_deref(), Some("13" | "53100"))
            }
            StoreError::Db(sqlx::Error::Io(e)) | StoreError::Io { source: e, .. } => {
                e.kind() == std::io::ErrorKind::StorageFull
                    || e.raw_os_error() == Some(libc::ENOSPC)
            }
            _ => false,
        }
    }

    /// Whether the database is away rather than the request wrong: no connection could be had
    /// in time, the connection broke, or the server is shutting down, starting up or refusing
    /// connections (SQLSTATE classes 08 and 57P). Such a call may succeed when tried again.
    pub fn is_unavailable(&self) -> bool {
        match self {
            StoreError::Db(
                sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Io(_),
            ) => true,
            StoreError::Db(sqlx::Error::Database(d)) => d
                .code()
                .is_some_and(|c| c.starts_with("08") || c.starts_with("57P")),
            _ => false,
        }
    }
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// The pool of one of the two backends.
#[derive(Clone, Debug)]
pub enum Db {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// Runs `$body` with `$pool` bound to the store's pool, whichever backend it is.
macro_rules! on_db {
    ($self:expr, $pool:ident => $body:expr) => {
        match &$self.db {
            $crate::store::Db::Sqlite($pool) => $body,
            $crate::store::Db::Postgres($pool) => $body,
        }
    };
}
pub(crate) use on_db;

/// A transaction that will write, and that runs alone among those of its kind, on both
/// databases: a transaction that reads first and writes after (the path a file replaces, the
/// next calibration version, the jobs that keep a flight from being deleted) then sees no other
/// one's writes in between. On SQLite it takes the write lock at its start (`BEGIN IMMEDIATE`,
/// which also keeps it from failing with `SQLITE_BUSY`); on PostgreSQL, where `BEGIN` alone
/// would let two such transactions read the same rows under READ COMMITTED, it takes one
/// transaction-level advisory lock ([`WRITE_LOCK_KEY`]) of the database. These transactions are
/// short (no file work inside them), so one at a time costs little.
pub(crate) trait BeginWrite {
    type Db: sqlx::Database;
    fn begin_write(
        &self,
    ) -> impl std::future::Future<Output = Result<sqlx::Transaction<'static, Self::Db>, sqlx::Error>>
    + Send;
}

impl BeginWrite for SqlitePool {
    type Db = sqlx::Sqlite;
    fn begin_write(
        &self,
    ) -> impl std::future::Future<
        Output = Result<sqlx::Transaction<'static, sqlx::Sqlite>, sqlx::Error>,
    > + Send {
        self.begin_with("BEGIN IMMEDIATE")
    }
}

impl BeginWrite for PgPool {
    type Db = sqlx::Postgres;
    async fn begin_write(&self) -> Result<sqlx::Transaction<'static, sqlx::Postgres>, sqlx::Error> {
        let mut tx = self.begin().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(WRITE_LOCK_KEY)
            .execute(&mut *tx)
            .await?;
        Ok(tx)
    }
}

/// The folder (and key prefix) of the flights' files: `files/<flight>/<upload>-<name>`.
pub const FILES_FOLDER: &str = "files";

/// The advisory lock of [`BeginWrite`] on PostgreSQL (per database): "lidarmil" in ASCII.
pub const WRITE_LOCK_KEY: i64 = 0x6c69_6461_726d_696c;

/// The database, the data folder, and where the files' and artifacts' bytes live.
#[derive(Clone, Debug)]
pub struct Store {
    pub db: Db,
    data_dir: PathBuf,
    /// The flights' files' and the jobs' artifacts' storage: the data folder (keys are the
    /// paths relative to it) unless [`Store::with_storage`] gave another.
    storage: crate::blobs::Storage,
}

/// `DIR/lidarmill.db` as a SQLite URL.
pub fn default_database_url(data_dir: &Path) -> String {
    format!("sqlite://{}", data_dir.join("lidarmill.db").display())
}

/// How long a starter on SQLite waits for others that hold the database's write lock (another
/// process migrating it, or switching a new file to WAL) before it gives up.
pub const SQLITE_OPEN_WAIT: Duration = Duration::from_secs(120);

/// Whether a SQLite call failed because another connection held the lock past the busy timeout
/// (`SQLITE_BUSY` and its extended codes).
fn sqlite_busy(e: &StoreError) -> bool {
    match e {
        StoreError::Db(sqlx::Error::Database(d)) => d
            .code()
            .and_then(|c| c.parse::<i32>().ok())
            .is_some_and(|c| c & 0xff == 5),
        _ => false,
    }
}

impl Store {
    /// Connects (creating the SQLite file and the data folder when missing) and migrates. On
    /// SQLite, a start that finds the database locked by another (several processes starting
    /// at once, each migrating in turn) tries again for up to [`SQLITE_OPEN_WAIT`].
    pub async fn open(database_url: &str, data_dir: &Path) -> Result<Store> {
        let started = std::time::Instant::now();
        loop {
            match Self::open_once(database_url, data_dir).await {
                Err(e)
                    if database_url.starts_with("sqlite:")
                        && sqlite_busy(&e)
                        && started.elapsed() < SQLITE_OPEN_WAIT =>
                {
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
                done => return done,
            }
        }
    }

    async fn open_once(database_url: &str, data_dir: &Path) -> Result<Store> {
        std::fs::create_dir_all(data_dir).map_err(|source| StoreError::Io {
            path: data_dir.display().to_string(),
            source,
        })?;
        let db = if database_url.starts_with("postgres://")
            || database_url.starts_with("postgresql://")
        {
            let opts = PgConnectOptions::from_str(database_url).map_err(|e| StoreError::Url {
                url: redact(database_url),
                message: e.to_string(),
            })?;
            // a server that is away (restarting, unreachable) costs a request at most the
            // acquire timeout before it answers 503; a broken connection is dropped on its
            // next use (sqlx tests each connection as it leaves the pool)
            let pool = PgPoolOptions::new()
                .max_connections(16)
                .acquire_timeout(PG_ACQUIRE_TIMEOUT)
                .connect_with(opts)
                .await?;
            Db::Postgres(pool)
        } else if database_url.starts_with("sqlite:") {
            let opts = SqliteConnectOptions::from_str(database_url)
                .map_err(|e| StoreError::Url {
                    url: redact(database_url),
                    message: e.to_string(),
                })?
                .create_if_missing(true)
                .journal_mode(SqliteJournalMode::Wal)
                // FULL: every commit is on the disk when it returns, as an acknowledged upload
                // or a succeeded job must be after a power cut (NORMAL in WAL mode survives a
                // crash of the process but may lose the last commits to a power cut)
                .synchronous(SqliteSynchronous::Full)
                .foreign_keys(true)
                .busy_timeout(Duration::from_secs(10));
            let pool = SqlitePoolOptions::new()
                .max_connections(8)
                .acquire_timeout(Duration::from_secs(10))
                .connect_with(opts)
                .await?;
            Db::Sqlite(pool)
        } else {
            return Err(StoreError::Url {
                url: redact(database_url),
                message: "expected sqlite://FILE or postgres://...".into(),
            });
        };
        let store = Store {
            db,
            data_dir: data_dir.to_path_buf(),
            storage: crate::blobs::Storage::Local(data_dir.to_path_buf()),
        };
        migrate::run(&store).await?;
        Ok(store)
    }

    pub fn backend(&self) -> &'static str {
        match self.db {
            Db::Sqlite(_) => "sqlite",
            Db::Postgres(_) => "postgres",
        }
    }

    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// The same store with the flights' files and the jobs' artifacts in `storage` (an S3
    /// bucket that every host reaches); a file's or an artifact's row then names its key
    /// there. The paths of the files (`DATA/files/...`) are mounted over the storage
    /// ([`crate::blobs::input::mount`]), so that a job reads its inputs from it by range on a
    /// host that has none of them on its disk. Open uploads, temporary files and the jobs'
    /// work folders stay in the data folder.
    pub fn with_storage(mut self, storage: crate::blobs::Storage) -> Store {
        self.storage = storage;
        if self.storage_in_data_dir() {
            crate::blobs::input::unmount(&self.data_dir.join(FILES_FOLDER));
        } else {
            crate::blobs::input::mount(
                &self.data_dir.join(FILES_FOLDER),
                FILES_FOLDER,
                self.storage.clone(),
            );
        }
        self
    }

    /// Where the files' and the artifacts' bytes live.
    pub fn storage(&self) -> &crate::blobs::Storage {
        &self.storage
    }

    /// Whether the files and the artifacts live in the data folder itself (where they are
    /// moved into place by renames and removed as folders).
    pub fn storage_in_data_dir(&self) -> bool {
        matches!(&self.storage, crate::blobs::Storage::Local(root) if *root == self.data_dir)
    }

    /// An absolute path for a path stored relative to the data folder.
    pub fn path(&self, relative: &str) -> PathBuf {
        self.data_dir.join(relative)
    }

    /// Makes the folder `relative` and every folder up to the data folder durable: after a
    /// file was renamed into it (or it was made), its entries survive a power cut once this
    /// returns. A row that names the file commits after it (docs/conventions.md, "Durability").
    pub fn sync_dirs(&self, relative: &str) -> std::io::Result<()> {
        let mut dir = self.data_dir.join(relative);
        loop {
            std::fs::File::open(&dir)?.sync_all()?;
            if dir == self.data_dir || !dir.pop() || !dir.starts_with(&self.data_dir) {
                return Ok(());
            }
        }
    }

    /// The database answers.
    pub async fn ping(&self) -> Result<()> {
        on_db!(self, pool => {
            sqlx::query("SELECT 1").execute(pool).await?;
        });
        Ok(())
    }

    pub async fn close(&self) {
        on_db!(self, pool => pool.close().await)
    }
}

/// The URL without its password, for messages.
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let creds = &url[s + 3..at];
            match creds.find(':') {
                Some(c) => format!("{}{}:***{}", &url[..s + 3], &creds[..c], &url[at..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

/// Milliseconds since 1970 UTC.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// A new identifier: a UUID v7 in its text form, so that ids sort by the time they were made
/// (milliseconds, then a counter within the same millisecond, then random bits).
pub fn new_id() -> String {
    uuid::Uuid::now_v7().to_string()
}

/// Fills `buf` from the operating system's random source.
pub fn fill_random(buf: &mut [u8]) {
    if getrandom::fill(buf).is_err() {
        // no OS randomness: a fatal misconfiguration of the host, not of the input
        panic!("the operating system's random source failed");
    }
}

/// Lower-case hexadecimal.
pub fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        s.push(DIGITS[(b >> 4) as usize] as char);
        s.push(DIGITS[(b & 15) as usize] as char);
    }
    s
}

/// SHA-256 of `bytes`, hexadecimal.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex(&sha2::Sha256::digest(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_uuid_v7_text_that_sort_by_creation() {
        let ids: Vec<String> = (0..2000).map(|_| new_id()).collect();
        for w in ids.windows(2) {
            assert_eq!(w[0].len(), 36);
            assert_eq!(&w[0][14..15], "7", "{}", w[0]);
            assert!(w[0] < w[1], "{} then {}", w[0], w[1]);
        }
        let t_ms = u64::from_str_radix(&ids[0][..8], 16).unwrap() << 16
            | u64::from_str_radix(&ids[0][9..13], 16).unwrap();
        assert!((t_ms as i64 - now_ms()).abs() < 60_000, "time field {t_ms}");
    }

    #[test]
    fn a_database_password_is_not_repeated_in_messages() {
        assert_eq!(
            redact("postgres://u:secret@h:5432/db"),
            "postgres://u:***@h:5432/db"
        );
        assert_eq!(redact("sqlite://x.db"), "sqlite://x.db");
    }

    #[test]
    fn sha256_of_abc_is_the_fips_vector() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
