//! The Monte Carlo run: particles from N(mu0, P0) through the SDE of
//! [`super::sde`] under the plan's feedback, node by node, with exact merge-able
//! statistics ([`super::sums`]) streamed out as soon as the particles reach a node.
//!
//! Choices the paper leaves open:
//! - Gains: K(t) linear in time between the node gains K_k and K_{k+1} (a causal
//!   realization of the first-order-hold policy).
//! - Reference: within interval k, mu(t) is integrated by the same RK4 (augmented
//!   with the particles) from the plan's mean at node k, so each interval restarts
//!   on the plan and the feedback sees the reference the plan assumed.
//! - Statistics: at node k the particles are centred on the plan's mean and scaled
//!   by the plan's standard deviations before the exact fixed-point sums.
//! - Violations: the ball ||r - r_c,k|| <= r_min and the tangent half-space of that
//!   ball facing the plan's mean position at node k (the half-space the Gaussian
//!   plan linearizes about, so the monitor compares like with like). When the plan's
//!   mean sits exactly on the chaser no half-space exists and its count is zero.
//! - Divergence: a particle whose deviation leaves 2^20 planned sigmas or becomes
//!   non-finite at a node is counted as diverged from then on, stops contributing
//!   and is listed in the summary; it never poisons the statistics.
//! - Reproducibility: particle i's random stream depends on (seed, i) only
//!   ([`super::rng`]); the sums are exact integers; so any thread count and any split
//!   into shards (`shard` ranges whose sums are merged with [`NodeSums::merge`])
//!   give bit-identical statistics.
//! - Deviates ([`super::normal`]): particle i's k-th standard normal deviate is a
//!   function of (seed, i, k) only, and every particle draws the same sequence
//!   whatever the dynamics: its first six place it in N(mu0, P0) (through the
//!   Cholesky factor of P0), then three per substep (`brownian_refine` times
//!   three), for the velocity axes in order; `normal::Normals::new(seed, i)`
//!   regenerates particle i's deviates in its lane 0. The bridge areas of the
//!   substeps ([`super::sde`]) come from a second stream of the particle, that of
//!   particle i in a run seeded `rng::area_seed(seed)`: three per substep
//!   (`brownian_refine` times three), so the increments are the same with or
//!   without them.
//! - Snapshots: positions of the in-range particles among the shard's first
//!   `snapshot_cap` particles, at the nodes listed in `snapshot_nodes`.
//! - Clouds: the 6-D states of the in-range particles among the shard's first
//!   `cloud_cap` particles, with their run indices, at every node (the input of the
//!   k-NN estimate of the non-Gaussian part, `entropy::knn`). The same indices of a
//!   run with the same seed and `Dynamics::Linearized` (the shard
//!   0..cloud_cap alone suffices) are the same random draws through the linearized dynamics: an exactly
//!   Gaussian twin cloud (common random numbers, particle by particle).
//! - `brownian_refine` = r draws each substep's increment as the sum of r
//!   independent N(0, h/r) increments dW_m, and its bridge area as the sum of
//!   theirs plus (h/r) sum_m ((r + 1)/2 - m) dW_m (the area of the path they
//!   make): a run with s substeps and r = 2 follows exactly the Brownian paths of
//!   a run with 2s substeps and r = 1 (convergence check). Production runs use
//!   r = 1.
//! - Re-plans ([`run_schedule`]): a run may follow one plan up to node f and a
//!   re-plan of nodes f..N-1 from there on (`steering::replan`). The particles and
//!   their streams are the same whatever the gains (the k-th deviate is a function
//!   of (seed, i, k)), so resuming at node f is a run of the whole schedule whose
//!   nodes before f are not reported: it re-simulates them, keeping no particle
//!   states, and the nodes from f on are bit for bit those of a run that switched
//!   gains at f without stopping. Interval k..k+1 and node k's tally use the plan
//!   of the newest segment starting at or before k, so node f is measured against
//!   the re-plan's P_f.

use std::ops::Range;

use rayon::prelude::*;

use crate::dynamics::Cr3bp;
use crate::error::{Error, Result};
use crate::linalg::{Vec3, Vec6};
use crate::montecarlo::normal::Normals;
use crate::montecarlo::rng::area_seed;
use crate::montecarlo::sde::{interval_stages, substep, Dynamics, Feedback, Soa, Substep, LANES};
use crate::montecarlo::sums::{
    add_split, split, split_small, widen, NodeSums, SplitBlocks, LANE_BLOCKS, MAX_PARTICLES,
    SMALL_Z, Z_LIMIT,
};
use crate::montecarlo::NodeStats;
use crate::risk::keepout::{HalfSpace, KeepOut};
use crate::steering::{Plan, PlanNode};

/// Blocks of particles per parallel task (one batch of the exact tally).
const CHUNK_BLOCKS: usize = LANE_BLOCKS;
/// Diverged particles listed individually in the summary.
const MAX_LISTED: usize = 1000;

/// Settings of one run (or of one shard of a run).
#[derive(Debug, Clone, PartialEq)]
pub struct McConfig {
    /// Particles in the whole run (all shards).
    pub particles: usize,
    /// Seed of the run; particle i's stream depends on (seed, i) only.
    pub seed: u64,
    /// RK4 substeps per interval.
    pub substeps: usize,
    /// Gaussian draws summed per substep increment (1 in production, see module docs).
    pub brownian_refine: usize,
    /// Drift the particles follow.
    pub dynamics: Dynamics,
    /// Nodes at which to return particle positions.
    pub snapshot_nodes: Vec<usize>,
    /// Most particles per snapshot (the shard's first ones).
    pub snapshot_cap: usize,
    /// Particles whose 6-D states are returned at every node (the shard's first
    /// ones); 0 for none.
    pub cloud_cap: usize,
    /// Particle indices this call simulates, within 0..particles.
    pub shard: Range<usize>,
    /// Use the AVX2+FMA build of the step when the CPU has it (bit-identical
    /// results; off only to compare the two builds: the portable one is slow,
    /// its fma being software).
    pub simd: bool,
}

impl McConfig {
    /// A whole run of `particles` particles: 8 RK4 substeps per interval (not the
    /// scenario's: use [`McConfig::from_scenario`] for a run as `klguard run` makes
    /// it), nonlinear dynamics, no snapshots, snapshots of at most 2000 particles, no
    /// clouds, every particle in one shard.
    pub fn new(particles: usize, seed: u64) -> Self {
        McConfig {
            particles,
            seed,
            substeps: 8,
            brownian_refine: 1,
            dynamics: Dynamics::Nonlinear,
            snapshot_nodes: Vec::new(),
            snapshot_cap: 2000,
            cloud_cap: 0,
            shard: 0..particles,
            simd: true,
        }
    }

    /// The run of a scenario with the settings `klguard run` uses: the scenario's
    /// `[montecarlo]` particles, seed, substeps and snapshot nodes (sorted, without
    /// repeats), the nonlinear dynamics, snapshots of at most 2000 particles, no
    /// clouds (set `cloud_cap` to [`crate::scenario::MonitorSettings::knn_cloud`] for
    /// the monitor's k-NN estimate), one shard.
    ///
    /// ```
    /// let s = klguard::Scenario::paper(klguard::scenario::PaperCase::Sigma5e6);
    /// let cfg = klguard::montecarlo::McConfig::from_scenario(&s);
    /// assert_eq!((cfg.particles, cfg.substeps), (4000, 4));
    /// assert_eq!(cfg.snapshot_nodes, [0, 74, 127]);
    /// ```
    pub fn from_scenario(scenario: &crate::scenario::Scenario) -> Self {
        let mc = &scenario.montecarlo;
        let mut snapshot_nodes = mc.snapshot_nodes.clone();
        snapshot_nodes.sort_unstable();
        snapshot_nodes.dedup();
        McConfig {
            substeps: mc.substeps,
            snapshot_nodes,
            ..McConfig::new(mc.particles, mc.seed)
        }
    }
}

/// What a run delivers at each node, as soon as the particles reach it.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeReport {
    /// Mean, covariance and violation counts of this shard's particles.
    pub stats: NodeStats,
    /// The exact sums behind `stats`, to merge with other shards.
    pub sums: NodeSums,
    /// Particle positions, at the requested nodes.
    pub snapshot: Option<Vec<Vec3>>,
    /// The first `cloud_cap` particles' states (None when `cloud_cap` is 0).
    pub cloud: Option<Cloud>,
}

/// The 6-D states of some particles at one node.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cloud {
    /// Run index of each particle, increasing (diverged particles are left out).
    pub index: Vec<u32>,
    /// Its state [x, y, z, vx, vy, vz], normalized units.
    pub states: Vec<Vec6>,
}

/// A particle that left the range of the statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Divergence {
    /// Particle index in the run.
    pub particle: usize,
    /// First node at which it was out of range or non-finite.
    pub node: usize,
}

/// The end of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct McSummary {
    /// Particles simulated by this call (the shard).
    pub particles: usize,
    pub nodes: usize,
    pub substeps: usize,
    /// Particle-substeps computed (particles x intervals x substeps).
    pub particle_substeps: u64,
    /// Particles diverged by the last node.
    pub diverged: u64,
    /// The first diverged particles (at most 1000), by particle index.
    pub divergences: Vec<Divergence>,
}

/// A block of particles with their random streams.
#[derive(Clone)]
struct Block {
    x: Soa,
    normals: Normals,
    /// The lanes' second streams: the deviates of the Brownian bridges' areas.
    areas: Normals,
    live: [bool; LANES],
    died: [u32; LANES],
    /// Run index of lane 0.
    first: usize,
    /// Lanes holding real particles (the last block may be partial).
    real: usize,
}

/// What the tally at one node needs.
struct NodeFrame {
    k: usize,
    center: [f64; 6],
    inv_scale: [f64; 6],
    keepout: KeepOut,
    half: Option<HalfSpace>,
}

/// The interval being integrated.
struct Interval<'a> {
    stages: &'a [Substep],
    h: f64,
    kick: f64,
    /// sigma_n sqrt(h_r^3 / 12), h_r = h / refine: the scale of a bridge's area.
    area: f64,
    /// sigma_n h_r^(3/2): the weight of the refined increments in a substep's area.
    cross: f64,
    refine: usize,
    dynamics: Dynamics,
    /// The gain entries the step multiplies (the same bits either way).
    feedback: Feedback,
    mu: f64,
    /// Use the AVX2+FMA build of the step (same results, faster).
    avx2: bool,
}

/// Whether the running CPU can take the AVX2+FMA path.
pub(crate) fn avx2_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl Block {
    /// Lanes `0..real` start at mean0 + chol xi, xi the particle's first six
    /// deviates; the others (past the shard's end) sit at mean0 and are never counted.
    fn new(
        first: usize,
        real: usize,
        seed: u64,
        mean0: &Vec6,
        chol: &crate::linalg::Mat6,
        avx2: bool,
    ) -> Self {
        let mut normals = Normals::new(seed, first as u64);
        let mut xi = [[0.0; LANES]; 6];
        if avx2 {
            normals.fill(&mut xi);
        } else {
            normals.fill_portable(&mut xi);
        }
        let mut x = [[0.0; LANES]; 6];
        for l in 0..LANES {
            let dx = if l < real {
                chol * Vec6::from_fn(|i, _| xi[i][l])
            } else {
                Vec6::zeros()
            };
            for i in 0..6 {
                x[i][l] = mean0[i] + dx[i];
            }
        }
        Block {
            x,
            normals,
            areas: Normals::new(area_seed(seed), first as u64),
            live: std::array::from_fn(|l| l < real),
            died: [u32::MAX; LANES],
            first,
            real,
        }
    }

    /// One substep of the block: its next Brownian increments, then the step.
    /// Every lane draws its deviates, counted or not, so a particle's k-th deviate
    /// does not depend on its neighbours (or on the dynamics).
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // lane index into several arrays
    fn substep<const AVX2: bool>(&mut self, st: &Substep, iv: &Interval) {
        let mut z = [[0.0; LANES]; 3];
        let mut za = [[0.0; LANES]; 3];
        self.draw::<AVX2>(&mut z);
        self.areas.fill_with::<AVX2>(&mut za);
        let mut kick = [[0.0; LANES]; 3];
        let mut area = [[0.0; LANES]; 3];
        if iv.refine > 1 {
            // r increments of length h_r make one of length h: its area is the sum of
            // theirs plus h_r ((r + 1) / 2 - m) dW_m for the m-th (module docs).
            let r = iv.refine as f64;
            let mut w = [[0.0; LANES]; 3];
            for a in 0..3 {
                for l in 0..LANES {
                    w[a][l] = 0.5 * (r - 1.0) * z[a][l];
                }
            }
            for m in 2..=iv.refine {
                let mut more = [[0.0; LANES]; 3];
                let mut more_a = [[0.0; LANES]; 3];
                self.draw::<AVX2>(&mut more);
                self.areas.fill_with::<AVX2>(&mut more_a);
                let c = 0.5 * (r + 1.0) - m as f64;
                for a in 0..3 {
                    for l in 0..LANES {
                        z[a][l] += more[a][l];
                        za[a][l] += more_a[a][l];
                        w[a][l] += c * more[a][l];
                    }
                }
            }
            for a in 0..3 {
                for l in 0..LANES {
                    area[a][l] = iv.cross * w[a][l];
                }
            }
        }
        for a in 0..3 {
            for l in 0..LANES {
                kick[a][l] = iv.kick * z[a][l];
                area[a][l] = iv.area.mul_add(za[a][l], area[a][l]);
            }
        }
        substep(
            iv.dynamics,
            iv.feedback,
            iv.mu,
            st,
            iv.h,
            &kick,
            &area,
            &mut self.x,
        );
    }

    /// The next deviates; AVX2 = true only inside `advance_avx2` (inlined there).
    #[inline(always)]
    fn draw<const AVX2: bool>(&mut self, z: &mut [[f64; LANES]]) {
        self.normals.fill_with::<AVX2>(z);
    }

    /// The block's part of a node's tally: counts and violations into `acc`,
    /// out-of-range particles retired, and the split fixed-point deviations of the
    /// counted lanes into `h`, `lo` (zero for the others) for [`add_split`], or
    /// split by [`split_small`] when every lane's deviations are below
    /// [`SMALL_Z`] (the return value). By component over the lanes, so the
    /// arithmetic vectorizes.
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // lane index into several arrays
    fn deviations(
        &mut self,
        f: &NodeFrame,
        acc: &mut NodeSums,
        h: &mut [[f64; LANES]; 6],
        lo: &mut [[f64; LANES]; 6],
        q: &mut [[f64; LANES]; 6],
    ) -> bool {
        let mut in_range = [true; LANES];
        let mut small = [true; LANES];
        // The small split first (nearly every block), the general one again for
        // the rest.
        for i in 0..6 {
            for l in 0..LANES {
                let z = (self.x[i][l] - f.center[i]) * f.inv_scale[i];
                // False for NaN too: a non-finite deviation is out of range.
                in_range[l] &= z.abs() < Z_LIMIT;
                small[l] &= z.abs() < SMALL_Z;
                (q[i][l], h[i][l], lo[i][l]) = split_small(z);
            }
        }
        let small = small == [true; LANES];
        if !small {
            for i in 0..6 {
                for l in 0..LANES {
                    let z = (self.x[i][l] - f.center[i]) * f.inv_scale[i];
                    (h[i][l], lo[i][l]) = split(z);
                }
            }
        }
        // The violation tests of every lane at once, as `KeepOut::violates_ball` and
        // `HalfSpace::violates` compute them (the same products and sums in the same
        // order, so the same bits): ((d0 d0 + d1 d1) + d2 d2 <= r^2, (a0 x0 + a1 x1)
        // + a2 x2 > b; a test checks them against those functions.
        let (c, rr) = (&f.keepout.center, f.keepout.radius * f.keepout.radius);
        let mut ball = [false; LANES];
        for l in 0..LANES {
            let d = [
                self.x[0][l] - c[0],
                self.x[1][l] - c[1],
                self.x[2][l] - c[2],
            ];
            ball[l] = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= rr;
        }
        let mut half = [false; LANES];
        if let Some(hs) = &f.half {
            for l in 0..LANES {
                half[l] =
                    hs.a[0] * self.x[0][l] + hs.a[1] * self.x[1][l] + hs.a[2] * self.x[2][l] > hs.b;
            }
        }
        let counted: [bool; LANES] =
            std::array::from_fn(|l| l < self.real && self.live[l] && in_range[l]);
        for l in 0..LANES {
            acc.violations_ball += u64::from(counted[l] & ball[l]);
            acc.violations_halfspace += u64::from(counted[l] & half[l]);
        }
        if counted == [true; LANES] {
            acc.count += LANES as u64;
            return small;
        }
        for l in 0..LANES {
            if l < self.real {
                if !self.live[l] {
                    acc.diverged += 1;
                } else if !in_range[l] {
                    self.live[l] = false;
                    self.died[l] = f.k as u32;
                    acc.diverged += 1;
                    // A harmless finite state, so the lane computes nothing odd.
                    for i in 0..6 {
                        self.x[i][l] = f.center[i];
                    }
                }
            }
            if counted[l] {
                acc.count += 1;
            } else {
                for i in 0..6 {
                    h[i][l] = 0.0;
                    lo[i][l] = 0.0;
                    q[i][l] = 0.0;
                }
            }
        }
        small
    }
}

/// The sums of a chunk of blocks at a node (and the retirement of its
/// out-of-range particles), with AVX2 when the CPU has it (exact integer sums:
/// the same either way).
#[inline]
fn tally(
    chunk: &mut [Block],
    f: &NodeFrame,
    empty: NodeSums,
    avx2: bool,
    split: &mut SplitBlocks,
) -> NodeSums {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` is set only when the running CPU reports AVX2 and FMA.
        return unsafe { tally_avx2(chunk, f, empty, split) };
    }
    let _ = avx2;
    tally_body::<false>(chunk, f, empty, split)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tally_avx2(
    chunk: &mut [Block],
    f: &NodeFrame,
    empty: NodeSums,
    split: &mut SplitBlocks,
) -> NodeSums {
    tally_body::<true>(chunk, f, empty, split)
}

/// `split` is scratch: every entry the sums read is written first (the counted
/// lanes' deviations, zeros elsewhere), so it is reused from task to task rather
/// than zeroed for each chunk.
#[inline(always)]
fn tally_body<const AVX2: bool>(
    chunk: &mut [Block],
    f: &NodeFrame,
    empty: NodeSums,
    split: &mut SplitBlocks,
) -> NodeSums {
    let mut acc = empty;
    for part in chunk.chunks_mut(LANE_BLOCKS) {
        let mut small = [true; LANE_BLOCKS];
        for (b, blk) in part.iter_mut().enumerate() {
            small[b] = blk.deviations(
                f,
                &mut acc,
                &mut split.h[b],
                &mut split.l[b],
                &mut split.q[b],
            );
        }
        // A short last batch: the blocks it lacks count nothing.
        for b in part.len()..LANE_BLOCKS {
            split.h[b] = [[0.0; LANES]; 6];
            split.l[b] = [[0.0; LANES]; 6];
            split.q[b] = [[0.0; LANES]; 6];
        }
        let all_small = small == [true; LANE_BLOCKS];
        if !all_small {
            // Rare (a particle beyond SMALL_Z sigmas in the batch): the small
            // blocks take the general split, the same integers.
            for (b, _) in small.iter().enumerate().filter(|(_, &s)| s) {
                widen(&split.q[b], &mut split.h[b], &mut split.l[b]);
            }
        }
        add_split(&mut acc, split, all_small, AVX2);
    }
    acc
}

/// Integrate a chunk of blocks over one interval, with AVX2 when the CPU has it.
/// Substep-major: consecutive substeps are of different blocks, independent of
/// each other, so the CPU overlaps one block's long dependency chain (square roots
/// and divisions of the gravity) with the next block's work.
#[inline]
fn advance(chunk: &mut [Block], iv: &Interval) {
    #[cfg(target_arch = "x86_64")]
    if iv.avx2 {
        // SAFETY: `iv.avx2` is set only when the running CPU reports AVX2 and FMA.
        unsafe { advance_avx2(chunk, iv) };
        return;
    }
    advance_body::<false>(chunk, iv);
}

/// The same code compiled for AVX2 and FMA (4 lanes per instruction instead of 2,
/// hardware fma). The step uses only correctly rounded operations (fma included)
/// and integer operations, so every result is the same as on the portable path.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn advance_avx2(chunk: &mut [Block], iv: &Interval) {
    advance_body::<true>(chunk, iv);
}

#[inline(always)]
fn advance_body<const AVX2: bool>(chunk: &mut [Block], iv: &Interval) {
    for st in iv.stages {
        for b in chunk.iter_mut() {
            b.substep::<AVX2>(st, iv);
        }
    }
}

fn bad(what: impl Into<String>, reason: impl Into<String>) -> Error {
    Error::input(what, reason)
}

/// Check everything the run relies on; returns the Cholesky factor of P0.
fn validate(
    plan: &Plan,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
) -> Result<crate::linalg::Mat6> {
    let n = plan.nodes.len();
    if n < 2 {
        return Err(bad(
            "plan.nodes",
            format!("{n} node(s): a run needs at least 2"),
        ));
    }
    if !(plan.mu > 0.0 && plan.mu <= 0.5) {
        return Err(bad("plan.mu", format!("{} is not in (0, 0.5]", plan.mu)));
    }
    if !(plan.sigma_n >= 0.0 && plan.sigma_n.is_finite()) {
        return Err(bad(
            "plan.sigma_n",
            format!("{} is not finite and >= 0", plan.sigma_n),
        ));
    }
    for (k, node) in plan.nodes.iter().enumerate() {
        let w = |f: &str| format!("plan.nodes[{k}].{f}");
        if node.k != k {
            return Err(bad(w("k"), format!("is {}, expected {k}", node.k)));
        }
        if !node.t.is_finite() || (k > 0 && node.t <= plan.nodes[k - 1].t) {
            return Err(bad(
                w("t"),
                format!("{} is not finite and increasing", node.t),
            ));
        }
        if node.mean.iter().any(|v| !v.is_finite()) {
            return Err(bad(w("mean"), "has a non-finite entry"));
        }
        if node.gain.iter().any(|v| !v.is_finite()) {
            return Err(bad(w("gain"), "has a non-finite entry"));
        }
        if node.cov.iter().any(|v| !v.is_finite()) {
            return Err(bad(w("cov"), "has a non-finite entry"));
        }
        if let Some(i) = (0..6).find(|&i| node.cov[(i, i)] <= 0.0) {
            return Err(bad(
                w("cov"),
                format!("diagonal entry {i} is {} (must be > 0)", node.cov[(i, i)]),
            ));
        }
    }
    if chaser.len() != n {
        return Err(bad(
            "chaser",
            format!("{} positions for {n} nodes", chaser.len()),
        ));
    }
    if let Some(k) = chaser.iter().position(|c| c.iter().any(|v| !v.is_finite())) {
        return Err(bad(format!("chaser[{k}]"), "has a non-finite entry"));
    }
    if !(r_min > 0.0 && r_min.is_finite()) {
        return Err(bad("r_min", format!("{r_min} is not finite and > 0")));
    }
    if cfg.particles < 2 || cfg.particles as u64 > MAX_PARTICLES {
        return Err(bad(
            "particles",
            format!("{} is not in 2..={MAX_PARTICLES}", cfg.particles),
        ));
    }
    if cfg.shard.end > cfg.particles || cfg.shard.len() < 2 {
        return Err(bad(
            "shard",
            format!(
                "{:?} must hold at least 2 particles within 0..{}",
                cfg.shard, cfg.particles
            ),
        ));
    }
    if cfg.substeps == 0 {
        return Err(bad("substeps", "must be at least 1"));
    }
    if cfg.brownian_refine == 0 {
        return Err(bad("brownian_refine", "must be at least 1"));
    }
    if let Some(&k) = cfg.snapshot_nodes.iter().find(|&&k| k >= n) {
        return Err(bad(
            "snapshot_nodes",
            format!("node {k} is beyond the last node {}", n - 1),
        ));
    }
    let p0 = plan.nodes[0].cov;
    if (p0 - p0.transpose()).amax() > 1e-12 * p0.amax() {
        return Err(bad("plan.nodes[0].cov", "is not symmetric"));
    }
    p0.cholesky().map(|c| c.l()).ok_or_else(|| {
        bad(
            "plan.nodes[0].cov",
            "is not positive definite (no Cholesky factor)",
        )
    })
}

fn frame(node: &PlanNode, k: usize, chaser: &[Vec3], r_min: f64) -> (NodeFrame, NodeSums) {
    let scale: [f64; 6] = std::array::from_fn(|i| node.cov[(i, i)].sqrt());
    let keepout = KeepOut {
        center: chaser[k],
        radius: r_min,
    };
    let mean_r = Vec3::new(node.mean[0], node.mean[1], node.mean[2]);
    let f = NodeFrame {
        k,
        center: std::array::from_fn(|i| node.mean[i]),
        inv_scale: std::array::from_fn(|i| 1.0 / scale[i]),
        keepout,
        half: keepout.tangent_halfspace(&mean_r),
    };
    (f, NodeSums::empty(k, node.mean, scale))
}

/// One plan of a run's schedule: `plan` holds nodes `first`..N-1 (its node i has
/// k = first + i), as a re-plan does; the first segment is the whole plan.
#[derive(Debug, Clone, Copy)]
pub struct Segment<'a> {
    pub first: usize,
    pub plan: &'a Plan,
}

/// The segments in force: the node of the newest segment starting at or before `k`.
fn node_at<'a>(segments: &[Segment<'a>], k: usize) -> &'a PlanNode {
    let s = segments
        .iter()
        .rev()
        .find(|s| s.first <= k)
        .unwrap_or(&segments[0]);
    &s.plan.nodes[k - s.first]
}

/// Check the segments after the first against it: increasing first nodes, each a
/// plan of nodes first..N-1 at the first plan's times, with finite entries, the
/// same dynamics.
fn validate_segments(segments: &[Segment]) -> Result<()> {
    let Some(base) = segments.first() else {
        return Err(bad("schedule", "no plan"));
    };
    if base.first != 0 {
        return Err(bad(
            "schedule[0].first",
            format!("is {}: the first plan starts at node 0", base.first),
        ));
    }
    let n = base.plan.nodes.len();
    for (i, pair) in segments.windows(2).enumerate() {
        let (prev, seg) = (pair[0], pair[1]);
        let w = |f: &str| format!("schedule[{}].{f}", i + 1);
        if seg.first <= prev.first || seg.first + 1 >= n {
            return Err(bad(
                w("first"),
                format!(
                    "node {} must follow node {} and leave an interval before node {}",
                    seg.first,
                    prev.first,
                    n - 1
                ),
            ));
        }
        if seg.plan.nodes.len() != n - seg.first {
            return Err(bad(
                w("plan.nodes"),
                format!(
                    "{} nodes, expected {} (nodes {}..{})",
                    seg.plan.nodes.len(),
                    n - seg.first,
                    seg.first,
                    n - 1
                ),
            ));
        }
        if seg.plan.mu != base.plan.mu || seg.plan.sigma_n != base.plan.sigma_n {
            return Err(bad(w("plan"), "mu or sigma_n differ from the first plan's"));
        }
        for (j, node) in seg.plan.nodes.iter().enumerate() {
            let k = seg.first + j;
            let wk = |f: &str| w(&format!("plan.nodes[{j}].{f}"));
            if node.k != k {
                return Err(bad(wk("k"), format!("is {}, expected {k}", node.k)));
            }
            if node.t != base.plan.nodes[k].t {
                return Err(bad(
                    wk("t"),
                    format!(
                        "{} is not the first plan's time {}",
                        node.t, base.plan.nodes[k].t
                    ),
                ));
            }
            let mut finite = node
                .mean
                .iter()
                .chain(node.gain.iter())
                .chain(node.cov.iter());
            if !finite.all(|v| v.is_finite()) {
                return Err(bad(wk("mean, gain, cov"), "has a non-finite entry"));
            }
            if let Some(i) = (0..6).find(|&i| node.cov[(i, i)] <= 0.0) {
                return Err(bad(
                    wk("cov"),
                    format!("diagonal entry {i} is {} (must be > 0)", node.cov[(i, i)]),
                ));
            }
        }
    }
    Ok(())
}

/// Run the Monte Carlo of `plan` (or the shard `cfg.shard` of it) against the chaser
/// positions `chaser` (one per node, LU: [`Plan::chaser_positions`]) and keep-out
/// radius `r_min` (LU: [`crate::scenario::Scenario::keep_out_lu`]). See
/// [`crate::montecarlo`] for an example.
///
/// `on_node` receives node k's report as soon as all particles reached it, in
/// order k = 0..N-1; `on_progress(done, total)` follows each node. Runs on the
/// current rayon pool (install a pool to choose the thread count).
pub fn run(
    plan: &Plan,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
    on_node: impl FnMut(NodeReport),
    on_progress: impl FnMut(usize, usize),
) -> Result<McSummary> {
    let whole = [Segment { first: 0, plan }];
    run_schedule(&whole, 0, chaser, r_min, cfg, on_node, on_progress)
}

/// [`run`] through a schedule of plans (module docs, re-plans): the first segment's
/// plan from node 0, each later one from its first node on; reports the nodes from
/// `report_from` on (`on_progress(done, total)` counts those), the earlier ones are
/// simulated only. A run resumed at a re-plan's first node f is
/// `run_schedule(&[old, new], f, ..)`.
pub fn run_schedule(
    segments: &[Segment],
    report_from: usize,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
    on_node: impl FnMut(NodeReport),
    on_progress: impl FnMut(usize, usize),
) -> Result<McSummary> {
    run_with(
        segments,
        report_from,
        chaser,
        r_min,
        cfg,
        true,
        on_node,
        on_progress,
    )
}

/// [`run_schedule`], taking [`Feedback::Planar`] where the gains allow it only when
/// `planar` (false: the full product everywhere, to compare the two).
#[allow(clippy::too_many_arguments)]
pub(super) fn run_with(
    segments: &[Segment],
    report_from: usize,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
    planar: bool,
    mut on_node: impl FnMut(NodeReport),
    mut on_progress: impl FnMut(usize, usize),
) -> Result<McSummary> {
    validate_segments(segments)?;
    let plan = segments[0].plan;
    let chol = validate(plan, chaser, r_min, cfg)?;
    let n_nodes = plan.nodes.len();
    if report_from >= n_nodes {
        return Err(bad(
            "report_from",
            format!("node {report_from} is beyond the last node {}", n_nodes - 1),
        ));
    }
    let model = Cr3bp::new(plan.mu);
    let shard = cfg.shard.clone();
    let n_part = shard.len();
    let mean0 = plan.nodes[0].mean;
    let avx2 = cfg.simd && avx2_available();
    let mut blocks: Vec<Block> = (0..n_part.div_ceil(LANES))
        .into_par_iter()
        .map(|b| {
            let first = shard.start + b * LANES;
            Block::new(
                first,
                (shard.end - first).min(LANES),
                cfg.seed,
                &mean0,
                &chol,
                avx2,
            )
        })
        .collect();

    let mut emit = |k: usize, sums: NodeSums, blocks: &[Block]| -> Result<()> {
        if k < report_from {
            return Ok(());
        }
        let stats = sums.stats()?;
        let snapshot = cfg.snapshot_nodes.contains(&k).then(|| {
            let cap = cfg.snapshot_cap.min(n_part);
            let mut pos = Vec::with_capacity(cap);
            for b in blocks.iter().take(cap.div_ceil(LANES)) {
                for l in 0..b.real.min(cap - (b.first - shard.start)) {
                    if b.live[l] {
                        pos.push(Vec3::new(b.x[0][l], b.x[1][l], b.x[2][l]));
                    }
                }
            }
            pos
        });
        let cloud = (cfg.cloud_cap > 0).then(|| {
            let cap = cfg.cloud_cap.min(n_part);
            let mut c = Cloud {
                index: Vec::with_capacity(cap),
                states: Vec::with_capacity(cap),
            };
            for b in blocks.iter().take(cap.div_ceil(LANES)) {
                for l in 0..b.real.min(cap - (b.first - shard.start)) {
                    if b.live[l] {
                        c.index.push((b.first + l) as u32);
                        c.states.push(Vec6::from_fn(|i, _| b.x[i][l]));
                    }
                }
            }
            c
        });
        on_node(NodeReport {
            stats,
            sums,
            snapshot,
            cloud,
        });
        on_progress(k + 1 - report_from, n_nodes - report_from);
        Ok(())
    };

    let (f0, empty0) = frame(node_at(segments, 0), 0, chaser, r_min);
    let sums0 = blocks
        .par_chunks_mut(CHUNK_BLOCKS)
        .map_init(SplitBlocks::default, |split, chunk| {
            tally(chunk, &f0, empty0, avx2, split)
        })
        .reduce(
            || empty0,
            |mut a, b| {
                a.absorb(&b);
                a
            },
        );
    emit(0, sums0, &blocks)?;

    let mut stages: Vec<Substep> = Vec::with_capacity(cfg.substeps);
    for k in 0..n_nodes - 1 {
        // The interval's plan is the one in force at its start: a re-plan from node
        // k + 1 takes over only after the particles reach that node.
        let (a, b) = match segments.iter().rev().find(|s| s.first <= k) {
            Some(s) => (&s.plan.nodes[k - s.first], &s.plan.nodes[k + 1 - s.first]),
            None => (&plan.nodes[k], &plan.nodes[k + 1]),
        };
        let h = (b.t - a.t) / cfg.substeps as f64;
        let hr = h / cfg.brownian_refine as f64;
        interval_stages(
            &model,
            &a.mean,
            &a.gain,
            &b.gain,
            cfg.substeps,
            h,
            &mut stages,
        );
        let iv = Interval {
            stages: &stages,
            h,
            kick: 0.5 * plan.sigma_n * hr.sqrt(),
            area: plan.sigma_n * (hr * hr * hr / 12.0).sqrt(),
            cross: plan.sigma_n * hr * hr.sqrt(),
            refine: cfg.brownian_refine,
            dynamics: cfg.dynamics,
            feedback: if planar {
                Feedback::for_stages(&stages)
            } else {
                Feedback::Full
            },
            mu: plan.mu,
            avx2,
        };
        let (f, empty) = frame(node_at(segments, k + 1), k + 1, chaser, r_min);
        let sums = blocks
            .par_chunks_mut(CHUNK_BLOCKS)
            .map_init(SplitBlocks::default, |split, chunk| {
                advance(chunk, &iv);
                tally(chunk, &f, empty, avx2, split)
            })
            .reduce(
                || empty,
                |mut a, b| {
                    a.absorb(&b);
                    a
                },
            );
        emit(k + 1, sums, &blocks)?;
    }

    let mut divergences = Vec::new();
    let mut diverged = 0u64;
    for b in &blocks {
        for l in 0..b.real {
            if !b.live[l] {
                diverged += 1;
                if divergences.len() < MAX_LISTED {
                    divergences.push(Divergence {
                        particle: b.first + l,
                        node: b.died[l] as usize,
                    });
                }
            }
        }
    }
    Ok(McSummary {
        particles: n_part,
        nodes: n_nodes,
        substeps: cfg.substeps,
        particle_substeps: (n_part * (n_nodes - 1) * cfg.substeps) as u64,
        diverged,
        divergences,
    })
}

/// Merge the per-node sums of several shards (each a full list over the nodes, in
/// node order) into the whole run's sums; exact, so the result is bit-identical to
/// an unsharded run.
pub fn merge_shards(shards: &[Vec<NodeSums>]) -> Result<Vec<NodeSums>> {
    let Some((first, rest)) = shards.split_first() else {
        return Err(bad("shards", "no shard to merge"));
    };
    let mut total = first.clone();
    for (s, shard) in rest.iter().enumerate() {
        if shard.len() != total.len() {
            return Err(bad(
                format!("shards[{}]", s + 1),
                format!("{} nodes, expected {}", shard.len(), total.len()),
            ));
        }
        for (t, x) in total.iter_mut().zip(shard) {
            t.merge(x)?;
        }
    }
    Ok(total)
}

#[cfg(test)]
mod tally_tests {
    use super::*;
    use crate::montecarlo::sums::quantize;

    /// The block tally (both builds) against the particle-by-particle reference:
    /// `quantize` and `NodeSums::add` on each lane, with a partial block, a dead
    /// lane, NaN and out-of-range lanes, at several centres and scales; block by
    /// block and accumulated over all the blocks (the lanes flushing every
    /// `LANE_BLOCKS`), including runs of blocks at the edge of the range, where the
    /// lane sums reach their largest.
    /// Scratch for the tally holding NaN everywhere: a sum that read an entry the
    /// tally did not write first would be NaN, not the expected integers.
    fn dirty() -> SplitBlocks {
        let mut s = SplitBlocks::default();
        for block in s.h.iter_mut().chain(s.l.iter_mut()).chain(s.q.iter_mut()) {
            *block = [[f64::NAN; LANES]; 6];
        }
        s
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // lane index into several arrays
    fn block_tally_equals_particle_by_particle_sums() {
        let mut draws = Normals::new(5, 0);
        let center = [1.0, -0.5, 0.25, 0.01, -0.02, 0.03];
        let scale = [1e-5, 2e-5, 3e-6, 1e-4, 5e-5, 7e-5];
        let keepout = KeepOut {
            center: Vec3::new(1.0 + 2e-5, -0.5, 0.25),
            radius: 2.5e-5,
        };
        let f = NodeFrame {
            k: 3,
            center,
            inv_scale: std::array::from_fn(|i| 1.0 / scale[i]),
            keepout,
            half: keepout.tangent_halfspace(&Vec3::new(center[0], center[1], center[2])),
        };
        let empty = NodeSums::empty(3, Vec6::from_column_slice(&center), scale);
        let mut seen = [0u64; 4];
        let mut running_want = empty;
        let mut all = Vec::new();
        let (mut narrow_want, mut narrow) = (empty, Vec::new());
        for trial in 0..200 {
            let real = if trial % 5 == 0 { 3 + trial % 5 } else { LANES };
            let mut b = Block::new(
                0,
                real,
                1,
                &Vec6::zeros(),
                &crate::linalg::Mat6::zeros(),
                false,
            );
            // Wide deviations (up to ~1e5 sigma) so the products use the high bits;
            // narrow ones (below SMALL_Z sigmas in every lane) for the short path.
            let wide = match trial % 3 {
                0 => 1e5,
                1 => 3.0,
                _ => 0.5,
            };
            let narrow_only = trial % 3 == 2 && trial % 7 != 1 && !(100..140).contains(&trial);
            let mut z = [[0.0; LANES]; 6];
            draws.fill(&mut z);
            for i in 0..6 {
                for l in 0..LANES {
                    b.x[i][l] = center[i] + scale[i] * wide * z[i][l];
                }
            }
            if trial % 7 == 1 {
                b.x[2][1] = f64::NAN;
                b.x[4][real - 1] = center[4] + scale[4] * 2.0 * Z_LIMIT;
                b.live[0] = false;
            }
            if (100..140).contains(&trial) {
                // Just inside the range, same sign in every lane and component.
                let sign = if trial % 2 == 0 { 1.0 } else { -1.0 };
                for i in 0..6 {
                    for l in 0..LANES {
                        b.x[i][l] = center[i] + sign * scale[i] * (Z_LIMIT - 1.0);
                    }
                }
            }
            let mut want = empty;
            let mut want_live = b.live;
            for l in 0..real {
                if !b.live[l] {
                    want.diverged += 1;
                    continue;
                }
                let x: [f64; 6] = std::array::from_fn(|i| b.x[i][l]);
                match quantize(&x, &f.center, &f.inv_scale) {
                    Some(q) => {
                        let r = Vec3::new(x[0], x[1], x[2]);
                        let half = f.half.is_some_and(|h| h.violates(&r));
                        want.add(&q, keepout.violates_ball(&r), half);
                    }
                    None => {
                        want.diverged += 1;
                        want_live[l] = false;
                    }
                }
            }
            running_want.absorb(&want);
            all.push(b.clone());
            if narrow_only {
                narrow_want.absorb(&want);
                narrow.push(b.clone());
            }
            for avx2 in [false, avx2_available()] {
                let mut c = [b.clone()];
                let got = tally(&mut c, &f, empty, avx2, &mut dirty());
                assert_eq!(got, want, "trial {trial}, avx2 {avx2}");
                assert_eq!(c[0].live, want_live, "trial {trial}");
            }
            seen[0] += want.count;
            seen[1] += want.diverged;
            seen[2] += want.violations_ball;
            seen[3] += want.violations_halfspace;
        }
        for avx2 in [false, avx2_available()] {
            let got = tally(&mut all.clone(), &f, empty, avx2, &mut dirty());
            assert_eq!(got, running_want, "all blocks in one chunk, avx2 {avx2}");
            // Batches of narrow blocks only: the short path throughout.
            assert!(narrow.len() >= 2 * LANE_BLOCKS, "{}", narrow.len());
            let got = tally(&mut narrow.clone(), &f, empty, avx2, &mut dirty());
            assert_eq!(got, narrow_want, "narrow blocks in one chunk, avx2 {avx2}");
        }
        // The cases exercised: counted, diverged and both kinds of violation.
        assert!(seen.iter().all(|&n| n > 0), "{seen:?}");
    }

    /// The lane-wise violation tests against `KeepOut::violates_ball` and
    /// `HalfSpace::violates` on positions within a few ulp of both boundaries
    /// (the ball's sphere and the tangent plane), where a different order of the
    /// products or sums would flip some of them.
    #[test]
    #[allow(clippy::needless_range_loop)] // lane index into several arrays
    fn lane_violation_tests_agree_with_the_keepout_functions() {
        let mut draws = Normals::new(9, 0);
        let center = [0.98, 0.002, -0.004, 0.0, 0.01, 0.0];
        let keepout = KeepOut {
            center: Vec3::new(0.98 + 3e-5, 0.002 - 1e-5, -0.004),
            radius: 2.9e-5,
        };
        let half = keepout.tangent_halfspace(&Vec3::new(center[0], center[1], center[2]));
        let hs = half.expect("the mean is off the chaser");
        let f = NodeFrame {
            k: 0,
            center,
            inv_scale: [1e4; 6],
            keepout,
            half,
        };
        let empty = NodeSums::empty(0, Vec6::from_column_slice(&center), [1e-4; 6]);
        let (mut agree, mut ties) = (0u64, [0u64; 4]);
        for trial in 0..4000 {
            let mut b = Block::new(
                0,
                LANES,
                1,
                &Vec6::zeros(),
                &crate::linalg::Mat6::zeros(),
                false,
            );
            let mut z = [[0.0; LANES]; 6];
            draws.fill(&mut z);
            for l in 0..LANES {
                let dir = Vec3::new(z[0][l], z[1][l], z[2][l]).normalize();
                let ulps = (l as f64) - 3.5 + (trial % 3) as f64;
                let r = if trial % 2 == 0 {
                    // On the sphere, scaled by a few ulp either way.
                    keepout.center + dir * (keepout.radius * (1.0 + ulps * f64::EPSILON))
                } else {
                    // On the tangent plane a^T r = b, moved a few ulp along a.
                    let along = dir - hs.a * hs.a.dot(&dir);
                    let p = keepout.center - hs.a * keepout.radius + along * 1e-5;
                    p + hs.a * ((hs.b - hs.a.dot(&p)) + ulps * f64::EPSILON * hs.b.abs())
                };
                for i in 0..6 {
                    b.x[i][l] = if i < 3 { r[i] } else { center[i] };
                }
            }
            let (mut ball, mut plane) = (0, 0);
            for l in 0..LANES {
                let r = Vec3::new(b.x[0][l], b.x[1][l], b.x[2][l]);
                ball += u64::from(keepout.violates_ball(&r));
                plane += u64::from(hs.violates(&r));
            }
            for avx2 in [false, avx2_available()] {
                let got = tally(&mut [b.clone()], &f, empty, avx2, &mut dirty());
                assert_eq!(got.count, LANES as u64, "trial {trial}");
                assert_eq!(got.violations_ball, ball, "trial {trial}, avx2 {avx2}");
                assert_eq!(
                    got.violations_halfspace, plane,
                    "trial {trial}, avx2 {avx2}"
                );
                agree += 1;
            }
            // Both outcomes near each boundary, so the ties are really exercised.
            let k = 2 * (trial % 2);
            ties[k] += u64::from(if k == 0 { ball } else { plane } > 0);
            ties[k + 1] += u64::from(if k == 0 { ball } else { plane } < LANES as u64);
        }
        assert!(agree >= 4000 && ties.iter().all(|&n| n > 100), "{ties:?}");
    }
}
