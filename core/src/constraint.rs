//! The constraint's cost: the one home of what a step or an episode is charged, read by the
//! dual step (`dual::DualController`), by the learner's reward shaping (`replay::Shaper`)
//! and by every "did the episode meet τ" count (metrics, the report).
//!
//! Three costs (`dual.cost`):
//!
//! | kind | c_t the reward carries (×λ) | what one episode adds to the dual's mean ḡ |
//! |------|-----------------------------|---------------------------------------------|
//! | `stepwise` (the paper) | `τ − F(w_t)` every round | `Σ_t γ^t c_t` |
//! | `terminal` | `τ − F(w_T)` at the last transition only | `τ − F(w_T)` |
//! | `chance` | `1[F(w_T) < τ] − δ` at the last transition only | `1[F(w_T) < τ] − δ` |
//!
//! `terminal` is exactly the quantity the table measures, averaged over episodes: λ rises
//! while the mean final F stays below τ. `chance` is the chance constraint
//! P(F(w_T) < τ) ≤ δ: λ rises exactly while more than a share δ of episodes miss τ.
//!
//! Idleness (`dual.idle`): under `free` (the paper, and the authors' wrapper) a round with
//! Σw_t = 0 is charged nothing and F(0) = 1 for the terminal costs, so doing nothing is
//! free. Under `violation` F(0) := 0 in the cost: an idle round costs τ, an episode that
//! ends with Σw_T = 0 the most a terminal cost can charge. Whatever the rule, an episode
//! that ends idle never *meets* the constraint ([`meets`]).

use serde::{Deserialize, Serialize};

/// What the dual reads and the reward carries (`dual.cost`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CostKind {
    /// `c_t = τ − F(w_t)` on every round, discounted in the dual (the paper's eq. 12–13).
    #[default]
    Stepwise,
    /// `c = τ − F(w_T)` once, at the last transition; the dual averages it undiscounted.
    Terminal,
    /// `c = 1[F(w_T) < τ] − δ` once, at the last transition (`dual.delta` = δ).
    Chance,
}

impl CostKind {
    pub fn name(self) -> &'static str {
        match self {
            CostKind::Stepwise => "stepwise",
            CostKind::Terminal => "terminal",
            CostKind::Chance => "chance",
        }
    }

    /// Whether the cost is charged once, at the episode's last transition.
    pub fn is_terminal(self) -> bool {
        !matches!(self, CostKind::Stepwise)
    }
}

/// How a round or an episode with no work (Σw = 0) is charged (`dual.idle`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum IdleRule {
    /// Uncharged (stepwise) and F(0) = 1 (terminal costs): the paper's §7.
    #[default]
    Free,
    /// F(0) := 0 in the cost: idleness is the worst violation, never the cheapest way out.
    Violation,
}

impl IdleRule {
    pub fn name(self) -> &'static str {
        match self {
            IdleRule::Free => "free",
            IdleRule::Violation => "violation",
        }
    }
}

/// Whether an episode met the constraint: F(w_T) ≥ τ with some work done. An episode that
/// ends with Σw_T = 0 is *not* fair, whatever F(0) is defined as: it is an idle team.
/// `worked`: Σw_T > 0.
pub fn meets(final_jfi: f64, worked: bool, tau: f64) -> bool {
    worked && final_jfi >= tau
}

/// Whether an episode's end satisfies complementary slackness within `eps`:
/// λ·|τ − F(w_T)| ≤ ε, F read as "met" reads it (an idle end is F = 0, the whole slack τ).
/// The one KKT rule: metrics, the report and the coordinator's window all call this.
pub fn kkt_holds(lambda: f64, final_jfi: f64, worked: bool, tau: f64, eps: f64) -> bool {
    let f = if worked { final_jfi } else { 0.0 };
    lambda * (tau - f).abs() <= eps
}

/// How many of an evaluation's episodes met τ and held KKT: the numbers every "constraint
/// sat" and "KKT sat" is the share of. `ends`: each episode's F(w_T) and whether any work
/// was done (Σw_T > 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Tally {
    pub met: u32,
    pub kkt: u32,
    pub episodes: u32,
}

impl Tally {
    pub fn of(
        ends: impl IntoIterator<Item = (f64, bool)>,
        lambda: f64,
        tau: f64,
        eps: f64,
    ) -> Self {
        let mut t = Tally::default();
        for (f, worked) in ends {
            t.episodes += 1;
            t.met += meets(f, worked, tau) as u32;
            t.kkt += kkt_holds(lambda, f, worked, tau, eps) as u32;
        }
        t
    }

    /// Share of the episodes that met τ (NaN for none).
    pub fn constraint_sat(&self) -> f64 {
        share(self.met, self.episodes)
    }

    /// Share of the episodes that held KKT (NaN for none).
    pub fn kkt_sat(&self) -> f64 {
        share(self.kkt, self.episodes)
    }
}

fn share(k: u32, n: u32) -> f64 {
    if n == 0 {
        f64::NAN
    } else {
        k as f64 / n as f64
    }
}

/// One constraint, resolved for one τ: what every charge is computed from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cost {
    pub kind: CostKind,
    pub idle: IdleRule,
    pub tau: f64,
    /// δ of the chance cost (unused by the others).
    pub delta: f64,
}

impl Cost {
    /// The paper's cost at `tau`.
    pub fn stepwise(tau: f64) -> Self {
        Self {
            kind: CostKind::Stepwise,
            idle: IdleRule::Free,
            tau,
            delta: 0.0,
        }
    }

    /// F as the cost sees it: `jfi`, or 0 for no work under [`IdleRule::Violation`].
    fn f(&self, jfi: f64, active: bool) -> f64 {
        match (active, self.idle) {
            (false, IdleRule::Violation) => 0.0,
            _ => jfi,
        }
    }

    /// The terminal costs' charge from the final F and whether any work was done.
    fn terminal(&self, final_jfi: f64, active: bool) -> f64 {
        let f = self.f(final_jfi, active);
        match self.kind {
            CostKind::Chance => (f < self.tau) as u8 as f64 - self.delta,
            _ => self.tau - f,
        }
    }

    /// `c_t` of one round (F(w_t) after it, `active` = Σw_t > 0, `last` = the episode's
    /// last transition): what the shaped reward subtracts, times λ.
    pub fn step(&self, jfi: f64, active: bool, last: bool) -> f64 {
        match self.kind {
            CostKind::Stepwise if !active && self.idle == IdleRule::Free => 0.0,
            CostKind::Stepwise => self.tau - self.f(jfi, active),
            _ if last => self.terminal(jfi, active),
            _ => 0.0,
        }
    }

    /// One episode's contribution to ḡ, from what its summary carries: the two discounted
    /// sums Σγ^t F·active and Σγ^t active, F(w_T), its length, and the dual's γ. With
    /// `normalize` (stepwise only) the sum is divided by Σγ^t active (or by Σγ^t under
    /// [`IdleRule::Violation`], which charges every round).
    pub fn episode(&self, e: &EpisodeCost, gamma: f64, normalize: bool) -> f64 {
        // Σw_T = 0 exactly when no round was active: workloads only grow.
        let active = e.disc_active > 0.0;
        if self.kind.is_terminal() {
            return self.terminal(e.final_jfi, active);
        }
        let weight = match self.idle {
            IdleRule::Free => e.disc_active,
            IdleRule::Violation => crate::dual::max_disc_weight(gamma, e.length),
        };
        let g = self.tau * weight - e.disc_f_active;
        if normalize && weight > 0.0 {
            g / weight
        } else {
            g
        }
    }
}

/// What an episode's cost is computed from (a summary's fields, or a pending episode's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeCost {
    pub disc_f_active: f64,
    pub disc_active: f64,
    pub final_jfi: f64,
    pub length: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cost(kind: CostKind, idle: IdleRule) -> Cost {
        Cost {
            kind,
            idle,
            tau: 0.8,
            delta: 0.1,
        }
    }

    /// A hand-made episode of 3 rounds: idle, then F = 1/3 (one agent worked), then F = 0.5.
    const JFI: [f64; 3] = [1.0, 1.0 / 3.0, 0.5];
    const ACTIVE: [bool; 3] = [false, true, true];

    fn charges(c: &Cost) -> Vec<f64> {
        (0..3).map(|t| c.step(JFI[t], ACTIVE[t], t == 2)).collect()
    }

    fn summary(gamma: f64) -> EpisodeCost {
        EpisodeCost {
            disc_f_active: gamma / 3.0 + gamma * gamma * 0.5,
            disc_active: gamma + gamma * gamma,
            final_jfi: 0.5,
            length: 3,
        }
    }

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }

    #[test]
    fn stepwise_free_is_the_papers_cost() {
        let c = cost(CostKind::Stepwise, IdleRule::Free);
        let got = charges(&c);
        close(got[0], 0.0);
        close(got[1], 0.8 - 1.0 / 3.0);
        close(got[2], 0.3);
        // ḡ = Σγ^t c_t with γ = 0.5.
        let g = 0.5 * (0.8 - 1.0 / 3.0) + 0.25 * 0.3;
        close(c.episode(&summary(0.5), 0.5, false), g);
        // Normalised by Σγ^t active = 0.75.
        close(c.episode(&summary(0.5), 0.5, true), g / 0.75);
    }

    #[test]
    fn stepwise_violation_charges_an_idle_round_tau() {
        let c = cost(CostKind::Stepwise, IdleRule::Violation);
        let got = charges(&c);
        close(got[0], 0.8);
        close(got[1], 0.8 - 1.0 / 3.0);
        close(got[2], 0.3);
        let g = 0.8 + 0.5 * (0.8 - 1.0 / 3.0) + 0.25 * 0.3;
        close(c.episode(&summary(0.5), 0.5, false), g);
        // Normalised by Σ_{t<3} γ^t = 1.75: every round is charged.
        close(c.episode(&summary(0.5), 0.5, true), g / 1.75);
    }

    #[test]
    fn terminal_cost_is_charged_once_and_undiscounted() {
        let c = cost(CostKind::Terminal, IdleRule::Free);
        assert_eq!(charges(&c)[..2], [0.0, 0.0]);
        close(charges(&c)[2], 0.3);
        close(c.episode(&summary(0.5), 0.5, false), 0.3);
        let chance = cost(CostKind::Chance, IdleRule::Free);
        close(charges(&chance)[2], 1.0 - 0.1);
        close(chance.episode(&summary(0.5), 0.5, false), 0.9);
        // A fair end: F = 0.9 ≥ τ.
        let fair = EpisodeCost {
            final_jfi: 0.9,
            ..summary(0.5)
        };
        close(c.episode(&fair, 0.5, false), 0.8 - 0.9);
        close(chance.episode(&fair, 0.5, false), -0.1);
    }

    #[test]
    fn an_idle_episode_is_free_or_the_worst_violation() {
        // Nothing done in 4 rounds: F(0) = 1 from the simulator, no active round.
        let idle = EpisodeCost {
            disc_f_active: 0.0,
            disc_active: 0.0,
            final_jfi: 1.0,
            length: 4,
        };
        let free = |k| cost(k, IdleRule::Free);
        let viol = |k| cost(k, IdleRule::Violation);
        close(free(CostKind::Stepwise).episode(&idle, 0.5, false), 0.0);
        close(
            free(CostKind::Terminal).episode(&idle, 0.5, false),
            0.8 - 1.0,
        );
        close(free(CostKind::Chance).episode(&idle, 0.5, false), -0.1);
        close(
            viol(CostKind::Stepwise).episode(&idle, 0.5, false),
            0.8 * 1.875,
        );
        close(viol(CostKind::Terminal).episode(&idle, 0.5, false), 0.8);
        close(viol(CostKind::Chance).episode(&idle, 0.5, false), 0.9);
        // Step charges of the idle last round.
        close(viol(CostKind::Terminal).step(1.0, false, true), 0.8);
        close(viol(CostKind::Stepwise).step(1.0, false, false), 0.8);
        close(free(CostKind::Stepwise).step(1.0, false, false), 0.0);
    }

    #[test]
    fn an_idle_episode_never_meets_the_constraint() {
        assert!(!meets(1.0, false, 0.5));
        assert!(meets(1.0, true, 0.5));
        assert!(meets(0.5, true, 0.5));
        assert!(!meets(0.49, true, 0.5));
    }

    #[test]
    fn kkt_reads_an_idle_end_as_the_whole_slack() {
        // λ = 0: slack is free, whatever the end.
        assert!(kkt_holds(0.0, 1.0, false, 0.8, 0.1));
        // An idle end has F(0) = 1 from the simulator but slack τ − 0 = τ here.
        assert!(!kkt_holds(1.0, 1.0, false, 0.8, 0.1));
        assert!(kkt_holds(1.0, 0.85, true, 0.8, 0.1));
        assert!(!kkt_holds(10.0, 0.85, true, 0.8, 0.1));
        let t = Tally::of(
            [(1.0, false), (0.9, true), (0.5, true), (0.8, true)],
            0.5,
            0.8,
            0.06,
        );
        assert_eq!((t.met, t.kkt, t.episodes), (2, 2, 4));
        assert_eq!(t.constraint_sat(), 0.5);
        assert!(Tally::default().constraint_sat().is_nan());
    }

    #[test]
    fn summed_step_charges_equal_the_episode_cost_for_stepwise() {
        // The reward and the dual read the same cost: Σγ^t c_t from the step charges
        // equals the summary form, for both idle rules.
        for idle in [IdleRule::Free, IdleRule::Violation] {
            let c = cost(CostKind::Stepwise, idle);
            let by_steps: f64 = charges(&c)
                .iter()
                .enumerate()
                .map(|(t, x)| 0.5f64.powi(t as i32) * x)
                .sum();
            close(by_steps, c.episode(&summary(0.5), 0.5, false));
        }
    }
}
