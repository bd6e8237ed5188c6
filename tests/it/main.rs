//! Integration tests: one binary, a module per area.

mod api;
mod attacks;
mod blobs;
mod calib;
mod callbacks;
mod cli;
mod cluster;
mod delivered;
mod diskfull;
mod end_to_end;
mod faults;
mod geodesy_reference;
mod georef_vectors;
mod job_logs;
mod jobs;
mod las_output;
mod lines;
mod migrations;
mod outage;
mod report;
mod service;
mod service_inputs;
mod service_ops;
mod strip_adjust;

use std::path::PathBuf;

/// A file of the project's test data (`tests/data`, provenance in its README).
pub fn test_data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

/// Rows of a reference CSV: `#` comment lines skipped, the header line gives the names.
pub fn read_reference_csv(rel: &str) -> Vec<std::collections::HashMap<String, String>> {
    let text = std::fs::read_to_string(test_data(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));
    let mut lines = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty());
    let header: Vec<String> = lines
        .next()
        .unwrap_or_default()
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(|s| s.trim().to_string()))
                .collect()
        })
        .collect()
}

/// A named float of a CSV row.
pub fn num(row: &std::collections::HashMap<String, String>, key: &str) -> f64 {
    row.get(key)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no number {key} in {row:?}"))
}

/// A fresh, empty folder for one test under the system's temporary folder.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lidarmill-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    dir
}

/// Simulates a built-in scenario (optionally without range noise) into `dir`.
pub fn simulate_into(
    name: &str,
    range_noise_m: Option<f64>,
    seed: u64,
    dir: &std::path::Path,
) -> lidarmill::pipeline::simulate::SimSummary {
    let mut scenario = lidarmill::sim::Scenario::builtin(name).unwrap_or_else(|e| panic!("{e}"));
    if let Some(s) = range_noise_m {
        scenario = scenario.with_range_noise(s);
    }
    lidarmill::pipeline::simulate::simulate(&scenario, seed, dir, &mut |_, _| {})
        .unwrap_or_else(|e| panic!("{e}"))
}
