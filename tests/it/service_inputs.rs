//! The service on real flight inputs, over real HTTP on loopback: uploads of every scan form
//! (LAS, LAZ, CSD), trajectory text exports with their column map, POQ accuracy files, and a
//! `process` job on delivered LAS lines.

use crate::service::{TestDb, ok, on_both_databases, service, wait_job, walk};
use axum::body::Body;
use axum::http::Method;
use lidarmill::client::{Client, Reply};
use lidarmill::formats::las_lines::{LasLineReader, LasLineWriter};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A sensor configuration valid for the uploads (no job runs on it).
fn plain_sensor() -> Value {
    json!({
        "name": "upload-test",
        "lever_arm_m": [0.1, 0.0, 0.2],
        "boresight_deg": {"roll": 0.0, "pitch": 0.0, "heading": 0.0},
        "range_offset_m": 0.0,
        "scanner": {"pattern": "line", "fov_deg": 60, "pulse_rate_hz": 100000, "scan_rate_hz": 50}
    })
}

async fn new_flight(c: &Client, sensor_id: &str, crs: &str, flown_at: &str) -> String {
    let f = ok(
        c.post(
            "/v1/flights",
            &json!({ "name": format!("flight in {crs}"), "sensor_id": sensor_id, "flown_at": flown_at, "crs": crs }),
        )
        .await,
        201,
        "create flight",
    );
    f["id"].as_str().unwrap_or_default().to_string()
}

async fn put(c: &Client, flight_id: &str, name: &str, query: &str, path: &Path) -> Reply {
    c.put_file(
        &format!("/v1/flights/{flight_id}/files/{name}?{query}"),
        path,
    )
    .await
    .unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The detail of a 422 problem document.
fn refused(r: &Reply, what: &str) -> String {
    assert_eq!(r.status, 422, "{what}: {}", r.text());
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    r.json()["detail"].as_str().unwrap_or_default().to_string()
}

/// A resumable upload of `bytes` in two chunks (`columns` for a trajectory text); the last
/// `PATCH`'s reply.
async fn upload_in_two(
    c: &Client,
    flight_id: &str,
    name: &str,
    kind: &str,
    bytes: &[u8],
    columns: Option<&str>,
) -> Reply {
    let mut body = json!({
        "name": name,
        "kind": kind,
        "bytes": bytes.len(),
        "sha256": lidarmill::store::sha256_hex(bytes),
    });
    if let Some(c) = columns {
        body["columns"] = c.into();
    }
    let up = ok(
        c.post(&format!("/v1/flights/{flight_id}/uploads"), &body)
            .await,
        201,
        &format!("create upload {name}"),
    );
    assert_eq!(up["columns"].as_str(), columns, "{up}");
    let uid = up["id"].as_str().unwrap_or_default().to_string();
    let half = bytes.len() / 2;
    let mut last = None;
    for (offset, chunk) in [(0, &bytes[..half]), (half, &bytes[half..])] {
        let r = c
            .request(
                Method::PATCH,
                &format!("/v1/uploads/{uid}"),
                &[
                    ("upload-offset", offset.to_string()),
                    ("content-type", "application/offset+octet-stream".into()),
                ],
                Body::from(chunk.to_vec()),
            )
            .await
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        if offset == 0 {
            assert_eq!(r.status, 204, "{name}: {}", r.text());
        }
        last = Some(r);
    }
    last.unwrap_or_else(|| panic!("no chunk sent"))
}

/// The flight's files by name.
async fn files_of(c: &Client, flight_id: &str) -> Vec<Value> {
    let f = ok(
        c.get(&format!("/v1/flights/{flight_id}")).await,
        200,
        "flight",
    );
    f["files"].as_array().cloned().unwrap_or_default()
}

fn names(files: &[Value]) -> Vec<String> {
    files
        .iter()
        .filter_map(|f| f["name"].as_str().map(str::to_string))
        .collect()
}

/// `las` rewritten as LAZ at `out`.
fn compress(las: &Path, out: &Path) {
    let mut reader = LasLineReader::open(las).unwrap_or_else(|e| panic!("{e}"));
    let mut writer =
        LasLineWriter::create(out, reader.header(), true).unwrap_or_else(|e| panic!("{e}"));
    let mut chunk = reader.new_chunk();
    while reader
        .read_chunk(&mut chunk, 50_000)
        .unwrap_or_else(|e| panic!("{e}"))
        > 0
    {
        writer.write(&chunk).unwrap_or_else(|e| panic!("{e}"));
    }
    writer.finish().unwrap_or_else(|e| panic!("{e}"));
}

/// A LAS 1.2 file of point format 0 (no GPS time) with one point.
fn las_without_time(path: &Path) {
    let mut builder = las::Builder::from((1, 2));
    builder.point_format = las::point::Format::new(0).unwrap_or_else(|e| panic!("{e}"));
    let header = builder.into_header().unwrap_or_else(|e| panic!("{e}"));
    let mut w = las::Writer::from_path(path, header).unwrap_or_else(|e| panic!("{e}"));
    w.write_point(las::Point::default())
        .unwrap_or_else(|e| panic!("{e}"));
    w.close().unwrap_or_else(|e| panic!("{e}"));
}

// ---------------------------------------------------------------- uploads of every form

async fn uploads_of_every_form(db: &TestDb) {
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sensor = ok(
        c.post(
            "/v1/sensors",
            &json!({ "name": "s", "config": plain_sensor() }),
        )
        .await,
        201,
        "sensor",
    );
    let sensor_id = sensor["id"].as_str().unwrap_or_default().to_string();
    let auto = new_flight(c, &sensor_id, "auto", "2026-05-01T10:00:00Z").await;
    let utm = new_flight(c, &sensor_id, "EPSG:32617", "2026-05-01T10:00:00Z").await;
    let work = db.data.join("made");
    std::fs::create_dir_all(&work).unwrap_or_else(|e| panic!("{e}"));

    // a LAS line without CRS: refused where the flight's CRS is auto, taken where it is EPSG
    let simple = crate::test_data("las/simple.las");
    let detail = refused(
        &put(c, &auto, "simple.las", "kind=scan", &simple).await,
        "LAS without CRS",
    );
    assert!(
        detail.starts_with("simple.las: VLRs: no CRS record")
            && detail.ends_with("(the file was not kept)"),
        "{detail}"
    );
    let r = put(c, &utm, "simple.las", "kind=scan", &simple).await;
    assert_eq!(r.status, 201, "{}", r.text());
    let s = &r.json()["summary"];
    assert_eq!(
        (
            s["format"].as_str(),
            s["points"].as_u64(),
            s["crs_epsg"].as_u64()
        ),
        (Some("las"), Some(1065), Some(32617)),
        "{s}"
    );
    assert_eq!(s["kind"], "scan");

    // a LAZ line in a resumable upload: the whole file is read once the last chunk is in
    let laz = work.join("simple.laz");
    compress(&simple, &laz);
    let laz_bytes = std::fs::read(&laz).unwrap_or_else(|e| panic!("{e}"));
    let r = upload_in_two(c, &utm, "simple.laz", "scan", &laz_bytes, None).await;
    assert_eq!(r.status, 200, "{}", r.text());
    let done = r.json();
    assert_eq!(done["state"], "complete");
    assert_eq!(done["file"]["summary"]["format"], "laz");
    assert_eq!(done["file"]["summary"]["points"], 1065);

    // a truncated LAZ has a good header: refused at its last chunk, and never visible
    let cut = &laz_bytes[..laz_bytes.len() * 2 / 3];
    let r = upload_in_two(c, &utm, "cut.laz", "scan", cut, None).await;
    let detail = refused(&r, "truncated LAZ");
    assert!(detail.starts_with("cut.laz: "), "{detail}");
    assert_eq!(
        names(&files_of(c, &utm).await),
        ["simple.las", "simple.laz"]
    );
    let parts: Vec<PathBuf> = walk(&db.data.join("uploads"));
    assert!(parts.is_empty(), "{parts:?}");

    // a LAS without GPS time, named with its point format
    let no_time = work.join("no-time.las");
    las_without_time(&no_time);
    let detail = refused(
        &put(c, &utm, "no-time.las", "kind=scan", &no_time).await,
        "LAS without GPS time",
    );
    assert!(
        detail.starts_with("no-time.las: byte 104, point data record format: point data record format 0 has no GPS time"),
        "{detail}"
    );

    // Optech CSD as a scan, RIEGL POQ as the trajectory's accuracy
    let r = put(
        c,
        &auto,
        "sample.csd",
        "kind=scan",
        &crate::test_data("optech/sample.csd"),
    )
    .await;
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(
        (
            r.json()["summary"]["format"].as_str(),
            r.json()["summary"]["gps_week"].as_u64()
        ),
        (Some("csd"), Some(1660))
    );
    let r = put(
        c,
        &auto,
        "mission.poq",
        "kind=trajectory_accuracy",
        &crate::test_data("poq/sbet_mission_1.poq"),
    )
    .await;
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(
        (
            r.json()["summary"]["format"].as_str(),
            r.json()["summary"]["records"].as_u64()
        ),
        (Some("poq"), Some(5572))
    );

    // a headerless trajectory text: refused without its column map, kept with it
    let text = crate::test_data("trajtext/sbet_2_points_headerless.txt");
    let detail = refused(
        &put(c, &auto, "two.txt", "kind=trajectory", &text).await,
        "text without columns",
    );
    assert!(detail.starts_with("two.txt: line "), "{detail}");
    let map = "time,lat,lon,h,roll,pitch,heading,wander,skip";
    let r = put(
        c,
        &auto,
        "two.txt",
        &format!("kind=trajectory&columns={map}"),
        &text,
    )
    .await;
    assert_eq!(r.status, 201, "{}", r.text());
    let stored = r.json();
    // kept in the form the reader writes it
    let canonical = "time,lat,lon,h,roll,pitch,heading,wander,_";
    assert_eq!(stored["columns"], canonical);
    assert_eq!(stored["summary"]["format"], "text");
    assert_eq!(stored["summary"]["records"], 2);
    let files = files_of(c, &auto).await;
    let two = files
        .iter()
        .find(|f| f["name"] == "two.txt")
        .unwrap_or_else(|| panic!("{files:?}"));
    assert_eq!(two["columns"], canonical);
    // an SBET keeps no column map
    let r = put(
        c,
        &utm,
        "traj.sbet",
        &format!("kind=trajectory&columns={map}"),
        &crate::test_data("sbet/2-points.sbet"),
    )
    .await;
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(r.json()["columns"], Value::Null);
    // the same text in a resumable upload, the map given when it is created
    let text_bytes = std::fs::read(&text).unwrap_or_else(|e| panic!("{e}"));
    let r = upload_in_two(
        c,
        &utm,
        "two.txt",
        "trajectory",
        &text_bytes,
        Some(canonical),
    )
    .await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["file"]["columns"], canonical);

    // a column map for another kind, or one that does not parse: 422 before any byte is kept
    let detail = refused(
        &put(
            c,
            &auto,
            "s.csd",
            &format!("kind=scan&columns={map}"),
            &crate::test_data("optech/sample.csd"),
        )
        .await,
        "columns on a scan",
    );
    assert!(detail.starts_with("columns: only a trajectory"), "{detail}");
    let r = c
        .post(
            &format!("/v1/flights/{auto}/uploads"),
            &json!({ "name": "t.txt", "kind": "trajectory", "bytes": 10, "sha256": "0".repeat(64), "columns": "time,latt" }),
        )
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let detail = refused(&r, "bad columns");
    assert!(
        detail.starts_with("columns: trajectory text options \"time,latt\": item 2"),
        "{detail}"
    );
    assert_eq!(
        names(&files_of(c, &auto).await),
        ["mission.poq", "sample.csd", "two.txt"]
    );
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    las_laz_csd_poq_and_trajectory_text_uploads_are_validated_by_their_bytes_on_sqlite,
    las_laz_csd_poq_and_trajectory_text_uploads_are_validated_by_their_bytes_on_postgres,
    uploads_of_every_form
);

// ---------------------------------------------------------------- a flight of delivered lines

/// The SBET as a headerless text export in radians (each value in its shortest exact form),
/// read with [`TEXT_COLUMNS`].
fn sbet_as_text(sbet: &Path, out: &Path) {
    use std::fmt::Write;
    let records = lidarmill::formats::sbet::read_sbet(sbet).unwrap_or_else(|e| panic!("{e}"));
    let mut text = String::from("% time lat lon h roll pitch platform_heading wander (rad)\n");
    for r in &records {
        let _ = writeln!(
            text,
            "{} {} {} {} {} {} {} {}",
            r.time_s,
            r.lat_rad,
            r.lon_rad,
            r.alt_m,
            r.roll_rad,
            r.pitch_rad,
            r.platform_heading_rad,
            r.wander_rad
        );
    }
    std::fs::write(out, text).unwrap_or_else(|e| panic!("{e}"));
}

const TEXT_COLUMNS: &str = "time,lat,lon,h,roll,pitch,heading,wander,angles=rad";

/// A time in the middle of GPS week `week`, RFC 3339.
fn mid_week(week: u32) -> String {
    const GPS_EPOCH_UNIX_S: i64 = 315_964_800;
    let unix_s = GPS_EPOCH_UNIX_S + i64::from(week) * 604_800 + 3 * 86_400;
    lidarmill::api::time::format_ms(unix_s * 1000)
}

async fn delivered_flight(db: &TestDb) {
    let svc = service(db, 1).await;
    let c = &svc.client;
    let sim = db.data.join("sim");
    crate::simulate_into("tiny", None, 5, &sim);
    lidarmill::pipeline::vendor_las::write_vendor_las(
        &sim,
        &Default::default(),
        &mut lidarmill::pipeline::NoProgress,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let week = lidarmill::formats::lmr::PulseReader::open(&sim.join("strip_1.lmr"))
        .unwrap_or_else(|e| panic!("{e}"))
        .header()
        .gps_week
        .unwrap_or_else(|| panic!("the strip names its week"));
    let text = sim.join("trajectory.txt");
    sbet_as_text(&sim.join("trajectory.sbet"), &text);

    let config: Value = serde_json::from_str(
        &std::fs::read_to_string(sim.join("sensor.json")).unwrap_or_else(|e| panic!("{e}")),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let sensor = ok(
        c.post("/v1/sensors", &json!({ "name": "tiny", "config": config }))
            .await,
        201,
        "sensor",
    );
    let sensor_id = sensor["id"].as_str().unwrap_or_default().to_string();
    // the lines' adjusted standard GPS time counts from the flight's week
    let flight = new_flight(c, &sensor_id, "auto", &mid_week(week)).await;

    // the delivered lines: one by PUT, one resumable
    let line_1 = sim.join("las14/line_1.las");
    let line_2 = sim.join("las14/line_2.las");
    let r = put(c, &flight, "line_1.las", "kind=scan", &line_1).await;
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(r.json()["summary"]["strip"], "1");
    let bytes = std::fs::read(&line_2).unwrap_or_else(|e| panic!("{e}"));
    let r = upload_in_two(c, &flight, "line_2.las", "scan", &bytes, None).await;
    assert_eq!(r.status, 200, "{}", r.text());
    let line_2_points = las::Reader::from_path(&line_2)
        .map(|r| r.header().number_of_points())
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        r.json()["file"]["summary"]["points"],
        line_2_points,
        "{}",
        r.text()
    );
    // a line without GPS time is refused naming it
    let no_time = sim.join("no-time.las");
    las_without_time(&no_time);
    let detail = refused(
        &put(c, &flight, "no-time.las", "kind=scan", &no_time).await,
        "LAS without GPS time",
    );
    assert!(
        detail.starts_with("no-time.las: ") && detail.contains("has no GPS time"),
        "{detail}"
    );
    // the trajectory as a text export, with its column map
    let r = put(
        c,
        &flight,
        "trajectory.txt",
        &format!("kind=trajectory&columns={TEXT_COLUMNS}"),
        &text,
    )
    .await;
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(r.json()["summary"]["format"], "text");
    assert_eq!(r.json()["columns"], TEXT_COLUMNS);

    // process: calibrate on the lines, re-georeference them, report
    let job = ok(
        c.post(
            &format!("/v1/flights/{flight}/jobs"),
            &json!({ "type": "process", "params": { "method": "planes" } }),
        )
        .await,
        201,
        "queue job",
    );
    let job_id = job["id"].as_str().unwrap_or_default().to_string();
    let job = wait_job(c, &job_id, Duration::from_secs(600)).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let strips = job["result"]["georeference"]["strips"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let outputs: Vec<&str> = strips.iter().filter_map(|s| s["output"].as_str()).collect();
    assert_eq!(outputs, ["line_1.las", "line_2.las"], "{}", job["result"]);

    // the artifacts are the re-georeferenced lines under their input names
    let arts = ok(
        c.get(&format!("/v1/jobs/{job_id}/artifacts")).await,
        200,
        "artifacts",
    );
    let arts = arts["items"].as_array().cloned().unwrap_or_default();
    let clouds: Vec<&str> = arts
        .iter()
        .filter(|a| a["kind"] == "point_cloud")
        .filter_map(|a| a["name"].as_str())
        .collect();
    assert_eq!(clouds, ["line_1.las", "line_2.las"], "{arts:?}");
    for (name, input) in [("line_1.las", &line_1), ("line_2.las", &line_2)] {
        let got = c
            .get(&format!("/v1/jobs/{job_id}/artifacts/{name}"))
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(got.status, 200);
        let out = las::Reader::new(std::io::Cursor::new(got.body.to_vec()))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let delivered = las::Reader::from_path(input).unwrap_or_else(|e| panic!("{e}"));
        let (h, d) = (out.header(), delivered.header());
        assert_eq!(h.number_of_points(), d.number_of_points(), "{name}");
        assert_eq!(h.point_format(), d.point_format(), "{name}");
        // the vendor's records ride along; the generating software is lidarmill's
        let vendor = |hd: &las::Header| {
            hd.all_vlrs()
                .filter(|v| v.user_id == lidarmill::pipeline::vendor_las::VENDOR_USER_ID)
                .count()
        };
        assert_eq!(vendor(h), vendor(d), "{name}");
        assert!(vendor(h) > 0, "{name}");
        assert!(
            h.generating_software().starts_with("lidarmill"),
            "{name}: {}",
            h.generating_software()
        );
    }
    let georef = c
        .get(&format!("/v1/jobs/{job_id}/artifacts/georef.json"))
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let georef: Value = serde_json::from_slice(&georef.body).unwrap_or_default();
    let text = georef.to_string();
    assert!(
        text.contains("line_1.las") && !text.contains(&db.data.display().to_string()),
        "georef.json names the inputs by their upload names: {text}"
    );
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_flight_of_delivered_las_lines_and_a_trajectory_text_is_processed_into_lines_of_the_same_names_on_sqlite,
    a_flight_of_delivered_las_lines_and_a_trajectory_text_is_processed_into_lines_of_the_same_names_on_postgres,
    delivered_flight
);
