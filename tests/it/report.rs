//! The accuracy report on simulated flights, checked against what the geometry and the noise
//! predict, and the propagated uncertainty against a Monte Carlo run of the simulator.

use lidarmill::formats::calibration::CalibrationFile;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::geodesy::crs::CrsSpec;
use lidarmill::geodesy::{Ecef, WGS84, ned_to_ecef};
use lidarmill::georef::{Calibration, Georeferencer};
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::report::{ReportOptions, ReportRequest, run_report};
use lidarmill::pipeline::simulate::{sensor_config, simulate};
use lidarmill::report::Report;
use lidarmill::report::tpu::{TpuSigmas, point_sigma_m};
use lidarmill::sim::rng::Rng;
use lidarmill::sim::{Scenario, Simulation};
use lidarmill::trajectory::{Trajectory, TrajectorySample};
use nalgebra::{Rotation3, Vector3};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The roll error the operator's sensor.json carries in the test flight (deg).
const ROLL_ERROR_DEG: f64 = 0.05;
/// Range noise of the test flight (m).
const RANGE_NOISE_M: f64 = 0.03;

/// A fresh folder under cargo's per-target temporary directory (reused, not piled up, by the
/// next run).
fn temp_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("report-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
    d
}

/// `uav-120` with 3 cm range noise; the operator believes the true calibration but for a roll
/// 0.05 deg too large.
fn scenario() -> Scenario {
    let mut s = Scenario::builtin("uav-120")
        .unwrap_or_else(|e| panic!("{e}"))
        .with_range_noise(RANGE_NOISE_M);
    s.believed = s.truth;
    s.believed.boresight_deg.roll += ROLL_ERROR_DEG;
    s
}

struct Flight {
    dir: PathBuf,
    scenario: Scenario,
    /// The report with the true calibration as "the calibration".
    report: Report,
    out: PathBuf,
}

fn request(dir: &Path, out: &Path, calibration: bool) -> ReportRequest {
    let sensor_path = dir.join("sensor.json");
    let sensor = SensorConfig::load(&sensor_path).unwrap_or_else(|e| panic!("{e}"));
    let calibration = calibration.then(|| {
        let truth: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("truth.json")).unwrap_or_default(),
        )
        .unwrap_or_default();
        let c = &truth["calibration"];
        let file = serde_json::json!({
            "method": "truth",
            "boresight_deg": c["boresight_deg"],
            "sigma_deg": {"roll": 0.001, "pitch": 0.001, "heading": 0.002},
            "lever_arm_m": c["lever_arm_m"],
            "range_offset_m": c["range_offset_m"],
            "target_measurements": [{"id": "house-1", "kind": "gable_roof", "strips": ["5", "6"],
                "quantity": "ridge_offset_m", "value": 0.004, "height_m": 90.0,
                "cross_track_m": 35.0, "residual_rmse_m": 0.01, "angle_deg": 0.001}]
        });
        let path = dir.join("calibration.json");
        std::fs::write(&path, file.to_string()).unwrap_or_else(|e| panic!("{e}"));
        (
            CalibrationFile::load(&path).unwrap_or_else(|e| panic!("{e}")),
            path,
        )
    });
    ReportRequest {
        sensor,
        sensor_path,
        calibration,
        trajectory_path: dir.join("trajectory.sbet"),
        corrected_trajectory_path: None,
        trajectory_corrections_path: None,
        smrmsg_path: None,
        checkpoints_path: Some(dir.join("checkpoints.csv")),
        targets_path: Some(dir.join("targets.geojson")),
        base_path: Some(crate::test_data("rinex/07590920.05o")),
        tpu_las: false,
        crs: CrsSpec::Auto,
        out_dir: out.to_path_buf(),
        scans: (1..=6)
            .map(|i| dir.join(format!("strip_{i}.lmr")))
            .collect(),
        chunk_pulses: 1 << 19,
        // the roll test looks at every pair's cells
        options: ReportOptions {
            keep_pair_cells: true,
            ..ReportOptions::default()
        },
        inputs: Default::default(),
    }
}

fn flight() -> &'static Flight {
    static FLIGHT: OnceLock<Flight> = OnceLock::new();
    FLIGHT.get_or_init(|| {
        let dir = temp_dir("uav");
        let scenario = scenario();
        simulate(&scenario, 7, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
        let out = dir.join("report");
        let report = run_report(&request(&dir, &out, true), &mut NoProgress)
            .unwrap_or_else(|e| panic!("{e}"));
        Flight {
            dir,
            scenario,
            report,
            out,
        }
    })
}

/// A strip's line in the output CRS: start (E, N) and the unit vector to its right.
fn strip_line(sim: &Simulation, strip: usize) -> ([f64; 2], [f64; 2]) {
    let s = &sim.scenario().flight.strips[strip];
    let (sa, ca) = s.azimuth_deg.to_radians().sin_cos();
    let a = s.start_enu_m;
    let b = [a[0] + s.length_m * sa, a[1] + s.length_m * ca];
    let project = |p: [f64; 2]| {
        let e = sim.frame().to_ecef(Vector3::new(p[0], p[1], s.altitude_m));
        let (x, y, _) = sim
            .crs()
            .project_ecef_general(e)
            .unwrap_or_else(|| panic!("strip {strip} does not project"));
        [x, y]
    };
    let (pa, pb) = (project(a), project(b));
    let len = (pb[0] - pa[0]).hypot(pb[1] - pa[1]);
    let d = [(pb[0] - pa[0]) / len, (pb[1] - pa[1]) / len];
    (pa, [d[1], -d[0]])
}

#[test]
fn a_roll_error_gives_the_interswath_rmsdz_the_geometry_predicts_and_calibration_removes_it() {
    let f = flight();
    let sim = Simulation::new(&f.scenario).unwrap_or_else(|e| panic!("{e}"));
    let before = f
        .report
        .before
        .as_ref()
        .unwrap_or_else(|| panic!("no before"));
    let epsilon_rad = ROLL_ERROR_DEG.to_radians();
    let lines: Vec<_> = (0..6).map(|s| strip_line(&sim, s)).collect();
    // a roll too large by epsilon lowers a point at y to the right of the track by epsilon y
    let dh = |strip: usize, e: f64, n: f64| {
        let (p, r) = lines[strip];
        -epsilon_rad * ((e - p[0]) * r[0] + (n - p[1]) * r[1])
    };
    let (mut sum2_pred, mut sum2_meas, mut count) = (0.0, 0.0, 0usize);
    for pair in &before.interswath.pairs {
        let [a, b] = pair.overlap.strips;
        let (mut p2, mut m2, mut k) = (0.0, 0.0, 0usize);
        for c in pair.overlap.cells.iter().filter(|c| c.smooth) {
            let pred = dh(a, c.easting_m, c.northing_m) - dh(b, c.easting_m, c.northing_m);
            p2 += pred * pred;
            m2 += c.dz_m * c.dz_m;
            k += 1;
        }
        let (pred, meas) = ((p2 / k as f64).sqrt(), (m2 / k as f64).sqrt());
        assert!(
            (meas / pred - 1.0).abs() < 0.10,
            "pair {a}-{b}: RMSDz {meas} m, predicted {pred} m"
        );
        sum2_pred += p2;
        sum2_meas += m2;
        count += k;
    }
    let pred = (sum2_pred / count as f64).sqrt();
    let meas = before.interswath.overall.rms_m;
    assert!((meas - (sum2_meas / count as f64).sqrt()).abs() < 1e-12);
    assert!(
        (meas / pred - 1.0).abs() < 0.10,
        "RMSDz {meas} m, predicted {pred} m"
    );
    eprintln!(
        "interswath RMSDz with a {ROLL_ERROR_DEG} deg roll error: {meas:.4} m, geometry predicts {pred:.4} m"
    );
    assert!(meas > 0.02, "the roll error must show: {meas} m");

    // after the calibration: the noise of two plane heights, sigma sqrt(2 / n) for n points a
    // cell, the vertical noise being the range noise times cos(scan angle) ~ 0.95
    let after = f.report.accuracy.interswath.overall.rms_m;
    let strips = &f.report.flight.strips;
    let cell_m2 = f.report.settings.cell_m.powi(2);
    let mean_density = strips.iter().map(|s| s.density_per_m2).sum::<f64>() / strips.len() as f64;
    let noise = 0.95 * RANGE_NOISE_M * (2.0 / (mean_density * cell_m2)).sqrt();
    eprintln!("interswath RMSDz after calibration: {after:.4} m, noise level {noise:.4} m");
    assert!(
        after > 0.6 * noise && after < 1.4 * noise,
        "after calibration RMSDz {after} m, noise level {noise} m"
    );
    assert!(
        f.report
            .accuracy
            .interswath
            .usgs_lbs
            .iter()
            .all(|v| v.standard.contains("USGS"))
    );
}

#[test]
fn check_points_give_the_rmsez_the_range_noise_predicts() {
    let f = flight();
    let c = f
        .report
        .accuracy
        .checkpoints
        .as_ref()
        .unwrap_or_else(|| panic!("no check points"));
    assert_eq!(c.used, c.check_points);
    // the plane height at its centre carries sigma_z^2 / n; the CSV rounds to the millimetre
    let predicted_ms: f64 = c
        .rows
        .iter()
        .map(|r| (0.95 * RANGE_NOISE_M).powi(2) / f64::from(r.points) + 0.001f64.powi(2) / 12.0)
        .sum::<f64>()
        / c.rows.len() as f64;
    let predicted = predicted_ms.sqrt();
    assert!(
        c.rmse_z_m > 0.6 * predicted && c.rmse_z_m < 1.5 * predicted,
        "RMSEz {} m, predicted {predicted} m",
        c.rmse_z_m
    );
    eprintln!(
        "RMSEz {:.4} m at {} check points, range noise predicts {predicted:.4} m",
        c.rmse_z_m, c.used
    );
    assert!((c.nva_95_m - 1.96 * c.rmse_z_m).abs() < 1e-12);
    assert_eq!(c.asprs_2023.enough_check_points, c.used >= 30);
    // the roll error shows at the check points too
    let b = f
        .report
        .before
        .as_ref()
        .and_then(|b| b.checkpoints.as_ref());
    assert!(b.is_some_and(|b| b.rmse_z_m > c.rmse_z_m));
}

#[test]
fn the_report_files_hold_the_same_numbers_and_every_plot() {
    let f = flight();
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(f.out.join("report.json")).unwrap_or_default(),
    )
    .unwrap_or_else(|e| panic!("report.json: {e}"));
    let rms = json["accuracy"]["interswath"]["overall"]["rms_m"]
        .as_f64()
        .unwrap_or(-1.0);
    assert_eq!(rms, f.report.accuracy.interswath.overall.rms_m);
    assert_eq!(json["flight"]["strips"].as_array().map(Vec::len), Some(6));
    assert_eq!(json["base"]["header"]["marker_name"], "0759");
    assert_eq!(json["base"]["epochs"], 120);
    assert_eq!(json["base"]["coverage"]["covered"], false);
    assert_eq!(
        json["calibration"]["target_measurements"][0]["id"],
        "house-1"
    );
    let html = std::fs::read_to_string(f.out.join("report.html")).unwrap_or_default();
    for p in &f.report.plots {
        assert!(f.out.join(&p.file).exists(), "{} missing", p.file);
    }
    assert_eq!(
        html.matches("data:image/png;base64,").count(),
        f.report.plots.len(),
        "every plot embedded once"
    );
    for bad in [">NaN", ">inf", ">-inf", " NaN "] {
        assert!(!html.contains(bad), "{bad} in the page");
    }
    assert!(html.contains(&format!(
        "{:.1}",
        f.report.accuracy.interswath.overall.rms_m * 100.0
    )));
    // the gable roofs' ridge offsets shrink with the calibration
    let cal = f
        .report
        .calibration
        .as_ref()
        .unwrap_or_else(|| panic!("no evidence"));
    let roofs: Vec<_> = cal
        .targets
        .iter()
        .filter(|t| t.kind == "gable_roof")
        .collect();
    assert!(!roofs.is_empty());
    for t in roofs {
        let (b, a) = (
            t.before.ridge_offset_m.unwrap_or(0.0),
            t.after.ridge_offset_m.unwrap_or(1.0),
        );
        assert!(a.abs() < b.abs().max(0.02), "{}: {b} -> {a}", t.id);
        assert!(t.plot.is_some());
    }
    let _ = &f.dir;
}

#[test]
fn tpu_sigmas_agree_with_a_monte_carlo_run_of_the_simulator_within_10_percent() {
    let mut scenario = Scenario::builtin("uav-120").unwrap_or_else(|e| panic!("{e}"));
    scenario.believed = scenario.truth;
    let sim = Simulation::new(&scenario).unwrap_or_else(|e| panic!("{e}"));
    let sensor = sensor_config(&scenario, &scenario.truth);
    let budget = sensor.error_budget.clone();
    let sigmas = TpuSigmas::from_budget(&budget, None);
    let calibration = Calibration::from(&sensor);
    let records = sim.sbet_chunk(0, sim.sbet_record_count() as usize);
    let samples: Vec<TrajectorySample> = records
        .iter()
        .map(|r| {
            TrajectorySample::from_sbet(
                r.time_s,
                r.lat_rad,
                r.lon_rad,
                r.alt_m,
                r.roll_rad,
                r.pitch_rad,
                r.platform_heading_rad,
                r.wander_rad,
            )
        })
        .collect();
    let trajectory = Trajectory::new(samples).unwrap_or_else(|e| panic!("{e}"));
    let crs = sim.crs();
    // strips 1 (120 m) and 5 (90 m), scan angle bins of 10 deg
    for strip in [0usize, 4] {
        let n_pulses = 60_000;
        let first = sim.strip_pulse_count(strip) / 2 - n_pulses as u64 / 2;
        let (pulses, truth) = sim
            .strip_chunk(strip, first, n_pulses, 11)
            .unwrap_or_else(|e| panic!("{e}"));
        // per bin: MC sum of squared errors (h, v), TPU sum of squared sigmas, count
        let mut bins = [[0.0f64; 5]; 4];
        for (k, (p, t)) in pulses.iter().zip(&truth).enumerate() {
            if !p.has_return() || !t.h_m.is_finite() {
                continue;
            }
            let Ok(pose) = trajectory.pose(p.time_s) else {
                continue;
            };
            let at = WGS84.to_geodetic(Ecef(pose.position_ecef_m));
            let g = ned_to_ecef(at.lat_rad, at.lon_rad);
            let body_to_ned = g.transpose() * pose.body_to_ecef;
            let (sh, sv) = point_sigma_m(
                &body_to_ned,
                &calibration,
                p.range_m,
                f64::from(p.scan_angle_rad),
                f64::from(p.along_angle_rad),
                &sigmas,
            );
            // perturb every input by its budget
            let mut rng = Rng::for_pulse(99, strip, first + k as u64);
            let (r, pi, h) = body_to_ned.euler_angles();
            let perturbed_b2n = Rotation3::from_euler_angles(
                r + rng.normal() * sigmas.roll_rad,
                pi + rng.normal() * sigmas.pitch_rad,
                h + rng.normal() * sigmas.heading_rad,
            );
            let mut pose2 = pose;
            pose2.body_to_ecef = g * perturbed_b2n;
            pose2.position_ecef_m = pose.position_ecef_m
                + g * Vector3::new(
                    rng.normal() * sigmas.north_m,
                    rng.normal() * sigmas.east_m,
                    rng.normal() * sigmas.down_m,
                );
            let mut cal2 = calibration;
            cal2.boresight_roll_rad += rng.normal() * sigmas.boresight_rad[0];
            cal2.boresight_pitch_rad += rng.normal() * sigmas.boresight_rad[1];
            cal2.boresight_heading_rad += rng.normal() * sigmas.boresight_rad[2];
            let geo = Georeferencer::new(&trajectory, cal2, crs);
            let theta = f64::from(p.scan_angle_rad)
                + rng.normal() * sigmas.scan_angle_rad
                + rng.normal() * sigmas.divergence_rad / cal2.scan_angle_scale;
            let psi = f64::from(p.along_angle_rad) + rng.normal() * sigmas.divergence_rad;
            // the range carries the simulator's own noise (range_noise_m = budget.range_m)
            let (x, _) = geo.measurement_to_ecef(&pose2, p.range_m, theta, psi);
            let Some((e, n, hh)) = crs.project_ecef_general(Ecef(x.0)) else {
                continue;
            };
            let (de, dn, dz) = (e - t.easting_m, n - t.northing_m, hh - t.h_m);
            let bin = ((f64::from(p.scan_angle_rad).to_degrees().abs() / 10.0) as usize).min(3);
            let b = &mut bins[bin];
            b[0] += de * de + dn * dn;
            b[1] += dz * dz;
            b[2] += sh * sh;
            b[3] += sv * sv;
            b[4] += 1.0;
        }
        for (k, b) in bins.iter().enumerate() {
            if b[4] < 2000.0 {
                continue;
            }
            let (mc_h, mc_v) = ((b[0] / b[4]).sqrt(), (b[1] / b[4]).sqrt());
            let (tpu_h, tpu_v) = ((b[2] / b[4]).sqrt(), (b[3] / b[4]).sqrt());
            eprintln!(
                "strip {} |scan| {}-{} deg, {} pulses: Monte Carlo h {mc_h:.4} v {mc_v:.4} m, TPU h {tpu_h:.4} v {tpu_v:.4} m",
                strip + 1,
                k * 10,
                k * 10 + 10,
                b[4]
            );
            assert!(
                (mc_h / tpu_h - 1.0).abs() < 0.10 && (mc_v / tpu_v - 1.0).abs() < 0.10,
                "strip {strip}, {}-{} deg ({} points): MC {mc_h:.4}/{mc_v:.4} m, TPU {tpu_h:.4}/{tpu_v:.4} m",
                k * 10,
                k * 10 + 10,
                b[4]
            );
        }
    }
}

#[test]
fn tpu_las_files_carry_the_sigmas_as_extra_bytes() {
    let dir = temp_dir("tiny");
    let scenario = Scenario::builtin("tiny").unwrap_or_else(|e| panic!("{e}"));
    simulate(&scenario, 3, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    let out = dir.join("report");
    let mut req = request(&dir, &out, false);
    req.scans.truncate(2);
    req.tpu_las = true;
    req.base_path = Some(write_base_rinex(&dir, &scenario));
    req.smrmsg_path = Some(dir.join("trajectory.smrmsg"));
    let report = run_report(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
    // the base logged 11:00 to 13:00 GPS time around the flight at 12:00 (week 2300, Wednesday)
    let base = report.base.as_ref().unwrap_or_else(|| panic!("no base QC"));
    assert!(base.header.gzip);
    assert_eq!(
        (base.epochs, base.epochs_expected, base.epochs_missing),
        (240, 241, 1)
    );
    let coverage = base
        .coverage
        .as_ref()
        .unwrap_or_else(|| panic!("no coverage"));
    assert!(coverage.covered, "{coverage:?}");
    assert!(coverage.before_s > 3000.0 && coverage.after_s > 3000.0);
    let baseline = base
        .baseline
        .as_ref()
        .unwrap_or_else(|| panic!("no baseline"));
    assert!(
        baseline.within_limit && baseline.max_m < 500.0,
        "{baseline:?}"
    );
    assert_eq!(report.tpu.sampled_every, 1);
    assert_eq!(report.tpu.las_files.len(), 2);
    let mut reader =
        las::Reader::from_path(&report.tpu.las_files[0]).unwrap_or_else(|e| panic!("{e}"));
    let vlr = reader
        .header()
        .all_vlrs()
        .find(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
        .cloned()
        .unwrap_or_else(|| panic!("no extra bytes VLR"));
    assert_eq!(vlr.data.len(), 2 * 192);
    assert_eq!(&vlr.data[4..22], b"sigma_horizontal_m");
    assert_eq!(vlr.data[2], 9);
    let data = reader.read_points(5000).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(data.record_len(), 38);
    let mut n = 0;
    for rec in data.raw_bytes().chunks_exact(38) {
        let h = f32::from_le_bytes([rec[30], rec[31], rec[32], rec[33]]);
        let v = f32::from_le_bytes([rec[34], rec[35], rec[36], rec[37]]);
        assert!(
            h > 0.005 && h < 0.5 && v > 0.005 && v < 0.5,
            "sigmas {h} {v}"
        );
        n += 1;
    }
    assert_eq!(n, 5000);
    assert_eq!(
        report.flight.points,
        report.flight.strips.iter().map(|s| s.points).sum::<u64>()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A gzipped RINEX 3 base file at the scenario's origin, 11:00 to 13:00 GPS time of the flight's
/// day at 30 s, with the epoch of 12:30 missing.
fn write_base_rinex(dir: &Path, scenario: &Scenario) -> PathBuf {
    use std::io::Write;
    let o = &scenario.origin;
    let xyz = WGS84.to_ecef(lidarmill::geodesy::Geodetic::from_degrees(
        o.lat_deg, o.lon_deg, o.h_m,
    ));
    let line = |content: String, label: &str| format!("{content:<60}{label}\n");
    let mut t = String::new();
    t += &line(
        format!(
            "{:>9}{:11}{:<20}{:<20}",
            "3.04", "", "OBSERVATION DATA", "M"
        ),
        "RINEX VERSION / TYPE",
    );
    t += &line("BASE".into(), "MARKER NAME");
    t += &line(
        format!("{:14.4}{:14.4}{:14.4}", xyz.0.x, xyz.0.y, xyz.0.z),
        "APPROX POSITION XYZ",
    );
    t += &line(
        format!("{:14.4}{:14.4}{:14.4}", 1.5, 0.0, 0.0),
        "ANTENNA: DELTA H/E/N",
    );
    t += &line("G    1 C1C".into(), "SYS / # / OBS TYPES");
    t += &line(format!("{:10.3}", 30.0), "INTERVAL");
    t += &line(
        "  2024     2     7    11     0    0.0000000     GPS".into(),
        "TIME OF FIRST OBS",
    );
    t += &line(String::new(), "END OF HEADER");
    for k in 0..241 {
        if k == 180 {
            continue;
        }
        let s = k * 30;
        t += &format!(
            "> 2024 02 07 {:02} {:02} {:02}.0000000  0  1\nG01  20000000.000\n",
            11 + s / 3600,
            s % 3600 / 60,
            s % 60
        );
    }
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    gz.write_all(t.as_bytes()).unwrap_or_else(|e| panic!("{e}"));
    let path = dir.join("base.24o.gz");
    std::fs::write(&path, gz.finish().unwrap_or_default()).unwrap_or_else(|e| panic!("{e}"));
    path
}

/// Every point of a TPU LAS file: easting, northing, height (m) and the two sigmas (m) of its
/// extra bytes, read from the records' bytes and the header's scales, not through the report.
fn tpu_points(path: &str) -> Vec<([f64; 3], f32, f32)> {
    let mut reader = las::Reader::from_path(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let t = *reader.header().transforms();
    let total = reader.header().number_of_points();
    let data = reader
        .read_points(total)
        .unwrap_or_else(|e| panic!("{path}: {e}"));
    let len = data.record_len();
    assert_eq!(len, 38, "{path}: format 6 with two f32 extra bytes");
    data.raw_bytes()
        .chunks_exact(len)
        .map(|r| {
            let int = |o: usize| i32::from_le_bytes([r[o], r[o + 1], r[o + 2], r[o + 3]]);
            let f = |o: usize| f32::from_le_bytes([r[o], r[o + 1], r[o + 2], r[o + 3]]);
            (
                [
                    f64::from(int(0)) * t.x.scale + t.x.offset,
                    f64::from(int(4)) * t.y.scale + t.y.offset,
                    f64::from(int(8)) * t.z.scale + t.z.offset,
                ],
                f(30),
                f(34),
            )
        })
        .collect()
}

/// The height at `(x, y)` of the least-squares plane `z = a + b dx + c dy` through `points`
/// (normal equations solved by Cramer's rule).
fn plane_height(points: &[[f64; 3]], x: f64, y: f64) -> f64 {
    let (mut n, mut sx, mut sy, mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut sz, mut sxz, mut syz) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy, z) = (p[0] - x, p[1] - y, p[2]);
        n += 1.0;
        sx += dx;
        sy += dy;
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
        sz += z;
        sxz += dx * z;
        syz += dy * z;
    }
    let det3 = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let a = [[n, sx, sy], [sx, sxx, sxy], [sy, sxy, syy]];
    let with_z = [[sz, sx, sy], [sxz, sxx, sxy], [syz, sxy, syy]];
    det3(with_z) / det3(a)
}

#[test]
fn check_point_heights_and_tpu_figures_match_an_independent_computation_from_the_las() {
    let dir = temp_dir("independent");
    let scenario = Scenario::builtin("tiny")
        .unwrap_or_else(|e| panic!("{e}"))
        .with_range_noise(RANGE_NOISE_M);
    simulate(&scenario, 5, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    let out = dir.join("report");
    let mut req = request(&dir, &out, false);
    req.scans.retain(|p| p.exists());
    req.tpu_las = true;
    req.base_path = None;
    let report = run_report(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(report.tpu.sampled_every, 1);
    let points: Vec<([f64; 3], f32, f32)> = report
        .tpu
        .las_files
        .iter()
        .flat_map(|f| tpu_points(f))
        .collect();
    assert_eq!(points.len() as u64, report.tpu.points);
    assert_eq!(points.len() as u64, report.flight.points);

    // TPU: the report's figures from the sigmas every point carries
    let n = points.len() as f64;
    let rms_h = (points.iter().map(|p| f64::from(p.1).powi(2)).sum::<f64>() / n).sqrt();
    let rms_v = (points.iter().map(|p| f64::from(p.2).powi(2)).sum::<f64>() / n).sqrt();
    let max_h = points.iter().map(|p| f64::from(p.1)).fold(0.0, f64::max);
    let max_v = points.iter().map(|p| f64::from(p.2)).fold(0.0, f64::max);
    let t = &report.tpu;
    for (what, ours, theirs) in [
        ("RMS horizontal", rms_h, t.rms_horizontal_m),
        ("RMS vertical", rms_v, t.rms_vertical_m),
        ("largest horizontal", max_h, t.max_horizontal_m),
        ("largest vertical", max_v, t.max_vertical_m),
    ] {
        // the LAS keeps the sigmas as f32
        assert!(
            (ours - theirs).abs() <= 1e-6 * theirs.abs().max(1e-3),
            "TPU {what}: {theirs} m in report.json, {ours} m from the LAS"
        );
    }

    // check points: the plane of the LAS points near each, chosen as the report documents
    let c = report
        .accuracy
        .checkpoints
        .as_ref()
        .unwrap_or_else(|| panic!("no check points"));
    assert!(c.used >= 5, "{} check points used", c.used);
    let mut sum_sq = 0.0;
    let mut used = 0usize;
    for row in &c.rows {
        let near = |r: f64| -> Vec<[f64; 3]> {
            points
                .iter()
                .map(|p| p.0)
                .filter(|p| (p[0] - row.x_m).powi(2) + (p[1] - row.y_m).powi(2) <= r * r)
                .collect()
        };
        let chosen = lidarmill::report::checkpoints::RADII_M
            .iter()
            .map(|&r| (r, near(r)))
            .find(|(_, pts)| {
                pts.len() >= lidarmill::report::checkpoints::MIN_SURFACE_POINTS as usize
            });
        let (Some(dz), Some((radius, pts))) = (row.dz_m, chosen) else {
            assert!(
                row.dz_m.is_none(),
                "{}: a surface the LAS does not hold",
                row.id
            );
            continue;
        };
        assert_eq!(row.radius_m, Some(radius), "{}: the radius", row.id);
        // a point on the circle may fall either side once rounded to the LAS millimetre
        assert!(
            (i64::from(row.points) - pts.len() as i64).abs() <= 2,
            "{}: {} points in the report, {} in the LAS",
            row.id,
            row.points,
            pts.len()
        );
        let ours = plane_height(&pts, row.x_m, row.y_m) - row.z_m;
        assert!(
            (ours - dz).abs() < 0.002,
            "{}: dz {dz} m in the report, {ours} m from the LAS",
            row.id
        );
        sum_sq += ours * ours;
        used += 1;
    }
    assert_eq!(used, c.used);
    let rmse = (sum_sq / used as f64).sqrt();
    assert!(
        (rmse - c.rmse_z_m).abs() < 0.001,
        "RMSEz {} m in the report, {rmse} m from the LAS",
        c.rmse_z_m
    );
    let _ = std::fs::remove_dir_all(&dir);
}
