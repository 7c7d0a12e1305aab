//! Run identifiers: the name that keeps two runs on one machine apart.
//!
//! A run id is 1 to [`RUN_ID_MAX`] characters from `[A-Za-z0-9._-]`. On the wire it is
//! a fixed `[u8; RUN_ID_BYTES]`, ASCII, NUL-padded (at least one trailing NUL), so a C
//! or Python peer can read it as a C string.

use core::fmt;

use crate::error::ContractError;

/// Bytes of the run id field in every message.
pub const RUN_ID_BYTES: usize = 64;
/// Longest run id, characters (one byte is kept for the terminating NUL).
pub const RUN_ID_MAX: usize = 48;

/// A validated run id.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

impl RunId {
    /// Validate a run id given as text.
    pub fn new(text: &str) -> Result<Self, ContractError> {
        if text.is_empty() || text.len() > RUN_ID_MAX {
            return Err(ContractError::new(
                None,
                "run_id",
                format!("`{text}` must be 1 to {RUN_ID_MAX} characters long"),
            ));
        }
        if let Some(c) = text
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')))
        {
            return Err(ContractError::new(
                None,
                "run_id",
                format!("`{text}` contains {c:?}; allowed are A-Z a-z 0-9 . _ -"),
            ));
        }
        Ok(RunId(text.to_string()))
    }

    /// The text form.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The wire form: ASCII, NUL-padded.
    pub fn to_bytes(&self) -> [u8; RUN_ID_BYTES] {
        let mut b = [0u8; RUN_ID_BYTES];
        b[..self.0.len()].copy_from_slice(self.0.as_bytes());
        b
    }

    /// Does a message's run id field name this run (exactly, with NUL padding)?
    pub fn matches(&self, field: &[u8; RUN_ID_BYTES]) -> bool {
        *field == self.to_bytes()
    }
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// Printable form of a wire run id (for diagnostics about a foreign one).
pub fn run_id_lossy(field: &[u8; RUN_ID_BYTES]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(RUN_ID_BYTES);
    String::from_utf8_lossy(&field[..end]).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_padding() {
        let r = RunId::new("paper-5e-6.0042").unwrap();
        let b = r.to_bytes();
        assert_eq!(&b[..15], b"paper-5e-6.0042");
        assert!(b[15..].iter().all(|&x| x == 0));
        assert!(r.matches(&b));
        assert_eq!(run_id_lossy(&b), "paper-5e-6.0042");
        // A prefix of a run id is another run.
        let other = RunId::new("paper-5e-6.004").unwrap();
        assert!(!other.matches(&b));
    }

    #[test]
    fn bad_ids_are_refused_with_the_reason() {
        assert!(RunId::new("").is_err());
        let e = RunId::new("a/b").unwrap_err().to_string();
        assert!(e.contains("'/'"), "{e}");
        assert!(RunId::new(&"x".repeat(RUN_ID_MAX + 1)).is_err());
        assert!(RunId::new(&"x".repeat(RUN_ID_MAX)).is_ok());
    }
}
