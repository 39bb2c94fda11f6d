//! The simulator's generator (xoshiro256** seeded through [`SplitMix64`]), so that an
//! episode is the same for a seed on every machine and with every dependency version.
//!
//! Independent streams (robot noise, camera noise, audio) are forked from one seed with
//! [`SimRng::fork`], so drawing more numbers in one stream never shifts another.

use avp_protocol::rng::SplitMix64;

/// xoshiro256** with Box–Muller normals.
#[derive(Debug, Clone)]
pub struct SimRng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

impl SimRng {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        let mut x = SplitMix64::new(seed);
        let s = [x.next_u64(), x.next_u64(), x.next_u64(), x.next_u64()];
        Self {
            s,
            spare_normal: None,
        }
    }

    /// An independent generator for stream `stream` of the same seed.
    pub fn fork(seed: u64, stream: u64) -> Self {
        Self::new(SplitMix64::new(seed ^ stream.wrapping_mul(0xD6E8_FEB8_6659_FD93)).next_u64())
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform f32 in [-1, 1) (cheap white noise for audio).
    pub fn white(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32) * (2.0 / (1u64 << 24) as f32) - 1.0
    }

    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare_normal = Some(r * s);
        r * c
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every pinned episode rests on these numbers: they must never change.
    #[test]
    fn sequences_are_pinned() {
        let mut r = SimRng::new(7);
        assert_eq!(r.next_u64(), 0xB358_FAF7_4EF9_765A);
        assert_eq!(r.next_u64(), 0x475C_3D96_4F48_2CD2);
        assert_eq!(SimRng::fork(7, 2).next_u64(), 0x128E_BD3F_4480_8CC8);
    }

    #[test]
    fn streams_are_deterministic_and_distinct() {
        let a: Vec<u64> = (0..4).map(|_| SimRng::new(7).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        let mut f1 = SimRng::fork(7, 1);
        let mut f2 = SimRng::fork(7, 2);
        assert_ne!(f1.next_u64(), f2.next_u64());
        let mut r = SimRng::new(3);
        let n = 20_000;
        let mean = (0..n).map(|_| r.normal()).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.05);
    }
}
