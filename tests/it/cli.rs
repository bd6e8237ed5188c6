//! The command line as a user runs it: exit codes, one-line errors naming the file and place,
//! and the skip counts of georef.json.

use crate::{temp_dir, test_data};
use lidarmill::formats::sbet::{SbetWriter, read_sbet};
use lidarmill::sim::Scenario;
use lidarmill::sim::drift::{LineErrors, TrajectoryErrors};
use std::path::Path;
use std::process::{Command, Output};

fn lidarmill(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{e}"))
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap_or_else(|| panic!("non-UTF-8 path"))
}

fn simulate_tiny(dir: &Path) {
    let o = lidarmill(&[
        "simulate",
        "--scenario",
        "tiny",
        "--out",
        p(dir),
        "--seed",
        "5",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn simulate_then_georef_succeeds_quietly_and_writes_georef_json() {
    let dir = temp_dir("cli-ok");
    let input = dir.join("in");
    simulate_tiny(&input);
    let out = dir.join("out");
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&input.join("trajectory.sbet")),
        "--out",
        p(&out),
        p(&input.join("strip_1.lmr")),
        p(&input.join("strip_2.lmr")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        stderr(&o),
        "",
        "no progress bar when stderr is not a terminal"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("georef.json")).unwrap_or_default())
            .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(report["strips"].as_array().map(|a| a.len()), Some(2));
    assert_eq!(report["crs"], "EPSG:32650");
    assert!(out.join("1.las").exists() && out.join("2.las").exists());
    // regression: the time between the two strips' trajectory windows was reported as a gap
    assert_eq!(
        report["trajectory"]["gaps"].as_array().map(|g| g.len()),
        Some(0),
        "{}",
        report["trajectory"]
    );
    assert!(report["pulses_per_second"].as_f64().unwrap_or(0.0) > 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_truncated_sbet_is_rejected_with_its_byte_offset_in_one_line() {
    let dir = temp_dir("cli-badsbet");
    let input = dir.join("in");
    simulate_tiny(&input);
    let bad = test_data("sbet/badfile.sbet");
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&bad),
        "--out",
        p(&dir.join("out")),
        p(&input.join("strip_1.lmr")),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert_eq!(e.trim_end().lines().count(), 1, "{e}");
    assert!(
        e.contains("badfile.sbet") && e.contains("271") && e.contains("136"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_scan_with_a_bad_magic_is_rejected_naming_the_file_and_byte_0() {
    let dir = temp_dir("cli-badlmr");
    let input = dir.join("in");
    simulate_tiny(&input);
    let mut bytes = std::fs::read(input.join("strip_1.lmr")).unwrap_or_default();
    bytes[3] = b'X';
    let bad = dir.join("broken.lmr");
    std::fs::write(&bad, &bytes).unwrap_or_else(|e| panic!("{e}"));
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&input.join("trajectory.sbet")),
        "--out",
        p(&dir.join("out")),
        p(&bad),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("broken.lmr") && e.contains("byte 0"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn pulses_in_a_trajectory_gap_or_beyond_its_end_are_counted_not_dropped_silently() {
    let dir = temp_dir("cli-gap");
    let input = dir.join("in");
    simulate_tiny(&input);
    let records = read_sbet(&input.join("trajectory.sbet")).unwrap_or_else(|e| panic!("{e}"));
    let strip1: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(input.join("truth.json")).unwrap_or_default(),
    )
    .unwrap_or_default();
    let w = &strip1["strips"][0];
    let (t0, t1) = (
        w["file_t_start_s"]
            .as_f64()
            .unwrap_or_else(|| panic!("no strip window in {w}")),
        w["file_t_end_s"]
            .as_f64()
            .unwrap_or_else(|| panic!("no strip window in {w}")),
    );
    let mid = 0.5 * (t0 + t1);
    // a 0.5 s hole in the middle of the strip, and nothing after three quarters of it
    let cut: Vec<_> = records
        .iter()
        .filter(|r| !(r.time_s > mid && r.time_s < mid + 0.5) && r.time_s < t0 + 0.75 * (t1 - t0))
        .copied()
        .collect();
    let holed = dir.join("holed.sbet");
    let mut wtr = SbetWriter::create(&holed).unwrap_or_else(|e| panic!("{e}"));
    wtr.write(&cut).unwrap_or_else(|e| panic!("{e}"));
    wtr.finish().unwrap_or_else(|e| panic!("{e}"));
    let out = dir.join("out");
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&holed),
        "--out",
        p(&out),
        p(&input.join("strip_1.lmr")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("georef.json")).unwrap_or_default())
            .unwrap_or_else(|e| panic!("{e}"));
    let s = &report["strips"][0];
    let skipped = &s["pulses_skipped"];
    let gap = skipped["in_trajectory_gap"].as_u64().unwrap_or(0);
    let outside = skipped["outside_trajectory"].as_u64().unwrap_or(0);
    let no_return = skipped["no_return"].as_u64().unwrap_or(0);
    let read = s["pulses_read"].as_u64().unwrap_or(0);
    let written = s["points_written"].as_u64().unwrap_or(0);
    // the tiny scanner fires 5000 pulses a second
    assert!((2000..=2600).contains(&gap), "0.5 s gap: {gap} pulses");
    assert!(outside > 5000, "{outside} pulses beyond the trajectory");
    assert_eq!(
        read,
        written + gap + outside + no_return + skipped["projection_failed"].as_u64().unwrap_or(0)
    );
    assert_eq!(
        report["trajectory"]["gaps"].as_array().map(|g| g.len()),
        Some(1)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unknown_scenario_names_the_built_in_ones() {
    let dir = temp_dir("cli-scenario");
    let o = lidarmill(&["simulate", "--scenario", "mars-9000", "--out", p(&dir)]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("mars-9000") && e.contains("mars-3000") && e.contains("tiny"),
        "{e}"
    );
}

#[test]
fn a_calibration_file_replaces_a_wrong_boresight_and_the_points_come_back_to_the_truth() {
    let dir = temp_dir("cli-calibration");
    let input = dir.join("in");
    let o = lidarmill(&[
        "simulate",
        "--scenario",
        "tiny",
        "--out",
        p(&input),
        "--range-noise-m",
        "0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // the operator believes a boresight 0.5 deg off in every angle ...
    let true_sensor = lidarmill::pipeline::demo::read_true_sensor(&input.join("truth.json"))
        .unwrap_or_else(|e| panic!("{e}"));
    let mut wrong = true_sensor.clone();
    wrong.boresight_deg.roll += 0.5;
    wrong.boresight_deg.pitch -= 0.5;
    wrong.boresight_deg.heading += 0.5;
    std::fs::write(dir.join("wrong.json"), wrong.to_json_pretty())
        .unwrap_or_else(|e| panic!("{e}"));
    // ... and a calibration file holds the true values
    let calibration = serde_json::json!({
        "method": "planes",
        "boresight_deg": true_sensor.boresight_deg,
        "lever_arm_m": true_sensor.lever_arm_m,
        "range_offset_m": true_sensor.range_offset_m,
    });
    std::fs::write(dir.join("calibration.json"), calibration.to_string())
        .unwrap_or_else(|e| panic!("{e}"));
    let run = |with_calibration: bool, out: &Path| {
        let sensor = dir.join("wrong.json");
        let trajectory = input.join("trajectory.sbet");
        let cal = dir.join("calibration.json");
        let strip = input.join("strip_1.lmr");
        let mut a: Vec<&str> = vec![
            "georef",
            "--sensor",
            p(&sensor),
            "--trajectory",
            p(&trajectory),
            "--out",
            p(out),
        ];
        if with_calibration {
            a.extend(["--calibration", p(&cal)]);
        }
        a.push(p(&strip));
        let o = lidarmill(&a);
        assert!(o.status.success(), "{}", stderr(&o));
        lidarmill::pipeline::compare::compare_las_with_truth(
            &out.join("1.las"),
            &input.join("truth_1.bin"),
            0.0,
        )
        .unwrap_or_else(|e| panic!("{e}"))
        .stats()
    };
    let before = run(false, &dir.join("wrong"));
    let after = run(true, &dir.join("right"));
    assert!(
        before.max_3d_m > 0.2,
        "0.5 deg at 60 m is decimetres: {before:?}"
    );
    assert!(after.max_3d_m < 0.002, "{after:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_optech_csd_file_georeferences_with_no_sensor_and_no_trajectory() {
    let dir = temp_dir("cli-csd");
    let out = dir.join("out");
    let o = lidarmill(&[
        "georef",
        "--crs",
        "EPSG:32617",
        "--out",
        p(&out),
        p(&test_data("optech/sample.csd")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("georef.json")).unwrap_or_default())
            .unwrap_or(serde_json::Value::Null);
    let strip = &report["strips"][0];
    // 1000 pulses with 1137 distinct echoes, every one georeferenced
    assert_eq!(strip["pulses_read"], 1137, "{report}");
    assert_eq!(strip["points_written"], 1137, "{report}");
    assert_eq!(report["crs"], "EPSG:32617");
    // PDAL's point 0 (lon -82.554028877, lat 36.534611447, h 344.809) lies 1.4 cm from the
    // rigorous one: the points land there, in UTM 17N
    let mut r = las::Reader::from_path(out.join("sample.las")).unwrap_or_else(|e| panic!("{e}"));
    let first = r
        .read_points(1)
        .unwrap_or_else(|e| panic!("{e}"))
        .points()
        .next()
        .and_then(|p| p.ok())
        .unwrap_or_else(|| panic!("no point"));
    let crs = lidarmill::geodesy::crs::Crs::from_epsg(lidarmill::geodesy::crs::EpsgCode(32617))
        .unwrap_or_else(|e| panic!("{e}"));
    let (e, n) = crs
        .project(
            36.534_611_447_32_f64.to_radians(),
            (-82.554_028_877_41_f64).to_radians(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
    let d = ((first.x - e).powi(2) + (first.y - n).powi(2)).sqrt();
    assert!(
        d < 0.03 && (first.z - 344.809).abs() < 0.02,
        "{d} m, {first:?}"
    );
}

#[test]
fn a_las_line_without_a_crs_needs_las_crs_and_a_missing_trajectory_is_named() {
    let dir = temp_dir("cli-las-errors");
    let input = dir.join("in");
    simulate_tiny(&input);
    // a delivered line with its CRS VLR removed
    let out = dir.join("delivered");
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&input.join("trajectory.sbet")),
        "--las-version",
        "1.2",
        "--out",
        p(&out),
        p(&input.join("strip_1.lmr")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let line = out.join("1.las");
    let bare = dir.join("bare.las");
    {
        let r = las::Reader::from_path(&line).unwrap_or_else(|e| panic!("{e}"));
        let mut builder = las::Builder::from(r.header().clone());
        builder.vlrs.retain(|v| v.user_id != "LASF_Projection");
        let header = builder.into_header().unwrap_or_else(|e| panic!("{e}"));
        let mut r = las::Reader::from_path(&line).unwrap_or_else(|e| panic!("{e}"));
        let data = r.read_all().unwrap_or_else(|e| panic!("{e}"));
        let mut w = las::Writer::from_path(&bare, header).unwrap_or_else(|e| panic!("{e}"));
        w.write_points(&data).unwrap_or_else(|e| panic!("{e}"));
        w.close().unwrap_or_else(|e| panic!("{e}"));
    }
    let args = |extra: &[&str]| {
        let mut a = vec![
            "georef".to_string(),
            "--sensor".into(),
            p(&input.join("sensor.json")).into(),
            "--trajectory".into(),
            p(&input.join("trajectory.sbet")).into(),
            "--out".into(),
            p(&dir.join("re")).into(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        a.push(p(&bare).into());
        a
    };
    let run = |a: Vec<String>| {
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        lidarmill(&refs)
    };
    let o = run(args(&[]));
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("bare.las") && stderr(&o).contains("--las-crs"),
        "{}",
        stderr(&o)
    );
    let o = run(args(&["--las-crs", "EPSG:32650"]));
    assert!(o.status.success(), "{}", stderr(&o));
    // no trajectory for a LAS line: named, with what to give
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--out",
        p(&dir.join("re2")),
        p(&line),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--trajectory"), "{}", stderr(&o));
}

#[test]
fn a_las_file_without_gps_time_is_refused_naming_its_point_format() {
    let dir = temp_dir("cli-no-time");
    let input = dir.join("in");
    simulate_tiny(&input);
    let path = dir.join("no-time.las");
    {
        let mut builder = las::Builder::from((1, 2));
        builder.point_format = las::point::Format::new(0).unwrap_or_else(|e| panic!("{e}"));
        let header = builder.into_header().unwrap_or_else(|e| panic!("{e}"));
        let mut w = las::Writer::from_path(&path, header).unwrap_or_else(|e| panic!("{e}"));
        w.write_point(las::Point::default())
            .unwrap_or_else(|e| panic!("{e}"));
        w.close().unwrap_or_else(|e| panic!("{e}"));
    }
    let o = lidarmill(&[
        "calibrate",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&input.join("trajectory.sbet")),
        "--out",
        p(&dir.join("c.json")),
        p(&path),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("no-time.las") && e.contains("format 0") && e.contains("GPS time"),
        "{e}"
    );
}

/// A delivered line of the tiny flight, georeferenced from its strip 1 (LAS 1.4 with WKT, or
/// LAZ), in `dir/delivered`.
fn delivered_line(input: &Path, dir: &Path, format: &str) -> std::path::PathBuf {
    let out = dir.join("delivered");
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&input.join("trajectory.sbet")),
        "--format",
        format,
        "--out",
        p(&out),
        p(&input.join("strip_1.lmr")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    out.join(format!("1.{format}"))
}

#[test]
fn an_orthometric_las_needs_a_geoid_and_comes_back_unchanged_through_one() {
    let dir = temp_dir("cli-orthometric");
    let input = dir.join("in");
    simulate_tiny(&input);
    let line = delivered_line(&input, &dir, "las");
    // the same line, its CRS stated as UTM with EGM2008 heights
    let ortho = dir.join("ortho.las");
    {
        let mut r = las::Reader::from_path(&line).unwrap_or_else(|e| panic!("{e}"));
        let mut builder = las::Builder::from(r.header().clone());
        let wkt = lidarmill::geodesy::crs::Crs::from_epsg(lidarmill::geodesy::crs::EpsgCode(32650))
            .unwrap_or_else(|e| panic!("{e}"))
            .wkt()
            .to_string();
        let compound = format!(
            "COMPD_CS[\"WGS 84 / UTM zone 50N + EGM2008 height\",{wkt},VERT_CS[\"EGM2008 height\",VERT_DATUM[\"EGM2008 geoid\",2005,AUTHORITY[\"EPSG\",\"1027\"]],UNIT[\"metre\",1,AUTHORITY[\"EPSG\",\"9001\"]],AXIS[\"Gravity-related height\",UP],AUTHORITY[\"EPSG\",\"3855\"]]]"
        );
        for v in builder.vlrs.iter_mut().chain(builder.evlrs.iter_mut()) {
            if v.user_id == "LASF_Projection" && v.record_id == 2112 {
                v.data = compound.as_bytes().to_vec();
                v.data.push(0);
            }
        }
        let header = builder.into_header().unwrap_or_else(|e| panic!("{e}"));
        let data = r.read_all().unwrap_or_else(|e| panic!("{e}"));
        let mut w = las::Writer::from_path(&ortho, header).unwrap_or_else(|e| panic!("{e}"));
        w.write_points(&data).unwrap_or_else(|e| panic!("{e}"));
        w.close().unwrap_or_else(|e| panic!("{e}"));
    }
    let run = |extra: &[&str], out: &str| {
        let mut a: Vec<String> = [
            "georef",
            "--sensor",
            p(&input.join("sensor.json")),
            "--trajectory",
            p(&input.join("trajectory.sbet")),
            "--out",
            p(&dir.join(out)),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        a.push(p(&ortho).into());
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        lidarmill(&refs)
    };
    let o = run(&[], "no-geoid");
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("ortho.las") && e.contains("orthometric") && e.contains("--geoid"),
        "{e}"
    );
    let o = run(&["--geoid", "30.5m"], "geoid");
    assert!(o.status.success(), "{}", stderr(&o));
    let before = las::Reader::from_path(&ortho)
        .and_then(|mut r| r.read_all())
        .unwrap_or_else(|e| panic!("{e}"));
    let after = las::Reader::from_path(dir.join("geoid/ortho.las"))
        .and_then(|mut r| r.read_all())
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(before.len(), after.len());
    for (a, b) in before.z_raw().zip(after.z_raw()) {
        assert!(
            (a - b).abs() <= 1,
            "orthometric heights back within one unit: {a} {b}"
        );
    }
}

#[test]
fn a_truncated_laz_is_refused_naming_the_file() {
    let dir = temp_dir("cli-truncated-laz");
    let input = dir.join("in");
    simulate_tiny(&input);
    let line = delivered_line(&input, &dir, "laz");
    let bytes = std::fs::read(&line).unwrap_or_else(|e| panic!("{e}"));
    let cut = dir.join("cut.laz");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap_or_else(|e| panic!("{e}"));
    let o = lidarmill(&[
        "georef",
        "--sensor",
        p(&input.join("sensor.json")),
        "--trajectory",
        p(&input.join("trajectory.sbet")),
        "--out",
        p(&dir.join("out")),
        p(&cut),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("cut.laz") && e.lines().count() == 1, "{e}");
    assert!(
        !dir.join("out/cut.las").exists(),
        "nothing half-written is left"
    );
}

/// The objects `lidarmill info` printed, one a line.
fn info_objects(o: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

#[test]
fn info_tells_every_test_file_by_its_bytes_and_summarises_it() {
    let files = [
        "las/simple.las",
        "optech/sample.csd",
        "sbet/2-points.sbet",
        "trajtext/pospac_export.txt",
        "smrmsg/smrmsg.smrmsg",
        "poq/sbet_mission_1.poq",
        "rinex/07590920.05o",
        "rinex/sample.crx",
    ];
    let paths: Vec<std::path::PathBuf> = files.iter().map(|f| test_data(f)).collect();
    let mut args = vec!["info", "--las-crs", "EPSG:32617"];
    args.extend(paths.iter().map(|f| p(f)));
    let o = lidarmill(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let objects = info_objects(&o);
    assert_eq!(objects.len(), files.len());
    for (v, path) in objects.iter().zip(&paths) {
        assert_eq!(v["file"], p(path));
        assert_eq!(v["problems"], serde_json::json!([]), "{v}");
    }
    let kinds: Vec<(&str, &str)> = objects
        .iter()
        .map(|v| {
            (
                v["kind"].as_str().unwrap_or_default(),
                v["format"].as_str().unwrap_or_default(),
            )
        })
        .collect();
    assert_eq!(
        kinds,
        [
            ("scan", "las"),
            ("scan", "csd"),
            ("trajectory", "sbet"),
            ("trajectory", "text"),
            ("trajectory_accuracy", "smrmsg"),
            ("trajectory_accuracy", "poq"),
            ("gnss_base", "rinex"),
            ("gnss_base", "rinex"),
        ]
    );
    // the values tests/data/README.md gives
    let [las, csd, sbet, pospac, smrmsg, poq, rinex, crinex] = &objects[..] else {
        panic!("{objects:?}");
    };
    assert_eq!(
        (las["points"].as_u64(), las["point_format"].as_u64()),
        (Some(1065), Some(3))
    );
    assert_eq!(
        (csd["pulses"].as_u64(), csd["gps_week"].as_u64()),
        (Some(1000), Some(1660))
    );
    assert_eq!(csd["first"]["intensities"][0], 384);
    assert_eq!(sbet["records"], 2);
    let h0 = sbet["first"]["alt_m"].as_f64().unwrap_or_default();
    assert!((h0 - 107.715295330).abs() < 1e-9, "{h0}");
    assert_eq!(
        (
            pospac["records"].as_u64(),
            pospac["layout"]["header_line"].as_u64()
        ),
        (Some(10), Some(25))
    );
    assert_eq!(
        (
            smrmsg["records"].as_u64(),
            smrmsg["last"]["time_s"].as_f64()
        ),
        (Some(21902), Some(558159.0))
    );
    assert_eq!(
        (poq["records"].as_u64(), poq["first"]["time_s"].as_f64()),
        (Some(5572), Some(53810.0))
    );
    assert_eq!(
        (rinex["marker"].as_str(), rinex["epochs"].as_u64()),
        (Some("0759"), Some(120))
    );
    assert_eq!(rinex["first"]["time"], "2005-04-02T00:00:00.0");
    assert_eq!(rinex["last"]["time"], "2005-04-02T00:59:30.0");
    assert_eq!(crinex["crinex_version"], "3.0");
}

#[test]
fn info_reports_problems_instead_of_failing_and_exits_1() {
    let headerless = test_data("trajtext/sbet_2_points_headerless.txt");
    let bad = test_data("sbet/badfile.sbet");
    let las = test_data("las/simple.las");
    let o = lidarmill(&["info", p(&bad), p(&headerless), p(&las)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let objects = info_objects(&o);
    let problems: Vec<String> = objects
        .iter()
        .map(|v| v["problems"][0].as_str().unwrap_or_default().to_string())
        .collect();
    assert!(
        problems[0].ends_with("badfile.sbet: size 271 bytes is not a multiple of the 136-byte record (trailing 135 bytes at byte 136)"),
        "{problems:?}"
    );
    assert!(
        problems[1].contains("sbet_2_points_headerless.txt: line "),
        "{problems:?}"
    );
    assert!(
        problems[2].contains("simple.las: VLRs: no CRS record"),
        "{problems:?}"
    );
    // the column map and the CRS the files do not give
    let o = lidarmill(&[
        "info",
        "--trajectory-columns",
        "time,lat,lon,h,roll,pitch,heading,wander,_",
        "--las-crs",
        "EPSG:32617",
        p(&headerless),
        p(&las),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let objects = info_objects(&o);
    assert_eq!(objects[0]["records"], 2);
    assert_eq!(objects[1]["crs_epsg"], 32617);
    // a column map that does not parse is an error of the command, not of a file
    let o = lidarmill(&["info", "--trajectory-columns", "time,latt", p(&headerless)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("--trajectory-columns"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn info_knows_a_simulated_flight_s_raw_pulses_sensor_targets_and_check_points() {
    let dir = temp_dir("cli-info-sim");
    simulate_tiny(&dir);
    let names = [
        "strip_1.lmr",
        "sensor.json",
        "targets.geojson",
        "checkpoints.csv",
        "trajectory.sbet",
        "trajectory.smrmsg",
    ];
    let paths: Vec<std::path::PathBuf> = names.iter().map(|n| dir.join(n)).collect();
    let mut args = vec!["info"];
    args.extend(paths.iter().map(|f| p(f)));
    let o = lidarmill(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let objects = info_objects(&o);
    let kinds: Vec<&str> = objects
        .iter()
        .map(|v| v["kind"].as_str().unwrap_or_default())
        .collect();
    assert_eq!(
        kinds,
        [
            "scan",
            "sensor",
            "targets",
            "checkpoints",
            "trajectory",
            "trajectory_accuracy"
        ]
    );
    let [strip, sensor, targets, checkpoints, sbet, _] = &objects[..] else {
        panic!("{objects:?}");
    };
    assert_eq!(
        (strip["format"].as_str(), strip["gps_week"].as_u64()),
        (Some("lmr"), Some(2300))
    );
    assert_eq!(strip["first"]["time_s"], strip["time_span_s"][0]);
    assert_eq!(sensor["name"], "tiny-sensor");
    assert!(
        targets["features"].as_u64().is_some_and(|n| n > 0),
        "{targets}"
    );
    assert!(targets["first"]["id"].is_string(), "{targets}");
    assert_eq!(checkpoints["first"]["id"], "CP01");
    assert_eq!(sbet["records"], 8021);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_demo_tells_its_own_progress_without_the_services_request_log() {
    let dir = temp_dir("cli-demo-quiet");
    let data = dir.join("data");
    let quiet = Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .args(["demo", "--scenario", "tiny", "--data", p(&data)])
        .env_remove("LIDARMILL_LOG")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let out = format!(
        "{}{}",
        String::from_utf8_lossy(&quiet.stdout),
        stderr(&quiet)
    );
    assert!(quiet.status.success(), "{out}");
    assert!(out.contains("estimate - truth"), "{out}");
    assert!(
        !out.contains("lidarmill::http"),
        "request lines in the demo: {out}"
    );
    // asked for, the request lines are there
    let loud = Command::new(env!("CARGO_BIN_EXE_lidarmill"))
        .args([
            "--log-level",
            "info",
            "demo",
            "--scenario",
            "tiny",
            "--data",
            p(&data),
        ])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(loud.status.success(), "{}", stderr(&loud));
    assert!(
        stderr(&loud).contains("lidarmill::http"),
        "{}",
        stderr(&loud)
    );
}

#[test]
fn calibrate_with_a_trajectory_model_writes_corrected_sbets_that_differ_only_within_the_lines() {
    let dir = temp_dir("strips-cli");
    let mut scenario = Scenario::builtin("tiny").unwrap_or_else(|e| panic!("{e}"));
    scenario.name = "tiny-drift".into();
    scenario.trajectory_errors = Some(TrajectoryErrors {
        lines: vec![
            LineErrors {
                offset_enu_m: [0.0, 0.0, 0.03],
                offset_rph_deg: [0.02, -0.02, 0.0],
                ..LineErrors::default()
            },
            LineErrors {
                offset_enu_m: [0.0, 0.0, -0.03],
                offset_rph_deg: [-0.02, 0.02, 0.0],
                ..LineErrors::default()
            },
        ],
        ..TrajectoryErrors::default()
    });
    let scenario_path = dir.join("scenario.json");
    std::fs::write(&scenario_path, scenario.to_json_pretty()).unwrap_or_else(|e| panic!("{e}"));
    let input = dir.join("in");
    let o = lidarmill(&[
        "simulate",
        "--scenario",
        p(&scenario_path),
        "--out",
        p(&input),
        "--seed",
        "3",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // a folder that does not exist yet: calibrate makes it
    let out = dir.join("out");
    let files = [
        "sensor.json",
        "trajectory.sbet",
        "trajectory.smrmsg",
        "strip_1.lmr",
        "strip_2.lmr",
    ]
    .map(|f| input.join(f));
    let calibration = out.join("calibration.json");
    let calibrate = |model: &str, extra: &[&str]| {
        let mut args = vec![
            "calibrate",
            "--sensor",
            p(&files[0]),
            "--trajectory",
            p(&files[1]),
            "--trajectory-model",
            model,
            "--smrmsg",
            p(&files[2]),
        ];
        args.extend_from_slice(extra);
        args.extend(["--out", p(&calibration), p(&files[3]), p(&files[4])]);
        lidarmill(&args)
    };
    let bad = calibrate("quadratic", &[]);
    let msg = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success());
    assert!(
        msg.contains("quadratic") && msg.contains("spline:N"),
        "{msg}"
    );
    // a held-out id that the control file lacks is refused, naming the file and the id
    let control = input.join("checkpoints.csv");
    let typo = calibrate(
        "linear",
        &[
            "--control",
            p(&control),
            "--control-holdout",
            "no-such-point",
        ],
    );
    let msg = String::from_utf8_lossy(&typo.stderr);
    assert!(!typo.status.success());
    assert!(
        msg.contains("checkpoints.csv") && msg.contains("\"no-such-point\""),
        "{msg}"
    );
    assert!(!out.join("calibration.json").exists());
    let o = calibrate("linear", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let recorded = read_sbet(&input.join("trajectory.sbet")).unwrap_or_else(|e| panic!("{e}"));
    let corrected =
        read_sbet(&out.join("trajectory_corrected.sbet")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(recorded.len(), corrected.len());
    let cal: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("calibration.json")).unwrap_or_default(),
    )
    .unwrap_or(serde_json::Value::Null);
    let lines = cal["trajectory_corrections"]["lines"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    assert_eq!(lines.len(), 2, "{cal}");
    assert_eq!(lines[0]["model"], "linear");
    let spans: Vec<(f64, f64)> = lines
        .iter()
        .map(|l| {
            (
                l["t_start_s"].as_f64().unwrap_or(f64::NAN) - 1.0,
                l["t_end_s"].as_f64().unwrap_or(f64::NAN) + 1.0,
            )
        })
        .collect();
    let mut inside = 0;
    for (a, b) in recorded.iter().zip(&corrected) {
        assert_eq!(a.time_s, b.time_s);
        let covered = spans.iter().any(|(s, e)| a.time_s >= *s && a.time_s <= *e);
        if covered {
            inside += 1;
            // a correction of centimetres and hundredths of a degree, velocities as recorded
            assert!(a.alt_m != b.alt_m && (a.alt_m - b.alt_m).abs() < 0.5);
            assert!((a.roll_rad - b.roll_rad).abs() < 0.1f64.to_radians());
            assert_eq!(a.vel_x_mps, b.vel_x_mps);
        } else {
            assert_eq!(a, b, "outside the lines the record is as recorded");
        }
    }
    assert!(inside > 100);
    for (k, (s, e)) in spans.iter().enumerate() {
        let line = read_sbet(&out.join(format!("trajectory_line_{}.sbet", k + 1)))
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(!line.is_empty());
        assert!(line.iter().all(|r| r.time_s >= *s && r.time_s <= *e));
    }
    let table = std::fs::read_to_string(out.join("trajectory_corrections.csv")).unwrap_or_default();
    assert!(
        table.starts_with("line,time_s,de_m,dn_m,du_m,droll_deg"),
        "{table}"
    );
    assert!(table.lines().count() > 10);
    let _ = std::fs::remove_dir_all(&dir);
}
