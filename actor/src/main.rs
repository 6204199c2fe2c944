//! `fairgne-actor`: hospital rollouts with the learner's newest weights, every step streamed
//! to the learner over iceoryx2, every episode's constraint summary reported to the dual
//! coordinator.
//!
//! Threads: the rollout (it owns the iceoryx2 ports, which are not `Send`), the dead-node
//! cleanup, and a small tokio runtime for signals, the `WatchLambda` stream and the
//! reporter. A SIGINT/SIGTERM stops the rollout (also out of a send blocked on a full
//! buffer), then the reporter gets `--flush-timeout-ms` to deliver what is queued.

mod config;
mod coordinator;
mod link;
mod rollout;

use fairgne_core::range::Range;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context as _, bail};
use clap::{CommandFactory as _, FromArgMatches as _, Parser};
use fairgne_core::shutdown::{SecondSignal, Shutdown};
use fairgne_service::log::LogFormat;
use fairgne_transport::shm::{self, ShmConfig};

use crate::config::ActorConfig;
use crate::coordinator::{Endpoint, ReportOptions, ReportQueue};
use crate::link::Transport;
use crate::rollout::{RolloutOptions, Stats};
use fairgne_transport::grpc::{ClientTls, Remote};

#[derive(Debug, Parser)]
#[command(name = "fairgne-actor", version, about)]
struct Args {
    /// This actor's id (its iceoryx2 node is `fairgne-actor-ID`, its coordinator id
    /// `actor-ID`).
    #[arg(long, env = "FAIRGNE_ACTOR_ID")]
    actor_id: u32,
    /// The run's training config (TOML); the actor reads `[scenario]`, `run.seed` and
    /// `dual.gamma`.
    #[arg(long, env = "FAIRGNE_ACTOR_CONFIG")]
    config: Option<PathBuf>,
    /// A scenario file (bare, or with a `[scenario]` table) replacing the config's.
    #[arg(long, env = "FAIRGNE_ACTOR_SCENARIO")]
    scenario: Option<PathBuf>,
    /// Seed of the acting streams [default: the config's run.seed, else 1].
    #[arg(long, env = "FAIRGNE_ACTOR_SEED")]
    seed: Option<u64>,
    /// Environments stepped by this process, round-robin.
    #[arg(long, default_value_t = 1, env = "FAIRGNE_ACTOR_ENVS")]
    envs: u32,
    #[command(flatten)]
    coordinator: fairgne_proto::client::CoordinatorArgs,
    /// A file holding the coordinator's bearer token (for `ReportEpisodes`).
    #[arg(long, env = "FAIRGNE_ACTOR_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
    /// How transitions reach the learner: `shm` (iceoryx2 shared memory, on the learner's
    /// host) or `grpc` (the learner's `--grpc-addr`, from any host; needs `--learner`).
    #[arg(
        long,
        value_enum,
        default_value = "shm",
        env = "FAIRGNE_ACTOR_TRANSPORT"
    )]
    transport: TransportKind,
    /// The learner's gRPC address (`host:port`, `http://…`, `https://…`) for
    /// `--transport grpc`. The bearer token of `--auth-token-file` goes with it too.
    #[arg(long, env = "FAIRGNE_ACTOR_LEARNER")]
    learner: Option<String>,
    #[command(flatten)]
    coordinator_tls: fairgne_proto::auth::CoordinatorTlsArgs,
    /// TLS to the learner: the CA certificate (PEM) that signed its certificate.
    #[arg(long, env = "FAIRGNE_ACTOR_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Mutual TLS: this actor's certificate and key (PEM), both or neither.
    #[arg(long, env = "FAIRGNE_ACTOR_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    #[arg(long, env = "FAIRGNE_ACTOR_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// The name the learner's certificate must carry [default: the address's host].
    #[arg(long)]
    tls_domain: Option<String>,
    /// iceoryx2 service-name prefix shared by the run's actors and learner.
    #[arg(
        long,
        alias = "service-prefix",
        default_value = "fairgne",
        env = "FAIRGNE_SHM_PREFIX"
    )]
    shm_prefix: String,
    /// Actors the run's services are sized for (must match the learner's).
    #[arg(long, default_value_t = ShmConfig::default().max_actors, env = "FAIRGNE_SHM_MAX_ACTORS")]
    max_actors: usize,
    /// Samples (rounds of this actor's environments) buffered towards the learner before
    /// this actor blocks (must match the learner's; 1..=65536). A smaller buffer means less
    /// stale episodes reach the learner.
    #[arg(long, default_value_t = ShmConfig::default().buffer_size, env = "FAIRGNE_SHM_BUFFER")]
    shm_buffer: usize,
    /// After each episode, wait for weights newer than the ones it was played with (one
    /// actor, one environment: a seeded run then matches the in-process one). The learner
    /// reports lockstep episodes itself, so the actor does not.
    #[arg(long)]
    lockstep: bool,
    /// Stop after this many finished episodes.
    #[arg(long)]
    max_episodes: Option<u64>,
    /// The first episode id [default: microseconds since the Unix epoch at start, so a
    /// restarted actor never reuses an id: ids count up by one per episode, and an actor
    /// finishes far fewer than one episode per microsecond].
    #[arg(long)]
    episode_id_base: Option<u64>,
    /// Most summaries per `ReportEpisodes` call.
    #[arg(long, default_value_t = 64)]
    report_batch: usize,
    /// Most summaries held while the coordinator is away (the oldest are dropped beyond).
    #[arg(long, default_value_t = 100_000)]
    report_buffer: usize,
    /// On shutdown, how long queued summaries may still be delivered.
    #[arg(long, default_value_t = 5000)]
    flush_timeout_ms: u64,
    /// Seconds between status log lines (0: none).
    #[arg(long, default_value_t = 10)]
    status_every_s: u64,
    /// Log format on stderr.
    #[arg(long, value_enum, default_value = "text", env = "FAIRGNE_LOG_FORMAT")]
    log_format: LogFormat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TransportKind {
    Shm,
    Grpc,
}

fn check_args(a: &Args) -> anyhow::Result<()> {
    match (a.transport, &a.learner) {
        (TransportKind::Grpc, None) => bail!("--transport grpc needs --learner URL"),
        (TransportKind::Shm, Some(_)) => {
            bail!("--learner is the gRPC transport's address: pass --transport grpc too")
        }
        _ => {}
    }
    if a.tls_ca.is_none() && (a.tls_cert.is_some() || a.tls_domain.is_some()) {
        bail!("--tls-cert / --tls-domain need --tls-ca (the CA of the learner's certificate)");
    }
    Range::Ints(1, 64).require("--envs", a.envs)?;
    if a.lockstep && a.envs != 1 {
        bail!("--lockstep needs --envs 1, got {}", a.envs);
    }
    Range::Ints(1, 1024).require("--report-batch", a.report_batch)?;
    Range::AtLeast(1).require("--report-buffer", a.report_buffer)?;
    if let Some(n) = a.max_episodes {
        Range::AtLeast(1).require("--max-episodes", n)?;
    }
    if let Some(base) = a.episode_id_base {
        // Room for 2^62 episodes below the coordinator's largest id.
        let max_base = fairgne_core::dual::MAX_EPISODE_ID / 2;
        Range::Ints(0, max_base).require("--episode-id-base", base)?;
    }
    Ok(())
}

/// Where to report and with what: the coordinator (if any) and its bearer token.
fn coordinator_of(args: &Args) -> anyhow::Result<(Option<Endpoint>, Option<String>)> {
    let endpoint = args.coordinator.endpoint();
    let token = args
        .auth_token_file
        .as_deref()
        .map(|p| fairgne_proto::auth::read_token(p, "--auth-token-file"))
        .transpose()
        .map_err(anyhow::Error::msg)?;
    if endpoint.is_none() {
        tracing::warn!("no coordinator given: λ version 0, no episode reports");
    }
    Ok((endpoint, token))
}

fn read_file(p: &std::path::Path, what: &str) -> anyhow::Result<Vec<u8>> {
    fairgne_proto::auth::read_pem(p, what).map_err(anyhow::Error::msg)
}

/// The learner's gRPC stream as the flags give it.
fn remote(args: &Args, url: &str, token: Option<&str>) -> anyhow::Result<Remote> {
    let tls = match &args.tls_ca {
        Some(ca) => Some(ClientTls {
            ca_pem: read_file(ca, "--tls-ca")?,
            identity: match (&args.tls_cert, &args.tls_key) {
                (Some(c), Some(k)) => {
                    Some((read_file(c, "--tls-cert")?, read_file(k, "--tls-key")?))
                }
                _ => None,
            },
            domain: args.tls_domain.clone(),
        }),
        None => None,
    };
    Remote::new(url, tls, token).context("--learner")
}

/// The rollout's settings from the flags and the run's config.
fn rollout_options(
    args: &Args,
    wait_for_lambda: bool,
    token: Option<&str>,
) -> anyhow::Result<RolloutOptions> {
    let cfg = ActorConfig::load(args.config.as_deref(), args.scenario.as_deref())?;
    let shm = ShmConfig {
        prefix: args.shm_prefix.clone(),
        max_actors: args.max_actors,
        buffer_size: args.shm_buffer,
        ..ShmConfig::default()
    };
    shm.validate().context("transport settings")?;
    let episode_id_base = args.episode_id_base.unwrap_or_else(|| {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .unwrap_or(0)
    });
    Ok(RolloutOptions {
        actor_id: args.actor_id,
        envs: args.envs,
        seed: args.seed.unwrap_or(cfg.seed),
        scenario: cfg.scenario,
        shm,
        transport: match (&args.transport, &args.learner) {
            (TransportKind::Grpc, Some(url)) => {
                Transport::Grpc(Box::new(remote(args, url, token)?))
            }
            _ => Transport::Shm,
        },
        lockstep: args.lockstep,
        max_episodes: args.max_episodes,
        episode_id_base,
        incarnation: fairgne_proto::client::new_incarnation(),
        gamma: cfg.gamma,
        wait_for_lambda,
        // The learner reports lockstep episodes itself.
        report: wait_for_lambda && !args.lockstep,
    })
}

/// A status line every `every` until `stop`.
async fn status_lines(every: Duration, stats: Arc<Stats>, queue: Arc<ReportQueue>, stop: Shutdown) {
    let mut last = (std::time::Instant::now(), 0u64);
    loop {
        tokio::select! {
            () = tokio::time::sleep(every) => {}
            () = stop.requested() => return,
        }
        let steps = stats.steps.load(Ordering::Relaxed);
        let dt = last.0.elapsed().as_secs_f64().max(1e-9);
        let (delivered, dropped, refused) = queue.counts();
        tracing::info!(
            steps,
            steps_per_s = ((steps - last.1) as f64 / dt).round(),
            episodes = stats.episodes.load(Ordering::Relaxed),
            policy_version = stats.policy_version.load(Ordering::Relaxed),
            abandoned = stats.abandoned.load(Ordering::Relaxed),
            undelivered = stats.undelivered.load(Ordering::Relaxed),
            reports_queued = queue.len(),
            reports_delivered = delivered,
            reports_dropped = dropped,
            reports_refused = refused,
            reports_renewed = queue.renewed(),
            "status"
        );
        last = (std::time::Instant::now(), steps);
    }
}

/// Waits for the rollout thread without holding a runtime worker.
async fn join_rollout(rollout: std::thread::JoinHandle<anyhow::Result<()>>) -> anyhow::Result<()> {
    let (done_tx, done_rx) = tokio::sync::oneshot::channel();
    std::thread::spawn(move || {
        let _ = done_tx.send(rollout.join());
    });
    match done_rx.await {
        Ok(Ok(r)) => r,
        Ok(Err(_)) => Err(anyhow::anyhow!("the rollout thread panicked")),
        Err(_) => Err(anyhow::anyhow!("lost the rollout thread")),
    }
}

fn run(args: Args, stop: Shutdown) -> anyhow::Result<()> {
    check_args(&args)?;
    args.coordinator_tls.apply().map_err(anyhow::Error::msg)?;
    let (endpoint, token) = coordinator_of(&args)?;
    let opts = rollout_options(&args, endpoint.is_some(), token.as_deref())?;
    let (seed, episode_id_base, report) = (opts.seed, opts.episode_id_base, opts.report);
    let incarnation = opts.incarnation;
    tracing::info!(
        actor_id = args.actor_id, envs = args.envs, seed, prefix = %opts.shm.prefix,
        lockstep = args.lockstep, episode_id_base, incarnation, "fairgne-actor starting"
    );
    let stats = Arc::new(Stats::default());
    let queue = Arc::new(ReportQueue::new(args.report_buffer));
    let (lambda_tx, lambda_rx) = tokio::sync::watch::channel(None);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    // A remote actor (gRPC) has no iceoryx2 node and shares no host with others to clean.
    let _cleaner = matches!(opts.transport, Transport::Shm)
        .then(|| {
            shm::spawn_cleaner(opts.shm.cleanup_interval(), stop.clone(), |dead| {
                tracing::info!(nodes = ?dead.names, cleaned = dead.cleaned, failed = dead.failed, "dead iceoryx2 nodes cleaned up");
            })
        })
        .transpose()
        .context("starting the cleanup thread")?;
    let rollout = spawn_rollout(opts, &stop, lambda_rx, &queue, &stats)?;
    // The rollout thread is per-process seeded; the network tasks' jitter need not be.
    let jitter_seed = seed ^ (u64::from(args.actor_id) << 32) ^ episode_id_base;
    rt.block_on(async {
        if let Some(ep) = endpoint.clone() {
            tokio::spawn(coordinator::watch_lambda(
                ep,
                lambda_tx,
                stop.clone(),
                jitter_seed,
            ));
        }
        let reporter = endpoint.filter(|_| report).map(|ep| {
            let opts = ReportOptions {
                batch: args.report_batch,
                flush_timeout: Duration::from_millis(args.flush_timeout_ms),
                token,
                incarnation,
            };
            spawn_reporter(ep, &queue, opts, &stop, jitter_seed.wrapping_add(1))
        });
        if args.status_every_s > 0 {
            let every = Duration::from_secs(args.status_every_s);
            tokio::spawn(status_lines(
                every,
                stats.clone(),
                queue.clone(),
                stop.clone(),
            ));
        }
        let rollout_result = join_rollout(rollout).await;
        // Whatever ended the rollout ends the rest; the reporter flushes first.
        stop.request();
        let report_result = match reporter {
            Some(h) => h
                .await
                .unwrap_or_else(|e| Err(anyhow::anyhow!("reporter task: {e}"))),
            None => Ok(()),
        };
        log_stopped(&stats, &queue);
        rollout_result.and(report_result)
    })
}

/// The task reporting finished episodes to the coordinator; a refused credential ends the
/// actor (its episodes could never count).
fn spawn_reporter(
    ep: Endpoint,
    queue: &Arc<ReportQueue>,
    opts: ReportOptions,
    stop: &Shutdown,
    jitter_seed: u64,
) -> tokio::task::JoinHandle<anyhow::Result<()>> {
    let reporting = coordinator::report(ep, queue.clone(), opts, stop.clone(), jitter_seed);
    let stop = stop.clone();
    tokio::spawn(async move {
        let r = reporting.await;
        if r.is_err() {
            stop.request();
        }
        r
    })
}

/// The actor's rollout thread, on the episodes' seed.
fn spawn_rollout(
    opts: RolloutOptions,
    stop: &Shutdown,
    lambda: tokio::sync::watch::Receiver<Option<coordinator::LambdaState>>,
    queue: &Arc<ReportQueue>,
    stats: &Arc<Stats>,
) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<()>>> {
    let (stop, queue, stats) = (stop.clone(), queue.clone(), stats.clone());
    std::thread::Builder::new()
        .name("rollout".into())
        .spawn(move || rollout::run(opts, stop, lambda, queue, stats))
        .context("starting the rollout thread")
}

fn log_stopped(stats: &Stats, queue: &ReportQueue) {
    let (delivered, dropped, refused) = queue.counts();
    tracing::info!(
        steps = stats.steps.load(Ordering::Relaxed),
        episodes = stats.episodes.load(Ordering::Relaxed),
        reports_delivered = delivered,
        reports_dropped = dropped,
        reports_refused = refused,
        reports_renewed = queue.renewed(),
        reports_undelivered = queue.len(),
        "fairgne-actor stopped"
    );
}

fn main() -> ExitCode {
    // First thing: a second signal skips the report flush and exits at once.
    let stop = Shutdown::new();
    if let Err(e) = shm::install_shutdown(&stop, SecondSignal::ExitNow) {
        eprintln!("fairgne-actor: {e}");
        return ExitCode::FAILURE;
    }
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cmd = fairgne_proto::client::CoordinatorArgs::with_env(
        Args::command(),
        "FAIRGNE_ACTOR_COORDINATOR",
        "FAIRGNE_ACTOR_COORDINATOR_ADDR_FILE",
    );
    let args = match Args::from_arg_matches(&cmd.get_matches()) {
        Ok(a) => a,
        Err(e) => e.exit(),
    };
    fairgne_service::log::init(args.log_format);
    match run(args, stop) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "fairgne-actor failed");
            eprintln!("fairgne-actor: {e:#}");
            ExitCode::FAILURE
        }
    }
}
