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
    compute_returns, critic_loss_and_grad, policy_loss_and_grad, prepare,
};
use crate::qmix::Batch;
use fairgne_config::{AlgorithmKind, PpoConfig};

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
            _ => CriticKind::Central,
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
    /// `(t·B + b)·n + a`).
    pub fn update(&mut self, batch: &mut Batch<f32>, behaviour_logp: &[f32]) -> PpoStats {
        self.standardise(batch);
        let cfg = self.loss_config();
        prepare(&self.layout, batch, behaviour_logp, &mut self.ws);
        compute_returns(&self.layout, &self.critic_target, &cfg, &mut self.ws);
        let mut stats = PpoStats::default();
        for _ in 0..self.cfg.epochs {
            stats.critic_loss += critic_loss_and_grad(
                &self.layout,
                &self.critic,
                &mut self.ws,
                Some(&mut self.grad_critic),
            );
            advantages(&mut self.ws);
            stats.critic_grad_norm +=
                clip_grad_norm(&mut self.grad_critic, self.cfg.grad_norm_clip);
            self.adam_critic.step(&mut self.critic, &self.grad_critic);
            let ps = policy_loss_and_grad(
                &self.layout,
                &self.policy,
                &cfg,
                &mut self.ws,
                Some(&mut self.grad_policy),
            );
            stats.policy_grad_norm +=
                clip_grad_norm(&mut self.grad_policy, self.cfg.grad_norm_clip);
            self.adam_policy.step(&mut self.policy, &self.grad_policy);
            stats.policy.loss += ps.loss;
            stats.policy.entropy += ps.entropy;
            stats.policy.clip_fraction += ps.clip_fraction;
            stats.policy.approx_kl += ps.approx_kl;
            stats.policy.entries = ps.entries;
        }
        let tau = self.cfg.target_tau as f32;
        for (t, &c) in self.critic_target.iter_mut().zip(&self.critic) {
            *t = (1.0 - tau) * *t + tau * c;
        }
        self.updates += 1;
        let e = self.cfg.epochs.max(1) as f64;
        stats.critic_loss /= e;
        stats.critic_grad_norm /= e;
        stats.policy_grad_norm /= e;
        stats.policy.loss /= e;
        stats.policy.entropy /= e;
        stats.policy.clip_fraction /= e;
        stats.policy.approx_kl /= e;
        stats
    }
}
