//! The weights message: its `#[repr(C)]` header (the agent network's layout, hashed, and
//! the acting rule) and `validate_policy`, which every receiver of weights runs.

use iceoryx2::prelude::ZeroCopySend;

use fairgne_core::action::ActionRule;
use fairgne_core::qnet::{AgentDims, AgentLayout};

use super::*;

/// The weights' header: the user header of the policy service, whose payload is the agent
/// network's flat `[f32]` parameter vector in the order of `qnet::AgentLayout::new(dims, 0)`.
/// It carries the network's shape, so an actor needs no learner config to run it.
/// (`Default` — all zero, an invalid header — only because iceoryx2 initialises a loaned
/// sample's header with it.)
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fairgne.wire.PolicyHeader.v2")]
pub struct PolicyHeader {
    /// [`POLICY_MAGIC`].
    pub magic: u32,
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Increments with every publication; 1 is the first (0 means "no policy" elsewhere).
    pub policy_version: u64,
    /// Global env step count when the weights were published; drives ε.
    pub t_env: u64,
    /// [`agent_layout_hash`] of the layout the parameters are in.
    pub layout_hash: u64,
    /// Number of `f32` parameters in the payload.
    pub param_count: u64,
    /// ε schedule, owned by the learner so actors cannot disagree with it (the same
    /// formula and f64 arithmetic as the learner's config, so a lockstep run draws the same
    /// actions as the in-process one); see [`PolicyHeader::epsilon`].
    pub eps_start: f64,
    pub eps_finish: f64,
    pub eps_anneal_steps: u64,
    /// The agent network's shape (`qnet::AgentDims`).
    pub obs_dim: u32,
    pub n_agents: u32,
    pub n_actions: u32,
    pub hidden: u32,
    /// 1 when the input includes the previous action's one-hot, else 0.
    pub last_action: u32,
    /// How actors choose actions: [`ACT_EPSILON_GREEDY`] or [`ACT_SAMPLE`] (owned by the
    /// learner, like ε, since it follows from its algorithm).
    pub action_rule: u32,
}

/// FNV-1a (64 bit) over the layout's tensors — names, offsets, shapes — and the input
/// options: two processes agree on it exactly when they read a parameter vector the same
/// way.
pub fn agent_layout_hash(layout: &AgentLayout) -> u64 {
    let mut h = fairgne_core::hash::Fnv1a::default();
    let mut eat = |bytes: &[u8]| h.update(bytes);
    let d = &layout.dims;
    for v in [
        d.obs_dim,
        d.n_agents,
        d.n_actions,
        d.hidden,
        d.last_action as usize,
    ] {
        eat(&(v as u64).to_le_bytes());
    }
    for t in layout.tensors() {
        eat(t.name.as_bytes());
        for v in [t.offset, t.rows, t.cols] {
            eat(&(v as u64).to_le_bytes());
        }
    }
    h.finish()
}

/// The most hidden units a received header may ask for (bounds the actor's allocation).
pub const MAX_HIDDEN: usize = 4096;

impl PolicyHeader {
    /// The header for the agent network `layout` (which must start at offset 0), with the ε
    /// schedule `(start, finish, anneal_steps)` and the actors' `action_rule`
    /// ([`ACT_EPSILON_GREEDY`] or [`ACT_SAMPLE`]).
    pub fn for_agent(
        layout: &AgentLayout,
        policy_version: u64,
        t_env: u64,
        epsilon: (f64, f64, u64),
        action_rule: u32,
    ) -> Self {
        let d = &layout.dims;
        Self {
            magic: POLICY_MAGIC,
            schema_version: SCHEMA_VERSION,
            policy_version,
            t_env,
            layout_hash: agent_layout_hash(layout),
            param_count: layout.len() as u64,
            eps_start: epsilon.0,
            eps_finish: epsilon.1,
            eps_anneal_steps: epsilon.2,
            obs_dim: d.obs_dim as u32,
            n_agents: d.n_agents as u32,
            n_actions: d.n_actions as u32,
            hidden: d.hidden as u32,
            last_action: u32::from(d.last_action),
            action_rule,
        }
    }

    /// The network shape the header describes.
    pub fn agent_dims(&self) -> AgentDims {
        AgentDims {
            obs_dim: self.obs_dim as usize,
            n_agents: self.n_agents as usize,
            n_actions: self.n_actions as usize,
            hidden: self.hidden as usize,
            last_action: self.last_action == 1,
        }
    }

    /// How an actor acts in an episode starting at global step `t_env`: sampling, or
    /// ε-greedy at [`PolicyHeader::epsilon`]`(t_env)`.
    pub fn rule(&self, t_env: u64) -> ActionRule {
        if self.action_rule == ACT_SAMPLE {
            ActionRule::Sample
        } else {
            ActionRule::EpsilonGreedy(self.epsilon(t_env))
        }
    }

    /// ε at global step `t_env`: EPyMARL's linear decay, computed exactly as the learner's
    /// `QmixConfig::epsilon` does; `eps_anneal_steps = 0` means ε = eps_finish throughout.
    pub fn epsilon(&self, t_env: u64) -> f64 {
        if self.eps_anneal_steps == 0 {
            return self.eps_finish;
        }
        let frac = (t_env as f64 / self.eps_anneal_steps as f64).min(1.0);
        self.eps_start + (self.eps_finish - self.eps_start) * frac
    }
}

/// Checks received weights against the receiver's scenario (`obs_dim`) and returns the
/// layout to run them with: header, ε schedule, network shape, parameter count (header,
/// payload and layout agree), layout hash, finite weights.
pub fn validate_policy(
    header: &PolicyHeader,
    params: &[f32],
    obs_dim: usize,
) -> Result<AgentLayout, WireError> {
    check_header(header.magic, POLICY_MAGIC, header.schema_version)?;
    if header.policy_version == 0 {
        return Err(WireError::ZeroPolicyVersion);
    }
    check_unit("eps_start", header.eps_start)?;
    check_unit("eps_finish", header.eps_finish)?;
    if header.action_rule > ACT_SAMPLE {
        return Err(WireError::ActionRule {
            found: header.action_rule,
        });
    }
    let dims = header.agent_dims();
    if dims.obs_dim != obs_dim
        || dims.n_agents != N_AGENTS
        || dims.n_actions != N_ACTIONS
        || dims.hidden == 0
        || dims.hidden > MAX_HIDDEN
        || header.last_action > 1
    {
        return Err(WireError::NetworkShape {
            obs_dim: header.obs_dim,
            n_agents: header.n_agents,
            n_actions: header.n_actions,
            hidden: header.hidden,
            last_action: header.last_action,
            expected_obs: obs_dim,
        });
    }
    if header.param_count != params.len() as u64 {
        return Err(WireError::ParamCount {
            header: header.param_count,
            payload: params.len(),
        });
    }
    let layout = AgentLayout::new(dims, 0);
    if header.param_count != layout.len() as u64 {
        return Err(WireError::ParamCountMismatch {
            found: header.param_count,
            expected: layout.len(),
        });
    }
    let expected = agent_layout_hash(&layout);
    if header.layout_hash != expected {
        return Err(WireError::LayoutMismatch {
            found: header.layout_hash,
            expected,
        });
    }
    check_finite("params", params)?;
    Ok(layout)
}
