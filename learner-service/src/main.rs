//! `fairgne-learner`: the learner service of the distributed system.
//!
//! Receives the actors' transitions (over iceoryx2 from this host, and with
//! `--grpc-addr` over a gRPC stream from others), trains the config's algorithm (QMIX,
//! MAPPO or IPPO) on every completed episode (shaping with the coordinator's newest λ),
//! publishes the agent weights on both transports, and writes the run folder
//! (`config.toml`, `metrics.jsonl`, `checkpoint.bin`) exactly as `fairgne train
//! --in-process` does. Prints `ready` on stdout once its services are open (and
//! `metrics on ADDR` first with `--metrics-addr`); logs go to stderr.

mod service;

use fairgne_core::range::Range;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context as _, bail};
use clap::builder::TypedValueParser as _;
use clap::{CommandFactory as _, FromArgMatches as _, Parser};
use fairgne_config::TrainConfig;
use fairgne_core::shutdown::{SecondSignal, Shutdown};
use fairgne_proto::listener::ConnLimits;
use fairgne_service::log::LogFormat;
use fairgne_transport::grpc::{self, ServerSecurity, ServerTls};
use fairgne_transport::shm::{self, ShmConfig};

#[derive(Debug, Parser)]
#[command(
    name = "fairgne-learner",
    version,
    about = "fairgne learner service: QMIX on transitions from iceoryx2"
)]
struct Cli {
    /// Training config: a TOML file or a built-in name (fair-gne-tau-0.85, qmix, …).
    /// Required for a fresh run; with --resume the run folder's config.toml is used, and a
    /// --config given then may change only run.t_max and qmix.threads.
    #[arg(long, env = "FAIRGNE_LEARNER_CONFIG")]
    config: Option<String>,
    /// The run folder (config.toml, metrics.jsonl, checkpoint.bin).
    #[arg(long, env = "FAIRGNE_LEARNER_RUN_DIR")]
    run_dir: PathBuf,
    /// Continue the run in --run-dir from its checkpoint (without one, start it fresh: a
    /// restart may rerun the first command).
    #[arg(long)]
    resume: bool,
    /// Override run.t_max.
    #[arg(long)]
    t_max: Option<u64>,
    /// Override run.seed (fresh runs only).
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    coordinator: fairgne_proto::client::CoordinatorArgs,
    /// iceoryx2 service-name prefix; every process of one system uses the same.
    #[arg(long, env = "FAIRGNE_SHM_PREFIX", default_value = "fairgne")]
    shm_prefix: String,
    /// Most actors connected at once (must match the actors').
    #[arg(long, env = "FAIRGNE_SHM_MAX_ACTORS", default_value_t = ShmConfig::default().max_actors)]
    max_actors: usize,
    /// Samples (an actor's rounds) buffered per actor connection (must match the actors';
    /// 1..=65536).
    #[arg(long, env = "FAIRGNE_SHM_BUFFER", default_value_t = ShmConfig::default().buffer_size)]
    shm_buffer: usize,
    /// Lockstep: one actor that waits for new weights after every episode; the learner
    /// reports each episode to the coordinator itself and shapes with the λ that follows it,
    /// so a seeded run matches `fairgne train --in-process`.
    #[arg(long)]
    lockstep: bool,
    /// Serve Prometheus text metrics at http://ADDR/metrics (port 0 picks one).
    #[arg(long, env = "FAIRGNE_LEARNER_METRICS_ADDR")]
    metrics_addr: Option<SocketAddr>,
    /// Also write the bound metrics address to this file.
    #[arg(long)]
    metrics_addr_file: Option<PathBuf>,
    /// Discard a partial episode after this long without a message, in ms.
    #[arg(long, default_value_t = 30_000)]
    episode_timeout_ms: u64,
    /// Most episodes open at once for one actor id, 1..=65536; a new one beyond it is
    /// refused and counted (`episodes_discarded_total{reason="over_limit"}`).
    #[arg(long, default_value_t = service::DEFAULT_MAX_OPEN_PER_ACTOR)]
    max_open_per_actor: usize,
    /// Most episodes open at once in total, 1..=1000000; beyond it as above.
    #[arg(long, default_value_t = service::DEFAULT_MAX_OPEN)]
    max_open_episodes: usize,
    /// Complete episodes buffered ahead of training, 1..=100000. Beyond it the learner stops
    /// reading the stream and actors wait on backpressure: a small queue keeps the episodes
    /// trained on close to the newest weights.
    #[arg(long, default_value_t = 4)]
    max_queue: usize,
    /// Append one JSON line per trained or discarded episode to this file.
    #[arg(long)]
    episode_log: Option<PathBuf>,
    /// Also serve the transition and policy streams over gRPC at ADDR for actors on other
    /// hosts (`fairgne-actor --transport grpc`; port 0 picks one). Plaintext: an address
    /// other than loopback needs `--insecure`.
    #[arg(long, env = "FAIRGNE_LEARNER_GRPC_ADDR")]
    grpc_addr: Option<SocketAddr>,
    /// Also write the bound gRPC address to this file.
    #[arg(long)]
    grpc_addr_file: Option<PathBuf>,
    #[command(flatten)]
    coordinator_tls: fairgne_proto::auth::CoordinatorTlsArgs,
    /// TLS for the gRPC stream: this learner's certificate chain and key (PEM).
    #[arg(long, env = "FAIRGNE_LEARNER_GRPC_TLS_CERT", requires = "grpc_tls_key")]
    grpc_tls_cert: Option<PathBuf>,
    #[arg(long, env = "FAIRGNE_LEARNER_GRPC_TLS_KEY", requires = "grpc_tls_cert")]
    grpc_tls_key: Option<PathBuf>,
    /// Mutual TLS: remote actors must present a certificate signed by this CA (PEM).
    #[arg(
        long,
        env = "FAIRGNE_LEARNER_GRPC_TLS_CLIENT_CA",
        requires = "grpc_tls_cert"
    )]
    grpc_tls_client_ca: Option<PathBuf>,
    /// A file holding the bearer token remote actors must present.
    #[arg(long, env = "FAIRGNE_LEARNER_GRPC_AUTH_TOKEN_FILE")]
    grpc_auth_token_file: Option<PathBuf>,
    #[command(flatten)]
    grpc_limits: GrpcLimitArgs,
    /// Allow `--grpc-addr` on a non-loopback address without TLS (anyone who reaches it
    /// can send transitions and read the weights).
    #[arg(long)]
    insecure: bool,
    /// Log format on stderr (RUST_LOG sets levels).
    #[arg(long, value_enum, default_value = "text")]
    log_format: LogFormat,
}

/// The gRPC stream's connection limits (`fairgne_proto::listener`, the coordinator's
/// `--max-connections` and friends under the same defaults).
#[derive(Debug, clap::Args)]
struct GrpcLimitArgs {
    /// Most open connections to the gRPC stream; at the limit a new one evicts the oldest
    /// still in its handshake, or is closed.
    #[arg(long, default_value_t = ConnLimits::DEFAULT.max_connections,
          value_parser = clap::value_parser!(u32).range(1..=1_000_000).map(|v| v as usize))]
    grpc_max_connections: usize,
    /// Most open connections from one peer address (same eviction rule).
    #[arg(long, default_value_t = ConnLimits::DEFAULT.max_per_peer,
          value_parser = clap::value_parser!(u32).range(1..=1_000_000).map(|v| v as usize))]
    grpc_max_connections_per_peer: usize,
    /// Seconds a new connection has to send its first 24 bytes (HTTP/2 preface or TLS
    /// ClientHello).
    #[arg(long, default_value_t = ConnLimits::DEFAULT.handshake.as_secs(),
          value_parser = clap::value_parser!(u64).range(1..=600))]
    grpc_handshake_timeout_s: u64,
    /// Seconds a connection may read nothing (not even a ping reply) before it is closed.
    #[arg(long, default_value_t = ConnLimits::DEFAULT.idle.as_secs(),
          value_parser = clap::value_parser!(u64).range(2..=86_400))]
    grpc_idle_timeout_s: u64,
    /// HTTP/2 ping and TCP keepalive interval in seconds, below --grpc-idle-timeout-s.
    #[arg(long, default_value_t = ConnLimits::DEFAULT.tcp_keepalive.as_secs(),
          value_parser = clap::value_parser!(u64).range(1..=86_400))]
    grpc_keepalive_s: u64,
    /// Most concurrent HTTP/2 streams per connection (an actor uses two).
    #[arg(long, default_value_t = grpc::MAX_STREAMS_PER_CONNECTION,
          value_parser = clap::value_parser!(u32).range(2..=10_000))]
    grpc_max_streams: u32,
}

impl GrpcLimitArgs {
    fn limits(&self) -> anyhow::Result<grpc::ServerLimits> {
        if self.grpc_max_connections_per_peer > self.grpc_max_connections {
            bail!(
                "--grpc-max-connections-per-peer must be in [1, --grpc-max-connections = {}], got {}",
                self.grpc_max_connections,
                self.grpc_max_connections_per_peer
            );
        }
        if self.grpc_keepalive_s >= self.grpc_idle_timeout_s {
            bail!(
                "--grpc-keepalive-s must be in [1, --grpc-idle-timeout-s = {}), got {}: a quiet \
                 policy watcher answers pings, and pings must come before the idle timeout",
                self.grpc_idle_timeout_s,
                self.grpc_keepalive_s
            );
        }
        Ok(grpc::ServerLimits {
            conn: ConnLimits {
                max_connections: self.grpc_max_connections,
                max_per_peer: self.grpc_max_connections_per_peer,
                handshake: Duration::from_secs(self.grpc_handshake_timeout_s),
                idle: Duration::from_secs(self.grpc_idle_timeout_s),
                tcp_keepalive: Duration::from_secs(self.grpc_keepalive_s),
            },
            max_streams: self.grpc_max_streams,
        })
    }
}

/// `--config NAME|FILE`, resolved as `fairgne train --config` resolves it.
fn load_config(spec: &str) -> anyhow::Result<TrainConfig> {
    let request = fairgne_config::recipe::Request {
        config: Some(spec.to_string()),
        ..Default::default()
    };
    Ok(request.resolve(std::path::Path::new("."))?.config)
}

/// The config a fresh run starts with (`--config`, with `--t-max`/`--seed`), or on
/// `--resume` none (the run folder's is used) unless `--t-max` lengthens it.
fn resolve_config(cli: &Cli) -> anyhow::Result<Option<TrainConfig>> {
    let mut config = match &cli.config {
        Some(spec) => Some(load_config(spec)?),
        None if cli.resume => None,
        None => bail!("a fresh run needs --config FILE|NAME"),
    };
    if cli.resume && cli.seed.is_some() {
        bail!("--seed cannot change on --resume");
    }
    if cli.t_max.is_some() && config.is_none() {
        config = Some(fairgne_learner::run::read_run_config(&cli.run_dir)?);
    }
    if let Some(c) = config.as_mut() {
        if let Some(t) = cli.t_max {
            c.run.t_max = t;
        }
        if let Some(s) = cli.seed {
            c.run.seed = s;
        }
        c.validate().context("config")?;
    }
    Ok(config)
}

/// The intake's bounds, each in its range.
fn check_intake_limits(cli: &Cli) -> anyhow::Result<()> {
    Range::Ints(1, 3_600_000).require("--episode-timeout-ms", cli.episode_timeout_ms)?;
    Range::Ints(1, 100_000).require("--max-queue", cli.max_queue)?;
    Range::Ints(1, 65_536).require("--max-open-per-actor", cli.max_open_per_actor)?;
    Range::Ints(1, 1_000_000).require("--max-open-episodes", cli.max_open_episodes)?;
    Ok(())
}

fn options(cli: Cli) -> anyhow::Result<service::Options> {
    let config = resolve_config(&cli)?;
    check_intake_limits(&cli)?;
    let shm = ShmConfig {
        prefix: cli.shm_prefix,
        max_actors: cli.max_actors,
        buffer_size: cli.shm_buffer,
        ..ShmConfig::default()
    };
    shm.validate().context("transport settings")?;
    let coordinator = cli.coordinator.endpoint();
    if let Some(addr) = cli.grpc_addr {
        let tls = cli.grpc_tls_cert.is_some();
        fairgne_proto::auth::check_plaintext(
            addr,
            tls,
            cli.insecure,
            "--grpc-tls-cert, --grpc-tls-key",
            "--insecure",
        )
        .map_err(|e| anyhow::anyhow!("--grpc-addr {e}"))?;
    }
    if cli.grpc_addr.is_none()
        && (cli.grpc_addr_file.is_some()
            || cli.grpc_tls_cert.is_some()
            || cli.grpc_auth_token_file.is_some())
    {
        bail!("--grpc-addr-file, --grpc-tls-* and --grpc-auth-token-file need --grpc-addr");
    }
    cli.coordinator_tls.apply().map_err(anyhow::Error::msg)?;
    let grpc_security = grpc_security(
        cli.grpc_tls_cert.as_deref(),
        cli.grpc_tls_key.as_deref(),
        cli.grpc_tls_client_ca.as_deref(),
        cli.grpc_auth_token_file.as_deref(),
    )?;
    let grpc_limits = cli.grpc_limits.limits()?;
    Ok(service::Options {
        config,
        run_dir: cli.run_dir,
        resume: cli.resume,
        coordinator,
        shm,
        lockstep: cli.lockstep,
        metrics_addr: cli.metrics_addr,
        metrics_addr_file: cli.metrics_addr_file,
        episode_timeout: Duration::from_millis(cli.episode_timeout_ms),
        max_queue: cli.max_queue,
        max_open: (cli.max_open_per_actor, cli.max_open_episodes),
        episode_log: cli.episode_log,
        grpc_addr: cli.grpc_addr,
        grpc_addr_file: cli.grpc_addr_file,
        grpc_security,
        grpc_limits,
    })
}

fn read_file(p: &std::path::Path, what: &str) -> anyhow::Result<Vec<u8>> {
    fairgne_proto::auth::read_pem(p, what).map_err(anyhow::Error::msg)
}

/// The gRPC stream's TLS and token, read from the files the flags name.
fn grpc_security(
    cert: Option<&std::path::Path>,
    key: Option<&std::path::Path>,
    client_ca: Option<&std::path::Path>,
    token_file: Option<&std::path::Path>,
) -> anyhow::Result<ServerSecurity> {
    let tls = match (cert, key) {
        (Some(c), Some(k)) => Some(ServerTls {
            cert_pem: read_file(c, "--grpc-tls-cert")?,
            key_pem: read_file(k, "--grpc-tls-key")?,
            client_ca_pem: client_ca
                .map(|p| read_file(p, "--grpc-tls-client-ca"))
                .transpose()?,
        }),
        _ => None,
    };
    let token = token_file
        .map(|p| fairgne_proto::auth::read_token(p, "--grpc-auth-token-file"))
        .transpose()
        .map_err(anyhow::Error::msg)?;
    Ok(ServerSecurity { tls, token })
}

fn main() -> ExitCode {
    // First thing (see fairgne_transport::shm): a second signal exits without the checkpoint.
    let stop = Shutdown::new();
    if let Err(e) = shm::install_shutdown(&stop, SecondSignal::ExitNow) {
        eprintln!("fairgne-learner: error: {e}");
        return ExitCode::FAILURE;
    }
    let cmd = fairgne_proto::client::CoordinatorArgs::with_env(
        Cli::command(),
        "FAIRGNE_LEARNER_COORDINATOR",
        "FAIRGNE_LEARNER_COORDINATOR_ADDR_FILE",
    );
    let cli = match Cli::from_arg_matches(&cmd.get_matches()) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    fairgne_service::log::init(cli.log_format);
    let result = options(cli).and_then(|opts| service::run(opts, stop));
    match result {
        Ok(_) => ExitCode::SUCCESS,
        Err(err) => {
            tracing::error!(error = %format!("{err:#}"), "learner failed");
            eprintln!("fairgne-learner: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
