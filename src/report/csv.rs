//! DIR/nodes.csv: one row per node with every field of the verdict (SPEC 6 to 8).
//!
//! Columns, in order: `k, t_tu, t_days`, then per gamma `kld_bound_g<γ>`, then
//! `kld_bound_fine_g<γ>`, then `kld_surrogate, kld_floor, kld_threshold,
//! risk_nominal_halfspace, risk_nominal_ball, risk_surrogate_ball, risk_empirical,
//! risk_empirical_ci_low, risk_empirical_ci_high`, then per gamma `risk_bound_ball_g<γ>`,
//! `lambda_star_ball_g<γ>`, `risk_bound_halfspace_g<γ>`, and last `flags`.
//! `<γ>` is the gamma in Rust's shortest form (1.5, 2, 10). Numbers are written in
//! their shortest round-trip form, so reading the file gives back the exact values.
//! An infinite lambda* (no finite minimizer, SPEC 7) is written `inf`. Flags are their
//! snake_case names joined by `;` (empty when none), so no field ever needs quoting.

use std::path::{Path, PathBuf};

use super::json::{check_report, write_atomic};
use super::{Report, NODES_CSV};
use crate::error::{Error, Result};
use crate::units::Units;
use crate::verdict::{Flag, Verdict};

/// Every flag, in declaration order (the order used in CSV and tables).
pub const ALL_FLAGS: [Flag; 6] = [
    Flag::SurrogateExceedsBound,
    Flag::RobustBoundExceedsTolerance,
    Flag::NominalExceedsTolerance,
    Flag::SurrogateRiskExceedsNominal,
    Flag::EmpiricalRiskExceedsNominal,
    Flag::EmpiricalExceedsTolerance,
];

/// The snake_case name of a flag, as in report.json.
pub fn flag_name(f: Flag) -> &'static str {
    match f {
        Flag::SurrogateExceedsBound => "surrogate_exceeds_bound",
        Flag::RobustBoundExceedsTolerance => "robust_bound_exceeds_tolerance",
        Flag::NominalExceedsTolerance => "nominal_exceeds_tolerance",
        Flag::SurrogateRiskExceedsNominal => "surrogate_risk_exceeds_nominal",
        Flag::EmpiricalRiskExceedsNominal => "empirical_risk_exceeds_nominal",
        Flag::EmpiricalExceedsTolerance => "empirical_exceeds_tolerance",
    }
}

fn flag_from_name(s: &str) -> Option<Flag> {
    ALL_FLAGS.into_iter().find(|f| flag_name(*f) == s)
}

/// The column names for a list of gammas.
pub fn columns(gammas: &[f64]) -> Vec<String> {
    let per = |name: &'static str| gammas.iter().map(move |g| format!("{name}_g{g}"));
    let mut c: Vec<String> = ["k", "t_tu", "t_days"].map(String::from).into();
    c.extend(per("kld_bound"));
    c.extend(per("kld_bound_fine"));
    c.extend(
        [
            "kld_surrogate",
            "kld_floor",
            "kld_threshold",
            "risk_nominal_halfspace",
            "risk_nominal_ball",
            "risk_surrogate_ball",
            "risk_empirical",
            "risk_empirical_ci_low",
            "risk_empirical_ci_high",
        ]
        .map(String::from),
    );
    c.extend(per("risk_bound_ball"));
    c.extend(per("lambda_star_ball"));
    c.extend(per("risk_bound_halfspace"));
    c.push("flags".into());
    c
}

fn row(v: &Verdict, units: &Units) -> String {
    let mut f: Vec<String> = vec![
        v.k.to_string(),
        v.t_tu.to_string(),
        (v.t_tu * units.tu_days()).to_string(),
    ];
    let nums = |f: &mut Vec<String>, xs: &[f64]| f.extend(xs.iter().map(|x| x.to_string()));
    nums(&mut f, &v.kld_bound);
    nums(&mut f, &v.kld_bound_fine);
    nums(
        &mut f,
        &[
            v.kld_surrogate,
            v.kld_floor,
            v.kld_threshold,
            v.risk_nominal_halfspace,
            v.risk_nominal_ball,
            v.risk_surrogate_ball,
            v.risk_empirical,
            v.risk_empirical_ci[0],
            v.risk_empirical_ci[1],
        ],
    );
    nums(&mut f, &v.risk_bound_ball);
    f.extend(v.lambda_star_ball.iter().map(|l| match l {
        Some(l) => l.to_string(),
        None => "inf".to_string(),
    }));
    nums(&mut f, &v.risk_bound_halfspace);
    let flags: Vec<&str> = v.flags.iter().map(|f| flag_name(*f)).collect();
    f.push(flags.join(";"));
    f.join(",")
}

/// The whole CSV text of a report (header line, one line per node).
pub fn to_csv(report: &Report) -> Result<String> {
    check_report(report)?;
    let units = report.plan.units;
    let mut out = columns(&report.gammas).join(",");
    out.push('\n');
    for v in &report.nodes {
        out.push_str(&row(v, &units));
        out.push('\n');
    }
    Ok(out)
}

/// Write DIR/nodes.csv; returns its path.
pub fn write_nodes_csv(dir: &Path, report: &Report) -> Result<PathBuf> {
    let text = to_csv(report)?;
    let path = dir.join(NODES_CSV);
    write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

/// Parse nodes.csv text back into verdicts; `gammas` are read from the header.
/// `origin` names the source in errors (with the line number).
pub fn from_csv(text: &str, origin: &str) -> Result<(Vec<f64>, Vec<Verdict>)> {
    let mut lines = text.lines();
    let header = lines
        .next()
        .ok_or_else(|| Error::input(origin, "is empty (no header line)"))?;
    let names: Vec<&str> = header.split(',').collect();
    let gammas: Vec<f64> = names
        .iter()
        .filter_map(|n| n.strip_prefix("kld_bound_g"))
        .map(|g| {
            g.parse::<f64>()
                .map_err(|_| Error::input(format!("{origin}:1"), format!("bad gamma `{g}`")))
        })
        .collect::<Result<_>>()?;
    let expect = columns(&gammas);
    if names != expect {
        return Err(Error::input(
            format!("{origin}:1"),
            format!(
                "header does not match the expected {} columns",
                expect.len()
            ),
        ));
    }
    let ng = gammas.len();
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let at = format!("{origin}:{}", i + 2);
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != expect.len() {
            return Err(Error::input(
                at,
                format!("{} fields, expected {}", f.len(), expect.len()),
            ));
        }
        let num = |j: usize| -> Result<f64> {
            f[j].parse::<f64>()
                .map_err(|_| Error::input(&at, format!("column {}: `{}`", expect[j], f[j])))
        };
        let nums = |a: usize, n: usize| -> Result<Vec<f64>> { (a..a + n).map(num).collect() };
        let k = f[0]
            .parse::<usize>()
            .map_err(|_| Error::input(&at, format!("column k: `{}`", f[0])))?;
        let mut c = 3;
        let kld_bound = nums(c, ng)?;
        c += ng;
        let kld_bound_fine = nums(c, ng)?;
        c += ng;
        let s = nums(c, 9)?;
        c += 9;
        let risk_bound_ball = nums(c, ng)?;
        c += ng;
        let lambda_star_ball = (c..c + ng)
            .map(|j| {
                if f[j] == "inf" {
                    Ok(None)
                } else {
                    num(j).map(Some)
                }
            })
            .collect::<Result<Vec<_>>>()?;
        c += ng;
        let risk_bound_halfspace = nums(c, ng)?;
        c += ng;
        let flags = if f[c].is_empty() {
            Vec::new()
        } else {
            f[c].split(';')
                .map(|n| flag_from_name(n).ok_or_else(|| Error::input(&at, format!("flag `{n}`"))))
                .collect::<Result<Vec<_>>>()?
        };
        out.push(Verdict {
            k,
            t_tu: num(1)?,
            kld_bound,
            kld_bound_fine,
            kld_surrogate: s[0],
            kld_floor: s[1],
            kld_threshold: s[2],
            risk_nominal_halfspace: s[3],
            risk_nominal_ball: s[4],
            risk_surrogate_ball: s[5],
            risk_empirical: s[6],
            risk_empirical_ci: [s[7], s[8]],
            risk_bound_ball,
            lambda_star_ball,
            risk_bound_halfspace,
            flags,
        });
    }
    Ok((gammas, out))
}
