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
use rayon::prelude::*;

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

/// The two files of every figure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Png,
    Svg,
}

/// Draw `fig` as DIR/<stem>.<format>, into a hidden temporary file beside its place
/// that is renamed into it when complete, so a failed drawing leaves neither a
/// truncated figure nor a temporary file.
fn write_one<F: Figure>(fig: &F, format: Format, dir: &Path) -> Result<PathBuf> {
    let ext = match format {
        Format::Png => "png",
        Format::Svg => "svg",
    };
    let path = dir.join(format!("{}.{ext}", fig.stem()));
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{}-", fig.stem()))
        .suffix(&format!(".{ext}"))
        .tempfile_in(dir)
        .map_err(|e| fig_err(&path, e))?;
    match format {
        Format::Png => {
            let root = BitMapBackend::new(tmp.path(), fig.size()).into_drawing_area();
            fig.draw(&root).map_err(|e| fig_err(&path, e))?;
            root.present().map_err(|e| fig_err(&path, e))?;
        }
        Format::Svg => {
            let root = SVGBackend::new(tmp.path(), fig.size()).into_drawing_area();
            fig.draw(&root).map_err(|e| fig_err(&path, e))?;
            root.present().map_err(|e| fig_err(&path, e))?;
        }
    }
    tmp.persist(&path).map_err(|e| fig_err(&path, e))?;
    Ok(path)
}

/// A figure of a run.
enum Job<'a> {
    Orbit(orbit::OrbitFigure<'a>),
    Kld(series::KldFigure<'a>),
    Risk(series::RiskFigure<'a>),
    Lambda(series::LambdaFigure<'a>),
    Bound(bound::BoundFigure<'a>),
}

impl Job<'_> {
    fn write(&self, format: Format, dir: &Path) -> Result<PathBuf> {
        match self {
            Job::Orbit(f) => write_one(f, format, dir),
            Job::Kld(f) => write_one(f, format, dir),
            Job::Risk(f) => write_one(f, format, dir),
            Job::Lambda(f) => write_one(f, format, dir),
            Job::Bound(f) => write_one(f, format, dir),
        }
    }
}

/// Draw every figure of a run into DIR/figures/ and return the files written.
/// Without `data` (no figdata.json) the orbit figure is left out; the others need
/// only the report. A report with no nodes draws only the B(λ) figure. The files are
/// independent and drawn in parallel, as the last step of a run; the list returned,
/// and the error of a failed drawing, are those of the serial order.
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
    let mut jobs = Vec::new();
    if let Some(d) = data {
        d.validate()?;
        jobs.push(Job::Orbit(orbit::OrbitFigure { report, data: d }));
    }
    let sw = switches(report, data);
    if !report.nodes.is_empty() {
        jobs.push(Job::Kld(series::KldFigure(report, &sw)));
        jobs.push(Job::Risk(series::RiskFigure(report, &sw)));
        jobs.push(Job::Lambda(series::LambdaFigure(report, &sw)));
    }
    jobs.push(Job::Bound(bound::BoundFigure(report)));
    let files: Vec<(&Job, Format)> = jobs
        .iter()
        .flat_map(|j| [(j, Format::Png), (j, Format::Svg)])
        .collect();
    let written: Vec<Result<PathBuf>> = files
        .par_iter()
        .map(|(job, format)| job.write(*format, &out))
        .collect();
    written.into_iter().collect()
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
