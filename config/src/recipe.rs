//! What a user asks for — `--config NAME|FILE`, or `--algo`, `--formulation`, `--tau` — and
//! `--set KEY=VALUE`, resolved into one [`TrainConfig`]: the one home of "which config is
//! this" for `fairgne train`, `fairgne config`, the learner service and a grid's rows.
//!
//! A **recipe** is a backbone with a formulation of the constraint. Each is data in
//! [`RECIPES`]: a built-in config it starts from and the keys it changes there. The
//! `constraint` recipes are the resolved configs of `results/constraint`'s result rows (the
//! ones that kept the constraint on every τ and seed); the `paper` recipes are exactly the
//! built-ins the paper's rows have always resolved to; `none` is the backbone unshaped.

use std::path::Path;

use crate::{AlgorithmKind, BUILTIN_CONFIGS, ConfigError, TrainConfig, builtin};

/// How the constraint enters training (`--formulation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Formulation {
    /// The recipe that keeps the constraint: the chance cost charged at the last transition,
    /// an idle end a violation, a margin; a cost critic on MAPPO/IPPO (`results/constraint`).
    Constraint,
    /// The paper's stepwise formulation r − λ(τ − F(w_t)): what reproduces Table 1.
    Paper,
    /// The backbone alone: no constraint, λ = 0.
    None,
}

impl Formulation {
    pub const ALL: [Formulation; 3] = [
        Formulation::Constraint,
        Formulation::Paper,
        Formulation::None,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Formulation::Constraint => "constraint",
            Formulation::Paper => "paper",
            Formulation::None => "none",
        }
    }
}

/// One recipe: a backbone and a formulation, as a built-in config and the keys it changes.
#[derive(Debug, Clone, Copy)]
pub struct Recipe {
    /// Its name, also valid as `--config NAME`.
    pub name: &'static str,
    pub algo: AlgorithmKind,
    pub formulation: Formulation,
    /// The built-in config it starts from (`deploy/configs/BASE.toml`).
    pub base: &'static str,
    /// TOML merged into the base, key by key.
    pub set: &'static str,
    /// One line: what it is.
    pub about: &'static str,
}

/// Every recipe. `--algo A --formulation F` is the one with that backbone and formulation.
pub const RECIPES: &[Recipe] = &[
    Recipe {
        name: "qmix-fair",
        algo: AlgorithmKind::Qmix,
        formulation: Formulation::Constraint,
        base: "fair-gne-chance-lr-decay-margin-target-100-tau-0.85",
        set: "",
        about: "QMIX keeping the constraint: chance cost, idle ends unfair, margin 0.05, step size 0.001→0.0001, target copied every 100 updates; 700k env steps",
    },
    Recipe {
        name: "mappo-fair",
        algo: AlgorithmKind::Mappo,
        formulation: Formulation::Constraint,
        base: "mappo-fair-gne-chance-margin-tau-0.85",
        set: "[run]\nt_max = 1000000\n",
        about: "MAPPO keeping the constraint: chance cost, idle ends unfair, margin 0.05, a cost critic; 1M env steps (the default)",
    },
    Recipe {
        name: "ippo-fair",
        algo: AlgorithmKind::Ippo,
        formulation: Formulation::Constraint,
        base: "ippo-fair-gne-chance-margin-tau-0.85",
        set: "[run]\nt_max = 1000000\n",
        about: "IPPO keeping the constraint: chance cost, idle ends unfair, margin 0.05, a cost critic; 1M env steps",
    },
    Recipe {
        name: "qmix-paper",
        algo: AlgorithmKind::Qmix,
        formulation: Formulation::Paper,
        base: "fair-gne-tau-0.85",
        set: "",
        about: "QMIX on the paper's stepwise r − λ(τ − F(w_t)) (Table 1's Fair-GNE rows); 700k env steps",
    },
    Recipe {
        name: "mappo-paper",
        algo: AlgorithmKind::Mappo,
        formulation: Formulation::Paper,
        base: "mappo-fair-gne-tau-0.85",
        set: "",
        about: "MAPPO on the paper's stepwise formulation; 2M env steps",
    },
    Recipe {
        name: "ippo-paper",
        algo: AlgorithmKind::Ippo,
        formulation: Formulation::Paper,
        base: "ippo-fair-gne-tau-0.85",
        set: "",
        about: "IPPO on the paper's stepwise formulation; 2M env steps",
    },
    Recipe {
        name: "qmix",
        algo: AlgorithmKind::Qmix,
        formulation: Formulation::None,
        base: "qmix",
        set: "",
        about: "QMIX, no constraint (λ = 0); 700k env steps",
    },
    Recipe {
        name: "mappo",
        algo: AlgorithmKind::Mappo,
        formulation: Formulation::None,
        base: "mappo",
        set: "",
        about: "MAPPO, no constraint; 2M env steps",
    },
    Recipe {
        name: "ippo",
        algo: AlgorithmKind::Ippo,
        formulation: Formulation::None,
        base: "ippo",
        set: "",
        about: "IPPO, no constraint; 2M env steps",
    },
];

/// What `fairgne train` trains with no flags: MAPPO keeping the constraint at τ = 0.85.
pub const DEFAULT_ALGO: AlgorithmKind = AlgorithmKind::Mappo;

impl Recipe {
    /// The recipe of a backbone and formulation (every pair has one).
    pub fn of(algo: AlgorithmKind, formulation: Formulation) -> &'static Recipe {
        RECIPES
            .iter()
            .find(|r| r.algo == algo && r.formulation == formulation)
            .expect("RECIPES has every backbone × formulation")
    }

    pub fn named(name: &str) -> Option<&'static Recipe> {
        RECIPES.iter().find(|r| r.name == name)
    }

    /// Its TOML: the base with `set` merged in.
    pub fn table(&self) -> toml::Table {
        let mut t: toml::Table =
            toml::from_str(builtin(self.base).expect("a recipe's base is built in"))
                .expect("a built-in config is TOML");
        let over: toml::Table = toml::from_str(self.set).expect("a recipe's set is TOML");
        merge(&mut t, &over);
        t
    }
}

/// `over` merged into `base` key by key (a table into a table, anything else replaced).
pub fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// One `--set KEY=VALUE`: a dotted key and a TOML value (a bare word is taken as a string).
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// Where it came from, as the user wrote it (`--set dual.tau=0.7`, `row[2].set.dual.tau`):
    /// what a message about it names.
    pub origin: String,
    pub key: Vec<String>,
    pub value: toml::Value,
}

impl std::str::FromStr for Override {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let Some((key, value)) = s.split_once('=') else {
            return Err(format!(
                "`{s}` is not KEY=VALUE (for example `--set dual.eta=0.02` or `--set dual.cost=\"chance\"`)"
            ));
        };
        let key: Vec<String> = key
            .trim()
            .split('.')
            .map(|k| k.trim().to_string())
            .collect();
        if key.iter().any(|k| k.is_empty()) {
            return Err(format!(
                "`{s}`: the key must be dotted names like `dual.tau` (a table, then a key)"
            ));
        }
        let value = value.trim();
        let parsed: Option<toml::Value> = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"));
        let value = match parsed {
            Some(v) => v,
            None if is_bare_word(value) => toml::Value::String(value.to_string()),
            None => {
                return Err(format!(
                    "`{s}`: `{value}` is not a TOML value (numbers, true/false, \"strings\", [arrays])"
                ));
            }
        };
        Ok(Override {
            origin: format!("--set {s}"),
            key,
            value,
        })
    }
}

fn flatten(t: &toml::Table, path: &mut Vec<String>, prefix: &str, out: &mut Vec<Override>) {
    for (k, v) in t {
        path.push(k.clone());
        match v {
            toml::Value::Table(inner) => flatten(inner, path, prefix, out),
            _ => out.push(Override {
                origin: format!("{prefix}.{}", path.join(".")),
                key: path.clone(),
                value: v.clone(),
            }),
        }
        path.pop();
    }
}

fn is_bare_word(v: &str) -> bool {
    !v.is_empty()
        && v.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-'))
        && !v.starts_with(|c: char| c.is_ascii_digit() || c == '-')
}

impl Override {
    /// Every key of `table` (a grid row's `set`), flattened: `{ dual = { tau = 0.5 } }` is
    /// `dual.tau = 0.5`, named `{prefix}.dual.tau`.
    pub fn from_table(table: &toml::Table, prefix: &str) -> Vec<Override> {
        let mut out = Vec::new();
        flatten(table, &mut Vec::new(), prefix, &mut out);
        out
    }

    /// This override as a one-key table, to merge.
    fn table(&self) -> toml::Table {
        let mut value = self.value.clone();
        for k in self.key.iter().skip(1).rev() {
            let mut t = toml::Table::new();
            t.insert(k.clone(), value);
            value = toml::Value::Table(t);
        }
        let mut t = toml::Table::new();
        t.insert(self.key[0].clone(), value);
        t
    }

    fn dotted(&self) -> String {
        self.key.join(".")
    }
}

/// What a run is asked to be.
#[derive(Debug, Clone, Default)]
pub struct Request {
    /// `--config NAME|FILE` (a recipe, a built-in, or a TOML file).
    pub config: Option<String>,
    pub algo: Option<AlgorithmKind>,
    pub formulation: Option<Formulation>,
    pub tau: Option<f64>,
    pub set: Vec<Override>,
    /// How messages name `config`, `algo`, `formulation` and `tau`: `--tau` (empty, the
    /// command line) or `row[2].tau` (a grid row: this prefix).
    pub origin: String,
}

/// A request resolved: the config, and a short name for its run folder.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub config: TrainConfig,
    /// `mappo-fair-tau-0.85`, a built-in's name, or a file's stem.
    pub label: String,
}

/// Why a request could not be resolved: the flag it came from, and what to do.
#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    #[error("{flag}: {}", .error.brief())]
    Flag {
        flag: String,
        error: Box<ConfigError>,
    },
    #[error("{0}")]
    Config(Box<ConfigError>),
    #[error("{0}")]
    Usage(String),
    #[error("config {path}: {error}")]
    File {
        path: String,
        error: Box<ConfigError>,
    },
    #[error("reading config {path}: {error}{hint}")]
    Read {
        path: String,
        error: std::io::Error,
        hint: String,
    },
}

impl Request {
    /// How the user wrote the key `name` (`--tau`, or `row[2].tau` in a grid).
    fn flag(&self, name: &str) -> String {
        if self.origin.is_empty() {
            format!("--{name}")
        } else {
            format!("{}.{name}", self.origin)
        }
    }

    /// The config asked for, every flag applied and the result validated. Files are read
    /// relative to `dir` (a grid's folder; `.` for the command line).
    pub fn resolve(&self, dir: &Path) -> Result<Resolved, RequestError> {
        let (mut table, label, dual) = self.base(dir)?;
        if let Some(tau) = self.tau {
            if !dual {
                return Err(RequestError::Usage(format!(
                    "{} {tau}: `{label}` has no constraint to set τ of (no dual multiplier); use {} constraint or paper, or a Fair-GNE config",
                    self.flag("tau"),
                    self.flag("formulation"),
                )));
            }
            let mut t = toml::Table::new();
            t.insert("tau".into(), toml::Value::Float(tau));
            let mut over = toml::Table::new();
            over.insert("dual".into(), toml::Value::Table(t));
            merge(&mut table, &over);
        }
        let base_text = toml::to_string(&table).expect("a TOML table serialises");
        for o in &self.set {
            merge(&mut table, &o.table());
        }
        let text = toml::to_string(&table).expect("a TOML table serialises");
        let config =
            TrainConfig::from_toml(&text).map_err(|error| self.blame(&base_text, error))?;
        let label = match self.tau {
            Some(t) => format!("{label}-tau-{t}"),
            None => label,
        };
        Ok(Resolved { config, label })
    }

    /// The base table, its label, and whether it has a dual multiplier (τ applies).
    fn base(&self, dir: &Path) -> Result<(toml::Table, String, bool), RequestError> {
        if let Some(spec) = &self.config {
            if self.algo.is_some() || self.formulation.is_some() {
                return Err(RequestError::Usage(format!(
                    "{} and {} pick a recipe; {} {spec} is already a config: give one or the other (change a config's keys with --set)",
                    self.flag("algo"),
                    self.flag("formulation"),
                    self.flag("config"),
                )));
            }
            let (text, label) = config_text(spec, dir)?;
            let cfg = TrainConfig::from_toml(&text).map_err(|error| RequestError::File {
                path: spec.clone(),
                error: Box::new(error),
            })?;
            let table = toml::from_str(&text).map_err(|e| RequestError::File {
                path: spec.clone(),
                error: Box::new(ConfigError::from(e)),
            })?;
            return Ok((table, label, cfg.shaping.uses_dual()));
        }
        let algo = self.algo.unwrap_or(DEFAULT_ALGO);
        let formulation = self.formulation.unwrap_or(Formulation::Constraint);
        let recipe = Recipe::of(algo, formulation);
        let tau = self.tau.is_some();
        let label = if tau || formulation == Formulation::None {
            recipe.name.to_string()
        } else {
            format!("{}-tau-0.85", recipe.name)
        };
        Ok((recipe.table(), label, formulation != Formulation::None))
    }

    /// A validation error of the final config, named as the flag it came from: the base was
    /// valid, so the first `--set` whose key the error names (or `--tau`), else all of them.
    fn blame(&self, base_text: &str, error: ConfigError) -> RequestError {
        let msg = error.to_string();
        let error = Box::new(error);
        if TrainConfig::from_toml(base_text).is_err() {
            return match self.tau {
                Some(t) if msg.contains("tau") => RequestError::Flag {
                    flag: format!("{} {t}", self.flag("tau")),
                    error,
                },
                _ => RequestError::Config(error),
            };
        }
        let named = self.set.iter().find(|o| {
            let d = o.dotted();
            msg.contains(&d)
                || o.key
                    .last()
                    .is_some_and(|k| msg.contains(&format!("`{k}`")))
        });
        let flag = match named {
            Some(o) => o.origin.clone(),
            None => self
                .set
                .iter()
                .map(|o| o.origin.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        };
        RequestError::Flag { flag, error }
    }
}

/// The text of `--config SPEC` and its label: a recipe's or built-in's name, or a TOML file
/// (relative to `dir`). A missing `NAME.toml` that names a built-in says so.
pub fn config_text(spec: &str, dir: &Path) -> Result<(String, String), RequestError> {
    let path = dir.join(spec);
    let looks_like_file = spec.ends_with(".toml") || spec.contains('/');
    if looks_like_file || path.is_file() {
        return match std::fs::read_to_string(&path) {
            Ok(text) => {
                let label = path
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "run".into());
                Ok((text, label))
            }
            Err(error) => {
                let stem = Path::new(spec).file_stem().and_then(|s| s.to_str());
                let hint = match stem {
                    Some(n) if is_known_name(n) => {
                        format!("; `{n}` is built in: did you mean `--config {n}`?")
                    }
                    _ => String::new(),
                };
                Err(RequestError::Read {
                    path: path.display().to_string(),
                    error,
                    hint,
                })
            }
        };
    }
    if let Some(r) = Recipe::named(spec) {
        let text = toml::to_string(&r.table()).expect("a TOML table serialises");
        return Ok((text, spec.to_string()));
    }
    match builtin(spec) {
        Ok(text) => Ok((text.to_string(), spec.to_string())),
        Err(_) => Err(RequestError::Usage(format!(
            "no recipe, built-in config or file is called `{spec}`; recipes: {}; or one of the {} built-in configs (`fairgne config list` names each), or a path to a TOML file",
            RECIPES
                .iter()
                .map(|r| r.name)
                .collect::<Vec<_>>()
                .join(", "),
            BUILTIN_CONFIGS.len(),
        ))),
    }
}

fn is_known_name(n: &str) -> bool {
    Recipe::named(n).is_some() || BUILTIN_CONFIGS.iter().any(|(b, _)| *b == n)
}

#[cfg(test)]
mod tests;
