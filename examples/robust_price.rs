//! The price of robustness: the KL-robust plan of a scenario (its `[robust]` section)
//! for a grid of tolerances delta and design gammas, both constraints (tangent
//! half-space and ball). For each: the control energy against the Gaussian plan's, the
//! relative-entropy bound R at the end of the revolution, the position sigma along the
//! constraint normal at closest approach and the largest position sigma of the
//! revolution (the target covariance at the last node is given), the iterations, and
//! where it fails, why.
//!
//!     cargo run --release --example robust_price -- scenarios/paper-robust.toml docs/robust
//!
//! writes DIR/price.md (the table), DIR/price.json (every number) and DIR/price.png
//! (energy and final R against delta, one line per gamma and constraint; the font is
//! DejaVu Sans, as for the run figures, or the file named by KLGUARD_FONT).

use std::path::{Path, PathBuf};
use std::time::Instant;

use klguard::linalg::{Mat3, Vec3};
use klguard::scenario::{RobustConstraint, Scenario};
use klguard::steering::planner::plan_scenario;
use klguard::steering::sdp::SdpOptions;
use plotters::prelude::*;
use serde::Serialize;

const DELTAS: [f64; 6] = [0.1, 0.03, 0.01, 1e-3, 1e-4, 1e-6];
const GAMMAS: [f64; 4] = [1.5, 2.0, 5.0, 10.0];
const FAMILY: &str = "DejaVu Sans";

#[derive(Debug, Clone, Serialize)]
struct Row {
    constraint: &'static str,
    gamma: f64,
    delta: f64,
    /// None where robust planning failed; `error` says why.
    energy_ratio: Option<f64>,
    r_final: Option<f64>,
    sigma_n_closest_km: Option<f64>,
    sigma_max_km: Option<f64>,
    iterations: Option<usize>,
    stop: Option<String>,
    seconds: f64,
    error: Option<String>,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let (Some(path), Some(out)) = (args.next(), args.next()) else {
        return Err("usage: robust_price SCENARIO.toml OUT_DIR".into());
    };
    let out = PathBuf::from(out);
    std::fs::create_dir_all(&out)?;
    let base = Scenario::from_file(Path::new(&path))?;
    if base.robust.is_none() {
        return Err(format!("{path} has no [robust] section").into());
    }
    let mut rows = Vec::new();
    for constraint in [RobustConstraint::Halfspace, RobustConstraint::Ball] {
        for &gamma in &GAMMAS {
            for &delta in &DELTAS {
                let mut s = base.clone();
                if !s.risk.gammas.contains(&gamma) {
                    s.risk.gammas.push(gamma);
                }
                let rb = s.robust.as_mut().expect("checked above");
                rb.gamma = gamma;
                rb.tolerance = Some(delta);
                rb.constraint = constraint;
                let t = Instant::now();
                let res = plan_scenario(&s, &SdpOptions::default());
                let seconds = t.elapsed().as_secs_f64();
                let row = match res {
                    Ok(p) => {
                        let r = p.robust.expect("a robust scenario");
                        let lu = p.plan.units.lu_km;
                        let prr = |k: usize| -> Mat3 {
                            p.plan.nodes[k].cov.fixed_view::<3, 3>(0, 0).into_owned()
                        };
                        let pos = |v: &[f64]| Vec3::new(v[0], v[1], v[2]);
                        let closest = (0..p.plan.nodes.len())
                            .min_by(|&a, &b| {
                                let d = |k: usize| {
                                    (pos(p.plan.nodes[k].mean.as_slice())
                                        - pos(p.reference.chaser[k].as_slice()))
                                    .norm()
                                };
                                d(a).total_cmp(&d(b))
                            })
                            .expect("nodes");
                        let n = (pos(p.plan.nodes[closest].mean.as_slice())
                            - pos(p.reference.chaser[closest].as_slice()))
                        .normalize();
                        let sigma_max = (0..p.plan.nodes.len())
                            .map(|k| prr(k).symmetric_eigen().eigenvalues.max())
                            .fold(0.0, f64::max)
                            .sqrt();
                        Row {
                            constraint: constraint.as_str(),
                            gamma,
                            delta,
                            energy_ratio: Some(r.energy / r.gaussian_energy),
                            r_final: r.final_nodes.last().map(|n| n.r),
                            sigma_n_closest_km: Some(n.dot(&(prr(closest) * n)).sqrt() * lu),
                            sigma_max_km: Some(sigma_max * lu),
                            iterations: Some(r.iterations.len() - 1),
                            stop: Some(r.stop.summary()),
                            seconds,
                            error: None,
                        }
                    }
                    Err(e) => Row {
                        constraint: constraint.as_str(),
                        gamma,
                        delta,
                        energy_ratio: None,
                        r_final: None,
                        sigma_n_closest_km: None,
                        sigma_max_km: None,
                        iterations: None,
                        stop: None,
                        seconds,
                        error: Some(e.to_string()),
                    },
                };
                eprintln!(
                    "{} gamma {gamma} delta {delta:e}: {} ({seconds:.1} s)",
                    row.constraint,
                    row.energy_ratio
                        .map_or_else(|| "failed".to_string(), |x| format!("energy x {x:.3}"))
                );
                rows.push(row);
            }
        }
    }
    // The Gaussian plan, for the table's caption.
    let gaussian = klguard::steering::planner::plan(&base)?;
    std::fs::write(out.join("price.json"), serde_json::to_vec_pretty(&rows)?)?;
    std::fs::write(out.join("price.md"), table(&rows, gaussian.sdp.objective))?;
    figure(&rows, &out.join("price.png"))?;
    eprintln!("wrote {}/price.{{md,json,png}}", out.display());
    Ok(())
}

fn table(rows: &[Row], gaussian: f64) -> String {
    let mut s = format!(
        "Control energy of the robust plan over the Gaussian plan's ({gaussian:.4e} in \
         normalized units), R at the last node (design gamma), position sigma along the \
         keep-out normal at closest approach and largest position sigma of the revolution \
         (km), outer iterations.\n\n\
         | constraint | gamma | delta | energy x | R(T) | sigma_n (km) | max sigma (km) | iterations |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- |\n"
    );
    for r in rows {
        match r.energy_ratio {
            Some(e) => s.push_str(&format!(
                "| {} | {} | {:e} | {:.3} | {:.2e} | {:.0} | {:.0} | {} |\n",
                r.constraint,
                r.gamma,
                r.delta,
                e,
                r.r_final.unwrap_or(f64::NAN),
                r.sigma_n_closest_km.unwrap_or(f64::NAN),
                r.sigma_max_km.unwrap_or(f64::NAN),
                r.iterations.unwrap_or(0)
            )),
            None => s.push_str(&format!(
                "| {} | {} | {:e} | failed | | | | |\n",
                r.constraint, r.gamma, r.delta
            )),
        }
    }
    let failures: Vec<&Row> = rows.iter().filter(|r| r.error.is_some()).collect();
    if !failures.is_empty() {
        s.push_str("\nFailures:\n\n");
        for r in failures {
            s.push_str(&format!(
                "- {} gamma {} delta {:e}: {}\n",
                r.constraint,
                r.gamma,
                r.delta,
                r.error.as_deref().unwrap_or("")
            ));
        }
    }
    s
}

fn figure(rows: &[Row], path: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let font = std::env::var_os("KLGUARD_FONT")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(klguard::report::figures::DEFAULT_FONT));
    let bytes: &'static [u8] = Box::leak(std::fs::read(&font)?.into_boxed_slice());
    plotters::style::register_font(FAMILY, FontStyle::Normal, bytes)
        .map_err(|_| format!("{} is not a TrueType font", font.display()))?;
    let text = |size: f64| -> TextStyle<'static> {
        FontDesc::new(FontFamily::Name(FAMILY), size, FontStyle::Normal).into()
    };
    let root = BitMapBackend::new(path, (800, 420)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(400);
    let colours = [
        RGBColor(0, 114, 178),
        RGBColor(230, 159, 0),
        RGBColor(0, 158, 115),
        RGBColor(204, 121, 167),
    ];
    let (dmin, dmax) = (DELTAS[DELTAS.len() - 1], DELTAS[0]);
    type Pick = fn(&Row) -> Option<f64>;
    let panels: [(&DrawingArea<BitMapBackend, _>, &str, Pick); 2] = [
        (&left, "control energy / Gaussian", |r| r.energy_ratio),
        (&right, "R at the last node", |r| r.r_final),
    ];
    for (area, title, pick) in panels {
        let vals: Vec<f64> = rows.iter().filter_map(pick).collect();
        let lo = vals.iter().cloned().fold(f64::INFINITY, f64::min) * 0.8;
        let hi = vals.iter().cloned().fold(0.0, f64::max) * 1.25;
        let mut chart = ChartBuilder::on(area)
            .caption(title, text(16.0))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d((dmin..dmax).log_scale(), (lo..hi).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("tolerance δ")
            .label_style(text(12.0))
            .axis_desc_style(text(13.0))
            .x_label_formatter(&|x| format!("{x:.0e}"))
            .y_label_formatter(&|y| format!("{y:.1e}"))
            .draw()?;
        for (gi, &g) in GAMMAS.iter().enumerate() {
            for (ci, c) in ["halfspace", "ball"].iter().enumerate() {
                let pts: Vec<(f64, f64)> = rows
                    .iter()
                    .filter(|r| r.gamma == g && r.constraint == *c)
                    .filter_map(|r| pick(r).map(|v| (r.delta, v)))
                    .collect();
                let colour = colours[gi];
                let style = ShapeStyle::from(&colour).stroke_width(2);
                if ci == 0 {
                    chart
                        .draw_series(LineSeries::new(pts.clone(), style))?
                        .label(format!("γ = {g}"))
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
                        });
                    chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, colour.filled())))?;
                } else {
                    chart.draw_series(DashedLineSeries::new(pts.clone(), 6, 4, style))?;
                    chart.draw_series(
                        pts.iter()
                            .map(|&p| Cross::new(p, 4, colour.stroke_width(2))),
                    )?;
                }
            }
        }
        chart
            .configure_series_labels()
            .label_font(text(11.0))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.draw(&Text::new(
        "solid, dots: tangent half-space; dashed, crosses: ball (density bound)",
        (170, 404),
        text(12.0),
    ))?;
    root.present()?;
    Ok(())
}
