//! Exact, merge-able moment sums of the particles at one node.
//!
//! Each particle contributes z = (x - c) / s, with c the plan's mean at the node and
//! s_i = sqrt(P_k,ii) the planned standard deviations, rounded to fixed point with
//! 2^-28 resolution (products 2^-56). Count, sums of z and sums of z z^T are kept as
//! integers (i128), so adding particles is associative and exact: any split into
//! shards, chunks or threads gives bit-identical sums, and therefore bit-identical
//! mean and covariance, which are formed in f64 from the sums only at the end.
//!
//! Range: |z_i| < 2^20 (a million planned sigmas); a particle outside it, or with a
//! non-finite component, is counted as diverged and contributes nothing else. With
//! |q_i| < 2^48 each product is below 2^96, so up to 2^31 particles cannot overflow.
//! The rounding (uniform, variance 2^-56/12 in z units) is far below sampling error.
//!
//! The engine adds particles blocks of lanes at a time with [`add_split`]: each q
//! is split as q = h 2^24 + l (|h| <= 2^24, |l| <= 2^23), so every partial product
//! h h, h l + l h, l l is an integer of at most 2^48 held exactly in an f64, and
//! sums of 16 of them per lane stay below 2^53, still exact: fused multiply-adds
//! over all lanes at once, the integer sums assembled once per 16 blocks (the same
//! integers as adding particle by particle, tested). Batches whose deviations
//! are all below [`SMALL_Z`] sigmas, nearly all of them, take a shorter path
//! ([`add_split`] with `small`): there |q| < 2^31, split as q = h 2^16 + l
//! (|h|, |l| <= 2^15), and q q^T = (q h^T) 2^16 + q l^T has two products of at
//! most 2^46 per entry instead of four, the same integers.
//!
//! Covariance from the sums: cov_z = (S2/n - m m^T) n/(n-1). The subtraction loses
//! about |m|^2 / var relative digits; with the mean within a few planned sigmas of
//! the plan that costs at most two or three of sixteen digits.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::linalg::{flatvec, Mat6, Vec6};
use crate::montecarlo::sde::LANES;
use crate::montecarlo::NodeStats;

/// Fractional bits of the fixed-point deviations.
pub const FRAC_BITS: u32 = 28;
/// |z| (in planned sigmas) at or beyond which a particle counts as diverged.
pub const Z_LIMIT: f64 = (1u64 << 20) as f64;
/// Most particles one set of sums may hold without any risk of overflow.
pub const MAX_PARTICLES: u64 = 1 << 31;

const ONE: f64 = (1u64 << FRAC_BITS) as f64;
const ROUND_SHIFT: f64 = 6_755_399_441_055_744.0;

/// Number of distinct entries of a symmetric 6x6 matrix (upper triangle, row-major).
pub const N_OUTER: usize = 21;

/// Index of (i, j), i <= j, in the packed upper triangle.
#[inline(always)]
pub const fn packed(i: usize, j: usize) -> usize {
    // Rows 0..i hold 6 + 5 + ... entries.
    i * 6 - i * (i + 1) / 2 + j
}

/// A particle's deviation in fixed point, or `None` when out of range or non-finite.
#[inline(always)]
pub fn quantize(x: &[f64; 6], center: &[f64; 6], inv_scale: &[f64; 6]) -> Option<[i64; 6]> {
    let mut q = [0i64; 6];
    for i in 0..6 {
        let z = (x[i] - center[i]) * inv_scale[i];
        if z.is_nan() || z.abs() >= Z_LIMIT {
            return None;
        }
        q[i] = fixed(z);
    }
    Some(q)
}

/// round(z 2^28) to nearest, ties to even, for |z| < 2^22 (garbage beyond: check
/// the range separately). Adding 1.5 * 2^52 leaves the rounded integer in the low
/// mantissa bits, read off the bit pattern: plain adds and integer subtracts, no
/// libm call and no float-to-int conversion (which AVX2 cannot vectorize).
#[inline(always)]
pub fn fixed(z: f64) -> i64 {
    ((z * ONE + ROUND_SHIFT).to_bits() as i64) - (ROUND_SHIFT.to_bits() as i64)
}

/// round(z 2^28) split as h 2^24 + l, both as exactly representable f64: h =
/// round(q 2^-24), |l| <= 2^23. Valid for |z| < 2^20 (check the range separately);
/// q is the integer of [`fixed`].
#[inline(always)]
pub fn split(z: f64) -> (f64, f64) {
    // Adding 1.5 * 2^52 rounds to an integer (ties to even), as in `fixed`.
    let q = (z * ONE + ROUND_SHIFT) - ROUND_SHIFT;
    halves(q, HALF)
}

/// q = h w + l with h = round(q / w) (ties to even) and |l| <= w / 2, both exact,
/// for an integer-valued q below 2^52 and w a power of two.
#[inline(always)]
fn halves(q: f64, w: f64) -> (f64, f64) {
    let h = (q * (1.0 / w) + ROUND_SHIFT) - ROUND_SHIFT;
    (h, (-h).mul_add(w, q))
}

/// 2^24, the weight of the high half of a split deviation.
const HALF: f64 = (1u64 << 24) as f64;

/// |z| (in planned sigmas) below which a deviation takes [`split_small`]: then
/// |q| < 2^31.
pub const SMALL_Z: f64 = 8.0;

/// 2^16, the weight of the high half of a small split deviation.
const SMALL_HALF: f64 = (1u64 << 16) as f64;

/// round(z 2^28) = q as an exactly representable f64, with its split
/// q = h 2^16 + l, h = round(q 2^-16), |l| <= 2^15; for |z| < [`SMALL_Z`].
#[inline(always)]
pub fn split_small(z: f64) -> (f64, f64, f64) {
    let q = (z * ONE + ROUND_SHIFT) - ROUND_SHIFT;
    let (h, l) = halves(q, SMALL_HALF);
    (q, h, l)
}

/// Replace a block's small split ([`split_small`], `q` its deviations) by the
/// general one ([`split`]) of the same integers.
#[inline]
pub fn widen(q: &[[f64; LANES]; 6], h: &mut [[f64; LANES]; 6], l: &mut [[f64; LANES]; 6]) {
    for i in 0..6 {
        for k in 0..LANES {
            (h[i][k], l[i][k]) = halves(q[i][k], HALF);
        }
    }
}

/// Blocks whose products one lane accumulates exactly: per block and lane |h h|
/// and |h l + l h| are at most 2^48 (|h l| and |l h| 2^47), so 16 blocks keep
/// every partial sum within 2^52 (integers up to 2^53 are exact in f64).
pub const LANE_BLOCKS: usize = 16;

/// Split deviations ([`split`]) of [`LANE_BLOCKS`] blocks, `[block][component][lane]`:
/// deviation = h 2^24 + l. Lanes and blocks not to count hold h = l = 0. Aligned so
/// that four-lane loads never straddle a cache line.
#[derive(Debug, Clone, PartialEq)]
#[repr(C, align(64))]
pub struct SplitBlocks {
    pub h: [[[f64; LANES]; 6]; LANE_BLOCKS],
    pub l: [[[f64; LANES]; 6]; LANE_BLOCKS],
    /// The deviations q themselves, for [`add_split`] with `small` (then h and l are
    /// their small split).
    pub q: [[[f64; LANES]; 6]; LANE_BLOCKS],
}

impl Default for SplitBlocks {
    fn default() -> Self {
        SplitBlocks {
            h: [[[0.0; LANES]; 6]; LANE_BLOCKS],
            l: [[[0.0; LANES]; 6]; LANE_BLOCKS],
            q: [[[0.0; LANES]; 6]; LANE_BLOCKS],
        }
    }
}

/// Sum of integer-valued lanes (each of magnitude below 2^53) as an integer.
#[inline(always)]
fn lanes_int(v: &[f64; LANES]) -> i128 {
    // Eight lanes below 2^53 sum below 2^56: i64 holds the sum.
    i128::from(
        v.iter()
            // SAFETY: every lane holds an integer of magnitude below 2^53 (finite,
            // within i64), so the conversion is exact.
            .map(|&x| unsafe { x.to_int_unchecked::<i64>() })
            .sum::<i64>(),
    )
}

/// Add to `sums` the particles of the blocks in `s` (counts and violations are
/// the caller's). The moments accumulate per lane in f64 with fused multiply-adds,
/// exactly (every operand and partial result is an integer below 2^53), one
/// entry of the packed triangle at a time over all the blocks, then become the
/// integer sums; with AVX2 and FMA when `avx2` (the same integers either way).
/// `small`: every block is split by [`split_small`] instead of [`split`].
#[inline]
pub fn add_split(sums: &mut NodeSums, s: &SplitBlocks, small: bool, avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` is set only when the running CPU reports AVX2 and FMA.
        unsafe {
            if small {
                add_split_small_avx2(sums, s)
            } else {
                add_split_avx2(sums, s)
            }
        };
        return;
    }
    let _ = avx2;
    if small {
        add_split_small_portable(sums, s);
    } else {
        add_split_portable(sums, s);
    }
}

/// The exact products lane by lane, a short dependency chain per block.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // lane index into several arrays
fn add_split_portable(sums: &mut NodeSums, s: &SplitBlocks) {
    for i in 0..6 {
        let (mut sh, mut sl) = ([0.0; LANES], [0.0; LANES]);
        for b in 0..LANE_BLOCKS {
            for k in 0..LANES {
                sh[k] += s.h[b][i][k];
                sl[k] += s.l[b][i][k];
            }
        }
        sums.sum[i] += (lanes_int(&sh) << 24) + lanes_int(&sl);
    }
    let mut p = 0;
    for i in 0..6 {
        for j in i..6 {
            let mut acc = [[0.0; LANES]; 3];
            for b in 0..LANE_BLOCKS {
                let (h, l) = (&s.h[b], &s.l[b]);
                for k in 0..LANES {
                    acc[0][k] = h[i][k].mul_add(h[j][k], acc[0][k]);
                    acc[1][k] = h[i][k].mul_add(l[j][k], acc[1][k]);
                    acc[1][k] = l[i][k].mul_add(h[j][k], acc[1][k]);
                    acc[2][k] = l[i][k].mul_add(l[j][k], acc[2][k]);
                }
            }
            sums.sum_outer[p] +=
                (lanes_int(&acc[0]) << 48) + (lanes_int(&acc[1]) << 24) + lanes_int(&acc[2]);
            p += 1;
        }
    }
}

/// [`add_split_portable`] in AVX2 instructions: the compiler, left to itself, keeps
/// the lane accumulators of the block loop in scalar registers.
/// Four lanes of a row (a [f64; LANES]) at a time, for the AVX2 sums.
#[cfg(target_arch = "x86_64")]
mod lanes4 {
    use super::LANES;
    use std::arch::x86_64::*;

    /// Lanes `q..q + 4` of row `r`.
    #[inline(always)]
    pub fn load(r: &[f64; LANES], q: usize) -> __m256d {
        assert!(q + 4 <= LANES);
        // SAFETY: four f64 at q..q + 4 of an array of LANES (checked above);
        // unaligned loads need no alignment.
        unsafe { _mm256_loadu_pd(r.as_ptr().add(q)) }
    }

    /// Store `v` into lanes `q..q + 4` of row `r`.
    #[inline(always)]
    pub fn store(v: __m256d, r: &mut [f64; LANES], q: usize) {
        assert!(q + 4 <= LANES);
        // SAFETY: as in `load`.
        unsafe { _mm256_storeu_pd(r.as_mut_ptr().add(q), v) }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn add_split_avx2(sums: &mut NodeSums, s: &SplitBlocks) {
    use std::arch::x86_64::*;
    const _: () = assert!(LANES.is_multiple_of(4));
    use lanes4::{load, store};
    // Both groups of four lanes in one loop: independent accumulators enough to
    // keep the adders and the multiply-add units busy, where one group's chains
    // would wait on each previous block's result.
    const GROUPS: usize = LANES / 4;
    for i in 0..6 {
        let mut out = [[0.0; LANES]; 2];
        let (mut sh, mut sl) = ([_mm256_setzero_pd(); GROUPS], [_mm256_setzero_pd(); GROUPS]);
        for b in 0..LANE_BLOCKS {
            for g in 0..GROUPS {
                sh[g] = _mm256_add_pd(sh[g], load(&s.h[b][i], 4 * g));
                sl[g] = _mm256_add_pd(sl[g], load(&s.l[b][i], 4 * g));
            }
        }
        for g in 0..GROUPS {
            store(sh[g], &mut out[0], 4 * g);
            store(sl[g], &mut out[1], 4 * g);
        }
        sums.sum[i] += (lanes_int(&out[0]) << 24) + lanes_int(&out[1]);
    }
    let mut p = 0;
    for i in 0..6 {
        for j in i..6 {
            let mut out = [[0.0; LANES]; 3];
            // Per group h h, h l, l h, l l in four chains (one fma per block each).
            let mut acc = [[_mm256_setzero_pd(); 4]; GROUPS];
            for b in 0..LANE_BLOCKS {
                let (h, l) = (&s.h[b], &s.l[b]);
                for (g, acc) in acc.iter_mut().enumerate() {
                    let q = 4 * g;
                    let (hi, hj, li, lj) = (
                        load(&h[i], q),
                        load(&h[j], q),
                        load(&l[i], q),
                        load(&l[j], q),
                    );
                    acc[0] = _mm256_fmadd_pd(hi, hj, acc[0]);
                    acc[1] = _mm256_fmadd_pd(hi, lj, acc[1]);
                    acc[2] = _mm256_fmadd_pd(li, hj, acc[2]);
                    acc[3] = _mm256_fmadd_pd(li, lj, acc[3]);
                }
            }
            for (g, acc) in acc.iter().enumerate() {
                let q = 4 * g;
                // h l + l h: two integers of at most 2^51 each, exact.
                store(acc[0], &mut out[0], q);
                store(_mm256_add_pd(acc[1], acc[2]), &mut out[1], q);
                store(acc[3], &mut out[2], q);
            }
            sums.sum_outer[p] +=
                (lanes_int(&out[0]) << 48) + (lanes_int(&out[1]) << 24) + lanes_int(&out[2]);
            p += 1;
        }
    }
}

/// The sums of blocks split by [`split_small`] (`s.q` the deviations, `s.h` and
/// `s.l` their halves at 2^16; `small` in [`add_split`]): per entry the sums of
/// q_i h_j and q_i l_j, each product at most 2^46 and the sums of 16 blocks below
/// 2^50, exact.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // lane index into several arrays
fn add_split_small_portable(sums: &mut NodeSums, s: &SplitBlocks) {
    for i in 0..6 {
        let mut sq = [0.0; LANES];
        for b in 0..LANE_BLOCKS {
            for k in 0..LANES {
                sq[k] += s.q[b][i][k];
            }
        }
        sums.sum[i] += lanes_int(&sq);
    }
    let mut p = 0;
    for i in 0..6 {
        for j in i..6 {
            let mut acc = [[0.0; LANES]; 2];
            for b in 0..LANE_BLOCKS {
                for k in 0..LANES {
                    acc[0][k] = s.q[b][i][k].mul_add(s.h[b][j][k], acc[0][k]);
                    acc[1][k] = s.q[b][i][k].mul_add(s.l[b][j][k], acc[1][k]);
                }
            }
            sums.sum_outer[p] += (lanes_int(&acc[0]) << 16) + lanes_int(&acc[1]);
            p += 1;
        }
    }
}

/// [`add_split_small_portable`] in AVX2 instructions.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn add_split_small_avx2(sums: &mut NodeSums, s: &SplitBlocks) {
    use lanes4::{load, store};
    use std::arch::x86_64::*;
    const GROUPS: usize = LANES / 4;
    for i in 0..6 {
        let mut out = [0.0; LANES];
        let mut sq = [_mm256_setzero_pd(); GROUPS];
        for b in 0..LANE_BLOCKS {
            for (g, v) in sq.iter_mut().enumerate() {
                *v = _mm256_add_pd(*v, load(&s.q[b][i], 4 * g));
            }
        }
        for (g, v) in sq.iter().enumerate() {
            store(*v, &mut out, 4 * g);
        }
        sums.sum[i] += lanes_int(&out);
    }
    let mut p = 0;
    for i in 0..6 {
        for j in i..6 {
            let mut out = [[0.0; LANES]; 2];
            let mut acc = [[_mm256_setzero_pd(); 2]; GROUPS];
            for b in 0..LANE_BLOCKS {
                for (g, acc) in acc.iter_mut().enumerate() {
                    let k = 4 * g;
                    let qi = load(&s.q[b][i], k);
                    acc[0] = _mm256_fmadd_pd(qi, load(&s.h[b][j], k), acc[0]);
                    acc[1] = _mm256_fmadd_pd(qi, load(&s.l[b][j], k), acc[1]);
                }
            }
            for (g, acc) in acc.iter().enumerate() {
                store(acc[0], &mut out[0], 4 * g);
                store(acc[1], &mut out[1], 4 * g);
            }
            sums.sum_outer[p] += (lanes_int(&out[0]) << 16) + lanes_int(&out[1]);
            p += 1;
        }
    }
}

/// Exact sums of the particles at node `k` (one shard's, or merged).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NodeSums {
    /// Node index.
    pub k: usize,
    /// Centre c of the deviations (the plan's mean at the node).
    #[serde(with = "flatvec")]
    pub center: Vec6,
    /// Scales s (the plan's standard deviations at the node).
    pub scale: [f64; 6],
    /// Particles in range at the node.
    pub count: u64,
    /// Particles that left the range (or became non-finite) at this node or earlier.
    pub diverged: u64,
    /// Sum of q = round(z 2^28).
    pub sum: [i128; 6],
    /// Sum of q q^T, packed upper triangle (see [`packed`]).
    pub sum_outer: [i128; N_OUTER],
    /// Particles inside the keep-out ball.
    pub violations_ball: u64,
    /// Particles beyond the tangent half-space.
    pub violations_halfspace: u64,
}

impl NodeSums {
    /// Empty sums for node `k` with the given centre and scales.
    pub fn empty(k: usize, center: Vec6, scale: [f64; 6]) -> Self {
        NodeSums {
            k,
            center,
            scale,
            count: 0,
            diverged: 0,
            sum: [0; 6],
            sum_outer: [0; N_OUTER],
            violations_ball: 0,
            violations_halfspace: 0,
        }
    }

    /// Add one in-range particle.
    #[inline(always)]
    pub fn add(&mut self, q: &[i64; 6], ball: bool, halfspace: bool) {
        self.count += 1;
        self.violations_ball += u64::from(ball);
        self.violations_halfspace += u64::from(halfspace);
        let mut p = 0;
        for i in 0..6 {
            self.sum[i] += i128::from(q[i]);
            for j in i..6 {
                self.sum_outer[p] += i128::from(q[i]) * i128::from(q[j]);
                p += 1;
            }
        }
    }

    /// Add the counts and sums of `other` (same node, same centre and scales).
    /// Infallible for sums built by one run; use [`NodeSums::merge`] for outside input.
    #[inline]
    pub(crate) fn absorb(&mut self, other: &NodeSums) {
        self.count += other.count;
        self.diverged += other.diverged;
        self.violations_ball += other.violations_ball;
        self.violations_halfspace += other.violations_halfspace;
        for i in 0..6 {
            self.sum[i] += other.sum[i];
        }
        for p in 0..N_OUTER {
            self.sum_outer[p] += other.sum_outer[p];
        }
    }

    /// Merge the sums of another shard of the same run into these (exact).
    pub fn merge(&mut self, other: &NodeSums) -> Result<()> {
        if other.k != self.k {
            return Err(Error::input(
                "node sums",
                format!("cannot merge node {} into node {}", other.k, self.k),
            ));
        }
        if other.center != self.center || other.scale != self.scale {
            return Err(Error::input(
                format!("node sums at node {}", self.k),
                "shards were centred or scaled differently (not the same plan)",
            ));
        }
        let total = self.count + other.count + self.diverged + other.diverged;
        if total > MAX_PARTICLES {
            return Err(Error::input(
                format!("node sums at node {}", self.k),
                format!("{total} particles exceed the exact-sum capacity {MAX_PARTICLES}"),
            ));
        }
        self.absorb(other);
        Ok(())
    }

    /// Sample mean and unbiased covariance, with the violation counts.
    /// Needs at least two particles in range.
    pub fn stats(&self) -> Result<NodeStats> {
        if self.count < 2 {
            return Err(Error::input(
                format!("node sums at node {}", self.k),
                format!(
                    "{} particle(s) in range ({} diverged): a covariance needs at least 2",
                    self.count, self.diverged
                ),
            ));
        }
        let n = self.count as f64;
        let mut mz = [0.0; 6];
        for (m, s) in mz.iter_mut().zip(&self.sum) {
            *m = (*s as f64) / ONE / n;
        }
        let mut mean = Vec6::zeros();
        let mut cov = Mat6::zeros();
        for i in 0..6 {
            mean[i] = self.center[i] + self.scale[i] * mz[i];
            for j in i..6 {
                let s2 = (self.sum_outer[packed(i, j)] as f64) / (ONE * ONE);
                let cz = (s2 / n - mz[i] * mz[j]) * (n / (n - 1.0));
                let c = self.scale[i] * self.scale[j] * cz;
                cov[(i, j)] = c;
                cov[(j, i)] = c;
            }
        }
        Ok(NodeStats {
            k: self.k,
            count: self.count,
            mean,
            cov,
            violations_ball: self.violations_ball,
            violations_halfspace: self.violations_halfspace,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packed_index_enumerates_the_upper_triangle() {
        let mut p = 0;
        for i in 0..6 {
            for j in i..6 {
                assert_eq!(packed(i, j), p);
                p += 1;
            }
        }
        assert_eq!(p, N_OUTER);
    }

    #[test]
    fn stats_match_two_pass_moments() {
        // Independent check: the classic two-pass mean and covariance in f64.
        let center = Vec6::new(1.0, -2.0, 0.5, 0.1, 0.2, -0.3);
        let scale = [1e-3, 2e-3, 5e-4, 1e-2, 3e-3, 7e-3];
        let inv: [f64; 6] = std::array::from_fn(|i| 1.0 / scale[i]);
        let c: [f64; 6] = std::array::from_fn(|i| center[i]);
        let mut sums = NodeSums::empty(3, center, scale);
        let mut xs = Vec::new();
        for p in 0..500u32 {
            let t = f64::from(p);
            let x: [f64; 6] = std::array::from_fn(|i| {
                c[i] + scale[i] * ((t * (0.37 + i as f64)).sin() * 2.0 + 0.3 * i as f64)
            });
            sums.add(&quantize(&x, &c, &inv).unwrap(), false, p % 7 == 0);
            xs.push(Vec6::from_column_slice(&x));
        }
        let st = sums.stats().unwrap();
        let n = xs.len() as f64;
        let m = xs.iter().sum::<Vec6>() / n;
        let cov = xs
            .iter()
            .map(|x| (x - m) * (x - m).transpose())
            .sum::<Mat6>()
            / (n - 1.0);
        for i in 0..6 {
            // Fixed-point rounding is 2^-29 sigma at most per particle.
            assert!((st.mean[i] - m[i]).abs() < 1e-8 * scale[i], "mean {i}");
            for j in 0..6 {
                let tol = 1e-8 * scale[i] * scale[j];
                assert!((st.cov[(i, j)] - cov[(i, j)]).abs() < tol, "cov {i}{j}");
            }
        }
        assert_eq!(st.violations_halfspace, 72);
        assert_eq!(st.count, 500);
    }

    #[test]
    fn out_of_range_and_nan_are_refused() {
        let c = [0.0; 6];
        let inv = [1.0; 6];
        let mut x = [0.0; 6];
        x[4] = f64::NAN;
        assert!(quantize(&x, &c, &inv).is_none());
        x[4] = Z_LIMIT;
        assert!(quantize(&x, &c, &inv).is_none());
        x[4] = -Z_LIMIT * 0.99;
        assert!(quantize(&x, &c, &inv).is_some());
        // Rounding to nearest, ties to even, at the 2^-28 resolution.
        let lsb = 1.0 / ONE;
        for (z, q) in [
            (2.4 * lsb, 2),
            (2.6 * lsb, 3),
            (2.5 * lsb, 2),
            (3.5 * lsb, 4),
            (-2.6 * lsb, -3),
        ] {
            x = [0.0; 6];
            x[0] = z;
            assert_eq!(quantize(&x, &c, &inv).unwrap()[0], q, "{z}");
        }
    }

    #[test]
    fn fixed_point_rounding_matches_round_ties_even() {
        // Independent check: libm's round-ties-even of z 2^28, over magnitudes from
        // the resolution up to the range limit, both signs, and exact ties.
        let mut z = 1.0 / ONE;
        while z < Z_LIMIT {
            for v in [z, -z, z * 1.37, -z * 2.91, z + 0.5 / ONE, -(z + 0.5 / ONE)] {
                if v.abs() < Z_LIMIT {
                    assert_eq!(fixed(v), (v * ONE).round_ties_even() as i64, "{v}");
                }
            }
            z *= 1.618;
        }
        assert_eq!(fixed(0.0), 0);
        assert_eq!(fixed(-0.0), 0);
    }

    #[test]
    fn merge_checks_node_and_centre_and_stats_need_two() {
        let a = NodeSums::empty(1, Vec6::zeros(), [1.0; 6]);
        let mut b = NodeSums::empty(2, Vec6::zeros(), [1.0; 6]);
        assert!(b.merge(&a).is_err());
        let mut c = NodeSums::empty(1, Vec6::repeat(1.0), [1.0; 6]);
        assert!(c.merge(&a).is_err());
        let mut d = NodeSums::empty(1, Vec6::zeros(), [1.0; 6]);
        d.add(&[1; 6], false, false);
        assert!(d.stats().is_err());
        let json = serde_json::to_string(&d).unwrap();
        let back: NodeSums = serde_json::from_str(&json).unwrap();
        assert_eq!(back, d);
    }
}
