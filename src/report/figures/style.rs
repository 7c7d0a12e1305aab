//! Shared look of the figures (presentation only): the font, colours, the log-scale axis (drawn as a
//! linear axis of log10 values with 10ⁿ tick labels, so every tick is a decade and
//! non-positive values can be clamped explicitly), and a legend drawn in its own strip
//! below the chart so that it never hides data.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::register_font;

use crate::error::{Error, Result};

/// Where the figures' font is read from unless `KLGUARD_FONT` names another file.
pub const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";
/// The Debian/Ubuntu package that installs [`DEFAULT_FONT`].
pub const FONT_PACKAGE: &str = "fonts-dejavu-core";

/// Errors inside drawing code: plotters' errors as text, given a path by the caller.
pub(crate) type DResult<T> = std::result::Result<T, String>;

/// Turn any displayable error into the drawing-code error.
pub(crate) trait Ctx<T> {
    fn ctx(self) -> DResult<T>;
}

impl<T, E: std::fmt::Display> Ctx<T> for std::result::Result<T, E> {
    fn ctx(self) -> DResult<T> {
        self.map_err(|e| e.to_string())
    }
}

/// Fonts already registered, by path. plotters' ab_glyph backend keeps fonts as
/// `&'static [u8]`, so each file is read and leaked once per process, not per figure.
static FONTS: Mutex<Option<HashMap<PathBuf, &'static [u8]>>> = Mutex::new(None);

/// The family name the font is registered under. It doubles as the CSS font list the
/// SVG files carry, so a viewer uses DejaVu Sans when it has it (the metrics the
/// layout was computed with) and its own sans-serif otherwise.
pub(crate) const FAMILY: &str = "DejaVu Sans, sans-serif";

/// Read the TrueType font at `path` and register it as `FAMILY`.
/// A missing or unreadable file is an error naming the path and the package.
pub fn load_font(path: &Path) -> Result<()> {
    let mut guard = FONTS.lock().unwrap_or_else(|p| p.into_inner());
    let map = guard.get_or_insert_with(HashMap::new);
    let bytes: &'static [u8] = match map.get(path) {
        Some(b) => b,
        None => {
            let data = std::fs::read(path).map_err(|e| {
                Error::input(
                    format!("figure font {}", path.display()),
                    format!(
                        "cannot read it ({e}); install the package {FONT_PACKAGE} \
                         (apt-get install {FONT_PACKAGE}) or set KLGUARD_FONT to a .ttf file"
                    ),
                )
            })?;
            let leaked: &'static [u8] = Box::leak(data.into_boxed_slice());
            map.insert(path.to_path_buf(), leaked);
            leaked
        }
    };
    register_font(FAMILY, FontStyle::Normal, bytes).map_err(|_| {
        Error::input(
            format!("figure font {}", path.display()),
            format!("is not a TrueType/OpenType font (expected DejaVu Sans from {FONT_PACKAGE})"),
        )
    })
}

/// A text style of the registered font.
pub(crate) fn font(size: u32) -> TextStyle<'static> {
    FontDesc::new(FontFamily::Name(FAMILY), size as f64, FontStyle::Normal).into()
}

/// Text sizes (pixels) chosen to read at 800 px figure width.
pub(crate) const TITLE: u32 = 20;
pub(crate) const AXIS_DESC: u32 = 17;
pub(crate) const TICK: u32 = 15;
pub(crate) const LEGEND: u32 = 15;
pub(crate) const NOTE: u32 = 13;

pub(crate) const INK: RGBColor = RGBColor(0, 0, 0);
pub(crate) const GREY: RGBColor = RGBColor(120, 120, 120);
/// Okabe–Ito colours (distinguishable with colour-vision deficiency).
pub(crate) const VERMILLION: RGBColor = RGBColor(213, 94, 0);
pub(crate) const BLUE: RGBColor = RGBColor(0, 114, 178);
pub(crate) const SKY: RGBColor = RGBColor(86, 180, 233);
pub(crate) const PURPLE: RGBColor = RGBColor(204, 121, 167);
pub(crate) const ORANGE: RGBColor = RGBColor(230, 159, 0);

/// The i-th of n colours of a viridis-like ramp (dark violet to green; the pale
/// yellow end is left out because it vanishes on white).
pub(crate) fn ramp(i: usize, n: usize) -> RGBColor {
    const ANCHORS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (180.0, 222.0, 44.0),
    ];
    let s = if n <= 1 {
        0.0
    } else {
        0.85 * i as f64 / (n - 1) as f64
    };
    let x = s * (ANCHORS.len() - 1) as f64;
    let j = (x.floor() as usize).min(ANCHORS.len() - 2);
    let f = x - j as f64;
    let (a, b) = (ANCHORS[j], ANCHORS[j + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn superscript(n: i64) -> String {
    const DIGITS: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let mut s = String::new();
    if n < 0 {
        s.push('⁻');
    }
    for c in n.unsigned_abs().to_string().chars() {
        s.push(DIGITS[c.to_digit(10).unwrap_or(0) as usize]);
    }
    s
}

/// Tick label of a log10 value: 10ⁿ at decades, a plain number elsewhere.
pub(crate) fn pow10_label(e: f64) -> String {
    let r = e.round();
    if (e - r).abs() < 1e-6 {
        format!("10{}", superscript(r as i64))
    } else {
        let v = 10f64.powf(e);
        format!("{v:.1e}")
    }
}

/// A number for titles and notes: 5e-6 as 5×10⁻⁶, 0.01 as 0.01.
pub(crate) fn pretty_num(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let e = v.abs().log10().floor();
    if (-2.0..4.0).contains(&e) {
        let s = format!("{v:.3}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        return s.to_string();
    }
    let m = v / 10f64.powf(e);
    let m = format!("{m:.2}");
    let m = m.trim_end_matches('0').trim_end_matches('.');
    if m == "1" {
        format!("10{}", superscript(e as i64))
    } else {
        format!("{m}×10{}", superscript(e as i64))
    }
}

/// A log-scale y axis as a range of exponents [lo, hi], with values below 10^lo
/// drawn at 10^lo (clamped, and the figure says so).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LogAxis {
    pub lo: f64,
    pub hi: f64,
}

impl LogAxis {
    /// An axis covering the positive finite `values`: integer decades, at least
    /// `min_span` decades, at most `max_span` below the top (lower values clamp).
    /// `top` caps the upper end (e.g. 0 for probabilities), `pad` adds headroom above
    /// the cap so a line at the cap is not hidden by the frame.
    pub fn fit(
        values: impl IntoIterator<Item = f64>,
        min_span: f64,
        max_span: f64,
        top: Option<f64>,
    ) -> Self {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values {
            if v > 0.0 && v.is_finite() {
                let e = v.log10();
                lo = lo.min(e);
                hi = hi.max(e);
            }
        }
        if !lo.is_finite() {
            // Nothing positive: a nominal axis, everything sits on the floor.
            lo = -3.0;
            hi = 0.0;
        }
        // A little headroom so the largest value is not drawn on the frame.
        let mut hi = (hi + 0.05).ceil();
        if let Some(t) = top {
            hi = hi.min(t);
        }
        let mut lo = lo.floor().max(hi - max_span);
        if hi - lo < min_span {
            lo = hi - min_span;
        }
        if lo >= hi {
            lo = hi - 1.0;
        }
        LogAxis { lo, hi }
    }

    /// log10 of v, clamped into the axis; non-positive values go to the floor.
    pub fn y(&self, v: f64) -> f64 {
        if v > 0.0 && v.is_finite() {
            v.log10().clamp(self.lo, self.hi)
        } else if v == f64::INFINITY {
            self.hi
        } else {
            self.lo
        }
    }

    /// Number of tick labels that lands them on whole decades (every second decade
    /// past twelve).
    pub fn labels(&self) -> usize {
        let span = (self.hi - self.lo).round().max(1.0) as usize;
        if span <= 12 {
            span + 1
        } else {
            span / 2 + 1
        }
    }

    /// Whether the clamp touches any of `values` (then the figure must say so).
    pub fn clamps(&self, values: impl IntoIterator<Item = f64>) -> bool {
        values
            .into_iter()
            .any(|v| v <= 0.0 || v.is_nan() || (v.is_finite() && v.log10() < self.lo))
    }
}

/// What a legend entry shows next to its label.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Mark {
    Line(RGBColor, u32),
    Dashed(RGBColor, u32),
    Dotted(RGBColor),
    Dots(RGBColor),
    Triangle(RGBColor),
    Disc(RGBColor),
    /// A translucent band (a confidence band).
    Band(RGBColor),
}

pub(crate) struct Entry {
    pub mark: Mark,
    pub label: String,
}

pub(crate) fn entry(mark: Mark, label: impl Into<String>) -> Entry {
    Entry {
        mark,
        label: label.into(),
    }
}

const ROW: i32 = 21;
const SWATCH: i32 = 34;

fn legend_layout<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[Entry],
) -> (usize, i32) {
    let w = area.dim_in_pixel().0 as i32;
    let text_w = entries
        .iter()
        .map(|e| {
            area.estimate_text_size(&e.label, &font(LEGEND))
                .map(|(x, _)| x as i32)
                .unwrap_or(8 * e.label.len() as i32)
        })
        .max()
        .unwrap_or(0);
    let col_w = SWATCH + 10 + text_w + 18;
    let cols = ((w - 20) / col_w.max(1)).clamp(1, entries.len().max(1) as i32) as usize;
    (cols, col_w)
}

/// Greedy word wrap of `text` to `width` pixels in the note font.
pub(crate) fn wrap<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    width: i32,
) -> Vec<String> {
    let fits = |s: &str| {
        area.estimate_text_size(s, &font(NOTE))
            .map(|(w, _)| (w as i32) <= width)
            .unwrap_or(s.len() as i32 * 7 <= width)
    };
    let mut lines = Vec::new();
    let mut line = String::new();
    for word in text.split(' ') {
        let trial = if line.is_empty() {
            word.to_string()
        } else {
            format!("{line} {word}")
        };
        if fits(&trial) || line.is_empty() {
            line = trial;
        } else {
            lines.push(std::mem::take(&mut line));
            line = word.to_string();
        }
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

const NOTE_ROW: i32 = ROW - 4;

fn note_lines<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, notes: &[String]) -> Vec<String> {
    let w = area.dim_in_pixel().0 as i32 - 24;
    notes.iter().flat_map(|n| wrap(area, n, w)).collect()
}

/// Height in pixels that [`draw_legend`] needs in an area as wide as `area`.
pub(crate) fn legend_height<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[Entry],
    notes: &[String],
) -> u32 {
    let (cols, _) = legend_layout(area, entries);
    let rows = entries.len().div_ceil(cols);
    let n = note_lines(area, notes).len();
    (rows as i32 * ROW + n as i32 * NOTE_ROW + 12) as u32
}

/// Draw the legend entries in columns, then the notes (one line each).
pub(crate) fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[Entry],
    notes: &[String],
) -> DResult<()> {
    let (cols, col_w) = legend_layout(area, entries);
    let x0 = 14;
    for (i, e) in entries.iter().enumerate() {
        let (r, c) = ((i / cols) as i32, (i % cols) as i32);
        let x = x0 + c * col_w;
        let y = 6 + r * ROW + ROW / 2;
        let (a, b) = ((x, y), (x + SWATCH, y));
        match e.mark {
            Mark::Line(col, w) => area
                .draw(&PathElement::new(vec![a, b], col.stroke_width(w)))
                .ctx()?,
            Mark::Dashed(col, w) => area
                .draw(&plotters::element::DashedPathElement::new(
                    vec![a, b],
                    7,
                    5,
                    col.stroke_width(w),
                ))
                .ctx()?,
            Mark::Dotted(col) => {
                for k in 0..5 {
                    area.draw(&Circle::new((x + 2 + 7 * k, y), 1, col.filled()))
                        .ctx()?;
                }
            }
            Mark::Dots(col) => {
                for k in 0..3 {
                    area.draw(&Circle::new((x + 5 + 12 * k, y), 3, col.filled()))
                        .ctx()?;
                }
            }
            Mark::Triangle(col) => area
                .draw(&TriangleMarker::new((x + SWATCH / 2, y), 6, col.filled()))
                .ctx()?,
            Mark::Disc(col) => area
                .draw(&Circle::new((x + SWATCH / 2, y), 5, col.filled()))
                .ctx()?,
            Mark::Band(col) => area
                .draw(&Rectangle::new(
                    [(x, y - 6), (x + SWATCH, y + 6)],
                    col.mix(BAND_ALPHA).filled(),
                ))
                .ctx()?,
        }
        area.draw(&Text::new(
            e.label.clone(),
            (x + SWATCH + 10, y - (LEGEND as i32) / 2),
            font(LEGEND),
        ))
        .ctx()?;
    }
    let rows = entries.len().div_ceil(cols) as i32;
    for (j, n) in note_lines(area, notes).iter().enumerate() {
        let y = 6 + rows * ROW + j as i32 * NOTE_ROW + 4;
        area.draw(&Text::new(n.clone(), (x0, y), font(NOTE).color(&GREY)))
            .ctx()?;
    }
    Ok(())
}

/// Split `root` into a title strip, the chart and a legend strip; draws the title.
pub(crate) fn frame<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    entries: &[Entry],
    notes: &[String],
) -> DResult<(DrawingArea<DB, Shift>, DrawingArea<DB, Shift>)> {
    root.fill(&WHITE).ctx()?;
    let (w, h) = root.dim_in_pixel();
    let (top, rest) = root.split_vertically(TITLE + 16);
    top.draw(&Text::new(
        title.to_string(),
        (w as i32 / 2, 8),
        font(TITLE).pos(plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Top,
        )),
    ))
    .ctx()?;
    let lh = legend_height(&rest, entries, notes);
    let (chart, legend) = rest.split_vertically(h - (TITLE + 16) - lh);
    Ok((chart, legend))
}

/// The chart type of every time series and curve figure.
pub(crate) type Chart2d<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// An axis range a chart can be built on: finite ends with a finite, positive width.
/// plotters asserts on NaN ranges (a panic); data that would make one is an error
/// naming the axis instead.
pub(crate) fn axis_range(axis: &str, r: std::ops::Range<f64>) -> DResult<std::ops::Range<f64>> {
    let w = r.end - r.start;
    if r.start.is_finite() && r.end.is_finite() && w.is_finite() && w > 0.0 {
        Ok(r)
    } else {
        Err(format!(
            "the data give the {axis} axis the range {:e} to {:e}, which cannot be drawn",
            r.start, r.end
        ))
    }
}

/// A chart with a linear x axis and a log10 y axis, labelled, with its mesh drawn.
pub(crate) fn log_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    x: std::ops::Range<f64>,
    y: &LogAxis,
    x_desc: &str,
    y_desc: &str,
    x_log: bool,
) -> DResult<Chart2d<'a, DB>> {
    let mut chart = ChartBuilder::on(area)
        .margin_left(8)
        .margin_right(24)
        .margin_top(8)
        .margin_bottom(4)
        .x_label_area_size(48)
        .y_label_area_size(78)
        .build_cartesian_2d(axis_range("x", x.clone())?, axis_range("y", y.lo..y.hi)?)
        .ctx()?;
    let xfmt = |v: &f64| {
        if x_log {
            pow10_label(*v)
        } else {
            let s = format!("{v:.1}");
            s.strip_suffix(".0").map(str::to_string).unwrap_or(s)
        }
    };
    let yfmt = |v: &f64| pow10_label(*v);
    let x_labels = if x_log {
        ((x.end - x.start).round() as usize + 1).max(2)
    } else {
        10
    };
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_labels(x_labels)
        .y_labels(y.labels())
        .x_label_formatter(&xfmt)
        .y_label_formatter(&yfmt)
        .label_style(font(TICK))
        .axis_desc_style(font(AXIS_DESC))
        .max_light_lines(0)
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .ctx()?;
    // Minor grid of a log axis at 2..9 times each decade (plotters' own light lines
    // would be evenly spaced in the exponent, which reads wrongly on a log axis).
    let minor = RGBColor(238, 238, 238);
    let decades = |lo: f64, hi: f64| {
        let mut v = Vec::new();
        if hi - lo <= 12.0 {
            let mut e = lo.floor();
            while e < hi {
                for m in 2..=9 {
                    let t = e + (m as f64).log10();
                    if t > lo && t < hi {
                        v.push(t);
                    }
                }
                e += 1.0;
            }
        }
        v
    };
    for t in decades(y.lo, y.hi) {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x.start, t), (x.end, t)],
                minor.stroke_width(1),
            )))
            .ctx()?;
    }
    if x_log {
        for t in decades(x.start, x.end) {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(t, y.lo), (t, y.hi)],
                    minor.stroke_width(1),
                )))
                .ctx()?;
        }
    }
    Ok(chart)
}

/// Split node-indexed points into runs of consecutive present values: a missing node
/// or a `None` breaks the line instead of bridging it.
pub(crate) fn runs(
    points: impl IntoIterator<Item = (usize, f64, Option<f64>)>,
) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut last: Option<usize> = None;
    for (k, x, y) in points {
        match y {
            Some(y) => {
                let contiguous = matches!(last, Some(l) if l + 1 == k);
                if !contiguous || out.is_empty() {
                    out.push(Vec::new());
                }
                out.last_mut().expect("pushed above").push((x, y));
                last = Some(k);
            }
            None => last = None,
        }
    }
    out.retain(|r| !r.is_empty());
    out
}

/// Opacity of confidence bands.
pub(crate) const BAND_ALPHA: f64 = 0.25;

/// A node-indexed band point: node, x, and (lower, upper) where present.
pub(crate) type BandPoint = (usize, f64, Option<(f64, f64)>);

/// Draw a band between `lower` and `upper` (node-indexed as for [`runs`]), broken
/// where either is missing.
pub(crate) fn draw_band<DB: DrawingBackend>(
    chart: &mut Chart2d<'_, DB>,
    points: impl IntoIterator<Item = BandPoint>,
    colour: RGBColor,
) -> DResult<()> {
    let mut pts: Vec<BandPoint> = points.into_iter().collect();
    pts.sort_by_key(|p| p.0);
    let lows = runs(pts.iter().map(|&(k, x, y)| (k, x, y.map(|y| y.0))));
    let highs = runs(pts.iter().map(|&(k, x, y)| (k, x, y.map(|y| y.1))));
    for (lo, hi) in lows.iter().zip(&highs) {
        let mut poly: Vec<(f64, f64)> = hi.clone();
        poly.extend(lo.iter().rev());
        chart
            .draw_series(std::iter::once(Polygon::new(
                poly,
                colour.mix(BAND_ALPHA).filled(),
            )))
            .ctx()?;
    }
    Ok(())
}

/// Draw each run as a line in the given style.
pub(crate) fn draw_runs<DB: DrawingBackend>(
    chart: &mut Chart2d<'_, DB>,
    runs: &[Vec<(f64, f64)>],
    style: ShapeStyle,
    dashed: bool,
) -> DResult<()> {
    for r in runs {
        if r.len() == 1 {
            chart
                .draw_series(std::iter::once(Circle::new(r[0], 2, style.filled())))
                .ctx()?;
        } else if dashed {
            chart
                .draw_series(DashedLineSeries::new(r.iter().copied(), 8, 5, style))
                .ctx()?;
        } else {
            chart
                .draw_series(LineSeries::new(r.iter().copied(), style))
                .ctx()?;
        }
    }
    Ok(())
}
