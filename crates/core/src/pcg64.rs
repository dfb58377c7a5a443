//! [`NumpyRng`]: NumPy's default generator as Gymnasium seeds it, so that herd's environments
//! can reset exactly as `gym.make(id).reset(seed=s)` does.
//!
//! Gymnasium's `np_random(seed)` is `np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))`:
//! - `SeedSequence` (O'Neill's seed_seq design as NumPy implements it in `bit_generator.pyx`):
//!   the seed's 32-bit words are hashed into a pool of four words, which `generate_state`
//!   stretches into the generator's 128-bit state and increment;
//! - PCG64 (O'Neill 2014, "PCG: A Family of Simple Fast Space-Efficient Statistically Good
//!   Algorithms for Random Number Generation"): a 128-bit LCG with the XSL-RR output function;
//! - `Generator.uniform(low, high)` is `low + (high − low)·u` with `u = (next_u64 >> 11)·2⁻⁵³`.
//!
//! Checked against NumPy itself: `reference/numpy_rng.json` (made by
//! `reference/make_numpy_rng.py`) holds the seed states and first outputs for many seeds, and
//! the environments' seeded resets match Gymnasium's stored reset states bit for bit.

use serde::{Deserialize, Serialize};

const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL_SIZE: usize = 4;
/// PCG's default 128-bit multiplier.
const PCG_MULT: u128 = 0x2360_ed05_1fc6_5da4_4385_df64_9fcc_f645;

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut v = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    v = v.wrapping_mul(*hash_const);
    v ^ (v >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L.wrapping_mul(x).wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

/// `np.random.SeedSequence(seed).generate_state(n, np.uint64)` for a non-negative integer seed
/// (no spawn key).
pub fn seed_sequence_u64(seed: u64, n: usize) -> Vec<u64> {
    // The seed as little-endian 32-bit words ([0] for zero).
    let entropy: Vec<u32> =
        if seed >> 32 == 0 { vec![seed as u32] } else { vec![seed as u32, (seed >> 32) as u32] };
    let mut pool = [0u32; POOL_SIZE];
    let mut hash_const = INIT_A;
    for (i, p) in pool.iter_mut().enumerate() {
        *p = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hash_const);
    }
    for i_src in 0..POOL_SIZE {
        for i_dst in 0..POOL_SIZE {
            if i_src != i_dst {
                let h = hashmix(pool[i_src], &mut hash_const);
                pool[i_dst] = mix(pool[i_dst], h);
            }
        }
    }
    // (Entropy beyond the pool's four words cannot occur for a u64 seed.)
    let mut hash_const = INIT_B;
    let words: Vec<u32> = (0..2 * n)
        .map(|i| {
            let mut v = pool[i % POOL_SIZE] ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_B);
            v = v.wrapping_mul(hash_const);
            v ^ (v >> XSHIFT)
        })
        .collect();
    words.chunks_exact(2).map(|w| u64::from(w[0]) | (u64::from(w[1]) << 32)).collect()
}

/// NumPy's PCG64 seeded through `SeedSequence`, with serialisable state.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct NumpyRng {
    /// The LCG state, as (high, low) 64-bit halves.
    pcg_state: [u64; 2],
    /// The LCG increment (odd), as (high, low) halves.
    pcg_inc: [u64; 2],
}

fn join(h: [u64; 2]) -> u128 {
    (u128::from(h[0]) << 64) | u128::from(h[1])
}

fn split(x: u128) -> [u64; 2] {
    [(x >> 64) as u64, x as u64]
}

impl NumpyRng {
    /// `np.random.default_rng(seed)`'s bit generator (Gymnasium's `np_random(seed)`).
    pub fn seed(seed: u64) -> Self {
        let v = seed_sequence_u64(seed, 4);
        let init_state = (u128::from(v[0]) << 64) | u128::from(v[1]);
        let init_seq = (u128::from(v[2]) << 64) | u128::from(v[3]);
        // pcg_setseq_128_srandom_r
        let inc = (init_seq << 1) | 1;
        let mut state: u128 = 0;
        state = state.wrapping_mul(PCG_MULT).wrapping_add(inc);
        state = state.wrapping_add(init_state);
        state = state.wrapping_mul(PCG_MULT).wrapping_add(inc);
        Self { pcg_state: split(state), pcg_inc: split(inc) }
    }

    /// The next 64 random bits (`bit_generator.random_raw()`).
    pub fn next_u64(&mut self) -> u64 {
        let state = join(self.pcg_state).wrapping_mul(PCG_MULT).wrapping_add(join(self.pcg_inc));
        self.pcg_state = split(state);
        let rot = (state >> 122) as u32;
        (((state >> 64) as u64) ^ (state as u64)).rotate_right(rot)
    }

    /// A float64 uniform on [0, 1) as `Generator.random()` draws it.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// `Generator.uniform(low, high)`: `low + (high − low)·u`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.next_f64()
    }
}
