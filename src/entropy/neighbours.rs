//! Exact k-nearest-neighbour distances of every point of a cloud among the others
//! (the radii r_ik of the Kozachenko–Leonenko estimate, [`super::knn`]).
//!
//! A k-d tree of small leaves, built once per cloud: each node splits its points at
//! the median of the coordinate of widest extent, and keeps the bounding box of its
//! points (so points equal to the split value may sit on either side and the boxes
//! stay exact). The points are stored leaf by leaf, coordinate by coordinate
//! (structure of arrays, each leaf padded to a multiple of four with points at
//! infinity), so a leaf is scanned four points at a time. A query descends to the
//! nearer child first and skips a subtree whose box lies no closer than the current
//! k-th distance; its k smallest squared distances are kept in a fixed sorted array
//! (no heap, no allocation per query).
//!
//! Every squared distance is summed in coordinate order, ((x_0 - y_0)^2 + (x_1 -
//! y_1)^2) + ..., with no fused multiply-add, in the AVX2 scan and the portable one
//! alike, and a box is pruned only when it holds no point strictly closer than the
//! k-th: the result is the k smallest distances exactly, the same bits on every CPU,
//! whatever the thread count (each query is independent).

use rayon::prelude::*;

use super::knn::MAX_K;

/// Most points per leaf. Measured (6-D Gaussian clouds, k = 5, one core): 64 is
/// the fastest of 8 to 256 at 4000 and at 16384 points, 2.6 and 3.0 times faster than
/// a brute-force scan and 1.45 times faster than kiddo's tree; at 500 points it is as
/// fast as the brute-force scan (in six dimensions a k-NN ball of a few thousand
/// points reaches across most splits, so the tree prunes only a part of the leaves).
const LEAF: usize = 64;

/// Query points per rayon task.
const QUERY_CHUNK: usize = 128;

/// The padding's coordinate: its distance to any finite point is infinite, never
/// among the k smallest.
const FAR: f64 = f64::INFINITY;

enum Node<const D: usize> {
    Inner {
        lo: [f64; D],
        hi: [f64; D],
        left: u32,
        right: u32,
    },
    Leaf {
        lo: [f64; D],
        hi: [f64; D],
        /// First slot in the stored (padded) arrays and the slots used (a multiple
        /// of 4, padding included).
        start: u32,
        len: u32,
    },
}

impl<const D: usize> Node<D> {
    fn bounds(&self) -> (&[f64; D], &[f64; D]) {
        match self {
            Node::Inner { lo, hi, .. } | Node::Leaf { lo, hi, .. } => (lo, hi),
        }
    }
}

/// The tree of one cloud.
struct Tree<const D: usize> {
    leaf: usize,
    nodes: Vec<Node<D>>,
    /// coords[d][slot]: coordinate d of the point in that slot (FAR for padding).
    coords: [Vec<f64>; D],
    /// The cloud index of each slot (u32::MAX for padding).
    index: Vec<u32>,
}

fn bounding_box<const D: usize>(points: &[[f64; D]], idx: &[u32]) -> ([f64; D], [f64; D]) {
    let mut lo = [f64::INFINITY; D];
    let mut hi = [f64::NEG_INFINITY; D];
    for &i in idx {
        let p = &points[i as usize];
        for d in 0..D {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    (lo, hi)
}

impl<const D: usize> Tree<D> {
    fn new(points: &[[f64; D]], leaf: usize) -> Self {
        let mut idx: Vec<u32> = (0..points.len() as u32).collect();
        let mut t = Tree {
            leaf: leaf.max(4),
            nodes: Vec::with_capacity(2 * points.len() / leaf.max(4) + 2),
            coords: std::array::from_fn(|_| Vec::with_capacity(points.len() + points.len() / 4)),
            index: Vec::with_capacity(points.len() + points.len() / 4),
        };
        t.build(points, &mut idx);
        t
    }

    /// Adds the subtree of `idx`'s points; returns its node.
    fn build(&mut self, points: &[[f64; D]], idx: &mut [u32]) -> u32 {
        let (lo, hi) = bounding_box(points, idx);
        let me = self.nodes.len() as u32;
        if idx.len() <= self.leaf {
            let start = self.index.len() as u32;
            let len = idx.len().div_ceil(4) * 4;
            for slot in 0..len {
                let i = idx.get(slot).copied();
                self.index.push(i.unwrap_or(u32::MAX));
                for (d, col) in self.coords.iter_mut().enumerate() {
                    col.push(i.map_or(FAR, |i| points[i as usize][d]));
                }
            }
            self.nodes.push(Node::Leaf {
                lo,
                hi,
                start,
                len: len as u32,
            });
            return me;
        }
        let dim = (0..D)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        let mid = idx.len() / 2;
        idx.select_nth_unstable_by(mid, |&a, &b| {
            points[a as usize][dim].total_cmp(&points[b as usize][dim])
        });
        self.nodes.push(Node::Inner {
            lo,
            hi,
            left: 0,
            right: 0,
        });
        let (a, b) = idx.split_at_mut(mid);
        let left = self.build(points, a);
        let right = self.build(points, b);
        if let Some(Node::Inner {
            left: l, right: r, ..
        }) = self.nodes.get_mut(me as usize)
        {
            *l = left;
            *r = right;
        }
        me
    }

    /// The k smallest squared distances from `q` (cloud point `me`) to the other
    /// points, ascending (entries past k are infinite).
    fn query(&self, q: &[f64; D], me: u32, k: usize, avx2: bool) -> [f64; MAX_K] {
        let mut best = [f64::INFINITY; MAX_K];
        let mut stack = [0u32; 64];
        let mut top = 1;
        stack[0] = 0;
        while top > 0 {
            top -= 1;
            let n = &self.nodes[stack[top] as usize];
            if box_distance(q, n) >= best[k - 1] {
                continue;
            }
            match *n {
                Node::Leaf { start, len, .. } => {
                    let (s, l) = (start as usize, len as usize);
                    #[cfg(target_arch = "x86_64")]
                    if avx2 {
                        // SAFETY: `avx2` is true only when the CPU has AVX2.
                        unsafe { self.scan_avx2(q, me, k, s, l, &mut best) };
                        continue;
                    }
                    let _ = avx2;
                    self.scan(q, me, k, s, l, &mut best);
                }
                Node::Inner { left, right, .. } => {
                    let (dl, dr) = (
                        box_distance(q, &self.nodes[left as usize]),
                        box_distance(q, &self.nodes[right as usize]),
                    );
                    // The nearer child is popped first.
                    let (near, far) = if dl <= dr {
                        (left, right)
                    } else {
                        (right, left)
                    };
                    if top + 2 <= stack.len() {
                        stack[top] = far;
                        stack[top + 1] = near;
                        top += 2;
                    }
                }
            }
        }
        best
    }

    fn scan(&self, q: &[f64; D], me: u32, k: usize, s: usize, l: usize, best: &mut [f64; MAX_K]) {
        for slot in s..s + l {
            let mut dist = 0.0;
            for (d, (col, &qd)) in self.coords.iter().zip(q).enumerate() {
                let e = col[slot] - qd;
                dist = if d == 0 { e * e } else { dist + e * e };
            }
            if dist < best[k - 1] && self.index[slot] != me {
                insert(best, k, dist);
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    /// # Safety
    /// The CPU must have AVX2.
    unsafe fn scan_avx2(
        &self,
        q: &[f64; D],
        me: u32,
        k: usize,
        s: usize,
        l: usize,
        best: &mut [f64; MAX_K],
    ) {
        use std::arch::x86_64::*;
        let qv: [__m256d; D] = std::array::from_fn(|d| _mm256_set1_pd(q[d]));
        let mut slot = s;
        while slot < s + l {
            let mut acc = _mm256_setzero_pd();
            for (d, (col, &qd)) in self.coords.iter().zip(&qv).enumerate() {
                // SAFETY: slot + 4 <= s + l <= the length of the column (leaves are
                // padded to multiples of 4).
                let p = unsafe { _mm256_loadu_pd(col.as_ptr().add(slot)) };
                let e = _mm256_sub_pd(p, qd);
                let sq = _mm256_mul_pd(e, e);
                acc = if d == 0 { sq } else { _mm256_add_pd(acc, sq) };
            }
            let worst = _mm256_set1_pd(best[k - 1]);
            let mask = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(acc, worst));
            if mask != 0 {
                let mut lanes = [0.0; 4];
                // SAFETY: four f64 fit in `lanes`.
                unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), acc) };
                for (j, &dist) in lanes.iter().enumerate() {
                    if mask & (1 << j) != 0 && dist < best[k - 1] && self.index[slot + j] != me {
                        insert(best, k, dist);
                    }
                }
            }
            slot += 4;
        }
    }
}

/// Squared distance from `q` to a node's box (0 inside).
#[inline]
fn box_distance<const D: usize>(q: &[f64; D], n: &Node<D>) -> f64 {
    let (lo, hi) = n.bounds();
    let mut s = 0.0;
    for d in 0..D {
        let e = (lo[d] - q[d]).max(q[d] - hi[d]).max(0.0);
        s += e * e;
    }
    s
}

/// Inserts `dist` into the ascending first k entries of `best` (dropping the k-th).
#[inline]
fn insert(best: &mut [f64; MAX_K], k: usize, dist: f64) {
    let mut j = k - 1;
    while j > 0 && best[j - 1] > dist {
        best[j] = best[j - 1];
        j -= 1;
    }
    best[j] = dist;
}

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
    nearest_sq_distances_with(points, k, avx2_available())
}

/// As [`nearest_sq_distances`], choosing the AVX2 scan (when the CPU has it) or the
/// portable one: the same bits either way.
pub fn nearest_sq_distances_with<const D: usize>(
    points: &[[f64; D]],
    k: usize,
    avx2: bool,
) -> Vec<[f64; MAX_K]> {
    let k = k.clamp(1, MAX_K);
    let avx2 = avx2 && avx2_available();
    let tree = Tree::new(points, LEAF);
    // Queries in leaf order (neighbouring queries share their tree paths in cache);
    // results scattered back to cloud order.
    let order: Vec<u32> = tree
        .index
        .iter()
        .copied()
        .filter(|&i| i != u32::MAX)
        .collect();
    let found: Vec<[f64; MAX_K]> = order
        .par_iter()
        .with_min_len(QUERY_CHUNK)
        .map(|&i| {
            let mut b = tree.query(&points[i as usize], i, k, avx2);
            for v in b.iter_mut().skip(k) {
                *v = 0.0;
            }
            b
        })
        .collect();
    let mut out = vec![[0.0; MAX_K]; points.len()];
    for (&i, b) in order.iter().zip(found) {
        out[i as usize] = b;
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
    fn the_distances_are_kiddos_to_the_bit_on_both_scans() {
        for (seed, n, k) in [
            (1, 9, 1),
            (2, 33, 5),
            (3, 500, 5),
            (4, 4000, 6),
            (5, 1500, 10),
        ] {
            let c = cloud(seed, n);
            let want = by_kiddo(&c, k);
            assert_eq!(nearest_sq_distances_with(&c, k, true), want, "n {n} k {k}");
            assert_eq!(nearest_sq_distances_with(&c, k, false), want, "n {n} k {k}");
        }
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
                .install(|| nearest_sq_distances(&c, 5))
        };
        assert_eq!(run(1), run(3));
    }
}
