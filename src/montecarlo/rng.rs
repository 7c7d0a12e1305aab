//! Per-particle random streams (bit-reproducible whatever the thread count or shard
//! split).
//!
//! Particle `i` of a run with seed `s` owns a Xoshiro256++ generator whose 256-bit
//! state is four successive SplitMix64 outputs started from a hash of `(s, i)`. The
//! stream therefore depends on `(s, i)` only, never on which thread or shard advances
//! the particle, and the state travels with the particle. Standard normal deviates
//! come from the ziggurat of `rand_distr::StandardNormal` (exact, about one
//! 64-bit draw per deviate).

use rand::distr::Distribution;
use rand::SeedableRng;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;

/// SplitMix64's increment (the golden ratio in 64-bit fixed point).
const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// SplitMix64's output function: a bijective 64-bit mixer.
#[inline]
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The random stream of particle `index` in a run seeded with `seed`.
pub fn particle_stream(seed: u64, index: u64) -> Xoshiro256PlusPlus {
    // Hash the pair so neighbouring (seed, index) pairs start far apart, then run
    // SplitMix64 from there to fill the state (the seeding Vigna recommends).
    let mut state = mix64(mix64(seed ^ GOLDEN) ^ index.wrapping_mul(GOLDEN));
    let mut bytes = [0u8; 32];
    for word in bytes.chunks_exact_mut(8) {
        state = state.wrapping_add(GOLDEN);
        word.copy_from_slice(&mix64(state).to_le_bytes());
    }
    Xoshiro256PlusPlus::from_seed(bytes)
}

/// One standard normal deviate.
#[inline(always)]
pub fn normal(rng: &mut Xoshiro256PlusPlus) -> f64 {
    StandardNormal.sample(rng)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_depend_on_seed_and_index_only() {
        let mut a = particle_stream(7, 12);
        let mut b = particle_stream(7, 12);
        let xa: Vec<f64> = (0..8).map(|_| normal(&mut a)).collect();
        let xb: Vec<f64> = (0..8).map(|_| normal(&mut b)).collect();
        assert_eq!(xa, xb);
        let mut c = particle_stream(7, 13);
        let mut d = particle_stream(8, 12);
        assert_ne!(xa[0], normal(&mut c));
        assert_ne!(xa[0], normal(&mut d));
    }

    #[test]
    fn deviates_are_standard_normal_across_streams() {
        // First deviate of 20000 streams: mean within 5 standard errors of 0
        // (SE = 1/sqrt(n)), variance within 5 SE of 1 (SE = sqrt(2/n)), and the
        // lag-1 correlation between neighbouring streams within 5/sqrt(n) of 0.
        let n = 20_000usize;
        let x: Vec<f64> = (0..n as u64)
            .map(|i| normal(&mut particle_stream(99, i)))
            .collect();
        let nf = n as f64;
        let m = x.iter().sum::<f64>() / nf;
        let v = x.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / (nf - 1.0);
        let c = x.windows(2).map(|w| (w[0] - m) * (w[1] - m)).sum::<f64>() / (nf - 1.0) / v;
        assert!(m.abs() < 5.0 / nf.sqrt(), "mean {m}");
        assert!((v - 1.0).abs() < 5.0 * (2.0 / nf).sqrt(), "variance {v}");
        assert!(c.abs() < 5.0 / nf.sqrt(), "neighbour correlation {c}");
    }
}
