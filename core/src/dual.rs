//! The dual-ascent controller for the shared multiplier λ.
//!
//! The paper's Algorithm 1, line 6: after every `M` accepted episodes,
//!
//! ```text
//! g_bar  = mean over the M episodes of  Σ_t γ^t (τ − F(w_t))·active_t
//! lambda = clip(lambda + eta · g_bar, 0, lambda_max)
//! ```
//!
//! where `active_t = (Σ w_t > 0)`. The coordinator and the learner's in-process mode both
//! run this exact code, so a run with or without the gRPC service moves λ identically.
//!
//! # Versioning
//!
//! The *published value* is the pair (λ, τ): it is what the learner needs to shape
//! `r̃_t = r_t − λ·(τ − F(w_t))`. The version starts at 0 for a fresh controller and
//! increments by exactly one at an update that changes the published value — λ differs
//! bitwise from before, or a τ requested through [`DualController::set_tau`] becomes
//! effective with a different value. An update that leaves both unchanged (λ pinned at 0
//! or at `lambda_max`, or `eta = 0`) keeps the version, so subscribers are not woken for
//! nothing. `observe` still reports such an update (with `changed = false`), and
//! [`DualState::updates`] counts every update.
//!
//! # Changing τ at run time
//!
//! `set_tau` only records the request. At the next update the new τ becomes the effective
//! one *before* ḡ is computed: the whole batch of the next update is judged against the new
//! τ, and the τ streamed with a λ is always the τ that produced it. For that reason the
//! pending episodes are kept as their two discounted sums, not as ḡ values.

use serde::{Deserialize, Serialize};

use crate::constraint::EpisodeCost;

mod config;
mod episode;

pub use config::*;
pub use episode::*;

/// An accepted episode waiting for the next update: its two discounted sums.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PendingEpisode {
    pub disc_f_active: f64,
    pub disc_active: f64,
    /// F(w_T) and the length (for the terminal costs and the idle rule; absent in states
    /// written before those existed, which were all stepwise with idle rounds free).
    #[serde(default)]
    pub final_jfi: f64,
    #[serde(default)]
    pub length: u32,
}

impl PendingEpisode {
    fn cost_inputs(&self) -> EpisodeCost {
        EpisodeCost {
            disc_f_active: self.disc_f_active,
            disc_active: self.disc_active,
            final_jfi: self.final_jfi,
            length: self.length,
        }
    }
}

/// Everything the controller needs to resume exactly where it was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DualState {
    pub lambda: f64,
    /// See the module docs: counts changes of (λ, τ).
    pub version: u64,
    /// The effective τ (the config's τ until an admin change becomes effective).
    pub tau: f64,
    /// A τ requested by `set_tau`, effective at the next update.
    pub pending_tau: Option<f64>,
    /// Episodes accepted since the last update (always fewer than M).
    pub pending: Vec<PendingEpisode>,
    /// PID integrator I, in units of λ (unused by the projected rule).
    pub integral: f64,
    /// PID: the EMA-smoothed error of the last update.
    pub ema_error: Option<f64>,
    /// Number of updates applied (including those that left λ unchanged).
    pub updates: u64,
    /// Env steps of the episodes accepted during the warm-up (`warmup_steps`); it stops
    /// counting once the warm-up is over.
    #[serde(default)]
    pub warmup_seen: u64,
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DualUpdate {
    pub lambda: f64,
    pub version: u64,
    /// The mean ḡ the update used.
    pub g_bar: f64,
    /// The τ in effect for this update.
    pub tau: f64,
    /// Whether (λ, τ) changed, i.e. whether the version was incremented.
    pub changed: bool,
}

/// The dual-ascent controller. Pure and synchronous: callers own locking and persistence.
#[derive(Debug, Clone)]
pub struct DualController {
    cfg: DualConfig,
    state: DualState,
}

fn state_err(field: &'static str, reason: impl Into<String>) -> DualError {
    DualError::State {
        field,
        reason: reason.into(),
    }
}

impl DualController {
    pub fn new(cfg: DualConfig) -> Result<Self, DualError> {
        cfg.validate()?;
        let state = DualState {
            lambda: cfg.lambda_0,
            version: 0,
            tau: cfg.tau,
            pending_tau: None,
            pending: Vec::new(),
            integral: cfg.lambda_0,
            ema_error: None,
            updates: 0,
            warmup_seen: 0,
        };
        Ok(Self { cfg, state })
    }

    /// Resumes from a saved state. The saved τ (possibly changed at run time) wins over
    /// `cfg.tau`; everything else comes from `cfg`, and the state must fit it.
    pub fn from_state(mut cfg: DualConfig, state: DualState) -> Result<Self, DualError> {
        cfg.validate()?;
        let in_range = |v: f64| v.is_finite() && (0.0..=cfg.lambda_max).contains(&v);
        if !in_range(state.lambda) {
            return Err(state_err(
                "lambda",
                format!("must be in [0, {}], got {}", cfg.lambda_max, state.lambda),
            ));
        }
        if !in_range(state.integral) {
            return Err(state_err(
                "integral",
                format!("must be in [0, {}], got {}", cfg.lambda_max, state.integral),
            ));
        }
        check_tau(state.tau).map_err(|e| state_err("tau", e.to_string()))?;
        if let Some(t) = state.pending_tau {
            check_tau(t).map_err(|e| state_err("pending_tau", e.to_string()))?;
        }
        if state.pending.len() >= cfg.update_every as usize {
            return Err(state_err(
                "pending",
                format!(
                    "holds {} episodes but update_every is {}",
                    state.pending.len(),
                    cfg.update_every
                ),
            ));
        }
        for p in &state.pending {
            if !(p.disc_active.is_finite()
                && p.disc_f_active.is_finite()
                && p.disc_active >= 0.0
                && p.disc_f_active >= 0.0
                && (0.0..=1.0).contains(&p.final_jfi))
            {
                return Err(state_err("pending", "holds a non-finite or negative sum"));
            }
        }
        if let Some(e) = state.ema_error
            && !e.is_finite()
        {
            return Err(state_err("ema_error", format!("must be finite, got {e}")));
        }
        cfg.tau = state.tau;
        Ok(Self { cfg, state })
    }

    pub fn state(&self) -> &DualState {
        &self.state
    }

    /// The config, with `tau` the effective τ.
    pub fn config(&self) -> &DualConfig {
        &self.cfg
    }

    pub fn lambda(&self) -> f64 {
        self.state.lambda
    }

    pub fn version(&self) -> u64 {
        self.state.version
    }

    /// The effective τ.
    pub fn tau(&self) -> f64 {
        self.state.tau
    }

    /// Adds one accepted episode (validate it first); every `update_every` episodes applies
    /// the rule and returns what it did.
    /// During the warm-up (`warmup_steps`) an episode only counts its steps.
    pub fn observe(&mut self, ep: &EpisodeSummary) -> Option<DualUpdate> {
        if self.state.warmup_seen < self.cfg.warmup_steps {
            self.state.warmup_seen = self.state.warmup_seen.saturating_add(ep.length.into());
            return None;
        }
        self.state.pending.push(PendingEpisode {
            disc_f_active: ep.disc_f_active,
            disc_active: ep.disc_active,
            final_jfi: ep.final_jfi,
            length: ep.length,
        });
        if self.state.pending.len() < self.cfg.update_every as usize {
            return None;
        }
        Some(self.update())
    }

    /// Requests a new τ, effective at the next update (see the module docs).
    pub fn set_tau(&mut self, tau: f64) -> Result<(), DualError> {
        check_tau(tau)?;
        self.state.pending_tau = Some(tau);
        Ok(())
    }

    fn update(&mut self) -> DualUpdate {
        let old_lambda = self.state.lambda;
        let old_tau = self.state.tau;
        if let Some(t) = self.state.pending_tau.take() {
            self.state.tau = t;
            self.cfg.tau = t;
        }
        let tau = self.state.tau;
        let (normalize, gamma) = (self.cfg.normalize, self.cfg.gamma);
        let cost = self.cfg.cost_at(tau);
        let n = self.state.pending.len() as f64;
        let g_bar = self
            .state
            .pending
            .iter()
            .map(|p| cost.episode(&p.cost_inputs(), gamma, normalize))
            .sum::<f64>()
            / n;
        self.state.pending.clear();

        let lambda_max = self.cfg.lambda_max;
        let lambda = match self.cfg.rule {
            // Algorithm 1, line 6.
            DualRule::Projected => (old_lambda + self.cfg.eta * g_bar).clamp(0.0, lambda_max),
            DualRule::Pid { kp, ki, kd, ema } => {
                let smoothed = match self.state.ema_error {
                    Some(prev) => ema * prev + (1.0 - ema) * g_bar,
                    None => g_bar,
                };
                // Stooke et al. damp only a *rising* cost: the positive part.
                let derivative = match self.state.ema_error {
                    Some(prev) => (smoothed - prev).max(0.0),
                    None => 0.0,
                };
                self.state.ema_error = Some(smoothed);
                self.state.integral = (self.state.integral + ki * g_bar).clamp(0.0, lambda_max);
                (kp * smoothed + self.state.integral + kd * derivative).clamp(0.0, lambda_max)
            }
        };
        self.state.lambda = lambda;
        self.state.updates += 1;
        let changed =
            lambda.to_bits() != old_lambda.to_bits() || tau.to_bits() != old_tau.to_bits();
        if changed {
            self.state.version += 1;
        }
        DualUpdate {
            lambda,
            version: self.state.version,
            g_bar,
            tau,
            changed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraint::{CostKind, IdleRule};
    use crate::rng::Rng;

    /// An episode with the given sums; other fields valid.
    fn ep(actor: &str, id: u64, disc_f_active: f64, disc_active: f64) -> EpisodeSummary {
        EpisodeSummary {
            actor_id: actor.to_string(),
            episode_id: id,
            disc_f_active,
            disc_active,
            final_jfi: 0.5,
            success: false,
            ret: -3.0,
            length: 10,
            lambda_version: 0,
        }
    }

    fn cfg(m: u32) -> DualConfig {
        DualConfig {
            update_every: m,
            ..DualConfig::default()
        }
    }

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} != {b}");
    }

    #[test]
    fn defaults_are_the_papers() {
        let c = DualConfig::default();
        assert_eq!(
            (
                c.tau,
                c.gamma,
                c.eta,
                c.lambda_max,
                c.lambda_0,
                c.update_every
            ),
            (0.85, 0.99, 0.01, 20.0, 0.0, 8)
        );
        assert_eq!(c.rule, DualRule::Projected);
        assert!(!c.normalize);
        c.validate().unwrap();
    }

    #[test]
    fn accumulator_matches_hand_computation() {
        // γ = 0.5; rounds: (F 0.8, active), (F 0.6, inactive), (F 0.4, active).
        // Σγ^t F a = 1·0.8 + 0.25·0.4 = 0.9 ; Σγ^t a = 1 + 0.25 = 1.25
        let mut acc = ConstraintAccumulator::new(0.5);
        acc.push(0.8, true);
        acc.push(0.6, false);
        acc.push(0.4, true);
        let s = acc.finish("a", 7, 0.4, true, 2.5, 3, 4);
        close(s.disc_f_active, 0.9);
        close(s.disc_active, 1.25);
        assert_eq!(
            (
                s.actor_id.as_str(),
                s.episode_id,
                s.length,
                s.lambda_version
            ),
            ("a", 7, 3, 4)
        );
        // ḡ = 0.85·1.25 − 0.9 = 0.1625 ; normalised: 0.1625 / 1.25 = 0.13
        close(s.g(0.85, false), 0.1625);
        close(s.g(0.85, true), 0.13);
        s.validate().unwrap();
    }

    #[test]
    fn terminal_and_chance_costs_average_the_final_fairness() {
        let end = |id, f: f64, worked: bool| EpisodeSummary {
            final_jfi: f,
            ..ep("a", id, if worked { f } else { 0.0 }, worked as u8 as f64)
        };
        // Terminal, τ = 0.85: ḡ = mean(τ − F(w_T)) = (0.35 + (−0.15)) / 2 = 0.1.
        let mut c = DualController::new(DualConfig {
            cost: CostKind::Terminal,
            ..cfg(2)
        })
        .unwrap();
        c.observe(&end(1, 0.5, true));
        let u = c.observe(&end(2, 1.0, true)).unwrap();
        close(u.g_bar, 0.1);
        close(u.lambda, 0.001);
        // Chance δ = 0.25: one of two misses τ → ḡ = 0.5 − 0.25.
        let mut c = DualController::new(DualConfig {
            cost: CostKind::Chance,
            delta: Some(0.25),
            ..cfg(2)
        })
        .unwrap();
        c.observe(&end(1, 0.5, true));
        close(c.observe(&end(2, 0.9, true)).unwrap().g_bar, 0.25);
        // An idle episode (F = 1 from the simulator, no active round) under the two rules.
        for (idle, want) in [(IdleRule::Free, -0.15), (IdleRule::Violation, 0.85)] {
            let mut c = DualController::new(DualConfig {
                cost: CostKind::Terminal,
                idle,
                ..cfg(1)
            })
            .unwrap();
            close(c.observe(&end(1, 1.0, false)).unwrap().g_bar, want);
        }
        // Stepwise with idle = violation: every one of the 10 rounds is charged,
        // ḡ = τ·Σ_{t<10} γ^t − Σγ^t F·active.
        let mut c = DualController::new(DualConfig {
            idle: IdleRule::Violation,
            ..cfg(1)
        })
        .unwrap();
        let w = max_disc_weight(0.99, 10);
        close(
            c.observe(&ep("a", 1, 2.0, 3.0)).unwrap().g_bar,
            0.85 * w - 2.0,
        );
    }

    #[test]
    fn a_margin_charges_at_tau_plus_margin() {
        let end = |id, f: f64| EpisodeSummary {
            final_jfi: f,
            ..ep("a", id, f, 1.0)
        };
        // Split (3, 1, 2): F = 36/42 ≈ 0.857 meets τ = 0.85, so the chance cost (δ = 0.02)
        // charges −δ; with margin 0.05 it is charged at 0.90 and misses: 1 − δ.
        let f = 36.0 / 42.0;
        for (margin, want) in [(0.0, -0.02), (0.05, 0.98)] {
            let mut c = DualController::new(DualConfig {
                cost: CostKind::Chance,
                delta: Some(0.02),
                margin,
                ..cfg(1)
            })
            .unwrap();
            let u = c.observe(&end(1, f)).unwrap();
            close(u.g_bar, want);
            // τ, the one "met" is measured against, is the configured one.
            assert_eq!(u.tau, 0.85);
        }
        // The terminal cost: τ + margin − F(w_T); capped at 1 after a SetTau.
        let mut c = DualController::new(DualConfig {
            cost: CostKind::Terminal,
            margin: 0.05,
            ..cfg(1)
        })
        .unwrap();
        close(c.observe(&end(1, 0.5)).unwrap().g_bar, 0.4);
        c.set_tau(0.99).unwrap();
        close(c.observe(&end(2, 0.5)).unwrap().g_bar, 0.5);
        assert!(
            DualConfig {
                margin: 1.0,
                ..cfg(1)
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn lambda_waits_for_the_warm_up() {
        let mut c = DualController::new(DualConfig {
            warmup_steps: 25,
            ..cfg(1)
        })
        .unwrap();
        // Episodes of 10 steps: the first three (30 steps ≥ 25) only count.
        for id in 1..=3 {
            assert!(c.observe(&ep("a", id, 0.0, 10.0)).is_none());
            assert_eq!(c.lambda(), 0.0);
        }
        assert_eq!(c.state().warmup_seen, 30);
        let u = c.observe(&ep("a", 4, 0.0, 10.0)).unwrap();
        close(u.lambda, 0.01 * 8.5);
        // The warm-up survives a restart from the saved state, mid-way too.
        let mut half = DualController::new(DualConfig {
            warmup_steps: 25,
            ..cfg(1)
        })
        .unwrap();
        half.observe(&ep("a", 1, 0.0, 10.0));
        let mut resumed =
            DualController::from_state(half.config().clone(), half.state().clone()).unwrap();
        assert!(resumed.observe(&ep("a", 2, 0.0, 10.0)).is_none());
        assert!(resumed.observe(&ep("a", 3, 0.0, 10.0)).is_none());
        assert!(resumed.observe(&ep("a", 4, 0.0, 10.0)).is_some());
    }

    #[test]
    fn a_state_written_before_the_cost_keys_still_loads() {
        let old = r#"{"lambda":0.5,"version":3,"tau":0.85,"pending_tau":null,
            "pending":[{"disc_f_active":1.0,"disc_active":2.0}],"integral":0.5,
            "ema_error":null,"updates":3}"#;
        let st: DualState = serde_json::from_str(old).unwrap();
        let mut c = DualController::from_state(cfg(2), st).unwrap();
        close(
            c.observe(&ep("a", 9, 1.0, 2.0)).unwrap().g_bar,
            0.85 * 2.0 - 1.0,
        );
    }

    #[test]
    fn normalize_with_no_active_round_is_zero() {
        let s = ep("a", 1, 0.0, 0.0);
        assert_eq!(s.g(0.85, true), 0.0);
        assert_eq!(s.g(0.85, false), 0.0);
    }

    #[test]
    fn projected_hand_computed_sequence() {
        // M = 2, η = 0.01, τ = 0.85.
        let mut c = DualController::new(cfg(2)).unwrap();
        // Episode g's: 0.85·10 − 5 = 3.5 and 0.85·10 − 7 = 1.5 → ḡ = 2.5 → λ = 0.025.
        assert!(c.observe(&ep("a", 1, 5.0, 10.0)).is_none());
        let u = c.observe(&ep("a", 2, 7.0, 10.0)).unwrap();
        close(u.g_bar, 2.5);
        close(u.lambda, 0.025);
        assert_eq!((u.version, u.changed), (1, true));
        // g's: 0.85·4 − 4 = −0.6 and 0.85·2 − 2 = −0.3 → ḡ = −0.45 → λ = 0.025 − 0.0045 = 0.0205
        c.observe(&ep("a", 3, 4.0, 4.0));
        let u = c.observe(&ep("a", 4, 2.0, 2.0)).unwrap();
        close(u.g_bar, -0.45);
        close(u.lambda, 0.0205);
        assert_eq!(u.version, 2);
        // ḡ = −0.85·... : two fully fair episodes of weight 10: g = −1.5 each → λ = 0.0205 − 0.015 = 0.0055
        c.observe(&ep("a", 5, 10.0, 10.0));
        let u = c.observe(&ep("a", 6, 10.0, 10.0)).unwrap();
        close(u.lambda, 0.0055);
        // Again → 0.0055 − 0.015 < 0 → clipped to 0.
        c.observe(&ep("a", 7, 10.0, 10.0));
        let u = c.observe(&ep("a", 8, 10.0, 10.0)).unwrap();
        assert_eq!(u.lambda, 0.0);
        assert_eq!(u.version, 4);
        // Pinned at 0: an update that changes nothing keeps the version.
        c.observe(&ep("a", 9, 10.0, 10.0));
        let u = c.observe(&ep("a", 10, 10.0, 10.0)).unwrap();
        assert_eq!((u.lambda, u.version, u.changed), (0.0, 4, false));
        assert_eq!(c.state().updates, 5);
    }

    #[test]
    fn clip_at_lambda_max() {
        let mut c = DualController::new(DualConfig {
            eta: 1.0,
            lambda_max: 2.0,
            lambda_0: 1.5,
            update_every: 1,
            ..DualConfig::default()
        })
        .unwrap();
        // g = 0.85·10 − 0 = 8.5 → 1.5 + 8.5 = 10 → clipped to 2.
        let u = c.observe(&ep("a", 1, 0.0, 10.0)).unwrap();
        assert_eq!((u.lambda, u.version), (2.0, 1));
        let u = c.observe(&ep("a", 2, 0.0, 10.0)).unwrap();
        assert_eq!((u.lambda, u.version, u.changed), (2.0, 1, false));
        // g = 8.5 − 10 = −1.5 → 0.5
        let u = c.observe(&ep("a", 3, 10.0, 10.0)).unwrap();
        close(u.lambda, 0.5);
        assert_eq!(u.version, 2);
    }

    #[test]
    fn normalised_variant() {
        let mut c = DualController::new(DualConfig {
            normalize: true,
            eta: 0.1,
            update_every: 2,
            ..DualConfig::default()
        })
        .unwrap();
        // g/A: (0.85·10 − 5)/10 = 0.35 ; (0.85·2 − 0.2)/2 = 0.75 → ḡ = 0.55 → λ = 0.055
        c.observe(&ep("a", 1, 5.0, 10.0));
        let u = c.observe(&ep("a", 2, 0.2, 2.0)).unwrap();
        close(u.g_bar, 0.55);
        close(u.lambda, 0.055);
    }

    #[test]
    fn pid_with_kp_kd_zero_is_exactly_projected() {
        let mut rng = Rng::seed_from_u64(42);
        for ema in [0.0, 0.9] {
            let base = DualConfig {
                eta: 0.3,
                lambda_max: 5.0,
                lambda_0: 1.0,
                update_every: 3,
                ..DualConfig::default()
            };
            let pid = DualConfig {
                rule: DualRule::Pid {
                    kp: 0.0,
                    ki: 0.3,
                    kd: 0.0,
                    ema,
                },
                ..base.clone()
            };
            let mut a = DualController::new(base).unwrap();
            let mut b = DualController::new(pid).unwrap();
            let mut hit = (false, false);
            for i in 0..3000 {
                let w = 20.0 * rng.next_f64();
                // Alternating unfair and fair phases, so λ hits both bounds.
                let centre = if (i / 600) % 2 == 0 { 0.7 } else { 0.95 };
                let f = (centre + 0.2 * (rng.next_f64() - 0.5)).min(1.0);
                let e = ep("a", i, f * w, w);
                let (ua, ub) = (a.observe(&e), b.observe(&e));
                assert_eq!(ua.is_some(), ub.is_some());
                assert_eq!(a.lambda().to_bits(), b.lambda().to_bits(), "step {i}");
                assert_eq!(a.version(), b.version());
                hit.0 |= a.lambda() == 0.0;
                hit.1 |= a.lambda() == 5.0;
            }
            assert!(hit.0 && hit.1, "the sequence should touch both clip bounds");
        }
    }

    #[test]
    fn pid_hand_computed() {
        // kp 1, ki 0.5, kd 2, ema 0.5, λ_max 20, M 1, τ 0.85.
        let mut c = DualController::new(DualConfig {
            rule: DualRule::Pid {
                kp: 1.0,
                ki: 0.5,
                kd: 2.0,
                ema: 0.5,
            },
            update_every: 1,
            ..DualConfig::default()
        })
        .unwrap();
        // ḡ = 0.85·10 − 6.5 = 2: e = 2, I = 1, D = 0 → λ = 2 + 1 = 3
        let u = c.observe(&ep("a", 1, 6.5, 10.0)).unwrap();
        close(u.lambda, 3.0);
        // ḡ = 8.5 − 4.5 = 4: e = 0.5·2 + 0.5·4 = 3, I = 1 + 2 = 3, D = 3 − 2 = 1 → λ = 3 + 3 + 2 = 8
        let u = c.observe(&ep("a", 2, 4.5, 10.0)).unwrap();
        close(u.lambda, 8.0);
        // ḡ = 8.5 − 10 = −1.5: e = 1.5 − 0.75 = 0.75, I = 3 − 0.75 = 2.25, D = 0 → λ = 3
        let u = c.observe(&ep("a", 3, 10.0, 10.0)).unwrap();
        close(u.lambda, 3.0);
        close(c.state().integral, 2.25);
        // ḡ = −1.5: e = 0.375 − 0.75 = −0.375, I = 2.25 − 0.75 = 1.5, D = 0 → λ = 1.125
        let u = c.observe(&ep("a", 4, 10.0, 10.0)).unwrap();
        close(u.lambda, 1.125);
        // ḡ = −1.5: e = −0.1875 − 0.75 = −0.9375, I = 0.75 → λ = clip(−0.1875) = 0
        let u = c.observe(&ep("a", 5, 10.0, 10.0)).unwrap();
        assert_eq!(u.lambda, 0.0);
        close(c.state().integral, 0.75);
        assert_eq!(u.version, 5);
    }

    #[test]
    fn set_tau_takes_effect_at_next_update() {
        let mut c = DualController::new(DualConfig {
            eta: 1.0,
            update_every: 2,
            ..DualConfig::default()
        })
        .unwrap();
        c.observe(&ep("a", 1, 5.0, 10.0));
        c.set_tau(0.5).unwrap();
        // Still the old τ until the update.
        assert_eq!(c.tau(), 0.85);
        assert_eq!(c.version(), 0);
        // Both pending episodes are judged against τ = 0.5: (5 − 5, 5 − 4) → ḡ = 0.5.
        let u = c.observe(&ep("a", 2, 4.0, 10.0)).unwrap();
        assert_eq!(u.tau, 0.5);
        close(u.g_bar, 0.5);
        close(u.lambda, 0.5);
        assert_eq!(c.config().tau, 0.5);
        assert_eq!(c.state().pending_tau, None);
        // A τ change alone (λ unchanged, g = 0) still bumps the version.
        c.set_tau(0.4).unwrap();
        c.observe(&ep("a", 3, 4.0, 10.0));
        let u = c.observe(&ep("a", 4, 4.0, 10.0)).unwrap();
        assert_eq!((u.lambda, u.tau, u.version, u.changed), (0.5, 0.4, 2, true));
        assert!(matches!(
            c.set_tau(1.3),
            Err(DualError::Config { key: "tau", .. })
        ));
        for bad in [f64::NAN, 0.0] {
            assert!(
                matches!(c.set_tau(bad), Err(DualError::Config { key: "tau", .. })),
                "{bad}"
            );
        }
    }

    #[test]
    fn state_round_trip_resumes_identically() {
        let mut a = DualController::new(cfg(3)).unwrap();
        for i in 0..7 {
            a.observe(&ep("a", i, 2.0 + i as f64, 10.0));
        }
        a.set_tau(0.9).unwrap();
        let mut b = DualController::from_state(cfg(3), a.state().clone()).unwrap();
        for i in 7..20 {
            a.observe(&ep("a", i, 3.0, 10.0));
            b.observe(&ep("a", i, 3.0, 10.0));
        }
        assert_eq!(a.state(), b.state());
        // A state that does not fit the config is refused, naming the field.
        let mut s = a.state().clone();
        s.lambda = 25.0;
        assert!(matches!(
            DualController::from_state(cfg(3), s),
            Err(DualError::State {
                field: "lambda",
                ..
            })
        ));
        let mut s = a.state().clone();
        s.pending = vec![
            PendingEpisode {
                disc_f_active: 1.0,
                disc_active: 1.0,
                final_jfi: 1.0,
                length: 1,
            };
            3
        ];
        assert!(matches!(
            DualController::from_state(cfg(3), s),
            Err(DualError::State {
                field: "pending",
                ..
            })
        ));
    }

    #[test]
    fn config_validation_names_the_key() {
        let bad = [
            (
                DualConfig {
                    tau: 1.3,
                    ..DualConfig::default()
                },
                "tau must be in (0, 1], got 1.3",
            ),
            (
                DualConfig {
                    gamma: 0.0,
                    ..DualConfig::default()
                },
                "gamma must be in (0, 1], got 0",
            ),
            (
                DualConfig {
                    eta: -1.0,
                    ..DualConfig::default()
                },
                "eta must be in [0, inf), got -1",
            ),
            (
                DualConfig {
                    lambda_max: f64::INFINITY,
                    ..DualConfig::default()
                },
                "lambda_max must be in (0, inf), got inf",
            ),
            (
                DualConfig {
                    lambda_0: 21.0,
                    ..DualConfig::default()
                },
                "lambda_0 must be in [0, lambda_max], got 21",
            ),
            (
                DualConfig {
                    update_every: 0,
                    ..DualConfig::default()
                },
                "update_every must be in [1, 2^32), got 0",
            ),
            (
                DualConfig {
                    rule: DualRule::Pid {
                        kp: 0.0,
                        ki: 0.1,
                        kd: 0.0,
                        ema: 1.0,
                    },
                    ..DualConfig::default()
                },
                "rule.ema must be in [0, 1), got 1",
            ),
        ];
        for (c, msg) in bad {
            assert_eq!(c.validate().unwrap_err().to_string(), msg);
            assert_eq!(DualController::new(c).unwrap_err().to_string(), msg);
        }
    }

    #[test]
    fn summary_validation_names_the_field() {
        let ok = ep("a", 1, 5.0, 10.0);
        ok.validate().unwrap();
        let cases: Vec<(EpisodeSummary, &str)> = vec![
            (
                EpisodeSummary {
                    actor_id: String::new(),
                    ..ok.clone()
                },
                "actor_id",
            ),
            (
                EpisodeSummary {
                    actor_id: "x".repeat(MAX_ACTOR_ID_LEN + 1),
                    ..ok.clone()
                },
                "actor_id",
            ),
            (
                EpisodeSummary {
                    episode_id: MAX_EPISODE_ID + 1,
                    ..ok.clone()
                },
                "episode_id",
            ),
            (
                EpisodeSummary {
                    length: 0,
                    ..ok.clone()
                },
                "length",
            ),
            (
                EpisodeSummary {
                    disc_active: f64::NAN,
                    ..ok.clone()
                },
                "disc_active",
            ),
            (
                EpisodeSummary {
                    disc_active: -1.0,
                    ..ok.clone()
                },
                "disc_active",
            ),
            (
                EpisodeSummary {
                    disc_active: 10.5,
                    ..ok.clone()
                },
                "disc_active",
            ),
            (
                EpisodeSummary {
                    disc_f_active: f64::INFINITY,
                    ..ok.clone()
                },
                "disc_f_active",
            ),
            (
                EpisodeSummary {
                    disc_f_active: -0.5,
                    ..ok.clone()
                },
                "disc_f_active",
            ),
            (
                EpisodeSummary {
                    disc_f_active: 10.5,
                    disc_active: 10.0,
                    ..ok.clone()
                },
                "disc_f_active",
            ),
            (
                EpisodeSummary {
                    final_jfi: 1.2,
                    ..ok.clone()
                },
                "final_jfi",
            ),
            (
                EpisodeSummary {
                    final_jfi: -0.1,
                    ..ok.clone()
                },
                "final_jfi",
            ),
            (
                EpisodeSummary {
                    ret: f64::NEG_INFINITY,
                    ..ok.clone()
                },
                "ret",
            ),
        ];
        for (e, want) in cases {
            match e.validate() {
                Err(DualError::Episode { field, .. }) => assert_eq!(field, want),
                other => panic!("{want}: expected an episode error, got {other:?}"),
            }
        }
    }

    /// Issue #18, item 1: a summary whose sums exceed what its length and γ allow, or whose
    /// length exceeds the limit, moved λ to λ_max in one report.
    #[test]
    fn summaries_beyond_what_length_and_gamma_allow_are_refused() {
        let b = EpisodeBounds {
            gamma: 0.99,
            episode_limit: 50,
        };
        let field = |s: &EpisodeSummary| match s.validate_within(&b) {
            Err(DualError::Episode { field, .. }) => field,
            other => panic!("expected an episode error, got {other:?}"),
        };
        // The forged report of the issue.
        let mut forged = ep("a", 1, 0.0, 4e9);
        forged.length = u32::MAX;
        assert_eq!(field(&forged), "length");
        forged.length = 50;
        assert_eq!(field(&forged), "disc_active");
        // Exactly the most an honest 50-round episode can weigh: Σ_{t<50} 0.99^t.
        let mut acc = ConstraintAccumulator::new(0.99);
        for _ in 0..50 {
            acc.push(0.0, true);
        }
        let honest = acc.finish("a", 2, 0.0, false, 0.0, 50, 0);
        close(honest.disc_active, max_disc_weight(0.99, 50));
        honest.validate_within(&b).unwrap();
        // Slightly above it, for a shorter episode, or F-weighted above the plain sum.
        let mut over = honest.clone();
        over.disc_active *= 1.0 + 1e-6;
        assert_eq!(field(&over), "disc_active");
        let mut short = honest.clone();
        short.length = 10;
        assert_eq!(field(&short), "disc_active");
        let mut f = ep("a", 3, 5.0, 5.0);
        f.disc_f_active = f64::from_bits(5.0f64.to_bits() + 1);
        assert_eq!(field(&f), "disc_f_active");
        // γ = 1: the bound is the length itself.
        assert_eq!(max_disc_weight(1.0, 7), 7.0);
    }

    /// Issue #18, item 8: unknown keys inside `rule = { kind = … }` were silently taken.
    /// One case per variant, and a round trip of each.
    #[test]
    fn rule_tables_refuse_keys_their_kind_does_not_take() {
        let parse = |t: &str| toml::from_str::<DualConfig>(t).map_err(|e| e.to_string());
        let err = |t: &str| parse(t).unwrap_err();
        let e = err("rule = { kind = \"projected\", ki = 0.5 }");
        assert!(
            e.contains("unknown field `ki` for rule kind \"projected\""),
            "{e}"
        );
        let e = err("rule = { kind = \"projected\", bogus = 1 }");
        assert!(e.contains("unknown field `bogus`"), "{e}");
        let e = err("rule = { kind = \"pid\", kp = 0.0, ki = 0.5, kd = 0.0, bogus = 1 }");
        assert!(e.contains("unknown field `bogus`"), "{e}");
        let e = err("rule = { kind = \"pid\", kp = 0.0, kd = 0.0 }");
        assert!(
            e.contains("missing field `ki` for rule kind \"pid\""),
            "{e}"
        );
        let e = err("rule = { kind = \"bang_bang\" }");
        assert!(e.contains("bang_bang"), "{e}");
        for rule in [
            DualRule::Projected,
            DualRule::Pid {
                kp: 0.1,
                ki: 0.2,
                kd: 0.3,
                ema: 0.5,
            },
        ] {
            let c = DualConfig {
                rule,
                ..DualConfig::default()
            };
            assert_eq!(parse(&toml::to_string(&c).unwrap()), Ok(c));
        }
        let pid = parse("rule = { kind = \"pid\", kp = 1.0, ki = 0.5, kd = 0.0 }").unwrap();
        assert_eq!(
            pid.rule,
            DualRule::Pid {
                kp: 1.0,
                ki: 0.5,
                kd: 0.0,
                ema: 0.0
            }
        );
    }
}
