//! Line charts with interval bars, drawn twice from one layout: as an SVG document (text a
//! browser or an editor opens) and as a [`Canvas`] for PNG. Studies use them for
//! sample-efficiency curves, loss-weight comparisons and gradient-interference curves.

use crate::canvas::Canvas;
use crate::font::{GLYPH_HEIGHT, text_width};
use anyhow::Result;
use std::fmt::Write as _;
use std::path::Path;

/// One point of a series, with an optional interval drawn as a vertical bar.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    /// Position on the x axis.
    pub x: f64,
    /// Value.
    pub y: f64,
    /// Interval (low, high) around `y`, if any.
    pub interval: Option<(f64, f64)>,
}

/// A named line, or a named set of markers (a scatter plot's group).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points in drawing order.
    pub points: Vec<Point>,
    /// Markers only, no line between them (and no horizontal dodge: a scatter plot's x is
    /// data, not a category).
    pub markers_only: bool,
}

/// A line chart.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Chart {
    /// Title above the plot.
    pub title: String,
    /// x axis label.
    pub x_label: String,
    /// y axis label.
    pub y_label: String,
    /// Lines, coloured in order.
    pub series: Vec<Series>,
    /// Fixed y range; the data's (with intervals) when absent.
    pub y_range: Option<(f64, f64)>,
    /// Ticks on the x axis at exactly these values (e.g. the demonstration counts); evenly
    /// spaced "nice" ticks when absent.
    pub x_ticks: Option<Vec<f64>>,
}

/// Distinct colours (Okabe-Ito, readable by colour-blind readers), then repeated.
const PALETTE: [[u8; 3]; 8] = [
    [0, 0, 0],
    [230, 159, 0],
    [86, 180, 233],
    [0, 158, 115],
    [204, 121, 167],
    [0, 114, 178],
    [213, 94, 0],
    [240, 228, 66],
];

/// Width of the plot area (the legend to its right grows with the longest label).
const PLOT_W: usize = 490;
const HEIGHT: usize = 480;
const LEFT: usize = 80;
const TOP: usize = 60;
const BOTTOM: usize = 56;
const MIN_LEGEND: usize = 230;
const SCALE: usize = 2;

/// Where things go: the plot rectangle and the data-to-pixel maps.
struct Layout {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    x_ticks: Vec<f64>,
    y_ticks: Vec<f64>,
}

impl Layout {
    fn plot_w() -> f64 {
        PLOT_W as f64
    }
    fn plot_h() -> f64 {
        (HEIGHT - TOP - BOTTOM) as f64
    }
    fn px(&self, x: f64) -> f64 {
        LEFT as f64 + (x - self.x0) / (self.x1 - self.x0) * Self::plot_w()
    }
    fn py(&self, y: f64) -> f64 {
        TOP as f64 + (self.y1 - y) / (self.y1 - self.y0) * Self::plot_h()
    }
}

/// About five round-numbered ticks covering [lo, hi].
fn nice_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 {
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    out
}

fn tick_label(v: f64) -> String {
    if v == v.round() && v.abs() < 1e6 {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

impl Chart {
    /// Canvas width: the plot plus a legend wide enough for every label.
    fn width(&self) -> usize {
        let longest = self
            .series
            .iter()
            .map(|s| text_width(&s.label, SCALE))
            .max()
            .unwrap_or(0);
        LEFT + PLOT_W + MIN_LEGEND.max(longest + 60)
    }

    fn layout(&self) -> Layout {
        let pts = self.series.iter().flat_map(|s| s.points.iter());
        let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
        let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in pts.filter(|p| p.x.is_finite() && p.y.is_finite()) {
            x0 = x0.min(p.x);
            x1 = x1.max(p.x);
            let (lo, hi) = p.interval.unwrap_or((p.y, p.y));
            y0 = y0.min(lo.min(p.y));
            y1 = y1.max(hi.max(p.y));
        }
        if let Some(t) = &self.x_ticks {
            for &v in t {
                x0 = x0.min(v);
                x1 = x1.max(v);
            }
        }
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if let Some((a, b)) = self.y_range {
            (y0, y1) = (a, b);
        }
        if x1 - x0 < 1e-12 {
            (x0, x1) = (x0 - 1.0, x1 + 1.0);
        }
        if y1 - y0 < 1e-12 {
            (y0, y1) = (y0 - 0.5, y1 + 0.5);
        }
        // A margin so that end points and their bars are not drawn on the frame.
        let pad = (x1 - x0) * 0.05;
        let y_ticks = nice_ticks(y0, y1);
        let x_ticks = self.x_ticks.clone().unwrap_or_else(|| nice_ticks(x0, x1));
        Layout {
            x0: x0 - pad,
            x1: x1 + pad,
            y0,
            y1,
            x_ticks,
            y_ticks,
        }
    }

    /// Horizontal offset (pixels) of series `i`, so that equal values and their interval
    /// bars stay visible side by side.
    fn dodge(&self, i: usize) -> f64 {
        const STEP: f64 = 4.0;
        if self.series.iter().any(|s| s.markers_only) {
            return 0.0;
        }
        (i as f64 - (self.series.len() as f64 - 1.0) / 2.0) * STEP
    }

    fn color(i: usize) -> [u8; 3] {
        PALETTE[i % PALETTE.len()]
    }

    /// The chart as an SVG document.
    pub fn svg(&self) -> String {
        let l = self.layout();
        let mut s = String::new();
        let esc = |t: &str| {
            t.replace('&', "&amp;")
                .replace('<', "&lt;")
                .replace('>', "&gt;")
        };
        let rgb = |c: [u8; 3]| format!("rgb({},{},{})", c[0], c[1], c[2]);
        let width = self.width();
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{HEIGHT}" viewBox="0 0 {width} {HEIGHT}" font-family="sans-serif" font-size="13">"#
        );
        let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
        let _ = writeln!(
            s,
            r#"<text x="{}" y="26" font-size="16" text-anchor="middle">{}</text>"#,
            LEFT as f64 + Layout::plot_w() / 2.0,
            esc(&self.title)
        );
        let (top, bottom) = (TOP as f64, TOP as f64 + Layout::plot_h());
        let (left, right) = (LEFT as f64, LEFT as f64 + Layout::plot_w());
        for &t in &l.y_ticks {
            let y = l.py(t);
            let _ = writeln!(
                s,
                r##"<line x1="{left}" y1="{y:.1}" x2="{right}" y2="{y:.1}" stroke="#e0e0e0"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                left - 6.0,
                y + 4.0,
                tick_label(t)
            );
        }
        for &t in &l.x_ticks {
            let x = l.px(t);
            let _ = writeln!(
                s,
                r##"<line x1="{x:.1}" y1="{bottom}" x2="{x:.1}" y2="{:.1}" stroke="black"/><text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
                bottom + 5.0,
                bottom + 20.0,
                tick_label(t)
            );
        }
        let _ = writeln!(
            s,
            r#"<rect x="{left}" y="{top}" width="{}" height="{}" fill="none" stroke="black"/>"#,
            Layout::plot_w(),
            Layout::plot_h()
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            left + Layout::plot_w() / 2.0,
            HEIGHT - 12,
            esc(&self.x_label)
        );
        let _ = writeln!(
            s,
            r#"<text x="18" y="{:.1}" text-anchor="middle" transform="rotate(-90 18 {:.1})">{}</text>"#,
            top + Layout::plot_h() / 2.0,
            top + Layout::plot_h() / 2.0,
            esc(&self.y_label)
        );
        for (i, series) in self.series.iter().enumerate() {
            let c = rgb(Self::color(i));
            let pts: Vec<String> = series
                .points
                .iter()
                .map(|p| format!("{:.1},{:.1}", l.px(p.x) + self.dodge(i), l.py(p.y)))
                .collect();
            if !series.markers_only {
                let _ = writeln!(
                    s,
                    r#"<polyline points="{}" fill="none" stroke="{c}" stroke-width="2"/>"#,
                    pts.join(" ")
                );
            }
            for p in &series.points {
                let (x, y) = (l.px(p.x) + self.dodge(i), l.py(p.y));
                if let Some((lo, hi)) = p.interval {
                    let (a, b) = (l.py(lo), l.py(hi));
                    let _ = writeln!(
                        s,
                        r#"<path d="M{x:.1},{a:.1}V{b:.1}M{:.1},{a:.1}h8M{:.1},{b:.1}h8" stroke="{c}" fill="none"/>"#,
                        x - 4.0,
                        x - 4.0
                    );
                }
                let _ = writeln!(s, r#"<circle cx="{x:.1}" cy="{y:.1}" r="3.5" fill="{c}"/>"#);
            }
            let ly = top + 10.0 + 22.0 * i as f64;
            let _ = writeln!(
                s,
                r#"<line x1="{:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="{c}" stroke-width="3"/><text x="{:.1}" y="{:.1}">{}</text>"#,
                right + 14.0,
                right + 38.0,
                right + 44.0,
                ly + 4.0,
                esc(&series.label)
            );
        }
        s.push_str("</svg>\n");
        s
    }

    /// The chart drawn on a canvas (built-in bitmap font).
    pub fn canvas(&self) -> Canvas {
        let l = self.layout();
        let mut c = Canvas::new(self.width(), HEIGHT, [255, 255, 255]);
        let black = [0, 0, 0];
        let grey = [224, 224, 224];
        let (top, bottom) = (TOP as f64, TOP as f64 + Layout::plot_h());
        let (left, right) = (LEFT as f64, LEFT as f64 + Layout::plot_w());
        let th = GLYPH_HEIGHT * SCALE;
        let title_x = (LEFT as f64 + Layout::plot_w() / 2.0) as usize;
        c.text(
            title_x.saturating_sub(text_width(&self.title, SCALE) / 2),
            10,
            &self.title,
            black,
            SCALE,
        );
        for &t in &l.y_ticks {
            let y = l.py(t);
            line(&mut c, (left, y), (right, y), grey, 1);
            let label = tick_label(t);
            let w = text_width(&label, SCALE);
            c.text(
                LEFT.saturating_sub(w + 8),
                (y as usize).saturating_sub(th / 2),
                &label,
                black,
                SCALE,
            );
        }
        for &t in &l.x_ticks {
            let x = l.px(t);
            line(&mut c, (x, bottom), (x, bottom + 5.0), black, 1);
            let label = tick_label(t);
            let w = text_width(&label, SCALE);
            c.text(
                (x as usize).saturating_sub(w / 2),
                bottom as usize + 9,
                &label,
                black,
                SCALE,
            );
        }
        for (a, b) in [
            ((left, top), (right, top)),
            ((right, top), (right, bottom)),
            ((right, bottom), (left, bottom)),
            ((left, bottom), (left, top)),
        ] {
            line(&mut c, a, b, black, 1);
        }
        let xl = text_width(&self.x_label, SCALE);
        c.text(
            (left + Layout::plot_w() / 2.0) as usize - (xl / 2).min(LEFT),
            HEIGHT - th - 6,
            &self.x_label,
            black,
            SCALE,
        );
        // The y label reads horizontally above the axis (the bitmap font does not rotate).
        c.text(8, TOP - th - 6, &self.y_label, black, SCALE);
        for (i, series) in self.series.iter().enumerate() {
            let col = Self::color(i);
            let pts: Vec<(f64, f64)> = series
                .points
                .iter()
                .map(|p| (l.px(p.x) + self.dodge(i), l.py(p.y)))
                .collect();
            if !series.markers_only {
                for w in pts.windows(2) {
                    line(&mut c, w[0], w[1], col, 2);
                }
            }
            for (p, &(x, y)) in series.points.iter().zip(&pts) {
                if let Some((lo, hi)) = p.interval {
                    let (a, b) = (l.py(lo), l.py(hi));
                    line(&mut c, (x, a), (x, b), col, 1);
                    line(&mut c, (x - 4.0, a), (x + 4.0, a), col, 1);
                    line(&mut c, (x - 4.0, b), (x + 4.0, b), col, 1);
                }
                let (xi, yi) = (x.round() as usize, y.round() as usize);
                c.fill_rect(xi.saturating_sub(3), yi.saturating_sub(3), 7, 7, col);
            }
            let ly = TOP + 10 + 22 * i;
            line(
                &mut c,
                (right + 14.0, ly as f64),
                (right + 38.0, ly as f64),
                col,
                3,
            );
            c.text(
                right as usize + 44,
                ly.saturating_sub(th / 2),
                &series.label,
                black,
                SCALE,
            );
        }
        c
    }

    /// Write `stem.png` and `stem.svg`.
    pub fn write(&self, stem: &Path) -> Result<()> {
        crate::png_io::write_png(&stem.with_extension("png"), &self.canvas())?;
        let svg = stem.with_extension("svg");
        let tmp = svg.with_extension(format!("svg.tmp{}", std::process::id()));
        std::fs::write(&tmp, self.svg())?;
        std::fs::rename(&tmp, &svg)?;
        Ok(())
    }
}

/// A straight line `width` pixels thick (square brush stepped along the longer axis).
fn line(c: &mut Canvas, a: (f64, f64), b: (f64, f64), color: [u8; 3], width: usize) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let n = dx.abs().max(dy.abs()).ceil().max(1.0) as usize;
    let half = (width as isize - 1) / 2;
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (
            (a.0 + dx * t).round() as isize,
            (a.1 + dy * t).round() as isize,
        );
        for oy in -half..width as isize - half {
            for ox in -half..width as isize - half {
                c.set_pixel(x + ox, y + oy, color);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart() -> Chart {
        Chart {
            title: "success vs demos".into(),
            x_label: "demonstrations".into(),
            y_label: "success rate".into(),
            series: vec![
                Series {
                    label: "Baseline".into(),
                    points: vec![
                        Point {
                            x: 25.0,
                            y: 0.2,
                            interval: Some((0.1, 0.3)),
                        },
                        Point {
                            x: 100.0,
                            y: 0.8,
                            interval: Some((0.7, 0.9)),
                        },
                    ],
                    ..Default::default()
                },
                Series {
                    label: "+ Mask <w=0.5>".into(),
                    points: vec![Point {
                        x: 25.0,
                        y: 0.4,
                        interval: None,
                    }],
                    ..Default::default()
                },
            ],
            y_range: Some((0.0, 1.0)),
            x_ticks: Some(vec![25.0, 50.0, 100.0]),
        }
    }

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(
            nice_ticks(0.0, 1.0),
            vec![0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]
        );
        let t = nice_ticks(-0.3, 0.9);
        assert!(
            t[0] >= -0.3 && *t.last().unwrap() <= 0.9 + 1e-9 && t.len() >= 4,
            "{t:?}"
        );
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(tick_label(50.0), "50");
    }

    #[test]
    fn svg_holds_every_series_point_and_escaped_label() {
        let s = chart().svg();
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
        assert_eq!(s.matches("<polyline").count(), 2);
        assert_eq!(s.matches("<circle").count(), 3);
        assert!(s.contains("+ Mask &lt;w=0.5&gt;"));
        // Two interval bars.
        assert_eq!(s.matches("<path").count(), 2);
    }

    #[test]
    fn canvas_draws_points_where_the_layout_puts_them() {
        let ch = chart();
        let c = ch.canvas();
        let l = ch.layout();
        let at = |x: f64, y: f64, i: usize| {
            let px = (l.px(x) + ch.dodge(i)).round() as usize;
            c.pixel(px, l.py(y).round() as usize)
        };
        assert_eq!(at(100.0, 0.8, 0), Some(PALETTE[0]));
        assert_eq!(at(25.0, 0.4, 1), Some(PALETTE[1]));
        assert_eq!(ch.dodge(0), -ch.dodge(1));
        // Far from any line, in the plot: background or grid only.
        let p = c.pixel(l.px(60.0) as usize, l.py(0.05) as usize).unwrap();
        assert!(p == [255, 255, 255] || p == [224, 224, 224], "{p:?}");
    }

    #[test]
    fn the_legend_grows_to_fit_long_labels() {
        let mut ch = chart();
        assert_eq!(ch.canvas().width, LEFT + PLOT_W + MIN_LEGEND);
        ch.series[0].label = "+ Optical Flow Estimation (w = 0.5)".into();
        let c = ch.canvas();
        assert!(c.width >= LEFT + PLOT_W + text_width(&ch.series[0].label, SCALE) + 44);
        assert!(ch.svg().contains(&format!("width=\"{}\"", c.width)));
    }

    #[test]
    fn write_produces_png_and_svg() {
        let dir = tempfile::tempdir().unwrap();
        chart().write(&dir.path().join("curve")).unwrap();
        let png = std::fs::read(dir.path().join("curve.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let svg = std::fs::read_to_string(dir.path().join("curve.svg")).unwrap();
        assert!(svg.contains("success vs demos"));
    }
}
