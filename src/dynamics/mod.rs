//! Dynamics: the CR3BP model (SPEC 2), integrators, the corrected reference orbit
//! (SPEC 3), state transition matrices and the chaser (SPEC 10).

pub mod chaser;
pub mod correction;
pub mod cr3bp;
pub mod integrate;
pub mod orbit;

pub use cr3bp::Cr3bp;
pub use orbit::OrbitSummary;
