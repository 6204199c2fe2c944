//! The launcher's children: each service's role, binary, log and process, and the flags
//! the launcher gives each one (`System::args`, checked against each binary's `--help` by
//! `tests::every_flag_the_launcher_passes_is_one_its_child_takes`).

use super::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Role {
    Coordinator,
    Learner,
    Actor(usize),
}

impl Role {
    pub(super) fn name(self) -> String {
        match self {
            Role::Coordinator => "dual-coordinator".to_string(),
            Role::Learner => "learner".to_string(),
            Role::Actor(i) => format!("actor-{i}"),
        }
    }
}

pub(super) struct Service {
    pub(super) role: Role,
    pub(super) bin: PathBuf,
    pub(super) log: PathBuf,
    pub(super) child: Child,
    pub(super) restarts: u32,
    pub(super) started: Instant,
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

#[derive(serde::Serialize)]
pub(super) struct CoordinatorFile<'a> {
    pub(super) listen: &'a str,
    pub(super) state_dir: &'a Path,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub(super) tls: Option<CoordinatorTls<'a>>,
    pub(super) kkt_epsilon: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) resume_dual: Option<PathBuf>,
    pub(super) dual: &'a fairgne_core::dual::DualConfig,
}

/// The coordinator's mutual TLS and token when it serves other hosts (`--serve-remote`).
#[derive(serde::Serialize)]
pub(super) struct CoordinatorTls<'a> {
    pub(super) tls_cert: &'a Path,
    pub(super) tls_key: &'a Path,
    pub(super) tls_client_ca: &'a Path,
    pub(super) auth_token_file: &'a Path,
}

pub(super) fn wait_for_file(
    path: &Path,
    timeout: Duration,
    svc: &mut Service,
) -> anyhow::Result<String> {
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

pub(super) fn log_tail(path: &Path) -> String {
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

pub(super) struct System {
    pub(super) dir: PathBuf,
    pub(super) prefix: String,
    pub(super) lockstep: bool,
    pub(super) n_actors: usize,
    /// Actors `n_actors..n_actors + remote_actors` stream over gRPC to this loopback port
    /// (fixed for the run, so a restarted learner is found again).
    pub(super) remote_actors: usize,
    pub(super) grpc_port: Option<u16>,
    pub(super) envs_per_actor: u32,
    pub(super) services: Vec<Service>,
    /// `--serve-remote`: where the coordinator and the gRPC stream serve, with TLS.
    pub(super) serve: Option<Serve>,
    /// `--slurm-step`: a stop signal reached every service already.
    pub(super) slurm_step: bool,
}

impl System {
    pub(super) fn args(&self, role: Role, resume: bool) -> Vec<String> {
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
    pub(super) fn grpc_addr(&self) -> Option<String> {
        let ip = self.serve.as_ref().map_or([127, 0, 0, 1].into(), |s| s.ip);
        self.grpc_port
            .map(|port| SocketAddr::new(ip, port).to_string())
    }

    /// With `--serve-remote`: every service's TLS flags and the token (the coordinator's are
    /// in its config file).
    pub(super) fn tls_args(&self, role: Role) -> Vec<String> {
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

    pub(super) fn spawn(
        &self,
        role: Role,
        bin: &Path,
        resume: bool,
    ) -> anyhow::Result<(Child, PathBuf)> {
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

    pub(super) fn start(&mut self, role: Role, bin: &Path, resume: bool) -> anyhow::Result<usize> {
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
    pub(super) fn restart(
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
    pub(super) fn stop_all(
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
