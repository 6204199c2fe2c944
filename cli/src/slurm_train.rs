//! `fairgne train --slurm --nodes N`: one training run across N nodes as one Slurm job.
//!
//! The batch script (`RUN/slurm/train.sbatch`) starts two job steps. Step 0, on the first
//! node: the ordinary launcher (`fairgne train --serve-remote`): the coordinator, the learner
//! and its shared-memory actors, serving the coordinator and the learner's gRPC stream on the
//! node's address with mutual TLS and a bearer token it makes in `RUN/tls/`. Step 1, one task
//! on each other node: `fairgne train --slurm-actors`, which waits for step 0's
//! `RUN/remote.json` of this job and runs `--actors-per-node` remote actors with the same
//! certificates. When step 0 ends the script ends step 1. `scancel` (or the time limit)
//! signals every process: each service stops cleanly and `--resume` continues the run.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use fairgne_config::TrainConfig;
use fairgne_core::shutdown::{SecondSignal, Shutdown};

use crate::certs::RunTls;
use crate::launch::{ACTOR_BIN, LaunchArgs, REMOTE_FILE, RemoteFile};
use crate::slurm::{SIGNAL_BEFORE_END_S, SbatchArgs, sbatch, shell_word};

/// `fairgne train --slurm …`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TrainSlurmArgs {
    /// Submit this run as one Slurm job over --nodes nodes (`sbatch`): the first runs the
    /// coordinator, the learner and --actors actors, the others remote actors over gRPC with
    /// mutual TLS.
    #[arg(long)]
    pub slurm: bool,
    /// With --slurm: nodes of the job.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub nodes: u32,
    /// With --slurm: remote actors on each node but the first.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub actors_per_node: u32,
    /// With --slurm: only write the batch script (RUN/slurm/train.sbatch), to edit and submit.
    #[arg(long, requires = "slurm")]
    pub dry_run: bool,
    #[command(flatten)]
    pub sbatch: SbatchArgs,
    /// The remote actors of a --slurm run on one node (step 1 of its batch script).
    #[arg(long, hide = true, conflicts_with = "slurm")]
    pub slurm_actors: bool,
}

/// What the login node's `fairgne train --slurm` resolved.
pub struct TrainSubmit<'a> {
    pub cfg: &'a TrainConfig,
    pub dir: &'a Path,
    pub label: &'a str,
    pub resume: bool,
    pub launch: &'a LaunchArgs,
    pub args: &'a TrainSlurmArgs,
}

/// Checks the run folder, writes its config and the batch script and, unless `--dry-run`,
/// submits it.
pub fn submit(s: &TrainSubmit) -> anyhow::Result<()> {
    let site = s.args.sbatch.directives()?;
    if !s.args.dry_run {
        crate::slurm::require("sbatch")?;
    }
    if s.launch.lockstep {
        bail!("--lockstep runs one actor on one host: not with --slurm");
    }
    if let Ok(d) = std::fs::canonicalize(s.dir) {
        refuse_if_queued(&d.join("slurm").join("train.sbatch"), s.args.dry_run)?;
    }
    fairgne_learner::run::check_run_dir(s.dir, s.resume)?;
    let slurm = s.dir.join("slurm");
    std::fs::create_dir_all(&slurm).with_context(|| format!("creating {}", slurm.display()))?;
    let dir =
        std::fs::canonicalize(s.dir).with_context(|| format!("resolving {}", s.dir.display()))?;
    if !s.resume {
        fairgne_learner::run::write_run_config(&dir, s.cfg)
            .with_context(|| format!("writing {}/config.toml", dir.display()))?;
    }
    let script = dir.join("slurm").join("train.sbatch");
    let text = script_text(s, &dir, &site)?;
    std::fs::write(&script, text).with_context(|| format!("writing {}", script.display()))?;
    if s.args.dry_run {
        eprintln!(
            "fairgne: wrote {}; submit it with `sbatch {}`",
            script.display(),
            script.display()
        );
        return Ok(());
    }
    let id = sbatch(&script)?;
    eprintln!(
        "fairgne: submitted the run as Slurm job {id} on {} nodes; run folder {} (logs in \
         logs/ and slurm/); stop it with `scancel {id}`, continue it with `fairgne train \
         --slurm --resume --run-dir {}`",
        s.args.nodes,
        dir.display(),
        dir.display()
    );
    println!("{id}");
    Ok(())
}

/// A run folder whose job is still queued or running is not submitted twice.
fn refuse_if_queued(script: &Path, dry_run: bool) -> anyhow::Result<()> {
    let queue = match crate::slurm::squeue() {
        Some(q) => q,
        None if dry_run => return Ok(()),
        None => bail!("`squeue` did not answer: is the Slurm controller up?"),
    };
    if let Some(q) = queue.iter().find(|q| Path::new(&q.command) == script) {
        bail!(
            "this run is already queued or running as Slurm job {} ({}); `scancel {}` it \
             first, then submit with --resume",
            q.job,
            q.state.to_lowercase(),
            q.job
        );
    }
    Ok(())
}

/// The two steps' command lines (the fairgne executable of this login node: the cluster's
/// shared filesystem has it at the same path).
fn step_commands(s: &TrainSubmit, dir: &Path) -> anyhow::Result<(String, String)> {
    let exe = std::env::current_exe().context("locating the fairgne executable")?;
    let exe = shell_word(&exe.display().to_string());
    let run = shell_word(&dir.display().to_string());
    let mut head = format!("{exe} train --run-dir {run} --slurm-step --serve-remote");
    if s.resume {
        head += " --resume";
    } else {
        head += &format!(" --config {run}/config.toml");
    }
    head += &format!(
        " --t-max {} --actors {} --envs-per-actor {} --max-restarts {}",
        s.cfg.run.t_max,
        s.launch.actors(),
        s.launch.envs_per_actor,
        s.launch.max_restarts
    );
    if let Some(b) = &s.launch.bin_dir {
        head += &format!(" --bin-dir {}", shell_word(&b.display().to_string()));
    }
    let mut actors = format!(
        "{exe} train --run-dir {run} --slurm-actors --actors-per-node {} --envs-per-actor {}",
        s.args.actors_per_node, s.launch.envs_per_actor
    );
    if let Some(b) = &s.launch.bin_dir {
        actors += &format!(" --bin-dir {}", shell_word(&b.display().to_string()));
    }
    Ok((head, actors))
}

fn script_text(s: &TrainSubmit, dir: &Path, site: &[String]) -> anyhow::Result<String> {
    let (head, actors) = step_commands(s, dir)?;
    let n = s.args.nodes;
    let mut t = String::from("#!/bin/bash\n");
    t += &format!(
        "# Written by `fairgne train --slurm`: one training run on {n} nodes. Step 0 (first\n\
         # node): the coordinator, the learner and {} shared-memory actors, serving the other\n\
         # nodes with mutual TLS (RUN/tls/, made at start). Step 1 (one task per other node):\n\
         # {} remote actors each over gRPC. Edit the #SBATCH lines for your site, then\n\
         # `sbatch {}`.\n",
        s.launch.actors(),
        s.args.actors_per_node,
        dir.join("slurm/train.sbatch").display()
    );
    t += &format!("#SBATCH --job-name=fairgne-{}\n", s.label);
    t += &format!("#SBATCH --nodes={n}\n#SBATCH --ntasks={n}\n#SBATCH --ntasks-per-node=1\n");
    if let Some(c) = s.args.sbatch.cpus_per_task {
        t += &format!("#SBATCH --cpus-per-task={c}\n");
    }
    t += &format!("#SBATCH --output={}/slurm/%j.out\n", dir.display());
    t += "#SBATCH --open-mode=append\n";
    t += &format!(
        "# SIGTERM to every step {SIGNAL_BEFORE_END_S} s before the time limit: the run \
         checkpoints.\n#SBATCH --signal=TERM@{SIGNAL_BEFORE_END_S}\n"
    );
    for d in site {
        t += &format!("{d}\n");
    }
    t += "\nset -uo pipefail\n";
    t += "# Site set-up (modules, environment) goes here, e.g. `module load gcc`.\n\n";
    t += "cpus=${SLURM_CPUS_PER_TASK:+--cpus-per-task=$SLURM_CPUS_PER_TASK}\n";
    let mut again = "";
    if !s.resume {
        t += &format!(
            "# A job Slurm requeued (preemption, `scontrol requeue`) continues from its \
             checkpoint.\nresume=\nif [ \"${{SLURM_RESTART_COUNT:-0}}\" -gt 0 ] && [ -f {} ]; \
             then resume=--resume; fi\n",
            shell_word(&dir.join("checkpoint.bin").display().to_string())
        );
        again = " $resume";
    }
    t += &format!("srun --ntasks=1 --nodes=1 --exact $cpus {head}{again} &\nhead=$!\n");
    if n > 1 {
        t += &format!("srun --ntasks=$((SLURM_NTASKS - 1)) --exact $cpus {actors} &\nactors=$!\n");
    }
    t += "wait \"$head\"\nstatus=$?\n";
    if n > 1 {
        t += "# The run is over (or stopped): its remote actors stop on their own (step 0\n\
              # removed RUN/remote.json); whatever still runs after a minute is ended.\n\
              for _ in $(seq 60); do kill -0 \"$actors\" 2>/dev/null || break; sleep 1; done\n\
              kill -TERM \"$actors\" 2>/dev/null\nwait \"$actors\"\n";
    }
    t += "exit \"$status\"\n";
    Ok(t)
}

/// Waits for this job's `RUN/remote.json` (step 0 writes it once its services are up).
fn wait_for_head(dir: &Path, stop: &Shutdown) -> anyhow::Result<Option<RemoteFile>> {
    let path = dir.join(REMOTE_FILE);
    let job = std::env::var("SLURM_JOB_ID").ok();
    let deadline = Instant::now() + Duration::from_secs(600);
    while !stop.is_requested() {
        let found = head_file(dir).filter(|r| job.is_none() || r.job == job);
        if found.is_some() {
            return Ok(found);
        }
        if Instant::now() >= deadline {
            bail!(
                "the first node did not write {} for job {} within 10 minutes; see its \
                 logs in {}",
                path.display(),
                job.unwrap_or_default(),
                dir.join("logs").display()
            );
        }
        stop.sleep(Duration::from_millis(250));
    }
    Ok(None)
}

fn actor_command(bin: &Path, dir: &Path, id: u32, envs: u32, learner: &str) -> Command {
    let t = RunTls::of(dir);
    let mut cmd = Command::new(bin);
    cmd.arg("--config")
        .arg(dir.join("config.toml"))
        .args(["--actor-id", &id.to_string()])
        .args(["--envs", &envs.to_string()])
        .arg("--coordinator-addr-file")
        .arg(dir.join("coordinator.addr"))
        .arg("--coordinator-tls-ca")
        .arg(&t.ca)
        .arg("--coordinator-tls-cert")
        .arg(&t.client_cert)
        .arg("--coordinator-tls-key")
        .arg(&t.client_key)
        .arg("--auth-token-file")
        .arg(&t.token)
        .args(["--transport", "grpc", "--learner", learner])
        .arg("--tls-ca")
        .arg(&t.ca)
        .arg("--tls-cert")
        .arg(&t.client_cert)
        .arg("--tls-key")
        .arg(&t.client_key);
    cmd
}

/// `fairgne train --slurm-actors`: this node's remote actors, until a signal (Slurm signals
/// them too: nothing is forwarded) or until every one of them has ended.
pub fn remote_actors(dir: &Path, per_node: u32, launch: &LaunchArgs) -> anyhow::Result<()> {
    let stop = Shutdown::new();
    stop.install_signal_handlers(SecondSignal::Count)
        .context("installing the signal handlers")?;
    let Some(head) = wait_for_head(dir, &stop)? else {
        return Ok(());
    };
    let bin = actor_bin(launch)?;
    let task: u32 = std::env::var("SLURM_PROCID")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let host = crate::launch::Serve::resolve("")?.host;
    let mut children = Vec::new();
    for k in 0..per_node {
        // Ids above the first node's actors: 1000 per task of this step.
        let id = 1000 * (task + 1) + k;
        let log = dir
            .join("logs")
            .join(format!("remote-actor-{id}-{host}.log"));
        children.push(spawn_actor(
            actor_command(&bin, dir, id, launch.envs_per_actor, &head.learner),
            &log,
        )?);
    }
    tracing::info!(learner = %head.learner, actors = per_node, "remote actors started");
    let still_on = || head_file(dir).is_some_and(|r| r.job == head.job);
    wait_all(children, &stop, still_on)
}

fn head_file(dir: &Path) -> Option<RemoteFile> {
    let text = std::fs::read_to_string(dir.join(REMOTE_FILE)).ok()?;
    serde_json::from_str(&text).ok()
}

fn actor_bin(launch: &LaunchArgs) -> anyhow::Result<PathBuf> {
    let dir = match &launch.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()
            .context("locating the fairgne executable")?
            .parent()
            .context("the fairgne executable has no folder")?
            .to_path_buf(),
    };
    let bin = dir.join(ACTOR_BIN);
    if !bin.is_file() {
        bail!("{ACTOR_BIN} not found in {} (set --bin-dir)", dir.display());
    }
    Ok(bin)
}

fn spawn_actor(mut cmd: Command, log: &Path) -> anyhow::Result<Child> {
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let err = out.try_clone().context("log file handle")?;
    cmd.stdin(Stdio::null()).stdout(out).stderr(err);
    crate::launch::die_with_parent(&mut cmd);
    cmd.spawn().context("starting a remote actor")
}

/// Waits for every actor. Once a signal came (it reached them too) or the run ended
/// (`still_on` is false: the first node removed `RUN/remote.json`; then they get SIGTERM
/// from here), gives them 30 s to flush, then kills.
fn wait_all(
    mut children: Vec<Child>,
    stop: &Shutdown,
    still_on: impl Fn() -> bool,
) -> anyhow::Result<()> {
    let mut stopped_at: Option<Instant> = None;
    let mut last_look = Instant::now();
    while !children.is_empty() {
        if stopped_at.is_none() && stop.is_requested() {
            stopped_at = Some(Instant::now());
        }
        if stopped_at.is_none() && last_look.elapsed() >= Duration::from_secs(1) {
            last_look = Instant::now();
            if !still_on() {
                tracing::info!("the run ended: stopping the remote actors");
                children
                    .iter()
                    .for_each(|c| crate::launch::send_signal(c, libc::SIGTERM));
                stopped_at = Some(Instant::now());
            }
        }
        let late = stopped_at.is_some_and(|t| t.elapsed() > Duration::from_secs(30));
        let signalled = stopped_at.is_some();
        children.retain_mut(|c| {
            if late {
                let _ = c.kill();
            }
            match c.try_wait() {
                Ok(None) => true,
                Ok(Some(st)) => {
                    if !signalled && !st.success() {
                        tracing::warn!(status = %st, "a remote actor ended");
                    }
                    false
                }
                Err(e) => {
                    tracing::warn!(error = %e, "waiting for a remote actor");
                    false
                }
            }
        });
        if stop.is_requested() {
            std::thread::sleep(Duration::from_millis(100));
        } else {
            stop.sleep(Duration::from_millis(100));
        }
    }
    Ok(())
}
