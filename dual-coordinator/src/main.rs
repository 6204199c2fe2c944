//! `fairgne-dual-coordinator`: the shared multiplier λ as a gRPC service.
//!
//! Settings come from flags, their `FAIRGNE_COORD_*` environment variables, an optional
//! TOML file (`--config`), and the defaults, in that order of precedence. On start it
//! prints one line `listening on ADDR` on stdout (logs go to stderr), so a caller that
//! asked for port 0 can find the port; `--addr-file` writes the same address to a file.

mod dedup;
mod invariants;
mod metrics;
mod service;
mod state;
mod store;

use fairgne_core::shutdown::{SecondSignal, Shutdown};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context as _, bail};
use clap::{Parser, ValueEnum};
use fairgne_core::dual::{DualConfig, DualRule, DualState};
use fairgne_proto::listener::ConnLimits;
use fairgne_proto::v1::dual_coordinator_server::DualCoordinatorServer;
use fairgne_service::log::LogFormat;
use serde::{Deserialize, Serialize};

use crate::service::{Service, Shared};
use crate::state::{Coordinator, Limits};
use crate::store::Store;

const DEFAULT_LISTEN: &str = "127.0.0.1:50051";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum RuleKind {
    Projected,
    Pid,
}

#[derive(Debug, Parser)]
#[command(name = "fairgne-dual-coordinator", version, about)]
struct Cli {
    /// TOML config file (keys as in `Settings`; unknown keys are errors).
    #[arg(long, env = "FAIRGNE_COORD_CONFIG")]
    config: Option<PathBuf>,
    /// gRPC listen address [default: 127.0.0.1:50051]; port 0 picks a free port.
    #[arg(long, env = "FAIRGNE_COORD_LISTEN")]
    listen: Option<SocketAddr>,
    /// Also write the bound address to this file (atomically) once listening.
    #[arg(long, env = "FAIRGNE_COORD_ADDR_FILE")]
    addr_file: Option<PathBuf>,
    /// Directory for the durable state; without it the state lives in memory only.
    #[arg(long, env = "FAIRGNE_COORD_STATE_DIR")]
    state_dir: Option<PathBuf>,
    /// File holding a bearer token required by ReportEpisodes and SetTau.
    #[arg(long, env = "FAIRGNE_COORD_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
    /// TLS: this coordinator's certificate chain and key (PEM).
    #[arg(long, env = "FAIRGNE_COORD_TLS_CERT")]
    tls_cert: Option<PathBuf>,
    #[arg(long, env = "FAIRGNE_COORD_TLS_KEY")]
    tls_key: Option<PathBuf>,
    /// Mutual TLS: clients must present a certificate signed by this CA (PEM).
    #[arg(long, env = "FAIRGNE_COORD_TLS_CLIENT_CA")]
    tls_client_ca: Option<PathBuf>,
    /// Serve plaintext on an address other than loopback (a private network only).
    #[arg(long, env = "FAIRGNE_COORD_INSECURE", num_args = 0..=1, default_missing_value = "true")]
    insecure: Option<bool>,
    /// JSON of a run's multiplier state (written by `fairgne train --resume` from the
    /// checkpoint): the coordinator continues from it when the state dir holds no state, or
    /// one with a lower version, so a resumed run keeps its λ and never reuses a version.
    #[arg(long, env = "FAIRGNE_COORD_RESUME_DUAL")]
    resume_dual: Option<PathBuf>,
    /// Serve Prometheus text metrics at http://ADDR/metrics.
    #[arg(long, env = "FAIRGNE_COORD_METRICS_ADDR")]
    metrics_addr: Option<SocketAddr>,
    /// Log format on stderr [default: text].
    #[arg(long, env = "FAIRGNE_COORD_LOG_FORMAT")]
    log_format: Option<LogFormat>,
    /// Most episodes in one ReportEpisodes call [default: 1024].
    #[arg(long, env = "FAIRGNE_COORD_MAX_BATCH")]
    max_batch: Option<usize>,
    /// Most distinct actor ids kept in the dedup table [default: 10000].
    #[arg(long, env = "FAIRGNE_COORD_MAX_ACTORS")]
    max_actors: Option<usize>,
    /// Longest episode accepted, in rounds [default: 1000].
    #[arg(long, env = "FAIRGNE_COORD_EPISODE_LIMIT")]
    episode_limit: Option<u32>,
    /// Out-of-order window per incarnation: ids more than this past the first uncounted one
    /// are refused (OUT_OF_RANGE) [default: 4096].
    #[arg(long, env = "FAIRGNE_COORD_DEDUP_WINDOW")]
    dedup_window: Option<u64>,
    /// Incarnations kept per actor id; the least recently used is retired [default: 4].
    #[arg(long, env = "FAIRGNE_COORD_MAX_INCARNATIONS")]
    max_incarnations: Option<usize>,
    /// Most open connections; more are closed at once [default: 512].
    #[arg(long, env = "FAIRGNE_COORD_MAX_CONNECTIONS")]
    max_connections: Option<usize>,
    /// Most open connections from one peer address; at a limit a new connection evicts the
    /// oldest one still in its handshake [default: 128].
    #[arg(long, env = "FAIRGNE_COORD_MAX_CONNECTIONS_PER_PEER")]
    max_connections_per_peer: Option<usize>,
    /// Seconds a new connection has to send its first 24 bytes (HTTP/2 preface or TLS
    /// ClientHello) [default: 10].
    #[arg(long, env = "FAIRGNE_COORD_HANDSHAKE_TIMEOUT_S")]
    handshake_timeout_s: Option<u64>,
    /// Seconds a connection may read nothing before it is closed [default: 30].
    #[arg(long, env = "FAIRGNE_COORD_IDLE_TIMEOUT_S")]
    idle_timeout_s: Option<u64>,
    /// HTTP/2 ping and TCP keepalive interval in seconds (an unanswered ping closes the
    /// connection after as long again) [default: 10].
    #[arg(long, env = "FAIRGNE_COORD_KEEPALIVE_S")]
    keepalive_s: Option<u64>,
    /// Most concurrent HTTP/2 streams per connection [default: 64].
    #[arg(long, env = "FAIRGNE_COORD_MAX_STREAMS")]
    max_streams: Option<u32>,
    /// Most WatchLambda subscribers at once; more get RESOURCE_EXHAUSTED [default: 1024].
    #[arg(long, env = "FAIRGNE_COORD_MAX_SUBSCRIBERS")]
    max_subscribers: Option<u64>,
    /// Largest request message in bytes [default: 1048576].
    #[arg(long, env = "FAIRGNE_COORD_MAX_REQUEST_BYTES")]
    max_request_bytes: Option<usize>,
    /// Accepted episodes in the GetStats window [default: 100].
    #[arg(long, env = "FAIRGNE_COORD_STATS_WINDOW")]
    stats_window: Option<usize>,
    /// ε of the KKT-satisfaction rate, λ·|τ − F(w_T)| ≤ ε [default: 0.1].
    #[arg(long, env = "FAIRGNE_COORD_KKT_EPSILON")]
    kkt_epsilon: Option<f64>,
    /// Fairness threshold τ [default: 0.85].
    #[arg(long, env = "FAIRGNE_COORD_TAU")]
    tau: Option<f64>,
    /// Discount γ of the constraint [default: 0.99].
    #[arg(long, env = "FAIRGNE_COORD_GAMMA")]
    gamma: Option<f64>,
    /// Dual step size η [default: 0.01].
    #[arg(long, env = "FAIRGNE_COORD_ETA")]
    eta: Option<f64>,
    /// Upper bound λ_max [default: 20].
    #[arg(long, env = "FAIRGNE_COORD_LAMBDA_MAX")]
    lambda_max: Option<f64>,
    /// Initial λ_0 [default: 0].
    #[arg(long, env = "FAIRGNE_COORD_LAMBDA_0")]
    lambda_0: Option<f64>,
    /// M: accepted episodes per update [default: 8].
    #[arg(long, env = "FAIRGNE_COORD_UPDATE_EVERY")]
    update_every: Option<u32>,
    /// Normalise each episode's ḡ by Σγ^t·active_t [default: false].
    #[arg(long, env = "FAIRGNE_COORD_NORMALIZE", num_args = 0..=1, default_missing_value = "true")]
    normalize: Option<bool>,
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

/// The resolved settings; also the TOML config file's schema (every key optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Settings {
    listen: SocketAddr,
    #[serde(skip_serializing_if = "Option::is_none")]
    addr_file: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    state_dir: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    auth_token_file: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    tls_cert: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    tls_key: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    tls_client_ca: Option<PathBuf>,
    insecure: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    resume_dual: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    metrics_addr: Option<SocketAddr>,
    log_format: LogFormat,
    max_batch: usize,
    max_actors: usize,
    episode_limit: u32,
    dedup_window: u64,
    max_incarnations: usize,
    max_connections: usize,
    max_connections_per_peer: usize,
    handshake_timeout_s: u64,
    idle_timeout_s: u64,
    keepalive_s: u64,
    max_streams: u32,
    max_subscribers: u64,
    max_request_bytes: usize,
    stats_window: usize,
    kkt_epsilon: f64,
    dual: DualConfig,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            listen: DEFAULT_LISTEN.parse().unwrap_or_else(|_| unreachable!()),
            addr_file: None,
            state_dir: None,
            auth_token_file: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            insecure: false,
            resume_dual: None,
            metrics_addr: None,
            log_format: LogFormat::Text,
            max_batch: 1024,
            max_actors: 10_000,
            episode_limit: 1000,
            dedup_window: 4096,
            max_incarnations: 4,
            max_connections: ConnLimits::DEFAULT.max_connections,
            max_connections_per_peer: ConnLimits::DEFAULT.max_per_peer,
            handshake_timeout_s: ConnLimits::DEFAULT.handshake.as_secs(),
            idle_timeout_s: ConnLimits::DEFAULT.idle.as_secs(),
            keepalive_s: ConnLimits::DEFAULT.tcp_keepalive.as_secs(),
            max_streams: 64,
            max_subscribers: 1024,
            max_request_bytes: 1 << 20,
            stats_window: 100,
            kkt_epsilon: 0.1,
            dual: DualConfig::default(),
        }
    }
}

fn range_err(key: &str, range: &str, v: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{key} must be in {range}, got {v}")
}

impl Settings {
    fn resolve(cli: Cli) -> anyhow::Result<Self> {
        let mut s = match &cli.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading config file {}", path.display()))?;
                toml::from_str::<Settings>(&text)
                    .with_context(|| format!("parsing config file {}", path.display()))?
            }
            None => Settings::default(),
        };
        macro_rules! take {
            ($($field:ident),*) => { $( if let Some(v) = cli.$field { s.$field = v; } )* };
        }
        take!(
            listen,
            log_format,
            max_batch,
            max_actors,
            episode_limit,
            dedup_window,
            max_incarnations,
            max_connections,
            max_connections_per_peer,
            handshake_timeout_s,
            idle_timeout_s,
            keepalive_s,
            max_streams,
            max_subscribers,
            max_request_bytes,
            stats_window,
            kkt_epsilon,
            insecure
        );
        macro_rules! take_opt {
            ($($field:ident),*) => { $( if cli.$field.is_some() { s.$field = cli.$field; } )* };
        }
        take_opt!(
            addr_file,
            state_dir,
            auth_token_file,
            tls_cert,
            tls_key,
            tls_client_ca,
            resume_dual,
            metrics_addr
        );
        let d = &mut s.dual;
        macro_rules! take_dual {
            ($($field:ident),*) => { $( if let Some(v) = cli.$field { d.$field = v; } )* };
        }
        take_dual!(
            tau,
            gamma,
            eta,
            lambda_max,
            lambda_0,
            update_every,
            normalize
        );
        match cli.rule {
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
        match &mut d.rule {
            DualRule::Pid { kp, ki, kd, ema } => {
                if let Some(v) = cli.kp {
                    *kp = v;
                }
                if let Some(v) = cli.ki {
                    *ki = v;
                }
                if let Some(v) = cli.kd {
                    *kd = v;
                }
                if let Some(v) = cli.ema {
                    *ema = v;
                }
            }
            DualRule::Projected => {
                if cli.kp.is_some() || cli.ki.is_some() || cli.kd.is_some() || cli.ema.is_some() {
                    bail!("--kp/--ki/--kd/--ema need --rule pid");
                }
            }
        }
        s.validate()?;
        Ok(s)
    }

    /// The accept loop's and HTTP/2 limits.
    fn validate_connections(&self) -> anyhow::Result<()> {
        if !(1..=1_000_000).contains(&self.max_connections) {
            return Err(range_err(
                "max_connections",
                "[1, 1000000]",
                self.max_connections,
            ));
        }
        if !(1..=self.max_connections).contains(&self.max_connections_per_peer) {
            return Err(range_err(
                "max_connections_per_peer",
                "[1, max_connections]",
                self.max_connections_per_peer,
            ));
        }
        if !(1..=600).contains(&self.handshake_timeout_s) {
            return Err(range_err(
                "handshake_timeout_s",
                "[1, 600]",
                self.handshake_timeout_s,
            ));
        }
        if !(1..=86_400).contains(&self.idle_timeout_s) {
            return Err(range_err(
                "idle_timeout_s",
                "[1, 86400]",
                self.idle_timeout_s,
            ));
        }
        // Pings must come more often than the idle timeout, or quiet subscribers are cut.
        if !(1..self.idle_timeout_s.max(2)).contains(&self.keepalive_s) {
            return Err(range_err(
                "keepalive_s",
                "[1, idle_timeout_s)",
                self.keepalive_s,
            ));
        }
        if !(1..=10_000).contains(&self.max_streams) {
            return Err(range_err("max_streams", "[1, 10000]", self.max_streams));
        }
        Ok(())
    }

    fn validate(&self) -> anyhow::Result<()> {
        self.dual
            .validate()
            .map_err(|e| anyhow::anyhow!("dual.{e}"))?;
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            bail!("tls_cert and tls_key go together");
        }
        if self.tls_client_ca.is_some() && self.tls_cert.is_none() {
            bail!("tls_client_ca needs tls_cert and tls_key");
        }
        let tls = self.tls_cert.is_some();
        fairgne_proto::auth::check_plaintext(
            self.listen,
            tls,
            self.insecure,
            "tls_cert, tls_key",
            "insecure (--insecure)",
        )
        .map_err(|e| anyhow::anyhow!("listen {e}"))?;
        if !(1..=1_000_000).contains(&self.max_batch) {
            return Err(range_err("max_batch", "[1, 1000000]", self.max_batch));
        }
        if self.max_actors == 0 {
            return Err(range_err("max_actors", "[1, inf)", self.max_actors));
        }
        if !(1..=1_000_000).contains(&self.episode_limit) {
            return Err(range_err(
                "episode_limit",
                "[1, 1000000]",
                self.episode_limit,
            ));
        }
        if !(64..=1 << 20).contains(&self.dedup_window) {
            return Err(range_err(
                "dedup_window",
                "[64, 1048576]",
                self.dedup_window,
            ));
        }
        if !(1..=1024).contains(&self.max_incarnations) {
            return Err(range_err(
                "max_incarnations",
                "[1, 1024]",
                self.max_incarnations,
            ));
        }
        self.validate_connections()?;
        if !(1..=1_000_000).contains(&self.max_subscribers) {
            return Err(range_err(
                "max_subscribers",
                "[1, 1000000]",
                self.max_subscribers,
            ));
        }
        if !(1024..=64 << 20).contains(&self.max_request_bytes) {
            return Err(range_err(
                "max_request_bytes",
                "[1024, 67108864]",
                self.max_request_bytes,
            ));
        }
        if self.stats_window > 1_000_000 {
            return Err(range_err("stats_window", "[0, 1000000]", self.stats_window));
        }
        if !(self.kkt_epsilon.is_finite() && self.kkt_epsilon >= 0.0) {
            return Err(range_err("kkt_epsilon", "[0, inf)", self.kkt_epsilon));
        }
        Ok(())
    }

    fn limits(&self) -> Limits {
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
}

fn write_atomically(path: &Path, text: &str) -> anyhow::Result<()> {
    fairgne_core::durable::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The coordinator from its state directory's snapshot and log, or a fresh one.
fn restore_or_new(settings: &Settings, store: &mut Option<Store>) -> anyhow::Result<Coordinator> {
    let mut coord = restore_or_new_state(settings, store)?;
    if let Some(path) = &settings.resume_dual {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading --resume-dual {}", path.display()))?;
        let dual: DualState = serde_json::from_str(&text)
            .with_context(|| format!("parsing --resume-dual {}", path.display()))?;
        let (have, given) = (coord.controller.version(), dual.version);
        if given > have {
            coord.adopt_dual(dual).with_context(|| {
                format!("--resume-dual {} does not fit the config", path.display())
            })?;
            tracing::info!(
                lambda = coord.controller.lambda(),
                version = given,
                replaced_version = have,
                "continuing the run's multiplier from its checkpoint"
            );
        } else {
            tracing::info!(
                state_version = have,
                checkpoint_version = given,
                "the state is as new as the checkpoint's multiplier or newer; keeping it"
            );
        }
    }
    Ok(coord)
}

fn restore_or_new_state(
    settings: &Settings,
    store: &mut Option<Store>,
) -> anyhow::Result<Coordinator> {
    let coord = match store.as_mut().map(Store::load).transpose()?.flatten() {
        Some(p) => {
            let path = store.as_ref().map(Store::path).unwrap_or_default();
            let mut saved = p.config.clone();
            saved.tau = settings.dual.tau;
            if saved != settings.dual {
                tracing::warn!(
                    saved = ?p.config,
                    now = ?settings.dual,
                    "dual config differs from the one the state was written under; using the new one"
                );
            }
            let c = Coordinator::from_persisted(settings.dual.clone(), settings.limits(), p)
                .with_context(|| {
                    format!("state file {} does not fit the config", path.display())
                })?;
            tracing::info!(
                path = %path.display(),
                lambda = c.controller.lambda(),
                version = c.controller.version(),
                accepted = c.counters.accepted,
                "resumed"
            );
            c
        }
        None => {
            if store.is_none() {
                tracing::warn!("no --state-dir: state is kept in memory only and lost on exit");
            }
            Coordinator::new(settings.dual.clone(), settings.limits())?
        }
    };
    Ok(coord)
}

/// Server reflection, v1 and v1alpha, so grpcurl needs no `.proto` files.
fn reflection_services() -> anyhow::Result<(
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
    tonic_reflection::server::v1alpha::ServerReflectionServer<
        impl tonic_reflection::server::v1alpha::ServerReflection,
    >,
)> {
    let v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fairgne_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("building the reflection service")?;
    let v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fairgne_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .context("building the reflection service")?;
    Ok((v1, v1alpha))
}

async fn run(settings: Settings, stop: Shutdown) -> anyhow::Result<()> {
    let token = settings
        .auth_token_file
        .as_deref()
        .map(|p| fairgne_proto::auth::read_token(p, "--auth-token-file"))
        .transpose()
        .map_err(anyhow::Error::msg)?;

    let mut store = settings.state_dir.as_deref().map(Store::open).transpose()?;
    let coord = restore_or_new(&settings, &mut store)?;
    if let Some(dir) = &settings.state_dir {
        let resolved = toml::to_string(&settings).context("serialising the resolved config")?;
        write_atomically(&dir.join("coordinator.resolved.toml"), &resolved)?;
    }

    let shared = Shared::new(coord, store, token, stop.clone(), settings.max_subscribers);
    tokio::spawn(service::persist_loop(shared.clone()));
    // Writes the state file at once: a fresh directory gets one, an unwritable one fails now.
    shared
        .flush()
        .await
        .map_err(|e| anyhow::anyhow!("{}", e.message()))?;

    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .with_context(|| format!("binding {}", settings.listen))?;
    let addr = listener.local_addr().context("reading the bound address")?;

    if let Some(maddr) = settings.metrics_addr {
        let ml = tokio::net::TcpListener::bind(maddr)
            .await
            .with_context(|| format!("binding metrics address {maddr}"))?;
        let bound = ml.local_addr().context("reading the metrics address")?;
        tracing::info!(addr = %bound, "metrics endpoint up");
        println!("metrics on {bound}");
        tokio::spawn(fairgne_service::metrics::serve(
            ml,
            metrics::renderer(shared.clone()),
            stop.clone(),
        ));
    }

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<DualCoordinatorServer<Service>>().await;
    let (reflection_v1, reflection_v1alpha) = reflection_services()?;

    let keepalive = Duration::from_secs(settings.keepalive_s);
    let incoming = fairgne_proto::listener::incoming(
        listener,
        ConnLimits {
            max_connections: settings.max_connections,
            max_per_peer: settings.max_connections_per_peer,
            handshake: Duration::from_secs(settings.handshake_timeout_s),
            idle: Duration::from_secs(settings.idle_timeout_s),
            tcp_keepalive: keepalive,
        },
        shared.connections.clone(),
        stop.clone(),
    );

    // The file first: whoever sees the line may rely on the file too.
    if let Some(path) = &settings.addr_file {
        write_atomically(path, &format!("{addr}\n"))?;
    }
    println!("listening on {addr}");
    let (lambda, version) = {
        let g = shared.lock();
        (g.coord.controller.lambda(), g.coord.controller.version())
    };
    tracing::info!(
        %addr,
        lambda,
        version,
        auth = settings.auth_token_file.is_some(),
        "coordinator serving"
    );

    let shutdown = {
        let health = health.clone();
        async move {
            // Also ends the WatchLambda streams, which would otherwise hold the server open.
            stop.requested().await;
            health
                .set_not_serving::<DualCoordinatorServer<Service>>()
                .await;
        }
    };
    let service = DualCoordinatorServer::new(Service::new(shared.clone()))
        .max_decoding_message_size(settings.max_request_bytes);
    let mut server = tonic::transport::Server::builder();
    if let (Some(cert), Some(key)) = (&settings.tls_cert, &settings.tls_key) {
        let read =
            |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
        let ca = settings.tls_client_ca.as_ref().map(read).transpose()?;
        let tls = fairgne_proto::auth::server_tls(read(cert)?, read(key)?, ca);
        server = server.tls_config(tls).context("TLS")?;
    }
    server
        // tonic's default is no limit (it overrides hyper's 200); each stream can hold a
        // request window of buffered bytes, so this bounds memory per connection.
        .max_concurrent_streams(Some(settings.max_streams))
        .initial_stream_window_size(Some(64 << 10))
        .initial_connection_window_size(Some(1 << 20))
        .http2_max_header_list_size(Some(16 << 10))
        .http2_max_pending_accept_reset_streams(Some(64))
        .http2_keepalive_interval(Some(keepalive))
        .http2_keepalive_timeout(Some(keepalive))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(service)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .context("serving gRPC")?;

    shared
        .flush()
        .await
        .map_err(|e| anyhow::anyhow!("final state write: {}", e.message()))?;
    let g = shared.lock();
    tracing::info!(
        lambda = g.coord.controller.lambda(),
        version = g.coord.controller.version(),
        accepted = g.coord.counters.accepted,
        "stopped"
    );
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let settings = match Settings::resolve(cli) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("fairgne-dual-coordinator: error: {e:#}");
            return ExitCode::from(2);
        }
    };
    fairgne_service::log::init(settings.log_format);
    let stop = Shutdown::new();
    if let Err(e) = stop.install_signal_handlers(SecondSignal::ExitNow) {
        eprintln!("fairgne-dual-coordinator: error: installing the signal handlers: {e}");
        return ExitCode::FAILURE;
    }
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("fairgne-dual-coordinator: error: starting the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match rt.block_on(run(settings, stop)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = format!("{e:#}"), "exiting");
            eprintln!("fairgne-dual-coordinator: error: {e:#}");
            ExitCode::FAILURE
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
