//! Statistical tests of the particles' standard normal deviates ([`super::normal`]):
//! moments, the distribution and its tails against the exact normal law, and
//! independence across lanes, particles, seeds and steps.
//!
//! Tolerances come from the sample sizes: every statistic is (asymptotically)
//! normal with a known standard error under the hypothesis, and each must lie
//! within 5 of them (two-sided probability 5.7e-7 of failing by chance; with the
//! few dozen statistics here, below 3e-5 for the whole file). Each check is first
//! shown to reject a generator with a realistic flaw at the same sample size.

use super::normal::Normals;
use super::sde::LANES;

/// Standard normal upper tail P(Z > t).
fn upper(t: f64) -> f64 {
    0.5 * libm::erfc(t / std::f64::consts::SQRT_2)
}

/// Deviates per particle drawn in each block (requested three at a time, as the
/// Brownian kicks are).
const PER_PARTICLE: usize = 30;

/// Streams `blocks` blocks of particles starting at particle 0: for each block its
/// rows of deviates, `rows[k][lane]` the lane's k-th deviate.
fn for_each_block(seed: u64, blocks: usize, mut f: impl FnMut(usize, &[[f64; LANES]])) {
    let mut rows = vec![[0.0; LANES]; PER_PARTICLE];
    for b in 0..blocks {
        let mut n = Normals::new(seed, (b * LANES) as u64);
        for kick in rows.chunks_mut(3) {
            n.fill(kick);
        }
        f(b, &rows);
    }
}

/// One-dimensional statistics of a sample: moments, tail counts, binned counts.
struct Marginal {
    n: f64,
    m: [f64; 4],
    tails: [(f64, u64); 8],
    bins: [u64; EDGES + 1],
    max_abs: f64,
}

/// Bin edges of the chi-square test: -4, -3.75, ..., 4 (plus the two tails).
const EDGES: usize = 33;
fn edge(e: usize) -> f64 {
    -4.0 + 0.25 * e as f64
}

impl Marginal {
    fn new() -> Self {
        Marginal {
            n: 0.0,
            m: [0.0; 4],
            tails: [1.0, 2.0, 3.0, 4.0, 4.5, 5.0, 5.5, 6.0].map(|t| (t, 0)),
            bins: [0; EDGES + 1],
            max_abs: 0.0,
        }
    }

    fn add(&mut self, z: f64) {
        self.n += 1.0;
        let z2 = z * z;
        self.m[0] += z;
        self.m[1] += z2;
        self.m[2] += z2 * z;
        self.m[3] += z2 * z2;
        let a = z.abs();
        if a > 1.0 {
            for (t, c) in &mut self.tails {
                *c += u64::from(a > *t);
            }
        }
        // Cell c >= 1 holds edge(c - 1) <= z < edge(c); cell 0 and EDGES the tails.
        let cell = if z < -4.0 {
            0
        } else {
            // Truncation is the floor here (the argument is >= 1).
            ((z + 4.0) * 4.0 + 1.0).min(EDGES as f64) as usize
        };
        self.bins[cell] += 1;
        self.max_abs = self.max_abs.max(z.abs());
    }

    /// (what, z-score) of every statistic; each must be within 5.
    fn scores(&self) -> Vec<(String, f64)> {
        let n = self.n;
        let e: Vec<f64> = self.m.iter().map(|s| s / n).collect();
        // Raw moments of N(0, 1): 0, 1, 0, 3; variances of z^k: 1, 2, 15, 96.
        let mut out = vec![
            ("mean".to_string(), e[0] / (1.0 / n).sqrt()),
            ("E z^2 - 1".to_string(), (e[1] - 1.0) / (2.0 / n).sqrt()),
            ("E z^3".to_string(), e[2] / (15.0 / n).sqrt()),
            ("E z^4 - 3".to_string(), (e[3] - 3.0) / (96.0 / n).sqrt()),
        ];
        // Tail counts, binomial: by the normal approximation where many are
        // expected, and where few are (beyond 5 and 6: 9 and 0.03 expected) by
        // the exact Poisson probability of a count at least as far out, as the
        // z-score of the same one-sided probability (one count beyond 6 is a
        // 3 % event, 5.5 SE by the normal approximation).
        for &(t, c) in &self.tails {
            let p = 2.0 * upper(t);
            let lambda = n * p;
            let z = if lambda > 100.0 {
                (c as f64 - lambda) / (lambda * (1.0 - p)).sqrt()
            } else {
                poisson_score(c, lambda)
            };
            out.push((format!("P(|z| > {t}): {c} vs {lambda:.2}"), z));
        }
        // Chi-square over the 34 cells (expected counts >= 500), as a z-score by
        // the Wilson-Hilferty cube-root normal approximation of its law.
        let cdf = |x: f64| upper(-x);
        let mut chi2 = 0.0;
        for (cell, &c) in self.bins.iter().enumerate() {
            let lo = if cell == 0 {
                f64::NEG_INFINITY
            } else {
                edge(cell - 1)
            };
            let hi = if cell == EDGES {
                f64::INFINITY
            } else {
                edge(cell)
            };
            let expect = n * (cdf(hi) - cdf(lo));
            chi2 += (c as f64 - expect).powi(2) / expect;
        }
        let k = EDGES as f64;
        let wh = ((chi2 / k).cbrt() - (1.0 - 2.0 / (9.0 * k))) / (2.0 / (9.0 * k)).sqrt();
        out.push((
            format!("chi-square {chi2:.1}, {EDGES} degrees of freedom"),
            wh,
        ));
        out
    }
}

/// The z-score with the one-sided probability of a Poisson(lambda) count at least
/// as far from lambda as `c` (positive above): P(X >= c) or P(X <= c).
fn poisson_score(c: u64, lambda: f64) -> f64 {
    // P(X = k) summed up to k = c - 1 (upper side) or c (lower side).
    let mut term = (-lambda).exp();
    let mut below = 0.0;
    for k in 0..c {
        below += term;
        term *= lambda / (k + 1) as f64;
    }
    let (p, sign) = if c as f64 > lambda {
        ((1.0 - below).max(f64::MIN_POSITIVE), 1.0)
    } else {
        (below + term, -1.0)
    };
    // Invert P(Z > z) = p by bisection on [0, 40].
    let (mut lo, mut hi) = (0.0, 40.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if upper(mid) > p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    sign * lo
}

/// Largest statistic beyond 5 standard errors, if any.
fn failures(scores: &[(String, f64)]) -> Vec<String> {
    scores
        .iter()
        .filter(|(_, z)| z.is_nan() || z.abs() >= 5.0)
        .map(|(w, z)| format!("{w} ({z:.1} SE)"))
        .collect()
}

#[test]
fn deviates_have_the_moments_tails_and_distribution_of_the_standard_normal() {
    // 2^16 blocks x 8 particles x 30 deviates: n = 1.57e7, so the standard error
    // of the mean is 2.5e-4, of the variance 3.6e-4, and 996 deviates are expected
    // beyond 4 (SE 32), 9 beyond 5, 0.03 beyond 6.
    let mut real = Marginal::new();
    // Flawed generators seen through the same statistics: the variance 0.3 % too
    // large, the deviates clipped to [-4.5, 4.5] (as a generator that truncates
    // its tails), and every second deviate folded to its absolute value (a sign
    // bit lost).
    let mut wide = Marginal::new();
    let mut clipped = Marginal::new();
    let mut quarter = Marginal::new();
    for_each_block(20261213, 1 << 16, |_, rows| {
        for (k, row) in rows.iter().enumerate() {
            for &z in row {
                real.add(z);
                wide.add(z * 1.0015);
                clipped.add(z.clamp(-4.5, 4.5));
                quarter.add(if k % 2 == 1 { z.abs() } else { z });
            }
        }
    });
    let scores = real.scores();
    for (w, z) in &scores {
        eprintln!("{w}: {z:+.2} SE");
    }
    assert!(failures(&scores).is_empty(), "{:?}", failures(&scores));
    // The ziggurat's tail reaches R - ln(2^-52) / R at most.
    let tail = super::normal::TABLES.x[1];
    assert!(real.max_abs <= tail + 52.0 * std::f64::consts::LN_2 / tail);
    assert!(real.max_abs > 5.0, "the tail beyond 5 was reached");
    for (name, m) in [
        ("wide", &wide),
        ("clipped", &clipped),
        ("quarter", &quarter),
    ] {
        let f = failures(&m.scores());
        eprintln!("{name}: rejected by {f:?}");
        assert!(!f.is_empty(), "the checks miss a {name} generator");
    }
}

/// Sums of products for a correlation of unit-variance, zero-mean sequences:
/// r = sum x y / n, standard error 1 / sqrt(n) under independence.
#[derive(Default)]
struct Corr {
    sum: f64,
    n: f64,
}

impl Corr {
    fn add(&mut self, x: f64, y: f64) {
        self.sum += x * y;
        self.n += 1.0;
    }
    fn z(&self) -> f64 {
        self.sum / self.n.sqrt()
    }
}

/// (z^2 - 1) / sqrt(2): zero mean and unit variance for a standard normal z.
fn square(z: f64) -> f64 {
    (z * z - 1.0) / std::f64::consts::SQRT_2
}

#[test]
fn deviates_are_independent_across_lanes_particles_seeds_and_steps() {
    // Correlations of deviates that must be independent, each over 0.6e6 to 7e6
    // pairs (standard errors 1.3e-3 to 3.8e-4): neighbouring lanes of a block
    // (particles i, i + 1) at lags -2 to 2 (a stream shifted against its
    // neighbour's would show at a nonzero lag), the same lane of neighbouring
    // blocks (i, i + 8), the same particle under seeds s and s + 1, and within a
    // particle's sequence at lags 1 to 3 (the axes of one kick, consecutive
    // kicks). Uncorrelated is not independent: a generator whose consecutive
    // deviates shared their magnitude would pass those, so also the correlations
    // of their squares, within a pair of consecutive deviates and between pairs.
    let blocks = 1 << 15;
    let mut lane: [Corr; 5] = Default::default();
    let (mut block, mut seed) = (Corr::default(), Corr::default());
    let mut lag: [Corr; 3] = Default::default();
    let (mut sq_pair, mut sq_next, mut shared_radius) =
        (Corr::default(), Corr::default(), Corr::default());
    let mut prev: Vec<[f64; LANES]> = Vec::new();
    let mut other = vec![[0.0; LANES]; PER_PARTICLE];
    for_each_block(7, blocks, |b, rows| {
        let mut n = Normals::new(8, (b * LANES) as u64);
        for kick in other.chunks_mut(3) {
            n.fill(kick);
        }
        for (k, row) in rows.iter().enumerate() {
            for l in 0..LANES {
                let z = row[l];
                for (d, c) in lane.iter_mut().enumerate() {
                    // Lane l + 1 at row k + d - 2.
                    if let Some(r) = (k + d).checked_sub(2).and_then(|r| rows.get(r)) {
                        if l + 1 < LANES {
                            c.add(z, r[l + 1]);
                        }
                    }
                }
                if let Some(p) = prev.get(k) {
                    block.add(z, p[l]);
                }
                seed.add(z, other[k][l]);
                for (m, c) in lag.iter_mut().enumerate() {
                    if let Some(next) = rows.get(k + m + 1) {
                        c.add(z, next[l]);
                    }
                }
                if k % 2 == 0 {
                    let partner = rows[k + 1][l];
                    sq_pair.add(square(z), square(partner));
                    if k + 3 < rows.len() {
                        let (c, d) = (rows[k + 2][l], rows[k + 3][l]);
                        sq_next.add(square(z), square(c));
                        // A pair sharing this pair's radius (as a Box–Muller
                        // reusing its uniform would): the next pair's angle.
                        let r2 = z * z + partner * partner;
                        shared_radius.add(square(z), square((r2 * c * c / (c * c + d * d)).sqrt()));
                    }
                }
            }
        }
        prev = rows.to_vec();
    });
    let all = [
        ("lanes l, l + 1, lag -2", &lane[0]),
        ("lanes l, l + 1, lag -1", &lane[1]),
        ("lanes l, l + 1, lag 0", &lane[2]),
        ("lanes l, l + 1, lag 1", &lane[3]),
        ("lanes l, l + 1, lag 2", &lane[4]),
        ("blocks b, b + 1", &block),
        ("seeds s, s + 1", &seed),
        ("lag 1", &lag[0]),
        ("lag 2", &lag[1]),
        ("lag 3", &lag[2]),
        ("squares within a pair", &sq_pair),
        ("squares of consecutive pairs", &sq_next),
    ];
    for (w, c) in all {
        eprintln!(
            "{w}: r = {:+.2e} over {} pairs, {:+.2} SE",
            c.sum / c.n,
            c.n,
            c.z()
        );
        assert!(c.z().abs() < 5.0, "{w}: correlation {:.2} SE", c.z());
    }
    // The test of squares sees a shared radius (correlation 1/2 in theory).
    eprintln!(
        "shared radius: r = {:+.3}, {:+.1} SE",
        shared_radius.sum / shared_radius.n,
        shared_radius.z()
    );
    assert!(
        shared_radius.z() > 5.0,
        "the test of squares misses a shared radius"
    );
}
