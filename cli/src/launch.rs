//! `fairgne train` without `--in-process`: the whole distributed system on this machine.
//!
//! Starts the dual coordinator (port 0, its address in `RUN/coordinator.addr`, its state in
//! `RUN/coordinator/`), the learner and N actors as child processes found next to this
//! executable, all on a fresh iceoryx2 service prefix; prints one progress line from the
//! learner's metrics endpoint; forwards SIGINT/SIGTERM to every child and waits for them.
//! A child that dies unexpectedly is restarted (the learner with `--resume`, the
//! coordinator from its state, an actor as a new incarnation) up to `--max-restarts`
//! times; after that the launcher stops the rest and exits non-zero naming it.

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

pub const COORDINATOR_BIN: &str = "fairgne-dual-coordinator";
pub const LEARNER_BIN: &str = "fairgne-learner";
pub const ACTOR_BIN: &str = "fairgne-actor";

/// The launcher's own flags (the rest of `fairgne train` resolves the config and folder).
#[derive(Debug, Clone, clap::Args)]
pub struct LaunchArgs {
    /// Actor processes (distributed mode).
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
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

/// The launcher's view of one run.
pub struct Launch {
    pub cfg: TrainConfig,
    pub dir: PathBuf,
    pub resume: bool,
    pub quiet: bool,
    pub args: LaunchArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Coordinator,
    Learner,
    Actor(usize),
}

impl Role {
    fn name(self) -> String {
        match self {
            Role::Coordinator => "dual-coordinator".to_string(),
            Role::Learner => "learner".to_string(),
            Role::Actor(i) => format!("actor-{i}"),
        }
    }
}

struct Service {
    role: Role,
    bin: PathBuf,
    log: PathBuf,
    child: Child,
    restarts: u32,
    started: Instant,
}

pub(crate) fn send_signal(child: &Child, sig: libc::c_int) {
    // SAFETY: kill(2) on our own child's pid; a stale pid is at worst ESRCH.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// The child gets SIGTERM from the kernel when this process dies: a launcher (or grid)
/// killed with SIGKILL cannot forward anything, and no child outlives it.
pub(crate) fn die_with_parent(cmd: &mut Command) {
    // SAFETY: prctl(2) is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        std::os::unix::process::CommandExt::pre_exec(cmd, || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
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

#[derive(serde::Serialize)]
struct CoordinatorFile<'a> {
    listen: &'a str,
    state_dir: &'a Path,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    tls: Option<CoordinatorTls<'a>>,
    kkt_epsilon: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    resume_dual: Option<PathBuf>,
    dual: &'a fairgne_core::dual::DualConfig,
}

/// The coordinator's mutual TLS and token when it serves other hosts (`--serve-remote`).
#[derive(serde::Serialize)]
struct CoordinatorTls<'a> {
    tls_cert: &'a Path,
    tls_key: &'a Path,
    tls_client_ca: &'a Path,
    auth_token_file: &'a Path,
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

fn wait_for_file(path: &Path, timeout: Duration, svc: &mut Service) -> anyhow::Result<String> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Ok(s) = std::fs::read_to_string(path)
            && !s.trim().is_empty()
        {
            return Ok(s.trim().to_string());
        }
        if let Some(st) = svc.child.try_wait()? {
            bail!(
                "{} exited during start-up ({st}); see {}{}",
                svc.role.name(),
                svc.log.display(),
                log_tail(&svc.log)
            );
        }
        if Instant::now() >= deadline {
            bail!(
                "{} did not write {} within {timeout:?}; see {}",
                svc.role.name(),
                path.display(),
                svc.log.display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn log_tail(path: &Path) -> String {
    let mut s = String::new();
    if let Ok(mut f) = File::open(path) {
        let _ = f.read_to_string(&mut s);
    }
    let lines: Vec<&str> = s.lines().collect();
    let tail = &lines[lines.len().saturating_sub(5)..];
    if tail.is_empty() {
        String::new()
    } else {
        format!(":\n  {}", tail.join("\n  "))
    }
}

struct System {
    dir: PathBuf,
    prefix: String,
    lockstep: bool,
    n_actors: usize,
    /// Actors `n_actors..n_actors + remote_actors` stream over gRPC to this loopback port
    /// (fixed for the run, so a restarted learner is found again).
    remote_actors: usize,
    grpc_port: Option<u16>,
    envs_per_actor: u32,
    services: Vec<Service>,
    /// `--serve-remote`: where the coordinator and the gRPC stream serve, with TLS.
    serve: Option<Serve>,
    /// `--slurm-step`: a stop signal reached every service already.
    slurm_step: bool,
}

impl System {
    fn args(&self, role: Role, resume: bool) -> Vec<String> {
        let d = |p: &str| self.dir.join(p).display().to_string();
        let mut a: Vec<String> = Vec::new();
        let mut push = |xs: &[&str]| a.extend(xs.iter().map(|s| s.to_string()));
        match role {
            Role::Coordinator => {
                push(&[
                    "--config",
                    &d("coordinator.toml"),
                    "--addr-file",
                    &d("coordinator.addr"),
                ]);
            }
            Role::Learner => {
                push(&[
                    "--config",
                    &d("config.toml"),
                    "--run-dir",
                    &d(""),
                    "--coordinator-addr-file",
                    &d("coordinator.addr"),
                    "--shm-prefix",
                    &self.prefix,
                    "--max-actors",
                    &self.n_actors.max(1).to_string(),
                    "--metrics-addr",
                    "127.0.0.1:0",
                    "--metrics-addr-file",
                    &d("learner.metrics-addr"),
                ]);
                if self.lockstep {
                    push(&["--lockstep"]);
                }
                if resume {
                    push(&["--resume"]);
                }
                if let Some(addr) = self.grpc_addr() {
                    push(&["--grpc-addr", &addr]);
                }
            }
            Role::Actor(i) => {
                push(&[
                    "--config",
                    &d("config.toml"),
                    "--actor-id",
                    &i.to_string(),
                    "--shm-prefix",
                    &self.prefix,
                    "--coordinator-addr-file",
                    &d("coordinator.addr"),
                    "--max-actors",
                    &self.n_actors.max(1).to_string(),
                    "--envs",
                    &self.envs_per_actor.to_string(),
                ]);
                if self.lockstep {
                    push(&["--lockstep"]);
                }
                if let Some(addr) = self.grpc_addr()
                    && i >= self.n_actors
                {
                    push(&["--transport", "grpc", "--learner", &addr]);
                }
            }
        }
        a.extend(self.tls_args(role));
        a
    }

    /// The learner's gRPC address: loopback, or the `--serve-remote` address.
    fn grpc_addr(&self) -> Option<String> {
        let ip = self.serve.as_ref().map_or([127, 0, 0, 1].into(), |s| s.ip);
        self.grpc_port
            .map(|port| SocketAddr::new(ip, port).to_string())
    }

    /// With `--serve-remote`: every service's TLS flags and the token (the coordinator's are
    /// in its config file).
    fn tls_args(&self, role: Role) -> Vec<String> {
        if self.serve.is_none() {
            return Vec::new();
        }
        let t = crate::certs::RunTls::of(&self.dir);
        let p = |p: &Path| p.display().to_string();
        let coordinator_client = [
            "--coordinator-tls-ca".to_string(),
            p(&t.ca),
            "--coordinator-tls-cert".into(),
            p(&t.client_cert),
            "--coordinator-tls-key".into(),
            p(&t.client_key),
        ];
        let mut a = Vec::new();
        match role {
            Role::Coordinator => {}
            Role::Learner => {
                a.extend(coordinator_client);
                for (flag, path) in [
                    ("--grpc-tls-cert", &t.server_cert),
                    ("--grpc-tls-key", &t.server_key),
                    ("--grpc-tls-client-ca", &t.ca),
                    ("--grpc-auth-token-file", &t.token),
                ] {
                    a.extend([flag.to_string(), p(path)]);
                }
            }
            Role::Actor(i) => {
                a.extend(coordinator_client);
                a.extend(["--auth-token-file".to_string(), p(&t.token)]);
                if i >= self.n_actors {
                    a.extend(["--tls-ca".to_string(), p(&t.ca)]);
                    a.extend(["--tls-cert".to_string(), p(&t.client_cert)]);
                    a.extend(["--tls-key".to_string(), p(&t.client_key)]);
                }
            }
        }
        a
    }

    fn spawn(&self, role: Role, bin: &Path, resume: bool) -> anyhow::Result<(Child, PathBuf)> {
        let log = self.dir.join("logs").join(format!("{}.log", role.name()));
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .with_context(|| format!("opening {}", log.display()))?;
        let err = out.try_clone().context("log file handle")?;
        let mut cmd = Command::new(bin);
        cmd.args(self.args(role, resume))
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err);
        // Each child in a process group of its own: a Ctrl-C at the terminal (or a signal to
        // the launcher's group) then reaches the launcher only, which forwards it once; a
        // child that got it twice would take the second as "exit now, skip the flush".
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        die_with_parent(&mut cmd);
        let child = cmd
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok((child, log))
    }

    fn start(&mut self, role: Role, bin: &Path, resume: bool) -> anyhow::Result<usize> {
        let (child, log) = self.spawn(role, bin, resume)?;
        self.services.push(Service {
            role,
            bin: bin.to_path_buf(),
            log,
            child,
            restarts: 0,
            started: Instant::now(),
        });
        Ok(self.services.len() - 1)
    }

    /// Restarts service `idx`, which ended with `st` (the learner with `--resume`, the
    /// coordinator from its state, an actor as a new incarnation); the reason to give up
    /// instead once it used its restarts or died within a second of the last one.
    fn restart(
        &mut self,
        idx: usize,
        st: ExitStatus,
        max_restarts: u32,
    ) -> anyhow::Result<Option<String>> {
        let s = &self.services[idx];
        let (role, name) = (s.role, s.role.name());
        tracing::warn!(service = %name, status = %st, log = %s.log.display(), "service died");
        let quick = s.started.elapsed() < Duration::from_secs(1) && s.restarts > 0;
        if s.restarts >= max_restarts || quick {
            return Ok(Some(format!(
                "{name} exited with {st} and did not come back (restarted {} times); see {}{}",
                s.restarts,
                s.log.display(),
                log_tail(&s.log)
            )));
        }
        if role == Role::Coordinator {
            let _ = std::fs::remove_file(self.dir.join("coordinator.addr"));
        }
        let bin = s.bin.clone();
        let (child, _) = self.spawn(role, &bin, role == Role::Learner)?;
        let s = &mut self.services[idx];
        s.child = child;
        s.restarts += 1;
        s.started = Instant::now();
        eprintln!(
            "fairgne: {name} died ({st}); restarted it (restart {} of {max_restarts})",
            s.restarts
        );
        Ok(None)
    }

    /// Signals every live child (actors first, so the learner sees no half episodes after
    /// its last checkpoint, the coordinator last) and waits up to `grace`, then kills. A
    /// second signal to the launcher meanwhile (`stop`) is forwarded to those still running:
    /// they exit at once.
    fn stop_all(
        &mut self,
        sig: libc::c_int,
        grace: Duration,
        stop: Option<&Shutdown>,
    ) -> Vec<(String, Option<ExitStatus>)> {
        let insisted = || stop.is_some_and(|s| s.signals() >= 2);
        let order = |r: Role| match r {
            Role::Actor(_) => 0,
            Role::Learner => 1,
            Role::Coordinator => 2,
        };
        self.services.sort_by_key(|s| order(s.role));
        // Signals sent to each service: a second one means "exit now". In a Slurm step the
        // stop signal reached every service from Slurm already.
        let already = self.slurm_step && stop.is_some_and(|s| s.signal().is_some());
        let mut sent = vec![u8::from(already); self.services.len()];
        let mut exit_now = false;
        let mut out = Vec::new();
        for phase in 0..3 {
            let deadline = Instant::now() + grace;
            let idx: Vec<usize> = (0..self.services.len())
                .filter(|&i| order(self.services[i].role) == phase)
                .collect();
            // After a second signal a service gets two: the first at that moment, the second
            // here (two sent back to back could merge into one pending signal).
            let want = if exit_now { 2 } else { 1 };
            for &i in &idx {
                if sent[i] < want && matches!(self.services[i].child.try_wait(), Ok(None)) {
                    send_signal(&self.services[i].child, sig);
                    sent[i] += 1;
                }
            }
            for &i in &idx {
                let st = loop {
                    match self.services[i].child.try_wait() {
                        Ok(Some(st)) => break Some(st),
                        Ok(None) if !exit_now && insisted() => {
                            exit_now = true;
                            eprintln!("fairgne: second signal: the services exit now");
                            // One more each: the signalled ones exit now, the others
                            // get their second when their phase comes.
                            for (s, n) in self.services.iter_mut().zip(&mut sent) {
                                if matches!(s.child.try_wait(), Ok(None)) {
                                    send_signal(&s.child, sig);
                                    *n += 1;
                                }
                            }
                        }
                        Ok(None) if Instant::now() < deadline => {
                            std::thread::sleep(Duration::from_millis(20))
                        }
                        Ok(None) => {
                            let s = &mut self.services[i];
                            let _ = s.child.kill();
                            break s.child.wait().ok();
                        }
                        Err(_) => break None,
                    }
                };
                out.push((self.services[i].role.name(), st));
            }
        }
        out
    }
}

fn scrape(addr: SocketAddr) -> Option<std::collections::HashMap<String, f64>> {
    use fairgne_service::scrape;
    let page = scrape::http_get(addr, "/metrics", Duration::from_millis(500)).ok()?;
    Some(scrape::parse(&page, "fairgne_learner_"))
}

/// The progress line: env steps, episodes/s, success, JFI, λ, ETA — scraped from the
/// learner's metrics endpoint once a second; redrawn in place on a terminal, a line every
/// 10 s otherwise, nothing with `--quiet`.
struct ProgressLine {
    quiet: bool,
    tty: bool,
    last: Option<(Instant, f64, f64)>,
    steps_rate: f64,
    eps_rate: f64,
    /// Env steps received per transport (shm, grpc): last count and smoothed rate.
    by_transport: [(f64, f64); 2],
    last_print: Option<Instant>,
    last_scrape: Option<Instant>,
}

impl ProgressLine {
    fn new(quiet: bool) -> Self {
        Self {
            quiet,
            tty: std::io::stderr().is_terminal(),
            last: None,
            steps_rate: 0.0,
            eps_rate: 0.0,
            by_transport: [(0.0, 0.0); 2],
            last_print: None,
            last_scrape: None,
        }
    }

    fn show(&mut self, maddr: SocketAddr) {
        let since = |t: Option<Instant>| t.map_or(Duration::MAX, |t| t.elapsed());
        if self.quiet || since(self.last_scrape) < Duration::from_secs(1) {
            return;
        }
        self.last_scrape = Some(Instant::now());
        let Some(m) = scrape(maddr) else {
            return;
        };
        let line = self.line(&m);
        if self.tty {
            eprint!("\r\x1b[2K{line}");
            let _ = std::io::stderr().flush();
        } else if since(self.last_print) >= Duration::from_secs(10) {
            eprintln!("{line}");
            self.last_print = Some(Instant::now());
        }
    }

    /// Ends the redrawn line (what is printed next starts on a line of its own).
    fn end(&self) {
        if self.tty && !self.quiet {
            eprintln!();
        }
    }

    fn line(&mut self, m: &std::collections::HashMap<String, f64>) -> String {
        let g = |k: &str| m.get(k).copied().unwrap_or(0.0);
        let (t_env, t_max, eps) = (g("t_env"), g("t_max"), g("episodes_total"));
        let now = Instant::now();
        let received =
            ["shm", "grpc"].map(|t| g(&format!("env_steps_received_total{{transport=\"{t}\"}}")));
        if let Some((t0, s0, e0)) = self.last {
            let dt = now.duration_since(t0).as_secs_f64().max(1e-3);
            // Smoothed over ~5 scrapes so the line does not jitter.
            let a = 0.3;
            self.steps_rate = a * ((t_env - s0) / dt) + (1.0 - a) * self.steps_rate;
            self.eps_rate = a * ((eps - e0) / dt) + (1.0 - a) * self.eps_rate;
            for (slot, &n) in self.by_transport.iter_mut().zip(&received) {
                slot.1 = a * ((n - slot.0) / dt) + (1.0 - a) * slot.1;
            }
        }
        for (slot, &n) in self.by_transport.iter_mut().zip(&received) {
            slot.0 = n;
        }
        self.last = Some((now, t_env, eps));
        // Remote actors (the learner's --grpc-addr): the actors and steps of each transport.
        let remote = g("actors{transport=\"grpc\"}");
        let transports = if remote > 0.0 {
            format!(
                " | actors shm {} ({:.0}/s) grpc {} ({:.0}/s)",
                g("actors{transport=\"shm\"}") as u64,
                self.by_transport[0].1,
                remote as u64,
                self.by_transport[1].1
            )
        } else {
            String::new()
        };
        let eta = if self.steps_rate > 1e-9 {
            let s = ((t_max - t_env).max(0.0) / self.steps_rate) as u64;
            format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
        } else {
            "--:--:--".to_string()
        };
        format!(
            "env steps {}/{} ({:.0}/s) | {:.1} episodes/s | success {:.2} | JFI {:.3} | λ {:.3} | ETA {eta}{transports}",
            t_env as u64,
            t_max as u64,
            self.steps_rate,
            self.eps_rate,
            g("eval{stat=\"success\"}"),
            g("eval{stat=\"jfi\"}"),
            g("lambda"),
        )
    }
}

/// Whether metrics.jsonl ends with the evaluation at t_max (the learner finished, rather
/// than being stopped by someone else's signal).
fn reached_t_max(metrics: &Path, t_max: u64) -> bool {
    let text = std::fs::read_to_string(metrics).unwrap_or_default();
    text.lines()
        .last()
        .and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .and_then(|v| v.get("env_steps").and_then(|x| x.as_u64()))
        .is_some_and(|s| s >= t_max)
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
    if args.actors == 0 || args.actors > 1024 {
        bail!("--actors must be in 1..=1024, got {}", args.actors);
    }
    if args.remote_actors > 1024 {
        bail!(
            "--remote-actors must be in 0..=1024, got {}",
            args.remote_actors
        );
    }
    if args.lockstep && args.serve_remote.is_some() {
        bail!("--lockstep runs exactly one actor: no --serve-remote");
    }
    if args.lockstep && args.remote_actors > 0 {
        bail!("--lockstep runs exactly one actor: no --remote-actors");
    }
    if args.lockstep && args.actors != 1 {
        bail!(
            "--lockstep runs exactly one actor (got --actors {})",
            args.actors
        );
    }
    if !(1..=64).contains(&args.envs_per_actor) {
        bail!(
            "--envs-per-actor must be in 1..=64, got {}",
            args.envs_per_actor
        );
    }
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
    std::fs::write(dir.join("config.toml"), l.cfg.to_toml()).context("writing config.toml")?;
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
        progress.show(maddr);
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
            let text = std::fs::read_to_string(sys.dir.join(METRICS)).unwrap_or_default();
            if let Some(last) = text.lines().last() {
                println!("{last}");
            }
            eprintln!("fairgne: finished; run folder {}", sys.dir.display());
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
        n_actors: l.args.actors,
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
    tracing::info!(dir = %dir.display(), actors = l.args.actors, prefix = %sys.prefix, lockstep = l.args.lockstep, "starting the services");
    let maddr = start_services(&mut sys, &bins, l.resume)?;
    write_remote_file(&sys)?;
    eprintln!(
        "fairgne: training {} with {} actor(s){}; run folder {} (logs in logs/)",
        l.cfg.shaping.name(),
        l.args.actors,
        if l.args.lockstep { " in lockstep" } else { "" },
        dir.display()
    );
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
        let line = p.line(&m);
        assert!(line.starts_with("env steps 1000/10000"), "{line}");
        assert!(!line.contains("grpc"), "{line}");
        m.insert("actors{transport=\"shm\"}".into(), 2.0);
        m.insert("actors{transport=\"grpc\"}".into(), 3.0);
        m.insert("env_steps_received_total{transport=\"grpc\"}".into(), 600.0);
        let line = p.line(&m);
        assert!(line.contains("| actors shm 2 ("), "{line}");
        assert!(line.contains(" grpc 3 ("), "{line}");
    }
}
