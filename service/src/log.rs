//! Logging: `tracing` events on stderr, levels from `RUST_LOG` (default `info`), text or
//! JSON lines (`--log-format`), colour only on a terminal (run folders' `logs/*.log` and CI
//! output stay plain).

use std::io::IsTerminal as _;

/// `--log-format` (and `log_format` in a config file).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    #[default]
    Text,
    /// One JSON object per event, its fields flattened in.
    Json,
}

/// Installs the process's subscriber; a second call (tests, a library user that installed
/// one) leaves the first in place.
pub fn init(format: LogFormat) {
    init_at(format, "info")
}

/// [`init`] with another level than `info` where `RUST_LOG` is unset (the `fairgne`
/// command's own output is its progress line and summary: it logs warnings only).
pub fn init_at(format: LogFormat, default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().flatten_event(true).try_init(),
    };
}
