//! The checks of a run made before anything is computed for it or published, each
//! failure naming the scenario fields that cause it, never a derived quantity (R, a
//! quadrature):
//!
//! - [`read_for_run`]: the scenario is valid and its estimated memory
//!   ([`Scenario::check_memory`]) fits in what the machine has available;
//! - [`plan_run`]: the plan is made (the Gaussian or the KL-robust one, as the scenario
//!   asks), a failure named by the inputs a user can change, and [`check_plan`] holds;
//! - [`check_plan`]: the relative-entropy bound of every gamma stays finite at every
//!   node (its rate divides by sigma_n^2 and grows with gamma), and the keep-out
//!   ball's nominal probability can be evaluated at every node to its stated accuracy
//!   (`risk::ball`).

use std::path::Path;

use crate::entropy::bound::bound_table;
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3};
use crate::risk::ball::ball_probability;
use crate::scenario::{num, Scenario};
use crate::steering::planner::{plan_scenario_deferred, Planned};
use crate::steering::sdp::{Comparison, SdpOptions};
use crate::steering::Plan;
use crate::verdict::FINE_SUBSTEPS;
use rayon::prelude::*;

/// Read and validate a scenario for a run with these particles and substeps (the
/// scenario's when not given), and refuse it when its estimated memory exceeds what
/// the machine has available ([`available_memory`]; not checked where that is
/// unknown).
pub fn read_for_run(
    path: &Path,
    particles: Option<u64>,
    substeps: Option<u64>,
) -> Result<Scenario> {
    let s = Scenario::from_file(path)?;
    let p = particles.unwrap_or(s.montecarlo.particles as u64);
    let st = substeps.unwrap_or(s.montecarlo.substeps as u64);
    if let Some(avail) = available_memory() {
        s.check_memory(p, st, avail)?;
    }
    Ok(s)
}

/// The memory the machine has available (Linux `MemAvailable`), bytes.
pub fn available_memory() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    meminfo_available(&text)
}

fn meminfo_available(text: &str) -> Option<f64> {
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024.0)
}

/// Plan a run: the corrected orbit, FOH, covariance-steering SDP (the KL-robust plan
/// when the scenario has an enabled `[robust]` section), with the chaser's state at
/// each node; then [`check_plan`]. A failure names what a user sets: the steering
/// targets when the SDP cannot meet them (the solver cannot say which input made it
/// unsolvable, and the targets are what can be relaxed), the orbit's inputs when the
/// correction or an integration fails; a scenario or robust failure names its own
/// field, node and smallest reachable bound.
pub fn plan_run(s: &Scenario) -> Result<Planned> {
    let (planned, comparison) = plan_run_deferred(s)?;
    Ok(planned.joined(comparison))
}

/// [`plan_run`] without waiting for the SDP's comparison solve (for a Gaussian plan;
/// [`plan_scenario_deferred`]): the checked plan, and the comparison to record on it
/// with [`Planned::attach_within`] once the plan is on its way.
pub fn plan_run_deferred(s: &Scenario) -> Result<(Planned, Option<Comparison>)> {
    let measure = s.steering.p_sensitivity.unwrap_or(true);
    let options = SdpOptions {
        sensitivity_tolerance: SdpOptions::default()
            .sensitivity_tolerance
            .filter(|_| measure),
        ..SdpOptions::default()
    };
    let (mut planned, comparison) = plan_scenario_deferred(s, &options).map_err(|e| match e {
        Error::Solver(_) => e.context(format!(
            "the steering targets (steering.target_sigma_pos_km = {}, \
             steering.target_sigma_vel_km_s = {}, with noise.sigma_km_s32 = {}) \
             could not be met",
            num(s.steering.target_sigma_pos_km),
            num(s.steering.target_sigma_vel_km_s),
            num(s.noise.sigma_km_s32)
        )),
        Error::Scenario { .. } | Error::Robust(_) => e,
        other => other.context(format!(
            "planning from reference.initial_state = {:?}, reference.period_tu = {} \
             (steering.nodes = {}) failed",
            s.reference.initial_state,
            num(s.reference.period_tu),
            s.steering.nodes
        )),
    })?;
    if !measure {
        planned.skip_sensitivity("steering.p_sensitivity = false");
    }
    check_plan(&planned.plan, s, &planned.plan.chaser_positions())?;
    Ok((planned, comparison))
}

/// Check `plan` (made from `scenario`) against what the monitor will compute from
/// it; `chaser` is the chaser's position (LU) at each node.
pub fn check_plan(plan: &Plan, scenario: &Scenario, chaser: &[Vec3]) -> Result<()> {
    let gammas = &scenario.risk.gammas;
    let days = plan.units.tu_days();
    let table = bound_table(plan, gammas, scenario.risk.r0, FINE_SUBSTEPS)?;
    for (i, g) in gammas.iter().enumerate() {
        let rows = [&table.euler[i], &table.fine[i]];
        let bad = rows
            .iter()
            .filter_map(|r| r.iter().position(|v| !v.is_finite()))
            .min();
        if let Some(k) = bad {
            return Err(Error::Scenario {
                field: format!("risk.gammas[{i}]"),
                value: num(*g),
                reason: format!(
                    "with noise.sigma_km_s32 = {} and risk.r0 = {}, the relative-entropy \
                     bound becomes infinite at node {k} (day {:.2}); a smaller gamma or a \
                     larger diffusion keeps it finite",
                    num(scenario.noise.sigma_km_s32),
                    num(scenario.risk.r0),
                    plan.nodes[k].t * days
                ),
            });
        }
    }
    let radius = scenario.keep_out_lu();
    // The nodes in parallel (the quadrature costs up to tens of ms a node), the first
    // failing one in order reported.
    let failures: Vec<Option<String>> = plan
        .nodes
        .par_iter()
        .zip(chaser)
        .map(|(node, c)| {
            let mean = Vec3::new(node.mean[0], node.mean[1], node.mean[2]);
            let cov: Mat3 = node.cov.fixed_view::<3, 3>(0, 0).into_owned();
            ball_probability(&mean, &cov, c, radius)
                .err()
                .map(|e| e.to_string())
        })
        .collect();
    if let Some((k, e)) = failures
        .iter()
        .enumerate()
        .find_map(|(k, f)| f.as_ref().map(|e| (k, e)))
    {
        return Err(Error::Scenario {
            field: "chaser.keep_out_km".to_string(),
            value: num(scenario.chaser.keep_out_km),
            reason: format!(
                "the keep-out probability at node {k} (day {:.2}) cannot be evaluated: {e}",
                plan.nodes[k].t * days
            ),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::steering::planner;

    const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");

    fn planned(text: &str) -> (Scenario, Plan, Vec<Vec3>) {
        let s = Scenario::from_toml(text, "t").unwrap();
        let (plan, r, _) = planner::plan_with(&s, &Default::default()).unwrap();
        let chaser = r
            .chaser
            .iter()
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect();
        (s, plan, chaser)
    }

    /// The paper's plan passes; a gamma that makes the bound overflow is named with
    /// the diffusion it meets, at the first node where the bound is infinite.
    #[test]
    fn an_infinite_bound_names_the_gamma_and_the_diffusion() {
        let (s, plan, chaser) = planned(PAPER);
        check_plan(&plan, &s, &chaser).unwrap();
        let mut huge = s.clone();
        huge.risk.gammas = vec![2.0, 1e300];
        let e = check_plan(&plan, &huge, &chaser).unwrap_err().to_string();
        assert!(e.contains("risk.gammas[1]") && e.contains("1e300"), "{e}");
        assert!(e.contains("noise.sigma_km_s32 = 5e-6"), "{e}");
        assert!(e.contains("node 1 "), "{e}");
    }

    /// A plan that cannot be made is named by the inputs it came from, before the
    /// cause; one that can is the planner's own plan, checked.
    #[test]
    fn a_failed_plan_names_its_inputs_and_a_good_one_is_the_planners() {
        let s = Scenario::from_toml(PAPER, "t").unwrap();
        let mut far = s.clone();
        // Started at rest: no periodic orbit through it near the guessed period.
        far.reference.initial_state = [0.77819, 0.0, 0.0, 0.0, 0.0, 0.0];
        let e = plan_run(&far).map(|_| ()).unwrap_err();
        assert!(matches!(e, Error::Context { .. }), "{e:?}");
        let text = e.to_string();
        assert!(
            text.starts_with(
                "planning from reference.initial_state = [0.77819, 0.0, 0.0, 0.0, 0.0, 0.0], \
                 reference.period_tu = 3.7247 (steering.nodes = 150) failed: orbit correction"
            ),
            "{text}"
        );
        let (_, plan, _) = planned(PAPER);
        let got = plan_run(&s).unwrap().plan;
        assert_eq!((got.nodes, got.chaser), (plan.nodes, plan.chaser));
    }

    /// `steering.p_sensitivity = false` skips the comparison solve, and the plan says
    /// so; the plan itself is the one made with it (the same solve at the same
    /// tolerance), and by default the determinacy is measured.
    #[test]
    fn the_sensitivity_solve_can_be_skipped_and_the_plan_says_so() {
        let s = Scenario::from_toml(PAPER, "t").unwrap();
        let mut off = s.clone();
        off.steering.p_sensitivity = Some(false);
        let (with, without) = (plan_run(&s).unwrap().plan, plan_run(&off).unwrap().plan);
        assert!(with.sdp.p_sensitivity.is_some() && with.sdp.p_sensitivity_skipped.is_none());
        assert!(without.sdp.p_sensitivity.is_none());
        assert_eq!(
            without.sdp.p_sensitivity_skipped.as_deref(),
            Some("steering.p_sensitivity = false")
        );
        assert_eq!(with.nodes, without.nodes);
        let json = String::from_utf8(without.to_json().unwrap()).unwrap();
        assert!(json.contains("\"p_sensitivity_skipped\": \"steering.p_sensitivity = false\""));
        let text = PAPER.replace(
            "target_sigma_vel_km_s = 6e-3",
            "target_sigma_vel_km_s = 6e-3\np_sensitivity = false",
        );
        assert_ne!(text, PAPER);
        assert_eq!(
            Scenario::from_toml(&text, "t")
                .unwrap()
                .steering
                .p_sensitivity,
            Some(false)
        );
    }

    #[test]
    fn the_available_memory_is_read_from_meminfo() {
        let text = "MemTotal:  16000000 kB\nMemFree: 1 kB\nMemAvailable:    2048 kB\n";
        assert_eq!(meminfo_available(text), Some(2048.0 * 1024.0));
        assert_eq!(meminfo_available("MemTotal: 1 kB\n"), None);
        assert_eq!(meminfo_available("MemAvailable: x kB\n"), None);
    }
}
