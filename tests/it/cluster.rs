//! A cluster on one machine: three hosts as network namespaces, each with its own address on
//! one bridge. PostgreSQL (a server of the test's own) and the S3 server (moto) run on the
//! first, `serve` on the second, `worker`s on all three. The hosts share no folder: each has
//! a data folder of its own (scratch, the API's open uploads), and the uploaded files and the
//! jobs' artifacts live in the bucket, where the workers read the lines by range. A flight of
//! 8 lines is georeferenced split by line: the third host's worker is killed on its second
//! line, the line is run again on another host alone, lines are run on more than one host, and
//! the files are those of a run by one process, byte for byte.
//!
//! It needs root (`ip netns`); elsewhere it says SKIPPED, unless
//! `LIDARMILL_TEST_REQUIRE_CLUSTER=1` makes that a failure. `tests/cluster/run.sh` makes the
//! same cluster by hand.

use crate::blobs::S3Server;
use crate::outage::OwnPostgres;
use crate::service::{TestDb, flight_files, ok, queue, wait_job};
use lidarmill::client::Client;
use serde_json::json;
use std::os::unix::process::ExitStatusExt;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Three network namespaces on a bridge of the test's own, removed when dropped.
struct Hosts {
    netns: Vec<String>,
    bridge: String,
    subnet: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl Hosts {
    /// The hosts, or why they cannot be made here.
    fn make(count: usize) -> Result<Hosts, String> {
        // SAFETY: geteuid has no preconditions and cannot fail
        if unsafe { libc::geteuid() } != 0 {
            return Err("network namespaces need root".into());
        }
        let tag = std::process::id() % 100_000;
        let hosts = Hosts {
            netns: (1..=count).map(|k| format!("lm{tag}h{k}")).collect(),
            bridge: format!("lmbr{tag}"),
            subnet: format!("10.231.{}", 1 + tag % 250),
        };
        ip(&["link", "add", &hosts.bridge, "type", "bridge"])?;
        ip(&[
            "addr",
            "add",
            &format!("{}.1/24", hosts.subnet),
            "dev",
            &hosts.bridge,
        ])?;
        ip(&["link", "set", &hosts.bridge, "up"])?;
        for (k, ns) in hosts.netns.iter().enumerate() {
            let (outer, inner) = (format!("lmo{tag}{k}"), format!("lmi{tag}{k}"));
            ip(&["netns", "add", ns])?;
            ip(&[
                "link", "add", &outer, "type", "veth", "peer", "name", &inner,
            ])?;
            ip(&["link", "set", &inner, "netns", ns])?;
            ip(&["link", "set", &outer, "master", &hosts.bridge])?;
            ip(&["link", "set", &outer, "up"])?;
            let addr = format!("{}/24", hosts.addr(k));
            ip(&["-n", ns, "addr", "add", &addr, "dev", &inner])?;
            ip(&["-n", ns, "link", "set", &inner, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(hosts)
    }

    /// Host `k`'s address (from 0).
    fn addr(&self, k: usize) -> String {
        format!("{}.{}", self.subnet, 11 + k)
    }

    /// `program` run on host `k`.
    fn command(&self, k: usize, program: &str) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.netns[k], program]);
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in &self.netns {
            let _ = ip(&["netns", "del", ns]);
        }
        let _ = ip(&["link", "del", &self.bridge]);
    }
}

/// A process killed when dropped.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The uav-120 flight with two more lines: eight.
fn simulate_eight_lines(dir: &std::path::Path) {
    let mut s = lidarmill::sim::Scenario::builtin("uav-120").unwrap_or_else(|e| panic!("{e}"));
    s.name = "uav-120-8".into();
    s.scanner.pulse_rate_hz = 6000.0;
    let mut extra: Vec<_> = s.flight.strips[..2].to_vec();
    for strip in &mut extra {
        strip.start_enu_m[0] += 30.0;
    }
    s.flight.strips.extend(extra);
    lidarmill::pipeline::simulate::simulate(&s, 5, dir, &mut |_, _| {})
        .unwrap_or_else(|e| panic!("{e}"));
}

/// Each line's attempts: (line from 1, worker host, outcome).
async fn line_log(
    store: &lidarmill::store::Store,
    job: &str,
) -> Vec<(i64, String, Option<String>)> {
    store
        .task_attempts(job)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .into_iter()
        .map(|a| {
            let host = a.worker.split('#').next().unwrap_or("").to_string();
            (a.line + 1, host, a.outcome)
        })
        .collect()
}

async fn files_of(c: &Client, job: &str) -> Vec<(String, String)> {
    let v = ok(
        c.get(&format!("/v1/jobs/{job}/artifacts")).await,
        200,
        "artifacts",
    );
    v["items"]
        .as_array()
        .map(|items| {
            items
                .iter()
                .map(|a| {
                    (
                        a["name"].as_str().unwrap_or_default().to_string(),
                        a["sha256"].as_str().unwrap_or_default().to_string(),
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flight_split_across_three_hosts_survives_a_host_s_workers_killed() {
    if crate::service::postgres_admin_url().is_none() {
        return;
    }
    let hosts = match Hosts::make(3) {
        Ok(h) => h,
        Err(why) => {
            assert!(
                std::env::var("LIDARMILL_TEST_REQUIRE_CLUSTER").as_deref() != Ok("1"),
                "the cluster test cannot run: {why}"
            );
            eprintln!("the cluster test is SKIPPED: {why}");
            return;
        }
    };
    let pg = OwnPostgres::start_on(
        "cluster",
        &std::env::temp_dir(),
        Some(&hosts.netns[0]),
        &hosts.addr(0),
    )
    .unwrap_or_else(|| panic!("PostgreSQL on the first host"));
    let db = TestDb::postgres_on(&pg.admin_url(), "cluster").await;
    let s3 = S3Server::start_on(Some(&hosts.netns[0]), &hosts.addr(0)).await;
    s3.storage("lidarmill-cluster", "c").await;
    let bin = env!("CARGO_BIN_EXE_lidarmill");
    let env: Vec<(&str, String)> = vec![
        ("LIDARMILL_DATABASE_URL", db.url.clone()),
        ("LIDARMILL_STORAGE", "s3://lidarmill-cluster/c".into()),
        ("LIDARMILL_S3_ENDPOINT", s3.endpoint.clone()),
        ("AWS_ACCESS_KEY_ID", s3.credentials.access_key_id.clone()),
        (
            "AWS_SECRET_ACCESS_KEY",
            s3.credentials.secret_access_key.clone(),
        ),
        ("AWS_REGION", "us-east-1".into()),
    ];
    // each host has a data folder of its own (its scratch, the API's open uploads): the
    // hosts share no folder, only the database and the bucket
    let host_data = |k: usize| db.data.join(format!("host{}", k + 1));
    let spawn = |k: usize, args: &[&str], faults: &str| -> Proc {
        let mut c = hosts.command(k, bin);
        c.args(args)
            .arg("--data")
            .arg(host_data(k))
            .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
            .env("LIDARMILL_FAULTS", faults)
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        Proc(c.spawn().unwrap_or_else(|e| panic!("{args:?}: {e}")))
    };
    let worker = |k: usize, faults: &str| -> Proc {
        let name = format!("host{}", k + 1);
        spawn(
            k,
            &[
                "worker",
                "--workers",
                "1",
                "--lease-secs",
                "2",
                "--name",
                &name,
            ],
            faults,
        )
    };
    let api = format!("{}:8080", hosts.addr(1));
    let _serve = spawn(1, &["serve", "--bind", &api, "--workers", "0"], "");
    let key = Command::new(bin)
        .args(["token", "create", "--org", "survey-co", "--data"])
        .arg(host_data(1))
        .env("LIDARMILL_DATABASE_URL", &db.url)
        .output()
        .unwrap_or_else(|e| panic!("token create: {e}"));
    assert!(key.status.success(), "{key:?}");
    let key = String::from_utf8_lossy(&key.stdout).trim().to_string();
    let c = Client::new(&format!("http://{api}"), Some(key)).unwrap_or_else(|e| panic!("{e}"));
    let t0 = Instant::now();
    while !c.get("/readyz").await.is_ok_and(|r| r.status == 200) {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "serve on host 2 not ready"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let sim_dir = db.data.join("sim");
    simulate_eight_lines(&sim_dir);
    let sim = crate::service::SimFlight {
        dir: sim_dir.clone(),
        truth: lidarmill::pipeline::demo::read_true_sensor(&sim_dir.join("truth.json"))
            .unwrap_or_else(|e| panic!("{e}")),
    };
    let (_sensor, flight) = crate::service::sensor_and_flight(&c, &sim, "cluster").await;
    let scans = flight_files(&sim_dir)
        .iter()
        .filter(|(_, kind)| *kind == "scan")
        .count();
    assert_eq!(scans, 8, "{:?}", flight_files(&sim_dir));

    // host 3's worker splits the job, runs its first line and is killed on its second
    let job = queue(&c, &flight, json!({ "type": "georeference" })).await;
    let job = job["id"].as_str().unwrap_or_default().to_string();
    let mut third = worker(2, "stage:georeferencing=kill@2");
    let t0 = Instant::now();
    let status = loop {
        if let Ok(Some(status)) = third.0.try_wait() {
            break status;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "host 3's worker was not killed"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(status.signal(), Some(libc::SIGKILL), "{status}");
    let first = worker(0, "");
    let second = worker(1, "");
    let done = wait_job(&c, &job, Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    drop((first, second));

    let log = line_log(&db.store().await, &job).await;
    eprintln!("cluster: the lines' attempts (line, host, outcome): {log:?}");
    let of = |line: i64| -> Vec<_> { log.iter().filter(|a| a.0 == line).collect() };
    assert_eq!(of(1).len(), 1, "{log:?}");
    assert_eq!(
        (of(1)[0].1.as_str(), of(1)[0].2.as_deref()),
        ("host3", Some("succeeded"))
    );
    let two = of(2);
    assert_eq!(two.len(), 2, "the killed line ran again: {log:?}");
    assert_eq!((two[0].1.as_str(), two[0].2.as_deref()), ("host3", None));
    assert_ne!(two[1].1, "host3");
    assert_eq!(two[1].2.as_deref(), Some("succeeded"));
    for line in 3..=8 {
        let l = of(line);
        assert_eq!(l.len(), 1, "line {line} ran once: {log:?}");
        assert_ne!(l[0].1, "host3", "line {line}");
    }
    let hosts_that_ran: std::collections::BTreeSet<&str> = log
        .iter()
        .filter(|a| a.2.as_deref() == Some("succeeded"))
        .map(|a| a.1.as_str())
        .collect();
    assert!(hosts_that_ran.len() >= 2, "{hosts_that_ran:?}");
    // the uploads' and the results' bytes are in the bucket, none in a host's folder: the
    // workers read the lines from the bucket by range
    let bucket = s3.storage("lidarmill-cluster", "c").await;
    let objects = bucket
        .list(&format!("artifacts/{job}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(objects.len(), 9, "8 lines and georef.json: {objects:?}");
    let uploads = bucket
        .list(&format!("files/{flight}"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        uploads.len(),
        flight_files(&sim_dir).len(),
        "every upload in the bucket: {uploads:?}"
    );
    for k in 0..3 {
        for folder in ["files", "artifacts"] {
            let local = crate::service::walk(&host_data(k).join(folder));
            assert!(local.is_empty(), "host {}: {local:?}", k + 1);
        }
    }
    let split = files_of(&c, &job).await;

    // the same job, run by one process on one host
    let again = queue(&c, &flight, json!({ "type": "georeference" })).await;
    let again = again["id"].as_str().unwrap_or_default().to_string();
    let alone = worker(0, "");
    let done = wait_job(&c, &again, Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    drop(alone);
    assert_eq!(
        split,
        files_of(&c, &again).await,
        "the split run's files are one process's, byte for byte"
    );
    let names: Vec<String> = split.iter().map(|(n, _)| n.clone()).collect();
    assert!(names.iter().any(|n| n == "georef.json"), "{names:?}");
    db.drop_db().await;
}
