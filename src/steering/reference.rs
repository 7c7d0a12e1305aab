//! Everything guidance needs before the SDP, from a scenario: the corrected orbit
//! ([`crate::dynamics::orbit`]), the node times, the reference means and the FOH
//! matrices ([`crate::steering::foh`]), and the chaser at the nodes
//! ([`crate::dynamics::chaser`]).
//!
//! The horizon is `reference.revolutions` corrected periods (one by default); the
//! nodes are spread over it as `steering.spacing` says (uniform by default; see
//! [`crate::steering::nodes`]; the paper's P_N and its cost sum from k = 1 are off
//! by one: N nodes are N - 1 intervals); the conjunction time is
//! `chaser.conjunction_fraction` of the horizon.

use crate::dynamics::chaser::{chaser_states, Conjunction};
use crate::dynamics::correction::correct;
use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::orbit::OrbitSummary;
use crate::dynamics::orbit::{uncorrected, CorrectedOrbit};
use crate::error::Result;
use crate::linalg::{Vec3, Vec6};
use crate::scenario::Scenario;
use crate::steering::foh::{discretize, FohInterval};
use crate::steering::nodes::node_times;
use crate::units::Units;

/// The reference of a scenario, in normalized units.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    pub model: Cr3bp,
    pub units: Units,
    /// Diffusion intensity, normalized.
    pub sigma_n: f64,
    /// The corrected (or, if the scenario says so, uncorrected) orbit.
    pub orbit: CorrectedOrbit,
    /// Planning horizon: revolutions x period, TU.
    pub horizon: f64,
    /// Node times t_0 = 0 .. t_{N-1} = horizon, TU.
    pub times: Vec<f64>,
    /// Reference means at the nodes.
    pub means: Vec<Vec6>,
    /// FOH matrices of the N - 1 intervals.
    pub intervals: Vec<FohInterval>,
    /// The chaser's conjunction (normalized, local frame).
    pub conjunction: Conjunction,
    /// Chaser states at the nodes (LU, VU; also in [`crate::steering::Plan::chaser`]).
    pub chaser: Vec<Vec6>,
}

impl Reference {
    /// The orbit summary published with the plan.
    pub fn orbit_summary(&self) -> OrbitSummary {
        OrbitSummary::from(&self.orbit)
    }
}

/// Build the reference of a scenario (validated first).
pub fn reference(scenario: &Scenario) -> Result<Reference> {
    scenario.validate()?;
    let model = Cr3bp::new(scenario.system.mu);
    let units = scenario.units();
    let sigma_n = scenario.sigma_n();
    let guess = Vec6::from_column_slice(&scenario.reference.initial_state);
    let period_guess = scenario.reference.period_tu;
    let orbit = if scenario.reference.correct {
        correct(
            &model,
            &guess,
            period_guess,
            &scenario.reference.correction(),
        )?
    } else {
        uncorrected(&model, &guess, period_guess)?
    };
    let horizon = orbit.period * f64::from(scenario.reference.revolutions());
    let spacing = scenario.steering.spacing.unwrap_or_default();
    let times = node_times(
        &model,
        &orbit.x0,
        horizon,
        scenario.steering.nodes,
        &spacing,
    )?;
    let (means, intervals) = discretize(&model, &orbit.x0, &times, sigma_n)?;
    let ch = &scenario.chaser;
    let conjunction = Conjunction {
        t_c: ch.conjunction_fraction * horizon,
        miss: Vec3::from_column_slice(&ch.miss_km) / units.lu_km,
        rel_velocity: Vec3::from_column_slice(&ch.rel_velocity_km_s) / units.vu_km_s,
    };
    let chaser = chaser_states(&model, &orbit.x0, &conjunction, &times)?;
    Ok(Reference {
        model,
        units,
        sigma_n,
        orbit,
        horizon,
        times,
        means,
        intervals,
        conjunction,
        chaser,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER: &str = include_str!("../../scenarios/paper-sigma5e-6.toml");

    #[test]
    fn paper_reference_is_consistent() {
        let s = Scenario::from_toml(PAPER, "paper").unwrap();
        let r = reference(&s).unwrap();
        let n = s.steering.nodes;
        assert_eq!((r.times.len(), r.means.len(), r.chaser.len()), (n, n, n));
        assert_eq!(r.intervals.len(), n - 1);
        assert_eq!(r.times[n - 1], r.orbit.period);
        let sum = r.orbit_summary();
        assert!(sum.closure_error < 1e-10 && sum.closure_error_uncorrected > 1e-7);
        // The orbit closes at the nodes too, and the chaser is 1500 km off near 0.85 T.
        assert!((r.means[n - 1] - r.means[0]).norm() < 1e-10);
        let d: Vec<f64> = r
            .chaser
            .iter()
            .zip(&r.means)
            .map(|(c, m)| (c - m).fixed_rows::<3>(0).norm() * r.units.lu_km)
            .collect();
        let kmin = (0..n).min_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap();
        let k_c = (0.85 * (n - 1) as f64).round() as usize;
        assert!(
            kmin.abs_diff(k_c) <= 1,
            "closest node {kmin}, expected ~{k_c}"
        );
        assert!(d[kmin] >= 1500.0 - 1e-6 && d[kmin] < 1600.0, "{}", d[kmin]);
        // The per-interval noise scales with sigma_n^2.
        let q = r.intervals[0].q[(3, 3)] / (r.sigma_n * r.sigma_n * r.intervals[0].dt);
        assert!((q - 1.0).abs() < 0.05);
    }

    #[test]
    fn uncorrected_scenario_keeps_the_published_digits() {
        let text = PAPER.replace("correct = true", "correct = false");
        let s = Scenario::from_toml(&text, "t").unwrap();
        let r = reference(&s).unwrap();
        assert_eq!(r.orbit.period, 3.7247);
        assert_eq!(r.orbit.iterations, 0);
        assert!(r.orbit.closure > 1e-7);
    }

    /// `reference.method = "multiple_shooting"` with `segments` in the NRHO scenario:
    /// the same orbit as its xz-symmetric correction (same free variables, period
    /// held), hence the same nodes; `segments` is refused with another method or out
    /// of range, by name.
    #[test]
    fn multiple_shooting_from_the_scenario_gives_the_symmetric_orbit() {
        const NRHO: &str = include_str!("../../scenarios/nrho-9-2-south.toml");
        let from = "method = \"xz_symmetric\"";
        assert!(NRHO.contains(from));
        let sym = Scenario::from_toml(NRHO, "t").unwrap();
        let text = NRHO.replace(from, "method = \"multiple_shooting\"\nsegments = 12");
        let ms = Scenario::from_toml(&text, "t").unwrap();
        let c = ms.reference.correction();
        assert_eq!(c.segments, Some(12));
        assert!(c
            .describe()
            .starts_with("multiple_shooting (12 segments; free: x0, z0, vy0)"));
        let (a, b) = (reference(&sym).unwrap(), reference(&ms).unwrap());
        assert!((a.orbit.x0 - b.orbit.x0).amax() < 1e-10);
        assert_eq!(a.orbit.period, b.orbit.period);
        assert!(b.orbit.closure < 1e-10, "{:e}", b.orbit.closure);
        assert_eq!(a.times.len(), b.times.len());
        let worst = a
            .means
            .iter()
            .zip(&b.means)
            .map(|(x, y)| (x - y).amax())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "node means differ by {worst:e}");
        for (text, want) in [
            (NRHO.replace(from, "segments = 4"), "applies only to method"),
            (
                NRHO.replace(from, "method = \"multiple_shooting\"\nsegments = 0"),
                "must be in 1..=200",
            ),
        ] {
            let err = Scenario::from_toml(&text, "t").unwrap_err().to_string();
            assert!(
                err.contains("reference.segments") && err.contains(want),
                "{err}"
            );
        }
    }
}
