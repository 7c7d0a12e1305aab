//! Steering: first-order-hold discretization (SPEC 4) and the covariance-steering
//! SDP (SPEC 5), producing a [`plan::Plan`]; [`reference`] gathers what the SDP
//! needs from a scenario (orbit, node times, FOH matrices, chaser).

pub mod closed_loop;
pub mod foh;
pub mod plan;
pub mod planner;
pub mod reference;
pub mod robust;
pub mod sdp;

pub use crate::dynamics::orbit::OrbitSummary;
pub use foh::FohInterval;
pub use plan::{Plan, PlanNode, PlanStatus, SdpSummary};
pub use reference::{reference, Reference};
