//! What an evaluation reports (`EvalMetrics`, one line of `metrics.jsonl`) and the episodes
//! it is computed from.

use fairgne_hospital::N_AGENTS;
use serde::{Deserialize, Serialize};

use super::*;

/// What a MAPPO/IPPO update reports besides its policy loss and gradient norm (means over
/// the updates since the previous evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PpoMetrics {
    pub critic_loss: f64,
    pub entropy: f64,
    /// Share of (step, agent) entries whose ratio was clipped.
    pub clip_fraction: f64,
    /// Mean log π_b − log π over the epochs (≈ KL(π_b ‖ π)).
    pub approx_kl: f64,
    /// The cost critic's loss (`ppo.constraint_shaping = "advantage"`; absent otherwise).
    #[serde(default, skip_serializing_if = "fairgne_core::skip::is_zero")]
    pub cost_critic_loss: f64,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalMetrics {
    pub env_steps: u64,
    pub episodes: u64,
    pub updates: u64,
    /// Evaluation (ε = run.eval_epsilon): success rate, mean final F(w_T).
    pub success: f64,
    pub jfi: f64,
    /// λ averaged over the training episodes since the previous evaluation
    /// (the fixed λ for `gini`, 0 for `none`).
    pub lambda: f64,
    pub lambda_now: f64,
    pub lambda_version: u64,
    pub tau: f64,
    /// Share of evaluation episodes that met τ: F(w_T) ≥ τ with some work done
    /// (`constraint::meets`; an idle end never meets it).
    pub constraint_sat: f64,
    /// Share of evaluation episodes with λ·|τ − F(w_T)| ≤ run.kkt_epsilon
    /// (`constraint::kkt_holds`: an idle end's F read as 0).
    pub kkt_sat: f64,
    /// Raw (unshaped) evaluation return and episode length.
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: f64,
    pub epsilon: f64,
    pub train_episodes: u64,
    pub train_success: f64,
    pub train_jfi: f64,
    pub train_return: f64,
    pub train_length: f64,
    pub loss: f64,
    pub grad_norm: f64,
    pub updates_per_s: f64,
    pub env_steps_per_s: f64,
    pub wall_s: f64,
    /// Updates (QMIX) or PPO steps skipped so far for a non-finite loss or gradient (absent
    /// when none was).
    #[serde(default, skip_serializing_if = "fairgne_core::skip::is_zero")]
    pub updates_skipped: u64,
    /// Mean final workload w_T of each agent over the evaluation episodes
    /// (who does the work).
    #[serde(default)]
    pub workloads: [f64; N_AGENTS],
    /// Every evaluation episode, so any metric (KKT at another ε, say) can be
    /// recomputed later; λ was `lambda_now` for all of them.
    #[serde(default)]
    pub eval: EvalEpisodes,
    /// MAPPO/IPPO only (`loss` and `grad_norm` are then the policy's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<PpoMetrics>,
}

/// The evaluation episodes of one evaluation, column by column.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct EvalEpisodes {
    pub final_jfi: Vec<f64>,
    pub success: Vec<bool>,
    pub length: Vec<u32>,
    #[serde(rename = "return")]
    pub ret: Vec<f64>,
    pub workloads: Vec<[u32; N_AGENTS]>,
}

impl EvalEpisodes {
    /// Each episode's F(w_T) and whether any work was done: what "met" reads.
    pub fn ends(&self) -> impl Iterator<Item = (f64, bool)> + '_ {
        self.final_jfi
            .iter()
            .zip(&self.workloads)
            .map(|(&f, w)| (f, w.iter().any(|&x| x > 0)))
    }

    /// How many episodes met τ and held KKT at λ (`constraint::Tally`, the one rule).
    pub fn tally(&self, lambda: f64, tau: f64, kkt_eps: f64) -> fairgne_core::constraint::Tally {
        fairgne_core::constraint::Tally::of(self.ends(), lambda, tau, kkt_eps)
    }

    pub(super) fn push(&mut self, p: &Played) {
        self.final_jfi.push(p.final_jfi);
        self.success.push(p.success);
        self.length.push(p.len);
        self.ret.push(p.ret);
        self.workloads.push(p.workloads);
    }
}

impl EvalMetrics {
    /// The metrics with the wall-clock fields zeroed (for determinism checks).
    pub fn without_timing(&self) -> Self {
        Self {
            updates_per_s: 0.0,
            env_steps_per_s: 0.0,
            wall_s: 0.0,
            ..self.clone()
        }
    }
}
