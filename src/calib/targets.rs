//! The field method (Mars-LiDAR): boresight pitch, roll and heading from calibration targets,
//! one angle at a time, each on data re-georeferenced with the previous steps' result, iterated
//! until no angle changes by more than [`TargetsOptions::tolerance_deg`].
//!
//! "Forward" and "right" of a strip are the horizontal projections of the body's x and y axes
//! (the boresight turns about body axes, not about the track), averaged over the strip. Every
//! angle below is a correction: it is added to the current boresight.
//!
//! 1. **Pitch** from each `gable_roof` seen in two strips flown in opposite directions (`a`,
//!    `b`): the roof's points are split into its two planes (RANSAC, then least squares), the
//!    planes intersected into the ridge line, and the offset of the two ridges measured along
//!    `a`'s forward direction, `D = (ridge_a - ridge_b) . f_a / (f_a . m) * (m . f_a)` with `m`
//!    the horizontal normal of the ridge (the roof's ridge must cross the track). A pitch
//!    error `e` moves each strip's points by `H e` along its own forward direction (`H` the
//!    height of the scanner above the ridge), so `D = 2 H e` and the correction is
//!    `-D / (2 H)`. A boresight heading error moves both strips the same way and cancels.
//! 2. **Roll** from each `flat_surface` seen in opposite strips: a plane is fitted to each
//!    strip's points on it and its slope taken along `a`'s right direction; by the relation of
//!    the module docs of [`crate::calib`], `s_a - s_b = -2 tan e`, and the correction is
//!    `atan((s_a - s_b) / 2)`.
//! 3. **Heading** from each `pyramid` seen by a strip near nadir (`a`, cross-track distance
//!    below a tenth of the height) and by one far to its side (`b`, more than 15 % of the
//!    height): the apex is the least-squares intersection of the face planes (at least 3),
//!    and its shift from `a`'s apex along `b`'s forward direction is `S = -y_b e` at `b`'s
//!    signed cross-track distance `y_b` (right positive), so the correction is `S / y_b`.
//!
//! Several targets of one kind combine by least squares: pitch by `sum(D 2H) / sum(4 H^2)`,
//! heading by `sum(S y) / sum(y^2)`, roll as the mean. Sigmas are the scatter of the single
//! targets' values over the square root of their number (none with a single target).
//!
//! Targets are found although the starting boresight may be degrees off: the first sweep
//! searches a window around each polygon as wide as 7 % of the range (4 degrees), takes the
//! ground plane out by RANSAC and keeps the cluster of points above it nearest the polygon;
//! later sweeps widen the polygon by three times the last sweep's largest angle change times
//! the range (at least 0.3 % of the range). The first sweep's pitch is poor when the roll is
//! degrees off (a cross-track shift of an oblique ridge looks like an along-track offset); the
//! sweeps that follow, on data with the roll corrected, put it right.

use super::linalg::{Plane, fit_plane, intersect_planes, intersect_two_planes, ransac_plane};
use super::{
    CalibError, CalibInput, CalibResult, IterationRecord, Model, PoseSource, TargetKind,
    TargetMeasurement, TargetPolygon, Timings, Unknown, georeference_all,
};
use nalgebra::Vector3;
use std::ops::ControlFlow;
use std::time::Instant;

/// Settings of the field method.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetsOptions {
    /// Stop when no angle changes by more than this in a sweep (deg).
    pub tolerance_deg: f64,
    pub max_sweeps: u32,
    /// Object points of a target in one strip, at least.
    pub min_points: usize,
}

impl Default for TargetsOptions {
    fn default() -> Self {
        TargetsOptions {
            tolerance_deg: 1e-4,
            max_sweeps: 20,
            min_points: 20,
        }
    }
}

/// One strip's view of a target.
struct View {
    strip: usize,
    points: Vec<Vector3<f64>>,
    /// Scanner position at the view's middle pulse.
    scanner_m: Vector3<f64>,
    forward: [f64; 2],
    right: [f64; 2],
}

fn point_in_polygon(ring: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut inside = false;
    let n = ring.len();
    let mut j = n - 1;
    for i in 0..n {
        let (xi, yi) = (ring[i][0], ring[i][1]);
        let (xj, yj) = (ring[j][0], ring[j][1]);
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

fn centroid(ring: &[[f64; 2]]) -> [f64; 2] {
    let n = ring.len() as f64;
    let (sx, sy) = ring
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p[0], b + p[1]));
    [sx / n, sy / n]
}

/// The ring scaled about its centroid.
fn scaled(ring: &[[f64; 2]], factor: f64) -> Vec<[f64; 2]> {
    let c = centroid(ring);
    ring.iter()
        .map(|p| [c[0] + factor * (p[0] - c[0]), c[1] + factor * (p[1] - c[1])])
        .collect()
}

/// Distance (m) from `(x, y)` to the ring's boundary when outside, 0 inside.
fn distance_outside(ring: &[[f64; 2]], x: f64, y: f64) -> f64 {
    if point_in_polygon(ring, x, y) {
        return 0.0;
    }
    let mut best = f64::INFINITY;
    for k in 0..ring.len() {
        let a = ring[k];
        let b = ring[(k + 1) % ring.len()];
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let l2 = (dx * dx + dy * dy).max(1e-12);
        let t = (((x - a[0]) * dx + (y - a[1]) * dy) / l2).clamp(0.0, 1.0);
        let (px, py) = (a[0] + t * dx - x, a[1] + t * dy - y);
        best = best.min((px * px + py * py).sqrt());
    }
    best
}

/// Points of `pts` above the ground plane of the window by more than `min_height_m`, the
/// connected cluster (cells of `link_m`) nearest `center`.
fn object_cluster(
    pts: &[Vector3<f64>],
    center: [f64; 2],
    min_height_m: f64,
    link_m: f64,
) -> Vec<Vector3<f64>> {
    let Some((ground, _)) = ransac_plane(pts, 0.5, 300, 11) else {
        return Vec::new();
    };
    let above: Vec<Vector3<f64>> = pts
        .iter()
        .filter(|p| ground.distance_m(**p) > min_height_m)
        .copied()
        .collect();
    if above.is_empty() {
        return above;
    }
    // connected components on a grid
    use std::collections::HashMap;
    let key = |p: &Vector3<f64>| ((p.x / link_m).floor() as i64, (p.y / link_m).floor() as i64);
    let mut cells: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (i, p) in above.iter().enumerate() {
        cells.entry(key(p)).or_default().push(i);
    }
    let mut label: HashMap<(i64, i64), usize> = HashMap::new();
    let mut components: Vec<Vec<(i64, i64)>> = Vec::new();
    for &start in cells.keys() {
        if label.contains_key(&start) {
            continue;
        }
        let id = components.len();
        let mut stack = vec![start];
        let mut members = Vec::new();
        label.insert(start, id);
        while let Some(c) = stack.pop() {
            members.push(c);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    let n = (c.0 + dx, c.1 + dy);
                    if cells.contains_key(&n) && !label.contains_key(&n) {
                        label.insert(n, id);
                        stack.push(n);
                    }
                }
            }
        }
        components.push(members);
    }
    let best = components
        .iter()
        .filter(|c| c.iter().map(|k| cells[k].len()).sum::<usize>() >= 10)
        .min_by(|a, b| {
            let d = |c: &Vec<(i64, i64)>| {
                let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
                for k in c {
                    for &i in &cells[k] {
                        sx += above[i].x;
                        sy += above[i].y;
                        n += 1.0;
                    }
                }
                let (x, y) = (sx / n - center[0], sy / n - center[1]);
                x * x + y * y
            };
            d(a).total_cmp(&d(b))
        });
    match best {
        Some(c) => c
            .iter()
            .flat_map(|k| cells[k].iter().map(|&i| above[i]))
            .collect(),
        None => Vec::new(),
    }
}

/// Sequential RANSAC: up to `count` sloped planes with at least `min_points` inliers each.
fn sloped_planes(
    pts: &[Vector3<f64>],
    count: usize,
    tolerance_m: f64,
    min_points: usize,
) -> Vec<Plane> {
    let mut rest: Vec<Vector3<f64>> = pts.to_vec();
    let mut planes = Vec::new();
    let flat_cos = 10f64.to_radians().cos();
    for k in 0..count * 2 {
        if planes.len() == count || rest.len() < min_points {
            break;
        }
        let Some((plane, mask)) = ransac_plane(&rest, tolerance_m, 400, 31 + k as u64) else {
            break;
        };
        let inliers = mask.iter().filter(|m| **m).count();
        if inliers < min_points {
            break;
        }
        if plane.normal.z < flat_cos && plane.normal.z > 0.2 {
            planes.push(plane);
        }
        rest = rest
            .iter()
            .zip(&mask)
            .filter(|(_, m)| !**m)
            .map(|(p, _)| *p)
            .collect();
    }
    planes
}

/// The apex of a pyramid from its points: the least-squares intersection of its faces (at
/// least 3 sloped planes found by RANSAC, 0.3 m tolerance), with the faces' RMS residual (m).
/// The points may be in any Cartesian or projected frame with height as the third axis.
pub fn pyramid_apex(points: &[Vector3<f64>]) -> Result<(Vector3<f64>, f64), String> {
    let faces = sloped_planes(points, 4, 0.3, 8);
    if faces.len() < 3 {
        return Err(format!("{} faces found, 3 needed", faces.len()));
    }
    let apex =
        intersect_planes(&faces).ok_or_else(|| "the faces do not meet in a point".to_string())?;
    let rms_m =
        (faces.iter().map(|f| f.rmse_m * f.rmse_m).sum::<f64>() / faces.len() as f64).sqrt();
    Ok((apex, rms_m))
}

fn dot2(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// Estimates the boresight from targets; `progress` sees every sweep and stops the estimation
/// by returning [`ControlFlow::Break`].
///
/// Errors: a kind of target of which none is usable, with why each failed (seen in one strip
/// only, no opposite pair, no nadir and side view, too few points), or [`CalibError::Stopped`].
pub fn calibrate_targets(
    input: &CalibInput<'_>,
    targets: &[TargetPolygon],
    options: &TargetsOptions,
    progress: &mut dyn FnMut(&IterationRecord) -> ControlFlow<()>,
) -> Result<CalibResult, CalibError> {
    let ms = input.measurements;
    if ms.is_empty() {
        return Err(CalibError::NoData(
            "no pulse with a return in any strip".into(),
        ));
    }
    for kind in [
        TargetKind::GableRoof,
        TargetKind::FlatSurface,
        TargetKind::Pyramid,
    ] {
        if !targets.iter().any(|t| t.kind == kind) {
            return Err(CalibError::MissingTargets {
                kind: kind.as_str().into(),
                message: "the targets file has none; the field method needs gable roofs (pitch), \
                          flat surfaces (roll) and a pyramid (heading)"
                    .into(),
            });
        }
    }
    let mut timings = Timings::default();
    let poses = PoseSource::new(input.trajectory, &input.frame);
    let mut ranges: Vec<f64> = ms.iter().step_by(97).map(|m| m.range_m).collect();
    let mid = ranges.len() / 2;
    let range_m = *ranges.select_nth_unstable_by(mid, f64::total_cmp).1;
    let wide_m = 0.07 * range_m;
    let narrow_m = (0.003 * range_m).max(3.0);

    // measurements near each target in the starting calibration
    let clock = Instant::now();
    let first = georeference_all(&poses, &Model::new(input.initial), ms);
    timings.georef_s += clock.elapsed().as_secs_f64();
    let clock = Instant::now();
    let near: Vec<Vec<u32>> = targets
        .iter()
        .map(|t| {
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for p in &t.ring_enu_m {
                x0 = x0.min(p[0]);
                y0 = y0.min(p[1]);
                x1 = x1.max(p[0]);
                y1 = y1.max(p[1]);
            }
            first
                .iter()
                .enumerate()
                .filter_map(|(i, p)| {
                    let p = (*p)?;
                    (p.x >= x0 - wide_m
                        && p.x <= x1 + wide_m
                        && p.y >= y0 - wide_m
                        && p.y <= y1 + wide_m)
                        .then_some(i as u32)
                })
                .collect()
        })
        .collect();
    drop(first);
    timings.patch_search_s += clock.elapsed().as_secs_f64();

    // strips' forward and right directions (body axes, horizontal)
    let strips = input.strips.len();
    let mut axes_sum = vec![[0.0f64; 2]; strips];
    for m in ms.iter().step_by(1000) {
        if let Some(p) = poses.pose(m.time_s, false) {
            let x = p.body_to_local.matrix().column(0).into_owned();
            let s = &mut axes_sum[m.strip as usize];
            s[0] += x.x;
            s[1] += x.y;
        }
    }
    let forward: Vec<[f64; 2]> = axes_sum
        .iter()
        .map(|s| {
            let n = (s[0] * s[0] + s[1] * s[1]).sqrt().max(1e-12);
            [s[0] / n, s[1] / n]
        })
        .collect();

    let mut cal = input.initial;
    let mut history = Vec::new();
    let mut warnings = Vec::new();
    let mut measurements_out: Vec<TargetMeasurement> = Vec::new();
    let mut sigmas = [0.0f64; 3];
    let mut sweep = 0u32;
    let mut total_obs = 0usize;
    let mut rmse_before_m = f64::NAN;
    let mut rmse_after_m;
    let mut last_step_rad = 1.0f64;
    loop {
        sweep += 1;
        // wide while the angles still move: three times the last sweep's largest change
        let window_m = if sweep == 1 {
            wide_m
        } else {
            (3.0 * last_step_rad * range_m).clamp(narrow_m, wide_m)
        };
        let before = cal;
        measurements_out.clear();
        let mut rms_all = Vec::new();
        for step in [
            TargetKind::GableRoof,
            TargetKind::FlatSurface,
            TargetKind::Pyramid,
        ] {
            let model = Model::new(cal);
            let mut values: Vec<(f64, f64)> = Vec::new(); // (observation, coefficient)
            let mut reasons: Vec<String> = Vec::new();
            for (t, idx) in targets.iter().zip(&near).filter(|(t, _)| t.kind == step) {
                let clock = Instant::now();
                // views per strip
                let mut by_strip: Vec<Vec<(Vector3<f64>, f64)>> = vec![Vec::new(); strips];
                let dt = cal.time_offset_s;
                for &i in idx {
                    let m = &ms[i as usize];
                    if let Some(p) = poses.pose(m.time_s + dt, false) {
                        by_strip[m.strip as usize].push((model.point(&p, m), m.time_s + dt));
                    }
                }
                timings.georef_s += clock.elapsed().as_secs_f64();
                let clock = Instant::now();
                let inner = scaled(&t.ring_enu_m, 0.55);
                let c = centroid(&t.ring_enu_m);
                let mut views: Vec<View> = Vec::new();
                for (s, pts) in by_strip.iter().enumerate() {
                    let window: Vec<(Vector3<f64>, f64)> = pts
                        .iter()
                        .filter(|(p, _)| distance_outside(&t.ring_enu_m, p.x, p.y) <= window_m)
                        .copied()
                        .collect();
                    if window.len() < options.min_points {
                        continue;
                    }
                    let pts_only: Vec<Vector3<f64>> = window.iter().map(|w| w.0).collect();
                    let object: Vec<Vector3<f64>> = match step {
                        TargetKind::FlatSurface => {
                            if sweep == 1 {
                                pts_only
                            } else {
                                pts_only
                                    .into_iter()
                                    .filter(|p| point_in_polygon(&inner, p.x, p.y))
                                    .collect()
                            }
                        }
                        _ => {
                            let (mut x0, mut y0, mut x1, mut y1) =
                                (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
                            for p in &pts_only {
                                x0 = x0.min(p.x);
                                y0 = y0.min(p.y);
                                x1 = x1.max(p.x);
                                y1 = y1.max(p.y);
                            }
                            let spacing = ((x1 - x0) * (y1 - y0) / pts_only.len() as f64)
                                .sqrt()
                                .max(0.1);
                            object_cluster(&pts_only, c, 1.5, 3.0 * spacing)
                        }
                    };
                    if object.len() < options.min_points {
                        continue;
                    }
                    let mut times: Vec<f64> = window.iter().map(|w| w.1).collect();
                    let mid = times.len() / 2;
                    let t_mid = *times.select_nth_unstable_by(mid, f64::total_cmp).1;
                    let Some(pose) = poses.pose(t_mid, false) else {
                        continue;
                    };
                    let f = forward[s];
                    views.push(View {
                        strip: s,
                        points: object,
                        scanner_m: pose.position_m,
                        forward: f,
                        right: [-f[1], f[0]].map(|v| -v),
                    });
                }
                timings.patch_search_s += clock.elapsed().as_secs_f64();
                if views.len() < 2 {
                    reasons.push(format!(
                        "{}: seen in {} strip(s) ({}); two are needed",
                        t.id,
                        views.len(),
                        views
                            .iter()
                            .map(|v| input.strips[v.strip].clone())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ));
                    continue;
                }
                match step {
                    TargetKind::GableRoof | TargetKind::FlatSurface => {
                        // opposite pairs
                        let mut used = false;
                        for a in 0..views.len() {
                            for b in a + 1..views.len() {
                                let (va, vb) = (&views[a], &views[b]);
                                if dot2(va.forward, vb.forward) > -0.8 {
                                    continue;
                                }
                                let got = if step == TargetKind::GableRoof {
                                    ridge_offset(va, vb, options.min_points)
                                } else {
                                    tilt_difference(va, vb)
                                };
                                match got {
                                    Ok(tm) => {
                                        used = true;
                                        let (obs, coef, angle) = tm.0;
                                        values.push((obs, coef));
                                        rms_all.push(tm.1.residual_rmse_m);
                                        measurements_out.push(TargetMeasurement {
                                            id: t.id.clone(),
                                            kind: t.kind,
                                            strips: [va.strip + 1, vb.strip + 1],
                                            angle_deg: angle.to_degrees(),
                                            ..tm.1
                                        });
                                    }
                                    Err(why) => reasons.push(format!("{}: {why}", t.id)),
                                }
                            }
                        }
                        if !used {
                            reasons.push(format!(
                                "{}: no pair of opposite-direction strips sees it",
                                t.id
                            ));
                        }
                    }
                    TargetKind::Pyramid => {
                        let mut apexes = Vec::new();
                        for v in &views {
                            let (apex, rms) = match pyramid_apex(&v.points) {
                                Ok(found) => found,
                                Err(why) => {
                                    reasons.push(format!(
                                        "{}: strip {}: {why}",
                                        t.id, input.strips[v.strip]
                                    ));
                                    continue;
                                }
                            };
                            let d = apex - v.scanner_m;
                            let y = d.x * v.right[0] + d.y * v.right[1];
                            let h = -d.z;
                            apexes.push((v, apex, y, h, rms));
                        }
                        let Some(nadir) = apexes
                            .iter()
                            .filter(|a| a.2.abs() < 0.1 * a.3)
                            .min_by(|a, b| a.2.abs().total_cmp(&b.2.abs()))
                        else {
                            reasons.push(format!("{}: no strip sees it near nadir", t.id));
                            continue;
                        };
                        let mut used = false;
                        for side in apexes.iter().filter(|a| a.2.abs() > 0.15 * a.3) {
                            let shift = side.1 - nadir.1;
                            let s = shift.x * side.0.forward[0] + shift.y * side.0.forward[1];
                            values.push((s, side.2));
                            used = true;
                            measurements_out.push(TargetMeasurement {
                                id: t.id.clone(),
                                kind: t.kind,
                                strips: [nadir.0.strip + 1, side.0.strip + 1],
                                quantity: "apex_shift_m",
                                value: s,
                                height_m: side.3,
                                cross_track_m: side.2,
                                residual_rmse_m: (0.5 * (nadir.4 * nadir.4 + side.4 * side.4))
                                    .sqrt(),
                                angle_deg: (s / side.2).to_degrees(),
                            });
                            rms_all.push(side.4);
                        }
                        if !used {
                            reasons.push(format!(
                                "{}: no strip sees it far to its side (15 % of the height)",
                                t.id
                            ));
                        }
                    }
                }
            }
            if values.is_empty() {
                return Err(CalibError::MissingTargets {
                    kind: step.as_str().into(),
                    message: reasons.join("; "),
                });
            }
            if sweep == 1 && !reasons.is_empty() {
                warnings.extend(reasons);
            }
            // least squares of obs = coef * correction
            let (sum_oc, sum_cc) = values
                .iter()
                .fold((0.0, 0.0), |(a, b), (o, c)| (a + o * c, b + c * c));
            let correction = sum_oc / sum_cc.max(1e-300);
            let singles: Vec<f64> = values.iter().map(|(o, c)| o / c).collect();
            let sigma = if singles.len() >= 2 {
                let mean = singles.iter().sum::<f64>() / singles.len() as f64;
                (singles.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>()
                    / (singles.len() - 1) as f64
                    / singles.len() as f64)
                    .sqrt()
            } else {
                0.0
            };
            match step {
                TargetKind::GableRoof => {
                    cal.boresight_pitch_rad += correction;
                    sigmas[1] = sigma;
                }
                TargetKind::FlatSurface => {
                    cal.boresight_roll_rad += correction;
                    sigmas[0] = sigma;
                }
                TargetKind::Pyramid => {
                    cal.boresight_heading_rad += correction;
                    sigmas[2] = sigma;
                }
            }
            total_obs = values.len();
        }
        let rmse = if rms_all.is_empty() {
            0.0
        } else {
            (rms_all.iter().map(|r| r * r).sum::<f64>() / rms_all.len() as f64).sqrt()
        };
        if rmse_before_m.is_nan() {
            rmse_before_m = rmse;
        }
        rmse_after_m = rmse;
        let step_deg = [
            cal.boresight_roll_rad - before.boresight_roll_rad,
            cal.boresight_pitch_rad - before.boresight_pitch_rad,
            cal.boresight_heading_rad - before.boresight_heading_rad,
        ]
        .iter()
        .map(|v| v.abs().to_degrees())
        .fold(0.0, f64::max);
        let record = IterationRecord {
            round: sweep,
            iteration: sweep,
            cell_m: 0.0,
            patches: measurements_out.len(),
            observations: total_obs,
            rmse_m: rmse,
            boresight_deg: [
                cal.boresight_roll_rad.to_degrees(),
                cal.boresight_pitch_rad.to_degrees(),
                cal.boresight_heading_rad.to_degrees(),
            ],
            step_deg,
        };
        if progress(&record).is_break() {
            return Err(CalibError::Stopped { iterations: sweep });
        }
        history.push(record);
        last_step_rad = step_deg.to_radians();
        if step_deg < options.tolerance_deg && sweep > 1 {
            break;
        }
        if sweep >= options.max_sweeps {
            warnings.push(format!(
                "stopped after {sweep} sweeps; the last changed an angle by {step_deg:.5} deg"
            ));
            break;
        }
    }
    if sigmas.contains(&0.0) {
        warnings.push(
            "an angle rests on a single target measurement: its sigma is not estimated (0)".into(),
        );
    }
    let target_count = measurements_out.len();
    Ok(CalibResult {
        method: "targets",
        calibration: cal,
        unknowns: Unknown::BORESIGHT.to_vec(),
        sigmas: sigmas.to_vec(),
        correlation: (0..3)
            .map(|i| (0..3).map(|j| if i == j { 1.0 } else { 0.0 }).collect())
            .collect(),
        observations: target_count as u64,
        patches: target_count,
        iterations: sweep,
        rmse_before_m,
        rmse_after_m,
        history,
        warnings,
        target_measurements: measurements_out,
        timings,
        trajectory_model: Default::default(),
        trajectory_corrections: Vec::new(),
        control_patches: 0,
    })
}

type Measured = ((f64, f64, f64), TargetMeasurement);

fn blank(quantity: &'static str) -> TargetMeasurement {
    TargetMeasurement {
        id: String::new(),
        kind: TargetKind::GableRoof,
        strips: [0, 0],
        quantity,
        value: 0.0,
        height_m: 0.0,
        cross_track_m: 0.0,
        residual_rmse_m: 0.0,
        angle_deg: 0.0,
    }
}

/// The ridge of a roof's two planes in one view: a point, its direction, the fit RMS.
fn ridge(v: &View, min_points: usize) -> Result<(Vector3<f64>, Vector3<f64>, f64), String> {
    let planes = sloped_planes(&v.points, 2, 0.3, min_points.min(v.points.len() / 4).max(6));
    if planes.len() < 2 {
        return Err(format!(
            "strip {}: {} roof planes found in {} points, 2 needed",
            v.strip + 1,
            planes.len(),
            v.points.len()
        ));
    }
    let (p, d) = intersect_two_planes(&planes[0], &planes[1])
        .ok_or_else(|| format!("strip {}: the two roof planes are parallel", v.strip + 1))?;
    let rms = (0.5 * (planes[0].rmse_m.powi(2) + planes[1].rmse_m.powi(2))).sqrt();
    Ok((p, d, rms))
}

/// Pitch observation from a roof seen in opposite strips: `(D, 2H, correction)`.
fn ridge_offset(a: &View, b: &View, min_points: usize) -> Result<Measured, String> {
    let (pa, da, rms_a) = ridge(a, min_points)?;
    let (pb, _, rms_b) = ridge(b, min_points)?;
    // horizontal normal of the ridge
    let m = {
        let n = (da.x * da.x + da.y * da.y).sqrt().max(1e-12);
        [-da.y / n, da.x / n]
    };
    let fm = dot2(a.forward, m);
    if fm.abs() < 0.3 {
        return Err(format!(
            "its ridge runs nearly along strip {}'s track: no along-track offset to measure",
            a.strip + 1
        ));
    }
    let delta = pa - pb;
    // offset along a's forward between the two parallel ridge lines
    let d_m = (delta.x * m[0] + delta.y * m[1]) / fm;
    let h_m = 0.5 * ((a.scanner_m.z - pa.z) + (b.scanner_m.z - pb.z));
    let correction = -d_m / (2.0 * h_m);
    Ok((
        (d_m, 2.0 * h_m, correction),
        TargetMeasurement {
            value: d_m,
            height_m: h_m,
            cross_track_m: {
                let d = pa - a.scanner_m;
                d.x * a.right[0] + d.y * a.right[1]
            },
            residual_rmse_m: (0.5 * (rms_a * rms_a + rms_b * rms_b)).sqrt(),
            ..blank("ridge_offset_m")
        },
    ))
    .map(|((d, c, corr), t)| ((-d, c, corr), t))
}

/// Roll observation from a flat surface seen in opposite strips: `(correction, 1,
/// correction)`.
fn tilt_difference(a: &View, b: &View) -> Result<Measured, String> {
    let fit = |v: &View| -> Result<Plane, String> {
        let (_, mask) = ransac_plane(&v.points, 0.15, 300, 7)
            .ok_or_else(|| format!("strip {}: no plane", v.strip + 1))?;
        let inliers: Vec<Vector3<f64>> = v
            .points
            .iter()
            .zip(&mask)
            .filter(|(_, m)| **m)
            .map(|(p, _)| *p)
            .collect();
        fit_plane(&inliers, None).ok_or_else(|| format!("strip {}: no plane", v.strip + 1))
    };
    let (pa, pb) = (fit(a)?, fit(b)?);
    let slope =
        |p: &Plane, dir: [f64; 2]| -(p.normal.x * dir[0] + p.normal.y * dir[1]) / p.normal.z;
    let (sa, sb) = (slope(&pa, a.right), slope(&pb, a.right));
    let diff = sa - sb;
    let correction = (0.5 * diff).atan();
    let h_m = 0.5 * ((a.scanner_m.z - pa.centroid_m.z) + (b.scanner_m.z - pb.centroid_m.z));
    Ok((
        (correction, 1.0, correction),
        TargetMeasurement {
            value: diff,
            height_m: h_m,
            cross_track_m: {
                let d = pa.centroid_m - a.scanner_m;
                d.x * a.right[0] + d.y * a.right[1]
            },
            residual_rmse_m: (0.5 * (pa.rmse_m.powi(2) + pb.rmse_m.powi(2))).sqrt(),
            ..blank("tilt_difference_rad")
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_in_and_around_a_polygon() {
        let ring = [[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [0.0, 5.0]];
        assert!(point_in_polygon(&ring, 5.0, 2.0));
        assert!(!point_in_polygon(&ring, 11.0, 2.0));
        assert!((distance_outside(&ring, 13.0, 2.0) - 3.0).abs() < 1e-12);
    }

    fn view(strip: usize, points: Vec<Vector3<f64>>, forward: [f64; 2]) -> View {
        View {
            strip,
            points,
            scanner_m: Vector3::new(0.0, 0.0, 3000.0),
            forward,
            right: [forward[1], -forward[0]],
        }
    }

    /// A gable roof with its ridge along x at height 16 m, shifted by `dy` north.
    fn roof(dy: f64) -> Vec<Vector3<f64>> {
        let mut pts = Vec::new();
        for i in 0..30 {
            for j in 0..20 {
                let x = -25.0 + 50.0 * i as f64 / 29.0;
                let y = -15.0 + 30.0 * j as f64 / 19.0;
                pts.push(Vector3::new(x, y + dy, 16.0 - 8.0 * y.abs() / 15.0));
            }
        }
        pts
    }

    #[test]
    fn a_ridge_offset_between_opposite_strips_gives_the_pitch_correction() {
        // strip a flies north and sees the roof 0.5 m north of strip b (flying south)
        let a = view(0, roof(0.25), [0.0, 1.0]);
        let b = view(1, roof(-0.25), [0.0, -1.0]);
        let ((_, _, correction), m) = ridge_offset(&a, &b, 10).unwrap_or_else(|e| panic!("{e}"));
        // D = 2 H e with H = 2984 m; the correction undoes e
        assert!((m.height_m - 2984.0).abs() < 1e-6, "{m:?}");
        assert!(
            (correction + 0.5 / (2.0 * 2984.0)).abs() < 1e-9,
            "{correction}"
        );
    }
}
