//! `lidarmill demo`: the Mars-LiDAR workflow through the REST service, as a survey company's
//! client would run it.
//!
//! The service starts on an ephemeral loopback port with the embedded defaults (SQLite and
//! files under the data folder). The demo simulates a flight, creates the sensor with the
//! operator's calibration (the scanner's mounting angles as the installer wrote them down,
//! wrong by a fraction of a degree), creates the flight, uploads its files over HTTP, and
//! queues two jobs: `georeference` with that calibration (set 1, the "before"), and `process`
//! (calibrate, georeference with the estimated set, report). It follows the process job's
//! events for a progress bar, downloads the point clouds and the report, and compares the
//! estimated boresight and every point with the simulator's truth.

use crate::api::time::format_ms;
use crate::client::{Client, read_events};
use crate::pipeline::Progress;
use crate::pipeline::compare::{ErrorAccumulator, ErrorStats, compare_las_with_truth};
use crate::pipeline::demo::{load_scenario, read_true_sensor, stats_line};
use crate::store::now_ms;
use anyhow::{Context, Result, bail};
use axum::body::Body;
use axum::http::Method;
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The files a simulation writes, with their upload kinds: the strips (in name order), the
/// SBET, SMRMSG, targets and check points.
pub fn flight_files(input: &Path) -> Result<Vec<(PathBuf, &'static str)>> {
    let mut files = Vec::new();
    let mut strips: Vec<PathBuf> = std::fs::read_dir(input)
        .with_context(|| format!("reading {}", input.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "lmr"))
        .collect();
    strips.sort();
    for s in strips {
        files.push((s, "scan"));
    }
    for (name, kind) in [
        ("trajectory.sbet", "trajectory"),
        ("trajectory.smrmsg", "trajectory_accuracy"),
        ("targets.geojson", "targets"),
        ("checkpoints.csv", "checkpoints"),
    ] {
        let p = input.join(name);
        if p.exists() {
            files.push((p, kind));
        }
    }
    Ok(files)
}

fn expect(reply: &crate::client::Reply, status: u16, what: &str) -> Result<Value> {
    if reply.status != status {
        bail!("{what}: HTTP {} {}", reply.status, reply.text());
    }
    Ok(reply.json())
}

/// Waits for a job to end, drawing its progress from the event stream.
async fn follow(client: &Client, job_id: &str, progress: &mut dyn Progress) -> Result<Value> {
    progress.set_total(1000);
    let resp = client
        .send(
            Method::GET,
            &format!("/v1/jobs/{job_id}/events"),
            &[],
            Body::empty(),
        )
        .await?;
    if resp.status() != 200 {
        bail!("events of job {job_id}: HTTP {}", resp.status());
    }
    read_events(resp, |event, data| {
        if event != "job" {
            return true;
        }
        let v: Value = serde_json::from_str(data).unwrap_or(Value::Null);
        let p = v["progress"].as_f64().unwrap_or(0.0);
        if let Some(stage) = v["stage"].as_str() {
            progress.message(stage);
        }
        progress.advance((p * 1000.0) as u64);
        !matches!(
            v["state"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        )
    })
    .await?;
    let job = expect(
        &client.get(&format!("/v1/jobs/{job_id}")).await?,
        200,
        "job",
    )?;
    if job["state"] != "succeeded" {
        bail!(
            "job {job_id} ended {}: {}",
            job["state"],
            job["error"].as_str().unwrap_or("no error recorded")
        );
    }
    Ok(job)
}

/// Downloads a job's LAS files into `dir` and compares them with the truth, matching strips by
/// their upload names (`strip_N.lmr` <-> `truth_N.bin`) through the job's `georef.json`.
async fn compare_job_points(
    client: &Client,
    job_id: &str,
    input: &Path,
    dir: &Path,
    time_offset_s: f64,
) -> Result<ErrorStats> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let georef = expect(
        &client
            .get(&format!("/v1/jobs/{job_id}/artifacts/georef.json"))
            .await?,
        200,
        "georef.json",
    )?;
    let mut acc = ErrorAccumulator::default();
    for s in georef["strips"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or(&[])
    {
        let input_name = s["input"].as_str().unwrap_or("");
        let output = s["output"].as_str().unwrap_or("");
        let out_name = Path::new(output)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some(n) = input_name
            .rsplit_once("strip_")
            .and_then(|(_, t)| t.strip_suffix(".lmr"))
        else {
            continue;
        };
        let local = dir.join(&out_name);
        let resp = client
            .send(
                Method::GET,
                &format!("/v1/jobs/{job_id}/artifacts/{out_name}"),
                &[],
                Body::empty(),
            )
            .await?;
        if resp.status() != 200 {
            bail!("downloading {out_name}: HTTP {}", resp.status());
        }
        save_body(resp, &local).await?;
        let truth = input.join(format!("truth_{n}.bin"));
        acc.merge(&compare_las_with_truth(&local, &truth, time_offset_s)?);
    }
    Ok(acc.stats())
}

/// Streams an answer's body to a file.
async fn save_body(resp: axum::http::Response<hyper::body::Incoming>, path: &Path) -> Result<()> {
    use http_body_util::BodyExt;
    use tokio::io::AsyncWriteExt;
    let mut f = tokio::fs::File::create(path)
        .await
        .with_context(|| format!("creating {}", path.display()))?;
    let mut body = resp.into_body();
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| anyhow::anyhow!("downloading {}: {e}", path.display()))?;
        if let Ok(data) = frame.into_data() {
            f.write_all(&data).await?;
        }
    }
    f.flush().await?;
    Ok(())
}

/// Runs the demo in `data` (the service's data folder); returns what it prints.
pub async fn run(
    scenario_name: &str,
    seed: u64,
    data: &Path,
    bar: &mut dyn FnMut(&str) -> Box<dyn Progress>,
) -> Result<String> {
    let started = Instant::now();
    let scenario = load_scenario(scenario_name)?;
    let demo_dir = data.join("demo");
    let input = demo_dir.join("input");
    {
        let mut p = bar("simulate");
        let _ = std::fs::remove_dir_all(&input);
        // the simulation is CPU work: off the async threads
        tokio::task::block_in_place(|| {
            crate::pipeline::demo::simulate_named(scenario_name, seed, None, &input, p.as_mut())
        })?;
    }
    let true_sensor = read_true_sensor(&input.join("truth.json"))?;
    let operator: Value = serde_json::from_str(
        &std::fs::read_to_string(input.join("sensor.json"))
            .context("reading the simulated sensor.json")?,
    )?;

    // the service, embedded defaults
    let opts = super::StoreOptions {
        data: data.to_path_buf(),
        database: None,
        storage: None,
    };
    let store = opts
        .open()
        .await
        .context("opening the service's database")?;
    let running = super::start(
        store.clone(),
        "127.0.0.1:0",
        crate::jobs::worker::WorkerConfig::default(),
        crate::jobs::callbacks::CallbackPolicy::default(),
    )
    .await
    .context("starting the service")?;
    let org = store.ensure_org("demo").await?;
    let key = store
        .create_api_key(&org.id, "demo", crate::store::Scope::Admin, None)
        .await?
        .secret;
    let client = Client::new(&running.base_url(), Some(key))?;

    let outcome = drive(
        &client,
        &scenario.name,
        &input,
        &demo_dir,
        &operator,
        &true_sensor,
        bar,
    )
    .await;
    running.shutdown().await;
    store.close().await;
    let mut out = outcome?;
    let _ = writeln!(
        out,
        "service: {} database at {}, demo files under {} ({:.0} s in all)",
        store.backend(),
        opts.url(),
        demo_dir.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(out)
}

async fn drive(
    client: &Client,
    scenario: &str,
    input: &Path,
    demo_dir: &Path,
    operator: &Value,
    true_sensor: &crate::formats::sensor::SensorConfig,
    bar: &mut dyn FnMut(&str) -> Box<dyn Progress>,
) -> Result<String> {
    let stamp = format_ms(now_ms());
    let sensor = expect(
        &client
            .post(
                "/v1/sensors",
                &json!({ "name": format!("{scenario} scanner, demo {stamp}"), "config": operator }),
            )
            .await?,
        201,
        "creating the sensor",
    )?;
    let sensor_id = sensor["id"].as_str().unwrap_or_default().to_string();
    let flight = expect(
        &client
            .post(
                "/v1/flights",
                &json!({ "name": format!("{scenario} demo flight"), "sensor_id": sensor_id,
                         "flown_at": stamp, "crs": "auto" }),
            )
            .await?,
        201,
        "creating the flight",
    )?;
    let flight_id = flight["id"].as_str().unwrap_or_default().to_string();

    let files = flight_files(input)?;
    let total: u64 = files
        .iter()
        .map(|(p, _)| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
        .sum();
    {
        let mut p = bar("upload");
        p.set_total(total.max(1));
        let mut done = 0u64;
        for (path, kind) in &files {
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let reply = client
                .put_file(
                    &format!("/v1/flights/{flight_id}/files/{name}?kind={kind}"),
                    path,
                )
                .await?;
            let v = expect(&reply, 201, &format!("uploading {name}"))?;
            done += v["bytes"].as_u64().unwrap_or(0);
            p.advance(done);
        }
    }

    let before_job = expect(
        &client
            .post(
                &format!("/v1/flights/{flight_id}/jobs"),
                &json!({ "type": "georeference", "params": { "calibration_version": 1 } }),
            )
            .await?,
        201,
        "queueing the georeference job",
    )?;
    let before_id = before_job["id"].as_str().unwrap_or_default().to_string();
    let process = client
        .request(
            Method::POST,
            &format!("/v1/flights/{flight_id}/jobs"),
            &[
                ("content-type", "application/json".into()),
                ("idempotency-key", format!("demo-{flight_id}")),
            ],
            Body::from(json!({ "type": "process", "params": { "method": "planes" } }).to_string()),
        )
        .await?;
    let process = expect(&process, 201, "queueing the process job")?;
    let process_id = process["id"].as_str().unwrap_or_default().to_string();
    {
        let mut p = bar("georeference (operator's calibration)");
        follow(client, &before_id, p.as_mut()).await?;
    }
    let job = {
        let mut p = bar("process (calibrate, georeference, report)");
        follow(client, &process_id, p.as_mut()).await?
    };

    let sets = expect(
        &client
            .get(&format!("/v1/sensors/{sensor_id}/calibrations"))
            .await?,
        200,
        "the calibration history",
    )?;
    let sets = sets["items"].as_array().cloned().unwrap_or_default();
    let Some(estimated) = sets.last().filter(|s| s["source"] == "job") else {
        bail!("the process job left no calibration set on the sensor");
    };
    let time_offset = |s: &Value| s["time_offset_s"].as_f64().unwrap_or(0.0);
    let before_stats = compare_job_points(
        client,
        &before_id,
        input,
        &demo_dir.join("before"),
        time_offset(&sets[0]),
    )
    .await?;
    let after_stats = compare_job_points(
        client,
        &process_id,
        input,
        &demo_dir.join("after"),
        time_offset(estimated),
    )
    .await?;
    let report_path = demo_dir.join("report.html");
    let resp = client
        .send(
            Method::GET,
            &format!("/v1/jobs/{process_id}/artifacts/report.html"),
            &[],
            Body::empty(),
        )
        .await?;
    if resp.status() != 200 {
        bail!("downloading report.html: HTTP {}", resp.status());
    }
    save_body(resp, &report_path).await?;

    let mut out = String::new();
    let _ = writeln!(
        out,
        "\nlidarmill demo through the service: scenario {scenario}, flight {flight_id}, {} files uploaded ({:.1} MB)",
        files.len(),
        total as f64 / 1e6
    );
    let angles = |v: &Value| {
        (
            v["roll"].as_f64().unwrap_or(f64::NAN),
            v["pitch"].as_f64().unwrap_or(f64::NAN),
            v["heading"].as_f64().unwrap_or(f64::NAN),
        )
    };
    let fmt =
        |(r, p, h): (f64, f64, f64)| format!("roll {r:+.5} pitch {p:+.5} heading {h:+.5} deg");
    let small =
        |(r, p, h): (f64, f64, f64)| format!("roll {r:+.1e} pitch {p:+.1e} heading {h:+.1e} deg");
    let op = angles(&sets[0]["boresight_deg"]);
    let est = angles(&estimated["boresight_deg"]);
    let t = &true_sensor.boresight_deg;
    let truth = (t.roll, t.pitch, t.heading);
    let _ = writeln!(out, "  calibration set 1 (operator) {}", fmt(op));
    let _ = writeln!(
        out,
        "  calibration set {} (job)     {}",
        estimated["version"],
        fmt(est)
    );
    let _ = writeln!(out, "  true                         {}", fmt(truth));
    let _ = writeln!(
        out,
        "  estimate - truth             {}",
        small((est.0 - truth.0, est.1 - truth.1, est.2 - truth.2))
    );
    if estimated["sigma_deg"].is_object() {
        let _ = writeln!(
            out,
            "  sigma                        {}",
            small(angles(&estimated["sigma_deg"])).replace('+', "")
        );
    }
    let _ = writeln!(out, "points against the truth (point minus truth):");
    let _ = writeln!(
        out,
        "{}",
        stats_line("operator's calibration", &before_stats)
    );
    let _ = writeln!(out, "{}", stats_line("estimated calibration", &after_stats));
    let r = &job["result"]["report"];
    let num = |v: &Value| {
        v.as_f64()
            .map(|x| format!("{x:.3} m"))
            .unwrap_or_else(|| "n/a".into())
    };
    let _ = writeln!(
        out,
        "strip to strip (interswath RMSDz): {} before, {} after the calibration",
        num(&r["interswath_rmsdz_m"]["before"]),
        num(&r["interswath_rmsdz_m"]["after"])
    );
    let _ = writeln!(
        out,
        "jobs: georeference {before_id}, process {process_id} (`lidarmill serve` serves them again: GET /v1/jobs/ID)"
    );
    let _ = writeln!(out, "report:      {}", report_path.display());
    Ok(out)
}
