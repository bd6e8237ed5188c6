//! The rigorous method: planar patches where strips overlap, point-to-plane residuals, and a
//! Levenberg-Marquardt adjustment of the calibration with the planes eliminated per patch.
//!
//! # Patches
//!
//! The measurements are georeferenced with the current calibration into the working frame and
//! binned into square cells of side `s`. In each cell the points of each strip are fitted with
//! a plane (at most [`PlanesOptions::max_points_per_strip`] of them, evenly spread); a strip's
//! part counts when its plane's RMS is below `3 sigma_range + 0.002 s` and its normal is within
//! 70 deg of vertical (walls and mixed cells fail this). A cell becomes a patch when at least
//! two strips count and their normals agree (within 20 deg in the first round, 8 deg later).
//! Patches are kept all when sloped (normal more than 10 deg from vertical), the flat ones
//! thinned evenly to [`PlanesOptions::max_patches`].
//!
//! # Coarse to fine
//!
//! A boresight of degrees moves points by hundreds of metres at 3000 m, so the first round
//! uses cells of a tenth of the median range: large flat patches whose fit does not depend on
//! where exactly a point lies in them. Each following round halves the cell down to the size
//! that holds about 24 points per strip (from the measured density), re-finding the patches
//! with the improved calibration; the last size is run twice. Sloped roof planes, which carry
//! most of the pitch and heading information, enter when the cells become small enough.
//!
//! # Adjustment
//!
//! Patch `j` has the plane `n_j . (X - c_j) = 0`; its small changes are `(alpha, beta, gamma)`:
//! `n' = n + alpha t1 + beta t2`, `c' = c + gamma n` with `t1`, `t2` the in-plane axes. The
//! linearised residual of point `i` is
//!
//! ```text
//! r_i + a_i . (alpha, beta, gamma) + b_i . dx,   a_i = (t1.(X_i - c), t2.(X_i - c), -1),
//!                                               b_i = (dX_i/dx)^T n          (module docs)
//! ```
//!
//! Per patch `N_pp = sum w a a^T` (3x3), `N_px = sum w a b^T`; the reduced normal equations
//! are `(N_xx - sum_j N_px^T N_pp^-1 N_px) dx = -g_x` (the planes are refitted to the points at
//! every iteration, so their own gradient vanishes). Levenberg-Marquardt damping scales the
//! diagonal; a step is kept only when the weighted cost falls. Weights are Huber's
//! (`k = 2` robust sigmas, the sigma from the median absolute residual), zero beyond 8 sigmas:
//! walls, vegetation-like edges and mismatched patches do not pull the result.
//!
//! The a-posteriori covariance is `sigma0^2 N^-1` with `sigma0^2 = sum w r^2 / (n - 3 P - u)`
//! (`n` observations, `P` patches, `u` unknowns).

use super::LocalPose;
use super::linalg::{Plane, fit_plane, spd_cholesky};
use super::{
    CalibError, CalibInput, CalibResult, IterationRecord, Measurement, Model, PoseSource, Timings,
    Unknown, georeference_all, has_opposite_strips, strip_directions,
};
use crate::georef::Calibration;
use crate::trajectory::Lookup;
use nalgebra::Vector3;
use nalgebra::{DMatrix, DVector, Matrix3};
use rayon::prelude::*;
use std::ops::ControlFlow;
use std::time::Instant;

/// Settings of the planes method.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanesOptions {
    /// What to estimate; the boresight first ([`Unknown::parse_list`]).
    pub unknowns: Vec<Unknown>,
    /// Smallest cell (m); `None` derives it from the point density.
    pub min_cell_m: Option<f64>,
    /// First cell (m); `None` is a tenth of the median range.
    pub first_cell_m: Option<f64>,
    /// Points of one strip in one patch, at most.
    pub max_points_per_strip: usize,
    /// Points of one strip in one patch, at least.
    pub min_points_per_strip: usize,
    pub max_patches: usize,
    pub max_iterations_per_round: u32,
    /// Convergence: no boresight angle changes by more than this (deg).
    pub tolerance_deg: f64,
}

impl Default for PlanesOptions {
    fn default() -> Self {
        PlanesOptions {
            unknowns: Unknown::BORESIGHT.to_vec(),
            min_cell_m: None,
            first_cell_m: None,
            max_points_per_strip: 24,
            min_points_per_strip: 8,
            max_patches: 30_000,
            max_iterations_per_round: 12,
            tolerance_deg: 2e-6,
        }
    }
}

/// One patch: the measurements in it and their robust weights.
#[derive(Clone, Debug)]
struct Patch {
    members: Vec<u32>,
    weights: Vec<f64>,
    sloped: bool,
    /// Trajectory interval and fraction of each member, while the time offset is fixed.
    lookups: Vec<Option<(u32, f64)>>,
}

impl Patch {
    /// The pose of member `k`: from the cached lookup unless `fresh` (time offset estimated).
    #[inline]
    fn pose(
        &self,
        poses: &PoseSource<'_>,
        m: &Measurement,
        k: usize,
        dt: f64,
        rates: bool,
        fresh: bool,
    ) -> Option<LocalPose> {
        if fresh {
            poses.pose(m.time_s + dt, rates)
        } else {
            self.lookups[k].map(|(i, f)| poses.pose_at(i as usize, f, rates))
        }
    }

    fn cache_lookups(&mut self, poses: &PoseSource<'_>, measurements: &[Measurement], dt: f64) {
        self.lookups = self
            .members
            .iter()
            .map(|&i| {
                match poses
                    .trajectory()
                    .lookup(measurements[i as usize].time_s + dt)
                {
                    Lookup::Inside { index, fraction } => Some((index as u32, fraction)),
                    _ => None,
                }
            })
            .collect();
    }
}

/// Huber's weight with cut-off.
#[inline]
fn robust_weight(r: f64, sigma: f64) -> f64 {
    const HUBER_K: f64 = 2.0;
    const CUTOFF: f64 = 8.0;
    let a = r.abs();
    if a > CUTOFF * sigma {
        0.0
    } else if a > HUBER_K * sigma {
        HUBER_K * sigma / a
    } else {
        1.0
    }
}

/// Bins points into cells and keeps the planar overlaps (module docs).
#[allow(clippy::too_many_arguments)]
fn find_patches(
    points: &[Option<Vector3<f64>>],
    measurements: &[Measurement],
    cell_m: f64,
    roughness_m: f64,
    normal_tolerance_rad: f64,
    options: &PlanesOptions,
) -> (Vec<Patch>, f64) {
    let inv = 1.0 / cell_m;
    let mut keys: Vec<(u64, u16, u32)> = points
        .par_iter()
        .enumerate()
        .filter_map(|(i, p)| {
            let p = (*p)?;
            let ix = (p.x * inv).floor() as i64 + (1 << 31);
            let iy = (p.y * inv).floor() as i64 + (1 << 31);
            if !(0..1i64 << 32).contains(&ix) || !(0..1i64 << 32).contains(&iy) {
                return None;
            }
            Some((
                ((ix as u64) << 32) | iy as u64,
                measurements[i].strip,
                i as u32,
            ))
        })
        .collect();
    keys.par_sort_unstable();
    // group boundaries by cell
    let mut cells: Vec<std::ops::Range<usize>> = Vec::new();
    let mut start = 0;
    for k in 1..=keys.len() {
        if k == keys.len() || keys[k].0 != keys[start].0 {
            cells.push(start..k);
            start = k;
        }
    }
    let max_z_tilt_cos = 70f64.to_radians().cos();
    let sloped_cos = 10f64.to_radians().cos();
    let results: Vec<(Option<Patch>, usize, usize)> = cells
        .par_iter()
        .map(|range| {
            let group = &keys[range.clone()];
            let mut parts: Vec<(Plane, Vec<u32>)> = Vec::new();
            let mut strip_groups = 0usize;
            let mut strip_points = 0usize;
            let mut s0 = 0;
            for k in 1..=group.len() {
                if k < group.len() && group[k].1 == group[s0].1 {
                    continue;
                }
                let members = &group[s0..k];
                s0 = k;
                strip_groups += 1;
                strip_points += members.len();
                if members.len() < options.min_points_per_strip {
                    continue;
                }
                let step = members.len().div_ceil(options.max_points_per_strip);
                let chosen: Vec<u32> = members.iter().step_by(step).map(|m| m.2).collect();
                let pts: Vec<Vector3<f64>> =
                    chosen.iter().filter_map(|&i| points[i as usize]).collect();
                let Some(plane) = fit_plane(&pts, None) else {
                    continue;
                };
                if plane.rmse_m > roughness_m || plane.normal.z < max_z_tilt_cos {
                    continue;
                }
                // the points must cover the cell, not a line of it
                if plane.spread_m[1] < 0.15 * cell_m {
                    continue;
                }
                parts.push((plane, chosen));
            }
            if parts.len() < 2 {
                return (None, strip_groups, strip_points);
            }
            let n0 = parts[0].0.normal;
            let cos_tol = normal_tolerance_rad.cos();
            parts.retain(|(p, _)| p.normal.dot(&n0) >= cos_tol);
            if parts.len() < 2 {
                return (None, strip_groups, strip_points);
            }
            let sloped = parts.iter().all(|(p, _)| p.normal.z < sloped_cos);
            let members: Vec<u32> = parts.into_iter().flat_map(|(_, m)| m).collect();
            let weights = vec![1.0; members.len()];
            (
                Some(Patch {
                    members,
                    weights,
                    sloped,
                    lookups: Vec::new(),
                }),
                strip_groups,
                strip_points,
            )
        })
        .collect();
    let groups: usize = results.iter().map(|r| r.1).sum();
    let pts: usize = results.iter().map(|r| r.2).sum();
    let density_per_m2 = if groups > 0 {
        pts as f64 / groups as f64 / (cell_m * cell_m)
    } else {
        0.0
    };
    let mut patches: Vec<Patch> = results.into_iter().filter_map(|r| r.0).collect();
    if patches.len() > options.max_patches {
        let (sloped, flat): (Vec<Patch>, Vec<Patch>) = patches.into_iter().partition(|p| p.sloped);
        let room = options.max_patches.saturating_sub(sloped.len()).max(1);
        let step = flat.len().div_ceil(room).max(1);
        patches = sloped;
        patches.extend(flat.into_iter().step_by(step));
    }
    (patches, density_per_m2)
}

/// The residuals of one patch at a calibration: plane fitted with the patch's weights.
fn patch_points(
    poses: &PoseSource<'_>,
    model: &Model,
    measurements: &[Measurement],
    patch: &Patch,
) -> Vec<Vector3<f64>> {
    let dt = model.calibration.time_offset_s;
    let fresh = patch.lookups.len() != patch.members.len();
    patch
        .members
        .iter()
        .enumerate()
        .map(|(k, &i)| {
            let m = &measurements[i as usize];
            patch
                .pose(poses, m, k, dt, false, fresh)
                .map_or(Vector3::new(f64::NAN, f64::NAN, f64::NAN), |p| {
                    model.point(&p, m)
                })
        })
        .collect()
}

/// Residuals of every patch (NaN for a point off the trajectory), refitting the planes.
fn residuals(
    poses: &PoseSource<'_>,
    model: &Model,
    measurements: &[Measurement],
    patches: &[Patch],
) -> Vec<Vec<f64>> {
    patches
        .par_iter()
        .map(|patch| {
            let pts = patch_points(poses, model, measurements, patch);
            let ok: Vec<(Vector3<f64>, f64)> = pts
                .iter()
                .zip(&patch.weights)
                .filter(|(p, _)| p.iter().all(|c| c.is_finite()))
                .map(|(p, w)| (*p, *w))
                .collect();
            let (p, w): (Vec<Vector3<f64>>, Vec<f64>) = ok.into_iter().unzip();
            match fit_plane(&p, Some(&w)) {
                Some(plane) => pts.iter().map(|x| plane.distance_m(*x)).collect(),
                None => vec![f64::NAN; pts.len()],
            }
        })
        .collect()
}

fn weighted_cost(patches: &[Patch], res: &[Vec<f64>]) -> (f64, f64) {
    let mut cost = 0.0;
    let mut sw = 0.0;
    for (p, r) in patches.iter().zip(res) {
        for (w, r) in p.weights.iter().zip(r) {
            if r.is_finite() {
                cost += w * r * r;
                sw += w;
            }
        }
    }
    (cost, sw)
}

/// The reduced normal equations at a calibration: `(N, g, cost, observations)`.
fn normal_equations(
    poses: &PoseSource<'_>,
    model: &Model,
    measurements: &[Measurement],
    patches: &[Patch],
    unknowns: &[Unknown],
) -> (DMatrix<f64>, Vec<f64>, f64) {
    let u = unknowns.len();
    let rates = unknowns.contains(&Unknown::TimeOffset);
    let dt = model.calibration.time_offset_s;
    let parts: Vec<(DMatrix<f64>, Vec<f64>, f64)> = patches
        .par_iter()
        .map(|patch| {
            let mut n_red = DMatrix::zeros(u, u);
            let mut g = vec![0.0; u];
            let mut jac = vec![Vector3::zeros(); u];
            let mut pts = Vec::with_capacity(patch.members.len());
            let mut rows: Vec<Vector3<f64>> = Vec::with_capacity(patch.members.len() * u);
            let fresh = patch.lookups.len() != patch.members.len();
            for (k, &i) in patch.members.iter().enumerate() {
                let m = &measurements[i as usize];
                match patch.pose(poses, m, k, dt, rates, fresh) {
                    Some(pose) => {
                        pts.push(model.point_and_jacobian(&pose, m, unknowns, &mut jac));
                        rows.extend_from_slice(&jac);
                    }
                    None => {
                        pts.push(Vector3::new(f64::NAN, f64::NAN, f64::NAN));
                        rows.extend(std::iter::repeat_n(Vector3::zeros(), u));
                    }
                }
            }
            let ok: Vec<(Vector3<f64>, f64)> = pts
                .iter()
                .zip(&patch.weights)
                .filter(|(p, _)| p.iter().all(|c| c.is_finite()))
                .map(|(p, w)| (*p, *w))
                .collect();
            let (okp, okw): (Vec<Vector3<f64>>, Vec<f64>) = ok.into_iter().unzip();
            let Some(plane) = fit_plane(&okp, Some(&okw)) else {
                return (n_red, g, 0.0);
            };
            let mut cost = 0.0;
            let [t1, t2] = plane.axes;
            let mut npp = Matrix3::zeros();
            let mut npx = vec![0.0; 3 * u];
            let mut b = vec![0.0; u];
            for ((x, row), &w) in pts.iter().zip(rows.chunks_exact(u)).zip(&patch.weights) {
                if !x.iter().all(|c| c.is_finite()) || w == 0.0 {
                    continue;
                }
                let d = *x - plane.centroid_m;
                let r = plane.normal.dot(&d);
                cost += w * r * r;
                let a = [t1.dot(&d), t2.dot(&d), -1.0];
                for (k, bk) in b.iter_mut().enumerate() {
                    *bk = plane.normal.dot(&row[k]);
                }
                for p in 0..3 {
                    for q in 0..3 {
                        npp[(p, q)] += w * a[p] * a[q];
                    }
                    for k in 0..u {
                        npx[p * u + k] += w * a[p] * b[k];
                    }
                }
                for k in 0..u {
                    g[k] += w * b[k] * r;
                    for l in 0..u {
                        n_red[(k, l)] += w * b[k] * b[l];
                    }
                }
            }
            let Some(inv) = spd_cholesky(npp).map(|f| f.inverse()) else {
                return (DMatrix::zeros(u, u), vec![0.0; u], 0.0);
            };
            // N_red -= N_px^T N_pp^-1 N_px
            for k in 0..u {
                for l in 0..u {
                    let mut s = 0.0;
                    for p in 0..3 {
                        for q in 0..3 {
                            s += npx[p * u + k] * inv[(p, q)] * npx[q * u + l];
                        }
                    }
                    n_red[(k, l)] -= s;
                }
            }
            (n_red, g, cost)
        })
        .collect();
    let mut n = DMatrix::zeros(u, u);
    let mut g = vec![0.0; u];
    let mut cost = 0.0;
    for (pn, pg, pc) in parts {
        cost += pc;
        n += pn;
        for (a, b) in g.iter_mut().zip(&pg) {
            *a += b;
        }
    }
    (n, g, cost)
}

/// Robust sigma (m) from the median absolute residual, and the new weights.
fn reweight(patches: &mut [Patch], res: &[Vec<f64>], floor_m: f64) -> f64 {
    let mut abs: Vec<f64> = res
        .iter()
        .flatten()
        .filter(|r| r.is_finite())
        .map(|r| r.abs())
        .collect();
    if abs.is_empty() {
        return floor_m;
    }
    let mid = abs.len() / 2;
    let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
    let sigma = (1.4826 * *median).max(floor_m);
    for (p, r) in patches.iter_mut().zip(res) {
        for (w, r) in p.weights.iter_mut().zip(r) {
            *w = if r.is_finite() {
                robust_weight(*r, sigma)
            } else {
                0.0
            };
        }
    }
    sigma
}

fn apply(c: &Calibration, unknowns: &[Unknown], dx: &[f64]) -> Calibration {
    let mut out = *c;
    for (u, d) in unknowns.iter().zip(dx) {
        u.add(&mut out, *d);
    }
    out
}

fn boresight_deg(c: &Calibration) -> [f64; 3] {
    [
        c.boresight_roll_rad.to_degrees(),
        c.boresight_pitch_rad.to_degrees(),
        c.boresight_heading_rad.to_degrees(),
    ]
}

/// Estimates the calibration from planar patches; `progress` sees every iteration and stops
/// the estimation by returning [`ControlFlow::Break`].
///
/// Errors: no measurements, fewer patches than needed (`3 x unknowns`, at least 10) in a round,
/// normal equations that stay singular (the geometry cannot determine the unknowns), or
/// [`CalibError::Stopped`].
pub fn calibrate_planes(
    input: &CalibInput<'_>,
    options: &PlanesOptions,
    progress: &mut dyn FnMut(&IterationRecord) -> ControlFlow<()>,
) -> Result<CalibResult, CalibError> {
    let unknowns = &options.unknowns;
    let u = unknowns.len();
    let ms = input.measurements;
    if ms.is_empty() {
        return Err(CalibError::NoData(
            "no pulse with a return in any strip".into(),
        ));
    }
    let poses = PoseSource::new(input.trajectory, &input.frame);
    let directions = strip_directions(&poses, input.strips.len(), ms);
    let mut warnings = Vec::new();
    if !has_opposite_strips(&directions) {
        warnings.push(
            "no two strips fly in opposite directions: pitch and heading are weakly determined"
                .to_string(),
        );
    }
    let strips_with_data = directions.iter().filter(|d| d.is_some()).count();
    if strips_with_data < 2 {
        return Err(CalibError::NoData(format!(
            "{strips_with_data} strip(s) with measurements inside the trajectory; overlapping strips are needed"
        )));
    }
    let sigma_range_m = input.range_sigma_m.max(0.002);
    let mut ranges: Vec<f64> = ms.iter().step_by(97).map(|m| m.range_m).collect();
    let mid = ranges.len() / 2;
    let median_range_m = *ranges.select_nth_unstable_by(mid, f64::total_cmp).1;
    let first_cell_m = options
        .first_cell_m
        .unwrap_or((0.1 * median_range_m).max(2.0));
    let needed_patches = (3 * u).max(10);

    let mut cal = input.initial;
    let mut history = Vec::new();
    let mut rmse_before_m = f64::NAN;
    let mut min_cell_m = options.min_cell_m;
    let mut cell_m = first_cell_m;
    let mut round = 0u32;
    let mut last_round = false;
    let mut total_iterations = 0u32;
    let mut timings = Timings::default();
    let final_state: Option<(Vec<Patch>, DMatrix<f64>, f64, usize)> = loop {
        round += 1;
        let model = Model::new(cal);
        let clock = Instant::now();
        // a large cell needs only a fraction of the points: about four times the cap per strip
        let stride = match min_cell_m {
            Some(min_cell) => ((cell_m / min_cell).powi(2) / 4.0).floor().max(1.0) as usize,
            None => (ms.len() / 400_000).max(1),
        };
        let sub: Option<Vec<Measurement>> =
            (stride > 1).then(|| ms.iter().step_by(stride).copied().collect());
        let search = sub.as_deref().unwrap_or(ms);
        let points = georeference_all(&poses, &model, search);
        timings.georef_s += clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        let tolerance_rad = if round == 1 { 20f64 } else { 8.0 }.to_radians();
        let roughness_m = 3.0 * sigma_range_m + 0.002 * cell_m;
        let (mut patches, density) =
            find_patches(&points, search, cell_m, roughness_m, tolerance_rad, options);
        let density = density * stride as f64;
        if stride > 1 {
            for p in patches.iter_mut() {
                for m in p.members.iter_mut() {
                    *m *= stride as u32;
                }
            }
        }
        drop(points);
        drop(sub);
        if !unknowns.contains(&Unknown::TimeOffset) {
            let dt = cal.time_offset_s;
            patches
                .par_iter_mut()
                .for_each(|p| p.cache_lookups(&poses, ms, dt));
        }
        timings.patch_search_s += clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        if min_cell_m.is_none() && density > 0.0 {
            min_cell_m = Some((24.0 / density).sqrt().max(0.5));
        }
        if patches.len() < needed_patches {
            return Err(CalibError::TooFewPatches {
                found: patches.len(),
                needed: needed_patches,
                detail: format!(
                    "round {round}, cells of {cell_m:.1} m, planarity {roughness_m:.3} m; the strips \
                     must overlap over planar ground or roofs"
                ),
            });
        }
        // intermediate rounds only need to bring the next round's patches together
        let tolerance_deg = if last_round {
            options.tolerance_deg
        } else {
            options.tolerance_deg.max(1e-4)
        };
        let mut lambda = 1e-4;
        for iteration in 1..=options.max_iterations_per_round {
            total_iterations += 1;
            let model = Model::new(cal);
            let res = residuals(&poses, &model, ms, &patches);
            reweight(&mut patches, &res, 0.5 * sigma_range_m);
            let (n, g, cost) = normal_equations(&poses, &model, ms, &patches, unknowns);
            let sw: f64 = patches.iter().flat_map(|p| p.weights.iter()).sum();
            let rmse_m = (cost / sw.max(1e-300)).sqrt();
            if rmse_before_m.is_nan() {
                rmse_before_m = rmse_m;
            }
            let mut accepted = None;
            for _ in 0..8 {
                let mut damped = n.clone();
                for k in 0..u {
                    damped[(k, k)] += lambda * n[(k, k)];
                }
                let minus_g = DVector::from_iterator(u, g.iter().map(|v| -v));
                let Some(step) = spd_cholesky(damped).map(|f| f.solve(&minus_g)) else {
                    lambda *= 10.0;
                    continue;
                };
                let trial = apply(&cal, unknowns, step.as_slice());
                let trial_res = residuals(&poses, &Model::new(trial), ms, &patches);
                let (trial_cost, _) = weighted_cost(&patches, &trial_res);
                if trial_cost <= cost {
                    lambda = (lambda * 0.1).max(1e-9);
                    accepted = Some((trial, step));
                    break;
                }
                lambda *= 10.0;
            }
            let observations: usize = patches.iter().map(|p| p.members.len()).sum();
            let (step_deg, converged) = match accepted {
                Some((trial, step)) => {
                    cal = trial;
                    let step_deg = step.as_slice()[..3]
                        .iter()
                        .map(|v| v.abs().to_degrees())
                        .fold(0.0, f64::max);
                    (step_deg, step_deg < tolerance_deg)
                }
                None => (0.0, true),
            };
            let record = IterationRecord {
                round,
                iteration,
                cell_m,
                patches: patches.len(),
                observations,
                rmse_m,
                boresight_deg: boresight_deg(&cal),
                step_deg,
            };
            if progress(&record).is_break() {
                return Err(CalibError::Stopped {
                    iterations: total_iterations,
                });
            }
            history.push(record);
            if converged {
                break;
            }
        }
        timings.adjustment_s += clock.elapsed().as_secs_f64();
        if last_round {
            // final statistics with the last weights
            let model = Model::new(cal);
            let (n, _, cost) = normal_equations(&poses, &model, ms, &patches, unknowns);
            let observations: usize = patches
                .iter()
                .map(|p| p.weights.iter().filter(|w| **w > 0.0).count())
                .sum();
            break Some((patches, n, cost, observations));
        }
        let min_cell = min_cell_m.unwrap_or(cell_m);
        if cell_m <= min_cell * 1.0001 {
            last_round = true;
        } else {
            cell_m = (cell_m * 0.5).max(min_cell);
        }
    };
    let Some((patches, n, cost, observations)) = final_state else {
        return Err(CalibError::NoConvergence("no final round".into()));
    };
    let redundancy = observations as f64 - 3.0 * patches.len() as f64 - u as f64;
    if redundancy <= 0.0 {
        return Err(CalibError::TooFewPatches {
            found: patches.len(),
            needed: needed_patches,
            detail: "no redundancy left".into(),
        });
    }
    let sigma0_sq = cost / redundancy;
    let Some(inv) = spd_cholesky(n).map(|f| f.inverse()) else {
        return Err(CalibError::Singular(format!(
            "the patches cannot separate {}",
            unknowns
                .iter()
                .map(|u| u.name())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    };
    let sigmas: Vec<f64> = (0..u).map(|k| (sigma0_sq * inv[(k, k)]).sqrt()).collect();
    let correlation: Vec<Vec<f64>> = (0..u)
        .map(|i| {
            (0..u)
                .map(|j| {
                    if i == j {
                        1.0
                    } else {
                        (inv[(i, j)] / (inv[(i, i)] * inv[(j, j)]).sqrt()).clamp(-1.0, 1.0)
                    }
                })
                .collect()
        })
        .collect();
    for i in 0..u {
        for j in i + 1..u {
            let r = correlation[i][j];
            if r.abs() > 0.9 {
                warnings.push(format!(
                    "{} and {} are correlated at {r:.3}: the flight cannot separate them well",
                    unknowns[i].name(),
                    unknowns[j].name()
                ));
            }
        }
    }
    if !patches.iter().any(|p| p.sloped) {
        warnings.push(
            "no sloped patches (roofs): pitch and heading rest on the terrain's slope alone".into(),
        );
    }
    let sw: f64 = patches.iter().flat_map(|p| p.weights.iter()).sum();
    Ok(CalibResult {
        method: "planes",
        calibration: cal,
        unknowns: unknowns.clone(),
        sigmas,
        correlation,
        observations: observations as u64,
        patches: patches.len(),
        iterations: total_iterations,
        rmse_before_m,
        rmse_after_m: (cost / sw.max(1e-300)).sqrt(),
        history,
        warnings,
        target_measurements: Vec::new(),
        timings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huber_weights_are_one_inside_fall_off_outside_and_vanish_beyond_the_cutoff() {
        assert_eq!(robust_weight(0.01, 0.01), 1.0);
        assert!((robust_weight(0.04, 0.01) - 0.5).abs() < 1e-12);
        assert_eq!(robust_weight(-0.09, 0.01), 0.0);
    }

    fn measurement(strip: u16) -> Measurement {
        Measurement {
            strip,
            time_s: 0.0,
            range_m: 100.0,
            scan_angle_rad: 0.0,
            along_angle_rad: 0.0,
        }
    }

    /// Two strips' points over two 10 m cells: a flat one and one with a 3 m step (a wall).
    #[test]
    fn a_flat_overlap_becomes_a_patch_and_a_cell_across_a_wall_does_not() {
        let mut points = Vec::new();
        let mut ms = Vec::new();
        for strip in 0..2u16 {
            for i in 0..20 {
                for j in 0..10 {
                    let (x, y) = (0.25 + i as f64 * 0.5, 0.25 + j as f64 * 1.0);
                    let noise = 0.002 * (((i * 7 + j * 3 + strip as usize) % 5) as f64 - 2.0);
                    points.push(Some(Vector3::new(x, y, 0.01 * x + noise)));
                    ms.push(measurement(strip));
                    let step = if x > 5.0 { 3.0 } else { 0.0 };
                    points.push(Some(Vector3::new(x + 10.0, y, step + noise)));
                    ms.push(measurement(strip));
                }
            }
        }
        let options = PlanesOptions {
            max_points_per_strip: 200,
            ..PlanesOptions::default()
        };
        let (patches, density) = find_patches(&points, &ms, 10.0, 0.05, 0.2, &options);
        assert_eq!(patches.len(), 1, "{patches:?}");
        assert_eq!(patches[0].members.len(), 400);
        assert!(
            patches[0]
                .members
                .iter()
                .all(|&m| points[m as usize].is_some_and(|p| p.x < 10.0))
        );
        assert!((density - 2.0).abs() < 1e-9, "{density}");
    }
}
