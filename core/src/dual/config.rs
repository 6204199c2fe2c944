//! `[dual]`: the controller's settings (`DualConfig`, with the update rule `DualRule`), their
//! checks, and the errors the controller gives (`DualError`).

use serde::{Deserialize, Serialize};

use crate::range::{Bounded, Range};

use crate::constraint::{Cost, CostKind, IdleRule};

/// Why a config, an episode summary or a saved state was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DualError {
    /// A configuration value is out of range.
    #[error("{key} must be in {range}, got {value}")]
    Config {
        key: &'static str,
        range: String,
        value: String,
    },
    /// A key was given where it does not apply.
    #[error("{key} does not apply here: {why}")]
    NotApplicable { key: &'static str, why: String },
    /// An episode summary field is invalid.
    #[error("{field}: {reason}")]
    Episode { field: &'static str, reason: String },
    /// A saved controller state does not fit the config (or is itself inconsistent).
    #[error("state.{field}: {reason}")]
    State { field: &'static str, reason: String },
}

pub(crate) fn config_err(
    key: &'static str,
    range: &'static str,
    value: impl ToString,
) -> DualError {
    DualError::Config {
        key,
        range: range.to_string(),
        value: value.to_string(),
    }
}

/// The update rule for λ. In TOML: `{ kind = "projected" }` or
/// `{ kind = "pid", kp, ki, kd, ema }`; a key the kind does not take is an error naming it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(try_from = "RawRule", into = "RawRule")]
pub enum DualRule {
    /// `λ ← clip(λ + η·ḡ, 0, λ_max)` (the paper's rule).
    #[default]
    Projected,
    /// PID Lagrangian (Stooke, Achiam & Abbeel 2020) on the error ḡ:
    ///
    /// ```text
    /// e_s   = ema·e_s' + (1 − ema)·ḡ          (e_s = ḡ at the first update)
    /// I     = clip(I + ki·ḡ, 0, λ_max)        (I_0 = λ_0)
    /// D     = max(0, e_s − e_s')              (0 at the first update)
    /// λ     = clip(kp·e_s + I + kd·D, 0, λ_max)
    /// ```
    ///
    /// The integrator is kept in units of λ and projected onto [0, λ_max] itself (not
    /// only the output): that is the anti-windup of Stooke et al., and it is what makes
    /// `kp = kd = 0, ki = η` the projected rule *exactly* — `I` then follows the same
    /// floating-point operations as λ does under [`DualRule::Projected`]. The EMA
    /// smooths only the P and D terms (as in Stooke et al.); the integral uses raw ḡ.
    Pid {
        kp: f64,
        ki: f64,
        kd: f64,
        /// EMA coefficient in [0, 1); 0 disables smoothing.
        ema: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum RuleKind {
    Projected,
    Pid,
}

/// [`DualRule`]'s wire form. serde's `deny_unknown_fields` does not reach into an
/// internally tagged enum's variants (`{ kind = "projected", ki = 0.5, bogus = 1 }` was
/// taken), so the rule is read flat, with every key optional, and then checked per kind.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawRule {
    kind: RuleKind,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    kp: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ki: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    kd: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ema: Option<f64>,
}

impl TryFrom<RawRule> for DualRule {
    type Error = String;

    fn try_from(r: RawRule) -> Result<Self, String> {
        let given = [("kp", r.kp), ("ki", r.ki), ("kd", r.kd), ("ema", r.ema)];
        match r.kind {
            RuleKind::Projected => match given.iter().find(|(_, v)| v.is_some()) {
                Some((key, _)) => Err(format!(
                    "unknown field `{key}` for rule kind \"projected\" (it takes no other key)"
                )),
                None => Ok(DualRule::Projected),
            },
            RuleKind::Pid => {
                let need = |key: &str, v: Option<f64>| {
                    v.ok_or_else(|| format!("missing field `{key}` for rule kind \"pid\""))
                };
                Ok(DualRule::Pid {
                    kp: need("kp", r.kp)?,
                    ki: need("ki", r.ki)?,
                    kd: need("kd", r.kd)?,
                    ema: r.ema.unwrap_or(0.0),
                })
            }
        }
    }
}

impl From<DualRule> for RawRule {
    fn from(r: DualRule) -> Self {
        match r {
            DualRule::Projected => RawRule {
                kind: RuleKind::Projected,
                kp: None,
                ki: None,
                kd: None,
                ema: None,
            },
            DualRule::Pid { kp, ki, kd, ema } => RawRule {
                kind: RuleKind::Pid,
                kp: Some(kp),
                ki: Some(ki),
                kd: Some(kd),
                ema: Some(ema),
            },
        }
    }
}

/// Everything that defines the constraint and how λ moves. Defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DualConfig {
    /// Fairness threshold τ on F(w_t), in (0, 1].
    pub tau: f64,
    /// Discount γ of the constraint cost, in (0, 1].
    pub gamma: f64,
    /// Dual step size η, ≥ 0 (0 keeps λ fixed at λ_0).
    pub eta: f64,
    /// Upper bound of λ, > 0.
    pub lambda_max: f64,
    /// Initial λ, in [0, λ_max].
    pub lambda_0: f64,
    /// M: accepted episodes per update, ≥ 1.
    pub update_every: u32,
    /// Divide each episode's ḡ by its Σγ^t·active_t so η does not depend on episode length.
    pub normalize: bool,
    /// The update rule.
    pub rule: DualRule,
    /// What an episode is charged (`constraint::CostKind`): the paper's `stepwise`, or
    /// `terminal` / `chance`, charged once at the last transition.
    pub cost: CostKind,
    /// δ of `cost = "chance"`: the share of episodes allowed to miss τ, in [0, 1). Only
    /// that cost takes it (default 0.05 there).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delta: Option<f64>,
    /// How a round or episode with no work is charged (`constraint::IdleRule`).
    pub idle: IdleRule,
    /// λ stays at λ_0 until the accepted episodes hold this many env steps (a warm-up that
    /// lets the task be learned first, as the authors' `adaptive_lambda_scheduler` does);
    /// 0 (default) moves λ from the first update.
    pub warmup_steps: u64,
    /// Constraint tightening: every charge (the dual's ḡ and the reward's c) is computed at
    /// min(τ + margin, 1), while "met" (metrics, the report) stays F(w_T) ≥ τ. In [0, 1);
    /// 0 (default, the paper) charges at τ. A chance constraint at τ is met by any split
    /// with F just above τ; a margin asks for a split that keeps τ with room to spare.
    #[serde(skip_serializing_if = "crate::skip::is_zero")]
    pub margin: f64,
}

/// δ of the chance cost when `dual.delta` is not given.
pub const DEFAULT_CHANCE_DELTA: f64 = 0.05;

impl Default for DualConfig {
    fn default() -> Self {
        Self {
            tau: 0.85,
            gamma: 0.99,
            eta: 0.01,
            lambda_max: 20.0,
            lambda_0: 0.0,
            update_every: 8,
            normalize: false,
            rule: DualRule::Projected,
            cost: CostKind::Stepwise,
            delta: None,
            idle: IdleRule::Free,
            warmup_steps: 0,
            margin: 0.0,
        }
    }
}

/// `value` of `key` inside `range`, or the error naming both.
fn within<T: Bounded>(key: &'static str, value: T, range: Range<T>) -> Result<(), DualError> {
    range
        .check(value)
        .map_err(|(range, value)| DualError::Config { key, range, value })
}

/// τ's allowed range, everywhere it is read (the config, the coordinator, `--tau`).
pub const TAU_RANGE: Range<f64> = Range::OpenClosed(0.0, 1.0);

pub(crate) fn check_tau(tau: f64) -> Result<(), DualError> {
    within("tau", tau, TAU_RANGE)
}

impl DualConfig {
    /// Checks every key against its allowed range.
    pub fn validate(&self) -> Result<(), DualError> {
        check_tau(self.tau)?;
        within("gamma", self.gamma, Range::OpenClosed(0.0, 1.0))?;
        within("eta", self.eta, Range::From(0.0))?;
        within("lambda_max", self.lambda_max, Range::Above(0.0))?;
        if !(self.lambda_0.is_finite() && self.lambda_0 >= 0.0 && self.lambda_0 <= self.lambda_max)
        {
            return Err(config_err("lambda_0", "[0, lambda_max]", self.lambda_0));
        }
        if self.update_every == 0 {
            return Err(config_err("update_every", "[1, 2^32)", self.update_every));
        }
        within("margin", self.margin, Range::ClosedOpen(0.0, 1.0))?;
        self.validate_cost()?;
        if let DualRule::Pid { kp, ki, kd, ema } = self.rule {
            for (key, v) in [("rule.kp", kp), ("rule.ki", ki), ("rule.kd", kd)] {
                within(key, v, Range::From(0.0))?;
            }
            within("rule.ema", ema, Range::ClosedOpen(0.0, 1.0))?;
        }
        Ok(())
    }

    /// The keys of the cost: δ only for the chance cost, `normalize` only for the stepwise.
    fn validate_cost(&self) -> Result<(), DualError> {
        match (self.cost, self.delta) {
            (CostKind::Chance, Some(d)) => within("delta", d, Range::ClosedOpen(0.0, 1.0))?,
            (CostKind::Chance, _) | (_, None) => {}
            (kind, Some(_)) => {
                return Err(DualError::NotApplicable {
                    key: "delta",
                    why: format!("only cost = \"chance\" takes it, not \"{}\"", kind.name()),
                });
            }
        }
        if self.normalize && self.cost.is_terminal() {
            return Err(DualError::NotApplicable {
                key: "normalize",
                why: format!(
                    "only cost = \"stepwise\" is a discounted sum to normalise, not \"{}\"",
                    self.cost.name()
                ),
            });
        }
        Ok(())
    }

    /// The constraint's cost at `tau` (the effective τ), charged at min(τ + margin, 1).
    pub fn cost_at(&self, tau: f64) -> Cost {
        Cost {
            kind: self.cost,
            idle: self.idle,
            tau: (tau + self.margin).min(1.0),
            delta: self.delta.unwrap_or(DEFAULT_CHANCE_DELTA),
        }
    }

    /// Whether every constraint key is the paper's (the ones a run without the dual may
    /// not set).
    pub fn cost_is_papers(&self) -> bool {
        self.cost == CostKind::Stepwise
            && self.delta.is_none()
            && self.idle == IdleRule::Free
            && self.warmup_steps == 0
            && self.margin == 0.0
    }

    /// The rule's name as the protocol and the metrics spell it.
    pub fn rule_name(&self) -> &'static str {
        match self.rule {
            DualRule::Projected => "projected",
            DualRule::Pid { .. } => "pid",
        }
    }
}
