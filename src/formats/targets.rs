//! Calibration targets (FORMATS.md section 6): a GeoJSON FeatureCollection (RFC 7946, lon/lat
//! WGS84 degrees) of Polygon features with properties `id` and `kind` = `gable_roof`,
//! `flat_surface` or `pyramid`, each polygon enclosing its target with a margin of ground.
//! Optional properties `azimuth_deg` (of a gable roof's ridge, clockwise from north) and
//! `length_m` (along it) are read when present. Errors name the feature's JSON path.

use super::{FormatError, Place};
use std::path::Path;

/// The target kinds of FORMATS.md section 6.
pub const TARGET_KINDS: [&str; 3] = ["gable_roof", "flat_surface", "pyramid"];

/// A target as the GeoJSON gives it: the outer ring in (lon, lat) degrees (RFC 7946).
#[derive(Clone, Debug, PartialEq)]
pub struct TargetFeature {
    pub id: String,
    pub kind: String,
    pub ring_lon_lat_deg: Vec<[f64; 2]>,
    pub azimuth_deg: Option<f64>,
    pub length_m: Option<f64>,
}

/// Parses a FeatureCollection of Polygon features with properties `id` and `kind`
/// (FORMATS.md section 6); errors name the feature's JSON path.
pub fn parse_targets(file: &str, text: &str) -> Result<Vec<TargetFeature>, FormatError> {
    let field_err = |field: String, message: &str| FormatError::Invalid {
        file: file.to_string(),
        place: Place::Field(field),
        message: message.to_string(),
    };
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| FormatError::Invalid {
        file: file.to_string(),
        place: Place::line_column(e.line() as u64, &e.column().to_string()),
        message: e.to_string(),
    })?;
    let features = v
        .get("features")
        .and_then(|f| f.as_array())
        .ok_or_else(|| field_err("features".into(), "missing: not a FeatureCollection"))?;
    let mut out = Vec::new();
    for (i, f) in features.iter().enumerate() {
        let path = format!("features[{i}]");
        let props = f.get("properties");
        let prop_str = |k: &str| -> Option<String> {
            props.and_then(|p| p.get(k)).and_then(|v| match v {
                serde_json::Value::String(s) => Some(s.clone()),
                serde_json::Value::Number(n) => Some(n.to_string()),
                _ => None,
            })
        };
        let prop_num = |k: &str| props.and_then(|p| p.get(k)).and_then(|v| v.as_f64());
        let geometry = f
            .get("geometry")
            .ok_or_else(|| field_err(format!("{path}.geometry"), "missing"))?;
        if geometry.get("type").and_then(|t| t.as_str()) != Some("Polygon") {
            return Err(field_err(format!("{path}.geometry.type"), "is not Polygon"));
        }
        let ring = geometry
            .get("coordinates")
            .and_then(|c| c.get(0))
            .and_then(|r| r.as_array())
            .ok_or_else(|| field_err(format!("{path}.geometry.coordinates"), "no outer ring"))?;
        let mut pts = Vec::with_capacity(ring.len());
        for (k, p) in ring.iter().enumerate() {
            let lon = p.get(0).and_then(|v| v.as_f64());
            let lat = p.get(1).and_then(|v| v.as_f64());
            match (lon, lat) {
                (Some(lon), Some(lat)) if lon.abs() <= 180.0 && lat.abs() <= 90.0 => {
                    pts.push([lon, lat])
                }
                _ => {
                    return Err(field_err(
                        format!("{path}.geometry.coordinates[0][{k}]"),
                        "is not a [lon, lat] pair in degrees",
                    ));
                }
            }
        }
        if pts.len() < 4 {
            return Err(field_err(
                format!("{path}.geometry.coordinates[0]"),
                "a ring needs at least 4 positions",
            ));
        }
        out.push(TargetFeature {
            id: prop_str("id")
                .ok_or_else(|| field_err(format!("{path}.properties.id"), "missing"))?,
            kind: {
                let kind = prop_str("kind")
                    .ok_or_else(|| field_err(format!("{path}.properties.kind"), "missing"))?;
                if !TARGET_KINDS.contains(&kind.as_str()) {
                    return Err(field_err(
                        format!("{path}.properties.kind"),
                        &format!("{kind:?} is not gable_roof, flat_surface or pyramid"),
                    ));
                }
                kind
            },
            ring_lon_lat_deg: pts,
            azimuth_deg: prop_num("azimuth_deg"),
            length_m: prop_num("length_m"),
        });
    }
    Ok(out)
}

/// Reads and parses a targets file.
pub fn read_targets(path: &Path) -> Result<Vec<TargetFeature>, FormatError> {
    let file = path.display().to_string();
    let text =
        crate::blobs::input::read_to_string(path, u64::MAX).map_err(|source| FormatError::Io {
            file: file.clone(),
            source,
        })?;
    parse_targets(&file, &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feature(kind: &str, ring: &str) -> String {
        format!(
            r#"{{"type":"FeatureCollection","features":[{{"type":"Feature","properties":{{"id":"r1","kind":"{kind}","azimuth_deg":30}},"geometry":{{"type":"Polygon","coordinates":[{ring}]}}}}]}}"#
        )
    }

    #[test]
    fn a_gable_roof_polygon_parses_with_its_ring_and_azimuth() {
        let t = parse_targets(
            "t.geojson",
            &feature(
                "gable_roof",
                "[[114.3,30.5],[114.301,30.5],[114.301,30.501],[114.3,30.5]]",
            ),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(t.len(), 1);
        assert_eq!(
            (t[0].id.as_str(), t[0].kind.as_str(), t[0].azimuth_deg),
            ("r1", "gable_roof", Some(30.0))
        );
        assert_eq!(t[0].ring_lon_lat_deg[1], [114.301, 30.5]);
    }

    #[test]
    fn an_unknown_kind_and_a_bad_position_are_refused_naming_the_field() {
        let e = parse_targets(
            "t.geojson",
            &feature(
                "chimney",
                "[[114.3,30.5],[114.301,30.5],[114.301,30.501],[114.3,30.5]]",
            ),
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(
            e.contains("t.geojson")
                && e.contains("features[0].properties.kind")
                && e.contains("chimney"),
            "{e}"
        );
        let e = parse_targets(
            "t.geojson",
            &feature(
                "pyramid",
                "[[114.3,95.0],[114.301,30.5],[114.301,30.501],[114.3,30.5]]",
            ),
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(e.contains("features[0].geometry.coordinates[0][0]"), "{e}");
        let e = parse_targets("t.geojson", "{\"type\": ")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("line 1"), "{e}");
    }
}
