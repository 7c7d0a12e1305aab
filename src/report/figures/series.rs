//! Time histories of the monitor's verdicts (`fig2_kld`, `fig3_risk`, `fig4_lambda`:
//! the paper's Figs. 3, 4 and 5): relative-entropy bounds against the surrogate truth
//! and the truth estimate with its band, risks with the robust bounds on the exact
//! ball and on the paper's tangent half-space, and their optimal lambda*. Time in
//! days.
//!
//! Log axes cannot show zero: values below the axis floor (the bound's R0 = 0 at
//! t = 0, an empirical fraction of zero, nominal risks of 1e-200 far from the
//! conjunction) are drawn on the floor, and the figure says so in a note.
//!
//! A re-planned run marks each re-plan's first node as Fig. 1 does (a triangle,
//! labelled with the version), on the bottom edge with a thin vertical line across
//! the chart: from there each node is the new version's, its bound restarted from the
//! relative entropy measured there. One legend entry names them all (one per re-plan
//! would take the chart's height). A run of one plan draws no mark, no entry and no
//! note.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::style::{self, entry, Chart2d, Ctx, DResult, Entry, LogAxis, Mark};
use crate::report::Report;

/// A re-plan's first node on the time axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Switch {
    /// The plan version, from 1.
    pub version: usize,
    /// Its first node.
    pub first: usize,
    /// That node's time, TU.
    pub t_tu: f64,
}

/// The re-plans' legend entry, with Fig. 1's mark: "re-plan v1 from node 114", or
/// "re-plans v1 to v2 from nodes 114, 129".
fn switch_entries(entries: &mut Vec<Entry>, switches: &[Switch]) {
    let label = match switches {
        [] => return,
        [s] => format!("re-plan v{} from node {}", s.version, s.first),
        [a, .., b] => {
            let nodes: Vec<String> = switches.iter().map(|s| s.first.to_string()).collect();
            format!(
                "re-plans v{} to v{} from nodes {}",
                a.version,
                b.version,
                nodes.join(", ")
            )
        }
    };
    entries.push(entry(Mark::Triangle(style::VERMILLION), label));
}

/// The note that says what a re-plan's line means (none without re-plans).
fn switch_note(notes: &mut Vec<String>, switches: &[Switch]) {
    if !switches.is_empty() {
        notes.push(
            "Vertical lines: re-plans; from each, plan version vN, its bound restarted from the measured R."
                .into(),
        );
    }
}

/// Each re-plan's first node: a thin vertical line across the chart and Fig. 1's
/// triangle on the bottom edge, labelled with the version.
fn draw_switches<DB: DrawingBackend>(
    chart: &mut Chart2d<'_, DB>,
    switches: &[Switch],
    days: &dyn Fn(f64) -> f64,
    axis: &LogAxis,
) -> DResult<()> {
    let lift = 0.02 * (axis.hi - axis.lo);
    for s in switches {
        let t = days(s.t_tu);
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(t, axis.lo), (t, axis.hi)],
                style::VERMILLION.stroke_width(1),
            )))
            .ctx()?;
        chart
            .draw_series(std::iter::once(TriangleMarker::new(
                (t, axis.lo + lift),
                7,
                style::VERMILLION.filled(),
            )))
            .ctx()?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!("  v{}", s.version),
                (t, axis.lo + lift),
                style::font(style::TICK)
                    .color(&style::VERMILLION)
                    .pos(Pos::new(HPos::Left, VPos::Center)),
            )))
            .ctx()?;
    }
    Ok(())
}

fn days(r: &Report) -> impl Fn(f64) -> f64 {
    let d = r.plan.units.tu_days();
    move |t| t * d
}

fn t_range(r: &Report) -> std::ops::Range<f64> {
    let d = days(r);
    let t1 = r.nodes.iter().map(|v| d(v.t_tu)).fold(0.0, f64::max);
    0.0..if t1 > 0.0 { t1 } else { 1.0 }
}

/// "σ = 5×10⁻⁶ km/s^1.5" for titles.
pub(crate) fn sigma_text(r: &Report) -> String {
    format!(
        "σ = {} km/s^1.5",
        style::pretty_num(r.scenario.noise.sigma_km_s32)
    )
}

/// Half-width of the truth estimate's band, in standard errors.
const BAND_SE: f64 = 2.0;

fn min_of(xs: &[f64]) -> f64 {
    xs.iter().copied().fold(f64::INFINITY, f64::min)
}

fn gamma_text(g: f64) -> String {
    format!("γ = {g}")
}

fn clamp_note(axis: &LogAxis) -> String {
    format!(
        "Log axis: values below {} (including zeros) are drawn on the bottom edge.",
        style::pow10_label(axis.lo)
    )
}

/// "99.9 %" for the scenario's false-alarm rate 1e-3.
fn confidence_text(r: &Report) -> String {
    format!(
        "{} %",
        style::pretty_num(100.0 * (1.0 - r.scenario.monitor.false_alarm))
    )
}

/// Fig. 2's axis: at most 8 decades below the largest value, but always down to
/// half a decade below the sampling floor of R_MC, so that the surrogate and the
/// truth estimate stay in view when the bound grows by many orders of magnitude (a
/// close perilune takes it to 1e9 nats while the surrogate sits near 1e-2). What lies
/// below the floor is sampling noise, clamped.
fn kld_axis(
    values: impl IntoIterator<Item = f64>,
    floors: impl IntoIterator<Item = f64>,
) -> LogAxis {
    let mut axis = LogAxis::fit(values, 3.0, 8.0, None);
    let floor = floors
        .into_iter()
        .filter(|f| *f > 0.0 && f.is_finite())
        .fold(f64::INFINITY, f64::min);
    if floor.is_finite() {
        axis.lo = axis.lo.min((floor.log10() - 0.5).floor());
    }
    axis
}

/// Fig. 2: relative-entropy bound per gamma against the surrogate truth and the
/// truth estimate.
pub(crate) struct KldFigure<'a>(pub &'a Report, pub &'a [Switch]);

impl super::Figure for KldFigure<'_> {
    fn stem(&self) -> &'static str {
        "fig2_kld"
    }
    fn size(&self) -> (u32, u32) {
        (800, 560)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult<()> {
        let (r, switches) = (self.0, self.1);
        let d = days(r);
        let ng = r.gammas.len();
        let alarm = |v: &crate::verdict::Verdict| min_of(&v.kld_bound) + v.kld_threshold;
        let band = |v: &crate::verdict::Verdict| {
            v.kld_truth_estimate
                .zip(v.kld_truth_estimate_se)
                .map(|(t, s)| (t - BAND_SE * s, t + BAND_SE * s))
        };
        let any_truth = r.nodes.iter().any(|v| v.kld_truth_estimate.is_some());
        let vals = r.nodes.iter().flat_map(|v| {
            v.kld_bound.iter().chain(&v.kld_bound_fine).copied().chain([
                v.kld_surrogate,
                v.kld_floor,
                alarm(v),
                v.kld_truth_estimate.unwrap_or(0.0),
                band(v).map_or(0.0, |b| b.1),
            ])
        });
        let axis = kld_axis(vals.clone(), r.nodes.iter().map(|v| v.kld_floor));
        let clamped = axis.clamps(vals);

        let mut entries: Vec<Entry> = r
            .gammas
            .iter()
            .enumerate()
            .map(|(i, g)| {
                entry(
                    Mark::Line(style::ramp(i, ng), 2),
                    format!("bound, {}", gamma_text(*g)),
                )
            })
            .collect();
        entries.push(entry(
            Mark::Dashed(style::INK, 1),
            "bound, finer integration",
        ));
        entries.push(entry(
            Mark::Line(style::VERMILLION, 3),
            "surrogate truth R_MC",
        ));
        if any_truth {
            entries.push(entry(
                Mark::Line(style::BLUE, 3),
                "truth estimate R_MC + J (k-NN non-Gaussian part)",
            ));
            entries.push(entry(
                Mark::Band(style::BLUE),
                format!("truth estimate ± {BAND_SE} standard errors"),
            ));
        }
        entries.push(entry(
            Mark::Dashed(style::GREY, 2),
            "sampling floor of R_MC",
        ));
        entries.push(entry(
            Mark::Dotted(style::GREY),
            format!(
                "alarm level of R_MC: smallest bound + its {} quantile",
                style::pretty_num(1.0 - r.scenario.monitor.false_alarm)
            ),
        ));
        switch_entries(&mut entries, switches);
        let mut notes = vec![
            "Bound: Euler at nodes (solid), finer integration along P(t) (dashed, same colour)."
                .to_string(),
        ];
        switch_note(&mut notes, switches);
        if !any_truth {
            notes.push(
                "No particle clouds in this run: the non-Gaussian part, hence the truth estimate, is unavailable."
                    .to_string(),
            );
        }
        if clamped {
            notes.push(clamp_note(&axis));
        }

        let title = format!(
            "Relative entropy: bound vs {} ({})",
            if any_truth {
                "surrogate and truth estimate"
            } else {
                "surrogate truth"
            },
            sigma_text(r)
        );
        let (area, legend) = style::frame(root, &title, &entries, &notes)?;
        let mut chart = style::log_chart(
            &area,
            t_range(r),
            &axis,
            "time [days]",
            "relative entropy [nats]",
            false,
        )?;
        let series = |f: &dyn Fn(&crate::verdict::Verdict) -> Option<f64>| {
            style::runs(
                r.nodes
                    .iter()
                    .map(|v| (v.k, d(v.t_tu), f(v).map(|y| axis.y(y)))),
            )
        };
        for i in 0..ng {
            let c = style::ramp(i, ng);
            let fine = series(&|v| v.kld_bound_fine.get(i).copied());
            style::draw_runs(&mut chart, &fine, c.stroke_width(1), true)?;
            let euler = series(&|v| v.kld_bound.get(i).copied());
            style::draw_runs(&mut chart, &euler, c.stroke_width(2), false)?;
        }
        style::draw_band(
            &mut chart,
            r.nodes.iter().map(|v| {
                (
                    v.k,
                    d(v.t_tu),
                    band(v).map(|(lo, hi)| (axis.y(lo), axis.y(hi))),
                )
            }),
            style::BLUE,
        )?;
        let floor = series(&|v| Some(v.kld_floor));
        style::draw_runs(&mut chart, &floor, style::GREY.stroke_width(2), true)?;
        for run in series(&|v| Some(alarm(v))) {
            chart
                .draw_series(run.iter().map(|p| Circle::new(*p, 1, style::GREY.filled())))
                .ctx()?;
        }
        let sur = series(&|v| Some(v.kld_surrogate));
        style::draw_runs(&mut chart, &sur, style::VERMILLION.stroke_width(3), false)?;
        // A truth estimate below zero (noise around a small value) has no place on a
        // log axis: a gap in the line, the band still shows it.
        let truth = series(&|v| v.kld_truth_estimate.filter(|t| *t > 0.0));
        style::draw_runs(&mut chart, &truth, style::BLUE.stroke_width(3), false)?;
        draw_switches(&mut chart, switches, &d, &axis)?;
        style::draw_legend(&legend, &entries, &notes)
    }
}

/// Fig. 3: keep-out risks over time with the robust bound per gamma.
pub(crate) struct RiskFigure<'a>(pub &'a Report, pub &'a [Switch]);

impl super::Figure for RiskFigure<'_> {
    fn stem(&self) -> &'static str {
        "fig3_risk"
    }
    fn size(&self) -> (u32, u32) {
        (800, 600)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult<()> {
        let (r, switches) = (self.0, self.1);
        let d = days(r);
        let ng = r.gammas.len();
        let tol = r.scenario.risk.tolerance;
        let conf = confidence_text(r);
        // The axis is fitted to the risks that matter: eight decades below the peak
        // of the nominal and surrogate risks (far from the conjunction they fall to
        // 1e-200 and would flatten everything else).
        let peak = r
            .nodes
            .iter()
            .flat_map(|v| {
                [
                    v.risk_nominal_ball,
                    v.risk_surrogate_ball,
                    v.risk_empirical_ci[1],
                ]
            })
            .chain([tol])
            .fold(0.0, f64::max);
        let vals: Vec<f64> = r
            .nodes
            .iter()
            .flat_map(|v| {
                [
                    v.risk_nominal_ball,
                    v.risk_nominal_halfspace,
                    v.risk_surrogate_ball,
                    v.risk_empirical,
                ]
                .into_iter()
                .chain(v.risk_bound_ball.iter().copied())
                .chain(v.risk_bound_halfspace.iter().copied())
            })
            .chain([tol])
            .collect();
        let mut axis = LogAxis::fit(vals.iter().copied(), 3.0, 40.0, Some(0.0));
        axis.lo = axis.lo.max((peak.log10().ceil() - 8.0).min(-1.0));
        // Headroom above 1 so the bound's cap at 1 is visible, not hidden by the frame.
        axis.hi = 0.25;
        let clamped = axis.clamps(vals.iter().copied());

        let mut entries = vec![
            entry(Mark::Line(style::INK, 2), "nominal (ball)"),
            entry(Mark::Dashed(style::INK, 2), "nominal (tangent half-space)"),
            entry(Mark::Line(style::VERMILLION, 2), "surrogate truth (ball)"),
            entry(
                Mark::Dots(style::BLUE),
                format!("empirical fraction, with its {conf} Wilson interval"),
            ),
            entry(
                Mark::Line(style::SKY, 2),
                format!("upper limit of the {conf} interval"),
            ),
        ];
        for (i, g) in r.gammas.iter().enumerate() {
            entries.push(entry(
                Mark::Line(style::ramp(i, ng), 2),
                format!("robust bound (ball), {}", gamma_text(*g)),
            ));
        }
        entries.push(entry(
            Mark::Dashed(style::ramp(0, ng), 2),
            "the paper's robust bound (tangent half-space), same colours",
        ));
        entries.push(entry(
            Mark::Dashed(style::PURPLE, 2),
            format!("tolerance ε = {}", style::pretty_num(tol)),
        ));
        let mut notes = vec![format!(
            "Keep-out ball of {} km around the chaser. Robust bound: min(B(λ*), 1) with R = the KLD bound, \
             on the exact ball risk (solid) and on the tangent half-space risk (dashed, the paper's).",
            style::pretty_num(r.scenario.chaser.keep_out_km)
        )];
        switch_entries(&mut entries, switches);
        switch_note(&mut notes, switches);
        if clamped {
            notes.push(clamp_note(&axis));
        }
        let title = format!(
            "Keep-out risk: nominal, truth and robust bound ({})",
            sigma_text(r)
        );
        let (area, legend) = style::frame(root, &title, &entries, &notes)?;
        let tr = t_range(r);
        let mut chart = style::log_chart(
            &area,
            tr.clone(),
            &axis,
            "time [days]",
            "probability of violation",
            false,
        )?;
        let series = |f: &dyn Fn(&crate::verdict::Verdict) -> Option<f64>| {
            style::runs(
                r.nodes
                    .iter()
                    .map(|v| (v.k, d(v.t_tu), f(v).map(|y| axis.y(y)))),
            )
        };
        // The empirical confidence interval: its upper limit as a line at every node
        // (with zero particles inside, the interval is [0, upper] and only the upper
        // limit can be drawn on a log axis).
        let ci_hi = series(&|v| Some(v.risk_empirical_ci[1]));
        style::draw_runs(&mut chart, &ci_hi, style::SKY.stroke_width(2), false)?;
        chart
            .draw_series(DashedLineSeries::new(
                [(tr.start, axis.y(tol)), (tr.end, axis.y(tol))],
                8,
                5,
                style::PURPLE.stroke_width(2),
            ))
            .ctx()?;
        for i in 0..ng {
            let c = style::ramp(i, ng);
            let h = series(&|v| v.risk_bound_halfspace.get(i).copied());
            style::draw_runs(&mut chart, &h, c.stroke_width(2), true)?;
            let b = series(&|v| v.risk_bound_ball.get(i).copied());
            style::draw_runs(&mut chart, &b, c.stroke_width(2), false)?;
        }
        let hs = series(&|v| Some(v.risk_nominal_halfspace));
        style::draw_runs(&mut chart, &hs, style::INK.stroke_width(2), true)?;
        let nb = series(&|v| Some(v.risk_nominal_ball));
        style::draw_runs(&mut chart, &nb, style::INK.stroke_width(2), false)?;
        let sb = series(&|v| Some(v.risk_surrogate_ball));
        style::draw_runs(&mut chart, &sb, style::VERMILLION.stroke_width(2), false)?;
        // Empirical fractions: only the non-zero ones (a zero has no place on a log
        // axis; the upper-limit line still shows what the particles can resolve), each
        // with its interval as an error bar.
        let hit: Vec<_> = r.nodes.iter().filter(|v| v.risk_empirical > 0.0).collect();
        chart
            .draw_series(hit.iter().map(|v| {
                let t = d(v.t_tu);
                PathElement::new(
                    vec![
                        (t, axis.y(v.risk_empirical_ci[0])),
                        (t, axis.y(v.risk_empirical_ci[1])),
                    ],
                    style::BLUE.stroke_width(1),
                )
            }))
            .ctx()?;
        chart
            .draw_series(hit.iter().map(|v| {
                Circle::new(
                    (d(v.t_tu), axis.y(v.risk_empirical)),
                    3,
                    style::BLUE.filled(),
                )
            }))
            .ctx()?;
        draw_switches(&mut chart, switches, &d, &axis)?;
        style::draw_legend(&legend, &entries, &notes)
    }
}

/// Fig. 4: lambda* over time per gamma; gaps (and triangles on the top edge) where
/// no finite minimizer exists.
pub(crate) struct LambdaFigure<'a>(pub &'a Report, pub &'a [Switch]);

impl super::Figure for LambdaFigure<'_> {
    fn stem(&self) -> &'static str {
        "fig4_lambda"
    }
    fn size(&self) -> (u32, u32) {
        (800, 520)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult<()> {
        let (r, switches) = (self.0, self.1);
        let d = days(r);
        let ng = r.gammas.len();
        // lambda* = 0 (R = 0, e.g. at t = 0: the bound is p itself, approached as
        // lambda -> 0) has no place on a log axis: left out of the lines, and said so.
        let vals = r
            .nodes
            .iter()
            .flat_map(|v| {
                v.lambda_star_ball
                    .iter()
                    .chain(&v.lambda_star_halfspace)
                    .flatten()
                    .copied()
            })
            .filter(|l| *l > 0.0);
        let mut axis = LogAxis::fit(vals.clone(), 1.0, 12.0, None);
        let clamped = axis.clamps(vals);
        let zero_times: Vec<f64> = r
            .nodes
            .iter()
            .filter(|v| v.lambda_star_ball.contains(&Some(0.0)))
            .map(|v| d(v.t_tu))
            .collect();
        let any_inf = r
            .nodes
            .iter()
            .any(|v| v.lambda_star_ball.iter().any(|l| l.is_none()));
        if any_inf {
            // Room for the "infinite" markers above the largest finite value: one row
            // per gamma, so that no gamma's markers hide another's.
            axis.hi += 0.15 + 0.08 * ng as f64;
        }
        let mut entries: Vec<Entry> = r
            .gammas
            .iter()
            .enumerate()
            .map(|(i, g)| {
                entry(
                    Mark::Line(style::ramp(i, ng), 2),
                    format!("ball, {}", gamma_text(*g)),
                )
            })
            .collect();
        entries.push(entry(
            Mark::Dashed(style::ramp(0, ng), 2),
            "tangent half-space (the paper's), same colours",
        ));
        let mut notes = vec![
            "λ* minimizes B(λ) = (ln(1 + p(e^λ − 1)) + R)/λ, p the nominal keep-out risk (exact ball: solid; tangent half-space: dashed), R the KLD bound."
                .to_string(),
        ];
        if clamped {
            notes.push(clamp_note(&axis));
        }
        if let (Some(a), Some(b)) = (zero_times.first(), zero_times.last()) {
            let when = if a == b {
                format!("t = {a:.2} d")
            } else {
                format!("{} nodes in {a:.2} to {b:.2} d", zero_times.len())
            };
            notes.push(format!(
                "λ* = 0 at {when} (R = 0: the bound is p, approached as λ → 0), not drawn."
            ));
        }
        if any_inf {
            entries.push(entry(
                Mark::Triangle(style::GREY),
                "ball λ* = ∞ (R ≥ ln 1/p, bound = 1)",
            ));
            notes.push(
                "Gaps in a line: no finite minimizer at those nodes (triangles on the top edge)."
                    .into(),
            );
        }
        switch_entries(&mut entries, switches);
        switch_note(&mut notes, switches);
        let title = format!(
            "Optimal λ* of the robust keep-out bound ({})",
            sigma_text(r)
        );
        let (area, legend) = style::frame(root, &title, &entries, &notes)?;
        let mut chart = style::log_chart(
            &area,
            t_range(r),
            &axis,
            "time [days]",
            "λ* [dimensionless]",
            false,
        )?;
        for i in 0..ng {
            let top = axis.hi - 0.08 - 0.08 * i as f64;
            let c = style::ramp(i, ng);
            let lambda = |xs: &[Option<f64>], v: &crate::verdict::Verdict| {
                let l = xs.get(i).copied().flatten();
                (v.k, d(v.t_tu), l.filter(|l| *l > 0.0).map(|l| axis.y(l)))
            };
            let half = style::runs(r.nodes.iter().map(|v| lambda(&v.lambda_star_halfspace, v)));
            style::draw_runs(&mut chart, &half, c.stroke_width(2), true)?;
            let runs = style::runs(r.nodes.iter().map(|v| lambda(&v.lambda_star_ball, v)));
            style::draw_runs(&mut chart, &runs, c.stroke_width(2), false)?;
            chart
                .draw_series(
                    r.nodes
                        .iter()
                        .filter(|v| matches!(v.lambda_star_ball.get(i), Some(None)))
                        .map(|v| TriangleMarker::new((d(v.t_tu), top), 5, c.filled())),
                )
                .ctx()?;
        }
        draw_switches(&mut chart, switches, &d, &axis)?;
        style::draw_legend(&legend, &entries, &notes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kld_axis_keeps_the_sampling_floor_in_view() {
        // The paper's range: the bound up to 30 nats, values down to 1e-9, floor
        // 1.6e-3: eight decades below the top, which already show the floor.
        let paper = kld_axis([30.0, 1e-9, 5e-3, 1.6e-3], [1.6e-3, 1.7e-3]);
        assert_eq!((paper.lo, paper.hi), (-6.0, 2.0));
        // A close perilune: the bound at 1.1e9 nats, the surrogate from 4e-3 to 420,
        // floor 1.6e-3. Eight decades below the top (1e2) would hide the surrogate
        // below 100 nats and the floor; the axis reaches 10^-4 instead.
        let nrho = kld_axis([1.1e9, 4e-3, 420.0, 1.6e-3, 9e-5], [1.6e-3]);
        assert_eq!((nrho.lo, nrho.hi), (-4.0, 10.0));
        assert!(nrho.y(4e-3) > nrho.lo && nrho.y(1.6e-3) > nrho.lo);
        // Without a floor (no positive value), the plain fit.
        let none = kld_axis([1e3, 1e-2], [0.0]);
        assert_eq!((none.lo, none.hi), (-2.0, 4.0));
    }
}
