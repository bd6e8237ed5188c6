//! `lidarmill georef`: raw pulse files to LAS/LAZ, one file per strip, and `georef.json`.
//!
//! Each strip streams through three stages: a reader thread decodes chunks of pulses, the
//! calling thread georeferences each chunk in parallel ([`Georeferencer::run_chunk_parallel`]),
//! and a writer thread encodes and writes the points. Channels between the stages hold one chunk
//! each, so memory is a few chunks whatever the strip's size.
//!
//! The trajectory is read once, keeping only the records within 2 s of some strip's time span;
//! each strip gets a [`Trajectory`] of its own window.
//!
//! Times: SBET time is GPS seconds of week. A strip in `gps_sow` uses its times as they are; a
//! strip in `gps_adjusted` (GPS standard time minus 1e9 s) is shifted to seconds of the week of
//! its first pulse (or of its header's `gps_week`). LAS GPS time is adjusted standard GPS time
//! of the corrected pulse time (`t + time_offset_s`).

use super::scans::{PulseStream, ScanFile, ScanFormat, ScanOptions};
use super::{PipelineError, Progress};
use crate::formats::calibration::CalibrationFile;
use crate::formats::las::{
    ADJUSTED_GPS_OFFSET_S, GPS_WEEK_S, LasFlavor, LasOptions, LasStripWriter, LasSummary,
};
use crate::formats::las_lines::LasLineWriter;
use crate::formats::lmr::{LMR_MAGIC, LMR_RECORD_BYTES, Pulse, PulseReader, TimeSystem};
use crate::formats::sensor::SensorConfig;
use crate::formats::trajectory_file::TrajectoryReader;
use crate::formats::trajtext::TrajTextOptions;
use crate::geodesy::crs::{Crs, CrsSpec};
use crate::georef::invert::DeliveredPoint;
use crate::georef::{Calibration, GeorefPoint, Georeferencer, SkipCounts};
use crate::trajectory::{Gap, MAX_GAP_S, Trajectory, TrajectorySample};
use las::PointData;
use serde::Serialize;
use std::io::{Read, Seek, SeekFrom};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::time::Instant;

/// Pulses per chunk: 512 k pulses are 16 MiB of records.
pub const DEFAULT_CHUNK_PULSES: usize = 512 * 1024;
/// Trajectory kept around each strip's time span (s).
pub const WINDOW_MARGIN_S: f64 = 2.0;

/// Output file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum OutputFormat {
    #[default]
    Las,
    Laz,
}

/// What `lidarmill georef` was asked to do.
#[derive(Clone, Debug)]
pub struct GeorefRequest {
    pub sensor: SensorConfig,
    /// A calibration result that overrides the sensor's calibration values.
    pub calibration: Option<CalibrationFile>,
    pub trajectory_path: PathBuf,
    /// The strip adjustment's corrected SBET, when the points are to be georeferenced with it
    /// (`trajectory_path` still reconstructs the pulses of delivered LAS lines, which were made
    /// with the recorded trajectory).
    pub corrected_trajectory_path: Option<PathBuf>,
    pub crs: CrsSpec,
    pub format: OutputFormat,
    pub flavor: LasFlavor,
    pub out_dir: PathBuf,
    pub scans: Vec<PathBuf>,
    pub chunk_pulses: usize,
    /// How to read scan files other than `.lmr` (LAS lines, CSD).
    pub inputs: ScanOptions,
}

/// Per strip, in `georef.json`.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct StripReport {
    pub input: String,
    pub strip: String,
    pub output: String,
    pub point_source_id: u16,
    pub pulses_read: u64,
    pub points_written: u64,
    pub pulses_skipped: SkipCounts,
    /// `[min, max]` of easting, northing, height (m), absent when no point was written.
    pub bounds_m: Option<[[f64; 3]; 2]>,
    /// First and last pulse time, in the strip's own time system (s).
    pub time_span_s: Option<[f64; 2]>,
    pub time_system: String,
    pub seconds: f64,
}

/// The trajectory as used.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct TrajectoryReport {
    pub file: String,
    pub records_read: u64,
    pub records_used: u64,
    pub start_s: f64,
    pub end_s: f64,
    pub gaps: Vec<Gap>,
}

/// `georef.json`.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct GeorefReport {
    pub crs: String,
    pub crs_name: String,
    pub calibration: Calibration,
    pub calibration_source: String,
    pub format: String,
    pub trajectory: TrajectoryReport,
    /// The corrected trajectory the points were georeferenced with (the request's
    /// `corrected_trajectory_path`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub corrected_trajectory: Option<String>,
    pub strips: Vec<StripReport>,
    pub pulses_read: u64,
    pub points_written: u64,
    pub seconds: f64,
    pub pulses_per_second: f64,
}

impl GeorefReport {
    /// The report of the whole flight from its lines' ([`run_georef_line`]), in line order:
    /// the flight's fields from the first (every line's are the same), the strips one after
    /// the other, the counts and run times summed. `None` for no lines.
    pub fn join(lines: Vec<GeorefReport>) -> Option<GeorefReport> {
        let mut lines = lines.into_iter();
        let mut whole = lines.next()?;
        for l in lines {
            whole.strips.extend(l.strips);
            whole.seconds += l.seconds;
        }
        whole.pulses_read = whole.strips.iter().map(|s| s.pulses_read).sum();
        whole.points_written = whole.strips.iter().map(|s| s.points_written).sum();
        whole.pulses_per_second = if whole.seconds > 0.0 {
            whole.pulses_read as f64 / whole.seconds
        } else {
            0.0
        };
        Some(whole)
    }
}

impl From<&SensorConfig> for Calibration {
    fn from(s: &SensorConfig) -> Self {
        Calibration {
            boresight_roll_rad: s.boresight_deg.roll.to_radians(),
            boresight_pitch_rad: s.boresight_deg.pitch.to_radians(),
            boresight_heading_rad: s.boresight_deg.heading.to_radians(),
            lever_arm_body_m: nalgebra::Vector3::from(s.lever_arm_m),
            range_offset_m: s.range_offset_m,
            scan_angle_scale: s.scan_angle_scale,
            scan_angle_offset_rad: s.scan_angle_offset_deg.to_radians(),
            time_offset_s: s.time_offset_s,
        }
    }
}

/// A strip's first and last pulse time (s) and its time system, read cheaply: the first and
/// last records of a binary file, the whole of a (small) CSV file.
pub fn strip_time_span(path: &Path) -> Result<(Option<[f64; 2]>, PulseReaderInfo), PipelineError> {
    let file = path.display().to_string();
    let io = |source| PipelineError::Io {
        file: file.clone(),
        source,
    };
    let mut reader = PulseReader::open(path)?;
    let info = PulseReaderInfo {
        time_system: reader.header().time_system,
        gps_week: reader.header().gps_week,
    };
    let mut f = crate::blobs::input::Input::open(path).map_err(io)?;
    let mut head = [0u8; 12];
    let binary = f.read_exact(&mut head).is_ok() && &head[0..8] == LMR_MAGIC;
    if binary {
        let header_len = u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as u64;
        let size = f.len().map_err(io)?;
        let first = 12 + header_len;
        if size < first + LMR_RECORD_BYTES as u64 {
            return Ok((None, info));
        }
        let last = size - LMR_RECORD_BYTES as u64;
        let mut t = [0u8; 8];
        f.seek(SeekFrom::Start(first)).map_err(io)?;
        f.read_exact(&mut t).map_err(io)?;
        let t0 = f64::from_le_bytes(t);
        f.seek(SeekFrom::Start(last)).map_err(io)?;
        f.read_exact(&mut t).map_err(io)?;
        let t1 = f64::from_le_bytes(t);
        if !(t0.is_finite() && t1.is_finite()) {
            // the reader will name the bad record when the strip is processed
            return Ok((None, info));
        }
        return Ok((Some([t0, t1]), info));
    }
    let mut buf = Vec::new();
    let mut span: Option<[f64; 2]> = None;
    while reader.read_chunk(&mut buf, 65_536)? > 0 {
        for p in &buf {
            span = Some(match span {
                None => [p.time_s, p.time_s],
                Some([a, b]) => [a.min(p.time_s), b.max(p.time_s)],
            });
        }
    }
    Ok((span, info))
}

/// A strip's time system and GPS week, from its header.
#[derive(Clone, Copy, Debug)]
pub struct PulseReaderInfo {
    pub time_system: TimeSystem,
    pub gps_week: Option<u32>,
}

/// Shift (s) that takes a strip's times to GPS seconds of week, and the GPS week.
pub fn to_seconds_of_week(info: PulseReaderInfo, first_time_s: Option<f64>) -> (f64, Option<u32>) {
    match info.time_system {
        TimeSystem::GpsSow => (0.0, info.gps_week),
        TimeSystem::GpsAdjusted => {
            let week = info.gps_week.or_else(|| {
                first_time_s
                    .map(|t| ((t + ADJUSTED_GPS_OFFSET_S) / GPS_WEEK_S).floor().max(0.0) as u32)
            });
            match week {
                Some(w) => (ADJUSTED_GPS_OFFSET_S - w as f64 * GPS_WEEK_S, Some(w)),
                None => (0.0, None),
            }
        }
    }
}

/// Reads the trajectory (an SBET or a text export, `text` its layout when the header does not
/// say it), keeping the records within `windows` (s of week), validated as it goes.
pub fn read_trajectory_windows(
    path: &Path,
    text: Option<&TrajTextOptions>,
    windows: &[[f64; 2]],
) -> Result<TrajectoryWindows, PipelineError> {
    let mut reader = TrajectoryReader::open(path, text)?;
    let mut chunk = Vec::new();
    let mut kept = Vec::new();
    let mut gaps = Vec::new();
    let mut read = 0u64;
    let mut previous_s: Option<f64> = None;
    let mut first_s: Option<f64> = None;
    let in_windows = |a: f64, b: f64| {
        windows
            .iter()
            .any(|w| a <= w[1] + WINDOW_MARGIN_S && b >= w[0] - WINDOW_MARGIN_S)
    };
    while reader.read_chunk(&mut chunk, 65_536)? > 0 {
        read += chunk.len() as u64;
        for r in &chunk {
            // a gap of the file itself, where it touches a window (the spaces between the
            // windows are not gaps of the trajectory)
            if let Some(p) = previous_s
                && r.time_s - p > MAX_GAP_S
                && in_windows(p, r.time_s)
            {
                gaps.push(Gap {
                    start_s: p,
                    end_s: r.time_s,
                });
            }
            previous_s = Some(r.time_s);
            first_s.get_or_insert(r.time_s);
            if in_windows(r.time_s, r.time_s) {
                kept.push(*r);
            }
        }
    }
    Ok(TrajectoryWindows {
        samples: kept,
        records_read: read,
        gaps,
        file_span_s: first_s.zip(previous_s).map(|(a, b)| [a, b]),
        gps_week: reader.gps_week(),
    })
}

/// The trajectory records kept around the strips, and the file's gaps there.
#[derive(Clone, Debug)]
pub struct TrajectoryWindows {
    pub samples: Vec<TrajectorySample>,
    /// Records in the whole file.
    pub records_read: u64,
    /// Gaps longer than 0.1 s between consecutive records of the file, where they touch a
    /// window.
    pub gaps: Vec<Gap>,
    /// The first and last record's time in the whole file (s).
    pub file_span_s: Option<[f64; 2]>,
    /// The GPS week its seconds of week count from, where the file says (a text export in
    /// adjusted or standard GPS time); an SBET does not say.
    pub gps_week: Option<u32>,
}

/// The strip number for `point_source_id`: the header's strip id when it is a number that fits,
/// else the strip's 1-based position on the command line.
pub fn point_source_id(strip: &str, position: usize) -> u16 {
    strip
        .trim()
        .parse::<u16>()
        .unwrap_or(position.min(u16::MAX as usize) as u16)
}

/// The output name of a strip: its id, made safe for a file name.
pub fn output_name(strip: &str, position: usize, ext: &str) -> String {
    let clean: String = strip
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if clean.is_empty() {
        format!("strip_{position}.{ext}")
    } else {
        format!("{clean}.{ext}")
    }
}

/// A strip's time span as written, and how its times become GPS seconds of week.
#[derive(Clone, Copy, Debug)]
pub struct StripSpan {
    /// First and last pulse time in the strip's own time system (s).
    pub span_s: Option<[f64; 2]>,
    /// Added to the strip's times to give GPS seconds of week (s).
    pub shift_s: f64,
    pub gps_week: Option<u32>,
}

/// What every job over a flight needs first: the strips' spans, the trajectory around them and
/// the output CRS.
#[derive(Clone, Debug)]
pub struct PreparedFlight {
    pub spans: Vec<StripSpan>,
    pub trajectory: Trajectory,
    pub crs: Crs,
    pub records_read: u64,
    /// The trajectory file's gaps around the strips ([`TrajectoryWindows::gaps`]).
    pub gaps: Vec<Gap>,
    /// The first and last record's time of the whole trajectory file (s of week).
    pub file_span_s: Option<[f64; 2]>,
}

/// A strip adjustment's corrected SBET (when given) read as [`prepare_flight`] reads the
/// recorded trajectory, with its label for messages and reports.
pub fn prepare_corrected(
    scans: &[ScanFile],
    path: Option<&Path>,
    crs_spec: CrsSpec,
    calibration: &Calibration,
) -> Result<Option<(PreparedFlight, String)>, PipelineError> {
    match path {
        Some(p) => Ok(Some((
            prepare_flight(scans, p, None, crs_spec, calibration)?,
            trajectory_label(p, scans),
        ))),
        None => Ok(None),
    }
}

/// Reads the strips' time spans and the trajectory within them, and resolves the CRS.
///
/// `trajectory_path` empty: the trajectory the scans carry (Optech CSD). With `CrsSpec::Auto`
/// and delivered LAS lines, the CRS is the first line's.
pub fn prepare_flight(
    scans: &[ScanFile],
    trajectory_path: &Path,
    text: Option<&TrajTextOptions>,
    crs_spec: CrsSpec,
    calibration: &Calibration,
) -> Result<PreparedFlight, PipelineError> {
    let spans: Vec<StripSpan> = scans
        .iter()
        .map(|s| StripSpan {
            span_s: s.span_s,
            shift_s: s.shift_s,
            gps_week: s.gps_week,
        })
        .collect();
    let windows: Vec<[f64; 2]> = spans
        .iter()
        .filter_map(|s| {
            s.span_s.map(|[a, b]| {
                [
                    a + s.shift_s - calibration.time_offset_s.abs(),
                    b + s.shift_s + calibration.time_offset_s.abs(),
                ]
            })
        })
        .collect();
    let traj_file = trajectory_label(trajectory_path, scans);
    let TrajectoryWindows {
        samples,
        records_read,
        gaps,
        file_span_s,
        gps_week: trajectory_week,
    } = if trajectory_path.as_os_str().is_empty() {
        if !super::scans::all_csd(scans) {
            let first = scans
                .iter()
                .find(|s| s.format != super::scans::ScanFormat::Csd)
                .map(|s| s.name())
                .unwrap_or_default();
            return Err(PipelineError::Input {
                file: first,
                message: "no trajectory given, and this file carries none of its own (only Optech CSD files do): give --trajectory".into(),
            });
        }
        let samples = super::scans::csd_trajectory(scans)?;
        let records_read = samples.len() as u64;
        let mut gaps = Vec::new();
        for w in samples.windows(2) {
            if w[1].time_s - w[0].time_s > MAX_GAP_S {
                gaps.push(Gap {
                    start_s: w[0].time_s,
                    end_s: w[1].time_s,
                });
            }
        }
        let file_span_s = samples
            .first()
            .zip(samples.last())
            .map(|(a, b)| [a.time_s, b.time_s]);
        TrajectoryWindows {
            samples,
            records_read,
            gaps,
            file_span_s,
            gps_week: None,
        }
    } else {
        read_trajectory_windows(trajectory_path, text, &windows)?
    };
    if let Some(wt) = trajectory_week
        && let Some(s) = scans.iter().find(|s| s.gps_week.is_some_and(|w| w != wt))
    {
        return Err(PipelineError::Input {
            file: s.name(),
            message: format!(
                "its times count from GPS week {}, the trajectory's ({traj_file}) from week {wt}: give --gps-week {wt} if the line was flown in that week",
                s.gps_week.unwrap_or_default()
            ),
        });
    }
    if samples.len() < 2 {
        let strips: Vec<String> = scans
            .iter()
            .filter_map(|s| {
                s.span_s.map(|[a, b]| {
                    format!(
                        "{} from {} to {:.3} s",
                        s.name(),
                        s.describe_time(a),
                        b + s.shift_s
                    )
                })
            })
            .take(3)
            .collect();
        let covers = file_span_s
            .map(|[a, b]| format!("it covers {a:.3} to {b:.3} s of the GPS week"))
            .unwrap_or_else(|| "it is empty".into());
        return Err(PipelineError::Input {
            file: traj_file,
            message: format!(
                "no trajectory records within {WINDOW_MARGIN_S} s of the strips' pulse times ({records_read} records read; {covers}): {}; is it the flight's trajectory, and are the time base and the GPS week (--gps-week) right?",
                strips.join("; ")
            ),
        });
    }
    let whole = Trajectory::new(samples).map_err(|e| PipelineError::Input {
        file: traj_file.clone(),
        message: e.to_string(),
    })?;
    let (mean_lat_deg, mean_lon_deg) = whole.mean_lat_lon_deg();
    let las_crs = scans
        .iter()
        .find_map(|s| s.las.as_ref().map(|l| l.crs.crs.clone()));
    let crs = match (crs_spec, las_crs) {
        (CrsSpec::Auto, Some(crs)) => crs,
        _ => Crs::resolve(crs_spec, mean_lat_deg, mean_lon_deg).map_err(|source| {
            PipelineError::Crs {
                file: traj_file.clone(),
                source,
            }
        })?,
    };
    Ok(PreparedFlight {
        spans,
        trajectory: whole,
        crs,
        records_read,
        gaps,
        file_span_s,
    })
}

/// The trajectory's name in messages: its file, or the scans that carry it.
pub fn trajectory_label(trajectory_path: &Path, scans: &[ScanFile]) -> String {
    if trajectory_path.as_os_str().is_empty() {
        match scans {
            [one] => format!("the trajectory of {}", one.name()),
            _ => "the trajectory of the CSD files".into(),
        }
    } else {
        trajectory_path.display().to_string()
    }
}

/// The trajectory of one strip: the records within the margin of its span (seconds of week);
/// the whole trajectory when none are (then every pulse counts as outside it).
pub fn strip_trajectory(
    whole: &Trajectory,
    span_s: Option<[f64; 2]>,
    shift_s: f64,
    calibration: &Calibration,
    traj_file: &str,
) -> Result<Trajectory, PipelineError> {
    let window = span_s.map(|[a, b]| [a + shift_s, b + shift_s]);
    let strip_samples: Vec<TrajectorySample> = match window {
        Some([a, b]) => {
            let pad = WINDOW_MARGIN_S + calibration.time_offset_s.abs();
            whole
                .samples()
                .iter()
                .filter(|s| s.time_s >= a - pad && s.time_s <= b + pad)
                .copied()
                .collect()
        }
        None => Vec::new(),
    };
    if strip_samples.len() >= 2 {
        Trajectory::new(strip_samples).map_err(|e| PipelineError::Input {
            file: traj_file.to_string(),
            message: e.to_string(),
        })
    } else {
        Ok(whole.clone())
    }
}

/// The pulses of the scans, for progress totals.
pub fn pulse_count_estimate(scans: &[ScanFile]) -> u64 {
    scans.iter().map(|s| s.pulse_estimate).sum()
}

/// Runs the whole job; writes the LAS/LAZ files and `georef.json` into `out_dir`.
///
/// Stops with [`PipelineError::Cancelled`] after the chunk during which `progress` says it is
/// cancelled; the strip being written is removed, strips already complete stay.
pub fn run_georef(
    req: &GeorefRequest,
    progress: &mut dyn Progress,
) -> Result<GeorefReport, PipelineError> {
    run_georef_lines(req, None, progress)
}

/// Georeferences one strip of the request (`line`, from 0) as [`run_georef`] does within the
/// whole: the flight is prepared from every strip (the trajectory's windows, the CRS), the
/// strip keeps its position (its point source id) and its output the name it has among all
/// (a name two strips share is told apart by position), so that its file is the whole run's
/// byte for byte. The report holds the one strip; `georef.json` is written for it alone.
pub fn run_georef_line(
    req: &GeorefRequest,
    line: usize,
    progress: &mut dyn Progress,
) -> Result<GeorefReport, PipelineError> {
    if line >= req.scans.len() {
        return Err(PipelineError::Input {
            file: "georef".into(),
            message: format!("no line {} among {} scan files", line + 1, req.scans.len()),
        });
    }
    run_georef_lines(req, Some(line), progress)
}

fn run_georef_lines(
    req: &GeorefRequest,
    only: Option<usize>,
    progress: &mut dyn Progress,
) -> Result<GeorefReport, PipelineError> {
    let started = Instant::now();
    if req.scans.is_empty() {
        return Err(PipelineError::Input {
            file: "georef".into(),
            message: "no scan files given".into(),
        });
    }
    let sensor = match &req.calibration {
        Some(c) => c.apply_to(&req.sensor),
        None => req.sensor.clone(),
    };
    let calibration = Calibration::from(&sensor);
    std::fs::create_dir_all(&req.out_dir).map_err(|source| PipelineError::Io {
        file: req.out_dir.display().to_string(),
        source,
    })?;

    let scans = ScanFile::open_all(&req.scans, &req.inputs)?;
    // the calibration the delivered lines were made with
    let source = req
        .inputs
        .source_calibration
        .unwrap_or_else(|| Calibration::from(&req.sensor));
    if let Some(las) = scans.iter().find(|s| s.las.is_some())
        && req.crs != CrsSpec::Auto
        && las.las.as_ref().is_some_and(|l| match req.crs {
            CrsSpec::Epsg(code) => l.crs.crs.epsg() != Some(code),
            CrsSpec::Auto => false,
        })
    {
        return Err(PipelineError::Input {
            file: las.name(),
            message: format!(
                "a re-georeferenced LAS line keeps its own CRS ({}); --crs {} cannot change it",
                las.las
                    .as_ref()
                    .map(|l| l.crs.crs.label())
                    .unwrap_or_default(),
                req.crs
            ),
        });
    }
    let flight = prepare_flight(
        &scans,
        &req.trajectory_path,
        req.inputs.trajectory_text.as_ref(),
        req.crs,
        &calibration,
    )?;
    let (spans, whole, crs) = (&flight.spans, &flight.trajectory, &flight.crs);
    let traj_file = trajectory_label(&req.trajectory_path, &scans);
    let trajectory_report = TrajectoryReport {
        file: traj_file.clone(),
        records_read: flight.records_read,
        records_used: whole.len() as u64,
        start_s: whole.start_s(),
        end_s: whole.end_s(),
        gaps: flight.gaps.clone(),
    };
    let corrected = prepare_corrected(
        &scans,
        req.corrected_trajectory_path.as_deref(),
        req.crs,
        &calibration,
    )?;

    let total: u64 = match only {
        Some(i) => pulse_count_estimate(&scans[i..=i]),
        None => pulse_count_estimate(&scans),
    };
    progress.set_total(total.max(1));
    let mut done = 0u64;

    // 3. strip by strip
    let mut strips = Vec::with_capacity(req.scans.len());
    let mut taken_names = std::collections::HashSet::new();
    let ext = match req.format {
        OutputFormat::Las => "las",
        OutputFormat::Laz => "laz",
    };
    for (i, scan) in scans.iter().enumerate() {
        if only.is_some_and(|k| k != i) {
            // the names the strips before it take, as the whole run gives them
            if only.is_some_and(|k| i < k) {
                output_path(scan, i + 1, ext, &req.out_dir, &mut taken_names);
            }
            continue;
        }
        if progress.cancelled() {
            return Err(PipelineError::Cancelled);
        }
        let StripSpan {
            span_s: span,
            shift_s,
            gps_week: _,
        } = spans[i];
        let pad = calibration
            .time_offset_s
            .abs()
            .max(source.time_offset_s.abs());
        let padded = Calibration {
            time_offset_s: pad,
            ..calibration
        };
        let trajectory = strip_trajectory(whole, span, shift_s, &padded, &traj_file)?;
        let forward = match &corrected {
            Some((f, file)) => Some(strip_trajectory(
                &f.trajectory,
                span,
                shift_s,
                &padded,
                file,
            )?),
            None => None,
        };
        let report = georef_strip(
            scan,
            i + 1,
            [&trajectory, forward.as_ref().unwrap_or(&trajectory)],
            &traj_file,
            calibration,
            source,
            crs,
            req,
            &mut taken_names,
            &mut |n| {
                done += n;
                progress.advance(done);
                if progress.cancelled() {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        )?;
        strips.push(report);
    }

    let pulses_read: u64 = strips.iter().map(|s| s.pulses_read).sum();
    let points_written: u64 = strips.iter().map(|s| s.points_written).sum();
    let seconds = started.elapsed().as_secs_f64();
    let report = GeorefReport {
        crs: crs.label(),
        crs_name: crs.name().to_string(),
        calibration,
        calibration_source: if req.calibration.is_some() {
            "calibration file".into()
        } else {
            "sensor configuration".into()
        },
        format: match (req.format, req.flavor) {
            (OutputFormat::Las, LasFlavor::Las14Format6) => "LAS 1.4 point format 6".into(),
            (OutputFormat::Laz, LasFlavor::Las14Format6) => "LAZ (LAS 1.4 point format 6)".into(),
            (OutputFormat::Las, LasFlavor::Las12Format1) => "LAS 1.2 point format 1".into(),
            (OutputFormat::Laz, LasFlavor::Las12Format1) => "LAZ (LAS 1.2 point format 1)".into(),
        },
        trajectory: trajectory_report,
        corrected_trajectory: corrected.map(|(_, file)| file),
        strips,
        pulses_read,
        points_written,
        seconds,
        pulses_per_second: if seconds > 0.0 {
            pulses_read as f64 / seconds
        } else {
            0.0
        },
    };
    let json_path = req.out_dir.join("georef.json");
    let json = serde_json::to_string_pretty(&report).map_err(|e| PipelineError::Input {
        file: json_path.display().to_string(),
        message: e.to_string(),
    })?;
    write_atomically(&json_path, json.as_bytes())?;
    Ok(report)
}

/// Writes `<path>.partial` and renames it to `path`.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), PipelineError> {
    let mut partial = path.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    let file = path.display().to_string();
    std::fs::write(&partial, bytes).map_err(|source| PipelineError::Io {
        file: file.clone(),
        source,
    })?;
    std::fs::rename(&partial, path).map_err(|source| PipelineError::Io { file, source })
}

/// The output path of a strip: for a delivered LAS line its own file name with the output's
/// extension, else the strip id; a second strip of the same name gets its position appended.
fn output_path(
    scan: &ScanFile,
    position: usize,
    ext: &str,
    out_dir: &Path,
    taken_names: &mut std::collections::HashSet<String>,
) -> PathBuf {
    let base = match scan.format {
        ScanFormat::Las => {
            let stem = scan
                .path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            output_name(&stem, position, ext)
        }
        _ => output_name(&scan.strip, position, ext),
    };
    let mut name = base;
    if !taken_names.insert(name.clone()) {
        name = output_name(&format!("{}_{position}", scan.strip), position, ext);
        taken_names.insert(name.clone());
    }
    out_dir.join(name)
}

#[allow(clippy::too_many_arguments)]
/// `[trajectory, forward]`: the recorded trajectory (the pulses of delivered lines are
/// reconstructed with it) and the one the points are georeferenced with.
fn georef_strip(
    scan: &ScanFile,
    position: usize,
    [trajectory, forward]: [&Trajectory; 2],
    traj_file: &str,
    calibration: Calibration,
    source: Calibration,
    crs: &Crs,
    req: &GeorefRequest,
    taken_names: &mut std::collections::HashSet<String>,
    advance: &mut dyn FnMut(u64) -> ControlFlow<()>,
) -> Result<StripReport, PipelineError> {
    let started = Instant::now();
    let shift_s = scan.shift_s;
    let week = scan.gps_week;
    let source_id = point_source_id(&scan.strip, position);
    let ext = match req.format {
        OutputFormat::Las => "las",
        OutputFormat::Laz => "laz",
    };
    let out_path = output_path(scan, position, ext, &req.out_dir, taken_names);
    if scan.format == ScanFormat::Las {
        return georef_las_line(
            scan,
            source_id,
            [trajectory, forward],
            traj_file,
            calibration,
            source,
            &out_path,
            req,
            started,
            advance,
        );
    }
    // offsets near the data: the trajectory's first position, rounded to 1 km
    let first = trajectory.samples()[0];
    let g = crate::geodesy::WGS84.to_ecef(crate::geodesy::Geodetic {
        lat_rad: first.lat_rad,
        lon_rad: first.lon_rad,
        h_m: 0.0,
    });
    let g = crs.ellipsoid().to_geodetic(g);
    let (e0, n0) = crs
        .project(g.lat_rad, g.lon_rad)
        .map_err(|source| PipelineError::Crs {
            file: traj_file.to_string(),
            source,
        })?;
    let options = LasOptions {
        flavor: req.flavor,
        crs_wkt: crs.wkt().to_string(),
        crs_epsg: crs.epsg().map(|c| c.0),
        offset_m: [
            (e0 / 1000.0).round() * 1000.0,
            (n0 / 1000.0).round() * 1000.0,
            0.0,
        ],
        point_source_id: source_id,
        // seconds of week back to adjusted standard GPS time
        to_adjusted_gps_time_s: week
            .map(|w| w as f64 * GPS_WEEK_S - ADJUSTED_GPS_OFFSET_S)
            .unwrap_or(0.0),
        tpu_extra_bytes: false,
    };
    let writer = LasStripWriter::create(&out_path, options)?;
    let georeferencer = Georeferencer::new(forward, calibration, crs);
    let chunk_pulses = req.chunk_pulses.max(1);

    let (pulse_tx, pulse_rx) = sync_channel::<Result<Vec<Pulse>, PipelineError>>(1);
    // `None` tells the writer the strip is complete; a channel closed without it (a failure)
    // drops the writer, which removes its partial file.
    let (point_tx, point_rx) = sync_channel::<Option<Vec<GeorefPoint>>>(1);
    let mut skipped = SkipCounts::default();
    let mut pulses_read = 0u64;
    let mut time_span: Option<[f64; 2]> = None;

    // emptied buffers go back to their producers, so that memory is reused rather than freshly
    // faulted in for every chunk
    let (pulse_back_tx, pulse_back_rx) = sync_channel::<Vec<Pulse>>(2);
    let (point_back_tx, point_back_rx) = sync_channel::<Vec<GeorefPoint>>(2);
    let result: Result<LasSummary, PipelineError> = std::thread::scope(|scope| {
        // reader (opened on its own thread: a LAS reader stays on the thread that made it)
        scope.spawn(move || {
            let mut reader = match PulseStream::open(scan, trajectory, source, traj_file) {
                Ok(r) => r,
                Err(e) => {
                    let _ = pulse_tx.send(Err(e));
                    return;
                }
            };
            loop {
                let mut buf = pulse_back_rx
                    .try_recv()
                    .unwrap_or_else(|_| Vec::with_capacity(chunk_pulses));
                match reader.read_chunk(&mut buf, chunk_pulses) {
                    Ok(0) => break,
                    Ok(_) => {
                        if pulse_tx.send(Ok(buf)).is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        let _ = pulse_tx.send(Err(e));
                        break;
                    }
                }
            }
        });
        // writer
        let writer_name = out_path.display().to_string();
        let writer_handle = scope.spawn(move || -> Result<LasSummary, PipelineError> {
            let mut writer = writer;
            for msg in point_rx {
                match msg {
                    Some(mut points) => {
                        writer.write(&points)?;
                        points.clear();
                        let _ = point_back_tx.try_send(points);
                    }
                    None => return Ok(writer.finish()?),
                }
            }
            Err(PipelineError::Input {
                file: writer_name,
                message: "strip not completed; no file written".into(),
            })
        });
        let mut previous: Option<Pulse> = None;
        let mut failure: Option<PipelineError> = None;
        for msg in pulse_rx {
            let pulses = match msg {
                Ok(p) => p,
                Err(e) => {
                    failure = Some(e);
                    break;
                }
            };
            pulses_read += pulses.len() as u64;
            if let (Some(a), Some(b)) = (pulses.first(), pulses.last()) {
                let (a, b) = (a.time_s - shift_s, b.time_s - shift_s);
                time_span = Some(match time_span {
                    None => [a, b],
                    Some([x, _]) => [x, b],
                });
            }
            let mut points = point_back_rx
                .try_recv()
                .unwrap_or_else(|_| Vec::with_capacity(pulses.len()));
            skipped += georeferencer.run_chunk_parallel(&pulses, previous.as_ref(), &mut points);
            previous = pulses.last().copied();
            let flow = advance(pulses.len() as u64);
            let _ = pulse_back_tx.try_send(pulses);
            if flow.is_break() {
                // the writer sees the channel close without the end mark and removes its file
                failure = Some(PipelineError::Cancelled);
                break;
            }
            if point_tx.send(Some(points)).is_err() {
                break;
            }
        }
        end_strip(point_tx, failure, writer_handle, &out_path)
    });
    let las = result?;
    Ok(StripReport {
        input: scan.name(),
        strip: scan.strip.clone(),
        output: out_path.display().to_string(),
        point_source_id: source_id,
        pulses_read,
        points_written: las.points,
        pulses_skipped: skipped,
        bounds_m: las.bounds_m,
        time_span_s: time_span,
        time_system: scan.time_system.clone(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// A delivered LAS line re-georeferenced: its records read, their pulses recovered with the
/// source calibration, georeferenced with `calibration`, and the records written back with only
/// X, Y, Z, the scan angle (and, where the time offset changed, the GPS time) replaced. The
/// pulses are recovered with `trajectory`, the recorded one, and georeferenced with `forward`.
#[allow(clippy::too_many_arguments)]
fn georef_las_line(
    scan: &ScanFile,
    source_id: u16,
    [trajectory, forward]: [&Trajectory; 2],
    traj_file: &str,
    calibration: Calibration,
    source: Calibration,
    out_path: &Path,
    req: &GeorefRequest,
    started: Instant,
    advance: &mut dyn FnMut(u64) -> ControlFlow<()>,
) -> Result<StripReport, PipelineError> {
    let Some(line) = scan.las.clone() else {
        return Err(PipelineError::Input {
            file: scan.name(),
            message: "not a LAS line".into(),
        });
    };
    // the records are read on the reader's thread; the header is the one read when opened
    let layout = line.layout;
    let crs = &line.crs.crs;
    let writer =
        LasLineWriter::create(out_path, &line.las_header, req.format == OutputFormat::Laz)?;
    let georeferencer = Georeferencer::new(forward, calibration, crs);
    // the calibration the points were made with; one pass per point when only the boresight,
    // lever arm and range offset change (and the trajectory does not)
    let inverter = Georeferencer::new(trajectory, source, crs);
    let fused = std::ptr::eq(trajectory, forward) && inverter.fuses_with(&georeferencer);
    let chunk_pulses = req.chunk_pulses.max(1);
    // the GPS time is the corrected time: it moves with the time offset
    let time_change_s = calibration.time_offset_s - source.time_offset_s;
    // the scan angle is the beam's against the vertical: it changes with the calibration, and
    // is kept as the vendor wrote it when the calibration does not change
    let recompute_scan_angle = calibration != source;
    let scale = line.header.scale;
    let offset = line.header.offset;
    let (unit_h, unit_v) = (line.crs.horizontal_unit_m, line.crs.vertical_unit_m);
    let writer_file = out_path.display().to_string();

    type Chunk = (PointData, Batch);
    let (chunk_tx, chunk_rx) = sync_channel::<Result<Chunk, PipelineError>>(1);
    let (point_tx, point_rx) = sync_channel::<Option<(PointData, Vec<GeorefPoint>)>>(1);
    let (raw_back_tx, raw_back_rx) = sync_channel::<(PointData, Batch)>(2);
    let (point_back_tx, point_back_rx) = sync_channel::<Vec<GeorefPoint>>(2);
    let mut pulses_read = 0u64;
    let mut time_span: Option<[f64; 2]> = None;
    let result: Result<LasSummary, PipelineError> = std::thread::scope(|scope| {
        scope.spawn(move || {
            let mut stream = match PulseStream::open(scan, trajectory, source, traj_file) {
                Ok(s) => s,
                Err(e) => {
                    let _ = chunk_tx.send(Err(e));
                    return;
                }
            };
            loop {
                let (mut raw, mut batch) = match raw_back_rx.try_recv() {
                    Ok(b) => b,
                    Err(_) => match stream.las() {
                        Some(l) => (
                            l.reader.new_chunk(),
                            if fused {
                                Batch::Points(Vec::with_capacity(chunk_pulses))
                            } else {
                                Batch::Pulses(Vec::with_capacity(chunk_pulses))
                            },
                        ),
                        None => break,
                    },
                };
                let Some(l) = stream.las() else { break };
                let read = match &mut batch {
                    Batch::Points(points) => l.read_points(&mut raw, points, chunk_pulses),
                    Batch::Pulses(pulses) => l.read_chunk(&mut raw, pulses, chunk_pulses),
                };
                match read {
                    Ok(0) => break,
                    Ok(_) => {
                        if chunk_tx.send(Ok((raw, batch))).is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        let _ = chunk_tx.send(Err(e));
                        break;
                    }
                }
            }
        });
        let line = &line;
        let writer_handle = scope.spawn(move || -> Result<LasSummary, PipelineError> {
            let mut writer = writer;
            for msg in point_rx {
                let Some((mut raw, points)) = msg else {
                    return Ok(writer.finish()?);
                };
                let record_len = layout.record_len;
                let bytes = raw.resize_for(points.len());
                for (k, (rec, p)) in bytes
                    .chunks_exact_mut(record_len)
                    .zip(&points)
                    .enumerate()
                {
                    let mut h_m = p.h_m;
                    if let Some(geoid) = &line.geoid {
                        let undulation = crs
                            .unproject(p.easting_m, p.northing_m)
                            .ok()
                            .and_then(|(lat, lon)| geoid.undulation_m(lat, lon).ok())
                            .unwrap_or(f64::NAN);
                        h_m -= undulation;
                    }
                    let to_int = |v_m: f64, unit_m: f64, i: usize| {
                        let q = ((v_m / unit_m) - offset[i]) / scale[i];
                        let r = q.round();
                        (r.is_finite() && r >= i32::MIN as f64 && r <= i32::MAX as f64)
                            .then_some(r as i32)
                    };
                    let (Some(x), Some(y), Some(z)) = (
                        to_int(p.easting_m, unit_h, 0),
                        to_int(p.northing_m, unit_h, 1),
                        to_int(h_m, unit_v, 2),
                    ) else {
                        return Err(PipelineError::Input {
                            file: writer_file.clone(),
                            message: format!(
                                "a re-georeferenced point (record {k} of a chunk) at E {:.3} N {:.3} h {:.3} does not fit the file's scale and offsets",
                                p.easting_m, p.northing_m, h_m
                            ),
                        });
                    };
                    layout.set_xyz_raw(rec, [x, y, z]);
                    if recompute_scan_angle {
                        layout.set_scan_angle_deg(rec, p.scan_angle_deg);
                    }
                    if time_change_s != 0.0 {
                        let t = layout.gps_time_s(rec);
                        layout.set_gps_time_s(rec, t + time_change_s);
                    }
                }
                writer.write(&raw)?;
                let _ = point_back_tx.try_send(points);
                let _ = raw;
            }
            Err(PipelineError::Input {
                file: writer_file.clone(),
                message: "line not completed; no file written".into(),
            })
        });
        let mut previous: Option<Pulse> = None;
        let mut failure: Option<PipelineError> = None;
        for msg in chunk_rx {
            let (raw, batch) = match msg {
                Ok(c) => c,
                Err(e) => {
                    failure = Some(e);
                    break;
                }
            };
            let n = batch.len();
            let first_index = pulses_read;
            pulses_read += n as u64;
            // the span of the line's own GPS times (the corrected time)
            let (t0, t1) = batch.time_span_s(source.time_offset_s);
            if n > 0 {
                let (a, b) = (t0 - scan.shift_s, t1 - scan.shift_s);
                time_span = Some(match time_span {
                    None => [a, b],
                    Some([x, y]) => [x.min(a), y.max(b)],
                });
            }
            let mut points = point_back_rx
                .try_recv()
                .unwrap_or_else(|_| Vec::with_capacity(n));
            points.clear();
            match &batch {
                Batch::Points(delivered) => {
                    if let Err(f) =
                        inverter.regeoreference_parallel(&georeferencer, delivered, &mut points)
                    {
                        failure = Some(super::scans::invert_failure(
                            scan,
                            trajectory,
                            traj_file,
                            first_index,
                            f,
                        ));
                        break;
                    }
                }
                Batch::Pulses(pulses) => {
                    let skipped =
                        georeferencer.run_chunk_parallel(pulses, previous.as_ref(), &mut points);
                    previous = pulses.last().copied();
                    if skipped.total() > 0 || points.len() != pulses.len() {
                        failure = Some(PipelineError::Input {
                            file: scan.name(),
                            message: format!(
                                "{} of its points could not be georeferenced again ({:?}); no file written",
                                skipped.total(),
                                skipped
                            ),
                        });
                        break;
                    }
                }
            }
            let flow = advance(n as u64);
            if flow.is_break() {
                failure = Some(PipelineError::Cancelled);
                break;
            }
            let raw_for_writer = raw;
            let _ = raw_back_tx.try_send((new_like(&raw_for_writer), batch));
            if point_tx.send(Some((raw_for_writer, points))).is_err() {
                break;
            }
        }
        end_strip(point_tx, failure, writer_handle, out_path)
    });
    let las = result?;
    Ok(StripReport {
        input: scan.name(),
        strip: scan.strip.clone(),
        output: out_path.display().to_string(),
        point_source_id: source_id,
        pulses_read,
        points_written: las.points,
        pulses_skipped: SkipCounts::default(),
        bounds_m: las.bounds_m.map(|[lo, hi]| {
            [
                [lo[0] * unit_h, lo[1] * unit_h, lo[2] * unit_v],
                [hi[0] * unit_h, hi[1] * unit_h, hi[2] * unit_v],
            ]
        }),
        time_span_s: time_span,
        time_system: scan.time_system.clone(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The end of a strip's three stages: tells the writer the strip is complete unless it failed
/// (a channel closed without the end mark makes the writer remove its partial file), waits for
/// it, and gives the first failure, else what was written.
fn end_strip<T>(
    point_tx: std::sync::mpsc::SyncSender<Option<T>>,
    failure: Option<PipelineError>,
    writer: std::thread::ScopedJoinHandle<'_, Result<LasSummary, PipelineError>>,
    out_path: &Path,
) -> Result<LasSummary, PipelineError> {
    if failure.is_none() {
        let _ = point_tx.send(None);
    }
    drop(point_tx);
    let written = writer.join().unwrap_or_else(|_| {
        Err(PipelineError::Input {
            file: out_path.display().to_string(),
            message: "writer thread panicked".into(),
        })
    });
    match failure {
        Some(e) => Err(e),
        None => written,
    }
}

/// What the reader of a delivered line hands on: the points themselves (re-georeferenced in one
/// pass), or the pulses recovered from them (when the time offset or the scan-angle terms
/// change).
enum Batch {
    Points(Vec<DeliveredPoint>),
    Pulses(Vec<Pulse>),
}

impl Batch {
    fn len(&self) -> usize {
        match self {
            Batch::Points(p) => p.len(),
            Batch::Pulses(p) => p.len(),
        }
    }

    /// Earliest and latest corrected time (s of week); `(0, 0)` when empty.
    fn time_span_s(&self, time_offset_s: f64) -> (f64, f64) {
        let fold = |times: &mut dyn Iterator<Item = f64>| {
            let first = times.next().unwrap_or(0.0);
            times.fold((first, first), |(a, b), t| (a.min(t), b.max(t)))
        };
        match self {
            Batch::Points(p) => fold(&mut p.iter().map(|q| q.time_s)),
            Batch::Pulses(p) => fold(&mut p.iter().map(|q| q.time_s + time_offset_s)),
        }
    }
}

/// An empty chunk of the same record format.
fn new_like(raw: &PointData) -> PointData {
    las::PointDataBuilder::new()
        .with_format(*raw.format())
        .with_transforms(*raw.transforms())
        .build()
}
