use klguard::scenario::Scenario;
use klguard::steering::planner::plan_scenario;
use klguard::steering::sdp::SdpOptions;
fn main() {
    let mut args = std::env::args().skip(1);
    let path = args.next().unwrap();
    let mut s = Scenario::from_file(std::path::Path::new(&path)).unwrap();
    if let Some(g) = args.next() {
        s.robust.as_mut().unwrap().gamma = g.parse().unwrap();
    }
    if let Some(c) = args.next() {
        s.robust.as_mut().unwrap().constraint = if c == "ball" {
            klguard::scenario::RobustConstraint::Ball
        } else {
            klguard::scenario::RobustConstraint::Halfspace
        };
    }
    if let Some(d) = args.next() {
        s.robust.as_mut().unwrap().tolerance = Some(d.parse().unwrap());
    }
    let t = std::time::Instant::now();
    match plan_scenario(&s, &SdpOptions::default()) {
        Ok(p) => {
            let r = p.robust.unwrap();
            eprintln!(
                "nodes {:?}..{:?} ({})",
                r.nodes.first(),
                r.nodes.last(),
                r.nodes.len()
            );
            for it in &r.iterations {
                eprintln!(
                    "it {} E {:.4e} maxb {:.3e}@{} sdp {} {:.2}s active {} Rmax {:.3e}",
                    it.iteration,
                    it.energy,
                    it.max_bound,
                    it.worst_node,
                    it.sdp_iterations,
                    it.solve_seconds,
                    it.active.len(),
                    it.r.iter().cloned().fold(0.0, f64::max)
                );
            }
            eprintln!("stop {:?}", r.stop);
            eprintln!(
                "E ratio {:.3} unprotected {:?} total {:.2}s",
                r.energy / r.gaussian_energy,
                r.unprotected(),
                t.elapsed().as_secs_f64()
            );
            let pn = &p.plan.nodes;
            for k in (0..pn.len()).step_by(10) {
                let fb = &r.final_nodes[k];
                eprintln!(
                    "  k {k} R {:.3e} lnr {:.2} b {:.3e} c {} sig_r {:.1} km",
                    fb.r,
                    fb.ln_risk,
                    fb.bound,
                    fb.constrained,
                    (pn[k].cov[(0, 0)] + pn[k].cov[(1, 1)] + pn[k].cov[(2, 2)]).sqrt()
                        * p.plan.units.lu_km
                );
            }
        }
        Err(e) => eprintln!("error: {e} ({:.2}s)", t.elapsed().as_secs_f64()),
    }
}
