use crate::N_ACTIONS;

/// Everything the simulator refuses. Nothing a caller passes in makes it panic, except a
/// wrongly sized output buffer or an agent index `>= N_AGENTS` (programming errors,
/// documented on the methods that take them).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HospitalError {
    #[error("scenario field `{field}` must be in {range}, got {value}")]
    InvalidScenario {
        field: &'static str,
        range: String,
        value: u64,
    },
    #[error("agent {agent}: action {action} is out of range 0..{N_ACTIONS}")]
    ActionOutOfRange { agent: usize, action: usize },
    #[error("the episode is over; call reset before stepping again")]
    EpisodeOver,
    #[error("unknown {kind} `{value}`, expected one of: {allowed}")]
    UnknownName {
        kind: &'static str,
        value: String,
        allowed: &'static str,
    },
}
