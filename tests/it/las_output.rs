//! LAS/LAZ files read back with the `las` crate: the header fields and point fields of
//! FORMATS.md section 7.

use crate::{simulate_into, temp_dir};
use lidarmill::formats::las::LasFlavor;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::geodesy::crs::{Crs, CrsSpec, EpsgCode};
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::georef::{GeorefReport, GeorefRequest, OutputFormat, run_georef};
use lidarmill::pipeline::simulate::read_truth;
use std::path::{Path, PathBuf};

fn georef(
    input: &Path,
    out: &Path,
    format: OutputFormat,
    flavor: LasFlavor,
    crs: CrsSpec,
    chunk_pulses: usize,
) -> GeorefReport {
    let sensor = SensorConfig::load(&input.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let req = GeorefRequest {
        sensor,
        calibration: None,
        trajectory_path: input.join("trajectory.sbet"),
        corrected_trajectory_path: None,
        crs,
        format,
        flavor,
        out_dir: out.to_path_buf(),
        scans: vec![input.join("strip_1.lmr"), input.join("strip_2.lmr")],
        chunk_pulses,
        inputs: Default::default(),
    };
    run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"))
}

fn read_points(path: &str) -> (las::Header, Vec<las::Point>) {
    let mut reader = las::Reader::from_path(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let header = reader.header().clone();
    let data = reader.read_all().unwrap_or_else(|e| panic!("{path}: {e}"));
    let points: Vec<las::Point> = data
        .points()
        .map(|p| p.unwrap_or_else(|e| panic!("{e}")))
        .collect();
    (header, points)
}

#[test]
fn las_1_4_has_format_6_millimetre_scale_adjusted_gps_time_and_the_crs_as_wkt() {
    let dir = temp_dir("las14");
    let input = dir.join("input");
    simulate_into("tiny", None, 1, &input);
    let report = georef(
        &input,
        &dir.join("out"),
        OutputFormat::Las,
        LasFlavor::Las14Format6,
        CrsSpec::Auto,
        20_000,
    );
    let strip = &report.strips[0];
    let (header, points) = read_points(&strip.output);
    assert_eq!(header.version(), las::Version::new(1, 4));
    assert_eq!(header.point_format().to_u8().unwrap_or(255), 6);
    assert_eq!(header.transforms().x.scale, 0.001);
    assert_eq!(header.transforms().z.scale, 0.001);
    assert_eq!(header.gps_time_type(), las::GpsTimeType::Standard);
    assert!(header.has_wkt_crs());
    let crs = Crs::from_epsg(EpsgCode(32650))
        .map(|c| c.wkt().to_string())
        .unwrap_or_default();
    let wkt = String::from_utf8_lossy(header.get_wkt_crs_bytes().unwrap_or_default()).to_string();
    assert_eq!(
        report.crs, "EPSG:32650",
        "tiny flies at 30.5 N 114.3 E: UTM 50N"
    );
    assert_eq!(wkt.trim_end_matches('\0'), crs);
    assert_eq!(header.number_of_points(), strip.points_written);
    assert_eq!(points.len() as u64, strip.points_written);
    assert_eq!(header.system_identifier(), "lidarmill");

    // the points: strip number, returns, GPS time, scan geometry
    let (truth_header, truth) =
        read_truth(&input.join("truth_1.bin")).unwrap_or_else(|e| panic!("{e}"));
    let week = truth_header.gps_week.unwrap_or_else(|| panic!("no week")) as f64;
    let first_adjusted = truth[0].time_s + week * 604_800.0 - 1e9;
    assert!((points[0].gps_time.unwrap_or(f64::NAN) - first_adjusted).abs() < 1e-6);
    assert!(
        points
            .iter()
            .all(|p| p.point_source_id == 1 && p.return_number == 1 && p.number_of_returns == 1)
    );
    assert!(
        points.iter().all(|p| p.scan_angle.abs() < 35.0),
        "FOV 60 deg plus a little roll"
    );
    let left_to_right = points
        .iter()
        .filter(|p| p.scan_direction == las::point::ScanDirection::LeftToRight)
        .count();
    assert!(
        left_to_right > points.len() / 3 && left_to_right < 2 * points.len() / 3,
        "both scan directions"
    );
    let edges = points.iter().filter(|p| p.is_edge_of_flight_line).count();
    assert!(
        edges > 10 && edges < points.len() / 20,
        "{edges} edge points"
    );
    // header bounds contain every point
    let b = header.bounds();
    assert!(
        points
            .iter()
            .all(|p| p.x >= b.min.x && p.x <= b.max.x && p.z >= b.min.z && p.z <= b.max.z)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn laz_holds_the_same_points_as_las_and_chunk_size_changes_nothing() {
    let dir = temp_dir("laz");
    let input = dir.join("input");
    simulate_into("tiny", None, 2, &input);
    let las_report = georef(
        &input,
        &dir.join("las"),
        OutputFormat::Las,
        LasFlavor::Las14Format6,
        CrsSpec::Auto,
        1 << 20,
    );
    let laz_report = georef(
        &input,
        &dir.join("laz"),
        OutputFormat::Laz,
        LasFlavor::Las14Format6,
        CrsSpec::Auto,
        997,
    );
    assert!(laz_report.strips[0].output.ends_with(".laz"));
    let las_size = std::fs::metadata(&las_report.strips[0].output)
        .map(|m| m.len())
        .unwrap_or(0);
    let laz_size = std::fs::metadata(&laz_report.strips[0].output)
        .map(|m| m.len())
        .unwrap_or(0);
    assert!(
        laz_size > 0 && laz_size < las_size / 2,
        "LAZ {laz_size} bytes vs LAS {las_size}"
    );
    let (_, a) = read_points(&las_report.strips[0].output);
    let (h, b) = read_points(&laz_report.strips[0].output);
    assert!(h.point_format().is_compressed);
    assert_eq!(a.len(), b.len());
    for (p, q) in a.iter().zip(&b) {
        assert_eq!(
            (p.x, p.y, p.z, p.gps_time, p.intensity),
            (q.x, q.y, q.z, q.gps_time, q.intensity)
        );
    }
    // the edge flag of a chunk's last pulse needs the next chunk: at most one per chunk differs
    let differing = a
        .iter()
        .zip(&b)
        .filter(|(p, q)| p.is_edge_of_flight_line != q.is_edge_of_flight_line)
        .count();
    assert!(
        differing <= a.len() / 997 + 1,
        "{differing} edge flags differ"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn las_1_2_format_1_names_the_crs_by_geotiff_keys_and_gauss_kruger_output_works() {
    let dir = temp_dir("las12");
    let input = dir.join("input");
    simulate_into("tiny", None, 3, &input);
    // CGCS2000 / 3-degree Gauss-Kruger CM 114E: tiny flies at 114.3 E
    let report = georef(
        &input,
        &dir.join("out"),
        OutputFormat::Las,
        LasFlavor::Las12Format1,
        CrsSpec::Epsg(EpsgCode(4547)),
        50_000,
    );
    let (header, points) = read_points(&report.strips[1].output);
    assert_eq!(header.version(), las::Version::new(1, 2));
    assert_eq!(header.point_format().to_u8().unwrap_or(255), 1);
    let keys = header
        .vlrs()
        .iter()
        .find(|v| v.user_id == "LASF_Projection" && v.record_id == 34735)
        .unwrap_or_else(|| panic!("no GeoKeyDirectory"));
    let words: Vec<u16> = keys
        .data
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    let projected = words
        .chunks_exact(4)
        .skip(1)
        .find(|k| k[0] == 3072)
        .map(|k| k[3]);
    assert_eq!(projected, Some(4547));
    assert_eq!(report.crs, "EPSG:4547");
    // Gauss-Kruger CM 114E: false easting 500 km, the flight 0.3 deg east of the CM
    assert!(
        points.iter().all(|p| p.x > 520_000.0 && p.x < 540_000.0),
        "{}",
        points[0].x
    );
    assert!(
        points
            .iter()
            .all(|p| p.point_source_id == 2 && p.gps_time.is_some())
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_output_crs_that_needs_a_datum_shift_is_refused_before_anything_is_written() {
    let dir = temp_dir("datum");
    let input = dir.join("input");
    simulate_into("tiny", None, 4, &input);
    let sensor = SensorConfig::load(&input.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let out: PathBuf = dir.join("out");
    let req = GeorefRequest {
        sensor,
        calibration: None,
        trajectory_path: input.join("trajectory.sbet"),
        corrected_trajectory_path: None,
        crs: CrsSpec::Epsg(EpsgCode(2436)), // Beijing 1954 GK: Krassowsky ellipsoid + towgs84
        format: OutputFormat::Las,
        flavor: LasFlavor::Las14Format6,
        out_dir: out.clone(),
        scans: vec![input.join("strip_1.lmr")],
        chunk_pulses: 10_000,
        inputs: Default::default(),
    };
    let err = run_georef(&req, &mut NoProgress)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(err.contains("EPSG:2436") && err.contains("datum"), "{err}");
    assert!(!out.join("1.las").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn two_inputs_with_the_same_strip_id_do_not_overwrite_each_others_output() {
    let dir = temp_dir("same-strip");
    let input = dir.join("input");
    simulate_into("tiny", None, 6, &input);
    let copy = dir.join("again.lmr");
    std::fs::copy(input.join("strip_1.lmr"), &copy).unwrap_or_else(|e| panic!("{e}"));
    let sensor = SensorConfig::load(&input.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let req = GeorefRequest {
        sensor,
        calibration: None,
        trajectory_path: input.join("trajectory.sbet"),
        corrected_trajectory_path: None,
        crs: CrsSpec::Auto,
        format: OutputFormat::Las,
        flavor: LasFlavor::Las14Format6,
        out_dir: dir.join("out"),
        scans: vec![input.join("strip_1.lmr"), copy],
        chunk_pulses: 50_000,
        inputs: Default::default(),
    };
    let report = run_georef(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
    assert_ne!(report.strips[0].output, report.strips[1].output);
    for s in &report.strips {
        let (header, _) = read_points(&s.output);
        assert_eq!(header.number_of_points(), s.points_written);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
