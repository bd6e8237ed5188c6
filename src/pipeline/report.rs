//! `lidarmill report`: the accuracy and QC report of a flight, as `report.json`, `report.html`
//! and PNG plots (schema in [`crate::report`]).
//!
//! The strips stream once, chunk by chunk (a reader thread decodes, the calling thread
//! georeferences in parallel): with a calibration, every chunk is georeferenced twice, with the
//! sensor's values ("before") and with the calibration ("after"), and both point sets feed their
//! own accumulators: a cell grid per strip (interswath, intraswath, ground height), the check
//! point neighbourhoods, the points inside the target polygons, and the cross-track extent of
//! each strip. The propagated uncertainty is computed for every `tpu_sample_every`-th pulse (every
//! pulse with `--tpu`, which also writes `<strip>_tpu.las` with the sigmas as extra bytes).
//!
//! Memory does not grow with the block: when a strip has been read, its cells are reduced to
//! their planes ([`crate::report::interswath::cell_planes`]) and spilled to a file in
//! `OUT/.cells-<phase>.partial/` (removed at the end), its intraswath figures and ground height
//! taken first; the strip pairs are then compared two strips at a time, read back from those
//! files (only pairs that share a tile of 64 x 64 cells), and each pair's cells are dropped once
//! its swath separation image is drawn. What stays is one strip's grids, one pair's planes, the
//! smooth cells' differences (8 bytes each) and the plots.
//!
//! The strips' time spans, the trajectory windows and the CRS come from
//! [`super::georef::prepare_flight`], as for `lidarmill georef`.

use super::georef::{
    PreparedFlight, StripSpan, output_name, point_source_id, prepare_flight, strip_trajectory,
    write_atomically,
};
use super::scans::{PulseStream, ScanFile, ScanOptions};
use super::{PipelineError, Progress};
use crate::formats::calibration::CalibrationFile;
use crate::formats::checkpoints::{CheckPoint, parse_checkpoints_csv};
use crate::formats::las::{
    ADJUSTED_GPS_OFFSET_S, GPS_WEEK_S, LasFlavor, LasOptions, LasStripWriter,
};
use crate::formats::lmr::{FLAG_NO_RETURN, Pulse};
use crate::formats::rinex::RinexScanner;
use crate::formats::sensor::SensorConfig;
use crate::formats::trajectory_file::read_trajectory_accuracy;
use crate::geodesy::crs::{Crs, CrsSpec};
use crate::geodesy::{Ecef, Geodetic, WGS84, ned_to_ecef};
use crate::georef::{Calibration, GeorefPoint, Georeferencer, SkipCounts};
use crate::report::base_qc::{BaseQcLimits, base_qc};
use crate::report::checkpoints::CheckpointAccumulator;
use crate::report::interswath::{
    CellCriteria, DiffStats, LBS_INTERSWATH_RMSDZ_M, SpilledStrips, cell_planes, verdicts,
};
use crate::report::intraswath::{
    IntraswathStats, LBS_INTRASWATH_MAX_DIFF_M, intraswath, quantile_sorted,
};
use crate::report::render::canvas::{Canvas, WHITE};
use crate::report::render::html::render_html;
use crate::report::render::plot::{Chart, Series, Style, swath_separation_image};
use crate::report::surface::CellGrid;
use crate::report::targets::{TargetPolygon, apex_of_points, ridge_of_profile};
use crate::report::tpu::{SmrmsgTable, TpuBins, TpuSigmas, point_sigma_m};
use crate::report::{
    Accuracy, CalibrationEvidence, Comparison, FlightSummary, Inputs, Interswath, PairSummary,
    PlotRef, Report, Settings, StripIntraswath, StripSummary, TargetEvidence, TargetMeasure,
    TpuReport, TrajectorySummary, compass,
};
use crate::trajectory::{Lookup, Trajectory};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::time::Instant;

/// Points kept per target and strip for the profiles.
const MAX_TARGET_POINTS: usize = 200_000;
/// A target needs this many points in each of two strips to be compared.
const MIN_TARGET_POINTS: usize = 20;
/// Points per cell and strip the automatic cell size aims at.
const POINTS_PER_CELL: f64 = 16.0;

/// Tunable measurement settings.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    /// Grid cell (m); `None` chooses one from the expected point density (about 16 points a cell).
    pub cell_m: Option<f64>,
    pub criteria: CellCriteria,
    /// A strip pair needs this many common cells to count as overlapping.
    pub min_overlap_cells: usize,
    /// The check points' own vertical accuracy (m), for ASPRS 2023.
    pub checkpoint_sigma_m: f64,
    pub base_limits: BaseQcLimits,
    /// TPU for every n-th pulse in the summary (1 with `--tpu`).
    pub tpu_sample_every: u64,
    /// Keeps every strip pair's cells in the result ([`PairOverlap::cells`]), for a look at
    /// the cells themselves; memory then grows with the block. Off, a pair's cells are
    /// dropped once its swath separation image is drawn.
    ///
    /// [`PairOverlap::cells`]: crate::report::interswath::PairOverlap::cells
    pub keep_pair_cells: bool,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            cell_m: None,
            criteria: CellCriteria::default(),
            min_overlap_cells: 10,
            checkpoint_sigma_m: 0.0,
            base_limits: BaseQcLimits::default(),
            tpu_sample_every: 4,
            keep_pair_cells: false,
        }
    }
}

/// What `lidarmill report` was asked to do.
#[derive(Clone, Debug)]
pub struct ReportRequest {
    pub sensor: SensorConfig,
    pub sensor_path: PathBuf,
    pub calibration: Option<(CalibrationFile, PathBuf)>,
    pub trajectory_path: PathBuf,
    /// The trajectory of the delivered product (the first phase: the calibration's, or the
    /// sensor's values without one) when it is not `trajectory_path`: the strip adjustment's
    /// corrected SBET, which goes with the calibration estimated with it. The "before" phase
    /// and the pulses of delivered lines keep `trajectory_path`.
    pub corrected_trajectory_path: Option<PathBuf>,
    /// The strip adjustment's `trajectory_corrections.csv`: its lines' corrections are
    /// summarized and plotted over time.
    pub trajectory_corrections_path: Option<PathBuf>,
    pub smrmsg_path: Option<PathBuf>,
    pub checkpoints_path: Option<PathBuf>,
    pub targets_path: Option<PathBuf>,
    pub base_path: Option<PathBuf>,
    /// Write `<strip>_tpu.las` with per-point sigmas.
    pub tpu_las: bool,
    pub crs: CrsSpec,
    pub out_dir: PathBuf,
    pub scans: Vec<PathBuf>,
    pub chunk_pulses: usize,
    pub options: ReportOptions,
    /// How to read scan files other than `.lmr` (LAS lines, CSD).
    pub inputs: ScanOptions,
}

fn input_err(file: &Path, message: impl Into<String>) -> PipelineError {
    PipelineError::Input {
        file: file.display().to_string(),
        message: message.into(),
    }
}

fn io_err(file: &Path) -> impl Fn(std::io::Error) -> PipelineError + '_ {
    move |source| PipelineError::Io {
        file: file.display().to_string(),
        source,
    }
}

/// Per strip: the line it flew and the extent of its points across it.
#[derive(Clone, Debug, Default)]
struct StripGeometry {
    start_m: [f64; 2],
    /// Unit vector to starboard of the course (E, N).
    right: [f64; 2],
    min_cross_m: f64,
    max_cross_m: f64,
    points: u64,
}

impl StripGeometry {
    fn add(&mut self, e: f64, n: f64) {
        let d = (e - self.start_m[0]) * self.right[0] + (n - self.start_m[1]) * self.right[1];
        if self.points == 0 {
            self.min_cross_m = d;
            self.max_cross_m = d;
        } else {
            self.min_cross_m = self.min_cross_m.min(d);
            self.max_cross_m = self.max_cross_m.max(d);
        }
        self.points += 1;
    }
}

/// Everything measured on one georeferencing of the flight.
struct Phase {
    calibration: Calibration,
    source: String,
    /// Per strip: its cells while it is read (a strip read is spilled to `spilled` and its
    /// grid emptied, so that memory does not grow with the block).
    grids: Vec<CellGrid>,
    spilled: SpilledStrips,
    intraswath: Vec<IntraswathStats>,
    checkpoints: CheckpointAccumulator,
    checkpoint_bbox_m: [f64; 4],
    /// Per target, per strip: points inside the polygon.
    target_points: Vec<Vec<Vec<[f64; 3]>>>,
    geometry: Vec<StripGeometry>,
}

impl Phase {
    fn add(&mut self, strip: usize, points: &[GeorefPoint], targets: &[TargetPolygon]) {
        let bb = self.checkpoint_bbox_m;
        let check = !self.checkpoints.is_empty();
        let grid = &mut self.grids[strip];
        let geometry = &mut self.geometry[strip];
        for p in points {
            let (e, n, h) = (p.easting_m, p.northing_m, p.h_m);
            grid.add(e, n, h);
            geometry.add(e, n);
            if check && e >= bb[0] && e <= bb[2] && n >= bb[1] && n <= bb[3] {
                self.checkpoints.add(e, n, h);
            }
            for (t, target) in targets.iter().enumerate() {
                if target.contains(e, n) {
                    let v = &mut self.target_points[t][strip];
                    if v.len() < MAX_TARGET_POINTS {
                        v.push([e, n, h]);
                    }
                }
            }
        }
    }
}

/// A TPU result of one pulse.
#[derive(Clone, Copy, Debug)]
struct PulseSigma {
    time_s: f64,
    scan_angle_deg: f64,
    horizontal_m: f32,
    vertical_m: f32,
}

/// The sigmas of every `every`-th pulse that has a pose.
fn pulse_sigmas(
    trajectory: &Trajectory,
    calibration: &Calibration,
    sigmas: &TpuSigmas,
    smrmsg: &SmrmsgTable,
    pulses: &[Pulse],
    every: u64,
    first_index: u64,
) -> Vec<PulseSigma> {
    const TASK: usize = 16 * 1024;
    pulses
        .par_chunks(TASK)
        .enumerate()
        .flat_map_iter(|(task, chunk)| {
            let mut cursor = trajectory.cursor();
            let mut out = Vec::with_capacity(chunk.len() / every as usize + 1);
            for (k, pulse) in chunk.iter().enumerate() {
                let index = first_index + (task * TASK + k) as u64;
                if !index.is_multiple_of(every) || pulse.flags & FLAG_NO_RETURN != 0 {
                    continue;
                }
                let time_s = pulse.time_s + calibration.time_offset_s;
                let Lookup::Inside { index: i, fraction } = cursor.lookup(time_s) else {
                    continue;
                };
                let pose = trajectory.pose_at(i, fraction);
                let s = trajectory.samples()[i];
                let body_to_ned = ned_to_ecef(s.lat_rad, s.lon_rad).transpose() * pose.body_to_ecef;
                let sig = match smrmsg.at(time_s) {
                    Some(r) if !smrmsg.is_empty() => sigmas.with_smrmsg(&r),
                    _ => *sigmas,
                };
                let (h, v) = point_sigma_m(
                    &body_to_ned,
                    calibration,
                    pulse.range_m,
                    f64::from(pulse.scan_angle_rad),
                    f64::from(pulse.along_angle_rad),
                    &sig,
                );
                let theta = calibration.scan_angle_scale * f64::from(pulse.scan_angle_rad)
                    + calibration.scan_angle_offset_rad;
                out.push(PulseSigma {
                    time_s,
                    scan_angle_deg: theta.to_degrees(),
                    horizontal_m: h as f32,
                    vertical_m: v as f32,
                });
            }
            out
        })
        .collect()
}

/// Matches points (a subsequence of the pulses, same order) to their pulses' sigmas by time.
fn match_sigmas(points: &[GeorefPoint], sigmas: &[PulseSigma]) -> Vec<[f32; 2]> {
    let mut out = Vec::with_capacity(points.len());
    let mut j = 0;
    for p in points {
        while j < sigmas.len() && sigmas[j].time_s < p.time_s {
            j += 1;
        }
        match sigmas.get(j) {
            Some(s) if s.time_s == p.time_s => {
                out.push([s.horizontal_m, s.vertical_m]);
                j += 1;
            }
            _ => out.push([f32::NAN; 2]),
        }
    }
    out
}

/// The cell size for an expected density: about [`POINTS_PER_CELL`] points, rounded up to 0.5 m.
fn auto_cell_m(density_per_m2: f64) -> f64 {
    if !(density_per_m2.is_finite() && density_per_m2 > 0.0) {
        return 2.0;
    }
    ((POINTS_PER_CELL / density_per_m2).sqrt() * 2.0)
        .ceil()
        .max(1.0)
        / 2.0
}

/// Expected point density of the first strip: pulse rate over speed times swath, the swath from
/// the ground height of its first pulses.
fn expected_density(
    req: &ReportRequest,
    scans: &[ScanFile],
    flight: &PreparedFlight,
    calibration: &Calibration,
    source: Calibration,
) -> Result<f64, PipelineError> {
    let Some(scan) = scans.first() else {
        return Ok(0.0);
    };
    let span = flight.spans[0];
    let trajectory = strip_trajectory(
        &flight.trajectory,
        span.span_s,
        span.shift_s,
        calibration,
        &req.trajectory_path.display().to_string(),
    )?;
    let traj_file = super::georef::trajectory_label(&req.trajectory_path, scans);
    let mut reader = PulseStream::open(scan, &trajectory, source, &traj_file)?;
    let mut pulses = Vec::new();
    reader.read_chunk(&mut pulses, 20_000)?;
    let g = Georeferencer::new(&trajectory, *calibration, &flight.crs);
    let mut points = Vec::new();
    g.run_chunk(&pulses, None, &mut points);
    if points.len() < 10 {
        return Ok(0.0);
    }
    let mut h: Vec<f64> = points.iter().map(|p| p.h_m).collect();
    h.sort_by(f64::total_cmp);
    let ground_m = quantile_sorted(&h, 0.5);
    let s = trajectory.samples();
    let mid = s[s.len() / 2];
    let agl_m = (mid.h_m - ground_m).max(1.0);
    // speed from the trajectory's ends
    let a = WGS84.to_ecef(Geodetic {
        lat_rad: s[0].lat_rad,
        lon_rad: s[0].lon_rad,
        h_m: s[0].h_m,
    });
    let b = WGS84.to_ecef(Geodetic {
        lat_rad: s[s.len() - 1].lat_rad,
        lon_rad: s[s.len() - 1].lon_rad,
        h_m: s[s.len() - 1].h_m,
    });
    let speed_mps = (b.0 - a.0).norm() / (s[s.len() - 1].time_s - s[0].time_s).max(1e-3);
    let half_fov_rad = 0.5 * req.sensor.scanner.fov_deg.to_radians();
    let swath_m = 2.0 * agl_m * half_fov_rad.tan();
    Ok(req.sensor.scanner.pulse_rate_hz / (speed_mps.max(0.1) * swath_m.max(0.1)))
}

/// Projects an ECEF point to (E, N).
fn project_ecef(crs: &Crs, p: Ecef) -> Option<[f64; 2]> {
    crs.project_ecef_general(p).map(|(e, n, _)| [e, n])
}

/// Reads the targets and projects their polygons.
fn load_targets(path: &Path, crs: &Crs) -> Result<Vec<TargetPolygon>, PipelineError> {
    let features = crate::formats::targets::read_targets(path)?;
    let mut out = Vec::new();
    for f in features {
        let mut ring = Vec::with_capacity(f.ring_lon_lat_deg.len());
        for [lon, lat] in &f.ring_lon_lat_deg {
            let (e, n) = crs
                .project(lat.to_radians(), lon.to_radians())
                .map_err(|e| input_err(path, format!("target {}: {e}", f.id)))?;
            ring.push([e, n]);
        }
        out.push(TargetPolygon::new(
            f.id,
            f.kind,
            ring,
            f.azimuth_deg,
            f.length_m,
        ));
    }
    Ok(out)
}

fn accuracy_of(
    phase: &Phase,
    ids: &[String],
    settings: &Settings,
    suffix: &str,
    keep_cells: bool,
    plots: &mut Vec<(PlotRef, Vec<u8>)>,
) -> Result<Accuracy, PipelineError> {
    let mut summaries = Vec::new();
    let mut smooth_dz = Vec::new();
    // one pair at a time: its image is drawn and its cells dropped
    phase
        .spilled
        .pairs(ids, settings.min_overlap_cells, |mut p| {
            let file = format!(
                "separation_{}_{}{suffix}.png",
                output_name(&p.strip_ids[0], p.strips[0] + 1, "").trim_end_matches('.'),
                output_name(&p.strip_ids[1], p.strips[1] + 1, "").trim_end_matches('.')
            );
            let title = format!(
                "Swath separation {} - {}{}: RMSDz {:.1} cm",
                p.strip_ids[0],
                p.strip_ids[1],
                if suffix.is_empty() { "" } else { " (before)" },
                p.stats.rms_m * 100.0
            );
            // USGS LBS QL2 classes: green within the RMSDz limit, yellow within the max difference
            let img = swath_separation_image(&title, &p.cells, settings.cell_m, 0.08, 0.16);
            plots.push((
                PlotRef {
                    file: file.clone(),
                    title,
                },
                img.to_png(),
            ));
            smooth_dz.extend(p.cells.iter().filter(|c| c.smooth).map(|c| c.dz_m));
            if !keep_cells {
                p.cells = Vec::new();
            }
            summaries.push(PairSummary {
                overlap: p,
                image: file,
            });
        })
        .map_err(|e| PipelineError::Io {
            file: "the strips' cells (spilled to the output folder)".into(),
            source: e,
        })?;
    let overall_stats = DiffStats::from_values(&smooth_dz);
    Ok(Accuracy {
        calibration: phase.calibration,
        source: phase.source.clone(),
        interswath: Interswath {
            pairs: summaries,
            overall: overall_stats,
            usgs_lbs: verdicts(
                &LBS_INTERSWATH_RMSDZ_M,
                overall_stats.rms_m,
                "USGS Lidar Base Specification, swath overlap difference on smooth surfaces (RMSDz)",
            ),
        },
        intraswath: phase
            .intraswath
            .iter()
            .zip(ids)
            .map(|(stats, id)| StripIntraswath {
                strip: id.clone(),
                stats: stats.clone(),
            })
            .collect(),
        intraswath_limits_max_diff_m: LBS_INTRASWATH_MAX_DIFF_M
            .iter()
            .map(|(q, v)| (q.to_string(), *v))
            .collect(),
        checkpoints: if phase.checkpoints.is_empty() {
            None
        } else {
            Some(phase.checkpoints.finish(settings.checkpoint_sigma_m))
        },
    })
}

/// The field method's measure of a target in two strips.
fn target_measure(t: &TargetPolygon, a: &[[f64; 3]], b: &[[f64; 3]]) -> TargetMeasure {
    let mut m = TargetMeasure {
        points: [a.len() as u64, b.len() as u64],
        ..TargetMeasure::default()
    };
    if t.kind == "pyramid" {
        if let (Some(pa), Some(pb)) = (apex_of_points(a), apex_of_points(b)) {
            m.apex_shift_m = Some((pa[0] - pb[0]).hypot(pa[1] - pb[1]));
        }
    } else if t.kind == "flat_surface" {
        let c = t.centre_m();
        let fit = |pts: &[[f64; 3]]| {
            let mut m = crate::report::surface::PlaneMoments::default();
            for p in pts {
                m.add(p[0] - c[0], p[1] - c[1], p[2]);
            }
            m.fit()
        };
        if let (Some(fa), Some(fb)) = (fit(a), fit(b)) {
            // the angle between the planes' normals (-gx, -gy, 1)
            let na = nalgebra::Vector3::new(-fa.gradient[0], -fa.gradient[1], 1.0).normalize();
            let nb = nalgebra::Vector3::new(-fb.gradient[0], -fb.gradient[1], 1.0).normalize();
            m.tilt_difference_deg = Some(na.cross(&nb).norm().atan2(na.dot(&nb)).to_degrees());
            m.height_offset_m = Some(fa.z0_m - fb.z0_m);
        }
    } else if t.kind == "gable_roof" {
        let ra = ridge_of_profile(&profile(t, a));
        let rb = ridge_of_profile(&profile(t, b));
        if let (Some(ra), Some(rb)) = (ra, rb) {
            m.ridge_offset_m = Some(ra.0 - rb.0);
        }
    }
    m
}

/// Cross-section `(across, h)` of the points within a quarter of the length of the centre.
fn profile(t: &TargetPolygon, points: &[[f64; 3]]) -> Vec<(f64, f64)> {
    points
        .iter()
        .filter_map(|p| {
            let (across, along) = t.ridge_coordinates_m(p[0], p[1]);
            (along.abs() <= 0.25 * t.length_m).then_some((across, p[2]))
        })
        .collect()
}

fn stack_vertical(parts: &[Canvas]) -> Canvas {
    let width = parts.iter().map(|c| c.width).max().unwrap_or(1);
    let height: u32 = parts.iter().map(|c| c.height).sum::<u32>().max(1);
    let mut out = Canvas::new(width, height, WHITE);
    let mut y0 = 0usize;
    for c in parts {
        for y in 0..c.height as usize {
            let src = &c.rgb[y * c.width as usize * 3..(y + 1) * c.width as usize * 3];
            let dst = ((y0 + y) * width as usize) * 3;
            out.rgb[dst..dst + src.len()].copy_from_slice(src);
        }
        y0 += c.height as usize;
    }
    out
}

/// Heading difference in (-180, 180] deg.
fn heading_difference_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    if d > 180.0 { d - 360.0 } else { d }
}

/// Runs the report; writes `report.json`, `report.html`, the PNG plots (and with `--tpu` the
/// TPU LAS files) into `out_dir`.
///
/// Stops with [`PipelineError::Cancelled`] after the chunk during which `progress` says it is
/// cancelled: `report.json`, `report.html` and the plots are not written (the TPU LAS files of
/// strips already complete stay).
pub fn run_report(
    req: &ReportRequest,
    progress: &mut dyn Progress,
) -> Result<Report, PipelineError> {
    let started = Instant::now();
    if req.scans.is_empty() {
        return Err(PipelineError::Input {
            file: "report".into(),
            message: "no scan files given".into(),
        });
    }
    std::fs::create_dir_all(&req.out_dir).map_err(io_err(&req.out_dir))?;
    let sensor_cal = Calibration::from(&req.sensor);
    let final_sensor = match &req.calibration {
        Some((c, _)) => c.apply_to(&req.sensor),
        None => req.sensor.clone(),
    };
    let final_cal = Calibration::from(&final_sensor);
    let scans = ScanFile::open_all(&req.scans, &req.inputs)?;
    let source = req.inputs.source_calibration.unwrap_or(sensor_cal);
    let padded = Calibration {
        time_offset_s: [
            final_cal.time_offset_s,
            sensor_cal.time_offset_s,
            source.time_offset_s,
        ]
        .iter()
        .fold(0.0f64, |m, t| m.max(t.abs())),
        ..final_cal
    };
    let flight = prepare_flight(
        &scans,
        &req.trajectory_path,
        req.inputs.trajectory_text.as_ref(),
        req.crs,
        &padded,
    )?;
    let crs = &flight.crs;
    let traj_file = super::georef::trajectory_label(&req.trajectory_path, &scans);
    let corrected = super::georef::prepare_corrected(
        &scans,
        req.corrected_trajectory_path.as_deref(),
        req.crs,
        &padded,
    )?;
    let mut warnings = Vec::new();

    let cell_m = match req.options.cell_m {
        Some(c) if c > 0.0 => c,
        _ => auto_cell_m(expected_density(req, &scans, &flight, &final_cal, source)?),
    };
    let settings = Settings {
        cell_m,
        cell_criteria: req.options.criteria,
        min_overlap_cells: req.options.min_overlap_cells,
        checkpoint_sigma_m: req.options.checkpoint_sigma_m,
        base_limits: req.options.base_limits,
    };

    let checkpoints: Vec<CheckPoint> = match &req.checkpoints_path {
        Some(p) => {
            let text = crate::blobs::input::read_to_string(p, u64::MAX).map_err(io_err(p))?;
            parse_checkpoints_csv(&p.display().to_string(), &text)?
        }
        None => Vec::new(),
    };
    let margin = crate::report::checkpoints::RADII_M[crate::report::checkpoints::RADII_M.len() - 1];
    let checkpoint_bbox_m = checkpoints.iter().fold(
        [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ],
        |b, c| {
            [
                b[0].min(c.x_m - margin),
                b[1].min(c.y_m - margin),
                b[2].max(c.x_m + margin),
                b[3].max(c.y_m + margin),
            ]
        },
    );
    let targets = match &req.targets_path {
        Some(p) => load_targets(p, crs)?,
        None => Vec::new(),
    };
    let smrmsg = match &req.smrmsg_path {
        Some(p) => SmrmsgTable::new(read_trajectory_accuracy(p)?),
        None => SmrmsgTable::default(),
    };
    let boresight_sigma = req
        .calibration
        .as_ref()
        .and_then(|(c, _)| c.sigma_deg.as_ref())
        .map(|s| [s.roll, s.pitch, s.heading]);
    let sigmas = TpuSigmas::from_budget(&req.sensor.error_budget, boresight_sigma);
    let every = if req.tpu_las {
        1
    } else {
        req.options.tpu_sample_every.max(1)
    };

    let n = req.scans.len();
    let new_phase = |calibration: Calibration, source: &str, k: usize| {
        let dir = req.out_dir.join(format!(".cells-{k}.partial"));
        let spilled = SpilledStrips::new(&dir, cell_m).map_err(io_err(&dir))?;
        Ok::<_, PipelineError>(Phase {
            calibration,
            source: source.to_string(),
            grids: (0..n).map(|_| CellGrid::new(cell_m)).collect(),
            spilled,
            intraswath: Vec::with_capacity(n),
            checkpoints: CheckpointAccumulator::new(checkpoints.clone()),
            checkpoint_bbox_m,
            target_points: vec![vec![Vec::new(); n]; targets.len()],
            geometry: vec![StripGeometry::default(); n],
        })
    };
    // phases[0] is the delivered product; phases[1], with a calibration, the sensor's values
    let mut phases = vec![new_phase(
        final_cal,
        if req.calibration.is_some() {
            "the calibration"
        } else {
            "the sensor's calibration values"
        },
        0,
    )?];
    if req.calibration.is_some() {
        phases.push(new_phase(sensor_cal, "the sensor's calibration values", 1)?);
    }

    let total: u64 = super::georef::pulse_count_estimate(&scans);
    progress.set_total(total.max(1));
    let mut done = 0u64;

    let mut ids = Vec::with_capacity(n);
    let mut strip_rows = Vec::with_capacity(n);
    let mut tpu_bins: Vec<TpuBins> = vec![TpuBins::default(); n];
    let mut las_files = Vec::new();
    let mut skipped_all = SkipCounts::default();
    let mut pulses_all = 0u64;
    let mut points_all = 0u64;

    for (i, scan) in scans.iter().enumerate() {
        if progress.cancelled() {
            return Err(PipelineError::Cancelled);
        }
        let StripSpan {
            span_s,
            shift_s,
            gps_week,
        } = flight.spans[i];
        let trajectory =
            strip_trajectory(&flight.trajectory, span_s, shift_s, &padded, &traj_file)?;
        let corrected_strip = match &corrected {
            Some((f, file)) => Some(strip_trajectory(
                &f.trajectory,
                span_s,
                shift_s,
                &padded,
                file,
            )?),
            None => None,
        };
        let id = scan.strip.clone();
        ids.push(id.clone());
        // the line flown, from the poses at the first and last pulse
        let (start, end) = match span_s {
            Some([a, b]) => {
                let pa = trajectory.pose(a + shift_s + final_cal.time_offset_s).ok();
                let pb = trajectory.pose(b + shift_s + final_cal.time_offset_s).ok();
                (
                    pa.and_then(|p| project_ecef(crs, Ecef(p.position_ecef_m))),
                    pb.and_then(|p| project_ecef(crs, Ecef(p.position_ecef_m))),
                )
            }
            None => (None, None),
        };
        let (length_m, heading_deg) = match (start, end) {
            (Some(s), Some(e)) => (
                (e[0] - s[0]).hypot(e[1] - s[1]),
                (e[0] - s[0])
                    .atan2(e[1] - s[1])
                    .to_degrees()
                    .rem_euclid(360.0),
            ),
            _ => (0.0, 0.0),
        };
        let (sh, ch) = heading_deg.to_radians().sin_cos();
        for ph in phases.iter_mut() {
            ph.geometry[i].start_m = start.unwrap_or([0.0, 0.0]);
            ph.geometry[i].right = [ch, -sh];
        }
        let mut las = if req.tpu_las {
            let out_path = req
                .out_dir
                .join(output_name(&format!("{id}_tpu"), i + 1, "las"));
            let offset = start.unwrap_or([0.0, 0.0]);
            let options = LasOptions {
                flavor: LasFlavor::Las14Format6,
                crs_wkt: crs.wkt().to_string(),
                crs_epsg: crs.epsg().map(|c| c.0),
                offset_m: [
                    (offset[0] / 1000.0).round() * 1000.0,
                    (offset[1] / 1000.0).round() * 1000.0,
                    0.0,
                ],
                point_source_id: point_source_id(&id, i + 1),
                to_adjusted_gps_time_s: gps_week
                    .map(|w| f64::from(w) * GPS_WEEK_S - ADJUSTED_GPS_OFFSET_S)
                    .unwrap_or(0.0),
                tpu_extra_bytes: true,
            };
            las_files.push(out_path.display().to_string());
            Some(LasStripWriter::create(&out_path, options)?)
        } else {
            None
        };
        let georeferencers: Vec<Georeferencer> = phases
            .iter()
            .enumerate()
            .map(|(k, ph)| {
                let t = match (&corrected_strip, k) {
                    (Some(c), 0) => c,
                    _ => &trajectory,
                };
                Georeferencer::new(t, ph.calibration, crs)
            })
            .collect();
        let chunk_pulses = req.chunk_pulses.max(1);
        let (tx, rx) = sync_channel::<Result<Vec<Pulse>, PipelineError>>(1);
        let mut skipped = SkipCounts::default();
        let mut pulses_read = 0u64;
        let mut points_written = 0u64;
        let result: Result<(), PipelineError> = std::thread::scope(|scope| {
            let (trajectory, traj_file) = (&trajectory, &traj_file);
            scope.spawn(move || {
                // opened on its own thread: a LAS reader stays on the thread that made it
                let mut reader = match PulseStream::open(scan, trajectory, source, traj_file) {
                    Ok(r) => r,
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                };
                loop {
                    let mut buf = Vec::with_capacity(chunk_pulses);
                    match reader.read_chunk(&mut buf, chunk_pulses) {
                        Ok(0) => break,
                        Ok(_) => {
                            if tx.send(Ok(buf)).is_err() {
                                break;
                            }
                        }
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            break;
                        }
                    }
                }
            });
            let mut previous: Option<Pulse> = None;
            let mut points = Vec::new();
            for msg in rx {
                let pulses = msg?;
                for (k, g) in georeferencers.iter().enumerate() {
                    points.clear();
                    let s = g.run_chunk_parallel(&pulses, previous.as_ref(), &mut points);
                    phases[k].add(i, &points, &targets);
                    if k == 0 {
                        skipped += s;
                        points_written += points.len() as u64;
                        let sig = pulse_sigmas(
                            trajectory,
                            &final_cal,
                            &sigmas,
                            &smrmsg,
                            &pulses,
                            every,
                            pulses_read,
                        );
                        for s in &sig {
                            tpu_bins[i].add(
                                s.scan_angle_deg,
                                f64::from(s.horizontal_m),
                                f64::from(s.vertical_m),
                            );
                        }
                        if let Some(w) = las.as_mut() {
                            let matched = match_sigmas(&points, &sig);
                            w.write_with_sigmas(&points, Some(&matched))?;
                        }
                    }
                }
                pulses_read += pulses.len() as u64;
                previous = pulses.last().copied();
                done += pulses.len() as u64;
                progress.advance(done);
                if progress.cancelled() {
                    return Err(PipelineError::Cancelled);
                }
            }
            Ok(())
        });
        result?;
        if let Some(w) = las.take() {
            w.finish()?;
        }
        // ground from the delivered grid: the median of its cells' plane heights
        let mut ground: Vec<f64> = phases[0].grids[i]
            .cells
            .values()
            .filter_map(|m| m.fit().map(|f| f.z0_m))
            .collect();
        ground.sort_by(f64::total_cmp);
        let ground_m = quantile_sorted(&ground, 0.5);
        // the strip's cells, reduced to their planes, go to the disk
        for ph in phases.iter_mut() {
            let grid = std::mem::replace(&mut ph.grids[i], CellGrid::new(cell_m));
            ph.intraswath
                .push(intraswath(&grid, &settings.cell_criteria));
            let planes = cell_planes(&grid, &settings.cell_criteria);
            drop(grid);
            ph.spilled.push(&planes).map_err(|e| PipelineError::Io {
                file: req.out_dir.display().to_string(),
                source: e,
            })?;
        }
        let window = span_s.map(|[a, b]| [a + shift_s, b + shift_s]);
        let aircraft: Vec<f64> = trajectory
            .samples()
            .iter()
            .filter(|s| window.is_some_and(|[a, b]| s.time_s >= a && s.time_s <= b))
            .map(|s| s.h_m)
            .collect();
        let flying_height_m = if aircraft.is_empty() || ground.is_empty() {
            0.0
        } else {
            aircraft.iter().sum::<f64>() / aircraft.len() as f64 - ground_m
        };
        let geometry = &phases[0].geometry[i];
        let swath_width_m = if geometry.points > 0 {
            geometry.max_cross_m - geometry.min_cross_m
        } else {
            0.0
        };
        let area_m2 = length_m * swath_width_m;
        strip_rows.push(StripSummary {
            id: id.clone(),
            file: scan.name(),
            heading_deg,
            direction: compass(heading_deg).to_string(),
            length_m,
            time_span_s: span_s,
            duration_s: span_s.map(|[a, b]| b - a).unwrap_or(0.0),
            flying_height_m,
            swath_width_m,
            pulses: pulses_read,
            points: points_written,
            density_per_m2: if area_m2 > 0.0 {
                points_written as f64 / area_m2
            } else {
                0.0
            },
            skipped,
        });
        if skipped.total() > 0 {
            warnings.push(format!(
                "strip {id}: {} pulses not georeferenced ({} without return, {} outside the trajectory, {} in trajectory gaps, {} not projectable)",
                skipped.total(),
                skipped.no_return,
                skipped.outside_trajectory,
                skipped.in_trajectory_gap,
                skipped.projection_failed
            ));
        }
        skipped_all += skipped;
        pulses_all += pulses_read;
        points_all += points_written;
    }

    if progress.cancelled() {
        return Err(PipelineError::Cancelled);
    }
    // accuracy of each phase
    let mut plots: Vec<(PlotRef, Vec<u8>)> = Vec::new();
    let keep = req.options.keep_pair_cells;
    let accuracy = accuracy_of(&phases[0], &ids, &settings, "", keep, &mut plots)?;
    let before = if phases.len() > 1 {
        Some(accuracy_of(
            &phases[1], &ids, &settings, "_before", keep, &mut plots,
        )?)
    } else {
        None
    };
    if let Some(c) = &accuracy.checkpoints {
        warnings.extend(c.warnings.iter().cloned());
    }
    for v in &accuracy.interswath.usgs_lbs {
        if v.quality_level == "QL2" && !v.passes {
            warnings.push(format!(
                "interswath RMSDz {:.1} cm exceeds the USGS LBS QL2 limit of {:.0} cm",
                v.value_m * 100.0,
                v.limit_m * 100.0
            ));
        }
    }

    // calibration evidence
    let calibration = match (&req.calibration, &before) {
        (Some((file, path)), Some(b)) => {
            let mut comparison = vec![Comparison {
                metric: "interswath RMSDz, all pairs".into(),
                before: b.interswath.overall.rms_m * 100.0,
                after: accuracy.interswath.overall.rms_m * 100.0,
                unit: "cm".into(),
            }];
            comparison.push(Comparison {
                metric: "interswath mean dz, all pairs".into(),
                before: b.interswath.overall.mean_m * 100.0,
                after: accuracy.interswath.overall.mean_m * 100.0,
                unit: "cm".into(),
            });
            if let (Some(cb), Some(ca)) = (&b.checkpoints, &accuracy.checkpoints) {
                comparison.push(Comparison {
                    metric: "check point RMSEz".into(),
                    before: cb.rmse_z_m * 100.0,
                    after: ca.rmse_z_m * 100.0,
                    unit: "cm".into(),
                });
            }
            let mut evidence = Vec::new();
            for (t, target) in targets.iter().enumerate() {
                let pts_after = &phases[0].target_points[t];
                let pts_before = &phases[1].target_points[t];
                // the opposite pair with the most points
                let mut best: Option<(usize, usize, usize)> = None;
                for a in 0..n {
                    for bb in a + 1..n {
                        let opposite = heading_difference_deg(
                            strip_rows[a].heading_deg,
                            strip_rows[bb].heading_deg,
                        )
                        .abs()
                            > 150.0;
                        let count = pts_after[a].len().min(pts_after[bb].len());
                        if opposite
                            && count >= MIN_TARGET_POINTS
                            && best.is_none_or(|x| count > x.2)
                        {
                            best = Some((a, bb, count));
                        }
                    }
                }
                let Some((a, bb, _)) = best else { continue };
                let before_m = target_measure(target, &pts_before[a], &pts_before[bb]);
                let after_m = target_measure(target, &pts_after[a], &pts_after[bb]);
                let mut plot = None;
                if target.kind == "gable_roof" {
                    let chart = |pts_a: &[[f64; 3]],
                                 pts_b: &[[f64; 3]],
                                 label: &str,
                                 m: &TargetMeasure| {
                        Chart {
                            title: format!(
                                "{} {label}: ridge offset {}",
                                target.id,
                                m.ridge_offset_m
                                    .map(|v| format!("{:.1} cm", v * 100.0))
                                    .unwrap_or_else(|| "-".into())
                            ),
                            x_label: "across the ridge (m)".into(),
                            y_label: "height (m)".into(),
                            series: vec![
                                Series::new(
                                    &format!("strip {} ({})", ids[a], strip_rows[a].direction),
                                    profile(target, pts_a),
                                    0,
                                    Style::Dots,
                                ),
                                Series::new(
                                    &format!("strip {} ({})", ids[bb], strip_rows[bb].direction),
                                    profile(target, pts_b),
                                    3,
                                    Style::Dots,
                                ),
                            ],
                            reference_lines: vec![],
                            y_from_zero: false,
                        }
                        .render(900, 420)
                    };
                    let img = stack_vertical(&[
                        chart(&pts_before[a], &pts_before[bb], "before", &before_m),
                        chart(&pts_after[a], &pts_after[bb], "after", &after_m),
                    ]);
                    let file = format!(
                        "profile_{}.png",
                        output_name(&target.id, t + 1, "").trim_end_matches('.')
                    );
                    plots.push((
                        PlotRef {
                            file: file.clone(),
                            title: format!("Cross-section of {}", target.id),
                        },
                        img.to_png(),
                    ));
                    plot = Some(file);
                }
                if let (Some(x), Some(y)) = (before_m.ridge_offset_m, after_m.ridge_offset_m) {
                    comparison.push(Comparison {
                        metric: format!(
                            "{} ridge offset, strips {} / {}",
                            target.id, ids[a], ids[bb]
                        ),
                        before: x * 100.0,
                        after: y * 100.0,
                        unit: "cm".into(),
                    });
                }
                if let (Some(x), Some(y)) =
                    (before_m.tilt_difference_deg, after_m.tilt_difference_deg)
                {
                    comparison.push(Comparison {
                        metric: format!(
                            "{} tilt between strips {} / {}",
                            target.id, ids[a], ids[bb]
                        ),
                        before: x,
                        after: y,
                        unit: "deg".into(),
                    });
                }
                if let (Some(x), Some(y)) = (before_m.apex_shift_m, after_m.apex_shift_m) {
                    comparison.push(Comparison {
                        metric: format!(
                            "{} apex shift, strips {} / {}",
                            target.id, ids[a], ids[bb]
                        ),
                        before: x * 100.0,
                        after: y * 100.0,
                        unit: "cm".into(),
                    });
                }
                evidence.push(TargetEvidence {
                    id: target.id.clone(),
                    kind: target.kind.clone(),
                    strips: [ids[a].clone(), ids[bb].clone()],
                    before: before_m,
                    after: after_m,
                    plot,
                });
            }
            Some(CalibrationEvidence {
                file: path.display().to_string(),
                values: serde_json::to_value(file).unwrap_or(serde_json::Value::Null),
                comparison,
                targets: evidence,
                target_measurements: file.extra.get("target_measurements").cloned(),
            })
        }
        _ => None,
    };

    // TPU
    let curves: Vec<_> = tpu_bins
        .iter()
        .zip(&strip_rows)
        .map(|(b, s)| b.curve(&s.id, s.flying_height_m))
        .collect();
    let tpu_points: u64 = tpu_bins.iter().map(|b| b.points).sum();
    let sum_h2: f64 = tpu_bins.iter().map(|b| b.sum_h2).sum();
    let sum_v2: f64 = tpu_bins.iter().map(|b| b.sum_v2).sum();
    for (key, title) in [
        ("horizontal", "Horizontal sigma (TPU) against scan angle"),
        ("vertical", "Vertical sigma (TPU) against scan angle"),
    ] {
        let series = curves
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let ys = if key == "horizontal" {
                    &c.sigma_horizontal_m
                } else {
                    &c.sigma_vertical_m
                };
                Series::new(
                    &format!("strip {} ({:.0} m)", c.strip, c.flying_height_m),
                    c.scan_angle_deg
                        .iter()
                        .zip(ys)
                        .map(|(x, y)| (*x, y * 100.0))
                        .collect(),
                    k,
                    Style::Line,
                )
            })
            .collect();
        let img = Chart {
            title: title.into(),
            x_label: "scan angle (deg)".into(),
            y_label: format!("{key} sigma (cm)"),
            series,
            reference_lines: vec![],
            y_from_zero: true,
        }
        .render(900, 460);
        plots.push((
            PlotRef {
                file: format!("tpu_{key}.png"),
                title: title.into(),
            },
            img.to_png(),
        ));
    }
    let tpu = TpuReport {
        sigmas,
        source: if smrmsg.is_empty() {
            "sensor's error budget".into()
        } else {
            "sensor's error budget, with the SMRMSG trajectory sigmas".into()
        },
        sampled_every: every,
        points: tpu_points,
        rms_horizontal_m: if tpu_points > 0 {
            (sum_h2 / tpu_points as f64).sqrt()
        } else {
            0.0
        },
        rms_vertical_m: if tpu_points > 0 {
            (sum_v2 / tpu_points as f64).sqrt()
        } else {
            0.0
        },
        max_horizontal_m: tpu_bins.iter().map(|b| b.max_h_m).fold(0.0, f64::max),
        max_vertical_m: tpu_bins.iter().map(|b| b.max_v_m).fold(0.0, f64::max),
        curves,
        las_files,
    };

    // GNSS base
    let base = match &req.base_path {
        Some(p) => {
            let mut scanner = RinexScanner::open(p)?;
            let header = scanner.header().clone();
            let mut qc = base_qc(&p.display().to_string(), header, || scanner.next_epoch())?;
            let week = flight.spans.iter().find_map(|s| s.gps_week);
            let span = flight
                .file_span_s
                .unwrap_or([flight.trajectory.start_s(), flight.trajectory.end_s()]);
            let max_distance = qc.header.approx_position_ecef_m.map(|xyz| {
                let base = nalgebra::Vector3::from(xyz);
                flight
                    .trajectory
                    .samples()
                    .iter()
                    .map(|s| {
                        let e = WGS84.to_ecef(Geodetic {
                            lat_rad: s.lat_rad,
                            lon_rad: s.lon_rad,
                            h_m: s.h_m,
                        });
                        (e.0 - base).norm()
                    })
                    .fold(0.0, f64::max)
            });
            match week {
                Some(w) => {
                    let w0 = f64::from(w) * GPS_WEEK_S;
                    qc.check_flight(
                        [w0 + span[0], w0 + span[1]],
                        max_distance,
                        settings.base_limits,
                    );
                }
                None => qc.warnings.push(
                    "the strips give no GPS week: the coverage of the base cannot be checked"
                        .into(),
                ),
            }
            warnings.extend(qc.warnings.iter().map(|w| format!("base {}: {w}", qc.file)));
            let series: Vec<(f64, f64)> = qc
                .satellites_series
                .iter()
                .map(|(t, n)| ((t - qc.satellites_series[0].0) / 60.0, *n as f64))
                .collect();
            let img = Chart {
                title: format!("Satellites per epoch at {}", qc.header.marker_name),
                x_label: "minutes from the first epoch".into(),
                y_label: "satellites".into(),
                series: vec![Series::new("satellites", series, 0, Style::Line)],
                reference_lines: vec![],
                y_from_zero: true,
            }
            .render(900, 360);
            plots.push((
                PlotRef {
                    file: "base_satellites.png".into(),
                    title: "Satellites per epoch at the base".into(),
                },
                img.to_png(),
            ));
            Some(qc)
        }
        None => None,
    };

    let trajectory_corrections = match &req.trajectory_corrections_path {
        Some(p) => {
            let lines = crate::report::corrections::read_corrections_csv(p)?;
            plots.extend(corrections_plots(&lines));
            Some(crate::report::corrections::summarize(
                &p.display().to_string(),
                &lines,
            ))
        }
        None => None,
    };

    let report = Report {
        lidarmill_version: env!("CARGO_PKG_VERSION").to_string(),
        crs: crs.label(),
        crs_name: crs.name().to_string(),
        inputs: Inputs {
            sensor: req.sensor_path.display().to_string(),
            trajectory: traj_file.clone(),
            corrected_trajectory: corrected.as_ref().map(|(_, file)| file.clone()),
            smrmsg: req.smrmsg_path.as_ref().map(|p| p.display().to_string()),
            calibration: req
                .calibration
                .as_ref()
                .map(|(_, p)| p.display().to_string()),
            checkpoints: req
                .checkpoints_path
                .as_ref()
                .map(|p| p.display().to_string()),
            targets: req.targets_path.as_ref().map(|p| p.display().to_string()),
            base: req.base_path.as_ref().map(|p| p.display().to_string()),
            scans: req.scans.iter().map(|p| p.display().to_string()).collect(),
        },
        settings,
        flight: FlightSummary {
            strips: strip_rows,
            trajectory: TrajectorySummary {
                file: traj_file,
                records_read: flight.records_read,
                records_used: flight.trajectory.len() as u64,
                start_s: flight.trajectory.start_s(),
                end_s: flight.trajectory.end_s(),
                gaps: flight.gaps.clone(),
            },
            pulses: pulses_all,
            points: points_all,
            skipped: skipped_all,
        },
        accuracy,
        before,
        calibration,
        trajectory_corrections,
        tpu,
        base,
        plots: plots.iter().map(|(r, _)| r.clone()).collect(),
        warnings,
        seconds: started.elapsed().as_secs_f64(),
    };
    let mut pngs = HashMap::new();
    for (r, bytes) in plots {
        write_atomically(&req.out_dir.join(&r.file), &bytes)?;
        pngs.insert(r.file, bytes);
    }
    let json_path = req.out_dir.join("report.json");
    let json =
        serde_json::to_string_pretty(&report).map_err(|e| input_err(&json_path, e.to_string()))?;
    write_atomically(&json_path, json.as_bytes())?;
    let html = render_html(&report, &pngs);
    write_atomically(&req.out_dir.join("report.html"), html.as_bytes())?;
    Ok(report)
}

/// One chart per component of the lines' corrections over the flight's time, a curve per line.
fn corrections_plots(lines: &[crate::report::corrections::LineSeries]) -> Vec<(PlotRef, Vec<u8>)> {
    use crate::calib::strip_corrections::COMPONENTS;
    use crate::report::corrections::plot_unit;
    let t0 = lines
        .iter()
        .filter_map(|l| l.samples.first().map(|s| s.0))
        .fold(f64::INFINITY, f64::min);
    let names = ["east", "north", "up", "roll", "pitch", "heading"];
    COMPONENTS
        .iter()
        .enumerate()
        .map(|(c, component)| {
            let (factor, unit) = plot_unit(c);
            let series = lines
                .iter()
                .enumerate()
                .map(|(k, l)| {
                    Series::new(
                        &format!("line {}", l.line),
                        l.samples
                            .iter()
                            .map(|(t, v, _)| (t - t0, v[c] * factor))
                            .collect(),
                        k,
                        Style::Line,
                    )
                })
                .collect();
            let title = format!("Trajectory correction, {}", names[c]);
            let img = Chart {
                title: title.clone(),
                x_label: "seconds from the first line's start".into(),
                y_label: format!("{} ({unit})", names[c]),
                series,
                reference_lines: vec![(0.0, String::new())],
                y_from_zero: true,
            }
            .render(900, 360);
            (
                PlotRef {
                    file: format!("trajectory_corrections_{component}.png"),
                    title,
                },
                img.to_png(),
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_automatic_cell_holds_about_16_points() {
        assert_eq!(auto_cell_m(16.0), 1.0);
        assert_eq!(auto_cell_m(0.108), 12.5);
        assert_eq!(auto_cell_m(f64::NAN), 2.0);
    }

    #[test]
    fn points_are_matched_to_their_pulses_sigmas_by_time() {
        let sig = |t: f64| PulseSigma {
            time_s: t,
            scan_angle_deg: 0.0,
            horizontal_m: t as f32,
            vertical_m: 0.0,
        };
        let point = |t: f64| GeorefPoint {
            time_s: t,
            ..GeorefPoint::default()
        };
        let m = match_sigmas(
            &[point(2.0), point(4.0), point(5.0)],
            &[sig(1.0), sig(2.0), sig(4.0)],
        );
        assert_eq!(m[0][0], 2.0);
        assert_eq!(m[1][0], 4.0);
        assert!(m[2][0].is_nan());
    }

    #[test]
    fn heading_differences_wrap() {
        assert_eq!(heading_difference_deg(10.0, 350.0), 20.0);
        assert_eq!(heading_difference_deg(0.0, 180.0), 180.0);
    }
}
