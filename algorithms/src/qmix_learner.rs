//! One QMIX learner: online and target parameters, Adam, and the update step.

use fairgne_core::qnet::AgentDims;
use fairgne_core::rng::Rng;
use fairgne_hospital::{N_ACTIONS, N_AGENTS, Scenario};

use crate::adam::{Adam, clip_grad_norm};
use crate::qmix::{
    LossConfig, LossStats, QmixLayout, Workspace, loss_and_grad, loss_and_grad_packed,
};
use crate::recurrent::Batch;
use crate::replay::{Episode, Shaper, pack_episodes};
use fairgne_config::QmixConfig;

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateStats {
    pub loss: LossStats,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// This update ended with a hard target copy.
    pub target_updated: bool,
    /// The loss or the gradient was not finite: nothing was changed (`updates` too).
    pub skipped: bool,
}

#[derive(Debug, Clone)]
pub struct QmixLearner {
    pub layout: QmixLayout,
    pub params: Vec<f32>,
    pub target: Vec<f32>,
    pub adam: Adam,
    /// Updates done so far.
    pub updates: u64,
    loss_cfg: LossConfig,
    grad_norm_clip: f64,
    target_update_interval: u64,
    grad: Vec<f32>,
    ws: Workspace<f32>,
}

/// Agent-network shapes for a scenario and config.
pub fn agent_dims(q: &QmixConfig, scenario: &Scenario) -> AgentDims {
    AgentDims {
        obs_dim: scenario.obs_dim(),
        n_agents: N_AGENTS,
        n_actions: N_ACTIONS,
        hidden: q.hidden_dim,
        last_action: q.obs_last_action,
    }
}

impl QmixLearner {
    /// Fresh PyTorch-default weights; the target starts as a copy (EPyMARL deep-copies the MAC).
    pub fn new(q: &QmixConfig, scenario: &Scenario, init_rng: &mut Rng) -> Self {
        let layout = QmixLayout::new(
            agent_dims(q, scenario),
            q.mixing_embed_dim,
            q.hypernet_embed,
            scenario.state_dim(),
        );
        let params: Vec<f32> = layout.init(init_rng);
        let target = params.clone();
        let adam = Adam::new(layout.len(), q.lr, q.adam_beta1, q.adam_beta2, q.adam_eps);
        Self {
            grad: vec![0.0; layout.len()],
            layout,
            params,
            target,
            adam,
            updates: 0,
            loss_cfg: LossConfig {
                gamma: q.gamma,
                double_q: q.double_q,
                threads: q.threads,
            },
            grad_norm_clip: q.grad_norm_clip,
            target_update_interval: q.target_update_interval,
            ws: Workspace::default(),
        }
    }

    /// The agent network's parameters (what actors act with).
    pub fn agent_params(&self) -> &[f32] {
        &self.params[..self.layout.agent.len()]
    }

    /// One QMIX update: loss and gradient, clip, Adam, and the hard target copy
    /// after every `target_update_interval`-th update.
    pub fn update(&mut self, batch: &Batch<f32>) -> UpdateStats {
        let loss = loss_and_grad(
            &self.layout,
            &self.params,
            &self.target,
            batch,
            &self.loss_cfg,
            &mut self.ws,
            Some(&mut self.grad),
        );
        self.step(loss)
    }

    /// [`QmixLearner::update`] on sampled episodes, shaped with `shaper`: packed straight
    /// from the replay (`replay::pack_episodes`), the same update as on their assembled
    /// batch without building it.
    pub fn update_episodes(
        &mut self,
        episodes: &[&Episode],
        shaper: Shaper,
        truncation_as_terminal: bool,
    ) -> UpdateStats {
        pack_episodes(
            &mut self.ws.pk,
            &self.layout.agent.dims,
            self.layout.mixer.dims.state_dim,
            episodes,
            shaper,
            truncation_as_terminal,
            self.loss_cfg.threads,
        );
        let loss = loss_and_grad_packed(
            &self.layout,
            &self.params,
            &self.target,
            &self.loss_cfg,
            &mut self.ws,
            Some(&mut self.grad),
        );
        self.step(loss)
    }

    /// After the loss and gradient: clip, Adam, and the hard target copy after every
    /// `target_update_interval`-th update.
    fn step(&mut self, loss: LossStats) -> UpdateStats {
        let grad_norm = clip_grad_norm(&mut self.grad, self.grad_norm_clip);
        // A non-finite loss or gradient (a poisoned batch) would spread to every weight
        // through Adam: skip the step, and the weights stay what they were.
        if !(loss.loss.is_finite() && grad_norm.is_finite()) {
            return UpdateStats {
                loss,
                grad_norm,
                target_updated: false,
                skipped: true,
            };
        }
        self.adam.step(&mut self.params, &self.grad);
        self.updates += 1;
        let target_updated = self.updates.is_multiple_of(self.target_update_interval);
        if target_updated {
            self.target.copy_from_slice(&self.params);
        }
        UpdateStats {
            loss,
            grad_norm,
            target_updated,
            skipped: false,
        }
    }

    /// The loss on a batch without changing anything (diagnostics, tests).
    pub fn loss(&mut self, batch: &Batch<f32>) -> LossStats {
        loss_and_grad(
            &self.layout,
            &self.params,
            &self.target,
            batch,
            &self.loss_cfg,
            &mut self.ws,
            None,
        )
    }
}
