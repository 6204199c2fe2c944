//! The flags several commands share, and their parsers: one message per kind of bad value
//! ("--t-max must be a whole number ≥ 1, got -5"), whatever command it was typed on.

use fairgne_config::AlgorithmKind;
use fairgne_config::recipe::{Formulation, Override, Request};
use fairgne_core::dual::TAU_RANGE;

/// `--algo`, `--formulation`, `--tau`, `--config`, `--set`: what a run is (`fairgne train`,
/// `fairgne config show`).
#[derive(Debug, Clone, clap::Args)]
pub struct RecipeArgs {
    /// A recipe, a built-in config (`fairgne config list`) or a TOML file. Without it:
    /// the recipe of --algo and --formulation (default: MAPPO keeping the constraint).
    #[arg(long, value_name = "NAME|FILE")]
    pub config: Option<String>,
    /// The backbone: qmix, mappo or ippo (default mappo).
    #[arg(long, value_parser = parse_algo, value_name = "qmix|mappo|ippo")]
    pub algo: Option<AlgorithmKind>,
    /// constraint (default: the recipe that keeps F(w_T) ≥ τ), paper (the paper's stepwise
    /// r − λ(τ − F(w_t)), Table 1's), or none (the backbone alone, λ = 0).
    #[arg(long, value_parser = parse_formulation, value_name = "constraint|paper|none")]
    pub formulation: Option<Formulation>,
    /// The fairness threshold τ on Jain's index, in (0, 1] (default 0.85).
    #[arg(long, value_parser = parse_tau, allow_hyphen_values = true)]
    pub tau: Option<f64>,
    /// Any config key: `--set dual.eta=0.02` (dotted key, TOML value; repeatable). Written
    /// into the run's config.toml like every other key.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_override)]
    pub set: Vec<Override>,
}

impl RecipeArgs {
    pub fn request(&self) -> Request {
        Request {
            config: self.config.clone(),
            algo: self.algo,
            formulation: self.formulation,
            tau: self.tau,
            set: self.set.clone(),
            origin: String::new(),
        }
    }

    /// Whether any flag names what the run is (refused on `--resume`).
    pub fn any(&self) -> Option<&'static str> {
        let given = [
            (self.config.is_some(), "--config"),
            (self.algo.is_some(), "--algo"),
            (self.formulation.is_some(), "--formulation"),
            (self.tau.is_some(), "--tau"),
            (!self.set.is_empty(), "--set"),
        ];
        given.into_iter().find(|(g, _)| *g).map(|(_, f)| f)
    }
}

pub fn parse_algo(s: &str) -> Result<AlgorithmKind, String> {
    match s {
        "qmix" => Ok(AlgorithmKind::Qmix),
        "mappo" => Ok(AlgorithmKind::Mappo),
        "ippo" => Ok(AlgorithmKind::Ippo),
        _ => Err(format!("`{s}` is not a backbone: qmix, mappo or ippo")),
    }
}

pub fn parse_formulation(s: &str) -> Result<Formulation, String> {
    Formulation::ALL
        .into_iter()
        .find(|f| f.name() == s)
        .ok_or_else(|| format!("`{s}` is not a formulation: constraint, paper or none"))
}

pub fn parse_tau(s: &str) -> Result<f64, String> {
    let t = s
        .parse::<f64>()
        .map_err(|_| format!("`{s}` is not a number (τ in {TAU_RANGE}, e.g. 0.7)"))?;
    check_tau(t)
}

/// τ in [`TAU_RANGE`] (the dual's own range), or the message saying what τ is.
pub fn check_tau(t: f64) -> Result<f64, String> {
    TAU_RANGE.check(t).map(|()| t).map_err(|(range, value)| {
        format!("τ is a threshold on Jain's index: it must be in {range}, got {value}")
    })
}

pub fn parse_override(s: &str) -> Result<Override, String> {
    s.parse()
}

/// A count that must be at least 1 (`--t-max`): negative numbers and zero get the range.
pub fn at_least_one(s: &str) -> Result<u64, String> {
    match s.trim().parse::<i128>() {
        Ok(n) if n >= 1 && n <= u64::MAX as i128 => Ok(n as u64),
        Ok(n) => Err(format!("must be a whole number ≥ 1, got {n}")),
        Err(_) => Err(format!("must be a whole number ≥ 1, got `{s}`")),
    }
}

/// A whole number ≥ 0 (`--seed`).
pub fn non_negative(s: &str) -> Result<u64, String> {
    match s.trim().parse::<i128>() {
        Ok(n) if n >= 0 && n <= u64::MAX as i128 => Ok(n as u64),
        Ok(n) => Err(format!("must be a whole number ≥ 0, got {n}")),
        Err(_) => Err(format!("must be a whole number ≥ 0, got `{s}`")),
    }
}
