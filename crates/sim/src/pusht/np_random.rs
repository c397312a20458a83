//! NumPy's default generator (`SeedSequence` -> `PCG64` -> `Generator`), reimplemented for the
//! calls PushT's reset makes, so that seed `s` gives the very scenario gym-pusht gives for
//! `reset(seed=s)`. Checked against NumPy 2.4 (values in the tests were printed by NumPy).

/// SeedSequence's hashing constants.
const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL: usize = 4;
/// PCG64's 128-bit LCG multiplier.
const PCG_MULT: u128 = 0x2360_ed05_1fc6_5da4_4385_df64_9fcc_f645;

/// The entropy pool of `SeedSequence(seed)`.
fn seed_pool(seed: u64) -> [u32; POOL] {
    // An integer seed becomes little-endian 32-bit words (at least one).
    let mut words = vec![seed as u32];
    if seed >> 32 != 0 {
        words.push((seed >> 32) as u32);
    }
    let mut hash_const = INIT_A;
    let mut hashmix = |mut value: u32| {
        value ^= hash_const;
        hash_const = hash_const.wrapping_mul(MULT_A);
        value = value.wrapping_mul(hash_const);
        value ^ (value >> XSHIFT)
    };
    let mix = |x: u32, y: u32| {
        let r = MIX_MULT_L
            .wrapping_mul(x)
            .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
        r ^ (r >> XSHIFT)
    };
    let mut pool = [0u32; POOL];
    for (i, slot) in pool.iter_mut().enumerate() {
        *slot = hashmix(words.get(i).copied().unwrap_or(0));
    }
    for src in 0..POOL {
        for dst in 0..POOL {
            if src != dst {
                let h = hashmix(pool[src]);
                pool[dst] = mix(pool[dst], h);
            }
        }
    }
    for &w in words.iter().skip(POOL) {
        for slot in pool.iter_mut() {
            let h = hashmix(w);
            *slot = mix(*slot, h);
        }
    }
    pool
}

/// `SeedSequence.generate_state(n, uint64)`.
fn generate_state_u64(pool: &[u32; POOL], n: usize) -> Vec<u64> {
    let mut hash_const = INIT_B;
    let words: Vec<u32> = (0..2 * n)
        .map(|i| {
            let mut v = pool[i % POOL] ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_B);
            v = v.wrapping_mul(hash_const);
            v ^ (v >> XSHIFT)
        })
        .collect();
    words
        .chunks(2)
        .map(|c| c[0] as u64 | (c[1] as u64) << 32)
        .collect()
}

/// `numpy.random.Generator(PCG64(SeedSequence(seed)))`, for the draws PushT needs.
#[derive(Clone, Debug)]
pub struct NpGenerator {
    state: u128,
    inc: u128,
    /// PCG64 hands out 64-bit draws in 32-bit halves, low half first.
    spare: Option<u32>,
}

impl NpGenerator {
    /// The generator NumPy builds for an integer seed.
    pub fn new(seed: u64) -> Self {
        let s = generate_state_u64(&seed_pool(seed), 4);
        let init_state = (s[0] as u128) << 64 | s[1] as u128;
        let init_seq = (s[2] as u128) << 64 | s[3] as u128;
        let mut g = Self {
            state: 0,
            inc: init_seq << 1 | 1,
            spare: None,
        };
        g.advance();
        g.state = g.state.wrapping_add(init_state);
        g.advance();
        g
    }

    fn advance(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// Next raw 64-bit output (XSL-RR).
    pub fn next_u64(&mut self) -> u64 {
        self.advance();
        let x = ((self.state >> 64) as u64) ^ (self.state as u64);
        x.rotate_right((self.state >> 122) as u32)
    }

    fn next_u32(&mut self) -> u32 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let x = self.next_u64();
        self.spare = Some((x >> 32) as u32);
        x as u32
    }

    /// `integers(low, high)`: uniform in [low, high) by Lemire's method, as NumPy draws it
    /// for ranges below 2^32.
    pub fn integers(&mut self, low: i64, high: i64) -> i64 {
        let range = (high - low - 1) as u32;
        if range == 0 {
            return low;
        }
        let excl = range as u64 + 1;
        let mut m = self.next_u32() as u64 * excl;
        if (m as u32 as u64) < excl {
            let threshold = (u32::MAX - range) as u64 % excl;
            while (m as u32 as u64) < threshold {
                m = self.next_u32() as u64 * excl;
            }
        }
        low + (m >> 32) as i64
    }

    /// `uniform(low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let unit = (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0);
        low + (high - low) * unit
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn raw_stream_matches_numpy() {
        // NumPy: Generator(PCG64(SeedSequence(7))).bit_generator.random_raw(3)
        let mut g = NpGenerator::new(7);
        let raw: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
        assert_eq!(
            raw,
            vec![0xa00641a9f1e54a8b, 0xe5afcdbcaf266a95, 0xc693565f940af962]
        );
    }

    #[test]
    fn pusht_reset_draws_match_numpy() {
        // NumPy: integers(50,450) x2, integers(100,400) x2, uniform(-pi, pi), per seed.
        let cases: [(u64, [i64; 4], f64); 4] = [
            (0, [390, 304, 253, 180], -2.8841484100105235),
            (123, [56, 322, 277, 116], -1.7570307386929584),
            (4294967301, [102, 359, 333, 241], 1.2307525015356537),
            (99999, [227, 327, 168, 231], -2.431400851279881),
        ];
        for (seed, ints, angle) in cases {
            let mut g = NpGenerator::new(seed);
            let got = [
                g.integers(50, 450),
                g.integers(50, 450),
                g.integers(100, 400),
                g.integers(100, 400),
            ];
            assert_eq!(got, ints, "seed {seed}");
            assert_eq!(g.uniform(-PI, PI), angle, "seed {seed}");
        }
    }
}
