//! How the Monte Carlo's resolution grows with the particle count N, from the reports
//! of runs of one scenario at several N (`benches/scale.sh` makes them): the sampling
//! floor of the surrogate relative entropy (the expected Gaussian KLD of N exact
//! samples of the plan's own distribution, SPEC 6: it falls as 1/N) and the width of
//! the empirical risk's Wilson interval (SPEC 7: about z sqrt(p (1 - p) / N), and
//! z^2 / N where no particle violates), each at its node-wise median and largest, on
//! log-log axes. Writes docs/scale.png.
//!
//!     cargo run --release --example scale_plot -- docs/scale.png N=DIR...
//!
//! (each DIR a run's output directory, N its particle count: the report does not
//! record a `--particles` override).

use std::path::{Path, PathBuf};

use klguard::report::json::read_report;
use plotters::prelude::*;

/// (N, median, largest) of one quantity over the nodes of each report.
type Rows = Vec<(f64, f64, f64)>;

fn median_max(mut v: Vec<f64>) -> (f64, f64) {
    v.retain(|x| x.is_finite());
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], *v.last().unwrap())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let png = PathBuf::from(args.next().ok_or("usage: scale_plot OUT.png N=DIR...")?);
    let runs: Vec<(f64, PathBuf)> = args
        .map(|a| {
            let (n, d) = a.split_once('=').ok_or(format!("{a}: not N=DIR"))?;
            let n: f64 = n.parse().map_err(|e| format!("{a}: N: {e}"))?;
            Ok((n, PathBuf::from(d)))
        })
        .collect::<Result<_, String>>()?;
    if runs.is_empty() {
        return Err("no run directories given".into());
    }
    let (mut floor, mut width): (Rows, Rows) = (Vec::new(), Vec::new());
    for (n, d) in &runs {
        let (n, r) = (*n, read_report(d)?);
        let (fm, fx) = median_max(r.nodes.iter().map(|v| v.kld_floor).collect());
        let (wm, wx) = median_max(
            r.nodes
                .iter()
                .map(|v| v.risk_empirical_ci[1] - v.risk_empirical_ci[0])
                .collect(),
        );
        println!(
            "{}: N = {n:e}: floor median {fm:.3e}, largest {fx:.3e}; \
             empirical-risk interval width median {wm:.3e}, largest {wx:.3e}",
            d.display()
        );
        floor.push((n, fm, fx));
        width.push((n, wm, wx));
    }
    floor.sort_by(|a, b| a.0.total_cmp(&b.0));
    width.sort_by(|a, b| a.0.total_cmp(&b.0));
    draw(&png, &floor, &width)?;
    println!("wrote {}", png.display());
    Ok(())
}

fn draw(png: &Path, floor: &Rows, width: &Rows) -> Result<(), Box<dyn std::error::Error>> {
    klguard::report::figures::load_font(Path::new(
        &std::env::var("KLGUARD_FONT")
            .unwrap_or_else(|_| klguard::report::figures::DEFAULT_FONT.to_string()),
    ))?;
    let root = BitMapBackend::new(png, (1000, 440)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    let n_lo = floor.first().map_or(1.0, |r| r.0) / 2.0;
    let n_hi = floor.last().map_or(10.0, |r| r.0) * 2.0;
    for (area, rows, title, what) in [
        (
            &panels[0],
            floor,
            "Sampling floor of the surrogate KLD",
            "nats",
        ),
        (
            &panels[1],
            width,
            "Width of the empirical risk's interval",
            "probability",
        ),
    ] {
        let ys: Vec<f64> = rows.iter().flat_map(|r| [r.1, r.2]).collect();
        let lo = ys.iter().copied().fold(f64::INFINITY, f64::min) / 3.0;
        let hi = ys.iter().copied().fold(0.0, f64::max) * 3.0;
        let font = ("DejaVu Sans, sans-serif", 16);
        let mut chart = ChartBuilder::on(area)
            .caption(title, font)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d((n_lo..n_hi).log_scale(), (lo..hi).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("particles N")
            .y_desc(what)
            .x_label_formatter(&|x| format!("{x:.0e}"))
            .y_label_formatter(&|y| format!("{y:.0e}"))
            .label_style(("DejaVu Sans, sans-serif", 13))
            .draw()?;
        for (i, (label, color)) in [("median over nodes", BLUE), ("largest", RED)]
            .into_iter()
            .enumerate()
        {
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .map(|r| (r.0, if i == 0 { r.1 } else { r.2 }))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("DejaVu Sans, sans-serif", 13))
            .draw()?;
    }
    root.present()?;
    Ok(())
}
