//! The library's error type: every failure names what was wrong and where.

use thiserror::Error;

/// Errors raised by the mathematics (bad input, solver failure).
#[derive(Debug, Error)]
pub enum Error {
    /// A scenario or configuration value is out of range or malformed.
    #[error("invalid scenario: field `{field}` = {value}: {reason}")]
    Scenario {
        field: String,
        value: String,
        reason: String,
    },
    /// A numerical input (matrix, vector, count) is unusable.
    #[error("invalid input `{what}`: {reason}")]
    Input { what: String, reason: String },
    /// The conic solver did not produce a usable solution.
    #[error("covariance-steering SDP failed: {0}")]
    Solver(crate::steering::sdp::SolveFailure),
    /// Robust planning could not meet its tolerance.
    #[error("robust planning failed: {0}")]
    Robust(crate::steering::robust::RobustFailure),
    /// An iterative method (differential correction, integrator) did not converge.
    #[error("{what} did not converge: {reason}")]
    Convergence { what: String, reason: String },
}

/// Result with the library's error.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Shorthand for an input error.
    pub fn input(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Input {
            what: what.into(),
            reason: reason.into(),
        }
    }
}
