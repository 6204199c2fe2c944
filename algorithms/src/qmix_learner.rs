//! One QMIX learner: online and target parameters, Adam, and the update step.

use fairgne_core::qnet::AgentDims;
use fairgne_core::rng::Rng;
use fairgne_hospital::{N_ACTIONS, N_AGENTS, Scenario};

use crate::adam::{Adam, clip_grad_norm};
use crate::qmix::{
    LossConfig, LossStats, QmixLayout, Workspace, loss_and_grad, loss_and_grad_packed,
};
use crate::recurrent::Batch;
use crate::replay::{Episode, ReplayBuffer, Shaper, pack_episodes};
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
        self.update_packed(episodes, None, shaper, truncation_as_terminal)
    }

    /// [`QmixLearner::update_episodes`] on the episodes in `buffer`'s `slots`: the target
    /// network's pass over each episode is computed once per target copy and reused
    /// (`target_memo`), the same update bit for bit.
    pub fn update_replayed(
        &mut self,
        buffer: &ReplayBuffer,
        slots: &[usize],
        shaper: Shaper,
        truncation_as_terminal: bool,
    ) -> UpdateStats {
        let episodes: Vec<&Episode> = slots.iter().map(|&i| buffer.get(i)).collect();
        let keys: Vec<u64> = slots.iter().map(|&i| buffer.key(i)).collect();
        self.update_packed(&episodes, Some(&keys), shaper, truncation_as_terminal)
    }

    /// Episodes `hits` whose target pass came from the memo, and `misses` computed, so far.
    pub fn target_memo_counts(&self) -> (u64, u64) {
        (self.ws.memo.hits, self.ws.memo.misses)
    }

    fn update_packed(
        &mut self,
        episodes: &[&Episode],
        keys: Option<&[u64]>,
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
            keys,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Episode;
    use fairgne_core::constraint::Cost;

    /// Episodes of lengths 1..=9 at the scenario's shapes: binary observations and states
    /// (the products skip their zeros), random availability (noop always) and actions.
    fn random_episode(scenario: &Scenario, rng: &mut Rng) -> Episode {
        let (n, na, od, sd) = (
            N_AGENTS,
            N_ACTIONS,
            scenario.obs_dim(),
            scenario.state_dim(),
        );
        let len = 1 + (rng.next_u64() % 9) as usize;
        let bit = |rng: &mut Rng| if rng.next_f64() < 0.2 { 1.0 } else { 0.0 };
        let avail: Vec<bool> = (0..(len + 1) * n * na)
            .map(|i| i % na == 0 || rng.next_f64() < 0.5)
            .collect();
        let actions = (0..len * n)
            .map(|r| rng.choose_set(&avail[r * na..(r + 1) * na]).unwrap() as u8)
            .collect();
        Episode {
            len,
            obs: (0..(len + 1) * n * od).map(|_| bit(rng)).collect(),
            state: (0..(len + 1) * sd).map(|_| bit(rng)).collect(),
            avail,
            actions,
            reward: (0..len).map(|_| rng.next_f64() * 4.0).collect(),
            jfi: (0..len).map(|_| rng.next_f64()).collect(),
            gini: (0..len).map(|_| rng.next_f64()).collect(),
            active: (0..len).map(|_| rng.next_f64() < 0.8).collect(),
            terminated: rng.next_f64() < 0.5,
            logp: Vec::new(),
        }
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The target memo changes nothing: over updates that span several target copies, with
    /// new episodes overwriting old ones, and after the target is written from outside, the
    /// loss, the gradient and the weights with it are those without it, bit for bit; and it
    /// is used (most episodes come from it).
    #[test]
    fn the_target_memo_gives_the_same_loss_and_gradient_bit_for_bit() {
        let scenario = Scenario::default();
        for (threads, double_q) in [(1, true), (2, false)] {
            let q = QmixConfig {
                hidden_dim: 16,
                mixing_embed_dim: 8,
                hypernet_embed: 16,
                batch_size: 6,
                buffer_size: 10,
                target_update_interval: 4,
                double_q,
                threads,
                ..Default::default()
            };
            let mut plain = QmixLearner::new(&q, &scenario, &mut Rng::seed_from_u64(3));
            let mut memo = plain.clone();
            let mut buffer = ReplayBuffer::new(q.buffer_size);
            let (mut ep_rng, mut sample_rng) = (Rng::seed_from_u64(5), Rng::seed_from_u64(6));
            for _ in 0..q.buffer_size {
                buffer.push(random_episode(&scenario, &mut ep_rng));
            }
            let shaper = Shaper::FairGne {
                lambda: 2.0,
                cost: Cost::stepwise(0.85),
            };
            let mut copies = 0;
            for u in 0..14 {
                if u % 3 == 2 {
                    buffer.push(random_episode(&scenario, &mut ep_rng));
                }
                if u == 9 {
                    // A write to the target from outside (a checkpoint load does one).
                    for l in [&mut plain, &mut memo] {
                        l.target[0] += 0.5;
                    }
                }
                let slots = buffer.sample(&mut sample_rng, q.batch_size);
                let eps: Vec<&Episode> = slots.iter().map(|&i| buffer.get(i)).collect();
                let a = plain.update_episodes(&eps, shaper, false);
                let b = memo.update_replayed(&buffer, &slots, shaper, false);
                assert_eq!(a.loss.loss.to_bits(), b.loss.loss.to_bits(), "update {u}");
                assert_eq!(a, b, "update {u}");
                assert_eq!(bits(&plain.grad), bits(&memo.grad), "gradient, update {u}");
                assert_eq!(bits(&plain.params), bits(&memo.params), "update {u}");
                assert_eq!(bits(&plain.target), bits(&memo.target), "update {u}");
                copies += usize::from(b.target_updated);
            }
            assert_eq!(copies, 3);
            let (hits, misses) = memo.target_memo_counts();
            assert_eq!(hits + misses, 14 * q.batch_size as u64);
            // Five target versions (copies after updates 4, 8 and 12, the write before
            // update 10), each computing at most the buffer's 10 episodes and the new ones.
            assert!(
                hits > 0 && misses <= 5 * 10 + 4,
                "hits {hits}, misses {misses}"
            );
            assert_eq!(plain.target_memo_counts(), (0, 0));
        }
    }
}
