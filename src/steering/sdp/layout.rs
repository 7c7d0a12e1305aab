//! Where the SDP's decision variables sit in clarabel's variable vector, and how a
//! node's P_k, U_k, Y_k are read back from a solution.
//!
//! Variables are the raw (not sqrt 2-scaled) entries, block by block and node by
//! node: [P_k upper triangle (interior nodes only), U_k, Y_k upper triangle]. The
//! boundary covariances P_0 and P_{N-1} are constants, not variables.

use crate::linalg::{Mat3, Mat36, Mat6};
use crate::steering::sdp::groups::Group;

/// Position in the upper-triangle, column-by-column order of entry (i, j), i <= j.
#[inline]
pub(super) const fn tri(i: usize, j: usize) -> usize {
    j * (j + 1) / 2 + i
}

/// Where one group's variables sit in the variable vector.
#[derive(Debug, Clone)]
pub(super) struct GroupLayout {
    pub(super) group: Group,
    /// Offset of P_k's upper triangle (local indices); `None` at the fixed boundary.
    pub(super) p: Vec<Option<usize>>,
    /// Offset of U_k (local entry (c, d) at `u + nc d + c`).
    pub(super) u: Vec<usize>,
    /// Offset of Y_k's upper triangle.
    pub(super) y: Vec<usize>,
}

/// Where each node's variables sit in the variable vector: group by group, node by node
/// [P_k (interior nodes only), U_k, Y_k].
#[derive(Debug, Clone)]
pub(super) struct Layout {
    pub(super) groups: Vec<GroupLayout>,
    /// Number of variables.
    pub(super) n: usize,
}

impl Layout {
    pub(super) fn new(groups: &[Group], nodes: usize) -> Self {
        let mut off = 0;
        let mut out = Vec::with_capacity(groups.len());
        for g in groups {
            let (mut p, mut u, mut y) = (Vec::new(), Vec::new(), Vec::new());
            for k in 0..nodes {
                if k == 0 || k == nodes - 1 {
                    p.push(None);
                } else {
                    p.push(Some(off));
                    off += g.np();
                }
                u.push(off);
                off += g.nu();
                y.push(off);
                off += g.ny();
            }
            out.push(GroupLayout {
                group: g.clone(),
                p,
                u,
                y,
            });
        }
        Layout {
            groups: out,
            n: off,
        }
    }

    /// (P_k, U_k, Y_k) of node k from the variables (P_k's fixed value passed in).
    pub(super) fn read(&self, x: &[f64], k: usize, p_fixed: Option<&Mat6>) -> (Mat6, Mat36, Mat3) {
        let mut p = p_fixed.copied().unwrap_or_else(Mat6::zeros);
        let mut u = Mat36::zeros();
        let mut y = Mat3::zeros();
        for gl in &self.groups {
            let (st, ct) = (&gl.group.state, &gl.group.control);
            if let Some(o) = gl.p[k] {
                for (jj, &j) in st.iter().enumerate() {
                    for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                        p[(i, j)] = x[o + tri(ii, jj)];
                        p[(j, i)] = x[o + tri(ii, jj)];
                    }
                }
            }
            for (dd, &d) in st.iter().enumerate() {
                for (cc, &c) in ct.iter().enumerate() {
                    u[(c, d)] = x[gl.u[k] + ct.len() * dd + cc];
                }
            }
            for (bb, &b) in ct.iter().enumerate() {
                for (aa, &a) in ct.iter().enumerate().take(bb + 1) {
                    y[(a, b)] = x[gl.y[k] + tri(aa, bb)];
                    y[(b, a)] = x[gl.y[k] + tri(aa, bb)];
                }
            }
        }
        (p, u, y)
    }
}
