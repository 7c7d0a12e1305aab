//! Steering: first-order-hold discretization (SPEC 4) and the covariance-steering
//! SDP (SPEC 5), producing a [`plan::Plan`].

pub mod closed_loop;
pub mod foh;
pub mod plan;
pub mod planner;
pub mod sdp;

pub use foh::FohInterval;
pub use plan::{OrbitSummary, Plan, PlanNode, SdpSummary};
