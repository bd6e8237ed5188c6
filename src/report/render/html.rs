//! `report.html`: one file, readable offline, the plots embedded as base64 PNG. Every number it
//! shows is a value of the [`Report`] (what `report.json` holds), formatted; every limit names
//! its standard.

use super::png::base64;
use crate::report::interswath::{DiffStats, LimitVerdict};
use crate::report::{Accuracy, Report};
use std::collections::HashMap;
use std::fmt::Write as _;

/// HTML-escapes text.
pub fn escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            c => o.push(c),
        }
    }
    o
}

fn cm(v_m: f64) -> String {
    format!("{:.1}", v_m * 100.0)
}

fn opt_cm(v: Option<f64>) -> String {
    v.map(cm).unwrap_or_else(|| "&ndash;".into())
}

fn stats_cells(s: &DiffStats) -> String {
    format!(
        "<td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>",
        s.count,
        cm(s.rms_m),
        cm(s.mean_m),
        cm(s.std_m),
        cm(s.max_abs_m)
    )
}

fn verdict_table(v: &[LimitVerdict], what: &str) -> String {
    let mut h = format!(
        "<table><tr><th>quality level</th><th>{what} limit (cm)</th><th>measured (cm)</th><th>result</th><th>standard</th></tr>"
    );
    for x in v {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td class=\"{}\">{}</td><td>{}</td></tr>",
            escape(&x.quality_level),
            cm(x.limit_m),
            cm(x.value_m),
            if x.passes { "pass" } else { "fail" },
            if x.passes { "meets" } else { "does not meet" },
            escape(&x.standard)
        );
    }
    h.push_str("</table>");
    h
}

fn image(plots: &HashMap<String, Vec<u8>>, file: &str, alt: &str) -> String {
    match plots.get(file) {
        Some(png) => format!(
            "<figure><img alt=\"{}\" src=\"data:image/png;base64,{}\"><figcaption>{}</figcaption></figure>",
            escape(alt),
            base64(png),
            escape(alt)
        ),
        None => String::new(),
    }
}

fn accuracy_section(
    h: &mut String,
    a: &Accuracy,
    r: &Report,
    plots: &HashMap<String, Vec<u8>>,
    label: &str,
) {
    let _ = write!(
        h,
        "<h3>Relative accuracy between strips (interswath){label}</h3>\
         <p>Height differences of overlapping strips on smooth, open cells ({} m; at least {} points, roughness &le; {} cm, slope &le; {}&deg; in both strips). Values in cm.</p>\
         <table><tr><th>pair</th><th>overlap cells</th><th>smooth cells</th><th>RMSDz</th><th>mean</th><th>std</th><th>max |dz|</th><th>USGS LBS RMSDz met</th></tr>",
        r.settings.cell_m,
        r.settings.cell_criteria.min_points,
        cm(r.settings.cell_criteria.max_roughness_m),
        r.settings.cell_criteria.max_slope_deg
    );
    for p in &a.interswath.pairs {
        let s = &p.overlap.stats;
        let met: Vec<&str> = a
            .interswath
            .usgs_lbs
            .iter()
            .filter(|v| s.count > 0 && s.rms_m <= v.limit_m)
            .map(|v| v.quality_level.as_str())
            .collect();
        let _ = write!(
            h,
            "<tr><td>{} &ndash; {}</td><td>{}</td>{}<td>{}</td></tr>",
            escape(&p.overlap.strip_ids[0]),
            escape(&p.overlap.strip_ids[1]),
            p.overlap.overlap_cells,
            stats_cells(s),
            if met.is_empty() {
                "none".to_string()
            } else {
                met.join(", ")
            }
        );
    }
    let _ = write!(
        h,
        "<tr class=\"total\"><td>all pairs</td><td></td>{}</tr></table>",
        stats_cells(&a.interswath.overall)
    );
    h.push_str(&verdict_table(&a.interswath.usgs_lbs, "RMSDz"));
    h.push_str("<div class=\"grid\">");
    for p in &a.interswath.pairs {
        h.push_str(&image(
            plots,
            &p.image,
            &format!(
                "Swath separation, strips {} and {}{label}",
                p.overlap.strip_ids[0], p.overlap.strip_ids[1]
            ),
        ));
    }
    h.push_str("</div>");
    let _ = write!(
        h,
        "<h3>Precision within a strip (intraswath){label}</h3><p>Residuals from the plane of smooth, open cells, per strip (cm). The USGS LBS limits smooth-surface precision as a maximum difference (",
    );
    let limits: Vec<String> = a
        .intraswath_limits_max_diff_m
        .iter()
        .map(|(q, v)| format!("{q} {} cm", cm(*v)))
        .collect();
    let _ = write!(
        h,
        "{}); shown here for reference beside the RMS.</p><table><tr><th>strip</th><th>cells</th><th>points</th><th>pooled RMS</th><th>median cell RMS</th><th>95th pct cell RMS</th></tr>",
        limits.join(", ")
    );
    for s in &a.intraswath {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&s.strip),
            s.stats.cells,
            s.stats.points,
            cm(s.stats.pooled_rms_m),
            cm(s.stats.median_cell_rms_m),
            cm(s.stats.p95_cell_rms_m)
        );
    }
    h.push_str("</table>");
    if let Some(c) = &a.checkpoints {
        let _ = write!(
            h,
            "<h3 id=\"checkpoints{label}\">Absolute accuracy against check points{label}</h3>\
             <p>dz = lidar surface (local plane of nearby points) minus check point height. {} check points, {} used.</p>\
             <table><tr><th>RMSEz (cm)</th><th>mean (cm)</th><th>std (cm)</th><th>max |dz| (cm)</th><th>NVA 95 % = 1.96 &times; RMSEz (cm), ASPRS 2014 / NSSDA</th></tr>\
             <tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr></table>\
             <p class=\"statement\">{}</p>",
            c.check_points,
            c.used,
            cm(c.rmse_z_m),
            cm(c.stats.mean_m),
            cm(c.stats.std_m),
            cm(c.stats.max_abs_m),
            cm(c.nva_95_m),
            escape(&c.asprs_2023.statement)
        );
        h.push_str(&verdict_table(&c.usgs_lbs_nva, "NVA RMSEz"));
        for w in &c.warnings {
            let _ = write!(h, "<p class=\"warn\">{}</p>", escape(w));
        }
        h.push_str("<details><summary>Per check point (cm)</summary><table><tr><th>id</th><th>x (m)</th><th>y (m)</th><th>z (m)</th><th>surface z (m)</th><th>dz (cm)</th><th>points</th><th>radius (m)</th></tr>");
        for row in &c.rows {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                escape(&row.id),
                row.x_m,
                row.y_m,
                row.z_m,
                row.surface_z_m
                    .map(|v| format!("{v:.3}"))
                    .unwrap_or_else(|| "&ndash;".into()),
                opt_cm(row.dz_m),
                row.points,
                row.radius_m
                    .map(|v| format!("{v:.0}"))
                    .unwrap_or_else(|| "&ndash;".into())
            );
        }
        h.push_str("</table></details>");
    }
}

/// The calibration's values with their sigmas, and the correlation matrix, as the file gives
/// them.
fn calibration_values(v: &serde_json::Value) -> String {
    let num = |x: &serde_json::Value| {
        x.as_f64()
            .map(|f| format!("{f}"))
            .unwrap_or_else(|| "&ndash;".into())
    };
    let mut h = format!(
        "<p>method: {}</p><table><tr><th>boresight</th><th>value (&deg;)</th><th>sigma (&deg;)</th></tr>",
        escape(v["method"].as_str().unwrap_or(""))
    );
    for k in ["roll", "pitch", "heading"] {
        let _ = write!(
            h,
            "<tr><td>{k}</td><td>{}</td><td>{}</td></tr>",
            num(&v["boresight_deg"][k]),
            num(&v["sigma_deg"][k])
        );
    }
    h.push_str("</table>");
    let mut extras = String::new();
    for (k, s) in [
        ("lever_arm_m", "lever_arm_sigma_m"),
        ("range_offset_m", "range_offset_sigma_m"),
        ("scan_angle_scale", ""),
        ("scan_angle_offset_deg", ""),
        ("time_offset_s", ""),
        ("observations", ""),
        ("iterations", ""),
    ] {
        if let Some(x) = v.get(k) {
            let sigma = v
                .get(s)
                .map(|x| escape(&x.to_string()))
                .unwrap_or_else(|| "&ndash;".into());
            let _ = write!(
                extras,
                "<tr><td>{k}</td><td>{}</td><td>{sigma}</td></tr>",
                escape(&x.to_string())
            );
        }
    }
    if !extras.is_empty() {
        h.push_str("<table><tr><th>term</th><th>value</th><th>sigma</th></tr>");
        h.push_str(&extras);
        h.push_str("</table>");
    }
    if let Some(rows) = v["correlation"].as_array() {
        h.push_str("<table><tr><th>correlation</th>");
        let names = ["roll", "pitch", "heading"];
        for j in 0..rows.len() {
            let _ = write!(h, "<th>{}</th>", names.get(j).copied().unwrap_or("extra"));
        }
        h.push_str("</tr>");
        for (i, row) in rows.iter().enumerate() {
            let _ = write!(
                h,
                "<tr><td>{}</td>",
                names.get(i).copied().unwrap_or("extra")
            );
            for x in row.as_array().map(Vec::as_slice).unwrap_or(&[]) {
                let _ = write!(h, "<td>{}</td>", num(x));
            }
            h.push_str("</tr>");
        }
        h.push_str("</table>");
    }
    if let Some(r) = v.get("residual_rmse_m") {
        let _ = write!(
            h,
            "<p>residual RMSE of the adjustment: before {} m, after {} m</p>",
            num(&r["before"]),
            num(&r["after"])
        );
    }
    h
}

/// The page. `plots` maps each PNG file name of `report.plots` to its bytes.
/// The strip adjustment's corrections: per line and component the largest and RMS correction,
/// significant ones marked, and the plots over time.
fn corrections_section(
    h: &mut String,
    c: &crate::report::corrections::CorrectionsReport,
    plots: &HashMap<String, Vec<u8>>,
) {
    use crate::report::corrections::{SIGNIFICANCE_SIGMAS, plot_unit};
    let _ = write!(
        h,
        "<h2 id=\"trajectory-corrections\">5b. Trajectory corrections</h2><p>The strip adjustment's \
         corrections of each line's trajectory ({}): largest and RMS over the line; \
         in <strong>bold</strong> where a correction exceeds {SIGNIFICANCE_SIGMAS} \
         times its sigma somewhere on the line.</p><table><tr><th>line</th><th>from (s)</th><th>to (s)</th>",
        escape(&c.file)
    );
    for (k, name) in c.components.iter().enumerate() {
        let _ = write!(
            h,
            "<th>{} max / RMS ({})</th>",
            escape(name),
            plot_unit(k).1
        );
    }
    h.push_str("</tr>");
    for l in &c.lines {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{:.1}</td><td>{:.1}</td>",
            escape(&l.line),
            l.t_start_s,
            l.t_end_s
        );
        for k in 0..6 {
            let (factor, _) = plot_unit(k);
            let decimals = if k < 3 { 1 } else { 4 };
            let cell = format!(
                "{:.decimals$} / {:.decimals$}",
                l.max_abs[k] * factor,
                l.rms[k] * factor
            );
            if l.significant[k] {
                let _ = write!(h, "<td><strong>{cell}</strong></td>");
            } else {
                let _ = write!(h, "<td>{cell}</td>");
            }
        }
        h.push_str("</tr>");
    }
    h.push_str("</table><div class=\"grid\">");
    for name in c.components {
        let file = format!("trajectory_corrections_{name}.png");
        h.push_str(&image(
            plots,
            &file,
            &format!("Correction {name} over time, per line"),
        ));
    }
    h.push_str("</div>");
}

pub fn render_html(r: &Report, plots: &HashMap<String, Vec<u8>>) -> String {
    let mut h = String::with_capacity(1 << 20);
    h.push_str("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>lidarmill accuracy report</title><style>\
body{font-family:sans-serif;max-width:1200px;margin:1em auto;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:.6em 0}td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}th{background:#eee}\
td:first-child{text-align:left}.pass{color:#17752b;font-weight:bold}.fail{color:#b3261e;font-weight:bold}.warn{color:#8a5300}\
.total td{font-weight:bold}img{max-width:100%;height:auto;border:1px solid #ddd}.grid{display:flex;flex-wrap:wrap;gap:12px}\
.grid figure{flex:1 1 520px;max-width:100%;margin:0}.statement{background:#f4f8ff;padding:.5em;border-left:4px solid #3366cc}\
</style></head><body>");
    let _ = write!(
        h,
        "<h1>Accuracy report</h1><p>lidarmill {} &middot; CRS {} ({}) &middot; heights ellipsoidal{}</p>",
        escape(&r.lidarmill_version),
        escape(&r.crs),
        escape(&r.crs_name),
        // a report of a job leaves its run time out (0), so that its bytes repeat
        if r.seconds > 0.0 {
            format!(" &middot; made in {:.1} s", r.seconds)
        } else {
            String::new()
        }
    );
    if !r.warnings.is_empty() {
        h.push_str("<h2>Warnings</h2><ul>");
        for w in &r.warnings {
            let _ = write!(h, "<li class=\"warn\">{}</li>", escape(w));
        }
        h.push_str("</ul>");
    }
    // 1. flight
    let f = &r.flight;
    let _ = write!(
        h,
        "<h2 id=\"flight\">1. Flight summary</h2><p>{} pulses, {} points; trajectory {} records used of {} read, {:.1} s to {:.1} s, {} gap(s).</p>\
         <table><tr><th>strip</th><th>direction</th><th>heading (&deg;)</th><th>length (m)</th><th>time span (s)</th><th>duration (s)</th><th>flying height above ground (m)</th><th>swath width (m)</th><th>points</th><th>density (/m&sup2;)</th><th>no return</th><th>outside trajectory</th><th>in gap</th><th>not projectable</th></tr>",
        f.pulses,
        f.points,
        f.trajectory.records_used,
        f.trajectory.records_read,
        f.trajectory.start_s,
        f.trajectory.end_s,
        f.trajectory.gaps.len()
    );
    for s in &f.strips {
        let span = s
            .time_span_s
            .map(|[a, b]| format!("{a:.1} &ndash; {b:.1}"))
            .unwrap_or_else(|| "&ndash;".into());
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{}</td><td>{:.2}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&s.id),
            s.direction,
            s.heading_deg,
            s.length_m,
            span,
            s.duration_s,
            s.flying_height_m,
            s.swath_width_m,
            s.points,
            s.density_per_m2,
            s.skipped.no_return,
            s.skipped.outside_trajectory,
            s.skipped.in_trajectory_gap,
            s.skipped.projection_failed
        );
    }
    h.push_str("</table>");
    if !f.trajectory.gaps.is_empty() {
        h.push_str(
            "<table><tr><th>trajectory gap from (s)</th><th>to (s)</th><th>length (s)</th></tr>",
        );
        for g in &f.trajectory.gaps {
            let _ = write!(
                h,
                "<tr><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td></tr>",
                g.start_s,
                g.end_s,
                g.end_s - g.start_s
            );
        }
        h.push_str("</table>");
    }
    // 2-4. accuracy
    h.push_str("<h2 id=\"accuracy\">2&ndash;4. Accuracy of the delivered points</h2>");
    let _ = write!(
        h,
        "<p>Georeferenced with {}.</p>",
        escape(&r.accuracy.source)
    );
    accuracy_section(&mut h, &r.accuracy, r, plots, "");
    // 5. calibration
    if let (Some(c), Some(before)) = (&r.calibration, &r.before) {
        let _ = write!(
            h,
            "<h2 id=\"calibration\">5. Calibration evidence</h2><p>Calibration file {}: before = the sensor's own values, after = the calibration.</p>\
             <table><tr><th>metric</th><th>before</th><th>after</th><th>unit</th></tr>",
            escape(&c.file)
        );
        for m in &c.comparison {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{:.2}</td><td>{:.2}</td><td>{}</td></tr>",
                escape(&m.metric),
                m.before,
                m.after,
                escape(&m.unit)
            );
        }
        h.push_str("</table><h3>Estimated values</h3>");
        h.push_str(&calibration_values(&c.values));
        if let Some(tm) = &c.target_measurements {
            h.push_str("<h3>Target measurements of the estimator</h3><table><tr><th>id</th><th>kind</th><th>strips</th><th>quantity</th><th>value</th><th>height (m)</th><th>cross track (m)</th><th>residual RMSE (m)</th><th>angle (&deg;)</th></tr>");
            for m in tm.as_array().map(Vec::as_slice).unwrap_or(&[]) {
                let g = |k: &str| -> String {
                    match m.get(k) {
                        Some(serde_json::Value::String(s)) => escape(s),
                        Some(serde_json::Value::Number(n)) => n.to_string(),
                        Some(v @ serde_json::Value::Array(_)) => escape(&v.to_string()),
                        _ => "&ndash;".into(),
                    }
                };
                let _ = write!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                    g("id"),
                    g("kind"),
                    g("strips"),
                    g("quantity"),
                    g("value"),
                    g("height_m"),
                    g("cross_track_m"),
                    g("residual_rmse_m"),
                    g("angle_deg")
                );
            }
            h.push_str("</table>");
        }
        if !c.targets.is_empty() {
            h.push_str("<h3>Targets in opposite strips</h3><table><tr><th>target</th><th>kind</th><th>strips</th><th>before</th><th>after</th><th>unit</th><th>measure</th></tr>");
            let deg = |v: Option<f64>| {
                v.map(|x| format!("{x:.4}"))
                    .unwrap_or_else(|| "&ndash;".into())
            };
            for t in &c.targets {
                let (b, a, unit, what) = match t.kind.as_str() {
                    "pyramid" => (
                        opt_cm(t.before.apex_shift_m),
                        opt_cm(t.after.apex_shift_m),
                        "cm",
                        "apex shift (centroid of the top 5 % of returns)",
                    ),
                    "flat_surface" => (
                        deg(t.before.tilt_difference_deg),
                        deg(t.after.tilt_difference_deg),
                        "deg",
                        "tilt between the strips' planes",
                    ),
                    _ => (
                        opt_cm(t.before.ridge_offset_m),
                        opt_cm(t.after.ridge_offset_m),
                        "cm",
                        "ridge offset across the ridge",
                    ),
                };
                let _ = write!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{} / {}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                    escape(&t.id),
                    escape(&t.kind),
                    escape(&t.strips[0]),
                    escape(&t.strips[1]),
                    b,
                    a,
                    unit,
                    what
                );
            }
            h.push_str("</table><div class=\"grid\">");
            for t in &c.targets {
                if let Some(p) = &t.plot {
                    h.push_str(&image(
                        plots,
                        p,
                        &format!(
                            "Cross-section of {} in strips {} and {}, before and after",
                            t.id, t.strips[0], t.strips[1]
                        ),
                    ));
                }
            }
            h.push_str("</div>");
        }
        h.push_str("<details><summary>The same measurements before the calibration</summary>");
        accuracy_section(&mut h, before, r, plots, " (before)");
        h.push_str("</details>");
    }
    if let Some(c) = &r.trajectory_corrections {
        corrections_section(&mut h, c, plots);
    }
    // 6. TPU
    let t = &r.tpu;
    let _ = write!(
        h,
        "<h2 id=\"tpu\">6. Propagated uncertainty (TPU)</h2><p>The {} propagated through the lidar equation by its Jacobian, every {} pulse(s): {} points, RMS horizontal sigma {} cm (max {}), RMS vertical sigma {} cm (max {}).</p>",
        escape(&t.source),
        t.sampled_every,
        t.points,
        cm(t.rms_horizontal_m),
        cm(t.max_horizontal_m),
        cm(t.rms_vertical_m),
        cm(t.max_vertical_m)
    );
    h.push_str("<div class=\"grid\">");
    for (file, what) in [
        ("tpu_horizontal.png", "Horizontal"),
        ("tpu_vertical.png", "Vertical"),
    ] {
        h.push_str(&image(
            plots,
            file,
            &format!("{what} sigma against scan angle, per strip (flying height)"),
        ));
    }
    h.push_str("</div>");
    if !t.las_files.is_empty() {
        h.push_str("<p>Per-point sigmas written as LAS 1.4 extra bytes (sigma_horizontal_m, sigma_vertical_m) into: ");
        h.push_str(
            &t.las_files
                .iter()
                .map(|f| escape(f))
                .collect::<Vec<_>>()
                .join(", "),
        );
        h.push_str("</p>");
    }
    // 7. base
    if let Some(b) = &r.base {
        let hd = &b.header;
        let pos = hd
            .approx_position_ecef_m
            .map(|p| format!("{:.4}, {:.4}, {:.4}", p[0], p[1], p[2]))
            .unwrap_or_else(|| "&ndash;".into());
        let ant = hd
            .antenna_delta_hen_m
            .map(|p| format!("{:.4}", p[0]))
            .unwrap_or_else(|| "&ndash;".into());
        let _ = write!(
            h,
            "<h2 id=\"base\">7. GNSS base station</h2><table>\
             <tr><td>file</td><td>{}</td></tr><tr><td>RINEX version</td><td>{:.2}{}{}</td></tr>\
             <tr><td>marker</td><td>{} {}</td></tr><tr><td>receiver</td><td>{} {}</td></tr>\
             <tr><td>antenna</td><td>{} (height {} m)</td></tr><tr><td>approx. position XYZ (m)</td><td>{}</td></tr>\
             <tr><td>interval (s)</td><td>{}{}</td></tr><tr><td>first / last epoch ({})</td><td>{} / {}</td></tr>\
             <tr><td>epochs</td><td>{} of {} expected, {} missing</td></tr>\
             <tr><td>satellites per epoch</td><td>min {}, mean {:.1}, max {}</td></tr>\
             <tr><td>events</td><td>{}</td></tr>",
            escape(&b.file),
            hd.version,
            hd.crinex_version
                .as_ref()
                .map(|v| format!(", Hatanaka CRINEX {}", escape(v)))
                .unwrap_or_default(),
            if hd.gzip { ", gzip" } else { "" },
            escape(&hd.marker_name),
            escape(&hd.marker_number),
            escape(&hd.receiver_type),
            escape(&hd.receiver_version),
            escape(&hd.antenna_type),
            ant,
            pos,
            b.interval_s
                .map(|v| format!("{v}"))
                .unwrap_or_else(|| "&ndash;".into()),
            if b.interval_from_header {
                " (header)"
            } else {
                " (from the epochs)"
            },
            escape(&hd.time_system),
            b.first_epoch.as_deref().map(escape).unwrap_or_default(),
            b.last_epoch.as_deref().map(escape).unwrap_or_default(),
            b.epochs,
            b.epochs_expected,
            b.epochs_missing,
            b.satellites_min,
            b.satellites_mean,
            b.satellites_max,
            b.events.len()
        );
        if let Some(c) = &b.coverage {
            let _ = write!(
                h,
                "<tr><td>coverage (survey practice: {:.0} min before and after)</td><td class=\"{}\">{:.0} s before, {:.0} s after: {}</td></tr>",
                c.margin_s / 60.0,
                if c.covered { "pass" } else { "fail" },
                c.before_s,
                c.after_s,
                if c.covered { "covered" } else { "not covered" }
            );
        }
        if let Some(l) = &b.baseline {
            let _ = write!(
                h,
                "<tr><td>largest baseline (limit {:.0} km)</td><td class=\"{}\">{:.2} km</td></tr>",
                l.limit_m / 1000.0,
                if l.within_limit { "pass" } else { "fail" },
                l.max_m / 1000.0
            );
        }
        h.push_str("</table>");
        if !b.events.is_empty() {
            h.push_str(
                "<table><tr><th>event at line</th><th>time</th><th>kind</th><th>records</th></tr>",
            );
            for e in &b.events {
                let _ = write!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{:?}</td><td style=\"text-align:left\"><pre>{}</pre></td></tr>",
                    e.line,
                    e.time
                        .as_deref()
                        .map(escape)
                        .unwrap_or_else(|| "&ndash;".into()),
                    e.kind,
                    escape(&e.lines.join("\n"))
                );
            }
            h.push_str("</table>");
        }
        if !b.gaps.is_empty() {
            h.push_str(
                "<table><tr><th>gap after</th><th>length (s)</th><th>epochs missing</th></tr>",
            );
            for g in &b.gaps {
                let _ = write!(
                    h,
                    "<tr><td>{}</td><td>{:.1}</td><td>{}</td></tr>",
                    escape(&g.after),
                    g.seconds,
                    g.missing_epochs
                );
            }
            h.push_str("</table>");
        }
        for w in &b.warnings {
            let _ = write!(h, "<p class=\"warn\">{}</p>", escape(w));
        }
        h.push_str(&image(
            plots,
            "base_satellites.png",
            "Satellites per epoch at the base",
        ));
    }
    h.push_str("<hr><p>Standards cited: USGS Lidar Base Specification (relative accuracy: swath overlap RMSDz and smooth surface precision; absolute NVA RMSEz per quality level); ASPRS Positional Accuracy Standards for Digital Geospatial Data (2014) and the NSSDA for NVA at 95 % = 1.96 &times; RMSEz; ASPRS Positional Accuracy Standards, Edition 2 (2023) for the RMSEv statement and its minimum of 30 check points. All numbers on this page are the values of report.json.</p></body></html>");
    h
}
