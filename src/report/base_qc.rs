//! GNSS base station QC from the epochs of its observation file
//! ([`crate::formats::rinex::RinexScanner`]).
//!
//! - Interval: the header's `INTERVAL`, else the most frequent spacing of the epochs.
//! - Epochs expected `= round((last - first) / interval) + 1`; missing = expected - observed
//!   (epochs with flags 0 and 1; flag 6 repeats an epoch). Gaps longer than 1.5 intervals are
//!   listed.
//! - Satellites per epoch: minimum, mean, maximum, and the series for the plot.
//! - Events (flags 2 to 5): listed with the header lines they carry (an antenna moved, a new
//!   site occupation: the base's position may have changed).
//! - Coverage: the survey practice wants the base logging from `margin_s` (30 min by default)
//!   before the first trajectory record to `margin_s` after the last.
//! - Baseline: the largest distance from the base's approximate position to the aircraft (warn
//!   over 30 km by default: ambiguity resolution and the common-error assumption of
//!   differential GNSS weaken with distance).
//!
//! Times are compared as GPS seconds since 1980-01-06 (the RINEX calendar times read as GPS
//! time; files in another time system are noted in the warnings).

use crate::formats::FormatError;
use crate::formats::rinex::{EpochKind, EpochRecord, RinexHeader};
use serde::Serialize;

/// Survey practice defaults.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BaseQcLimits {
    /// Base logging wanted before the first and after the last trajectory record (s).
    pub coverage_margin_s: f64,
    /// Largest base-to-aircraft distance before a warning (m).
    pub max_baseline_m: f64,
}

impl Default for BaseQcLimits {
    fn default() -> Self {
        BaseQcLimits {
            coverage_margin_s: 1800.0,
            max_baseline_m: 30_000.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpochGap {
    pub after: String,
    pub seconds: f64,
    pub missing_epochs: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaseEvent {
    pub line: u64,
    pub time: Option<String>,
    pub kind: EpochKind,
    pub lines: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Coverage {
    pub trajectory_start_gps_s: f64,
    pub trajectory_end_gps_s: f64,
    /// Base logging before the first trajectory record (s; negative: it started after).
    pub before_s: f64,
    /// Base logging after the last trajectory record (s).
    pub after_s: f64,
    pub margin_s: f64,
    pub covered: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Baseline {
    pub max_m: f64,
    pub limit_m: f64,
    pub within_limit: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaseQc {
    pub file: String,
    pub header: RinexHeader,
    pub epochs: u64,
    pub first_epoch: Option<String>,
    pub last_epoch: Option<String>,
    pub first_epoch_gps_s: Option<f64>,
    pub last_epoch_gps_s: Option<f64>,
    pub interval_s: Option<f64>,
    pub interval_from_header: bool,
    pub epochs_expected: u64,
    pub epochs_missing: u64,
    pub gaps: Vec<EpochGap>,
    pub satellites_min: usize,
    pub satellites_mean: f64,
    pub satellites_max: usize,
    /// (GPS seconds, satellites) per epoch, for the plot.
    #[serde(skip)]
    pub satellites_series: Vec<(f64, usize)>,
    pub events: Vec<BaseEvent>,
    pub coverage: Option<Coverage>,
    pub baseline: Option<Baseline>,
    pub limits: BaseQcLimits,
    pub warnings: Vec<String>,
}

/// Reads every epoch of `epochs` and summarises them.
pub fn base_qc(
    file: &str,
    header: RinexHeader,
    mut next_epoch: impl FnMut() -> Result<Option<EpochRecord>, FormatError>,
) -> Result<BaseQc, FormatError> {
    let mut series: Vec<(f64, usize)> = Vec::new();
    let mut events = Vec::new();
    let mut first = None;
    let mut last = None;
    let mut spacing: std::collections::HashMap<i64, u64> = std::collections::HashMap::new();
    while let Some(e) = next_epoch()? {
        if e.kind.is_event() {
            events.push(BaseEvent {
                line: e.line,
                time: e.time.map(|t| t.to_iso()),
                kind: e.kind,
                lines: e.event_lines,
            });
            continue;
        }
        if e.kind == EpochKind::CycleSlips {
            continue;
        }
        let Some(t) = e.time else { continue };
        let s = t.gps_seconds();
        if let Some(&(prev, _)) = series.last() {
            let d = s - prev;
            if d > 0.0 {
                *spacing.entry((d * 1000.0).round() as i64).or_default() += 1;
            }
        }
        if first.is_none() {
            first = Some(t);
        }
        last = Some(t);
        series.push((s, e.count));
    }
    let interval_from_header = header.interval_s.is_some();
    let interval_s = header.interval_s.or_else(|| {
        spacing
            .iter()
            .max_by_key(|(k, n)| (**n, -**k))
            .map(|(k, _)| *k as f64 / 1000.0)
    });
    let mut gaps = Vec::new();
    let mut expected = series.len() as u64;
    if let (Some(dt), Some(a), Some(b)) = (interval_s, series.first(), series.last()) {
        expected = ((b.0 - a.0) / dt).round() as u64 + 1;
        for w in series.windows(2) {
            let d = w[1].0 - w[0].0;
            if d > 1.5 * dt {
                gaps.push(EpochGap {
                    after: format!("{:.1} GPS s", w[0].0),
                    seconds: d,
                    missing_epochs: ((d / dt).round() as u64).saturating_sub(1),
                });
            }
        }
    }
    let n = series.len();
    let mut warnings = Vec::new();
    if header.time_system != "GPS" {
        warnings.push(format!(
            "time system {}: epochs are compared with the trajectory as if they were GPS time",
            header.time_system
        ));
    }
    for e in &events {
        // a header-information record of comments only (a splice note) changes nothing
        if e.kind == EpochKind::HeaderInformation
            && e.lines
                .iter()
                .all(|l| l.get(60..).is_some_and(|l| l.trim() == "COMMENT"))
        {
            continue;
        }
        let what = match e.kind {
            EpochKind::AntennaMoving => "the antenna started moving",
            EpochKind::NewSite => "a new site occupation begins",
            EpochKind::HeaderInformation => "header information changes",
            _ => "an external event",
        };
        warnings.push(format!("line {}: {what}", e.line));
    }
    Ok(BaseQc {
        file: file.to_string(),
        header,
        epochs: n as u64,
        first_epoch: first.map(|t| t.to_iso()),
        last_epoch: last.map(|t| t.to_iso()),
        first_epoch_gps_s: series.first().map(|s| s.0),
        last_epoch_gps_s: series.last().map(|s| s.0),
        interval_s,
        interval_from_header,
        epochs_expected: expected,
        epochs_missing: expected.saturating_sub(n as u64),
        gaps,
        satellites_min: series.iter().map(|s| s.1).min().unwrap_or(0),
        satellites_mean: if n > 0 {
            series.iter().map(|s| s.1 as f64).sum::<f64>() / n as f64
        } else {
            0.0
        },
        satellites_max: series.iter().map(|s| s.1).max().unwrap_or(0),
        satellites_series: series,
        events,
        coverage: None,
        baseline: None,
        limits: BaseQcLimits::default(),
        warnings,
    })
}

/// A signed duration for people: seconds, minutes, hours or days.
pub fn duration(seconds: f64) -> String {
    let a = seconds.abs();
    let sign = if seconds < 0.0 { "-" } else { "" };
    if a < 120.0 {
        format!("{sign}{a:.0} s")
    } else if a < 7200.0 {
        format!("{sign}{:.0} min", a / 60.0)
    } else if a < 172_800.0 {
        format!("{sign}{:.1} h", a / 3600.0)
    } else {
        format!("{sign}{:.0} days", a / 86_400.0)
    }
}

impl BaseQc {
    /// Checks the base's logging against the trajectory's span (GPS seconds since 1980-01-06)
    /// and the largest base-to-aircraft distance (m).
    pub fn check_flight(
        &mut self,
        trajectory_span_gps_s: [f64; 2],
        max_distance_m: Option<f64>,
        limits: BaseQcLimits,
    ) {
        self.limits = limits;
        if let (Some(a), Some(b)) = (self.first_epoch_gps_s, self.last_epoch_gps_s) {
            let before = trajectory_span_gps_s[0] - a;
            let after = b - trajectory_span_gps_s[1];
            let covered = before >= limits.coverage_margin_s && after >= limits.coverage_margin_s;
            if !covered {
                self.warnings.push(format!(
                    "the base logged {} before and {} after the trajectory; survey practice wants {} each",
                    duration(before),
                    duration(after),
                    duration(limits.coverage_margin_s)
                ));
            }
            self.coverage = Some(Coverage {
                trajectory_start_gps_s: trajectory_span_gps_s[0],
                trajectory_end_gps_s: trajectory_span_gps_s[1],
                before_s: before,
                after_s: after,
                margin_s: limits.coverage_margin_s,
                covered,
            });
        }
        if let Some(d) = max_distance_m {
            let ok = d <= limits.max_baseline_m;
            if !ok {
                self.warnings.push(format!(
                    "the aircraft flew up to {:.1} km from the base (limit {:.1} km)",
                    d / 1000.0,
                    limits.max_baseline_m / 1000.0
                ));
            }
            self.baseline = Some(Baseline {
                max_m: d,
                limit_m: limits.max_baseline_m,
                within_limit: ok,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::rinex::RinexTime;

    fn epoch(sec: f64, kind: EpochKind) -> EpochRecord {
        EpochRecord {
            line: 1,
            time: Some(RinexTime {
                year: 2024,
                month: 1,
                day: 2,
                hour: 0,
                minute: (sec / 60.0).floor() as u32,
                second: sec % 60.0,
            }),
            kind,
            count: 7,
            event_lines: vec![],
        }
    }

    #[test]
    fn missing_epochs_gaps_events_and_coverage_are_found() {
        let mut list: Vec<EpochRecord> = [0.0, 1.0, 2.0, 5.0, 6.0]
            .iter()
            .map(|&s| epoch(s, EpochKind::Ok))
            .collect();
        list.insert(3, epoch(3.0, EpochKind::AntennaMoving));
        let mut it = list.into_iter();
        let header = RinexHeader {
            time_system: "GPS".into(),
            ..RinexHeader::default()
        };
        let mut qc = base_qc("b.obs", header, || Ok(it.next())).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(qc.interval_s, Some(1.0));
        assert_eq!(
            (qc.epochs, qc.epochs_expected, qc.epochs_missing),
            (5, 7, 2)
        );
        assert_eq!(qc.gaps.len(), 1);
        assert_eq!(qc.events.len(), 1);
        let t0 = qc.first_epoch_gps_s.unwrap_or_default();
        qc.check_flight(
            [t0 + 1.0, t0 + 2.0],
            Some(31_000.0),
            BaseQcLimits::default(),
        );
        let c = qc.coverage.clone().unwrap_or_else(|| panic!("no coverage"));
        assert!(!c.covered && c.before_s == 1.0 && c.after_s == 4.0);
        assert!(qc.baseline.as_ref().is_some_and(|b| !b.within_limit));
        qc.check_flight(
            [t0 + 1.0, t0 + 2.0],
            Some(1000.0),
            BaseQcLimits {
                coverage_margin_s: 1.0,
                max_baseline_m: 30_000.0,
            },
        );
        assert!(qc.coverage.is_some_and(|c| c.covered));
    }
}
