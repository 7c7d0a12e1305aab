//! The settings a run's Monte Carlo was run with, as plan.json and report.json record
//! them: the launch's run token, the particles, seed and substeps the truth side
//! used, and its worker threads (which the results do not depend on, but a
//! measurement does) — or why they are not known.

use serde::{Deserialize, Serialize};

/// Why a run's threads are not recorded when no one told the writer: a truth
/// simulator not started by `klguard run` as klguard-truth picks its own.
pub const THREADS_UNKNOWN: &str = "chosen by the truth simulator itself (not started by \
     `klguard run` as klguard-truth with a known thread count: an external simulator, \
     shards on another host, or a truth started by hand)";

/// The effective settings of a run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunSettings {
    /// The launch's run token (16 hex digits).
    pub run_token: String,
    pub particles: u64,
    pub seed: u64,
    /// Integration steps per node interval.
    pub substeps: u64,
    /// Worker threads of each truth process; None when not known, with the reason in
    /// `threads_unknown`.
    pub threads: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threads_unknown: Option<String>,
}

impl RunSettings {
    /// The settings of run token `run_token`; `threads` None records
    /// [`THREADS_UNKNOWN`] as the reason.
    pub fn new(
        run_token: String,
        particles: u64,
        seed: u64,
        substeps: u64,
        threads: Option<u64>,
    ) -> Self {
        RunSettings {
            run_token,
            particles,
            seed,
            substeps,
            threads,
            threads_unknown: threads.is_none().then(|| THREADS_UNKNOWN.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known threads are a number and no reason; unknown ones null with the reason,
    /// in the JSON as a reader sees it.
    #[test]
    fn threads_are_a_number_or_null_with_a_reason() {
        let known = RunSettings::new("00000000000000aa".into(), 1000, 7, 4, Some(1));
        let v = serde_json::to_value(&known).unwrap();
        assert_eq!(v["threads"], 1);
        assert!(v.get("threads_unknown").is_none(), "{v}");
        let unknown = RunSettings::new("00000000000000aa".into(), 1000, 7, 4, None);
        let v = serde_json::to_value(&unknown).unwrap();
        assert!(v["threads"].is_null());
        assert_eq!(v["threads_unknown"], THREADS_UNKNOWN);
        let back: RunSettings = serde_json::from_value(v).unwrap();
        assert_eq!(back, unknown);
    }
}
