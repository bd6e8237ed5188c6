//! The processes: `serve` (API + workers + callback dispatcher), `worker` (workers and the
//! dispatcher only), `token create`, and a service started in-process on a loopback port
//! (for `demo`, the tests and the benchmarks).

pub mod demo;

use crate::api::{self, ApiConfig, AppState};
use crate::jobs::callbacks::{CallbackPolicy, run_dispatcher};
use crate::jobs::worker::{WorkerConfig, run_workers};
use crate::store::Scope;
use crate::store::{Store, StoreError, default_database_url};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// Where state lives.
#[derive(Clone, Debug)]
pub struct StoreOptions {
    pub data: PathBuf,
    /// `None`: SQLite at `DATA/lidarmill.db`.
    pub database: Option<String>,
    /// Where the artifacts live: `None` for the data folder, or `s3://bucket/prefix` (module
    /// docs of [`crate::blobs`]).
    pub storage: Option<String>,
}

impl StoreOptions {
    pub fn url(&self) -> String {
        self.database
            .clone()
            .unwrap_or_else(|| default_database_url(&self.data))
    }

    pub async fn open(&self) -> Result<Store, StoreError> {
        let store = Store::open(&self.url(), &self.data).await?;
        match self.storage.as_deref().filter(|s| !s.is_empty()) {
            None => Ok(store),
            Some(spec) => {
                let storage = crate::blobs::Storage::open(spec)?;
                storage.check().await?;
                Ok(store.with_storage(storage))
            }
        }
    }
}

/// A running service: its address, and how to stop it.
pub struct Running {
    pub addr: SocketAddr,
    pub store: Store,
    stop: watch::Sender<bool>,
    http: JoinHandle<std::io::Result<()>>,
    background: Vec<JoinHandle<()>>,
}

impl Running {
    /// `http://127.0.0.1:PORT`.
    pub fn base_url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Stops taking requests, lets those in flight finish, hands running jobs back.
    pub async fn shutdown(self) {
        let _ = self.stop.send(true);
        let _ = self.http.await;
        for h in self.background {
            let _ = h.await;
        }
    }
}

/// Starts the API on `bind` with `workers` worker loops (0: API only) and the callback
/// dispatcher, callbacks going where `callbacks` lets them, with the API's default limits.
pub async fn start(
    store: Store,
    bind: &str,
    workers: WorkerConfig,
    callbacks: CallbackPolicy,
) -> std::io::Result<Running> {
    start_with(store, bind, workers, callbacks, ApiConfig::default()).await
}

/// [`start`] with the API's limits and openings.
pub async fn start_with(
    store: Store,
    bind: &str,
    workers: WorkerConfig,
    callbacks: CallbackPolicy,
    api: ApiConfig,
) -> std::io::Result<Running> {
    let listener = tokio::net::TcpListener::bind(bind).await?;
    let addr = listener.local_addr()?;
    let (stop, rx) = watch::channel(false);
    let state = AppState::new(store.clone(), rx.clone(), callbacks.clone(), api);
    let mut http_stop = rx.clone();
    let http = tokio::spawn(api::serve(listener, state, async move {
        let _ = http_stop.wait_for(|s| *s).await;
    }));
    let mut background = Vec::new();
    if workers.workers > 0 {
        background.push(tokio::spawn(run_workers(
            store.clone(),
            workers,
            rx.clone(),
        )));
    }
    background.push(tokio::spawn(run_sweeper(store.clone(), rx.clone())));
    if !callbacks.no_dispatch {
        background.push(tokio::spawn(run_dispatcher(store.clone(), callbacks, rx)));
    }
    Ok(Running {
        addr,
        store,
        stop,
        http,
        background,
    })
}

/// How often a `serve` process sweeps the data folder's leftovers.
pub const SWEEP_EVERY: std::time::Duration = std::time::Duration::from_secs(3600);

/// How long ago a leftover must have been written for a sweep to remove it: far longer than a
/// file takes from its last byte to its row (see [`Store::sweep_leftovers`]).
pub const SWEEP_AGE: std::time::Duration = std::time::Duration::from_secs(3600);

/// Sweeps the leftovers of crashes ([`Store::sweep_leftovers`]) at start and every
/// [`SWEEP_EVERY`] until `stop` turns true.
async fn run_sweeper(store: Store, mut stop: watch::Receiver<bool>) {
    let mut tick = tokio::time::interval(SWEEP_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => match store.sweep_leftovers(SWEEP_AGE).await {
                Ok(s) if s.files > 0 => {
                    tracing::info!(files = s.files, bytes = s.bytes, "leftovers swept");
                }
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "sweeping leftovers failed"),
            },
            _ = async { drop(stop.wait_for(|s| *s).await) } => return,
        }
    }
}

/// Starts workers (and the dispatcher) only.
pub fn start_workers(
    store: Store,
    workers: WorkerConfig,
    callbacks: CallbackPolicy,
) -> (watch::Sender<bool>, Vec<JoinHandle<()>>) {
    let (stop, rx) = watch::channel(false);
    let mut handles = vec![tokio::spawn(run_workers(
        store.clone(),
        workers,
        rx.clone(),
    ))];
    if !callbacks.no_dispatch {
        handles.push(tokio::spawn(run_dispatcher(store, callbacks, rx)));
    }
    (stop, handles)
}

/// Resolves at SIGTERM or Ctrl-C.
pub async fn termination() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// `lidarmill token create`: the organisation (created when missing) and a new key of that
/// name and scope (the first key of an organisation is an `admin` one, which makes the others
/// over the API).
pub async fn create_token(
    opts: &StoreOptions,
    org: &str,
    name: &str,
    scope: Scope,
) -> Result<String, StoreError> {
    let store = opts.open().await?;
    let org = store.ensure_org(org).await?;
    let key = store.create_api_key(&org.id, name, scope, None).await?;
    store.close().await;
    Ok(key.secret)
}

/// `lidarmill org quota`: sets (`Some(Some(bytes))`), lifts (`Some(None)`) or leaves (`None`) the
/// organisation's storage quota; its use afterwards, as the JSON `GET /v1/usage` answers.
pub async fn org_quota(
    opts: &StoreOptions,
    org: &str,
    quota: Option<Option<i64>>,
) -> Result<String, StoreError> {
    let store = opts.open().await?;
    let Some(o) = store.org_by_name(org).await? else {
        store.close().await;
        return Err(StoreError::Conflict(format!("no organisation {org:?}")));
    };
    if let Some(q) = quota {
        store.set_storage_quota(&o.id, q).await?;
    }
    let u = store.storage_use(&o.id).await?;
    store.close().await;
    Ok(serde_json::json!({
        "org": org,
        "used_bytes": u.used(),
        "files_bytes": u.files,
        "artifacts_bytes": u.artifacts,
        "uploads_bytes": u.uploads,
        "quota_bytes": u.quota,
    })
    .to_string())
}

/// The data folder exists and is writable.
pub fn check_data_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let probe = dir.join(".write-check");
    std::fs::write(&probe, b"")?;
    std::fs::remove_file(&probe)
}
