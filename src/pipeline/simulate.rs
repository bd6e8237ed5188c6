//! `lidarmill simulate`: writes a simulated flight ([`crate::sim`]) as the files a survey
//! company would upload, plus the truth to test against.
//!
//! # Files written into the output folder
//!
//! | file | content |
//! |---|---|
//! | `trajectory.sbet` | 200 Hz SBET records over the whole flight (FORMATS.md section 3) |
//! | `trajectory.smrmsg` | 1 Hz SMRMSG accuracy records |
//! | `strip_<n>.lmr` | raw pulses of strip `n` (1-based, flying order); header `strip` = `"<n>"`, `time_system` = `gps_sow`, `gps_week` and `sensor` from the scenario |
//! | `sensor.json` | what the operator believes: the scenario's `believed` calibration, the scanner, an error budget from the scenario's noise and trajectory accuracy |
//! | `truth.json` | the true calibration as a `sensor.json`-shaped object under `calibration`, `crs_epsg`, the strips (time windows, direction, altitude, pulse counts), the scene objects with their true key points, the recorded trajectory's errors per strip when the scenario has them (`trajectory_errors`: each strip's resolved offsets, drifts and oscillation, `t_mid_s`, `span_end_s`; the SBET is the truth plus these, `sim::drift`), the seed and the whole scenario |
//! | `truth_<n>.bin` | the true point of every pulse of strip `n`, in file order (below) |
//! | `targets.geojson` | RFC 7946 FeatureCollection of Polygon features (lon/lat WGS84), properties `id`, `kind` (`gable_roof`, `flat_surface`, `pyramid`), `height_m`, `azimuth_deg`, `length_m`, `width_m`, `margin_m` |
//! | `checkpoints.csv` | `id,x,y,z`: check points on open ground in the output CRS, ellipsoidal heights, millimetres |
//! | `scenario.json` | the scenario as run |
//! | `las14/line_<n>.las` | with `--las` only ([`crate::pipeline::vendor_las`]): strip `n` georeferenced with `sensor.json`, as a vendor delivers it: LAS 1.4 point format 8 (RGB, NIR, a `pulse_index` extra bytes field), WKT CRS, adjusted standard GPS time, a vendor VLR and EVLR |
//! | `las12/line_<n>.las` | with `--las` only: the same points as LAS 1.2 point format 3 (RGB), GPS seconds of the week, the CRS as user-defined GeoTIFF keys |
//!
//! Every file is written to `<name>.partial` and renamed when complete. Strips are generated
//! and written chunk by chunk ([`CHUNK_PULSES`] pulses), so memory does not grow with the
//! flight.
//!
//! # Truth file (`truth_<n>.bin`), little-endian
//!
//! | bytes | content |
//! |---|---|
//! | 0..8 | magic `LMTRUTH1` (ASCII) |
//! | 8..12 | `u32` length `L` of the JSON header |
//! | 12..12+L | UTF-8 JSON object: `strip` (string, as in the `.lmr` header), `crs_epsg` (integer), `count` (integer, records that follow), `time_system` (`"gps_sow"`), `gps_week` (integer) |
//! | 12+L.. | `count` records of 32 bytes: `f64` `time_s` (the pulse's time as in the `.lmr` file), `f64` `easting_m`, `f64` `northing_m`, `f64` `h_m` (ellipsoidal, on the CRS's ellipsoid); NaN coordinates for a pulse without return |
//!
//! Record `i` belongs to pulse `i` of `strip_<n>.lmr`. [`read_truth`] reads one back; its errors
//! name the file and the byte offset.

use crate::formats::FormatError;
use crate::formats::lmr::{LmrHeader, LmrWriter, TimeSystem};
use crate::formats::sbet::SbetWriter;
use crate::formats::sensor::{BoresightDeg, ErrorBudget, ScanPattern, ScannerConfig, SensorConfig};
use crate::formats::smrmsg::SmrmsgWriter;
use crate::geodesy::LocalEnu;
use crate::geodesy::crs::Crs;
use crate::sim::scene::SceneObject;
use crate::sim::{CalibrationSpec, Scenario, ScenarioError, SimModelError, Simulation, TruthPoint};
use nalgebra::Vector3;
use serde::Serialize;
use serde_json::{Map, Value, json};
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// Magic of a truth file.
pub const TRUTH_MAGIC: &[u8; 8] = b"LMTRUTH1";
/// Bytes per truth record.
pub const TRUTH_RECORD_BYTES: usize = 32;
/// Pulses generated and written per chunk.
pub const CHUNK_PULSES: usize = 1 << 20;
/// SBET records per write.
const SBET_CHUNK_RECORDS: usize = 1 << 16;
/// Largest truth header accepted (bytes).
const MAX_TRUTH_HEADER_BYTES: u32 = 1 << 20;

/// Why a simulation could not be written or a truth file not read.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("{file}: {source}")]
    Io {
        file: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Model(#[from] SimModelError),
    /// A malformed truth file.
    #[error("{file}: byte {offset_bytes}: {message}")]
    Truth {
        file: String,
        offset_bytes: u64,
        message: String,
    },
}

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> SimError + '_ {
    move |source| SimError::Io {
        file: path.display().to_string(),
        source,
    }
}

/// What was written for one strip.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StripSummary {
    /// 1-based, as in the file names and the `.lmr` header.
    pub number: usize,
    pub lmr_file: String,
    pub truth_file: String,
    pub pulses: u64,
    pub returns: u64,
    /// First and last pulse time as written (GPS seconds of week).
    pub first_time_s: f64,
    pub last_time_s: f64,
}

/// What [`simulate`] wrote.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimSummary {
    pub out_dir: PathBuf,
    pub scenario: String,
    pub seed: u64,
    pub crs_epsg: u16,
    pub sbet_records: u64,
    pub smrmsg_records: u64,
    pub strips: Vec<StripSummary>,
    pub total_pulses: u64,
    pub targets: usize,
    pub check_points: usize,
}

/// The header of a truth file.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TruthHeader {
    pub strip: String,
    pub crs_epsg: u16,
    pub count: u64,
    pub gps_week: Option<u32>,
}

/// A file written under a temporary name and renamed by `finish`.
struct AtomicFile {
    path: PathBuf,
    partial: PathBuf,
    out: Option<BufWriter<File>>,
}

impl AtomicFile {
    fn create(path: &Path) -> Result<AtomicFile, SimError> {
        let mut partial = path.as_os_str().to_owned();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        let file = File::create(&partial).map_err(io_error(path))?;
        Ok(AtomicFile {
            path: path.to_path_buf(),
            partial,
            out: Some(BufWriter::with_capacity(1 << 20, file)),
        })
    }
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), SimError> {
        match self.out.as_mut() {
            Some(out) => out.write_all(bytes).map_err(io_error(&self.path)),
            None => Ok(()),
        }
    }
    fn finish(mut self) -> Result<(), SimError> {
        if let Some(out) = self.out.take() {
            let file = out.into_inner().map_err(|e| SimError::Io {
                file: self.path.display().to_string(),
                source: e.into_error(),
            })?;
            file.sync_all().map_err(io_error(&self.path))?;
        }
        std::fs::rename(&self.partial, &self.path).map_err(io_error(&self.path))
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.out.is_some() {
            // not finished: leave no half file behind
            self.out = None;
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

fn write_text(path: &Path, text: &str) -> Result<(), SimError> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(text.as_bytes())?;
    f.finish()
}

/// The `sensor.json` of a calibration: the scenario's scanner and an error budget from its
/// range noise and trajectory accuracy.
pub fn sensor_config(scenario: &Scenario, calibration: &CalibrationSpec) -> SensorConfig {
    let a = &scenario.accuracy;
    SensorConfig {
        name: scenario.sensor_name.clone(),
        lever_arm_m: calibration.lever_arm_m,
        boresight_deg: BoresightDeg {
            roll: calibration.boresight_deg.roll,
            pitch: calibration.boresight_deg.pitch,
            heading: calibration.boresight_deg.heading,
        },
        range_offset_m: calibration.range_offset_m,
        scan_angle_scale: calibration.scan_angle_scale,
        scan_angle_offset_deg: calibration.scan_angle_offset_deg,
        time_offset_s: calibration.time_offset_s,
        scanner: ScannerConfig {
            pattern: ScanPattern::Line,
            fov_deg: scenario.scanner.fov_deg,
            pulse_rate_hz: scenario.scanner.pulse_rate_hz,
            scan_rate_hz: scenario.scanner.scan_rate_hz,
        },
        error_budget: ErrorBudget {
            range_m: scenario.range_noise_m,
            gnss_horizontal_m: a.horizontal_sigma_m,
            gnss_vertical_m: a.vertical_sigma_m,
            roll_pitch_deg: a.roll_pitch_sigma_deg,
            heading_deg: a.heading_sigma_deg,
            ..ErrorBudget::default()
        },
    }
}

/// Compass name of an azimuth (8 points).
fn compass(azimuth_deg: f64) -> &'static str {
    const NAMES: [&str; 8] = ["N", "NE", "E", "SE", "S", "SW", "W", "NW"];
    NAMES[((azimuth_deg.rem_euclid(360.0) + 22.5) / 45.0).floor() as usize % 8]
}

/// An ENU point as `{enu_m, easting_m, northing_m, h_m}` in the output CRS.
fn key_point(frame: &LocalEnu, crs: &Crs, p: Vector3<f64>) -> Result<Value, SimError> {
    let g = crs.ellipsoid().to_geodetic(frame.to_ecef(p));
    let (e, n) = crs
        .project(g.lat_rad, g.lon_rad)
        .map_err(|e| SimModelError::Projection {
            strip: usize::MAX,
            message: e.to_string(),
        })?;
    Ok(json!({"enu_m": [p.x, p.y, p.z], "easting_m": e, "northing_m": n, "h_m": g.h_m}))
}

/// The objects with their true key points: the ridge ends of a gable roof, the centre of a flat
/// surface's top, the apex of a pyramid.
fn objects_json(sim: &Simulation) -> Result<Vec<Value>, SimError> {
    let scene = sim.scene();
    let mut out = Vec::new();
    for object in &scene.objects {
        let mut v = serde_json::to_value(object).unwrap_or(Value::Null);
        let [cx, cy] = object.center_enu_m();
        let (sa, ca) = object.azimuth_deg().to_radians().sin_cos();
        let ground_m = scene.terrain.height_m(cx, cy);
        let points: Vec<(&str, Vector3<f64>)> = match object {
            SceneObject::GableRoof {
                length_m,
                ridge_height_m,
                ..
            } => {
                let h = 0.5 * length_m;
                let z = ground_m + ridge_height_m;
                vec![
                    ("ridge_start", Vector3::new(cx - h * sa, cy - h * ca, z)),
                    ("ridge_end", Vector3::new(cx + h * sa, cy + h * ca, z)),
                ]
            }
            SceneObject::FlatSurface { .. } => vec![(
                "top_center",
                Vector3::new(cx, cy, scene.surface_height_m(cx, cy)),
            )],
            SceneObject::Pyramid { .. } => {
                vec![("apex", Vector3::new(cx, cy, scene.surface_height_m(cx, cy)))]
            }
        };
        let mut key = Map::new();
        for (name, p) in points {
            key.insert(name.to_string(), key_point(sim.frame(), sim.crs(), p)?);
        }
        if let Value::Object(m) = &mut v {
            m.insert("key_points".into(), Value::Object(key));
        }
        out.push(v);
    }
    Ok(out)
}

fn truth_header_bytes(header: &TruthHeader) -> Vec<u8> {
    let mut h = json!({"strip": header.strip, "crs_epsg": header.crs_epsg, "count": header.count, "time_system": "gps_sow"});
    if let (Some(week), Value::Object(m)) = (header.gps_week, &mut h) {
        m.insert("gps_week".into(), week.into());
    }
    let text = h.to_string();
    let mut bytes = Vec::with_capacity(12 + text.len());
    bytes.extend_from_slice(TRUTH_MAGIC);
    bytes.extend_from_slice(&(text.len() as u32).to_le_bytes());
    bytes.extend_from_slice(text.as_bytes());
    bytes
}

fn truth_record_bytes(t: &TruthPoint) -> [u8; TRUTH_RECORD_BYTES] {
    let mut b = [0u8; TRUTH_RECORD_BYTES];
    for (i, v) in [t.time_s, t.easting_m, t.northing_m, t.h_m]
        .into_iter()
        .enumerate()
    {
        b[8 * i..8 * i + 8].copy_from_slice(&v.to_le_bytes());
    }
    b
}

/// Writes `sim`'s SBET (the recorded trajectory, with the scenario's trajectory errors if it has
/// any) to `path`, streamed in chunks; returns how many records it wrote.
pub fn write_trajectory_sbet(sim: &Simulation, path: &Path) -> Result<u64, SimError> {
    let sbet_records = sim.sbet_record_count();
    let mut sbet = SbetWriter::create(path)?;
    let mut first = 0;
    while first < sbet_records {
        let chunk = sim.sbet_chunk(first, SBET_CHUNK_RECORDS);
        if chunk.is_empty() {
            break;
        }
        sbet.write(&chunk)?;
        first += chunk.len() as u64;
    }
    sbet.finish()?;
    Ok(first)
}

/// Simulates `scenario` with noise seed `seed` and writes every file into `out_dir` (created if
/// missing). `progress(done, total)` is called after each chunk with the pulses written so far.
///
/// Errors: the scenario's field ([`SimError::Scenario`]), a file that cannot be written (its
/// name), or a record the writers refuse.
pub fn simulate(
    scenario: &Scenario,
    seed: u64,
    out_dir: &Path,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<SimSummary, SimError> {
    let sim = Simulation::new(scenario)?;
    std::fs::create_dir_all(out_dir).map_err(io_error(out_dir))?;
    let believed = sensor_config(scenario, &scenario.believed);
    believed.validate("sensor.json")?;
    let truth_sensor = sensor_config(scenario, &scenario.truth);
    truth_sensor.validate("truth.json")?;

    write_text(&out_dir.join("scenario.json"), &scenario.to_json_pretty())?;
    write_text(&out_dir.join("sensor.json"), &believed.to_json_pretty())?;

    // trajectory
    let sbet_records = write_trajectory_sbet(&sim, &out_dir.join("trajectory.sbet"))?;
    let smrmsg = sim.smrmsg_records();
    let mut smr = SmrmsgWriter::create(&out_dir.join("trajectory.smrmsg"))?;
    smr.write(&smrmsg)?;
    smr.finish()?;

    // strips
    let total = sim.total_pulse_count();
    let mut done = 0u64;
    progress(done, total);
    let crs_epsg = sim
        .crs()
        .epsg()
        .ok_or_else(|| ScenarioError::Field {
            file: "scenario".to_string(),
            field: "crs_epsg".to_string(),
            message: format!("{} has no EPSG code for the truth files", sim.crs().label()),
        })?
        .0;
    let mut strips = Vec::new();
    for k in 0..sim.strip_count() {
        let number = k + 1;
        let lmr_name = format!("strip_{number}.lmr");
        let truth_name = format!("truth_{number}.bin");
        let count = sim.strip_pulse_count(k);
        let mut extra = Map::new();
        extra.insert("generator".into(), "lidarmill simulate".into());
        extra.insert("scenario".into(), scenario.name.clone().into());
        let header = LmrHeader {
            time_system: TimeSystem::GpsSow,
            gps_week: Some(scenario.time.gps_week),
            strip: number.to_string(),
            sensor: Some(scenario.sensor_name.clone()),
            extra,
        };
        let mut lmr = LmrWriter::create(&out_dir.join(&lmr_name), &header)?;
        let truth_path = out_dir.join(&truth_name);
        let mut truth = AtomicFile::create(&truth_path)?;
        truth.write_all(&truth_header_bytes(&TruthHeader {
            strip: number.to_string(),
            crs_epsg,
            count,
            gps_week: Some(scenario.time.gps_week),
        }))?;
        let (mut returns, mut first_time_s, mut last_time_s) = (0u64, f64::NAN, f64::NAN);
        let mut bytes = Vec::new();
        let mut next = 0u64;
        while next < count {
            let (pulses, points) = sim.strip_chunk(k, next, CHUNK_PULSES, seed)?;
            if pulses.is_empty() {
                break;
            }
            lmr.write(&pulses)?;
            bytes.clear();
            bytes.reserve(points.len() * TRUTH_RECORD_BYTES);
            for p in &points {
                bytes.extend_from_slice(&truth_record_bytes(p));
            }
            truth.write_all(&bytes)?;
            returns += pulses.iter().filter(|p| p.has_return()).count() as u64;
            if next == 0 {
                first_time_s = pulses[0].time_s;
            }
            last_time_s = pulses[pulses.len() - 1].time_s;
            next += pulses.len() as u64;
            done += pulses.len() as u64;
            progress(done, total);
        }
        let written = lmr.finish()?;
        truth.finish()?;
        strips.push(StripSummary {
            number,
            lmr_file: lmr_name,
            truth_file: truth_name,
            pulses: written,
            returns,
            first_time_s,
            last_time_s,
        });
    }

    // targets and check points
    let targets = sim.targets();
    let features: Vec<Value> = targets
        .iter()
        .map(|t| {
            let ring: Vec<Value> = t
                .ring_lon_lat_deg
                .iter()
                .map(|[lon, lat]| json!([(lon * 1e9).round() / 1e9, (lat * 1e9).round() / 1e9]))
                .collect();
            json!({
                "type": "Feature",
                "geometry": {"type": "Polygon", "coordinates": [ring]},
                "properties": {
                    "id": t.id, "kind": t.kind, "height_m": t.height_m, "azimuth_deg": t.azimuth_deg,
                    "length_m": t.length_m, "width_m": t.width_m, "margin_m": t.margin_m
                }
            })
        })
        .collect();
    let geojson = json!({"type": "FeatureCollection", "features": features});
    write_text(
        &out_dir.join("targets.geojson"),
        &serde_json::to_string_pretty(&geojson).unwrap_or_default(),
    )?;
    let check_points = sim.check_points()?;
    let mut csv = String::from("id,x,y,z\n");
    for cp in &check_points {
        csv.push_str(&format!(
            "{},{:.3},{:.3},{:.3}\n",
            cp.id, cp.easting_m, cp.northing_m, cp.h_m
        ));
    }
    write_text(&out_dir.join("checkpoints.csv"), &csv)?;

    // truth.json last: it lists what was written
    let traj = sim.trajectory();
    let strips_json: Vec<Value> = strips
        .iter()
        .zip(&scenario.flight.strips)
        .zip(traj.strips())
        .map(|((s, spec), w)| {
            json!({
                "strip": s.number.to_string(),
                "lmr_file": s.lmr_file,
                "truth_file": s.truth_file,
                "t_start_s": w.t_start_s,
                "t_end_s": w.t_end_s,
                "file_t_start_s": s.first_time_s,
                "file_t_end_s": s.last_time_s,
                "azimuth_deg": spec.azimuth_deg,
                "direction": format!("{}", compass(spec.azimuth_deg)),
                "altitude_m": spec.altitude_m,
                "height_above_ground_m": spec.altitude_m - scenario.terrain.z0_m,
                "speed_mps": w.speed_mps,
                "start_enu_m": spec.start_enu_m,
                "length_m": spec.length_m,
                "pulses": s.pulses,
                "returns": s.returns,
            })
        })
        .collect();
    let truth_json = json!({
        "format": "lidarmill-sim-truth",
        "version": 1,
        "scenario_name": scenario.name,
        "seed": seed,
        "crs_epsg": crs_epsg,
        "crs_name": sim.crs().name(),
        "time_system": "gps_sow",
        "gps_week": scenario.time.gps_week,
        "calibration": serde_json::to_value(&truth_sensor).unwrap_or(Value::Null),
        "range_noise_m": scenario.range_noise_m,
        "trajectory": {
            "sbet_file": "trajectory.sbet",
            "smrmsg_file": "trajectory.smrmsg",
            "t_start_s": traj.t_start_s(),
            "t_end_s": traj.t_end_s(),
            "sbet_records": sbet_records,
            "sbet_rate_hz": crate::sim::SBET_RATE_HZ,
            "smrmsg_records": smrmsg.len(),
        },
        "strips": strips_json,
        "trajectory_errors": sim.trajectory_errors().map(|e| serde_json::to_value(e).unwrap_or(Value::Null)),
        "objects": objects_json(&sim)?,
        "check_points_file": "checkpoints.csv",
        "targets_file": "targets.geojson",
        "scenario": serde_json::to_value(scenario).unwrap_or(Value::Null),
    });
    write_text(
        &out_dir.join("truth.json"),
        &serde_json::to_string_pretty(&truth_json).unwrap_or_default(),
    )?;

    Ok(SimSummary {
        out_dir: out_dir.to_path_buf(),
        scenario: scenario.name.clone(),
        seed,
        crs_epsg,
        sbet_records,
        smrmsg_records: smrmsg.len() as u64,
        total_pulses: strips.iter().map(|s| s.pulses).sum(),
        strips,
        targets: targets.len(),
        check_points: check_points.len(),
    })
}

/// Reads a truth file (see the module docs); errors name the file and the byte offset.
pub fn read_truth(path: &Path) -> Result<(TruthHeader, Vec<TruthPoint>), SimError> {
    let file = path.display().to_string();
    let bad = |offset_bytes: u64, message: String| SimError::Truth {
        file: file.clone(),
        offset_bytes,
        message,
    };
    let mut f = File::open(path).map_err(io_error(path))?;
    let size_bytes = f.metadata().map_err(io_error(path))?.len();
    let mut head = [0u8; 12];
    if size_bytes < 12 {
        return Err(bad(
            size_bytes,
            format!("{size_bytes} bytes is too short for a truth file"),
        ));
    }
    f.read_exact(&mut head).map_err(io_error(path))?;
    if &head[0..8] != TRUTH_MAGIC {
        return Err(bad(0, "not a truth file: the magic is not LMTRUTH1".into()));
    }
    let len = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
    if len > MAX_TRUTH_HEADER_BYTES || 12 + u64::from(len) > size_bytes {
        return Err(bad(
            8,
            format!("header length {len} does not fit in the file of {size_bytes} bytes"),
        ));
    }
    let mut text = vec![0u8; len as usize];
    f.read_exact(&mut text).map_err(io_error(path))?;
    let v: Value = serde_json::from_slice(&text).map_err(|e| bad(12, format!("header: {e}")))?;
    let strip = v
        .get("strip")
        .and_then(Value::as_str)
        .ok_or_else(|| bad(12, "header: strip: missing or not a string".into()))?;
    let crs_epsg = v
        .get("crs_epsg")
        .and_then(Value::as_u64)
        .and_then(|c| u16::try_from(c).ok())
        .ok_or_else(|| bad(12, "header: crs_epsg: missing or not an EPSG code".into()))?;
    let count = v
        .get("count")
        .and_then(Value::as_u64)
        .ok_or_else(|| bad(12, "header: count: missing or not a count".into()))?;
    let gps_week = v
        .get("gps_week")
        .and_then(Value::as_u64)
        .and_then(|w| u32::try_from(w).ok());
    let records_start = 12 + u64::from(len);
    let area = size_bytes - records_start;
    if area % TRUTH_RECORD_BYTES as u64 != 0 {
        let trailing = area % TRUTH_RECORD_BYTES as u64;
        return Err(bad(
            size_bytes - trailing,
            format!(
                "record area of {area} bytes is not a multiple of {TRUTH_RECORD_BYTES} (trailing {trailing} bytes)"
            ),
        ));
    }
    let records = area / TRUTH_RECORD_BYTES as u64;
    if records != count {
        return Err(bad(
            records_start,
            format!("header says {count} records, the file holds {records}"),
        ));
    }
    let mut points = Vec::with_capacity(records as usize);
    let mut buf = vec![0u8; TRUTH_RECORD_BYTES * 65_536];
    let mut left = records;
    while left > 0 {
        let n = left.min(65_536) as usize;
        let chunk = &mut buf[..n * TRUTH_RECORD_BYTES];
        f.read_exact(chunk).map_err(io_error(path))?;
        for rec in chunk.chunks_exact(TRUTH_RECORD_BYTES) {
            let at = |i: usize| {
                let mut b = [0u8; 8];
                b.copy_from_slice(&rec[8 * i..8 * i + 8]);
                f64::from_le_bytes(b)
            };
            points.push(TruthPoint {
                time_s: at(0),
                easting_m: at(1),
                northing_m: at(2),
                h_m: at(3),
            });
        }
        left -= n as u64;
    }
    Ok((
        TruthHeader {
            strip: strip.to_string(),
            crs_epsg,
            count,
            gps_week,
        },
        points,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::lmr::read_lmr;
    use crate::formats::sbet::read_sbet;
    use crate::formats::smrmsg::read_smrmsg;
    use crate::geodesy::{Geodetic, WGS84, ned_to_ecef};
    use crate::sim::flight::wrap_pi;
    use crate::sim::scanner::beam_scanner;
    use nalgebra::Rotation3;

    fn temp_dir(name: &str) -> PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        std::env::temp_dir().join(format!(
            "lidarmill-sim-{name}-{}-{nanos}",
            std::process::id()
        ))
    }

    fn run(name: &str, scenario: &Scenario) -> (PathBuf, SimSummary) {
        let dir = temp_dir(name);
        let mut calls = Vec::new();
        let summary = simulate(scenario, 99, &dir, &mut |d, t| calls.push((d, t)))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            calls.last().copied(),
            Some((summary.total_pulses, summary.total_pulses))
        );
        (dir, summary)
    }

    #[test]
    fn tiny_is_written_completely_and_its_truth_matches_the_raw_files() {
        let scenario = Scenario::builtin("tiny").unwrap_or_else(|e| panic!("{e}"));
        let (dir, summary) = run("tiny", &scenario);
        for name in [
            "trajectory.sbet",
            "trajectory.smrmsg",
            "strip_1.lmr",
            "strip_2.lmr",
            "truth_1.bin",
            "truth_2.bin",
            "sensor.json",
            "truth.json",
            "targets.geojson",
            "checkpoints.csv",
            "scenario.json",
        ] {
            assert!(dir.join(name).is_file(), "{name} missing");
        }
        assert!(
            std::fs::read_dir(&dir)
                .into_iter()
                .flatten()
                .flatten()
                .all(|e| !e.path().to_string_lossy().ends_with(".partial"))
        );
        assert_eq!(summary.strips.len(), 2);
        for s in &summary.strips {
            let (header, pulses) =
                read_lmr(&dir.join(&s.lmr_file)).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(header.strip, s.number.to_string());
            assert_eq!(header.gps_week, Some(2300));
            let (th, truth) =
                read_truth(&dir.join(&s.truth_file)).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(th.count as usize, pulses.len());
            assert_eq!(truth.len(), pulses.len());
            assert_eq!(th.crs_epsg, 32650);
            assert!(
                pulses
                    .iter()
                    .zip(&truth)
                    .all(|(p, t)| p.time_s == t.time_s && p.has_return() == t.h_m.is_finite())
            );
        }
        let sbet = read_sbet(&dir.join("trajectory.sbet")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(sbet.len() as u64, summary.sbet_records);
        let smr = read_smrmsg(&dir.join("trajectory.smrmsg")).unwrap_or_else(|e| panic!("{e}"));
        assert!(smr.len() > 30);
        let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(sensor.lever_arm_m, scenario.believed.lever_arm_m);
        let truth: Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("truth.json")).unwrap_or_default(),
        )
        .unwrap_or(Value::Null);
        let calibration: SensorConfig =
            serde_json::from_value(truth["calibration"].clone()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(calibration.boresight_deg.heading, 0.8);
        assert_eq!(truth["crs_epsg"], 32650);
        assert_eq!(truth["strips"][1]["direction"], "N");
        let csv = std::fs::read_to_string(dir.join("checkpoints.csv")).unwrap_or_default();
        assert!(csv.starts_with("id,x,y,z\nCP01,"));
        assert_eq!(csv.lines().count(), 1 + summary.check_points);
        let geojson: Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("targets.geojson")).unwrap_or_default(),
        )
        .unwrap_or(Value::Null);
        assert_eq!(geojson["type"], "FeatureCollection");
        assert_eq!(geojson["features"].as_array().map(Vec::len), Some(3));
        let scen = Scenario::from_json_str(
            "scenario.json",
            &std::fs::read_to_string(dir.join("scenario.json")).unwrap_or_default(),
        );
        assert_eq!(scen.ok(), Some(scenario));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The georeferencing equation of FORMATS.md section 1 with linear interpolation of the
    /// trajectory, from the files alone: the truth comes back to a tenth of a millimetre.
    #[test]
    fn the_files_of_tiny_full_georeference_to_the_truth_with_the_sensor_json_alone() {
        let scenario = Scenario::builtin("tiny-full")
            .unwrap_or_else(|e| panic!("{e}"))
            .with_range_noise(0.0);
        let (dir, summary) = run("tiny-full", &scenario);
        let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
        let sbet = read_sbet(&dir.join("trajectory.sbet")).unwrap_or_else(|e| panic!("{e}"));
        let crs = Crs::utm_for(scenario.origin.lat_deg, scenario.origin.lon_deg)
            .unwrap_or_else(|e| panic!("{e}"));
        let [dr, dp, dh] = sensor.boresight_deg.to_rad();
        let scanner_to_body = Rotation3::from_euler_angles(dr, dp, dh);
        let lever = Vector3::from(sensor.lever_arm_m);
        let mut worst_m: f64 = 0.0;
        for s in &summary.strips {
            let (_, pulses) = read_lmr(&dir.join(&s.lmr_file)).unwrap_or_else(|e| panic!("{e}"));
            let (_, truth) = read_truth(&dir.join(&s.truth_file)).unwrap_or_else(|e| panic!("{e}"));
            for (p, t) in pulses
                .iter()
                .zip(&truth)
                .step_by(13)
                .filter(|(p, _)| p.has_return())
            {
                let time = p.time_s + sensor.time_offset_s;
                let k = sbet.partition_point(|r| r.time_s <= time) - 1;
                let (a, b) = (&sbet[k], &sbet[k + 1]);
                let w = (time - a.time_s) / (b.time_s - a.time_s);
                let lin = |x: f64, y: f64| x + w * (y - x);
                let ang = |x: f64, y: f64| x + w * wrap_pi(y - x);
                let (lat, lon, h) = (
                    lin(a.lat_rad, b.lat_rad),
                    lin(a.lon_rad, b.lon_rad),
                    lin(a.alt_m, b.alt_m),
                );
                let heading = ang(
                    a.platform_heading_rad - a.wander_rad,
                    b.platform_heading_rad - b.wander_rad,
                );
                let body_to_ned = Rotation3::from_euler_angles(
                    ang(a.roll_rad, b.roll_rad),
                    ang(a.pitch_rad, b.pitch_rad),
                    heading,
                );
                let theta = sensor.scan_angle_scale * f64::from(p.scan_angle_rad)
                    + sensor.scan_angle_offset_deg.to_radians();
                let u_s = beam_scanner(theta, f64::from(p.along_angle_rad));
                let in_body = lever + scanner_to_body * u_s * (p.range_m + sensor.range_offset_m);
                let x = WGS84
                    .to_ecef(Geodetic {
                        lat_rad: lat,
                        lon_rad: lon,
                        h_m: h,
                    })
                    .0
                    + ned_to_ecef(lat, lon) * (body_to_ned * in_body);
                let g = crs.ellipsoid().to_geodetic(crate::geodesy::Ecef(x));
                let (e, n) = crs
                    .project(g.lat_rad, g.lon_rad)
                    .unwrap_or_else(|e| panic!("{e}"));
                worst_m = worst_m
                    .max(Vector3::new(e - t.easting_m, n - t.northing_m, g.h_m - t.h_m).norm());
            }
        }
        assert!(worst_m < 1e-4, "worst {worst_m} m");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_truncated_or_foreign_truth_file_is_rejected_with_its_byte_offset() {
        let dir = temp_dir("bad-truth");
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let header = TruthHeader {
            strip: "1".into(),
            crs_epsg: 32650,
            count: 2,
            gps_week: Some(1),
        };
        let mut bytes = truth_header_bytes(&header);
        let records_start = bytes.len() as u64;
        let p = TruthPoint {
            time_s: 1.0,
            easting_m: 2.0,
            northing_m: 3.0,
            h_m: f64::NAN,
        };
        bytes.extend_from_slice(&truth_record_bytes(&p));
        bytes.extend_from_slice(&truth_record_bytes(&p)[..20]);
        let path = dir.join("t.bin");
        std::fs::write(&path, &bytes).unwrap_or_else(|e| panic!("{e}"));
        let e = read_truth(&path).map(|_| ()).map_err(|e| e.to_string());
        assert_eq!(
            e,
            Err(format!(
                "{}: byte {}: record area of 52 bytes is not a multiple of 32 (trailing 20 bytes)",
                path.display(),
                records_start + 32
            ))
        );
        // one whole record short of the header's count
        bytes.truncate(records_start as usize + 32);
        std::fs::write(&path, &bytes).unwrap_or_else(|e| panic!("{e}"));
        let e = read_truth(&path)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains(&format!(
                "byte {records_start}: header says 2 records, the file holds 1"
            )),
            "{e}"
        );
        std::fs::write(&path, b"LMRAW01\n\0\0\0\0").unwrap_or_else(|e| panic!("{e}"));
        let e = read_truth(&path)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("byte 0: not a truth file"), "{e}");
        // a good one reads back, NaN and all
        let mut good = truth_header_bytes(&TruthHeader { count: 1, ..header });
        good.extend_from_slice(&truth_record_bytes(&p));
        std::fs::write(&path, &good).unwrap_or_else(|e| panic!("{e}"));
        let (h, points) = read_truth(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((h.count, h.gps_week, points.len()), (1, Some(1), 1));
        assert!(points[0].h_m.is_nan() && points[0].northing_m == 3.0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_unwritable_output_folder_is_named_in_the_error() {
        let dir = temp_dir("blocked");
        std::fs::write(&dir, b"a file, not a folder").unwrap_or_else(|e| panic!("{e}"));
        let scenario = Scenario::builtin("tiny").unwrap_or_else(|e| panic!("{e}"));
        let e = simulate(&scenario, 1, &dir, &mut |_, _| {})
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.starts_with(&dir.display().to_string()), "{e}");
        let _ = std::fs::remove_file(&dir);
    }

    #[test]
    fn compass_names_follow_the_azimuth() {
        assert_eq!(
            [
                compass(0.0),
                compass(90.0),
                compass(180.0),
                compass(270.0),
                compass(359.0)
            ],
            ["N", "E", "S", "W", "N"]
        );
        assert_eq!(compass(-45.0), "NW");
    }
}
