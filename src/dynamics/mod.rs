//! Dynamics: the CR3BP model ([`cr3bp`], the paper's (52)-(53)), the integrator
//! ([`integrate`]), the corrected periodic reference orbit and its state transition
//! matrix ([`orbit`]), its corrections ([`correction`], [`shooting`]) and the uncontrolled chaser ([`chaser`]). Normalized units
//! throughout (LU, TU, VU, see [`crate::units`]).

pub mod chaser;
pub mod correction;
pub mod cr3bp;
pub mod integrate;
pub mod orbit;
pub mod shooting;

pub use cr3bp::Cr3bp;
pub use orbit::OrbitSummary;
