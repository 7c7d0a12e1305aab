//! The figures of a run, as PNG and SVG in DIR/figures/ (the paper's five figures, in
//! our order): `fig1_orbit` (the paper's Fig. 2), `fig2_kld` (Fig. 3), `fig3_risk`
//! (Fig. 4), `fig4_lambda` (Fig. 5), `fig5_bound_vs_lambda` (Fig. 1). Each is drawn once per backend from the same code, at
//! 800 px wide (the width the README shows), text 13 to 20 px.
//!
//! Font: plotters is built with its ab_glyph text backend (no system font lookup), so
//! the figures' font is read at run time from [`DEFAULT_FONT`] (DejaVu Sans, package
//! `fonts-dejavu-core`), or from the file named by the `KLGUARD_FONT` environment
//! variable. A missing font is an error naming the path and the package. SVG files
//! keep text as text, with the font list "DejaVu Sans, sans-serif".

mod bound;
mod orbit;
mod series;
mod style;

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

pub use style::{load_font, DEFAULT_FONT, FONT_PACKAGE};

use super::figdata::FigureData;
use super::{Report, FIGURES_DIR};
use crate::error::{Error, Result};
use style::DResult;

/// Settings of the figures.
#[derive(Debug, Clone, PartialEq)]
pub struct FigureOptions {
    /// The TrueType font used for all text.
    pub font: PathBuf,
}

impl Default for FigureOptions {
    /// DejaVu Sans from its Debian path, unless `KLGUARD_FONT` names another file.
    fn default() -> Self {
        let font = std::env::var_os("KLGUARD_FONT")
            .filter(|s| !s.is_empty())
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(DEFAULT_FONT));
        FigureOptions { font }
    }
}

/// One figure: its file name, pixel size, and how to draw it on any backend.
pub(crate) trait Figure {
    fn stem(&self) -> &'static str;
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult<()>;
}

fn fig_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::input(
        format!("figure {}", path.display()),
        format!("cannot draw or write: {e}"),
    )
}

/// Draw `fig` as DIR/<stem>.png and DIR/<stem>.svg. Each is drawn into a hidden
/// temporary file beside its place and renamed into it when complete, so a failed
/// drawing leaves neither a truncated figure nor a temporary file.
fn write_both<F: Figure>(fig: &F, dir: &Path) -> Result<Vec<PathBuf>> {
    let png = dir.join(format!("{}.png", fig.stem()));
    let svg = dir.join(format!("{}.svg", fig.stem()));
    for path in [&png, &svg] {
        let tmp = tempfile::Builder::new()
            .prefix(&format!(".{}-", fig.stem()))
            .suffix(&format!(
                ".{}",
                path.extension().and_then(|e| e.to_str()).unwrap_or("")
            ))
            .tempfile_in(dir)
            .map_err(|e| fig_err(path, e))?;
        if path == &png {
            let root = BitMapBackend::new(tmp.path(), fig.size()).into_drawing_area();
            fig.draw(&root).map_err(|e| fig_err(path, e))?;
            root.present().map_err(|e| fig_err(path, e))?;
        } else {
            let root = SVGBackend::new(tmp.path(), fig.size()).into_drawing_area();
            fig.draw(&root).map_err(|e| fig_err(path, e))?;
            root.present().map_err(|e| fig_err(path, e))?;
        }
        tmp.persist(path).map_err(|e| fig_err(path, e))?;
    }
    Ok(vec![png, svg])
}

/// Draw every figure of a run into DIR/figures/ and return the files written.
/// Without `data` (no figdata.json) the orbit figure is left out; the others need
/// only the report. A report with no nodes draws only the B(λ) figure.
pub fn draw_all(
    report: &Report,
    data: Option<&FigureData>,
    dir: &Path,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    super::json::check_report(report)?;
    load_font(&opts.font)?;
    let out = dir.join(FIGURES_DIR);
    std::fs::create_dir_all(&out).map_err(|e| {
        Error::input(
            out.display().to_string(),
            format!("cannot create directory: {e}"),
        )
    })?;
    let mut files = Vec::new();
    if let Some(d) = data {
        d.validate()?;
        files.extend(write_both(&orbit::OrbitFigure { report, data: d }, &out)?);
    }
    if !report.nodes.is_empty() {
        let sw = switches(report, data);
        files.extend(write_both(&series::KldFigure(report, &sw), &out)?);
        files.extend(write_both(&series::RiskFigure(report, &sw), &out)?);
        files.extend(write_both(&series::LambdaFigure(report, &sw), &out)?);
    }
    files.extend(write_both(&bound::BoundFigure(report), &out)?);
    Ok(files)
}

/// Each re-plan's first node with its time, for the time series: figdata.json's
/// `versions` (without it, report.json's plan versions), timed by the flown plan's
/// node (or the report's; a node known to neither is not marked).
pub(crate) fn switches(report: &Report, data: Option<&FigureData>) -> Vec<series::Switch> {
    let starts: Vec<(usize, usize)> = match data {
        Some(d) => d.versions.iter().map(|v| (v.version, v.first)).collect(),
        None => report
            .plan
            .versions
            .iter()
            .filter(|v| v.version > 0)
            .map(|v| (v.version, v.first))
            .collect(),
    };
    starts
        .into_iter()
        .filter_map(|(version, first)| {
            let t_tu = data
                .and_then(|d| d.plan.nodes.get(first))
                .map(|n| n.t)
                .or_else(|| report.nodes.iter().find(|v| v.k == first).map(|v| v.t_tu))?;
            Some(series::Switch {
                version,
                first,
                t_tu,
            })
        })
        .collect()
}

#[cfg(test)]
pub(crate) fn test_ellipse(c0: (f64, f64), a: f64, b: f64, c: f64, n: f64) -> Vec<(f64, f64)> {
    orbit::ellipse(c0, a, b, c, n)
}

#[cfg(test)]
pub(crate) fn test_log_axis(
    v: impl IntoIterator<Item = f64>,
    min_span: f64,
    max_span: f64,
    top: Option<f64>,
) -> (f64, f64) {
    let a = style::LogAxis::fit(v, min_span, max_span, top);
    (a.lo, a.hi)
}

#[cfg(test)]
pub(crate) fn test_runs(p: Vec<(usize, f64, Option<f64>)>) -> Vec<Vec<(f64, f64)>> {
    style::runs(p)
}
