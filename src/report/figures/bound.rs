//! The robust bound as a function of lambda (`fig5_bound_vs_lambda`, the paper's
//! Fig. 1): B(λ) = (ln(1 + p (e^λ − 1)) + R)/λ ([`crate::risk::robust`]) for several
//! relative-entropy radii R at one nominal risk p, with each curve's minimum marked.
//!
//! p is taken from the run: the largest nominal keep-out ball risk over the nodes (the
//! conjunction), so the figure explains the bounds of Fig. 3. If the run never has a
//! positive nominal risk, the scenario's tolerance is used and the title says so.
//!
//! The curves are `risk::robust::bound_at` (computed from ln p, so no cancellation),
//! the dots the exact minimizer of `risk::robust::robust_bound`: the same numbers the
//! monitor reports.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::style::{self, entry, Ctx, DResult, Entry, LogAxis, Mark};
use crate::report::Report;
use crate::risk::robust::{bound_at, robust_bound};

/// The radii drawn: one curve per decade.
const RADII: [f64; 7] = [1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0];
/// λ range, decades.
const LOG_LAMBDA: (f64, f64) = (-3.0, 3.0);
/// Points per curve.
const GRID: usize = 2000;

/// Fig. 5.
pub(crate) struct BoundFigure<'a>(pub &'a Report);

impl BoundFigure<'_> {
    /// p and where it came from.
    fn eps_hat(&self) -> (f64, String) {
        let r = self.0;
        let d = r.plan.units.tu_days();
        let best = r
            .nodes
            .iter()
            .filter(|v| v.risk_nominal_ball > 0.0 && v.risk_nominal_ball < 1.0)
            .max_by(|a, b| a.risk_nominal_ball.total_cmp(&b.risk_nominal_ball));
        match best {
            Some(v) => (
                v.risk_nominal_ball,
                format!(
                    "p = {} (peak nominal keep-out risk, t = {:.1} d)",
                    style::pretty_num(v.risk_nominal_ball),
                    v.t_tu * d
                ),
            ),
            None => {
                let t = r.scenario.risk.tolerance;
                (
                    t,
                    format!(
                        "p = {} (the tolerance: no node has a positive nominal risk)",
                        style::pretty_num(t)
                    ),
                )
            }
        }
    }
}

impl super::Figure for BoundFigure<'_> {
    fn stem(&self) -> &'static str {
        "fig5_bound_vs_lambda"
    }
    fn size(&self) -> (u32, u32) {
        (800, 540)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult<()> {
        let (eps, eps_text) = self.eps_hat();
        let axis = LogAxis {
            lo: (eps.log10().floor() - 1.0).max(-300.0),
            hi: 1.0,
        };
        let n = RADII.len();
        let mut entries: Vec<Entry> = RADII
            .iter()
            .enumerate()
            .map(|(i, r)| {
                entry(
                    Mark::Line(style::ramp(i, n), 2),
                    format!("R = {}", style::pow10_label(r.log10())),
                )
            })
            .collect();
        entries.push(entry(Mark::Disc(style::INK), "minimum over λ"));
        entries.push(entry(
            Mark::Dashed(style::VERMILLION, 2),
            "p, the limit for R → 0",
        ));
        entries.push(entry(Mark::Dashed(style::GREY, 2), "1 (no information)"));
        let notes = vec![
            "B(λ) = (ln(1 + p(e^λ − 1)) + R)/λ bounds the risk for every λ > 0; no finite minimum when R ≥ ln(1/p)."
                .to_string(),
        ];
        let title = format!("Robust bound vs λ at {eps_text}");
        let (area, legend) = style::frame(root, &title, &entries, &notes)?;
        let (l0, l1) = LOG_LAMBDA;
        let mut chart = style::log_chart(
            &area,
            l0..l1,
            &axis,
            "λ [dimensionless]",
            "risk bound B(λ)",
            true,
        )?;
        for (y, c) in [(eps, style::VERMILLION), (1.0, style::GREY)] {
            chart
                .draw_series(DashedLineSeries::new(
                    [(l0, axis.y(y)), (l1, axis.y(y))],
                    8,
                    5,
                    c.stroke_width(2),
                ))
                .ctx()?;
        }
        for (i, &rad) in RADII.iter().enumerate() {
            let c = style::ramp(i, n);
            let pts: Vec<(f64, f64)> = (0..GRID)
                .map(|j| {
                    let x = l0 + (l1 - l0) * j as f64 / (GRID - 1) as f64;
                    (x, bound_at(eps.ln(), rad, 10f64.powf(x)))
                })
                .collect();
            // Above the top of the axis the curve is clipped rather than drawn on the frame.
            let runs = style::runs(
                pts.iter()
                    .enumerate()
                    .map(|(j, &(x, b))| (j, x, (b.log10() <= axis.hi).then(|| axis.y(b)))),
            );
            style::draw_runs(&mut chart, &runs, c.stroke_width(2), false)?;
            if let Ok(rb) = robust_bound(eps, rad) {
                if let Some(l) = rb.lambda_star.filter(|l| *l > 0.0) {
                    let x = l.log10();
                    if (l0..=l1).contains(&x) {
                        chart
                            .draw_series(std::iter::once(Circle::new(
                                (x, axis.y(rb.bound)),
                                5,
                                style::INK.filled(),
                            )))
                            .ctx()?;
                    }
                }
            }
        }
        style::draw_legend(&legend, &entries, &notes)
    }
}
