//! The relative-entropy bound of a scenario on different node spacings (the paper's
//! (50)-(51) on non-uniform grids): for uniform nodes and Sundman nodes dt ∝ r_moon^a (a = 1,
//! 1.5, 2), the plan's final bound at the smallest gamma by the paper's Euler scheme
//! and by the fine integration, and how many intervals the fine integration had to
//! refine beyond the monitor's 8 substeps.
//!
//! `cargo run --release --example bound_spacing -- scenarios/nrho-9-2-south.toml`

use klguard::entropy::bound::bound_table;
use klguard::scenario::Scenario;
use klguard::steering::nodes::NodeSpacing;
use klguard::steering::planner::plan;

fn main() {
    let path = std::env::args()
        .nth(1)
        .unwrap_or("scenarios/nrho-9-2-south.toml".into());
    let base = Scenario::from_file(std::path::Path::new(&path)).expect("scenario");
    let gamma = base.risk.gammas[0];
    println!(
        "{} ({} nodes), final bound at gamma = {gamma}\n",
        base.name, base.steering.nodes
    );
    println!("| spacing | dt min .. max (min) | Euler | fine | Euler / fine | intervals refined | most substeps |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let spacings = [
        ("uniform", NodeSpacing::Uniform),
        ("Sundman a = 1", NodeSpacing::Sundman { exponent: 1.0 }),
        ("Sundman a = 1.5", NodeSpacing::Sundman { exponent: 1.5 }),
        ("Sundman a = 2", NodeSpacing::Sundman { exponent: 2.0 }),
    ];
    for (name, sp) in spacings {
        let mut s = base.clone();
        s.steering.spacing = Some(sp);
        let p = plan(&s).expect("plan");
        let b = bound_table(&p, &[gamma], s.risk.r0, 8).expect("bound");
        let (e, f) = (*b.euler[0].last().unwrap(), *b.fine[0].last().unwrap());
        let minutes = s.units().tu_s / 60.0;
        let dts: Vec<f64> = p
            .nodes
            .windows(2)
            .map(|w| (w[1].t - w[0].t) * minutes)
            .collect();
        let (lo, hi) = dts
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &d| (a.min(d), b.max(d)));
        let refined = b.fine_substeps.iter().filter(|&&m| m > 8).count();
        let most = b.fine_substeps.iter().max().copied().unwrap_or(0);
        println!(
            "| {name} | {lo:.1} .. {hi:.1} | {e:.3e} | {f:.3e} | {:.3} | {refined} | {most} |",
            e / f
        );
    }
}
