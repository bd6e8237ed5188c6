//! The strip adjustment's trajectory corrections over time, from the table `calibrate` writes
//! (`trajectory_corrections.csv`: `line,time_s`, the six components `de_m, dn_m, du_m,
//! droll_deg, dpitch_deg, dheading_deg` and their one-sigma `sigma_<component>`, at 1 s steps
//! over each line; a fixed line's sigmas are `NaN`).
//!
//! Per line and component the report gives the largest and the RMS correction and whether it
//! is significant: somewhere on the line the correction exceeds three times its own sigma.
//! The plots show each component over the flight's time, one curve per line.

pub use crate::calib::strip_corrections::SIGNIFICANCE_SIGMAS;
use crate::calib::strip_corrections::{COMPONENTS, is_significant};
use crate::formats::{FormatError, Place};
use serde::Serialize;
use std::io::BufRead;
use std::path::Path;

/// One line's corrections: the samples of the table.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LineSeries {
    pub line: String,
    /// (time s, values, sigmas) in the table's units (m, deg).
    pub samples: Vec<(f64, [f64; 6], [f64; 6])>,
}

/// One line's corrections in the report, by component in [`COMPONENTS`] order.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct LineSummary {
    pub line: String,
    pub t_start_s: f64,
    pub t_end_s: f64,
    /// Largest |correction| (m, deg).
    pub max_abs: [f64; 6],
    /// RMS of the correction over the line (m, deg).
    pub rms: [f64; 6],
    /// Whether the correction exceeds [`SIGNIFICANCE_SIGMAS`] of its sigma somewhere.
    pub significant: [bool; 6],
}

/// The `trajectory_corrections` section of `report.json`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct CorrectionsReport {
    pub file: String,
    /// The components' names (the units of `max_abs` and `rms`).
    pub components: [&'static str; 6],
    pub lines: Vec<LineSummary>,
}

/// Reads the table, line by line. Errors name the file and the line: a header that is not
/// the table's, a row of the wrong width, a field that is not a number, times that go back
/// within a line.
pub fn read_corrections_csv(path: &Path) -> Result<Vec<LineSeries>, FormatError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| FormatError::Io {
        file: name.clone(),
        source: e,
    })?;
    parse_corrections(&name, std::io::BufReader::new(file))
}

/// [`read_corrections_csv`] of any reader; `name` is used in messages.
pub fn parse_corrections(name: &str, r: impl BufRead) -> Result<Vec<LineSeries>, FormatError> {
    let err = |line: usize, message: String| FormatError::Invalid {
        file: name.to_string(),
        place: Place::line(line as u64),
        message,
    };
    let mut expected = String::from("line,time_s");
    for c in COMPONENTS {
        expected.push_str(&format!(",{c}"));
    }
    for c in COMPONENTS {
        expected.push_str(&format!(",sigma_{c}"));
    }
    let mut out: Vec<LineSeries> = Vec::new();
    for (k, text) in r.lines().enumerate() {
        let n = k + 1;
        let text = text.map_err(|e| FormatError::Io {
            file: name.to_string(),
            source: e,
        })?;
        let text = text.trim_end_matches('\r');
        if n == 1 {
            if text.trim_start_matches('\u{feff}') != expected {
                return Err(err(
                    n,
                    format!("header {text:?}: a trajectory corrections table starts {expected:?}"),
                ));
            }
            continue;
        }
        if text.trim().is_empty() {
            continue;
        }
        // the line's name may hold commas: the numbers are the last 13 fields
        let fields: Vec<&str> = text.rsplitn(14, ',').collect();
        if fields.len() != 14 {
            return Err(err(
                n,
                format!("{} fields; a row has 14", text.split(',').count()),
            ));
        }
        let mut numbers = [0.0f64; 13];
        for (i, f) in fields[..13].iter().rev().enumerate() {
            numbers[i] = f.trim().parse::<f64>().map_err(|_| {
                err(
                    n,
                    format!("{:?} is not a number ({})", f.trim(), column_name(i)),
                )
            })?;
        }
        let line = fields[13].to_string();
        let t = numbers[0];
        if !t.is_finite() {
            return Err(err(n, format!("time {t} is not finite")));
        }
        let mut values = [0.0; 6];
        let mut sigmas = [0.0; 6];
        values.copy_from_slice(&numbers[1..7]);
        sigmas.copy_from_slice(&numbers[7..13]);
        match out.last_mut() {
            Some(s) if s.line == line => {
                if s.samples.last().is_some_and(|(prev, _, _)| t < *prev) {
                    return Err(err(n, format!("time {t} s goes back within line {line}")));
                }
                s.samples.push((t, values, sigmas));
            }
            _ => out.push(LineSeries {
                line,
                samples: vec![(t, values, sigmas)],
            }),
        }
    }
    Ok(out)
}

fn column_name(i: usize) -> String {
    match i {
        0 => "time_s".into(),
        1..=6 => COMPONENTS[i - 1].into(),
        _ => format!("sigma_{}", COMPONENTS[i - 7]),
    }
}

/// The report's summary of each line.
pub fn summarize(file: &str, lines: &[LineSeries]) -> CorrectionsReport {
    let lines = lines
        .iter()
        .map(|l| {
            let mut max_abs = [0.0f64; 6];
            let mut sum_sq = [0.0f64; 6];
            let mut significant = [false; 6];
            for (_, v, s) in &l.samples {
                for c in 0..6 {
                    max_abs[c] = max_abs[c].max(v[c].abs());
                    sum_sq[c] += v[c] * v[c];
                    significant[c] |= is_significant(v[c], Some(s[c]));
                }
            }
            let n = l.samples.len().max(1) as f64;
            LineSummary {
                line: l.line.clone(),
                t_start_s: l.samples.first().map_or(f64::NAN, |s| s.0),
                t_end_s: l.samples.last().map_or(f64::NAN, |s| s.0),
                max_abs,
                rms: sum_sq.map(|q| (q / n).sqrt()),
                significant,
            }
        })
        .collect();
    CorrectionsReport {
        file: file.to_string(),
        components: COMPONENTS,
        lines,
    }
}

/// The plotted unit of component `c`: position in cm, attitude in deg.
pub fn plot_unit(c: usize) -> (f64, &'static str) {
    if c < 3 { (100.0, "cm") } else { (1.0, "deg") }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> String {
        let mut h = String::from("line,time_s");
        for c in COMPONENTS {
            h.push_str(&format!(",{c}"));
        }
        for c in COMPONENTS {
            h.push_str(&format!(",sigma_{c}"));
        }
        h
    }

    #[test]
    fn a_table_is_read_per_line_and_summarized_with_its_significance() {
        let text = format!(
            "{}\n\
             north, 1,10.0,0,0,0.03,0,0,0,0.005,0.005,0.005,0.001,0.001,0.001\n\
             north, 1,11.0,0,0,-0.04,0,0,0,0.005,0.005,0.005,0.001,0.001,0.001\n\
             ref,20.0,0,0,0,0,0,0,NaN,NaN,NaN,NaN,NaN,NaN\n",
            header()
        );
        let lines = parse_corrections("t.csv", text.as_bytes()).unwrap_or_default();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0].line, "north, 1");
        assert_eq!(lines[0].samples.len(), 2);
        let r = summarize("t.csv", &lines);
        let north = &r.lines[0];
        assert_eq!((north.t_start_s, north.t_end_s), (10.0, 11.0));
        assert!((north.max_abs[2] - 0.04).abs() < 1e-12);
        assert!((north.rms[2] - 0.00125f64.sqrt()).abs() < 1e-12);
        assert_eq!(north.significant, [false, false, true, false, false, false]);
        // a fixed line has no sigmas and nothing significant
        assert_eq!(r.lines[1].significant, [false; 6]);
    }

    #[test]
    fn a_bad_row_is_an_error_naming_the_file_the_line_and_the_column() {
        let bad_number = format!("{}\na,1.0,0,0,x,0,0,0,1,1,1,1,1,1\n", header());
        let e = parse_corrections("c.csv", bad_number.as_bytes())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("c.csv") && e.contains("line 2") && e.contains("du_m"),
            "{e}"
        );
        let short = format!("{}\na,1.0,0,0\n", header());
        let e = parse_corrections("c.csv", short.as_bytes())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("line 2") && e.contains("14"), "{e}");
        let e = parse_corrections("c.csv", "id,x,y,z\n".as_bytes())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("line 1") && e.contains("header"), "{e}");
        let back = format!(
            "{}\na,2.0,0,0,0,0,0,0,1,1,1,1,1,1\na,1.0,0,0,0,0,0,0,1,1,1,1,1,1\n",
            header()
        );
        let e = parse_corrections("c.csv", back.as_bytes())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("line 3") && e.contains("goes back"), "{e}");
    }
}
