//! What a verdict holds, written once: the [`Verdict`] struct
//! and its fields come from one list (the `verdict_fields!` invocation below), from
//! which report.json (serde, in declaration order), nodes.csv (the columns of
//! [`Verdict::columns`], the cells of [`Verdict::cells`], parsed back by
//! [`Verdict::from_cells`]) and the finiteness and length checks
//! ([`Verdict::check`]) all follow. [`Flag`] owns its names, abbreviations,
//! meanings and bits.
//!
//! How a field is written depends on its type ([`Column`]): a number is one column;
//! `Option<f64>` is a number or, where unavailable, `null` in JSON and an empty CSV
//! cell; a per-gamma `Vec<f64>` is one column per gamma, `NAME_g<γ>` (γ in Rust's
//! shortest form: 1.5, 2, 10); a per-gamma `Vec<Option<f64>>` (lambda*) writes `null`
//! in JSON and `inf` in CSV where no finite minimizer exists; a `[f64; 2]`
//! interval is `NAME_low`, `NAME_high`; flags are their names joined by `;`; text is
//! one (quoted where needed) cell. Numbers are written in their shortest round-trip
//! form, so reading gives back the exact values.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Named conditions the monitor raises at a node (see [`super`] for the rules).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Flag {
    /// The surrogate KLD exceeds the smallest bound beyond sampling noise.
    SurrogateExceedsBound,
    /// The nominal (Gaussian) risk meets the tolerance but the robust bound does not.
    RobustBoundExceedsTolerance,
    /// The nominal risk itself exceeds the tolerance.
    NominalExceedsTolerance,
    /// The surrogate-Gaussian risk exceeds what sampling noise allows.
    SurrogateRiskExceedsNominal,
    /// The empirical violation fraction exceeds the nominal risk beyond its interval.
    EmpiricalRiskExceedsNominal,
    /// The empirical violation fraction exceeds the tolerance beyond its interval.
    EmpiricalExceedsTolerance,
    /// The truth estimate (surrogate + non-Gaussian part) exceeds the smallest bound
    /// beyond its noise.
    TruthEstimateExceedsBound,
    /// The truth estimate's upper confidence limit reaches the tight fraction of the
    /// smallest bound.
    BoundNearlyTight,
}

impl Flag {
    /// Every flag, in report order.
    pub const ALL: [Flag; 8] = [
        Flag::SurrogateExceedsBound,
        Flag::RobustBoundExceedsTolerance,
        Flag::NominalExceedsTolerance,
        Flag::SurrogateRiskExceedsNominal,
        Flag::EmpiricalRiskExceedsNominal,
        Flag::EmpiricalExceedsTolerance,
        Flag::TruthEstimateExceedsBound,
        Flag::BoundNearlyTight,
    ];

    /// The snake_case name, as in report.json and nodes.csv.
    pub fn name(self) -> &'static str {
        self.info().0
    }

    /// Two letters for the live table.
    pub fn abbrev(self) -> &'static str {
        self.info().1
    }

    /// A few words for the table's legend.
    pub fn meaning(self) -> &'static str {
        self.info().2
    }

    /// The flag's bit in a bit set (the IPC contract's verdict flags).
    pub fn bit(self) -> u64 {
        1 << self.info().3
    }

    /// The flag of a name.
    pub fn from_name(name: &str) -> Option<Flag> {
        Flag::ALL.into_iter().find(|f| f.name() == name)
    }

    /// The flags of a bit set, in report order (unknown bits ignored).
    pub fn from_bits(bits: u64) -> Vec<Flag> {
        Flag::ALL
            .into_iter()
            .filter(|f| bits & f.bit() != 0)
            .collect()
    }

    /// The bit set of a list of flags.
    pub fn bits(flags: &[Flag]) -> u64 {
        flags.iter().fold(0, |a, f| a | f.bit())
    }

    fn info(self) -> (&'static str, &'static str, &'static str, u32) {
        match self {
            Flag::SurrogateExceedsBound => (
                "surrogate_exceeds_bound",
                "SB",
                "surrogate KLD above bound",
                0,
            ),
            Flag::RobustBoundExceedsTolerance => (
                "robust_bound_exceeds_tolerance",
                "RB",
                "robust bound above tolerance",
                1,
            ),
            Flag::NominalExceedsTolerance => (
                "nominal_exceeds_tolerance",
                "NT",
                "nominal risk above tolerance",
                2,
            ),
            Flag::SurrogateRiskExceedsNominal => (
                "surrogate_risk_exceeds_nominal",
                "SN",
                "surrogate risk above nominal",
                3,
            ),
            Flag::EmpiricalRiskExceedsNominal => (
                "empirical_risk_exceeds_nominal",
                "EN",
                "empirical risk above nominal",
                4,
            ),
            Flag::EmpiricalExceedsTolerance => (
                "empirical_exceeds_tolerance",
                "ET",
                "empirical risk above tolerance",
                5,
            ),
            Flag::TruthEstimateExceedsBound => (
                "truth_estimate_exceeds_bound",
                "TB",
                "truth estimate above bound",
                6,
            ),
            Flag::BoundNearlyTight => ("bound_nearly_tight", "NB", "bound nearly tight", 7),
        }
    }
}

/// How one field's type is written to and read from nodes.csv, and checked.
pub trait Column: Sized {
    /// The field's column names.
    fn headers(name: &str, gammas: &[f64]) -> Vec<String>;
    /// Its cells (as many as `headers`).
    fn cells(&self, out: &mut Vec<String>);
    /// From its cells.
    fn parse(cells: &[&str]) -> std::result::Result<Self, String>;
    /// Every number it holds, by position within the field (for the finiteness check).
    fn numbers(&self) -> Vec<f64> {
        Vec::new()
    }
    /// Its length where it holds one entry per gamma.
    fn per_gamma(&self) -> Option<usize> {
        None
    }
}

/// A number in its shortest round-trip form: plain where that is short, in
/// scientific notation below 1e-5 and from 1e16 on (1e-300 would otherwise take 300
/// digits).
pub fn number_text(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || !x.is_finite() || (1e-5..1e16).contains(&a) {
        x.to_string()
    } else {
        format!("{x:e}")
    }
}

fn parse_f64(s: &str) -> std::result::Result<f64, String> {
    s.parse::<f64>()
        .map_err(|_| format!("`{s}` is not a number"))
}

fn one(name: &str) -> Vec<String> {
    vec![name.to_string()]
}

fn per_gamma_headers(name: &str, gammas: &[f64]) -> Vec<String> {
    gammas.iter().map(|g| format!("{name}_g{g}")).collect()
}

impl Column for usize {
    fn headers(name: &str, _: &[f64]) -> Vec<String> {
        one(name)
    }
    fn cells(&self, out: &mut Vec<String>) {
        out.push(self.to_string());
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        c[0].parse()
            .map_err(|_| format!("`{}` is not an index", c[0]))
    }
}

impl Column for f64 {
    fn headers(name: &str, _: &[f64]) -> Vec<String> {
        one(name)
    }
    fn cells(&self, out: &mut Vec<String>) {
        out.push(number_text(*self));
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        parse_f64(c[0])
    }
    fn numbers(&self) -> Vec<f64> {
        vec![*self]
    }
}

impl Column for Option<f64> {
    fn headers(name: &str, _: &[f64]) -> Vec<String> {
        one(name)
    }
    fn cells(&self, out: &mut Vec<String>) {
        out.push(self.map(number_text).unwrap_or_default());
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        if c[0].is_empty() {
            Ok(None)
        } else {
            parse_f64(c[0]).map(Some)
        }
    }
    fn numbers(&self) -> Vec<f64> {
        self.iter().copied().collect()
    }
}

impl Column for [f64; 2] {
    fn headers(name: &str, _: &[f64]) -> Vec<String> {
        vec![format!("{name}_low"), format!("{name}_high")]
    }
    fn cells(&self, out: &mut Vec<String>) {
        out.extend(self.iter().map(|x| number_text(*x)));
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        Ok([parse_f64(c[0])?, parse_f64(c[1])?])
    }
    fn numbers(&self) -> Vec<f64> {
        self.to_vec()
    }
}

impl Column for Vec<f64> {
    fn headers(name: &str, gammas: &[f64]) -> Vec<String> {
        per_gamma_headers(name, gammas)
    }
    fn cells(&self, out: &mut Vec<String>) {
        out.extend(self.iter().map(|x| number_text(*x)));
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        c.iter().map(|s| parse_f64(s)).collect()
    }
    fn numbers(&self) -> Vec<f64> {
        self.clone()
    }
    fn per_gamma(&self) -> Option<usize> {
        Some(self.len())
    }
}

/// Per gamma, `None` where infinite (lambda*: no finite minimizer).
impl Column for Vec<Option<f64>> {
    fn headers(name: &str, gammas: &[f64]) -> Vec<String> {
        per_gamma_headers(name, gammas)
    }
    fn cells(&self, out: &mut Vec<String>) {
        out.extend(self.iter().map(|x| match x {
            Some(x) => number_text(*x),
            None => "inf".to_string(),
        }));
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        c.iter()
            .map(|s| {
                if *s == "inf" {
                    Ok(None)
                } else {
                    parse_f64(s).map(Some)
                }
            })
            .collect()
    }
    fn numbers(&self) -> Vec<f64> {
        self.iter().flatten().copied().collect()
    }
    fn per_gamma(&self) -> Option<usize> {
        Some(self.len())
    }
}

impl Column for Option<String> {
    fn headers(name: &str, _: &[f64]) -> Vec<String> {
        one(name)
    }
    fn cells(&self, out: &mut Vec<String>) {
        out.push(self.clone().unwrap_or_default());
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        Ok((!c[0].is_empty()).then(|| c[0].to_string()))
    }
}

impl Column for Vec<Flag> {
    fn headers(name: &str, _: &[f64]) -> Vec<String> {
        one(name)
    }
    fn cells(&self, out: &mut Vec<String>) {
        let names: Vec<&str> = self.iter().map(|f| f.name()).collect();
        out.push(names.join(";"));
    }
    fn parse(c: &[&str]) -> std::result::Result<Self, String> {
        if c[0].is_empty() {
            return Ok(Vec::new());
        }
        c[0].split(';')
            .map(|n| Flag::from_name(n).ok_or_else(|| format!("unknown flag `{n}`")))
            .collect()
    }
}

/// Declares [`Verdict`] and the code that walks its fields, from one list.
macro_rules! verdict_fields {
    (
        $(#[$meta:meta])*
        pub struct Verdict { $( $(#[$fmeta:meta])* pub $f:ident : $t:ty, )* }
    ) => {
        $(#[$meta])*
        pub struct Verdict { $( $(#[$fmeta])* pub $f: $t, )* }

        impl Verdict {
            /// The field names, in report order.
            pub const FIELDS: &'static [&'static str] = &[$(stringify!($f)),*];

            /// The nodes.csv column names of a verdict, for these gammas.
            pub fn columns(gammas: &[f64]) -> Vec<String> {
                let mut c = Vec::new();
                $( c.extend(<$t as Column>::headers(stringify!($f), gammas)); )*
                c
            }

            /// The cells of one nodes.csv row, in the order of [`Verdict::columns`].
            pub fn cells(&self) -> Vec<String> {
                let mut c = Vec::new();
                $( Column::cells(&self.$f, &mut c); )*
                c
            }

            /// A verdict from the cells of [`Verdict::columns`]; errors name the column.
            pub fn from_cells(cells: &[&str], gammas: &[f64]) -> std::result::Result<Self, String> {
                let mut at = 0;
                let v = Verdict { $( $f: {
                    let w = <$t as Column>::headers(stringify!($f), gammas).len();
                    let part = cells.get(at..at + w).ok_or_else(|| {
                        format!("too few fields for column `{}`", stringify!($f))
                    })?;
                    at += w;
                    <$t as Column>::parse(part)
                        .map_err(|e| format!("column `{}`: {e}", stringify!($f)))?
                }, )* };
                if at != cells.len() {
                    return Err(format!("{} fields, expected {at}", cells.len()));
                }
                Ok(v)
            }

            /// Every number finite, every per-gamma field one entry per gamma; errors
            /// name the field as `prefix.FIELD[i]`.
            pub fn check(&self, gammas: usize, prefix: &str) -> Result<()> {
                $(
                    if let Some(n) = Column::per_gamma(&self.$f) {
                        if n != gammas {
                            return Err(Error::input(
                                format!("{prefix}.{}", stringify!($f)),
                                format!("has {n} entries for {gammas} gammas"),
                            ));
                        }
                    }
                    for (i, x) in Column::numbers(&self.$f).into_iter().enumerate() {
                        if !x.is_finite() {
                            return Err(Error::input(
                                format!("{prefix}.{}[{i}]", stringify!($f)),
                                format!("{x} cannot be written to JSON"),
                            ));
                        }
                    }
                )*
                Ok(())
            }
        }
    };
}

verdict_fields! {
    /// Everything the monitor concludes at one node. Vectors "per gamma" follow the
    /// scenario's gamma list. No number is ever NaN: an unusable input is an error
    /// before a verdict is made; what cannot be computed is `None` (null), never 0.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    pub struct Verdict {
        /// Node index.
        pub k: usize,
        /// Node time, TU.
        pub t_tu: f64,
        /// Relative-entropy bound per gamma, the paper's Euler-at-nodes integration.
        pub kld_bound: Vec<f64>,
        /// Relative-entropy bound per gamma, finer integration along P(t).
        pub kld_bound_fine: Vec<f64>,
        /// Gaussian KLD of the Monte Carlo moments from the reference (surrogate truth).
        pub kld_surrogate: f64,
        /// Expected value of the surrogate under exact sampling (its bias floor).
        pub kld_floor: f64,
        /// The surrogate's (1 - false_alarm) quantile under exact sampling (the
        /// quantile itself, which contains the floor: not floor + quantile): the
        /// margin above the smallest bound beyond which `surrogate_exceeds_bound`
        /// fires.
        pub kld_threshold: f64,
        /// The k-NN estimate of the non-Gaussian part KL(pi || N_pi) of the particles
        /// (nats); None without a particle cloud.
        pub kld_nongaussian: Option<f64>,
        /// Its standard error.
        pub kld_nongaussian_se: Option<f64>,
        /// The truth estimate: surrogate + non-Gaussian part.
        pub kld_truth_estimate: Option<f64>,
        /// Its standard error (the non-Gaussian part's and the surrogate's exact
        /// spread under exact sampling, combined).
        pub kld_truth_estimate_se: Option<f64>,
        /// Why the non-Gaussian part is unavailable although a cloud came.
        #[serde(default)]
        pub kld_nongaussian_error: Option<String>,
        /// How the non-Gaussian part's estimator bias was removed: `twin` (by the
        /// cloud's Gaussian twin, the same random draws through the linearized
        /// dynamics) or `table` (by the measured bias of exactly Gaussian clouds: no
        /// twin came, or it lacked some of the cloud's particles); None where the
        /// part is unavailable.
        #[serde(default)]
        pub kld_nongaussian_calibration: Option<String>,
        /// Nominal risk of the tangent half-space under the reference.
        pub risk_nominal_halfspace: f64,
        /// Nominal risk of the keep-out ball (exact Gaussian ball probability).
        pub risk_nominal_ball: f64,
        /// Ball risk under N(mu_MC, P_MC).
        pub risk_surrogate_ball: f64,
        /// Fraction of particles inside the ball.
        pub risk_empirical: f64,
        /// Wilson interval of the empirical fraction [low, high] at confidence
        /// 1 - false_alarm (two-sided).
        pub risk_empirical_ci: [f64; 2],
        /// Robust ball-risk bound min(B(lambda*), 1) per gamma (radius: the Euler bound).
        pub risk_bound_ball: Vec<f64>,
        /// lambda* of the ball bound per gamma; None where infinite (bound = 1).
        pub lambda_star_ball: Vec<Option<f64>>,
        /// The paper's robust bound per gamma, on the tangent half-space risk.
        pub risk_bound_halfspace: Vec<f64>,
        /// lambda* of the half-space bound per gamma; None where infinite.
        pub lambda_star_halfspace: Vec<Option<f64>>,
        /// Conditions raised at this node.
        pub flags: Vec<Flag>,
        /// The plan version this node was evaluated against: 0, the first plan, or a
        /// re-plan's (`steering::replan`).
        #[serde(default)]
        pub plan_version: usize,
        /// At a re-plan's first node, why the run re-planned from it (the trigger's
        /// reason, `steering::replan::Reason`); None elsewhere.
        #[serde(default)]
        pub replan: Option<String>,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_own_distinct_names_bits_and_letters_matching_serde() {
        let mut bits = 0;
        for f in Flag::ALL {
            assert_eq!(bits & f.bit(), 0, "{f:?} shares a bit");
            bits |= f.bit();
            let json = serde_json::to_value(f).unwrap();
            assert_eq!(json.as_str(), Some(f.name()));
            assert_eq!(Flag::from_name(f.name()), Some(f));
            assert_eq!(f.abbrev().len(), 2);
            assert_eq!(
                Flag::ALL
                    .iter()
                    .filter(|g| g.abbrev() == f.abbrev())
                    .count(),
                1
            );
        }
        assert_eq!(bits, (1 << Flag::ALL.len()) - 1);
        assert_eq!(Flag::from_bits(Flag::bits(&Flag::ALL)), Flag::ALL.to_vec());
    }

    #[test]
    fn numbers_are_short_and_exact() {
        for x in [
            0.0,
            1.5,
            -2.25e-3,
            3.26497180074619e-300,
            1e-5,
            9.99e-6,
            4.2e17,
            12345.678,
        ] {
            let t = number_text(x);
            assert!(t.len() < 25, "{t}");
            assert_eq!(t.parse::<f64>().unwrap(), x, "{t}");
        }
        assert_eq!(number_text(3.26497180074619e-300), "3.26497180074619e-300");
        assert_eq!(number_text(0.5), "0.5");
    }

    #[test]
    fn fields_follow_the_struct_and_its_json() {
        let v = Verdict {
            k: 3,
            t_tu: 0.25,
            kld_bound: vec![1e-3, 2e-3],
            kld_bound_fine: vec![1.1e-3, 2.1e-3],
            kld_surrogate: 4e-3,
            kld_floor: 3.4e-3,
            kld_threshold: 8e-3,
            kld_nongaussian: None,
            kld_nongaussian_se: Some(0.01),
            kld_truth_estimate: None,
            kld_truth_estimate_se: None,
            kld_nongaussian_error: Some("cloud at node 3: particle 7, is \"duplicated\"".into()),
            kld_nongaussian_calibration: Some("table".into()),
            risk_nominal_halfspace: 1e-5,
            risk_nominal_ball: 1e-6,
            risk_surrogate_ball: 2e-6,
            risk_empirical: 0.0,
            risk_empirical_ci: [0.0, 1e-3],
            risk_bound_ball: vec![0.1, 0.2],
            lambda_star_ball: vec![Some(7.5), None],
            risk_bound_halfspace: vec![0.2, 1.0],
            lambda_star_halfspace: vec![None, Some(3.0)],
            plan_version: 1,
            replan: Some("node 3: a reason, with a comma".into()),
            flags: vec![Flag::RobustBoundExceedsTolerance, Flag::BoundNearlyTight],
        };
        let json = serde_json::to_value(&v).unwrap();
        let keys: Vec<&str> = json
            .as_object()
            .unwrap()
            .keys()
            .map(|s| s.as_str())
            .collect();
        let mut fields = Verdict::FIELDS.to_vec();
        fields.sort_unstable();
        let mut keys_sorted = keys.clone();
        keys_sorted.sort_unstable();
        assert_eq!(keys_sorted, fields);
        let gammas = [1.5, 2.0];
        let cols = Verdict::columns(&gammas);
        let cells = v.cells();
        assert_eq!(cols.len(), cells.len());
        assert!(cols.contains(&"lambda_star_halfspace_g1.5".to_string()));
        assert!(cols.contains(&"risk_empirical_ci_high".to_string()));
        let refs: Vec<&str> = cells.iter().map(String::as_str).collect();
        assert_eq!(Verdict::from_cells(&refs, &gammas).unwrap(), v);
        assert!(Verdict::from_cells(&refs[..5], &gammas)
            .unwrap_err()
            .contains("too few"));
        v.check(2, "n").unwrap();
        let e = v.check(3, "n").unwrap_err().to_string();
        assert!(e.contains("n.kld_bound") && e.contains("3 gammas"), "{e}");
        let mut bad = v.clone();
        bad.kld_nongaussian_se = Some(f64::NAN);
        let e = bad.check(2, "n").unwrap_err().to_string();
        assert!(e.contains("n.kld_nongaussian_se[0]"), "{e}");
    }
}
