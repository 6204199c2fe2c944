//! `fairgne train` without `--in-process`: the whole distributed system on this machine.
//!
//! Starts the dual coordinator (port 0, its address in `RUN/coordinator.addr`, its state in
//! `RUN/coordinator/`), the learner and N actors as child processes found next to this
//! executable, all on a fresh iceoryx2 service prefix; prints one progress line from the
//! learner's metrics endpoint; forwards SIGINT/SIGTERM to every child and waits for them.
//! A child that dies unexpectedly is restarted (the learner with `--resume`, the
//! coordinator from its state, an actor as a new incarnation) up to `--max-restarts`
//! times; after that the launcher stops the rest and exits non-zero naming it.

use fairgne_core::range::Range;
use std::fs::File;
use std::io::{IsTerminal as _, Read as _, Write as _};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use fairgne_config::TrainConfig;
use fairgne_core::shutdown::{SecondSignal, Shutdown, signal_name};
use fairgne_learner::run::{CHECKPOINT, METRICS};

mod progress;
mod system;

use progress::*;
use system::*;
pub(crate) use system::{die_with_parent, send_signal};

pub const COORDINATOR_BIN: &str = "fairgne-dual-coordinator";
pub const LEARNER_BIN: &str = "fairgne-learner";
pub const ACTOR_BIN: &str = "fairgne-actor";

/// The launcher's own flags (the rest of `fairgne train` resolves the config and folder).
#[derive(Debug, Clone, clap::Args)]
pub struct LaunchArgs {
    /// Actor processes (distributed mode) [default: 2; 1 with --lockstep].
    #[arg(long)]
    pub actors: Option<usize>,
    /// Also this many actors over the learner's gRPC stream (loopback, plaintext), as
    /// actors on other hosts would connect: both transports in one run.
    #[arg(long, default_value_t = 0)]
    pub remote_actors: usize,
    /// Environments per actor, stepped round by round; each round's transitions go to the
    /// learner as one shared-memory sample.
    #[arg(long, default_value_t = 1)]
    pub envs_per_actor: u32,
    /// One actor that waits for new weights after every episode: a seeded run then gives
    /// the same metrics as --in-process with the same seed.
    #[arg(long)]
    pub lockstep: bool,
    /// Restarts allowed per service before the run is given up.
    #[arg(long, default_value_t = 3)]
    pub max_restarts: u32,
    /// Where the service binaries are (default: next to this executable).
    #[arg(long, env = "FAIRGNE_BIN_DIR")]
    pub bin_dir: Option<PathBuf>,
    /// Serve the coordinator and the learner's gRPC stream on HOST (default: this host's
    /// name), an address other hosts reach, with mutual TLS and a bearer token made afresh in
    /// RUN/tls/; the learner's address goes to RUN/remote.json for the actors started
    /// elsewhere (`fairgne train --slurm` runs this on its first node).
    #[arg(long, value_name = "HOST", num_args = 0..=1, default_missing_value = "")]
    pub serve_remote: Option<String>,
    /// Started as a Slurm job step: Slurm signals every process of the step itself, so the
    /// launcher forwards no SIGINT/SIGTERM (it would be each service's second) and waits.
    #[arg(long, hide = true)]
    pub slurm_step: bool,
}

impl LaunchArgs {
    /// Actor processes: `--actors`, or 2 (1 with `--lockstep`).
    pub fn actors(&self) -> usize {
        self.actors.unwrap_or(if self.lockstep { 1 } else { 2 })
    }

    /// The first flag given that only the services read (refused with `--in-process`).
    pub fn services_flag(&self) -> Option<&'static str> {
        let given = [
            (self.actors.is_some(), "--actors"),
            (self.remote_actors != 0, "--remote-actors"),
            (self.envs_per_actor != 1, "--envs-per-actor"),
            (self.lockstep, "--lockstep"),
            (self.max_restarts != 3, "--max-restarts"),
            (self.serve_remote.is_some(), "--serve-remote"),
        ];
        given.into_iter().find(|(g, _)| *g).map(|(_, f)| f)
    }
}

/// The launcher's view of one run.
pub struct Launch {
    pub cfg: TrainConfig,
    pub dir: PathBuf,
    pub resume: bool,
    pub quiet: bool,
    pub args: LaunchArgs,
}

fn bin_dir(args: &LaunchArgs) -> anyhow::Result<PathBuf> {
    if let Some(d) = &args.bin_dir {
        return Ok(d.clone());
    }
    let exe = std::env::current_exe().context("locating the fairgne executable")?;
    Ok(exe
        .parent()
        .context("the fairgne executable has no folder")?
        .to_path_buf())
}

fn find_bin(dir: &Path, name: &str) -> anyhow::Result<PathBuf> {
    let p = dir.join(name);
    if !p.is_file() {
        bail!(
            "{} not found next to fairgne (looked in {}); build the workspace's binaries \
             (`cargo build --release --workspace --bins`) or set FAIRGNE_BIN_DIR",
            name,
            dir.display()
        );
    }
    Ok(p)
}

/// A fresh iceoryx2 service prefix: runs (and tests) on one host never share services.
fn fresh_prefix() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!(
        "fairgne-{}-{:x}",
        std::process::id(),
        nanos & 0xffff_ffff_ffff
    )
}

/// Where a launcher with `--serve-remote` serves: the host's name (in the certificate) and
/// the address it binds.
#[derive(Debug, Clone)]
pub struct Serve {
    pub host: String,
    pub ip: std::net::IpAddr,
}

impl Serve {
    /// `host` (empty: this host's name) and the address it resolves to, an address other
    /// than loopback where it has one.
    pub fn resolve(host: &str) -> anyhow::Result<Self> {
        use std::net::ToSocketAddrs as _;
        let host = if host.is_empty() {
            let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
                .context("reading this host's name")?;
            name.trim().to_string()
        } else {
            host.to_string()
        };
        let addrs: Vec<std::net::IpAddr> = (host.as_str(), 0)
            .to_socket_addrs()
            .with_context(|| format!("--serve-remote: resolving {host:?}"))?
            .map(|a| a.ip())
            .collect();
        let ip = addrs
            .iter()
            .find(|ip| ip.is_ipv4() && !ip.is_loopback())
            .or_else(|| addrs.first())
            .copied()
            .with_context(|| format!("--serve-remote: {host:?} has no address"))?;
        Ok(Self { host, ip })
    }
}

/// What actors on other hosts read from the run folder (`--serve-remote`): the Slurm job
/// that wrote it (so a resumed run's actors never dial the last job's learner) and the
/// learner's gRPC address.
pub const REMOTE_FILE: &str = "remote.json";

#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct RemoteFile {
    pub job: Option<String>,
    pub learner: String,
}

/// The file the coordinator continues the multiplier from on `--resume`: the checkpoint's
/// dual state (λ, version, pending episodes), so a folder made `--in-process` keeps its λ
/// and versions go on from the checkpoint's (the coordinator keeps its own state instead
/// when that is as new).
fn write_resume_dual(dir: &Path) -> anyhow::Result<PathBuf> {
    let ckpt = dir.join(CHECKPOINT);
    let bytes = std::fs::read(&ckpt).with_context(|| format!("reading {}", ckpt.display()))?;
    let dual = fairgne_learner::checkpoint::read_dual_state(&bytes)
        .with_context(|| format!("reading the multiplier from {}", ckpt.display()))?;
    let path = dir.join("coordinator-resume.json");
    let json = serde_json::to_string_pretty(&dual).context("serialising the dual state")?;
    std::fs::write(&path, json).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// The service binaries this launcher starts.
struct Binaries {
    coordinator: PathBuf,
    learner: PathBuf,
    actor: PathBuf,
}

impl Binaries {
    fn find(args: &LaunchArgs) -> anyhow::Result<Self> {
        let bins = bin_dir(args)?;
        Ok(Self {
            coordinator: find_bin(&bins, COORDINATOR_BIN)?,
            learner: find_bin(&bins, LEARNER_BIN)?,
            actor: find_bin(&bins, ACTOR_BIN)?,
        })
    }
}

fn check_args(args: &LaunchArgs) -> anyhow::Result<()> {
    Range::Ints(1, 1024).require("--actors", args.actors())?;
    Range::Ints(0, 1024).require("--remote-actors", args.remote_actors)?;
    if args.lockstep && args.serve_remote.is_some() {
        bail!("--lockstep runs exactly one actor: no --serve-remote");
    }
    if args.lockstep && args.remote_actors > 0 {
        bail!("--lockstep runs exactly one actor: no --remote-actors");
    }
    if args.lockstep && args.actors() != 1 {
        bail!(
            "--lockstep runs exactly one actor (got --actors {})",
            args.actors()
        );
    }
    Range::Ints(1, 64).require("--envs-per-actor", args.envs_per_actor)?;
    if args.lockstep && args.envs_per_actor != 1 {
        bail!(
            "--lockstep needs --envs-per-actor 1, got {}",
            args.envs_per_actor
        );
    }
    Ok(())
}

/// Checks the folder against `--resume`, then writes what the services read: the resolved
/// `config.toml`, `coordinator.toml` (with the checkpoint's multiplier on resume), `logs/`.
/// Returns the folder's absolute path (children get it on their command lines).
fn prepare_run_dir(l: &Launch, serve: Option<&Serve>) -> anyhow::Result<PathBuf> {
    let dir = &l.dir;
    fairgne_learner::run::check_run_dir(dir, l.resume)?;
    std::fs::create_dir_all(dir.join("logs"))
        .with_context(|| format!("creating {}", dir.display()))?;
    let dir = std::fs::canonicalize(dir).with_context(|| format!("resolving {}", dir.display()))?;
    fairgne_learner::run::write_run_config(&dir, &l.cfg).context("writing config.toml")?;
    let tls = crate::certs::RunTls::of(&dir);
    let listen = serve.map_or("127.0.0.1:0".to_string(), |s| {
        SocketAddr::new(s.ip, 0).to_string()
    });
    let coord_toml = toml::to_string(&CoordinatorFile {
        listen: &listen,
        state_dir: &dir.join("coordinator"),
        tls: serve.map(|_| CoordinatorTls {
            tls_cert: &tls.server_cert,
            tls_key: &tls.server_key,
            tls_client_ca: &tls.ca,
            auth_token_file: &tls.token,
        }),
        kkt_epsilon: l.cfg.run.kkt_epsilon,
        resume_dual: l.resume.then(|| write_resume_dual(&dir)).transpose()?,
        dual: &l.cfg.dual,
    })
    .context("coordinator config")?;
    std::fs::write(dir.join("coordinator.toml"), coord_toml).context("writing coordinator.toml")?;
    for stale in ["coordinator.addr", "learner.metrics-addr", REMOTE_FILE] {
        let _ = std::fs::remove_file(dir.join(stale));
    }
    Ok(dir)
}

/// Starts the coordinator, then the learner, then the actors, each once the one before is
/// up; returns the learner's metrics address. On failure the started ones are stopped.
fn start_services(sys: &mut System, bins: &Binaries, resume: bool) -> anyhow::Result<SocketAddr> {
    let dir = sys.dir.clone();
    let started = (|| -> anyhow::Result<SocketAddr> {
        let c = sys.start(Role::Coordinator, &bins.coordinator, false)?;
        let addr = wait_for_file(
            &dir.join("coordinator.addr"),
            Duration::from_secs(30),
            &mut sys.services[c],
        )?;
        tracing::info!(%addr, "coordinator up");
        let li = sys.start(Role::Learner, &bins.learner, resume)?;
        let maddr = wait_for_file(
            &dir.join("learner.metrics-addr"),
            Duration::from_secs(60),
            &mut sys.services[li],
        )?;
        let maddr: SocketAddr = maddr.parse().context("the learner's metrics address")?;
        for i in 0..sys.n_actors + sys.remote_actors {
            sys.start(Role::Actor(i), &bins.actor, false)?;
        }
        Ok(maddr)
    })();
    if started.is_err() {
        sys.stop_all(libc::SIGTERM, Duration::from_secs(5), None);
    }
    started
}

/// How supervision ended.
enum Ending {
    /// The learner reached t_max.
    Finished,
    /// A service died more often than allowed.
    Failed(String),
    /// SIGINT/SIGTERM (the number).
    Signalled(i32),
}

/// Restarts what died, shows progress, and returns once the run ends one way or another.
fn supervise(
    sys: &mut System,
    l: &Launch,
    stop: &Shutdown,
    maddr: SocketAddr,
) -> anyhow::Result<Ending> {
    let metrics_path = sys.dir.join(METRICS);
    let mut progress = ProgressLine::new(l.quiet);
    loop {
        if let Some(sig) = stop.signal() {
            progress.end();
            return Ok(Ending::Signalled(sig));
        }
        for idx in 0..sys.services.len() {
            let Some(st) = sys.services[idx]
                .child
                .try_wait()
                .context("waiting for a child")?
            else {
                continue;
            };
            let role = sys.services[idx].role;
            if role == Role::Learner
                && st.success()
                && reached_t_max(&metrics_path, l.cfg.run.t_max)
            {
                progress.end();
                return Ok(Ending::Finished);
            }
            if let Some(why) = sys.restart(idx, st, l.args.max_restarts)? {
                return Ok(Ending::Failed(why));
            }
        }
        progress.show(maddr, &l.cfg);
        stop.sleep(Duration::from_millis(100));
    }
}

/// Stops the services in order and says how the run ended; a signal ends the process with
/// status 128 + signal, as a shell expects.
fn finish(mut sys: System, ending: Ending, stop: &Shutdown) -> anyhow::Result<()> {
    let sig = match &ending {
        Ending::Signalled(sig) => {
            eprintln!("fairgne: {}: stopping every service", signal_name(*sig));
            *sig
        }
        _ => libc::SIGTERM,
    };
    if sys.serve.is_some() {
        // The actors on other hosts take the file's going as the end of the run.
        let _ = std::fs::remove_file(sys.dir.join(REMOTE_FILE));
    }
    let ends = sys.stop_all(sig, Duration::from_secs(30), Some(stop));
    let unclean: Vec<String> = ends
        .iter()
        // After t_max the learner has exited already (its status was read before).
        .filter(|(n, _)| !(matches!(ending, Ending::Finished) && n == "learner"))
        .filter(|(_, st)| !st.is_some_and(|s| s.success()))
        .map(|(n, st)| {
            let st = st
                .map(|s| s.to_string())
                .unwrap_or_else(|| "unknown".into());
            format!("{n} ({st})")
        })
        .collect();
    match ending {
        Ending::Failed(why) => bail!("{why}"),
        Ending::Signalled(sig) => {
            if !unclean.is_empty() {
                eprintln!(
                    "fairgne: not every service stopped cleanly: {}",
                    unclean.join(", ")
                );
            }
            if sys.slurm_step {
                eprintln!(
                    "fairgne: stopped; submit it again to continue from the checkpoint \
                     (`fairgne train --slurm --resume --run-dir {}`, or the grid's \
                     `fairgne experiment … --slurm`)",
                    sys.dir.display()
                );
            } else {
                eprintln!(
                    "fairgne: stopped; continue with `fairgne train --resume --run-dir {}`",
                    sys.dir.display()
                );
            }
            std::process::exit(128 + sig);
        }
        Ending::Finished => {
            for what in &unclean {
                tracing::warn!(service = %what, "service did not stop cleanly");
            }
            Ok(())
        }
    }
}

/// A port of `ip` free now (the learner binds it a moment later).
fn free_port(ip: std::net::IpAddr) -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind((ip, 0))?.local_addr()?.port())
}

/// With `--serve-remote`: the run's TLS material, made afresh for this start.
fn make_tls(dir: &Path, serve: Option<&Serve>) -> anyhow::Result<()> {
    if let Some(s) = serve {
        crate::certs::make_run_tls(dir, &s.host, s.ip).context("the run's TLS material")?;
    }
    Ok(())
}

/// Tells actors on other hosts where the learner is (written once every service is up).
fn write_remote_file(sys: &System) -> anyhow::Result<()> {
    let Some(learner) = sys.grpc_addr().filter(|_| sys.serve.is_some()) else {
        return Ok(());
    };
    let job = std::env::var("SLURM_JOB_ID").ok();
    let text = serde_json::to_string(&RemoteFile { job, learner })?;
    let (tmp, path) = (sys.dir.join("remote.json.tmp"), sys.dir.join(REMOTE_FILE));
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))
}

pub fn run(l: Launch) -> anyhow::Result<()> {
    check_args(&l.args)?;
    let bins = Binaries::find(&l.args)?;
    let serve = l
        .args
        .serve_remote
        .as_deref()
        .map(Serve::resolve)
        .transpose()?;
    let dir = prepare_run_dir(&l, serve.as_ref())?;
    make_tls(&dir, serve.as_ref())?;
    // The launcher forwards signals itself: a second one is forwarded again (exit now).
    let stop = Shutdown::new();
    stop.install_signal_handlers(SecondSignal::Count)
        .context("installing the signal handlers")?;
    let mut sys = System {
        dir: dir.clone(),
        prefix: fresh_prefix(),
        lockstep: l.args.lockstep,
        n_actors: l.args.actors(),
        remote_actors: l.args.remote_actors,
        grpc_port: if l.args.remote_actors > 0 || serve.is_some() {
            let ip = serve.as_ref().map_or([127, 0, 0, 1].into(), |s| s.ip);
            Some(free_port(ip).context("picking the learner's gRPC port")?)
        } else {
            None
        },
        envs_per_actor: l.args.envs_per_actor,
        services: Vec::new(),
        serve,
        slurm_step: l.args.slurm_step,
    };
    tracing::info!(dir = %dir.display(), actors = l.args.actors(), prefix = %sys.prefix, lockstep = l.args.lockstep, "starting the services");
    let maddr = start_services(&mut sys, &bins, l.resume)?;
    write_remote_file(&sys)?;
    let ending = supervise(&mut sys, &l, &stop, maddr)?;
    finish(sys, ending, &stop)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every flag the launcher gives a child is one that child's `--help` lists, so a
    /// renamed flag fails here rather than when a run starts (as `tests/tests/k8s.rs` checks
    /// the manifests). Every option is on: lockstep, `--resume`, a local and a remote actor,
    /// `--serve-remote`'s TLS and token. Needs the workspace's binaries (`scripts/test`
    /// builds them before the tests).
    #[test]
    fn every_flag_the_launcher_passes_is_one_its_child_takes() {
        let sys = System {
            dir: std::env::temp_dir().join("fairgne-launch-flags"),
            prefix: "p".into(),
            lockstep: true,
            n_actors: 1,
            remote_actors: 1,
            grpc_port: Some(1),
            envs_per_actor: 2,
            services: Vec::new(),
            serve: Some(Serve {
                host: "h".into(),
                ip: [127, 0, 0, 1].into(),
            }),
            slurm_step: false,
        };
        // target/debug/deps/<this test> → target/debug, where the binaries are.
        let exe = std::env::current_exe().unwrap();
        let bins = exe.parent().and_then(Path::parent).unwrap();
        for (role, bin) in [
            (Role::Coordinator, COORDINATOR_BIN),
            (Role::Learner, LEARNER_BIN),
            (Role::Actor(0), ACTOR_BIN),
            (Role::Actor(1), ACTOR_BIN),
        ] {
            let out = std::process::Command::new(bins.join(bin))
                .arg("--help")
                .output()
                .unwrap_or_else(|e| panic!("{bin} --help: {e} (build the workspace's binaries)"));
            let help = String::from_utf8_lossy(&out.stdout);
            let listed: std::collections::HashSet<&str> = help
                .split(|c: char| !(c.is_ascii_alphanumeric() || c == '-'))
                .filter(|w| w.starts_with("--"))
                .collect();
            let flags: Vec<String> = sys
                .args(role, true)
                .into_iter()
                .filter(|a| a.starts_with("--"))
                .collect();
            assert!(flags.len() >= 2, "{role:?}: {flags:?}");
            for f in &flags {
                assert!(listed.contains(f.as_str()), "{bin} --help lists no {f}");
            }
        }
    }

    #[test]
    fn the_progress_line_shows_each_transport_once_remote_actors_stream() {
        let mut p = ProgressLine::new(true);
        let mut m = std::collections::HashMap::from([
            ("t_env".to_string(), 1000.0),
            ("t_max".to_string(), 10_000.0),
            ("lambda".to_string(), 0.5),
        ]);
        let cfg = TrainConfig::default();
        let line = p.line(&m, &cfg);
        assert!(
            line.starts_with("[qmix τ 0.85 s1] 1000/10000 env steps"),
            "{line}"
        );
        assert!(!line.contains("grpc"), "{line}");
        m.insert("actors{transport=\"shm\"}".into(), 2.0);
        m.insert("actors{transport=\"grpc\"}".into(), 3.0);
        m.insert("env_steps_received_total{transport=\"grpc\"}".into(), 600.0);
        let line = p.line(&m, &cfg);
        assert!(line.contains("| actors shm 2 ("), "{line}");
        assert!(line.contains(" grpc 3 ("), "{line}");
    }
}
