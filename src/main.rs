//! The `lidarmill` command line: a thin shell over the library's pipelines.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use lidarmill::calib::strip_corrections::{CorrectionModel, CorrectionOptions};
use lidarmill::calib::{IterationRecord, Unknown};
use lidarmill::formats::calibration::CalibrationFile;
use lidarmill::formats::las::LasFlavor;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::geodesy::crs::CrsSpec;
use lidarmill::geodesy::geoid::Geoid;
use lidarmill::georef::Calibration;
use lidarmill::pipeline::calibrate::{
    AdjustOptions, CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate,
    write_calibration, write_corrected_trajectories,
};
use lidarmill::pipeline::georef::{DEFAULT_CHUNK_PULSES, GeorefRequest, OutputFormat, run_georef};
use lidarmill::pipeline::report::{ReportOptions, ReportRequest, run_report};
use lidarmill::pipeline::scans::{ScanFormat, ScanOptions};
use lidarmill::pipeline::{NoProgress, Progress};
use lidarmill::report::base_qc::BaseQcLimits;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "lidarmill",
    version,
    about = "Airborne LiDAR georeferencing, boresight calibration and accuracy reports"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log lines as `text` or `json` (one object a line), on stderr.
    #[arg(
        long,
        global = true,
        default_value = "text",
        env = "LIDARMILL_LOG_FORMAT"
    )]
    log_format: String,
    /// What to log: a level (`info`), or targets with levels (`info,lidarmill::http=warn`).
    /// By default `info`; `warn` for `demo`, whose own lines tell its progress.
    #[arg(long, global = true, env = "LIDARMILL_LOG")]
    log_level: Option<String>,
}

#[derive(Clone, Copy, ValueEnum)]
enum MethodArg {
    Planes,
    Targets,
}

#[derive(Clone, Copy, ValueEnum)]
enum FormatArg {
    Las,
    Laz,
}

#[derive(Clone, Copy, ValueEnum)]
enum LasVersionArg {
    #[value(name = "1.4")]
    V14,
    #[value(name = "1.2")]
    V12,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a flight: trajectory, raw pulses, sensor.json, truth, targets and check points.
    Simulate {
        /// A built-in scenario (mars-3000, mars-3000-drift, uav-120, uav-120-drift, tiny, tiny-full)
        /// or a scenario JSON file.
        #[arg(long)]
        scenario: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Override the scenario's range noise (m), e.g. 0 for exact ranges.
        #[arg(long)]
        range_noise_m: Option<f64>,
        /// Also deliver the strips, georeferenced with sensor.json, as vendor LAS flight lines:
        /// las14/line_<n>.las (LAS 1.4 format 8) and las12/line_<n>.las (LAS 1.2 format 3).
        #[arg(long)]
        las: bool,
    },
    /// Georeference scan files (raw pulses, Optech CSD, delivered LAS/LAZ lines) into LAS/LAZ,
    /// one file per strip, and georef.json.
    Georef {
        /// The sensor configuration; optional for CSD files, whose header carries the boresight
        /// and lever arm.
        #[arg(long)]
        sensor: Option<PathBuf>,
        /// The trajectory (SBET or text export); optional for CSD files, which carry their own.
        #[arg(long)]
        trajectory: Option<PathBuf>,
        #[command(flatten)]
        inputs: InputArgs,
        /// A calibration.json whose values replace the sensor's.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// auto (WGS84 UTM zone of the trajectory) or EPSG:<code> of a projected CRS.
        #[arg(long, default_value = "auto")]
        crs: String,
        #[arg(long, value_enum, default_value_t = FormatArg::Las)]
        format: FormatArg,
        /// LAS 1.4 point format 6, or LAS 1.2 point format 1 for old software.
        #[arg(long, value_enum, default_value_t = LasVersionArg::V14)]
        las_version: LasVersionArg,
        #[arg(long)]
        out: PathBuf,
        /// Pulses per streamed chunk.
        #[arg(long, default_value_t = DEFAULT_CHUNK_PULSES)]
        chunk_pulses: usize,
        /// Scan files, one per strip: .lmr (or CSV), Optech .csd, delivered .las/.laz lines.
        #[arg(required = true)]
        scans: Vec<PathBuf>,
    },
    /// Estimate the boresight (and optionally more calibration terms) from overlapping strips
    /// or calibration targets; writes calibration.json.
    Calibrate {
        #[arg(long)]
        sensor: Option<PathBuf>,
        #[arg(long)]
        trajectory: Option<PathBuf>,
        #[command(flatten)]
        inputs: InputArgs,
        /// Calibration targets (GeoJSON); needed by --method targets, a starting value for planes.
        #[arg(long)]
        targets: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = MethodArg::Planes)]
        method: MethodArg,
        /// Terms to estimate besides the boresight: lever_arm, lever_arm_xy, range_offset,
        /// scan_angle_scale, scan_angle_offset, time_offset (comma-separated).
        #[arg(long, default_value = "boresight")]
        estimate: String,
        #[arg(long)]
        out: PathBuf,
        /// Most pulses used over all strips (every k-th beyond).
        #[arg(long, default_value_t = DEFAULT_MAX_MEASUREMENTS)]
        max_pulses: usize,
        /// Strip adjustment: per-line trajectory corrections estimated with the calibration,
        /// `none`, `offset`, `linear` or `spline[:N]` (nodes every N s). With a model, the
        /// corrected SBETs and the corrections table are written beside --out.
        #[arg(long, default_value = "none")]
        trajectory_model: String,
        /// Lines held as recorded (1-based positions among the scans, comma-separated).
        #[arg(long)]
        fix_lines: Option<String>,
        /// SMRMSG or POQ file: its mean sigmas are the corrections' a-priori sigmas.
        #[arg(long)]
        smrmsg: Option<PathBuf>,
        /// Check points used as ground control, CSV `id,x,y,z` in the output CRS.
        #[arg(long)]
        control: Option<PathBuf>,
        /// Ids of --control kept out of the adjustment (check points), comma-separated.
        #[arg(long)]
        control_holdout: Option<String>,
        /// One-sigma of a control point's height (m).
        #[arg(long, default_value_t = 0.02)]
        control_sigma_m: f64,
        /// Scan files, one per strip: .lmr (or CSV), Optech .csd, delivered .las/.laz lines.
        #[arg(required = true)]
        scans: Vec<PathBuf>,
    },
    /// The accuracy and QC report of a flight: report.json, report.html and PNG plots.
    Report {
        #[arg(long)]
        sensor: Option<PathBuf>,
        #[arg(long)]
        trajectory: Option<PathBuf>,
        #[command(flatten)]
        inputs: InputArgs,
        /// SMRMSG trajectory sigmas, used by the error propagation instead of the budget's.
        #[arg(long)]
        smrmsg: Option<PathBuf>,
        /// A calibration.json: the report compares the sensor's values (before) with it (after).
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// The strip adjustment's corrected SBET (`trajectory_corrected.sbet`), which the
        /// calibration goes with: the "after" is georeferenced with it, the "before" with
        /// --trajectory.
        #[arg(long)]
        corrected_trajectory: Option<PathBuf>,
        /// The strip adjustment's `trajectory_corrections.csv`: each line's corrections are
        /// summarized and plotted over time.
        #[arg(long)]
        trajectory_corrections: Option<PathBuf>,
        /// Check points, CSV `id,x,y,z` in the output CRS.
        #[arg(long)]
        checkpoints: Option<PathBuf>,
        /// Calibration targets, GeoJSON polygons.
        #[arg(long)]
        targets: Option<PathBuf>,
        /// The GNSS base station's RINEX observation file (2.x-4.x, CRINEX, gzip).
        #[arg(long)]
        base: Option<PathBuf>,
        /// Also write <strip>_tpu.las with per-point sigmas as LAS 1.4 extra bytes.
        #[arg(long)]
        tpu: bool,
        /// auto (WGS84 UTM zone of the trajectory) or EPSG:<code> of a projected CRS.
        #[arg(long, default_value = "auto")]
        crs: String,
        /// Grid cell for the overlap and precision measurements (m); automatic by default.
        #[arg(long)]
        cell_m: Option<f64>,
        /// Base logging wanted before and after the trajectory (minutes).
        #[arg(long, default_value_t = 30.0)]
        base_margin_min: f64,
        /// Largest base-to-aircraft distance before a warning (km).
        #[arg(long, default_value_t = 30.0)]
        max_baseline_km: f64,
        /// The check points' own vertical accuracy (m, 1 sigma), for the ASPRS 2023 statement.
        #[arg(long, default_value_t = 0.0)]
        checkpoint_sigma_m: f64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = DEFAULT_CHUNK_PULSES)]
        chunk_pulses: usize,
        /// Scan files, one per strip: .lmr (or CSV), Optech .csd, delivered .las/.laz lines.
        #[arg(required = true)]
        scans: Vec<PathBuf>,
    },
    /// The pulses behind delivered LAS/LAZ lines (or CSD files), written as .lmr: what the
    /// scanner must have measured.
    Pulses {
        #[arg(long)]
        sensor: Option<PathBuf>,
        #[arg(long)]
        trajectory: Option<PathBuf>,
        #[command(flatten)]
        inputs: InputArgs,
        /// Write the CSV form of .lmr instead of the binary one.
        #[arg(long)]
        csv: bool,
        #[arg(long)]
        out: PathBuf,
        #[arg(required = true)]
        scans: Vec<PathBuf>,
    },
    /// The whole Mars-LiDAR workflow through the service: start it on a loopback port (SQLite
    /// and a local folder), simulate a flight, create the sensor with the operator's (wrong)
    /// calibration, upload the files over HTTP, run a `process` job, and compare the estimate
    /// and the points with the simulator's truth.
    Demo {
        #[arg(long, default_value = "mars-3000")]
        scenario: String,
        #[arg(long, default_value = "lidarmill-data")]
        data: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Run the workflow offline, without the service.
        #[arg(long)]
        offline: bool,
    },
    /// The REST service with N worker threads.
    Serve {
        #[arg(long, default_value = "127.0.0.1:8080")]
        bind: String,
        #[command(flatten)]
        store: StoreArgs,
        #[command(flatten)]
        workers: WorkerArgs,
        #[command(flatten)]
        api: ApiArgs,
        #[command(flatten)]
        callbacks: CallbackArgs,
    },
    /// Workers only (more machines on one PostgreSQL and one shared data folder).
    Worker {
        #[command(flatten)]
        store: StoreArgs,
        #[command(flatten)]
        workers: WorkerArgs,
        #[command(flatten)]
        callbacks: CallbackArgs,
    },
    /// API keys.
    Token {
        #[command(subcommand)]
        command: TokenCommand,
    },
    /// Organisations.
    Org {
        #[command(subcommand)]
        command: OrgCommand,
    },
    /// What files are and hold, one JSON object per file and line: the kind told from the
    /// bytes (scan: lmr, csv, csd, las, laz; trajectory: sbet, text; accuracy: smrmsg, poq;
    /// RINEX; check points; targets; sensor.json; calibration.json), the upload summary, the
    /// first and last record, and the problems found. Exit status 1 when a file has problems.
    Info {
        /// The CRS of LAS lines whose files carry none: EPSG:N.
        #[arg(long)]
        las_crs: Option<String>,
        /// The layout of a trajectory text export whose header does not say it (as for
        /// georef).
        #[arg(long)]
        trajectory_columns: Option<String>,
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Print the OpenAPI document.
    Openapi,
    /// Ask a running service whether it is ready (`GET /readyz`: the process answers and its
    /// database does). Exit status 0 when it answers 200, 1 when it answers otherwise or not
    /// within the timeout, with the reason on stderr: a container's health check, which needs
    /// no shell or curl in the image.
    Health {
        /// The service's address.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        url: String,
        /// Seconds to wait for the answer, connection included.
        #[arg(long, default_value_t = 5.0)]
        timeout_secs: f64,
    },
}

#[derive(Subcommand)]
enum TokenCommand {
    /// Create the organisation if needed and print a new API key on one line.
    Create {
        #[arg(long)]
        org: String,
        /// What the key may do: read, write, or admin (also manage keys over the API).
        #[arg(long, default_value = "admin")]
        scope: String,
        /// What the key is for, as `GET /v1/keys` lists it.
        #[arg(long, default_value = "created on the command line")]
        name: String,
        #[command(flatten)]
        store: StoreArgs,
    },
}

#[derive(Subcommand)]
enum OrgCommand {
    /// Set or lift an organisation's storage quota and print its use, as `GET /v1/usage`
    /// answers it. Uploads past the quota are refused with 507.
    Quota {
        #[arg(long)]
        org: String,
        /// The quota in bytes (suffixes K, M, G, T: powers of 1024); `none` lifts it. Without
        /// it, the use is printed and nothing is changed.
        #[arg(long)]
        bytes: Option<String>,
        #[command(flatten)]
        store: StoreArgs,
    },
}

/// `1073741824`, `500M`, `2G`, `none`: bytes, or `None` for no quota.
fn parse_quota(s: &str) -> anyhow::Result<Option<i64>> {
    let t = s.trim();
    if t.eq_ignore_ascii_case("none") {
        return Ok(None);
    }
    let (digits, shift) = match t.char_indices().last() {
        Some((i, 'K' | 'k')) => (&t[..i], 10),
        Some((i, 'M' | 'm')) => (&t[..i], 20),
        Some((i, 'G' | 'g')) => (&t[..i], 30),
        Some((i, 'T' | 't')) => (&t[..i], 40),
        _ => (t, 0),
    };
    let n: i64 = digits
        .parse()
        .map_err(|_| anyhow::anyhow!("--bytes {s:?}: a number of bytes (K, M, G, T) or none"))?;
    n.checked_mul(1i64 << shift)
        .filter(|b| *b >= 0)
        .map(Some)
        .ok_or_else(|| anyhow::anyhow!("--bytes {s:?}: out of range"))
}

/// How to read scan files that are not raw pulses.
#[derive(clap::Args, Clone, Default)]
struct InputArgs {
    /// The GPS week of LAS lines timed in seconds of week (and of adjusted standard GPS time
    /// to count from, instead of the first point's).
    #[arg(long)]
    gps_week: Option<u32>,
    /// The CRS of LAS lines whose files carry none: EPSG:N.
    #[arg(long)]
    las_crs: Option<String>,
    /// A geoid for LAS lines with orthometric heights: a grid file (.gtx) or a constant
    /// undulation such as 31.2m.
    #[arg(long)]
    geoid: Option<String>,
    /// The calibration the vendor's software made the LAS lines with (default: the sensor's).
    #[arg(long)]
    source_calibration: Option<PathBuf>,
    /// The layout of a trajectory text export whose header does not say it: the columns in
    /// order (time,lat,lon,h,roll,pitch,heading; easting,northing; wander; _ to skip), and
    /// angles=deg|rad, time_base=sow|adjusted|gps, crs=EPSG:N.
    #[arg(long)]
    trajectory_columns: Option<String>,
}

impl InputArgs {
    fn options(&self, sensor: &SensorConfig) -> Result<ScanOptions> {
        let las_crs = self.las_crs.as_deref().map(parse_las_crs).transpose()?;
        let geoid = self
            .geoid
            .as_deref()
            .map(Geoid::parse_spec)
            .transpose()
            .context("--geoid")?;
        let source_calibration = self
            .source_calibration
            .as_ref()
            .map(|p| CalibrationFile::load(p).map(|c| Calibration::from(&c.apply_to(sensor))))
            .transpose()?;
        let trajectory_text = self
            .trajectory_columns
            .as_deref()
            .map(str::parse)
            .transpose()
            .context("--trajectory-columns")?;
        Ok(ScanOptions {
            gps_week: self.gps_week,
            las_crs,
            geoid,
            source_calibration,
            trajectory_text,
        })
    }
}

/// The sensor: its file, or for CSD files the calibration in the first one's header.
fn load_sensor(path: Option<&PathBuf>, scans: &[PathBuf]) -> Result<SensorConfig> {
    if let Some(p) = path {
        return Ok(SensorConfig::load(p)?);
    }
    let all_csd = !scans.is_empty()
        && scans
            .iter()
            .all(|p| ScanFormat::sniff(p).is_ok_and(|f| f == ScanFormat::Csd));
    if !all_csd {
        bail!("--sensor is required (only Optech CSD files carry their sensor's calibration)");
    }
    Ok(lidarmill::pipeline::scans::csd_sensor(&scans[0])?)
}

/// `--trajectory`, or none (the scans' own, for CSD).
fn trajectory_path(path: Option<PathBuf>) -> PathBuf {
    path.unwrap_or_default()
}

#[derive(clap::Args)]
struct StoreArgs {
    /// The data folder: uploads, artifacts, and the SQLite database by default.
    #[arg(long, default_value = "lidarmill-data")]
    data: PathBuf,
    /// postgres://... or sqlite://FILE; default SQLite at DATA/lidarmill.db.
    #[arg(long, env = "LIDARMILL_DATABASE_URL")]
    database: Option<String>,
    /// Where the jobs' artifacts live: the data folder by default, or an S3-compatible bucket,
    /// `s3://bucket/prefix` (endpoint from LIDARMILL_S3_ENDPOINT or AWS_ENDPOINT_URL, keys from
    /// AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, region from AWS_REGION), which every host
    /// of the service must reach.
    #[arg(long, env = "LIDARMILL_STORAGE")]
    storage: Option<String>,
}

impl StoreArgs {
    fn options(&self) -> lidarmill::service::StoreOptions {
        lidarmill::service::StoreOptions {
            data: self.data.clone(),
            database: self.database.clone(),
            storage: self.storage.clone(),
        }
    }
}

/// The API's openings and limits.
#[derive(clap::Args)]
struct ApiArgs {
    /// An origin whose browsers may call the API (CORS), as `https://dashboard.example.com`;
    /// repeat for more. None by default.
    #[arg(
        long = "cors-origin",
        env = "LIDARMILL_CORS_ORIGINS",
        value_delimiter = ','
    )]
    cors_origins: Vec<String>,
    /// Largest JSON request body (bytes); file uploads stream and are not bound by it.
    #[arg(long, default_value_t = 1 << 20)]
    json_limit_bytes: usize,
    /// Time a request may take (s), except uploads, downloads and event streams; 0: no limit.
    #[arg(long, default_value_t = 30.0)]
    request_timeout_secs: f64,
    /// Requests served at once; more are answered 503 at once.
    #[arg(long, default_value_t = 1024)]
    max_concurrent_requests: usize,
    /// Requests per second each API key may make on average (429 and Retry-After beyond); 0:
    /// no limit.
    #[arg(long, default_value_t = 50.0)]
    rate_limit_per_s: f64,
    /// Requests each key may make in a burst.
    #[arg(long, default_value_t = 200.0)]
    rate_burst: f64,
    /// Connections open at once; more wait in the listen backlog until one closes.
    #[arg(long, default_value_t = 4096)]
    max_connections: usize,
    /// Time (s) a connection has to send a request's head, or to begin the next one on a
    /// kept-alive connection; a client that trickles its headers is closed.
    #[arg(long, default_value_t = 10.0)]
    header_read_timeout_secs: f64,
    /// Time (s) an upload's body may send nothing before the upload is abandoned (a
    /// resumable upload keeps what arrived).
    #[arg(long, default_value_t = 60.0)]
    body_idle_timeout_secs: f64,
}

impl ApiArgs {
    fn config(&self) -> Result<lidarmill::api::ApiConfig> {
        for o in &self.cors_origins {
            let ok = (o.starts_with("http://") || o.starts_with("https://"))
                && !o.trim_end_matches('/').contains(['?', '#'])
                && o.split("://")
                    .nth(1)
                    .is_some_and(|h| !h.is_empty() && !h.trim_end_matches('/').contains('/'));
            if !ok {
                bail!(
                    "--cors-origin {o:?}: an origin is scheme://host[:port], as https://dashboard.example.com"
                );
            }
        }
        if !(self.request_timeout_secs >= 0.0 && self.request_timeout_secs.is_finite()) {
            bail!("--request-timeout-secs must be 0 or more");
        }
        if !(self.rate_limit_per_s >= 0.0 && self.rate_limit_per_s.is_finite()) {
            bail!("--rate-limit-per-s must be 0 or more");
        }
        if !(self.rate_burst >= 1.0 && self.rate_burst.is_finite()) {
            bail!("--rate-burst must be 1 or more");
        }
        if self.max_concurrent_requests == 0 || self.json_limit_bytes == 0 {
            bail!("--max-concurrent-requests and --json-limit-bytes must be more than 0");
        }
        if !(1..=1_000_000).contains(&self.max_connections) {
            bail!("--max-connections must be between 1 and 1000000");
        }
        for (name, v) in [
            ("--header-read-timeout-secs", self.header_read_timeout_secs),
            ("--body-idle-timeout-secs", self.body_idle_timeout_secs),
        ] {
            if !(v > 0.0 && v <= 3600.0) {
                bail!("{name} must be more than 0 and at most 3600");
            }
        }
        Ok(lidarmill::api::ApiConfig {
            cors_origins: self.cors_origins.clone(),
            json_limit_bytes: self.json_limit_bytes,
            request_timeout: std::time::Duration::from_secs_f64(self.request_timeout_secs),
            max_concurrent_requests: self.max_concurrent_requests,
            rate_per_key_per_s: self.rate_limit_per_s,
            rate_burst: self.rate_burst,
            max_connections: self.max_connections,
            header_read_timeout: std::time::Duration::from_secs_f64(self.header_read_timeout_secs),
            body_idle_timeout: std::time::Duration::from_secs_f64(self.body_idle_timeout_secs),
        })
    }
}

#[derive(clap::Args)]
struct WorkerArgs {
    /// Jobs run at once.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// A job's lease (s): a worker silent this long loses its job to another.
    #[arg(long, default_value_t = 30.0)]
    lease_secs: f64,
    /// This process's name in the jobs' and lines' attempts (default `host:pid`, the host from
    /// /etc/hostname): a pod's or a machine's name where several share one.
    #[arg(long, env = "LIDARMILL_WORKER_NAME")]
    name: Option<String>,
}

impl WorkerArgs {
    fn config(&self) -> Result<lidarmill::jobs::worker::WorkerConfig> {
        if !(self.lease_secs >= 1.0 && self.lease_secs <= 3600.0) {
            bail!("--lease-secs must be between 1 and 3600");
        }
        let lease = std::time::Duration::from_secs_f64(self.lease_secs);
        let mut cfg = lidarmill::jobs::worker::WorkerConfig {
            workers: self.workers,
            lease,
            heartbeat: (lease / 5).min(std::time::Duration::from_secs(1)),
            ..Default::default()
        };
        if let Some(name) = self.name.as_deref().map(str::trim) {
            if name.is_empty() || name.contains('#') {
                bail!("--name must be a non-empty name without '#'");
            }
            cfg.name = name.to_string();
        }
        Ok(cfg)
    }
}

#[derive(clap::Args)]
struct CallbackArgs {
    /// Deliver job callbacks to private, loopback, link-local and reserved addresses too
    /// (receivers inside one's own network); cloud metadata addresses stay refused.
    #[arg(long, env = "LIDARMILL_CALLBACK_ALLOW_PRIVATE",
          value_parser = clap::builder::BoolishValueParser::new(), num_args = 0..=1,
          default_missing_value = "true", default_value = "false")]
    callback_allow_private: bool,
    /// A PEM file of CA certificates trusted for https callback receivers besides the web PKI
    /// roots (a private CA).
    #[arg(long, value_name = "FILE")]
    callback_ca: Option<PathBuf>,
    /// How long (s) a dispatcher holds a callback delivery it claimed: one that dies
    /// mid-delivery leaves the delivery to another after this (more than the 10 s a delivery
    /// may take).
    #[arg(long, default_value_t = 60.0, value_name = "SECONDS")]
    callback_lease_secs: f64,
    /// Deliver no callbacks from this process; other `serve` or `worker` processes on the
    /// database do (an API host without outbound access leaves them to the workers).
    #[arg(long)]
    no_callback_dispatch: bool,
}

impl CallbackArgs {
    fn policy(&self) -> Result<lidarmill::jobs::callbacks::CallbackPolicy> {
        use lidarmill::jobs::callbacks::DELIVERY_TIMEOUT;
        let min = DELIVERY_TIMEOUT.as_secs_f64() + 1.0;
        if !(self.callback_lease_secs >= min && self.callback_lease_secs <= 3600.0) {
            bail!("--callback-lease-secs must be between {min} and 3600");
        }
        let mut policy = lidarmill::jobs::callbacks::CallbackPolicy::new(
            self.callback_allow_private,
            self.callback_ca.as_deref(),
        )
        .context("--callback-ca")?;
        policy.claim_lease = Some(std::time::Duration::from_secs_f64(self.callback_lease_secs));
        policy.no_dispatch = self.no_callback_dispatch;
        Ok(policy)
    }
}

/// `GET <url>/readyz` within `timeout_secs`: the status the service gives when it answers 200.
fn health(url: &str, timeout_secs: f64) -> Result<String> {
    if !(timeout_secs.is_finite() && timeout_secs > 0.0 && timeout_secs <= 3600.0) {
        bail!("--timeout-secs must be in (0, 3600], not {timeout_secs}");
    }
    let client = lidarmill::client::Client::new(url.trim_end_matches('/'), None)
        .with_context(|| format!("--url {url}"))?;
    let limit = std::time::Duration::from_secs_f64(timeout_secs);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let reply = rt
        .block_on(async { tokio::time::timeout(limit, client.get("/readyz")).await })
        .map_err(|_| anyhow::anyhow!("{url}/readyz: no answer within {timeout_secs} s"))?
        .with_context(|| format!("{url}/readyz"))?;
    let body = String::from_utf8_lossy(&reply.body);
    if reply.status != 200 {
        bail!("{url}/readyz answered {}: {}", reply.status, body.trim());
    }
    let status = serde_json::from_str::<serde_json::Value>(&body)
        .ok()
        .and_then(|v| v["status"].as_str().map(str::to_string))
        .unwrap_or_else(|| body.trim().to_string());
    Ok(status)
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

fn serve(
    bind: String,
    store: StoreArgs,
    workers: WorkerArgs,
    api: ApiArgs,
    callbacks: CallbackArgs,
) -> Result<()> {
    let cfg = workers.config()?;
    let api = api.config()?;
    let policy = callbacks.policy()?;
    let opts = store.options();
    runtime()?.block_on(async move {
        lidarmill::service::check_data_dir(&opts.data)
            .with_context(|| format!("data folder {}", opts.data.display()))?;
        let store = opts.open().await.context("opening the database")?;
        let n = cfg.workers;
        let running = lidarmill::service::start_with(store.clone(), &bind, cfg, policy, api)
            .await
            .with_context(|| format!("listening on {bind}"))?;
        eprintln!(
            "lidarmill: serving http://{} ({} database, data {}, {n} worker(s))",
            running.addr,
            store.backend(),
            opts.data.display()
        );
        lidarmill::service::termination().await;
        eprintln!("lidarmill: stopping: finishing requests, handing running jobs back");
        running.shutdown().await;
        store.close().await;
        Ok(())
    })
}

fn worker(store: StoreArgs, workers: WorkerArgs, callbacks: CallbackArgs) -> Result<()> {
    let cfg = workers.config()?;
    let policy = callbacks.policy()?;
    let opts = store.options();
    runtime()?.block_on(async move {
        let store = opts.open().await.context("opening the database")?;
        eprintln!(
            "lidarmill: worker {} with {} job slot(s) on the {} database",
            cfg.name,
            cfg.workers,
            store.backend()
        );
        let (stop, handles) = lidarmill::service::start_workers(store.clone(), cfg, policy);
        lidarmill::service::termination().await;
        eprintln!("lidarmill: stopping: handing running jobs back");
        let _ = stop.send(true);
        for h in handles {
            let _ = h.await;
        }
        store.close().await;
        Ok(())
    })
}

/// A progress bar on a terminal; silent otherwise.
struct Bar {
    label: String,
    /// The stage a job reports, shown after the bar.
    note: String,
    total: u64,
    started: Instant,
    last_draw: Option<Instant>,
    enabled: bool,
}

impl Bar {
    fn new(label: &str) -> Self {
        Bar {
            label: label.to_string(),
            note: String::new(),
            total: 1,
            started: Instant::now(),
            last_draw: None,
            enabled: std::io::stderr().is_terminal(),
        }
    }
    fn done(&mut self) {
        if self.enabled {
            eprintln!();
        }
    }
}

impl Progress for Bar {
    fn set_total(&mut self, total: u64) {
        self.total = total.max(1);
    }
    fn message(&mut self, text: &str) {
        if self.note != text {
            self.note = text.to_string();
        }
    }
    fn advance(&mut self, done: u64) {
        if !self.enabled {
            return;
        }
        let now = Instant::now();
        if self
            .last_draw
            .is_some_and(|t| now.duration_since(t).as_millis() < 100)
            && done < self.total
        {
            return;
        }
        self.last_draw = Some(now);
        let frac = (done as f64 / self.total as f64).clamp(0.0, 1.0);
        let width = 30;
        let filled = (frac * width as f64) as usize;
        let rate = done as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        let mut err = std::io::stderr();
        let tail = if self.note.is_empty() {
            format!("{:.1} M/s", rate / 1e6)
        } else {
            format!("{:<16}", self.note)
        };
        let _ = write!(
            err,
            "\r{} [{}{}] {:5.1}% {tail} ",
            self.label,
            "#".repeat(filled),
            " ".repeat(width - filled),
            frac * 100.0,
        );
        let _ = err.flush();
    }
}

fn georef(cmd: Command) -> Result<()> {
    let Command::Georef {
        sensor,
        trajectory,
        inputs,
        calibration,
        crs,
        format,
        las_version,
        out,
        chunk_pulses,
        scans,
    } = cmd
    else {
        bail!("not a georef command");
    };
    let sensor = load_sensor(sensor.as_ref(), &scans)?;
    let inputs = inputs.options(&sensor)?;
    let calibration = calibration.map(|p| CalibrationFile::load(&p)).transpose()?;
    let crs: CrsSpec = crs.parse().context("--crs")?;
    let req = GeorefRequest {
        sensor,
        calibration,
        trajectory_path: trajectory_path(trajectory),
        corrected_trajectory_path: None,
        inputs,
        crs,
        format: match format {
            FormatArg::Las => OutputFormat::Las,
            FormatArg::Laz => OutputFormat::Laz,
        },
        flavor: match las_version {
            LasVersionArg::V14 => LasFlavor::Las14Format6,
            LasVersionArg::V12 => LasFlavor::Las12Format1,
        },
        out_dir: out.clone(),
        scans,
        chunk_pulses,
    };
    let mut bar = Bar::new("georef");
    let report = run_georef(&req, &mut bar)?;
    bar.done();
    for s in &report.strips {
        println!(
            "{}: {} pulses, {} points, {} skipped -> {}",
            s.input,
            s.pulses_read,
            s.points_written,
            s.pulses_skipped.total(),
            s.output
        );
    }
    println!(
        "{} pulses in {:.2} s ({:.1} M pulses/s), {}; report {}",
        report.pulses_read,
        report.seconds,
        report.pulses_per_second / 1e6,
        report.crs,
        out.join("georef.json").display()
    );
    Ok(())
}

fn calibrate(cmd: Command) -> Result<()> {
    let Command::Calibrate {
        sensor,
        trajectory,
        inputs,
        targets,
        method,
        estimate,
        out,
        max_pulses,
        trajectory_model,
        fix_lines,
        smrmsg,
        control,
        control_holdout,
        control_sigma_m,
        scans,
    } = cmd
    else {
        bail!("not a calibrate command");
    };
    let mut fixed_strips = Vec::new();
    for item in fix_lines.iter().flat_map(|s| s.split(',')).map(str::trim) {
        if item.is_empty() {
            continue;
        }
        match item.parse::<usize>() {
            Ok(k) if k >= 1 && k <= scans.len() => fixed_strips.push(k - 1),
            _ => bail!(
                "--fix-lines: {item:?} is not a line number from 1 to {}",
                scans.len()
            ),
        }
    }
    let adjustment = AdjustOptions {
        trajectory: CorrectionOptions {
            model: CorrectionModel::parse(&trajectory_model)?,
            fixed_strips,
            ..CorrectionOptions::default()
        },
        smrmsg_path: smrmsg,
        control_path: control,
        holdout_ids: control_holdout
            .iter()
            .flat_map(|s| s.split(','))
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect(),
        control_sigma_m,
        crs: lidarmill::geodesy::crs::CrsSpec::Auto,
    };
    // the folder of --out before minutes of work, not after
    if let Some(dir) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("--out: {}", dir.display()))?;
    }
    let sensor = load_sensor(sensor.as_ref(), &scans)?;
    let inputs = inputs.options(&sensor)?;
    let req = CalibrateRequest {
        sensor,
        trajectory_path: trajectory_path(trajectory),
        inputs,
        targets_path: targets,
        method: match method {
            MethodArg::Planes => Method::Planes,
            MethodArg::Targets => Method::Targets,
        },
        unknowns: Unknown::parse_list(&estimate)?,
        scans,
        max_measurements: max_pulses,
        adjustment,
    };
    let terminal = std::io::stderr().is_terminal();
    let mut show = |r: &IterationRecord| {
        if terminal {
            eprintln!("{r}");
        }
    };
    let outcome = run_calibrate(&req, &mut NoProgress, &mut show)?;
    write_calibration(&out, &outcome.file)?;
    let b = &outcome.file.boresight_deg;
    let s = outcome.file.sigma_deg.clone().unwrap_or(b.clone());
    println!(
        "{}: boresight roll {:+.5} +- {:.5}, pitch {:+.5} +- {:.5}, heading {:+.5} +- {:.5} deg",
        outcome.result.method, b.roll, s.roll, b.pitch, s.pitch, b.heading, s.heading
    );
    for (u, sigma) in outcome
        .result
        .unknowns
        .iter()
        .zip(&outcome.result.sigmas)
        .skip(3)
    {
        println!(
            "  {} {:+.5} +- {:.5}",
            u.name(),
            u.get(&outcome.result.calibration) * u.report_factor(),
            sigma * u.report_factor()
        );
    }
    println!(
        "{} observations, {} iterations, residual RMSE {:.4} m -> {:.4} m; {} pulses used (every {}), {:.1} s",
        outcome.result.observations,
        outcome.result.iterations,
        outcome.result.rmse_before_m,
        outcome.result.rmse_after_m,
        outcome.measurements,
        outcome.stride,
        outcome.total_s
    );
    let t = &outcome.result.timings;
    println!(
        "time: reading {:.2} s, georeferencing {:.2} s, patch search {:.2} s, adjustment {:.2} s",
        outcome.read_s, t.georef_s, t.patch_search_s, t.adjustment_s
    );
    for w in &outcome.result.warnings {
        eprintln!("warning: {w}");
    }
    println!("-> {}", out.display());
    if !outcome.result.trajectory_corrections.is_empty() {
        let dir = out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        let written = write_corrected_trajectories(
            &req.trajectory_path,
            req.inputs.trajectory_text.as_ref(),
            &outcome.result,
            &outcome.frame,
            dir,
        )?;
        println!(
            "-> {} ({} lines), {}",
            written.flight.display(),
            written.lines.len(),
            written.table.display()
        );
    }
    Ok(())
}

fn report(cmd: Command) -> Result<()> {
    let Command::Report {
        sensor,
        trajectory,
        inputs,
        smrmsg,
        calibration,
        corrected_trajectory,
        trajectory_corrections,
        checkpoints,
        targets,
        base,
        tpu,
        crs,
        cell_m,
        base_margin_min,
        max_baseline_km,
        checkpoint_sigma_m,
        out,
        chunk_pulses,
        scans,
    } = cmd
    else {
        bail!("not a report command");
    };
    let config = load_sensor(sensor.as_ref(), &scans)?;
    let inputs = inputs.options(&config)?;
    let calibration = calibration
        .map(|p| CalibrationFile::load(&p).map(|c| (c, p)))
        .transpose()?;
    let crs: CrsSpec = crs.parse().context("--crs")?;
    let options = ReportOptions {
        cell_m,
        checkpoint_sigma_m,
        base_limits: BaseQcLimits {
            coverage_margin_s: base_margin_min * 60.0,
            max_baseline_m: max_baseline_km * 1000.0,
        },
        ..ReportOptions::default()
    };
    let req = ReportRequest {
        sensor: config,
        sensor_path: sensor.unwrap_or_default(),
        calibration,
        trajectory_path: trajectory_path(trajectory),
        corrected_trajectory_path: corrected_trajectory,
        trajectory_corrections_path: trajectory_corrections,
        inputs,
        smrmsg_path: smrmsg,
        checkpoints_path: checkpoints,
        targets_path: targets,
        base_path: base,
        tpu_las: tpu,
        crs,
        out_dir: out.clone(),
        scans,
        chunk_pulses,
        options,
    };
    let mut bar = Bar::new("report");
    let r = run_report(&req, &mut bar)?;
    bar.done();
    let a = &r.accuracy;
    println!(
        "{} strips, {} pulses, {} points; interswath RMSDz {:.1} cm over {} cells{}{}",
        r.flight.strips.len(),
        r.flight.pulses,
        r.flight.points,
        a.interswath.overall.rms_m * 100.0,
        a.interswath.overall.count,
        r.before
            .as_ref()
            .map(|b| format!(
                " (before the calibration {:.1} cm)",
                b.interswath.overall.rms_m * 100.0
            ))
            .unwrap_or_default(),
        a.checkpoints
            .as_ref()
            .map(|c| format!(
                "; RMSEz {:.1} cm at {} check points",
                c.rmse_z_m * 100.0,
                c.used
            ))
            .unwrap_or_default()
    );
    for w in &r.warnings {
        println!("warning: {w}");
    }
    println!(
        "report in {:.1} s -> {}",
        r.seconds,
        out.join("report.html").display()
    );
    Ok(())
}

/// `lidarmill info`: prints one object per file; whether any has problems.
fn info(las_crs: Option<String>, columns: Option<String>, files: &[PathBuf]) -> Result<bool> {
    let options = lidarmill::formats::validate::ValidateOptions {
        trajectory_text: columns
            .as_deref()
            .map(str::parse)
            .transpose()
            .context("--trajectory-columns")?,
        las_crs: las_crs.as_deref().map(parse_las_crs).transpose()?,
    };
    let mut out = std::io::stdout().lock();
    let mut any_problem = false;
    for f in files {
        let v = lidarmill::formats::info::info(f, &options);
        any_problem |= v["problems"].as_array().is_some_and(|p| !p.is_empty());
        writeln!(out, "{v}").context("writing to stdout")?;
    }
    Ok(any_problem)
}

/// `--las-crs EPSG:N`.
fn parse_las_crs(s: &str) -> Result<lidarmill::geodesy::crs::EpsgCode> {
    match s.parse::<CrsSpec>().context("--las-crs")? {
        CrsSpec::Epsg(code) => Ok(code),
        CrsSpec::Auto => bail!("--las-crs takes EPSG:N, not auto"),
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        c @ Command::Georef { .. } => georef(c),
        c @ Command::Calibrate { .. } => calibrate(c),
        c @ Command::Report { .. } => report(c),
        Command::Pulses {
            sensor,
            trajectory,
            inputs,
            csv,
            out,
            scans,
        } => {
            let sensor = load_sensor(sensor.as_ref(), &scans)?;
            let inputs = inputs.options(&sensor)?;
            let req = lidarmill::pipeline::scans::PulsesRequest {
                sensor,
                trajectory_path: trajectory_path(trajectory),
                inputs,
                csv,
                out_dir: out,
                scans,
            };
            for w in lidarmill::pipeline::scans::run_pulses(&req)? {
                println!(
                    "{}: {} pulses of strip {} -> {}",
                    w.input, w.pulses, w.strip, w.output
                );
            }
            Ok(())
        }
        Command::Simulate {
            scenario,
            out,
            seed,
            range_noise_m,
            las,
        } => {
            let mut bar = Bar::new("simulate");
            let summary = lidarmill::pipeline::demo::simulate_named(
                &scenario,
                seed,
                range_noise_m,
                &out,
                &mut bar,
            )?;
            bar.done();
            println!("{summary}");
            if las {
                let mut bar = Bar::new("vendor las");
                let s = lidarmill::pipeline::vendor_las::write_vendor_las(
                    &out,
                    &Default::default(),
                    &mut bar,
                )?;
                bar.done();
                println!(
                    "vendor LAS: {} lines, {} points, in {} and {}",
                    s.lines.len(),
                    s.lines.iter().map(|l| l.points).sum::<u64>(),
                    out.join("las14").display(),
                    out.join("las12").display()
                );
            }
            Ok(())
        }
        Command::Demo {
            scenario,
            data,
            seed,
            offline: true,
        } => {
            let summary = lidarmill::pipeline::demo::run_demo(
                &scenario,
                seed,
                &data.join("demo-offline"),
                &mut |label| Box::new(Bar::new(label)),
            )?;
            println!("{summary}");
            Ok(())
        }
        Command::Demo {
            scenario,
            data,
            seed,
            offline: false,
        } => {
            let summary = runtime()?.block_on(lidarmill::service::demo::run(
                &scenario,
                seed,
                &data,
                &mut |label| Box::new(Bar::new(label)),
            ))?;
            println!("{summary}");
            Ok(())
        }
        Command::Serve {
            bind,
            store,
            workers,
            api,
            callbacks,
        } => serve(bind, store, workers, api, callbacks),
        Command::Worker {
            store,
            workers,
            callbacks,
        } => worker(store, workers, callbacks),
        Command::Token {
            command:
                TokenCommand::Create {
                    org,
                    scope,
                    name,
                    store,
                },
        } => {
            let org = org.trim();
            if org.is_empty() {
                bail!("--org must not be empty");
            }
            let Some(scope) = lidarmill::store::Scope::parse(&scope) else {
                bail!("--scope {scope:?}: read, write or admin");
            };
            let key = runtime()?.block_on(lidarmill::service::create_token(
                &store.options(),
                org,
                &name,
                scope,
            ))?;
            println!("{key}");
            Ok(())
        }
        Command::Org {
            command: OrgCommand::Quota { org, bytes, store },
        } => {
            let quota = bytes.as_deref().map(parse_quota).transpose()?;
            let usage = runtime()?.block_on(lidarmill::service::org_quota(
                &store.options(),
                org.trim(),
                quota,
            ))?;
            println!("{usage}");
            Ok(())
        }
        Command::Openapi => {
            print!("{}", lidarmill::api::openapi_json());
            Ok(())
        }
        // handled in main: their exit status tells whether a file has problems, or whether
        // the service is ready
        Command::Info { .. } => bail!("info is run by main"),
        Command::Health { .. } => bail!("health is run by main"),
    }
}

/// Log lines (the service's requests and jobs) on stderr, as text or JSON, at the level of
/// `--log-level` or `LIDARMILL_LOG` (`error`, `warn`, `info`, `debug`, `trace`, or targets
/// with levels: `info,lidarmill::http=warn`).
fn init_logging(format: &str, level: &str) -> Result<()> {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter: tracing_subscriber::filter::Targets = level
        .parse()
        .map_err(|e| anyhow::anyhow!("--log-level {level:?}: {e}"))?;
    let registry = tracing_subscriber::registry().with(filter);
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(true);
    let done = match format {
        "json" => registry
            .with(fmt.json().flatten_event(true).with_current_span(false))
            .try_init(),
        "text" => registry
            .with(fmt.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())))
            .try_init(),
        other => bail!("--log-format {other:?}: text or json"),
    };
    done.map_err(|e| anyhow::anyhow!("logging: {e}"))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let level = cli.log_level.clone().unwrap_or_else(|| {
        match cli.command {
            Command::Demo { .. } => "warn",
            _ => "info",
        }
        .to_string()
    });
    if let Err(e) = init_logging(&cli.log_format, &level) {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    if let Command::Info {
        las_crs,
        trajectory_columns,
        files,
    } = cli.command
    {
        return match info(las_crs, trajectory_columns, &files) {
            Ok(false) => ExitCode::SUCCESS,
            Ok(true) => ExitCode::from(1),
            Err(e) => {
                let chain: Vec<String> = e.chain().map(|c| c.to_string()).collect();
                eprintln!("error: {}", chain.join(": "));
                ExitCode::from(2)
            }
        };
    }
    if let Command::Health { url, timeout_secs } = &cli.command {
        return match health(url, *timeout_secs) {
            Ok(status) => {
                println!("{status}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                let chain: Vec<String> = e.chain().map(|c| c.to_string()).collect();
                eprintln!("lidarmill health: {}", chain.join(": "));
                ExitCode::from(1)
            }
        };
    }
    if let Err(e) = lidarmill::faults::arm_from_env() {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // one line: the error and its causes
            let chain: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", chain.join(": "));
            ExitCode::FAILURE
        }
    }
}
