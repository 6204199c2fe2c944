//! `[algorithm]` and `[ppo]`: MAPPO / IPPO as EPyMARL runs them, the constraint's shaping on
//! PPO, and their checks.

use serde::{Deserialize, Serialize};

use super::*;

/// Which learner trains the agents (`[algorithm] kind`). QMIX reads `[qmix]`; MAPPO and
/// IPPO read `[ppo]` (a table of the other kind is refused, naming it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum AlgorithmKind {
    #[default]
    Qmix,
    /// MAPPO: a centralised critic V_i(s) from the global state.
    Mappo,
    /// IPPO: a per-agent critic V_i(o_i) from the agent's own observation.
    Ippo,
}

impl AlgorithmKind {
    pub fn name(&self) -> &'static str {
        match self {
            AlgorithmKind::Qmix => "qmix",
            AlgorithmKind::Mappo => "mappo",
            AlgorithmKind::Ippo => "ippo",
        }
    }
    /// The config table this kind's hyperparameters live in.
    pub fn table(&self) -> &'static str {
        match self {
            AlgorithmKind::Qmix => "qmix",
            AlgorithmKind::Mappo | AlgorithmKind::Ippo => "ppo",
        }
    }
    pub fn is_policy_gradient(&self) -> bool {
        match self {
            AlgorithmKind::Qmix => false,
            AlgorithmKind::Mappo | AlgorithmKind::Ippo => true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct AlgorithmConfig {
    pub kind: AlgorithmKind,
}

/// Where the constraint term enters a policy-gradient learner's reward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ConstraintShaping {
    /// Every step: r̃_t = r_t − λ·c_t (the paper's eq. 12, as QMIX applies it).
    #[default]
    Stepwise,
    /// Once per episode, at its last transition: r̃_{L−1} = r_{L−1} − λ·Σ_t γ_d^t c_t, with
    /// γ_d the dual's discount, so the penalty is exactly the discounted cost the dual
    /// step (eq. 13) sees.
    Episodic,
    /// Out of the reward: a cost critic (the value critic's shape, the same n-step targets
    /// on c_t) and the policy steps on `(Â_r − λ·Â_c)/(1 + λ)`; reward standardisation
    /// sees r alone. OmniSafe's PPOLag and SafePO's MAPPO-Lagrangian
    /// (`shared/design/constraint.md`).
    Advantage,
}

impl ConstraintShaping {
    pub fn name(self) -> &'static str {
        match self {
            ConstraintShaping::Stepwise => "stepwise",
            ConstraintShaping::Episodic => "episodic",
            ConstraintShaping::Advantage => "advantage",
        }
    }
}

/// How evaluation episodes choose actions under a policy-gradient learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EvalPolicy {
    /// Sample from the policy (EPyMARL's `soft_policies` selector does, in test mode too).
    #[default]
    Sample,
    /// The most probable available action.
    Greedy,
}

/// MAPPO/IPPO hyperparameters (EPyMARL `mappo.yaml`/`ippo.yaml` and `default.yaml`;
/// `shared/design/mappo.md` §1). Where a default differs from EPyMARL's, the doc says so.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Policy GRU width. 64: the paper's agent network (Table 2) and issue #15's shape;
    /// EPyMARL's `mappo.yaml` sets 128.
    pub hidden_dim: usize,
    /// Critic MLP width (64; EPyMARL 128, with `hidden_dim`).
    pub critic_hidden_dim: usize,
    /// Actor and critic learning rate (Adam each, PyTorch defaults otherwise).
    pub lr: f64,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
    /// Gradient-norm clip, actor and critic separately.
    pub grad_norm_clip: f64,
    pub gamma: f64,
    /// Episodes per update (EPyMARL: `batch_size` = `buffer_size` = `batch_size_run` = 10).
    pub batch_size: usize,
    /// Passes over each batch (whole batch, no minibatches).
    pub epochs: usize,
    pub eps_clip: f64,
    pub entropy_coef: f64,
    /// n of the n-step returns (`q_nstep`; EPyMARL uses no GAE).
    pub q_nstep: usize,
    /// Soft target-critic update V̄ ← (1 − τ)V̄ + τV once per update.
    pub target_tau: f64,
    /// Standardise rewards with running statistics (EPyMARL `standardise_rewards`).
    pub standardise_rewards: bool,
    /// Stepwise or episodic constraint shaping (Fair-GNE and Gini modes).
    pub constraint_shaping: ConstraintShaping,
    pub eval_policy: EvalPolicy,
    /// As `qmix.truncation_as_terminal`: the 50-round limit ends the return.
    pub truncation_as_terminal: bool,
    /// The learner services only: an episode played with weights more than this many PPO
    /// updates old is dropped and counted (`episodes_stale_total`), never trained on; one
    /// within it is trained on with its own behaviour log-probabilities in the clipped
    /// ratio π_θ/μ. 1 (default) admits the episodes in flight when an update lands; 0 is
    /// strictly on-policy, as EPyMARL's synchronous runner (and in-process runs, and
    /// lockstep) always are.
    pub max_policy_lag: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            hidden_dim: 64,
            critic_hidden_dim: 64,
            lr: 3e-4,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            grad_norm_clip: 10.0,
            gamma: 0.99,
            batch_size: 10,
            epochs: 4,
            eps_clip: 0.2,
            entropy_coef: 0.001,
            q_nstep: 5,
            target_tau: 0.01,
            standardise_rewards: true,
            constraint_shaping: ConstraintShaping::Stepwise,
            eval_policy: EvalPolicy::Sample,
            truncation_as_terminal: true,
            max_policy_lag: 1,
        }
    }
}

impl PpoConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        let p = self;
        within("ppo.hidden_dim", p.hidden_dim, LAYER_WIDTH)?;
        within("ppo.critic_hidden_dim", p.critic_hidden_dim, LAYER_WIDTH)?;
        check_optimiser(
            "ppo",
            Optimiser {
                lr: p.lr,
                adam_beta1: p.adam_beta1,
                adam_beta2: p.adam_beta2,
                adam_eps: p.adam_eps,
                grad_norm_clip: p.grad_norm_clip,
                gamma: p.gamma,
            },
        )?;
        within("ppo.batch_size", p.batch_size, Range::Ints(1, 10000))?;
        within("ppo.epochs", p.epochs, Range::Ints(1, 1000))?;
        within("ppo.eps_clip", p.eps_clip, Range::Open(0.0, 1.0))?;
        within("ppo.entropy_coef", p.entropy_coef, Range::From(0.0))?;
        within("ppo.q_nstep", p.q_nstep, Range::Ints(1, 1000))?;
        within("ppo.target_tau", p.target_tau, Range::OpenClosed(0.0, 1.0))?;
        within("ppo.max_policy_lag", p.max_policy_lag, Range::Ints(0, 1000))?;
        Ok(())
    }
}
