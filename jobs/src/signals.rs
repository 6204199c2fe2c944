//! Workload, utility and fairness signals (jobs.md §9), computed as §10 demands: integer
//! sums, then one division (and one square root for CV), so every value is bit-exact.

use crate::N_AGENTS;

const N: u64 = N_AGENTS as u64;

fn sums(w: &[u32; N_AGENTS]) -> (u64, u64) {
    let s1 = w.iter().map(|&x| u64::from(x)).sum();
    let s2 = w.iter().map(|&x| u64::from(x) * u64::from(x)).sum();
    (s1, s2)
}

/// `num / den` as one IEEE division of two integers, each below 2^53 (exact as doubles:
/// with T ≤ 10^6 the largest, `n·(n·S2 − S1²)`, is below 1.6·10^13).
fn ratio(num: u64, den: u64) -> f64 {
    debug_assert!(num < (1 << 53) && den < (1 << 53) && den > 0);
    num as f64 / den as f64
}

/// `u_i = w_i / t`, 0 when `t = 0`.
pub fn utility(w_i: u32, t: u32) -> f64 {
    if t == 0 {
        0.0
    } else {
        ratio(u64::from(w_i), u64::from(t))
    }
}

/// Resource utilisation `U = Σw / t`, 0 when `t = 0`.
pub fn utilization(w: &[u32; N_AGENTS], t: u32) -> f64 {
    if t == 0 {
        0.0
    } else {
        ratio(sums(w).0, u64::from(t))
    }
}

/// Jain's index `S1² / (n·S2)`, 1 when `S1 = 0`. In [1/n, 1].
pub fn jain_index(w: &[u32; N_AGENTS]) -> f64 {
    let (s1, s2) = sums(w);
    if s1 == 0 {
        return 1.0;
    }
    ratio(s1 * s1, N * s2)
}

/// FEN's coefficient of variation (sample standard deviation, divisor `n − 1`, over the
/// mean): `sqrt(n·(n·S2 − S1²) / ((n − 1)·S1²))`, 0 when `S1 = 0`. In [0, sqrt(n)].
pub fn cv(w: &[u32; N_AGENTS]) -> f64 {
    let (s1, s2) = sums(w);
    if s1 == 0 {
        return 0.0;
    }
    // n·S2 ≥ S1² by Cauchy–Schwarz, so the subtraction cannot wrap.
    ratio(N * (N * s2 - s1 * s1), (N - 1) * s1 * s1).sqrt()
}
