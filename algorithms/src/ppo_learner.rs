//! One MAPPO/IPPO learner: policy, critic and target critic, their two Adams, the running
//! reward statistics, and EPyMARL's update (`ppo_learner.py` `train`, `mappo.md` §4): for
//! each of `epochs` passes over the whole batch, one critic step, then one policy step
//! with advantages from the critic as it was before that step; a soft target-critic update
//! once per call.

use fairgne_core::qnet::AgentDims;
use fairgne_core::rng::Rng;
use fairgne_hospital::{N_ACTIONS, N_AGENTS, Scenario};
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, clip_grad_norm};
use crate::ppo::{
    CriticKind, CriticLayout, PolicyStats, PpoLayout, PpoLossConfig, PpoWorkspace, advantages,
    compute_returns, critic_loss_and_grad, lagrangian_advantages, policy_loss_and_grad, prepare,
};
use crate::recurrent::Batch;
use fairgne_config::{AlgorithmKind, ConstraintShaping, PpoConfig};

/// EPyMARL's `RunningMeanStd` (`standarize_stream.py`): parallel-moments update, initial
/// mean 0, variance 1, count 1e-4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningStats {
    pub mean: f64,
    pub var: f64,
    pub count: f64,
}

impl Default for RunningStats {
    fn default() -> Self {
        Self {
            mean: 0.0,
            var: 1.0,
            count: 1e-4,
        }
    }
}

impl RunningStats {
    /// Folds in a batch of values.
    pub fn update(&mut self, xs: impl Iterator<Item = f64> + Clone) {
        let n = xs.clone().count() as f64;
        if n == 0.0 {
            return;
        }
        let mean = xs.clone().sum::<f64>() / n;
        let var = xs.map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        let delta = mean - self.mean;
        let tot = self.count + n;
        let m2 = self.var * self.count + var * n + delta * delta * self.count * n / tot;
        self.mean += delta * n / tot;
        self.var = m2 / tot;
        self.count = tot;
    }
}

/// What one update did (means over its epochs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoStats {
    pub critic_loss: f64,
    pub policy: PolicyStats,
    /// Gradient norms before clipping.
    pub policy_grad_norm: f64,
    pub critic_grad_norm: f64,
    /// The cost critic's loss (`constraint_shaping = "advantage"` only).
    pub cost_critic_loss: Option<f64>,
    /// Steps (critic, cost critic or policy, per epoch) left out because their loss or
    /// gradient was not finite.
    pub skipped_steps: u64,
}

/// The cost critic of `ppo.constraint_shaping = "advantage"`: the value critic's shape and
/// targets, learning the constraint's cost c_t instead of the reward, with its own target
/// copy, Adam and workspace.
#[derive(Debug, Clone)]
pub struct CostCritic {
    pub params: Vec<f32>,
    pub target: Vec<f32>,
    pub adam: Adam,
    grad: Vec<f32>,
    ws: PpoWorkspace<f32>,
    /// The batch with the costs in place of the rewards.
    batch: Batch<f32>,
}

/// The cost of one update's episodes: c_t per (step, episode) in the batch's padded
/// `t·B + b` layout (0 on padding), and λ.
#[derive(Debug, Clone, Copy)]
pub struct CostBatch<'a> {
    pub costs: &'a [f32],
    pub lambda: f64,
}

#[derive(Debug, Clone)]
pub struct PpoLearner {
    pub layout: PpoLayout,
    pub policy: Vec<f32>,
    pub critic: Vec<f32>,
    pub critic_target: Vec<f32>,
    pub adam_policy: Adam,
    pub adam_critic: Adam,
    pub reward_stats: RunningStats,
    /// Updates done so far.
    pub updates: u64,
    /// `constraint_shaping = "advantage"` only.
    pub cost: Option<CostCritic>,
    cfg: PpoConfig,
    grad_policy: Vec<f32>,
    grad_critic: Vec<f32>,
    ws: PpoWorkspace<f32>,
}

/// The policy network's shapes (QMIX's agent network: obs ‖ id, no last action).
pub fn policy_dims(p: &PpoConfig, scenario: &Scenario) -> AgentDims {
    AgentDims {
        obs_dim: scenario.obs_dim(),
        n_agents: N_AGENTS,
        n_actions: N_ACTIONS,
        hidden: p.hidden_dim,
        last_action: false,
    }
}

impl PpoLearner {
    /// Fresh PyTorch-default weights (policy first, then critic, from `init_rng`); the
    /// target critic starts as a copy.
    pub fn new(
        kind: AlgorithmKind,
        p: &PpoConfig,
        scenario: &Scenario,
        init_rng: &mut Rng,
    ) -> Self {
        let critic_kind = match kind {
            AlgorithmKind::Ippo => CriticKind::Local,
            AlgorithmKind::Mappo => CriticKind::Central,
            AlgorithmKind::Qmix => unreachable!("QMIX trains with QmixLearner, never a PpoLearner"),
        };
        let dims = policy_dims(p, scenario);
        let layout = PpoLayout {
            agent: fairgne_core::qnet::AgentLayout::new(dims, 0),
            critic: CriticLayout::new(
                critic_kind,
                scenario.obs_dim(),
                scenario.state_dim(),
                N_AGENTS,
                p.critic_hidden_dim,
            ),
            state_dim: scenario.state_dim(),
        };
        let mut policy = vec![0.0f32; layout.agent.len()];
        fairgne_core::qnet::init_uniform(&layout.agent.tensors(), &mut policy, init_rng);
        let critic: Vec<f32> = layout.critic.init(init_rng);
        let adam = |len| Adam::new(len, p.lr, p.adam_beta1, p.adam_beta2, p.adam_eps);
        // Drawn after the others, so the policy and value critic are those of the other modes.
        let cost = (p.constraint_shaping == ConstraintShaping::Advantage).then(|| {
            let params: Vec<f32> = layout.critic.init(init_rng);
            CostCritic {
                adam: adam(params.len()),
                grad: vec![0.0; params.len()],
                target: params.clone(),
                params,
                ws: PpoWorkspace::default(),
                batch: Batch::default(),
            }
        });
        Self {
            adam_policy: adam(policy.len()),
            adam_critic: adam(critic.len()),
            grad_policy: vec![0.0; policy.len()],
            grad_critic: vec![0.0; critic.len()],
            critic_target: critic.clone(),
            layout,
            policy,
            critic,
            reward_stats: RunningStats::default(),
            updates: 0,
            cost,
            cfg: p.clone(),
            ws: PpoWorkspace::default(),
        }
    }

    pub fn loss_config(&self) -> PpoLossConfig {
        PpoLossConfig {
            gamma: self.cfg.gamma,
            nstep: self.cfg.q_nstep,
            eps_clip: self.cfg.eps_clip,
            entropy_coef: self.cfg.entropy_coef,
        }
    }

    /// The policy's parameters (what actors act with).
    pub fn agent_params(&self) -> &[f32] {
        &self.policy
    }

    /// EPyMARL's reward standardisation: the running statistics take every entry of the
    /// padded `T × B` reward block (padding counts as 0, as there), then the rewards are
    /// standardised in place.
    pub fn standardise(&mut self, batch: &mut Batch<f32>) {
        if !self.cfg.standardise_rewards {
            return;
        }
        self.reward_stats
            .update(batch.rewards.iter().map(|&r| r as f64));
        let (mean, std) = (self.reward_stats.mean, self.reward_stats.var.sqrt());
        for r in &mut batch.rewards {
            *r = ((*r as f64 - mean) / std) as f32;
        }
    }

    /// One update on a batch of whole episodes (rewards shaped, not yet standardised) and
    /// the behaviour policy's log-probabilities of the actions taken (padded layout
    /// `(t·B + b)·n + a`). With a cost critic, `cost` gives the episodes' costs and λ: the
    /// cost critic steps beside the value critic and the policy on the Lagrangian advantage.
    pub fn update(
        &mut self,
        batch: &mut Batch<f32>,
        behaviour_logp: &[f32],
        cost: Option<CostBatch<'_>>,
    ) -> PpoStats {
        assert_eq!(
            cost.is_some(),
            self.cost.is_some(),
            "ppo: costs go with a cost critic"
        );
        let lambda = cost.map_or(0.0, |c| c.lambda);
        let cfg = self.loss_config();
        if let (Some(cc), Some(c)) = (&mut self.cost, cost) {
            cc.prepare(&self.layout, batch, c.costs, behaviour_logp, &cfg);
        }
        self.standardise(batch);
        prepare(&self.layout, batch, behaviour_logp, &mut self.ws);
        compute_returns(&self.layout, &self.critic_target, &cfg, &mut self.ws);
        let mut stats = PpoStats::default();
        for _ in 0..self.cfg.epochs {
            self.epoch(&cfg, lambda, &mut stats);
        }
        let tau = self.cfg.target_tau as f32;
        soft_update(&mut self.critic_target, &self.critic, tau);
        if let Some(cc) = &mut self.cost {
            soft_update(&mut cc.target, &cc.params, tau);
        }
        self.updates += 1;
        stats.mean_over(self.cfg.epochs.max(1) as f64);
        stats
    }

    /// One epoch: the critics' steps (the advantages from each critic as it was before its
    /// step), then the policy's.
    fn epoch(&mut self, cfg: &PpoLossConfig, lambda: f64, stats: &mut PpoStats) {
        let clip = self.cfg.grad_norm_clip;
        let loss = critic_loss_and_grad(
            &self.layout,
            &self.critic,
            &mut self.ws,
            Some(&mut self.grad_critic),
        );
        stats.critic_loss += loss;
        advantages(&mut self.ws);
        let norm = clip_grad_norm(&mut self.grad_critic, clip);
        stats.critic_grad_norm += norm;
        if finite_step(loss, norm, &mut stats.skipped_steps) {
            self.adam_critic.step(&mut self.critic, &self.grad_critic);
        }
        if let Some(cc) = &mut self.cost {
            let loss = cc.step(&self.layout, clip, &mut stats.skipped_steps);
            *stats.cost_critic_loss.get_or_insert(0.0) += loss;
            lagrangian_advantages(&mut self.ws, &cc.ws, lambda);
        }
        let ps = policy_loss_and_grad(
            &self.layout,
            &self.policy,
            cfg,
            &mut self.ws,
            Some(&mut self.grad_policy),
        );
        let norm = clip_grad_norm(&mut self.grad_policy, clip);
        stats.policy_grad_norm += norm;
        if finite_step(ps.loss, norm, &mut stats.skipped_steps) {
            self.adam_policy.step(&mut self.policy, &self.grad_policy);
        }
        stats.policy.loss += ps.loss;
        stats.policy.entropy += ps.entropy;
        stats.policy.clip_fraction += ps.clip_fraction;
        stats.policy.approx_kl += ps.approx_kl;
        stats.policy.entries = ps.entries;
    }
}

impl CostCritic {
    /// Packs the batch with the costs as its rewards (never standardised) and computes the
    /// cost critic's n-step targets from its target copy.
    fn prepare(
        &mut self,
        layout: &PpoLayout,
        batch: &Batch<f32>,
        costs: &[f32],
        behaviour_logp: &[f32],
        cfg: &PpoLossConfig,
    ) {
        assert_eq!(costs.len(), batch.rewards.len(), "ppo: one cost per reward");
        self.batch.clone_from(batch);
        self.batch.rewards.copy_from_slice(costs);
        prepare(layout, &self.batch, behaviour_logp, &mut self.ws);
        compute_returns(layout, &self.target, cfg, &mut self.ws);
    }

    /// One cost-critic step; leaves its advantages A_c (before the step) in its workspace.
    fn step(&mut self, layout: &PpoLayout, clip: f64, skipped: &mut u64) -> f64 {
        let loss = critic_loss_and_grad(layout, &self.params, &mut self.ws, Some(&mut self.grad));
        advantages(&mut self.ws);
        let norm = clip_grad_norm(&mut self.grad, clip);
        if finite_step(loss, norm, skipped) {
            self.adam.step(&mut self.params, &self.grad);
        }
        loss
    }
}

/// Whether a step's loss and gradient norm are finite; counts it in `skipped` when not (a
/// poisoned batch would otherwise spread through Adam to every weight).
fn finite_step(loss: f64, grad_norm: f64, skipped: &mut u64) -> bool {
    let ok = loss.is_finite() && grad_norm.is_finite();
    if !ok {
        *skipped += 1;
    }
    ok
}

/// `V̄ ← (1 − τ)V̄ + τV`.
fn soft_update(target: &mut [f32], online: &[f32], tau: f32) {
    for (t, &c) in target.iter_mut().zip(online) {
        *t = (1.0 - tau) * *t + tau * c;
    }
}

impl PpoStats {
    /// Sums over epochs → means.
    fn mean_over(&mut self, e: f64) {
        self.critic_loss /= e;
        self.critic_grad_norm /= e;
        self.policy_grad_norm /= e;
        self.policy.loss /= e;
        self.policy.entropy /= e;
        self.policy.clip_fraction /= e;
        self.policy.approx_kl /= e;
        if let Some(c) = &mut self.cost_critic_loss {
            *c /= e;
        }
    }
}
