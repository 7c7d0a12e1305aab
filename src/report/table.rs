//! The monitor's live per-node table for terminals, 80 columns wide.
//!
//! One line per node: node, time in days, the smallest relative-entropy bound over
//! the gammas (the one the alarms compare with), the surrogate KLD, the truth
//! estimate (surrogate + non-Gaussian part; `-` where unavailable), the keep-out
//! ball risk nominal / empirical, the worst robust ball bound over the gammas, and
//! the flags' two letters ([`Flag::abbrev`]; run together when all of them would
//! not fit). Numbers use a fixed 7-character scientific form (`1.2e-05`); magnitudes
//! outside 1e-99..1e99 print as `<1e-99` / `>1e+99`, zero as `0`, so columns never
//! shift. Plain text, no colour or cursor control: it reads the same in a log file.

use super::Report;
use crate::units::Units;
use crate::verdict::{Flag, Verdict};

/// Width of every line the table prints.
pub const TABLE_WIDTH: usize = 80;

/// A number in exactly 7 characters or fewer (right-aligned by the caller).
pub fn sci7(x: f64) -> String {
    if x == 0.0 {
        return "0".into();
    }
    if !x.is_finite() {
        return format!("{x}");
    }
    let a = x.abs();
    let sign = if x < 0.0 { "-" } else { "" };
    if a < 1e-99 {
        return format!("{sign}<1e-99");
    }
    if a >= 9.95e99 {
        return format!("{sign}>1e+99");
    }
    // Round to 2 significant digits (1 for negatives, which need the sign's column)
    // before splitting, so 9.96e-5 prints as 1.0e-04, not 10.0e-05.
    let s = if x < 0.0 {
        format!("{a:.0e}")
    } else {
        format!("{a:.1e}")
    };
    let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
    let e: i32 = e.parse().unwrap_or(0);
    let esign = if e < 0 { '-' } else { '+' };
    format!("{sign}{m}e{esign}{:02}", e.abs())
}

fn max_of(xs: &[f64]) -> f64 {
    xs.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

fn min_of(xs: &[f64]) -> f64 {
    xs.iter().copied().fold(f64::INFINITY, f64::min)
}

/// The header line.
pub fn table_header() -> String {
    format!(
        "{:>4} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {}",
        "k", "t[d]", "R_bnd", "R_sur", "R_tru", "P_nom", "P_emp", "B_rob", "flags"
    )
}

/// One node's line. `gammas` names the bound columns' gamma when they disagree in
/// length with the verdict (a malformed verdict prints `?` rather than a wrong number).
pub fn table_row(v: &Verdict, units: &Units, gammas: &[f64]) -> String {
    let per_gamma = |xs: &[f64], f: fn(&[f64]) -> f64| {
        if xs.is_empty() || xs.len() != gammas.len() {
            "?".to_string()
        } else {
            sci7(f(xs))
        }
    };
    let flags: Vec<&str> = Flag::ALL
        .iter()
        .filter(|f| v.flags.contains(f))
        .map(|f| f.abbrev())
        .collect();
    let days = v.t_tu * units.tu_days();
    let t = if (0.0..1e3).contains(&days) {
        format!("{days:.2}")
    } else {
        sci7(days)
    };
    let line = |sep: &str| {
        format!(
            "{:>4} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {}",
            v.k,
            t,
            per_gamma(&v.kld_bound, min_of),
            sci7(v.kld_surrogate),
            v.kld_truth_estimate.map_or_else(|| "-".to_string(), sci7),
            sci7(v.risk_nominal_ball),
            sci7(v.risk_empirical),
            per_gamma(&v.risk_bound_ball, max_of),
            flags.join(sep)
        )
        .trim_end()
        .to_string()
    };
    let spaced = line(" ");
    if spaced.chars().count() <= TABLE_WIDTH {
        spaced
    } else {
        line("")
    }
}

/// The legend: what the columns and the flag abbreviations mean (several lines,
/// each at most 80 columns).
pub fn table_legend() -> String {
    let mut lines = vec![
        "R_bnd: smallest KLD bound over gammas  R_sur: surrogate KLD (Gaussian fit of MC)"
            .to_string(),
        "R_tru: truth estimate, R_sur + k-NN non-Gaussian part (- without particle cloud)"
            .to_string(),
        "P_nom/P_emp: keep-out risk nominal/empirical  B_rob: worst robust ball bound".to_string(),
    ];
    for (i, pair) in Flag::ALL.chunks(2).enumerate() {
        let lead = if i == 0 { "flags:" } else { "" };
        let cells: Vec<String> = pair
            .iter()
            .map(|f| format!("{} {:<31}", f.abbrev(), f.meaning()))
            .collect();
        lines.push(
            format!("{lead:<6} {}", cells.join(" "))
                .trim_end()
                .to_string(),
        );
    }
    lines.push("       (SB, TB beyond sampling noise; EN, ET beyond the empirical CI;".into());
    lines.push("       NB: the truth estimate's upper confidence limit reaches the tight".into());
    lines.push("       fraction of R_bnd)".into());
    lines.join("\n")
}

/// A per-node quantity summarized over the run.
type Metric = fn(&Verdict) -> f64;

/// The run's closing lines (each at most 80 columns): nodes received, flag counts,
/// and where the largest KLD bound, nominal risk and robust bound occur.
pub fn summary_lines(report: &Report) -> String {
    let s = &report.summary;
    let d = report.plan.units.tu_days();
    let mut lines = vec![format!(
        "nodes {}/{}{}{}",
        s.nodes_received,
        s.nodes_expected,
        if s.complete {
            ", complete"
        } else {
            ", INCOMPLETE"
        },
        if s.rejected.is_empty() {
            String::new()
        } else {
            format!(", {} messages rejected", s.rejected.len())
        }
    )];
    let counts: Vec<String> = Flag::ALL
        .iter()
        .map(|f| {
            let n = report.nodes.iter().filter(|v| v.flags.contains(f)).count();
            format!("{} {n}", f.abbrev())
        })
        .collect();
    // Two lines of four, so that eight flags fit 80 columns.
    for (i, part) in counts.chunks(4).enumerate() {
        let lead = if i == 0 { "flags (nodes):" } else { "" };
        lines.push(format!("{lead:<14} {}", part.join(", ")));
    }
    let argmax = |f: &dyn Fn(&Verdict) -> f64| {
        report
            .nodes
            .iter()
            .map(|v| (f(v), v.t_tu * d))
            .filter(|(x, _)| x.is_finite())
            .max_by(|a, b| a.0.total_cmp(&b.0))
    };
    let items: [(&str, Metric); 6] = [
        ("largest KLD bound", |v| max_of(&v.kld_bound)),
        ("largest surrogate KLD", |v| v.kld_surrogate),
        ("largest non-Gaussian part", |v| {
            v.kld_nongaussian.unwrap_or(f64::NAN)
        }),
        ("largest truth estimate", |v| {
            v.kld_truth_estimate.unwrap_or(f64::NAN)
        }),
        ("largest nominal ball risk", |v| v.risk_nominal_ball),
        ("largest robust ball bound", |v| max_of(&v.risk_bound_ball)),
    ];
    for (name, f) in items {
        if let Some((x, t)) = argmax(&f) {
            lines.push(format!("{name:<26} {:>7} at t = {t:.2} d", sci7(x)));
        }
    }
    lines.join("\n")
}
