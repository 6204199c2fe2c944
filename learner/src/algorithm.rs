//! A run's learning algorithm as one closed enum. Every choice the training loop makes that
//! differs between QMIX and MAPPO/IPPO is a match in this file: the fresh learner, the agent
//! network actors act with, how training and evaluation episodes act, and how an episode
//! is learned from. (The checkpoint's byte layout of each, `checkpoint.rs`, stays with the
//! format.) A closed enum rather than a trait: the two families are fixed, and the matches
//! read side by side.

use fairgne_config::{AlgorithmKind, ConstraintShaping, EvalPolicy, TrainConfig};
use fairgne_core::qnet::AgentLayout;
use fairgne_core::rng::Rng;

use crate::ppo_learner::{CostBatch, PpoLearner};
use crate::qmix_learner::QmixLearner;
use crate::recurrent::Batch;
use crate::replay::{
    Episode, ReplayBuffer, Shaper, assemble, behaviour_logp, charge_episodic, costs,
};
use crate::trainer::{ActionRule, PpoMetrics};

/// The learning algorithm and the data it keeps between updates.
// One per trainer, never moved in a hot path: boxing a variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Algorithm {
    /// Off-policy: an episode replay buffer, one update per collected episode.
    Qmix {
        learner: QmixLearner,
        buffer: ReplayBuffer,
    },
    /// On-policy: the episodes played with the current policy since the last update.
    Ppo {
        learner: PpoLearner,
        pending: Vec<Episode>,
    },
}

/// Buffers the updates reuse from one call to the next (not checkpointed).
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    /// The PPO batch (QMIX packs its samples straight from the replay).
    batch: Batch<f32>,
    /// The PPO batch's behaviour log-probabilities, and its costs (cost critic only).
    logp: Vec<f32>,
    costs: Vec<f32>,
}

/// What learning from an episode reads from the trainer.
pub(crate) struct Inputs<'a> {
    pub cfg: &'a TrainConfig,
    /// The reward shaping with the newest λ.
    pub shaper: Shaper,
    /// The λ the cost critic's advantage is weighted by.
    pub lambda: f64,
    /// The dual's discount (episodic PPO shaping).
    pub dual_gamma: f64,
    /// Env steps so far, this episode's included (QMIX's step-size schedule).
    pub t_env: u64,
    /// The stream replay batches are drawn from.
    pub sample_rng: &'a mut Rng,
}

/// What learning from one episode reports to the trainer's statistics window.
#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct Learned {
    /// An update was done (QMIX: one; MAPPO/IPPO: one PPO update of several epochs).
    pub updated: bool,
    /// QMIX updates or PPO steps left out for a non-finite loss or gradient.
    pub skipped: u64,
    /// The update's loss (QMIX's TD loss, PPO's policy loss) and gradient norm.
    pub loss: f64,
    pub grad_norm: f64,
    /// MAPPO/IPPO's other statistics (zero under QMIX).
    pub ppo: PpoMetrics,
}

impl Algorithm {
    /// A fresh learner for the config's algorithm (weights from `init_rng`).
    pub fn new(cfg: &TrainConfig, init_rng: &mut Rng) -> Self {
        match cfg.algorithm.kind {
            AlgorithmKind::Qmix => Algorithm::Qmix {
                learner: QmixLearner::new(&cfg.qmix, &cfg.scenario, init_rng),
                buffer: ReplayBuffer::new(cfg.qmix.buffer_size),
            },
            kind @ (AlgorithmKind::Mappo | AlgorithmKind::Ippo) => Algorithm::Ppo {
                learner: PpoLearner::new(kind, &cfg.ppo, &cfg.scenario, init_rng),
                pending: Vec::new(),
            },
        }
    }

    /// The agent network actors act with: its layout and parameters.
    pub fn agent(&self) -> (&AgentLayout, &[f32]) {
        match self {
            Algorithm::Qmix { learner, .. } => (&learner.layout.agent, learner.agent_params()),
            Algorithm::Ppo { learner, .. } => (&learner.layout.agent, learner.agent_params()),
        }
    }

    pub fn updates(&self) -> u64 {
        match self {
            Algorithm::Qmix { learner, .. } => learner.updates,
            Algorithm::Ppo { learner, .. } => learner.updates,
        }
    }

    /// The QMIX learner and its replay buffer (`None` under MAPPO/IPPO).
    pub fn qmix(&self) -> Option<(&QmixLearner, &ReplayBuffer)> {
        match self {
            Algorithm::Qmix { learner, buffer } => Some((learner, buffer)),
            Algorithm::Ppo { .. } => None,
        }
    }

    pub fn qmix_mut(&mut self) -> Option<&mut QmixLearner> {
        match self {
            Algorithm::Qmix { learner, .. } => Some(learner),
            Algorithm::Ppo { .. } => None,
        }
    }

    /// Whether this is MAPPO/IPPO (their metrics carry `ppo`).
    pub fn is_policy_gradient(&self) -> bool {
        matches!(self, Algorithm::Ppo { .. })
    }

    /// How a training episode that starts at env step `t_env` acts: ε-greedy at that
    /// step's ε (QMIX; EPyMARL fixes ε for a whole episode), or sampled.
    pub fn train_rule(&self, cfg: &TrainConfig, t_env: u64) -> ActionRule {
        match self {
            Algorithm::Qmix { .. } => ActionRule::EpsilonGreedy(cfg.qmix.epsilon(t_env)),
            Algorithm::Ppo { .. } => ActionRule::Sample,
        }
    }

    /// How evaluation episodes act: ε = `run.eval_epsilon` (QMIX), or `ppo.eval_policy`.
    pub fn eval_rule(&self, cfg: &TrainConfig) -> ActionRule {
        match (self, cfg.ppo.eval_policy) {
            (Algorithm::Qmix { .. }, _) => ActionRule::EpsilonGreedy(cfg.run.eval_epsilon),
            (Algorithm::Ppo { .. }, EvalPolicy::Sample) => ActionRule::Sample,
            (Algorithm::Ppo { .. }, EvalPolicy::Greedy) => ActionRule::Greedy,
        }
    }

    /// The exploration ε the metrics report at `t_env` (0 for sampled policies).
    pub fn epsilon(&self, cfg: &TrainConfig, t_env: u64) -> f64 {
        match self {
            Algorithm::Qmix { .. } => cfg.qmix.epsilon(t_env),
            Algorithm::Ppo { .. } => 0.0,
        }
    }

    /// Takes a finished training episode and updates when the algorithm has a batch. The
    /// seam where an algorithm's learning plugs in (ARCHITECTURE.md, "Seams").
    pub(crate) fn learn(&mut self, ep: Episode, inp: Inputs<'_>, s: &mut Scratch) -> Learned {
        match self {
            Algorithm::Qmix { learner, buffer } => qmix_learn(learner, buffer, ep, inp),
            Algorithm::Ppo { learner, pending } => ppo_learn(learner, pending, ep, inp, s),
        }
    }
}

/// QMIX: stores the episode, then does the one update per collected episode once a batch
/// can be drawn (shaping with the current λ at sample time), at the step size of `t_env`.
fn qmix_learn(
    learner: &mut QmixLearner,
    buffer: &mut ReplayBuffer,
    ep: Episode,
    inp: Inputs<'_>,
) -> Learned {
    let q = &inp.cfg.qmix;
    buffer.push(ep);
    if buffer.len() < q.batch_size {
        return Learned::default();
    }
    let idx = buffer.sample(inp.sample_rng, q.batch_size);
    learner.adam.lr = q.lr_at(inp.t_env);
    let stats = learner.update_replayed(buffer, &idx, inp.shaper, q.truncation_as_terminal);
    if stats.skipped {
        tracing::warn!(
            loss = stats.loss.loss,
            grad_norm = stats.grad_norm,
            "non-finite loss or gradient: update skipped"
        );
        return Learned {
            skipped: 1,
            ..Learned::default()
        };
    }
    Learned {
        updated: true,
        skipped: 0,
        loss: stats.loss.loss,
        grad_norm: stats.grad_norm,
        ppo: PpoMetrics::default(),
    }
}

/// MAPPO/IPPO: keeps the episode until `ppo.batch_size` episodes of the current policy are
/// in, then does one PPO update on exactly those (EPyMARL's buffer of one batch) and drops
/// them. Stepwise shaping charges λ·c_t every step; episodic charges the episode's
/// discounted Σγ^t λ·c_t once, at its last transition; the cost critic keeps c out of the
/// reward.
fn ppo_learn(
    learner: &mut PpoLearner,
    pending: &mut Vec<Episode>,
    ep: Episode,
    inp: Inputs<'_>,
    s: &mut Scratch,
) -> Learned {
    let p = &inp.cfg.ppo;
    pending.push(ep);
    if pending.len() < p.batch_size {
        return Learned::default();
    }
    let eps: Vec<&Episode> = pending.iter().collect();
    let step_shaper = match p.constraint_shaping {
        ConstraintShaping::Stepwise => inp.shaper,
        ConstraintShaping::Episodic | ConstraintShaping::Advantage => Shaper::None,
    };
    let dims = learner.layout.agent.dims;
    let state_dim = inp.cfg.scenario.state_dim();
    let truncation_as_terminal = p.truncation_as_terminal;
    assemble(
        &dims,
        state_dim,
        &eps,
        step_shaper,
        truncation_as_terminal,
        &mut s.batch,
    );
    if p.constraint_shaping == ConstraintShaping::Episodic {
        charge_episodic(&eps, inp.shaper, inp.dual_gamma, &mut s.batch);
    }
    behaviour_logp(&eps, &mut s.logp);
    let cost = (p.constraint_shaping == ConstraintShaping::Advantage).then(|| {
        costs(&eps, inp.shaper, &mut s.costs);
        CostBatch {
            costs: &s.costs,
            lambda: inp.lambda,
        }
    });
    let stats = learner.update(&mut s.batch, &s.logp, cost);
    pending.clear();
    if stats.skipped_steps > 0 {
        tracing::warn!(
            steps = stats.skipped_steps,
            "non-finite loss or gradient: PPO steps skipped"
        );
    }
    Learned {
        updated: true,
        skipped: stats.skipped_steps,
        loss: stats.policy.loss,
        grad_norm: stats.policy_grad_norm,
        ppo: PpoMetrics {
            critic_loss: stats.critic_loss,
            entropy: stats.policy.entropy,
            clip_fraction: stats.policy.clip_fraction,
            approx_kl: stats.policy.approx_kl,
            cost_critic_loss: stats.cost_critic_loss.unwrap_or(0.0),
        },
    }
}
