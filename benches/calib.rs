//! The planes method end to end on a simulated flight: files read, patches found, adjusted.
//!
//! `cargo bench --bench calib` runs it on a small UAV flight (uav-120 at 3 kHz, 450 thousand
//! pulses). The 20-million-pulse figure of BENCHMARKS.md comes from the command line, whose
//! output splits the time into reading, georeferencing, patch search and adjustment:
//!
//! ```sh
//! cargo build --release
//! target/release/lidarmill simulate --scenario benches/mars-3000-20M.json --out /tmp/bench20 --seed 1
//! time target/release/lidarmill calibrate --sensor /tmp/bench20/sensor.json \
//!     --trajectory /tmp/bench20/trajectory.sbet --out /tmp/bench20/calibration.json /tmp/bench20/strip_*.lmr
//! ```

use criterion::{Criterion, criterion_group, criterion_main};
use lidarmill::calib::Unknown;
use lidarmill::formats::sensor::SensorConfig;
use lidarmill::pipeline::NoProgress;
use lidarmill::pipeline::calibrate::{
    CalibrateRequest, DEFAULT_MAX_MEASUREMENTS, Method, run_calibrate,
};
use lidarmill::pipeline::simulate::simulate;
use lidarmill::sim::Scenario;
use std::hint::black_box;

fn planes(c: &mut Criterion) {
    let mut scenario = Scenario::builtin("uav-120").unwrap_or_else(|e| panic!("{e}"));
    scenario.scanner.pulse_rate_hz = 3000.0;
    let dir = std::env::temp_dir().join(format!("lidarmill-bench-calib-{}", std::process::id()));
    let summary = simulate(&scenario, 1, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
    let req = CalibrateRequest {
        sensor,
        trajectory_path: dir.join("trajectory.sbet"),
        targets_path: None,
        method: Method::Planes,
        unknowns: Unknown::BORESIGHT.to_vec(),
        scans: (1..=summary.strips.len())
            .map(|i| dir.join(format!("strip_{i}.lmr")))
            .collect(),
        max_measurements: DEFAULT_MAX_MEASUREMENTS,
        adjustment: Default::default(),
        inputs: Default::default(),
    };
    let mut group = c.benchmark_group("calibrate");
    group.sample_size(10);
    group.bench_function("planes_uav_120_450k_pulses", |b| {
        b.iter(|| {
            black_box(
                run_calibrate(&req, &mut NoProgress, &mut |_| {}).map(|o| o.result.iterations),
            )
        })
    });
    group.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, planes);
criterion_main!(benches);
