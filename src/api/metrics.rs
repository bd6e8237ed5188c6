//! Counters kept by this process, and the Prometheus text of `GET /metrics` (with the job
//! gauges read from the database, so every instance tells the same queue).

use crate::store::Store;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

/// Bounds (s) of the job duration histogram.
pub const DURATION_BUCKETS_S: [f64; 10] = [
    1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 900.0, 1800.0, 3600.0,
];

#[derive(Default, Debug)]
pub struct Metrics {
    /// Bytes of upload bodies received (whole and resumable).
    pub upload_bytes: AtomicU64,
    /// Files accepted and rejected by validation.
    pub uploads_accepted: AtomicU64,
    pub uploads_rejected: AtomicU64,
}

impl Metrics {
    pub fn add_upload_bytes(&self, n: u64) {
        self.upload_bytes.fetch_add(n, Ordering::Relaxed);
    }
}

/// The exposition text.
pub async fn render(store: &Store, m: &Metrics) -> Result<String, crate::store::StoreError> {
    let mut s = String::new();
    let _ = writeln!(s, "# HELP lidarmill_jobs Jobs by type and state.");
    let _ = writeln!(s, "# TYPE lidarmill_jobs gauge");
    for (t, state, n) in store.job_counts().await? {
        let _ = writeln!(s, "lidarmill_jobs{{type=\"{t}\",state=\"{state}\"}} {n}");
    }
    let _ = writeln!(
        s,
        "# HELP lidarmill_job_duration_seconds Run time of succeeded jobs, from first start to end."
    );
    let _ = writeln!(s, "# TYPE lidarmill_job_duration_seconds histogram");
    for (t, counts, sum, n) in store.job_duration_histogram(&DURATION_BUCKETS_S).await? {
        for (b, c) in DURATION_BUCKETS_S.iter().zip(&counts) {
            let _ = writeln!(
                s,
                "lidarmill_job_duration_seconds_bucket{{type=\"{t}\",le=\"{b}\"}} {c}"
            );
        }
        let _ = writeln!(
            s,
            "lidarmill_job_duration_seconds_bucket{{type=\"{t}\",le=\"+Inf\"}} {n}"
        );
        let _ = writeln!(
            s,
            "lidarmill_job_duration_seconds_sum{{type=\"{t}\"}} {sum}"
        );
        let _ = writeln!(
            s,
            "lidarmill_job_duration_seconds_count{{type=\"{t}\"}} {n}"
        );
    }
    let counters = [
        (
            "lidarmill_upload_bytes_total",
            "Bytes of upload bodies received by this process.",
            &m.upload_bytes,
        ),
        (
            "lidarmill_uploads_accepted_total",
            "Uploaded files that validated.",
            &m.uploads_accepted,
        ),
        (
            "lidarmill_uploads_rejected_total",
            "Uploaded files refused by validation.",
            &m.uploads_rejected,
        ),
    ];
    for (name, help, v) in counters {
        let _ = writeln!(s, "# HELP {name} {help}");
        let _ = writeln!(s, "# TYPE {name} counter");
        let _ = writeln!(s, "{name} {}", v.load(Ordering::Relaxed));
    }
    Ok(s)
}
