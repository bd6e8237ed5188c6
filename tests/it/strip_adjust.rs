//! Strip adjustment: per-line trajectory corrections estimated with the boresight, against the
//! errors the simulator put into the trajectory; the corrected SBETs the command line writes.

use crate::calib::{Flight, fly};
use lidarmill::calib::planes::{PlanesOptions, calibrate_planes};
use lidarmill::calib::strip_corrections::{
    COMPONENTS, CorrectionModel, CorrectionOptions, report_factor,
};
use lidarmill::calib::{CalibInput, CalibResult, Unknown};
use lidarmill::formats::calibration::CalibrationFile;
use lidarmill::formats::checkpoints::parse_checkpoints_csv;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::geodesy::LocalEnu;
use lidarmill::geodesy::crs::CrsSpec;
use lidarmill::georef::Calibration;
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::calibrate::{
    AdjustOptions, DEFAULT_MAX_MEASUREMENTS, calibration_file, read_control, read_flight,
    write_corrected_trajectories,
};
use lidarmill::pipeline::report::{ReportOptions, ReportRequest, run_report};
use lidarmill::pipeline::simulate::write_trajectory_sbet;
use lidarmill::report::Report;
use lidarmill::sim::drift::{RandomErrors, TrajectoryErrors};
use lidarmill::sim::{Scenario, Simulation};
use std::path::{Path, PathBuf};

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

    /// The simulator's true trajectory (the recorded one without its errors) as an SBET.
    fn write_true_trajectory(&self) -> PathBuf {
        let mut scenario = self.sim.scenario().clone();
        scenario.trajectory_errors = None;
        let truth = Simulation::new(&scenario).unwrap_or_else(|e| panic!("{e}"));
        let path = self.dir.join("trajectory_true.sbet");
        write_trajectory_sbet(&truth, &path).unwrap_or_else(|e| panic!("{e}"));
        path
    }

    /// The report of the block as delivered with `calibration` (the sensor's values when
    /// `None`) georeferenced with `trajectory` (the recorded one when `None`), against the
    /// flight's `checkpoints.csv`.
    fn report(
        &self,
        name: &str,
        sensor: &SensorConfig,
        calibration: Option<&CalibrationFile>,
        trajectory: Option<&Path>,
    ) -> Report {
        let out = self.dir.join(name);
        std::fs::create_dir_all(&out).unwrap_or_else(|e| panic!("{e}"));
        let sensor_path = out.join("sensor.json");
        std::fs::write(&sensor_path, sensor.to_json_pretty()).unwrap_or_else(|e| panic!("{e}"));
        let calibration = calibration.map(|c| {
            let path = out.join("calibration.json");
            let text = serde_json::to_string_pretty(c).unwrap_or_else(|e| panic!("{e}"));
            std::fs::write(&path, text).unwrap_or_else(|e| panic!("{e}"));
            (c.clone(), path)
        });
        let req = ReportRequest {
            sensor: sensor.clone(),
            sensor_path,
            calibration,
            trajectory_path: self.dir.join("trajectory.sbet"),
            corrected_trajectory_path: trajectory.map(Path::to_path_buf),
            trajectory_corrections_path: None,
            smrmsg_path: None,
            checkpoints_path: Some(self.dir.join("checkpoints.csv")),
            targets_path: None,
            base_path: None,
            tpu_las: false,
            crs: CrsSpec::Auto,
            out_dir: out,
            scans: self.scans(),
            chunk_pulses: 1 << 19,
            options: ReportOptions::default(),
            inputs: Default::default(),
        };
        run_report(&req, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"))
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

/// The body of [`mars_3000_drift_linear_corrections_recover_the_boresight_that_none_leaves_biased`]:
/// the boresight within 0.002 deg with `linear` and biased with `none`, the lines' corrections
/// within 3 sigma of the injected errors, then the report's figures ([`Figures`]): interswath
/// RMSDz within 1.2x of the floor (0.0128 against 0.0131 m at 6 kHz) and the check points'
/// RMSEz within 1.2x of the range noise (0.0057 m against 0.02 m).
pub fn mars_3000_drift_case(pulse_rate_hz: Option<f64>) {
    let scenario = scenario_at("mars-3000-drift", pulse_rate_hz);
    let flight = fly_drift("mars-drift", &scenario, 11);
    let none = flight.adjust(CorrectionModel::None, None);
    let err_none = flight.boresight_errors_deg(&none);
    eprintln!(
        "none: errors {err_none:?} deg, rmse {:.4} m",
        none.rmse_after_m
    );
    let (linear, frame) = flight.adjust_with(
        CorrectionModel::Linear,
        Some(none.calibration),
        Vec::new(),
        None,
    );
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
    let figures = flight.report_figures(&none, &linear, &frame);
    let noise = scenario.range_noise_m;
    figures.assert_within(1.2, noise);
}

/// The report's figures of a strip adjustment: interswath RMSDz on smooth open cells and the
/// check points' RMSEz, of the block delivered with the adjustment's calibration and corrected
/// trajectory (`after`), with the boresight alone and the recorded trajectory (`none`), and
/// with the true calibration and the true trajectory (`floor`: what the pulses' noise leaves).
#[derive(Debug)]
struct Figures {
    floor: BlockAccuracy,
    none: BlockAccuracy,
    after: BlockAccuracy,
}

/// One report's accuracy figures.
#[derive(Debug)]
struct BlockAccuracy {
    interswath_rmsdz_m: f64,
    checkpoints_rmse_z_m: f64,
}

impl BlockAccuracy {
    /// The report's, every check point used.
    fn of(report: &Report) -> BlockAccuracy {
        let a = &report.accuracy;
        let c = a
            .checkpoints
            .as_ref()
            .unwrap_or_else(|| panic!("no check points in the report"));
        assert_eq!(c.used, c.check_points, "{c:?}");
        BlockAccuracy {
            interswath_rmsdz_m: a.interswath.overall.rms_m,
            checkpoints_rmse_z_m: c.rmse_z_m,
        }
    }
}

impl Figures {
    /// After: the interswath RMSDz within `factor` of the floor's, the check points' RMSEz
    /// within `factor` of the range noise `noise_m`; the interswath RMSDz of the boresight
    /// alone at least 1.5 times that after.
    fn assert_within(&self, factor: f64, noise_m: f64) {
        eprintln!("{self:?}");
        let (floor, none, after) = (&self.floor, &self.none, &self.after);
        assert!(
            after.interswath_rmsdz_m < factor * floor.interswath_rmsdz_m,
            "{self:?}"
        );
        assert!(after.checkpoints_rmse_z_m < factor * noise_m, "{self:?}");
        assert!(
            none.interswath_rmsdz_m > 1.5 * after.interswath_rmsdz_m,
            "{self:?}"
        );
    }
}

impl DriftFlight {
    /// [`Figures`] of the block adjusted as `adjusted` (in `frame`), against `none`.
    fn report_figures(
        &self,
        none: &CalibResult,
        adjusted: &CalibResult,
        frame: &LocalEnu,
    ) -> Figures {
        let written = write_corrected_trajectories(
            &self.dir.join("trajectory.sbet"),
            None,
            adjusted,
            frame,
            &self.dir.join("corrected"),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let truth = self.write_true_trajectory();
        let floor = self.report("report-truth", &self.truth, None, Some(&truth));
        let before = self.report(
            "report-none",
            &self.sensor,
            Some(&calibration_file(&self.sensor, none)),
            None,
        );
        let after = self.report(
            "report-adjusted",
            &self.sensor,
            Some(&calibration_file(&self.sensor, adjusted)),
            Some(&written.flight),
        );
        Figures {
            floor: BlockAccuracy::of(&floor),
            none: BlockAccuracy::of(&before),
            after: BlockAccuracy::of(&after),
        }
    }
}

/// At its own pulse rate: at half of it the pitch is found to 0.0018 deg, too near the bound.
#[test]
fn uav_120_drift_spline_corrections_follow_the_oscillation_and_bring_the_strips_together() {
    uav_120_drift_case(None);
}

/// The body of [`uav_120_drift_spline_corrections_follow_the_oscillation_and_bring_the_strips_together`]:
/// as the mars case with a spline of 10 s nodes (interswath RMSDz 0.0030 m against a floor of
/// 0.0030 m, check points 0.0043 m against 0.01 m of range noise).
pub fn uav_120_drift_case(pulse_rate_hz: Option<f64>) {
    let scenario = scenario_at("uav-120-drift", pulse_rate_hz);
    let flight = fly_drift("uav-drift", &scenario, 5);
    let none = flight.adjust(CorrectionModel::None, None);
    let (spline, frame) = flight.adjust_with(
        CorrectionModel::Spline {
            node_spacing_s: 10.0,
        },
        Some(none.calibration),
        Vec::new(),
        None,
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
    flight
        .report_figures(&none, &spline, &frame)
        .assert_within(1.2, noise);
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

/// Per-line errors drawn with `seed` from the scenario's a-priori sigmas (offsets, and as much
/// per minute of drift), the offsets of zero mean over the lines (as the datum holds them).
fn errors_from_priors(scenario: &Scenario, seed: u64) -> TrajectoryErrors {
    let acc = scenario.accuracy;
    let (h, v) = (acc.horizontal_sigma_m, acc.vertical_sigma_m);
    let (rp, hd) = (acc.roll_pitch_sigma_deg, acc.heading_sigma_deg);
    TrajectoryErrors {
        random: Some(RandomErrors {
            seed,
            offset_enu_m: [h, h, v],
            offset_rph_deg: [rp, rp, hd],
            drift_enu_m_per_min: [h, h, v],
            drift_rph_deg_per_min: [rp, rp, hd],
            zero_mean: true,
        }),
        ..TrajectoryErrors::default()
    }
}

/// The a-posteriori sigmas against the scatter of the estimates over 20 seeds of
/// `mars-3000-drift` at a fifth of its pulse rate, each seed with new range noise and new
/// trajectory errors drawn from the a-priori sigmas (the offsets of zero mean over the lines, as
/// the datum holds them; the drifts as drawn): per unknown the RMS of (estimate - truth) over
/// the RMS of its sigma, printed; the assertion is on each group pooled (the three boresight
/// angles; each component of the lines' offsets and drifts), whose ratio 20 seeds know to
/// about 10 % (an unknown's alone to about 16 %, BENCHMARKS.md). Fixed truths (the
/// scenario's own) would not do: a term the block leaves to its prior then scatters far less
/// than its sigma, which describes a truth drawn from the prior. The long run
/// (`cargo test --release --test it -- --ignored --nocapture sigmas_are_honest`, about 10 min;
/// `LIDARMILL_HONEST_SEEDS=N` flies seeds 100 to 100 + N - 1 instead, for a quicker look);
/// its figures are in BENCHMARKS.md.
#[test]
#[ignore = "long: 20 flights"]
fn sigmas_are_honest_over_20_seeds() {
    let mut scenario = scenario_at("mars-3000-drift", Some(6000.0));
    let seeds: u64 = std::env::var("LIDARMILL_HONEST_SEEDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    // per unknown: sums of error^2 and sigma^2
    let mut boresight = [[0.0f64; 2]; 3];
    let mut terms: std::collections::BTreeMap<(usize, usize, usize), [f64; 2]> = Default::default();
    for seed in 100..100 + seeds {
        scenario.trajectory_errors = Some(errors_from_priors(&scenario, seed));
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

/// A block with 2 mm range noise: the lines' horizontal offsets are held mostly by their priors,
/// weighted `(sigma_obs / sigma_prior)^2 = (0.002 / 0.05)^2 = 1.6e-3`, while the boresight's
/// diagonal is about `n r^2 = 6e5 x (3000 m)^2`, near 1e13. The
/// normal equations were once refused unscaled (a pivot under 1e-14 of the largest diagonal
/// entry), so that the damping never came down below 0.1, the steps shrank by a few per cent
/// an iteration without the cost reaching its minimum, and the final covariance could not be
/// formed ("the normal equations are singular"); solved scaled to a unit diagonal, the
/// adjustment converges in a few steps to the truth within its sigmas.
#[test]
fn a_low_noise_block_converges_to_the_truth_within_its_sigmas() {
    let mut scenario = scenario_at("mars-3000-drift", Some(6000.0));
    scenario.range_noise_m = 0.002;
    scenario.trajectory_errors = Some(errors_from_priors(&scenario, 100));
    let flight = fly_drift("low-noise", &scenario, 3);
    let linear = flight.adjust(CorrectionModel::Linear, None);
    let err = flight.boresight_errors_deg(&linear);
    let sig: Vec<f64> = linear.sigmas.iter().map(|s| s.to_degrees()).collect();
    eprintln!("low noise: errors {err:?} deg, sigmas {sig:?} deg");
    for k in 0..3 {
        assert!(err[k].abs() < 1e-4, "{err:?}");
        assert!(err[k].abs() < 3.0 * sig[k], "{err:?} {sig:?}");
    }
    let z = flight.normalized_correction_errors(&linear);
    assert_eq!(z.len(), 6 * 2 * 6, "every line's offsets and drifts");
    for (c, v) in &z {
        assert!(v.abs() < 3.0, "{} {v}", COMPONENTS[*c]);
    }
}
