//! `fairgne train`: with `--in-process`, acting, the learner and the dual update in one
//! process, writing a run folder; without it, the distributed launcher in `launch.rs`.
//! Either way the run ends with its summary (`finish.rs`).

use std::path::PathBuf;

use anyhow::{Context, bail};
use fairgne_config::TrainConfig;
use fairgne_core::shutdown::{SecondSignal, Shutdown, signal_name};
use fairgne_learner::run::{RunOptions, read_run_config, run_in_process};

use crate::flags::{RecipeArgs, at_least_one, non_negative};

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Run acting, the learner and the dual update in this one process (without it, the
    /// coordinator, the learner and the actors run as separate services).
    #[arg(long)]
    in_process: bool,
    /// What to train: --algo, --formulation, --tau, --config, --set.
    #[command(flatten)]
    recipe: RecipeArgs,
    /// Env steps to train for (run.t_max); with --resume, more than the run has done.
    #[arg(long, value_parser = at_least_one, allow_hyphen_values = true)]
    t_max: Option<u64>,
    /// The run's seed (run.seed).
    #[arg(long, value_parser = non_negative, allow_hyphen_values = true)]
    seed: Option<u64>,
    /// The run folder (default runs/<recipe>-s<seed>-<unix time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its checkpoint, with its own config.toml.
    #[arg(long)]
    resume: bool,
    /// Threads of the learner's update, 1 or 2 (qmix.threads) — 1 when two runs share two
    /// cores.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=2))]
    threads: Option<u64>,
    /// Print nothing but errors (no progress line, no summary).
    #[arg(long)]
    quiet: bool,
    /// Print the run's summary as JSON on stdout (it is always written to RUN/summary.json).
    #[arg(long)]
    json: bool,
    /// Distributed-mode flags (--actors, --lockstep, …).
    #[command(flatten)]
    launch: crate::launch::LaunchArgs,
    /// `--slurm --nodes N`: the run as one Slurm job across nodes.
    #[command(flatten)]
    slurm: crate::slurm_train::TrainSlurmArgs,
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    // A person's terminal gets the progress line and the summary, warnings only besides;
    // a Slurm job's log (its steps) keeps the info lines too.
    let slurm_step = args.slurm.slurm_actors || args.launch.slurm_step;
    let level = if slurm_step { "info" } else { "warn" };
    fairgne_service::log::init_at(fairgne_service::log::LogFormat::Text, level);
    check_flags(&args)?;
    let (mut cfg, label, dir) = if args.resume {
        resumed_run(&args)?
    } else {
        new_run(&args)?
    };
    if let Some(t) = args.t_max {
        cfg.run.t_max = t;
    }
    if let Some(th) = args.threads {
        cfg.qmix.threads = th as usize;
    }
    cfg.validate().context("config")?;
    if args.slurm.slurm_actors {
        if args.run_dir.is_none() {
            bail!("--slurm-actors needs --run-dir (the folder of the run whose actors these are)");
        }
        return crate::slurm_train::remote_actors(&dir, args.slurm.actors_per_node, &args.launch);
    }
    if args.slurm.slurm {
        return crate::slurm_train::submit(&crate::slurm_train::TrainSubmit {
            cfg: &cfg,
            dir: &dir,
            label: &label,
            resume: args.resume,
            launch: &args.launch,
            args: &args.slurm,
        });
    }
    if !args.quiet && !args.json {
        eprintln!("{}", heading(&cfg, &label, &dir, &args));
    }
    let started = std::time::Instant::now();
    if args.in_process {
        train_in_process(cfg.clone(), dir.clone(), &args)?;
    } else {
        let (resume, quiet) = (args.resume, args.quiet);
        crate::launch::run(crate::launch::Launch {
            cfg: cfg.clone(),
            dir: dir.clone(),
            resume,
            quiet,
            args: args.launch.clone(),
        })?;
    }
    let out = crate::finish::Output {
        quiet: args.quiet,
        json: args.json,
    };
    crate::finish::summarise(&dir, &cfg, started.elapsed(), out)
}

/// What is about to run, in a line: the recipe, its constraint, its length, where.
fn heading(cfg: &TrainConfig, label: &str, dir: &std::path::Path, args: &TrainArgs) -> String {
    let constraint = cfg.constraint_phrase();
    let how = if args.in_process {
        "in this process".to_string()
    } else {
        format!(
            "as services: coordinator, learner, {} actor(s)",
            args.launch.actors()
        )
    };
    format!(
        "fairgne: {} {label}: {} {constraint}, seed {}, {} env steps, {how}; run folder {}",
        if args.resume { "resuming" } else { "training" },
        cfg.algorithm.kind.name(),
        cfg.run.seed,
        cfg.run.t_max,
        dir.display()
    )
}

/// Flag combinations that would be ignored: refused, naming the fix.
fn check_flags(args: &TrainArgs) -> anyhow::Result<()> {
    if args.resume
        && let Some(flag) = args.recipe.any()
    {
        bail!(
            "{flag} does not apply to --resume: a resumed run keeps the config.toml of its folder \
             (only --t-max may lengthen it, --threads change); start a new run without --resume to use {flag}"
        );
    }
    if args.in_process {
        if let Some(flag) = args.launch.services_flag() {
            bail!(
                "{flag} is a flag of the services; --in-process plays every episode in this one process: drop {flag} or --in-process"
            );
        }
        if args.slurm.slurm || args.slurm.slurm_actors {
            bail!("--slurm runs the services across nodes: not with --in-process");
        }
    }
    if args.json && args.quiet {
        bail!("--json prints the summary and --quiet prints nothing but errors: give one of them");
    }
    Ok(())
}

/// `--resume`: the run in `--run-dir`, with its own config (a different `--seed` refused,
/// a `--t-max` at or below what it has done refused).
fn resumed_run(args: &TrainArgs) -> anyhow::Result<(TrainConfig, String, PathBuf)> {
    let Some(dir) = args.run_dir.clone() else {
        bail!("--resume needs --run-dir (the folder of the run to continue)");
    };
    let cfg = read_run_config(&dir).with_context(|| format!("resuming {}", dir.display()))?;
    if args.seed.is_some_and(|s| s != cfg.run.seed) {
        bail!(
            "--seed differs from the seed of the run in {} ({}): a resumed run keeps its seed",
            dir.display(),
            cfg.run.seed
        );
    }
    let done = crate::grid::last_eval(&dir).map_or(0, |m| m.env_steps);
    if let Some(t) = args.t_max
        && t <= done
    {
        bail!(
            "--t-max {t} is not beyond the run's progress ({done} env steps in {}): give more than {done} to continue it",
            dir.display()
        );
    }
    if args.t_max.is_none() && done >= cfg.run.t_max {
        bail!(
            "the run in {} is finished ({done} of its {} env steps): give --t-max above {done} to train it longer",
            dir.display(),
            cfg.run.t_max
        );
    }
    let label = dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok((cfg, label, dir))
}

/// A new run of what the flags ask for, in `--run-dir` or `runs/LABEL-sSEED-SECS`.
fn new_run(args: &TrainArgs) -> anyhow::Result<(TrainConfig, String, PathBuf)> {
    let resolved = args.recipe.request().resolve(std::path::Path::new("."))?;
    let (mut cfg, label) = (resolved.config, resolved.label);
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
/// exits 128 + signal.
fn train_in_process(cfg: TrainConfig, dir: PathBuf, args: &TrainArgs) -> anyhow::Result<()> {
    // Ctrl-C (or SIGTERM): stop between two episodes, write a checkpoint, exit 128 + signal;
    // a second one exits at once.
    let stop = Shutdown::new();
    stop.install_signal_handlers(SecondSignal::ExitNow)
        .context("installing the signal handlers")?;
    let opts = RunOptions {
        dir: dir.clone(),
        resume: args.resume,
        progress: !args.quiet,
        stop_after_evals: None,
        stop: stop.clone(),
    };
    tracing::info!(dir = %dir.display(), shaping = cfg.shaping.name(), seed = cfg.run.seed, t_max = cfg.run.t_max, "training in process");
    run_in_process(cfg, &opts).with_context(|| format!("training run in {}", dir.display()))?;
    if let Some(sig) = stop.signal() {
        eprintln!(
            "fairgne: {}: stopped with a checkpoint; continue with `fairgne train --in-process --resume --run-dir {}`",
            signal_name(sig),
            dir.display()
        );
        std::process::exit(128 + sig);
    }
    Ok(())
}
