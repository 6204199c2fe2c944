//! Scenario parameters (hospital.md §4, §5, §7, §8 "config" values) and their validation.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::{EXTRAS, HospitalError, N_AGENTS, OBS_BASE};

/// Skills of a team (§5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Team {
    /// The paper's "three specialised agents".
    #[default]
    Specialists,
    Equal,
    ForcedCoop,
}

/// `(skill_compress, skill_breaths)` of one agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Skills {
    pub compress: u32,
    pub breaths: u32,
}

impl Team {
    pub const ALL: [Team; 3] = [Team::Specialists, Team::Equal, Team::ForcedCoop];

    pub const fn name(self) -> &'static str {
        match self {
            Team::Specialists => "specialists",
            Team::Equal => "equal",
            Team::ForcedCoop => "forced_coop",
        }
    }

    /// The §5 table, agents 0, 1, 2.
    pub const fn skills(self) -> [Skills; N_AGENTS] {
        const fn s(compress: u32, breaths: u32) -> Skills {
            Skills { compress, breaths }
        }
        match self {
            Team::Specialists => [s(3, 1), s(1, 2), s(1, 1)],
            Team::Equal => [s(1, 1), s(1, 1), s(1, 1)],
            Team::ForcedCoop => [s(3, 0), s(0, 2), s(1, 1)],
        }
    }
}

/// What ends an episode successfully (§4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// Goal `rescue_breathed`; H = 150 at the goal.
    #[default]
    RescueBreath,
    /// Goal `chest_compressed`; H = 100 at the goal.
    Cpr,
}

impl Task {
    pub const ALL: [Task; 2] = [Task::RescueBreath, Task::Cpr];

    pub const fn name(self) -> &'static str {
        match self {
            Task::RescueBreath => "rescue_breath",
            Task::Cpr => "cpr",
        }
    }

    /// The largest goal potential of any task: since 0 ≤ H ≤ the goal's, a round's reward
    /// H(end) − H(start) always lies in [−MAX_POTENTIAL, MAX_POTENTIAL].
    pub const MAX_POTENTIAL: f64 = 150.0;

    /// H once the goal holds (§6).
    pub const fn goal_potential(self) -> f64 {
        match self {
            Task::RescueBreath => 150.0,
            Task::Cpr => 100.0,
        }
    }
}

/// Which sub-steps count as completed subtasks `w_i` (§7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WorkloadMode {
    /// A sub-step counts when it raises H above the highest H reached so far.
    #[default]
    Progress,
    /// Every executed `move_item`, `stack_under` and `treatment` counts (original code).
    Actions,
}

impl WorkloadMode {
    pub const ALL: [WorkloadMode; 2] = [WorkloadMode::Progress, WorkloadMode::Actions];

    pub const fn name(self) -> &'static str {
        match self {
            WorkloadMode::Progress => "progress",
            WorkloadMode::Actions => "actions",
        }
    }
}

macro_rules! name_parsing {
    ($ty:ident, $kind:literal, $allowed:literal) => {
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }

        impl FromStr for $ty {
            type Err = HospitalError;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                $ty::ALL.into_iter().find(|v| v.name() == s).ok_or_else(|| {
                    HospitalError::UnknownName {
                        kind: $kind,
                        value: s.to_owned(),
                        allowed: $allowed,
                    }
                })
            }
        }
    };
}

name_parsing!(Team, "team", "specialists, equal, forced_coop");
name_parsing!(Task, "task", "rescue_breath, cpr");
name_parsing!(WorkloadMode, "workload", "progress, actions");

/// One scenario: every *config* value of hospital.md, with the spec's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    pub team: Team,
    pub task: Task,
    pub n_compressions: u32,
    pub n_breaths: u32,
    pub energy_cost: u32,
    pub energy_recharge: u32,
    pub energy_max: u32,
    pub episode_limit: u32,
    /// Append the 15 extras of §8 to every observation (obs 73, state 219).
    pub extras: bool,
    pub workload: WorkloadMode,
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            team: Team::Specialists,
            task: Task::RescueBreath,
            n_compressions: 3,
            n_breaths: 2,
            energy_cost: 3,
            energy_recharge: 1,
            energy_max: 3,
            episode_limit: 50,
            extras: true,
            workload: WorkloadMode::Progress,
        }
    }
}

impl Scenario {
    /// Checks every numeric field; the error names the field, the allowed range and the
    /// value. Counts and the episode limit must be at least 1 (0 would make the goal hold
    /// before anything happened, or end the episode before it starts, and divide by zero
    /// in H and the extras). `energy_cost` must not exceed `energy_max`: an agent never
    /// holds more than `energy_max`, so it could never compress. `energy_cost = 0` (no
    /// fatigue) and `energy_recharge = 0` (no recovery) are meaningful ablations and allowed.
    pub fn validate(&self) -> Result<(), HospitalError> {
        fn at_least_one(field: &'static str, value: u32) -> Result<(), HospitalError> {
            if value == 0 {
                return Err(HospitalError::InvalidScenario {
                    field,
                    range: format!("1..={}", u32::MAX),
                    value: value.into(),
                });
            }
            Ok(())
        }
        at_least_one("n_compressions", self.n_compressions)?;
        at_least_one("n_breaths", self.n_breaths)?;
        at_least_one("episode_limit", self.episode_limit)?;
        if self.energy_cost > self.energy_max {
            return Err(HospitalError::InvalidScenario {
                field: "energy_cost",
                range: format!("0..=energy_max ({})", self.energy_max),
                value: self.energy_cost.into(),
            });
        }
        Ok(())
    }

    pub fn obs_dim(&self) -> usize {
        if self.extras {
            OBS_BASE + EXTRAS
        } else {
            OBS_BASE
        }
    }

    pub fn state_dim(&self) -> usize {
        N_AGENTS * self.obs_dim()
    }
}
