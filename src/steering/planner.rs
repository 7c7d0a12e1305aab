//! The planner: scenario -> [`Plan`]. It glues the reference (corrected
//! orbit, node times, means and FOH matrices, [`crate::steering::reference()`]) to the
//! covariance-steering SDP ([`crate::steering::sdp`]) with the scenario's boundary
//! covariances P0* and PN*; with a `[robust]` section, [`plan_scenario`] goes on to the
//! KL-robust plan ([`crate::steering::robust`]).

use serde::Serialize;

use crate::error::Result;
use crate::scenario::Scenario;
use crate::steering::robust::{self, RobustReport, RobustSettings};
use crate::steering::sdp::{self, SdpOptions, SdpSolution};
use crate::steering::{reference, Reference};
use crate::steering::{Plan, PlanNode};

/// A scenario's plan with what made it.
#[derive(Debug, Clone)]
pub struct Planned {
    pub plan: Plan,
    pub reference: Reference,
    /// The SDP solution the plan is made of (the last accepted one when robust).
    pub solution: SdpSolution,
    /// The robust iterations, when the scenario asks for a robust plan.
    pub robust: Option<RobustReport>,
}

impl Planned {
    /// Record the measure of `comparison` (the one [`plan_scenario_deferred`] left
    /// running) on the solution and the plan, waiting at most `timeout` (None: as
    /// long as it takes); gives the comparison back, nothing recorded, if it is still
    /// running.
    pub fn attach_within(
        &mut self,
        comparison: sdp::Comparison,
        timeout: Option<std::time::Duration>,
    ) -> Option<sdp::Comparison> {
        let left = comparison.attach_within(&mut self.solution, timeout);
        if left.is_none() {
            self.sensitivity_to_plan();
        }
        left
    }

    /// The plan with the measure of its `comparison` recorded, however long that
    /// takes: a deferred plan joined ([`plan_scenario`] of [`plan_scenario_deferred`]).
    pub fn joined(mut self, comparison: Option<sdp::Comparison>) -> Self {
        if let Some(c) = comparison {
            self.attach_within(c, None);
        }
        self
    }

    /// Wait for `comparison` and record its measure, looking every `period` whether
    /// `stopped` gives a reason to stop: then the comparison is given up and the plan
    /// says why it has no `p_sensitivity` (`"<reason> before the comparison solve at
    /// <tolerance> ended"`).
    pub fn attach_unless_stopped(
        &mut self,
        mut comparison: sdp::Comparison,
        period: std::time::Duration,
        stopped: impl Fn() -> Option<String>,
    ) {
        loop {
            if let Some(why) = stopped() {
                self.skip_sensitivity(&format!(
                    "{why} before the comparison solve at {:e} ended",
                    comparison.tolerance()
                ));
                return;
            }
            match self.attach_within(comparison, Some(period)) {
                None => return,
                Some(left) => comparison = left,
            }
        }
    }

    /// Say on the plan (not on the solution) that its `comparison` is still running,
    /// for a plan.json written meanwhile; [`Planned::attach_within`] and
    /// [`Planned::skip_sensitivity`] replace it.
    pub fn mark_sensitivity_pending(&mut self, comparison: &sdp::Comparison) {
        self.plan.sdp.p_sensitivity = None;
        self.plan.sdp.p_sensitivity_skipped = Some(format!(
            "pending: the comparison solve at {:e} had not ended when this was written",
            comparison.tolerance()
        ));
    }

    /// Record why the plan has no `p_sensitivity` (the comparison was given up).
    pub fn skip_sensitivity(&mut self, why: &str) {
        self.solution.summary.p_sensitivity = None;
        self.solution.summary.p_sensitivity_skipped = Some(why.to_string());
        self.sensitivity_to_plan();
    }

    /// The solution's measure (or why it has none) on the plan as well.
    fn sensitivity_to_plan(&mut self) {
        let sd = &self.solution.summary;
        self.plan.sdp.p_sensitivity = sd.p_sensitivity.clone();
        self.plan.sdp.p_sensitivity_skipped = sd.p_sensitivity_skipped.clone();
    }

    /// DIR/plan.json ([`PlanFile::to_json`]: the klguard that made it, the plan, the
    /// robust iterations when there are) and DIR/plan.bin (the plan alone,
    /// [`Plan::to_bincode`]), each written atomically.
    pub fn write(&self, dir: &std::path::Path) -> Result<()> {
        self.write_run(dir, None)
    }

    /// As [`Planned::write`], plan.json also recording the settings of the run the
    /// plan is for (under the key `settings`).
    pub fn write_run(
        &self,
        dir: &std::path::Path,
        settings: Option<&crate::report::RunSettings>,
    ) -> Result<()> {
        use crate::report::json::write_atomic;
        let file = PlanFile {
            plan: &self.plan,
            robust: self.robust.as_ref(),
            settings,
            replan: None,
        };
        write_atomic(&dir.join("plan.json"), &file.to_json()?)?;
        write_atomic(&dir.join("plan.bin"), &self.plan.to_bincode())
    }
}

/// The plan's fields, then `robust` when there is a report (absent, it serializes as
/// the plan alone, byte for byte). plan.json is [`PlanFile::to_json`].
#[derive(Debug, Serialize)]
pub struct PlanFile<'a> {
    #[serde(flatten)]
    pub plan: &'a Plan,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robust: Option<&'a RobustReport>,
    /// The run's effective settings, when the plan is a run's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub settings: Option<&'a crate::report::RunSettings>,
    /// A re-plan's version, first node, restarted R and reason (`plan-v<v>.json`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replan: Option<&'a crate::steering::replan::VersionRecord>,
}

impl PlanFile<'_> {
    /// plan.json: pretty-printed JSON with the klguard that wrote it first under the
    /// key `klguard` (as [`Plan::to_json`]), then the plan's fields and `robust`;
    /// without a report it is [`Plan::to_json`] byte for byte, and reading it back as
    /// a [`Plan`] ignores both keys.
    pub fn to_json(&self) -> Result<Vec<u8>> {
        #[derive(Serialize)]
        struct File<'a, 'b> {
            klguard: crate::version::BuildInfo,
            #[serde(flatten)]
            file: &'b PlanFile<'a>,
        }
        let file = File {
            klguard: crate::version::BuildInfo::current(),
            file: self,
        };
        serde_json::to_vec_pretty(&file)
            .map_err(|e| crate::error::Error::input("plan (JSON)", e.to_string()))
    }
}

/// [`plan_scenario`] without waiting for the SDP's comparison solve
/// ([`sdp::solve_deferred`], [`sdp::start_comparison`]): the plan as soon as it is
/// solved (no `p_sensitivity` yet) and the comparison of the plan kept (the Gaussian
/// one or the accepted robust iterate) still running, for [`Planned::attach_within`].
pub fn plan_scenario_deferred(
    scenario: &Scenario,
    options: &SdpOptions,
) -> Result<(Planned, Option<sdp::Comparison>)> {
    let r = reference(scenario)?;
    let (p0, pn) = (scenario.p0(), scenario.pn());
    let (solution, comparison) = sdp::solve_deferred(&r.intervals, &p0, &pn, options)?;
    let Some(set) = RobustSettings::from_scenario(scenario) else {
        let planned = Planned {
            plan: assemble_plan(&r, &solution),
            reference: r,
            solution,
            robust: None,
        };
        return Ok((planned, comparison));
    };
    let rs = robust::plan_robust(
        &r,
        &p0,
        &pn,
        scenario.keep_out_lu(),
        solution,
        comparison,
        &set,
        options,
    )?;
    let planned = Planned {
        plan: assemble_plan(&r, &rs.solution),
        reference: r,
        solution: rs.solution,
        robust: Some(rs.report),
    };
    Ok((planned, rs.comparison))
}

/// Plan a scenario as it asks: the Gaussian plan, or the robust one when its
/// `[robust]` section is present and enabled (with the determinacy of the plan kept,
/// when `options` ask for it).
pub fn plan_scenario(scenario: &Scenario, options: &SdpOptions) -> Result<Planned> {
    let (planned, comparison) = plan_scenario_deferred(scenario, options)?;
    Ok(planned.joined(comparison))
}

/// Plan a scenario with the default SDP options: the corrected orbit, the FOH
/// discretization on the scenario's nodes, the SDP from P0* to PN*, the gains, and the
/// chaser at the nodes. An SDP that clarabel does not solve is
/// [`crate::Error::Solver`], never a plan. See [`crate::steering`] for an example.
pub fn plan(scenario: &Scenario) -> Result<Plan> {
    plan_with(scenario, &SdpOptions::default()).map(|(plan, _, _)| plan)
}

/// Plan a scenario, returning also the reference and the full SDP solution (U_k, Y_k,
/// phase timings) for diagnostics and benchmarks.
pub fn plan_with(
    scenario: &Scenario,
    options: &SdpOptions,
) -> Result<(Plan, Reference, SdpSolution)> {
    let r = reference(scenario)?;
    let sol = sdp::solve(&r.intervals, &scenario.p0(), &scenario.pn(), options)?;
    let plan = assemble_plan(&r, &sol);
    Ok((plan, r, sol))
}

/// The plan of a reference and its SDP solution.
pub fn assemble_plan(r: &Reference, sol: &SdpSolution) -> Plan {
    let nodes = r
        .times
        .iter()
        .zip(&r.means)
        .zip(sol.p.iter().zip(&sol.gains))
        .enumerate()
        .map(|(k, ((t, mean), (cov, gain)))| PlanNode {
            k,
            t: *t,
            mean: *mean,
            cov: *cov,
            gain: *gain,
        })
        .collect();
    Plan {
        units: r.units,
        mu: r.model.mu,
        sigma_n: r.sigma_n,
        orbit: r.orbit_summary(),
        sdp: sol.summary.clone(),
        nodes,
        chaser: r.chaser.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER_5E6: &str = include_str!("../../scenarios/paper-sigma5e-6.toml");
    const PAPER_1E6: &str = include_str!("../../scenarios/paper-sigma1e-6.toml");
    const NRHO: &str = include_str!("../../scenarios/nrho-9-2-south.toml");
    const HALO: &str = include_str!("../../scenarios/halo-l2-south.toml");

    /// A deferred plan is the plan (bit for bit), and its measure, once attached, is
    /// the joined solve's; a stop before the comparison ends leaves the plan with the
    /// reason instead, on the plan and the solution alike.
    #[test]
    fn a_deferred_plan_gets_its_measure_or_the_reason_it_has_none() {
        let s = Scenario::from_toml(PAPER_5E6, "paper").unwrap();
        let joined = plan_scenario(&s, &SdpOptions::default()).unwrap();
        let (mut planned, c) = plan_scenario_deferred(&s, &SdpOptions::default()).unwrap();
        assert!(planned.plan.sdp.p_sensitivity.is_none());
        assert_eq!(planned.plan.nodes, joined.plan.nodes);
        let c = c.expect("a comparison");
        planned.mark_sensitivity_pending(&c);
        let pending = planned
            .plan
            .sdp
            .p_sensitivity_skipped
            .clone()
            .unwrap_or_default();
        assert!(
            pending.starts_with("pending: the comparison solve at 1e-10"),
            "{pending}"
        );
        let period = std::time::Duration::from_millis(5);
        planned.attach_unless_stopped(c, period, || None);
        let mut sdp = planned.plan.sdp.clone();
        sdp.solve_seconds = joined.plan.sdp.solve_seconds;
        assert_eq!(sdp, joined.plan.sdp);
        assert!(sdp.p_sensitivity.is_some());
        assert_eq!(planned.solution.summary.p_sensitivity, sdp.p_sensitivity);

        let (mut stopped, c) = plan_scenario_deferred(&s, &SdpOptions::default()).unwrap();
        let c = c.expect("a comparison");
        stopped.mark_sensitivity_pending(&c);
        stopped.attach_unless_stopped(c, period, || Some("the run was stopped (signal 15)".into()));
        let why = "the run was stopped (signal 15) before the comparison solve at 1e-10 ended";
        for sd in [&stopped.plan.sdp, &stopped.solution.summary] {
            assert!(sd.p_sensitivity.is_none());
            assert_eq!(sd.p_sensitivity_skipped.as_deref(), Some(why));
        }
        assert_eq!(stopped.plan.nodes, joined.plan.nodes);
    }

    fn check_paper_plan(text: &str) -> Plan {
        let s = Scenario::from_toml(text, "paper").unwrap();
        let (plan, r, sol) = plan_with(&s, &SdpOptions::default()).unwrap();
        let sd = &plan.sdp;
        eprintln!("{}: {sd:?} timing {:?}", s.name, sol.timing);
        assert_eq!(sd.status, crate::steering::PlanStatus::Solved);
        assert!(sd.objective > 0.0 && sd.objective.is_finite());
        assert!(
            sd.relaxation_gap < 1e-3,
            "relaxation gap {:e}",
            sd.relaxation_gap
        );
        assert!(
            sd.recursion_consistency < 1e-4,
            "recursion consistency {:e}",
            sd.recursion_consistency
        );
        // The planar DRO separates exactly into in-plane and out-of-plane blocks (the
        // 4-5x speed-up of the SDP depends on it).
        let groups = sdp::coupling_groups(&r.intervals, &s.p0(), &s.pn());
        let blocks: Vec<(Vec<usize>, Vec<usize>)> =
            groups.into_iter().map(|g| (g.state, g.control)).collect();
        assert_eq!(
            blocks,
            vec![(vec![0, 1, 3, 4], vec![0, 1]), (vec![2, 5], vec![2])]
        );
        let n = s.steering.nodes;
        assert_eq!(plan.nodes.len(), n);
        assert_eq!(plan.nodes[0].cov, s.p0());
        assert_eq!(plan.nodes[n - 1].cov, s.pn());
        for (k, node) in plan.nodes.iter().enumerate() {
            assert_eq!(node.k, k);
            assert_eq!(node.t, r.times[k]);
            assert_eq!(node.mean, r.means[k]);
            let p = node.cov;
            assert!((p - p.transpose()).abs().max() <= 1e-14 * p.abs().max());
            let ev = p.symmetric_eigen().eigenvalues;
            assert!(ev.min() > 0.0, "P_{k} eigenvalues {ev:?}");
        }
        // The chaser at every node; its positions are the states' first three rows.
        assert_eq!(plan.chaser, r.chaser);
        let pos = plan.chaser_positions();
        assert_eq!(pos.len(), n);
        assert_eq!(pos[127], r.chaser[127].fixed_rows::<3>(0).into_owned());
        plan
    }

    #[test]
    fn paper_plans_solve_with_a_tight_relaxation() {
        check_paper_plan(PAPER_1E6);
        let plan = check_paper_plan(PAPER_5E6);

        // The plan.json schema, row-major matrices.
        let v = serde_json::to_value(&plan).unwrap();
        for key in ["lu_km", "tu_s", "vu_km_s"] {
            assert!(v["units"][key].is_f64(), "units.{key}");
        }
        for key in [
            "vy0",
            "period_tu",
            "closure_error_uncorrected",
            "closure_error",
        ] {
            assert!(v["orbit"][key].is_f64(), "orbit.{key}");
        }
        assert!(v["orbit"]["closure_error"].as_f64().unwrap() < 1e-10);
        assert_eq!(v["sdp"]["status"], "Solved");
        assert!(v["sdp"]["iterations"].is_u64());
        let ps = &v["sdp"]["p_sensitivity"];
        assert_eq!(ps["tolerance"].as_f64(), Some(1e-8));
        assert_eq!(ps["compared_tolerance"].as_f64(), Some(1e-10));
        // Measured 5.8e-5 on the paper scenarios (P_k of the 1e-8 solve against the
        // 1e-10 one); the bound moves by about twice that.
        assert!(ps["max_rel_change"].as_f64().unwrap() < 1e-3, "{ps}");
        for key in [
            "objective",
            "relaxation_gap",
            "recursion_consistency",
            "solve_seconds",
        ] {
            assert!(v["sdp"][key].is_f64(), "sdp.{key}");
        }
        let nodes = v["nodes"].as_array().unwrap();
        assert_eq!(nodes.len(), plan.nodes.len());
        let k = 37;
        let (node, json) = (&plan.nodes[k], &nodes[k]);
        assert_eq!(json["k"], k);
        assert_eq!(json["t_tu"].as_f64().unwrap(), node.t);
        let num = |x: &serde_json::Value, i: usize| x.as_array().unwrap()[i].as_f64().unwrap();
        assert_eq!(json["mean"].as_array().unwrap().len(), 6);
        assert_eq!(json["cov"].as_array().unwrap().len(), 36);
        assert_eq!(json["gain"].as_array().unwrap().len(), 18);
        for i in 0..6 {
            assert_eq!(num(&json["mean"], i), node.mean[i]);
            for j in 0..6 {
                assert_eq!(num(&json["cov"], 6 * i + j), node.cov[(i, j)]);
            }
        }
        for c in 0..3 {
            for d in 0..6 {
                assert_eq!(num(&json["gain"], 6 * c + d), node.gain[(c, d)]);
            }
        }
        // The gain is not symmetric, so row-major is distinguishable from column-major.
        assert_ne!(node.gain[(0, 1)], node.gain[(1, 0)]);
        // plan.json without a robust report is the plan alone, byte for byte.
        let file = PlanFile {
            plan: &plan,
            robust: None,
            settings: None,
            replan: None,
        };
        assert_eq!(
            serde_json::to_vec_pretty(&file).unwrap(),
            serde_json::to_vec_pretty(&plan).unwrap()
        );
        // JSON and bincode round trips.
        let back: Plan = serde_json::from_value(v).unwrap();
        assert_eq!(back, plan);
        assert_eq!(Plan::from_bincode(&plan.to_bincode()).unwrap(), plan);
        // Also without the optional fields, and with the other one.
        let mut bare = plan.clone();
        bare.sdp.p_sensitivity = None;
        assert_eq!(Plan::from_bincode(&bare.to_bincode()).unwrap(), bare);
        bare.sdp.p_sensitivity_skipped = Some("steering.p_sensitivity = false".into());
        assert_eq!(Plan::from_bincode(&bare.to_bincode()).unwrap(), bare);
        // plan.json: the build first, then the plan, which reads back exactly.
        let bytes = plan.to_json().unwrap();
        let file: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(file["klguard"]["version"], crate::version::VERSION);
        assert_eq!(
            file["klguard"]["commit"].as_str(),
            crate::version::GIT_COMMIT
        );
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert!(text.find("\"klguard\"") < text.find("\"units\""));
        assert_eq!(serde_json::from_slice::<Plan>(&bytes).unwrap(), plan);
        let file = PlanFile {
            plan: &plan,
            robust: None,
            settings: None,
            replan: None,
        };
        assert_eq!(file.to_json().unwrap(), bytes);
    }

    #[test]
    fn nrho_and_halo_plans_solve_the_coupled_problem() {
        // Spatial orbits couple all nine components: one group, 9x9 cones. The NRHO's
        // perilune stretches the covariance by orders of magnitude (the diagonal
        // scaling stalls at AlmostSolved there); the bridge scaling must solve it with
        // a tight relaxation and gains consistent with the exact recursion.
        for (text, name) in [(NRHO, "nrho"), (HALO, "halo")] {
            let s = Scenario::from_toml(text, name).unwrap();
            let (plan, r, sol) = plan_with(&s, &SdpOptions::default()).unwrap();
            let sd = &plan.sdp;
            eprintln!("{name}: {sd:?} timing {:?}", sol.timing);
            assert_eq!(sd.status, crate::steering::PlanStatus::Solved);
            let groups = sdp::coupling_groups(&r.intervals, &s.p0(), &s.pn());
            assert_eq!(groups.len(), 1, "{name}: {groups:?}");
            assert_eq!((groups[0].state.len(), groups[0].control.len()), (6, 3));
            // Measured: NRHO gap 2.8e-8, consistency 6e-13; halo 1.7e-10, 9e-14.
            assert!(
                sd.relaxation_gap < 1e-6,
                "{name}: gap {:e}",
                sd.relaxation_gap
            );
            assert!(
                sd.recursion_consistency < 1e-9,
                "{name}: {:e}",
                sd.recursion_consistency
            );
            assert!(sd.iterations < 30, "{name}: {} iterations", sd.iterations);
            let ps = sd.p_sensitivity.as_ref().expect("measured");
            assert!(ps.max_rel_change < 1e-3, "{name}: {ps:?}");
            for (k, node) in plan.nodes.iter().enumerate() {
                assert!(node.cov.cholesky().is_some(), "{name}: P_{k} not PD");
            }
            assert_eq!(plan.nodes[0].cov, s.p0());
            assert_eq!(*plan.nodes.last().map(|n| &n.cov).unwrap(), s.pn());
        }
    }
}
