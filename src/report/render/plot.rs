//! Charts drawn on a [`Canvas`]: line and dot charts with axes, ticks, labels and a legend, and
//! swath separation images.

use super::canvas::{BLACK, Canvas, DARK_GREY, GREY, PALETTE, Rgb, WHITE};
use crate::report::interswath::OverlapCell;

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Style {
    Line,
    Dots,
}

#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub color: Rgb,
    pub style: Style,
}

impl Series {
    pub fn new(name: &str, points: Vec<(f64, f64)>, index: usize, style: Style) -> Series {
        Series {
            name: name.to_string(),
            points,
            color: PALETTE[index % PALETTE.len()],
            style,
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Horizontal reference lines: value and label.
    pub reference_lines: Vec<(f64, String)>,
    /// Force the y range to include zero.
    pub y_from_zero: bool,
}

/// About `n` round tick values covering `[lo, hi]`.
pub fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + 1e-9 * step && out.len() < 50 {
        out.push(if t.abs() < 1e-12 * step { 0.0 } else { t });
        t += step;
    }
    out
}

/// A tick label: as few decimals as the step needs.
pub fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
            + usize::from(step * 10f64.powf(-step.log10().floor()) % 1.0 > 1e-6)
    };
    format!("{v:.decimals$}")
}

const SCALE: i64 = 2;

impl Chart {
    pub fn render(&self, width: u32, height: u32) -> Canvas {
        let mut c = Canvas::new(width, height, WHITE);
        let (w, h) = (i64::from(width), i64::from(height));
        let left = 110;
        let right = w - 20;
        let top = 50;
        let legend_rows = self.series.len().div_ceil(3) as i64;
        let bottom = h - 70 - 18 * legend_rows;
        c.text(left, 14, &self.title, SCALE, BLACK);
        let all: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .collect();
        let (mut x0, mut x1, mut y0, mut y1) = all.iter().fold(
            (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ),
            |a, p| (a.0.min(p.0), a.1.max(p.0), a.2.min(p.1), a.3.max(p.1)),
        );
        for (v, _) in &self.reference_lines {
            y0 = y0.min(*v);
            y1 = y1.max(*v);
        }
        if self.y_from_zero {
            y0 = y0.min(0.0);
            y1 = y1.max(0.0);
        }
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if x1 - x0 < 1e-9 {
            x0 -= 0.5;
            x1 += 0.5;
        }
        if y1 - y0 < 1e-9 {
            y0 -= 0.5 * y0.abs().max(1e-3);
            y1 += 0.5 * y1.abs().max(1e-3);
        }
        let pad = 0.05 * (y1 - y0);
        y1 += pad;
        if !self.y_from_zero || y0 < 0.0 {
            y0 -= pad;
        }
        let px = |x: f64| left + ((x - x0) / (x1 - x0) * (right - left) as f64).round() as i64;
        let py = |y: f64| bottom - ((y - y0) / (y1 - y0) * (bottom - top) as f64).round() as i64;
        // grid and ticks
        let xt = nice_ticks(x0, x1, 8);
        let yt = nice_ticks(y0, y1, 6);
        let xs = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
        let ys = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
        for &t in &xt {
            let x = px(t);
            c.line(x, top, x, bottom, GREY);
            let label = tick_label(t, xs);
            c.text(
                x - Canvas::text_width(&label, SCALE) / 2,
                bottom + 8,
                &label,
                SCALE,
                BLACK,
            );
        }
        for &t in &yt {
            let y = py(t);
            c.line(left, y, right, y, GREY);
            let label = tick_label(t, ys);
            c.text(
                left - 8 - Canvas::text_width(&label, SCALE),
                y - 7,
                &label,
                SCALE,
                BLACK,
            );
        }
        c.rect(left, top, right, bottom, BLACK);
        let xl = &self.x_label;
        c.text(
            (left + right) / 2 - Canvas::text_width(xl, SCALE) / 2,
            bottom + 32,
            xl,
            SCALE,
            BLACK,
        );
        c.text_vertical(
            8,
            (top + bottom) / 2 + Canvas::text_width(&self.y_label, SCALE) / 2,
            &self.y_label,
            SCALE,
            BLACK,
        );
        for (v, label) in &self.reference_lines {
            let y = py(*v);
            let mut x = left;
            while x < right {
                c.line(x, y, (x + 8).min(right), y, DARK_GREY);
                x += 14;
            }
            c.text(
                right - Canvas::text_width(label, SCALE) - 4,
                y - 18,
                label,
                SCALE,
                DARK_GREY,
            );
        }
        for s in &self.series {
            match s.style {
                Style::Line => {
                    for w in s.points.windows(2) {
                        c.thick_line(px(w[0].0), py(w[0].1), px(w[1].0), py(w[1].1), s.color);
                    }
                    for p in &s.points {
                        c.dot(px(p.0), py(p.1), 2, s.color);
                    }
                }
                Style::Dots => {
                    for p in &s.points {
                        c.dot(px(p.0), py(p.1), 1, s.color);
                    }
                }
            }
        }
        // legend
        let col_w = (right - left) / 3;
        for (k, s) in self.series.iter().enumerate() {
            let lx = left + (k as i64 % 3) * col_w;
            let ly = bottom + 56 + (k as i64 / 3) * 18;
            c.fill_rect(lx, ly + 2, lx + 16, ly + 10, s.color);
            let max_chars = ((col_w - 30) / (6 * SCALE)).max(4) as usize;
            let name: String = s.name.chars().take(max_chars).collect();
            c.text(lx + 22, ly, &name, SCALE, BLACK);
        }
        c
    }
}

/// Colour classes of a swath separation image: `|dz|` within `green_m`, within `yellow_m`,
/// beyond, and grey for cells that are not smooth and open.
pub fn separation_colour(cell: &OverlapCell, green_m: f64, yellow_m: f64) -> Rgb {
    if !cell.smooth {
        return [185, 185, 185];
    }
    let a = cell.dz_m.abs();
    if a <= green_m {
        [40, 170, 60]
    } else if a <= yellow_m {
        [240, 200, 30]
    } else {
        [215, 40, 40]
    }
}

/// A swath separation image of a strip pair's cells, north up, with a legend.
pub fn swath_separation_image(
    title: &str,
    cells: &[OverlapCell],
    cell_m: f64,
    green_m: f64,
    yellow_m: f64,
) -> Canvas {
    let (mut e0, mut e1, mut n0, mut n1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for c in cells {
        e0 = e0.min(c.easting_m);
        e1 = e1.max(c.easting_m);
        n0 = n0.min(c.northing_m);
        n1 = n1.max(c.northing_m);
    }
    if !e0.is_finite() {
        (e0, e1, n0, n1) = (0.0, cell_m, 0.0, cell_m);
    }
    let cols = ((e1 - e0) / cell_m).round() as i64 + 1;
    let rows = ((n1 - n0) / cell_m).round() as i64 + 1;
    let map_px = 560i64;
    let px_per_cell = (map_px / cols.max(rows)).clamp(1, 40);
    let map_w = cols * px_per_cell;
    let map_h = rows * px_per_cell;
    let left = 20;
    let top = 50;
    let legend_h = 120;
    let width = (map_w + 2 * left).max(640);
    let height = top + map_h + legend_h;
    let mut c = Canvas::new(width as u32, height as u32, WHITE);
    c.text(left, 14, title, SCALE, BLACK);
    for cell in cells {
        let i = ((cell.easting_m - e0) / cell_m).round() as i64;
        let j = ((n1 - cell.northing_m) / cell_m).round() as i64;
        let colour = separation_colour(cell, green_m, yellow_m);
        c.fill_rect(
            left + i * px_per_cell,
            top + j * px_per_cell,
            left + (i + 1) * px_per_cell - 1,
            top + (j + 1) * px_per_cell - 1,
            colour,
        );
    }
    c.rect(left - 1, top - 1, left + map_w, top + map_h, BLACK);
    let ly = top + map_h + 14;
    let entries = [
        (
            [40u8, 170, 60],
            format!("|dz| <= {:.0} cm", green_m * 100.0),
        ),
        (
            [240, 200, 30],
            format!("{:.0} to {:.0} cm", green_m * 100.0, yellow_m * 100.0),
        ),
        ([215, 40, 40], format!("> {:.0} cm", yellow_m * 100.0)),
        ([185, 185, 185], "not smooth/open".to_string()),
    ];
    for (k, (colour, label)) in entries.iter().enumerate() {
        let x = left + (k as i64 % 2) * 300;
        let y = ly + (k as i64 / 2) * 24;
        c.fill_rect(x, y, x + 18, y + 14, *colour);
        c.text(x + 26, y, label, SCALE, BLACK);
    }
    let scale_label = format!(
        "cell {cell_m:.1} m, {:.0} m x {:.0} m, north up",
        (cols as f64) * cell_m,
        (rows as f64) * cell_m
    );
    c.text(left, ly + 56, &scale_label, SCALE, BLACK);
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(
            nice_ticks(0.0, 10.0, 5),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        let t = nice_ticks(-0.013, 0.021, 6);
        assert!(
            t.iter()
                .all(|v| (*v * 1000.0 - (*v * 1000.0).round()).abs() < 1e-6)
        );
        assert_eq!(tick_label(0.025, 0.005), "0.025");
        assert_eq!(tick_label(20.0, 5.0), "20");
    }

    #[test]
    fn a_chart_and_an_image_render_without_data_too() {
        let chart = Chart {
            title: "t".into(),
            ..Chart::default()
        };
        let c = chart.render(400, 300);
        assert_eq!(c.rgb.len(), 400 * 300 * 3);
        let img = swath_separation_image("p", &[], 1.0, 0.08, 0.16);
        assert!(img.width >= 640);
    }
}
