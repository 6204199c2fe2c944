//! The coordinator's settings, each defined once.
//!
//! A setting is one line of [`settings!`]: its doc (the `--help` text), name, type, default
//! and environment variable. The macro makes of that list the command line ([`Cli`], where
//! every value is optional so that an absent flag leaves the file's value alone), the
//! resolved [`Settings`] (also the TOML file's schema, unknown keys refused), their
//! `Default`, and [`Settings::overlay`]. Precedence: flags, then their `FAIRGNE_COORD_*`
//! variables, then the `--config` file, then the defaults.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Context as _, bail};
use clap::{Args, Parser, ValueEnum};
use fairgne_core::dual::{DualConfig, DualRule};
use fairgne_core::range::{Bounded, Range};
use fairgne_proto::listener::ConnLimits;
use fairgne_service::log::LogFormat;
use serde::{Deserialize, Serialize};

use crate::state::Limits;

const DEFAULT_LISTEN: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST), 50051);

/// `settings! { plain { .. } optional { .. } dual { .. } }`: the plain settings have a
/// default; the optional ones are absent unless given; the dual ones are the keys of the
/// `[dual]` table (`DualConfig`, whose own `Default` they take). Every attribute before a
/// name (its doc, extra `#[arg(..)]`) goes to its flag.
macro_rules! settings {
    (
        plain { $( $(#[$m:meta])* $name:ident : $ty:ty = $default:expr, $env:literal; )* }
        optional { $( $(#[$om:meta])* $oname:ident : $oty:ty, $oenv:literal; )* }
        dual { $( $(#[$dm:meta])* $dname:ident : $dty:ty, $denv:literal; )* }
    ) => {
        #[derive(Debug, Parser)]
        #[command(name = "fairgne-dual-coordinator", version, about)]
        pub struct Cli {
            /// TOML config file (keys as in `Settings`; unknown keys are errors).
            #[arg(long, env = "FAIRGNE_COORD_CONFIG")]
            config: Option<PathBuf>,
            $( $(#[$m])* #[arg(long, env = $env)] $name: Option<$ty>, )*
            $( $(#[$om])* #[arg(long, env = $oenv)] $oname: Option<$oty>, )*
            $( $(#[$dm])* #[arg(long, env = $denv)] $dname: Option<$dty>, )*
            #[command(flatten)]
            rule: RuleFlags,
        }

        /// The resolved settings; also the TOML config file's schema (every key optional).
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct Settings {
            $( pub $name: $ty, )*
            $( #[serde(skip_serializing_if = "Option::is_none")] pub $oname: Option<$oty>, )*
            pub dual: DualConfig,
        }

        impl Default for Settings {
            fn default() -> Self {
                Self {
                    $( $name: $default, )*
                    $( $oname: None, )*
                    dual: DualConfig::default(),
                }
            }
        }

        impl Settings {
            /// The values `cli` gives, over these (the rule's flags aside: [`RuleFlags`]).
            fn overlay(&mut self, cli: &Cli) {
                $( if let Some(v) = &cli.$name { self.$name = v.clone(); } )*
                $( if let Some(v) = &cli.$oname { self.$oname = Some(v.clone()); } )*
                $( if let Some(v) = &cli.$dname { self.dual.$dname = v.clone(); } )*
            }
        }
    };
}

settings! {
    plain {
        /// gRPC listen address [default: 127.0.0.1:50051]; port 0 picks a free port.
        listen: SocketAddr = DEFAULT_LISTEN, "FAIRGNE_COORD_LISTEN";
        /// Serve plaintext on an address other than loopback (a private network only).
        #[arg(num_args = 0..=1, default_missing_value = "true")]
        insecure: bool = false, "FAIRGNE_COORD_INSECURE";
        /// Log format on stderr [default: text].
        log_format: LogFormat = LogFormat::Text, "FAIRGNE_COORD_LOG_FORMAT";
        /// Most episodes in one ReportEpisodes call [default: 1024].
        max_batch: usize = 1024, "FAIRGNE_COORD_MAX_BATCH";
        /// Most distinct actor ids kept in the dedup table [default: 10000].
        max_actors: usize = 10_000, "FAIRGNE_COORD_MAX_ACTORS";
        /// Longest episode accepted, in rounds [default: 1000].
        episode_limit: u32 = 1000, "FAIRGNE_COORD_EPISODE_LIMIT";
        /// Out-of-order window per incarnation: ids more than this past the first uncounted
        /// one are refused (OUT_OF_RANGE) [default: 4096].
        dedup_window: u64 = 4096, "FAIRGNE_COORD_DEDUP_WINDOW";
        /// Incarnations kept per actor id; the least recently used is retired [default: 4].
        max_incarnations: usize = 4, "FAIRGNE_COORD_MAX_INCARNATIONS";
        /// Most open connections; more are closed at once [default: 512].
        max_connections: usize = ConnLimits::DEFAULT.max_connections,
            "FAIRGNE_COORD_MAX_CONNECTIONS";
        /// Most open connections from one peer address; at a limit a new connection evicts
        /// the oldest one still in its handshake [default: 128].
        max_connections_per_peer: usize = ConnLimits::DEFAULT.max_per_peer,
            "FAIRGNE_COORD_MAX_CONNECTIONS_PER_PEER";
        /// Seconds a new connection has to send its first 24 bytes (HTTP/2 preface or TLS
        /// ClientHello) [default: 10].
        handshake_timeout_s: u64 = ConnLimits::DEFAULT.handshake.as_secs(),
            "FAIRGNE_COORD_HANDSHAKE_TIMEOUT_S";
        /// Seconds a connection may read nothing before it is closed [default: 30].
        idle_timeout_s: u64 = ConnLimits::DEFAULT.idle.as_secs(), "FAIRGNE_COORD_IDLE_TIMEOUT_S";
        /// HTTP/2 ping and TCP keepalive interval in seconds (an unanswered ping closes the
        /// connection after as long again) [default: 10].
        keepalive_s: u64 = ConnLimits::DEFAULT.tcp_keepalive.as_secs(), "FAIRGNE_COORD_KEEPALIVE_S";
        /// Most concurrent HTTP/2 streams per connection [default: 64].
        max_streams: u32 = 64, "FAIRGNE_COORD_MAX_STREAMS";
        /// Most WatchLambda subscribers at once; more get RESOURCE_EXHAUSTED [default: 1024].
        max_subscribers: u64 = 1024, "FAIRGNE_COORD_MAX_SUBSCRIBERS";
        /// Largest request message in bytes [default: 1048576].
        max_request_bytes: usize = 1 << 20, "FAIRGNE_COORD_MAX_REQUEST_BYTES";
        /// Accepted episodes in the GetStats window [default: 100].
        stats_window: usize = 100, "FAIRGNE_COORD_STATS_WINDOW";
        /// ε of the KKT-satisfaction rate, λ·|τ − F(w_T)| ≤ ε [default: 0.1].
        kkt_epsilon: f64 = 0.1, "FAIRGNE_COORD_KKT_EPSILON";
    }
    optional {
        /// Also write the bound address to this file (atomically) once listening.
        addr_file: PathBuf, "FAIRGNE_COORD_ADDR_FILE";
        /// Directory for the durable state; without it the state lives in memory only.
        state_dir: PathBuf, "FAIRGNE_COORD_STATE_DIR";
        /// File holding a bearer token required by ReportEpisodes and SetTau.
        auth_token_file: PathBuf, "FAIRGNE_COORD_AUTH_TOKEN_FILE";
        /// TLS: this coordinator's certificate chain and key (PEM).
        tls_cert: PathBuf, "FAIRGNE_COORD_TLS_CERT";
        tls_key: PathBuf, "FAIRGNE_COORD_TLS_KEY";
        /// Mutual TLS: clients must present a certificate signed by this CA (PEM).
        tls_client_ca: PathBuf, "FAIRGNE_COORD_TLS_CLIENT_CA";
        /// JSON of a run's multiplier state (written by `fairgne train --resume` from the
        /// checkpoint): the coordinator continues from it when the state dir holds no state,
        /// or one with a lower version, so a resumed run keeps its λ and never reuses a
        /// version.
        resume_dual: PathBuf, "FAIRGNE_COORD_RESUME_DUAL";
        /// Serve Prometheus text metrics at http://ADDR/metrics.
        metrics_addr: SocketAddr, "FAIRGNE_COORD_METRICS_ADDR";
    }
    dual {
        /// Fairness threshold τ [default: 0.85].
        tau: f64, "FAIRGNE_COORD_TAU";
        /// Discount γ of the constraint [default: 0.99].
        gamma: f64, "FAIRGNE_COORD_GAMMA";
        /// Dual step size η [default: 0.01].
        eta: f64, "FAIRGNE_COORD_ETA";
        /// Upper bound λ_max [default: 20].
        lambda_max: f64, "FAIRGNE_COORD_LAMBDA_MAX";
        /// Initial λ_0 [default: 0].
        lambda_0: f64, "FAIRGNE_COORD_LAMBDA_0";
        /// M: accepted episodes per update [default: 8].
        update_every: u32, "FAIRGNE_COORD_UPDATE_EVERY";
        /// Normalise each episode's ḡ by Σγ^t·active_t [default: false].
        #[arg(num_args = 0..=1, default_missing_value = "true")]
        normalize: bool, "FAIRGNE_COORD_NORMALIZE";
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum RuleKind {
    Projected,
    Pid,
}

/// The update rule's flags: an enum with gains, so not a plain key.
#[derive(Debug, Args)]
struct RuleFlags {
    /// Update rule [default: projected].
    #[arg(long, env = "FAIRGNE_COORD_RULE")]
    rule: Option<RuleKind>,
    /// PID proportional gain [default: 0].
    #[arg(long, env = "FAIRGNE_COORD_KP")]
    kp: Option<f64>,
    /// PID integral gain [default: η].
    #[arg(long, env = "FAIRGNE_COORD_KI")]
    ki: Option<f64>,
    /// PID derivative gain [default: 0].
    #[arg(long, env = "FAIRGNE_COORD_KD")]
    kd: Option<f64>,
    /// PID EMA coefficient on ḡ for P and D, in [0, 1) [default: 0].
    #[arg(long, env = "FAIRGNE_COORD_EMA")]
    ema: Option<f64>,
}

impl RuleFlags {
    /// `--rule` switches the rule (PID starting from kp = kd = ema = 0, ki = η, the
    /// projected rule's equal); the gains set those of a PID rule and are refused otherwise.
    fn apply(&self, d: &mut DualConfig) -> anyhow::Result<()> {
        match self.rule {
            Some(RuleKind::Projected) => d.rule = DualRule::Projected,
            Some(RuleKind::Pid) if !matches!(d.rule, DualRule::Pid { .. }) => {
                d.rule = DualRule::Pid {
                    kp: 0.0,
                    ki: d.eta,
                    kd: 0.0,
                    ema: 0.0,
                };
            }
            _ => {}
        }
        let gains = [self.kp, self.ki, self.kd, self.ema];
        match &mut d.rule {
            DualRule::Pid { kp, ki, kd, ema } => {
                for (slot, given) in [kp, ki, kd, ema].into_iter().zip(gains) {
                    if let Some(v) = given {
                        *slot = v;
                    }
                }
            }
            DualRule::Projected if gains.iter().any(Option::is_some) => {
                bail!("--kp/--ki/--kd/--ema need --rule pid");
            }
            DualRule::Projected => {}
        }
        Ok(())
    }
}

/// Refuses `v` outside [lo, hi], naming the key and the range (`fairgne_core::range`).
fn within<T: Bounded>(key: &str, v: T, lo: T, hi: T) -> anyhow::Result<()> {
    Range::Closed(lo, hi)
        .check(v)
        .map_err(|(range, value)| range_err(key, &range, value))
}

fn range_err(key: &str, range: &str, v: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{key} must be in {range}, got {v}")
}

impl Settings {
    /// The file's settings (or the defaults) with the command line's over them, checked.
    pub fn resolve(cli: Cli) -> anyhow::Result<Self> {
        let mut s = match &cli.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading config file {}", path.display()))?;
                toml::from_str::<Settings>(&text)
                    .with_context(|| format!("parsing config file {}", path.display()))?
            }
            None => Settings::default(),
        };
        s.overlay(&cli);
        cli.rule.apply(&mut s.dual)?;
        s.validate()?;
        Ok(s)
    }

    /// The accept loop's and HTTP/2 limits.
    fn validate_connections(&self) -> anyhow::Result<()> {
        within("max_connections", self.max_connections, 1, 1_000_000)?;
        if !(1..=self.max_connections).contains(&self.max_connections_per_peer) {
            return Err(range_err(
                "max_connections_per_peer",
                "[1, max_connections]",
                self.max_connections_per_peer,
            ));
        }
        within("handshake_timeout_s", self.handshake_timeout_s, 1, 600)?;
        within("idle_timeout_s", self.idle_timeout_s, 1, 86_400)?;
        // Pings must come more often than the idle timeout, or quiet subscribers are cut.
        if !(1..self.idle_timeout_s.max(2)).contains(&self.keepalive_s) {
            return Err(range_err(
                "keepalive_s",
                "[1, idle_timeout_s)",
                self.keepalive_s,
            ));
        }
        within("max_streams", self.max_streams, 1, 10_000)
    }

    /// TLS comes as a pair, and plaintext stays on loopback unless `insecure`.
    fn validate_tls(&self) -> anyhow::Result<()> {
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            bail!("tls_cert and tls_key go together");
        }
        if self.tls_client_ca.is_some() && self.tls_cert.is_none() {
            bail!("tls_client_ca needs tls_cert and tls_key");
        }
        fairgne_proto::auth::check_plaintext(
            self.listen,
            self.tls_cert.is_some(),
            self.insecure,
            "tls_cert, tls_key",
            "insecure (--insecure)",
        )
        .map_err(|e| anyhow::anyhow!("listen {e}"))
    }

    fn validate(&self) -> anyhow::Result<()> {
        self.dual
            .validate()
            .map_err(|e| anyhow::anyhow!("dual.{e}"))?;
        self.validate_tls()?;
        within("max_batch", self.max_batch, 1, 1_000_000)?;
        if self.max_actors == 0 {
            return Err(range_err("max_actors", "[1, inf)", self.max_actors));
        }
        within("episode_limit", self.episode_limit, 1, 1_000_000)?;
        within("dedup_window", self.dedup_window, 64, 1 << 20)?;
        within("max_incarnations", self.max_incarnations, 1, 1024)?;
        self.validate_connections()?;
        within("max_subscribers", self.max_subscribers, 1, 1_000_000)?;
        within("max_request_bytes", self.max_request_bytes, 1024, 64 << 20)?;
        within("stats_window", self.stats_window, 0, 1_000_000)?;
        Range::From(0.0)
            .check(self.kkt_epsilon)
            .map_err(|(range, value)| range_err("kkt_epsilon", &range, value))
    }

    /// What the coordinator's state enforces on each report.
    pub fn limits(&self) -> Limits {
        Limits {
            max_batch: self.max_batch,
            max_actors: self.max_actors,
            episode_limit: self.episode_limit,
            stats_window: self.stats_window,
            kkt_epsilon: self.kkt_epsilon,
            dedup: crate::dedup::DedupLimits {
                window: self.dedup_window,
                max_incarnations: self.max_incarnations,
            },
        }
    }

    /// The accept loop's limits.
    pub fn conn_limits(&self) -> ConnLimits {
        use std::time::Duration;
        ConnLimits {
            max_connections: self.max_connections,
            max_per_peer: self.max_connections_per_peer,
            handshake: Duration::from_secs(self.handshake_timeout_s),
            idle: Duration::from_secs(self.idle_timeout_s),
            tcp_keepalive: Duration::from_secs(self.keepalive_s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> anyhow::Result<Settings> {
        let mut argv = vec!["fairgne-dual-coordinator"];
        argv.extend_from_slice(args);
        Settings::resolve(Cli::try_parse_from(argv)?)
    }

    #[test]
    fn defaults() {
        let s = parse(&[]).unwrap();
        assert_eq!(s.listen.to_string(), "127.0.0.1:50051");
        assert_eq!(s.dual, DualConfig::default());
        assert_eq!(
            (s.max_batch, s.stats_window, s.kkt_epsilon),
            (1024, 100, 0.1)
        );
    }

    #[test]
    fn flags_override_file_and_pid_defaults() {
        let dir = std::env::temp_dir().join(format!("fairgne-coord-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.toml");
        std::fs::write(&f, "max_batch = 7\n[dual]\neta = 0.5\nupdate_every = 3\n").unwrap();
        let s = parse(&[
            "--config",
            f.to_str().unwrap(),
            "--rule",
            "pid",
            "--kd",
            "0.2",
        ])
        .unwrap();
        assert_eq!(s.max_batch, 7);
        assert_eq!(s.dual.update_every, 3);
        assert_eq!(
            s.dual.rule,
            DualRule::Pid {
                kp: 0.0,
                ki: 0.5,
                kd: 0.2,
                ema: 0.0
            }
        );
        let s = parse(&[
            "--config",
            f.to_str().unwrap(),
            "--max-batch",
            "9",
            "--normalize",
        ])
        .unwrap();
        assert_eq!((s.max_batch, s.dual.normalize), (9, true));
        // Unknown keys are errors naming the file.
        std::fs::write(&f, "[dual]\netaa = 0.5\n").unwrap();
        let e = format!(
            "{:#}",
            parse(&["--config", f.to_str().unwrap()]).unwrap_err()
        );
        assert!(e.contains("c.toml") && e.contains("etaa"), "{e}");
        // Issue #18, item 8: inside the rule's table too, per kind.
        for (rule, key) in [
            ("{ kind = \"projected\", ki = 0.5 }", "ki"),
            ("{ kind = \"projected\", bogus = 1 }", "bogus"),
            (
                "{ kind = \"pid\", kp = 0.0, ki = 0.5, kd = 0.0, bogus = 1 }",
                "bogus",
            ),
        ] {
            std::fs::write(&f, format!("[dual]\nrule = {rule}\n")).unwrap();
            let e = format!(
                "{:#}",
                parse(&["--config", f.to_str().unwrap()]).unwrap_err()
            );
            assert!(
                e.contains("c.toml") && e.contains(&format!("unknown field `{key}`")),
                "{e}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn out_of_range_names_the_key() {
        let e = parse(&["--tau", "1.5"]).unwrap_err().to_string();
        assert_eq!(e, "dual.tau must be in (0, 1], got 1.5");
        let e = parse(&["--max-batch", "0"]).unwrap_err().to_string();
        assert_eq!(e, "max_batch must be in [1, 1000000], got 0");
        let e = parse(&["--kp", "1"]).unwrap_err().to_string();
        assert_eq!(e, "--kp/--ki/--kd/--ema need --rule pid");
        let e = parse(&["--rule", "pid", "--ema", "1"])
            .unwrap_err()
            .to_string();
        assert_eq!(e, "dual.rule.ema must be in [0, 1), got 1");
    }
}
