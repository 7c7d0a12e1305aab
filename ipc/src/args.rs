//! Command-line values of a run, parsed and bounded once for every process that takes
//! them (klguard's binaries, an outside simulator written in Rust): durations in
//! seconds, run ids and tokens, shards and shard counts, and (feature `convert`) the particle, substep and
//! thread counts within the scenario's limits. Each parser has the shape a
//! command-line parser takes (`clap`'s `value_parser`): text in, the value or a
//! message naming the text and the accepted range out.

use core::time::Duration;

use crate::runid::{RunId, RunToken};
use crate::shard::ShardOf;
use crate::ContractError;

/// Longest duration a command-line option takes: a year.
pub const MAX_SECONDS: f64 = 365.0 * 86400.0;

fn parse_seconds(s: &str, zero_ok: bool) -> Result<Duration, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if v.is_finite() && (v > 0.0 || (zero_ok && v == 0.0)) && v <= MAX_SECONDS {
        Ok(Duration::from_secs_f64(v))
    } else {
        let least = if zero_ok { "0" } else { "more than 0" };
        Err(format!(
            "`{s}` must be a number of seconds from {least} to {MAX_SECONDS:.0} (a year)"
        ))
    }
}

/// A duration in seconds, more than 0 and at most [`MAX_SECONDS`].
pub fn seconds(s: &str) -> Result<Duration, String> {
    parse_seconds(s, false)
}

/// A duration in seconds that may be zero, at most [`MAX_SECONDS`].
pub fn seconds_or_zero(s: &str) -> Result<Duration, String> {
    parse_seconds(s, true)
}

/// A run id, validated as [`RunId::new`] does.
pub fn run_id(s: &str) -> Result<RunId, String> {
    RunId::new(s).map_err(|e| e.to_string())
}

/// A run token: 1 to 16 hex digits, not 0.
pub fn run_token(s: &str) -> Result<RunToken, String> {
    s.parse().map_err(|e: ContractError| e.to_string())
}

/// A shard `I/S` ([`ShardOf`]'s text).
pub fn shard_of(s: &str) -> Result<ShardOf, String> {
    s.parse().map_err(|e: ContractError| e.reason)
}

/// A shard count, 1 to the contract's most ([`crate::shard::MAX_SHARDS`]).
pub fn shard_count(s: &str) -> Result<u64, String> {
    let n: u64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    ShardOf::new(0, n).map(|_| n).map_err(|e| e.reason)
}

/// A count checked by one of the scenario's bounds, named `field` in the message.
#[cfg(feature = "convert")]
fn bounded(
    s: &str,
    field: &str,
    check: fn(&str, u64) -> klguard::error::Result<()>,
) -> Result<u64, String> {
    let n: u64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    check(field, n).map_err(|e| e.to_string())?;
    Ok(n)
}

/// A particle count within the scenario's limits.
#[cfg(feature = "convert")]
pub fn particles(s: &str) -> Result<u64, String> {
    bounded(s, "--particles", klguard::scenario::check_particles)
}

/// A substep count within the scenario's limits.
#[cfg(feature = "convert")]
pub fn substeps(s: &str) -> Result<u64, String> {
    bounded(s, "--substeps", klguard::scenario::check_substeps)
}

/// A worker thread count within the scenario's limits.
#[cfg(feature = "convert")]
pub fn threads(s: &str) -> Result<usize, String> {
    bounded(s, "--threads", klguard::scenario::check_threads).map(|n| n as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_are_bounded() {
        assert_eq!(seconds("1.5").unwrap(), Duration::from_millis(1500));
        assert_eq!(
            seconds("31536000").unwrap(),
            Duration::from_secs(31_536_000)
        );
        for bad in ["0", "-1", "nan", "inf", "31536001", "1e19", "1e30", "x"] {
            assert!(seconds(bad).is_err(), "{bad}");
        }
        assert_eq!(seconds_or_zero("0").unwrap(), Duration::ZERO);
        assert!(seconds_or_zero("-0.5").is_err());
        assert!(seconds_or_zero("1e19").is_err());
        let e = seconds("0").unwrap_err();
        assert!(e.contains("from more than 0 to 31536000"), "{e}");
    }

    #[test]
    fn run_ids_and_tokens_are_checked() {
        assert_eq!(run_id("paper-1").unwrap().to_string(), "paper-1");
        assert!(run_id("a/b").is_err());
        assert_eq!(
            run_token("00000000000000ab").unwrap().to_string(),
            "00000000000000ab"
        );
        for bad in ["0", "xy", "12345678901234567"] {
            assert!(run_token(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn shards_and_shard_counts_are_bounded() {
        assert_eq!(shard_of("2/3").unwrap(), ShardOf::new(2, 3).unwrap());
        assert!(shard_of("3/3")
            .unwrap_err()
            .contains("below the shard count 3"));
        assert_eq!(shard_count("32").unwrap(), 32);
        for bad in ["0", "33", "x", "-1"] {
            assert!(shard_count(bad).is_err(), "{bad}");
        }
        assert!(shard_count("33").unwrap_err().contains("1..=32"));
    }

    #[cfg(feature = "convert")]
    #[test]
    fn counts_keep_the_scenario_bounds_and_name_the_option() {
        assert_eq!(particles("1000").unwrap(), 1000);
        assert_eq!(threads("2").unwrap(), 2);
        assert_eq!(substeps("8").unwrap(), 8);
        assert!(particles("0").unwrap_err().contains("--particles"));
        assert!(substeps("0").unwrap_err().contains("--substeps"));
        assert!(threads("0").unwrap_err().contains("--threads"));
        assert!(particles("x").unwrap_err().contains("`x`"));
    }
}
