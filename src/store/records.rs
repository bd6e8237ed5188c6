//! The rows, as the rest of the service sees them, and their reading from either backend.

use super::StoreError;
use serde_json::Value;
use sqlx::Row;
use sqlx::postgres::PgRow;
use sqlx::sqlite::SqliteRow;

/// Column access shared by the two backends' rows.
pub(crate) trait Get {
    fn text(&self, col: &str) -> Result<String, StoreError>;
    fn opt_text(&self, col: &str) -> Result<Option<String>, StoreError>;
    fn int(&self, col: &str) -> Result<i64, StoreError>;
    fn opt_int(&self, col: &str) -> Result<Option<i64>, StoreError>;
    fn real(&self, col: &str) -> Result<f64, StoreError>;
    fn json(&self, col: &str) -> Result<Value, StoreError> {
        let t = self.text(col)?;
        serde_json::from_str(&t).map_err(|e| StoreError::Corrupt(format!("column {col}: {e}")))
    }
    fn opt_json(&self, col: &str) -> Result<Option<Value>, StoreError> {
        match self.opt_text(col)? {
            None => Ok(None),
            Some(t) => serde_json::from_str(&t)
                .map(Some)
                .map_err(|e| StoreError::Corrupt(format!("column {col}: {e}"))),
        }
    }
}

macro_rules! impl_get {
    ($row:ty) => {
        impl Get for $row {
            fn text(&self, col: &str) -> Result<String, StoreError> {
                Ok(self.try_get::<String, _>(col)?)
            }
            fn opt_text(&self, col: &str) -> Result<Option<String>, StoreError> {
                Ok(self.try_get::<Option<String>, _>(col)?)
            }
            fn int(&self, col: &str) -> Result<i64, StoreError> {
                Ok(self.try_get::<i64, _>(col)?)
            }
            fn opt_int(&self, col: &str) -> Result<Option<i64>, StoreError> {
                Ok(self.try_get::<Option<i64>, _>(col)?)
            }
            fn real(&self, col: &str) -> Result<f64, StoreError> {
                Ok(self.try_get::<f64, _>(col)?)
            }
        }
    };
}
impl_get!(SqliteRow);
impl_get!(PgRow);

/// An organisation: the unit of access.
#[derive(Clone, Debug)]
pub struct Org {
    pub id: String,
    pub name: String,
    /// Key of the HMAC-SHA256 that signs its callbacks.
    pub callback_secret: String,
    pub created_at: i64,
    /// Most bytes its files, artifacts and open uploads may take together; `None`: no quota.
    pub quota_bytes: Option<i64>,
}

impl Org {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(Org {
            id: r.text("id")?,
            name: r.text("name")?,
            callback_secret: r.text("callback_secret")?,
            created_at: r.int("created_at")?,
            quota_bytes: r.opt_int("quota_bytes")?,
        })
    }
}

#[derive(Clone, Debug)]
pub struct Sensor {
    pub id: String,
    pub org_id: String,
    pub name: String,
    /// The sensor.json object.
    pub config: Value,
    pub created_at: i64,
}

impl Sensor {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(Sensor {
            id: r.text("id")?,
            org_id: r.text("org_id")?,
            name: r.text("name")?,
            config: r.json("config")?,
            created_at: r.int("created_at")?,
        })
    }
}

/// One immutable version of a sensor's calibration.
#[derive(Clone, Debug)]
pub struct CalibrationSet {
    pub sensor_id: String,
    pub version: i64,
    pub valid_from: i64,
    /// A calibration.json object (formats::calibration::CalibrationFile).
    pub calibration: Value,
    /// `manual` (entered), `sensor` (the sensor's configuration), or `job`.
    pub source: String,
    pub source_job_id: Option<String>,
    pub note: Option<String>,
    pub created_at: i64,
}

impl CalibrationSet {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(CalibrationSet {
            sensor_id: r.text("sensor_id")?,
            version: r.int("version")?,
            valid_from: r.int("valid_from")?,
            calibration: r.json("calibration")?,
            source: r.text("source")?,
            source_job_id: r.opt_text("source_job_id")?,
            note: r.opt_text("note")?,
            created_at: r.int("created_at")?,
        })
    }
}

/// What a new calibration set holds.
#[derive(Clone, Debug)]
pub struct NewCalibration {
    pub valid_from: i64,
    pub calibration: Value,
    pub source: String,
    pub source_job_id: Option<String>,
    pub note: Option<String>,
}

#[derive(Clone, Debug)]
pub struct Flight {
    pub id: String,
    pub org_id: String,
    pub sensor_id: String,
    pub name: String,
    pub flown_at: i64,
    pub crs: String,
    pub created_at: i64,
}

impl Flight {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(Flight {
            id: r.text("id")?,
            org_id: r.text("org_id")?,
            sensor_id: r.text("sensor_id")?,
            name: r.text("name")?,
            flown_at: r.int("flown_at")?,
            crs: r.text("crs")?,
            created_at: r.int("created_at")?,
        })
    }
}

/// A validated file of a flight.
#[derive(Clone, Debug)]
pub struct FileRecord {
    pub flight_id: String,
    pub name: String,
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    pub summary: Value,
    /// Relative to the data folder.
    pub path: String,
    pub created_at: i64,
    /// A trajectory text export's column map (the upload's `columns`), for the jobs.
    pub trajectory_columns: Option<String>,
}

impl FileRecord {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(FileRecord {
            flight_id: r.text("flight_id")?,
            name: r.text("name")?,
            kind: r.text("kind")?,
            bytes: r.int("bytes")?,
            sha256: r.text("sha256")?,
            summary: r.json("summary")?,
            path: r.text("path")?,
            created_at: r.int("created_at")?,
            trajectory_columns: r.opt_text("trajectory_columns")?,
        })
    }
}

/// What a new resumable upload is.
#[derive(Clone, Copy, Debug)]
pub struct UploadSpec<'a> {
    pub name: &'a str,
    pub kind: &'a str,
    /// The whole file's size.
    pub bytes: i64,
    /// The whole file's SHA-256, lower-case hexadecimal.
    pub sha256: &'a str,
    /// A trajectory text export's column map.
    pub trajectory_columns: Option<&'a str>,
}

/// A resumable upload.
#[derive(Clone, Debug)]
pub struct Upload {
    pub id: String,
    pub org_id: String,
    pub flight_id: String,
    pub name: String,
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    pub received: i64,
    /// `open`, `complete` or `failed`.
    pub state: String,
    pub error: Option<String>,
    pub created_at: i64,
    pub updated_at: i64,
    /// The column map given for a trajectory text export, kept for the file.
    pub trajectory_columns: Option<String>,
}

impl Upload {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(Upload {
            id: r.text("id")?,
            org_id: r.text("org_id")?,
            flight_id: r.text("flight_id")?,
            name: r.text("name")?,
            kind: r.text("kind")?,
            bytes: r.int("bytes")?,
            sha256: r.text("sha256")?,
            received: r.int("received")?,
            state: r.text("state")?,
            error: r.opt_text("error")?,
            created_at: r.int("created_at")?,
            updated_at: r.int("updated_at")?,
            trajectory_columns: r.opt_text("trajectory_columns")?,
        })
    }

    /// Where its bytes are gathered, relative to the data folder.
    pub fn part_path(&self) -> String {
        format!("uploads/{}.part", self.id)
    }
}

/// A job row.
#[derive(Clone, Debug)]
pub struct Job {
    pub id: String,
    pub org_id: String,
    pub flight_id: String,
    pub job_type: String,
    pub params: Value,
    /// queued, running, succeeded, failed, canceled
    pub state: String,
    pub stage: Option<String>,
    pub progress: f64,
    pub attempts: i64,
    pub max_attempts: i64,
    pub run_after: i64,
    pub lease_owner: Option<String>,
    pub lease_expires_at: Option<i64>,
    pub fence: i64,
    pub cancel_requested: bool,
    pub error: Option<String>,
    pub result: Option<Value>,
    pub callback_url: Option<String>,
    pub idempotency_key: Option<String>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub updated_at: i64,
}

impl Job {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(Job {
            id: r.text("id")?,
            org_id: r.text("org_id")?,
            flight_id: r.text("flight_id")?,
            job_type: r.text("type")?,
            params: r.json("params")?,
            state: r.text("state")?,
            stage: r.opt_text("stage")?,
            progress: r.real("progress")?,
            attempts: r.int("attempts")?,
            max_attempts: r.int("max_attempts")?,
            run_after: r.int("run_after")?,
            lease_owner: r.opt_text("lease_owner")?,
            lease_expires_at: r.opt_int("lease_expires_at")?,
            fence: r.int("fence")?,
            cancel_requested: r.int("cancel_requested")? != 0,
            error: r.opt_text("error")?,
            result: r.opt_json("result")?,
            callback_url: r.opt_text("callback_url")?,
            idempotency_key: r.opt_text("idempotency_key")?,
            created_at: r.int("created_at")?,
            started_at: r.opt_int("started_at")?,
            finished_at: r.opt_int("finished_at")?,
            updated_at: r.int("updated_at")?,
        })
    }

    pub fn is_terminal(&self) -> bool {
        matches!(self.state.as_str(), "succeeded" | "failed" | "canceled")
    }
}

/// What a new job is.
#[derive(Clone, Debug)]
pub struct NewJob {
    pub flight_id: String,
    pub job_type: String,
    pub params: Value,
    pub callback_url: Option<String>,
    pub idempotency_key: Option<String>,
    pub max_attempts: i64,
}

/// One attempt at a job, by one worker.
#[derive(Clone, Debug)]
pub struct JobAttempt {
    pub job_id: String,
    pub fence: i64,
    pub attempt: i64,
    pub worker: String,
    pub started_at: i64,
    pub finished_at: Option<i64>,
    pub outcome: Option<String>,
    pub error: Option<String>,
}

impl JobAttempt {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(JobAttempt {
            job_id: r.text("job_id")?,
            fence: r.int("fence")?,
            attempt: r.int("attempt")?,
            worker: r.text("worker")?,
            started_at: r.int("started_at")?,
            finished_at: r.opt_int("finished_at")?,
            outcome: r.opt_text("outcome")?,
            error: r.opt_text("error")?,
        })
    }
}

/// A job's output file.
#[derive(Clone, Debug)]
pub struct Artifact {
    pub job_id: String,
    pub name: String,
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    pub content_type: String,
    /// Relative to the data folder.
    pub path: String,
    pub created_at: i64,
}

impl Artifact {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(Artifact {
            job_id: r.text("job_id")?,
            name: r.text("name")?,
            kind: r.text("kind")?,
            bytes: r.int("bytes")?,
            sha256: r.text("sha256")?,
            content_type: r.text("content_type")?,
            path: r.text("path")?,
            created_at: r.int("created_at")?,
        })
    }
}

/// A callback waiting to be delivered.
#[derive(Clone, Debug)]
pub struct OutboxItem {
    pub id: String,
    pub org_id: String,
    pub job_id: String,
    pub url: String,
    pub body: String,
    pub state: String,
    pub attempts: i64,
    pub next_attempt_at: i64,
    pub last_error: Option<String>,
    pub created_at: i64,
    pub delivered_at: Option<i64>,
}

impl OutboxItem {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(OutboxItem {
            id: r.text("id")?,
            org_id: r.text("org_id")?,
            job_id: r.text("job_id")?,
            url: r.text("url")?,
            body: r.text("body")?,
            state: r.text("state")?,
            attempts: r.int("attempts")?,
            next_attempt_at: r.int("next_attempt_at")?,
            last_error: r.opt_text("last_error")?,
            created_at: r.int("created_at")?,
            delivered_at: r.opt_int("delivered_at")?,
        })
    }
}

/// What an API key may do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scope {
    /// Read everything of its organisation; change nothing.
    Read,
    /// Read and change sensors, flights, files and jobs.
    Write,
    /// Also make, list and revoke keys.
    Admin,
}

impl Scope {
    pub fn as_str(self) -> &'static str {
        match self {
            Scope::Read => "read",
            Scope::Write => "write",
            Scope::Admin => "admin",
        }
    }

    pub fn parse(s: &str) -> Option<Scope> {
        match s {
            "read" => Some(Scope::Read),
            "write" => Some(Scope::Write),
            "admin" => Some(Scope::Admin),
            _ => None,
        }
    }

    /// `self` allows what `needed` allows.
    pub fn covers(self, needed: Scope) -> bool {
        let rank = |s: Scope| match s {
            Scope::Read => 0,
            Scope::Write => 1,
            Scope::Admin => 2,
        };
        rank(self) >= rank(needed)
    }
}

/// An API key as stored: its hash, never the key.
#[derive(Clone, Debug)]
pub struct ApiKey {
    pub id: String,
    pub org_id: String,
    pub name: String,
    pub scope: Scope,
    /// The key's first characters, to tell keys apart in lists.
    pub prefix: String,
    pub created_at: i64,
    pub expires_at: Option<i64>,
    pub revoked_at: Option<i64>,
}

impl ApiKey {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        let scope = r.text("scope")?;
        Ok(ApiKey {
            id: r.text("id")?,
            org_id: r.text("org_id")?,
            name: r.text("name")?,
            scope: Scope::parse(&scope)
                .ok_or_else(|| StoreError::Corrupt(format!("api_keys.scope {scope:?}")))?,
            prefix: r.text("prefix")?,
            created_at: r.int("created_at")?,
            expires_at: r.opt_int("expires_at")?,
            revoked_at: r.opt_int("revoked_at")?,
        })
    }

    /// Not revoked and not expired at `now_ms`.
    pub fn is_live(&self, now_ms: i64) -> bool {
        self.revoked_at.is_none() && self.expires_at.is_none_or(|t| t > now_ms)
    }
}

/// One line of a job split across workers ([`crate::store::Store::claim_task`]).
#[derive(Clone, Debug)]
pub struct Task {
    pub job_id: String,
    /// The line's position in the flight, from 0.
    pub line: i64,
    /// The line's upload name.
    pub name: String,
    /// What the task was made from: tasks of other inputs are made again.
    pub inputs_key: String,
    /// queued, running, succeeded, failed, canceled
    pub state: String,
    pub progress: f64,
    pub attempts: i64,
    pub max_attempts: i64,
    pub run_after: i64,
    pub lease_owner: Option<String>,
    pub lease_expires_at: Option<i64>,
    pub fence: i64,
    /// The worker of the latest attempt.
    pub worker: Option<String>,
    pub error: Option<String>,
    /// What the line's attempt that succeeded returned.
    pub result: Option<Value>,
    /// Its artifacts, in place (`artifacts/<job>/l<line>-<fence>/`).
    pub artifacts: Vec<Artifact>,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub updated_at: i64,
}

impl Task {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        let job_id = r.text("job_id")?;
        let artifacts = match r.opt_json("artifacts")? {
            None => Vec::new(),
            Some(v) => artifacts_from_json(&v, &job_id)?,
        };
        Ok(Task {
            job_id,
            line: r.int("line")?,
            name: r.text("name")?,
            inputs_key: r.text("inputs_key")?,
            state: r.text("state")?,
            progress: r.real("progress")?,
            attempts: r.int("attempts")?,
            max_attempts: r.int("max_attempts")?,
            run_after: r.int("run_after")?,
            lease_owner: r.opt_text("lease_owner")?,
            lease_expires_at: r.opt_int("lease_expires_at")?,
            fence: r.int("fence")?,
            worker: r.opt_text("worker")?,
            error: r.opt_text("error")?,
            result: r.opt_json("result")?,
            artifacts,
            started_at: r.opt_int("started_at")?,
            finished_at: r.opt_int("finished_at")?,
            updated_at: r.int("updated_at")?,
        })
    }

    /// Whether no worker will run it again (until the job is retried).
    pub fn is_terminal(&self) -> bool {
        matches!(self.state.as_str(), "succeeded" | "failed" | "canceled")
    }
}

/// The artifacts of a task as its row keeps them.
pub(crate) fn artifacts_to_json(list: &[Artifact]) -> Value {
    Value::Array(
        list.iter()
            .map(|a| {
                serde_json::json!({
                    "name": a.name, "kind": a.kind, "bytes": a.bytes, "sha256": a.sha256,
                    "content_type": a.content_type, "path": a.path, "created_at": a.created_at,
                })
            })
            .collect(),
    )
}

pub(crate) fn artifacts_from_json(v: &Value, job_id: &str) -> Result<Vec<Artifact>, StoreError> {
    let bad = || StoreError::Corrupt(format!("a task's artifacts: {v}"));
    let items = v.as_array().ok_or_else(bad)?;
    items
        .iter()
        .map(|a| {
            let text = |k: &str| a.get(k).and_then(Value::as_str).map(str::to_string);
            let int = |k: &str| a.get(k).and_then(Value::as_i64);
            let read = || {
                Some(Artifact {
                    job_id: job_id.to_string(),
                    name: text("name")?,
                    kind: text("kind")?,
                    bytes: int("bytes")?,
                    sha256: text("sha256")?,
                    content_type: text("content_type")?,
                    path: text("path")?,
                    created_at: int("created_at")?,
                })
            };
            read().ok_or_else(bad)
        })
        .collect()
}

/// One attempt at a task, by one worker.
#[derive(Clone, Debug)]
pub struct TaskAttempt {
    pub job_id: String,
    pub line: i64,
    pub fence: i64,
    pub attempt: i64,
    pub worker: String,
    pub started_at: i64,
    pub finished_at: Option<i64>,
    pub outcome: Option<String>,
    pub error: Option<String>,
}

impl TaskAttempt {
    pub(crate) fn from_row(r: &impl Get) -> Result<Self, StoreError> {
        Ok(TaskAttempt {
            job_id: r.text("job_id")?,
            line: r.int("line")?,
            fence: r.int("fence")?,
            attempt: r.int("attempt")?,
            worker: r.text("worker")?,
            started_at: r.int("started_at")?,
            finished_at: r.opt_int("finished_at")?,
            outcome: r.opt_text("outcome")?,
            error: r.opt_text("error")?,
        })
    }
}
