//! Exact k-nearest-neighbour distances of the first points of a cloud among all its
//! points by a screened linear scan (the radii r_ik of the Kozachenko–Leonenko
//! estimate, [`super::knn`]), for the cloud sizes where it beats the k-d tree of
//! [`super::neighbours`].
//!
//! Why a scan: in six dimensions the k-NN ball of a few thousand whitened points has
//! a radius of about one standard deviation, so a k-d tree's query still measures
//! nearly half of the cloud, and building the tree costs as much again. The scan
//! measures every point, but cheaply: a screen in f32, eight points per AVX2 vector,
//! of the squared distance in its expanded form
//!
//!   |x - y|^2 = |x|^2 + (|y|^2 - 2 x . y),
//!
//! six fused multiply-adds per eight points, with |x|^2 moved into the threshold. A
//! point passes the screen when that value is within a proven allowance of the
//! query's current bound on its k-th distance; only then is its distance measured
//! exactly, in f64, summed in coordinate order with no fused multiply-add (the same
//! bits as the tree and as kiddo's), and kept among the query's k smallest.
//!
//! The allowance: rounding x and y to f32 moves |x - y|^2 by at most
//! 4.02 u (|x|^2 + |y|^2); the rounded |y|^2 adds u |y|^2 and each of the chain's D
//! fused multiply-adds at most u times its result, itself at most |x|^2 + 2 |y|^2
//! (u = 2^-24). The screen allows (8 D + 16) u (|x|^2 + max |y|^2), more than twice
//! their sum (4.02 + 1 + 2 D), and rounds its thresholds up; a test checks the error
//! over adversarial pairs against half of it.
//!
//! The first bound comes from a seed: the first 512 points are screened once, each
//! lane keeping its two smallest values (sixteen distinct points, at most one the
//! query itself), so k other points have a screen value no larger than the
//! (k + 1)-th of the sixteen, m, and an exact distance no larger than m + |x|^2 plus
//! the allowance; every point closer than that has a screen value below m plus twice
//! the allowance. Then the whole cloud is screened, 512 points at a time (14 KB, which
//! stay in the L1 cache while all the queries of a task screen them), each query
//! writing one mask byte per eight points (no branch), then measuring the points its
//! masks name and lowering its bound to its k-th distance so far. So no point strictly
//! closer than the k-th is ever screened out, and the result is the k smallest
//! distances exactly, whatever the order of the scan and the thread count. On
//! Gaussian clouds a query measures about 5 points at 500, 18 at 4000, 26 at 16384.
//!
//! From a few thousand points on, the pruned scan screens only the part of the cloud
//! that can hold a query's neighbours. The cloud is cut into cells of 128 to 256
//! points by k-d splits (at the median of the coordinates in turn, at a multiple of
//! eight points, so that a cell is whole blocks), each with its bounding box. A query
//! screens its own cell first, with the seed taken from that cell, which gives it k
//! neighbours and a k-th distance; then, nearest first (in three groups by the
//! distance from the query to the box), every cell whose box is no farther than the
//! current k-th distance, screened and measured as above, the k-th distance falling
//! as it goes. A box is skipped only when its distance exceeds the k-th by a relative
//! 1e-12, far beyond the rounding of either, so no point that could be among the k
//! nearest is left out, and the result is the same bits as the plain scan's. The
//! queries are taken in cell order, so that a task's queries find the same cells in
//! the cache. In six dimensions the k-NN ball is wide (about one standard deviation of
//! the whitened cloud), and the cells must be large for the screen to stay efficient:
//! on Gaussian clouds a query screens 42 % of the cloud at 4000 points, 16 % at
//! 16384 and 3 % at 131072.

use rayon::prelude::*;

use super::knn::MAX_K;

/// Points per screening vector (f32 lanes of AVX2).
const LANES: usize = 8;

/// Queries per parallel task.
const CHUNK: usize = 32;

/// The screen's error allowance for D coordinates, in units of 2^-24 times
/// |x|^2 + max |y|^2.
const fn slack(d: usize) -> f64 {
    (8 * d + 16) as f64
}

/// Largest squared norm of a point the f32 screen accepts (far below f32's range, so
/// that no product or sum overflows); beyond it the caller's other search applies.
const MAX_NORM2: f64 = 1e30;

/// Whether the screened scan can run here (x86-64 with AVX2, FMA and POPCNT).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && std::arch::is_x86_feature_detected!("popcnt")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The cloud laid out for the screen: per block of eight points, their rounded |y|^2
/// then -2 y_d for each coordinate (f32), padded with points at infinity.
struct Screen {
    data: Vec<f32>,
    /// Blocks holding points (the data holds one cell's worth of padding beyond,
    /// for the pruned scan's fixed-length screens).
    blocks: usize,
    /// max |y|^2 over the points (f64).
    max_norm2: f64,
}

impl Screen {
    fn new<const D: usize>(points: &[[f64; D]]) -> Option<Self> {
        let n = points.len();
        let blocks = n.div_ceil(LANES);
        let nb = blocks + CELL / LANES;
        let stride = (D + 1) * LANES;
        let mut data = vec![0.0f32; nb * stride];
        let mut max_norm2: f64 = 0.0;
        for (b, chunk) in data.chunks_exact_mut(stride).enumerate() {
            for l in 0..LANES {
                let j = b * LANES + l;
                let Some(p) = points.get(j) else {
                    // Padding: an infinite norm never passes a finite threshold, and
                    // an infinite threshold is only used before k points were seen.
                    chunk[l] = f32::INFINITY;
                    continue;
                };
                let mut s = 0.0f64;
                let mut s_exact = 0.0f64;
                for d in 0..D {
                    let r = p[d] as f32;
                    s += f64::from(r) * f64::from(r);
                    s_exact += p[d] * p[d];
                    chunk[(d + 1) * LANES + l] = -2.0 * r;
                }
                chunk[l] = s as f32;
                max_norm2 = max_norm2.max(s_exact.max(s));
            }
        }
        (max_norm2 <= MAX_NORM2).then_some(Screen {
            data,
            blocks,
            max_norm2,
        })
    }
}

/// The smallest f32 no smaller than `v`.
fn f32_up(v: f64) -> f32 {
    let f = v as f32;
    if f64::from(f) < v {
        f.next_up()
    } else {
        f
    }
}

// `with_k` names every k up to MAX_K.
const _: () = assert!(MAX_K == 10);

/// The clamped k (1..=MAX_K) and number of queries (at most `n`), or `None` when the
/// CPU cannot run the scans.
fn scan_args(n: usize, queries: usize, k: usize) -> Option<(usize, usize)> {
    available().then(|| (k.clamp(1, MAX_K), queries.min(n)))
}

/// `kernel::<D, K>(args)` with the run-time `k` (1..=MAX_K) as the constant K.
#[cfg(target_arch = "x86_64")]
macro_rules! with_k {
    ($k:expr, $kernel:ident::<$d:ident>($($arg:expr),* $(,)?)) => {
        match $k {
            1 => $kernel::<$d, 1>($($arg),*),
            2 => $kernel::<$d, 2>($($arg),*),
            3 => $kernel::<$d, 3>($($arg),*),
            4 => $kernel::<$d, 4>($($arg),*),
            5 => $kernel::<$d, 5>($($arg),*),
            6 => $kernel::<$d, 6>($($arg),*),
            7 => $kernel::<$d, 7>($($arg),*),
            8 => $kernel::<$d, 8>($($arg),*),
            9 => $kernel::<$d, 9>($($arg),*),
            10 => $kernel::<$d, 10>($($arg),*),
            _ => unreachable!("k is clamped to 1..=MAX_K"),
        }
    };
}

/// For each of the first `queries` points, its `k` (1..=MAX_K) smallest squared
/// distances to the other points, ascending (entries past k are 0); `None` when the
/// CPU lacks AVX2, FMA or POPCNT, or a point's squared norm exceeds 1e30 (the screen's
/// range). `points` must be finite and more than k.
pub fn nearest_sq_distances_of<const D: usize>(
    points: &[[f64; D]],
    queries: usize,
    k: usize,
) -> Option<Vec<[f64; MAX_K]>> {
    let (k, queries) = scan_args(points.len(), queries, k)?;
    // The queries are points of the cloud: the screen's check of every norm covers
    // them.
    let screen = Screen::new(points)?;
    let mut out = vec![[0.0; MAX_K]; queries];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, rows)| {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: `scan_args` checked AVX2, FMA and POPCNT.
            unsafe { with_k!(k, scan_chunk::<D>(&screen, points, c * CHUNK, rows)) };
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (c, rows);
    });
    Some(out)
}

/// Most points of a cell of the pruned scan; a cell holds at least half as many
/// (or the whole cloud).
const CELL: usize = 256;

/// The cloud cut into cells for the pruned scan by k-d splits (each at the median of
/// a coordinate, the coordinates in turn, rounded to a multiple of eight points, until
/// a cell holds at most [`CELL`]), its points in cell order, with each cell's bounding
/// box.
struct Cells<const D: usize> {
    points: Vec<[f64; D]>,
    /// The original index of each point.
    index: Vec<u32>,
    /// Cell c holds points start[c]..start[c + 1]; every start but the end is a
    /// multiple of eight, so cells are whole blocks of the screen.
    start: Vec<usize>,
    /// The boxes by coordinate: cell c spans lo[d][c]..=hi[d][c].
    lo: [Vec<f64>; D],
    hi: [Vec<f64>; D],
}

impl<const D: usize> Cells<D> {
    fn new(points: &[[f64; D]]) -> Self {
        let mut index: Vec<u32> = (0..points.len() as u32).collect();
        let mut start = vec![0];
        let mut keys = vec![(0.0, 0); points.len()];
        split(points, &mut index, &mut keys, 0, 0, &mut start);
        let ordered: Vec<[f64; D]> = index.iter().map(|&i| points[i as usize]).collect();
        let nc = start.len() - 1;
        let mut lo: [Vec<f64>; D] = std::array::from_fn(|_| vec![f64::INFINITY; nc]);
        let mut hi: [Vec<f64>; D] = std::array::from_fn(|_| vec![f64::NEG_INFINITY; nc]);
        for c in 0..nc {
            for p in &ordered[start[c]..start[c + 1]] {
                for d in 0..D {
                    lo[d][c] = lo[d][c].min(p[d]);
                    hi[d][c] = hi[d][c].max(p[d]);
                }
            }
        }
        Cells {
            points: ordered,
            index,
            start,
            lo,
            hi,
        }
    }

    /// The cell of point `p` (in cell order).
    fn cell_of(&self, p: usize) -> usize {
        self.start.partition_point(|&s| s <= p) - 1
    }

    /// The screen's blocks of cell `c`.
    fn blocks(&self, c: usize) -> (usize, usize) {
        (self.start[c] / LANES, self.start[c + 1].div_ceil(LANES))
    }
}

/// Cuts `idx` (the points from `offset` on, in cell order; `keys` a scratch of the
/// same length) into cells, the splits' coordinates cycling with `depth`, appending
/// each cell's end to `start`.
fn split<const D: usize>(
    points: &[[f64; D]],
    idx: &mut [u32],
    keys: &mut [(f64, u32)],
    offset: usize,
    depth: usize,
    start: &mut Vec<usize>,
) {
    if idx.len() <= CELL {
        start.push(offset + idx.len());
        return;
    }
    let d = depth % D;
    // More than CELL points: both halves keep at least CELL / 2. The median is
    // selected among (coordinate, index) pairs in a contiguous scratch: through
    // the indices, the selection's scattered reads took twice as long.
    let m = LANES * (idx.len() / (2 * LANES));
    for (k, &i) in keys.iter_mut().zip(idx.iter()) {
        *k = (points[i as usize][d], i);
    }
    keys.select_nth_unstable_by(m, |a, b| a.0.total_cmp(&b.0));
    for (i, k) in idx.iter_mut().zip(keys.iter()) {
        *i = k.1;
    }
    let (left, right) = idx.split_at_mut(m);
    let (kl, kr) = keys.split_at_mut(m);
    split(points, left, kl, offset, depth + 1, start);
    split(points, right, kr, offset + m, depth + 1, start);
}

/// As [`nearest_sq_distances_of`], by the pruned scan (module docs): the cloud cut
/// into cells of at most 256 points; each query screens its own cell first (its seed
/// and first neighbours), then the other cells nearest first, up to the first box
/// farther than its k-th distance so far. The same bits as the plain scan and the
/// tree.
pub fn pruned_nearest_sq_distances_of<const D: usize>(
    points: &[[f64; D]],
    queries: usize,
    k: usize,
) -> Option<Vec<[f64; MAX_K]>> {
    let (k, queries) = scan_args(points.len(), queries, k)?;
    let cells = Cells::new(points);
    // The same norms as the points': the screen's check covers the queries.
    let screen = Screen::new(&cells.points)?;
    // The queries in cell order, so that a task's queries share cells in the cache.
    let at: Vec<u32> = (0..cells.index.len() as u32)
        .filter(|&p| (cells.index[p as usize] as usize) < queries)
        .collect();
    let parts: Vec<Vec<(u32, [f64; MAX_K])>> = at
        .par_chunks(CHUNK)
        .map(|ps| {
            #[cfg(target_arch = "x86_64")]
            {
                // SAFETY: `scan_args` checked AVX2, FMA and POPCNT.
                unsafe { with_k!(k, pruned_chunk::<D>(&screen, &cells, ps)) }
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                let _ = ps;
                Vec::new()
            }
        })
        .collect();
    let mut out = vec![[0.0; MAX_K]; queries];
    for (i, row) in parts.into_iter().flatten() {
        out[i as usize] = row;
    }
    Some(out)
}

/// The rows of the queries at cell-order positions `ps`, with their original
/// indices.
///
/// # Safety
/// The CPU must have AVX2, FMA and POPCNT.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,popcnt")]
unsafe fn pruned_chunk<const D: usize, const K: usize>(
    screen: &Screen,
    cells: &Cells<D>,
    ps: &[u32],
) -> Vec<(u32, [f64; MAX_K])> {
    let nc = cells.start.len() - 1;
    let mut lb = vec![0.0f64; nc];
    let mut groups = [
        vec![(0.0f64, 0u32); nc],
        vec![(0.0, 0); nc],
        vec![(0.0, 0); nc],
    ];
    let mut mask = [0u8; SEGMENT];
    let mut found = [0u32; SEGMENT * LANES];
    let mut out = Vec::with_capacity(ps.len());
    // A box is skipped only when its distance exceeds the k-th by more than the
    // rounding of both (a few ulp): no point that could enter the k smallest is.
    let reach = |kth: f64| kth * (1.0 + 1e-12);
    for &p in ps {
        let p = p as usize;
        let x = cells.points[p];
        let mut st = Query::<D, K>::new(&x, screen);
        let own = cells.cell_of(p);
        let (b0, b1) = cells.blocks(own);
        // SAFETY: the caller's CPU features; the CELL / LANES <= SEGMENT blocks from
        // a cell's first are within the screen's data (a cell of padding beyond).
        unsafe {
            let seed = seed_segment::<D, K, 1>(screen, b0, b0 + CELL / LANES, [&st]);
            st.thr = seed_threshold::<K>(&seed[0], st.allowance);
            screen_segment::<D, K, 1>(screen, b0, b0 + CELL / LANES, [&st], [&mut mask]);
        }
        measure(&mut st, &mask, b0, b1, &cells.points, p, &mut found);
        for (c, l) in lb.iter_mut().enumerate() {
            let mut s = 0.0;
            for (d, xd) in x.iter().enumerate() {
                let (a, b) = (cells.lo[d][c] - xd, xd - cells.hi[d][c]);
                let t = if a > b { a } else { b };
                let t = if t > 0.0 { t } else { 0.0 };
                s += t * t;
            }
            *l = s;
        }
        let r = reach(st.best[K - 1]);
        // The nearer boxes first (in three groups by distance, cheaper than a
        // sort), so that the k-th distance falls early and the farther are skipped.
        let (mut n0, mut n1, mut n2) = (0usize, 0usize, 0usize);
        for (c, &l) in lb.iter().enumerate() {
            let keep = c != own && l <= r;
            let (far, farther) = (l > 0.25 * r, l > 0.5 * r);
            // SAFETY: each count is at most c < nc, the groups' length.
            unsafe {
                *groups[0].get_unchecked_mut(n0) = (l, c as u32);
                *groups[1].get_unchecked_mut(n1) = (l, c as u32);
                *groups[2].get_unchecked_mut(n2) = (l, c as u32);
            }
            n0 += usize::from(keep && !far);
            n1 += usize::from(keep && far && !farther);
            n2 += usize::from(keep && farther);
        }
        let count = [n0, n1, n2];
        for (group, &n) in groups.iter().zip(&count) {
            for &(l, c) in &group[..n] {
                if l > reach(st.best[K - 1]) {
                    continue;
                }
                let (b0, b1) = cells.blocks(c as usize);
                // SAFETY: as above.
                unsafe {
                    screen_segment::<D, K, 1>(screen, b0, b0 + CELL / LANES, [&st], [&mut mask])
                };
                measure(&mut st, &mask, b0, b1, &cells.points, p, &mut found);
            }
        }
        let mut row = [0.0; MAX_K];
        row[..K].copy_from_slice(&st.best);
        out.push((cells.index[p], row));
    }
    out
}

/// The exact squared distance, summed in coordinate order without fused
/// multiply-add (the tree's and kiddo's bits).
#[inline(always)]
fn exact<const D: usize>(a: &[f64; D], b: &[f64; D]) -> f64 {
    let mut dist = 0.0;
    for d in 0..D {
        let e = b[d] - a[d];
        dist = if d == 0 { e * e } else { dist + e * e };
    }
    dist
}

/// Most blocks of a segment (and the seed's blocks): 64 blocks of eight 6-D points
/// are 14 KB, so that a segment stays in the L1 cache while every query of a chunk
/// screens it.
const SEGMENT: usize = 64;

/// One query's state across the segments of its chunk.
#[derive(Clone, Copy)]
struct Query<const D: usize, const K: usize> {
    /// The point rounded to f32.
    x: [f32; D],
    /// |x|^2 of the rounded point and the screen's allowance.
    x2: f64,
    allowance: f64,
    /// The k smallest distances so far, ascending, and the screen threshold they
    /// imply.
    best: [f64; K],
    thr: f32,
}

impl<const D: usize, const K: usize> Query<D, K> {
    /// The query at `point`, with no neighbour yet.
    fn new(point: &[f64; D], screen: &Screen) -> Self {
        let mut st = Query {
            x: [0.0; D],
            x2: 0.0,
            allowance: 0.0,
            best: [f64::INFINITY; K],
            thr: f32::INFINITY,
        };
        let mut x2_exact = 0.0f64;
        for (r, &c) in st.x.iter_mut().zip(point) {
            *r = c as f32;
            st.x2 += f64::from(*r) * f64::from(*r);
            x2_exact += c * c;
        }
        st.allowance = slack(D) * f64::powi(2.0, -24) * (st.x2.max(x2_exact) + screen.max_norm2);
        st
    }
}

/// One query's seed: per lane, the two smallest screen values of the first segment.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Seed {
    low: [std::arch::x86_64::__m256; 2],
}

/// The k smallest distances of the points from `first` (one per row of `rows`, at
/// most CHUNK) among the others: each query's threshold first from its seed, then the
/// chunk's queries screen each segment in turn, two at a time sharing its loads, each
/// writing one mask byte per block (no branch), then each measures exactly the points
/// its masks name and lowers its threshold.
///
/// # Safety
/// The CPU must have AVX2, FMA and POPCNT.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,popcnt")]
unsafe fn scan_chunk<const D: usize, const K: usize>(
    screen: &Screen,
    points: &[[f64; D]],
    first: usize,
    rows: &mut [[f64; MAX_K]],
) {
    let nq = rows.len().min(CHUNK);
    let mut qs = [Query::<D, K>::new(&[0.0; D], screen); CHUNK];
    for (q, st) in qs.iter_mut().enumerate().take(nq) {
        *st = Query::new(&points[first + q], screen);
    }
    // The seed: the first segment's two smallest screen values per lane are 16
    // distinct points (or padding); at most one is the query itself, so k of the
    // others have a screen value no larger than the (k + 1)-th of the 16, and so an
    // exact distance no larger than it plus |x|^2 plus the allowance. Every point
    // closer than that has a screen value below it plus twice the allowance.
    let nb = screen.blocks;
    let seed_end = nb.min(SEGMENT);
    let mut q = 0;
    while q < nq {
        if q + 1 < nq {
            // SAFETY: the caller's CPU features; 0..seed_end within the blocks.
            let seeds =
                unsafe { seed_segment::<D, K, 2>(screen, 0, seed_end, [&qs[q], &qs[q + 1]]) };
            for (st, seed) in qs[q..q + 2].iter_mut().zip(&seeds) {
                st.thr = seed_threshold::<K>(seed, st.allowance);
            }
            q += 2;
        } else {
            // SAFETY: as above.
            let seeds = unsafe { seed_segment::<D, K, 1>(screen, 0, seed_end, [&qs[q]]) };
            qs[q].thr = seed_threshold::<K>(&seeds[0], qs[q].allowance);
            q += 1;
        }
    }
    let mut masks = [[0u8; SEGMENT]; CHUNK];
    let mut found = [0u32; SEGMENT * LANES];
    let mut s0 = 0;
    while s0 < nb {
        let s1 = (s0 + SEGMENT).min(nb);
        let mut q = 0;
        while q < nq {
            if q + 1 < nq {
                let (a, b) = masks.split_at_mut(q + 1);
                // SAFETY: the caller's CPU features; s0..s1 within the blocks.
                unsafe {
                    screen_segment::<D, K, 2>(
                        screen,
                        s0,
                        s1,
                        [&qs[q], &qs[q + 1]],
                        [&mut a[q], &mut b[0]],
                    )
                };
                q += 2;
            } else {
                // SAFETY: as above.
                unsafe { screen_segment::<D, K, 1>(screen, s0, s1, [&qs[q]], [&mut masks[q]]) };
                q += 1;
            }
        }
        for (q, st) in qs.iter_mut().enumerate().take(nq) {
            measure(st, &masks[q], s0, s1, points, first + q, &mut found);
        }
        s0 = s1;
    }
    for (row, st) in rows.iter_mut().zip(&qs) {
        row[..K].copy_from_slice(&st.best);
    }
}

/// Measures exactly the points of blocks s0..s1 that a query's masks name (not the
/// query itself, at `own`, nor the padding), keeps them among its k smallest and
/// lowers its threshold to what its k-th distance now implies.
#[inline(always)]
fn measure<const D: usize, const K: usize>(
    st: &mut Query<D, K>,
    mask: &[u8; SEGMENT],
    s0: usize,
    s1: usize,
    points: &[[f64; D]],
    own: usize,
    found: &mut [u32; SEGMENT * LANES],
) {
    let x = &points[own];
    let n = points.len();
    let mut nf = 0;
    let blocks = s1 - s0;
    for w in 0..blocks.div_ceil(8) {
        // Eight blocks' masks as one word; bytes past the segment's end are left
        // from an earlier segment and cleared.
        let mut word = u64::from_le_bytes(mask[8 * w..8 * w + 8].try_into().unwrap_or([0; 8]));
        if 8 * w + 8 > blocks {
            word &= u64::MAX >> (8 * (8 * w + 8 - blocks));
        }
        while word != 0 {
            let t = word.trailing_zeros() as usize;
            word &= word - 1;
            let j = (s0 + 8 * w + t / 8) * LANES + t % 8;
            if j == own || j >= n {
                continue;
            }
            // SAFETY: at most LANES entries per block of the segment.
            unsafe { *found.get_unchecked_mut(nf) = j as u32 };
            nf += 1;
        }
    }
    // Measured apart from the bit loop, so that the distances overlap; the
    // insertion has no branch (a distance no smaller than the k-th leaves the list
    // unchanged).
    for &j in &found[..nf] {
        let mut carry = exact(x, &points[j as usize]);
        for v in st.best.iter_mut() {
            let lo = v.min(carry);
            carry = v.max(carry);
            *v = lo;
        }
    }
    let kth = st.best[K - 1];
    if nf > 0 && kth.is_finite() {
        st.thr = st.thr.min(f32_up(kth - st.x2 + st.allowance));
    }
}

/// The screen values of one block of eight points for Q queries: the rounded |y|^2,
/// then one fused multiply-add per coordinate.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `base` points to a block of (D + 1) * LANES f32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn screen_block<const D: usize, const Q: usize>(
    base: *const f32,
    xv: &[[std::arch::x86_64::__m256; D]; Q],
) -> [std::arch::x86_64::__m256; Q] {
    use std::arch::x86_64::*;
    // SAFETY: the block holds D + 1 vectors.
    let m0 = unsafe { _mm256_loadu_ps(base) };
    let mut acc = [m0; Q];
    for d in 0..D {
        let m = unsafe { _mm256_loadu_ps(base.add((d + 1) * LANES)) };
        for (a, x) in acc.iter_mut().zip(xv) {
            *a = _mm256_fmadd_ps(x[d], m, *a);
        }
    }
    acc
}

/// The screen threshold a seed implies for k neighbours: the (k + 1)-th smallest of
/// its 16 values plus twice the allowance, rounded up (infinite while fewer than
/// k + 1 of them are points).
#[cfg(target_arch = "x86_64")]
fn seed_threshold<const K: usize>(seed: &Seed, allowance: f64) -> f32 {
    let mut v = [0.0f32; 2 * LANES];
    // SAFETY: two vectors of eight f32 are sixteen f32.
    unsafe {
        use std::arch::x86_64::_mm256_storeu_ps;
        _mm256_storeu_ps(v.as_mut_ptr(), seed.low[0]);
        _mm256_storeu_ps(v.as_mut_ptr().add(LANES), seed.low[1]);
    }
    // The (k + 1)-th smallest: each value carried through an ascending list of
    // k + 1 by a minimum and a maximum per entry (no branch; no NaN among them).
    let want = K.min(2 * LANES - 1);
    let mut low = [f32::INFINITY; MAX_K + 1];
    for &x in &v {
        let mut carry = x;
        for l in low.iter_mut().take(want + 1) {
            let (a, b) = if carry < *l { (carry, *l) } else { (*l, carry) };
            *l = a;
            carry = b;
        }
    }
    let m = low[want];
    if m.is_finite() {
        f32_up(f64::from(m) + 2.0 * allowance)
    } else {
        f32::INFINITY
    }
}

/// The seeds of Q queries from blocks start..end: per lane the two smallest screen
/// values (the query itself included).
///
/// # Safety
/// The CPU must have AVX2 and FMA; start <= end <= the screen's data blocks (its
/// points' and the padding beyond them).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn seed_segment<const D: usize, const K: usize, const Q: usize>(
    screen: &Screen,
    start: usize,
    end: usize,
    qs: [&Query<D, K>; Q],
) -> [Seed; Q] {
    use std::arch::x86_64::*;
    let xv: [[__m256; D]; Q] =
        std::array::from_fn(|q| std::array::from_fn(|d| _mm256_set1_ps(qs[q].x[d])));
    let inf = _mm256_set1_ps(f32::INFINITY);
    let mut low = [[inf; 2]; Q];
    let stride = (D + 1) * LANES;
    let data = screen.data.as_ptr();
    for b in start..end {
        // SAFETY: b < the screen's blocks, each (D + 1) * LANES f32.
        let acc = unsafe { screen_block::<D, Q>(data.add(b * stride), &xv) };
        for (a, l) in acc.iter().zip(low.iter_mut()) {
            let first = _mm256_min_ps(l[0], *a);
            l[1] = _mm256_min_ps(l[1], _mm256_max_ps(l[0], *a));
            l[0] = first;
        }
    }
    low.map(|low| Seed { low })
}

/// Screens blocks s0..s1 for Q queries: masks[q][b - s0] has bit l set when point l of
/// block b may lie within query q's threshold.
///
/// # Safety
/// The CPU must have AVX2 and FMA; s0 <= s1 <= the screen's data blocks and s1 - s0 <=
/// SEGMENT.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn screen_segment<const D: usize, const K: usize, const Q: usize>(
    screen: &Screen,
    s0: usize,
    s1: usize,
    qs: [&Query<D, K>; Q],
    mut masks: [&mut [u8; SEGMENT]; Q],
) {
    use std::arch::x86_64::*;
    let xv: [[__m256; D]; Q] =
        std::array::from_fn(|q| std::array::from_fn(|d| _mm256_set1_ps(qs[q].x[d])));
    let thr: [__m256; Q] = std::array::from_fn(|q| _mm256_set1_ps(qs[q].thr));
    let stride = (D + 1) * LANES;
    let data = screen.data.as_ptr();
    for b in s0..s1 {
        // SAFETY: b < the screen's blocks, each (D + 1) * LANES f32.
        let acc = unsafe { screen_block::<D, Q>(data.add(b * stride), &xv) };
        for ((a, t), mask) in acc.iter().zip(&thr).zip(masks.iter_mut()) {
            let m = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(*a, *t)) as u8;
            // SAFETY: b - s0 < s1 - s0 <= SEGMENT.
            unsafe { *mask.get_unchecked_mut(b - s0) = m };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The screen's value for one pair, as the vector lanes compute it: the
    /// rounded |y|^2, then one fused multiply-add per coordinate.
    fn screened(x: &[f64; 6], y: &[f64; 6]) -> (f64, f64) {
        let mut y2 = 0.0f64;
        let mut x2 = 0.0f64;
        for d in 0..6 {
            let r = y[d] as f32;
            y2 += f64::from(r) * f64::from(r);
            x2 += f64::from(x[d] as f32) * f64::from(x[d] as f32);
        }
        let mut acc = y2 as f32;
        for d in 0..6 {
            acc = (x[d] as f32).mul_add(-2.0 * (y[d] as f32), acc);
        }
        (f64::from(acc), x2)
    }

    #[test]
    fn the_screen_error_is_within_half_its_allowance() {
        // Random pairs at every scale of norm and separation, including nearly equal
        // points far from the origin (the worst cancellation of the expanded form).
        let mut state = 0x9e3779b97f4a7c15u64;
        let mut unit = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut worst = 0.0f64;
        for t in 0..200_000i32 {
            let scale = 10f64.powi(t % 13 - 6);
            let offset = 10f64.powi(t % 7 - 2) * unit();
            let x: [f64; 6] = std::array::from_fn(|_| offset + scale * unit());
            let near = 10f64.powi(-(t % 9));
            let y: [f64; 6] = std::array::from_fn(|d| x[d] + near * scale * unit());
            let (acc, x2r) = screened(&x, &y);
            let exact_d2: f64 = (0..6).map(|d| (x[d] - y[d]) * (x[d] - y[d])).sum();
            let x2: f64 = x.iter().map(|c| c * c).sum();
            let y2: f64 = y.iter().map(|c| c * c).sum();
            let allowance = slack(6) * f64::powi(2.0, -24) * (x2.max(x2r) + y2);
            let err = (acc + x2r - exact_d2).abs();
            worst = worst.max(err / allowance);
            assert!(
                err <= 0.5 * allowance,
                "pair {t}: error {err:e}, allowance {allowance:e}"
            );
        }
        // The bound is not vacuous: the worst pair uses a sizeable part of it.
        assert!(worst > 0.02, "worst ratio {worst}");
    }

    #[test]
    fn f32_up_is_an_upper_bound() {
        for v in [0.1, 1.0 / 3.0, 1e-30, -0.7, 12345.678, 1.0] {
            let f = f32_up(v);
            assert!(f64::from(f) >= v);
            assert!(f64::from(f.next_down()) < v);
        }
    }
}
