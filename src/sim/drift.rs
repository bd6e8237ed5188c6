//! Errors of the recorded trajectory: what a POS gets wrong, per line, with the truth kept.
//!
//! The simulator flies the true trajectory and scans the scene with it; the SBET it writes is
//! the true trajectory plus an error `e(t) = (dE, dN, dU, droll, dpitch, dheading)`:
//!
//! ```text
//! recorded position = true position + R_e_l (dE, dN, dU)    (ENU axes of the scene origin, m)
//! recorded roll     = true roll + droll,  pitch + dpitch,  true heading + dheading   (rad)
//! ```
//!
//! so the correction a strip adjustment estimates for a line is `-e(t)`. The Euler angles are
//! those of the SBET (`R_n_b = Rz(heading) Ry(pitch) Rx(roll)`, FORMATS.md section 1); the
//! wander angle, velocities, accelerations and rates stay the true ones.
//!
//! Each strip `i` owns the time from the middle of the turn before it to the middle of the turn
//! after it (the first and last strips own the ends of the flight), and within it
//!
//! ```text
//! e(t) = offset + drift (t - t_mid) / 60 + a sin(2 pi (t - t_mid) / period + phase)
//! ```
//!
//! with `t_mid` the middle of the strip's scanned window: an offset, a linear drift (per
//! minute) and a low-frequency oscillation. The error jumps at the middle of each turn, as a
//! GNSS solution that changes its ambiguities between lines does. A time offset of the whole
//! recording (`time_offset_s`: the SBET's time tags are `t_true + time_offset_s`) is available
//! too; it is what the calibration's `time_offset_s` estimates.
//!
//! # Random errors and the block's mean
//!
//! `random` draws each line's offsets and drifts from zero-mean normal distributions (seeded, so
//! a scenario is reproducible), added to the explicit `lines`. The offsets' mean over the lines
//! is removed (`zero_mean`, the default): an attitude offset common to every line of a block
//! *is* a boresight error (it cannot be told from one, by any method: both turn the beam in the
//! body frame), and a position offset common to every line is the block's datum, which only
//! ground control can fix. The drifts keep their mean: a drift common to every line is neither
//! (it changes with time within each line, which a boresight does not), and an adjustment
//! leaves it to the data and its priors, so that a truth drawn from those priors must keep it.
//! A scenario with `zero_mean: false` keeps the offsets' common part too; its boresight truth
//! is then the sensor's truth plus that mean, and its absolute position needs control.

use super::flight::{StripWindow, Trajectory};
use super::rng::Rng;
use crate::formats::sbet::SbetRecord;
use crate::geodesy::{Geodetic, WGS84};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

fn is_zero3(v: &[f64; 3]) -> bool {
    *v == [0.0; 3]
}

fn yes() -> bool {
    true
}

/// A sinusoidal error of one line.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Oscillation {
    pub period_s: f64,
    #[serde(default)]
    pub phase_rad: f64,
    /// Amplitudes of dE, dN, dU (m).
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub enu_m: [f64; 3],
    /// Amplitudes of droll, dpitch, dheading (deg).
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub rph_deg: [f64; 3],
}

/// The errors of one line (module docs).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineErrors {
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub offset_enu_m: [f64; 3],
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub offset_rph_deg: [f64; 3],
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub drift_enu_m_per_min: [f64; 3],
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub drift_rph_deg_per_min: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oscillation: Option<Oscillation>,
}

/// Per-line errors drawn at random (one-sigma sizes).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomErrors {
    pub seed: u64,
    #[serde(default)]
    pub offset_enu_m: [f64; 3],
    #[serde(default)]
    pub offset_rph_deg: [f64; 3],
    #[serde(default)]
    pub drift_enu_m_per_min: [f64; 3],
    #[serde(default)]
    pub drift_rph_deg_per_min: [f64; 3],
    /// Remove the offsets' mean over the lines (module docs); the drifts keep theirs.
    #[serde(default = "yes")]
    pub zero_mean: bool,
}

/// The trajectory errors of a scenario.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryErrors {
    /// One entry per strip in flying order; strips beyond the list have none.
    #[serde(default)]
    pub lines: Vec<LineErrors>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub random: Option<RandomErrors>,
    /// The SBET's time tags are the true time plus this (s).
    #[serde(default)]
    pub time_offset_s: f64,
}

/// The errors made ready: one resolved [`LineErrors`] per strip and the strips' time spans.
/// It serializes as `truth.json`'s `trajectory_errors` (`span_end_s` null for the last strip).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ErrorModel {
    lines: Vec<LineErrors>,
    /// Middle of each strip's scanned window (s).
    #[serde(rename = "t_mid_s")]
    mids: Vec<f64>,
    /// Boundaries between the strips' spans: `bounds[i]` ends strip `i` (s).
    #[serde(rename = "span_end_s")]
    bounds: Vec<f64>,
    time_offset_s: f64,
}

impl TrajectoryErrors {
    /// Checks sizes; errors name the field (`trajectory_errors.lines[2].offset_rph_deg`).
    pub fn validate(&self, strips: usize) -> Result<(), (String, String)> {
        let p = "trajectory_errors";
        if self.lines.len() > strips {
            return Err((
                format!("{p}.lines"),
                format!("{} entries for {strips} strips", self.lines.len()),
            ));
        }
        let check = |field: String, v: &[f64], limit: f64| -> Result<(), (String, String)> {
            match v.iter().find(|x| !(x.is_finite() && x.abs() <= limit)) {
                Some(x) => Err((
                    field,
                    format!("{x}: must be finite, at most {limit} in size"),
                )),
                None => Ok(()),
            }
        };
        for (i, l) in self.lines.iter().enumerate() {
            let f = |name: &str| format!("{p}.lines[{i}].{name}");
            check(f("offset_enu_m"), &l.offset_enu_m, 100.0)?;
            check(f("offset_rph_deg"), &l.offset_rph_deg, 5.0)?;
            check(f("drift_enu_m_per_min"), &l.drift_enu_m_per_min, 100.0)?;
            check(f("drift_rph_deg_per_min"), &l.drift_rph_deg_per_min, 5.0)?;
            if let Some(o) = &l.oscillation {
                if !(o.period_s.is_finite() && o.period_s >= 1.0) {
                    return Err((
                        f("oscillation.period_s"),
                        format!("{}: at least 1 s", o.period_s),
                    ));
                }
                check(f("oscillation.phase_rad"), &[o.phase_rad], 100.0)?;
                check(f("oscillation.enu_m"), &o.enu_m, 100.0)?;
                check(f("oscillation.rph_deg"), &o.rph_deg, 5.0)?;
            }
        }
        if let Some(r) = &self.random {
            let f = |name: &str| format!("{p}.random.{name}");
            check(f("offset_enu_m"), &r.offset_enu_m, 100.0)?;
            check(f("offset_rph_deg"), &r.offset_rph_deg, 5.0)?;
            check(f("drift_enu_m_per_min"), &r.drift_enu_m_per_min, 100.0)?;
            check(f("drift_rph_deg_per_min"), &r.drift_rph_deg_per_min, 5.0)?;
        }
        check(format!("{p}.time_offset_s"), &[self.time_offset_s], 1.0)
    }

    /// Resolves the random draws and the strips' spans.
    pub fn model(&self, windows: &[StripWindow]) -> ErrorModel {
        let n = windows.len();
        let mut lines: Vec<LineErrors> = (0..n)
            .map(|i| self.lines.get(i).cloned().unwrap_or_default())
            .collect();
        if let Some(r) = &self.random {
            let mut rng = Rng::from_seed(r.seed);
            let mut draws: Vec<[[f64; 3]; 4]> = (0..n)
                .map(|_| {
                    let mut d = [[0.0; 3]; 4];
                    for (k, sigma) in [
                        r.offset_enu_m,
                        r.offset_rph_deg,
                        r.drift_enu_m_per_min,
                        r.drift_rph_deg_per_min,
                    ]
                    .iter()
                    .enumerate()
                    {
                        for c in 0..3 {
                            d[k][c] = sigma[c] * rng.normal();
                        }
                    }
                    d
                })
                .collect();
            if r.zero_mean && n > 0 {
                // the offsets only (module docs)
                for k in 0..2 {
                    for c in 0..3 {
                        let mean = draws.iter().map(|d| d[k][c]).sum::<f64>() / n as f64;
                        for d in draws.iter_mut() {
                            d[k][c] -= mean;
                        }
                    }
                }
            }
            for (l, d) in lines.iter_mut().zip(&draws) {
                let targets = [
                    &mut l.offset_enu_m,
                    &mut l.offset_rph_deg,
                    &mut l.drift_enu_m_per_min,
                    &mut l.drift_rph_deg_per_min,
                ];
                for (target, draw) in targets.into_iter().zip(d) {
                    for (t, v) in target.iter_mut().zip(draw) {
                        *t += v;
                    }
                }
            }
        }
        let mids = windows
            .iter()
            .map(|w| 0.5 * (w.t_start_s + w.t_end_s))
            .collect();
        let bounds = (0..n)
            .map(|i| match windows.get(i + 1) {
                Some(next) => 0.5 * (windows[i].t_end_s + next.t_start_s),
                None => f64::INFINITY,
            })
            .collect();
        ErrorModel {
            lines,
            mids,
            bounds,
            time_offset_s: self.time_offset_s,
        }
    }
}

impl ErrorModel {
    /// The resolved errors of each strip.
    pub fn lines(&self) -> &[LineErrors] {
        &self.lines
    }

    /// The strip whose span holds true time `t_s`.
    pub fn strip_at(&self, t_s: f64) -> Option<usize> {
        if self.lines.is_empty() {
            return None;
        }
        Some(
            self.bounds
                .partition_point(|b| *b <= t_s)
                .min(self.lines.len() - 1),
        )
    }

    /// `e(t)` at true time `t_s`: dE, dN, dU (m) and droll, dpitch, dheading (rad).
    pub fn error_at(&self, t_s: f64) -> [f64; 6] {
        let Some(i) = self.strip_at(t_s) else {
            return [0.0; 6];
        };
        let l = &self.lines[i];
        let tau = t_s - self.mids[i];
        let minutes = tau / 60.0;
        let osc = l.oscillation.map(|o| {
            let s = (TAU * tau / o.period_s + o.phase_rad).sin();
            (o.enu_m.map(|a| a * s), o.rph_deg.map(|a| a * s))
        });
        let (oe, oa) = osc.unwrap_or(([0.0; 3], [0.0; 3]));
        let mut e = [0.0; 6];
        for c in 0..3 {
            e[c] = l.offset_enu_m[c] + l.drift_enu_m_per_min[c] * minutes + oe[c];
            e[3 + c] =
                (l.offset_rph_deg[c] + l.drift_rph_deg_per_min[c] * minutes + oa[c]).to_radians();
        }
        e
    }

    /// The time offset of the recording (s).
    pub fn time_offset_s(&self) -> f64 {
        self.time_offset_s
    }

    /// The SBET record tagged `tag_s`: the true trajectory's at `tag_s - time_offset_s`, with
    /// the error of that time added.
    pub fn recorded(&self, trajectory: &Trajectory, tag_s: f64) -> SbetRecord {
        let t = tag_s - self.time_offset_s;
        let mut r = trajectory.sbet_record(t);
        r.time_s = tag_s;
        let e = self.error_at(t);
        if e != [0.0; 6] {
            let frame = trajectory.frame();
            let p = WGS84.to_ecef(Geodetic {
                lat_rad: r.lat_rad,
                lon_rad: r.lon_rad,
                h_m: r.alt_m,
            });
            let moved = WGS84.to_geodetic(crate::geodesy::Ecef(
                p.0 + frame.enu_to_ecef * Vector3::new(e[0], e[1], e[2]),
            ));
            r.lat_rad = moved.lat_rad;
            r.lon_rad = moved.lon_rad;
            r.alt_m = moved.h_m;
            r.roll_rad = super::flight::wrap_pi(r.roll_rad + e[3]);
            r.pitch_rad += e[4];
            r.platform_heading_rad = super::flight::wrap_pi(r.platform_heading_rad + e[5]);
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(a: f64, b: f64) -> StripWindow {
        StripWindow {
            t_start_s: a,
            t_end_s: b,
            azimuth_deg: 0.0,
            altitude_m: 100.0,
            speed_mps: 10.0,
        }
    }

    #[test]
    fn each_strip_owns_the_time_to_the_middle_of_its_turns_and_the_error_jumps_there() {
        let spec = TrajectoryErrors {
            lines: vec![
                LineErrors {
                    offset_enu_m: [0.05, 0.0, -0.02],
                    drift_rph_deg_per_min: [0.0, 0.0, 0.006],
                    ..LineErrors::default()
                },
                LineErrors {
                    offset_rph_deg: [0.01, 0.0, 0.0],
                    ..LineErrors::default()
                },
            ],
            ..TrajectoryErrors::default()
        };
        let m = spec.model(&[window(100.0, 160.0), window(200.0, 260.0)]);
        assert_eq!(m.strip_at(0.0), Some(0));
        assert_eq!(m.strip_at(179.9), Some(0));
        assert_eq!(m.strip_at(180.0), Some(1));
        assert_eq!(m.strip_at(1e6), Some(1));
        let e = m.error_at(130.0 + 60.0);
        assert_eq!(e[0], 0.0, "past the jump at 180 s");
        let e = m.error_at(130.0 + 30.0);
        assert!((e[0] - 0.05).abs() < 1e-15 && (e[2] + 0.02).abs() < 1e-15);
        assert!((e[5] - 0.003f64.to_radians()).abs() < 1e-15, "{e:?}");
        let e = m.error_at(230.0);
        assert!((e[3] - 0.01f64.to_radians()).abs() < 1e-15);
    }

    #[test]
    fn random_errors_are_reproducible_and_their_offsets_have_zero_mean_over_the_lines() {
        let spec = TrajectoryErrors {
            random: Some(RandomErrors {
                seed: 5,
                offset_enu_m: [0.05; 3],
                offset_rph_deg: [0.01; 3],
                drift_rph_deg_per_min: [0.005; 3],
                zero_mean: true,
                ..RandomErrors::default()
            }),
            ..TrajectoryErrors::default()
        };
        let windows: Vec<StripWindow> = (0..6)
            .map(|i| window(100.0 * i as f64, 100.0 * i as f64 + 50.0))
            .collect();
        let a = spec.model(&windows);
        assert_eq!(a, spec.model(&windows));
        for c in 0..3 {
            let mean: f64 = a.lines().iter().map(|l| l.offset_rph_deg[c]).sum::<f64>() / 6.0;
            assert!(mean.abs() < 1e-15);
            assert!(a.lines().iter().any(|l| l.offset_rph_deg[c].abs() > 1e-3));
            // the drifts keep their mean: the draws as drawn
            let drift: f64 = a
                .lines()
                .iter()
                .map(|l| l.drift_rph_deg_per_min[c])
                .sum::<f64>();
            assert!(drift.abs() > 1e-6, "{drift}");
        }
        assert!(spec.validate(6).is_ok());
        let mut bad = spec.clone();
        bad.lines = vec![LineErrors::default(); 7];
        assert!(bad.validate(6).is_err());
    }
}
