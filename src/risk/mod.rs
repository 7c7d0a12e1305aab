//! Risk (SPEC 7): nominal chance-constraint risks (half-space, keep-out ball) and the
//! distributionally robust bound B(lambda) with its minimizer.
pub mod keepout;
