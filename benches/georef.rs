//! The georeferencing kernel: pulses to projected coordinates, no I/O; and the inverse,
//! projected coordinates back to ECEF, for re-georeferencing delivered points.
//!
//! `cargo bench --bench georef`; figures in BENCHMARKS.md.

use criterion::{BatchSize, BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use lidarmill::formats::lmr::Pulse;
use lidarmill::geodesy::crs::Crs;
use lidarmill::georef::{Calibration, Georeferencer};
use lidarmill::trajectory::{Trajectory, TrajectorySample};
use nalgebra::Vector3;
use rayon::prelude::*;
use std::hint::black_box;

const PULSES: usize = 1 << 20;
const PULSE_RATE_HZ: f64 = 400_000.0;

/// A straight north-bound line at 3000 m with a gentle roll oscillation, 200 Hz.
fn trajectory() -> Trajectory {
    let lat0 = 30.5f64.to_radians();
    let lon0 = 114.3f64.to_radians();
    let samples = (0..200 * 10)
        .map(|i| {
            let t = i as f64 / 200.0;
            TrajectorySample {
                time_s: 302_400.0 + t,
                lat_rad: lat0 + t * 70.0 / 6.37e6,
                lon_rad: lon0,
                h_m: 3000.0,
                roll_rad: 0.02 * (t * 0.9).sin(),
                pitch_rad: 0.01 * (t * 0.4).cos(),
                heading_rad: 0.05,
            }
        })
        .collect();
    Trajectory::new(samples).unwrap_or_else(|e| panic!("{e}"))
}

fn pulses() -> Vec<Pulse> {
    let half_fov_rad = 30f64.to_radians();
    (0..PULSES)
        .map(|k| {
            let t = k as f64 / PULSE_RATE_HZ;
            // triangle wave at 50 Hz
            let phase = (t * 50.0).fract();
            let tri = if phase < 0.5 {
                4.0 * phase - 1.0
            } else {
                3.0 - 4.0 * phase
            };
            let theta = tri * half_fov_rad;
            Pulse {
                time_s: 302_401.0 + t,
                range_m: 3000.0 / theta.cos(),
                scan_angle_rad: theta as f32,
                along_angle_rad: 0.0,
                intensity: 100,
                return_number: 1,
                number_of_returns: 1,
                flags: 0,
            }
        })
        .collect()
}

fn bench_kernel(c: &mut Criterion) {
    let trajectory = trajectory();
    let crs = Crs::utm_for(30.5, 114.3).unwrap_or_else(|e| panic!("{e}"));
    let calibration = Calibration {
        boresight_roll_rad: -0.04,
        boresight_pitch_rad: 0.038,
        boresight_heading_rad: 0.056,
        lever_arm_body_m: Vector3::new(0.12, -0.35, 0.21),
        range_offset_m: 0.05,
        ..Calibration::default()
    };
    let g = Georeferencer::new(&trajectory, calibration, &crs);
    let pulses = pulses();
    let mut out = Vec::with_capacity(PULSES);
    let mut group = c.benchmark_group("georef_kernel");
    group.throughput(Throughput::Elements(PULSES as u64));
    group.sample_size(10);
    group.bench_function(BenchmarkId::new("one_core", PULSES), |b| {
        b.iter(|| {
            out.clear();
            black_box(g.run_chunk(black_box(&pulses), None, &mut out));
        })
    });
    group.bench_function(BenchmarkId::new("all_cores", PULSES), |b| {
        b.iter(|| {
            out.clear();
            black_box(g.run_chunk_parallel(black_box(&pulses), None, &mut out));
        })
    });
    group.finish();
}

const POINTS: usize = 1 << 20;

/// Points of a delivered LAS file in UTM 50N: a swath 1.2 km wide scanned line by line
/// northwards, heights 20 to 420 m.
fn las_points() -> Vec<(f64, f64, f64)> {
    (0..POINTS)
        .map(|k| {
            let across_m = (k % 1000) as f64 * 1.2;
            let along_m = (k / 1000) as f64 * 0.7;
            let h_m = 20.0 + (k % 4001) as f64 * 0.1;
            (230_000.0 + across_m, 3_375_000.0 + along_m, h_m)
        })
        .collect()
}

/// Easting, northing and ellipsoidal height back to ECEF (`Crs::unproject_to_ecef_in_place`,
/// the block inverse), and the one-point inverse for comparison.
fn bench_unproject(c: &mut Criterion) {
    let crs = Crs::utm_for(30.5, 114.3).unwrap_or_else(|e| panic!("{e}"));
    let points = las_points();
    let mut group = c.benchmark_group("unproject_to_ecef");
    group.throughput(Throughput::Elements(POINTS as u64));
    group.sample_size(20);
    group.bench_function(BenchmarkId::new("block_one_core", POINTS), |b| {
        b.iter_batched_ref(
            || points.clone(),
            |p| black_box(crs.unproject_to_ecef_in_place(p)),
            BatchSize::LargeInput,
        )
    });
    group.bench_function(BenchmarkId::new("block_all_cores", POINTS), |b| {
        b.iter_batched_ref(
            || points.clone(),
            |p| {
                p.par_chunks_mut(1 << 14)
                    .map(|chunk| crs.unproject_to_ecef_in_place(chunk))
                    .sum::<u64>()
            },
            BatchSize::LargeInput,
        )
    });
    if let Some(tm) = crs.transverse_mercator() {
        group.bench_function(BenchmarkId::new("one_point_at_a_time", POINTS), |b| {
            b.iter(|| {
                points
                    .iter()
                    .map(|&(e, n, h)| tm.to_ecef(black_box(e), n, h).map_or(0.0, |p| p.x))
                    .sum::<f64>()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_kernel, bench_unproject);
criterion_main!(benches);
