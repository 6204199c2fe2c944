//! `ConfigError`: what a refused config says, with the TOML location where the parser knows it.

use fairgne_core::dual::DualError;
use fairgne_hospital::HospitalError;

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
        range: String,
        value: String,
    },
    #[error("[scenario]: {0}")]
    Scenario(HospitalError),
    #[error("dual.{0}")]
    Dual(DualError),
    #[error(
        "[{table}] does not apply to algorithm.kind = \"{kind}\" (its keys live in [{wants}]); found {table}.{key}"
    )]
    WrongTable {
        table: &'static str,
        kind: &'static str,
        wants: &'static str,
        key: String,
    },
    #[error("`{key}` does not apply: {why}")]
    NotApplicable { key: &'static str, why: String },
    #[error("unknown built-in config `{name}`; built-in configs: {known}")]
    UnknownBuiltin { name: String, known: String },
}

impl ConfigError {
    /// The error without the TOML parser's quoted source lines and location: for a value
    /// that came from a flag (`--set run.t_max=-5`), which names the key itself; the lines
    /// and locations would be the merged config's, not anything the user wrote.
    pub fn brief(&self) -> String {
        match self {
            ConfigError::Parse { error, .. } => error.message().trim_end().to_string(),
            other => other.to_string(),
        }
    }
}

pub(crate) fn at_location(at: &Option<String>) -> String {
    at.as_deref().map_or(String::new(), |a| format!(" at {a}"))
}

impl From<toml::de::Error> for ConfigError {
    fn from(error: toml::de::Error) -> Self {
        ConfigError::Parse { at: None, error }
    }
}

/// Where byte `at` of `text` is, as `section.key` (the key of the `key = value` line it is
/// on, under the last `[section]` header above it), or the section alone.
pub(crate) fn location(text: &str, at: usize) -> Option<String> {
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
