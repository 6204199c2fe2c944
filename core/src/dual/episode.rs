//! What an episode brings the controller: its `EpisodeSummary` (the discounted cost sums and
//! what the report needs), validated against the bounds a real episode keeps, and the
//! `ConstraintAccumulator` that sums it round by round.

use serde::{Deserialize, Serialize};

use crate::constraint::{Cost, EpisodeCost};

use super::*;

/// Per-episode summary, built round by round with [`ConstraintAccumulator`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSummary {
    pub actor_id: String,
    pub episode_id: u64,
    /// Σ_t γ^t F(w_t)·active_t (t = 0-based round index, F after the round).
    pub disc_f_active: f64,
    /// Σ_t γ^t active_t.
    pub disc_active: f64,
    /// F(w_T) at the end of the episode.
    pub final_jfi: f64,
    pub success: bool,
    /// Undiscounted raw return Σ_t r_t.
    pub ret: f64,
    /// Number of rounds, ≥ 1.
    pub length: u32,
    /// The λ version the episode was collected under (for staleness metrics).
    pub lambda_version: u64,
}

/// Longest actor id accepted, in bytes (ids are kept per actor in the dedup table).
pub const MAX_ACTOR_ID_LEN: usize = 256;

/// The largest episode id a summary may carry (2^63 − 1): the coordinator's per-actor dedup
/// keeps "every id below N", and N = id + 1 must not overflow.
pub const MAX_EPISODE_ID: u64 = (1 << 63) - 1;

pub(crate) fn episode_err(field: &'static str, reason: impl Into<String>) -> DualError {
    DualError::Episode {
        field,
        reason: reason.into(),
    }
}

impl EpisodeSummary {
    /// What the episode's cost is computed from.
    pub fn cost_inputs(&self) -> EpisodeCost {
        EpisodeCost {
            disc_f_active: self.disc_f_active,
            disc_active: self.disc_active,
            final_jfi: self.final_jfi,
            length: self.length,
        }
    }

    /// Whether the episode met τ (never when it ended with no work: `constraint::meets`).
    pub fn meets(&self, tau: f64) -> bool {
        crate::constraint::meets(self.final_jfi, self.worked(), tau)
    }

    /// Whether any work was done (Σw_T > 0: workloads only grow, so some round was active).
    pub fn worked(&self) -> bool {
        self.disc_active > 0.0
    }

    /// Whether the episode held KKT within `eps` at `lambda` (`constraint::kkt_holds`).
    pub fn kkt_holds(&self, lambda: f64, tau: f64, eps: f64) -> bool {
        crate::constraint::kkt_holds(lambda, self.final_jfi, self.worked(), tau, eps)
    }

    /// ḡ of this episode under the paper's cost: `τ·Σγ^t·active_t − Σγ^t F(w_t)·active_t`,
    /// divided by `Σγ^t·active_t` when `normalize` and that sum is positive.
    pub fn g(&self, tau: f64, normalize: bool) -> f64 {
        Cost::stepwise(tau).episode(&self.cost_inputs(), 1.0, normalize)
    }

    /// Refuses what no real episode can produce. Never panics.
    pub fn validate(&self) -> Result<(), DualError> {
        if self.actor_id.is_empty() {
            return Err(episode_err("actor_id", "must not be empty"));
        }
        if self.actor_id.len() > MAX_ACTOR_ID_LEN {
            return Err(episode_err(
                "actor_id",
                format!(
                    "must be at most {MAX_ACTOR_ID_LEN} bytes, got {}",
                    self.actor_id.len()
                ),
            ));
        }
        if self.episode_id > MAX_EPISODE_ID {
            return Err(episode_err(
                "episode_id",
                format!("must be at most 2^63 - 1, got {}", self.episode_id),
            ));
        }
        if self.length == 0 {
            return Err(episode_err("length", "must be at least 1, got 0"));
        }
        for (field, v) in [
            ("disc_active", self.disc_active),
            ("disc_f_active", self.disc_f_active),
        ] {
            if !v.is_finite() {
                return Err(episode_err(field, format!("must be finite, got {v}")));
            }
            if v < 0.0 {
                return Err(episode_err(field, format!("must be >= 0, got {v}")));
            }
        }
        // Σγ^t·active_t has at most `length` terms, each at most 1.
        let max_weight = f64::from(self.length) * (1.0 + 1e-9);
        if self.disc_active > max_weight {
            return Err(episode_err(
                "disc_active",
                format!(
                    "must be <= length ({}), got {}",
                    self.length, self.disc_active
                ),
            ));
        }
        // F ≤ 1 term by term, so the F-weighted sum cannot exceed the plain one — exactly,
        // in floating point too (rounding is monotone), so no slack.
        if self.disc_f_active > self.disc_active {
            return Err(episode_err(
                "disc_f_active",
                format!(
                    "must be <= disc_active ({}) since F <= 1, got {}",
                    self.disc_active, self.disc_f_active
                ),
            ));
        }
        if !(self.final_jfi.is_finite() && (0.0..=1.0).contains(&self.final_jfi)) {
            return Err(episode_err(
                "final_jfi",
                format!("must be in [0, 1], got {}", self.final_jfi),
            ));
        }
        if !self.ret.is_finite() {
            return Err(episode_err(
                "ret",
                format!("must be finite, got {}", self.ret),
            ));
        }
        Ok(())
    }
}

/// What a coordinator knows beyond an episode's own fields: the γ the sums must be
/// discounted with and the longest episode it allows. With them, one summary can move λ no
/// further than the most (un)fair honest episode of the same length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeBounds {
    pub gamma: f64,
    /// The longest episode accepted, in rounds.
    pub episode_limit: u32,
}

/// Σ_{t < length} γ^t: the largest Σγ^t·active_t an episode of `length` rounds can have.
pub fn max_disc_weight(gamma: f64, length: u32) -> f64 {
    if gamma >= 1.0 {
        f64::from(length)
    } else {
        // Closed form; `powi` keeps γ^length exact enough for the 1e-9 slack below.
        (1.0 - gamma.powi(length.min(i32::MAX as u32) as i32)) / (1.0 - gamma)
    }
}

impl EpisodeSummary {
    /// [`EpisodeSummary::validate`], then the bounds only the coordinator knows: `length`
    /// within the episode limit and Σγ^t·active_t within Σ_{t<length} γ^t. Since
    /// ḡ = τ·Σγ^t·active_t − Σγ^t F·active_t and 0 ≤ Σγ^t F·active_t ≤ Σγ^t·active_t, that
    /// keeps one episode's ḡ in [(τ − 1)·W, τ·W] with W = Σ_{t<limit} γ^t, as an honest one.
    pub fn validate_within(&self, b: &EpisodeBounds) -> Result<(), DualError> {
        self.validate()?;
        if self.length > b.episode_limit {
            return Err(episode_err(
                "length",
                format!(
                    "must be at most the episode limit {}, got {}",
                    b.episode_limit, self.length
                ),
            ));
        }
        // Rounding slack: the actor sums γ^t term by term, this is the closed form.
        let w = max_disc_weight(b.gamma, self.length);
        if self.disc_active > w * (1.0 + 1e-9) {
            return Err(episode_err(
                "disc_active",
                format!(
                    "must be <= sum of gamma^t over {} rounds ({w}) at gamma {}, got {}",
                    self.length, b.gamma, self.disc_active
                ),
            ));
        }
        Ok(())
    }
}

/// Accumulates an episode's discounted constraint sums, one round at a time.
#[derive(Debug, Clone)]
pub struct ConstraintAccumulator {
    gamma: f64,
    discount: f64,
    disc_f_active: f64,
    disc_active: f64,
}

impl ConstraintAccumulator {
    pub fn new(gamma: f64) -> Self {
        Self {
            gamma,
            discount: 1.0,
            disc_f_active: 0.0,
            disc_active: 0.0,
        }
    }

    /// One round: `jfi` is F(w_t) after the round, `active` is Σw_t > 0.
    pub fn push(&mut self, jfi: f64, active: bool) {
        if active {
            self.disc_f_active += self.discount * jfi;
            self.disc_active += self.discount;
        }
        self.discount *= self.gamma;
    }

    /// (Σγ^t F·active, Σγ^t active) so far.
    pub fn sums(&self) -> (f64, f64) {
        (self.disc_f_active, self.disc_active)
    }

    pub fn finish(
        self,
        actor_id: impl Into<String>,
        episode_id: u64,
        final_jfi: f64,
        success: bool,
        ret: f64,
        length: u32,
        lambda_version: u64,
    ) -> EpisodeSummary {
        EpisodeSummary {
            actor_id: actor_id.into(),
            episode_id,
            disc_f_active: self.disc_f_active,
            disc_active: self.disc_active,
            final_jfi,
            success,
            ret,
            length,
            lambda_version,
        }
    }
}
