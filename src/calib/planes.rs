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
//! # Covariance
//!
//! `N` is the Gauss-Newton matrix of the problem with the planes eliminated, and it is not the
//! curvature of the cost the iteration minimises. Refitting a plane to its points makes the
//! cost depend on where in the plane each point lies, through the plane's tilt: the
//! residual's second derivative `d^2 r_i / (d alpha d x) = t1 . dX_i/dx` is the point's motion
//! *along* the plane, which is large where `n . dX_i/dx` is small (a heading or horizontal
//! correction slides points across flat ground and moves them by a hundredth of that in
//! height). Weighted by the residuals it gives `K = sum w r (t1 . dX/dx, t2 . dX/dx, 0)`, and
//! the reduced Hessian of the cost is
//!
//! ```text
//! H = N_xx - (N_px + K)^T N_pp^-1 (N_px + K)
//! ```
//!
//! `K` is of the order of the range noise; its square is a negative curvature that does not
//! average out over the patches. Along the directions the patches determine well it is lost in
//! `N`; along those the block determines only through the ground's slope (a line's heading
//! and horizontal offsets) it is not: on `mars-3000-drift` the cost along a line's heading
//! offset curves at 0.3 of what `N` says. The estimate is where the cost is least (the
//! iteration uses `N` for its steps and the cost itself for accepting them), so its response
//! to the noise is `H^-1` times the gradient's, whose covariance is `sigma0^2 N`: the
//! a-posteriori covariance is the sandwich
//!
//! ```text
//! C = sigma0^2 H^-1 N H^-1,   sigma0^2 = sum w r^2 / (n - 3 P - u)
//! ```
//!
//! (`n` observations, `P` patches, `u` unknowns, the priors counted as observations of their
//! unknowns). It is `sigma0^2 N^-1` where `K` vanishes; where `H` is not positive definite the
//! result falls back to `sigma0^2 N^-1` with a warning. A term's sigma may then exceed its
//! prior: the estimate follows the noise further than the prior alone would leave it.
//!
//! # Strip adjustment: per-line trajectory corrections
//!
//! With a trajectory model ([`super::strip_corrections`]: `offset`, `linear`, `spline`) each
//! line's corrections are unknowns beside the calibration, entering in the rounds at the two
//! finest cell sizes (once the boresight has brought the strips together). A point's row `b_i`
//! then has the global entries and, for the trajectory, only the six components of the (at
//! most four) basis functions non-zero at its time, all of its own line. Each patch is
//! eliminated as above over the unknowns it touches (the globals and its two or three lines'
//! local terms) and scattered into the normal matrix, which is block-sparse in lines: the
//! global rows are dense, and a line's block couples only with the lines it overlaps. With
//! `u + 6 K L` unknowns (`K` basis functions, `L` lines: 483 for 40 lines and `linear`) the
//! matrix is solved by a dense Cholesky factorisation, a fraction of a second next to the
//! accumulation over the patches, which is linear in the patches and parallel. It is factorised
//! scaled to a unit diagonal ([`super::linalg::ScaledCholesky`]): its diagonal spans 1e13
//! (radians seen from 3 km) to about 1e-3 (metres that mostly their priors hold, weighted
//! `(sigma_obs_m / sigma_prior)^2`, at 2 mm range noise), and unscaled a
//! relative pivot floor refused it, so that the damping never came down and the iteration
//! stalled short of the minimum. An iteration in which no damping gives a factorisable system
//! is an error, not a convergence.
//!
//! Weights: every coefficient has the a-priori observation `x = 0` with the POS's sigma (from
//! the SMRMSG or the defaults of [`super::strip_corrections::CorrectionOptions`]; drifts per
//! minute with the same sigma), weighted `(sigma_obs_m / sigma_prior)^2` against the point
//! observations of robust sigma `sigma_obs_m`. Lines may be held fixed (references).
//!
//! Datum: relative observations leave a block's common translation and rotation free, and a
//! common attitude offset of every line is the boresight itself. With no control point and no
//! fixed line, the mean over the lines of each component's mean correction is held at zero
//! (six conditions of weight `10^6` times the priors'): the block keeps the mean position and
//! orientation of its recorded trajectory, and the boresight takes the lines' common attitude.
//! With a fixed line or control the datum comes from them.
//!
//! Ground control: a control point (a surveyed check point used as control) makes a patch of
//! every strip's points within a radius holding about 24 of them, planar and near level, whose
//! plane must pass through the point: the point enters the plane fit with weight
//! `(sigma_obs_m / sigma_control)^2` and has no Jacobian of its own, so that it pulls the planes,
//! and through them the lines and the calibration, to the ground. Points held out stay check
//! points for the report.
//!
//! Statistics: sigmas come from the covariance above over all unknowns; a line's term whose
//! posterior variance is more than half its prior's is reported as not observable from the
//! block's geometry, and a global unknown correlated above 0.9 with a line's term is warned
//! about. The Gauss-Newton steps are damped only while they fail (Levenberg-Marquardt down to
//! no damping), because damping scaled by the diagonal would stall the directions only the
//! priors determine.

use super::LocalPose;
use super::linalg::{Plane, ScaledCholesky, fit_plane, spd_cholesky};
use super::strip_corrections::{
    COMPONENTS, CorrectionModel, CorrectionOptions, LineCorrection, SPAN_MARGIN_S,
    corrected_trajectory, correction_jacobian,
};
use super::{
    CalibError, CalibInput, CalibResult, IterationRecord, Measurement, Model, PoseSource, Timings,
    Unknown, georeference_all, has_opposite_strips, strip_directions,
};
use crate::georef::Calibration;
use crate::trajectory::Lookup;
use nalgebra::Vector3;
use nalgebra::{DMatrix, DVector, Matrix3};
use rayon::prelude::*;
use std::borrow::Cow;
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
    /// Per-line trajectory corrections ([`super::strip_corrections`]); none by default.
    pub trajectory: CorrectionOptions,
    /// Ground control: surveyed points the georeferenced surface must pass through.
    pub control: Vec<ControlPoint>,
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
            trajectory: CorrectionOptions::default(),
            control: Vec::new(),
        }
    }
}

/// One patch: the measurements in it and their robust weights, and for a control patch the
/// surveyed point its plane must pass through.
#[derive(Clone, Debug)]
struct Patch {
    members: Vec<u32>,
    weights: Vec<f64>,
    sloped: bool,
    /// Trajectory interval and fraction of each member, while the time offset is fixed.
    lookups: Vec<Option<(u32, f64)>>,
    /// The control point of a control patch.
    control: Option<PatchControl>,
}

/// A control point in a patch: it enters the plane fit as one more point, of its own weight.
#[derive(Clone, Copy, Debug)]
struct PatchControl {
    /// In the working frame (m).
    position_m: Vector3<f64>,
    /// One-sigma of its height (m).
    sigma_m: f64,
    /// Its weight in the plane fit, `(sigma_obs_m / sigma_m)^2` (set by [`reweight`]).
    weight: f64,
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

    /// The plane through the members (and the control point) with their weights.
    fn fit(&self, pts: &[Vector3<f64>]) -> Option<super::linalg::Plane> {
        let mut p: Vec<Vector3<f64>> = Vec::with_capacity(pts.len() + 1);
        let mut w: Vec<f64> = Vec::with_capacity(pts.len() + 1);
        for (x, wi) in pts.iter().zip(&self.weights) {
            if x.iter().all(|c| c.is_finite()) {
                p.push(*x);
                w.push(*wi);
            }
        }
        if let Some(c) = self.control {
            p.push(c.position_m);
            w.push(c.weight);
        }
        fit_plane(&p, Some(&w))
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
                    control: None,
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

/// The points of one patch's members at a calibration (NaN off the trajectory).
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

/// The residuals of one patch's members (NaN for a point off the trajectory) and the control
/// point's weighted squared residual, the plane refitted.
struct PatchResiduals {
    members: Vec<f64>,
    control_cost: f64,
}

/// Residuals of every patch, refitting the planes.
fn residuals(
    poses: &PoseSource<'_>,
    model: &Model,
    measurements: &[Measurement],
    patches: &[Patch],
) -> Vec<PatchResiduals> {
    patches
        .par_iter()
        .map(|patch| {
            let pts = patch_points(poses, model, measurements, patch);
            match patch.fit(&pts) {
                Some(plane) => PatchResiduals {
                    members: pts.iter().map(|x| plane.distance_m(*x)).collect(),
                    control_cost: patch
                        .control
                        .map_or(0.0, |c| c.weight * plane.distance_m(c.position_m).powi(2)),
                },
                None => PatchResiduals {
                    members: vec![f64::NAN; pts.len()],
                    control_cost: 0.0,
                },
            }
        })
        .collect()
}

fn weighted_cost(patches: &[Patch], res: &[PatchResiduals]) -> f64 {
    let mut cost = 0.0;
    for (p, r) in patches.iter().zip(res) {
        cost += r.control_cost;
        for (w, r) in p.weights.iter().zip(&r.members) {
            if r.is_finite() {
                cost += w * r * r;
            }
        }
    }
    cost
}

/// The lines' corrections being estimated, and where their unknowns sit after the global ones.
#[derive(Clone, Debug)]
struct Block {
    lines: Vec<LineCorrection>,
    /// Index into `lines` of each strip's line.
    by_strip: Vec<Option<usize>>,
    /// First unknown of each line (after the `u` global ones), `None` when held fixed.
    starts: Vec<Option<usize>>,
    n_traj: usize,
    /// A-priori sigmas of the six components (m, m, m, rad, rad, rad).
    prior_sigmas: [f64; 6],
    /// Whether the corrections are estimated in this round.
    active: bool,
    /// Hold the block's mean correction at zero (no control and no fixed line: module docs).
    mean_datum: bool,
}

impl Block {
    /// The lines of `names` that have measurements; `control` says whether control points
    /// will give the datum.
    fn new(
        options: &CorrectionOptions,
        names: &[String],
        measurements: &[Measurement],
        dt: f64,
        control: bool,
    ) -> Result<Block, CalibError> {
        let strips = names.len();
        let mut span: Vec<Option<(f64, f64)>> = vec![None; strips];
        for m in measurements {
            if let Some(s) = span.get_mut(m.strip as usize) {
                let t = m.time_s + dt;
                *s = Some(s.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
            }
        }
        let mut lines = Vec::new();
        let mut by_strip = vec![None; strips];
        if options.model != CorrectionModel::None {
            for (s, sp) in span.iter().enumerate() {
                if let Some((a, b)) = sp {
                    let mut l = LineCorrection::new(s, *a, *b, options.model);
                    l.name = names[s].clone();
                    l.fixed = options.fixed_strips.contains(&s);
                    by_strip[s] = Some(lines.len());
                    lines.push(l);
                }
            }
        }
        for f in &options.fixed_strips {
            if *f >= strips {
                return Err(CalibError::BadOption {
                    option: "fix-lines".into(),
                    message: format!("line {} does not exist: there are {strips}", f + 1),
                });
            }
        }
        // the spans (with their margins) must not overlap in time: one correction per instant
        let mut order: Vec<&LineCorrection> = lines.iter().collect();
        order.sort_by(|a, b| a.t_start_s.total_cmp(&b.t_start_s));
        for w in order.windows(2) {
            if w[1].t_start_s - SPAN_MARGIN_S <= w[0].t_end_s + SPAN_MARGIN_S {
                return Err(CalibError::BadOption {
                    option: "trajectory-model".into(),
                    message: format!(
                        "lines {} and {} are flown at the same time ({:.1} to {:.1} s and {:.1} \
                         to {:.1} s): per-line corrections need lines that follow one another",
                        w[0].strip + 1,
                        w[1].strip + 1,
                        w[0].t_start_s,
                        w[0].t_end_s,
                        w[1].t_start_s,
                        w[1].t_end_s
                    ),
                });
            }
        }
        let mut starts = Vec::with_capacity(lines.len());
        let mut n_traj = 0;
        for l in &lines {
            if l.fixed {
                starts.push(None);
            } else {
                starts.push(Some(n_traj));
                n_traj += 6 * l.basis_count();
            }
        }
        Ok(Block {
            lines,
            by_strip,
            starts,
            n_traj,
            prior_sigmas: options.sigmas(),
            active: false,
            mean_datum: !control && options.fixed_strips.is_empty(),
        })
    }

    /// Unknowns estimated now.
    fn unknowns(&self) -> usize {
        if self.active { self.n_traj } else { 0 }
    }

    /// The current corrections as a trajectory, or the recorded one when there are none.
    fn trajectory<'t>(
        &self,
        base: &'t crate::trajectory::Trajectory,
        frame: &crate::geodesy::LocalEnu,
    ) -> Result<Cow<'t, crate::trajectory::Trajectory>, CalibError> {
        let any = self
            .lines
            .iter()
            .any(|l| l.coefficients.iter().any(|c| *c != [0.0; 6]));
        if !any {
            return Ok(Cow::Borrowed(base));
        }
        corrected_trajectory(base, frame, &self.lines)
            .map(Cow::Owned)
            .map_err(|e| CalibError::NoConvergence(format!("corrected trajectory: {e}")))
    }

    /// Adds `dx` (the trajectory part of a step) to the coefficients.
    fn apply(&self, dx: &[f64]) -> Block {
        let mut out = self.clone();
        if !self.active {
            return out;
        }
        for (l, start) in out.lines.iter_mut().zip(&self.starts) {
            let Some(s) = start else { continue };
            for (k, c) in l.coefficients.iter_mut().enumerate() {
                for (i, ci) in c.iter_mut().enumerate() {
                    *ci += dx[s + 6 * k + i];
                }
            }
        }
        out
    }

    /// Each estimated coefficient's index (after the globals), value and a-priori sigma, in
    /// the order of the indices (`priors()[j].0 == j`).
    fn priors(&self) -> Vec<(usize, f64, f64)> {
        let mut out = Vec::new();
        if !self.active {
            return out;
        }
        for (l, start) in self.lines.iter().zip(&self.starts) {
            let Some(s) = start else { continue };
            for (k, c) in l.coefficients.iter().enumerate() {
                for (i, ci) in c.iter().enumerate() {
                    out.push((s + 6 * k + i, *ci, self.prior_sigmas[i]));
                }
            }
        }
        out
    }

    /// The datum condition, one per component: the mean over the free lines of each line's
    /// mean correction, as `(index, factor)` pairs of the unknowns it sums.
    fn datum_rows(&self) -> Vec<Vec<(usize, f64)>> {
        if !self.active || !self.mean_datum {
            return Vec::new();
        }
        let free = self.starts.iter().filter(|s| s.is_some()).count();
        if free == 0 {
            return Vec::new();
        }
        (0..6)
            .map(|c| {
                let mut row = Vec::new();
                for (l, start) in self.lines.iter().zip(&self.starts) {
                    let Some(s) = start else { continue };
                    // the line's mean correction: the offset term, or the spline's mean node
                    let terms: Vec<usize> = match l.model {
                        CorrectionModel::Spline { .. } => (0..l.basis_count()).collect(),
                        _ => vec![0],
                    };
                    let f = 1.0 / (free * terms.len()) as f64;
                    for k in terms {
                        row.push((s + 6 * k + c, f));
                    }
                }
                row
            })
            .collect()
    }

    /// The datum condition's cost with weight `w` per component.
    fn datum_cost(&self, weights: &[f64; 6]) -> f64 {
        let x = self.priors();
        self.datum_rows()
            .iter()
            .zip(weights)
            .map(|(row, w)| {
                let v: f64 = row.iter().map(|(j, f)| f * x[*j].1).sum();
                w * v * v
            })
            .sum()
    }

    /// The priors' cost with observation sigma `sigma_obs_m`: `sum (sigma_obs_m / sigma_j)^2 x_j^2`,
    /// and the datum condition's.
    fn prior_cost(&self, sigma_obs_m: f64) -> f64 {
        self.priors()
            .iter()
            .map(|(_, x, s)| (sigma_obs_m / s).powi(2) * x * x)
            .sum::<f64>()
            + self.datum_cost(&datum_weights(self, sigma_obs_m))
    }

    /// The trajectory unknowns of measurement `m` at trajectory time `t_s`: `(index after the
    /// globals, basis value)`, and the line's first unknown.
    #[inline]
    fn basis(&self, m: &Measurement, t_s: f64) -> Option<LineBasis> {
        if !self.active {
            return None;
        }
        let li = (*self.by_strip.get(m.strip as usize)?)?;
        let start = self.starts[li]?;
        let (b, n) = self.lines[li].basis(t_s);
        Some((start, b, n))
    }
}

/// A measurement's line terms: the line's first unknown, the basis functions `(index, value)`
/// non-zero at its time, and how many there are.
type LineBasis = (usize, [(usize, f64); 4], usize);

/// `N_xx - M^T N_pp^-1 M` over a patch's `ml` unknowns (row-major), `M` the 3 x `ml` coupling
/// of its plane to them.
fn schur_reduced(nxx: &[f64], m: &[f64], npp_inv: &Matrix3<f64>, ml: usize) -> Vec<f64> {
    let mut t = vec![0.0; 3 * ml];
    for p in 0..3 {
        for l in 0..ml {
            t[p * ml + l] = (0..3).map(|q| npp_inv[(p, q)] * m[q * ml + l]).sum();
        }
    }
    let mut out = nxx.to_vec();
    for l in 0..ml {
        for q in 0..ml {
            out[l * ml + q] -= (0..3).map(|p| m[p * ml + l] * t[p * ml + q]).sum::<f64>();
        }
    }
    out
}

/// `(N, g, cost, H)`: the normal matrix, the gradient, the cost and the full reduced Hessian.
type NormalEquations = (DMatrix<f64>, Vec<f64>, f64, Option<DMatrix<f64>>);

/// The reduced normal equations at a calibration and corrections over the `u` global unknowns
/// followed by the block's, the planes eliminated per patch (each patch touching only the
/// unknowns of its own lines), and with `full` the reduced Hessian with the residuals' coupling of
/// the planes to the points' in-plane motion (module docs).
fn normal_equations(
    poses: &PoseSource<'_>,
    model: &Model,
    measurements: &[Measurement],
    patches: &[Patch],
    unknowns: &[Unknown],
    block: &Block,
    full: bool,
) -> NormalEquations {
    let u = unknowns.len();
    let n_all = u + block.unknowns();
    let rates = unknowns.contains(&Unknown::TimeOffset);
    let dt = model.calibration.time_offset_s;
    let turn = poses.level_turn();
    let chunk = patches
        .len()
        .div_ceil(4 * rayon::current_num_threads())
        .max(1);
    let parts: Vec<NormalEquations> = patches
        .par_chunks(chunk)
        .map(|group| {
            let mut n_glob = DMatrix::zeros(n_all, n_all);
            let mut h_glob = full.then(|| DMatrix::zeros(n_all, n_all));
            let mut g_glob = vec![0.0; n_all];
            let mut cost_all = 0.0;
            let mut scratch = ReduceScratch::new(u);
            for patch in group {
                let Some(red) = reduce_patch(
                    poses,
                    model,
                    measurements,
                    patch,
                    unknowns,
                    block,
                    rates,
                    dt,
                    &turn,
                    full,
                    &mut scratch,
                ) else {
                    continue;
                };
                let ml = red.idx.len();
                for l in 0..ml {
                    let gl = red.idx[l];
                    g_glob[gl] += red.g[l];
                    for q in 0..ml {
                        n_glob[(gl, red.idx[q])] += red.n[l * ml + q];
                    }
                }
                if let (Some(hg), Some(h)) = (h_glob.as_mut(), red.h.as_ref()) {
                    for l in 0..ml {
                        for q in 0..ml {
                            hg[(red.idx[l], red.idx[q])] += h[l * ml + q];
                        }
                    }
                }
                cost_all += red.cost;
            }
            (n_glob, g_glob, cost_all, h_glob)
        })
        .collect();
    let mut n = DMatrix::zeros(n_all, n_all);
    let mut g = vec![0.0; n_all];
    let mut cost = 0.0;
    let mut h_all = full.then(|| DMatrix::zeros(n_all, n_all));
    for (pn, pg, pc, ph) in parts {
        cost += pc;
        n += pn;
        if let (Some(a), Some(b)) = (h_all.as_mut(), ph) {
            *a += b;
        }
        for (a, b) in g.iter_mut().zip(&pg) {
            *a += b;
        }
    }
    (n, g, cost, h_all)
}

/// Working buffers of [`reduce_patch`].
struct ReduceScratch {
    jac: Vec<Vector3<f64>>,
    pts: Vec<Vector3<f64>>,
    entries: Vec<(usize, Vector3<f64>)>,
    spans: Vec<std::ops::Range<usize>>,
    b: Vec<(usize, f64)>,
}

impl ReduceScratch {
    fn new(u: usize) -> Self {
        ReduceScratch {
            jac: vec![Vector3::zeros(); u],
            pts: Vec::new(),
            entries: Vec::new(),
            spans: Vec::new(),
            b: Vec::new(),
        }
    }
}

/// One patch's contribution to the reduced normal equations, its plane eliminated: the
/// unknowns it touches (`idx`, global indices), `N` over them (row-major), `g` and the cost.
struct ReducedPatch {
    idx: Vec<usize>,
    n: Vec<f64>,
    /// With `full`: the reduced Hessian with the residuals' second-order coupling of the plane
    /// to the points' in-plane motion (module docs), row-major as `n`.
    h: Option<Vec<f64>>,
    g: Vec<f64>,
    cost: f64,
}

#[allow(clippy::too_many_arguments)]
fn reduce_patch(
    poses: &PoseSource<'_>,
    model: &Model,
    measurements: &[Measurement],
    patch: &Patch,
    unknowns: &[Unknown],
    block: &Block,
    rates: bool,
    dt: f64,
    turn: &super::LevelTurn,
    full: bool,
    scratch: &mut ReduceScratch,
) -> Option<ReducedPatch> {
    let u = unknowns.len();
    let ReduceScratch {
        jac,
        pts,
        entries,
        spans,
        b,
    } = scratch;
    pts.clear();
    entries.clear();
    spans.clear();
    let fresh = patch.lookups.len() != patch.members.len();
    for (k, &i) in patch.members.iter().enumerate() {
        let m = &measurements[i as usize];
        let first = entries.len();
        let Some(pose) = patch.pose(poses, m, k, dt, rates, fresh) else {
            pts.push(Vector3::new(f64::NAN, f64::NAN, f64::NAN));
            spans.push(first..first);
            continue;
        };
        let x = model.point_and_jacobian(&pose, m, unknowns, jac);
        entries.extend(jac.iter().enumerate().map(|(j, v)| (j, *v)));
        if let Some((start, basis, nb)) = block.basis(m, m.time_s + dt) {
            let d = correction_jacobian(&pose, &x, turn);
            for &(kb, phi) in &basis[..nb] {
                for (c, dc) in d.iter().enumerate() {
                    entries.push((u + start + 6 * kb + c, dc * phi));
                }
            }
        }
        pts.push(x);
        spans.push(first..entries.len());
    }
    let plane = patch.fit(pts)?;
    reduce_points(
        &plane,
        pts,
        entries,
        spans,
        &patch.weights,
        patch.control,
        full,
        b,
    )
}

/// [`reduce_patch`] once the points are georeferenced: `pts` with their plane, each member's
/// `(unknown, dX/dx)` pairs in `entries[spans[k]]`, and the weights.
#[allow(clippy::too_many_arguments)]
fn reduce_points(
    plane: &Plane,
    pts: &[Vector3<f64>],
    entries: &[(usize, Vector3<f64>)],
    spans: &[std::ops::Range<usize>],
    weights: &[f64],
    control: Option<PatchControl>,
    full: bool,
    b: &mut Vec<(usize, f64)>,
) -> Option<ReducedPatch> {
    // the patch's unknowns, local indices by binary search
    let mut idx: Vec<usize> = entries.iter().map(|(j, _)| *j).collect();
    idx.sort_unstable();
    idx.dedup();
    let ml = idx.len();
    let [t1, t2] = plane.axes;
    let mut npp = Matrix3::zeros();
    let mut gp = Vector3::zeros();
    let mut npx = vec![0.0; 3 * ml];
    let mut nxx = vec![0.0; ml * ml];
    let mut gx = vec![0.0; ml];
    // sum w r d^2 r / (d plane d x): the in-plane motion of the points, weighted by residual
    let mut kpx = if full { vec![0.0; 3 * ml] } else { Vec::new() };
    let mut cost = 0.0;
    // the members, and the control point as one more point without unknowns
    let control = control.map(|c| (c.position_m, 0..0, c.weight));
    let members = pts
        .iter()
        .zip(spans.iter())
        .zip(weights)
        .map(|((x, span), w)| (*x, span.clone(), *w));
    for (x, span, w) in members.chain(control) {
        if !x.iter().all(|c| c.is_finite()) || w == 0.0 {
            continue;
        }
        let d = x - plane.centroid_m;
        let r = plane.normal.dot(&d);
        cost += w * r * r;
        let a = Vector3::new(t1.dot(&d), t2.dot(&d), -1.0);
        npp += a * a.transpose() * w;
        gp += a * (w * r);
        b.clear();
        for (j, v) in &entries[span] {
            let l = idx.partition_point(|q| q < j);
            b.push((l, plane.normal.dot(v)));
            if full {
                kpx[l] += w * r * t1.dot(v);
                kpx[ml + l] += w * r * t2.dot(v);
            }
        }
        for &(l, bl) in b.iter() {
            gx[l] += w * bl * r;
            for p in 0..3 {
                npx[p * ml + l] += w * a[p] * bl;
            }
            for &(q, bq) in b.iter() {
                nxx[l * ml + q] += w * bl * bq;
            }
        }
    }
    let inv = spd_cholesky(npp).map(|f| f.inverse())?;
    // N_red = N_xx - N_px^T N_pp^-1 N_px, g_red = g_x - N_px^T N_pp^-1 g_p, and with `full`
    // H_red = N_xx - (N_px + K)^T N_pp^-1 (N_px + K)
    let ig = inv * gp;
    for (l, gl) in gx.iter_mut().enumerate() {
        *gl -= (0..3).map(|p| npx[p * ml + l] * ig[p]).sum::<f64>();
    }
    let h = full.then(|| {
        let m: Vec<f64> = npx.iter().zip(&kpx).map(|(a, k)| a + k).collect();
        schur_reduced(&nxx, &m, &inv, ml)
    });
    let n = schur_reduced(&nxx, &npx, &inv, ml);
    Some(ReducedPatch {
        idx,
        n,
        h,
        g: gx,
        cost,
    })
}

/// The unknowns' names, comma-separated, for an error message.
fn unknown_names(unknowns: &[Unknown]) -> String {
    unknowns
        .iter()
        .map(|u| u.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The datum condition's weight per component: far above any line's prior, so that it holds
/// to a micrometre or a microradian while the normal matrix stays positive definite.
fn datum_weights(block: &Block, sigma_obs_m: f64) -> [f64; 6] {
    block.prior_sigmas.map(|s| 1e6 * (sigma_obs_m / s).powi(2))
}

/// Adds the block's a-priori observations (`x_j = 0` with sigma `sigma_j`, in the units of
/// observations of sigma `sigma_obs_m`) and its datum condition to the normal equations; returns
/// their cost.
fn add_priors(
    n: &mut DMatrix<f64>,
    g: &mut [f64],
    u: usize,
    block: &Block,
    sigma_obs_m: f64,
) -> f64 {
    let mut cost = 0.0;
    let x = block.priors();
    for &(j, xj, s) in &x {
        let w = (sigma_obs_m / s).powi(2);
        n[(u + j, u + j)] += w;
        g[u + j] += w * xj;
        cost += w * xj * xj;
    }
    let weights = datum_weights(block, sigma_obs_m);
    for (row, &w) in block.datum_rows().iter().zip(&weights) {
        let v: f64 = row.iter().map(|(j, f)| f * x[*j].1).sum();
        for (j, fj) in row {
            g[u + j] += w * fj * v;
            for (k, fk) in row {
                n[(u + j, u + k)] += w * fj * fk;
            }
        }
        cost += w * v * v;
    }
    cost
}

/// Robust sigma (m) from the median absolute residual, and the new weights; control points
/// get `(sigma / sigma_control)^2`.
fn reweight(patches: &mut [Patch], res: &[PatchResiduals], floor_m: f64) -> f64 {
    let mut abs: Vec<f64> = res
        .iter()
        .flat_map(|r| r.members.iter())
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
        for (w, r) in p.weights.iter_mut().zip(&r.members) {
            *w = if r.is_finite() {
                robust_weight(*r, sigma)
            } else {
                0.0
            };
        }
        if let Some(c) = p.control.as_mut() {
            c.weight = (sigma / c.sigma_m).powi(2);
        }
    }
    sigma
}

/// A surveyed point used as ground control: the surface under it must pass through it.
#[derive(Clone, Debug, PartialEq)]
pub struct ControlPoint {
    pub id: String,
    /// Its position in the working frame (m).
    pub position_m: Vector3<f64>,
    /// One-sigma of its height (m).
    pub sigma_m: f64,
}

/// Control patches: for each control point, each strip's points within `radius_m` of it
/// (horizontally), planar and near level, with the control point as part of the plane.
fn control_patches(
    points: &[Option<Vector3<f64>>],
    measurements: &[Measurement],
    control: &[ControlPoint],
    radius_m: f64,
    roughness_m: f64,
    options: &PlanesOptions,
) -> Vec<Patch> {
    use std::collections::HashMap;
    if control.is_empty() {
        return Vec::new();
    }
    let cell = |x: f64, y: f64| ((x / radius_m).floor() as i64, (y / radius_m).floor() as i64);
    let mut near: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (c, cp) in control.iter().enumerate() {
        let (cx, cy) = cell(cp.position_m.x, cp.position_m.y);
        for dx in -1..=1 {
            for dy in -1..=1 {
                near.entry((cx + dx, cy + dy)).or_default().push(c);
            }
        }
    }
    let r2 = radius_m * radius_m;
    let mut hits: Vec<(usize, u16, u32)> = points
        .par_iter()
        .enumerate()
        .flat_map_iter(|(i, p)| {
            let mut out = Vec::new();
            if let Some(p) = p
                && let Some(cs) = near.get(&cell(p.x, p.y))
            {
                for &c in cs {
                    let d = p - control[c].position_m;
                    if d.x * d.x + d.y * d.y <= r2 {
                        out.push((c, measurements[i].strip, i as u32));
                    }
                }
            }
            out
        })
        .collect();
    hits.par_sort_unstable();
    let level_cos = 20f64.to_radians().cos();
    let mut patches = Vec::new();
    let mut start = 0;
    while start < hits.len() {
        let c = hits[start].0;
        let end = start + hits[start..].partition_point(|h| h.0 == c);
        let mut members: Vec<u32> = Vec::new();
        let mut s0 = start;
        while s0 < end {
            let strip = hits[s0].1;
            let s1 = s0 + hits[s0..end].partition_point(|h| h.1 == strip);
            let group = &hits[s0..s1];
            s0 = s1;
            if group.len() < options.min_points_per_strip {
                continue;
            }
            let step = group.len().div_ceil(2 * options.max_points_per_strip);
            let chosen: Vec<u32> = group.iter().step_by(step).map(|h| h.2).collect();
            let pts: Vec<Vector3<f64>> =
                chosen.iter().filter_map(|&i| points[i as usize]).collect();
            match fit_plane(&pts, None) {
                Some(pl) if pl.rmse_m <= roughness_m && pl.normal.z.abs() >= level_cos => {
                    members.extend(chosen)
                }
                _ => {}
            }
        }
        if !members.is_empty() {
            let weights = vec![1.0; members.len()];
            patches.push(Patch {
                members,
                weights,
                sloped: false,
                lookups: Vec::new(),
                control: Some(PatchControl {
                    position_m: control[c].position_m,
                    sigma_m: control[c].sigma_m,
                    weight: 1.0,
                }),
            });
        }
        start = end;
    }
    patches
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

/// The largest change of an attitude correction in a step (deg) and of a position one (m).
fn trajectory_step(block: &Block, dx: &[f64]) -> (f64, f64) {
    let mut att: f64 = 0.0;
    let mut pos: f64 = 0.0;
    for (j, _, _) in block.priors() {
        if j % 6 < 3 {
            pos = pos.max(dx[j].abs());
        } else {
            att = att.max(dx[j].abs().to_degrees());
        }
    }
    (att, pos)
}

/// The last round's patches, normal matrix, points' and priors' weighted costs, and the
/// number of observations.
type FinalState = (
    Vec<Patch>,
    DMatrix<f64>,
    Option<DMatrix<f64>>,
    f64,
    f64,
    usize,
);

/// Estimates the calibration from planar patches; `progress` sees every iteration and stops
/// the estimation by returning [`ControlFlow::Break`].
///
/// With a trajectory model ([`PlanesOptions::trajectory`]) each line's corrections are
/// estimated with the calibration in the rounds at the finest cells, and with control points
/// ([`PlanesOptions::control`]) the block is tied to the ground.
///
/// Errors: no measurements, fewer patches than needed (`3 x unknowns`, at least 10) in a round,
/// normal equations that stay singular (the geometry cannot determine the unknowns), lines
/// flown at the same time, or [`CalibError::Stopped`].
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
    let base_poses = PoseSource::new(input.trajectory, &input.frame);
    let directions = strip_directions(&base_poses, input.strips.len(), ms);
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
    let mut block = Block::new(
        &options.trajectory,
        input.strips,
        ms,
        input.initial.time_offset_s,
        !options.control.is_empty(),
    )?;
    // the trajectory of the current corrections: rebuilt only when a step changes them
    let mut traj = block.trajectory(input.trajectory, &input.frame)?;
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
    let mut sigma_obs_m = sigma_range_m;
    let mut control_used = 0usize;
    let final_state: Option<FinalState> = loop {
        round += 1;
        let model = Model::new(cal);
        let clock = Instant::now();
        let poses = PoseSource::new(&traj, &input.frame);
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
        if min_cell_m.is_none() && density > 0.0 {
            min_cell_m = Some((24.0 / density).sqrt().max(0.5));
        }
        let min_cell = min_cell_m.unwrap_or(cell_m);
        // the lines' corrections and the control enter at the finest cells, once the
        // boresight has brought the strips together
        let fine = cell_m <= 2.0001 * min_cell;
        if fine && block.n_traj > 0 {
            block.active = true;
        }
        if fine && !options.control.is_empty() {
            let radius_m = (24.0 / (std::f64::consts::PI * density.max(1e-9)))
                .sqrt()
                .clamp(0.5, 0.5 * cell_m.max(1.0));
            let control = control_patches(
                &points,
                search,
                &options.control,
                radius_m,
                roughness_m,
                options,
            );
            control_used = control.len();
            patches.extend(control);
        }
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
        let n_all = u + block.unknowns();
        let mut lambda = 1e-4;
        // the residuals at the current values: those of the step accepted last, once there is one
        let mut current_res: Option<Vec<PatchResiduals>> = None;
        // the lines' terms converge more slowly where only their priors hold them
        let iterations = if block.active {
            3 * options.max_iterations_per_round
        } else {
            options.max_iterations_per_round
        };
        for iteration in 1..=iterations {
            total_iterations += 1;
            let model = Model::new(cal);
            let poses = PoseSource::new(&traj, &input.frame);
            let res = match current_res.take() {
                Some(r) => r,
                None => residuals(&poses, &model, ms, &patches),
            };
            sigma_obs_m = reweight(&mut patches, &res, 0.5 * sigma_range_m);
            let (mut n, mut g, cost, _) =
                normal_equations(&poses, &model, ms, &patches, unknowns, &block, false);
            let prior_cost = add_priors(&mut n, &mut g, u, &block, sigma_obs_m);
            let sw: f64 = patches.iter().flat_map(|p| p.weights.iter()).sum();
            let rmse_m = (cost / sw.max(1e-300)).sqrt();
            if rmse_before_m.is_nan() {
                rmse_before_m = rmse_m;
            }
            let cost = cost + prior_cost;
            let mut accepted = None;
            // whether any damping gave a factorisable system: if none did, the iteration did
            // not stop at a minimum, it could not move
            let mut factorised = false;
            for _ in 0..8 {
                let mut damped = n.clone();
                for k in 0..n_all {
                    damped[(k, k)] += lambda * n[(k, k)];
                }
                let minus_g = DVector::from_iterator(n_all, g.iter().map(|v| -v));
                let Some(step) = ScaledCholesky::new(damped).map(|f| f.solve(&minus_g)) else {
                    lambda = (lambda * 10.0).max(1e-9);
                    continue;
                };
                factorised = true;
                let trial = apply(&cal, unknowns, &step.as_slice()[..u]);
                let trial_block = block.apply(&step.as_slice()[u..]);
                let trial_traj = trial_block.trajectory(input.trajectory, &input.frame)?;
                let trial_poses = PoseSource::new(&trial_traj, &input.frame);
                let trial_res = residuals(&trial_poses, &Model::new(trial), ms, &patches);
                let trial_cost =
                    weighted_cost(&patches, &trial_res) + trial_block.prior_cost(sigma_obs_m);
                if trial_cost <= cost {
                    // down to Gauss-Newton: damping scaled by the diagonal would stall the
                    // directions that only the priors determine (a common attitude offset of
                    // all lines against the boresight), whose curvature is far below the
                    // diagonal's entries
                    lambda = if lambda < 1e-11 { 0.0 } else { lambda * 0.1 };
                    accepted = Some((trial, trial_block, trial_traj, trial_res, step));
                    break;
                }
                lambda = (lambda * 10.0).max(1e-9);
            }
            let observations: usize = patches.iter().map(|p| p.members.len()).sum();
            let (step_deg, converged) = match accepted {
                Some((trial, trial_block, trial_traj, trial_res, step)) => {
                    let step_deg = step.as_slice()[..3]
                        .iter()
                        .map(|v| v.abs().to_degrees())
                        .fold(0.0, f64::max);
                    let (att_deg, pos_m) = trajectory_step(&block, &step.as_slice()[u..]);
                    cal = trial;
                    block = trial_block;
                    traj = trial_traj;
                    current_res = Some(trial_res);
                    (
                        step_deg.max(att_deg),
                        step_deg.max(att_deg) < tolerance_deg && pos_m < 1e-4,
                    )
                }
                // no step lowers the cost: the minimum, to rounding
                None if factorised => (0.0, true),
                None => {
                    return Err(CalibError::Singular(format!(
                        "round {round}: the patches cannot separate {} and the {} trajectory \
                         unknowns (not positive definite at any damping)",
                        unknown_names(unknowns),
                        n_all - u
                    )));
                }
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
            let poses = PoseSource::new(&traj, &input.frame);
            let (mut n, mut g, cost, h) =
                normal_equations(&poses, &model, ms, &patches, unknowns, &block, true);
            let prior_cost = add_priors(&mut n, &mut g, u, &block, sigma_obs_m);
            let h = h.map(|mut h| {
                let mut g2 = vec![0.0; h.nrows()];
                add_priors(&mut h, &mut g2, u, &block, sigma_obs_m);
                h
            });
            let observations: usize = patches
                .iter()
                .map(|p| {
                    p.weights.iter().filter(|w| **w > 0.0).count()
                        + usize::from(p.control.is_some())
                })
                .sum();
            break Some((patches, n, h, cost, prior_cost, observations));
        }
        if cell_m <= min_cell * 1.0001 {
            last_round = true;
        } else {
            cell_m = (cell_m * 0.5).max(min_cell);
        }
    };
    let Some((patches, n, h_full, points_cost, prior_cost, observations)) = final_state else {
        return Err(CalibError::NoConvergence("no final round".into()));
    };
    let n_all = n.nrows();
    // every prior is an observation of its unknown: they cancel in the redundancy
    // (the datum condition is one more per component)
    let redundancy = observations as f64 - 3.0 * patches.len() as f64 - u as f64
        + block.datum_rows().len() as f64;
    if redundancy <= 0.0 {
        return Err(CalibError::TooFewPatches {
            found: patches.len(),
            needed: needed_patches,
            detail: "no redundancy left".into(),
        });
    }
    let sigma0_sq = (points_cost + prior_cost) / redundancy;
    // the covariance of the estimate: H^-1 N H^-1 with H the reduced Hessian that keeps the
    // planes' coupling to the points' in-plane motion (module docs); N^-1 where H is not
    // positive definite
    let Some(inv_n) = ScaledCholesky::new(n.clone()).map(|f| f.inverse()) else {
        return Err(CalibError::Singular(format!(
            "the patches cannot separate {}",
            unknown_names(unknowns)
        )));
    };
    let inv = match h_full.and_then(|h| ScaledCholesky::new(h).map(|f| f.inverse())) {
        Some(h_inv) => &h_inv * &n * &h_inv,
        None => {
            warnings.push(
                "the reduced Hessian is not positive definite: sigmas from the Gauss-Newton \
                 normal matrix, which overstates what the patches tell about the terms that \
                 slide points along their planes"
                    .to_string(),
            );
            inv_n
        }
    };
    let sigmas: Vec<f64> = (0..u).map(|k| (sigma0_sq * inv[(k, k)]).sqrt()).collect();
    let corr = |i: usize, j: usize| -> f64 {
        if i == j {
            1.0
        } else {
            (inv[(i, j)] / (inv[(i, i)] * inv[(j, j)]).sqrt()).clamp(-1.0, 1.0)
        }
    };
    let correlation: Vec<Vec<f64>> = (0..u)
        .map(|i| (0..u).map(|j| corr(i, j)).collect())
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
    // the lines' sigmas, and the terms the block's geometry leaves to their a-priori sigma
    let mut lines = block.lines.clone();
    if block.active {
        for (l, start) in lines.iter_mut().zip(&block.starts) {
            let Some(s) = start else { continue };
            let dim = 6 * l.basis_count();
            l.set_covariance(
                (0..dim * dim)
                    .map(|i| sigma0_sq * inv[(u + s + i / dim, u + s + i % dim)])
                    .collect(),
            );
            let mut weak = Vec::new();
            let terms = l.basis_count();
            for (c, name) in COMPONENTS.iter().enumerate() {
                // the share of the prior in the posterior variance, over the line's terms
                let w = (sigma_obs_m / block.prior_sigmas[c]).powi(2);
                let share = (0..terms)
                    .map(|k| inv[(u + s + 6 * k + c, u + s + 6 * k + c)] * w)
                    .sum::<f64>()
                    / terms as f64;
                if share > 0.5 {
                    weak.push(*name);
                }
            }
            if !weak.is_empty() {
                warnings.push(format!(
                    "line {} ({}): {} not observable from the block's geometry; kept near the \
                     a-priori trajectory",
                    l.strip + 1,
                    input.strips.get(l.strip).map_or("?", |s| s.as_str()),
                    weak.join(", ")
                ));
            }
        }
        // the strongest correlation of a line's terms with a global unknown
        for (k, unknown) in unknowns.iter().enumerate() {
            let worst = (u..n_all)
                .map(|j| (j, corr(k, j)))
                .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
            if let Some((j, r)) = worst
                && r.abs() > 0.9
            {
                warnings.push(format!(
                    "{} is correlated at {r:.3} with a line's {}: the block cannot separate them well",
                    unknown.name(),
                    COMPONENTS[(j - u) % 6]
                ));
            }
        }
    }
    if !options.control.is_empty() && control_used == 0 {
        warnings.push(format!(
            "none of the {} control points lies on planar ground covered by a strip",
            options.control.len()
        ));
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
        rmse_after_m: (points_cost / sw.max(1e-300)).sqrt(),
        history,
        warnings,
        target_measurements: Vec::new(),
        timings,
        trajectory_model: options.trajectory.model,
        trajectory_corrections: lines,
        control_patches: control_used,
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

    /// Two strips' points on a 1 % slope with 10 cm noise, strip A free to move east and up and
    /// strip B north: the reduced Hessian is the cost's curvature with the plane refitted at
    /// every trial (central differences of the cost itself), while the Gauss-Newton matrix
    /// overstates the information on the horizontal moves, which slide points along the plane.
    #[test]
    fn the_reduced_hessian_is_the_curvature_of_the_cost_with_the_plane_refitted() {
        let mut rng = crate::sim::rng::Rng::from_seed(7);
        let mut base = Vec::new();
        let mut jac: Vec<Vec<(usize, Vector3<f64>)>> = Vec::new();
        for strip in 0..2 {
            for i in 0..8 {
                for j in 0..8 {
                    let x = 1.3 * i as f64 + 0.6 * strip as f64;
                    let y = 1.3 * j as f64 + 0.4 * strip as f64;
                    base.push(Vector3::new(x, y, 0.01 * x + 0.1 * rng.normal()));
                    jac.push(if strip == 0 {
                        vec![(0, Vector3::x()), (1, Vector3::z())]
                    } else {
                        vec![(2, Vector3::y())]
                    });
                }
            }
        }
        let points_at = |dx: &[f64; 3]| -> Vec<Vector3<f64>> {
            base.iter()
                .zip(&jac)
                .map(|(p, js)| p + js.iter().map(|(k, v)| v * dx[*k]).sum::<Vector3<f64>>())
                .collect()
        };
        let cost = |dx: &[f64; 3]| -> f64 {
            let pts = points_at(dx);
            let plane = fit_plane(&pts, None).unwrap_or_else(|| panic!("no plane"));
            pts.iter().map(|p| plane.distance_m(*p).powi(2)).sum()
        };
        let mut entries = Vec::new();
        let mut spans = Vec::new();
        for js in &jac {
            let first = entries.len();
            entries.extend(js.iter().copied());
            spans.push(first..entries.len());
        }
        let weights = vec![1.0; base.len()];
        let plane = fit_plane(&base, None).unwrap_or_else(|| panic!("no plane"));
        let red = reduce_points(
            &plane,
            &base,
            &entries,
            &spans,
            &weights,
            None,
            true,
            &mut Vec::new(),
        )
        .unwrap_or_else(|| panic!("not reduced"));
        let h = red.h.unwrap_or_else(|| panic!("no Hessian"));
        assert_eq!(red.idx, vec![0, 1, 2]);
        // half the second derivatives of the cost (N and H are those of sum w r^2 / 2)
        let step = 1e-3;
        let mut worst_h: f64 = 0.0;
        let mut worst_n: f64 = 0.0;
        for j in 0..3 {
            for k in 0..3 {
                let at = |sj: f64, sk: f64| {
                    let mut dx = [0.0; 3];
                    dx[j] += sj * step;
                    dx[k] += sk * step;
                    cost(&dx)
                };
                let num = (at(1.0, 1.0) - at(1.0, -1.0) - at(-1.0, 1.0) + at(-1.0, -1.0))
                    / (8.0 * step * step);
                let scale = (h[j * 3 + j] * h[k * 3 + k]).abs().sqrt();
                worst_h = worst_h.max((h[j * 3 + k] - num).abs() / scale);
                worst_n = worst_n.max((red.n[j * 3 + k] - num).abs() / scale);
            }
        }
        assert!(worst_h < 1e-3, "H against the cost: {worst_h}");
        assert!(worst_n > 0.05, "N against the cost: {worst_n}");
    }
}
