//! Shards of a run: how its particles are split among S truth processes, and how a
//! shard is named. One rule for every host, so that the consumer can check each
//! shard's range and the union of the ranges is exactly the run's particles.
//!
//! Shard i of S owns the particles `floor(i N / S) .. floor((i + 1) N / S)`: contiguous,
//! disjoint, covering 0..N, sizes differing by at most one. A particle's random
//! stream depends on (seed, index) only and the partial sums are exact integers, so
//! any S gives the same merged statistics, bit for bit.

use core::fmt;
use core::ops::Range;
use core::str::FromStr;

use crate::error::ContractError;

/// Most shards of one run (the shard services' publisher limits follow from it).
pub const MAX_SHARDS: u64 = 32;

/// The particles of shard `i` of `shards` in a run of `particles`.
pub fn range(particles: u64, shards: u64, i: u64) -> Range<u64> {
    let at = |j: u64| (u128::from(particles) * u128::from(j) / u128::from(shards.max(1))) as u64;
    at(i)..at(i + 1)
}

/// How many of the run's first `cap` particles (the snapshot's) fall in `r`: the
/// shard sends the positions of those, its own first ones, so the shards' snapshots
/// put together are the unsharded run's.
pub fn snapshot_share(r: &Range<u64>, cap: u64) -> u64 {
    cap.min(r.end).saturating_sub(r.start)
}

/// One shard of a run: `index` of `count` (written `I/S`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ShardOf {
    pub index: u64,
    pub count: u64,
}

impl ShardOf {
    pub fn new(index: u64, count: u64) -> Result<Self, ContractError> {
        if count == 0 || count > MAX_SHARDS {
            return Err(ContractError::new(
                None,
                "shard_count",
                format!("{count} must be in 1..={MAX_SHARDS}"),
            ));
        }
        if index >= count {
            return Err(ContractError::new(
                None,
                "shard",
                format!("{index} must be below the shard count {count}"),
            ));
        }
        Ok(ShardOf { index, count })
    }

    /// Its particles in a run of `particles`.
    pub fn range(self, particles: u64) -> Range<u64> {
        range(particles, self.count, self.index)
    }

    /// The instance name of its process: node `klguard/<run-id>/truth/shard-<i>`,
    /// claim `klguard/<run-id>/claim/truth/shard-<i>`.
    pub fn instance(self) -> String {
        instance(self.index)
    }
}

/// `shard-<i>`.
pub fn instance(i: u64) -> String {
    format!("shard-{i}")
}

/// The process name of shard `i`, `klguard-truth[i]` (its log prefix and the
/// launcher's name for it). Made once per shard and kept for the process's life.
pub fn process_name(i: u64) -> &'static str {
    Box::leak(format!("klguard-truth[{i}]").into_boxed_str())
}

impl fmt::Display for ShardOf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for ShardOf {
    type Err = ContractError;
    /// `I/S`, e.g. `0/2` (the first of two shards).
    fn from_str(s: &str) -> Result<Self, ContractError> {
        let bad = || {
            ContractError::new(
                None,
                "shard",
                format!("`{s}` must be I/S: shard I (from 0) of S, e.g. 0/2"),
            )
        };
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (i, n) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        ShardOf::new(i, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ranges are contiguous, disjoint and cover 0..N, sizes within one of N/S,
    /// for sizes that do not divide evenly and for the largest counts.
    #[test]
    fn ranges_partition_the_particles() {
        for (n, s) in [
            (4000, 1),
            (4000, 3),
            (7, 7),
            (10_000_001, 2),
            (u64::MAX, 32),
        ] {
            let mut next = 0;
            for i in 0..s {
                let r = range(n, s, i);
                assert_eq!(r.start, next, "n {n}, s {s}, shard {i}");
                let len = r.end - r.start;
                assert!(len == n / s || len == n / s + 1, "n {n}, s {s}: {len}");
                next = r.end;
            }
            assert_eq!(next, n);
        }
        assert_eq!(range(4000, 3, 1), 1333..2666);
    }

    #[test]
    fn snapshot_shares_add_up_to_the_cap() {
        for (n, s, cap) in [(4000, 3, 2000), (1000, 3, 2000), (100_000, 2, 2000)] {
            let total: u64 = (0..s).map(|i| snapshot_share(&range(n, s, i), cap)).sum();
            assert_eq!(total, cap.min(n), "n {n}, s {s}");
        }
        assert_eq!(snapshot_share(&(1333..2666), 2000), 667);
        assert_eq!(snapshot_share(&(2666..4000), 2000), 0);
    }

    #[test]
    fn shards_parse_as_index_of_count() {
        let s: ShardOf = "1/3".parse().unwrap();
        assert_eq!((s.index, s.count), (1, 3));
        assert_eq!(s.to_string(), "1/3");
        assert_eq!(s.instance(), "shard-1");
        assert_eq!(process_name(s.index), "klguard-truth[1]");
        for bad in ["3/3", "0/0", "1", "a/2", "0/33", "-1/2"] {
            assert!(bad.parse::<ShardOf>().is_err(), "{bad}");
        }
    }
}
