//! Line charts and scatter plots with interval bars, drawn by plotters in the embedded
//! typeface ([`crate::font`]) from one description into a PNG (anti-aliased raster) and an SVG
//! (vector text an editor or a paper takes). Studies use them for sample-efficiency curves,
//! loss-weight comparisons, gradient-interference and learning curves, and the diagnostics'
//! scatter plots.

use crate::canvas::Canvas;
use crate::font::{FAMILY, text_width};
use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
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
    /// How the points are drawn.
    pub style: Style,
}

/// How a series' points are drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Style {
    /// A line through markers (with interval bars): a curve over categories.
    #[default]
    LineAndMarkers,
    /// Markers only, no line between them and no horizontal dodge: a scatter plot's group,
    /// whose x is data, not a category.
    Markers,
    /// A line without markers: a fit drawn over a scatter plot.
    Line,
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

/// Width of the chart part (axes, labels, plot); the legend to its right grows with the
/// longest label.
const CHART_W: usize = 600;
const HEIGHT: usize = 480;
const MIN_LEGEND: usize = 200;
/// Text sizes in lines of [`crate::font::LINE_HEIGHT`] pixels (plotters takes pixels).
const TITLE_PX: u32 = 20;
const LABEL_PX: u32 = 16;
const TICK_PX: u32 = 14;
/// Legend text size in font lines (16 px).
const LEGEND_SIZE: usize = 2;
const LEGEND_SWATCH: usize = 26;
const LEGEND_ROW: i32 = 24;

/// An axis from `lo` to `hi` whose ticks (grid lines and labels) are exactly `ticks`: the
/// demonstration counts of a sample-efficiency curve, not plotters' own round numbers.
#[derive(Clone)]
struct Ticked {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
}

impl plotters::coord::ranged1d::Ranged for Ticked {
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let f = (v - self.lo) / (self.hi - self.lo);
        limit.0 + (f * (limit.1 - limit.0) as f64).round() as i32
    }

    fn key_points<H: plotters::coord::ranged1d::KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.max_num_points() == 0 {
            return Vec::new();
        }
        self.ticks.clone()
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

/// The axes' ranges and the x ticks.
struct Layout {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    x_ticks: Vec<f64>,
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

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// A plotters error with the backend's error inside, as anyhow's.
fn drawing<E: std::error::Error + Send + Sync + 'static>(
    e: DrawingAreaErrorKind<E>,
) -> anyhow::Error {
    anyhow!("drawing a chart: {e}")
}

impl Chart {
    /// Canvas width: the chart plus a legend wide enough for every label.
    fn width(&self) -> usize {
        let longest = self
            .series
            .iter()
            .map(|s| text_width(&s.label, LEGEND_SIZE))
            .max()
            .unwrap_or(0);
        CHART_W + MIN_LEGEND.max(longest + LEGEND_SWATCH + 40)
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
        if x1 - x0 < 1e-12 {
            (x0, x1) = (x0 - 1.0, x1 + 1.0);
        }
        if y1 - y0 < 1e-12 {
            (y0, y1) = (y0 - 0.5, y1 + 0.5);
        }
        // The data's own range gets a margin too, so that its extremes are not on the frame.
        let y_pad = (y1 - y0) * 0.05;
        (y0, y1) = self.y_range.unwrap_or((y0 - y_pad, y1 + y_pad));
        // A margin so that end points and their bars are not drawn on the frame.
        let pad = (x1 - x0) * 0.05;
        let x_ticks = self.x_ticks.clone().unwrap_or_else(|| nice_ticks(x0, x1));
        Layout {
            x0: x0 - pad,
            x1: x1 + pad,
            y0,
            y1,
            x_ticks,
        }
    }

    /// Horizontal offset (pixels) of series `i`, so that equal values and their interval
    /// bars stay visible side by side.
    fn dodge(&self, i: usize) -> f64 {
        const STEP: f64 = 4.0;
        if self.series.iter().any(|s| s.style != Style::LineAndMarkers) {
            return 0.0;
        }
        (i as f64 - (self.series.len() as f64 - 1.0) / 2.0) * STEP
    }

    fn color(i: usize) -> RGBColor {
        rgb(PALETTE[i % PALETTE.len()])
    }

    /// Draw the chart on `root` (any plotters backend).
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        crate::font::register();
        root.fill(&WHITE).map_err(drawing)?;
        let (area, legend) = root.split_horizontally(CHART_W as i32);
        let l = self.layout();
        let y_ticks = nice_ticks(l.y0, l.y1);
        let mut chart = ChartBuilder::on(&area)
            .caption(&self.title, (FAMILY, TITLE_PX))
            .margin(14)
            .x_label_area_size(48)
            .y_label_area_size(68)
            .build_cartesian_2d(
                Ticked {
                    lo: l.x0,
                    hi: l.x1,
                    ticks: l.x_ticks.clone(),
                },
                Ticked {
                    lo: l.y0,
                    hi: l.y1,
                    ticks: y_ticks,
                },
            )
            .map_err(drawing)?;
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .x_label_formatter(&|v| tick_label(*v))
            .y_label_formatter(&|v| tick_label(*v))
            .label_style((FAMILY, TICK_PX))
            .axis_desc_style((FAMILY, LABEL_PX))
            .bold_line_style(RGBColor(224, 224, 224))
            .light_line_style(TRANSPARENT)
            .draw()
            .map_err(drawing)?;
        // Pixels to data units on x, for the dodge.
        let plot_px = chart.plotting_area().dim_in_pixel().0.max(1) as f64;
        let per_px = (l.x1 - l.x0) / plot_px;
        for (i, series) in self.series.iter().enumerate() {
            let color = Self::color(i);
            let dx = self.dodge(i) * per_px;
            let pts: Vec<&Point> = series
                .points
                .iter()
                .filter(|p| p.x.is_finite() && p.y.is_finite())
                .collect();
            if series.style != Style::Markers {
                let line = pts.iter().map(|p| (p.x + dx, p.y));
                chart
                    .draw_series(LineSeries::new(line, color.stroke_width(2)))
                    .map_err(drawing)?;
            }
            let bars = pts.iter().filter_map(|p| {
                let (lo, hi) = p.interval?;
                Some(ErrorBar::new_vertical(
                    p.x + dx,
                    lo,
                    p.y,
                    hi,
                    color.stroke_width(2),
                    9,
                ))
            });
            chart.draw_series(bars).map_err(drawing)?;
            if series.style != Style::Line {
                let marks = pts
                    .iter()
                    .map(|p| Circle::new((p.x + dx, p.y), 4, color.filled()));
                chart.draw_series(marks).map_err(drawing)?;
            }
        }
        self.draw_legend(&legend)
    }

    /// One row per series: a swatch in its colour, then its label.
    fn draw_legend<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let px = (LEGEND_SIZE * crate::font::LINE_HEIGHT) as i32;
        let style = TextStyle::from((FAMILY, px)).color(&BLACK);
        for (i, series) in self.series.iter().enumerate() {
            let y = 60 + LEGEND_ROW * i as i32;
            let color = Self::color(i);
            let (a, b) = ((4, y + px / 2), (4 + LEGEND_SWATCH as i32, y + px / 2));
            if series.style == Style::Markers {
                area.draw(&Circle::new(((a.0 + b.0) / 2, a.1), 5, color.filled()))
            } else {
                area.draw(&PathElement::new(vec![a, b], color.stroke_width(3)))
            }
            .map_err(drawing)?;
            area.draw(&Text::new(
                series.label.clone(),
                (LEGEND_SWATCH as i32 + 12, y),
                style.clone(),
            ))
            .map_err(drawing)?;
        }
        Ok(())
    }

    /// The chart as an SVG document.
    pub fn svg(&self) -> Result<String> {
        let mut text = String::new();
        {
            let size = (self.width() as u32, HEIGHT as u32);
            let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(drawing)?;
        }
        Ok(text)
    }

    /// The chart as an RGB raster.
    pub fn canvas(&self) -> Result<Canvas> {
        let (w, h) = (self.width(), HEIGHT);
        let mut data = vec![255u8; w * h * 3];
        {
            let root =
                BitMapBackend::with_buffer(&mut data, (w as u32, h as u32)).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(drawing)?;
        }
        Ok(Canvas {
            width: w,
            height: h,
            data,
        })
    }

    /// Write `stem.png` and `stem.svg`.
    pub fn write(&self, stem: &Path) -> Result<()> {
        crate::png_io::write_png(&stem.with_extension("png"), &self.canvas()?)?;
        let svg = stem.with_extension("svg");
        let tmp = svg.with_extension(format!("svg.tmp{}", std::process::id()));
        std::fs::write(&tmp, self.svg()?)?;
        std::fs::rename(&tmp, &svg)?;
        Ok(())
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
    fn svg_holds_labels_ticks_markers_and_escaped_text() {
        let s = chart().svg().unwrap();
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
        for text in [
            "success vs demos",
            "demonstrations",
            "success rate",
            "Baseline",
            "+ Mask &lt;w=0.5&gt;",
        ] {
            assert!(s.contains(text), "no {text:?} in the SVG");
        }
        // The x ticks are the demonstration counts, exactly.
        let tick = |t: &str| s.contains(&format!(">\n{t}\n</text>"));
        assert!(tick("25") && tick("50") && tick("100") && !tick("75"));
        // Three filled markers (the error bars mark their centres with outlines).
        let filled = s
            .lines()
            .filter(|l| l.starts_with("<circle") && l.contains(r#"stroke="none""#))
            .count();
        assert_eq!(filled, 3);
    }

    #[test]
    fn png_is_anti_aliased_and_draws_in_the_palette() {
        let c = chart().canvas().unwrap();
        assert_eq!((c.width, c.height), (chart().width(), HEIGHT));
        let colors: std::collections::BTreeSet<[u8; 3]> =
            c.data.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
        assert!(colors.contains(&PALETTE[1]), "the second series' colour");
        assert!(
            colors.len() > 50,
            "text and lines blend: {} colours",
            colors.len()
        );
    }

    #[test]
    fn the_legend_grows_to_fit_long_labels() {
        let mut ch = chart();
        assert_eq!(ch.width(), CHART_W + MIN_LEGEND);
        ch.series[0].label = "+ Optical Flow Estimation (w = 0.5), the long one".into();
        assert!(ch.width() >= CHART_W + text_width(&ch.series[0].label, LEGEND_SIZE));
        assert!(
            ch.svg()
                .unwrap()
                .contains(&format!("width=\"{}\"", ch.width()))
        );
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
