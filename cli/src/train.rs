//! `fairgne train`: with `--in-process`, acting, the QMIX learner and the dual
//! update in one process, writing a run folder; without it, the distributed
//! launcher in `launch.rs`.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use fairgne_config::{TrainConfig, builtin};
use fairgne_core::shutdown::{SecondSignal, Shutdown, signal_name};
use fairgne_learner::run::{RunOptions, read_run_config, run_in_process};

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Run acting, the learner (QMIX, MAPPO or IPPO) and the dual update in this one process
    /// (without it, the coordinator, the learner and the actors run as separate services).
    #[arg(long)]
    in_process: bool,
    /// A TOML config file, or the name of a built-in one (qmix, gini-10, gini-50,
    /// fair-gne-tau-0.85, fair-gne-tau-0.75, fair-gne-tau-0.65, fair-gne-tau-0.55, mappo,
    /// mappo-fair-gne-tau-0.85, mappo-fair-gne-tau-0.85-episodic, ippo, ippo-fair-gne-tau-0.85,
    /// and the chance constraint kept: fair-gne-chance-tau-0.85, fair-gne-chance-lr-decay-tau-0.85
    /// (QMIX with a decaying step size), mappo-fair-gne-chance-tau-0.85,
    /// ippo-fair-gne-chance-tau-0.85, and with the constraint tightened by dual.margin:
    /// mappo-fair-gne-chance-margin-tau-0.85, ippo-fair-gne-chance-margin-tau-0.85,
    /// fair-gne-chance-lr-decay-margin-tau-0.85, and with QMIX's target network copied every
    /// 100 updates: fair-gne-chance-lr-decay-margin-target-100-tau-0.85).
    #[arg(long, default_value = "fair-gne-tau-0.85")]
    config: String,
    /// Override run.t_max (env steps); with --resume this may extend a run.
    #[arg(long)]
    t_max: Option<u64>,
    /// Override run.seed.
    #[arg(long)]
    seed: Option<u64>,
    /// The run folder (default runs/<config>-s<seed>-<unix time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its checkpoint (its config.toml is used).
    #[arg(long)]
    resume: bool,
    /// Override qmix.threads (1 or 2) — use 1 when two runs share two cores.
    #[arg(long)]
    threads: Option<usize>,
    /// No progress line on stderr.
    #[arg(long)]
    quiet: bool,
    /// Distributed-mode flags (--actors, --lockstep, …).
    #[command(flatten)]
    launch: crate::launch::LaunchArgs,
    /// `--slurm --nodes N`: the run as one Slurm job across nodes.
    #[command(flatten)]
    slurm: crate::slurm_train::TrainSlurmArgs,
}

fn load_config(spec: &str) -> anyhow::Result<(TrainConfig, String)> {
    let path = Path::new(spec);
    if path.exists() || spec.ends_with(".toml") {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        let cfg =
            TrainConfig::from_toml(&text).with_context(|| format!("config {}", path.display()))?;
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        return Ok((cfg, name));
    }
    let text = builtin(spec)?;
    let cfg = TrainConfig::from_toml(text).with_context(|| format!("built-in config {spec}"))?;
    Ok((cfg, spec.to_string()))
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    fairgne_service::log::init(fairgne_service::log::LogFormat::Text);
    let (mut cfg, label, dir) = if args.resume {
        resumed_run(&args)?
    } else {
        new_run(&args)?
    };
    if let Some(t) = args.t_max {
        cfg.run.t_max = t;
    }
    if let Some(th) = args.threads {
        cfg.qmix.threads = th;
    }
    cfg.validate().context("config")?;
    if args.slurm.slurm_actors {
        if args.run_dir.is_none() {
            bail!("--slurm-actors needs --run-dir (the folder of the run whose actors these are)");
        }
        return crate::slurm_train::remote_actors(&dir, args.slurm.actors_per_node, &args.launch);
    }
    if args.slurm.slurm {
        if args.in_process {
            bail!("--slurm runs the services across nodes: not with --in-process");
        }
        return crate::slurm_train::submit(&crate::slurm_train::TrainSubmit {
            cfg: &cfg,
            dir: &dir,
            label: &label,
            resume: args.resume,
            launch: &args.launch,
            args: &args.slurm,
        });
    }
    if !args.in_process {
        let (resume, quiet) = (args.resume, args.quiet);
        return crate::launch::run(crate::launch::Launch {
            cfg,
            dir,
            resume,
            quiet,
            args: args.launch,
        });
    }
    train_in_process(cfg, dir, label, &args)
}

/// `--resume`: the run in `--run-dir`, with its own config (a different `--seed` refused).
fn resumed_run(args: &TrainArgs) -> anyhow::Result<(TrainConfig, String, PathBuf)> {
    let Some(dir) = args.run_dir.clone() else {
        bail!("--resume needs --run-dir (the folder of the run to continue)");
    };
    let cfg = read_run_config(&dir).with_context(|| format!("resuming {}", dir.display()))?;
    if args.seed.is_some_and(|s| s != cfg.run.seed) {
        bail!(
            "--seed differs from the seed of the run in {}",
            dir.display()
        );
    }
    let label = dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok((cfg, label, dir))
}

/// A new run of `--config` with `--seed`, in `--run-dir` or `runs/LABEL-sSEED-SECS`.
fn new_run(args: &TrainArgs) -> anyhow::Result<(TrainConfig, String, PathBuf)> {
    let (mut cfg, label) = load_config(&args.config)?;
    if let Some(seed) = args.seed {
        cfg.run.seed = seed;
    }
    let dir = args.run_dir.clone().unwrap_or_else(|| {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from("runs").join(format!("{label}-s{}-{secs}", cfg.run.seed))
    });
    Ok((cfg, label, dir))
}

/// `--in-process`: the trainer in this process; a signal stops it with a checkpoint and
/// exits 128 + signal, a normal end prints the last evaluation as JSON.
fn train_in_process(
    cfg: TrainConfig,
    dir: PathBuf,
    label: String,
    args: &TrainArgs,
) -> anyhow::Result<()> {
    // Ctrl-C (or SIGTERM): stop between two episodes, write a checkpoint, exit 128 + signal;
    // a second one exits at once.
    let stop = Shutdown::new();
    stop.install_signal_handlers(SecondSignal::ExitNow)
        .context("installing the signal handlers")?;
    let opts = RunOptions {
        dir: dir.clone(),
        resume: args.resume,
        label,
        progress: !args.quiet,
        stop_after_evals: None,
        stop: stop.clone(),
    };
    tracing::info!(dir = %dir.display(), shaping = cfg.shaping.name(), seed = cfg.run.seed, t_max = cfg.run.t_max, "training in process");
    let evals =
        run_in_process(cfg, &opts).with_context(|| format!("training run in {}", dir.display()))?;
    if let Some(sig) = stop.signal() {
        eprintln!(
            "fairgne: {}: stopped with a checkpoint; continue with `fairgne train --in-process --resume --run-dir {}`",
            signal_name(sig),
            dir.display()
        );
        std::process::exit(128 + sig);
    }
    if let Some(last) = evals.last() {
        println!("{}", serde_json::to_string(last)?);
    }
    Ok(())
}
