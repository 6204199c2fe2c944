//! Helpers for integration tests that spawn the real fairgne binaries.
//!
//! Binaries are looked up in `$FAIRGNE_BIN_DIR` if set, else next to the test executable:
//! `target/<profile>/deps/<test>` → `target/<profile>/<binary>`. Cargo does not build other
//! packages' binaries for a test of this crate, so run `cargo build --workspace --bins`
//! (same profile) first; a missing binary fails with a message saying so.

use std::io::{BufRead as _, BufReader, Read as _};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};

/// The directory holding the workspace's binaries.
pub fn bin_dir() -> anyhow::Result<PathBuf> {
    if let Some(dir) = std::env::var_os("FAIRGNE_BIN_DIR") {
        return Ok(PathBuf::from(dir));
    }
    let exe = std::env::current_exe().context("locating the test executable")?;
    let deps = exe
        .parent()
        .context("test executable has no parent directory")?;
    let dir = if deps.file_name().is_some_and(|n| n == "deps") {
        deps.parent().unwrap_or(deps)
    } else {
        deps
    };
    Ok(dir.to_path_buf())
}

/// The path of binary `name`, or an error telling how to build it.
pub fn bin_path(name: &str) -> anyhow::Result<PathBuf> {
    let path = bin_dir()?.join(name);
    if !path.is_file() {
        bail!(
            "binary {} not found; run `cargo build --workspace --bins` first (same profile as \
             the tests), or point FAIRGNE_BIN_DIR at the directory holding it",
            path.display()
        );
    }
    Ok(path)
}

/// A directory under the system temp dir, removed on drop.
#[derive(Debug)]
pub struct TempDir {
    path: PathBuf,
}

impl TempDir {
    pub fn new(tag: &str) -> anyhow::Result<Self> {
        static N: AtomicU64 = AtomicU64::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let path =
            std::env::temp_dir().join(format!("fairgne-test-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self { path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

#[derive(Debug, Default)]
struct Output {
    stdout: Vec<String>,
    stdout_closed: bool,
}

/// A spawned binary whose stdout lines and stderr are collected; killed on drop.
#[derive(Debug)]
pub struct Spawned {
    name: String,
    child: Child,
    out: Arc<(Mutex<Output>, Condvar)>,
    stderr: Arc<Mutex<String>>,
}

impl Spawned {
    pub fn spawn(name: &str, args: &[String]) -> anyhow::Result<Self> {
        let path = bin_path(name)?;
        let mut cmd = Command::new(&path);
        cmd.args(args);
        Self::spawn_command(name, &path, cmd)
    }

    /// Like [`Spawned::spawn`], with the file-descriptor limit (RLIMIT_NOFILE) set to
    /// `nofile` through `prlimit(1)`, which then execs the binary (same pid).
    pub fn spawn_with_nofile(name: &str, args: &[String], nofile: u64) -> anyhow::Result<Self> {
        let path = bin_path(name)?;
        let mut cmd = Command::new("prlimit");
        cmd.arg(format!("--nofile={nofile}:{nofile}"))
            .arg("--")
            .arg(&path)
            .args(args);
        Self::spawn_command(name, &path, cmd)
    }

    fn spawn_command(name: &str, path: &Path, mut cmd: Command) -> anyhow::Result<Self> {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("spawning {}", path.display()))?;
        let out = Arc::new((Mutex::new(Output::default()), Condvar::new()));
        let stderr = Arc::new(Mutex::new(String::new()));
        if let Some(stdout) = child.stdout.take() {
            let out = out.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    let (m, cv) = &*out;
                    m.lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .stdout
                        .push(line);
                    cv.notify_all();
                }
                let (m, cv) = &*out;
                m.lock().unwrap_or_else(|e| e.into_inner()).stdout_closed = true;
                cv.notify_all();
            });
        }
        if let Some(mut err) = child.stderr.take() {
            let stderr = stderr.clone();
            std::thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n) = err.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    stderr
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .push_str(&String::from_utf8_lossy(&buf[..n]));
                }
            });
        }
        Ok(Self {
            name: name.to_string(),
            child,
            out,
            stderr,
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits for a stdout line starting with `prefix` and returns the rest of it.
    pub fn wait_for_line(&self, prefix: &str, timeout: Duration) -> anyhow::Result<String> {
        let deadline = Instant::now() + timeout;
        let (m, cv) = &*self.out;
        let mut g = m.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(l) = g.stdout.iter().find_map(|l| l.strip_prefix(prefix)) {
                return Ok(l.trim().to_string());
            }
            let now = Instant::now();
            if g.stdout_closed || now >= deadline {
                drop(g);
                bail!(
                    "{} printed no line starting with {prefix:?} (stdout {}); stderr:\n{}",
                    self.name,
                    if now >= deadline {
                        "timed out"
                    } else {
                        "closed"
                    },
                    self.stderr()
                );
            }
            g = cv
                .wait_timeout(g, deadline - now)
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
    }

    pub fn stderr(&self) -> String {
        self.stderr
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// SIGKILL: no chance to flush anything.
    pub fn kill9(&mut self) -> anyhow::Result<()> {
        self.child.kill().context("sending SIGKILL")?;
        self.child.wait().context("reaping the killed child")?;
        Ok(())
    }

    /// SIGTERM via `kill(1)` (std has no portable way to send it).
    pub fn terminate(&mut self) -> anyhow::Result<()> {
        let st = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .context("running kill -TERM")?;
        if !st.success() {
            bail!("kill -TERM {} failed: {st}", self.child.id());
        }
        Ok(())
    }

    pub fn wait_exit(&mut self, timeout: Duration) -> anyhow::Result<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(st) = self.child.try_wait().context("waiting for the child")? {
                return Ok(st);
            }
            if Instant::now() >= deadline {
                bail!("{} did not exit within {timeout:?}", self.name);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

pub const COORDINATOR_BIN: &str = "fairgne-dual-coordinator";

/// A running `fairgne-dual-coordinator` on a free loopback port.
#[derive(Debug)]
pub struct CoordinatorProcess {
    pub process: Spawned,
    pub addr: SocketAddr,
    pub metrics_addr: Option<SocketAddr>,
}

impl CoordinatorProcess {
    /// Starts it with `--listen 127.0.0.1:0` plus `args`, and waits for the bound address.
    pub fn start(args: &[&str]) -> anyhow::Result<Self> {
        let mut all = vec!["--listen".to_string(), "127.0.0.1:0".to_string()];
        all.extend(args.iter().map(|s| s.to_string()));
        let process = Spawned::spawn(COORDINATOR_BIN, &all)?;
        let addr = process
            .wait_for_line("listening on ", Duration::from_secs(30))?
            .parse()
            .context("parsing the listening address")?;
        let metrics_addr = if args.contains(&"--metrics-addr") {
            Some(
                process
                    .wait_for_line("metrics on ", Duration::from_secs(5))?
                    .parse()
                    .context("parsing the metrics address")?,
            )
        } else {
            None
        };
        Ok(Self {
            process,
            addr,
            metrics_addr,
        })
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

/// A plain HTTP/1.1 GET, enough for a metrics endpoint.
pub fn http_get(addr: SocketAddr, path: &str) -> anyhow::Result<String> {
    fairgne_service::scrape::http_get(addr, path, Duration::from_secs(10))
        .with_context(|| format!("GET {path} from {addr}"))
}

// ---- The distributed system (learner, actors, `fairgne train`) -------------------------

pub const LEARNER_BIN: &str = "fairgne-learner";
pub const ACTOR_BIN: &str = "fairgne-actor";
pub const FAIRGNE_BIN: &str = "fairgne";

/// A training config small enough for a debug build to run in seconds: a narrow network,
/// batch 4, 4 evaluation episodes.
pub fn tiny_config(tau: f64, t_max: u64, seed: u64) -> String {
    format!(
        "[scenario]\nteam = \"specialists\"\ntask = \"rescue_breath\"\n\
         [qmix]\nhidden_dim = 16\nmixing_embed_dim = 8\nhypernet_embed = 16\nbatch_size = 4\n\
         buffer_size = 64\nthreads = 1\nepsilon_anneal_time = 2000\ntarget_update_interval = 5\n\
         [run]\nt_max = {t_max}\nseed = {seed}\neval_every = 500\neval_episodes = 4\n\
         checkpoint_every = 500\n\
         [shaping]\nmode = \"fair_gne\"\n\
         [dual]\ntau = {tau}\neta = 0.05\nupdate_every = 2\n"
    )
}

/// A tiny MAPPO/IPPO (`kind`) Fair-GNE config: a narrow policy and critic, 4 episodes per
/// update, 2 epochs, and `max_policy_lag` for the services' staleness bound.
pub fn tiny_ppo_config(kind: &str, tau: f64, t_max: u64, seed: u64, max_policy_lag: u64) -> String {
    format!(
        "[scenario]\nteam = \"specialists\"\ntask = \"rescue_breath\"\n\
         [algorithm]\nkind = \"{kind}\"\n\
         [ppo]\nhidden_dim = 16\ncritic_hidden_dim = 16\nbatch_size = 4\nepochs = 2\n\
         max_policy_lag = {max_policy_lag}\n\
         [run]\nt_max = {t_max}\nseed = {seed}\neval_every = 500\neval_episodes = 4\n\
         checkpoint_every = 500\n\
         [shaping]\nmode = \"fair_gne\"\n\
         [dual]\ntau = {tau}\neta = 0.05\nupdate_every = 2\n"
    )
}

/// An iceoryx2 service prefix no other test (or run) uses.
pub fn unique_prefix(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!(
        "fgt-{tag}-{}-{}-{nanos:x}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The learner's command line for a run folder.
pub fn learner_args(
    config: &Path,
    run_dir: &Path,
    coordinator: &str,
    prefix: &str,
    extra: &[&str],
) -> Vec<String> {
    let mut a: Vec<String> = [
        "--config",
        &config.display().to_string(),
        "--run-dir",
        &run_dir.display().to_string(),
        "--coordinator",
        coordinator,
        "--shm-prefix",
        prefix,
        "--metrics-addr",
        "127.0.0.1:0",
        "--episode-log",
        &run_dir.join("episodes.jsonl").display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// An actor's command line (the flags `fairgne train` uses too).
pub fn actor_args(
    config: &Path,
    actor_id: u32,
    coordinator: &str,
    prefix: &str,
    extra: &[&str],
) -> Vec<String> {
    let mut a: Vec<String> = [
        "--config",
        &config.display().to_string(),
        "--actor-id",
        &actor_id.to_string(),
        "--coordinator",
        coordinator,
        "--shm-prefix",
        prefix,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// `GET /metrics`, parsed into `name{labels}` → value (the `fairgne_learner_` prefix
/// dropped).
pub fn scrape(addr: SocketAddr) -> anyhow::Result<std::collections::HashMap<String, f64>> {
    let body = http_get(addr, "/metrics")?;
    Ok(fairgne_service::scrape::parse(&body, "fairgne_learner_"))
}

/// The number after the word `name` in a service's summary line (`… invalid 3 …`).
pub fn summary_field(line: &str, name: &str) -> u64 {
    line.split_whitespace()
        .skip_while(|w| *w != name)
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no number after {name:?} in {line:?}"))
}

/// One JSON object per line.
pub fn read_jsonl(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Polls `cond` every 50 ms until it holds or `timeout` passes.
pub fn wait_until(
    timeout: Duration,
    what: &str,
    mut cond: impl FnMut() -> bool,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if cond() {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    bail!("timed out after {timeout:?} waiting for {what}")
}

/// Resident memory of a process in KiB (`VmRSS` of `/proc/PID/status`).
pub fn rss_kib(pid: u32) -> anyhow::Result<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .with_context(|| format!("reading /proc/{pid}/status"))?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .context("no VmRSS line")
}

/// CPU time (user + system) a process has used, in seconds (`/proc/PID/stat`).
pub fn cpu_seconds(pid: u32) -> anyhow::Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .with_context(|| format!("reading /proc/{pid}/stat"))?;
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or_default();
    let f: Vec<u64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|x| x.parse().ok())
        .collect();
    anyhow::ensure!(f.len() == 2, "bad /proc/{pid}/stat");
    // USER_HZ is 100 on Linux.
    Ok((f[0] + f[1]) as f64 / 100.0)
}

/// `n` TCP connections to `addr` that never send a byte (loopback only).
pub fn idle_connections(addr: SocketAddr, n: usize) -> Vec<std::net::TcpStream> {
    assert!(addr.ip().is_loopback(), "idle connections only to loopback");
    (0..n)
        .filter_map(|_| std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(2)).ok())
        .collect()
}

/// How many of `conns` the peer has closed (a read returns end of file or an error) within
/// `wait`.
pub fn closed_by_peer(conns: &mut [std::net::TcpStream], wait: Duration) -> usize {
    let deadline = Instant::now() + wait;
    let mut closed = vec![false; conns.len()];
    while Instant::now() < deadline && closed.iter().any(|c| !c) {
        for (c, done) in conns.iter_mut().zip(closed.iter_mut()) {
            if *done {
                continue;
            }
            let _ = c.set_read_timeout(Some(Duration::from_millis(1)));
            let mut b = [0u8; 64];
            match c.read(&mut b) {
                Ok(0) => *done = true,
                Ok(_) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => *done = true,
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    closed.iter().filter(|c| **c).count()
}

/// A gRPC channel to `addr` with `tls` (or plaintext), 5 s connect and request timeouts;
/// `None` when the connection (the TLS handshake included) fails.
pub async fn grpc_channel(
    addr: &str,
    tls: Option<tonic::transport::ClientTlsConfig>,
) -> Option<tonic::transport::Channel> {
    let scheme = if tls.is_some() { "https" } else { "http" };
    let mut ep = tonic::transport::Endpoint::from_shared(format!("{scheme}://{addr}"))
        .ok()?
        .connect_timeout(Duration::from_secs(5))
        .timeout(Duration::from_secs(5));
    if let Some(t) = tls {
        ep = ep.tls_config(t).ok()?;
    }
    ep.connect().await.ok()
}
