//! The task's own generator (jobs.md §2): SplitMix64 with the seed as its state and
//! `below` by rejection.
//!
//! Not `fairgne_core::rng::Rng`: that one is xoshiro256** seeded *through* SplitMix64 and
//! draws integers by Lemire's method, so neither its stream nor its `below` is the one the
//! specification fixes. Two implementations agree on a layout only with this exact one.

/// SplitMix64 (Steele, Lea & Flood), state set to the seed itself (no pre-mixing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub const fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..m` by rejection: draws until `v < zone = 2^64 − (2^64 mod m)`, then
    /// `v mod m` (§2; the rejection is part of the definition, however rare).
    ///
    /// # Panics
    /// If `m == 0` (a programming error: the task draws only with `m` = 3 and 25).
    pub fn below(&mut self, m: u64) -> u64 {
        assert!(m > 0, "SplitMix64::below needs m > 0");
        // 2^64 mod m without 128-bit arithmetic; when it is 0 every draw is in the zone.
        let rem = (u64::MAX % m + 1) % m;
        let zone = rem.wrapping_neg(); // 2^64 − rem, meaningful when rem > 0
        loop {
            let v = self.next_u64();
            if rem == 0 || v < zone {
                return v % m;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn below_rejects_outside_the_zone() {
        // m = 2^63 + 1: 2^64 mod m = 2^63 − 1, zone = 2^63 + 1; a draw of at least
        // 2^63 + 1 is rejected. Seed 0's first output 0xE220… is above it, the second
        // 0x6E78… below: below returns the second.
        let m = (1u64 << 63) + 1;
        let mut g = SplitMix64::new(0);
        assert_eq!(g.below(m), 0x6E78_9E6A_A1B9_65F4);
        // A power of two never rejects: the first output, masked.
        let mut g = SplitMix64::new(0);
        assert_eq!(g.below(1 << 32), 0xE220_A839_7B1D_CDAF & 0xFFFF_FFFF);
        assert_eq!(SplitMix64::new(7).below(1), 0);
    }
}
