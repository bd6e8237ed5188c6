//! Where pulses come from: one interface over the three kinds of scan file, so that `georef`,
//! `calibrate` and `report` never ask which.
//!
//! | kind | recognised by | strip id | time | calibration that made it |
//! |---|---|---|---|---|
//! | raw pulses `.lmr` (binary or CSV) | magic `LMRAW01\n` / CSV header | header `strip` | header `time_system` | none: raw |
//! | Optech CSD | its `CSD` signature | file stem | GPS seconds of week, week in the header | none: raw (its header's boresight and lever arm are the sensor's) |
//! | delivered LAS/LAZ line | `LASF` | the point source ID when every point has the same nonzero one, else the file stem | global encoding bit 0: adjusted standard GPS time or GPS seconds of week | the source calibration ([`ScanOptions::source_calibration`], else the sensor's) |
//!
//! [`ScanFile::open`] reads what every job needs first (the strip id, the time span, how the
//! times become GPS seconds of week); [`PulseStream`] then streams pulses in chunks, their times
//! in GPS seconds of week. A delivered LAS line becomes pulses by the inverted lidar equation
//! ([`crate::georef::invert`]): each point is unprojected from the file's CRS to ECEF, put back on
//! the trajectory at its GPS time, and seen from the scanner through the source calibration.
//!
//! Time bases: SBET (and a trajectory text in seconds of week) counts GPS seconds of week. A
//! LAS line in adjusted standard GPS time is shifted to seconds of the GPS week given
//! (`--gps-week`), else of the week of its first point; a line in seconds of week is taken as it
//! is (the week, when given, only names the times in messages). A point whose time lands outside
//! the trajectory stops the line with a message that names both time bases.

use super::PipelineError;
use crate::formats::las::{ADJUSTED_GPS_OFFSET_S, GPS_WEEK_S};
use crate::formats::las_crs::LasCrs;
use crate::formats::las_lines::{
    LasLineHeader, LasLineReader, LasTimeBase, LineTimes, RecordLayout,
};
use crate::formats::lmr::{Pulse, PulseReader, TimeSystem};
use crate::geodesy::crs::EpsgCode;
use crate::geodesy::geoid::Geoid;
use crate::georef::invert::{DeliveredPoint, InvertFailure};
use crate::georef::{Calibration, Georeferencer};
use crate::trajectory::Trajectory;
use las::PointData;
use nalgebra::Vector3;
use rayon::prelude::*;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Which kind of scan file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScanFormat {
    Lmr,
    Csd,
    Las,
}

impl ScanFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            ScanFormat::Lmr => "lmr",
            ScanFormat::Csd => "csd",
            ScanFormat::Las => "las",
        }
    }

    /// The kind of a file from its first bytes: `LASF` is LAS or LAZ, the CSD signature is
    /// Optech CSD, anything else is read as `.lmr` (whose reader names what is wrong).
    pub fn sniff(path: &Path) -> Result<ScanFormat, PipelineError> {
        let mut head = [0u8; 8];
        let mut f = crate::blobs::input::Input::open(path).map_err(|source| PipelineError::Io {
            file: path.display().to_string(),
            source,
        })?;
        let n = f.read(&mut head).map_err(|source| PipelineError::Io {
            file: path.display().to_string(),
            source,
        })?;
        Ok(Self::from_magic(&head[..n]))
    }

    pub fn from_magic(head: &[u8]) -> ScanFormat {
        if head.starts_with(b"LASF") {
            ScanFormat::Las
        } else if head.starts_with(&crate::formats::csd::CSD_SIGNATURE) {
            ScanFormat::Csd
        } else {
            ScanFormat::Lmr
        }
    }
}

/// What scan files other than `.lmr` need to be read.
#[derive(Clone, Debug, Default)]
pub struct ScanOptions {
    /// The GPS week of LAS times in seconds of week, or the week to count adjusted standard GPS
    /// time from (default: the week of the line's first point).
    pub gps_week: Option<u32>,
    /// The CRS of LAS lines whose file carries none.
    pub las_crs: Option<EpsgCode>,
    /// Geoid undulations, for LAS lines whose heights are orthometric.
    pub geoid: Option<Geoid>,
    /// The calibration the vendor's software made the LAS lines with (default: the sensor's).
    pub source_calibration: Option<Calibration>,
    /// The layout of a trajectory text export whose header does not say it (the column map,
    /// angle unit, time base, CRS of easting and northing).
    pub trajectory_text: Option<crate::formats::trajtext::TrajTextOptions>,
}

/// A delivered LAS line's particulars.
#[derive(Clone, Debug)]
pub struct LasLine {
    pub header: LasLineHeader,
    /// The file's own header, VLRs and EVLRs: the template of a re-georeferenced line.
    pub las_header: las::Header,
    pub layout: RecordLayout,
    pub crs: LasCrs,
    pub times: LineTimes,
    /// The geoid, where the heights are orthometric.
    pub geoid: Option<Geoid>,
}

/// One scan file, opened: what every job needs before the trajectory is read.
#[derive(Clone, Debug)]
pub struct ScanFile {
    pub path: PathBuf,
    pub format: ScanFormat,
    pub strip: String,
    /// First and last pulse time in the file's own time base (s).
    pub span_s: Option<[f64; 2]>,
    /// Added to the file's times to give GPS seconds of week (s).
    pub shift_s: f64,
    pub gps_week: Option<u32>,
    /// `gps_sow`, `gps_adjusted` (`.lmr`), or the LAS time base.
    pub time_system: String,
    /// Pulses (or points) in the file, for progress totals.
    pub pulse_estimate: u64,
    pub las: Option<LasLine>,
    /// The calibration in a CSD header.
    pub csd_calibration: Option<Calibration>,
}

fn input_error(path: &Path, message: impl Into<String>) -> PipelineError {
    PipelineError::Input {
        file: path.display().to_string(),
        message: message.into(),
    }
}

/// The file stem, for strip ids.
fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

impl ScanFile {
    /// Opens a scan file of any kind and reads its time span (the whole file once for LAS).
    pub fn open(path: &Path, options: &ScanOptions) -> Result<ScanFile, PipelineError> {
        match ScanFormat::sniff(path)? {
            ScanFormat::Lmr => Self::open_lmr(path),
            ScanFormat::Csd => Self::open_csd(path),
            ScanFormat::Las => Self::open_las(path, options),
        }
    }

    /// Opens every file, in order.
    pub fn open_all(
        paths: &[PathBuf],
        options: &ScanOptions,
    ) -> Result<Vec<ScanFile>, PipelineError> {
        paths.iter().map(|p| Self::open(p, options)).collect()
    }

    fn open_lmr(path: &Path) -> Result<ScanFile, PipelineError> {
        let (span, info) = super::georef::strip_time_span(path)?;
        let (shift_s, week) = super::georef::to_seconds_of_week(info, span.map(|s| s[0]));
        if info.time_system == TimeSystem::GpsSow && week.is_none() {
            return Err(input_error(
                path,
                "time_system gps_sow needs gps_week in the header",
            ));
        }
        let reader = PulseReader::open(path)?;
        let estimate = reader.pulse_count().unwrap_or_else(|| {
            crate::blobs::input::len(path)
                .map(|n| n / crate::formats::lmr::LMR_RECORD_BYTES as u64)
                .unwrap_or(0)
        });
        Ok(ScanFile {
            path: path.to_path_buf(),
            format: ScanFormat::Lmr,
            strip: reader.header().strip.clone(),
            span_s: span,
            shift_s,
            gps_week: week,
            time_system: info.time_system.as_str().to_string(),
            pulse_estimate: estimate,
            las: None,
            csd_calibration: None,
        })
    }

    fn open_csd(path: &Path) -> Result<ScanFile, PipelineError> {
        let reader = crate::formats::csd::CsdReader::open(path)?;
        let h = reader.header();
        let span = (h.record_count > 0).then_some([h.min_time_s, h.max_time_s]);
        Ok(ScanFile {
            path: path.to_path_buf(),
            format: ScanFormat::Csd,
            strip: stem(path),
            span_s: span,
            shift_s: 0.0,
            gps_week: Some(u32::from(h.gps_week)),
            time_system: "gps_sow".into(),
            pulse_estimate: u64::from(h.record_count),
            las: None,
            csd_calibration: Some(h.calibration()),
        })
    }

    fn open_las(path: &Path, options: &ScanOptions) -> Result<ScanFile, PipelineError> {
        let file = path.display().to_string();
        let reader = LasLineReader::open(path)?;
        let header = reader.summary().clone();
        let (las_header, layout) = (reader.header().clone(), reader.layout());
        let crs = match crate::formats::las_crs::crs_of_las(reader.header(), &file)? {
            Some(crs) => crs,
            None => match options.las_crs {
                Some(code) => LasCrs::given(code, "given with --las-crs").map_err(|source| {
                    PipelineError::Crs {
                        file: file.clone(),
                        source,
                    }
                })?,
                None => {
                    return Err(input_error(
                        path,
                        "the file carries no CRS (no WKT VLR, no GeoTIFF keys); give it with --las-crs EPSG:N",
                    ));
                }
            },
        };
        let orthometric = matches!(
            crs.vertical,
            crate::formats::las_crs::VerticalDatum::Orthometric { .. }
        );
        if let crate::formats::las_crs::VerticalDatum::Orthometric { name, .. } = &crs.vertical
            && options.geoid.is_none()
        {
            return Err(input_error(
                path,
                format!(
                    "heights are orthometric ({name}), but lidarmill works on ellipsoidal heights: give a geoid (--geoid GRID.gtx, or --geoid 31.2m for a constant undulation)"
                ),
            ));
        }
        let times = reader.scan_times()?;
        let (shift_s, week) = match header.time_base {
            LasTimeBase::WeekSeconds => (0.0, options.gps_week),
            LasTimeBase::AdjustedStandard => {
                let week = options.gps_week.or_else(|| {
                    times
                        .first_s
                        .map(|t| ((t + ADJUSTED_GPS_OFFSET_S) / GPS_WEEK_S).floor().max(0.0) as u32)
                });
                match week {
                    Some(w) => (ADJUSTED_GPS_OFFSET_S - f64::from(w) * GPS_WEEK_S, Some(w)),
                    None => (0.0, None),
                }
            }
        };
        let strip = match times.point_source_id {
            Some(id) if id != 0 => id.to_string(),
            _ => stem(path),
        };
        Ok(ScanFile {
            path: path.to_path_buf(),
            format: ScanFormat::Las,
            strip,
            span_s: times.span_s,
            shift_s,
            gps_week: week,
            time_system: match header.time_base {
                LasTimeBase::AdjustedStandard => "gps_adjusted".into(),
                LasTimeBase::WeekSeconds => "gps_sow".into(),
            },
            pulse_estimate: header.points,
            las: Some(LasLine {
                header,
                las_header,
                layout,
                crs,
                times,
                geoid: if orthometric {
                    options.geoid.clone()
                } else {
                    None
                },
            }),
            csd_calibration: None,
        })
    }

    /// The file's name for messages.
    pub fn name(&self) -> String {
        self.path.display().to_string()
    }

    /// A time of this file in words, in its own base and as GPS seconds of week.
    pub fn describe_time(&self, own_time_s: f64) -> String {
        let sow = own_time_s + self.shift_s;
        match (self.time_system.as_str(), self.gps_week) {
            ("gps_adjusted", Some(w)) => format!(
                "GPS time {own_time_s:.6} s (adjusted standard GPS time; {sow:.6} s of GPS week {w})"
            ),
            ("gps_adjusted", None) => {
                format!("GPS time {own_time_s:.6} s (adjusted standard GPS time)")
            }
            (_, Some(w)) => format!("GPS time {own_time_s:.6} s (seconds of GPS week {w})"),
            _ => format!("GPS time {own_time_s:.6} s (seconds of the GPS week)"),
        }
    }
}

/// Pulses of one scan file, in chunks, times in GPS seconds of week.
pub struct PulseStream<'a> {
    inner: Inner<'a>,
}

enum Inner<'a> {
    Lmr {
        reader: PulseReader<'static>,
        shift_s: f64,
    },
    Csd {
        reader: crate::formats::csd::CsdReader<'static>,
        records: Vec<crate::formats::csd::CsdRecord>,
    },
    Las(Box<LasPulses<'a>>),
}

impl<'a> PulseStream<'a> {
    /// Opens the pulses of `scan`. A LAS line is inverted on `trajectory` with `source` (the
    /// calibration its points were made with), and `trajectory_file` names the trajectory in
    /// messages.
    pub fn open(
        scan: &'a ScanFile,
        trajectory: &'a Trajectory,
        source: Calibration,
        trajectory_file: &str,
    ) -> Result<PulseStream<'a>, PipelineError> {
        let inner = match scan.format {
            ScanFormat::Lmr => Inner::Lmr {
                reader: PulseReader::open(&scan.path)?,
                shift_s: scan.shift_s,
            },
            ScanFormat::Csd => Inner::Csd {
                reader: crate::formats::csd::CsdReader::open(&scan.path)?,
                records: Vec::new(),
            },
            ScanFormat::Las => Inner::Las(Box::new(LasPulses::open(
                scan,
                trajectory,
                source,
                trajectory_file,
            )?)),
        };
        Ok(PulseStream { inner })
    }

    /// Reads up to about `max` pulses into `out` (contents replaced); 0 at the end. A CSD record
    /// gives one pulse per return, so a chunk may hold up to four times `max`.
    pub fn read_chunk(&mut self, out: &mut Vec<Pulse>, max: usize) -> Result<usize, PipelineError> {
        match &mut self.inner {
            Inner::Lmr { reader, shift_s } => {
                let n = reader.read_chunk(out, max)?;
                if *shift_s != 0.0 {
                    for p in out.iter_mut() {
                        p.time_s += *shift_s;
                    }
                }
                Ok(n)
            }
            Inner::Csd { reader, records } => {
                out.clear();
                while out.is_empty() {
                    if reader.read_chunk(records, max)? == 0 {
                        return Ok(0);
                    }
                    for r in records.iter() {
                        r.pulses(out);
                    }
                }
                Ok(out.len())
            }
            Inner::Las(las) => {
                let mut raw = las.reader.new_chunk();
                las.read_chunk(&mut raw, out, max)
            }
        }
    }

    /// The delivered LAS line behind this stream, for the re-georeferenced output.
    pub fn las(&mut self) -> Option<&mut LasPulses<'a>> {
        match &mut self.inner {
            Inner::Las(l) => Some(l),
            _ => None,
        }
    }
}

/// A delivered LAS line read as pulses: its records, and the measurements behind them.
pub struct LasPulses<'a> {
    pub reader: LasLineReader,
    scan: &'a ScanFile,
    line: &'a LasLine,
    trajectory: &'a Trajectory,
    inverter: Georeferencer<'a>,
    trajectory_file: String,
}

impl<'a> LasPulses<'a> {
    fn open(
        scan: &'a ScanFile,
        trajectory: &'a Trajectory,
        source: Calibration,
        trajectory_file: &str,
    ) -> Result<LasPulses<'a>, PipelineError> {
        let line = scan
            .las
            .as_ref()
            .ok_or_else(|| input_error(&scan.path, "not a LAS line"))?;
        Ok(LasPulses {
            reader: LasLineReader::open(&scan.path)?,
            scan,
            line,
            trajectory,
            inverter: Georeferencer::new(trajectory, source, &line.crs.crs),
            trajectory_file: trajectory_file.to_string(),
        })
    }

    pub fn line(&self) -> &LasLine {
        self.line
    }

    pub fn layout(&self) -> RecordLayout {
        self.reader.layout()
    }

    /// Reads up to `max` records into `raw` and the points they hold into `points` (one each,
    /// in order; ECEF, times in seconds of week), for [`Georeferencer::regeoreference_parallel`].
    pub fn read_points(
        &mut self,
        raw: &mut PointData,
        points: &mut Vec<DeliveredPoint>,
        max: usize,
    ) -> Result<usize, PipelineError> {
        let first_index = self.reader.points_read();
        let n = self.reader.read_chunk(raw, max)?;
        points.clear();
        if n == 0 {
            return Ok(0);
        }
        decode_records(
            raw,
            self.reader.layout(),
            self.line,
            self.scan.shift_s,
            points,
        )
        .map_err(|f| self.failure(first_index, f))?;
        Ok(n)
    }

    /// A point that failed, as an error naming the file, the point and its time in both bases.
    fn failure(&self, first_index: u64, failure: PointFailure) -> PipelineError {
        match failure {
            PointFailure::Decode(k, message) => PipelineError::Input {
                file: self.scan.name(),
                message: format!("point {}: {message}", first_index + k as u64),
            },
            PointFailure::Invert(f) => invert_failure(
                self.scan,
                self.trajectory,
                &self.trajectory_file,
                first_index,
                f,
            ),
        }
    }

    /// Reads up to `max` records into `raw` and their pulses into `pulses` (one each, in order).
    pub fn read_chunk(
        &mut self,
        raw: &mut PointData,
        pulses: &mut Vec<Pulse>,
        max: usize,
    ) -> Result<usize, PipelineError> {
        let first_index = self.reader.points_read();
        let n = self.reader.read_chunk(raw, max)?;
        pulses.clear();
        if n == 0 {
            return Ok(0);
        }
        invert_records(
            raw,
            self.reader.layout(),
            self.line,
            self.scan.shift_s,
            self.trajectory,
            &self.inverter,
            pulses,
        )
        .map_err(|f| self.failure(first_index, f))?;
        Ok(n)
    }
}

/// A point of `scan` that has no trajectory (the `f.index`-th after point `first_index`), as an
/// error naming the file, the point, its time in both bases and what the trajectory covers.
pub fn invert_failure(
    scan: &ScanFile,
    trajectory: &Trajectory,
    trajectory_file: &str,
    first_index: u64,
    f: InvertFailure,
) -> PipelineError {
    let own = f.time_s - scan.shift_s;
    PipelineError::Input {
        file: scan.name(),
        message: format!(
            "point {}: {} is {} the trajectory ({trajectory_file} covers {:.3} to {:.3} s of the GPS week); is the time base or the week (--gps-week) right, and is it this flight's trajectory?",
            first_index + f.index as u64,
            scan.describe_time(own),
            if f.in_gap {
                "inside a gap of"
            } else {
                "outside"
            },
            trajectory.start_s(),
            trajectory.end_s(),
        ),
    }
}

/// Points per parallel task of [`invert_records`].
const DECODE_TASK: usize = 8 * 1024;

/// Why a record gave no pulse.
enum PointFailure {
    /// The record's index in the chunk and what is wrong with it.
    Decode(usize, String),
    Invert(InvertFailure),
}

/// Decodes records (coordinates to metres, orthometric heights to ellipsoidal, unprojected to
/// ECEF, times shifted to seconds of week) and inverts them into pulses, in one parallel pass:
/// each task decodes its block into a buffer of its own and inverts it at once, so the points
/// never cross memory twice.
fn invert_records(
    raw: &PointData,
    layout: RecordLayout,
    line: &LasLine,
    shift_s: f64,
    trajectory: &Trajectory,
    inverter: &Georeferencer<'_>,
    out: &mut Vec<Pulse>,
) -> Result<(), PointFailure> {
    let records = raw.raw_bytes();
    let n = records.len() / layout.record_len;
    out.clear();
    out.resize(n, Pulse::default());
    out.par_chunks_mut(DECODE_TASK)
        .enumerate()
        .try_for_each(|(task, slots)| {
            let first = task * DECODE_TASK;
            let block =
                &records[first * layout.record_len..(first + slots.len()) * layout.record_len];
            let mut points = vec![DeliveredPoint::default(); slots.len()];
            decode_block(block, layout, line, shift_s, first, &mut points)?;
            let mut cursor = trajectory.cursor();
            for (k, (slot, point)) in slots.iter_mut().zip(&points).enumerate() {
                *slot = inverter.invert_point(&mut cursor, point).map_err(|why| {
                    PointFailure::Invert(InvertFailure {
                        index: first + k,
                        time_s: point.time_s,
                        in_gap: why == crate::trajectory::Lookup::InGap,
                    })
                })?;
            }
            Ok(())
        })
}

/// Decodes records into delivered points, in parallel ([`decode_block`]).
fn decode_records(
    raw: &PointData,
    layout: RecordLayout,
    line: &LasLine,
    shift_s: f64,
    out: &mut Vec<DeliveredPoint>,
) -> Result<(), PointFailure> {
    let records = raw.raw_bytes();
    let n = records.len() / layout.record_len;
    out.clear();
    out.resize(n, DeliveredPoint::default());
    out.par_chunks_mut(DECODE_TASK)
        .enumerate()
        .try_for_each(|(task, slots)| {
            let first = task * DECODE_TASK;
            let block =
                &records[first * layout.record_len..(first + slots.len()) * layout.record_len];
            decode_block(block, layout, line, shift_s, first, slots)
        })
}

/// One block of records (the first is record `first` of the chunk) into delivered points:
/// X, Y, Z scaled, offset and converted to metres, heights made ellipsoidal with the geoid
/// where the file's are orthometric, unprojected to ECEF; GPS times shifted to seconds of week.
fn decode_block(
    block: &[u8],
    layout: RecordLayout,
    line: &LasLine,
    shift_s: f64,
    first: usize,
    out: &mut [DeliveredPoint],
) -> Result<(), PointFailure> {
    let h = &line.header;
    let (unit_h, unit_v) = (line.crs.horizontal_unit_m, line.crs.vertical_unit_m);
    let crs = &line.crs.crs;
    let mut enh = Vec::with_capacity(out.len());
    for rec in block.chunks_exact(layout.record_len) {
        let [x, y, z] = layout.xyz_raw(rec);
        enh.push((
            (f64::from(x) * h.scale[0] + h.offset[0]) * unit_h,
            (f64::from(y) * h.scale[1] + h.offset[1]) * unit_h,
            (f64::from(z) * h.scale[2] + h.offset[2]) * unit_v,
        ));
    }
    if let Some(geoid) = &line.geoid {
        for (k, p) in enh.iter_mut().enumerate() {
            let (lat_rad, lon_rad) = crs
                .unproject(p.0, p.1)
                .map_err(|e| PointFailure::Decode(first + k, e.to_string()))?;
            let undulation_m = geoid
                .undulation_m(lat_rad, lon_rad)
                .map_err(|e| PointFailure::Decode(first + k, e.to_string()))?;
            p.2 += undulation_m;
        }
    }
    crs.unproject_to_ecef_in_place(&mut enh);
    for (k, ((slot, rec), p)) in out
        .iter_mut()
        .zip(block.chunks_exact(layout.record_len))
        .zip(&enh)
        .enumerate()
    {
        if !p.0.is_finite() {
            let [x, y, _] = layout.xyz_raw(rec);
            return Err(PointFailure::Decode(
                first + k,
                format!(
                    "X {} Y {} cannot be unprojected from {}",
                    f64::from(x) * h.scale[0] + h.offset[0],
                    f64::from(y) * h.scale[1] + h.offset[1],
                    crs.label()
                ),
            ));
        }
        let t = layout.gps_time_s(rec);
        if !t.is_finite() {
            return Err(PointFailure::Decode(
                first + k,
                format!("GPS time {t} is not a finite number"),
            ));
        }
        let (return_number, number_of_returns) = layout.returns(rec);
        *slot = DeliveredPoint {
            ecef_m: Vector3::new(p.0, p.1, p.2),
            time_s: t + shift_s,
            intensity: layout.intensity(rec),
            return_number,
            number_of_returns,
        };
    }
    Ok(())
}

/// Whether every scan is a CSD file (which carries its own trajectory).
pub fn all_csd(scans: &[ScanFile]) -> bool {
    !scans.is_empty() && scans.iter().all(|s| s.format == ScanFormat::Csd)
}

/// Reads the trajectory that CSD files carry: each record's pose, kept at most every
/// [`CSD_TRAJECTORY_STEP_S`] (the rate of an SBET), within `windows` (s of week).
pub fn csd_trajectory(
    scans: &[ScanFile],
) -> Result<Vec<crate::trajectory::TrajectorySample>, PipelineError> {
    let mut samples: Vec<crate::trajectory::TrajectorySample> = Vec::new();
    let mut records = Vec::new();
    for scan in scans {
        let mut reader = crate::formats::csd::CsdReader::open(&scan.path)?;
        let mut last: Option<crate::trajectory::TrajectorySample> = None;
        while reader.read_chunk(&mut records, 1 << 16)? > 0 {
            for r in &records {
                let s = r.trajectory_sample();
                let keep = samples
                    .last()
                    .is_none_or(|k| s.time_s >= k.time_s + CSD_TRAJECTORY_STEP_S);
                if keep {
                    samples.push(s);
                    last = None;
                } else {
                    last = Some(s);
                }
            }
        }
        // the file's last pose closes its span
        if let Some(s) = last
            && samples.last().is_none_or(|k| s.time_s > k.time_s)
        {
            samples.push(s);
        }
    }
    samples.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
    samples.dedup_by(|a, b| a.time_s <= b.time_s);
    Ok(samples)
}

/// Spacing of the trajectory kept from CSD records (s): 200 Hz, an SBET's rate; the poses in
/// between are interpolated as from an SBET.
pub const CSD_TRAJECTORY_STEP_S: f64 = 0.005;

/// A sensor configuration from a CSD file's header: its boresight and lever arm, and the
/// defaults of `sensor.json` for the rest (FORMATS.md section 4).
pub fn csd_sensor(path: &Path) -> Result<crate::formats::sensor::SensorConfig, PipelineError> {
    let reader = crate::formats::csd::CsdReader::open(path)?;
    let c = reader.header().calibration();
    let json = serde_json::json!({
        "name": format!("Optech CSD {}", stem(path)),
        "lever_arm_m": <[f64; 3]>::from(c.lever_arm_body_m),
        "boresight_deg": {
            "roll": c.boresight_roll_rad.to_degrees(),
            "pitch": c.boresight_pitch_rad.to_degrees(),
            "heading": c.boresight_heading_rad.to_degrees(),
        },
        "range_offset_m": c.range_offset_m,
        "scanner": {"pattern": "line", "fov_deg": 60, "pulse_rate_hz": 100000, "scan_rate_hz": 50},
    });
    Ok(crate::formats::sensor::SensorConfig::from_json_str(
        &path.display().to_string(),
        &json.to_string(),
    )?)
}

/// What `lidarmill pulses` was asked to do.
#[derive(Clone, Debug)]
pub struct PulsesRequest {
    pub sensor: crate::formats::sensor::SensorConfig,
    /// Empty: the scans' own trajectory (CSD).
    pub trajectory_path: PathBuf,
    pub inputs: ScanOptions,
    pub csv: bool,
    pub out_dir: PathBuf,
    pub scans: Vec<PathBuf>,
}

/// One written pulse file.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PulsesWritten {
    pub input: String,
    pub output: String,
    pub strip: String,
    pub pulses: u64,
}

/// Writes the pulses of every scan as `.lmr` (binary, or its CSV form), in GPS seconds of
/// week: `DIR/<input file stem>.lmr` (`.csv`).
pub fn run_pulses(req: &PulsesRequest) -> Result<Vec<PulsesWritten>, PipelineError> {
    use crate::formats::lmr::{LmrHeader, LmrWriter};
    use std::io::Write;
    let scans = ScanFile::open_all(&req.scans, &req.inputs)?;
    let source = req
        .inputs
        .source_calibration
        .unwrap_or_else(|| Calibration::from(&req.sensor));
    let flight = super::georef::prepare_flight(
        &scans,
        &req.trajectory_path,
        req.inputs.trajectory_text.as_ref(),
        crate::geodesy::crs::CrsSpec::Auto,
        &source,
    )?;
    let traj_file = super::georef::trajectory_label(&req.trajectory_path, &scans);
    std::fs::create_dir_all(&req.out_dir).map_err(|source| PipelineError::Io {
        file: req.out_dir.display().to_string(),
        source,
    })?;
    let mut written = Vec::new();
    for scan in &scans {
        let Some(week) = scan.gps_week else {
            return Err(input_error(
                &scan.path,
                "its times are seconds of an unknown GPS week: give --gps-week to write them as .lmr",
            ));
        };
        let header = LmrHeader {
            time_system: TimeSystem::GpsSow,
            gps_week: Some(week),
            strip: scan.strip.clone(),
            sensor: Some(req.sensor.name.clone()),
            extra: serde_json::Map::new(),
        };
        let ext = if req.csv { "csv" } else { "lmr" };
        let out = req.out_dir.join(format!("{}.{ext}", stem(&scan.path)));
        let mut stream = PulseStream::open(scan, &flight.trajectory, source, &traj_file)?;
        let mut buf = Vec::new();
        let mut count = 0u64;
        let out_name = out.display().to_string();
        let io = |source| PipelineError::Io {
            file: out_name.clone(),
            source,
        };
        if req.csv {
            let partial = out.with_extension("csv.partial");
            let mut w = std::io::BufWriter::new(std::fs::File::create(&partial).map_err(io)?);
            let mut first = true;
            while stream.read_chunk(&mut buf, 1 << 19)? > 0 {
                if first {
                    crate::formats::lmr::write_lmr_csv_to(&mut w, &header, &buf).map_err(io)?;
                    first = false;
                } else {
                    for p in &buf {
                        writeln!(
                            w,
                            "{},{},{},{},{},{},{}",
                            p.time_s,
                            p.range_m,
                            p.scan_angle_rad,
                            p.along_angle_rad,
                            p.intensity,
                            p.return_number,
                            p.number_of_returns
                        )
                        .map_err(io)?;
                    }
                }
                count += buf.len() as u64;
            }
            if first {
                crate::formats::lmr::write_lmr_csv_to(&mut w, &header, &[]).map_err(io)?;
            }
            w.flush().map_err(io)?;
            drop(w);
            std::fs::rename(&partial, &out).map_err(io)?;
        } else {
            let mut w = LmrWriter::create(&out, &header)?;
            while stream.read_chunk(&mut buf, 1 << 19)? > 0 {
                w.write(&buf)?;
                count += buf.len() as u64;
            }
            w.finish()?;
        }
        written.push(PulsesWritten {
            input: scan.name(),
            output: out.display().to_string(),
            strip: scan.strip.clone(),
            pulses: count,
        });
    }
    Ok(written)
}
