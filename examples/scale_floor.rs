//! What more particles buy the monitor: the surrogate's sampling floor and alarm
//! threshold, and the empirical keep-out risk's confidence interval, against the
//! particle count N, as the monitor computes them (`entropy::gaussian::NullLaw`,
//! `risk::binomial::wilson_interval`, at the scenarios' false-alarm rate 1e-3).
//!
//! - Floor: E[R_MC] of the Gaussian KLD of N exact draws in 6 dimensions (about
//!   27 / (2N)); threshold: its (1 - 1e-3) quantile, the margin the alarm rule adds
//!   to the bound. Where the bound (1e-5 to 1e-3 nats over the paper scenario's first
//!   days) is below them, the surrogate cannot be told from sampling noise.
//! - Empirical risk: the Wilson interval of k = round(p N) particles in the ball for
//!   a true risk p = 1e-4 (the paper's keep-out risk scale) and 1e-6.
//!
//! `cargo run --release --example scale_floor -- docs/scale` writes `floor.png`,
//! `floor.svg` and `floor.md` (the table) there.

use std::path::PathBuf;

use klguard::entropy::gaussian::NullLaw;
use klguard::risk::binomial::wilson_interval;
use plotters::prelude::*;

const ALPHA: f64 = 1e-3;
const FAMILY: &str = "DejaVu Sans, sans-serif";

struct Row {
    n: u64,
    floor: f64,
    threshold: f64,
    /// (k, low, high) for each risk of `RISKS`.
    risk: Vec<(u64, f64, f64)>,
}

const RISKS: [f64; 2] = [1e-4, 1e-6];

fn rows() -> Vec<Row> {
    (0..=25)
        .map(|i| {
            let n = 10f64.powf(3.0 + 0.2 * i as f64).round() as u64;
            let law = NullLaw::new(6, n).expect("the null law of n > 6 draws");
            let risk = RISKS
                .iter()
                .map(|&p| {
                    let k = (p * n as f64).round() as u64;
                    let [lo, hi] = wilson_interval(k, n, ALPHA).expect("k <= n");
                    (k, lo, hi)
                })
                .collect();
            Row {
                n,
                floor: law.mean(),
                threshold: law.upper_quantile(ALPHA).expect("the null law's quantile"),
                risk,
            }
        })
        .collect()
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    rows: &[Row],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let (left, right) = root.split_horizontally(root.dim_in_pixel().0 / 2);
    let lx = |n: u64| (n as f64).log10();
    let (x0, x1) = (3.0, 8.0);

    let mut c = ChartBuilder::on(&left)
        .caption("surrogate KLD: floor and alarm margin (6-D)", (FAMILY, 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, -9.0..-1.0)
        .map_err(e)?;
    c.configure_mesh()
        .x_desc("particles N")
        .y_desc("nats")
        .x_labels(6)
        .y_labels(9)
        .x_label_formatter(&|v| format!("1e{v:.0}"))
        .y_label_formatter(&|v| format!("1e{v:.0}"))
        .label_style((FAMILY, 13))
        .draw()
        .map_err(e)?;
    let floor: Vec<(f64, f64)> = rows.iter().map(|r| (lx(r.n), r.floor.log10())).collect();
    let thr: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (lx(r.n), r.threshold.log10()))
        .collect();
    c.draw_series(LineSeries::new(floor, BLUE.stroke_width(2)))
        .map_err(e)?
        .label("floor E[R_MC]")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLUE.stroke_width(2)));
    c.draw_series(LineSeries::new(thr, RED.stroke_width(2)))
        .map_err(e)?
        .label("alarm margin (1 - 1e-3 quantile)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], RED.stroke_width(2)));
    for (b, label) in [(-5.0, "bound 1e-5"), (-3.0, "bound 1e-3")] {
        c.draw_series(LineSeries::new(
            [(x0, b), (x1, b)],
            BLACK.mix(0.5).stroke_width(1),
        ))
        .map_err(e)?;
        c.draw_series([Text::new(label, (x0 + 0.1, b + 0.12), (FAMILY, 12))])
            .map_err(e)?;
    }
    c.configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FAMILY, 12))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()
        .map_err(e)?;

    let mut c = ChartBuilder::on(&right)
        .caption(
            "empirical keep-out risk: 99.9 % Wilson interval",
            (FAMILY, 18),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, -8.0..-1.0)
        .map_err(e)?;
    c.configure_mesh()
        .x_desc("particles N")
        .y_desc("risk")
        .x_labels(6)
        .y_labels(8)
        .x_label_formatter(&|v| format!("1e{v:.0}"))
        .y_label_formatter(&|v| format!("1e{v:.0}"))
        .label_style((FAMILY, 13))
        .draw()
        .map_err(e)?;
    for (j, (&p, colour)) in RISKS.iter().zip([BLUE, RED]).enumerate() {
        // The lower end is 0 while no particle is in the ball: drawn at the axis.
        let lo: Vec<(f64, f64)> = rows
            .iter()
            .map(|r| (lx(r.n), r.risk[j].1.max(1e-8).log10()))
            .collect();
        let hi: Vec<(f64, f64)> = rows
            .iter()
            .map(|r| (lx(r.n), r.risk[j].2.log10()))
            .collect();
        c.draw_series(LineSeries::new(hi, colour.stroke_width(2)))
            .map_err(e)?
            .label(format!("true risk {p:e}: interval"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2)));
        c.draw_series(LineSeries::new(lo, colour.stroke_width(2)))
            .map_err(e)?;
        c.draw_series(LineSeries::new(
            [(x0, p.log10()), (x1, p.log10())],
            colour.mix(0.5).stroke_width(1),
        ))
        .map_err(e)?;
    }
    c.configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FAMILY, 12))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()
        .map_err(e)?;
    root.present().map_err(e)
}

fn main() {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "docs/scale".into()),
    );
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("cannot make {}: {e}", dir.display()));
    let font = std::env::var("KLGUARD_FONT")
        .unwrap_or_else(|_| klguard::report::figures::DEFAULT_FONT.into());
    klguard::report::figures::load_font(std::path::Path::new(&font)).expect("the figure font");
    let rows = rows();

    let mut md = String::from(
        "| N | floor (nats) | alarm margin (nats) | risk 1e-4: k, 99.9 % interval | risk 1e-6: k, 99.9 % interval |\n| --- | --- | --- | --- | --- |\n",
    );
    for r in rows.iter().step_by(5) {
        md += &format!(
            "| {:.0e} | {:.3e} | {:.3e} |",
            r.n as f64, r.floor, r.threshold
        );
        for (k, lo, hi) in &r.risk {
            md += &format!(" {k}, [{lo:.2e}, {hi:.2e}] |");
        }
        md += "\n";
    }
    print!("{md}");
    std::fs::write(dir.join("floor.md"), &md).expect("floor.md written");

    let png = dir.join("floor.png");
    draw(
        BitMapBackend::new(&png, (1200, 480)).into_drawing_area(),
        &rows,
    )
    .unwrap_or_else(|e| panic!("{}: {e}", png.display()));
    let svg = dir.join("floor.svg");
    draw(
        SVGBackend::new(&svg, (1200, 480)).into_drawing_area(),
        &rows,
    )
    .unwrap_or_else(|e| panic!("{}: {e}", svg.display()));
    eprintln!("wrote {}, {} and floor.md", png.display(), svg.display());
}
