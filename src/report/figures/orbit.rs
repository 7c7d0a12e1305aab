//! The scenario at a glance (`fig1_orbit`, the paper's Fig. 2): the reference
//! orbit, the chaser's track and planned 3-sigma position ellipses in the x-y plane of
//! the rotating frame, and below, at three snapshot nodes, the Monte Carlo particles
//! around the reference mean with the planned and the sample 3-sigma ellipses.
//!
//! Frame and units: rotating frame, Moon-centred (x measured from the Moon at
//! x = 1 − mu), thousands of km in the top panel, km offsets from the reference mean
//! in the lower panels; both with equal scales on x and y. The "3-sigma ellipse" is
//! the Mahalanobis-3 contour of the x-y marginal of the position covariance. In the
//! top panel the ellipses (a few thousand km on an orbit of ~10⁵ km) are magnified by
//! a stated factor so that their shape can be read; the lower panels are to scale.
//!
//! A re-planned run draws the plan it flew (figdata.json's `plan`: each version from
//! its first node on), with each re-plan's first node marked on the orbit and its
//! planned ellipse drawn there.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::style::{self, entry, Chart2d, Ctx, DResult, Entry, Mark};
use crate::report::figdata::FigureData;
use crate::report::Report;

/// Points of the n-sigma contour of a 2x2 covariance [[a, b], [b, c]] around `c0`.
pub(crate) fn ellipse(c0: (f64, f64), a: f64, b: f64, c: f64, nsig: f64) -> Vec<(f64, f64)> {
    let m = 0.5 * (a + c);
    let q = (0.25 * (a - c) * (a - c) + b * b).sqrt();
    let (l1, l2) = ((m + q).max(0.0), (m - q).max(0.0));
    let th = 0.5 * (2.0 * b).atan2(a - c);
    let (s1, s2) = (nsig * l1.sqrt(), nsig * l2.sqrt());
    let (ct, st) = (th.cos(), th.sin());
    (0..=72)
        .map(|i| {
            let u = std::f64::consts::TAU * i as f64 / 72.0;
            let (p, r) = (s1 * u.cos(), s2 * u.sin());
            (c0.0 + p * ct - r * st, c0.1 + p * st + r * ct)
        })
        .collect()
}

/// Sample mean and unbiased covariance [a, b, c] of 2-D points.
pub(crate) fn moments2(pts: &[(f64, f64)]) -> Option<((f64, f64), [f64; 3])> {
    let n = pts.len();
    if n < 2 {
        return None;
    }
    let nf = n as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / nf;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / nf;
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    for p in pts {
        let (dx, dy) = (p.0 - mx, p.1 - my);
        a += dx * dx;
        b += dx * dy;
        c += dy * dy;
    }
    let d = nf - 1.0;
    Some(((mx, my), [a / d, b / d, c / d]))
}

/// Ranges with equal scale on both axes for a plot area of `px` pixels, covering the
/// box [x0, x1] x [y0, y1] with a relative margin.
fn equal_aspect(
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
    px: (f64, f64),
    margin: f64,
) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let (mut w, mut h) = ((x1 - x0) * (1.0 + margin), (y1 - y0) * (1.0 + margin));
    w = w.max(1e-9);
    h = h.max(1e-9);
    let scale = (w / px.0).max(h / px.1);
    let (w, h) = (scale * px.0, scale * px.1);
    (cx - w / 2.0..cx + w / 2.0, cy - h / 2.0..cy + h / 2.0)
}

/// Largest of 1, 2, 5, 10, ... not above `target`.
fn nice_factor(target: f64) -> f64 {
    let mut best = 1.0;
    for e in 0..6 {
        for m in [1.0, 2.0, 5.0] {
            let f = m * 10f64.powi(e);
            if f <= target {
                best = f;
            }
        }
    }
    best
}

fn chart_on<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    caption: Option<&str>,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    label_areas: (u32, u32),
    desc: (&str, &str),
    labels: (usize, usize),
) -> DResult<Chart2d<'a, DB>> {
    let mut b = ChartBuilder::on(area);
    b.margin_left(6)
        .margin_right(14)
        .margin_top(6)
        .margin_bottom(2)
        .x_label_area_size(label_areas.0)
        .y_label_area_size(label_areas.1);
    if let Some(c) = caption {
        b.caption(c, style::font(style::AXIS_DESC));
    }
    let (x, y) = (style::axis_range("x", x)?, style::axis_range("y", y)?);
    let mut chart = b.build_cartesian_2d(x, y).ctx()?;
    let fmt = |v: &f64| {
        let s = format!("{v:.0}");
        if s == "-0" {
            "0".into()
        } else {
            s
        }
    };
    chart
        .configure_mesh()
        .x_desc(desc.0)
        .y_desc(desc.1)
        .x_labels(labels.0)
        .y_labels(labels.1)
        .x_label_formatter(&fmt)
        .y_label_formatter(&fmt)
        .label_style(style::font(style::TICK))
        .axis_desc_style(style::font(style::AXIS_DESC))
        .light_line_style(RGBColor(244, 244, 244))
        .bold_line_style(RGBColor(220, 220, 220))
        .draw()
        .ctx()?;
    Ok(chart)
}

/// Fig. 1.
pub(crate) struct OrbitFigure<'a> {
    pub report: &'a Report,
    pub data: &'a FigureData,
}

/// The two coordinates (increasing) along which the reference mean extends most; x, y
/// when the orbit is planar (ties keep the lower index).
fn view_axes(plan: &crate::steering::Plan) -> (usize, usize) {
    let extent = |i: usize| {
        let v = plan.nodes.iter().map(|n| n.mean[i]);
        v.clone().fold(f64::NEG_INFINITY, f64::max) - v.fold(f64::INFINITY, f64::min)
    };
    let e = [extent(0), extent(1), extent(2)];
    let least = (0..3)
        .rev()
        .min_by(|&a, &b| e[a].total_cmp(&e[b]))
        .unwrap_or(2);
    match least {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    }
}

/// Most particles drawn per panel (a deterministic stride through the list): enough
/// to show the shape, few enough to keep the SVG small.
const MAX_DRAWN: usize = 2000;

impl super::Figure for OrbitFigure<'_> {
    fn stem(&self) -> &'static str {
        "fig1_orbit"
    }
    fn size(&self) -> (u32, u32) {
        if self.data.snapshots.is_empty() {
            (800, 600)
        } else {
            (800, 920)
        }
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult<()> {
        let plan = &self.data.plan;
        let lu = plan.units.lu_km;
        let days = plan.units.tu_days();
        let moon = [1.0 - plan.mu, 0.0, 0.0];
        // The view: the plane of the two coordinates along which the reference extends
        // most (x, y for a planar orbit; y, z for a near-rectilinear halo), in order.
        let (ia, ib) = view_axes(plan);
        let names = ["x", "y", "z"];
        // Moon-centred position in km, in the view's axes, of a barycentric LU position.
        let km = |p: &[f64]| ((p[ia] - moon[ia]) * lu, (p[ib] - moon[ib]) * lu);
        let cov_km = |k: usize| {
            let p = &plan.nodes[k].cov;
            (
                p[(ia, ia)] * lu * lu,
                p[(ia, ib)] * lu * lu,
                p[(ib, ib)] * lu * lu,
            )
        };
        let keep_out_km = self.report.scenario.chaser.keep_out_km;

        let orbit: Vec<(f64, f64)> = plan.nodes.iter().map(|n| km(n.mean.as_slice())).collect();
        let chaser: Vec<(f64, f64)> = self.data.chaser.iter().map(|p| km(p)).collect();

        // Ellipse magnification for the top panel.
        let (mut x0, mut x1, mut y0, mut y1) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for p in orbit.iter().chain(&chaser) {
            x0 = x0.min(p.0);
            x1 = x1.max(p.0);
            y0 = y0.min(p.1);
            y1 = y1.max(p.1);
        }
        let span = (x1 - x0).max(y1 - y0).max(1.0);
        let max_semi = (0..plan.nodes.len())
            .map(|k| {
                let (a, b, c) = cov_km(k);
                3.0 * (0.5 * (a + c) + (0.25 * (a - c) * (a - c) + b * b).sqrt()).sqrt()
            })
            .fold(0.0, f64::max);
        let mag = if max_semi > 0.0 {
            nice_factor(0.03 * span / max_semi)
        } else {
            1.0
        };
        let n = plan.nodes.len();
        let step = (n / 15).max(1);
        let switches: Vec<(usize, usize)> = self
            .data
            .versions
            .iter()
            .filter(|v| v.first < n)
            .map(|v| (v.version, v.first))
            .collect();
        let mut ellipse_nodes: Vec<usize> = (0..n).step_by(step).collect();
        ellipse_nodes.extend(switches.iter().map(|s| s.1));
        ellipse_nodes.sort_unstable();
        ellipse_nodes.dedup();

        let snaps: Vec<_> = self.data.snapshots.iter().take(3).collect();

        let has_chaser = !chaser.is_empty();
        let mut entries: Vec<Entry> = vec![entry(Mark::Line(style::INK, 2), "reference mean")];
        if has_chaser {
            entries.push(entry(Mark::Line(style::BLUE, 2), "chaser"));
        }
        entries.push(entry(
            Mark::Line(style::GREY, 1),
            if mag > 1.0 {
                format!("planned 3σ (top: ×{mag})")
            } else {
                "planned 3σ ellipse".into()
            },
        ));
        for (v, f) in &switches {
            entries.push(entry(
                Mark::Triangle(style::VERMILLION),
                format!("re-plan: version {v} from node {f}"),
            ));
        }
        if !snaps.is_empty() {
            entries.push(entry(
                Mark::Dashed(style::VERMILLION, 2),
                "Monte Carlo 3σ (sample)",
            ));
            entries.push(entry(Mark::Dots(style::SKY), "Monte Carlo particles"));
            if has_chaser {
                entries.push(entry(Mark::Disc(style::PURPLE), "chaser (keep-out)"));
            }
            entries.push(entry(
                Mark::Disc(style::ORANGE),
                format!("snapshot times 1-{}", snaps.len()),
            ));
        }
        // Sense of motion from the signed area swept around the Moon.
        let swept: f64 = orbit
            .windows(2)
            .map(|w| w[0].0 * w[1].1 - w[1].0 * w[0].1)
            .sum();
        let sense = if swept < 0.0 {
            "clockwise"
        } else {
            "counter-clockwise"
        };
        let earth = if ia == 0 {
            format!("the Earth is at x = −{lu:.0} km")
        } else {
            "the Earth is behind the view, along −x".to_string()
        };
        let mut notes = vec![format!(
            "Rotating frame, Moon-centred; {earth}. Motion {sense} (arrows). Moon marker not to scale."
        )];
        if !snaps.is_empty() {
            notes.push(format!(
                "Lower panels: offsets from the reference mean, to scale; keep-out radius {} km.",
                style::pretty_num(keep_out_km)
            ));
        }
        root.fill(&WHITE).ctx()?;
        let (w, h) = root.dim_in_pixel();
        let title_h = style::TITLE + 16;
        let (title, rest) = root.split_vertically(title_h);
        title
            .draw(&Text::new(
                format!(
                    "Reference orbit, {}uncertainty ({})",
                    if has_chaser {
                        "chaser and "
                    } else {
                        "planned "
                    },
                    super::series::sigma_text(self.report)
                ),
                (w as i32 / 2, 8),
                style::font(style::TITLE).pos(Pos::new(HPos::Center, VPos::Top)),
            ))
            .ctx()?;
        let bottom_h = if snaps.is_empty() { 0 } else { 360 };
        let top_h = h - title_h - bottom_h;
        let (upper, bottom) = rest.split_vertically(top_h);
        // The orbit is taller than wide: the legend goes to its right.
        let chart_w = 540u32;
        let (top, side) = upper.split_horizontally(chart_w);
        let side = side.margin(40, 0, 0, 0);

        // Top panel, thousands of km, equal scale. Plot area = area minus label areas
        // and margins (see chart_on).
        let (la_x, la_y) = (46u32, 70u32);
        let px = ((chart_w - la_y - 20) as f64, (top_h - la_x - 8) as f64);
        let (xr, yr) = equal_aspect((x0 / 1e3, x1 / 1e3), (y0 / 1e3, y1 / 1e3), px, 0.10);
        let mut chart = chart_on(
            &top,
            None,
            xr.clone(),
            yr,
            (la_x, la_y),
            (
                &format!("{} from the Moon [10³ km]", names[ia]),
                &format!("{} [10³ km]", names[ib]),
            ),
            (7, 10),
        )?;
        let k1 = |p: &(f64, f64)| (p.0 / 1e3, p.1 / 1e3);
        for &k in &ellipse_nodes {
            let (a, b, c) = cov_km(k);
            let m = mag * mag;
            let e = ellipse(orbit[k], a * m, b * m, c * m, 3.0);
            chart
                .draw_series(std::iter::once(PathElement::new(
                    e.iter().map(k1).collect::<Vec<_>>(),
                    style::GREY.stroke_width(1),
                )))
                .ctx()?;
        }
        chart
            .draw_series(LineSeries::new(
                orbit.iter().map(k1),
                style::INK.stroke_width(2),
            ))
            .ctx()?;
        if !chaser.is_empty() {
            chart
                .draw_series(LineSeries::new(
                    chaser.iter().map(k1),
                    style::BLUE.stroke_width(2),
                ))
                .ctx()?;
        }
        chart
            .draw_series(std::iter::once(Circle::new(
                (0.0, 0.0),
                5,
                style::GREY.filled(),
            )))
            .ctx()?;
        chart
            .draw_series(std::iter::once(Text::new(
                "   Moon",
                (0.0, 0.0),
                style::font(style::TICK).pos(Pos::new(HPos::Left, VPos::Center)),
            )))
            .ctx()?;
        for (v, f) in &switches {
            let p = k1(&orbit[*f]);
            chart
                .draw_series(std::iter::once(TriangleMarker::new(
                    p,
                    8,
                    style::VERMILLION.filled(),
                )))
                .ctx()?;
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("  v{v}"),
                    p,
                    style::font(style::TICK)
                        .color(&style::VERMILLION)
                        .pos(Pos::new(HPos::Left, VPos::Center)),
                )))
                .ctx()?;
        }
        for (i, s) in snaps.iter().enumerate() {
            let p = k1(&orbit[s.k]);
            chart
                .draw_series(std::iter::once(Circle::new(p, 9, style::ORANGE.filled())))
                .ctx()?;
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("{}", i + 1),
                    p,
                    style::font(style::TICK)
                        .color(&WHITE)
                        .pos(Pos::new(HPos::Center, VPos::Center)),
                )))
                .ctx()?;
        }
        // Arrowheads along the orbit at 1/8 and 5/8 of the nodes (equal scales, so a
        // triangle built in data units keeps its shape).
        let size = 0.022 * (xr.end - xr.start);
        for k in [n / 8, (5 * n) / 8] {
            if k == 0 || k + 1 >= n {
                continue;
            }
            let (p, a, b) = (k1(&orbit[k]), k1(&orbit[k - 1]), k1(&orbit[k + 1]));
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let l = (dx * dx + dy * dy).sqrt();
            if l <= 0.0 {
                continue;
            }
            let (ux, uy) = (dx / l * size, dy / l * size);
            let tip = (p.0 + ux, p.1 + uy);
            let left = (p.0 - ux - 0.6 * uy, p.1 - uy + 0.6 * ux);
            let right = (p.0 - ux + 0.6 * uy, p.1 - uy - 0.6 * ux);
            chart
                .draw_series(std::iter::once(Polygon::new(
                    vec![tip, left, right],
                    style::INK.filled(),
                )))
                .ctx()?;
        }

        // Lower panels.
        if !snaps.is_empty() {
            let panels = bottom.split_evenly((1, 3));
            for (i, (s, area)) in snaps.iter().zip(panels.iter()).enumerate() {
                let node = &plan.nodes[s.k];
                let c0 = km(node.mean.as_slice());
                let rel: Vec<(f64, f64)> = s
                    .positions
                    .iter()
                    .map(|p| {
                        let q = km(p);
                        (q.0 - c0.0, q.1 - c0.1)
                    })
                    .collect();
                let (a, b, c) = cov_km(s.k);
                let planned = ellipse((0.0, 0.0), a, b, c, 3.0);
                let sample = moments2(&rel).map(|(m, v)| ellipse(m, v[0], v[1], v[2], 3.0));
                let chaser_rel = chaser.get(s.k).map(|q| (q.0 - c0.0, q.1 - c0.1));
                // Extent: both ellipses and the bulk of the particles (99th percentile of
                // the distance, so a few outliers do not shrink the picture).
                let mut ext = planned
                    .iter()
                    .chain(sample.iter().flatten())
                    .map(|p| p.0.abs().max(p.1.abs()))
                    .fold(0.0, f64::max);
                let mut dist: Vec<f64> = rel.iter().map(|p| p.0.abs().max(p.1.abs())).collect();
                dist.sort_by(f64::total_cmp);
                if let Some(d) = dist.get((dist.len() * 99) / 100) {
                    ext = ext.max(*d);
                }
                let mut chaser_off = None;
                if let Some(q) = chaser_rel {
                    let dq = q.0.abs().max(q.1.abs());
                    if dq <= 2.0 * ext {
                        ext = ext.max(dq + 3.0 * keep_out_km);
                    } else {
                        chaser_off = Some((q.0 * q.0 + q.1 * q.1).sqrt());
                    }
                }
                let ext = ext.max(1.0);
                let (la_x, la_y) = (40u32, 62u32);
                let (pw, ph) = area.dim_in_pixel();
                let cap_h = style::AXIS_DESC as f64 + 12.0;
                let px = (
                    (pw - la_y - 20) as f64,
                    ph as f64 - la_x as f64 - 8.0 - cap_h,
                );
                let (xr, yr) = equal_aspect((-ext, ext), (-ext, ext), px, 0.08);
                let cap = format!("{}: t = {:.1} d (node {})", i + 1, node.t * days, s.k);
                let xd = match chaser_off {
                    Some(d) => format!("Δ{} [km]  (chaser {:.0} km away)", names[ia], d),
                    None => format!("Δ{} [km]", names[ia]),
                };
                let mut ch = chart_on(
                    area,
                    Some(&cap),
                    xr.clone(),
                    yr.clone(),
                    (la_x, la_y),
                    (&xd, &format!("Δ{} [km]", names[ib])),
                    (4, 7),
                )?;
                let stride = rel.len().div_ceil(MAX_DRAWN).max(1);
                let inside = |p: &(f64, f64)| xr.contains(&p.0) && yr.contains(&p.1);
                ch.draw_series(
                    rel.iter()
                        .step_by(stride)
                        .filter(|p| inside(p))
                        .map(|p| Circle::new(*p, 1, style::SKY.mix(0.6).filled())),
                )
                .ctx()?;
                ch.draw_series(std::iter::once(PathElement::new(
                    planned,
                    style::INK.stroke_width(2),
                )))
                .ctx()?;
                if let Some(e) = sample {
                    ch.draw_series(DashedLineSeries::new(
                        e,
                        7,
                        4,
                        style::VERMILLION.stroke_width(2),
                    ))
                    .ctx()?;
                }
                if let (Some(q), None) = (chaser_rel, chaser_off) {
                    // The keep-out ball to scale, with a marker so it stays visible.
                    let ko = ellipse(q, keep_out_km.powi(2), 0.0, keep_out_km.powi(2), 1.0);
                    ch.draw_series(std::iter::once(Polygon::new(ko, style::PURPLE.filled())))
                        .ctx()?;
                    ch.draw_series(std::iter::once(Circle::new(q, 4, style::PURPLE.filled())))
                        .ctx()?;
                }
                // The run's particle count, of which the snapshot holds a subset.
                let total = self
                    .report
                    .scenario
                    .montecarlo
                    .particles
                    .max(s.positions.len());
                let shown = rel.iter().step_by(stride).count();
                let label = if shown < total {
                    format!("{shown} of {total} particles")
                } else {
                    format!("{total} particles")
                };
                ch.draw_series(std::iter::once(Text::new(
                    label,
                    (
                        xr.start + 0.04 * (xr.end - xr.start),
                        yr.end - 0.04 * (yr.end - yr.start),
                    ),
                    style::font(style::NOTE).color(&style::GREY),
                )))
                .ctx()?;
            }
        }
        style::draw_legend(&side, &entries, &notes)
    }
}
