//! The Gaussian twin of a run's particle clouds (the calibration by common
//! random numbers of `entropy::knn`): the run's first particles by index, with the
//! same seed and so the same random draws, through the linearized dynamics. Their
//! law is exactly Gaussian, and their k-NN estimator noise is nearly that of the
//! nonlinear cloud, so the difference of the two estimates cancels most of it.

use std::borrow::Cow;

use crate::error::Result;
use crate::linalg::{Vec3, Vec6};
use crate::montecarlo::engine::{run_schedule, Cloud, McConfig, Segment};
use crate::montecarlo::sde::Dynamics;
use crate::steering::Plan;

/// The twin clouds of the run `cfg` (its first `cfg.cloud_cap` particles), one per
/// node (None where the run returned none).
pub fn twin_clouds(
    plan: &Plan,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
) -> Result<Vec<Option<Cloud>>> {
    twin_clouds_schedule(&[Segment { first: 0, plan }], 0, chaser, r_min, cfg)
}

/// [`twin_clouds`] of a run through a schedule of plans ([`run_schedule`]), for the
/// nodes from `report_from` on: a twin that switches gains where its cloud does, so
/// it stays exactly Gaussian (linear dynamics) and paired draw for draw.
pub fn twin_clouds_schedule(
    segments: &[Segment],
    report_from: usize,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
) -> Result<Vec<Option<Cloud>>> {
    let n = segments.first().map_or(0, |s| s.plan.nodes.len());
    let mut twins = vec![None; n];
    twin_clouds_each(segments, report_from, chaser, r_min, cfg, |k, cloud| {
        if let Some(t) = twins.get_mut(k) {
            *t = cloud;
        }
    })?;
    Ok(twins)
}

/// [`twin_clouds_schedule`] handed out node by node as the twin's Monte Carlo
/// reaches them, in node order: `on_node(k, cloud)`, so the twin can run beside the
/// run it pairs with instead of before it.
pub fn twin_clouds_each(
    segments: &[Segment],
    report_from: usize,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
    mut on_node: impl FnMut(usize, Option<Cloud>),
) -> Result<()> {
    let mut lin = cfg.clone();
    lin.dynamics = Dynamics::Linearized;
    lin.shard = 0..cfg.cloud_cap.min(cfg.particles);
    lin.snapshot_nodes.clear();
    run_schedule(
        segments,
        report_from,
        chaser,
        r_min,
        &lin,
        |node| on_node(node.stats.k, node.cloud),
        |_, _| {},
    )?;
    Ok(())
}

impl Cloud {
    /// The twin's states of this cloud's particles, matched by run index (None when
    /// the twin lacks one of them): the twin's own states when both hold the same
    /// particles (no particle diverged), a copy of the matched ones otherwise.
    pub fn paired<'a>(&self, twin: &'a Cloud) -> Option<Cow<'a, [Vec6]>> {
        if self.index == twin.index {
            return Some(Cow::Borrowed(&twin.states));
        }
        let mut j = 0;
        let mut out = Vec::with_capacity(self.index.len());
        for &i in &self.index {
            while twin.index.get(j).is_some_and(|&t| t < i) {
                j += 1;
            }
            if twin.index.get(j) != Some(&i) {
                return None;
            }
            out.push(twin.states[j]);
        }
        Some(Cow::Owned(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(index: &[u32]) -> Cloud {
        Cloud {
            index: index.to_vec(),
            states: index.iter().map(|&i| Vec6::repeat(i as f64)).collect(),
        }
    }

    #[test]
    fn pairing_matches_run_indices_and_fails_on_a_missing_one() {
        // A particle diverged in the cloud (index 2 absent): the twin's 2 is skipped.
        let c = cloud(&[0, 1, 3, 4]);
        let t = cloud(&[0, 1, 2, 3, 4, 5]);
        let p = c.paired(&t).unwrap();
        assert_eq!(*p, c.states[..]);
        assert!(matches!(p, Cow::Owned(_)));
        // The same particles: the twin's states themselves.
        let p = c.paired(&c).unwrap();
        assert!(matches!(p, Cow::Borrowed(s) if std::ptr::eq(s, &c.states[..])));
        // The twin lost particle 3: no pairing.
        assert!(c.paired(&cloud(&[0, 1, 2, 4])).is_none());
    }
}
