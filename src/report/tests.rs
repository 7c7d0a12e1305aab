//! Tests of the report: files round-trip exactly, the CSV has the documented columns,
//! the figures are real images of the documented size with their labels, the font
//! error names what to install, and the table fits 80 columns.

use std::path::{Path, PathBuf};

use super::csv::{columns, from_csv, to_csv};
use super::figures::{draw_all, load_font, FigureOptions, FONT_PACKAGE};
use super::json::{read_figdata, read_report, write_figdata, write_report};
use super::synthetic::paper_run;
use super::table::{sci7, table_header, table_legend, table_row, TABLE_WIDTH};
use super::*;

/// A scratch directory; with KLGUARD_KEEP_FIGURES=DIR the figures test writes there
/// instead (to look at them).
fn scratch() -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var_os("KLGUARD_KEEP_FIGURES") {
        Some(d) if !d.is_empty() => (None, PathBuf::from(d)),
        _ => {
            let t = tempfile::tempdir().expect("tempdir");
            let p = t.path().to_path_buf();
            (Some(t), p)
        }
    }
}

/// The synthetic run, with lambda* infinite (bound 1) for the largest gamma at nodes
/// 60..64, as happens where R >= ln 1/p: exercises the `None` path everywhere.
fn run_with_infinite_lambda() -> (Report, FigureData) {
    let (mut report, data) = paper_run();
    let g = report.gammas.len() - 1;
    for v in &mut report.nodes[60..64] {
        v.lambda_star_ball[g] = None;
        v.risk_bound_ball[g] = 1.0;
    }
    (report, data)
}

#[test]
fn report_json_round_trips_exactly_and_deterministically() {
    let (report, data) = run_with_infinite_lambda();
    let dir = tempfile::tempdir().unwrap();
    let path = write_report(dir.path(), &report).unwrap();
    let first = std::fs::read(&path).unwrap();
    let back = read_report(dir.path()).unwrap();
    assert_eq!(back, report, "report.json must give back the exact report");
    write_report(dir.path(), &back).unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        first,
        "same report, same bytes"
    );
    // An infinite lambda* is written as null, never as a number.
    let text = String::from_utf8(first).unwrap();
    let n_inf: usize = report
        .nodes
        .iter()
        .map(|v| v.lambda_star_ball.iter().filter(|l| l.is_none()).count())
        .sum();
    assert!(n_inf > 0, "the fixture should exercise infinite lambda*");
    assert!(text.contains("null"));
    // The klguard that wrote it.
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["klguard"]["version"], crate::version::VERSION);
    assert_eq!(v["klguard"]["commit"].as_str(), crate::version::GIT_COMMIT);

    write_figdata(dir.path(), &data).unwrap();
    assert_eq!(read_figdata(dir.path()).unwrap().as_ref(), Some(&data));
    let empty = tempfile::tempdir().unwrap();
    assert_eq!(read_figdata(empty.path()).unwrap(), None);
    // Fallback: the plan alone, as guidance writes it, with its chaser.
    std::fs::write(empty.path().join(PLAN_JSON), data.plan.to_json().unwrap()).unwrap();
    let d = read_figdata(empty.path()).unwrap().unwrap();
    assert_eq!(d.plan, data.plan);
    assert_eq!(d.chaser, data.chaser);
    assert!(!d.chaser.is_empty() && d.snapshots.is_empty());
}

#[test]
fn non_finite_numbers_are_refused_by_name() {
    let (mut report, _) = paper_run();
    report.nodes[17].risk_surrogate_ball = f64::NAN;
    let dir = tempfile::tempdir().unwrap();
    let err = write_report(dir.path(), &report).unwrap_err().to_string();
    assert!(
        err.contains("k=17") && err.contains("risk_surrogate_ball"),
        "{err}"
    );
    assert!(!dir.path().join(REPORT_JSON).exists());

    let (mut report, _) = paper_run();
    report.nodes[3].kld_bound.pop();
    let err = to_csv(&report).unwrap_err().to_string();
    assert!(err.contains("k=3") && err.contains("kld_bound"), "{err}");

    let (_, mut data) = paper_run();
    data.snapshots[1].positions[5][2] = f64::INFINITY;
    let err = write_figdata(dir.path(), &data).unwrap_err().to_string();
    assert!(err.contains("snapshots[1].positions[5]"), "{err}");
}

#[test]
fn nodes_csv_has_the_documented_columns_and_round_trips() {
    let (report, _) = run_with_infinite_lambda();
    let ng = report.gammas.len();
    let text = to_csv(&report).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), report.nodes.len() + 1);
    // k, t_tu, t_days + 2 per-gamma KLD blocks + 3 KLD scalars + 4 non-Gaussian
    // numbers, its error text and its calibration + 4 risks + the CI's 2 + 4
    // per-gamma risk blocks + flags + the plan version and the re-plan's reason.
    let ncol = 3 + 2 * ng + 3 + 6 + 4 + 2 + 4 * ng + 1 + 2;
    assert_eq!(columns(&report.gammas).len(), ncol);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l.split(',').count(), ncol, "line {}", i + 1);
    }
    let header: Vec<&str> = lines[0].split(',').collect();
    for name in [
        "kld_bound_g1.5",
        "kld_bound_g2",
        "kld_bound_g10",
        "kld_bound_fine_g5",
        "risk_bound_ball_g1.5",
        "lambda_star_ball_g10",
        "risk_bound_halfspace_g2",
        "lambda_star_halfspace_g5",
        "kld_nongaussian",
        "kld_truth_estimate_se",
        "kld_nongaussian_calibration",
        "risk_empirical_ci_high",
        "plan_version",
        "replan",
    ] {
        assert!(header.contains(&name), "missing column {name}");
    }
    // t_days is t_tu in days.
    let k = 40;
    let f: Vec<&str> = lines[k + 1].split(',').collect();
    let t_days: f64 = f[2].parse().unwrap();
    let expect = report.nodes[k].t_tu * report.plan.units.tu_s / 86_400.0;
    assert!((t_days - expect).abs() <= 1e-12 * expect);

    let (gammas, back) = from_csv(&text, "nodes.csv").unwrap();
    assert_eq!(gammas, report.gammas);
    assert_eq!(
        back, report.nodes,
        "nodes.csv must give back the exact verdicts"
    );
    assert!(text.contains(",inf,") || text.contains(",inf\n"));

    let bad = text.replacen(",inf,", ",oops,", 1);
    let err = from_csv(&bad, "nodes.csv").unwrap_err().to_string();
    assert!(
        err.contains("nodes.csv:") && err.contains("lambda_star_ball"),
        "{err}"
    );
}

/// Width, height and RGB(A) pixels of a PNG, by decoding it.
fn decode_png(path: &Path) -> (u32, u32, usize, Vec<u8>) {
    let f = std::fs::File::open(path).unwrap();
    let mut r = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width, info.height, info.color_type.samples(), buf)
}

fn has_colour(px: &[u8], ch: usize, c: (u8, u8, u8)) -> usize {
    px.chunks(ch)
        .filter(|p| p[0] == c.0 && p[1] == c.1 && p[2] == c.2)
        .count()
}

#[test]
fn figures_are_real_images_with_labels() {
    let (report, data) = run_with_infinite_lambda();
    let (_keep, dir) = scratch();
    let files = write_all(&dir, &report, Some(&data)).unwrap();
    let figs = dir.join(FIGURES_DIR);
    let expected = [
        ("fig1_orbit", (800, 920)),
        ("fig2_kld", (800, 560)),
        ("fig3_risk", (800, 600)),
        ("fig4_lambda", (800, 520)),
        ("fig5_bound_vs_lambda", (800, 540)),
    ];
    for (stem, (w, h)) in expected {
        let png = figs.join(format!("{stem}.png"));
        assert!(files.contains(&png), "{stem}.png not reported as written");
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{stem}: not a PNG");
        let (pw, ph, ch, px) = decode_png(&png);
        assert_eq!((pw, ph), (w, h), "{stem}: size");
        // Non-trivial: a white page with a real amount of ink, and many colours
        // (antialiased text and lines), not a blank or a solid fill.
        let n = (pw * ph) as usize;
        let white = has_colour(&px, ch, (255, 255, 255));
        let ink = n - white;
        assert!(white > n / 3, "{stem}: background is not white");
        assert!(ink > n / 50, "{stem}: almost nothing drawn ({ink} px)");
        let mut colours: Vec<[u8; 3]> = px.chunks(ch).map(|p| [p[0], p[1], p[2]]).collect();
        colours.sort_unstable();
        colours.dedup();
        assert!(colours.len() > 50, "{stem}: only {} colours", colours.len());
    }
    // The series that must be there, by their exact colours.
    let (_, _, ch, px) = decode_png(&figs.join("fig2_kld.png"));
    assert!(
        has_colour(&px, ch, (213, 94, 0)) > 200,
        "surrogate line missing"
    );
    let (_, _, ch, px) = decode_png(&figs.join("fig3_risk.png"));
    assert!(
        has_colour(&px, ch, (204, 121, 167)) > 200,
        "tolerance line missing"
    );
    let (_, _, ch, px) = decode_png(&figs.join("fig1_orbit.png"));
    assert!(
        has_colour(&px, ch, (0, 114, 178)) > 200,
        "chaser track missing"
    );

    let labels = [
        (
            "fig1_orbit",
            &[
                "x from the Moon [10³ km]",
                "y [10³ km]",
                "Δx [km]",
                "Δy [km]",
            ][..],
        ),
        (
            "fig2_kld",
            &[
                "time [days]",
                "relative entropy [nats]",
                "γ = 1.5",
                "surrogate truth",
            ],
        ),
        (
            "fig3_risk",
            &[
                "time [days]",
                "probability of violation",
                "tolerance ε = 0.01",
            ],
        ),
        (
            "fig4_lambda",
            &["time [days]", "λ* [dimensionless]", "γ = 10"],
        ),
        (
            "fig5_bound_vs_lambda",
            &["λ [dimensionless]", "risk bound B(λ)", "R = 10⁻¹"],
        ),
    ];
    for (stem, want) in labels {
        let svg = std::fs::read_to_string(figs.join(format!("{stem}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{stem}.svg");
        assert!(
            svg.contains(r#"font-family="DejaVu Sans, sans-serif""#),
            "{stem}.svg"
        );
        for l in want {
            assert!(svg.contains(l), "{stem}.svg lacks the label `{l}`");
        }
    }

    // Redrawing from the files alone gives the same pictures.
    let first = std::fs::read(figs.join("fig3_risk.png")).unwrap();
    std::fs::remove_dir_all(&figs).unwrap();
    redraw(&dir).unwrap();
    assert_eq!(std::fs::read(figs.join("fig3_risk.png")).unwrap(), first);
    assert!(figs.join("fig1_orbit.svg").exists());
}

#[test]
fn orbit_figure_without_chaser_or_particles() {
    let (report, mut data) = paper_run();
    data.chaser.clear();
    data.snapshots.clear();
    let (_keep, dir) = scratch();
    let dir = dir.join("plan-only");
    draw_all(&report, Some(&data), &dir, &FigureOptions::default()).unwrap();
    let png = dir.join(FIGURES_DIR).join("fig1_orbit.png");
    let (w, h, ch, px) = decode_png(&png);
    assert_eq!((w, h), (800, 600));
    // The reference is drawn (black), the chaser colour is absent.
    assert!(has_colour(&px, ch, (0, 0, 0)) > 500);
    assert_eq!(has_colour(&px, ch, (0, 114, 178)), 0);
    let svg = std::fs::read_to_string(png.with_extension("svg")).unwrap();
    assert!(
        !svg.contains("Δx [km]"),
        "no particle panels without particles"
    );
}

#[test]
fn missing_font_is_named_with_its_package() {
    let missing = Path::new("/nonexistent/fonts/DejaVuSans.ttf");
    let err = load_font(missing).unwrap_err().to_string();
    assert!(err.contains("/nonexistent/fonts/DejaVuSans.ttf"), "{err}");
    assert!(err.contains(FONT_PACKAGE), "{err}");
    let (report, _) = paper_run();
    let dir = tempfile::tempdir().unwrap();
    let opts = FigureOptions {
        font: missing.to_path_buf(),
    };
    let err = draw_all(&report, None, dir.path(), &opts)
        .unwrap_err()
        .to_string();
    assert!(err.contains("fonts-dejavu-core"), "{err}");
    // A file that is not a font is refused too.
    let junk = dir.path().join("junk.ttf");
    std::fs::write(&junk, b"not a font").unwrap();
    let err = load_font(&junk).unwrap_err().to_string();
    assert!(
        err.contains("junk.ttf") && err.contains("not a TrueType"),
        "{err}"
    );
}

#[test]
fn table_fits_80_columns_and_shows_the_flags() {
    let (report, _) = paper_run();
    let u = report.plan.units;
    let header = table_header();
    assert!(header.chars().count() <= TABLE_WIDTH, "{header}");
    for line in table_legend().lines() {
        assert!(line.chars().count() <= TABLE_WIDTH, "legend: {line}");
    }
    // A node with every flag set is the widest possible row.
    let mut v = report.nodes[127].clone();
    v.flags = crate::verdict::Flag::ALL.to_vec();
    v.kld_surrogate = -1.234e-300;
    let row = table_row(&v, &u, &report.gammas);
    assert!(row.chars().count() <= TABLE_WIDTH, "{row}");
    assert!(row.ends_with("SBRBNTSNENETTBNB"), "{row}");
    // Fewer flags are spaced; an unavailable truth estimate is a dash.
    v.flags.truncate(3);
    v.kld_truth_estimate = None;
    let row = table_row(&v, &u, &report.gammas);
    assert!(row.ends_with("SB RB NT"), "{row}");
    assert_eq!(row.split_whitespace().nth(4), Some("-"), "{row}");
    for v in &report.nodes {
        let row = table_row(v, &u, &report.gammas);
        assert!(row.chars().count() <= TABLE_WIDTH, "{row}");
        // Time column is the node's time in days.
        let t: f64 = row.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert!((t - v.t_tu * u.tu_days()).abs() <= 0.005 + 1e-12, "{row}");
    }
    // The eight number columns end where their headings end.
    let ends = |s: &str| -> Vec<usize> {
        let b = s.as_bytes();
        (0..b.len())
            .filter(|&i| b[i] != b' ' && (i + 1 == b.len() || b[i + 1] == b' '))
            .take(8)
            .collect()
    };
    for v in &report.nodes {
        let row = table_row(v, &u, &report.gammas);
        assert_eq!(ends(&row), ends(&header), "{row}");
    }
}

#[test]
fn summary_lines_count_the_flags_and_fit() {
    let (report, _) = paper_run();
    let text = super::table::summary_lines(&report);
    for l in text.lines() {
        assert!(l.chars().count() <= TABLE_WIDTH, "{l}");
    }
    assert!(text.starts_with("nodes 150/150, complete"), "{text}");
    // Flag counts agree with the report's own summary.
    for f in crate::verdict::Flag::ALL {
        let n = report
            .summary
            .flag_counts
            .get(f.name())
            .copied()
            .unwrap_or(0);
        let item = format!("{} {n}", f.abbrev());
        assert!(text.contains(&item), "{item} missing in {text}");
    }
    // The peak nominal risk is the conjunction's, late in the period.
    let line = text
        .lines()
        .find(|l| l.contains("nominal ball risk"))
        .unwrap();
    let t: f64 = line
        .split("t = ")
        .nth(1)
        .unwrap()
        .trim_end_matches(" d")
        .parse()
        .unwrap();
    let peak = report
        .nodes
        .iter()
        .max_by(|a, b| a.risk_nominal_ball.total_cmp(&b.risk_nominal_ball))
        .unwrap();
    assert!(
        (t - peak.t_tu * report.plan.units.tu_days()).abs() < 0.006,
        "{line}"
    );
}

#[test]
fn sci7_is_fixed_width_and_reads_back() {
    for x in [
        1.0, 9.96e-5, 1.234e-12, 5.5e3, -2.5e-7, 3.3e-99, 0.999, 9.949e99,
    ] {
        let s = sci7(x);
        assert!(s.chars().count() <= 7, "{x}: `{s}`");
        let y: f64 = s.parse().unwrap();
        // Two significant digits (one for negatives).
        let tol = if x < 0.0 { 0.21 } else { 0.051 };
        assert!(((y - x) / x).abs() < tol, "{x} printed as {s}");
    }
    assert_eq!(sci7(0.0), "0");
    assert_eq!(sci7(1e-200), "<1e-99");
    assert_eq!(sci7(9.96e-5), "1.0e-04");
}

#[test]
fn ellipse_is_the_three_sigma_contour() {
    let (a, b, c) = (4.0e6, -1.2e6, 1.0e6);
    let det = a * c - b * b;
    for (x, y) in super::figures::test_ellipse((10.0, -5.0), a, b, c, 3.0) {
        let (dx, dy) = (x - 10.0, y + 5.0);
        // Mahalanobis distance squared with the inverse [[c, -b], [-b, a]] / det.
        let m2 = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det;
        assert!((m2 - 9.0).abs() < 1e-9, "{m2}");
    }
}

#[test]
fn log_axis_clamps_and_line_runs_break_at_gaps() {
    let ax = super::figures::test_log_axis([0.0, 1e-300, 3e-5, 2e-2], 3.0, 8.0, Some(0.0));
    // Top decade 10⁻¹ (from 2e-2), eight decades below it; 1e-300 and 0 clamp.
    assert_eq!((ax.0, ax.1), (-9.0, -1.0));
    let runs = super::figures::test_runs(vec![
        (0, 0.0, Some(1.0)),
        (1, 1.0, Some(2.0)),
        (2, 2.0, None),
        (3, 3.0, Some(3.0)),
        (5, 5.0, Some(4.0)),
        (6, 6.0, Some(5.0)),
    ]);
    assert_eq!(
        runs.iter().map(|r| r.len()).collect::<Vec<_>>(),
        vec![2, 1, 2]
    );
}

/// A particle at (1e308, -1e308, 0) is refused by name on writing and before drawing
/// (it once made plotters panic on a NaN axis range); drawing leaves no figure and no
/// temporary file behind.
#[test]
fn a_far_point_is_refused_by_name_and_draws_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (report, mut data) = paper_run();
    data.snapshots[0].positions[3] = [1e308, -1e308, 0.0];
    let err = write_figdata(dir.path(), &data).unwrap_err().to_string();
    assert!(
        err.contains("snapshots[0].positions[3]") && err.contains("beyond"),
        "{err}"
    );
    let err = draw_all(&report, Some(&data), dir.path(), &FigureOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("snapshots[0].positions[3]"), "{err}");
    let figures = dir.path().join(FIGURES_DIR);
    let left: Vec<_> = std::fs::read_dir(&figures)
        .map(|d| d.map(|e| e.unwrap().file_name()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "{left:?}");
}

/// A run's outputs are removed before it writes (what is absent is no error), and
/// report.json and figdata.json of different runs are refused together by name.
#[test]
fn outputs_of_an_earlier_run_are_removed_and_two_runs_files_are_not_mixed() {
    use crate::report::{remove_outputs, same_run, MONITOR_OUTPUTS};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("report.json"), "{}").unwrap();
    std::fs::write(d.join("nodes.csv"), "").unwrap();
    std::fs::create_dir(d.join("figures")).unwrap();
    std::fs::write(d.join("figures/fig.png"), "").unwrap();
    std::fs::write(d.join("plan.json"), "{}").unwrap();
    remove_outputs(d, &MONITOR_OUTPUTS).unwrap();
    let mut left: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["plan.json"]);
    remove_outputs(d, &MONITOR_OUTPUTS).unwrap();

    let (mut report, mut data) = super::synthetic::paper_run();
    report.run_token = "00000000000000aa".into();
    data.run_id = report.run_id.clone();
    data.run_token = report.run_token.clone();
    same_run(d, &report, &data).unwrap();
    data.run_token = "00000000000000bb".into();
    let e = same_run(d, &report, &data).unwrap_err().to_string();
    assert!(e.contains("figdata.json"), "{e}");
    assert!(e.contains("token 00000000000000bb"), "{e}");
    assert!(e.contains("different runs"), "{e}");
    // Files that do not say which run they are of (older files, plan.json's data)
    // are not refused.
    data.run_token.clear();
    same_run(d, &report, &data).unwrap();
}

/// The synthetic run re-planned at nodes 40, 80 and 120: each node from a version's
/// first node on under that version, the reason at its first node, the versions in
/// report.json's plan summary and in figdata.json.
fn replanned_run() -> (Report, FigureData) {
    let (mut report, mut data) = paper_run();
    let firsts = [40, 80, 120];
    for v in &mut report.nodes {
        v.plan_version = firsts.iter().filter(|&&f| f <= v.k).count();
        v.replan = firsts
            .contains(&v.k)
            .then(|| format!("node {}: a reason", v.k));
    }
    let sdp = report.plan.sdp.clone();
    report.plan.versions = std::iter::once(0)
        .chain(firsts)
        .enumerate()
        .map(|(version, first)| VersionSummary {
            version,
            first,
            replan: (version > 0).then(|| format!("node {first}: a reason")),
            r0: 1e-3 * version as f64,
            sdp: SdpSummary {
                iterations: 20 + version as u32,
                objective: sdp.objective * (1.0 + 0.1 * version as f64),
                ..sdp.clone()
            },
        })
        .collect();
    data.versions = firsts
        .iter()
        .enumerate()
        .map(|(i, &first)| VersionStart {
            version: i + 1,
            first,
        })
        .collect();
    (report, data)
}

/// The plan summary of a re-planned run lists every version and reads back exactly;
/// a run of one plan writes no `versions` (its report keeps its bytes).
#[test]
fn the_plan_summary_lists_every_version_of_a_replanned_run() {
    let dir = tempfile::tempdir().unwrap();
    let (report, _) = replanned_run();
    write_report(dir.path(), &report).unwrap();
    let back = read_report(dir.path()).unwrap();
    assert_eq!(back.plan.versions, report.plan.versions);
    let text = std::fs::read_to_string(dir.path().join(REPORT_JSON)).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let versions = json["plan"]["versions"].as_array().unwrap();
    assert_eq!(versions.len(), 4);
    assert_eq!(versions[2]["first"], 80);
    assert_eq!(versions[2]["replan"], "node 80: a reason");
    assert!(versions[0]["replan"].is_null());
    assert_eq!(versions[3]["sdp"]["iterations"], 23);
    let (plain, _) = paper_run();
    write_report(dir.path(), &plain).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(REPORT_JSON)).unwrap())
            .unwrap();
    assert!(json["plan"].get("versions").is_none(), "{}", json["plan"]);
}

/// The x of each vertical one-pixel vermillion line of an SVG (the re-plans' marks).
fn vertical_marks(svg: &str) -> Vec<f64> {
    let mut xs = Vec::new();
    for el in svg.split("<polyline").skip(1) {
        let el = &el[..el.find("/>").unwrap_or(el.len())];
        if !(el.contains(r##"stroke="#D55E00""##) && el.contains(r#"stroke-width="1""#)) {
            continue;
        }
        let Some(pts) = el
            .split("points=\"")
            .nth(1)
            .and_then(|p| p.split('"').next())
        else {
            continue;
        };
        let p: Vec<(f64, f64)> = pts
            .split_whitespace()
            .filter_map(|xy| {
                let (x, y) = xy.split_once(',')?;
                Some((x.parse().ok()?, y.parse().ok()?))
            })
            .collect();
        if p.len() == 2 && p[0].0 == p[1].0 && p[0].1 != p[1].1 {
            xs.push(p[0].0);
        }
    }
    xs
}

/// Figs. 2 to 4 mark each re-plan's first node, as Fig. 1 does, with its legend
/// entry, at the node's time (the marks lie on one linear time axis); the same
/// figures are redrawn from the files, with figdata.json and without it (then from
/// report.json's plan versions). A run of one plan draws no mark.
#[test]
fn the_time_series_mark_each_replan_at_its_first_node() {
    let (report, data) = replanned_run();
    let (_keep, dir) = scratch();
    let dir = dir.join("replanned");
    write_all(&dir, &report, Some(&data)).unwrap();
    let figs = dir.join(FIGURES_DIR);
    let series = ["fig2_kld", "fig3_risk", "fig4_lambda"];
    let t = |k: usize| report.nodes[k].t_tu;
    let drawn: Vec<Vec<u8>> = series
        .iter()
        .map(|stem| std::fs::read(figs.join(format!("{stem}.png"))).unwrap())
        .collect();
    let orbit = std::fs::read_to_string(figs.join("fig1_orbit.svg")).unwrap();
    for (v, f) in [(1, 40), (2, 80), (3, 120)] {
        let label = format!("re-plan: version {v} from node {f}");
        assert!(orbit.contains(&label), "fig1_orbit.svg lacks `{label}`");
    }
    for stem in series {
        let svg = std::fs::read_to_string(figs.join(format!("{stem}.svg"))).unwrap();
        let label = "re-plans v1 to v3 from nodes 40, 80, 120";
        assert!(svg.contains(label), "{stem}.svg lacks `{label}`");
        for v in 1..=3 {
            let mark = format!("\n  v{v}\n</text>");
            assert!(svg.contains(&mark), "{stem}.svg: no v{v} mark");
        }
        let xs = vertical_marks(&svg);
        assert_eq!(xs.len(), 3, "{stem}: {xs:?}");
        // x = a + b t: equal pixels per unit time between the marks, within the
        // rounding of a pixel.
        let b1 = (xs[1] - xs[0]) / (t(80) - t(40));
        let b2 = (xs[2] - xs[1]) / (t(120) - t(80));
        assert!(
            b1 > 0.0 && ((b1 - b2) / b1).abs() < 2.0 / (xs[2] - xs[0]),
            "{stem}: {xs:?}"
        );
    }
    // klguard report DIR: from figdata.json, then from report.json alone.
    let redrawn = |why: &str| {
        std::fs::remove_dir_all(&figs).unwrap();
        redraw(&dir).unwrap();
        for (stem, first) in series.iter().zip(&drawn) {
            let again = std::fs::read(figs.join(format!("{stem}.png"))).unwrap();
            assert!(&again == first, "{stem}.png redrawn {why} differs");
        }
    };
    redrawn("from figdata.json");
    std::fs::remove_file(dir.join(FIGDATA_JSON)).unwrap();
    redrawn("from report.json");

    // The same run without its re-plans: no mark, no entry.
    let (plain, plain_data) = paper_run();
    let pdir = dir.with_file_name("one-plan");
    write_all(&pdir, &plain, Some(&plain_data)).unwrap();
    for (stem, marked) in series.iter().zip(&drawn) {
        let svg =
            std::fs::read_to_string(pdir.join(FIGURES_DIR).join(format!("{stem}.svg"))).unwrap();
        assert!(!svg.contains("re-plan"), "{stem}");
        assert!(vertical_marks(&svg).is_empty(), "{stem}");
        let png = std::fs::read(pdir.join(FIGURES_DIR).join(format!("{stem}.png"))).unwrap();
        assert!(&png != marked, "{stem}: the marks drew nothing");
    }
}
