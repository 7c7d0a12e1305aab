//! klguard: how wrong is a Gaussian covariance-steering plan about its risk?
//!
//! The library holds the mathematics of `shared/SPEC.md` and nothing else: it knows
//! nothing of processes, shared memory or terminals. The binaries in `bin/` wire it
//! to iceoryx2 (through the contract crate `klguard-ipc`).
//!
//! Data flows one way: [`scenario`] → plan ([`dynamics`], [`steering`]) → particles
//! ([`montecarlo`]) → verdict ([`entropy`], [`risk`], [`verdict`]) → [`report`];
//! [`preflight`] checks a plan against what the monitor will compute from it.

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
