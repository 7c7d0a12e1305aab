//! The checks of a scenario that need its plan, made once before a plan is published
//! or written: the relative-entropy bound of every gamma stays finite at
//! every node (its rate divides by sigma_n^2 and grows with gamma), and the keep-out
//! ball's nominal probability can be evaluated at every node to its stated accuracy
//! (`risk::ball`). A failure names the scenario fields that cause it, never the
//! derived quantity (R, a quadrature).

use crate::entropy::bound::bound_table;
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3};
use crate::risk::ball::ball_probability;
use crate::scenario::{num, Scenario};
use crate::steering::Plan;
use crate::verdict::FINE_SUBSTEPS;
use rayon::prelude::*;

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
}
