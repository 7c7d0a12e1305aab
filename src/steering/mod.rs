//! Steering: first-order-hold discretization ([`foh`], the paper's (39)-(44)) and the
//! covariance-steering SDP ([`sdp`], (45)-(49)), producing a [`plan::Plan`];
//! [`mod@reference`] gathers what the SDP needs from a scenario (orbit, node times, FOH
//! matrices, chaser) and [`planner`] runs the whole chain.
//!
//! ```
//! use klguard::scenario::{PaperCase, Scenario};
//! let mut s = Scenario::paper(PaperCase::Sigma5e6);
//! s.set_nodes(20);
//! let plan = klguard::steering::planner::plan(&s)?;
//! assert_eq!(plan.nodes.len(), 20);
//! assert_eq!(plan.nodes[0].cov, s.p0()); // the boundary covariances hold exactly
//! assert_eq!(plan.nodes[19].cov, s.pn());
//! assert_eq!(plan.chaser_positions().len(), 20);
//! # Ok::<(), klguard::Error>(())
//! ```

pub mod closed_loop;
pub mod foh;
pub mod nodes;
pub mod plan;
pub mod planner;
pub mod reference;
pub mod replan;
pub mod robust;
pub mod sdp;

pub use crate::dynamics::orbit::OrbitSummary;
pub use foh::FohInterval;
pub use plan::{PSensitivity, Plan, PlanNode, PlanStatus, SdpSummary};
pub use reference::{reference, Reference};
