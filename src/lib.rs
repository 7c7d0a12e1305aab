//! klguard: how wrong is a Gaussian covariance-steering plan about its risk?
//!
//! A planner that takes its state distribution to be Gaussian can be wrong about the
//! risk it takes. klguard plans a covariance-steering guidance around a CR3BP orbit,
//! integrates an upper bound on the relative entropy (KLD) between the true state law
//! and the planned Gaussian, turns it into a distributionally robust bound on the
//! chance of entering a keep-out sphere, and checks all of it against a Monte Carlo of
//! the nonlinear stochastic dynamics. The mathematics is that of Wolf & McMahon,
//! "Relative Entropy-Bounded Ambiguous Chance Constraints for Robust Planning in
//! Nonlinear Systems"; each module states the formulas it implements, with units, and
//! cites the paper's equations by their published numbers, "(34)".
//!
//! The library holds the mathematics and nothing else: it knows nothing of
//! processes, shared memory or terminals. The binaries (package `klguard-cli`) wire
//! it to iceoryx2 through the contract crate `klguard-ipc`.
//!
//! # The whole pipeline in one process
//!
//! Scenario → plan → bounds → Monte Carlo → a verdict per node. This is what
//! `klguard run` does across three processes, on a coarser grid and fewer particles
//! so that it runs in a few seconds:
//!
//! ```
//! use klguard::montecarlo::{self, McConfig};
//! use klguard::scenario::{PaperCase, Scenario};
//! use klguard::verdict::Monitor;
//!
//! // The paper's case, edited in code (km, km/s, s; see `scenario`).
//! let mut scenario = Scenario::paper(PaperCase::Sigma5e6);
//! scenario.set_nodes(30); // keeps the snapshot nodes valid
//! scenario.montecarlo.particles = 500;
//! scenario.validate()?;
//!
//! // Corrected orbit, first-order-hold discretization, covariance-steering SDP.
//! let plan = klguard::steering::planner::plan(&scenario)?;
//! let chaser = plan.chaser_positions(); // LU, one per node
//!
//! // Everything that depends on the plan alone: the KLD bounds (every gamma, both
//! // integrations), the nominal and robust keep-out risks.
//! let monitor = Monitor::new(&plan, &scenario, &chaser)?;
//! let euler = &monitor.bounds().euler; // [gamma][node], nats
//!
//! // The Monte Carlo truth in process, as `klguard run` configures it.
//! let mut stats = Vec::new();
//! montecarlo::run(
//!     &plan,
//!     &chaser,
//!     scenario.keep_out_lu(),
//!     &McConfig::from_scenario(&scenario),
//!     |node| stats.push(node.stats),
//!     |_done, _total| {},
//! )?;
//!
//! // One verdict per node: the surrogate KLD against the bound, the risks, flags.
//! for s in &stats {
//!     let v = monitor.evaluate(s, None)?;
//!     assert_eq!(v.kld_bound[0], euler[0][v.k]);
//!     assert!(v.risk_bound_ball[0] >= v.risk_nominal_ball);
//! }
//! assert_eq!(stats.len(), 30);
//! # Ok::<(), klguard::Error>(())
//! ```
//!
//! # Where each piece is
//!
//! | step | module | the paper |
//! | --- | --- | --- |
//! | units (km, s ↔ LU, TU, VU) | [`units`] | Table I |
//! | CR3BP drift, Jacobian, Hessians | [`dynamics::cr3bp`] | (52)-(53), (6), (30) |
//! | periodic reference orbit | [`dynamics::orbit`] | Sec. VI-B |
//! | chaser from its conjunction | [`dynamics::chaser`] | Sec. VI-B |
//! | first-order-hold matrices | [`steering::foh`] | (39)-(44) |
//! | covariance-steering SDP | [`steering::sdp`] | (45)-(49) |
//! | relative-entropy growth bound | [`entropy::bound`] | (34)-(35), (50)-(51) |
//! | surrogate truth (Gaussian KLD) | [`entropy::gaussian`] | (54)-(55) |
//! | non-Gaussian part (k-NN) | [`entropy::knn`] | beyond the paper |
//! | nominal risks | [`risk::halfspace`], [`risk::ball`] | (13)-(14) |
//! | robust risk bound, lambda* | [`risk::robust`] | (10)-(11), (14)-(15) |
//! | Monte Carlo truth | [`montecarlo`] | (1), (36)-(38) |
//! | per-node verdict | [`verdict`] | Sec. VI-C |
//! | report.json, nodes.csv, figures | [`report`] | Figs. 1-5 |
//!
//! Conventions everywhere: the state is x = [x, y, z, vx, vy, vz] in the rotating
//! frame, in CR3BP normalized units inside the numerics (length LU, time TU,
//! velocity VU); km, km/s and s only in scenarios and reports. Relative entropies are
//! in nats, probabilities in [0, 1].
//!
//! [`preflight`] checks a plan against what the monitor will compute from it, before
//! anything runs.

pub mod dynamics;
pub mod entropy;
pub mod error;
pub mod linalg;
pub mod montecarlo;
pub mod preflight;
pub mod report;
pub mod risk;
pub mod scenario;
pub mod steering;
pub mod units;
pub mod verdict;
pub mod version;

pub use error::{Error, Result};
pub use scenario::Scenario;
pub use steering::{Plan, PlanNode};
pub use verdict::{Monitor, Verdict};
pub use version::{BuildInfo, VERSION, VERSION_TEXT};
