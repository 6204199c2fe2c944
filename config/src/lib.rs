//! The one typed training config (TOML): `[scenario]`, `[qmix]`, `[shaping]`,
//! `[dual]`, `[run]`. Every section denies unknown keys and defaults to the
//! design's values (EPyMARL QMIX + the paper's Table 2); validation names the
//! key and its allowed range.

use fairgne_core::dual::{DualConfig, DualError};
use fairgne_hospital::{HospitalError, Scenario};
use serde::{Deserialize, Serialize};

/// Each message holds the inner error's text; none is also a `source()` (an error chain
/// would print it twice).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("invalid TOML{}: {error}", at_location(.at))]
    Parse {
        /// Where: `section.key`, or `[section]`.
        at: Option<String>,
        error: toml::de::Error,
    },
    #[error("`{key}` must be in {range}, got {value}")]
    OutOfRange {
        key: String,
        range: &'static str,
        value: String,
    },
    #[error("[scenario]: {0}")]
    Scenario(HospitalError),
    #[error("dual.{0}")]
    Dual(DualError),
    #[error("unknown built-in config `{name}`; built-in configs: {known}")]
    UnknownBuiltin { name: String, known: String },
}

fn at_location(at: &Option<String>) -> String {
    at.as_deref().map_or(String::new(), |a| format!(" at {a}"))
}

impl From<toml::de::Error> for ConfigError {
    fn from(error: toml::de::Error) -> Self {
        ConfigError::Parse { at: None, error }
    }
}

/// Where byte `at` of `text` is, as `section.key` (the key of the `key = value` line it is
/// on, under the last `[section]` header above it), or the section alone.
fn location(text: &str, at: usize) -> Option<String> {
    let at = at.min(text.len());
    let line_start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next().unwrap_or_default();
    let key = line
        .split_once('=')
        .map(|(k, _)| k.trim().trim_matches('"'))
        .filter(|k| !k.is_empty() && !k.starts_with('['));
    let section = text[..line_start]
        .lines()
        .filter_map(|l| {
            let l = l.trim();
            (l.starts_with('[') && !l.starts_with("[[")).then(|| l.trim_matches(['[', ']', ' ']))
        })
        .next_back();
    match (section, key) {
        (Some(s), Some(k)) => Some(format!("{s}.{k} (in [{s}])")),
        (Some(s), None) => Some(format!("[{s}]")),
        (None, Some(k)) => Some(k.to_string()),
        (None, None) => None,
    }
}

impl From<HospitalError> for ConfigError {
    fn from(e: HospitalError) -> Self {
        ConfigError::Scenario(e)
    }
}

impl From<DualError> for ConfigError {
    fn from(e: DualError) -> Self {
        ConfigError::Dual(e)
    }
}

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
    pub lr: f64,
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
}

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
        }
    }
}

/// The whole training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub scenario: Scenario,
    pub qmix: QmixConfig,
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

fn range_err(key: &str, range: &'static str, value: impl ToString) -> ConfigError {
    ConfigError::OutOfRange {
        key: key.to_string(),
        range,
        value: value.to_string(),
    }
}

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

impl TrainConfig {
    /// Parses and validates a TOML document.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: TrainConfig = toml::from_str(text).map_err(|error| ConfigError::Parse {
            at: error.span().and_then(|r| location(text, r.start)),
            error,
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a TrainConfig always serialises")
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.scenario.validate()?;
        self.dual.validate()?;
        let q = &self.qmix;
        let unit_open = |x: f64| x.is_finite() && x > 0.0 && x < 1.0;
        check(
            (1..=1024).contains(&q.hidden_dim),
            "qmix.hidden_dim",
            "1..=1024",
            q.hidden_dim,
        )?;
        check(
            (1..=1024).contains(&q.mixing_embed_dim),
            "qmix.mixing_embed_dim",
            "1..=1024",
            q.mixing_embed_dim,
        )?;
        check(
            (1..=1024).contains(&q.hypernet_embed),
            "qmix.hypernet_embed",
            "1..=1024",
            q.hypernet_embed,
        )?;
        check(
            q.lr.is_finite() && q.lr > 0.0 && q.lr <= 1.0,
            "qmix.lr",
            "(0, 1]",
            q.lr,
        )?;
        check(
            unit_open(q.adam_beta1) || q.adam_beta1 == 0.0,
            "qmix.adam_beta1",
            "[0, 1)",
            q.adam_beta1,
        )?;
        check(
            unit_open(q.adam_beta2) || q.adam_beta2 == 0.0,
            "qmix.adam_beta2",
            "[0, 1)",
            q.adam_beta2,
        )?;
        check(
            q.adam_eps.is_finite() && q.adam_eps > 0.0,
            "qmix.adam_eps",
            "(0, inf)",
            q.adam_eps,
        )?;
        check(
            q.grad_norm_clip.is_finite() && q.grad_norm_clip > 0.0,
            "qmix.grad_norm_clip",
            "(0, inf)",
            q.grad_norm_clip,
        )?;
        check(
            q.gamma.is_finite() && q.gamma >= 0.0 && q.gamma <= 1.0,
            "qmix.gamma",
            "[0, 1]",
            q.gamma,
        )?;
        check(
            q.target_update_interval >= 1,
            "qmix.target_update_interval",
            ">= 1",
            q.target_update_interval,
        )?;
        check(q.batch_size >= 1, "qmix.batch_size", ">= 1", q.batch_size)?;
        check(
            q.buffer_size >= q.batch_size,
            "qmix.buffer_size",
            ">= qmix.batch_size",
            q.buffer_size,
        )?;
        let prob = |x: f64| x.is_finite() && (0.0..=1.0).contains(&x);
        check(
            prob(q.epsilon_start),
            "qmix.epsilon_start",
            "[0, 1]",
            q.epsilon_start,
        )?;
        check(
            prob(q.epsilon_finish),
            "qmix.epsilon_finish",
            "[0, 1]",
            q.epsilon_finish,
        )?;
        check(
            (1..=2).contains(&q.threads),
            "qmix.threads",
            "1..=2",
            q.threads,
        )?;
        if let Shaping::Gini { lambda } = self.shaping {
            check(
                lambda.is_finite() && lambda >= 0.0,
                "shaping.lambda",
                "[0, inf)",
                lambda,
            )?;
        }
        let r = &self.run;
        check(r.t_max >= 1, "run.t_max", ">= 1", r.t_max)?;
        check(r.eval_every >= 1, "run.eval_every", ">= 1", r.eval_every)?;
        check(
            r.eval_episodes >= 1,
            "run.eval_episodes",
            ">= 1",
            r.eval_episodes,
        )?;
        check(
            prob(r.eval_epsilon),
            "run.eval_epsilon",
            "[0, 1]",
            r.eval_epsilon,
        )?;
        check(
            r.kkt_epsilon.is_finite() && r.kkt_epsilon >= 0.0,
            "run.kkt_epsilon",
            "[0, inf)",
            r.kkt_epsilon,
        )?;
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
            match *name {
                "qmix" => assert_eq!(cfg.shaping, Shaping::None),
                "gini-10" => assert_eq!(cfg.shaping, Shaping::Gini { lambda: 10.0 }),
                "gini-50" => assert_eq!(cfg.shaping, Shaping::Gini { lambda: 50.0 }),
                n => {
                    assert_eq!(cfg.shaping, Shaping::FairGne);
                    let tau: f64 = n.trim_start_matches("fair-gne-tau-").parse().unwrap();
                    assert_eq!(cfg.dual.tau, tau);
                }
            }
            assert_eq!(cfg.run.t_max, 700_000);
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

    #[test]
    fn epsilon_falls_linearly_then_stays_flat() {
        let q = QmixConfig::default();
        assert_eq!(q.epsilon(0), 1.0);
        assert!((q.epsilon(25_000) - 0.525).abs() < 1e-12);
        assert!((q.epsilon(50_000) - 0.05).abs() < 1e-12);
        assert!((q.epsilon(700_000) - 0.05).abs() < 1e-12);
        assert!((q.epsilon(10_000) - 0.81).abs() < 1e-12);
    }
}
