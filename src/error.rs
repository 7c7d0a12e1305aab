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
    /// A computation its caller asked to stop before it finished (`what`).
    #[error("{what}: stopped before it finished")]
    Stopped { what: String },
    /// A failure with the inputs it came from named first (`context`), then the cause.
    #[error("{context}: {cause}")]
    Context { context: String, cause: Box<Error> },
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

    /// This error with `context` (the inputs it came from) named before it.
    pub fn context(self, context: impl Into<String>) -> Self {
        Error::Context {
            context: context.into(),
            cause: Box::new(self),
        }
    }
}
