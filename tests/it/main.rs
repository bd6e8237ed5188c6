//! Integration tests: one binary, a module per area.

mod calib;
mod geodesy_reference;
mod georef_vectors;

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
