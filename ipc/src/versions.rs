//! Plan versions (ipc/README.md section 13): which plan a node belongs to once
//! guidance re-plans, what a consumer does with messages of a superseded plan, and
//! the limit on re-plans. Each rule here, once, without iceoryx2:
//!
//! - version 0 is the first plan, of nodes 0..N-1; a re-plan is the next version
//!   (v + 1, never a jump) and holds the nodes f..N-1 from its **first node** f (its
//!   slice element i has k = f + i), with f later than the first node of the version
//!   it supersedes and at most N - 2 (a plan needs an interval); the header's
//!   `node_count` stays N;
//! - a run re-plans at most `limit` times, at most [`MAX_REPLANS`];
//! - node k **belongs** to the newest version whose first node is at most k: version
//!   v owns the nodes from its first node up to the next version's first node;
//! - a per-node message of version u for node k is, by [`PlanVersions::classify`]:
//!   taken when u is the version k belongs to; **superseded** when a newer version owns
//!   k (a producer sent it before it took the new plan up: counted, never used, not a
//!   fault); refused (field `k`) when u is known but k lies before u's first node;
//!   **ahead** when u is newer than every plan the consumer has (held until that plan
//!   arrives: plan and statistics travel on different services);
//! - a node already taken under a version that a re-plan now supersedes is
//!   **reopened** ([`PlanVersions::admit`] returns those nodes): its old result is kept
//!   as superseded, and the new version's message for it is taken.

use std::ops::Range;

use crate::error::ContractError;
use crate::messages::{PlanHeader, PlanNode};
use crate::runid::RunIdentity;
use crate::validate;

/// Most re-plans of one run the contract allows (the versions 1..=8).
pub const MAX_REPLANS: u64 = 8;

/// Why a new plan version is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VersionError {
    #[error("plan version {got} is not the next one (version {current} is in use: expected {})", current + 1)]
    NotNext { got: u64, current: u64 },
    #[error(
        "plan version {version} starts at node {first}, not after node {current_first} where \
         the version it supersedes starts"
    )]
    NotLater {
        version: u64,
        first: u64,
        current_first: u64,
    },
    #[error(
        "plan version {version} starts at node {first}: a plan of {node_count} nodes can be \
         re-planned from nodes 1..={} only (it needs an interval after its first node)",
        node_count.saturating_sub(2)
    )]
    TooLate {
        version: u64,
        first: u64,
        node_count: u64,
    },
    #[error("plan version {version} refused: the run may re-plan at most {limit} times")]
    LimitReached { version: u64, limit: u64 },
}

/// What a per-node message of a given plan version is to a consumer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NodeVersion {
    /// Version u owns node k: take it.
    Belongs,
    /// A newer version owns node k: count it, do not use it.
    Superseded { by: u64 },
    /// Version u starts after node k: refuse it.
    BeforeFirst { first: u64 },
    /// No plan of version u has arrived yet: hold it.
    Ahead,
}

/// The plan versions of a run, as a consumer has received them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlanVersions {
    node_count: u64,
    limit: u64,
    /// First node of each version; `firsts[0] = 0`, increasing.
    firsts: Vec<u64>,
}

impl PlanVersions {
    /// Version 0 of a run of `node_count` nodes, which may re-plan `limit` times (at
    /// most [`MAX_REPLANS`]; 0: never).
    pub fn new(node_count: u64, limit: u64) -> Self {
        PlanVersions {
            node_count,
            limit: limit.min(MAX_REPLANS),
            firsts: vec![0],
        }
    }

    /// The newest version received.
    pub fn current(&self) -> u64 {
        self.firsts.len() as u64 - 1
    }

    /// Re-plans so far.
    pub fn replans(&self) -> u64 {
        self.current()
    }

    /// Whether another re-plan is allowed.
    pub fn may_replan(&self) -> bool {
        self.replans() < self.limit
    }

    /// The first node of version `v`.
    pub fn first_node(&self, v: u64) -> Option<u64> {
        self.firsts.get(usize::try_from(v).ok()?).copied()
    }

    /// The nodes version `v` owns: from its first node to the next version's.
    pub fn nodes_of(&self, v: u64) -> Option<Range<u64>> {
        let i = usize::try_from(v).ok()?;
        let start = *self.firsts.get(i)?;
        let end = self.firsts.get(i + 1).copied().unwrap_or(self.node_count);
        Some(start..end)
    }

    /// The version node `k` belongs to: the newest whose first node is at most k.
    pub fn version_of(&self, k: u64) -> u64 {
        self.firsts.partition_point(|&f| f <= k) as u64 - 1
    }

    /// What a message of version `version` for node `k` is (module docs).
    pub fn classify(&self, version: u64, k: u64) -> NodeVersion {
        let Some(first) = self.first_node(version) else {
            return NodeVersion::Ahead;
        };
        if k < first {
            return NodeVersion::BeforeFirst { first };
        }
        match self.version_of(k) {
            v if v == version => NodeVersion::Belongs,
            by => NodeVersion::Superseded { by },
        }
    }

    /// [`PlanVersions::classify`] as a consumer's refusal: `Ok(true)` take it,
    /// `Ok(false)` superseded (count it), an error otherwise (field `plan_version` for
    /// a version not received, `k` for a node before the version's first one).
    pub fn check(&self, version: u64, k: u64) -> Result<bool, ContractError> {
        match self.classify(version, k) {
            NodeVersion::Belongs => Ok(true),
            NodeVersion::Superseded { .. } => Ok(false),
            NodeVersion::BeforeFirst { first } => Err(ContractError::new(
                Some(k),
                "k",
                format!("node {k} precedes plan version {version}'s first node {first}"),
            )),
            NodeVersion::Ahead => Err(ContractError::new(
                Some(k),
                "plan_version",
                format!(
                    "{version} is newer than every plan received (version {} is the newest)",
                    self.current()
                ),
            )),
        }
    }

    /// Take up plan `version` starting at node `first`. Returns the nodes it reopens:
    /// those from `first` on (a consumer drops what it took of them under older
    /// versions, keeping it as superseded).
    pub fn admit(&mut self, version: u64, first: u64) -> Result<Range<u64>, VersionError> {
        let current = self.current();
        if version != current + 1 {
            return Err(VersionError::NotNext {
                got: version,
                current,
            });
        }
        if !self.may_replan() {
            return Err(VersionError::LimitReached {
                version,
                limit: self.limit,
            });
        }
        let current_first = self.firsts[current as usize];
        if first <= current_first {
            return Err(VersionError::NotLater {
                version,
                first,
                current_first,
            });
        }
        if first + 2 > self.node_count {
            return Err(VersionError::TooLate {
                version,
                first,
                node_count: self.node_count,
            });
        }
        self.firsts.push(first);
        Ok(first..self.node_count)
    }

    /// The version of every node, 0..N-1.
    pub fn per_node(&self) -> Vec<u64> {
        (0..self.node_count).map(|k| self.version_of(k)).collect()
    }

    /// Validate a re-plan as it arrives on the plan service and take it up: the header
    /// (this run's id and launch's token, the values of section 8) with the run's
    /// `node_count`; a slice of nodes f..N-1 (element i has k = f + i), every node with
    /// the header's token and version and valid values, times strictly increasing;
    /// then the version rules of [`PlanVersions::admit`]. Returns the new version's
    /// identity (its `plan_version`) and the nodes it reopens; a refusal changes
    /// nothing.
    pub fn take_up(
        &mut self,
        h: &PlanHeader,
        nodes: &[PlanNode],
        run: &RunIdentity,
    ) -> Result<(RunIdentity, Range<u64>), ContractError> {
        let id = validate::check_header(h, &run.id, Some(run.token))?;
        if h.node_count != self.node_count {
            return Err(ContractError::new(
                None,
                "node_count",
                format!(
                    "{} in a re-plan of a run of {} nodes (a re-plan keeps the run's count)",
                    h.node_count, self.node_count
                ),
            ));
        }
        let first = nodes.first().map_or(self.node_count, |n| n.k);
        if first >= self.node_count || nodes.len() as u64 != self.node_count - first {
            return Err(ContractError::new(
                None,
                "node_count",
                format!(
                    "a re-plan holds nodes f..{} from its first node f: {} nodes from node                      {first}",
                    self.node_count - 1,
                    nodes.len()
                ),
            ));
        }
        for (i, n) in nodes.iter().enumerate() {
            let k = first + i as u64;
            if n.k != k {
                return Err(ContractError::new(
                    Some(n.k),
                    "k",
                    format!(
                        "{} at slice position {i} of a re-plan from node {first} (must be {k})",
                        n.k
                    ),
                ));
            }
            validate::check_plan_node(n, &id, k, self.node_count)?;
            if i > 0 && (n.t <= nodes[i - 1].t || n.t.is_nan()) {
                return Err(ContractError::new(
                    Some(k),
                    "t",
                    format!(
                        "{} does not follow node {} at {}",
                        n.t,
                        k - 1,
                        nodes[i - 1].t
                    ),
                ));
            }
        }
        let field = |e: &VersionError| match e {
            VersionError::NotLater { .. } | VersionError::TooLate { .. } => "k",
            VersionError::NotNext { .. } | VersionError::LimitReached { .. } => "plan_version",
        };
        let reopened = self
            .admit(h.plan_version, first)
            .map_err(|e| ContractError::new(Some(first), field(&e), e.to_string()))?;
        Ok((id, reopened))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_zero_owns_every_node_until_a_replan() {
        let v = PlanVersions::new(150, 2);
        assert_eq!(v.current(), 0);
        assert_eq!(v.nodes_of(0), Some(0..150));
        assert_eq!(v.per_node(), vec![0; 150]);
        assert_eq!(v.classify(0, 149), NodeVersion::Belongs);
        assert_eq!(v.classify(1, 3), NodeVersion::Ahead);
        assert!(v.may_replan());
        assert!(!PlanVersions::new(150, 0).may_replan());
    }

    #[test]
    fn replans_split_the_nodes_and_supersede_the_older_versions() {
        let mut v = PlanVersions::new(150, 3);
        assert_eq!(v.admit(1, 40), Ok(40..150));
        assert_eq!(v.admit(2, 90), Ok(90..150));
        assert_eq!(v.nodes_of(0), Some(0..40));
        assert_eq!(v.nodes_of(1), Some(40..90));
        assert_eq!(v.nodes_of(2), Some(90..150));
        assert_eq!(v.nodes_of(3), None);
        // Every node belongs to exactly one version: the one whose range holds it.
        let per = v.per_node();
        for (k, &ver) in per.iter().enumerate() {
            assert!(v.nodes_of(ver).unwrap().contains(&(k as u64)), "node {k}");
            for other in 0..=2 {
                let c = v.classify(other, k as u64);
                assert_eq!(c == NodeVersion::Belongs, other == ver, "node {k} v{other}");
            }
        }
        assert_eq!(per.iter().filter(|&&x| x == 1).count(), 50);
        assert_eq!(v.classify(0, 39), NodeVersion::Belongs);
        assert_eq!(v.classify(0, 40), NodeVersion::Superseded { by: 1 });
        assert_eq!(v.classify(0, 120), NodeVersion::Superseded { by: 2 });
        assert_eq!(v.classify(1, 95), NodeVersion::Superseded { by: 2 });
        assert_eq!(v.classify(2, 89), NodeVersion::BeforeFirst { first: 90 });
        assert_eq!(v.classify(1, 10), NodeVersion::BeforeFirst { first: 40 });
        assert_eq!(v.classify(3, 100), NodeVersion::Ahead);
        assert_eq!(v.check(2, 90), Ok(true));
        assert_eq!(v.check(0, 90), Ok(false));
        let e = v.check(2, 5).unwrap_err();
        assert_eq!((e.k, e.field.as_str()), (Some(5), "k"));
        let e = v.check(7, 100).unwrap_err();
        assert_eq!(e.field, "plan_version");
    }

    #[test]
    fn a_new_version_must_be_the_next_start_later_and_leave_an_interval() {
        let mut v = PlanVersions::new(20, 8);
        assert_eq!(
            v.admit(2, 5),
            Err(VersionError::NotNext { got: 2, current: 0 })
        );
        assert_eq!(
            v.admit(0, 5),
            Err(VersionError::NotNext { got: 0, current: 0 })
        );
        assert!(matches!(v.admit(1, 0), Err(VersionError::NotLater { .. })));
        assert!(matches!(v.admit(1, 19), Err(VersionError::TooLate { .. })));
        assert_eq!(v.admit(1, 18), Ok(18..20));
        let e = v.admit(2, 18).unwrap_err();
        assert!(e.to_string().contains("not after node 18"), "{e}");
        // A refused version changes nothing.
        assert_eq!(v.current(), 1);
        assert_eq!(v.nodes_of(1), Some(18..20));
    }

    /// A re-plan from node 6 of a 10-node run: version 1, nodes 6..9.
    fn replan_of(first: u64, version: u64) -> (PlanHeader, Vec<PlanNode>) {
        let token = validate::tests::run().token.get();
        let (mut h, nodes) = validate::tests::plan(10, token);
        h.plan_version = version;
        let mut tail: Vec<PlanNode> = nodes[first as usize..].to_vec();
        for n in &mut tail {
            n.plan_version = version;
        }
        (h, tail)
    }

    #[test]
    fn a_replan_is_validated_then_taken_up() {
        let run = validate::tests::run();
        let mut v = PlanVersions::new(10, 2);
        let (h, tail) = replan_of(6, 1);
        let (id, reopened) = v.take_up(&h, &tail, &run).unwrap();
        assert_eq!((id.plan_version, id.token), (1, run.token));
        assert_eq!(reopened, 6..10);
        assert_eq!(v.per_node(), vec![0, 0, 0, 0, 0, 0, 1, 1, 1, 1]);

        // Each breach is named by its field and leaves the versions unchanged.
        type Edit = Box<dyn Fn(&mut PlanHeader, &mut Vec<PlanNode>)>;
        let cases: Vec<(Edit, &str)> = vec![
            (Box::new(|h, _| h.plan_version = 3), "plan_version"),
            (Box::new(|h, _| h.node_count = 9), "node_count"),
            (Box::new(|_, n| n.truncate(2)), "node_count"),
            (Box::new(|_, n| n.clear()), "node_count"),
            (Box::new(|_, n| n[1].k = 9), "k"),
            (Box::new(|_, n| n[2].plan_version = 0), "plan_version"),
            (Box::new(|_, n| n[1].t = n[0].t), "t"),
            (Box::new(|_, n| n[0].cov[1] = 0.5), "cov[0][1]"),
            (Box::new(|h, _| h.run_token ^= 1), "run_token"),
        ];
        for (i, (edit, field)) in cases.iter().enumerate() {
            let mut fresh = PlanVersions::new(10, 2);
            let (mut h, mut tail) = replan_of(3, 1);
            edit(&mut h, &mut tail);
            let e = fresh.take_up(&h, &tail, &run).unwrap_err();
            assert_eq!(e.field, *field, "case {i}: {e}");
            assert_eq!(fresh, PlanVersions::new(10, 2), "case {i}");
        }
        // Not later than version 1's first node 6.
        let (h, tail) = replan_of(5, 2);
        assert_eq!(v.take_up(&h, &tail, &run).unwrap_err().field, "k");
        let (h, tail) = replan_of(8, 2);
        assert_eq!(v.take_up(&h, &tail, &run).unwrap().1, 8..10);
        // The limit (2) is reached.
        let (h, tail) = replan_of(9, 3);
        let e = v.take_up(&h, &tail, &run).unwrap_err();
        assert_eq!(e.field, "plan_version", "{e}");
    }

    #[test]
    fn the_replan_limit_holds_and_is_capped_by_the_contract() {
        let mut v = PlanVersions::new(100, 2);
        v.admit(1, 10).unwrap();
        v.admit(2, 20).unwrap();
        assert!(!v.may_replan());
        let e = v.admit(3, 30).unwrap_err();
        assert_eq!(
            e,
            VersionError::LimitReached {
                version: 3,
                limit: 2
            }
        );
        assert!(e.to_string().contains("at most 2 times"), "{e}");
        let mut big = PlanVersions::new(100, 1000);
        for ver in 1..=MAX_REPLANS {
            big.admit(ver, ver * 10).unwrap();
        }
        assert!(matches!(
            big.admit(MAX_REPLANS + 1, 95),
            Err(VersionError::LimitReached {
                limit: MAX_REPLANS,
                ..
            })
        ));
    }
}
