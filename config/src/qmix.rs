//! `[qmix]`: EPyMARL's QMIX with the paper's Table 2, and its checks.

use serde::{Deserialize, Serialize};

use super::*;

/// QMIX hyperparameters (EPyMARL `qmix.yaml` with the paper's Table 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QmixConfig {
    /// GRU hidden size (Table 2: 64).
    pub hidden_dim: usize,
    /// `mixing_embed_dim`.
    pub mixing_embed_dim: usize,
    /// `hypernet_embed` (the width of the 2-layer hypernetworks).
    pub hypernet_embed: usize,
    /// Append the previous action's one-hot to the agent input (`obs_last_action`).
    pub obs_last_action: bool,
    /// Adam's step size (Table 2: 0.001), constant unless `lr_finish` is set.
    pub lr: f64,
    /// Not in Table 2 (absent: a constant `lr`, the paper's). Where set, the step size falls
    /// linearly from `lr` to this over `lr_anneal_time` env steps and stays there: the
    /// decaying primal step of the paper's own convergence argument (appendix C,
    /// Σ η² < ∞), against QMIX's late collapses at a constant 0.001 (issue #24).
    pub lr_finish: Option<f64>,
    /// Env steps over which the step size falls to `lr_finish` (only with it; ≥ 1).
    pub lr_anneal_time: u64,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
    /// Global gradient-norm clip over agent and mixer (`grad_norm_clip`).
    pub grad_norm_clip: f64,
    /// Discount of the TD target.
    pub gamma: f64,
    pub double_q: bool,
    /// Hard target copy every this many learner updates.
    pub target_update_interval: u64,
    /// Episodes kept in replay.
    pub buffer_size: usize,
    /// Episodes per update (sampled uniformly without replacement).
    pub batch_size: usize,
    pub epsilon_start: f64,
    pub epsilon_finish: f64,
    /// Env steps over which ε falls linearly from start to finish.
    pub epsilon_anneal_time: u64,
    /// Treat a truncated episode's last step as terminal: the 50-round time limit
    /// ends the return, as in the code the paper ran (MARLHospital's EPyMARL
    /// wrapper reports no `episode_limit` flag). `false` bootstraps through the
    /// limit, where Fair-GNE's bonus λ(F − τ) makes never finishing pay (it stalls).
    pub truncation_as_terminal: bool,
    /// Threads for one update (1 or 2; results are identical).
    pub threads: usize,
}

impl Default for QmixConfig {
    fn default() -> Self {
        Self {
            hidden_dim: 64,
            mixing_embed_dim: 32,
            hypernet_embed: 64,
            obs_last_action: false,
            lr: 1e-3,
            lr_finish: None,
            lr_anneal_time: 0,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            grad_norm_clip: 10.0,
            gamma: 0.99,
            double_q: true,
            target_update_interval: 25,
            buffer_size: 5000,
            batch_size: 32,
            epsilon_start: 1.0,
            epsilon_finish: 0.05,
            epsilon_anneal_time: 50_000,
            truncation_as_terminal: true,
            threads: 2,
        }
    }
}

impl QmixConfig {
    /// ε at global env step `t_env` (EPyMARL's linear `DecayThenFlatSchedule`).
    pub fn epsilon(&self, t_env: u64) -> f64 {
        if self.epsilon_anneal_time == 0 {
            return self.epsilon_finish;
        }
        let frac = (t_env as f64 / self.epsilon_anneal_time as f64).min(1.0);
        self.epsilon_start + (self.epsilon_finish - self.epsilon_start) * frac
    }

    /// Adam's step size at global env step `t_env`: `lr`, or on its linear way to
    /// `lr_finish` (the same shape as [`Self::epsilon`]).
    pub fn lr_at(&self, t_env: u64) -> f64 {
        match self.lr_finish {
            None => self.lr,
            Some(finish) if t_env >= self.lr_anneal_time => finish,
            Some(finish) => {
                let frac = t_env as f64 / self.lr_anneal_time as f64;
                self.lr + (finish - self.lr) * frac
            }
        }
    }

    /// Every `[qmix]` key in its range (the error names the key and the range).
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        let q = self;
        within("qmix.hidden_dim", q.hidden_dim, LAYER_WIDTH)?;
        within("qmix.mixing_embed_dim", q.mixing_embed_dim, LAYER_WIDTH)?;
        within("qmix.hypernet_embed", q.hypernet_embed, LAYER_WIDTH)?;
        check_optimiser(
            "qmix",
            Optimiser {
                lr: q.lr,
                adam_beta1: q.adam_beta1,
                adam_beta2: q.adam_beta2,
                adam_eps: q.adam_eps,
                grad_norm_clip: q.grad_norm_clip,
                gamma: q.gamma,
            },
        )?;
        self.check_lr_schedule()?;
        within(
            "qmix.target_update_interval",
            q.target_update_interval,
            Range::AtLeast(1),
        )?;
        within("qmix.batch_size", q.batch_size, Range::AtLeast(1))?;
        check(
            q.buffer_size >= q.batch_size,
            "qmix.buffer_size",
            ">= qmix.batch_size",
            q.buffer_size,
        )?;
        within(
            "qmix.epsilon_start",
            q.epsilon_start,
            Range::Closed(0.0, 1.0),
        )?;
        within(
            "qmix.epsilon_finish",
            q.epsilon_finish,
            Range::Closed(0.0, 1.0),
        )?;
        within("qmix.threads", q.threads, Range::Ints(1, 2))?;
        Ok(())
    }

    /// `lr_finish` in (0, lr] with `lr_anneal_time` ≥ 1; `lr_anneal_time` only with it.
    fn check_lr_schedule(&self) -> Result<(), ConfigError> {
        match self.lr_finish {
            None if self.lr_anneal_time != 0 => Err(ConfigError::NotApplicable {
                key: "qmix.lr_anneal_time",
                why: "without qmix.lr_finish the step size is constant".into(),
            }),
            None => Ok(()),
            Some(finish) => {
                within("qmix.lr_finish", finish, Range::OpenClosed(0.0, self.lr))?;
                within(
                    "qmix.lr_anneal_time",
                    self.lr_anneal_time,
                    Range::AtLeast(1),
                )
            }
        }
    }
}
