//! Surveyed check points (FORMATS.md section 6): a CSV whose column line names `id`, `x`, `y`
//! and `z` (in any order, any case, other columns ignored), then one point a line: `x` easting
//! and `y` northing in the flight's output CRS (m), `z` the ellipsoidal height (m), `id` any
//! text. Lines starting with `#` and blank lines are skipped anywhere, and so is a byte-order
//! mark at the start (spreadsheets' "CSV UTF-8" writes one); fields are trimmed.
//!
//! Errors name the file and the 1-based line (`cp.csv: line 3: column z: "high" is not a
//! finite number`): no column line naming the four columns, a coordinate that is missing, not
//! a number or not finite. A file with a column line and no point parses to no point: whether
//! that is acceptable is the caller's to say (an upload refuses it).

use serde::Serialize;

use super::{FormatError, Place};

/// A surveyed check point.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckPoint {
    pub id: String,
    /// Easting in the output CRS (m).
    pub x_m: f64,
    /// Northing in the output CRS (m).
    pub y_m: f64,
    /// Ellipsoidal height (m).
    pub z_m: f64,
}

/// Parses a check point CSV (module docs); `file` names it in errors.
///
/// ```
/// use lidarmill::formats::checkpoints::parse_checkpoints_csv;
/// let points = parse_checkpoints_csv("cp.csv", "# survey\nid,x,y,z\na,1,2,3.5\n")?;
/// assert_eq!((points[0].id.as_str(), points[0].z_m), ("a", 3.5));
/// let e = parse_checkpoints_csv("cp.csv", "id,x,y,z\nb,1,x,3\n").unwrap_err();
/// assert_eq!(e.to_string(), "cp.csv: line 2: column y: \"x\" is not a finite number");
/// # Ok::<(), lidarmill::formats::FormatError>(())
/// ```
pub fn parse_checkpoints_csv(file: &str, text: &str) -> Result<Vec<CheckPoint>, FormatError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let err = |line: usize, message: String| FormatError::Invalid {
        file: file.to_string(),
        place: Place::line(line as u64),
        message,
    };
    let mut out = Vec::new();
    let mut columns: Option<[usize; 4]> = None;
    for (k, raw) in text.lines().enumerate() {
        let line_no = k + 1;
        let l = raw.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        let Some(cols) = columns else {
            let find = |name: &str| fields.iter().position(|f| f.eq_ignore_ascii_case(name));
            match (find("id"), find("x"), find("y"), find("z")) {
                (Some(a), Some(b), Some(c), Some(d)) => columns = Some([a, b, c, d]),
                _ => {
                    return Err(err(
                        line_no,
                        format!("header {l:?}: expected the columns id,x,y,z"),
                    ));
                }
            }
            continue;
        };
        let get = |i: usize, name: &str| -> Result<f64, FormatError> {
            let t = fields.get(cols[i]).copied().unwrap_or("");
            match t.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(err(
                    line_no,
                    format!("column {name}: {t:?} is not a finite number"),
                )),
            }
        };
        out.push(CheckPoint {
            id: fields.get(cols[0]).copied().unwrap_or("").to_string(),
            x_m: get(1, "x")?,
            y_m: get(2, "y")?,
            z_m: get(3, "z")?,
        });
    }
    if columns.is_none() {
        return Err(err(1, "no header line id,x,y,z".into()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn error(text: &str) -> String {
        match parse_checkpoints_csv("cp.csv", text) {
            Ok(points) => panic!("accepted: {points:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn a_check_point_csv_reads_and_a_bad_number_names_its_line() {
        let cps = parse_checkpoints_csv("cp.csv", "# survey\nid,x,y,z\na,1,2,3.5\n\nb,4,5,6\n")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cps.len(), 2);
        assert_eq!(cps[0].z_m, 3.5);
        assert_eq!(
            (cps[1].id.as_str(), cps[1].x_m, cps[1].y_m),
            ("b", 4.0, 5.0)
        );
        assert_eq!(
            error("id,x,y,z\na,1,2,3\nb,1,x,3\n"),
            "cp.csv: line 3: column y: \"x\" is not a finite number"
        );
    }

    #[test]
    fn a_byte_order_mark_before_the_column_line_is_skipped() {
        let cps = parse_checkpoints_csv("cp.csv", "\u{feff}id,x,y,z\r\na,1,2,3\r\n")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cps.len(), 1);
        assert_eq!((cps[0].id.as_str(), cps[0].z_m), ("a", 3.0));
    }

    #[test]
    fn columns_are_found_by_name_in_any_order_and_case() {
        let cps = parse_checkpoints_csv("cp.csv", "Z, name, X, Y, id\n10, p, 1, 2, cp7\n")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            cps,
            [CheckPoint {
                id: "cp7".into(),
                x_m: 1.0,
                y_m: 2.0,
                z_m: 10.0
            }]
        );
    }

    #[test]
    fn a_file_without_the_column_line_or_with_a_missing_or_infinite_value_is_refused() {
        assert_eq!(
            error("# nothing\n1,2,3\n"),
            "cp.csv: line 2: header \"1,2,3\": expected the columns id,x,y,z"
        );
        assert_eq!(
            error("# only a comment\n"),
            "cp.csv: line 1: no header line id,x,y,z"
        );
        assert_eq!(
            error("id,x,y,z\na,1,2\n"),
            "cp.csv: line 2: column z: \"\" is not a finite number"
        );
        assert_eq!(
            error("id,x,y,z\na,1,2,inf\n"),
            "cp.csv: line 2: column z: \"inf\" is not a finite number"
        );
    }

    #[test]
    fn a_column_line_with_no_point_parses_to_no_point() {
        let cps = parse_checkpoints_csv("cp.csv", "id,x,y,z\n").unwrap_or_else(|e| panic!("{e}"));
        assert!(cps.is_empty());
    }
}
