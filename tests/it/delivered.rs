//! Delivered LAS/LAZ flight lines as input: lines made by georeferencing with the operator's
//! (wrong) calibration, as a vendor's software delivers them, then calibrated, re-georeferenced
//! and checked against the simulator's truth.

use lidarmill::calib::Unknown;
use lidarmill::formats::calibration::CalibrationFile;
use lidarmill::formats::las::LasFlavor;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::geodesy::crs::CrsSpec;
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::calibrate::{
    CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate,
};
use lidarmill::pipeline::compare::{ErrorAccumulator, ErrorStats, compare_las_with_truth};
use lidarmill::pipeline::georef::{
    DEFAULT_CHUNK_PULSES, GeorefReport, GeorefRequest, OutputFormat, run_georef,
};
use lidarmill::pipeline::scans::ScanOptions;
use std::path::{Path, PathBuf};

/// A simulated flight and its delivered lines, removed when dropped.
struct Delivered {
    dir: PathBuf,
    strips: usize,
    sensor: SensorConfig,
    truth: SensorConfig,
}

impl Drop for Delivered {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn georef_request(
    sensor: &SensorConfig,
    calibration: Option<CalibrationFile>,
    trajectory: PathBuf,
    format: OutputFormat,
    out_dir: PathBuf,
    scans: Vec<PathBuf>,
) -> GeorefRequest {
    GeorefRequest {
        sensor: sensor.clone(),
        calibration,
        trajectory_path: trajectory,
        corrected_trajectory_path: None,
        crs: CrsSpec::Auto,
        format,
        flavor: LasFlavor::Las14Format6,
        out_dir,
        scans,
        chunk_pulses: DEFAULT_CHUNK_PULSES,
        inputs: ScanOptions::default(),
    }
}

/// Simulates `scenario` and georeferences its strips with sensor.json's calibration into
/// `delivered/` (LAS, or LAZ).
fn deliver(name: &str, scenario: &str, seed: u64, format: OutputFormat) -> Delivered {
    let dir = crate::temp_dir(&format!("delivered-{name}"));
    let summary = crate::simulate_into(scenario, None, seed, &dir);
    let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let truth_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).unwrap_or_default())
            .unwrap_or(serde_json::Value::Null);
    let truth: SensorConfig =
        serde_json::from_value(truth_json["calibration"].clone()).unwrap_or_else(|e| panic!("{e}"));
    let strips = summary.strips.len();
    let scans = (1..=strips)
        .map(|i| dir.join(format!("strip_{i}.lmr")))
        .collect();
    let req = georef_request(
        &sensor,
        None,
        dir.join("trajectory.sbet"),
        format,
        dir.join("delivered"),
        scans,
    );
    run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
    Delivered {
        dir,
        strips,
        sensor,
        truth,
    }
}

impl Delivered {
    fn lines(&self, ext: &str) -> Vec<PathBuf> {
        (1..=self.strips)
            .map(|i| self.dir.join("delivered").join(format!("{i}.{ext}")))
            .collect()
    }

    fn regeoref(
        &self,
        calibration: Option<CalibrationFile>,
        format: OutputFormat,
        out: &str,
        ext: &str,
    ) -> GeorefReport {
        let req = georef_request(
            &self.sensor,
            calibration,
            self.dir.join("trajectory.sbet"),
            format,
            self.dir.join(out),
            self.lines(ext),
        );
        run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"))
    }

    fn against_truth(&self, report: &GeorefReport, time_offset_s: f64) -> ErrorStats {
        let mut acc = ErrorAccumulator::default();
        for (i, s) in report.strips.iter().enumerate() {
            acc.merge(
                &compare_las_with_truth(
                    Path::new(&s.output),
                    &self.dir.join(format!("truth_{}.bin", i + 1)),
                    time_offset_s,
                )
                .unwrap_or_else(|e| panic!("{e}")),
            );
        }
        acc.stats()
    }

    fn calibrate(&self, ext: &str) -> CalibrationFile {
        let req = CalibrateRequest {
            sensor: self.sensor.clone(),
            trajectory_path: self.dir.join("trajectory.sbet"),
            targets_path: None,
            method: Method::Planes,
            unknowns: Unknown::BORESIGHT.to_vec(),
            scans: self.lines(ext),
            max_measurements: DEFAULT_MAX_MEASUREMENTS,
            adjustment: Default::default(),
            inputs: ScanOptions::default(),
        };
        run_calibrate(&req, &mut NoProgress, &mut |r| eprintln!("{r}"))
            .unwrap_or_else(|e| panic!("{e}"))
            .file
    }
}

/// Every record of two LAS files, decoded by the `las` crate.
fn points(path: &Path) -> Vec<las::Point> {
    use las::Reader;
    let mut r = Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    r.read_all()
        .unwrap_or_else(|e| panic!("{e}"))
        .points()
        .map(|p| p.unwrap_or_else(|e| panic!("{e}")))
        .collect()
}

fn calibrate_and_check(scenario: &str, seed: u64) {
    let flight = deliver(scenario, scenario, seed, OutputFormat::Las);
    let estimate = flight.calibrate("las");
    let err = [
        estimate.boresight_deg.roll - flight.truth.boresight_deg.roll,
        estimate.boresight_deg.pitch - flight.truth.boresight_deg.pitch,
        estimate.boresight_deg.heading - flight.truth.boresight_deg.heading,
    ];
    eprintln!(
        "{scenario} from delivered LAS: {:?} errors {err:?} deg",
        estimate.boresight_deg
    );
    for e in err {
        assert!(e.abs() < 0.002, "{err:?}");
    }
    let before = flight.against_truth(
        &flight.regeoref(None, OutputFormat::Las, "same", "las"),
        0.0,
    );
    let report = flight.regeoref(Some(estimate), OutputFormat::Las, "calibrated", "las");
    let after = flight.against_truth(&report, 0.0);
    eprintln!("before {before:?}\nafter {after:?}");
    assert_eq!(after.unmatched_points, 0);
    assert!(after.matched > 0 && after.matched == before.matched);
    // within the range noise of the truth (the scenarios' 1-2 cm), far from where they were
    assert!(
        after.rmse_horizontal_m < 0.05 && after.rmse_h_m < 0.03,
        "{after:?}"
    );
    let rms_3d_m = |s: &ErrorStats| (s.rmse_horizontal_m.powi(2) + s.rmse_h_m.powi(2)).sqrt();
    assert!(
        rms_3d_m(&before) > 5.0 * rms_3d_m(&after),
        "{before:?} {after:?}"
    );
    // every attribute but the coordinates and the scan angle kept
    for (i, s) in report.strips.iter().enumerate() {
        let input = points(&flight.lines("las")[i]);
        let output = points(Path::new(&s.output));
        assert_eq!(input.len(), output.len());
        for (a, b) in input.iter().zip(&output) {
            let strip = |p: &las::Point| {
                let mut p = p.clone();
                (p.x, p.y, p.z, p.scan_angle) = (0.0, 0.0, 0.0, 0.0);
                p
            };
            assert_eq!(strip(a), strip(b));
        }
    }
}

#[test]
fn mars_3000_delivered_as_las_calibrates_within_0_002_deg_and_lands_on_the_truth() {
    calibrate_and_check("mars-3000", 7);
}

#[test]
fn uav_120_delivered_as_las_calibrates_within_0_002_deg_and_lands_on_the_truth() {
    calibrate_and_check("uav-120", 3);
}

#[test]
fn lines_re_georeferenced_with_their_own_calibration_are_unchanged_las_and_laz_alike() {
    let flight = deliver("roundtrip", "tiny", 5, OutputFormat::Las);
    let original: Vec<Vec<las::Point>> = flight.lines("las").iter().map(|p| points(p)).collect();
    // LAS in, LAZ out; then that LAZ in, LAS out
    let laz = flight.regeoref(None, OutputFormat::Laz, "as-laz", "las");
    for (i, s) in laz.strips.iter().enumerate() {
        assert!(
            s.output.ends_with(&format!("{}.laz", i + 1)),
            "{}",
            s.output
        );
        let back = points(Path::new(&s.output));
        assert_eq!(back.len(), original[i].len());
        for (a, b) in original[i].iter().zip(&back) {
            // within one LAS unit (1 mm)
            assert!(
                (a.x - b.x).abs() <= 0.0011 && (a.y - b.y).abs() <= 0.0011,
                "{a:?} {b:?}"
            );
            assert!((a.z - b.z).abs() <= 0.0011, "{a:?} {b:?}");
            assert_eq!(
                (a.gps_time, a.intensity, a.return_number, a.point_source_id),
                (b.gps_time, b.intensity, b.return_number, b.point_source_id)
            );
        }
    }
    let req = georef_request(
        &flight.sensor,
        None,
        flight.dir.join("trajectory.sbet"),
        OutputFormat::Las,
        flight.dir.join("from-laz"),
        laz.strips
            .iter()
            .map(|s| PathBuf::from(&s.output))
            .collect(),
    );
    let las = run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
    for (i, s) in las.strips.iter().enumerate() {
        let back = points(Path::new(&s.output));
        for (a, b) in original[i].iter().zip(&back) {
            assert!((a.x - b.x).abs() <= 0.0011 && (a.z - b.z).abs() <= 0.0011);
        }
    }
}

#[test]
fn a_line_whose_times_miss_the_trajectory_is_refused_naming_both_time_bases() {
    let flight = deliver("wrong-week", "tiny", 5, OutputFormat::Las);
    let mut req = georef_request(
        &flight.sensor,
        None,
        flight.dir.join("trajectory.sbet"),
        OutputFormat::Las,
        flight.dir.join("out"),
        flight.lines("las"),
    );
    // adjusted standard GPS time counted from the wrong week
    req.inputs.gps_week = Some(1000);
    let message = run_georef(&req, &mut NoProgress)
        .map(|_| ())
        .map_err(|e| e.to_string())
        .err()
        .unwrap_or_default();
    eprintln!("{message}");
    assert!(message.contains("1.las"), "{message}");
    assert!(
        message.contains("adjusted standard GPS time") && message.contains("of GPS week 1000"),
        "{message}"
    );
    assert!(message.contains("trajectory.sbet"), "{message}");
}

/// The vendor-like lines of `simulate --las` (LAS 1.4 point format 8 with WKT and adjusted
/// time; LAS 1.2 point format 3 with user-defined GeoTIFF keys and week seconds) come back
/// unchanged through their own calibration, every attribute, VLR and EVLR kept.
#[test]
fn vendor_lines_of_both_flavours_round_trip_with_every_attribute_and_record_kept() {
    use lidarmill::pipeline::vendor_las::{VendorLasOptions, write_vendor_las};
    let dir = crate::temp_dir("delivered-vendor");
    crate::simulate_into("tiny", None, 5, &dir);
    let summary = write_vendor_las(&dir, &VendorLasOptions::default(), &mut NoProgress)
        .unwrap_or_else(|e| panic!("{e}"));
    let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    for (flavour, files) in [
        (
            "las14",
            summary
                .lines
                .iter()
                .map(|l| l.las14_file.clone())
                .collect::<Vec<_>>(),
        ),
        (
            "las12",
            summary.lines.iter().map(|l| l.las12_file.clone()).collect(),
        ),
    ] {
        let out = dir.join(format!("re-{flavour}"));
        let req = georef_request(
            &sensor,
            None,
            dir.join("trajectory.sbet"),
            OutputFormat::Laz,
            out.clone(),
            files.clone(),
        );
        let report = run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
        for (input, s) in files.iter().zip(&report.strips) {
            let name = input.file_stem().map(|n| n.to_string_lossy().into_owned());
            assert_eq!(
                Path::new(&s.output)
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned()),
                name.map(|n| format!("{n}.laz")),
                "the output keeps the input's name"
            );
            let a = las::Reader::from_path(input).unwrap_or_else(|e| panic!("{e}"));
            let b = las::Reader::from_path(&s.output).unwrap_or_else(|e| panic!("{e}"));
            let (ha, hb) = (a.header(), b.header());
            assert_eq!(ha.version(), hb.version(), "{flavour}");
            assert_eq!(
                ha.point_format().to_u8().ok(),
                hb.point_format().to_u8().ok()
            );
            assert_eq!(ha.gps_time_type(), hb.gps_time_type());
            let records = |h: &las::Header| -> Vec<(String, u16, Vec<u8>)> {
                h.all_vlrs()
                    .filter(|v| !v.user_id.eq_ignore_ascii_case("laszip encoded"))
                    .map(|v| (v.user_id.clone(), v.record_id, v.data.clone()))
                    .collect()
            };
            assert_eq!(records(ha), records(hb), "{flavour}: VLRs and EVLRs kept");
            let (pa, pb) = (points(input), points(Path::new(&s.output)));
            assert_eq!(pa.len(), pb.len());
            for (p, q) in pa.iter().zip(&pb) {
                assert!(
                    (p.x - q.x).abs() <= 0.0011
                        && (p.y - q.y).abs() <= 0.0011
                        && (p.z - q.z).abs() <= 0.0011,
                    "{flavour}: {p:?} {q:?}"
                );
                let mut q = q.clone();
                (q.x, q.y, q.z) = (p.x, p.y, p.z);
                assert_eq!(*p, q, "{flavour}: every attribute kept");
            }
        }
    }
}

#[test]
fn the_pulses_behind_a_delivered_line_are_the_ones_the_scanner_measured() {
    use lidarmill::formats::lmr::read_lmr;
    use lidarmill::pipeline::scans::{PulsesRequest, run_pulses};
    let flight = deliver("pulses", "tiny", 5, OutputFormat::Laz);
    let req = PulsesRequest {
        sensor: flight.sensor.clone(),
        trajectory_path: flight.dir.join("trajectory.sbet"),
        inputs: ScanOptions::default(),
        csv: false,
        out_dir: flight.dir.join("pulses"),
        scans: flight.lines("laz"),
    };
    let written = run_pulses(&req).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(written.len(), flight.strips);
    for (i, w) in written.iter().enumerate() {
        let (_, measured) = read_lmr(&flight.dir.join(format!("strip_{}.lmr", i + 1)))
            .unwrap_or_else(|e| panic!("{e}"));
        let (header, recovered) = read_lmr(Path::new(&w.output)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(header.strip, format!("{}", i + 1));
        let measured: Vec<_> = measured.into_iter().filter(|p| p.has_return()).collect();
        assert_eq!(measured.len(), recovered.len());
        let mut worst = [0.0f64; 3];
        for (a, b) in measured.iter().zip(&recovered) {
            worst[0] = worst[0].max((a.time_s - b.time_s).abs());
            worst[1] = worst[1].max((a.range_m - b.range_m).abs());
            // the angle the LAS millimetre allows at this range (plus the f32 of the pulse)
            let allowed_rad = 1e-3 / a.range_m + 1e-7;
            let d = f64::from(a.scan_angle_rad - b.scan_angle_rad).abs();
            assert!(d < allowed_rad, "{d} rad at {} m", a.range_m);
            worst[2] = worst[2].max(d);
            assert_eq!(
                (a.intensity, a.return_number, a.number_of_returns),
                (b.intensity, b.return_number, b.number_of_returns)
            );
        }
        eprintln!("strip {}: worst time, range, scan angle {worst:?}", i + 1);
        // the LAS millimetre: under 1 mm of range
        assert!(worst[0] < 1e-6 && worst[1] < 1e-3, "{worst:?}");
    }
}
