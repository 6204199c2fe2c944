//! The one typed training config (TOML): `[scenario]`, `[qmix]`, `[shaping]`,
//! `[dual]`, `[run]`. Every section denies unknown keys and defaults to the
//! design's values (EPyMARL QMIX + the paper's Table 2); validation names the
//! key and its allowed range.

use fairgne_core::dual::DualConfig;
use fairgne_core::range::{Bounded, Range};
use fairgne_hospital::Scenario;
use serde::{Deserialize, Serialize};

mod error;
mod ppo;
mod qmix;
pub mod recipe;
pub mod reference;

pub use error::*;
pub use ppo::*;
pub use qmix::*;

/// How the learner shapes the raw reward when it samples a batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(try_from = "RawShaping", into = "RawShaping")]
pub enum Shaping {
    /// Plain QMIX: r̃ = r.
    None,
    /// FairSkillMARL's fixed penalty: r̃ = r − λ·G(w_t) when Σw_t > 0.
    Gini { lambda: f64 },
    /// Fair-GNE: r̃ = r − λ·(τ − F(w_t)) when Σw_t > 0, λ from the dual controller.
    #[default]
    FairGne,
    /// Diagnostic variant (not the paper's): only the violation is charged,
    /// r̃ = r − λ·max(0, τ − F(w_t)) when Σw_t > 0, so a fair team earns no bonus
    /// for prolonging an episode. λ moves exactly as for `fair_gne`.
    FairGnePenalty,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum ShapingMode {
    None,
    Gini,
    FairGne,
    FairGnePenalty,
}

/// [`Shaping`]'s TOML form, read flat: serde's `deny_unknown_fields` does not reach into an
/// internally tagged enum's unit variants (`mode = "fair_gne"` with `lambda = 5` was taken),
/// so every key is optional here and checked per mode.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawShaping {
    mode: ShapingMode,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lambda: Option<f64>,
}

impl TryFrom<RawShaping> for Shaping {
    type Error = String;

    fn try_from(r: RawShaping) -> Result<Self, String> {
        match (r.mode, r.lambda) {
            (ShapingMode::Gini, Some(lambda)) => Ok(Shaping::Gini { lambda }),
            (ShapingMode::Gini, None) => Err("missing field `lambda` for mode \"gini\"".into()),
            (mode, Some(_)) => Err(format!(
                "unknown field `lambda` for mode \"{}\" (only \"gini\" takes it)",
                Shaping::from(mode).name()
            )),
            (mode, None) => Ok(Shaping::from(mode)),
        }
    }
}

impl From<ShapingMode> for Shaping {
    fn from(m: ShapingMode) -> Self {
        match m {
            ShapingMode::None => Shaping::None,
            // Only reached with a λ (see `try_from`); 0 is never used.
            ShapingMode::Gini => Shaping::Gini { lambda: 0.0 },
            ShapingMode::FairGne => Shaping::FairGne,
            ShapingMode::FairGnePenalty => Shaping::FairGnePenalty,
        }
    }
}

impl From<Shaping> for RawShaping {
    fn from(s: Shaping) -> Self {
        let (mode, lambda) = match s {
            Shaping::None => (ShapingMode::None, None),
            Shaping::Gini { lambda } => (ShapingMode::Gini, Some(lambda)),
            Shaping::FairGne => (ShapingMode::FairGne, None),
            Shaping::FairGnePenalty => (ShapingMode::FairGnePenalty, None),
        };
        RawShaping { mode, lambda }
    }
}

impl Shaping {
    /// Whether λ comes from the dual controller (the Fair-GNE modes).
    pub fn uses_dual(&self) -> bool {
        matches!(self, Shaping::FairGne | Shaping::FairGnePenalty)
    }

    pub fn name(&self) -> &'static str {
        match self {
            Shaping::None => "none",
            Shaping::Gini { .. } => "gini",
            Shaping::FairGne => "fair_gne",
            Shaping::FairGnePenalty => "fair_gne_penalty",
        }
    }
}

/// Run control.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Total env steps.
    pub t_max: u64,
    pub seed: u64,
    /// Evaluate every this many env steps (and at 0 and at the end).
    pub eval_every: u64,
    pub eval_episodes: u32,
    /// ε of the evaluation episodes (the paper's Table 2: 0.1).
    pub eval_epsilon: f64,
    /// Write a checkpoint every this many env steps (0: only at the end).
    pub checkpoint_every: u64,
    /// KKT satisfaction: an episode counts if λ·|τ − F(w_T)| ≤ this.
    pub kkt_epsilon: f64,
    /// Where an evaluation's episodes draw their actions from (absent: `shared`, the
    /// committed runs' evaluations). Not written out when `shared`.
    #[serde(skip_serializing_if = "fairgne_core::skip::is_zero")]
    pub eval_streams: EvalStreams,
}

/// How an evaluation's episodes draw their random actions (ε-greedy's, or the policy's
/// samples): the environment itself is deterministic, so this is all that tells two
/// evaluation episodes apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalStreams {
    /// One stream for the whole run, the episodes played one after another (each starts
    /// where the previous one left the stream): the default, which every committed run's
    /// evaluations used and reproduce with.
    #[default]
    Shared,
    /// Episode `i` of an evaluation draws from its own stream (derived from one draw of
    /// the run's evaluation stream and `i`), so the episodes are independent and are played
    /// together, with one forward pass of the agent network per round for all of them. Gives
    /// exactly what playing each episode alone from its stream gives; other numbers than
    /// `shared` (other draws), with the same distribution.
    PerEpisode,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            t_max: 700_000,
            seed: 1,
            eval_every: 10_000,
            eval_episodes: 50,
            eval_epsilon: 0.1,
            checkpoint_every: 50_000,
            kkt_epsilon: 0.1,
            eval_streams: EvalStreams::Shared,
        }
    }
}

impl RunConfig {
    /// Every `[run]` key in its range.
    fn validate(&self) -> Result<(), ConfigError> {
        let r = self;
        within("run.t_max", r.t_max, Range::AtLeast(1))?;
        within("run.eval_every", r.eval_every, Range::AtLeast(1))?;
        within("run.eval_episodes", r.eval_episodes, Range::AtLeast(1))?;
        within("run.eval_epsilon", r.eval_epsilon, Range::Closed(0.0, 1.0))?;
        within("run.kkt_epsilon", r.kkt_epsilon, Range::From(0.0))?;
        Ok(())
    }
}

/// The whole training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub scenario: Scenario,
    pub algorithm: AlgorithmConfig,
    pub qmix: QmixConfig,
    pub ppo: PpoConfig,
    pub shaping: Shaping,
    pub dual: DualConfig,
    pub run: RunConfig,
}

/// The default configs in `deploy/configs/`, compiled in so a name works too.
pub const BUILTIN_CONFIGS: &[(&str, &str)] = &[
    ("qmix", include_str!("../../deploy/configs/qmix.toml")),
    ("gini-10", include_str!("../../deploy/configs/gini-10.toml")),
    ("gini-50", include_str!("../../deploy/configs/gini-50.toml")),
    (
        "fair-gne-tau-0.85",
        include_str!("../../deploy/configs/fair-gne-tau-0.85.toml"),
    ),
    (
        "fair-gne-tau-0.75",
        include_str!("../../deploy/configs/fair-gne-tau-0.75.toml"),
    ),
    (
        "fair-gne-tau-0.65",
        include_str!("../../deploy/configs/fair-gne-tau-0.65.toml"),
    ),
    (
        "fair-gne-tau-0.55",
        include_str!("../../deploy/configs/fair-gne-tau-0.55.toml"),
    ),
    ("mappo", include_str!("../../deploy/configs/mappo.toml")),
    (
        "mappo-fair-gne-tau-0.85",
        include_str!("../../deploy/configs/mappo-fair-gne-tau-0.85.toml"),
    ),
    (
        "mappo-fair-gne-tau-0.85-episodic",
        include_str!("../../deploy/configs/mappo-fair-gne-tau-0.85-episodic.toml"),
    ),
    ("ippo", include_str!("../../deploy/configs/ippo.toml")),
    (
        "ippo-fair-gne-tau-0.85",
        include_str!("../../deploy/configs/ippo-fair-gne-tau-0.85.toml"),
    ),
    (
        "fair-gne-chance-tau-0.85",
        include_str!("../../deploy/configs/fair-gne-chance-tau-0.85.toml"),
    ),
    (
        "fair-gne-chance-lr-decay-tau-0.85",
        include_str!("../../deploy/configs/fair-gne-chance-lr-decay-tau-0.85.toml"),
    ),
    (
        "mappo-fair-gne-chance-tau-0.85",
        include_str!("../../deploy/configs/mappo-fair-gne-chance-tau-0.85.toml"),
    ),
    (
        "ippo-fair-gne-chance-tau-0.85",
        include_str!("../../deploy/configs/ippo-fair-gne-chance-tau-0.85.toml"),
    ),
    (
        "fair-gne-chance-lr-decay-margin-tau-0.85",
        include_str!("../../deploy/configs/fair-gne-chance-lr-decay-margin-tau-0.85.toml"),
    ),
    (
        "fair-gne-chance-lr-decay-margin-target-100-tau-0.85",
        include_str!(
            "../../deploy/configs/fair-gne-chance-lr-decay-margin-target-100-tau-0.85.toml"
        ),
    ),
    (
        "mappo-fair-gne-chance-margin-tau-0.85",
        include_str!("../../deploy/configs/mappo-fair-gne-chance-margin-tau-0.85.toml"),
    ),
    (
        "ippo-fair-gne-chance-margin-tau-0.85",
        include_str!("../../deploy/configs/ippo-fair-gne-chance-margin-tau-0.85.toml"),
    ),
];

pub fn builtin(name: &str) -> Result<&'static str, ConfigError> {
    BUILTIN_CONFIGS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
        .ok_or_else(|| ConfigError::UnknownBuiltin {
            name: name.to_string(),
            known: BUILTIN_CONFIGS
                .iter()
                .map(|(n, _)| *n)
                .collect::<Vec<_>>()
                .join(", "),
        })
}

fn range_err(key: &str, range: &str, value: impl ToString) -> ConfigError {
    ConfigError::OutOfRange {
        key: key.to_string(),
        range: range.to_string(),
        value: value.to_string(),
    }
}

/// A key's condition that is not a plain range (it names another key), with its range text.
fn check(
    ok: bool,
    key: &str,
    range: &'static str,
    value: impl ToString,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(range_err(key, range, value))
    }
}

/// The first `[dual]` key whose value is not the default: what a config without a multiplier
/// set for nothing. Every key, in the table's order (the rule's kind and gains included).
fn first_non_default_dual_key(d: &DualConfig) -> Option<&'static str> {
    let get = |c: &DualConfig| toml::Table::try_from(c).expect("a DualConfig serialises");
    let (given, default) = (get(d), get(&DualConfig::default()));
    DUAL_KEYS
        .iter()
        .find(|k| {
            given.get(k.trim_start_matches("dual.")) != default.get(k.trim_start_matches("dual."))
        })
        .copied()
}

/// `[dual]`'s keys as messages name them.
const DUAL_KEYS: &[&str] = &[
    "dual.tau",
    "dual.gamma",
    "dual.eta",
    "dual.lambda_max",
    "dual.lambda_0",
    "dual.update_every",
    "dual.normalize",
    "dual.rule",
    "dual.cost",
    "dual.delta",
    "dual.idle",
    "dual.warmup_steps",
    "dual.margin",
];

/// A layer's width, in both algorithm tables.
const LAYER_WIDTH: Range<usize> = Range::Ints(1, 1024);

/// `value` of `key` inside `range` (`fairgne_core::range`), or the error naming both.
fn within<T: Bounded>(key: &str, value: T, range: Range<T>) -> Result<(), ConfigError> {
    range
        .check(value)
        .map_err(|(range, value)| ConfigError::OutOfRange {
            key: key.to_string(),
            range,
            value,
        })
}

/// The Adam, clipping and discount settings both algorithm tables have.
struct Optimiser {
    lr: f64,
    adam_beta1: f64,
    adam_beta2: f64,
    adam_eps: f64,
    grad_norm_clip: f64,
    gamma: f64,
}

/// Checks [`Optimiser`]'s ranges; errors name `table.key`.
fn check_optimiser(table: &str, o: Optimiser) -> Result<(), ConfigError> {
    let key = |k: &str| format!("{table}.{k}");
    within(&key("lr"), o.lr, Range::OpenClosed(0.0, 1.0))?;
    within(
        &key("adam_beta1"),
        o.adam_beta1,
        Range::ClosedOpen(0.0, 1.0),
    )?;
    within(
        &key("adam_beta2"),
        o.adam_beta2,
        Range::ClosedOpen(0.0, 1.0),
    )?;
    within(&key("adam_eps"), o.adam_eps, Range::Above(0.0))?;
    within(&key("grad_norm_clip"), o.grad_norm_clip, Range::Above(0.0))?;
    within(&key("gamma"), o.gamma, Range::Closed(0.0, 1.0))
}

impl TrainConfig {
    /// The constraint's keys where they apply: `dual.cost`, `delta`, `idle`, `margin` and
    /// `warmup_steps` only with a Fair-GNE shaping (nothing else reads λ's cost);
    /// `ppo.constraint_shaping` other than "stepwise" only with one either, "episodic" only
    /// for the stepwise cost (a terminal cost is already charged once).
    fn check_constraint_keys(&self) -> Result<(), ConfigError> {
        let d = &self.dual;
        let dual = self.shaping.uses_dual();
        if !dual && let Some(key) = first_non_default_dual_key(d) {
            return Err(ConfigError::NotApplicable {
                key,
                why: format!(
                    "shaping.mode = \"{}\" has no dual multiplier, so nothing reads [dual] (only \"fair_gne\" and \"fair_gne_penalty\" keep a constraint: set shaping.mode = \"fair_gne\", or train a recipe with `fairgne train --algo A --tau T`)",
                    self.shaping.name()
                ),
            });
        }
        if !self.algorithm.kind.is_policy_gradient() {
            return Ok(());
        }
        let cs = self.ppo.constraint_shaping;
        if !dual && cs == ConstraintShaping::Advantage {
            return Err(ConfigError::NotApplicable {
                key: "ppo.constraint_shaping",
                why: format!(
                    "\"{}\" needs a Fair-GNE shaping.mode, not \"{}\"",
                    cs.name(),
                    self.shaping.name()
                ),
            });
        }
        if cs == ConstraintShaping::Episodic && d.cost.is_terminal() {
            return Err(ConfigError::NotApplicable {
                key: "ppo.constraint_shaping",
                why: format!(
                    "\"episodic\" sums a stepwise cost; dual.cost = \"{}\" is already charged once, at the last transition (use \"stepwise\")",
                    d.cost.name()
                ),
            });
        }
        Ok(())
    }

    /// Parses and validates a TOML document.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: TrainConfig = toml::from_str(text).map_err(|error| ConfigError::Parse {
            at: error.span().and_then(|r| location(text, r.start)),
            error,
        })?;
        cfg.check_tables(&toml::from_str(text)?)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A `[qmix]` table in a MAPPO/IPPO config (or `[ppo]` in a QMIX one) would be ignored:
    /// refuse it, naming the table and a key.
    fn check_tables(&self, doc: &toml::Table) -> Result<(), ConfigError> {
        let kind = self.algorithm.kind;
        for table in ["qmix", "ppo"] {
            if table == kind.table() {
                continue;
            }
            if let Some(t) = doc.get(table) {
                return Err(ConfigError::WrongTable {
                    table,
                    kind: kind.name(),
                    wants: kind.table(),
                    key: t
                        .as_table()
                        .and_then(|t| t.keys().next().cloned())
                        .unwrap_or_default(),
                });
            }
        }
        Ok(())
    }

    /// The resolved config; only the algorithm table its kind reads is written.
    pub fn to_toml(&self) -> String {
        let mut doc = toml::Table::try_from(self).expect("a TrainConfig always serialises");
        for table in ["qmix", "ppo"] {
            if table != self.algorithm.kind.table() {
                doc.remove(table);
            }
        }
        toml::to_string(&doc).expect("a TOML table always serialises")
    }

    /// The constraint in a phrase, for what a command says it runs or checked:
    /// `keeping F(w_T) ≥ 0.85 (chance cost)`, or `no constraint (shaping gini)`.
    pub fn constraint_phrase(&self) -> String {
        if self.shaping.uses_dual() {
            format!(
                "keeping F(w_T) ≥ {} ({} cost)",
                self.dual.tau,
                self.dual.cost.name()
            )
        } else {
            format!("no constraint (shaping {})", self.shaping.name())
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.scenario.validate()?;
        self.dual.validate()?;
        self.qmix.validate()?;
        if self.algorithm.kind.is_policy_gradient() {
            self.ppo.validate()?;
        }
        self.check_constraint_keys()?;
        if let Shaping::Gini { lambda } = self.shaping {
            within("shaping.lambda", lambda, Range::From(0.0))?;
        }
        self.run.validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_config_parses_validates_and_says_what_it_is() {
        for (name, text) in BUILTIN_CONFIGS {
            let cfg = TrainConfig::from_toml(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(text.starts_with('#'), "{name} needs a comment header");
            let kind = match name.split('-').next() {
                Some("mappo") => AlgorithmKind::Mappo,
                Some("ippo") => AlgorithmKind::Ippo,
                _ => AlgorithmKind::Qmix,
            };
            assert_eq!(cfg.algorithm.kind, kind, "{name}");
            let shaping = name
                .trim_start_matches("mappo")
                .trim_start_matches("ippo")
                .trim_start_matches('-');
            let episodic = shaping.ends_with("-episodic");
            let shaping = shaping.trim_end_matches("-episodic");
            // "…-chance-…": the chance constraint with idle = violation (and a cost critic).
            let chance = shaping.contains("-chance-");
            let shaping = &shaping.replace("-chance-", "-");
            // "…-lr-decay-…": QMIX's step size falls to qmix.lr_finish over the run.
            let lr_decay = shaping.contains("-lr-decay-");
            let shaping = &shaping.replace("-lr-decay-", "-");
            assert_eq!(cfg.qmix.lr_finish.is_some(), lr_decay, "{name}");
            // "…-margin-…": the cost is charged at τ + dual.margin.
            let margin = shaping.contains("-margin-");
            let shaping = &shaping.replace("-margin-", "-");
            assert_eq!(cfg.dual.margin > 0.0, margin, "{name}");
            // "…-target-100-…": QMIX's target network is copied every 100 updates (Table 2: 25).
            let target_100 = shaping.contains("-target-100-");
            let shaping = &shaping.replace("-target-100-", "-");
            let interval = if target_100 { 100 } else { 25 };
            assert_eq!(cfg.qmix.target_update_interval, interval, "{name}");
            let want_cost = if chance {
                fairgne_core::constraint::CostKind::Chance
            } else {
                fairgne_core::constraint::CostKind::Stepwise
            };
            assert_eq!(cfg.dual.cost, want_cost, "{name}");
            assert_eq!(cfg.dual.cost_is_papers(), !chance, "{name}");
            match shaping.as_str() {
                "qmix" | "" => assert_eq!(cfg.shaping, Shaping::None),
                "gini-10" => assert_eq!(cfg.shaping, Shaping::Gini { lambda: 10.0 }),
                "gini-50" => assert_eq!(cfg.shaping, Shaping::Gini { lambda: 50.0 }),
                n => {
                    assert_eq!(cfg.shaping, Shaping::FairGne);
                    let tau: f64 = n.trim_start_matches("fair-gne-tau-").parse().unwrap();
                    assert_eq!(cfg.dual.tau, tau);
                }
            }
            let want = if episodic {
                ConstraintShaping::Episodic
            } else if chance && kind != AlgorithmKind::Qmix {
                ConstraintShaping::Advantage
            } else {
                ConstraintShaping::Stepwise
            };
            assert_eq!(cfg.ppo.constraint_shaping, want, "{name}");
            let t_max = if kind == AlgorithmKind::Qmix {
                700_000
            } else {
                2_000_000
            };
            assert_eq!(cfg.run.t_max, t_max, "{name}");
            // The resolved config round-trips, with only its algorithm's table.
            let text = cfg.to_toml();
            assert_eq!(TrainConfig::from_toml(&text).unwrap(), cfg, "{name}");
            let other = if kind == AlgorithmKind::Qmix {
                "[ppo]"
            } else {
                "[qmix]"
            };
            assert!(!text.contains(other), "{name}: {text}");
        }
        assert!(matches!(
            builtin("nope"),
            Err(ConfigError::UnknownBuiltin { .. })
        ));
    }

    #[test]
    fn defaults_are_the_designs() {
        let cfg = TrainConfig::from_toml("").unwrap();
        assert_eq!(cfg.qmix.lr, 1e-3);
        assert_eq!(cfg.qmix.target_update_interval, 25);
        assert_eq!((cfg.qmix.buffer_size, cfg.qmix.batch_size), (5000, 32));
        assert_eq!(cfg.run.eval_episodes, 50);
        assert_eq!(cfg.shaping, Shaping::FairGne);
        assert_eq!(cfg.dual.tau, 0.85);
        // The resolved config round-trips.
        assert_eq!(TrainConfig::from_toml(&cfg.to_toml()).unwrap(), cfg);
    }

    /// Issue #18, item 8: keys a shaping mode does not take were silently accepted
    /// (`mode = "fair_gne"` with `lambda = 5` or `bogus_key = 1`). One case per variant.
    #[test]
    fn shaping_tables_refuse_keys_their_mode_does_not_take() {
        let err = |t: &str| TrainConfig::from_toml(t).unwrap_err().to_string();
        for mode in ["none", "fair_gne", "fair_gne_penalty"] {
            let e = err(&format!("[shaping]\nmode = \"{mode}\"\nlambda = 5\n"));
            assert!(
                e.contains(&format!("unknown field `lambda` for mode \"{mode}\"")),
                "{e}"
            );
            let e = err(&format!("[shaping]\nmode = \"{mode}\"\nbogus_key = 1\n"));
            assert!(e.contains("unknown field `bogus_key`"), "{e}");
        }
        let e = err("[shaping]\nmode = \"gini\"\nlambda = 5\nbogus_key = 1\n");
        assert!(e.contains("unknown field `bogus_key`"), "{e}");
        let e = err("[shaping]\nmode = \"gini\"\n");
        assert!(
            e.contains("missing field `lambda` for mode \"gini\""),
            "{e}"
        );
        let e = err("[dual]\nrule = { kind = \"projected\", ki = 0.5, bogus = 1 }\n");
        assert!(e.contains("unknown field"), "{e}");
        let gini = TrainConfig::from_toml("[shaping]\nmode = \"gini\"\nlambda = 5\n").unwrap();
        assert_eq!(gini.shaping, Shaping::Gini { lambda: 5.0 });
        for s in [
            Shaping::None,
            gini.shaping,
            Shaping::FairGne,
            Shaping::FairGnePenalty,
        ] {
            let cfg = TrainConfig {
                shaping: s,
                ..TrainConfig::from_toml("").unwrap()
            };
            assert_eq!(TrainConfig::from_toml(&cfg.to_toml()).unwrap(), cfg);
        }
    }

    #[test]
    fn unknown_keys_and_out_of_range_values_are_refused_by_name() {
        let e = TrainConfig::from_toml("[qmix]\nlearning_rate = 0.1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("learning_rate"), "{e}");
        let e = TrainConfig::from_toml("[shaping]\nmode = \"gini\"\nlambda = 1\nextra = 2\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("extra"), "{e}");
        let e = TrainConfig::from_toml("[qmix]\nlr = 2.0\n")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "`qmix.lr` must be in (0, 1], got 2");
        let e = TrainConfig::from_toml("[run]\neval_epsilon = -0.5\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("run.eval_epsilon") && e.contains("[0, 1]"),
            "{e}"
        );
        let e = TrainConfig::from_toml("[dual]\ntau = 1.5\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("tau"), "{e}");
        let e = TrainConfig::from_toml("[scenario]\nepisode_limit = 0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("episode_limit"), "{e}");
        let e = TrainConfig::from_toml("[shaping]\nmode = \"gini\"\nlambda = -1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("shaping.lambda"), "{e}");
    }

    /// Issue #15: `[algorithm] kind` picks the table; a key of the other algorithm is an
    /// error naming it, and so is a whole table of the other algorithm.
    #[test]
    fn algorithm_tables_refuse_the_other_algorithms_keys() {
        let err = |t: &str| TrainConfig::from_toml(t).unwrap_err().to_string();
        let e = err("[algorithm]\nkind = \"mappo\"\n[ppo]\nepsilon_start = 1.0\n");
        assert!(
            e.contains("unknown field `epsilon_start`") && e.contains("ppo"),
            "{e}"
        );
        let e = err("[algorithm]\nkind = \"ippo\"\n[qmix]\nlr = 0.001\n");
        assert_eq!(
            e,
            "[qmix] does not apply to algorithm.kind = \"ippo\" (its keys live in [ppo]); found qmix.lr"
        );
        let e = err("[ppo]\nepochs = 2\n");
        assert!(
            e.contains("[ppo] does not apply to algorithm.kind = \"qmix\""),
            "{e}"
        );
        let e = err("[algorithm]\nkind = \"a2c\"\n");
        assert!(e.contains("a2c") && e.contains("mappo"), "{e}");
        let e = err("[algorithm]\nkind = \"mappo\"\n[ppo]\neps_clip = 1.5\n");
        assert_eq!(e, "`ppo.eps_clip` must be in (0, 1), got 1.5");
        let e = err("[algorithm]\nkind = \"mappo\"\nlr = 0.1\n");
        assert!(e.contains("unknown field `lr`"), "{e}");
        let cfg = TrainConfig::from_toml("[algorithm]\nkind = \"mappo\"\n").unwrap();
        assert_eq!(cfg.ppo, PpoConfig::default());
        assert_eq!(
            (cfg.ppo.lr, cfg.ppo.epochs, cfg.ppo.batch_size),
            (3e-4, 4, 10)
        );
    }

    #[test]
    fn constraint_keys_are_refused_where_they_do_not_apply() {
        let err = |t: &str| TrainConfig::from_toml(t).unwrap_err().to_string();
        let ok = |t: &str| TrainConfig::from_toml(t).unwrap_or_else(|e| panic!("{t}: {e}"));
        // Without a dual multiplier nothing reads the cost.
        for (key, line) in [
            ("dual.cost", "cost = \"terminal\""),
            ("dual.idle", "idle = \"violation\""),
            ("dual.warmup_steps", "warmup_steps = 1000"),
            ("dual.margin", "margin = 0.05"),
        ] {
            for mode in ["mode = \"none\"", "mode = \"gini\"\nlambda = 10"] {
                let e = err(&format!("[shaping]\n{mode}\n[dual]\n{line}\n"));
                assert!(
                    e.starts_with(&format!("`{key}` does not apply")) && e.contains("fair_gne"),
                    "{key}: {e}"
                );
            }
        }
        // δ is the chance cost's alone, normalize the stepwise cost's alone.
        let e = err("[dual]\ncost = \"terminal\"\ndelta = 0.1\n");
        assert!(
            e.contains("dual.delta does not apply") && e.contains("terminal"),
            "{e}"
        );
        let e = err("[dual]\ndelta = 0.1\n");
        assert!(
            e.contains("dual.delta does not apply") && e.contains("stepwise"),
            "{e}"
        );
        let e = err("[dual]\ncost = \"chance\"\ndelta = 1.0\n");
        assert_eq!(e, "dual.delta must be in [0, 1), got 1");
        let e = err("[dual]\ncost = \"terminal\"\nnormalize = true\n");
        assert!(e.contains("dual.normalize does not apply"), "{e}");
        let e = err("[dual]\ncost = \"chance\"\nmargin = 1.0\n");
        assert_eq!(e, "dual.margin must be in [0, 1), got 1");
        let e = err("[dual]\nmargin = -0.01\n");
        assert_eq!(e, "dual.margin must be in [0, 1), got -0.01");
        let e = err("[dual]\ncost = \"final\"\n");
        assert!(
            e.contains("unknown variant `final`") && e.contains("chance"),
            "{e}"
        );
        let e = err("[dual]\nidle = \"cheap\"\n");
        assert!(
            e.contains("unknown variant `cheap`") && e.contains("violation"),
            "{e}"
        );
        // The cost critic needs a dual; "episodic" sums a stepwise cost only.
        let e = err(
            "[algorithm]\nkind = \"mappo\"\n[shaping]\nmode = \"none\"\n[ppo]\nconstraint_shaping = \"advantage\"\n",
        );
        assert!(
            e.starts_with("`ppo.constraint_shaping` does not apply"),
            "{e}"
        );
        let e = err(
            "[algorithm]\nkind = \"ippo\"\n[ppo]\nconstraint_shaping = \"episodic\"\n[dual]\ncost = \"chance\"\n",
        );
        assert!(
            e.contains("`ppo.constraint_shaping` does not apply") && e.contains("chance"),
            "{e}"
        );
        // QMIX has no [ppo] to put it in.
        let e = err("[ppo]\nconstraint_shaping = \"advantage\"\n");
        assert!(e.contains("[ppo] does not apply"), "{e}");
        // Where they apply, they are taken.
        let c =
            ok("[dual]\ncost = \"chance\"\ndelta = 0.1\nidle = \"violation\"\nwarmup_steps = 5\n");
        let cost = c.dual.cost_at(0.7);
        assert_eq!((cost.delta, cost.tau, c.dual.warmup_steps), (0.1, 0.7, 5));
        assert_eq!(
            ok("[dual]\ncost = \"chance\"\n").dual.cost_at(0.7).delta,
            0.05
        );
        // The margin tightens every charge (capped at 1); τ itself is unchanged.
        let m = ok("[dual]\ncost = \"chance\"\nmargin = 0.05\ntau = 0.85\n").dual;
        assert_eq!((m.tau, m.cost_at(0.85).tau), (0.85, 0.85 + 0.05));
        assert_eq!(m.cost_at(0.98).tau, 1.0);
        assert_eq!(c.dual.cost_at(0.7).tau, 0.7);
        ok(
            "[algorithm]\nkind = \"mappo\"\n[ppo]\nconstraint_shaping = \"advantage\"\n[dual]\ncost = \"terminal\"\n",
        );
        ok(
            "[shaping]\nmode = \"fair_gne_penalty\"\n[dual]\ncost = \"terminal\"\nidle = \"violation\"\n",
        );
        // The resolved config round-trips, and the paper's keys are not written out as new.
        let text = c.to_toml();
        assert_eq!(TrainConfig::from_toml(&text).unwrap(), c);
        assert!(!TrainConfig::default().to_toml().contains("delta"));
        assert!(!TrainConfig::default().to_toml().contains("margin"));
    }

    /// Without a multiplier, any `[dual]` key set away from its default is refused by name
    /// (τ included: nothing would keep it), and the list of keys covers every field.
    #[test]
    fn dual_keys_without_a_multiplier_are_refused_by_name() {
        let err = |t: &str| TrainConfig::from_toml(t).unwrap_err().to_string();
        for (line, key) in [
            ("tau = 0.7", "dual.tau"),
            ("eta = 0.02", "dual.eta"),
            ("lambda_max = 5.0", "dual.lambda_max"),
            ("update_every = 4", "dual.update_every"),
        ] {
            let e = err(&format!("[shaping]\nmode = \"none\"\n[dual]\n{line}\n"));
            assert!(
                e.starts_with(&format!("`{key}` does not apply")) && e.contains("--tau"),
                "{e}"
            );
        }
        // The default [dual] table, as every resolved config writes it, is fine.
        let qmix = TrainConfig::from_toml(builtin("qmix").unwrap()).unwrap();
        assert_eq!(TrainConfig::from_toml(&qmix.to_toml()).unwrap(), qmix);
        let full = DualConfig {
            delta: Some(0.1),
            margin: 0.1,
            ..DualConfig::default()
        };
        let keys = toml::Table::try_from(&full).unwrap();
        for k in keys.keys() {
            assert!(DUAL_KEYS.contains(&format!("dual.{k}").as_str()), "{k}");
        }
    }

    /// Issue #27: `run.eval_streams` reads both values, refuses another by name, round-trips,
    /// and is not written out at its default (the committed run configs stay as they are).
    #[test]
    fn eval_streams_reads_refuses_and_stays_out_at_its_default() {
        let c = TrainConfig::from_toml("[run]\neval_streams = \"per_episode\"\n").unwrap();
        assert_eq!(c.run.eval_streams, EvalStreams::PerEpisode);
        assert_eq!(TrainConfig::from_toml(&c.to_toml()).unwrap(), c);
        let shared = TrainConfig::from_toml("[run]\neval_streams = \"shared\"\n").unwrap();
        assert_eq!(shared, TrainConfig::default());
        assert!(!shared.to_toml().contains("eval_streams"));
        let e = TrainConfig::from_toml("[run]\neval_streams = \"batched\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("eval_streams") && e.contains("shared") && e.contains("per_episode"),
            "{e}"
        );
    }

    #[test]
    fn epsilon_falls_linearly_then_stays_flat() {
        let q = QmixConfig::default();
        assert_eq!(q.epsilon(0), 1.0);
        assert!((q.epsilon(25_000) - 0.525).abs() < 1e-12);
        assert!((q.epsilon(50_000) - 0.05).abs() < 1e-12);
        assert!((q.epsilon(700_000) - 0.05).abs() < 1e-12);
        assert!((q.epsilon(10_000) - 0.81).abs() < 1e-12);
    }

    #[test]
    fn lr_is_constant_unless_a_finish_is_set_then_falls_linearly() {
        let q = QmixConfig::default();
        assert_eq!((q.lr_at(0), q.lr_at(700_000)), (1e-3, 1e-3));
        assert!(!TrainConfig::default().to_toml().contains("lr_finish"));
        let c =
            TrainConfig::from_toml("[qmix]\nlr_finish = 1e-4\nlr_anneal_time = 700000\n").unwrap();
        let q = &c.qmix;
        assert_eq!(q.lr_at(0), 1e-3);
        assert!((q.lr_at(350_000) - 5.5e-4).abs() < 1e-15);
        assert_eq!((q.lr_at(700_000), q.lr_at(2_000_000)), (1e-4, 1e-4));
        assert_eq!(TrainConfig::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn lr_schedule_keys_are_refused_out_of_range_or_alone() {
        let err = |t: &str| TrainConfig::from_toml(t).unwrap_err().to_string();
        assert_eq!(
            err("[qmix]\nlr_anneal_time = 1000\n"),
            "`qmix.lr_anneal_time` does not apply: without qmix.lr_finish the step size is constant"
        );
        assert_eq!(
            err("[qmix]\nlr_finish = 1e-4\n"),
            "`qmix.lr_anneal_time` must be in >= 1, got 0"
        );
        assert_eq!(
            err("[qmix]\nlr_finish = 0.01\nlr_anneal_time = 10\n"),
            "`qmix.lr_finish` must be in (0, 0.001], got 0.01"
        );
        let e = err("[algorithm]\nkind = \"mappo\"\n[qmix]\nlr_finish = 1e-4\n");
        assert!(e.starts_with("[qmix] does not apply"), "{e}");
    }
}
