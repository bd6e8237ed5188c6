//! `lidarmill info`: what a file is and what it holds, for every file lidarmill reads, as one
//! JSON object.
//!
//! The kind is told from the bytes ([`detect_kind`]), never from the name, in this order:
//!
//! | first bytes | kind | format |
//! |---|---|---|
//! | `LASF` | `scan` | `las`, or `laz` when the point format's compression bit (7) is set |
//! | `CSD\0` | `scan` | `csd` |
//! | `LMRAW01\n` | `scan` | `lmr` |
//! | `RIEGL` (the POQ id) | `trajectory_accuracy` | `poq` |
//! | `1F 8B` (gzip) | `gnss_base` | `rinex` (only RINEX is read compressed) |
//! | text ([`is_text`]) starting with `{` | `targets` (a `"features"` key), `sensor` (`"scanner"`), `calibration` (`"method"`) | `geojson`, `json` |
//! | text whose first line ends in `RINEX VERSION / TYPE` or `CRINEX VERS   / TYPE` | `gnss_base` | `rinex` |
//! | text with a `#format="lidarmill-raw"` line or a `time,range_m` column line | `scan` | `csv` |
//! | text whose first line (blank and `#` lines aside) names the columns `id`, `x`, `y`, `z` | `checkpoints` | `csv` |
//! | any other text | `trajectory` | `text` |
//! | binary whose first records are plausible SBET records ([`detect_trajectory_format`]) | `trajectory` | `sbet` |
//! | binary whose first records are plausible SMRMSG records (finite, times increasing, sigmas not negative) | `trajectory_accuracy` | `smrmsg` |
//!
//! The object ([`info`]) is the upload summary of the kind (the same function:
//! [`examine_file`], the module table of [`super::validate`]; for `sensor` and `calibration`
//! the file as parsed and checked) with `file` (the path as given), `kind`, `format`, `bytes`,
//! `first` and `last` (the first and last record: pulse, point, trajectory or accuracy record,
//! RINEX observation epoch, check point, target; null when there is none) and `problems`: the
//! validation error as text (an empty list for a valid file). A file that cannot be read or is
//! of no kind lidarmill reads has `kind` null and its problem.

use std::io::Read;
use std::path::Path;

use serde_json::{Map, Value};

use super::calibration::CalibrationFile;
use super::csd::CSD_SIGNATURE;
use super::lmr::LMR_MAGIC;
use super::sbet::SBET_RECORD_BYTES;
use super::sensor::SensorConfig;
use super::smrmsg::{SMRMSG_FIELD_COUNT, SMRMSG_RECORD_BYTES, SmrmsgRecord};
use super::trajectory_file::{TrajectoryFormat, detect_trajectory_format, is_text};
use super::validate::{FileKind, TARGETS_MAX_BYTES, ValidateOptions, examine_file};
use super::{FormatError, read_full};

/// Bytes of a file looked at to tell its kind.
pub const INFO_HEAD_BYTES: usize = 64 << 10;

/// Records checked for SMRMSG plausibility.
const SMRMSG_PLAUSIBLE_RECORDS: usize = 8;

/// What a file is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InfoKind {
    /// A kind of flight file (an upload kind).
    Flight(FileKind),
    /// A sensor configuration, `sensor.json`.
    Sensor,
    /// A calibration result, `calibration.json`.
    Calibration,
}

impl InfoKind {
    /// The upload kind's name, `sensor` or `calibration`.
    pub fn as_str(self) -> &'static str {
        match self {
            InfoKind::Flight(kind) => kind.as_str(),
            InfoKind::Sensor => "sensor",
            InfoKind::Calibration => "calibration",
        }
    }
}

/// The kind and format of a file from its first bytes `head` (up to [`INFO_HEAD_BYTES`], the
/// whole file when shorter) and its size (the module's table); `None` for an empty file or one
/// of no kind lidarmill reads.
///
/// ```
/// use lidarmill::formats::info::{InfoKind, detect_kind};
/// use lidarmill::formats::validate::FileKind;
/// assert_eq!(detect_kind(b"id,x,y,z\ncp1,1,2,3\n", 19), Some((InfoKind::Flight(FileKind::Checkpoints), "csv")));
/// assert_eq!(detect_kind(b"", 0), None);
/// ```
pub fn detect_kind(head: &[u8], size_bytes: u64) -> Option<(InfoKind, &'static str)> {
    let flight = |kind, format| Some((InfoKind::Flight(kind), format));
    if head.is_empty() {
        return None;
    }
    if head.starts_with(b"LASF") {
        // the point data format byte: bit 7 marks LAZ
        let laz = head.get(104).is_some_and(|b| b & 0x80 != 0);
        return flight(FileKind::Scan, if laz { "laz" } else { "las" });
    }
    if head.starts_with(&CSD_SIGNATURE) {
        return flight(FileKind::Scan, "csd");
    }
    if head.starts_with(LMR_MAGIC) {
        return flight(FileKind::Scan, "lmr");
    }
    if head.starts_with(b"RIEGL") {
        return flight(FileKind::TrajectoryAccuracy, "poq");
    }
    if head.starts_with(&[0x1f, 0x8b]) {
        return flight(FileKind::GnssBase, "rinex");
    }
    if is_text(head) {
        return detect_text(head);
    }
    detect_binary(head, size_bytes)
}

/// A text file's kind (the module's table).
fn detect_text(head: &[u8]) -> Option<(InfoKind, &'static str)> {
    let flight = |kind, format| Some((InfoKind::Flight(kind), format));
    // a character cut by the end of the sample is left out
    let text = match std::str::from_utf8(head) {
        Ok(t) => t,
        Err(e) => std::str::from_utf8(&head[..e.valid_up_to()]).unwrap_or_default(),
    };
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim_start().starts_with('{') {
        return if text.contains("\"features\"") {
            flight(FileKind::Targets, "geojson")
        } else if text.contains("\"scanner\"") {
            Some((InfoKind::Sensor, "json"))
        } else if text.contains("\"method\"") {
            Some((InfoKind::Calibration, "json"))
        } else {
            None
        };
    }
    let first_line = text.lines().next().unwrap_or_default();
    if first_line.contains("RINEX VERSION / TYPE") || first_line.contains("CRINEX VERS   / TYPE") {
        return flight(FileKind::GnssBase, "rinex");
    }
    let lines = || text.lines().map(str::trim).filter(|l| !l.is_empty());
    if lines().any(|l| {
        (l.starts_with("#format=") && l.contains("lidarmill-raw")) || l.starts_with("time,range_m")
    }) {
        return flight(FileKind::Scan, "csv");
    }
    if let Some(columns) = lines().find(|l| !l.starts_with('#')) {
        let names: Vec<String> = columns
            .split(',')
            .map(|c| c.trim().to_ascii_lowercase())
            .collect();
        if ["id", "x", "y", "z"]
            .iter()
            .all(|n| names.iter().any(|c| c == n))
        {
            return flight(FileKind::Checkpoints, "csv");
        }
    }
    flight(FileKind::Trajectory, "text")
}

/// A binary file's kind: plausible SBET records, else plausible SMRMSG records.
fn detect_binary(head: &[u8], size_bytes: u64) -> Option<(InfoKind, &'static str)> {
    let flight = |kind, format| Some((InfoKind::Flight(kind), format));
    let size = size_bytes
        .is_multiple_of(SBET_RECORD_BYTES as u64)
        .then_some(size_bytes);
    if matches!(
        detect_trajectory_format("", head, size, None),
        Ok(TrajectoryFormat::Sbet)
    ) {
        return flight(FileKind::Trajectory, "sbet");
    }
    if plausible_smrmsg(head) {
        return flight(FileKind::TrajectoryAccuracy, "smrmsg");
    }
    // an SBET of the wrong size: its reader names the partial record
    if matches!(
        detect_trajectory_format("", head, None, None),
        Ok(TrajectoryFormat::Sbet)
    ) {
        return flight(FileKind::Trajectory, "sbet");
    }
    None
}

/// Whether the first records (up to 8) read as SMRMSG: every value finite, the sigmas not
/// negative, the times strictly increasing.
fn plausible_smrmsg(head: &[u8]) -> bool {
    let (records, _) = head.as_chunks::<SMRMSG_RECORD_BYTES>();
    if records.is_empty() {
        return false;
    }
    let mut previous_s = f64::NEG_INFINITY;
    for bytes in records.iter().take(SMRMSG_PLAUSIBLE_RECORDS) {
        let v: [f64; SMRMSG_FIELD_COUNT] = SmrmsgRecord::from_le_bytes(bytes).to_array();
        if v.iter().any(|x| !x.is_finite()) || v[1..].iter().any(|&s| s < 0.0) || v[0] <= previous_s
        {
            return false;
        }
        previous_s = v[0];
    }
    true
}

/// The object of the module docs for the file at `path`; `options` say what the files do not
/// (a trajectory text's column map, the CRS of LAS lines without one). Never fails: a problem
/// is in `problems`.
pub fn info(path: &Path, options: &ValidateOptions) -> Value {
    let file = path.display().to_string();
    let mut object = Map::new();
    object.insert("file".into(), file.clone().into());
    let read_head = || -> std::io::Result<(Vec<u8>, u64)> {
        let mut f = std::fs::File::open(path)?;
        let size_bytes = f.metadata()?.len();
        let mut head = vec![0u8; INFO_HEAD_BYTES];
        let n = read_full(&mut f, &mut head)?;
        head.truncate(n);
        Ok((head, size_bytes))
    };
    let (head, size_bytes) = match read_head() {
        Ok(h) => h,
        Err(e) => {
            return finish(object, None, None, Err(format!("{file}: {e}")));
        }
    };
    object.insert("bytes".into(), size_bytes.into());
    let Some((kind, format)) = detect_kind(&head, size_bytes) else {
        let why = if size_bytes == 0 {
            format!("{file}: the file is empty (0 bytes)")
        } else {
            format!(
                "{file}: not a file lidarmill reads: neither a scan (.lmr, CSV, CSD, LAS, LAZ), \
                 a trajectory (SBET, text), an accuracy file (SMRMSG, POQ), RINEX, check \
                 points, targets, sensor.json nor calibration.json"
            )
        };
        return finish(object, None, None, Err(why));
    };
    object.insert("kind".into(), kind.as_str().into());
    object.insert("format".into(), format.into());
    let outcome = match kind {
        InfoKind::Flight(kind) => {
            examine_file(kind, path, &file, options).map(|e| (e.summary, Some([e.first, e.last])))
        }
        InfoKind::Sensor => read_json_file(path, &file).and_then(|text| {
            let config = SensorConfig::from_json_str(&file, &text)?;
            Ok((serde_json::to_value(config).unwrap_or(Value::Null), None))
        }),
        InfoKind::Calibration => read_json_file(path, &file).and_then(|text| {
            let c = CalibrationFile::from_json_str(&file, &text)?;
            Ok((serde_json::to_value(c).unwrap_or(Value::Null), None))
        }),
    };
    match outcome {
        Ok((summary, ends)) => finish(object, Some(summary), ends, Ok(())),
        Err(e) => finish(object, None, None, Err(e.to_string())),
    }
}

/// A JSON file's text, refused over [`TARGETS_MAX_BYTES`] (sensor and calibration files are a
/// few KiB).
fn read_json_file(path: &Path, file: &str) -> Result<String, FormatError> {
    let io = |source| FormatError::Io {
        file: file.to_string(),
        source,
    };
    let mut text = String::new();
    std::fs::File::open(path)
        .map_err(io)?
        .take(TARGETS_MAX_BYTES)
        .read_to_string(&mut text)
        .map_err(|source| FormatError::Io {
            file: file.to_string(),
            source,
        })?;
    Ok(text)
}

/// The object: `file`, `kind`, `format`, `bytes` as given, then the summary's keys, `first`,
/// `last` and `problems`.
fn finish(
    mut object: Map<String, Value>,
    summary: Option<Value>,
    ends: Option<[Value; 2]>,
    problem: Result<(), String>,
) -> Value {
    object.entry("kind").or_insert(Value::Null);
    object.entry("format").or_insert(Value::Null);
    if let Some(Value::Object(summary)) = summary {
        for (k, v) in summary {
            // the summary's kind is the one detected
            if k == "kind" {
                continue;
            }
            object.insert(k, v);
        }
    }
    let [first, last] = ends.unwrap_or([Value::Null, Value::Null]);
    object.insert("first".into(), first);
    object.insert("last".into(), last);
    let problems: Vec<Value> = problem.err().into_iter().map(Value::from).collect();
    object.insert("problems".into(), problems.into());
    Value::Object(object)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{temp_file, test_data};
    use super::*;

    fn info_of(rel: &str) -> Value {
        info(&test_data(rel), &ValidateOptions::default())
    }

    fn problems(v: &Value) -> Vec<String> {
        v["problems"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|p| p.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default()
    }

    #[test]
    fn each_test_file_is_told_by_its_bytes() {
        for (rel, kind, format) in [
            ("las/simple.las", "scan", "las"),
            ("optech/sample.csd", "scan", "csd"),
            ("sbet/2-points.sbet", "trajectory", "sbet"),
            ("sbet/badfile.sbet", "trajectory", "sbet"),
            ("trajtext/pospac_export.txt", "trajectory", "text"),
            (
                "trajtext/sbet_2_points_headerless.txt",
                "trajectory",
                "text",
            ),
            ("smrmsg/smrmsg.smrmsg", "trajectory_accuracy", "smrmsg"),
            ("poq/sbet_mission_1.poq", "trajectory_accuracy", "poq"),
            ("rinex/07590920.05o", "gnss_base", "rinex"),
            ("rinex/sample.crx", "gnss_base", "rinex"),
            ("rinex/demo3.10o", "gnss_base", "rinex"),
        ] {
            let v = info_of(rel);
            assert_eq!(
                (v["kind"].as_str(), v["format"].as_str()),
                (Some(kind), Some(format)),
                "{rel}: {v}"
            );
        }
    }

    #[test]
    fn a_valid_file_has_its_summary_its_ends_and_no_problem() {
        let v = info_of("smrmsg/smrmsg.smrmsg");
        assert_eq!(problems(&v), Vec::<String>::new());
        assert_eq!(v["records"], 21902);
        assert_eq!(v["bytes"], 21902 * 80);
        // the README's first record and last time
        assert_eq!(v["first"]["time_s"], 536258.0);
        let sigma_m = v["first"]["north_sigma_m"].as_f64().unwrap_or_default();
        assert!((sigma_m - 0.0562790).abs() < 5e-8, "{sigma_m}");
        assert_eq!(v["last"]["time_s"], 558159.0);
        assert!(
            v["file"]
                .as_str()
                .is_some_and(|f| f.ends_with("smrmsg.smrmsg"))
        );
    }

    #[test]
    fn a_bad_file_has_the_validation_error_as_its_problem() {
        let v = info_of("sbet/badfile.sbet");
        let p = problems(&v);
        assert_eq!(p.len(), 1);
        assert!(
            p[0].ends_with(
                "badfile.sbet: size 271 bytes is not a multiple of the 136-byte record \
                 (trailing 135 bytes at byte 136)"
            ),
            "{p:?}"
        );
        assert_eq!(
            (v["first"].clone(), v["bytes"].clone()),
            (Value::Null, 271.into())
        );
        // a LAS line without CRS, unless one is given
        let v = info_of("las/simple.las");
        assert!(problems(&v)[0].contains("no CRS record"), "{v}");
        let given = ValidateOptions {
            las_crs: Some(crate::geodesy::crs::EpsgCode(32617)),
            ..ValidateOptions::default()
        };
        let v = info(&test_data("las/simple.las"), &given);
        assert!(problems(&v).is_empty(), "{v}");
        assert_eq!(v["points"], 1065);
        assert!(v["first"]["gps_time_s"].is_number(), "{v}");
    }

    #[test]
    fn json_text_and_csv_files_are_told_apart_by_their_keys_and_columns() {
        let cases: [(&str, &str, Option<&str>); 7] = [
            (
                "cp.csv",
                "# survey\nid,x,y,z\ncp1,1,2,3\n",
                Some("checkpoints"),
            ),
            (
                "strip.csv",
                "#format=\"lidarmill-raw\"\n#version=1\ntime,range_m,scan_angle_rad\n",
                Some("scan"),
            ),
            (
                "t.txt",
                "% a trajectory\n1 2 3 4 5 6 7\n",
                Some("trajectory"),
            ),
            (
                "s.json",
                "{\"name\": \"x\", \"scanner\": {}}",
                Some("sensor"),
            ),
            ("c.json", "{\"method\": \"planes\"}", Some("calibration")),
            (
                "g.geojson",
                "{\"type\": \"FeatureCollection\", \"features\": []}",
                Some("targets"),
            ),
            ("other.json", "{\"a\": 1}", None),
        ];
        for (name, text, kind) in cases {
            let path = temp_file(name, text.as_bytes());
            let v = info(&path, &ValidateOptions::default());
            let _ = std::fs::remove_file(&path);
            assert_eq!(v["kind"].as_str(), kind, "{name}: {v}");
        }
    }

    #[test]
    fn an_empty_a_missing_and_an_unknown_file_are_problems_without_a_kind() {
        for (bytes, expected) in [
            (&b""[..], "the file is empty (0 bytes)"),
            (
                &[0u8, 1, 2, 3, 255, 254, 0, 7][..],
                "not a file lidarmill reads",
            ),
        ] {
            let path = temp_file("unknown.bin", bytes);
            let v = info(&path, &ValidateOptions::default());
            let _ = std::fs::remove_file(&path);
            assert_eq!(v["kind"], Value::Null, "{v}");
            assert!(problems(&v)[0].contains(expected), "{v}");
        }
        let v = info(Path::new("/nonexistent/x.las"), &ValidateOptions::default());
        assert!(problems(&v)[0].starts_with("/nonexistent/x.las: "), "{v}");
    }

    #[test]
    fn a_sensor_json_is_shown_as_parsed_and_a_bad_one_names_its_field() {
        let good = r#"{"name": "s", "lever_arm_m": [0, 0, 0],
            "boresight_deg": {"roll": 0.5, "pitch": 0, "heading": 0}, "range_offset_m": 0,
            "scanner": {"pattern": "line", "fov_deg": 60, "pulse_rate_hz": 1e5, "scan_rate_hz": 50}}"#;
        let path = temp_file("sensor.json", good.as_bytes());
        let v = info(&path, &ValidateOptions::default());
        let _ = std::fs::remove_file(&path);
        assert!(problems(&v).is_empty(), "{v}");
        assert_eq!(v["boresight_deg"]["roll"], 0.5);
        assert_eq!(v["first"], Value::Null);
        let path = temp_file("sensor.json", good.replace("60", "190").as_bytes());
        let v = info(&path, &ValidateOptions::default());
        let _ = std::fs::remove_file(&path);
        assert!(
            problems(&v)[0].ends_with("scanner.fov_deg: 190 is outside (0, 180)"),
            "{v}"
        );
    }
}
