//! Geodesy against PROJ 9.5.1 (tests/data/*_reference.csv).

use crate::{num, read_reference_csv};
use lidarmill::geodesy::crs::{Crs, EpsgCode};
use lidarmill::geodesy::{Geodetic, WGS84};

#[test]
fn geodetic_to_ecef_agrees_with_proj_to_a_tenth_of_a_millimetre() {
    let rows = read_reference_csv("ecef_reference.csv");
    assert_eq!(rows.len(), 49);
    for row in &rows {
        let g = Geodetic::from_degrees(num(row, "lat_deg"), num(row, "lon_deg"), num(row, "h_m"));
        let p = WGS84.to_ecef(g).0;
        let (x, y, z) = (num(row, "x_m"), num(row, "y_m"), num(row, "z_m"));
        let err = ((p.x - x).powi(2) + (p.y - y).powi(2) + (p.z - z).powi(2)).sqrt();
        assert!(err < 1e-4, "{row:?}: {err} m");
        // and back: the inverse reproduces the geodetic coordinates
        let back = WGS84.to_geodetic(lidarmill::geodesy::Ecef(nalgebra::Vector3::new(x, y, z)));
        assert!((back.h_m - g.h_m).abs() < 1e-4, "{row:?}: h {}", back.h_m);
        // the inverse's latitude and longitude, as distances on the ground (the table's ECEF is
        // rounded to 0.01 mm, so compare in metres, not radians)
        let n_m = WGS84.prime_vertical_radius_m(g.lat_rad) + g.h_m;
        let dlat_m = (back.lat_rad - g.lat_rad) * n_m;
        let dlon = (back.lon_rad - g.lon_rad + std::f64::consts::PI)
            .rem_euclid(2.0 * std::f64::consts::PI)
            - std::f64::consts::PI;
        let dlon_m = dlon * n_m * g.lat_rad.cos();
        assert!(
            dlat_m.abs() < 1e-4 && dlon_m.abs() < 1e-4,
            "{row:?}: {dlat_m} {dlon_m} m"
        );
    }
}

fn check_projection_table(rel: &str, expected_rows: usize) {
    let rows = read_reference_csv(rel);
    assert_eq!(rows.len(), expected_rows, "{rel}");
    let mut worst_m: f64 = 0.0;
    for row in &rows {
        let code = num(row, "epsg") as u16;
        let crs = Crs::from_epsg(EpsgCode(code)).unwrap_or_else(|e| panic!("{e}"));
        let (lat, lon) = (
            num(row, "lat_deg").to_radians(),
            num(row, "lon_deg").to_radians(),
        );
        let (e, n) = crs
            .project(lat, lon)
            .unwrap_or_else(|e| panic!("{row:?}: {e}"));
        let err =
            ((e - num(row, "easting_m")).powi(2) + (n - num(row, "northing_m")).powi(2)).sqrt();
        worst_m = worst_m.max(err);
        assert!(
            err < 1e-3,
            "{rel} {row:?}: projected {e:.5} {n:.5}, off by {err} m"
        );
        let (lat2, lon2) = crs.unproject(e, n).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            (lat2 - lat).abs() < 1e-10 && (lon2 - lon).abs() < 1e-10,
            "inverse of {row:?}"
        );
    }
    eprintln!("{rel}: worst {worst_m:e} m");
}

#[test]
fn utm_agrees_with_proj_to_a_millimetre_up_to_3_5_degrees_from_the_central_meridian() {
    check_projection_table("utm_reference.csv", 120);
}

#[test]
fn cgcs2000_gauss_kruger_agrees_with_proj_to_a_millimetre() {
    let rows = read_reference_csv("cgcs2000_gk_reference.csv");
    check_projection_table("cgcs2000_gk_reference.csv", rows.len());
    assert!(rows.len() >= 10);
}
