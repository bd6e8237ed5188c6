//! Counters kept by this process, and the Prometheus text of `GET /metrics` (with the job
//! gauges read from the database, so every instance tells the same queue).

use crate::store::Store;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Bounds (s) of the job duration histogram.
pub const DURATION_BUCKETS_S: [f64; 10] = [
    1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 900.0, 1800.0, 3600.0,
];

/// Bounds (s) of the request latency histogram.
pub const LATENCY_BUCKETS_S: [f64; 12] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0,
];

/// One histogram's counts per bucket (not cumulative), its sum and count.
#[derive(Default, Debug, Clone)]
struct Histogram {
    counts: [u64; LATENCY_BUCKETS_S.len()],
    sum_s: f64,
    n: u64,
}

#[derive(Default, Debug)]
pub struct Metrics {
    /// Request latencies by (method, route template, status class).
    latency: Mutex<BTreeMap<(String, String, String), Histogram>>,
    /// Bytes of upload bodies received (whole and resumable).
    pub upload_bytes: AtomicU64,
    /// Files accepted and rejected by validation.
    pub uploads_accepted: AtomicU64,
    pub uploads_rejected: AtomicU64,
    /// Whole-file uploads written with `O_DIRECT`, and through the page cache (the file
    /// system took no direct writes).
    pub uploads_written_direct: AtomicU64,
    pub uploads_written_buffered: AtomicU64,
}

impl Metrics {
    /// Counts a whole-file upload written by `writer` (`direct` or `buffered`).
    pub fn count_upload_writer(&self, writer: &str) {
        let c = if writer == "direct" {
            &self.uploads_written_direct
        } else {
            &self.uploads_written_buffered
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    pub fn add_upload_bytes(&self, n: u64) {
        self.upload_bytes.fetch_add(n, Ordering::Relaxed);
    }

    /// Counts one request of `route` (its template, never the path with ids) that took `secs`.
    pub fn observe_request(&self, method: &str, route: &str, status: u16, secs: f64) {
        let class = format!("{}xx", status / 100);
        let Ok(mut m) = self.latency.lock() else {
            return;
        };
        let h = m
            .entry((method.to_string(), route.to_string(), class))
            .or_default();
        if let Some(i) = LATENCY_BUCKETS_S.iter().position(|b| secs <= *b) {
            h.counts[i] += 1;
        }
        h.sum_s += secs;
        h.n += 1;
    }

    fn write_latency(&self, s: &mut String) {
        let _ = writeln!(
            s,
            "# HELP lidarmill_http_request_duration_seconds Time from a request's arrival to its answer's head, by route."
        );
        let _ = writeln!(
            s,
            "# TYPE lidarmill_http_request_duration_seconds histogram"
        );
        let Ok(m) = self.latency.lock() else {
            return;
        };
        for ((method, route, class), h) in m.iter() {
            let labels = format!("method=\"{method}\",route=\"{route}\",status=\"{class}\"");
            let mut cumulative = 0;
            for (b, c) in LATENCY_BUCKETS_S.iter().zip(&h.counts) {
                cumulative += c;
                let _ = writeln!(
                    s,
                    "lidarmill_http_request_duration_seconds_bucket{{{labels},le=\"{b}\"}} {cumulative}"
                );
            }
            let _ = writeln!(
                s,
                "lidarmill_http_request_duration_seconds_bucket{{{labels},le=\"+Inf\"}} {}",
                h.n
            );
            let _ = writeln!(
                s,
                "lidarmill_http_request_duration_seconds_sum{{{labels}}} {}",
                h.sum_s
            );
            let _ = writeln!(
                s,
                "lidarmill_http_request_duration_seconds_count{{{labels}}} {}",
                h.n
            );
        }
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
    let name = "lidarmill_upload_files_written_total";
    let _ = writeln!(
        s,
        "# HELP {name} Whole-file uploads by the writer that wrote them: direct (O_DIRECT) or buffered (the file system took no direct writes)."
    );
    let _ = writeln!(s, "# TYPE {name} counter");
    for (writer, v) in [
        ("direct", &m.uploads_written_direct),
        ("buffered", &m.uploads_written_buffered),
    ] {
        let _ = writeln!(
            s,
            "{name}{{writer=\"{writer}\"}} {}",
            v.load(Ordering::Relaxed)
        );
    }
    m.write_latency(&mut s);
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_buckets_are_cumulative_per_route() {
        let m = Metrics::default();
        m.observe_request("GET", "/v1/jobs/{id}", 200, 0.004);
        m.observe_request("GET", "/v1/jobs/{id}", 200, 0.3);
        m.observe_request("GET", "/v1/jobs/{id}", 200, 20.0);
        let mut s = String::new();
        m.write_latency(&mut s);
        let l = r#"method="GET",route="/v1/jobs/{id}",status="2xx""#;
        for (le, n) in [
            ("0.0025", 0),
            ("0.005", 1),
            ("0.25", 1),
            ("0.5", 2),
            ("10", 2),
            ("+Inf", 3),
        ] {
            let line =
                format!("lidarmill_http_request_duration_seconds_bucket{{{l},le=\"{le}\"}} {n}\n");
            assert!(s.contains(&line), "{line} not in\n{s}");
        }
        assert!(s.contains(&format!(
            "lidarmill_http_request_duration_seconds_count{{{l}}} 3\n"
        )));
    }
}
