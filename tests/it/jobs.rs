//! The job kinds on a simulated flight whose operator believes a wrong boresight.

use lidarmill::formats::calibration::CalibrationFile;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::jobs::kinds::{
    JobControl, JobError, JobInputs, JobOutput, JobSpec, join_lines, run_job, run_line,
};
use lidarmill::pipeline::simulate::simulate;
use lidarmill::sim::Scenario;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};

/// How far sensor.json's boresight is from the truth (deg, roll, pitch, heading).
const BORESIGHT_ERROR_DEG: [f64; 3] = [0.1, -0.08, 0.15];
/// The existing calibration tests' tolerance on each boresight angle (deg).
const BORESIGHT_TOLERANCE_DEG: f64 = 0.002;

struct Flight {
    dir: PathBuf,
    truth: SensorConfig,
}

/// `tiny` once per run, without range noise (its two strips at one height determine the
/// heading only to 0.02 deg under its 5 mm noise), the operator's boresight off by
/// [`BORESIGHT_ERROR_DEG`].
fn flight() -> &'static Flight {
    static FLIGHT: OnceLock<Flight> = OnceLock::new();
    FLIGHT.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("jobs-flight");
        let _ = std::fs::remove_dir_all(&dir);
        let mut scenario = Scenario::builtin("tiny")
            .unwrap_or_else(|e| panic!("{e}"))
            .with_range_noise(0.0);
        let b = &mut scenario.believed.boresight_deg;
        b.roll += BORESIGHT_ERROR_DEG[0];
        b.pitch += BORESIGHT_ERROR_DEG[1];
        b.heading += BORESIGHT_ERROR_DEG[2];
        simulate(&scenario, 11, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
        let truth = lidarmill::pipeline::demo::read_true_sensor(&dir.join("truth.json"))
            .unwrap_or_else(|e| panic!("{e}"));
        Flight { dir, truth }
    })
}

/// The flight's files as the service resolves them, with upload names unlike the paths, and
/// the operator's values as calibration version 1.
fn inputs() -> JobInputs {
    let dir = &flight().dir;
    let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let calibration = CalibrationFile {
        method: "entered by hand".into(),
        boresight_deg: sensor.boresight_deg.clone(),
        sigma_deg: None,
        correlation: None,
        lever_arm_m: Some(sensor.lever_arm_m),
        lever_arm_sigma_m: None,
        range_offset_m: Some(sensor.range_offset_m),
        range_offset_sigma_m: None,
        scan_angle_scale: None,
        scan_angle_offset_deg: None,
        time_offset_s: None,
        observations: None,
        iterations: None,
        residual_rmse_m: None,
        extra: serde_json::Map::new(),
    };
    JobInputs {
        scans: vec![dir.join("strip_1.lmr"), dir.join("strip_2.lmr")],
        scan_names: vec!["line-north.lmr".into(), "line-south.lmr".into()],
        trajectory: Some(dir.join("trajectory.sbet")),
        trajectory_accuracy: Some(dir.join("trajectory.smrmsg")),
        gnss_base: None,
        checkpoints: Some(dir.join("checkpoints.csv")),
        targets: Some(dir.join("targets.geojson")),
        sensor,
        calibration,
        calibration_version: 1,
        flight_crs: "auto".into(),
        gps_week: None,
        trajectory_text: None,
    }
}

/// A fresh, empty work folder.
fn work_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("jobs-work-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
    d
}

/// When to cancel, from a progress call's stage and fraction.
type CancelAt = Box<dyn Fn(&str, f64) -> bool + Sync>;

/// Records every progress call; cancels once `cancel_at` holds for one.
struct Control {
    calls: Mutex<Vec<(String, f64)>>,
    cancel_at: CancelAt,
    cancelled: AtomicBool,
    calls_after_cancel: AtomicUsize,
}

impl Control {
    fn new(cancel_at: impl Fn(&str, f64) -> bool + Sync + 'static) -> Control {
        Control {
            calls: Mutex::new(Vec::new()),
            cancel_at: Box::new(cancel_at),
            cancelled: AtomicBool::new(false),
            calls_after_cancel: AtomicUsize::new(0),
        }
    }

    fn never() -> Control {
        Control::new(|_, _| false)
    }

    fn calls(&self) -> Vec<(String, f64)> {
        self.calls.lock().map(|c| c.clone()).unwrap_or_default()
    }
}

impl JobControl for Control {
    fn progress(&self, stage: &str, fraction: f64) {
        if self.cancelled.load(Ordering::SeqCst) {
            self.calls_after_cancel.fetch_add(1, Ordering::SeqCst);
        }
        if let Ok(mut c) = self.calls.lock() {
            c.push((stage.to_string(), fraction));
        }
        if (self.cancel_at)(stage, fraction) {
            self.cancelled.store(true, Ordering::SeqCst);
        }
    }
    fn cancelled(&self) -> bool {
        self.cancelled.load(Ordering::SeqCst)
    }
}

fn spec(job_type: &str, params: Value) -> JobSpec {
    JobSpec::from_type_and_params(job_type, &params).unwrap_or_else(|e| panic!("{e}"))
}

fn run(job_type: &str, params: Value, work: &Path, control: &Control) -> JobOutput {
    run_job(&spec(job_type, params), &inputs(), work, control).unwrap_or_else(|e| panic!("{e}"))
}

/// Every artifact: a flat unique name, a kind and content type that fit it, a file inside the
/// work folder.
fn check_artifacts(out: &JobOutput, work: &Path) {
    let mut names = std::collections::HashSet::new();
    for a in &out.artifacts {
        assert!(names.insert(a.name.clone()), "{} twice", a.name);
        assert!(!a.name.contains('/') && !a.name.is_empty(), "{}", a.name);
        assert!(a.path.starts_with(work), "{a:?} outside {}", work.display());
        assert!(a.path.is_file(), "{a:?} is not a file");
        let expected = match a.name.rsplit_once('.').map(|(_, e)| e) {
            Some("las") => ("point_cloud", "application/vnd.las"),
            Some("laz") => ("point_cloud", "application/vnd.laszip"),
            Some("png") => ("plot", "image/png"),
            Some("html") => ("report", "text/html"),
            Some("json") if a.name == "calibration.json" => ("calibration", "application/json"),
            Some("json") if a.name == "georef.json" => ("summary", "application/json"),
            Some("json") => ("report", "application/json"),
            _ => panic!("unexpected artifact {a:?}"),
        };
        assert_eq!(
            (a.kind.as_str(), a.content_type.as_str()),
            expected,
            "{a:?}"
        );
    }
}

fn names_of_kind(out: &JobOutput, kind: &str) -> Vec<String> {
    out.artifacts
        .iter()
        .filter(|a| a.kind == kind)
        .map(|a| a.name.clone())
        .collect()
}

fn num(v: &Value, pointer: &str) -> f64 {
    v.pointer(pointer)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("no number at {pointer} in {v}"))
}

/// Fractions never go back, stay in [0, 1], end at 1, and the stages come in `order`.
fn check_progress(calls: &[(String, f64)], order: &[&str]) {
    assert!(!calls.is_empty());
    for w in calls.windows(2) {
        assert!(w[1].1 >= w[0].1, "progress went back: {w:?}");
    }
    assert!(calls.iter().all(|(_, f)| (0.0..=1.0).contains(f)));
    assert_eq!(calls.last().map(|c| c.1), Some(1.0));
    let mut stages: Vec<&str> = calls.iter().map(|(s, _)| s.as_str()).collect();
    stages.dedup();
    assert_eq!(stages, order);
}

#[test]
fn a_calibrate_job_recovers_the_injected_boresight_and_returns_the_new_set() {
    let work = work_dir("calibrate");
    let control = Control::never();
    let out = run("calibrate", json!({"method": "planes"}), &work, &control);
    let set = out
        .new_calibration
        .clone()
        .unwrap_or_else(|| panic!("no new calibration"));
    let t = &flight().truth.boresight_deg;
    let b = &set.boresight_deg;
    let err = [b.roll - t.roll, b.pitch - t.pitch, b.heading - t.heading];
    eprintln!(
        "calibrate job: {b:?}, errors {err:?} deg, result {}",
        out.result
    );
    for e in err {
        assert!(e.abs() < BORESIGHT_TOLERANCE_DEG, "{err:?}");
    }
    // the set is complete: applied to the sensor it gives the values estimated
    assert!(set.scan_angle_scale.is_some() && set.time_offset_s.is_some());
    check_artifacts(&out, &work);
    assert_eq!(names_of_kind(&out, "calibration"), ["calibration.json"]);
    let written = CalibrationFile::load(&out.artifacts[0].path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(written.boresight_deg, set.boresight_deg);
    let r = &out.result;
    assert_eq!(r["method"], "planes");
    assert_eq!(num(r, "/boresight_deg/roll"), b.roll);
    assert!(num(r, "/sigma_deg/heading") > 0.0);
    assert!(num(r, "/residual_rmse_m/after") < num(r, "/residual_rmse_m/before"));
    assert!(num(r, "/observations") > 0.0 && num(r, "/iterations") > 0.0);
    assert!(r["warnings"].is_array() && r.get("history").is_none());
    check_progress(&control.calls(), &["calibrating"]);
    let _ = std::fs::remove_dir_all(&work);
}

#[test]
fn a_georeference_job_writes_one_las_per_strip_and_lists_every_artifact() {
    let work = work_dir("georeference");
    let control = Control::never();
    let out = run("georeference", json!({}), &work, &control);
    check_artifacts(&out, &work);
    let clouds = names_of_kind(&out, "point_cloud");
    assert_eq!(clouds, ["1.las", "2.las"]);
    assert_eq!(names_of_kind(&out, "summary"), ["georef.json"]);
    assert_eq!(out.artifacts.len(), 3);
    assert!(out.new_calibration.is_none());
    let r = &out.result;
    assert_eq!(r["crs"], "EPSG:32650", "tiny flies in UTM 50N");
    let strips = r["strips"]
        .as_array()
        .unwrap_or_else(|| panic!("no strips in {r}"));
    assert_eq!(strips.len(), 2);
    assert_eq!(strips[0]["name"], "line-north.lmr");
    assert_eq!(strips[1]["output"], "2.las");
    let mut total = 0;
    for (s, a) in strips.iter().zip(&out.artifacts) {
        let reader = las::Reader::from_path(&a.path).unwrap_or_else(|e| panic!("{e}"));
        let points = reader.header().number_of_points();
        assert_eq!(Some(points), s["points_written"].as_u64());
        assert!(points > 10_000);
        assert!(s["skipped"]["no_return"].is_u64());
        total += points;
    }
    assert_eq!(r["points_written"].as_u64(), Some(total));
    assert!(r["pulses_read"].as_u64() >= Some(total));
    // georef.json names the uploads and the artifacts, not the worker's paths
    let text = std::fs::read_to_string(&out.artifacts[2].path).unwrap_or_else(|e| panic!("{e}"));
    assert!(text.contains("\"line-south.lmr\"") && text.contains("\"2.las\""));
    assert!(text.contains("calibration version 1"));
    assert!(!text.contains(&flight().dir.display().to_string()));
    assert!(!text.contains(&work.display().to_string()));
    check_progress(&control.calls(), &["georeferencing"]);
    let _ = std::fs::remove_dir_all(&work);
}

/// The result without its run times, which differ from run to run.
fn without_seconds(mut v: Value) -> Value {
    if let Some(o) = v.as_object_mut() {
        o.remove("seconds");
        if let Some(strips) = o.get_mut("strips").and_then(Value::as_array_mut) {
            for s in strips.iter_mut().filter_map(Value::as_object_mut) {
                s.remove("seconds");
            }
        }
    }
    v
}

#[test]
fn a_georeference_job_run_line_by_line_and_joined_makes_the_whole_run_s_files_byte_for_byte() {
    for format in ["las", "laz"] {
        let params = json!({ "format": format });
        let whole_dir = work_dir(&format!("whole-{format}"));
        let whole = run(
            "georeference",
            params.clone(),
            &whole_dir,
            &Control::never(),
        );
        let spec = spec("georeference", params);
        let inputs = inputs();
        let mut line_files = Vec::new();
        let mut reports = Vec::new();
        for line in 0..inputs.scans.len() {
            let dir = work_dir(&format!("line-{format}-{line}"));
            let control = Control::never();
            let out = run_line(&spec, &inputs, line, &dir, &control)
                .unwrap_or_else(|e| panic!("line {line}: {e}"));
            check_artifacts(&out, &dir);
            assert_eq!(out.artifacts.len(), 1, "line {line}: its point cloud alone");
            check_progress(&control.calls(), &["georeferencing"]);
            line_files.extend(out.artifacts);
            reports.push(out.result);
        }
        let join_dir = work_dir(&format!("join-{format}"));
        let joined =
            join_lines(&spec, &inputs, &reports, &join_dir).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(joined.artifacts.len(), 1);
        line_files.extend(joined.artifacts);
        // the same names, in the same order, with the same bytes
        let of = |files: &[lidarmill::jobs::ArtifactFile]| -> Vec<(String, String, String)> {
            files
                .iter()
                .map(|a| {
                    (
                        a.name.clone(),
                        a.kind.clone(),
                        crate::service::sha256_file(&a.path),
                    )
                })
                .collect()
        };
        assert_eq!(of(&line_files), of(&whole.artifacts), "{format}");
        assert_eq!(
            without_seconds(joined.result),
            without_seconds(whole.result),
            "{format}"
        );
    }
    // a line that is not the flight's
    let inputs = inputs();
    let n = inputs.scans.len();
    let err = run_line(
        &spec("georeference", json!({})),
        &inputs,
        n,
        &work_dir("line-beyond"),
        &Control::never(),
    );
    match err {
        Err(JobError::Input(m)) => assert!(m.contains(&format!("no line {}", n + 1)), "{m}"),
        other => panic!("{other:?}"),
    }
    // only georeference jobs are split
    let err = run_line(
        &spec("report", json!({})),
        &inputs,
        0,
        &work_dir("line-report"),
        &Control::never(),
    );
    assert!(matches!(err, Err(JobError::Params(_))), "{err:?}");
}

#[test]
fn a_process_job_reports_the_new_calibration_better_than_the_operators() {
    let work = work_dir("process");
    let control = Control::never();
    let out = run("process", json!({"tpu": true}), &work, &control);
    check_artifacts(&out, &work);
    assert!(out.new_calibration.is_some());
    assert_eq!(names_of_kind(&out, "calibration"), ["calibration.json"]);
    assert_eq!(names_of_kind(&out, "summary"), ["georef.json"]);
    assert_eq!(
        names_of_kind(&out, "point_cloud"),
        ["1.las", "2.las", "1_tpu.las", "2_tpu.las"]
    );
    assert_eq!(
        names_of_kind(&out, "report"),
        ["report.json", "report.html"]
    );
    assert!(names_of_kind(&out, "plot").len() >= 3);

    let r = &out.result;
    eprintln!("process result: {r}");
    assert!(
        num(r, "/calibration/residual_rmse_m/after")
            < num(r, "/calibration/residual_rmse_m/before")
    );
    let before_m = num(r, "/report/interswath_rmsdz_m/before");
    let after_m = num(r, "/report/interswath_rmsdz_m/after");
    assert!(
        after_m < 0.5 * before_m,
        "RMSDz {before_m} m -> {after_m} m"
    );
    let comparison = r["report"]["comparison"]
        .as_array()
        .unwrap_or_else(|| panic!("no comparison"));
    assert!(!comparison.is_empty());
    assert!(r["report"]["checkpoints"]["rmse_z_m"].is_f64());
    assert!(r["report"]["usgs_lbs_interswath"][0]["passes"].is_boolean());
    assert!(num(r, "/report/tpu/rms_vertical_m") > 0.0);
    assert_eq!(
        r["georeference"]["calibration_source"],
        "the new calibration (calibration.json)"
    );
    assert_eq!(r["georeference"]["strips"][0]["name"], "line-north.lmr");
    check_progress(
        &control.calls(),
        &["calibrating", "georeferencing", "reporting"],
    );
    let report = out
        .artifacts
        .iter()
        .find(|a| a.name == "report.json")
        .map(|a| std::fs::read_to_string(&a.path).unwrap_or_default())
        .unwrap_or_default();
    assert!(report.contains("\"line-south.lmr\"") && report.contains("\"2_tpu.las\""));
    assert!(!report.contains(&flight().dir.display().to_string()));
    assert!(!report.contains(&work.display().to_string()));
    let _ = std::fs::remove_dir_all(&work);
}

#[test]
fn a_report_job_without_a_calibration_to_compare_has_no_before() {
    let work = work_dir("report");
    let control = Control::never();
    let out = run("report", Value::Null, &work, &control);
    check_artifacts(&out, &work);
    let r = &out.result;
    assert!(r["interswath_rmsdz_m"]["before"].is_null());
    assert!(num(r, "/interswath_rmsdz_m/after") > 0.0);
    assert!(r["checkpoints"]["used"].as_u64() > Some(0));
    assert!(r["base"].is_null());
    assert_eq!(r["comparison"], json!([]));
    assert!(names_of_kind(&out, "point_cloud").is_empty());
    check_progress(&control.calls(), &["reporting"]);
    let _ = std::fs::remove_dir_all(&work);
}

/// Runs a job whose control cancels once `cancel_at` holds; returns the error, the control
/// and the files left.
fn cancelled_run(
    job_type: &str,
    name: &str,
    cancel_at: impl Fn(&str, f64) -> bool + Sync + 'static,
) -> (JobError, Control, Vec<PathBuf>) {
    let work = work_dir(name);
    let control = Control::new(cancel_at);
    let e = run_job(&spec(job_type, json!({})), &inputs(), &work, &control)
        .err()
        .unwrap_or_else(|| panic!("{job_type} ran to the end"));
    let mut left = Vec::new();
    let mut dirs = vec![work.clone()];
    while let Some(d) = dirs.pop() {
        for entry in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = entry.path();
            if p.is_dir() {
                dirs.push(p);
            } else {
                left.push(p);
            }
        }
    }
    let _ = std::fs::remove_dir_all(&work);
    (e, control, left)
}

#[test]
fn a_control_cancelled_after_the_first_progress_call_stops_georeference_and_process_at_once() {
    for job_type in ["georeference", "process"] {
        let (e, control, left) =
            cancelled_run(job_type, &format!("cancel-{job_type}"), |_, _| true);
        assert_eq!(e, JobError::Cancelled, "{job_type}");
        assert!(!e.retryable());
        assert_eq!(
            control.calls().len(),
            1,
            "{job_type}: {:?}",
            control.calls()
        );
        assert!(left.is_empty(), "{job_type} left {left:?}");
    }
}

#[test]
fn cancelling_during_the_first_chunk_stops_georeference_and_removes_the_strip_being_written() {
    let (e, control, left) = cancelled_run("georeference", "cancel-chunk", |_, f| f > 0.0);
    assert_eq!(e, JobError::Cancelled);
    assert_eq!(control.calls_after_cancel.load(Ordering::SeqCst), 0);
    assert!(left.is_empty(), "left {left:?}");
}

#[test]
fn cancelling_between_calibration_iterations_stops_the_calibrate_job() {
    // reading the strips is the first 30 % of a calibrate job; beyond is an iteration
    let (e, control, left) = cancelled_run("calibrate", "cancel-iteration", |_, f| f > 0.3);
    assert_eq!(e, JobError::Cancelled);
    assert_eq!(control.calls_after_cancel.load(Ordering::SeqCst), 0);
    assert!(control.calls().iter().any(|(_, f)| *f > 0.3));
    assert!(left.is_empty(), "left {left:?}");
}

#[test]
fn cancelling_the_report_stops_it_before_report_json_is_written() {
    let (e, control, left) = cancelled_run("report", "cancel-report", |_, f| f > 0.0);
    assert_eq!(e, JobError::Cancelled);
    assert_eq!(control.calls_after_cancel.load(Ordering::SeqCst), 0);
    assert!(left.is_empty(), "left {left:?}");
}

#[test]
fn a_bad_strip_is_an_input_error_that_names_its_upload_not_its_path() {
    let work = work_dir("bad-strip");
    let mut inputs = inputs();
    let bad = work.join("bad-input.lmr");
    let mut bytes = std::fs::read(&inputs.scans[1]).unwrap_or_else(|e| panic!("{e}"));
    bytes.truncate(bytes.len() - 7);
    std::fs::write(&bad, &bytes).unwrap_or_else(|e| panic!("{e}"));
    inputs.scans[1] = bad.clone();
    let out = work.join("out");
    let e = run_job(
        &spec("georeference", json!({})),
        &inputs,
        &out,
        &Control::never(),
    )
    .err()
    .unwrap_or_else(|| panic!("a truncated strip was accepted"));
    let JobError::Input(message) = &e else {
        panic!("{e:?}");
    };
    assert!(!e.retryable());
    assert!(message.starts_with("line-south.lmr: "), "{message}");
    assert!(!message.contains(&bad.display().to_string()), "{message}");
    let _ = std::fs::remove_dir_all(&work);
}

/// `uav-120-drift` at a quarter of its pulse rate, line 1 on a good trajectory and the others
/// 6 cm high on average, for the strip-adjusting process job.
fn drift_flight() -> (PathBuf, JobInputs, f64) {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("jobs-drift-flight");
    let _ = std::fs::remove_dir_all(&dir);
    let mut scenario = Scenario::builtin("uav-120-drift").unwrap_or_else(|e| panic!("{e}"));
    scenario.scanner.pulse_rate_hz = 4000.0;
    if let Some(t) = scenario.trajectory_errors.as_mut() {
        t.lines[0] = Default::default();
        for l in t.lines.iter_mut().skip(1) {
            l.offset_enu_m[2] += 0.06;
            l.oscillation = None;
        }
    }
    let summary = simulate(&scenario, 8, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    let scans: Vec<PathBuf> = (1..=summary.strips.len())
        .map(|i| dir.join(format!("strip_{i}.lmr")))
        .collect();
    let base = inputs();
    let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let calibration = CalibrationFile {
        boresight_deg: sensor.boresight_deg.clone(),
        lever_arm_m: Some(sensor.lever_arm_m),
        range_offset_m: Some(sensor.range_offset_m),
        ..base.calibration
    };
    let inputs = JobInputs {
        scan_names: (1..=scans.len()).map(|i| format!("line-{i}.lmr")).collect(),
        scans,
        trajectory: Some(dir.join("trajectory.sbet")),
        trajectory_accuracy: Some(dir.join("trajectory.smrmsg")),
        checkpoints: Some(dir.join("checkpoints.csv")),
        targets: None,
        sensor,
        calibration,
        ..base
    };
    (dir, inputs, scenario.range_noise_m)
}

#[test]
fn a_process_job_with_a_strip_adjustment_georeferences_and_reports_with_the_corrected_trajectory() {
    let (dir, inputs, noise) = drift_flight();
    let ids: Vec<String> = std::fs::read_to_string(dir.join("checkpoints.csv"))
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next().map(str::to_string))
        .collect();
    let holdout: Vec<String> = ids.iter().step_by(2).cloned().collect();
    let params = json!({
        "trajectory_model": "linear",
        "fix_lines": [1],
        "control": true,
        "control_holdout": holdout,
    });
    let work = work_dir("process-adjusted");
    let control = Control::never();
    let out = run_job(&spec("process", params), &inputs, &work, &control)
        .unwrap_or_else(|e| panic!("{e}"));
    let r = &out.result;
    eprintln!("process result: {r}");
    // the corrected trajectories and their table are artifacts
    assert_eq!(
        names_of_kind(&out, "trajectory"),
        ["trajectory_corrected.sbet"]
    );
    assert_eq!(
        names_of_kind(&out, "trajectory_line").len(),
        inputs.scans.len()
    );
    assert_eq!(
        names_of_kind(&out, "trajectory_corrections"),
        ["trajectory_corrections.csv"]
    );
    // the set stored for the sensor leaves the flight's corrections out; calibration.json and
    // the result keep them
    let set = out
        .new_calibration
        .as_ref()
        .unwrap_or_else(|| panic!("no set"));
    assert!(!set.extra.contains_key("trajectory_corrections"));
    let file = out
        .artifacts
        .iter()
        .find(|a| a.name == "calibration.json")
        .map(|a| std::fs::read_to_string(&a.path).unwrap_or_default())
        .unwrap_or_default();
    assert!(file.contains("\"trajectory_corrections\""));
    let lines = r["calibration"]["trajectory_corrections"]["lines"]
        .as_array()
        .unwrap_or_else(|| panic!("no corrections in {r}"));
    assert_eq!(lines.len(), inputs.scans.len());
    assert_eq!(lines[0]["fixed"], true);
    // the other lines' 6 cm height offset is found
    assert!(
        lines[1..].iter().all(|l| l["significant"]
            .as_array()
            .is_some_and(|s| s.iter().any(|t| t == "du_m offset"))),
        "{lines:?}"
    );
    // georeferenced and reported with the corrected trajectory
    assert_eq!(
        r["georeference"]["corrected_trajectory"],
        "trajectory_corrected.sbet"
    );
    let report = std::fs::read_to_string(work.join("report/report.json")).unwrap_or_default();
    assert!(report.contains("\"corrected_trajectory\": \"trajectory_corrected.sbet\""));
    // the report shows each line's corrections: the fixed line none, the others' height
    let parsed: Value = serde_json::from_str(&report).unwrap_or(Value::Null);
    let corrections = &parsed["trajectory_corrections"];
    assert_eq!(corrections["file"], "trajectory_corrections.csv");
    let rows = corrections["lines"].as_array().cloned().unwrap_or_default();
    assert_eq!(rows.len(), inputs.scans.len(), "{corrections}");
    assert_eq!(rows[0]["max_abs"][2], 0.0);
    assert_eq!(rows[0]["significant"][2], false);
    for row in &rows[1..] {
        assert_eq!(row["significant"][2], true, "{row}");
        // the injected 6 cm (and the line's own +-3 cm), found within a few cm
        let rms_up = row["rms"][2].as_f64().unwrap_or(f64::NAN);
        assert!(rms_up > 0.02 && rms_up < 0.12, "{row}");
    }
    for c in ["de_m", "du_m", "dheading_deg"] {
        let plot = format!("trajectory_corrections_{c}.png");
        assert!(names_of_kind(&out, "plot").contains(&plot), "{plot}");
    }
    assert!(!report.contains(&work.display().to_string()));
    // the held-out check points alone are the report's, within 1.5x the noise after and far
    // off before (the recorded trajectory with the operator's calibration)
    assert_eq!(
        r["report"]["checkpoints"]["check_points"],
        json!(holdout.len())
    );
    let after = num(r, "/report/checkpoints/rmse_z_m");
    let before = num(r, "/report/checkpoints/rmse_z_before_m");
    assert!(after < 1.5 * noise, "RMSEz {before} -> {after} m");
    assert!(before > 2.0 * after, "RMSEz {before} -> {after} m");
    let _ = std::fs::remove_dir_all(&work);
    let _ = std::fs::remove_dir_all(&dir);
}
