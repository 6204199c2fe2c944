//! Jittered exponential backoff for reconnects (as linkerd2-proxy's `exp-backoff`).

use std::time::Duration;

use crate::rng::Rng;

/// The n-th wait is uniform in [d/2, d] with d = min(max, base·2^n), so many clients that
/// lost the same server do not come back in step.
#[derive(Debug, Clone)]
pub struct Backoff {
    base: Duration,
    max: Duration,
    attempt: u32,
    rng: Rng,
}

impl Backoff {
    pub fn new(base: Duration, max: Duration, seed: u64) -> Self {
        Self {
            base,
            max,
            attempt: 0,
            rng: Rng::seed_from_u64(seed),
        }
    }

    pub fn next_delay(&mut self) -> Duration {
        let d = self
            .base
            .saturating_mul(1u32 << self.attempt.min(20))
            .min(self.max);
        self.attempt = self.attempt.saturating_add(1);
        d.mul_f64(0.5 + 0.5 * self.rng.next_f64())
    }

    /// After a success: the next failure waits `base` again.
    pub fn reset(&mut self) {
        self.attempt = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_up_to_the_cap_with_jitter_and_reset() {
        let (base, max) = (Duration::from_millis(100), Duration::from_secs(1));
        let mut b = Backoff::new(base, max, 3);
        for n in 0..8u32 {
            let d = base.saturating_mul(1 << n).min(max);
            let got = b.next_delay();
            assert!(
                got >= d / 2 && got <= d,
                "attempt {n}: {got:?} not in [{:?}, {d:?}]",
                d / 2
            );
        }
        b.reset();
        assert!(b.next_delay() <= base);
    }
}
