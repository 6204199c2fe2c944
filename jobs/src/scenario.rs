//! The task's two config values (jobs.md §1) and their validation.

use serde::{Deserialize, Serialize};

use crate::{EXTRAS, JobsError, N_AGENTS, OBS_BASE, STATE_BASE};

/// `episode_limit` T and `extras`; everything else (grid, `n`, one resource) is fixed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// T: the episode truncates when `t = T`. FEN's 1000.
    pub episode_limit: u32,
    /// Utilities and `t/T` appended to observations and state (§7, §8).
    pub extras: bool,
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            episode_limit: 1000,
            extras: true,
        }
    }
}

impl Scenario {
    pub const EPISODE_LIMIT_MAX: u32 = 1_000_000;

    pub fn validate(&self) -> Result<(), JobsError> {
        if !(1..=Self::EPISODE_LIMIT_MAX).contains(&self.episode_limit) {
            return Err(JobsError::InvalidScenario {
                field: "episode_limit",
                range: "1..=1000000",
                value: u64::from(self.episode_limit),
            });
        }
        Ok(())
    }

    /// 18 with extras, 13 without (§7).
    pub const fn obs_len(&self) -> usize {
        if self.extras {
            OBS_BASE + EXTRAS
        } else {
            OBS_BASE
        }
    }

    /// 15 with extras, 10 without (§8).
    pub const fn state_len(&self) -> usize {
        if self.extras {
            STATE_BASE + EXTRAS
        } else {
            STATE_BASE
        }
    }
}

const _: () = assert!(EXTRAS == N_AGENTS + 1);
