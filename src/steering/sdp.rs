//! The covariance-steering SDP (SPEC 5, \[eqn:convex_covariance_evolution\],
//! \[eqn:psd_constraint\]) assembled directly as a clarabel conic program, and the
//! recovery of the feedback gains K_k = U_k P_k^-1.
//!
//! Decision variables per node k = 0..N-1: P_k (6x6 symmetric), U_k = E[u x^T] (3x6),
//! Y_k (3x3 symmetric, the relaxation of U_k P_k^-1 U_k^T). Constraints: the convex
//! FOH covariance recursion for every interval, the 9x9 PSD cone
//! [[P_k, U_k^T], [U_k, Y_k]] for every node, and P_0 = P0*, P_{N-1} = PN*. Objective:
//! sum_k dt_k/2 (tr Y_k + tr Y_{k+1}), the trapezoidal expected control energy.
//!
//! Choices (SPEC is silent):
//! - **Scaling.** The problem is solved for x~ = S^-1 x, u~ = u / s_u with
//!   S = diag(s_r I3, s_v I3). By default s_r^2, s_v^2 are the mean position and
//!   velocity variances of P0* and s_u = s_v / horizon (the acceleration that removes
//!   one velocity sigma over the horizon), so every block of the scaled problem is of
//!   order one. The solution is unscaled before it is returned.
//! - **Fixed boundary nodes.** P_0 and P_{N-1} are constants, not variables: they move
//!   to the right-hand side of the recursion and of their PSD cones.
//! - **Uncoupled blocks.** When the data never couple some state/control components
//!   to the others (the planar DRO: z, vz, uz), each block gets its own, smaller cones
//!   ([`coupling_groups`]); by the sign-flip symmetry this is exact, and on the paper
//!   problem it is 4-5x faster than the full 9x9 cones.
//! - **Layout.** Variables are the raw (not sqrt 2-scaled) entries, block by block and
//!   node by node: [P_k upper triangle (interior nodes only), U_k, Y_k upper triangle].
//!   A block's rows are the upper-triangle entries of each interval's recursion (zero
//!   cone), then the scaled-svec entries of each node's cone. The matrix is written
//!   column by column in row order: no sort, no dense intermediate of the whole problem.
//! - **Svec convention (clarabel `PSDTriangleConeT`).** The cone vector of a symmetric
//!   n x n matrix Z lists its upper triangle column by column, (0,0), (0,1), (1,1),
//!   (0,2), ..., with off-diagonal entries multiplied by sqrt 2; the slack is
//!   s = b - A x.
//! - **Status.** Only `Solved` is accepted; everything else (including `AlmostSolved`)
//!   is [`Error::Solver`] naming the status.
//! - **Diagnostics.** The relaxation gap uses Frobenius norms (it is invariant to the
//!   scalings). The recursion consistency pushes the recovered gains through the exact
//!   FOH recursion \[eqn:covariance_evolution\],
//!   (I - B+ K_{k+1}) P_{k+1} (I - B+ K_{k+1})^T = (A + B- K_k) P_k (A + B- K_k)^T + Q,
//!   from P0*, and compares with the SDP's P_k in Frobenius norm in the scaled
//!   coordinates, where position and velocity count in units of their own sigma.
//!   `solve_seconds` is the wall time of the whole [`solve`] (checks, assembly,
//!   clarabel, recovery); [`SdpTiming`] splits it.
//! - **Solver settings.** clarabel's defaults (tolerances 1e-8, equilibration) except:
//!   chordal decomposition off (the cones are small and dense), one iterative
//!   refinement step instead of up to ten. OpenBLAS runs single-threaded.

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat36, Mat6, Mat63, Vec6};
use crate::steering::{FohInterval, SdpSummary};

// The distribution's OpenBLAS (linked by build.rs for clarabel's `sdp` cones).
extern "C" {
    fn openblas_set_num_threads(n: std::os::raw::c_int);
}

/// clarabel's BLAS calls work on 9x9 cone blocks, where OpenBLAS's thread pool only
/// adds spin-waiting (about half the solve time on two cores): use one thread.
fn single_threaded_blas() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    // SAFETY: a plain setter of OpenBLAS's global thread count, called once, before
    // any BLAS call of this crate.
    ONCE.call_once(|| unsafe { openblas_set_num_threads(1) });
}

/// Position in the upper-triangle, column-by-column order of entry (i, j), i <= j.
#[inline]
const fn tri(i: usize, j: usize) -> usize {
    j * (j + 1) / 2 + i
}

/// The state and control scaling of the SDP (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// Position scale s_r, LU.
    pub pos: f64,
    /// Velocity scale s_v, VU.
    pub vel: f64,
    /// Control scale s_u, LU/TU^2.
    pub control: f64,
}

impl Scaling {
    /// The default: s_r, s_v from the mean position and velocity variances of `p0`,
    /// s_u = s_v / horizon.
    pub fn from_boundary(p0: &Mat6, horizon: f64) -> Self {
        let pos = ((p0[(0, 0)] + p0[(1, 1)] + p0[(2, 2)]) / 3.0).sqrt();
        let vel = ((p0[(3, 3)] + p0[(4, 4)] + p0[(5, 5)]) / 3.0).sqrt();
        Scaling {
            pos,
            vel,
            control: vel / horizon,
        }
    }

    /// The diagonal of S.
    fn state(&self) -> Vec6 {
        Vec6::new(self.pos, self.pos, self.pos, self.vel, self.vel, self.vel)
    }
}

/// Solver options. The defaults are those used for the paper scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct SdpOptions {
    /// Scaling; `None` derives it from P0* and the horizon.
    pub scaling: Option<Scaling>,
    /// Interior-point iteration limit.
    pub max_iter: u32,
    /// Absolute and relative duality-gap tolerance.
    pub tol_gap: f64,
    /// Primal and dual feasibility tolerance.
    pub tol_feas: f64,
    /// Let clarabel print its iteration log.
    pub verbose: bool,
    /// Solve independent blocks of the data as separate cones ([`coupling_groups`]);
    /// `false` forces the full 9x9 cones.
    pub decouple: bool,
    /// One step of iterative refinement of each KKT solve. On by default: turning it
    /// off saves about 10 % more of the solve on the paper problem but degrades the
    /// final iterate beyond the nominal tolerance (objective off by ~2e-6 relative on
    /// a Hill test problem, recursion consistency 2e-8 instead of 6e-10).
    pub iterative_refinement: bool,
}

impl Default for SdpOptions {
    fn default() -> Self {
        SdpOptions {
            scaling: None,
            max_iter: 200,
            tol_gap: 1e-8,
            tol_feas: 1e-8,
            verbose: false,
            decouple: true,
            iterative_refinement: true,
        }
    }
}

impl SdpOptions {
    /// The clarabel settings these options stand for.
    pub fn settings(&self) -> DefaultSettings<f64> {
        DefaultSettings {
            max_iter: self.max_iter,
            verbose: self.verbose,
            tol_gap_abs: self.tol_gap,
            tol_gap_rel: self.tol_gap,
            tol_feas: self.tol_feas,
            // The cones are at most 9x9 and dense: chordal decomposition finds nothing
            // worth splitting (only the fixed boundary blocks look sparse) and costs
            // its analysis.
            chordal_decomposition_enable: false,
            iterative_refinement_enable: self.iterative_refinement,
            // One refinement step already reaches the accuracy of clarabel's default
            // (up to 10): same objective to 1e-11 on the paper problem, ~12 % faster.
            iterative_refinement_max_iter: 1,
            ..DefaultSettings::default()
        }
    }
}

/// Wall time of the phases of one solve, seconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SdpTiming {
    /// Scaling and sparse assembly of the conic program.
    pub assemble: f64,
    /// clarabel: setup (equilibration, KKT symbolic factorization) and iterations.
    pub solver: f64,
    /// Unscaling, gains and the diagnostics.
    pub recover: f64,
}

/// The solved SDP, unscaled (normalized CR3BP units).
#[derive(Debug, Clone, PartialEq)]
pub struct SdpSolution {
    /// P_k, k = 0..N-1.
    pub p: Vec<Mat6>,
    /// U_k = E[u x^T].
    pub u: Vec<Mat36>,
    /// Y_k >= U_k P_k^-1 U_k^T.
    pub y: Vec<Mat3>,
    /// K_k = U_k P_k^-1.
    pub gains: Vec<Mat36>,
    /// Status, iterations, objective, relaxation gap, recursion consistency, time.
    pub summary: SdpSummary,
    pub timing: SdpTiming,
}

/// A set of state and control components coupled to each other by the data, and to
/// no other component (see [`coupling_groups`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Group {
    /// State indices (0..6), increasing.
    pub state: Vec<usize>,
    /// Control indices (0..3), increasing.
    pub control: Vec<usize>,
}

impl Group {
    fn ns(&self) -> usize {
        self.state.len()
    }
    fn nc(&self) -> usize {
        self.control.len()
    }
    /// Entries of the upper triangle of the group's P block.
    fn np(&self) -> usize {
        self.ns() * (self.ns() + 1) / 2
    }
    /// Entries of the group's U block.
    fn nu(&self) -> usize {
        self.nc() * self.ns()
    }
    /// Entries of the upper triangle of the group's Y block.
    fn ny(&self) -> usize {
        self.nc() * (self.nc() + 1) / 2
    }
    /// Side of the group's cone matrix [[P, U^T], [U, Y]].
    fn nz(&self) -> usize {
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

/// Where one group's variables sit in the variable vector.
#[derive(Debug, Clone)]
struct GroupLayout {
    group: Group,
    /// Offset of P_k's upper triangle (local indices); `None` at the fixed boundary.
    p: Vec<Option<usize>>,
    /// Offset of U_k (local entry (c, d) at `u + nc d + c`).
    u: Vec<usize>,
    /// Offset of Y_k's upper triangle.
    y: Vec<usize>,
}

/// Where each node's variables sit in the variable vector: group by group, node by node
/// [P_k (interior nodes only), U_k, Y_k].
#[derive(Debug, Clone)]
struct Layout {
    groups: Vec<GroupLayout>,
    /// Number of variables.
    n: usize,
}

impl Layout {
    fn new(groups: &[Group], nodes: usize) -> Self {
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
    fn read(&self, x: &[f64], k: usize, p_fixed: Option<&Mat6>) -> (Mat6, Mat36, Mat3) {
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

/// FOH matrices in the scaled coordinates.
#[derive(Debug, Clone, Copy)]
struct Scaled {
    dt: f64,
    a: Mat6,
    bm: Mat63,
    bp: Mat63,
    q: Mat6,
}

/// The conic program: minimize c^T x subject to A x + s = b, s in the cones.
struct Conic {
    a: CscMatrix<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
    layout: Layout,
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
fn assemble(iv: &[Scaled], p0: &Mat6, pn: &Mat6, groups: &[Group]) -> Conic {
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

fn check_matrix<const R: usize, const C: usize>(
    what: &str,
    m: &nalgebra::SMatrix<f64, R, C>,
) -> Result<()> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Error::input(what, "contains a non-finite entry"))
    }
}

/// A symmetric positive-definite covariance, or an error naming it.
fn check_spd(what: &str, p: &Mat6) -> Result<()> {
    check_matrix(what, p)?;
    let asym = (p - p.transpose()).abs().max();
    if asym > 1e-12 * p.abs().max() {
        return Err(Error::input(
            what,
            format!("not symmetric (max |P - P^T| = {asym:e})"),
        ));
    }
    if p.cholesky().is_none() {
        return Err(Error::input(what, "not positive definite"));
    }
    Ok(())
}

fn check_inputs(intervals: &[FohInterval], p0: &Mat6, pn: &Mat6) -> Result<()> {
    if intervals.is_empty() {
        return Err(Error::input(
            "FOH intervals",
            "need at least one interval (two nodes)",
        ));
    }
    for (k, iv) in intervals.iter().enumerate() {
        if !(iv.dt.is_finite() && iv.dt > 0.0) {
            return Err(Error::input(
                format!("FOH interval {k} dt"),
                format!("{} is not > 0", iv.dt),
            ));
        }
        check_matrix(&format!("FOH interval {k} A"), &iv.a)?;
        check_matrix(&format!("FOH interval {k} B-"), &iv.bm)?;
        check_matrix(&format!("FOH interval {k} B+"), &iv.bp)?;
        check_matrix(&format!("FOH interval {k} Q"), &iv.q)?;
    }
    check_spd("P0* (initial covariance)", p0)?;
    check_spd("PN* (target covariance)", pn)
}

fn frob_rel(num: f64, den: f64) -> f64 {
    if num == 0.0 {
        0.0
    } else {
        num / den.max(f64::MIN_POSITIVE)
    }
}

/// Solve the covariance-steering SDP for the FOH `intervals` (N-1 of them) between
/// the boundary covariances `p0` (node 0) and `pn` (node N-1).
pub fn solve(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    options: &SdpOptions,
) -> Result<SdpSolution> {
    solve_with_settings(intervals, p0, pn, options, options.settings())
}

/// [`solve`] with explicit clarabel settings (start from [`SdpOptions::settings`]);
/// `options` still supplies the scaling and the decoupling.
pub fn solve_with_settings(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    options: &SdpOptions,
    settings: DefaultSettings<f64>,
) -> Result<SdpSolution> {
    let t_start = Instant::now();
    check_inputs(intervals, p0, pn)?;
    let horizon: f64 = intervals.iter().map(|iv| iv.dt).sum();
    let scaling = options
        .scaling
        .unwrap_or_else(|| Scaling::from_boundary(p0, horizon));
    if ![scaling.pos, scaling.vel, scaling.control]
        .iter()
        .all(|s| s.is_finite() && *s > 0.0)
    {
        return Err(Error::input(
            "SDP scaling",
            format!("{scaling:?} must be positive"),
        ));
    }

    // x~ = S^-1 x, u~ = u / s_u.
    let s = scaling.state();
    let su = scaling.control;
    let to_scaled_cov = |p: &Mat6| Mat6::from_fn(|i, j| p[(i, j)] / (s[i] * s[j]));
    let scaled: Vec<Scaled> = intervals
        .iter()
        .map(|iv| Scaled {
            dt: iv.dt,
            a: Mat6::from_fn(|i, j| iv.a[(i, j)] * s[j] / s[i]),
            bm: Mat63::from_fn(|i, c| iv.bm[(i, c)] * su / s[i]),
            bp: Mat63::from_fn(|i, c| iv.bp[(i, c)] * su / s[i]),
            q: to_scaled_cov(&iv.q),
        })
        .collect();
    let p0s = to_scaled_cov(p0);
    let pns = to_scaled_cov(pn);
    let groups = if options.decouple {
        coupling_groups(intervals, p0, pn)
    } else {
        vec![Group {
            state: (0..6).collect(),
            control: (0..3).collect(),
        }]
    };
    let conic = assemble(&scaled, &p0s, &pns, &groups);
    let t_assembled = Instant::now();

    single_threaded_blas();
    let zero_p = CscMatrix::zeros((conic.layout.n, conic.layout.n));
    let mut solver = DefaultSolver::new(
        &zero_p,
        &conic.c,
        &conic.a,
        &conic.b,
        &conic.cones,
        settings,
    )
    .map_err(|e| Error::Solver {
        status: "SetupError".into(),
        iterations: 0,
        detail: format!(": {e}"),
    })?;
    solver.solve();
    let t_solved = Instant::now();
    let sol = &solver.solution;
    if sol.status != SolverStatus::Solved {
        return Err(Error::Solver {
            status: format!("{:?}", sol.status),
            iterations: sol.iterations,
            detail: format!(
                " (primal residual {:e}, dual residual {:e})",
                sol.r_prim, sol.r_dual
            ),
        });
    }
    if sol.x.iter().any(|v| !v.is_finite()) {
        return Err(Error::Solver {
            status: "Solved".into(),
            iterations: sol.iterations,
            detail: ", but the solution has non-finite entries".into(),
        });
    }

    // Scaled solution.
    let nodes = scaled.len() + 1;
    let lay = &conic.layout;
    let mut ps = Vec::with_capacity(nodes);
    let mut us = Vec::with_capacity(nodes);
    let mut ys = Vec::with_capacity(nodes);
    let mut ks = Vec::with_capacity(nodes);
    for k in 0..nodes {
        let fixed = if k == 0 {
            Some(&p0s)
        } else if k == nodes - 1 {
            Some(&pns)
        } else {
            None
        };
        let (pk, uk, yk) = lay.read(&sol.x, k, fixed);
        let chol = pk.cholesky().ok_or_else(|| Error::Solver {
            status: "Solved".into(),
            iterations: sol.iterations,
            detail: format!(", but P_{k} is not positive definite"),
        })?;
        // K = U P^-1  <=>  P K^T = U^T (P symmetric).
        let kk = chol.solve(&uk.transpose()).transpose();
        ps.push(pk);
        us.push(uk);
        ys.push(yk);
        ks.push(kk);
    }

    // Relaxation gap (scale-invariant).
    let mut gap: f64 = 0.0;
    for k in 0..nodes {
        let tight = ks[k] * us[k].transpose();
        gap = gap.max(frob_rel((ys[k] - tight).norm(), ys[k].norm()));
    }
    // Exact recursion with the recovered gains, in scaled coordinates.
    let mut consistency: f64 = 0.0;
    let mut prec = p0s;
    for (k, iv) in scaled.iter().enumerate() {
        let acl = iv.a + iv.bm * ks[k];
        let rhs = acl * prec * acl.transpose() + iv.q;
        let lhs = Mat6::identity() - iv.bp * ks[k + 1];
        let inv = lhs.try_inverse().ok_or_else(|| Error::Solver {
            status: "Solved".into(),
            iterations: sol.iterations,
            detail: format!(", but I - B+_{k} K_{} is singular", k + 1),
        })?;
        prec = inv * rhs * inv.transpose();
        prec = 0.5 * (prec + prec.transpose());
        consistency = consistency.max(frob_rel((prec - ps[k + 1]).norm(), ps[k + 1].norm()));
    }

    // Unscale: P = S P~ S, U = s_u U~ S, Y = s_u^2 Y~, K = s_u K~ S^-1.
    let p: Vec<Mat6> = ps
        .iter()
        .map(|pk| Mat6::from_fn(|i, j| pk[(i, j)] * s[i] * s[j]))
        .collect();
    let u: Vec<Mat36> = us
        .iter()
        .map(|uk| Mat36::from_fn(|c, d| uk[(c, d)] * su * s[d]))
        .collect();
    let y: Vec<Mat3> = ys.iter().map(|yk| yk * (su * su)).collect();
    let gains: Vec<Mat36> = ks
        .iter()
        .map(|kk| Mat36::from_fn(|c, d| kk[(c, d)] * su / s[d]))
        .collect();
    // The boundary nodes are the inputs themselves, bit for bit.
    let mut p = p;
    p[0] = *p0;
    p[nodes - 1] = *pn;
    let objective: f64 = intervals
        .iter()
        .enumerate()
        .map(|(k, iv)| 0.5 * iv.dt * (y[k].trace() + y[k + 1].trace()))
        .sum();
    let t_end = Instant::now();

    Ok(SdpSolution {
        p,
        u,
        y,
        gains,
        summary: SdpSummary {
            status: format!("{:?}", sol.status),
            iterations: sol.iterations,
            objective,
            relaxation_gap: gap,
            recursion_consistency: consistency,
            solve_seconds: (t_end - t_start).as_secs_f64(),
        },
        timing: SdpTiming {
            assemble: (t_assembled - t_start).as_secs_f64(),
            solver: (t_solved - t_assembled).as_secs_f64(),
            recover: (t_end - t_solved).as_secs_f64(),
        },
    })
}

#[cfg(test)]
mod tests {
    //! Worked examples. FOH matrices here come from closed forms (double integrator)
    //! or from matrix exponentials (Clohessy–Wiltshire), computed in the tests.

    use super::*;
    use nalgebra::{Matrix2, SMatrix};

    /// FOH of the decoupled double integrator r'' = u + noise (three axes), closed form.
    fn double_integrator(dt: f64, sigma: f64) -> FohInterval {
        let i3 = Mat3::identity();
        let mut a = Mat6::identity();
        a.fixed_view_mut::<3, 3>(0, 3).copy_from(&(i3 * dt));
        let mut bm = Mat63::zeros();
        bm.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(i3 * (dt * dt / 3.0)));
        bm.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(i3 * (dt / 2.0)));
        let mut bp = Mat63::zeros();
        bp.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(i3 * (dt * dt / 6.0)));
        bp.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(i3 * (dt / 2.0)));
        let s2 = sigma * sigma;
        let mut q = Mat6::zeros();
        q.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(i3 * (s2 * dt.powi(3) / 3.0)));
        q.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(i3 * (s2 * dt * dt / 2.0)));
        q.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(i3 * (s2 * dt * dt / 2.0)));
        q.fixed_view_mut::<3, 3>(3, 3).copy_from(&(i3 * (s2 * dt)));
        FohInterval { dt, a, bm, bp, q }
    }

    /// FOH of a constant-A system x' = A x + B u + G w by matrix exponentials:
    /// exp([[A, B, 0], [0, 0, I], [0, 0, 0]] dt) holds Gamma = ∫ e^{A s} B ds and
    /// F = ∫ e^{A(dt - s)} B s ds, so B+ = F / dt and B- = Gamma - F / dt; Van Loan's
    /// exp([[-A, G G^T], [0, A^T]] dt) gives Q = E22^T E12.
    fn constant_foh(ac: &Mat6, dt: f64, sigma: f64) -> FohInterval {
        let mut m = SMatrix::<f64, 12, 12>::zeros();
        m.fixed_view_mut::<6, 6>(0, 0).copy_from(ac);
        m.fixed_view_mut::<3, 3>(3, 6).copy_from(&Mat3::identity());
        m.fixed_view_mut::<3, 3>(6, 9).copy_from(&Mat3::identity());
        let e = (m * dt).exp();
        let a: Mat6 = e.fixed_view::<6, 6>(0, 0).into();
        let gamma: Mat63 = e.fixed_view::<6, 3>(0, 6).into();
        let f: Mat63 = e.fixed_view::<6, 3>(0, 9).into();
        let mut d = Mat6::zeros();
        d.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(Mat3::identity() * sigma * sigma));
        let mut v = SMatrix::<f64, 12, 12>::zeros();
        v.fixed_view_mut::<6, 6>(0, 0).copy_from(&(-ac));
        v.fixed_view_mut::<6, 6>(0, 6).copy_from(&d);
        v.fixed_view_mut::<6, 6>(6, 6).copy_from(&ac.transpose());
        let ev = (v * dt).exp();
        let e12: Mat6 = ev.fixed_view::<6, 6>(0, 6).into();
        let e22: Mat6 = ev.fixed_view::<6, 6>(6, 6).into();
        let q = e22.transpose() * e12;
        FohInterval {
            dt,
            a,
            bm: gamma - f / dt,
            bp: f / dt,
            q: 0.5 * (q + q.transpose()),
        }
    }

    /// Clohessy–Wiltshire (Hill) relative motion about a circular orbit of rate n.
    fn hill(n: f64) -> Mat6 {
        let mut ac = Mat6::zeros();
        ac.fixed_view_mut::<3, 3>(0, 3).copy_from(&Mat3::identity());
        ac[(3, 0)] = 3.0 * n * n;
        ac[(5, 2)] = -n * n;
        ac[(3, 4)] = 2.0 * n;
        ac[(4, 3)] = -2.0 * n;
        ac
    }

    fn diag(r: [f64; 3], v: [f64; 3]) -> Mat6 {
        Mat6::from_diagonal(&Vec6::new(r[0], r[1], r[2], v[0], v[1], v[2]))
    }

    fn sqrtm2(m: &Matrix2<f64>) -> Matrix2<f64> {
        let e = m.symmetric_eigen();
        let d = Matrix2::from_diagonal(&e.eigenvalues.map(f64::sqrt));
        e.eigenvectors * d * e.eigenvectors.transpose()
    }

    fn assert_spd(p: &Mat6, what: &str) {
        assert!(
            (p - p.transpose()).abs().max() <= 1e-14 * p.abs().max(),
            "{what} asymmetric"
        );
        let ev = p.symmetric_eigen().eigenvalues;
        assert!(ev.min() > 0.0, "{what} not PD: eigenvalues {ev:?}");
    }

    #[test]
    fn clarabel_svec_convention_scales_off_diagonals_by_sqrt2() {
        // minimize t subject to [[1, 1], [1, t]] >= 0: the answer is t = 1 exactly.
        // The cone vector is (z00, sqrt2 z01, z11) = b - A x with x = t.
        let sqrt2 = std::f64::consts::SQRT_2;
        let a = CscMatrix::new(3, 1, vec![0, 1], vec![2], vec![-1.0]);
        let b = [1.0, sqrt2 * 1.0, 0.0];
        let settings = DefaultSettings {
            verbose: false,
            ..DefaultSettings::default()
        };
        let mut s = DefaultSolver::new(
            &CscMatrix::zeros((1, 1)),
            &[1.0],
            &a,
            &b,
            &[SupportedConeT::PSDTriangleConeT(2)],
            settings,
        )
        .unwrap();
        s.solve();
        assert_eq!(s.solution.status, SolverStatus::Solved);
        assert!(
            (s.solution.x[0] - 1.0).abs() < 1e-7,
            "t = {}",
            s.solution.x[0]
        );
    }

    #[test]
    fn assembly_reproduces_the_matrix_recursion_and_cones() {
        // A feasible point built from arbitrary gains through the exact recursion, and
        // Y = U P^-1 U^T: the equality rows must vanish and the cone slacks must be the
        // scaled svec of [[P, U^T], [U, Y]], enumerated independently here.
        let ivs: Vec<FohInterval> = (0..4)
            .map(|k| constant_foh(&hill(0.7 + 0.1 * k as f64), 0.3 + 0.05 * k as f64, 0.2))
            .collect();
        let gains: Vec<Mat36> = (0..5)
            .map(|k| Mat36::from_fn(|c, d| 0.1 * ((3 * k + 5 * c + 7 * d) % 11) as f64 - 0.5))
            .collect();
        let p0 = Mat6::from_fn(|i, j| {
            if i == j {
                2.0
            } else {
                0.1 / (1 + i + j) as f64
            }
        });
        let mut p = vec![p0];
        for (k, iv) in ivs.iter().enumerate() {
            let acl = iv.a + iv.bm * gains[k];
            let inv = (Mat6::identity() - iv.bp * gains[k + 1])
                .try_inverse()
                .unwrap();
            let next = inv * (acl * p[k] * acl.transpose() + iv.q) * inv.transpose();
            p.push(0.5 * (next + next.transpose()));
        }
        let scaled: Vec<Scaled> = ivs
            .iter()
            .map(|iv| Scaled {
                dt: iv.dt,
                a: iv.a,
                bm: iv.bm,
                bp: iv.bp,
                q: iv.q,
            })
            .collect();
        let all = Group {
            state: (0..6).collect(),
            control: (0..3).collect(),
        };
        assert_eq!(coupling_groups(&ivs, &p[0], &p[4]), vec![all.clone()]);
        let conic = assemble(&scaled, &p[0], &p[4], &[all]);
        let lay = &conic.layout.groups[0];
        let mut x = vec![0.0; conic.layout.n];
        let mut zs = Vec::new();
        for k in 0..5 {
            let u = gains[k] * p[k];
            let y = u * p[k].try_inverse().unwrap() * u.transpose();
            if let Some(o) = lay.p[k] {
                for j in 0..6 {
                    for i in 0..=j {
                        x[o + tri(i, j)] = p[k][(i, j)];
                    }
                }
            }
            x[lay.u[k]..lay.u[k] + 18].copy_from_slice(u.as_slice());
            for j in 0..3 {
                for i in 0..=j {
                    x[lay.y[k] + tri(i, j)] = y[(i, j)];
                }
            }
            let mut z = SMatrix::<f64, 9, 9>::zeros();
            z.fixed_view_mut::<6, 6>(0, 0).copy_from(&p[k]);
            z.fixed_view_mut::<3, 6>(6, 0).copy_from(&u);
            z.fixed_view_mut::<6, 3>(0, 6).copy_from(&u.transpose());
            z.fixed_view_mut::<3, 3>(6, 6).copy_from(&y);
            zs.push(z);
        }
        // A x by walking the CSC columns.
        let a = &conic.a;
        let mut ax = vec![0.0; a.m];
        for (col, xc) in x.iter().enumerate() {
            for idx in a.colptr[col]..a.colptr[col + 1] {
                ax[a.rowval[idx]] += a.nzval[idx] * xc;
            }
        }
        let n_eq = 21 * 4;
        for (r, (axr, br)) in ax.iter().zip(&conic.b).take(n_eq).enumerate() {
            assert!((axr - br).abs() < 1e-12, "recursion row {r}: {axr} vs {br}");
        }
        for (k, z) in zs.iter().enumerate() {
            let mut idx = n_eq + 45 * k;
            for col in 0..9 {
                for row in 0..=col {
                    let want = if row == col {
                        z[(row, col)]
                    } else {
                        std::f64::consts::SQRT_2 * z[(row, col)]
                    };
                    let got = conic.b[idx] - ax[idx];
                    assert!(
                        (got - want).abs() < 1e-12,
                        "cone {k} ({row},{col}): {got} vs {want}"
                    );
                    idx += 1;
                }
            }
        }
    }

    #[test]
    fn free_evolution_target_needs_no_control() {
        // If PN* is what the noisy double integrator reaches uncontrolled, U = Y = 0 is
        // feasible with zero energy, hence optimal; the SDP must find P_k = free P_k.
        let ivs: Vec<FohInterval> = (0..20).map(|_| double_integrator(0.05, 0.3)).collect();
        let p0 = diag([1.0, 2.0, 0.5], [0.5, 1.0, 2.0]);
        let mut free = vec![p0];
        for iv in &ivs {
            let last = *free.last().unwrap();
            free.push(iv.a * last * iv.a.transpose() + iv.q);
        }
        let sol = solve(&ivs, &p0, &free[20], &SdpOptions::default()).unwrap();
        assert_eq!(sol.summary.status, "Solved");
        assert!(
            sol.summary.objective.abs() < 1e-7,
            "objective {}",
            sol.summary.objective
        );
        for (k, (p, f)) in sol.p.iter().zip(&free).enumerate() {
            let err = (p - f).norm() / f.norm();
            // Interior-point accuracy at the default 1e-8 tolerances.
            assert!(err < 1e-5, "node {k}: relative error {err:e}");
        }
    }

    /// Continuous-time minimum energy E ∫ |u|^2 dt steering the noiseless double
    /// integrator from N(0, S0) to N(0, S1) over T, per axis (2x2 blocks [r, v]):
    /// the optimal transport cost for c(x0, x1) = (x1 - Phi x0)^T G^-1 (x1 - Phi x0),
    /// G the controllability Gramian, i.e. the squared Wasserstein distance between
    /// N(0, G^-1/2 Phi S0 Phi^T G^-1/2) and N(0, G^-1/2 S1 G^-1/2).
    fn double_integrator_energy(s0: &Matrix2<f64>, s1: &Matrix2<f64>, t: f64) -> f64 {
        let phi = Matrix2::new(1.0, t, 0.0, 1.0);
        let g = Matrix2::new(t.powi(3) / 3.0, t * t / 2.0, t * t / 2.0, t);
        let gi = sqrtm2(&g).try_inverse().unwrap();
        let a = gi * phi * s0 * phi.transpose() * gi;
        let b = gi * s1 * gi;
        let ra = sqrtm2(&a);
        a.trace() + b.trace() - 2.0 * sqrtm2(&(ra * b * ra)).trace()
    }

    #[test]
    fn noiseless_double_integrator_matches_optimal_transport_energy() {
        let t = 1.0;
        // Per axis (position variance, covariance, velocity variance) at 0 and T.
        let start = [(1.0, 0.0, 1.0), (0.5, 0.1, 2.0), (2.0, -0.3, 0.4)];
        let end = [(2.0, -0.5, 0.5), (1.5, 0.4, 1.0), (0.3, 0.0, 0.3)];
        let to6 = |ax: &[(f64, f64, f64); 3]| {
            let mut p = Mat6::zeros();
            for (i, (rr, rv, vv)) in ax.iter().enumerate() {
                p[(i, i)] = *rr;
                p[(i, i + 3)] = *rv;
                p[(i + 3, i)] = *rv;
                p[(i + 3, i + 3)] = *vv;
            }
            p
        };
        let exact: f64 = start
            .iter()
            .zip(end.iter())
            .map(|(a, b)| {
                let s0 = Matrix2::new(a.0, a.1, a.1, a.2);
                let s1 = Matrix2::new(b.0, b.1, b.1, b.2);
                double_integrator_energy(&s0, &s1, t)
            })
            .sum();
        let mut errors = Vec::new();
        for n in [20, 40] {
            let ivs: Vec<FohInterval> = (0..n)
                .map(|_| double_integrator(t / n as f64, 0.0))
                .collect();
            let sol = solve(&ivs, &to6(&start), &to6(&end), &SdpOptions::default()).unwrap();
            errors.push((sol.summary.objective - exact).abs() / exact);
            assert!(
                sol.summary.relaxation_gap < 1e-5,
                "gap {}",
                sol.summary.relaxation_gap
            );
        }
        // Second-order convergence of the FOH + trapezoid discretization.
        assert!(errors[1] < 2e-3, "relative error {errors:?}");
        assert!(errors[0] / errors[1] > 3.0, "convergence {errors:?}");
    }

    #[test]
    fn hill_problem_relaxation_is_tight_and_gains_reproduce_the_plan() {
        let n_rate = 1.0;
        let nodes = 60;
        let dt = 2.0 * std::f64::consts::PI / (nodes - 1) as f64;
        let ivs: Vec<FohInterval> = (0..nodes - 1)
            .map(|_| constant_foh(&hill(n_rate), dt, 0.05))
            .collect();
        let p0 = diag([1.0, 1.0, 1.0], [0.1, 0.1, 0.1]);
        let pn = diag([0.25, 0.5, 0.25], [0.02, 0.05, 0.02]);
        // The residual gap is the interior point's distance from the cone boundary,
        // which shrinks with the tolerance (about 1e-4 at 1e-8, 1e-6 at 1e-10).
        let options = SdpOptions {
            tol_gap: 1e-10,
            tol_feas: 1e-10,
            ..SdpOptions::default()
        };
        let sol = solve(&ivs, &p0, &pn, &options).unwrap();
        let s = &sol.summary;
        assert_eq!(s.status, "Solved");
        assert!(s.objective > 0.0);
        assert!(
            s.relaxation_gap < 2e-5,
            "relaxation gap {:e}",
            s.relaxation_gap
        );
        assert!(
            s.recursion_consistency < 1e-5,
            "recursion consistency {:e}",
            s.recursion_consistency
        );
        assert_eq!(sol.p[0], p0);
        assert_eq!(sol.p[nodes - 1], pn);
        for (k, p) in sol.p.iter().enumerate() {
            assert_spd(p, &format!("P_{k}"));
        }
        // The gains are U P^-1 of the returned (unscaled) solution.
        for k in 0..nodes {
            let err = (sol.gains[k] * sol.p[k] - sol.u[k]).norm() / sol.u[k].norm();
            assert!(err < 1e-9, "K_{k} P_{k} != U_{k}: {err:e}");
        }
    }

    #[test]
    fn separable_blocks_solve_as_the_coupled_problem() {
        // Hill's out-of-plane motion (z, vz, uz) is decoupled from the in-plane one, so
        // the block-diagonal problem (6x6 and 3x3 cones) must reproduce the full one.
        let dt = 2.0 * std::f64::consts::PI / 30.0;
        let ivs: Vec<FohInterval> = (0..30)
            .map(|_| constant_foh(&hill(1.0), dt, 0.05))
            .collect();
        let p0 = diag([1.0, 1.0, 1.0], [0.1, 0.1, 0.1]);
        let pn = diag([0.25, 0.5, 0.25], [0.02, 0.05, 0.02]);
        let groups = coupling_groups(&ivs, &p0, &pn);
        assert_eq!(
            groups,
            vec![
                Group {
                    state: vec![0, 1, 3, 4],
                    control: vec![0, 1]
                },
                Group {
                    state: vec![2, 5],
                    control: vec![2]
                },
            ]
        );
        let split = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
        let full = solve(
            &ivs,
            &p0,
            &pn,
            &SdpOptions {
                decouple: false,
                ..SdpOptions::default()
            },
        )
        .unwrap();
        let (js, jf) = (split.summary.objective, full.summary.objective);
        assert!((js - jf).abs() < 1e-6 * jf, "objectives {js} vs {jf}");
        for k in 0..31 {
            let err = (split.p[k] - full.p[k]).norm() / full.p[k].norm();
            assert!(err < 1e-5, "P_{k} differs by {err:e}");
            assert_eq!(split.p[k][(0, 2)], 0.0);
        }
    }

    #[test]
    fn unactuated_system_with_unreachable_target_is_infeasible() {
        // B- = B+ = 0: the covariance evolves on its own, so any other PN* contradicts it.
        let ivs: Vec<FohInterval> = (0..10)
            .map(|_| {
                let mut iv = double_integrator(0.1, 0.1);
                iv.bm = Mat63::zeros();
                iv.bp = Mat63::zeros();
                iv
            })
            .collect();
        let p0 = diag([1.0; 3], [1.0; 3]);
        let err = solve(&ivs, &p0, &p0, &SdpOptions::default()).unwrap_err();
        match &err {
            Error::Solver { status, .. } => assert!(status.contains("Infeasible"), "{err}"),
            other => panic!("expected a solver error, got {other}"),
        }
        assert!(err.to_string().contains("Infeasible"), "{err}");
    }

    #[test]
    fn iteration_limit_is_an_error_not_a_plan() {
        let ivs: Vec<FohInterval> = (0..10).map(|_| double_integrator(0.1, 0.1)).collect();
        let p0 = diag([1.0; 3], [1.0; 3]);
        let pn = diag([0.5; 3], [0.5; 3]);
        let options = SdpOptions {
            max_iter: 2,
            ..SdpOptions::default()
        };
        let err = solve(&ivs, &p0, &pn, &options).unwrap_err();
        assert!(err.to_string().contains("MaxIterations"), "{err}");
    }

    #[test]
    fn bad_inputs_are_named() {
        let ivs: Vec<FohInterval> = (0..3).map(|_| double_integrator(0.1, 0.1)).collect();
        let good = diag([1.0; 3], [1.0; 3]);
        let mut indefinite = good;
        indefinite[(2, 2)] = -1.0;
        let err = solve(&ivs, &good, &indefinite, &SdpOptions::default()).unwrap_err();
        assert!(err.to_string().contains("PN*"), "{err}");
        let mut nan = ivs.clone();
        nan[1].q[(0, 0)] = f64::NAN;
        let err = solve(&nan, &good, &good, &SdpOptions::default()).unwrap_err();
        assert!(err.to_string().contains("interval 1 Q"), "{err}");
        let err = solve(&[], &good, &good, &SdpOptions::default()).unwrap_err();
        assert!(err.to_string().contains("interval"), "{err}");
    }
}
