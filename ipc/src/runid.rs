//! Run identity: the run id that names a run's services, the run token that tells
//! this launch of a run from any other launch with the same id, and producer ids.
//!
//! A run id is 1 to [`RUN_ID_MAX`] characters from `[A-Za-z0-9._-]`, not starting with
//! `-` (it would read as an option). On the wire it is a fixed `[u8; RUN_ID_BYTES]`,
//! ASCII, NUL-padded (at least one trailing NUL), so a C or Python peer can read it as
//! a C string.
//!
//! A run token is a random non-zero u64 drawn once per launch (by the launcher, or by
//! guidance when it is started by hand). The plan header carries it and every message
//! of the run repeats it; a consumer rejects any message whose token is not the one
//! of the plan it works on, so leftovers of an earlier launch under the same id (a
//! history, a stopped process) cannot enter a new one.

use core::fmt;
use core::str::FromStr;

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
        if text.starts_with('-') {
            return Err(ContractError::new(
                None,
                "run_id",
                format!("`{text}` must not start with '-'"),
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

    /// A fresh run id: `<name>-<pid>-<microseconds>`, the name reduced to the run-id
    /// alphabet (other characters become `_`).
    pub fn generate(name: &str) -> Self {
        let clean: String = name
            .trim_start_matches('-')
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                    c
                } else {
                    '_'
                }
            })
            .take(RUN_ID_MAX - 24)
            .collect();
        let clean = if clean.is_empty() {
            "run".into()
        } else {
            clean
        };
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() % 1_000_000_000_000);
        RunId(format!("{clean}-{}-{t}", std::process::id()))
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

impl FromStr for RunId {
    type Err = ContractError;
    fn from_str(s: &str) -> Result<Self, ContractError> {
        RunId::new(s)
    }
}

/// A random non-zero u64 from the operating system (falls back to the pid and the
/// clock if the system has no entropy source).
fn random_nonzero() -> u64 {
    loop {
        let v = getrandom::u64().unwrap_or_else(|_| {
            let t = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
            t.rotate_left(17) ^ ((std::process::id() as u64) << 32)
        });
        if v != 0 {
            return v;
        }
    }
}

/// The token of one launch of a run: random, non-zero. Written as 16 hex digits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RunToken(u64);

impl RunToken {
    /// A fresh random token.
    pub fn generate() -> Self {
        RunToken(random_nonzero())
    }

    /// A token from the wire: 0 is never a token.
    pub fn from_wire(v: u64) -> Result<Self, ContractError> {
        if v == 0 {
            Err(ContractError::new(
                None,
                "run_token",
                "0 is not a run token",
            ))
        } else {
            Ok(RunToken(v))
        }
    }

    /// The wire form.
    pub fn get(self) -> u64 {
        self.0
    }
}

impl fmt::Display for RunToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

impl FromStr for RunToken {
    type Err = ContractError;
    /// 1 to 16 hex digits, not all zero.
    fn from_str(s: &str) -> Result<Self, ContractError> {
        let bad = || {
            ContractError::new(
                None,
                "run_token",
                format!("`{s}` must be 1 to 16 hex digits, not 0"),
            )
        };
        if s.is_empty() || s.len() > 16 {
            return Err(bad());
        }
        let v = u64::from_str_radix(s, 16).map_err(|_| bad())?;
        RunToken::from_wire(v).map_err(|_| bad())
    }
}

/// What a consumer expects of every message of the run it works on: this run id,
/// this launch's token, and the version of the plan in use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunIdentity {
    pub id: RunId,
    pub token: RunToken,
    pub plan_version: u64,
}

/// A fresh producer id (random, non-zero): unique per producer instance, so that a
/// restarted producer is told from the one it replaces.
pub fn producer_id() -> u64 {
    random_nonzero()
}

/// Printable form of a wire run id (for diagnostics about a foreign one).
pub fn run_id_lossy(field: &[u8; RUN_ID_BYTES]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(RUN_ID_BYTES);
    String::from_utf8_lossy(&field[..end]).into_owned()
}

/// A run id no other test's run uses (its tag, the process id and the time), with
/// iceoryx2's logging set up: for the unit tests that open a run's services.
#[cfg(test)]
pub(crate) fn unique_test_run(tag: &str) -> RunId {
    crate::init_iceoryx_logging();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    RunId::new(&format!("ut-{tag}-{}-{nanos}", std::process::id())).unwrap()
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
        let e = RunId::new("-x").unwrap_err();
        assert!(e.reason.contains("must not start with '-'"), "{e}");
    }

    #[test]
    fn generated_ids_are_valid_and_keep_the_name() {
        let r = RunId::generate("paper sigma/5e-6");
        assert!(r.as_str().starts_with("paper_sigma_5e-6-"), "{r}");
        assert_eq!(RunId::new(r.as_str()).unwrap(), r);
        let long = RunId::generate(&"n".repeat(200));
        assert!(long.as_str().len() <= RUN_ID_MAX, "{long}");
        assert!(RunId::generate("--").as_str().starts_with("run-"));
    }

    #[test]
    fn tokens_are_random_nonzero_and_round_trip_as_hex() {
        let (a, b) = (RunToken::generate(), RunToken::generate());
        assert_ne!(a, b, "two draws of 64 random bits collided");
        assert_ne!(a.get(), 0);
        let text = a.to_string();
        assert_eq!(text.len(), 16);
        assert_eq!(text.parse::<RunToken>().unwrap(), a);
        assert!("0".parse::<RunToken>().is_err());
        assert!("xyz".parse::<RunToken>().is_err());
        assert!("1234567890abcdef0".parse::<RunToken>().is_err());
        assert!(RunToken::from_wire(0).is_err());
        assert_ne!(producer_id(), producer_id());
    }
}
