//! Georeferenced points against the simulator's truth: per-point differences in the output
//! CRS, matched by pulse time.
//!
//! A LAS point's GPS time is adjusted standard GPS time of the corrected pulse time; the truth
//! file holds the raw pulse time in GPS seconds of week. With the GPS week `w` and the time
//! offset `dt` used: `t_truth = t_las - (w * 604800 - 1e9) - dt`. Points and truth are both in
//! acquisition order, so one merge pass matches them (within 1 microsecond; pulses are at least
//! 2.5 microseconds apart at 400 kHz).

use super::PipelineError;
use super::simulate::read_truth;
use crate::formats::las::{ADJUSTED_GPS_OFFSET_S, GPS_WEEK_S};
use serde::Serialize;
use std::path::Path;

/// Time tolerance of a match (s).
const MATCH_TOLERANCE_S: f64 = 1e-6;

/// Differences between points and truth (m): point minus truth.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ErrorStats {
    pub matched: u64,
    /// Points without a truth pulse at their time (should be 0).
    pub unmatched_points: u64,
    pub rmse_easting_m: f64,
    pub rmse_northing_m: f64,
    pub rmse_horizontal_m: f64,
    pub rmse_h_m: f64,
    pub mean_dh_m: f64,
    pub max_horizontal_m: f64,
    pub max_abs_dh_m: f64,
    pub max_3d_m: f64,
}

/// Accumulates differences.
#[derive(Clone, Copy, Debug, Default)]
pub struct ErrorAccumulator {
    n: u64,
    unmatched: u64,
    sum_de2: f64,
    sum_dn2: f64,
    sum_dh2: f64,
    sum_dh: f64,
    max_hz: f64,
    max_dh: f64,
    max_3d: f64,
}

impl ErrorAccumulator {
    pub fn add(&mut self, de_m: f64, dn_m: f64, dh_m: f64) {
        self.n += 1;
        self.sum_de2 += de_m * de_m;
        self.sum_dn2 += dn_m * dn_m;
        self.sum_dh2 += dh_m * dh_m;
        self.sum_dh += dh_m;
        let hz = (de_m * de_m + dn_m * dn_m).sqrt();
        self.max_hz = self.max_hz.max(hz);
        self.max_dh = self.max_dh.max(dh_m.abs());
        self.max_3d = self.max_3d.max((hz * hz + dh_m * dh_m).sqrt());
    }
    pub fn merge(&mut self, o: &ErrorAccumulator) {
        self.n += o.n;
        self.unmatched += o.unmatched;
        self.sum_de2 += o.sum_de2;
        self.sum_dn2 += o.sum_dn2;
        self.sum_dh2 += o.sum_dh2;
        self.sum_dh += o.sum_dh;
        self.max_hz = self.max_hz.max(o.max_hz);
        self.max_dh = self.max_dh.max(o.max_dh);
        self.max_3d = self.max_3d.max(o.max_3d);
    }
    pub fn stats(&self) -> ErrorStats {
        let n = self.n.max(1) as f64;
        ErrorStats {
            matched: self.n,
            unmatched_points: self.unmatched,
            rmse_easting_m: (self.sum_de2 / n).sqrt(),
            rmse_northing_m: (self.sum_dn2 / n).sqrt(),
            rmse_horizontal_m: ((self.sum_de2 + self.sum_dn2) / n).sqrt(),
            rmse_h_m: (self.sum_dh2 / n).sqrt(),
            mean_dh_m: self.sum_dh / n,
            max_horizontal_m: self.max_hz,
            max_abs_dh_m: self.max_dh,
            max_3d_m: self.max_3d,
        }
    }
}

/// Compares a LAS/LAZ file written by `georef` with the strip's truth file.
pub fn compare_las_with_truth(
    las_path: &Path,
    truth_path: &Path,
    time_offset_s: f64,
) -> Result<ErrorAccumulator, PipelineError> {
    let las_file = las_path.display().to_string();
    let las_err = |e: las::Error| PipelineError::Input {
        file: las_file.clone(),
        message: e.to_string(),
    };
    let (header, truth) = read_truth(truth_path).map_err(|e| PipelineError::Input {
        file: truth_path.display().to_string(),
        message: e.to_string(),
    })?;
    let week = header.gps_week.unwrap_or(0) as f64;
    let to_truth_time = -(week * GPS_WEEK_S - ADJUSTED_GPS_OFFSET_S) - time_offset_s;
    let mut reader = las::Reader::from_path(las_path).map_err(las_err)?;
    let mut acc = ErrorAccumulator::default();
    let mut k = 0usize;
    loop {
        let data = reader.read_points(1 << 20).map_err(las_err)?;
        if data.is_empty() {
            break;
        }
        let times: Vec<f64> = match data.gps_time() {
            Some(t) => t.collect(),
            None => {
                return Err(PipelineError::Input {
                    file: las_file,
                    message: "no GPS time in the points".into(),
                });
            }
        };
        for (((t, x), y), z) in times.iter().zip(data.x()).zip(data.y()).zip(data.z()) {
            let tt = t + to_truth_time;
            while k < truth.len() && truth[k].time_s < tt - MATCH_TOLERANCE_S {
                k += 1;
            }
            match truth.get(k) {
                Some(p)
                    if (p.time_s - tt).abs() <= MATCH_TOLERANCE_S && p.easting_m.is_finite() =>
                {
                    acc.add(x - p.easting_m, y - p.northing_m, z - p.h_m);
                }
                _ => acc.unmatched += 1,
            }
        }
    }
    Ok(acc)
}
