use crate::{N_ACTIONS, N_AGENTS};

/// Everything the environment refuses; the environment is left as it was. Nothing a
/// caller passes in makes it panic, except an agent index `>= N_AGENTS` or a wrongly sized
/// output buffer (programming errors, documented on the methods that take them).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JobsError {
    #[error("scenario field `{field}` must be in {range}, got {value}")]
    InvalidScenario {
        field: &'static str,
        range: &'static str,
        value: u64,
    },
    #[error("invalid layout: {0}")]
    InvalidLayout(String),
    #[error("expected {N_AGENTS} actions, one per agent, got {got}")]
    WrongActionCount { got: usize },
    #[error("agent {agent}: action {action} is out of range 0..{N_ACTIONS}")]
    ActionOutOfRange { agent: usize, action: usize },
    #[error("no episode yet; call reset first")]
    NotReset,
    #[error("the episode is over (truncated); call reset before stepping again")]
    EpisodeOver,
}
