//! The database away: a PostgreSQL server of the test's own (initdb in a temporary folder, on
//! its own port, so that the shared server is never touched) is stopped while a worker process
//! holds a job whose work is done and another job waits, and clients poll; it stays away for
//! [`OUTAGE`] (`LIDARMILL_OUTAGE_SECS` for the long version), then starts again. Meanwhile the
//! service stays up, `/readyz` says 503, every request that needs the database answers 503 with a
//! problem document within the pool's acquire timeout instead of hanging, `/healthz` says 200;
//! afterwards, with no restart of lidarmill, the held job's end is recorded by the worker that
//! held it (one attempt), the waiting job runs, both with the same artifacts byte for byte, and
//! everything answers again.
//!
//! The server's binaries are `LIDARMILL_PG_BIN`, or the newest `/usr/lib/postgresql/*/bin`, or
//! `pg_config --bindir`'s; none found fails the test (`LIDARMILL_TEST_SKIP_POSTGRES=1` skips it).
//! As root the server runs as the `postgres` user (`runuser`), which PostgreSQL demands.

use crate::faults::{artifacts, job_body};
use crate::service::{
    TestDb, lidarmill_worker_with_faults, ok, postgres_admin_url, queue, sensor_and_flight,
    service, simulate_uav,
};
use lidarmill::client::{Client, Reply};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// How long the server stays away in `cargo test`.
const OUTAGE: Duration = Duration::from_secs(30);

/// The longest a request may take while the database is away: the pool's acquire timeout
/// (5 s) and a margin for a loaded machine.
const ANSWER_WITHIN: Duration = Duration::from_secs(12);

/// A PostgreSQL server in a temporary folder, stopped and removed when dropped.
pub(crate) struct OwnPostgres {
    dir: PathBuf,
    bin: PathBuf,
    port: u16,
    as_postgres: bool,
    /// The network namespace it runs in (`ip netns exec`), and the address it listens on.
    netns: Option<String>,
    host: String,
}

fn pg_bin_dir() -> PathBuf {
    if let Ok(d) = std::env::var("LIDARMILL_PG_BIN") {
        return PathBuf::from(d);
    }
    let mut found: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let v = e.file_name().to_string_lossy().parse::<u32>().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").exists().then_some((v, bin))
        })
        .collect();
    found.sort();
    if let Some((_, bin)) = found.pop() {
        return bin;
    }
    match Command::new("pg_config").arg("--bindir").output() {
        Ok(o) if o.status.success() => {
            PathBuf::from(String::from_utf8_lossy(&o.stdout).trim().to_string())
        }
        _ => panic!(
            "no PostgreSQL server binaries (initdb, pg_ctl): install PostgreSQL's server package, \
             set LIDARMILL_PG_BIN to their folder, or LIDARMILL_TEST_SKIP_POSTGRES=1 to skip"
        ),
    }
}

impl OwnPostgres {
    /// Makes and starts a server; `None` only when the PostgreSQL tests are skipped.
    pub(crate) fn start(name: &str) -> Option<OwnPostgres> {
        Self::start_in(name, &std::env::temp_dir())
    }

    /// The same, with the server's folder (data, socket, log) under `parent`.
    pub(crate) fn start_in(name: &str, parent: &Path) -> Option<OwnPostgres> {
        Self::start_on(name, parent, None, "127.0.0.1")
    }

    /// The same, in the network namespace `netns` (when given), listening on `host` (any
    /// client of the server's subnet let in).
    pub(crate) fn start_on(
        name: &str,
        parent: &Path,
        netns: Option<&str>,
        host: &str,
    ) -> Option<OwnPostgres> {
        postgres_admin_url()?;
        let bin = pg_bin_dir();
        // not under the tests' folder: the server's user must reach it, and its socket path
        // must stay short
        let dir = parent.join(format!("lm-pg-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        // SAFETY: geteuid has no preconditions and cannot fail
        let as_postgres = unsafe { libc::geteuid() } == 0;
        if as_postgres {
            run(Command::new("chown").args(["-R", "postgres:"]).arg(&dir));
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .unwrap_or_else(|e| panic!("a free port: {e}"));
        let pg = OwnPostgres {
            dir,
            bin,
            port,
            as_postgres,
            netns: netns.map(str::to_string),
            host: host.to_string(),
        };
        let data = pg.dir.join("data");
        run(pg
            .command("initdb")
            .args(["--auth=trust", "--username=postgres", "--no-sync", "-D"])
            .arg(&data));
        if host != "127.0.0.1" {
            let hba = data.join("pg_hba.conf");
            let mut text = std::fs::read_to_string(&hba).unwrap_or_else(|e| panic!("{e}"));
            text.push_str("host all all 0.0.0.0/0 trust\n");
            std::fs::write(&hba, text).unwrap_or_else(|e| panic!("{e}"));
        }
        pg.start_again();
        Some(pg)
    }

    fn command(&self, tool: &str) -> Command {
        let path = self.bin.join(tool);
        let mut c = match &self.netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]);
                c
            }
            None if self.as_postgres => Command::new("runuser"),
            None => return Command::new(path),
        };
        if self.netns.is_some() && self.as_postgres {
            c.arg("runuser");
        }
        if self.as_postgres {
            c.args(["-u", "postgres", "--"]);
        }
        c.arg(path);
        c
    }

    pub(crate) fn admin_url(&self) -> String {
        format!("postgres://postgres@{}:{}/postgres", self.host, self.port)
    }

    pub(crate) fn start_again(&self) {
        let opts = format!(
            "-p {} -k {} -c listen_addresses={}",
            self.port,
            self.dir.display(),
            self.host
        );
        run(self
            .command("pg_ctl")
            .arg("-D")
            .arg(self.dir.join("data"))
            .arg("-l")
            .arg(self.dir.join("log"))
            .args(["-o", &opts, "-w", "-t", "60", "start"]));
    }

    /// Whether the server is running (`pg_ctl status`).
    pub(crate) fn running(&self) -> bool {
        self.command("pg_ctl")
            .arg("-D")
            .arg(self.dir.join("data"))
            .arg("status")
            .output()
            .is_ok_and(|o| o.status.success())
    }

    /// A fast shutdown: the server ends every session and stops listening.
    pub(crate) fn stop(&self, mode: &str) {
        run(self
            .command("pg_ctl")
            .arg("-D")
            .arg(self.dir.join("data"))
            .args(["-m", mode, "-w", "-t", "60", "stop"]));
    }
}

impl Drop for OwnPostgres {
    fn drop(&mut self) {
        let _ = self
            .command("pg_ctl")
            .arg("-D")
            .arg(self.dir.join("data"))
            .args(["-m", "immediate", "-w", "stop"])
            .output();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn run(cmd: &mut Command) {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?}: {}\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A GET while the database is away: 503 with a problem document and a Retry-After, in time.
async fn unavailable(c: &Client, path: &str) -> Reply {
    let t0 = Instant::now();
    let r = c
        .get(path)
        .await
        .unwrap_or_else(|e| panic!("GET {path} with the database away: {e}"));
    let took = t0.elapsed();
    assert!(
        took < ANSWER_WITHIN,
        "GET {path} took {took:?} with the database away"
    );
    assert_eq!(
        r.status,
        503,
        "GET {path} with the database away: {}",
        r.text()
    );
    assert_eq!(
        r.header("content-type"),
        Some("application/problem+json"),
        "GET {path}"
    );
    assert_eq!(r.json()["status"], 503, "GET {path}: {}", r.text());
    assert!(
        r.header("retry-after").is_some(),
        "GET {path}: no Retry-After"
    );
    r
}

/// Polls `/readyz` until it answers 200 (panics after `limit`).
pub(crate) async fn wait_ready(c: &Client, limit: Duration) {
    let t0 = Instant::now();
    loop {
        if let Ok(r) = c.get("/readyz").await
            && r.status == 200
        {
            return;
        }
        assert!(
            t0.elapsed() < limit,
            "/readyz not 200 again within {limit:?}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn wait_for_file(p: &Path, limit: Duration) {
    let t0 = Instant::now();
    while !p.exists() {
        assert!(
            t0.elapsed() < limit,
            "{} not made within {limit:?}",
            p.display()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Polls a job until it ends, through answers of 503 while the database comes back.
async fn ended(c: &Client, job: &str, limit: Duration) -> Value {
    let t0 = Instant::now();
    loop {
        if let Ok(r) = c.get(&format!("/v1/jobs/{job}")).await
            && r.status == 200
        {
            let j = r.json();
            if matches!(
                j["state"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            ) {
                return j;
            }
        }
        assert!(t0.elapsed() < limit, "job {job} not ended within {limit:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_restarted_and_away_loses_no_job_and_needs_no_restart() {
    let Some(pg) = OwnPostgres::start("outage") else {
        return;
    };
    let outage = std::env::var("LIDARMILL_OUTAGE_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .map_or(OUTAGE, Duration::from_secs);
    let db = TestDb::postgres_on(&pg.admin_url(), "outage").await;
    // the API in this process, the jobs on a worker process of their own
    let svc = service(&db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    let go = db.data.join("go");
    // a lease longer than the outage: the worker keeps its job through it
    let mut w = lidarmill_worker_with_faults(
        &db,
        outage.as_secs_f64() + 30.0,
        &format!("job.artifacts.moved=hold:{}", go.display()),
    );
    let held = queue(c, &flight, job_body("georeference", None)).await["id"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    let mut reached = go.clone().into_os_string();
    reached.push(".reached");
    wait_for_file(Path::new(&reached), Duration::from_secs(120)).await;
    let waiting = queue(c, &flight, job_body("georeference", None)).await["id"]
        .as_str()
        .unwrap_or_default()
        .to_string();

    pg.stop("fast");
    let away = Instant::now();
    unavailable(c, "/readyz").await;
    unavailable(c, &format!("/v1/jobs/{held}")).await;
    unavailable(c, "/v1/flights").await;
    let h = c
        .get("/healthz")
        .await
        .unwrap_or_else(|e| panic!("healthz: {e}"));
    assert_eq!(h.status, 200, "healthz while the database is away");
    // the held job's work is done: its end is to be recorded while the database is away
    std::fs::write(&go, b"").unwrap_or_else(|e| panic!("{}: {e}", go.display()));
    let mut polls = 0;
    while away.elapsed() < outage {
        unavailable(c, "/readyz").await;
        unavailable(c, &format!("/v1/jobs/{waiting}")).await;
        polls += 1;
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
    assert!(polls > 0);
    assert!(
        w.try_wait().ok().flatten().is_none(),
        "the worker process ended while the database was away"
    );

    pg.start_again();
    let back = Instant::now();
    wait_ready(c, Duration::from_secs(30)).await;
    let j1 = ended(c, &held, Duration::from_secs(60)).await;
    let j2 = ended(c, &waiting, Duration::from_secs(180)).await;
    eprintln!(
        "outage: away {:?}, ready again {:?} after the start",
        back - away,
        back.elapsed()
    );
    assert_eq!(j1["state"], "succeeded", "{j1}");
    assert_eq!(j2["state"], "succeeded", "{j2}");
    for job in [&held, &waiting] {
        let attempts = svc
            .store
            .job_attempts(job)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            attempts.len(),
            1,
            "job {job} ran once, its worker kept it: {attempts:?}"
        );
    }
    let a1 = artifacts(c, &held).await;
    assert!(!a1.is_empty());
    assert_eq!(
        a1,
        artifacts(c, &waiting).await,
        "the two jobs' artifacts, byte for byte"
    );
    assert!(
        w.try_wait().ok().flatten().is_none(),
        "the worker process ended"
    );
    // and the API writes again
    ok(c.get("/v1/flights").await, 200, "flights after the outage");
    let _ = w.kill();
    let _ = w.wait();
    svc.running.shutdown().await;
    db.drop_db().await;
    drop(pg);
}
