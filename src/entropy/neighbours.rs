//! Exact k-nearest-neighbour distances of every point of a cloud among the others
//! (the radii r_ik of the Kozachenko–Leonenko estimate, [`super::knn`]). Up to
//! [`SCAN_MAX`] points [`nearest_sq_distances_of`] hands the search to the screened
//! scans of [`super::scan`], which are faster there; beyond, and on CPUs without
//! AVX2, FMA or POPCNT, it is the k-d tree of this module, with the same bits.
//!
//! The cloud is cut into leaves by a k-d tree (each split at the median of the
//! coordinate of widest extent, down to [`leaf_size`] points; within a leaf the same
//! splits, continued, order the points so that every four consecutive ones are close
//! together). A leaf keeps the bounding box of its points and stores them coordinate
//! by coordinate (structure of arrays, padded to a multiple of four with points at
//! infinity).
//!
//! The queries are answered leaf by leaf, four at a time, one per lane of an AVX2
//! vector: each target point's distance to the four queries is one vector, and each
//! lane keeps its k smallest squared distances sorted by a pass of min/max pairs (no
//! heap, no allocation per query), made only when the point lies below some lane's k-th
//! distance (else it changes no lane's k smallest). A query leaf first searches itself,
//! then the other leaves in ascending order of their boxes' distance to its own box,
//! stopping at the first whose box lies no closer than every query's k-th distance;
//! four queries skip a leaf whose box lies no closer than each one's own k-th distance.
//! Without AVX2 the same search runs one query at a time. When only some of the points
//! are queries, each subtree holding at most a leaf's count of them gives one query
//! leaf (its queries, in the same splits continued), searched in the tree of all the
//! points, every leaf a candidate, each query skipping the point of its own index in
//! the leaves of its subtree (no other leaf holds it). The leaves of that tree are not
//! put in lane order: their points are only scanned, one at a time, and the k smallest
//! distances do not depend on the order of the scan.
//!
//! Every squared distance is summed in coordinate order in f64, ((x_0 - y_0)^2 +
//! (x_1 - y_1)^2) + ..., with no fused multiply-add, in the vector lanes and the
//! scalar search alike; a box's distance is summed by the same operations, which are
//! monotone in their arguments, so it is never above the distance of a point inside
//! it, and a leaf is skipped only when it holds no point strictly closer than the
//! k-th. The result is the k smallest distances exactly: the same bits on every CPU,
//! whatever the order of the search and the thread count (each query leaf is
//! independent).

use rayon::prelude::*;

use super::knn::MAX_K;

/// Queries per vector (f64 lanes of AVX2); leaves are padded to a multiple of it.
const LANES: usize = 4;

/// Most points per leaf for a cloud of n points. Measured (6-D Gaussian clouds, k = 5,
/// one core, CPU time): 32 is the fastest of 16, 32, 64 and 128 at 4000 points, 64 at
/// 16384; at 500 they are within 5% of each other.
pub fn leaf_size(n: usize) -> usize {
    if n <= 8192 {
        32
    } else {
        64
    }
}

/// The leaves of one cloud.
struct Leaves<const D: usize> {
    lo: Vec<[f64; D]>,
    hi: Vec<[f64; D]>,
    /// First slot, slots (a multiple of LANES) and points (padding excluded) of each
    /// leaf.
    start: Vec<u32>,
    slots: Vec<u32>,
    len: Vec<u32>,
    /// coords[d][slot]: coordinate d of the point in that slot (infinite for padding).
    coords: [Vec<f64>; D],
    /// The cloud index of each slot (u32::MAX for padding), and the same as f64 for
    /// the vector lanes.
    index: Vec<u32>,
    findex: Vec<f64>,
    /// For each query leaf of a tree apart, the range of the target tree's leaves that
    /// holds its queries (the only ones where a query must skip itself).
    home: Vec<[u32; 2]>,
    leaf: usize,
}

/// Which scanned point a query must skip as itself.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Skip {
    /// None: the target leaf holds no query (another leaf of the same tree).
    Nothing,
    /// The point in the query's own slot (the query's own leaf of the same tree).
    Slot,
    /// The point of the query's cloud index (a target tree apart from the queries').
    Index,
}

/// The bounding box of the points of indices `ids`.
fn bounding_box<const D: usize>(points: &[[f64; D]], ids: &[u32]) -> ([f64; D], [f64; D]) {
    let mut lo = [f64::INFINITY; D];
    let mut hi = [f64::NEG_INFINITY; D];
    for &i in ids {
        let p = &points[i as usize];
        for d in 0..D {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    (lo, hi)
}

/// A tree's construction: the cloud and the order of its points, reordered run by
/// run.
struct Build<'a, const D: usize> {
    points: &'a [[f64; D]],
    ids: Vec<u32>,
    /// Whether the leaves are put in lane order (only query leaves need it).
    lanes: bool,
}

impl<const D: usize> Build<'_, D> {
    /// Reorders the run `s..e` so that its first `mid` points are those of the
    /// smaller values of its widest coordinate (split at the median).
    fn split(&mut self, s: usize, e: usize, mid: usize) {
        let points = self.points;
        let ids = &mut self.ids[s..e];
        let (lo, hi) = bounding_box(points, ids);
        let dim = (0..D)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        ids.select_nth_unstable_by(mid, |&a, &b| {
            points[a as usize][dim].total_cmp(&points[b as usize][dim])
        });
    }

    /// Orders the run `s..e` (one leaf) by median splits into runs of LANES close
    /// points.
    fn lane_order(&mut self, s: usize, e: usize) {
        let n = e - s;
        if n <= LANES {
            return;
        }
        let mid = (n / 2).div_ceil(LANES) * LANES;
        if mid >= n {
            return;
        }
        self.split(s, e, mid);
        self.lane_order(s, s + mid);
        self.lane_order(s + mid, e);
    }
}

/// Per query-leaf working arrays, reused from leaf to leaf.
#[derive(Default)]
struct Scratch {
    /// Candidate leaves with their boxes' squared distance to the query leaf's.
    order: Vec<(f64, u32)>,
    /// Each query slot's current k-th squared distance.
    worst: Vec<f64>,
    /// The k smallest squared distances of each query slot: [group][j][lane].
    best: Vec<f64>,
}

impl<const D: usize> Leaves<D> {
    fn empty(cap: usize, leaf: usize) -> Self {
        Leaves {
            lo: Vec::new(),
            hi: Vec::new(),
            start: Vec::new(),
            slots: Vec::new(),
            len: Vec::new(),
            coords: std::array::from_fn(|_| Vec::with_capacity(cap)),
            index: Vec::with_capacity(cap),
            findex: Vec::with_capacity(cap),
            home: Vec::new(),
            leaf: leaf.max(LANES),
        }
    }

    /// The tree of all `points` and, when only the first `queries` of them are
    /// queries, their leaves: each the queries of a subtree of the tree with at most
    /// a leaf's count of them, in the same splits continued.
    fn new(points: &[[f64; D]], leaf: usize, queries: usize) -> (Self, Option<Self>) {
        let n = points.len();
        let mut t = Leaves::empty(n + n / 4 + LANES, leaf);
        let apart = queries < n;
        let mut b = Build {
            points,
            ids: (0..n as u32).collect(),
            lanes: !apart,
        };
        let mut marks = Vec::new();
        t.build(&mut b, 0, n, apart.then_some(queries as u32), &mut marks);
        if !apart {
            return (t, None);
        }
        marks.push(t.leaves() as u32);
        let mut q = Leaves::empty(queries + queries / 4 + LANES * marks.len(), leaf);
        let mut qb = Build {
            points,
            ids: Vec::with_capacity(q.leaf.max(queries)),
            lanes: true,
        };
        for w in marks.windows(2) {
            let s0 = t.start[w[0] as usize] as usize;
            let s1 = t
                .start
                .get(w[1] as usize)
                .map_or(t.index.len(), |&s| s as usize);
            qb.ids.clear();
            qb.ids
                .extend(t.index[s0..s1].iter().filter(|&&i| (i as usize) < queries));
            let len = qb.ids.len();
            if len > 0 {
                q.push_leaf(&mut qb, 0, len);
                q.home.push([w[0], w[1]]);
            }
        }
        (t, Some(q))
    }

    /// Cuts the run `s..e` of `b` into leaves. With `queries` (the queries are the
    /// points of index below it), the first leaf of each subtree holding at most a
    /// leaf's count of queries is recorded in `marks` (None below such a subtree).
    fn build(
        &mut self,
        b: &mut Build<'_, D>,
        s: usize,
        e: usize,
        mut queries: Option<u32>,
        marks: &mut Vec<u32>,
    ) {
        if let Some(q) = queries {
            if b.ids[s..e].iter().filter(|&&i| i < q).count() <= self.leaf {
                marks.push(self.leaves() as u32);
                queries = None;
            }
        }
        if e - s > self.leaf {
            let mid = (e - s) / 2;
            b.split(s, e, mid);
            self.build(b, s, s + mid, queries, marks);
            self.build(b, s + mid, e, queries, marks);
            return;
        }
        self.push_leaf(b, s, e);
    }

    /// The run `s..e` of `b` as one leaf, in lane order.
    fn push_leaf(&mut self, b: &mut Build<'_, D>, s: usize, e: usize) {
        if b.lanes {
            b.lane_order(s, e);
        }
        let ids = &b.ids[s..e];
        let (lo, hi) = bounding_box(b.points, ids);
        let start = self.index.len() as u32;
        let slots = ids.len().div_ceil(LANES) * LANES;
        for slot in 0..slots {
            let i = ids.get(slot).copied();
            self.index.push(i.unwrap_or(u32::MAX));
            self.findex.push(f64::from(i.unwrap_or(u32::MAX)));
            for (d, col) in self.coords.iter_mut().enumerate() {
                col.push(i.map_or(f64::INFINITY, |i| b.points[i as usize][d]));
            }
        }
        self.lo.push(lo);
        self.hi.push(hi);
        self.start.push(start);
        self.slots.push(slots as u32);
        self.len.push(ids.len() as u32);
    }

    /// The k smallest squared distances, among this tree's points, of every point
    /// of leaf `a` of the query tree `q` (`out`: one row per slot of that leaf). `q`
    /// is this tree itself unless `apart` (then a query is found by its cloud index).
    #[allow(clippy::too_many_arguments)]
    fn leaf_search(
        &self,
        q: &Leaves<D>,
        a: usize,
        apart: bool,
        k: usize,
        avx2: bool,
        sc: &mut Scratch,
        out: &mut [[f64; MAX_K]],
    ) {
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            macro_rules! lanes {
                ($($k:literal)*) => {
                    match k {
                        // SAFETY: `avx2` is true only when the CPU has AVX2.
                        $($k => return unsafe { self.leaf_lanes::<$k>(q, a, apart, sc, out) },)*
                        _ => {}
                    }
                };
            }
            lanes!(1 2 3 4 5 6 7 8 9 10);
        }
        let _ = avx2;
        self.leaf_scalar(q, a, apart, k, sc, out);
    }

    fn leaves(&self) -> usize {
        self.start.len()
    }

    /// Squared distance between the box of leaf `a` of `q` and that of this tree's
    /// leaf `b` (0 if they overlap): never above [`Self::point_box`] of a point of
    /// `a` to `b`, by the monotonicity of rounding.
    fn box_box(&self, q: &Leaves<D>, a: usize, b: usize) -> f64 {
        let mut s = 0.0;
        for d in 0..D {
            let e = (self.lo[b][d] - q.hi[a][d])
                .max(q.lo[a][d] - self.hi[b][d])
                .max(0.0);
            s += e * e;
        }
        s
    }

    /// Squared distance from slot `qs` of `q` to leaf `b`'s box (0 inside).
    fn point_box(&self, q: &Leaves<D>, qs: usize, b: usize) -> f64 {
        let mut s = 0.0;
        for d in 0..D {
            let x = q.coords[d][qs];
            let e = (self.lo[b][d] - x).max(x - self.hi[b][d]).max(0.0);
            s += e * e;
        }
        s
    }

    /// This tree's leaves whose box lies closer to that of leaf `a` of `q` than
    /// `bound` (but leaf `a` itself unless `apart`), nearest first, into `order`.
    fn candidates(
        &self,
        q: &Leaves<D>,
        a: usize,
        apart: bool,
        bound: f64,
        order: &mut Vec<(f64, u32)>,
    ) {
        order.clear();
        for b in 0..self.leaves() {
            if apart || b != a {
                let d = self.box_box(q, a, b);
                if d < bound {
                    order.push((d, b as u32));
                }
            }
        }
        order.sort_unstable_by(|x, y| x.0.total_cmp(&y.0));
    }

    /// As [`Self::leaf_search`], one query at a time.
    fn leaf_scalar(
        &self,
        q: &Leaves<D>,
        a: usize,
        apart: bool,
        k: usize,
        sc: &mut Scratch,
        out: &mut [[f64; MAX_K]],
    ) {
        let s = q.start[a] as usize;
        let n = q.len[a] as usize;
        let scan = |qs: usize, b: usize, best: &mut [f64; MAX_K]| {
            let t0 = self.start[b] as usize;
            for t in t0..t0 + self.len[b] as usize {
                let itself = if apart {
                    self.index[t] == q.index[qs]
                } else {
                    t == qs
                };
                if itself {
                    continue;
                }
                let mut dist = 0.0;
                for (d, col) in self.coords.iter().enumerate() {
                    let e = col[t] - q.coords[d][qs];
                    dist = if d == 0 { e * e } else { dist + e * e };
                }
                if dist < best[k - 1] {
                    insert(best, k, dist);
                }
            }
        };
        for (i, best) in out.iter_mut().enumerate().take(n) {
            *best = [f64::INFINITY; MAX_K];
            if !apart {
                scan(s + i, a, best);
            }
        }
        let bound = out[..n].iter().map(|b| b[k - 1]).fold(0.0, f64::max);
        self.candidates(q, a, apart, bound, &mut sc.order);
        for (i, best) in out.iter_mut().enumerate().take(n) {
            for &(d, b) in &sc.order {
                if d >= best[k - 1] {
                    break;
                }
                if self.point_box(q, s + i, b as usize) < best[k - 1] {
                    scan(s + i, b as usize, best);
                }
            }
        }
    }

    /// As [`Self::leaf_scalar`], four queries at a time in AVX2 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn leaf_lanes<const K: usize>(
        &self,
        q: &Leaves<D>,
        a: usize,
        apart: bool,
        sc: &mut Scratch,
        out: &mut [[f64; MAX_K]],
    ) {
        use std::arch::x86_64::*;
        let s = q.start[a] as usize;
        let n = q.len[a] as usize;
        let slots = q.slots[a] as usize;
        let groups = slots / LANES;
        sc.best.clear();
        sc.best.resize(groups * K * LANES, f64::INFINITY);
        sc.worst.clear();
        sc.worst.resize(slots, f64::INFINITY);
        if !apart {
            for g in 0..groups {
                // SAFETY: the CPU has AVX2 (this function's contract).
                unsafe { self.group_scan::<K>(q, s + LANES * g, a, Skip::Slot, g, sc) };
            }
        }
        let real_max = |w: &[f64]| w[..n].iter().copied().fold(0.0, f64::max);
        let mut bound = real_max(&sc.worst);
        let mut order = std::mem::take(&mut sc.order);
        self.candidates(q, a, apart, bound, &mut order);
        let home = q.home.get(a).map_or(0..0, |h| h[0] as usize..h[1] as usize);
        for &(d, b) in &order {
            if d >= bound {
                break;
            }
            let b = b as usize;
            let skip = if apart && home.contains(&b) {
                Skip::Index
            } else {
                Skip::Nothing
            };
            let lo: [__m256d; D] = std::array::from_fn(|d| _mm256_set1_pd(self.lo[b][d]));
            let hi: [__m256d; D] = std::array::from_fn(|d| _mm256_set1_pd(self.hi[b][d]));
            for g in 0..groups {
                let qs = s + LANES * g;
                // The four queries' distances to b's box, as `point_box`.
                let mut bd = _mm256_setzero_pd();
                for (dim, col) in q.coords.iter().enumerate() {
                    // SAFETY: qs + LANES <= s + slots <= the column's length.
                    let x = unsafe { _mm256_loadu_pd(col.as_ptr().add(qs)) };
                    let e = _mm256_max_pd(
                        _mm256_max_pd(_mm256_sub_pd(lo[dim], x), _mm256_sub_pd(x, hi[dim])),
                        _mm256_setzero_pd(),
                    );
                    bd = _mm256_add_pd(bd, _mm256_mul_pd(e, e));
                }
                // SAFETY: LANES * g + LANES <= slots = worst.len().
                let w = unsafe { _mm256_loadu_pd(sc.worst.as_ptr().add(LANES * g)) };
                if _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(bd, w)) != 0 {
                    // SAFETY: as above.
                    unsafe { self.group_scan::<K>(q, qs, b, skip, g, sc) };
                }
            }
            bound = real_max(&sc.worst);
        }
        sc.order = order;
        for (slot, row) in out.iter_mut().enumerate().take(n) {
            let (g, lane) = (slot / LANES, slot % LANES);
            for (j, v) in row.iter_mut().enumerate().take(K) {
                *v = sc.best[(g * K + j) * LANES + lane];
            }
        }
    }

    /// Query slots `qs..qs + LANES` of `q` (group `g` of their leaf) against the
    /// points of this tree's leaf `b`, each query skipping itself as `skip` says.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn group_scan<const K: usize>(
        &self,
        q: &Leaves<D>,
        qs: usize,
        b: usize,
        skip: Skip,
        g: usize,
        sc: &mut Scratch,
    ) {
        use std::arch::x86_64::*;
        // SAFETY (all loads and stores): qs + LANES is within the columns (leaves are
        // padded to multiples of LANES), t is a slot of leaf b, and group g's K
        // vectors lie within `best` (sized groups * K * LANES).
        let qv: [__m256d; D] =
            std::array::from_fn(|d| unsafe { _mm256_loadu_pd(q.coords[d].as_ptr().add(qs)) });
        let qi = unsafe { _mm256_loadu_pd(q.findex.as_ptr().add(qs)) };
        let row = unsafe { sc.best.as_mut_ptr().add(g * K * LANES) };
        let mut best: [__m256d; K] =
            std::array::from_fn(|j| unsafe { _mm256_loadu_pd(row.add(j * LANES)) });
        let inf = _mm256_set1_pd(f64::INFINITY);
        let t0 = self.start[b] as usize;
        for t in t0..t0 + self.len[b] as usize {
            let mut acc = _mm256_setzero_pd();
            for (d, col) in self.coords.iter().enumerate() {
                let p = unsafe { _mm256_broadcast_sd(&*col.as_ptr().add(t)) };
                let e = _mm256_sub_pd(p, qv[d]);
                let sq = _mm256_mul_pd(e, e);
                acc = if d == 0 { sq } else { _mm256_add_pd(acc, sq) };
            }
            match skip {
                Skip::Slot if t.wrapping_sub(qs) < LANES => {
                    acc = _mm256_blendv_pd(acc, inf, SELF[t - qs]);
                }
                Skip::Index => {
                    let ti = unsafe { _mm256_broadcast_sd(&*self.findex.as_ptr().add(t)) };
                    acc = _mm256_blendv_pd(acc, inf, _mm256_cmp_pd::<_CMP_EQ_OQ>(ti, qi));
                }
                _ => {}
            }
            // Nothing to insert unless some lane is below its k-th distance.
            if _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(acc, best[K - 1])) == 0 {
                continue;
            }
            let mut carry = acc;
            for bj in best.iter_mut() {
                let lo = _mm256_min_pd(*bj, carry);
                carry = _mm256_max_pd(*bj, carry);
                *bj = lo;
            }
        }
        for (j, v) in best.iter().enumerate() {
            unsafe { _mm256_storeu_pd(row.add(j * LANES), *v) };
        }
        unsafe { _mm256_storeu_pd(sc.worst.as_mut_ptr().add(LANES * g), best[K - 1]) };
    }
}

/// Inserts `dist` into the ascending first k entries of `best`, dropping the largest
/// (`dist` itself when it is no smaller than the k-th): min/max pairs, no branch.
#[inline]
fn insert(best: &mut [f64; MAX_K], k: usize, dist: f64) {
    let mut carry = dist;
    for b in best.iter_mut().take(k) {
        let lo = b.min(carry);
        carry = b.max(carry);
        *b = lo;
    }
}

/// SELF[l]: the mask of lane l alone.
#[cfg(target_arch = "x86_64")]
static SELF: [std::arch::x86_64::__m256d; LANES] = {
    let mut t = [[0i64; LANES]; LANES];
    let mut l = 0;
    while l < LANES {
        t[l][l] = -1;
        l += 1;
    }
    // SAFETY: [i64; 4] and __m256d have the same size, and any bits are valid.
    unsafe { std::mem::transmute::<[[i64; LANES]; LANES], [std::arch::x86_64::__m256d; LANES]>(t) }
};

#[cfg(target_arch = "x86_64")]
fn avx2_available() -> bool {
    std::arch::is_x86_feature_detected!("avx2")
}

#[cfg(not(target_arch = "x86_64"))]
fn avx2_available() -> bool {
    false
}

/// For every point, its `k` (1..=MAX_K) smallest squared distances to the other
/// points, ascending (entries past k are 0). A duplicated point has a zero first
/// distance. `points` must be finite and more than k.
pub fn nearest_sq_distances<const D: usize>(points: &[[f64; D]], k: usize) -> Vec<[f64; MAX_K]> {
    nearest_sq_distances_of(points, points.len(), k)
}

/// Fewest points for which the pruned scan of [`super::scan`] is used instead of the
/// plain one, and most points for which either is used instead of the tree.
/// Measured (6-D Gaussian clouds, k = 5, the first quarter the queries, one thread,
/// the best of three): the pruned scan takes 1.76 times the plain scan's time at 500
/// points, 1.06 at 2000, 0.88 at 4000, 0.45 at 16384 and 0.16 at 131072, and 0.53,
/// 0.47 and 0.59 of the tree's at 4000, 16384 and 131072; the plain scan takes 0.5
/// of the tree's time at 500 points.
pub const PRUNED_MIN: usize = 3000;
/// See [`PRUNED_MIN`]: beyond, the tree (not measured there).
pub const SCAN_MAX: usize = 131_072;

/// As [`nearest_sq_distances`] for the first `queries` points only (one row each),
/// still among all the other points: by the screened scan (plain below
/// [`PRUNED_MIN`] points, pruned by cells from there up to [`SCAN_MAX`]) when the
/// CPU has AVX2, FMA and POPCNT, else by the tree; the same bits either way.
pub fn nearest_sq_distances_of<const D: usize>(
    points: &[[f64; D]],
    queries: usize,
    k: usize,
) -> Vec<[f64; MAX_K]> {
    let n = points.len();
    let scanned = if n < PRUNED_MIN {
        super::scan::nearest_sq_distances_of(points, queries, k)
    } else if n <= SCAN_MAX {
        super::scan::pruned_nearest_sq_distances_of(points, queries, k)
    } else {
        None
    };
    scanned.unwrap_or_else(|| tree_nearest_sq_distances_of(points, queries, k))
}

/// As [`nearest_sq_distances_of`], always by the tree (AVX2 lanes when the CPU has
/// them).
pub fn tree_nearest_sq_distances_of<const D: usize>(
    points: &[[f64; D]],
    queries: usize,
    k: usize,
) -> Vec<[f64; MAX_K]> {
    nearest_of_with_leaf(points, queries, k, true, leaf_size(points.len()))
}

/// The tree's search of every point, choosing the AVX2 lanes (when the CPU has them)
/// or the scalar search: the same bits either way.
pub fn nearest_sq_distances_with<const D: usize>(
    points: &[[f64; D]],
    k: usize,
    avx2: bool,
) -> Vec<[f64; MAX_K]> {
    nearest_with_leaf(points, k, avx2, leaf_size(points.len()))
}

fn nearest_with_leaf<const D: usize>(
    points: &[[f64; D]],
    k: usize,
    avx2: bool,
    leaf: usize,
) -> Vec<[f64; MAX_K]> {
    nearest_of_with_leaf(points, points.len(), k, avx2, leaf)
}

/// The search of the first `queries` points: in the tree of all the points, its
/// leaves the query leaves, when they are all queries; else the queries cut into
/// leaves of their own and each found in the tree of all by its index.
fn nearest_of_with_leaf<const D: usize>(
    points: &[[f64; D]],
    queries: usize,
    k: usize,
    avx2: bool,
    leaf: usize,
) -> Vec<[f64; MAX_K]> {
    let k = k.clamp(1, MAX_K);
    let avx2 = avx2 && avx2_available();
    let queries = queries.min(points.len());
    let (lv, qv) = Leaves::new(points, leaf, queries);
    let apart = qv.is_some();
    let q = qv.as_ref().unwrap_or(&lv);
    let mut rows = vec![[0.0; MAX_K]; q.index.len()];
    let mut parts: Vec<(usize, &mut [[f64; MAX_K]])> = Vec::with_capacity(q.leaves());
    let mut rest = rows.as_mut_slice();
    for a in 0..q.leaves() {
        let (head, tail) = rest.split_at_mut(q.slots[a] as usize);
        parts.push((a, head));
        rest = tail;
    }
    parts
        .into_par_iter()
        .for_each_init(Scratch::default, |sc, (a, out)| {
            lv.leaf_search(q, a, apart, k, avx2, sc, out)
        });
    let mut out = vec![[0.0; MAX_K]; queries];
    for (&i, row) in q.index.iter().zip(&rows) {
        if let Some(o) = out.get_mut(i as usize) {
            o[..k].copy_from_slice(&row[..k]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    use rand::{RngExt, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;
    use std::num::NonZeroUsize;

    /// The k smallest squared distances by kiddo's k-d tree (an independent exact
    /// search: the point itself comes first, at distance 0).
    fn by_kiddo(points: &[[f64; 6]], k: usize) -> Vec<[f64; MAX_K]> {
        let tree: ImmutableKdTree<f64, 6> = ImmutableKdTree::new_from_slice(points).unwrap();
        points
            .iter()
            .map(|p| {
                let nn = tree
                    .query(p)
                    .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::new(k + 1).unwrap())
                    .without_items()
                    .execute();
                let mut row = [0.0; MAX_K];
                for j in 0..k {
                    row[j] = nn[j + 1].distance;
                }
                row
            })
            .collect()
    }

    fn cloud(seed: u64, n: usize) -> Vec<[f64; 6]> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                // Skewed and heavy-tailed: a Gaussian would not test the far leaves.
                let u: f64 = rng.random();
                let s = 1.0 / (1e-3 + u).sqrt();
                std::array::from_fn(|d| {
                    let v: f64 = rng.random::<f64>() - 0.5;
                    v * s * (1.0 + d as f64)
                })
            })
            .collect()
    }

    #[test]
    fn the_distances_are_kiddos_to_the_bit_in_lanes_and_scalar() {
        // Sizes below, at and beyond one leaf, not multiples of the four lanes; the
        // larger leaves from 8193 points on; every k (each has its own vector code).
        for (seed, n, k) in [
            (1, 9, 1),
            (2, 33, 5),
            (3, 500, 5),
            (4, 4000, 6),
            (5, 1500, 10),
            (6, 8195, 5),
        ] {
            let c = cloud(seed, n);
            let want = by_kiddo(&c, k);
            assert_eq!(nearest_sq_distances_with(&c, k, true), want, "n {n} k {k}");
            assert_eq!(nearest_sq_distances_with(&c, k, false), want, "n {n} k {k}");
            // The first points only, each found in the tree of all by its index.
            for q in [1, n / 4, n - 1] {
                let leaf = leaf_size(n);
                for avx2 in [true, false] {
                    assert_eq!(
                        nearest_of_with_leaf(&c, q, k, avx2, leaf),
                        want[..q],
                        "n {n} k {k} queries {q}"
                    );
                }
            }
        }
        assert_eq!(nearest_sq_distances_of(&cloud(9, 700), 175, 5).len(), 175);
        let c = cloud(7, 301);
        for k in 1..=MAX_K {
            let want = by_kiddo(&c, k);
            for leaf in [4, 13, 32, 400] {
                assert_eq!(
                    nearest_with_leaf(&c, k, true, leaf),
                    want,
                    "k {k} leaf {leaf}"
                );
                assert_eq!(
                    nearest_of_with_leaf(&c, 75, k, true, leaf),
                    want[..75],
                    "k {k} leaf {leaf}"
                );
            }
            assert_eq!(nearest_with_leaf(&c, k, false, 13), want, "k {k}");
        }
    }

    /// The plain and the pruned screened scan, which must agree (the scalar tree on a
    /// CPU that cannot run them).
    fn by_scan(points: &[[f64; 6]], queries: usize, k: usize) -> Vec<[f64; MAX_K]> {
        if !super::super::scan::available() {
            return nearest_of_with_leaf(points, queries, k, false, 13);
        }
        let plain = super::super::scan::nearest_sq_distances_of(points, queries, k)
            .expect("finite clouds of moderate norm are scanned");
        let pruned = super::super::scan::pruned_nearest_sq_distances_of(points, queries, k)
            .expect("finite clouds of moderate norm are scanned");
        assert!(plain == pruned, "plain and pruned scans differ (k {k})");
        plain
    }

    #[test]
    fn the_screened_scan_gives_kiddos_bits() {
        // Heavy-tailed clouds (coordinates up to about 100, so the f32 screen's
        // allowance is large for some points and tiny for others), every k, query
        // subsets, sizes not multiples of the eight lanes or the segments.
        for (seed, n, k) in [
            (11, 9, 1),
            (12, 33, 5),
            (13, 500, 5),
            (14, 4001, 7),
            (15, 1500, 10),
        ] {
            let c = cloud(seed, n);
            let want = by_kiddo(&c, k);
            for q in [1, n / 4, n] {
                assert_eq!(by_scan(&c, q, k), want[..q], "n {n} k {k} queries {q}");
            }
        }
        let c = cloud(16, 301);
        for k in 1..=MAX_K {
            assert_eq!(by_scan(&c, 301, k), by_kiddo(&c, k), "k {k}");
        }
        // Clouds of many cells for the pruned scan, below and above its threshold
        // in `nearest_sq_distances_of`: every k, and a short last cell.
        let c = cloud(20, 9001);
        for k in [1, 5, 10] {
            let want = by_kiddo(&c, k);
            assert_eq!(by_scan(&c, 2250, k), want[..2250], "k {k}");
            assert_eq!(nearest_sq_distances_of(&c, 2250, k), want[..2250], "k {k}");
        }
        // Whitened Gaussian-like points with near ties: each point has a twin moved
        // by one f32 ulp-sized step, far below the screen's resolution, so the screen
        // alone cannot order them and the exact pass must.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(17);
        let mut c: Vec<[f64; 6]> = (0..2000)
            .map(|_| std::array::from_fn(|_| rng.random::<f64>() * 4.0 - 2.0))
            .collect();
        for i in 0..500 {
            let mut p = c[i];
            p[i % 6] += 1e-7 * (1.0 + (i % 3) as f64);
            c.push(p);
        }
        assert_eq!(by_scan(&c, 800, 5), by_kiddo(&c, 5)[..800]);
        // Far from the origin: a large common offset makes the expanded form's
        // cancellation large, which the allowance must cover.
        let far: Vec<[f64; 6]> = cloud(18, 700)
            .iter()
            .map(|p| std::array::from_fn(|d| p[d] + 1e4 * (d as f64 - 2.5)))
            .collect();
        assert_eq!(by_scan(&far, 700, 5), by_kiddo(&far, 5));
        // Beyond the screen's range of norms the scan declines and the tree answers.
        let huge: Vec<[f64; 6]> = cloud(19, 50)
            .iter()
            .map(|p| std::array::from_fn(|d| p[d] * 1e14))
            .collect();
        assert!(super::super::scan::nearest_sq_distances_of(&huge, 50, 3).is_none());
        assert!(super::super::scan::pruned_nearest_sq_distances_of(&huge, 50, 3).is_none());
        assert_eq!(nearest_sq_distances(&huge, 3), by_kiddo(&huge, 3));
    }

    #[test]
    fn duplicates_and_ties_are_kept() {
        // Points on an integer lattice: many equal distances; one point repeated
        // three times has two neighbours at distance 0.
        let mut c: Vec<[f64; 6]> = (0..200)
            .map(|i| std::array::from_fn(|d| ((i * (d + 3) + i / 13 * d) % 9) as f64))
            .collect();
        c.push(c[10]);
        c.push(c[10]);
        let got = nearest_sq_distances(&c, 4);
        assert_eq!(got, by_kiddo(&c, 4));
        // A query duplicated among the other points, in a tree apart from the queries.
        assert_eq!(nearest_sq_distances_of(&c, 50, 4), got[..50]);
        if super::super::scan::available() {
            // The pruned scan on a lattice of many cells: boxes touching the query
            // (distance 0) and ties across cells.
            let lattice: Vec<[f64; 6]> = (0..5000)
                .map(|i| std::array::from_fn(|d| ((i * (d + 3) + i / 13 * d) % 11) as f64))
                .collect();
            assert_eq!(
                super::super::scan::pruned_nearest_sq_distances_of(&lattice, 1250, 4),
                Some(by_kiddo(&lattice, 4)[..1250].to_vec())
            );
            assert_eq!(
                super::super::scan::pruned_nearest_sq_distances_of(&c, 50, 4),
                Some(got[..50].to_vec())
            );
        }
        assert_eq!(nearest_sq_distances_with(&c, 4, false), got);
        assert_eq!((got[10][0], got[10][1]), (0.0, 0.0));
    }

    #[test]
    fn the_result_is_the_same_whatever_the_thread_count() {
        let c = cloud(8, 3000);
        let run = |t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
                .install(|| {
                    (
                        nearest_sq_distances(&c, 5),
                        nearest_sq_distances_of(&c, 750, 5),
                        nearest_sq_distances_with(&c, 5, true),
                        super::super::scan::pruned_nearest_sq_distances_of(&c, 750, 5),
                    )
                })
        };
        assert_eq!(run(1), run(3));
    }
}
