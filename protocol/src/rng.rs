//! SplitMix64, the workspace's one seeded generator: the diffusion noise and training batches
//! in `avp-models`, the simulator's seeds and episode seeds in `avp-hil`, the link fault
//! injector in `avp-emulators`, the motion bench's noise in `avp-host`, and the tests' random
//! inputs all draw from it. Here, below all of them, because the emulators cannot depend on the
//! libtorch-linked models; no_std ([`SplitMix64::normals`] needs `std`).
//!
//! Independent of libtorch's global generator and of the device, so the same seed gives the same
//! action chunk on CPU and on CUDA, and the same episode on every machine and dependency version.

/// SplitMix64 (Steele, Lea & Flood 2014): a 64-bit counter stepped by [`SplitMix64::GAMMA`] and
/// passed through [`mix`].
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

/// SplitMix64's output function: a bijective 64-bit finaliser, also a good way to turn a
/// structured seed (seed ⊕ index) into an unrelated one.
pub const fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl SplitMix64 {
    /// The counter's step, 2⁶⁴/φ.
    pub const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

    /// A generator whose counter starts at `seed`.
    pub const fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(Self::GAMMA);
        mix(self.0)
    }

    /// Uniform in (0, 1]: never 0, so `ln` of it is finite.
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// True with probability `p` (never for `p` ≤ 0 or NaN).
    pub fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && self.unit() < p
    }

    /// Uniform integer in 0..n (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.uniform() * n as f64).min(n as f64 - 1.0) as usize
    }

    /// `n` standard normal samples (Box–Muller, both of each pair).
    #[cfg(feature = "std")]
    pub fn normals(&mut self, n: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(n + 1);
        while out.len() < n {
            let (u1, u2) = (self.uniform(), self.uniform());
            let r = (-2.0 * u1.ln()).sqrt();
            let th = 2.0 * std::f64::consts::PI * u2;
            out.push((r * th.cos()) as f32);
            out.push((r * th.sin()) as f32);
        }
        out.truncate(n);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference sequence for seed 0 (Vigna's splitmix64.c): every pinned episode, chunk
    /// and fault pattern in the workspace rests on it.
    #[test]
    fn matches_the_reference_sequence() {
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(r.next_u64(), 0x06C4_5D18_8009_454F);
        assert_eq!(mix(SplitMix64::GAMMA), 0xE220_A839_7B1D_CDAF);
    }
}
