//! Accuracy and QC reports of a flight: the measurements the USGS Lidar Base Specification (LBS)
//! and the ASPRS Positional Accuracy Standards ask for, the calibration's before/after evidence
//! in the manner of the Mars-LiDAR field method, the propagated uncertainty of the error budget,
//! and the GNSS base station's QC. Pure: the pipeline (`pipeline::report`) streams the points
//! through these accumulators and writes the files.
//!
//! | module | what |
//! |---|---|
//! | [`surface`] | plane fits from running sums, cell grids |
//! | [`interswath`] | strip-pair height differences on smooth open cells (RMSDz, USGS LBS) |
//! | [`intraswath`] | smooth-surface precision within a strip |
//! | [`checkpoints`] | RMSEz, NVA (ASPRS 2014 / NSSDA), ASPRS 2023 Edition 2 statement |
//! | [`tpu`] | error budget through the lidar equation's Jacobian |
//! | [`targets`] | gable roof profiles and pyramid apexes of the calibration targets |
//! | [`base_qc`] | RINEX epochs: interval, gaps, satellites, events, coverage, baseline |
//! | [`render`] | PNG plots and the self-contained HTML page |
//!
//! # `report.json`
//!
//! One object ([`Report`]); every length in metres, angle in degrees, time in seconds, as the
//! key's suffix says. Keys:
//!
//! - `lidarmill_version`, `crs` (`EPSG:n`), `crs_name`, `seconds` (run time; not in the
//!   `report.json` of a job, whose result keeps it).
//! - `inputs`: the files read (`sensor`, `trajectory`, `smrmsg`, `calibration`, `checkpoints`,
//!   `targets`, `base`, `scans`; `corrected_trajectory` when the product was georeferenced
//!   with a strip adjustment's corrected SBET, the "before" with `trajectory`).
//! - `settings`: `cell_m` (grid cell), `cell_criteria` {`min_points`, `max_roughness_m`,
//!   `max_slope_deg`}, `min_overlap_cells`, `checkpoint_sigma_m`, `base_limits`
//!   {`coverage_margin_s`, `max_baseline_m`}.
//! - `flight`: `strips[]` {`id`, `file`, `heading_deg`, `direction`, `length_m`, `time_span_s`
//!   [first, last] (strip's time system), `duration_s`, `flying_height_m` (above the ground the
//!   strip saw), `swath_width_m`, `pulses`, `points`, `density_per_m2`, `skipped` {`no_return`,
//!   `outside_trajectory`, `in_trajectory_gap`, `projection_failed`}}, `trajectory` {`file`,
//!   `records_read`, `records_used`, `start_s`, `end_s`, `gaps[]` {`start_s`, `end_s`}}, `pulses`,
//!   `points`, `skipped`.
//! - `accuracy`: the delivered product (with the calibration when one is given): `calibration`
//!   (the values used, radians and metres as in the lidar equation), `source`; `interswath`
//!   {`pairs[]` {`strips` [a, b] (0-based), `strip_ids`, `overlap_cells`, `stats` {`count`,
//!   `rms_m` (RMSDz), `mean_m`, `std_m`, `max_abs_m`}, `image` (PNG file)}, `overall` (stats),
//!   `usgs_lbs` [{`quality_level`, `limit_m`, `value_m`, `passes`, `standard`}]},
//!   `intraswath[]` {`strip`, `cells`, `points`, `pooled_rms_m`, `median_cell_rms_m`,
//!   `p95_cell_rms_m`}, `intraswath_limits_max_diff_m` (USGS LBS table, for reference),
//!   `checkpoints` (absent without check points) {`check_points`, `used`, `stats`, `rmse_z_m`,
//!   `nva_95_m`, `checkpoint_sigma_m`, `asprs_2023` {`rmse_v_m`, `accuracy_class_cm`,
//!   `check_points_used`, `minimum_check_points`, `enough_check_points`, `statement`},
//!   `usgs_lbs_nva` (verdicts), `warnings`, `rows[]` {`id`, `x_m`, `y_m`, `z_m`, `surface_z_m`,
//!   `dz_m`, `points`, `radius_m`, `roughness_m`}}.
//! - `before`: with a calibration, the same object as `accuracy` for the sensor's own values.
//! - `calibration`: with a calibration: `file`, `values` (the calibration.json as read),
//!   `comparison[]` {`metric`, `before`, `after`, `unit`}, `targets[]` {`id`, `kind`, `strips`,
//!   `before`/`after` {`ridge_offset_m` (gable roof), `apex_shift_m` (pyramid), `tilt_difference_deg` and `height_offset_m` (flat surface), `points` [a, b]}, `plot`},
//!   `target_measurements` (the estimator's, as it wrote them, when present).
//! - `trajectory_corrections` (with the strip adjustment's table): `file`, `components`
//!   (`de_m` ... `dheading_deg`), `lines` [{`line`, `t_start_s`, `t_end_s`, `max_abs`, `rms`,
//!   `significant` (per component: beyond 3 sigma somewhere on the line)}]; the plots
//!   `trajectory_corrections_<component>.png` show each component over time, per line.
//! - `tpu`: `sigmas` (the inputs' one-sigma values, radians and metres), `source`, `sampled_every`
//!   (pulses), `points`, `rms_horizontal_m`, `rms_vertical_m`, `max_horizontal_m`,
//!   `max_vertical_m`, `curves[]` {`strip`, `flying_height_m`, `scan_angle_deg[]`,
//!   `sigma_horizontal_m[]`, `sigma_vertical_m[]`, `points[]`}, `las_files[]` (with `--tpu`).
//! - `base`: the GNSS base QC ([`base_qc::BaseQc`]): `file`, `header` {`version`,
//!   `crinex_version`, `gzip`, `marker_name`, `receiver_type`, `antenna_type`,
//!   `antenna_delta_hen_m`, `approx_position_ecef_m`, `interval_s`, `time_system`, ...}, `epochs`,
//!   `first_epoch`, `last_epoch`, `interval_s`, `epochs_expected`, `epochs_missing`, `gaps[]`,
//!   `satellites_min`/`mean`/`max`, `events[]`, `coverage` {`before_s`, `after_s`, `margin_s`,
//!   `covered`}, `baseline` {`max_m`, `limit_m`, `within_limit`}, `warnings`.
//! - `plots[]` {`file`, `title`}: the PNG files written beside report.json.
//! - `warnings[]`: everything a reader should look at first.

//! # Decisions where FORMATS.md is silent
//!
//! - `error_budget.gnss_horizontal_m` is taken per axis (north and east each), as SMRMSG gives
//!   its north and east sigmas and the simulator fills both from it; the report's horizontal
//!   sigma is the radial one, `sqrt(s_N^2 + s_E^2)`.
//! - `error_budget.beam_divergence_mrad` is the full angle; it enters as an angular uncertainty
//!   of a quarter of it across and along the beam (Glennie 2007).
//! - `calibration.json`'s `sigma_deg`, when given, replaces the budget's `boresight_deg` sigma in
//!   the TPU; its `target_measurements` (the estimator's, not in FORMATS.md section 5) are shown
//!   as written.
//! - The targets' `azimuth_deg` and `length_m` properties (written by the simulator, not in
//!   section 6) are used when present; otherwise the polygon's longest edge gives them.
//! - RINEX epochs are calendar GPS time; they are compared with the SBET's seconds of week
//!   through the strips' `gps_week`.
//! - Trajectory gaps are those inside a strip's time span: the trajectory is read in windows
//!   around the strips, and the spaces between windows are not gaps.
//! - The TPU LAS (`--tpu`) carries two `f32` extra bytes per point (LAS 1.4 R15 extra bytes VLR);
//!   section 7 names no extra bytes.

pub mod base_qc;
pub mod checkpoints;
pub mod corrections;
pub mod interswath;
pub mod intraswath;
pub mod render;
pub mod surface;
pub mod targets;
pub mod tpu;

use crate::georef::{Calibration, SkipCounts};
use crate::trajectory::Gap;
use serde::Serialize;

/// The files read.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Inputs {
    pub sensor: String,
    pub trajectory: String,
    /// The trajectory the delivered product was georeferenced with when not `trajectory`: the
    /// strip adjustment's corrected SBET.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub corrected_trajectory: Option<String>,
    pub smrmsg: Option<String>,
    pub calibration: Option<String>,
    pub checkpoints: Option<String>,
    pub targets: Option<String>,
    pub base: Option<String>,
    pub scans: Vec<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Settings {
    pub cell_m: f64,
    pub cell_criteria: interswath::CellCriteria,
    pub min_overlap_cells: usize,
    pub checkpoint_sigma_m: f64,
    pub base_limits: base_qc::BaseQcLimits,
}

#[derive(Clone, Debug, Serialize)]
pub struct StripSummary {
    pub id: String,
    pub file: String,
    /// Course from the first to the last pulse (deg clockwise from grid north).
    pub heading_deg: f64,
    pub direction: String,
    pub length_m: f64,
    pub time_span_s: Option<[f64; 2]>,
    pub duration_s: f64,
    pub flying_height_m: f64,
    pub swath_width_m: f64,
    pub pulses: u64,
    pub points: u64,
    pub density_per_m2: f64,
    pub skipped: SkipCounts,
}

#[derive(Clone, Debug, Serialize)]
pub struct TrajectorySummary {
    pub file: String,
    pub records_read: u64,
    pub records_used: u64,
    pub start_s: f64,
    pub end_s: f64,
    pub gaps: Vec<Gap>,
}

#[derive(Clone, Debug, Serialize)]
pub struct FlightSummary {
    pub strips: Vec<StripSummary>,
    pub trajectory: TrajectorySummary,
    pub pulses: u64,
    pub points: u64,
    pub skipped: SkipCounts,
}

#[derive(Clone, Debug, Serialize)]
pub struct PairSummary {
    #[serde(flatten)]
    pub overlap: interswath::PairOverlap,
    pub image: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct Interswath {
    pub pairs: Vec<PairSummary>,
    pub overall: interswath::DiffStats,
    pub usgs_lbs: Vec<interswath::LimitVerdict>,
}

#[derive(Clone, Debug, Serialize)]
pub struct StripIntraswath {
    pub strip: String,
    #[serde(flatten)]
    pub stats: intraswath::IntraswathStats,
}

/// The accuracy measurements of one georeferencing of the flight.
#[derive(Clone, Debug, Serialize)]
pub struct Accuracy {
    pub calibration: Calibration,
    pub source: String,
    pub interswath: Interswath,
    pub intraswath: Vec<StripIntraswath>,
    pub intraswath_limits_max_diff_m: Vec<(String, f64)>,
    pub checkpoints: Option<checkpoints::CheckpointReport>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    pub metric: String,
    pub before: f64,
    pub after: f64,
    pub unit: String,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct TargetMeasure {
    /// Gable roof: ridge position of strip a minus strip b, across the ridge (m).
    pub ridge_offset_m: Option<f64>,
    /// Pyramid: horizontal distance between the strips' apex estimates (m).
    pub apex_shift_m: Option<f64>,
    /// Flat surface: angle between the two strips' fitted planes (deg), the tilt a roll error
    /// leaves between opposite passes.
    pub tilt_difference_deg: Option<f64>,
    /// Flat surface: plane height of strip a minus strip b at the polygon's centre (m).
    pub height_offset_m: Option<f64>,
    /// Points of each strip in the polygon.
    pub points: [u64; 2],
}

#[derive(Clone, Debug, Serialize)]
pub struct TargetEvidence {
    pub id: String,
    pub kind: String,
    pub strips: [String; 2],
    pub before: TargetMeasure,
    pub after: TargetMeasure,
    pub plot: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct CalibrationEvidence {
    pub file: String,
    pub values: serde_json::Value,
    pub comparison: Vec<Comparison>,
    pub targets: Vec<TargetEvidence>,
    pub target_measurements: Option<serde_json::Value>,
}

#[derive(Clone, Debug, Serialize)]
pub struct TpuReport {
    pub sigmas: tpu::TpuSigmas,
    pub source: String,
    pub sampled_every: u64,
    pub points: u64,
    pub rms_horizontal_m: f64,
    pub rms_vertical_m: f64,
    pub max_horizontal_m: f64,
    pub max_vertical_m: f64,
    pub curves: Vec<tpu::TpuCurve>,
    pub las_files: Vec<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct PlotRef {
    pub file: String,
    pub title: String,
}

/// `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub lidarmill_version: String,
    pub crs: String,
    pub crs_name: String,
    pub inputs: Inputs,
    pub settings: Settings,
    pub flight: FlightSummary,
    pub accuracy: Accuracy,
    pub before: Option<Accuracy>,
    pub calibration: Option<CalibrationEvidence>,
    /// The strip adjustment's corrections per line ([`corrections`]), when given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory_corrections: Option<corrections::CorrectionsReport>,
    pub tpu: TpuReport,
    pub base: Option<base_qc::BaseQc>,
    pub plots: Vec<PlotRef>,
    pub warnings: Vec<String>,
    pub seconds: f64,
}

/// Compass name of an azimuth (8 points).
pub fn compass(azimuth_deg: f64) -> &'static str {
    const NAMES: [&str; 8] = ["N", "NE", "E", "SE", "S", "SW", "W", "NW"];
    NAMES[((azimuth_deg.rem_euclid(360.0) + 22.5) / 45.0).floor() as usize % 8]
}
