//! Service benchmarks against a real `lidarmill serve` process on loopback (SQLite, a data
//! folder under the system's temporary folder):
//!
//! - `upload`: one `PUT` of a valid raw pulse file of `LIDARMILL_BENCH_UPLOAD_GB` (default 4)
//!   GB, streamed from disk; throughput of the whole request (receive, write, hash, validate,
//!   fsync, record) and the server's peak resident memory (VmHWM).
//! - `poll`: `LIDARMILL_BENCH_CLIENTS` (default 200) clients, each on its own kept-alive
//!   connection, polling `GET /v1/jobs/{id}` for `LIDARMILL_BENCH_SECONDS` (default 10) s;
//!   requests per second and latency percentiles. Each client polls every
//!   `LIDARMILL_BENCH_INTERVAL_MS` (default 100; 0 = back to back, a saturation test whose
//!   latency is the queue in front of the server).
//!
//! - `scale` (only when named): a georeference job of a 16-line flight (`block-16-32M.json`,
//!   simulated once) split by line across `LIDARMILL_BENCH_WORKERS` (default `1,2,4`) worker
//!   processes on the one SQLite database and data folder; the job's wall time, the lines per
//!   second, how many lines ran at once, the workers' CPU and the database's rows per line.
//!
//! `cargo bench --bench service` runs the first two; `cargo bench --bench service -- poll` one.

use axum::body::Body;
use axum::http::Method;
use lidarmill::client::{Client, Conn, file_body};
use lidarmill::formats::lmr::{LmrHeader, Pulse, TimeSystem, write_lmr_to};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn env_f64(key: &str, default: f64) -> f64 {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

struct Server {
    child: Child,
    base: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or(18080)
}

fn start_server(data: &Path, workers: usize) -> Server {
    let port = free_port();
    let child = Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .args(["serve", "--bind", &format!("127.0.0.1:{port}"), "--data"])
        .arg(data)
        .args(["--workers", &workers.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("starting lidarmill serve: {e}"));
    let base = format!("http://127.0.0.1:{port}");
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the server did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    Server { child, base }
}

fn token(data: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .args(["token", "create", "--org", "bench", "--data"])
        .arg(data)
        .output()
        .unwrap_or_else(|e| panic!("token create: {e}"));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// Peak resident set of a process (kB), from /proc.
fn peak_rss_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
}

/// A valid raw pulse file of about `bytes`, written in blocks.
fn write_scan(path: &Path, bytes: u64) {
    let header = LmrHeader {
        time_system: TimeSystem::GpsSow,
        gps_week: Some(2400),
        strip: "bench".into(),
        sensor: None,
        extra: Default::default(),
    };
    let mut f = std::io::BufWriter::with_capacity(
        8 << 20,
        std::fs::File::create(path).unwrap_or_else(|e| panic!("{e}")),
    );
    write_lmr_to(&mut f, &header, &[]).unwrap_or_else(|e| panic!("{e}"));
    let per_block = 1 << 16;
    let blocks = bytes / (per_block as u64 * 32);
    let mut t = 300_000.0f64;
    let mut buf = Vec::with_capacity(per_block * 32);
    for _ in 0..blocks {
        buf.clear();
        for i in 0..per_block {
            let p = Pulse {
                time_s: t,
                range_m: 3000.0 + (i % 97) as f64,
                scan_angle_rad: ((i % 200) as f32 - 100.0) * 0.003,
                along_angle_rad: 0.0,
                intensity: (i % 4000) as u16,
                return_number: 1,
                number_of_returns: 1,
                flags: 0,
            };
            buf.extend_from_slice(&p.to_le_bytes());
            t += 1e-5;
        }
        f.write_all(&buf).unwrap_or_else(|e| panic!("{e}"));
    }
    f.flush().unwrap_or_else(|e| panic!("{e}"));
    // on disk before the upload starts, so that its write-back does not share the disk with
    // the upload's
    f.get_ref().sync_all().unwrap_or_else(|e| panic!("{e}"));
}

async fn setup_flight(client: &Client) -> String {
    let sensor = serde_json::json!({
        "name": "bench", "lever_arm_m": [0.0, 0.0, 0.0],
        "boresight_deg": {"roll": 0.0, "pitch": 0.0, "heading": 0.0},
        "range_offset_m": 0.0,
        "scanner": {"pattern": "line", "fov_deg": 60.0, "pulse_rate_hz": 100000.0, "scan_rate_hz": 50.0},
        "error_budget": {"range_m": 0.02, "scan_angle_deg": 0.001, "gnss_horizontal_m": 0.03,
            "gnss_vertical_m": 0.05, "roll_pitch_deg": 0.005, "heading_deg": 0.008,
            "boresight_deg": 0.002, "beam_divergence_mrad": 0.3}
    });
    let s = client
        .post("/v1/sensors", &serde_json::json!({ "name": format!("bench {}", lidarmill::store::new_id()), "config": sensor }))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.status, 201, "{}", s.text());
    let f = client
        .post(
            "/v1/flights",
            &serde_json::json!({ "name": "bench", "sensor_id": s.json()["id"], "flown_at": "2026-05-01T10:00:00Z" }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(f.status, 201, "{}", f.text());
    f.json()["id"].as_str().unwrap_or_default().to_string()
}

async fn upload(data: &Path) {
    let gb = env_f64("LIDARMILL_BENCH_UPLOAD_GB", 4.0);
    let bytes = (gb * 1e9) as u64;
    let file = data.join("upload.lmr");
    let t0 = Instant::now();
    write_scan(&file, bytes);
    let size = std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0);
    println!(
        "upload: wrote a {:.2} GB scan in {:.1} s",
        size as f64 / 1e9,
        t0.elapsed().as_secs_f64()
    );
    let server = start_server(&data.join("server"), 1);
    let client = Client::new(&server.base, Some(token(&data.join("server"))))
        .unwrap_or_else(|e| panic!("{e}"));
    let fid = setup_flight(&client).await;
    let before = peak_rss_kb(server.child.id()).unwrap_or(0);
    let body = file_body(&file, 0, u64::MAX)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let t0 = Instant::now();
    let r = client
        .request(
            Method::PUT,
            &format!("/v1/flights/{fid}/files/upload.lmr?kind=scan"),
            &[("content-type", "application/octet-stream".into())],
            body,
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let secs = t0.elapsed().as_secs_f64();
    assert_eq!(r.status, 201, "{}", r.text());
    let peak = peak_rss_kb(server.child.id()).unwrap_or(0);
    println!(
        "upload: {:.2} GB in {:.2} s = {:.0} MB/s (received, written, hashed, validated, synced); server peak RSS {:.1} MB (before the upload {:.1} MB); summary {}",
        size as f64 / 1e9,
        secs,
        size as f64 / 1e6 / secs,
        peak as f64 / 1024.0,
        before as f64 / 1024.0,
        r.json()["summary"]
    );
    let _ = std::fs::remove_file(&file);
}

async fn poll(data: &Path) {
    let clients = env_f64("LIDARMILL_BENCH_CLIENTS", 200.0) as usize;
    let seconds = env_f64("LIDARMILL_BENCH_SECONDS", 10.0);
    let interval_ms = env_f64("LIDARMILL_BENCH_INTERVAL_MS", 100.0);
    let server = start_server(&data.join("server-poll"), 0);
    let key = token(&data.join("server-poll"));
    let client = Client::new(&server.base, Some(key.clone())).unwrap_or_else(|e| panic!("{e}"));
    let fid = setup_flight(&client).await;
    let j = client
        .post(
            &format!("/v1/flights/{fid}/jobs"),
            &serde_json::json!({ "type": "georeference" }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(j.status, 201, "{}", j.text());
    let path = format!("/v1/jobs/{}", j.json()["id"].as_str().unwrap_or_default());
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let mut tasks = Vec::new();
    for k in 0..clients {
        let authority = client.authority.clone();
        let path = path.clone();
        let auth = format!("Bearer {key}");
        tasks.push(tokio::spawn(async move {
            let mut conn = Conn::open(&authority)
                .await
                .unwrap_or_else(|e| panic!("{e}"));
            let mut lat = Vec::new();
            let mut tick = (interval_ms > 0.0).then(|| {
                // clients spread over the interval, as independent dashboards are
                let start = tokio::time::Instant::now()
                    + Duration::from_secs_f64(interval_ms / 1e3 * k as f64 / clients as f64);
                let mut t =
                    tokio::time::interval_at(start, Duration::from_secs_f64(interval_ms / 1e3));
                t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                t
            });
            while Instant::now() < deadline {
                if let Some(t) = &mut tick {
                    t.tick().await;
                }
                let t = Instant::now();
                let r = conn
                    .request(
                        Method::GET,
                        &path,
                        &[("authorization", auth.clone())],
                        Body::empty(),
                    )
                    .await
                    .unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(r.status, 200);
                lat.push(t.elapsed().as_secs_f64() * 1e3);
            }
            lat
        }));
    }
    let mut all = Vec::new();
    // a client that failed fails the bench: its requests are never left out of the figures
    for (k, t) in tasks.into_iter().enumerate() {
        all.extend(
            t.await
                .unwrap_or_else(|e| panic!("poll client {k} failed: {e}")),
        );
    }
    all.sort_by(f64::total_cmp);
    let q = |p: f64| all[((all.len() as f64 - 1.0) * p).round() as usize];
    println!(
        "poll: {clients} clients every {interval_ms} ms, {seconds:.0} s: {} requests, {:.0} req/s; latency p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms; server peak RSS {:.1} MB",
        all.len(),
        all.len() as f64 / seconds,
        q(0.5),
        q(0.9),
        q(0.99),
        all.last().copied().unwrap_or(0.0),
        peak_rss_kb(server.child.id()).unwrap_or(0) as f64 / 1024.0
    );
}

/// CPU seconds (user + system) a process has used, from /proc.
fn cpu_seconds(pid: u32) -> f64 {
    let Ok(s) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0.0;
    };
    // the fields after the command's closing parenthesis; utime and stime are the 12th and 13th
    let rest = s.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// The time of an RFC 3339 text as seconds since 1970.
fn rfc3339_s(text: &str) -> f64 {
    time::OffsetDateTime::parse(text, &time::format_description::well_known::Rfc3339)
        .map(|t| t.unix_timestamp_nanos() as f64 / 1e9)
        .unwrap_or(f64::NAN)
}

async fn scale(data: &Path) {
    let counts: Vec<usize> = std::env::var("LIDARMILL_BENCH_WORKERS")
        .unwrap_or_else(|_| "1,2,4".into())
        .split(',')
        .filter_map(|v| v.trim().parse().ok())
        .collect();
    let bin = env!("CARGO_BIN_EXE_lidarmill");
    let scenario = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/block-16-32M.json");
    let sim = data.join("block-16");
    let t0 = Instant::now();
    let status = Command::new(bin)
        .args(["simulate", "--scenario"])
        .arg(&scenario)
        .arg("--out")
        .arg(&sim)
        .stdout(Stdio::null())
        .status()
        .unwrap_or_else(|e| panic!("simulate: {e}"));
    assert!(status.success(), "simulate: {status}");
    println!(
        "scale: simulated block-16-32M in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let server_dir = data.join("server-scale");
    let server = start_server(&server_dir, 0);
    let client =
        Client::new(&server.base, Some(token(&server_dir))).unwrap_or_else(|e| panic!("{e}"));
    let config: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(sim.join("sensor.json")).unwrap_or_else(|e| panic!("{e}")),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let s = client
        .post(
            "/v1/sensors",
            &serde_json::json!({ "name": "block-16", "config": config }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.status, 201, "{}", s.text());
    // GPS week 2280, second 302400 of it
    let flown_ms = (315_964_800i64 + 2280 * 604_800 + 302_400 - 18) * 1000;
    let f = client
        .post(
            "/v1/flights",
            &serde_json::json!({ "name": "block-16", "sensor_id": s.json()["id"],
                "flown_at": lidarmill::api::time::format_ms(flown_ms) }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(f.status, 201, "{}", f.text());
    let fid = f.json()["id"].as_str().unwrap_or_default().to_string();
    let files = lidarmill::service::demo::flight_files(&sim).unwrap_or_else(|e| panic!("{e}"));
    let mut pulses_bytes = 0u64;
    for (path, kind) in &files {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let body = file_body(path, 0, u64::MAX)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let r = client
            .request(
                Method::PUT,
                &format!("/v1/flights/{fid}/files/{name}?kind={kind}"),
                &[("content-type", "application/octet-stream".into())],
                body,
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.status, 201, "{name}: {}", r.text());
        if *kind == "scan" {
            pulses_bytes += std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        }
    }
    println!(
        "scale: {} files uploaded, scans {:.2} GB",
        files.len(),
        pulses_bytes as f64 / 1e9
    );
    println!(
        "| worker processes | wall time | lines/s | Mpulses/s | most lines at once | lines' own time, summed | workers' CPU | CPU / (wall x 2 cores) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for &n in &counts {
        // the workers started and idle first: the time is the job's, not their start's
        let mut workers: Vec<Child> = (0..n)
            .map(|_| {
                Command::new(bin)
                    .args(["worker", "--workers", "1", "--data"])
                    .arg(&server_dir)
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .spawn()
                    .unwrap_or_else(|e| panic!("worker: {e}"))
            })
            .collect();
        tokio::time::sleep(Duration::from_secs(2)).await;
        let cpu_before: Vec<f64> = workers.iter().map(|w| cpu_seconds(w.id())).collect();
        let job = client
            .post(
                &format!("/v1/flights/{fid}/jobs"),
                &serde_json::json!({ "type": "georeference" }),
            )
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(job.status, 201, "{}", job.text());
        let id = job.json()["id"].as_str().unwrap_or_default().to_string();
        let t0 = Instant::now();
        let mut cpu = cpu_before.clone();
        let done = loop {
            for (k, w) in workers.iter().enumerate() {
                cpu[k] = cpu_seconds(w.id()).max(cpu[k]);
            }
            let j = client
                .get(&format!("/v1/jobs/{id}"))
                .await
                .unwrap_or_else(|e| panic!("{e}"))
                .json();
            if matches!(
                j["state"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            ) {
                break j;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        let wall = t0.elapsed().as_secs_f64();
        for w in &mut workers {
            let _ = w.kill();
            let _ = w.wait();
        }
        assert_eq!(done["state"], "succeeded", "{done}");
        let lines = client
            .get(&format!("/v1/jobs/{id}/lines"))
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .json();
        let spans: Vec<(f64, f64)> = lines["items"]
            .as_array()
            .map(|items| {
                items
                    .iter()
                    .filter_map(|l| {
                        let log = l["log"].as_array()?;
                        let last = log.last()?;
                        Some((
                            rfc3339_s(last["started_at"].as_str()?),
                            rfc3339_s(last["finished_at"].as_str()?),
                        ))
                    })
                    .collect()
            })
            .unwrap_or_default();
        let most = spans
            .iter()
            .map(|(a, _)| spans.iter().filter(|(s, e)| s <= a && a < e).count())
            .max()
            .unwrap_or(0);
        let pulses = done["result"]["pulses_read"].as_f64().unwrap_or(0.0);
        let cpu_total: f64 = cpu.iter().sum::<f64>() - cpu_before.iter().sum::<f64>();
        let own: f64 = spans.iter().map(|(a, b)| b - a).sum();
        println!(
            "| {n} | {wall:.1} s | {:.2} | {:.1} | {most} | {own:.1} s | {cpu_total:.1} s | {:.0} % |",
            spans.len() as f64 / wall,
            pulses / wall / 1e6,
            100.0 * cpu_total / (wall * 2.0)
        );
        // the next run starts from an empty artifacts folder
        let _ = std::fs::remove_dir_all(server_dir.join("artifacts").join(&id));
    }
}

fn main() {
    let which: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let run = |name: &str| which.is_empty() || which.iter().any(|w| w == name);
    let data: PathBuf =
        std::env::temp_dir().join(format!("lidarmill-bench-service-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&data);
    std::fs::create_dir_all(&data).unwrap_or_else(|e| panic!("{e}"));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap_or_else(|e| panic!("{e}"));
    if run("upload") {
        rt.block_on(upload(&data));
    }
    if run("poll") {
        rt.block_on(poll(&data));
    }
    if which.iter().any(|w| w == "scale") {
        rt.block_on(scale(&data));
    }
    let _ = std::fs::remove_dir_all(&data);
}
