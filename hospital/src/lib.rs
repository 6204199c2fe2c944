//! MARLHospital simulator (`shared/design/hospital.md`, specification v1).
//!
//! Pure and deterministic: no I/O, no randomness (all of it is the policy's), no heap
//! allocation in [`Hospital::step`], [`Hospital::avail_actions`] or the observation
//! writers. The rules live in `sim.rs` (state, actions, H, workloads, observation) and
//! `grid.rs` (map and breadth-first moves).
//!
//! Readings of the spec where it leaves room (each also noted where it is implemented):
//! - "X lies on Y" (H terms of §6) means X directly on top of Y in some station's stack, at
//!   any station; only compress/breaths additionally need the board *placed* at the bed.
//! - The unstack exception ("the patient lying on a placed board") applies when the top of
//!   `s` is the patient, directly on the board, and `stack_under` placed the board at `s`.
//!   A board put down with `place` and the patient stacked on it can be unstacked.
//! - An episode whose goal is reached in round `episode_limit` is `terminated`, not
//!   `truncated`; the two are never both true.
//! - Agents after the one that reaches the goal still act in that round (the episode ends
//!   "at the end of the round"); H stays at the goal value for them.
//! - The per-round reward is computed as H(end of round) − H(start of round), which is the
//!   spec's sum of sub-step differences, without the rounding of a running sum.
//! - Extras' `round` is the number of rounds done (0 after reset, `t` after step `t`).
//! - Observation groups are laid out first index major (`loc[agent][station]`, ...).
//! - `move_item` while holding is always valid (place on an empty station, else stack on
//!   its top): there are only three items, so no stack-height limit is needed or applied.
//! - The board stays "placed" for the rest of the episode: nothing can take it out from
//!   under a patient who cannot be unstacked.
//! - Compress keeps both of the spec's tests (`not tired` for validity, `energy >= cost`
//!   for the effect) although with the end-of-round rule `tired = energy < cost` the
//!   second always holds when the first does. `tired` at reset follows the same rule.
//! - Scenario validation: counts and `episode_limit` >= 1; `energy_cost <= energy_max`
//!   (otherwise nobody could ever compress); `energy_cost = 0` / `energy_recharge = 0` are
//!   allowed (no fatigue / no recovery).

mod error;
mod grid;
mod render;
mod scenario;
mod sim;

pub use error::HospitalError;
pub use grid::{N_STATIONS, Station, Tile};
pub use scenario::{Scenario, Skills, Task, Team, WorkloadMode};
pub use sim::{Hospital, Item, N_ITEMS, StepOutcome};

pub const N_AGENTS: usize = 3;
pub const N_ACTIONS: usize = 10;
/// Per-agent observation without extras: status 4 + loc 18 + at 18 + has 9 + avail 9.
pub const OBS_BASE: usize = 58;
/// Per agent j: w_j, tired_j, skill_c_j, skill_b_j; then compressions, breaths, round.
pub const EXTRAS: usize = 15;

/// Action indices (§3).
pub mod action {
    use crate::Station;

    pub const NOOP: usize = 0;
    pub const TREATMENT: usize = 1;
    pub const MOVE_ITEM: usize = 8;
    pub const STACK_UNDER: usize = 9;

    /// `move_to(station)`: indices 2..=7 in station order.
    pub const fn move_to(station: Station) -> usize {
        2 + station.index()
    }

    pub const fn is_move(a: usize) -> bool {
        a >= 2 && a <= 7
    }

    pub const NAMES: [&str; crate::N_ACTIONS] = [
        "noop",
        "treatment",
        "move_to(cart_left)",
        "move_to(cart_right)",
        "move_to(bed)",
        "move_to(patient_legs)",
        "move_to(table)",
        "move_to(cart_small)",
        "move_item",
        "stack_under",
    ];
}

/// Jain's fairness index `(Σw)² / (n·Σw²)`, 1 when Σw = 0 (and for no agents).
pub fn jain_index(w: &[u32]) -> f64 {
    let sum: f64 = w.iter().map(|&x| f64::from(x)).sum();
    if sum == 0.0 {
        return 1.0;
    }
    let sq: f64 = w.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
    sum * sum / (w.len() as f64 * sq)
}

/// Gini coefficient `Σ_i Σ_j |w_i − w_j| / (2 n² mean(w))`, 0 when Σw = 0.
pub fn gini(w: &[u32]) -> f64 {
    let sum: f64 = w.iter().map(|&x| f64::from(x)).sum();
    if sum == 0.0 {
        return 0.0;
    }
    let mut diff = 0.0;
    for &a in w {
        for &b in w {
            diff += (f64::from(a) - f64::from(b)).abs();
        }
    }
    let n = w.len() as f64;
    diff / (2.0 * n * n * (sum / n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jain_and_gini_by_hand() {
        assert_eq!(jain_index(&[0, 0, 0]), 1.0);
        assert_eq!(gini(&[0, 0, 0]), 0.0);
        assert_eq!(jain_index(&[2, 2, 2]), 1.0);
        assert_eq!(gini(&[2, 2, 2]), 0.0);
        // One agent did everything: F = w²/(3w²) = 1/3; G = 4w / (2·9·w/3) = 2/3.
        assert!((jain_index(&[0, 5, 0]) - 1.0 / 3.0).abs() < 1e-12);
        assert!((gini(&[0, 5, 0]) - 2.0 / 3.0).abs() < 1e-12);
        // w = (3, 1, 5): F = 81 / (3·35) = 27/35; Σ|diff| = 2·(2 + 2 + 4) = 16,
        // G = 16 / (2·9·3) = 8/27.
        assert!((jain_index(&[3, 1, 5]) - 27.0 / 35.0).abs() < 1e-12);
        assert!((gini(&[3, 1, 5]) - 8.0 / 27.0).abs() < 1e-12);
    }
}
