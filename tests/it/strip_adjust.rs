//! Strip adjustment: per-line trajectory corrections estimated with the boresight, against the
//! errors the simulator put into the trajectory; the corrected SBETs the command line writes.

use crate::calib::{Flight, fly};
use lidarmill::calib::planes::{PlanesOptions, calibrate_planes};
use lidarmill::calib::strip_corrections::{
    COMPONENTS, CorrectionModel, CorrectionOptions, report_factor,
};
use lidarmill::calib::{CalibInput, CalibResult, Unknown};
use lidarmill::formats::checkpoints::parse_checkpoints_csv;
use lidarmill::geodesy::LocalEnu;
use lidarmill::georef::Calibration;
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::calibrate::{
    AdjustOptions, DEFAULT_MAX_MEASUREMENTS, calibration_file, read_control, read_flight,
    write_corrected_trajectories,
};
use lidarmill::sim::drift::{RandomErrors, TrajectoryErrors};
use lidarmill::sim::{Scenario, Simulation};

/// A simulated flight and its simulation (for the trajectory errors' truth).
struct DriftFlight {
    flight: Flight,
    sim: Simulation,
}

impl std::ops::Deref for DriftFlight {
    type Target = Flight;
    fn deref(&self) -> &Flight {
        &self.flight
    }
}

fn fly_drift(name: &str, scenario: &Scenario, seed: u64) -> DriftFlight {
    let flight = fly(name, scenario, seed);
    let truth: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(flight.dir.join("truth.json")).unwrap_or_default(),
    )
    .unwrap_or(serde_json::Value::Null);
    assert!(truth["trajectory_errors"]["lines"].is_array());
    DriftFlight {
        flight,
        sim: Simulation::new(scenario).unwrap_or_else(|e| panic!("{e}")),
    }
}

impl DriftFlight {
    /// The planes method with a trajectory model, the a-priori sigmas those of the scenario's
    /// SMRMSG, from `start` (or the sensor's values).
    fn adjust(&self, model: CorrectionModel, start: Option<Calibration>) -> CalibResult {
        self.adjust_with(model, start, Vec::new(), None).0
    }

    /// The same with fixed lines and, with `holdout`, the check points but those as control;
    /// and the working frame.
    fn adjust_with(
        &self,
        model: CorrectionModel,
        start: Option<Calibration>,
        fixed_strips: Vec<usize>,
        holdout: Option<&[String]>,
    ) -> (CalibResult, LocalEnu) {
        let initial = Calibration::from(&self.sensor);
        let (trajectory, names, ms, _) = read_flight(
            &self.dir.join("trajectory.sbet"),
            &self.scans(),
            &Default::default(),
            DEFAULT_MAX_MEASUREMENTS,
            &initial,
            &mut NoProgress,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let frame = CalibInput::frame_for(&trajectory);
        let input = CalibInput {
            trajectory: &trajectory,
            strips: &names,
            measurements: &ms,
            initial: start.unwrap_or(initial),
            frame,
            range_sigma_m: self.sensor.error_budget.range_m,
        };
        let acc = &self.sim.scenario().accuracy;
        let rp = acc.roll_pitch_sigma_deg.to_radians();
        let trajectory_options = CorrectionOptions {
            model,
            fixed_strips,
            position_sigma_m: [
                acc.horizontal_sigma_m,
                acc.horizontal_sigma_m,
                acc.vertical_sigma_m,
            ],
            attitude_sigma_rad: [rp, rp, acc.heading_sigma_deg.to_radians()],
        };
        let control = match holdout {
            Some(ids) => read_control(
                &self.dir.join("checkpoints.csv"),
                &AdjustOptions {
                    holdout_ids: ids.to_vec(),
                    ..AdjustOptions::default()
                },
                &trajectory,
                &frame,
            )
            .unwrap_or_else(|e| panic!("{e}")),
            None => Vec::new(),
        };
        let options = PlanesOptions {
            unknowns: Unknown::BORESIGHT.to_vec(),
            trajectory: trajectory_options,
            control,
            ..PlanesOptions::default()
        };
        let result = calibrate_planes(&input, &options, &mut |r| {
            eprintln!("{r}");
            std::ops::ControlFlow::Continue(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
        (result, frame)
    }

    fn boresight_errors_deg(&self, r: &CalibResult) -> [f64; 3] {
        let c = &r.calibration;
        [
            c.boresight_roll_rad.to_degrees() - self.truth.boresight_deg.roll,
            c.boresight_pitch_rad.to_degrees() - self.truth.boresight_deg.pitch,
            c.boresight_heading_rad.to_degrees() - self.truth.boresight_deg.heading,
        ]
    }

    /// Each estimated offset and drift against the truth (`-e(t)`), as (estimate - truth) /
    /// sigma, by component.
    fn normalized_correction_errors(&self, r: &CalibResult) -> Vec<(usize, f64)> {
        let Some(errors) = self.sim.trajectory_errors() else {
            return Vec::new();
        };
        let mut z = Vec::new();
        for l in &r.trajectory_corrections {
            if l.sigmas.is_empty() {
                continue;
            }
            let e = errors.error_at(l.t_ref_s);
            let line = &errors.lines()[l.strip];
            let mut drift = [0.0; 6];
            for c in 0..3 {
                drift[c] = -line.drift_enu_m_per_min[c];
                drift[3 + c] = -line.drift_rph_deg_per_min[c].to_radians();
            }
            for c in 0..6 {
                let f = report_factor(c);
                let terms: Vec<(&str, f64)> = if l.coefficients.len() == 2 {
                    vec![("offset", -e[c]), ("drift/min", drift[c])]
                } else {
                    vec![("offset", -e[c])]
                };
                for (k, (what, truth)) in terms.iter().enumerate() {
                    let zk = (l.coefficients[k][c] - truth) / l.sigmas[k][c];
                    eprintln!(
                        "line {} {} {what}: {:+.5} truth {:+.5} sigma {:.5} z {zk:+.2}",
                        l.strip + 1,
                        COMPONENTS[c],
                        l.coefficients[k][c] * f,
                        truth * f,
                        l.sigmas[k][c] * f
                    );
                    z.push((c, zk));
                }
            }
        }
        z
    }
}

/// A built-in scenario flown at `pulse_rate_hz` (`None`: its own rate). `mars-3000-drift` is
/// flown at a fifth of its rate and the control block at a quarter, which keeps every figure
/// they assert (the sigmas grow by about 2x and stay inside the bounds); the `_full_density`
/// tests are the long run (`cargo test --release --test it -- --ignored full_density`).
fn scenario_at(name: &str, pulse_rate_hz: Option<f64>) -> Scenario {
    let mut s = Scenario::builtin(name).unwrap_or_else(|e| panic!("{e}"));
    if let Some(rate) = pulse_rate_hz {
        s.name = format!("{name}-{rate}hz");
        s.scanner.pulse_rate_hz = rate;
    }
    s
}

#[test]
fn mars_3000_drift_linear_corrections_recover_the_boresight_that_none_leaves_biased() {
    mars_3000_drift_case(Some(6000.0));
}

#[test]
#[ignore = "long: the scenario at its full pulse rate"]
fn mars_3000_drift_full_density() {
    mars_3000_drift_case(None);
}

/// The body of [`mars_3000_drift_linear_corrections_recover_the_boresight_that_none_leaves_biased`].
pub fn mars_3000_drift_case(pulse_rate_hz: Option<f64>) {
    let scenario = scenario_at("mars-3000-drift", pulse_rate_hz);
    let flight = fly_drift("mars-drift", &scenario, 11);
    let none = flight.adjust(CorrectionModel::None, None);
    let err_none = flight.boresight_errors_deg(&none);
    eprintln!(
        "none: errors {err_none:?} deg, rmse {:.4} m",
        none.rmse_after_m
    );
    let linear = flight.adjust(CorrectionModel::Linear, Some(none.calibration));
    let err = flight.boresight_errors_deg(&linear);
    let sig: Vec<f64> = linear.sigmas.iter().map(|s| s.to_degrees()).collect();
    eprintln!(
        "linear: errors {err:?} deg, sigmas {sig:?}, rmse {:.4} m, warnings {:#?}",
        linear.rmse_after_m, linear.warnings
    );
    let z = flight.normalized_correction_errors(&linear);
    let worst = |e: &[f64; 3]| e.iter().map(|v| v.abs()).fold(0.0, f64::max);
    assert!(worst(&err) < 0.002, "{err:?}");
    assert!(
        worst(&err_none) > 5.0 * worst(&err),
        "{err_none:?} vs {err:?}"
    );
    // the strips agree to the noise after, not before (2 cm range noise)
    assert!(linear.rmse_after_m < 1.2 * 0.02, "{}", linear.rmse_after_m);
    assert!(none.rmse_after_m > 2.0 * linear.rmse_after_m);
    assert_eq!(linear.trajectory_corrections.len(), 6);
    // roll, pitch and height: every line's offset and drift within 3 sigma of the truth
    for (c, v) in &z {
        if [2, 3, 4].contains(c) {
            assert!(v.abs() < 3.0, "{} {v}: {z:?}", COMPONENTS[*c]);
        }
    }
}

/// At its own pulse rate: at half of it the pitch is found to 0.0018 deg, too near the bound.
#[test]
fn uav_120_drift_spline_corrections_follow_the_oscillation_and_bring_the_strips_together() {
    uav_120_drift_case(None);
}

/// The body of [`uav_120_drift_spline_corrections_follow_the_oscillation_and_bring_the_strips_together`].
pub fn uav_120_drift_case(pulse_rate_hz: Option<f64>) {
    let scenario = scenario_at("uav-120-drift", pulse_rate_hz);
    let flight = fly_drift("uav-drift", &scenario, 5);
    let none = flight.adjust(CorrectionModel::None, None);
    let spline = flight.adjust(
        CorrectionModel::Spline {
            node_spacing_s: 10.0,
        },
        Some(none.calibration),
    );
    let err_none = flight.boresight_errors_deg(&none);
    let err = flight.boresight_errors_deg(&spline);
    eprintln!(
        "none: {err_none:?} rmse {:.4}; spline: {err:?} rmse {:.4} warnings {:#?}",
        none.rmse_after_m, spline.rmse_after_m, spline.warnings
    );
    let worst = |e: &[f64; 3]| e.iter().map(|v| v.abs()).fold(0.0, f64::max);
    assert!(worst(&err) < 0.002, "{err:?}");
    assert!(
        worst(&err_none) > 3.0 * worst(&err),
        "{err_none:?} vs {err:?}"
    );
    let noise = scenario.range_noise_m;
    assert!(spline.rmse_after_m < 1.2 * noise, "{}", spline.rmse_after_m);
    assert!(none.rmse_after_m > 1.5 * spline.rmse_after_m);
    // the corrections against -e(t) across each line, where the block observes them
    let errors = flight
        .sim
        .trajectory_errors()
        .unwrap_or_else(|| panic!("no errors"));
    let mut z = Vec::new();
    for l in &spline.trajectory_corrections {
        for f in [0.2, 0.5, 0.8] {
            let t = l.t_start_s + f * (l.t_end_s - l.t_start_s);
            let v = l.value(t);
            let s = l.value_sigma(t).unwrap_or([f64::NAN; 6]);
            let e = errors.error_at(t);
            for c in [2, 3, 4] {
                let zc = (v[c] + e[c]) / s[c];
                eprintln!(
                    "line {} t {t:.1} {}: {:+.5} truth {:+.5} sigma {:.5} z {zc:+.2}",
                    l.strip + 1,
                    COMPONENTS[c],
                    v[c] * report_factor(c),
                    -e[c] * report_factor(c),
                    s[c] * report_factor(c)
                );
                z.push(zc);
            }
        }
    }
    for v in &z {
        assert!(v.abs() < 3.0, "{z:?}");
    }
}

#[test]
fn a_fixed_line_and_control_points_tie_a_block_with_a_common_height_error_to_the_ground() {
    control_case(Some(4000.0));
}

#[test]
#[ignore = "long: the scenario at its full pulse rate"]
fn control_full_density() {
    control_case(None);
}

/// The body of [`a_fixed_line_and_control_points_tie_a_block_with_a_common_height_error_to_the_ground`].
pub fn control_case(pulse_rate_hz: Option<f64>) {
    let mut scenario = scenario_at("uav-120-drift", pulse_rate_hz);
    scenario.name.push_str("-datum");
    // line 1 flies on a good trajectory (the reference); the others are 6 cm high on average
    if let Some(t) = scenario.trajectory_errors.as_mut() {
        t.lines[0] = Default::default();
        for l in t.lines.iter_mut().skip(1) {
            l.offset_enu_m[2] += 0.06;
            l.oscillation = None;
        }
    }
    let flight = fly_drift("uav-datum", &scenario, 8);
    let ids: Vec<String> = std::fs::read_to_string(flight.dir.join("checkpoints.csv"))
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next().map(str::to_string))
        .collect();
    assert!(ids.len() >= 10, "{ids:?}");
    let holdout: Vec<String> = ids.iter().step_by(2).cloned().collect();
    let none = flight.adjust(CorrectionModel::None, None);
    let (adjusted, frame) = flight.adjust_with(
        CorrectionModel::Linear,
        Some(none.calibration),
        vec![0],
        Some(&holdout),
    );
    eprintln!(
        "boresight {:?} control patches {} warnings {:#?}",
        flight.boresight_errors_deg(&adjusted),
        adjusted.control_patches,
        adjusted.warnings
    );
    assert!(adjusted.control_patches > 0);
    assert!(adjusted.trajectory_corrections[0].fixed);
    assert!(
        adjusted.trajectory_corrections[0]
            .coefficients
            .iter()
            .all(|c| *c == [0.0; 6])
    );
    let written = write_corrected_trajectories(
        &flight.dir.join("trajectory.sbet"),
        None,
        &adjusted,
        &frame,
        &flight.dir.join("corrected"),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    // the held-out check points against the surface, and every point against the truth
    let csv = flight.dir.join("checkpoints.csv");
    let checks: Vec<_> = parse_checkpoints_csv(
        "checkpoints.csv",
        &std::fs::read_to_string(&csv).unwrap_or_default(),
    )
    .unwrap_or_else(|e| panic!("{e}"))
    .into_iter()
    .filter(|p| holdout.contains(&p.id))
    .collect();
    assert_eq!(checks.len(), holdout.len());
    let (before, checks_before) = flight.check_points_with(
        &calibration_file(&flight.sensor, &none),
        &flight.dir.join("trajectory.sbet"),
        &checks,
    );
    let (after, checks_after) = flight.check_points_with(
        &calibration_file(&flight.sensor, &adjusted),
        &written.flight,
        &checks,
    );
    eprintln!(
        "before {before:?} check points RMSEz {:.4} m\nafter {after:?} check points RMSEz {:.4} m",
        checks_before.rmse_z_m, checks_after.rmse_z_m
    );
    let noise = scenario.range_noise_m;
    assert_eq!(checks_after.used, checks.len(), "{checks_after:?}");
    assert!(checks_after.rmse_z_m < 1.5 * noise, "{checks_after:?}");
    assert!(
        checks_before.rmse_z_m > 2.0 * checks_after.rmse_z_m,
        "{checks_before:?}"
    );
    assert!(after.rmse_h_m < 1.5 * noise, "{after:?}");
    assert!(before.rmse_h_m > 2.0 * after.rmse_h_m, "{before:?}");
}

/// The a-posteriori sigmas against the scatter of the estimates over 20 seeds of
/// `mars-3000-drift` at a fifth of its pulse rate, each seed with new range noise and new
/// trajectory errors drawn from the a-priori sigmas (zero mean over the lines, as the datum
/// holds them): per unknown the RMS of (estimate - truth) over the RMS of its sigma, printed;
/// the assertion is on each group pooled (the three boresight angles; each component of the
/// lines' offsets and drifts), whose ratio 20 seeds know to about 10 %. Fixed truths (the
/// scenario's own) would not do: a term the block leaves to its prior then scatters far less
/// than its sigma, which describes a truth drawn from the prior. The long run
/// (`cargo test --release --test it -- --ignored --nocapture sigmas_are_honest`, about 15 min);
/// its figures are in BENCHMARKS.md.
#[test]
#[ignore = "long: 20 flights"]
fn sigmas_are_honest_over_20_seeds() {
    let mut scenario = scenario_at("mars-3000-drift", Some(6000.0));
    let acc = scenario.accuracy;
    let (h, v) = (acc.horizontal_sigma_m, acc.vertical_sigma_m);
    let (rp, hd) = (acc.roll_pitch_sigma_deg, acc.heading_sigma_deg);
    let seeds = 20u64;
    // per unknown: sums of error^2 and sigma^2
    let mut boresight = [[0.0f64; 2]; 3];
    let mut terms: std::collections::BTreeMap<(usize, usize, usize), [f64; 2]> = Default::default();
    for seed in 100..100 + seeds {
        scenario.trajectory_errors = Some(TrajectoryErrors {
            random: Some(RandomErrors {
                seed,
                offset_enu_m: [h, h, v],
                offset_rph_deg: [rp, rp, hd],
                drift_enu_m_per_min: [h, h, v],
                drift_rph_deg_per_min: [rp, rp, hd],
                zero_mean: true,
            }),
            ..TrajectoryErrors::default()
        });
        let flight = fly_drift(&format!("honest-{seed}"), &scenario, seed);
        let r = flight.adjust(CorrectionModel::Linear, None);
        let err = flight.boresight_errors_deg(&r);
        for k in 0..3 {
            let s = r.sigmas[k].to_degrees();
            boresight[k][0] += err[k] * err[k];
            boresight[k][1] += s * s;
        }
        let errors = flight
            .sim
            .trajectory_errors()
            .unwrap_or_else(|| panic!("no errors"));
        for l in &r.trajectory_corrections {
            let e = errors.error_at(l.t_ref_s);
            let line = &errors.lines()[l.strip];
            for (c, ec) in e.iter().enumerate() {
                // per minute, as the model's drift term
                let drift = if c < 3 {
                    -line.drift_enu_m_per_min[c]
                } else {
                    -line.drift_rph_deg_per_min[c - 3].to_radians()
                };
                for (k, truth) in [-ec, drift].iter().enumerate().take(l.coefficients.len()) {
                    let d = l.coefficients[k][c] - truth;
                    let t = terms.entry((c, k, l.strip)).or_default();
                    t[0] += d * d;
                    t[1] += l.sigmas[k][c] * l.sigmas[k][c];
                }
            }
        }
        eprintln!("seed {seed}: boresight errors {err:?} deg");
    }
    let ratio = |s: &[f64; 2]| (s[0] / s[1]).sqrt();
    let names = ["roll", "pitch", "heading"];
    let mut pooled = [0.0f64; 2];
    for (k, s) in boresight.iter().enumerate() {
        eprintln!("boresight {}: scatter / sigma {:.2}", names[k], ratio(s));
        pooled[0] += s[0];
        pooled[1] += s[1];
    }
    let boresight_ratio = ratio(&pooled);
    eprintln!("boresight pooled: {boresight_ratio:.2}");
    let mut groups = Vec::new();
    for (c, name) in COMPONENTS.iter().enumerate() {
        for k in 0..2 {
            let mut g = [0.0f64; 2];
            for ((cc, kk, strip), s) in &terms {
                if (*cc, *kk) == (c, k) {
                    eprintln!(
                        "line {} {name} {}: scatter / sigma {:.2}",
                        strip + 1,
                        ["offset", "drift"][k],
                        ratio(s)
                    );
                    g[0] += s[0];
                    g[1] += s[1];
                }
            }
            if g[1] > 0.0 {
                eprintln!("{name} {} pooled: {:.2}", ["offset", "drift"][k], ratio(&g));
                groups.push((c, k, ratio(&g)));
            }
        }
    }
    assert!((0.8..1.2).contains(&boresight_ratio), "{boresight_ratio}");
    for (c, k, r) in &groups {
        assert!((0.8..1.2).contains(r), "{} {k}: {r}", COMPONENTS[*c]);
    }
}
