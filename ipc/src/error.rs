//! The contract's error: a message (or an argument) that breaks the contract, naming
//! the node and the field.

use core::fmt;

/// A contract violation: which node (when known), which field, what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ContractError {
    /// Node index the message claimed, if any.
    pub k: Option<u64>,
    /// The offending field, e.g. `cov[3][4]`.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl ContractError {
    pub fn new(k: Option<u64>, field: impl Into<String>, reason: impl Into<String>) -> Self {
        ContractError {
            k,
            field: field.into(),
            reason: reason.into(),
        }
    }
}

impl fmt::Display for ContractError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.k {
            Some(k) => write!(f, "node {k}: field `{}`: {}", self.field, self.reason),
            None => write!(f, "field `{}`: {}", self.field, self.reason),
        }
    }
}

impl std::error::Error for ContractError {}

/// An iceoryx2 failure with the operation and service it concerned.
#[derive(Debug, Clone, PartialEq)]
pub struct IpcError {
    /// What was being done, e.g. "open service klguard/r1/stats".
    pub context: String,
    /// iceoryx2's description.
    pub detail: String,
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.context, self.detail)
    }
}

impl std::error::Error for IpcError {}

/// Attach context to an iceoryx2 result.
pub trait Context<T> {
    fn context(self, what: impl FnOnce() -> String) -> Result<T, IpcError>;
}

impl<T, E: fmt::Debug> Context<T> for Result<T, E> {
    fn context(self, what: impl FnOnce() -> String) -> Result<T, IpcError> {
        self.map_err(|e| IpcError {
            context: what(),
            detail: format!("{e:?}"),
        })
    }
}
