//! The independent blocks of the SDP's data: state and control components that the
//! dynamics, the noise and the boundary covariances never couple to the others get
//! cones of their own ([`coupling_groups`]).

use crate::linalg::Mat6;
use crate::steering::FohInterval;

/// no other component (see [`coupling_groups`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Group {
    /// State indices (0..6), increasing.
    pub state: Vec<usize>,
    /// Control indices (0..3), increasing.
    pub control: Vec<usize>,
}

impl Group {
    /// One group of all six state and three control components (the full 9x9 cones).
    pub fn all() -> Self {
        Group {
            state: (0..6).collect(),
            control: (0..3).collect(),
        }
    }
    pub(super) fn ns(&self) -> usize {
        self.state.len()
    }
    pub(super) fn nc(&self) -> usize {
        self.control.len()
    }
    /// Entries of the upper triangle of the group's P block.
    pub(super) fn np(&self) -> usize {
        self.ns() * (self.ns() + 1) / 2
    }
    /// Entries of the group's U block.
    pub(super) fn nu(&self) -> usize {
        self.nc() * self.ns()
    }
    /// Entries of the upper triangle of the group's Y block.
    pub(super) fn ny(&self) -> usize {
        self.nc() * (self.nc() + 1) / 2
    }
    /// Side of the group's cone matrix [[P, U^T], [U, Y]].
    pub(super) fn nz(&self) -> usize {
        self.ns() + self.nc()
    }
}

/// The connected components of the coupling graph on the 6 state and 3 control
/// components: i and j are coupled when some A_k, B_k^-, B_k^+, Q_k, P0* or PN* has a
/// nonzero (i, j) or (j, i) entry. Components without a state component are dropped
/// (their optimal control is zero).
///
/// If the data never couple two groups, the problem is invariant under flipping the
/// sign of one group's state and control; the average of an optimal solution and its
/// flip is optimal and has zero cross blocks. So nothing is lost by solving for
/// block-diagonal P_k, U_k, Y_k: one smaller cone per group and node. For a planar
/// orbit the out-of-plane motion (z, vz, uz) separates exactly, and the in-plane cone
/// is 6x6 instead of 9x9.
pub fn coupling_groups(intervals: &[FohInterval], p0: &Mat6, pn: &Mat6) -> Vec<Group> {
    coupling_groups_with(intervals, p0, pn, &[])
}

/// [`coupling_groups`] of a problem with more data: `couplings` are symmetric matrices
/// on the state (the constraint matrices of [`super::CovConstraint`]s) whose nonzero
/// (i, j) entries couple i and j as well.
pub fn coupling_groups_with(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    couplings: &[Mat6],
) -> Vec<Group> {
    let mut parent: [usize; 9] = std::array::from_fn(|i| i);
    fn root(parent: &mut [usize; 9], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let mut join = |i: usize, j: usize| {
        let (ri, rj) = (root(&mut parent, i), root(&mut parent, j));
        parent[ri.max(rj)] = ri.min(rj);
    };
    let couple_sym = |m: &Mat6, join: &mut dyn FnMut(usize, usize)| {
        for i in 0..6 {
            for j in 0..6 {
                if m[(i, j)] != 0.0 {
                    join(i, j);
                }
            }
        }
    };
    couple_sym(p0, &mut join);
    couple_sym(pn, &mut join);
    for m in couplings {
        couple_sym(m, &mut join);
    }
    for iv in intervals {
        couple_sym(&iv.a, &mut join);
        couple_sym(&iv.q, &mut join);
        for i in 0..6 {
            for c in 0..3 {
                if iv.bm[(i, c)] != 0.0 || iv.bp[(i, c)] != 0.0 {
                    join(i, 6 + c);
                }
            }
        }
    }
    let mut groups: Vec<Group> = Vec::new();
    let mut roots: Vec<usize> = Vec::new();
    for i in 0..9 {
        let r = root(&mut parent, i);
        let g = match roots.iter().position(|&x| x == r) {
            Some(g) => g,
            None => {
                roots.push(r);
                groups.push(Group {
                    state: Vec::new(),
                    control: Vec::new(),
                });
                groups.len() - 1
            }
        };
        if i < 6 {
            groups[g].state.push(i);
        } else {
            groups[g].control.push(i - 6);
        }
    }
    groups.retain(|g| !g.state.is_empty());
    groups
}
