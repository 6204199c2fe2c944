//! FEN's job-scheduling task (`shared/design/jobs.md`, specification v1; Jiang & Lu,
//! NeurIPS 2019): four agents on a 5×5 grid, one resource cell that only one of them can
//! occupy. `r_i = 1` for the agent on it; the workload `w_i` is its time there.
//!
//! Pure and deterministic: no I/O, no allocation in [`Jobs::step`]; the only randomness is
//! the layout drawn at [`Jobs::reset`] by the task's own SplitMix64 (`rng.rs`, §2). The
//! world, step, masks and observations live in `sim.rs`; the signals of §9 in `signals.rs`.
//! Sizes are runtime values of the environment (`n_agents`, `n_actions`, `obs_len`,
//! `state_len`) as well as the constants below, for the environment seam to come.
//!
//! Readings of the spec where it leaves room (each also noted where it is implemented):
//! - A new environment has no episode: `step` before the first `reset` is
//!   [`JobsError::NotReset`] (the reference interface's "step before the first reset").
//! - Observations and state are `f64`: §10 fixes them as doubles (`u_i` is one double
//!   division), and the reference interface compares them bit for bit. A learner casts.
//! - `reset` returns an outcome too (t = 0, no rewards, nothing moved, `occupant` set if an
//!   agent starts on R), so an episode's first observation, state and masks come the same
//!   way as every later one.
//! - The truncating step still reports masks (for positions that no step will use): the
//!   reference interface has `avail` on every line.
//! - A refused step checks, in this order: an episode exists, it is not over, four actions,
//!   each in `0..5`; nothing changes on any refusal.
//! - `min_utility`/`max_utility` are `min w / T` and `max w / T`: the same doubles as the
//!   min and max of the `u_i` (division is monotone) and each one division (§10).

mod error;
pub mod rng;
mod scenario;
pub mod signals;
mod sim;

pub use error::JobsError;
pub use scenario::Scenario;
pub use sim::{Cell, EpisodeMetrics, Jobs, StepOutcome};

/// Grid side (§1): cells `0..5` on each axis.
pub const GRID: usize = 5;
pub const N_AGENTS: usize = 4;
pub const N_ACTIONS: usize = 5;
/// Per-agent observation without extras: position 2, offset to R 2, 3×3 window 9 (§7).
pub const OBS_BASE: usize = 13;
/// Global state without extras: four positions and R (§8).
pub const STATE_BASE: usize = 10;
/// Extras (§7, §8): `u_0..u_3`, `t/T`.
pub const EXTRAS: usize = 5;

/// Action indices (§3, FEN's encoding).
pub mod action {
    pub const STAY: usize = 0;
    pub const X_MINUS: usize = 1;
    pub const X_PLUS: usize = 2;
    pub const Y_MINUS: usize = 3;
    pub const Y_PLUS: usize = 4;

    pub const NAMES: [&str; crate::N_ACTIONS] = ["stay", "x-", "x+", "y-", "y+"];
    /// `(dx, dy)` by action index.
    pub const DELTAS: [(i32, i32); crate::N_ACTIONS] = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)];
}
