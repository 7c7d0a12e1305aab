//! Risk: nominal chance-constraint risks under the Gaussian plan (half-space
//! [`halfspace`], the paper's (13)-(14); keep-out ball [`ball`]; their geometry
//! [`keepout`]), the distributionally robust bound B(lambda) with its minimizer
//! ([`robust`], (11), (14)) and the nominal level that meets a robust tolerance
//! ([`adjusted`]), the standard normal ([`normal`]) and the empirical
//! fraction's confidence interval ([`binomial`]). Probabilities in [0, 1], kept
//! with their logarithms where they underflow.
pub mod adjusted;
pub mod ball;
pub mod binomial;
pub mod halfspace;
pub mod keepout;
pub mod normal;
pub mod robust;
