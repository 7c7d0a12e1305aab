//! Risk (SPEC 7): nominal chance-constraint risks (half-space, keep-out ball) and the
//! distributionally robust bound B(lambda) with its minimizer.
pub mod adjusted;
pub mod ball;
pub mod binomial;
pub mod halfspace;
pub mod keepout;
pub mod normal;
pub mod robust;
