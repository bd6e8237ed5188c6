//! A small deterministic random number generator for the simulator: SplitMix64 (Steele, Lea and
//! Flood 2014) to seed xoshiro256++ (Blackman and Vigna 2018), uniform doubles from the top 53
//! bits, and standard normal deviates by the Box-Muller transform.
//!
//! The simulator draws the noise of each pulse from a generator seeded by `(seed, strip, pulse
//! index)` ([`Rng::for_pulse`]), a counter-based scheme: a pulse's noise does not depend on how
//! the strip is cut into chunks or on which thread generates it, so the output is the same
//! byte for byte whatever the chunk size and the number of threads.

/// One SplitMix64 step: advances `state` and returns the next output.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256++ with a cached second Box-Muller deviate.
#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

impl Rng {
    /// A generator whose 256-bit state is filled by SplitMix64 from `seed`.
    pub fn from_seed(seed: u64) -> Rng {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng {
            s,
            spare_normal: None,
        }
    }

    /// The generator of one pulse: independent streams per `(seed, strip, pulse_index)`.
    pub fn for_pulse(seed: u64, strip: usize, pulse_index: u64) -> Rng {
        let mut key = seed;
        let a = splitmix64(&mut key);
        let mut key2 = a ^ (strip as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
        let b = splitmix64(&mut key2);
        Rng::from_seed(b ^ pulse_index.wrapping_mul(0x9E37_79B9_7F4A_7C15))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// A uniform double in `[0, 1)`.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A standard normal deviate (mean 0, standard deviation 1), Box-Muller.
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        // 1 - u is in (0, 1], so the logarithm is finite
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        let radius = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare_normal = Some(radius * s);
        radius * c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_matches_the_reference_sequence() {
        // reference values of SplitMix64 seeded with 1234567 (from the public reference code)
        let mut state = 1_234_567u64;
        assert_eq!(splitmix64(&mut state), 6_457_827_717_110_365_317);
        assert_eq!(splitmix64(&mut state), 3_203_168_211_198_807_973);
    }

    #[test]
    fn normal_deviates_have_zero_mean_and_unit_variance() {
        let mut rng = Rng::from_seed(42);
        let n = 200_000;
        let (mut sum, mut sum2) = (0.0, 0.0);
        for _ in 0..n {
            let z = rng.normal();
            sum += z;
            sum2 += z * z;
        }
        let mean = sum / n as f64;
        let var = sum2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
    }

    #[test]
    fn pulse_streams_differ_by_seed_strip_and_index_and_repeat_exactly() {
        let a = Rng::for_pulse(1, 0, 10).next_u64();
        assert_eq!(a, Rng::for_pulse(1, 0, 10).next_u64());
        assert_ne!(a, Rng::for_pulse(2, 0, 10).next_u64());
        assert_ne!(a, Rng::for_pulse(1, 1, 10).next_u64());
        assert_ne!(a, Rng::for_pulse(1, 0, 11).next_u64());
    }
}
