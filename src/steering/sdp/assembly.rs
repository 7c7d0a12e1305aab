//! The scaled conic program: minimize c^T x subject to A x + s = b, s in the cones
//! (zero cones for the FOH covariance recursion, PSD cones for
//! [[P_k, U_k^T], [U_k, Y_k]]), written column by column.
//!
//! A block's rows are the upper-triangle entries of each interval's recursion (zero
//! cone), then the scaled-svec entries of each node's cone. The matrix is written
//! column by column in row order: no sort, no dense intermediate of the whole problem.
//! Svec convention (clarabel `PSDTriangleConeT`): the cone vector of a symmetric n x n
//! matrix Z lists its upper triangle column by column, (0,0), (0,1), (1,1), (0,2), ...,
//! with off-diagonal entries multiplied by sqrt 2; the slack is s = b - A x.

use clarabel::algebra::CscMatrix;
use clarabel::solver::SupportedConeT;

use crate::linalg::Mat6;
use crate::steering::sdp::groups::Group;
use crate::steering::sdp::layout::{tri, Layout};
use crate::steering::sdp::scaling::Scaled;

/// The conic program: minimize c^T x subject to A x + s = b, s in the cones.
pub(super) struct Conic {
    pub(super) a: CscMatrix<f64>,
    pub(super) b: Vec<f64>,
    pub(super) c: Vec<f64>,
    pub(super) cones: Vec<SupportedConeT<f64>>,
    pub(super) layout: Layout,
}

/// Coefficient of the symmetric unit matrix E_ab (E_ab = e_a e_b^T + e_b e_a^T for
/// a != b, e_a e_a^T for a = b) pushed through X -> L X L^T, at entry (i, j).
#[inline]
fn congruence<const N: usize>(
    l: &nalgebra::SMatrix<f64, 6, N>,
    a: usize,
    b: usize,
    i: usize,
    j: usize,
) -> f64 {
    if a == b {
        l[(i, a)] * l[(j, a)]
    } else {
        l[(i, a)] * l[(j, b)] + l[(i, b)] * l[(j, a)]
    }
}

/// Column writer: entries must arrive in increasing row order within a column.
struct CscBuilder {
    colptr: Vec<usize>,
    rowval: Vec<usize>,
    nzval: Vec<f64>,
}

impl CscBuilder {
    fn with_capacity(ncols: usize, nnz: usize) -> Self {
        let mut colptr = Vec::with_capacity(ncols + 1);
        colptr.push(0);
        CscBuilder {
            colptr,
            rowval: Vec::with_capacity(nnz),
            nzval: Vec::with_capacity(nnz),
        }
    }

    #[inline]
    fn push(&mut self, row: usize, v: f64) {
        // Structural zeros (e.g. of a block-diagonal test system) are dropped here.
        if v != 0.0 {
            self.rowval.push(row);
            self.nzval.push(v);
        }
    }

    fn end_column(&mut self) {
        self.colptr.push(self.rowval.len());
    }

    fn finish(self, m: usize) -> CscMatrix<f64> {
        let n = self.colptr.len() - 1;
        CscMatrix::new(m, n, self.colptr, self.rowval, self.nzval)
    }
}

/// Assemble the scaled conic program. `iv` are scaled intervals, `p0`, `pn` the scaled
/// boundary covariances, `groups` the independent blocks (one group of all nine
/// components for fully coupled data).
pub(super) fn assemble(iv: &[Scaled], p0: &Mat6, pn: &Mat6, groups: &[Group]) -> Conic {
    let nodes = iv.len() + 1;
    let layout = Layout::new(groups, nodes);
    let sqrt2 = std::f64::consts::SQRT_2;
    let fixed = |k: usize| -> Option<&Mat6> {
        if k == 0 {
            Some(p0)
        } else if k == nodes - 1 {
            Some(pn)
        } else {
            None
        }
    };
    let m: usize = groups
        .iter()
        .map(|g| g.np() * iv.len() + g.nz() * (g.nz() + 1) / 2 * nodes)
        .sum();
    let nnz: usize = groups
        .iter()
        .map(|g| {
            iv.len() * g.np() * (g.np() + 2 * g.nu() + 2 * g.ny() + 1)
                + nodes * g.nz() * (g.nz() + 1) / 2
        })
        .sum();
    let mut b = vec![0.0; m];
    let mut c = vec![0.0; layout.n];
    let mut cones = Vec::new();
    let mut csc = CscBuilder::with_capacity(layout.n, nnz);

    // Rows of a group: its recursion rows (np per interval, zero cone), then its cones.
    let mut row0 = 0;
    for gl in &layout.groups {
        let g = &gl.group;
        let (st, ct) = (&g.state, &g.control);
        let (np, nzv) = (g.np(), g.nz() * (g.nz() + 1) / 2);
        let n_eq = np * iv.len();
        let eq_row = |k: usize| row0 + np * k;
        let psd_row = |k: usize| row0 + n_eq + nzv * k;

        // Right-hand side: Q_k + A_k P_k* A_k^T (fixed P_k) - P_{k+1}* (fixed P_{k+1})
        // for the recursion; the fixed P blocks of the boundary cones.
        for (k, s) in iv.iter().enumerate() {
            let mut rhs = s.q;
            if let Some(pk) = fixed(k) {
                rhs += s.a * pk * s.a.transpose();
            }
            if let Some(pk1) = fixed(k + 1) {
                rhs -= pk1;
            }
            for (jj, &j) in st.iter().enumerate() {
                for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                    b[eq_row(k) + tri(ii, jj)] = rhs[(i, j)];
                }
            }
        }
        for k in [0, nodes - 1] {
            let pk = fixed(k).expect("boundary node");
            for (jj, &j) in st.iter().enumerate() {
                for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                    let w = if ii == jj { 1.0 } else { sqrt2 };
                    b[psd_row(k) + tri(ii, jj)] = w * pk[(i, j)];
                }
            }
        }

        // Objective: node k's tr Y_k carries the trapezoid weight (dt_{k-1} + dt_k) / 2.
        for k in 0..nodes {
            let w = 0.5
                * (if k > 0 { iv[k - 1].dt } else { 0.0 }
                    + if k < iv.len() { iv[k].dt } else { 0.0 });
            for aa in 0..ct.len() {
                c[gl.y[k] + tri(aa, aa)] = w;
            }
        }

        // Constraint matrix, column by column. For a variable of node k the rows are,
        // in order: interval k-1's recursion (where node k is the later node), interval
        // k's recursion (earlier node), node k's cone.
        for k in 0..nodes {
            let prev = (k > 0).then(|| &iv[k - 1]);
            let next = (k < iv.len()).then(|| &iv[k]);
            if gl.p[k].is_some() {
                // P_k: +I in interval k-1 (P_{k+1} - ... = Q), -A P A^T in interval k.
                for (bb, &gb) in st.iter().enumerate() {
                    for (aa, &ga) in st.iter().enumerate().take(bb + 1) {
                        if prev.is_some() {
                            csc.push(eq_row(k - 1) + tri(aa, bb), 1.0);
                        }
                        if let Some(s) = next {
                            for (jj, &j) in st.iter().enumerate() {
                                for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                                    let v = congruence(&s.a, ga, gb, i, j);
                                    csc.push(eq_row(k) + tri(ii, jj), -v);
                                }
                            }
                        }
                        let w = if aa == bb { 1.0 } else { sqrt2 };
                        csc.push(psd_row(k) + tri(aa, bb), -w);
                        csc.end_column();
                    }
                }
            }
            // U_k entry (c, d): interval k-1 gets -(B+ U + U^T B+^T), interval k gets
            // -(A U^T B-^T + B- U A^T); the cone entry is Z(d, ns + c).
            for (dd, &d) in st.iter().enumerate() {
                for (cc, &gc) in ct.iter().enumerate() {
                    if let Some(s) = prev {
                        for (jj, &j) in st.iter().enumerate() {
                            for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                                let mut v = 0.0;
                                if j == d {
                                    v += s.bp[(i, gc)];
                                }
                                if i == d {
                                    v += s.bp[(j, gc)];
                                }
                                csc.push(eq_row(k - 1) + tri(ii, jj), -v);
                            }
                        }
                    }
                    if let Some(s) = next {
                        for (jj, &j) in st.iter().enumerate() {
                            for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                                let v = s.bm[(i, gc)] * s.a[(j, d)] + s.a[(i, d)] * s.bm[(j, gc)];
                                csc.push(eq_row(k) + tri(ii, jj), -v);
                            }
                        }
                    }
                    csc.push(psd_row(k) + tri(dd, st.len() + cc), -sqrt2);
                    csc.end_column();
                }
            }
            // Y_k entry (a, b): interval k-1 gets +B+ Y B+^T, interval k gets -B- Y B-^T.
            for (bb, &gb) in ct.iter().enumerate() {
                for (aa, &ga) in ct.iter().enumerate().take(bb + 1) {
                    if let Some(s) = prev {
                        for (jj, &j) in st.iter().enumerate() {
                            for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                                let v = congruence(&s.bp, ga, gb, i, j);
                                csc.push(eq_row(k - 1) + tri(ii, jj), v);
                            }
                        }
                    }
                    if let Some(s) = next {
                        for (jj, &j) in st.iter().enumerate() {
                            for (ii, &i) in st.iter().enumerate().take(jj + 1) {
                                let v = congruence(&s.bm, ga, gb, i, j);
                                csc.push(eq_row(k) + tri(ii, jj), -v);
                            }
                        }
                    }
                    let w = if aa == bb { 1.0 } else { sqrt2 };
                    csc.push(psd_row(k) + tri(st.len() + aa, st.len() + bb), -w);
                    csc.end_column();
                }
            }
        }
        cones.push(SupportedConeT::ZeroConeT(n_eq));
        cones.extend(std::iter::repeat_n(
            SupportedConeT::PSDTriangleConeT(g.nz()),
            nodes,
        ));
        row0 += n_eq + nzv * nodes;
    }
    debug_assert_eq!(row0, m);
    Conic {
        a: csc.finish(m),
        b,
        c,
        cones,
        layout,
    }
}
