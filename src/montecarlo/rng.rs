//! Per-particle random streams, stepped [`LANES`] particles at a time (bit-reproducible
//! whatever the thread count or shard split).
//!
//! Particle `i` of a run with seed `s` owns a xoshiro256++ generator (Blackman and
//! Vigna, "Scrambled linear pseudorandom number generators", ACM TOMS 47, 2021)
//! whose 256-bit state is four successive SplitMix64 outputs started from a hash of
//! `(s, i)`. The stream therefore depends on `(s, i)` only, never on which thread or
//! shard advances the particle, and the state travels with the particle.
//!
//! [`Streams`] holds the states of a block's particles as a structure of arrays
//! (`[word][lane]`), so one step of all lanes is a handful of 64-bit shifts, xors
//! and adds that the compiler turns into vector instructions (4 lanes per AVX2
//! instruction). Each lane produces exactly the sequence of the scalar generator
//! (`rand_xoshiro::Xoshiro256PlusPlus` from the same state; both tested against the
//! reference implementation's output). Standard normal deviates are made from these
//! words in [`super::normal`].

use crate::montecarlo::sde::LANES;

/// SplitMix64's increment (the golden ratio in 64-bit fixed point).
const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// SplitMix64's output function: a bijective 64-bit mixer.
#[inline]
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The xoshiro256++ state of particle `index` in a run seeded with `seed`.
pub fn particle_state(seed: u64, index: u64) -> [u64; 4] {
    // Hash the pair so neighbouring (seed, index) pairs start far apart, then run
    // SplitMix64 from there to fill the state (the seeding Vigna recommends). The
    // four outputs are never all zero (SplitMix64 is a bijection of distinct inputs).
    let mut state = mix64(mix64(seed ^ GOLDEN) ^ index.wrapping_mul(GOLDEN));
    std::array::from_fn(|_| {
        state = state.wrapping_add(GOLDEN);
        mix64(state)
    })
}

/// The seed of a run's second streams, which draw the Brownian bridges' areas
/// (`super::sde`): particle i's second stream is that of particle i in a run
/// seeded `area_seed(seed)`: another seed for every seed (the mixer is a
/// bijection), so the two streams are as independent as those of two runs.
pub fn area_seed(seed: u64) -> u64 {
    mix64(seed ^ AREA_DOMAIN)
}

/// Separates the area streams' seeds from the runs' own (an arbitrary odd constant).
const AREA_DOMAIN: u64 = 0x6a09_e667_f3bc_c909;

/// The xoshiro256++ generators of [`LANES`] particles, stepped together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Streams {
    /// `s[w][l]`: state word `w` of lane `l`.
    s: [[u64; LANES]; 4],
}

impl Streams {
    /// The streams of particles `first`, `first + 1`, ... of a run seeded `seed`.
    pub fn new(seed: u64, first: u64) -> Self {
        Self::from_states(std::array::from_fn(|l| {
            particle_state(seed, first.wrapping_add(l as u64))
        }))
    }

    /// Lanes started from the given xoshiro256++ states (none may be all zero).
    pub fn from_states(states: [[u64; 4]; LANES]) -> Self {
        Streams {
            s: std::array::from_fn(|w| std::array::from_fn(|l| states[l][w])),
        }
    }

    /// The next output of every lane (the reference `next()`, lane by lane).
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // one line per lane vectorizes
    pub fn next_lanes(&mut self) -> [u64; LANES] {
        let mut out = [0u64; LANES];
        for l in 0..LANES {
            out[l] = self.next_lane(l);
        }
        out
    }

    /// The next output of lane `l` alone (the other lanes keep their state).
    #[inline(always)]
    pub fn next_lane(&mut self, l: usize) -> u64 {
        let [s0, s1, s2, s3] = &mut self.s;
        let out = s0[l]
            .wrapping_add(s3[l])
            .rotate_left(23)
            .wrapping_add(s0[l]);
        let t = s1[l] << 17;
        s2[l] ^= s0[l];
        s3[l] ^= s1[l];
        s1[l] ^= s2[l];
        s0[l] ^= s3[l];
        s2[l] ^= t;
        s3[l] = s3[l].rotate_left(45);
        out
    }

    /// [`Streams::next_lanes`] in AVX2 instructions, four lanes per instruction (the
    /// compiler keeps the 64-bit rotations of `next_lanes` scalar, AVX2 having no rotate).
    ///
    /// # Safety
    ///
    /// The CPU must have AVX2 (`is_x86_feature_detected!("avx2")`).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    pub fn next_avx2(&mut self) -> [u64; LANES] {
        use std::arch::x86_64::*;
        let mut out = [0u64; LANES];
        for h in (0..LANES).step_by(4) {
            // SAFETY: all loads and stores are of four u64 at lane h of one of the
            // five [u64; LANES] arrays (h + 4 <= LANES); unaligned access is allowed.
            unsafe {
                let at = |w: &mut [u64; LANES]| w.as_mut_ptr().add(h).cast::<__m256i>();
                let [w0, w1, w2, w3] = &mut self.s;
                let s0 = _mm256_loadu_si256(at(w0));
                let s1 = _mm256_loadu_si256(at(w1));
                let s2 = _mm256_loadu_si256(at(w2));
                let s3 = _mm256_loadu_si256(at(w3));
                let x = _mm256_add_epi64(s0, s3);
                let rot = _mm256_or_si256(_mm256_slli_epi64::<23>(x), _mm256_srli_epi64::<41>(x));
                _mm256_storeu_si256(at(&mut out), _mm256_add_epi64(rot, s0));
                let t = _mm256_slli_epi64::<17>(s1);
                let s2 = _mm256_xor_si256(s2, s0);
                let s3 = _mm256_xor_si256(s3, s1);
                let s1 = _mm256_xor_si256(s1, s2);
                let s0 = _mm256_xor_si256(s0, s3);
                let s2 = _mm256_xor_si256(s2, t);
                let s3 = _mm256_or_si256(_mm256_slli_epi64::<45>(s3), _mm256_srli_epi64::<19>(s3));
                _mm256_storeu_si256(at(w0), s0);
                _mm256_storeu_si256(at(w1), s1);
                _mm256_storeu_si256(at(w2), s2);
                _mm256_storeu_si256(at(w3), s3);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// The next words of both builds of the step (the AVX2 one when the CPU has it),
    /// which must agree.
    fn next_both(portable: &mut Streams, vector: &mut Streams) -> [u64; LANES] {
        let got = portable.next_lanes();
        #[cfg(target_arch = "x86_64")]
        if crate::montecarlo::engine::avx2_available() {
            // SAFETY: the CPU has AVX2.
            assert_eq!(unsafe { vector.next_avx2() }, got, "AVX2 build");
        }
        let _ = vector;
        got
    }

    #[test]
    fn lanes_reproduce_the_reference_implementation() {
        // Known answers: the first outputs of xoshiro256plusplus.c (Blackman and
        // Vigna's reference code) from the state {1, 2, 3, 4}.
        let want: [u64; 10] = [
            41943041,
            58720359,
            3588806011781223,
            3591011842654386,
            9228616714210784205,
            9973669472204895162,
            14011001112246962877,
            12406186145184390807,
            15849039046786891736,
            10450023813501588000,
        ];
        // Every lane runs the same state here, so each must give the same list.
        let mut s = Streams::from_states([[1, 2, 3, 4]; LANES]);
        let mut v = s;
        for w in want {
            assert_eq!(next_both(&mut s, &mut v), [w; LANES]);
        }
    }

    #[test]
    fn each_lane_is_the_scalar_generator_of_its_particle() {
        // Independent implementation: rand_xoshiro's generator from the same state,
        // for lanes holding different particles (the lanes must not mix).
        let seed = 20261213;
        let mut lanes = Streams::new(seed, 1000);
        let mut scalar: Vec<Xoshiro256PlusPlus> = (0..LANES as u64)
            .map(|l| {
                let mut bytes = [0u8; 32];
                for (chunk, w) in bytes
                    .chunks_exact_mut(8)
                    .zip(particle_state(seed, 1000 + l))
                {
                    chunk.copy_from_slice(&w.to_le_bytes());
                }
                Xoshiro256PlusPlus::from_seed(bytes)
            })
            .collect();
        let mut vector = lanes;
        for _ in 0..1000 {
            let got = next_both(&mut lanes, &mut vector);
            for (l, g) in scalar.iter_mut().enumerate() {
                assert_eq!(got[l], g.next_u64(), "lane {l}");
            }
        }
    }

    #[test]
    fn a_lane_stepped_alone_continues_its_own_stream() {
        // Lanes 2 and 5 stepped alone now and then, all lanes together otherwise:
        // every lane still yields its particle's sequence (rand_xoshiro's generator
        // from the same state), the others untouched by a single lane's steps.
        let seed = 99;
        let mut lanes = Streams::new(seed, 40);
        let mut scalar: Vec<Xoshiro256PlusPlus> = (0..LANES as u64)
            .map(|l| {
                let mut bytes = [0u8; 32];
                for (chunk, w) in bytes.chunks_exact_mut(8).zip(particle_state(seed, 40 + l)) {
                    chunk.copy_from_slice(&w.to_le_bytes());
                }
                Xoshiro256PlusPlus::from_seed(bytes)
            })
            .collect();
        for step in 0..500 {
            if step % 3 == 0 {
                for l in [2, 5] {
                    assert_eq!(lanes.next_lane(l), scalar[l].next_u64(), "lane {l} alone");
                }
            }
            let got = lanes.next_lanes();
            for (l, g) in scalar.iter_mut().enumerate() {
                assert_eq!(got[l], g.next_u64(), "lane {l} at step {step}");
            }
        }
    }

    #[test]
    fn streams_depend_on_seed_and_index_only() {
        // Particle 12's stream is the same whichever block (lane) holds it.
        let mut a = Streams::new(7, 12);
        let mut b = Streams::new(7, 9);
        for _ in 0..50 {
            assert_eq!(a.next_lanes()[0], b.next_lanes()[3]);
        }
        // And other seeds or indices start elsewhere.
        let x = Streams::new(7, 12).next_lanes()[0];
        assert_ne!(x, Streams::new(8, 12).next_lanes()[0]);
        assert_ne!(x, Streams::new(7, 13).next_lanes()[0]);
    }
}
