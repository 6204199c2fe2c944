//! `fairgne experiment GRID.toml`: a grid of configs × seeds, run N at a time, resumable.
//!
//! Layout of `--out DIR` (default `runs/experiments/<grid name>`):
//! `grid.toml` (the grid as given), `configs/<row>.toml` (each row's resolved config),
//! `<row>/s<seed>/` (an ordinary run folder, plus `experiment.log` with the run's stderr
//! and `DONE` once it finished). A run with `DONE` is never redone; one with a checkpoint
//! resumes from it (`fairgne train --resume`); one without is started afresh. Every run
//! is a child `fairgne train` process that dies with this one (PR_SET_PDEATHSIG), so the
//! command can be killed at any time and rerun.

use std::io::{IsTerminal as _, Write as _};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use fairgne_config::TrainConfig;
use fairgne_core::shutdown::{SecondSignal, Shutdown, signal_name};

use crate::grid::{
    DONE, GridRun, Job, Mode, RunState, last_eval, load, plan, prepare, run_state, settle,
};

#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    /// The grid file (see experiments/*.toml).
    grid: PathBuf,
    /// Runs at a time; with 2 or more, each run uses one thread (`--threads 1`), and when
    /// fewer runs are left than cores, a running one is restarted from its checkpoint on two
    /// (the same results: a run's bits do not depend on its thread count).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    jobs: u32,
    /// in-process (one process per run) or distributed (coordinator, learner, actors).
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Where the grid's runs go (default runs/experiments/<grid name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override every row's t_max (env steps).
    #[arg(long, value_parser = crate::flags::at_least_one, allow_hyphen_values = true)]
    t_max: Option<u64>,
    /// Override a key in every row (`--set dual.eta=0.02`; dotted key, TOML value;
    /// repeatable), after the row's own `set`.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = crate::flags::parse_override)]
    set: Vec<fairgne_config::recipe::Override>,
    /// Only the progress summary at the end, no progress line.
    #[arg(long)]
    quiet: bool,
    /// Show each cell's state (done, running with its env steps, failed with the last log
    /// line, pending) from the run folders, and from `squeue` where it answers; runs nothing.
    #[arg(long, conflicts_with_all = ["slurm", "cell"])]
    status: bool,
    /// Run only this cell (`ROW/sSEED`) in the foreground, as a Slurm array task does. It
    /// forwards no signal: the one that stops it reaches the run itself (a Ctrl-C at the
    /// terminal; Slurm signals every process of a job).
    #[arg(long, value_name = "ROW/sSEED", conflicts_with = "slurm")]
    cell: Option<String>,
    /// `--slurm` and its sbatch options: submit the grid as one Slurm array job.
    #[command(flatten)]
    slurm: crate::slurm::GridSlurmArgs,
}

/// Starts the cell's `fairgne train` (resuming from its checkpoint, if any), its stderr into
/// `experiment.log`. `own_group`: in a process group of its own, so that a Ctrl-C at the
/// terminal reaches only the grid, which forwards it once.
fn spawn(job: &Job, mode: Mode, threads: Option<usize>, own_group: bool) -> anyhow::Result<Child> {
    let exe = std::env::current_exe().context("locating the fairgne executable")?;
    let state = run_state(&job.dir);
    if state == RunState::Fresh && job.dir.exists() {
        // Interrupted before its first checkpoint: nothing to resume from.
        std::fs::remove_dir_all(&job.dir)
            .with_context(|| format!("clearing {}", job.dir.display()))?;
    }
    std::fs::create_dir_all(&job.dir).with_context(|| format!("creating {}", job.dir.display()))?;
    let log_path = job.dir.join("experiment.log");
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut cmd = Command::new(exe);
    cmd.arg("train");
    // A resumed run keeps its folder's config.toml (`prepare` checked it is the row's).
    if state != RunState::Resumable {
        cmd.arg("--config").arg(&job.config);
    }
    cmd.arg("--seed")
        .arg(job.seed.to_string())
        .arg("--t-max")
        .arg(job.t_max.to_string())
        .arg("--run-dir")
        .arg(&job.dir)
        .arg("--quiet");
    if mode == Mode::InProcess {
        cmd.arg("--in-process");
    }
    if state == RunState::Resumable {
        cmd.arg("--resume");
    }
    if let Some(t) = threads {
        cmd.arg("--threads").arg(t.to_string());
    }
    if !own_group && mode == Mode::Distributed && std::env::var_os("SLURM_JOB_ID").is_some() {
        // A cell of an array job: Slurm signals the launcher's services too.
        cmd.arg("--slurm-step");
    }
    // The cell's experiment.log keeps its run's story (started, resumed, checkpoints):
    // `fairgne train` alone logs warnings only.
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", "info");
    }
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(log));
    // A process group of its own: a Ctrl-C at the terminal reaches the grid only, which
    // sends each run one SIGTERM (a run that got the Ctrl-C too would take the SIGTERM as a
    // second signal and exit without its checkpoint).
    if own_group {
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    }
    crate::launch::die_with_parent(&mut cmd);
    cmd.spawn()
        .with_context(|| format!("starting the run {}", job.dir.display()))
}

struct Running {
    job: Job,
    child: Child,
    started: Instant,
    steps_at_start: u64,
    signalled: bool,
    /// The `--threads` it was started with.
    threads: Option<usize>,
    /// Stopped (SIGTERM: it checkpoints) to be resumed on more threads.
    widening: bool,
}

/// A run to start: from the grid's list, or one stopped to be resumed on more threads
/// (`started` kept, so its finished line gives its whole wall time).
struct Start {
    job: Job,
    threads: Option<usize>,
    started: Option<Instant>,
}

/// The threads a widened run resumes on (`qmix.threads` takes 1 or 2).
const WIDE: usize = 2;

/// A run is widened only with at least this share of its steps left: the stop, the
/// checkpoint and the resume cost seconds.
const WIDEN_MIN_LEFT: f64 = 0.05;

/// The grid's progress, printed on one line.
struct Progress {
    total: usize,
    done: usize,
    failed: Vec<String>,
    left_steps: u64,
    steps_this_session: u64,
    started: Instant,
    last_print: Instant,
    tty: bool,
    quiet: bool,
}

impl Progress {
    /// A grid's progress with `todo` to run (some perhaps part-way) and `done` finished.
    fn new(todo: &[Job], done: usize, quiet: bool) -> Self {
        let left_steps = todo
            .iter()
            .map(|j| {
                j.t_max
                    .saturating_sub(last_eval(&j.dir).map_or(0, |m| m.env_steps))
            })
            .sum();
        Progress {
            total: todo.len() + done,
            done,
            failed: Vec::new(),
            left_steps,
            steps_this_session: 0,
            started: Instant::now(),
            last_print: Instant::now() - Duration::from_secs(3600),
            tty: std::io::stderr().is_terminal(),
            quiet,
        }
    }

    fn line(&self, running: &[Running]) -> String {
        let live: u64 = running
            .iter()
            .map(|r| {
                last_eval(&r.job.dir).map_or(0, |m| m.env_steps.saturating_sub(r.steps_at_start))
            })
            .sum();
        let steps = self.steps_this_session + live;
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        let rate = steps as f64 / secs;
        let left = self.left_steps.saturating_sub(live);
        let eta = if rate > 0.0 {
            format_secs(left as f64 / rate)
        } else {
            "?".into()
        };
        let left_runs = self.total - self.done - self.failed.len() - running.len();
        format!(
            "grid: {} done / {} running / {} left{} | {:.0} env steps/s | ETA {eta}",
            self.done,
            running.len(),
            left_runs,
            if self.failed.is_empty() {
                String::new()
            } else {
                format!(" / {} failed", self.failed.len())
            },
            rate
        )
    }

    fn print(&mut self, running: &[Running], force: bool) {
        if self.quiet {
            return;
        }
        let every = if self.tty { 1.0 } else { 60.0 };
        if !force && self.last_print.elapsed().as_secs_f64() < every {
            return;
        }
        self.last_print = Instant::now();
        let line = self.line(running);
        let mut err = std::io::stderr().lock();
        if self.tty {
            let _ = write!(err, "\r\x1b[2K{line}");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }

    fn say(&self, msg: &str) {
        let mut err = std::io::stderr().lock();
        if self.tty && !self.quiet {
            let _ = write!(err, "\r\x1b[2K");
        }
        let _ = writeln!(err, "{msg}");
    }
}

fn format_secs(s: f64) -> String {
    let s = s.max(0.0) as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else {
        format!("{}m{:02}s", s / 60, s % 60)
    }
}

fn finished_line(job: &Job, started: Instant) -> String {
    match last_eval(&job.dir) {
        Some(m) => format!(
            "finished {} s{}: success {:.2} JFI {:.2} constraint met {:.2} (τ {}) KKT {:.2} λ {:.2} at {} env steps ({:.0} s)",
            job.row,
            job.seed,
            m.success,
            m.jfi,
            m.constraint_sat,
            m.tau,
            m.kkt_sat,
            m.lambda,
            m.env_steps,
            started.elapsed().as_secs_f64()
        ),
        None => format!("finished {} s{}", job.row, job.seed),
    }
}

fn grid_run(args: &ExperimentArgs) -> anyhow::Result<GridRun> {
    let mut grid = load(&args.grid, &args.set)?;
    let mode = args.mode.unwrap_or(grid.mode);
    if let Some(t) = args.t_max {
        for (_, cfg) in &mut grid.rows {
            cfg.run.t_max = t;
        }
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/experiments").join(&grid.name));
    Ok(GridRun { grid, mode, out })
}

pub fn run(args: ExperimentArgs) -> anyhow::Result<()> {
    let g = grid_run(&args)?;
    if args.status {
        return crate::grid_status::show(&g);
    }
    if let Some(cell) = &args.cell {
        return run_cell(&g, cell);
    }
    if args.slurm.slurm {
        let submit = crate::slurm::GridSubmit {
            grid_path: &args.grid,
            jobs: args.jobs,
            t_max: args.t_max,
            mode: args.mode,
        };
        return crate::slurm::submit_grid(&g, &submit, &args.slurm);
    }
    run_local(g, &args)
}

/// The grid on this machine, `--jobs` runs at a time, until every run is done, one fails
/// or a signal stops it (the runs checkpoint and resume next time).
fn run_local(g: GridRun, args: &ExperimentArgs) -> anyhow::Result<()> {
    let GridRun { grid, mode, out } = g;
    let jobs = prepare(&grid, &args.grid, &out)?;
    let threads = (args.jobs >= 2).then_some(1);
    // On SIGINT/SIGTERM the runs get SIGTERM (they checkpoint) and resume next time.
    let stop = Shutdown::new();
    stop.install_signal_handlers(SecondSignal::Count)
        .context("installing the signal handlers")?;
    let (mut todo, done): (Vec<Job>, Vec<Job>) =
        jobs.into_iter().partition(|j| settle(j) != RunState::Done);
    todo.reverse(); // pop() takes them in grid order
    let mut progress = Progress::new(&todo, done.len(), args.quiet);
    progress.say(&format!(
        "grid {} ({:?}): {} runs, {} already done, {} to run, {} at a time, in {}",
        grid.name,
        mode,
        progress.total,
        progress.done,
        todo.len(),
        args.jobs,
        out.display()
    ));
    let mut running: Vec<Running> = Vec::new();
    let mut widened: Vec<Start> = Vec::new();
    loop {
        let stopping = stop.is_requested();
        while !stopping && running.len() < args.jobs as usize {
            let next = widened.pop().or_else(|| {
                let job = todo.pop()?;
                // The last one, with a core to spare: on two threads from the start.
                let spare = todo.is_empty() && cores_busy(&running) + WIDE <= args.jobs as usize;
                let threads = if spare { Some(WIDE) } else { threads };
                Some(Start {
                    job,
                    threads,
                    started: None,
                })
            });
            let Some(next) = next else { break };
            running.push(start(next, mode)?);
        }
        if running.is_empty() {
            break;
        }
        if !stopping && todo.is_empty() && widened.is_empty() {
            widen_tail(&mut running, args.jobs as usize);
        }
        widened.extend(reap(&mut running, &mut progress, stopping)?);
        progress.print(&running, false);
        stop.sleep(Duration::from_millis(200));
    }
    progress.print(&running, true);
    if !progress.quiet && progress.tty {
        eprintln!();
    }
    grid_outcome(&grid.name, &out, &progress, &stop)
}

/// Spawns one run of the grid, in a process group of its own.
fn start(s: Start, mode: Mode) -> anyhow::Result<Running> {
    let steps_at_start = last_eval(&s.job.dir).map_or(0, |m| m.env_steps);
    let child = spawn(&s.job, mode, s.threads, true)?;
    Ok(Running {
        job: s.job,
        child,
        started: s.started.unwrap_or_else(Instant::now),
        steps_at_start,
        signalled: false,
        threads: s.threads,
        widening: false,
    })
}

/// The cores the running runs take: their threads, and [`WIDE`] for one stopped to be
/// widened (a run without `--threads` counts [`WIDE`], the most a run takes).
fn cores_busy(running: &[Running]) -> usize {
    running
        .iter()
        .map(|r| {
            if r.widening {
                WIDE
            } else {
                r.threads.unwrap_or(WIDE)
            }
        })
        .sum()
}

/// The grid's tail: nothing left to start and a core idle. A one-thread run that has
/// evaluated since it started and has enough steps left gets SIGTERM (it checkpoints and
/// exits); [`reap`] hands it back to be resumed on [`WIDE`] threads. The one with the most
/// steps left goes first.
fn widen_tail(running: &mut [Running], jobs: usize) {
    let mut idle = jobs.saturating_sub(cores_busy(running));
    if idle == 0 {
        return; // most of the tail: no run's metrics are read
    }
    // (steps left, run) for the runs that can widen: one read of each one's metrics.
    let mut order: Vec<(u64, usize)> = (0..running.len())
        .filter_map(|i| {
            let r = &running[i];
            if r.threads != Some(1) || r.widening || r.signalled {
                return None;
            }
            let steps = last_eval(&r.job.dir).map_or(0, |m| m.env_steps);
            let left = r.job.t_max.saturating_sub(steps);
            // It has evaluated since it started, so its signal handlers are in place.
            let ready = steps > r.steps_at_start;
            (ready && left as f64 >= WIDEN_MIN_LEFT * r.job.t_max as f64).then_some((left, i))
        })
        .collect();
    order.sort_by_key(|&(left, _)| std::cmp::Reverse(left));
    for (_, i) in order {
        if idle == 0 {
            break;
        }
        let r = &mut running[i];
        crate::launch::send_signal(&r.child, libc::SIGTERM);
        r.widening = true;
        idle -= 1;
    }
}

/// The grid's last word: stopped by a signal, runs failed, or all done.
fn grid_outcome(
    name: &str,
    out: &Path,
    progress: &Progress,
    stop: &Shutdown,
) -> anyhow::Result<()> {
    if let Some(sig) = stop.signal() {
        bail!(
            "stopped by {}: {} of {} runs done; rerun the same command to continue",
            signal_name(sig),
            progress.done,
            progress.total
        );
    }
    if !progress.failed.is_empty() {
        bail!(
            "{} run(s) failed (see experiment.log in each): {}",
            progress.failed.len(),
            progress.failed.join(", ")
        );
    }
    progress.say(&format!(
        "grid {name}: all {} runs done in {}; `fairgne report {}` writes the tables and figures",
        progress.total,
        out.display(),
        out.display()
    ));
    Ok(())
}

/// `--cell ROW/sSEED`: that one cell in the foreground, through the same `spawn` and `DONE`
/// rule as the grid. Its config is the one written when the grid was prepared (submitted):
/// array tasks running side by side only read.
fn run_cell(g: &GridRun, cell: &str) -> anyhow::Result<()> {
    let jobs = plan(&g.grid, &g.out);
    let Some(job) = jobs.iter().find(|j| j.cell() == cell) else {
        let names: Vec<String> = jobs.iter().map(Job::cell).collect();
        bail!(
            "--cell {cell}: the grid has no such cell (its cells: {})",
            names.join(", ")
        );
    };
    let (row, cfg) = g
        .grid
        .rows
        .iter()
        .find(|(r, _)| r.name == job.row)
        .context("the cell's row")?;
    let written = std::fs::read_to_string(&job.config).ok();
    if written
        .and_then(|t| TrainConfig::from_toml(&t).ok())
        .as_ref()
        != Some(cfg)
    {
        bail!(
            "--cell {cell}: {} is missing or is not row `{}` of the grid as it is now; \
             prepare the grid again (`fairgne experiment … --slurm` or without --cell)",
            job.config.display(),
            row.name
        );
    }
    if settle(job) == RunState::Done {
        eprintln!(
            "fairgne: cell {cell} is done already ({})",
            job.dir.display()
        );
        return Ok(());
    }
    // Observed, not forwarded: the signal that stops the cell reaches its run as well.
    let stop = Shutdown::new();
    stop.install_signal_handlers(SecondSignal::Count)
        .context("installing the signal handlers")?;
    let threads = match std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .and_then(|v| v.parse::<u32>().ok())
    {
        Some(n) if n >= 2 => None,
        _ => Some(1),
    };
    let started = Instant::now();
    let mut child = spawn(job, g.mode, threads, false)?;
    let marker = crate::grid_status::mark_running(&job.dir)?;
    let status = child.wait().context("waiting for the cell's run")?;
    drop(marker);
    if mark_done(job, status)? {
        eprintln!("fairgne: {}", finished_line(job, started));
        return Ok(());
    }
    bail!(
        "cell {cell} ended ({status}) before t_max; see {}",
        job.dir.join("experiment.log").display()
    )
}

/// Writes `DONE` into the cell's folder if its run exited 0 at t_max; whether it did.
fn mark_done(job: &Job, status: std::process::ExitStatus) -> anyhow::Result<bool> {
    let steps = last_eval(&job.dir).map_or(0, |m| m.env_steps);
    if !(status.success() && steps >= job.t_max) {
        return Ok(false);
    }
    std::fs::write(job.dir.join(DONE), format!("{steps}\n"))
        .with_context(|| format!("marking {} done", job.dir.display()))?;
    Ok(true)
}

/// Collects the runs that ended; forwards a stop request to the rest. Returns the runs
/// stopped by [`widen_tail`] that checkpointed, to be resumed on [`WIDE`] threads.
fn reap(
    running: &mut Vec<Running>,
    progress: &mut Progress,
    stopping: bool,
) -> anyhow::Result<Vec<Start>> {
    let mut widened = Vec::new();
    let mut i = 0;
    while i < running.len() {
        let r = &mut running[i];
        if stopping && !r.signalled {
            // Once: a launcher takes a second signal as "exit now, skip the flush". A run
            // that is widening has had its SIGTERM already.
            if !r.widening {
                crate::launch::send_signal(&r.child, libc::SIGTERM);
            }
            r.signalled = true;
        }
        let Some(status) = r.child.try_wait().context("waiting for a run")? else {
            i += 1;
            continue;
        };
        let r = running.swap_remove(i);
        let steps = last_eval(&r.job.dir).map_or(0, |m| m.env_steps);
        let gained = steps.saturating_sub(r.steps_at_start);
        progress.steps_this_session += gained;
        progress.left_steps = progress.left_steps.saturating_sub(gained);
        if mark_done(&r.job, status)? {
            progress.done += 1;
            progress.say(&finished_line(&r.job, r.started));
        } else if r.widening
            && status.code() == Some(128 + libc::SIGTERM)
            && run_state(&r.job.dir) == RunState::Resumable
        {
            if !stopping {
                progress.say(&format!(
                    "resuming {} s{} on {WIDE} threads (a core is idle) from {steps} env steps",
                    r.job.row, r.job.seed
                ));
                widened.push(Start {
                    job: r.job,
                    threads: Some(WIDE),
                    started: Some(r.started),
                });
            }
        } else if !stopping {
            let what = format!("{} s{} ({status})", r.job.row, r.job.seed);
            progress.say(&format!(
                "run {what} failed: see {}",
                r.job.dir.join("experiment.log").display()
            ));
            progress.failed.push(what);
        }
    }
    Ok(widened)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{Grid, Resolved, resolve};

    fn grid(text: &str) -> anyhow::Result<Resolved> {
        let g: Grid = toml::from_str(text)?;
        resolve(g, Path::new("experiments/x.toml"), &[])
    }

    #[test]
    fn rows_merge_their_overrides_into_the_config() {
        let g = grid(
            "seeds = [1, 2]\nt_max = 5000\n[[row]]\nname = \"a\"\nconfig = \"fair-gne-tau-0.85\"\n\
             set = { dual = { tau = 0.6 }, run = { eval_every = 1000 } }\n\
             [[row]]\nname = \"b\"\nconfig = \"gini-10\"\nseeds = [3]\nt_max = 200\n",
        )
        .unwrap();
        assert_eq!(g.name, "x");
        assert_eq!(g.mode, Mode::InProcess);
        let (a, ca) = &g.rows[0];
        assert_eq!(a.seeds.as_deref(), Some(&[1, 2][..]));
        assert_eq!(
            (ca.dual.tau, ca.run.eval_every, ca.run.t_max),
            (0.6, 1000, 5000)
        );
        assert_eq!(ca.dual.eta, 0.01, "keys not set keep the config's value");
        let (b, cb) = &g.rows[1];
        assert_eq!(b.seeds.as_deref(), Some(&[3][..]));
        assert_eq!(cb.run.t_max, 200);
    }

    #[test]
    fn bad_grids_are_refused_naming_the_key() {
        let err = |text: &str| format!("{:#}", grid(text).unwrap_err());
        let e = err("seeds = [1]\nbogus = 2\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\n");
        assert!(e.contains("unknown field `bogus`"), "{e}");
        let e = err("seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\nsed = [1]\n");
        assert!(e.contains("unknown field `sed`"), "{e}");
        let e = err("seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\nbaseline = \"b\"\n");
        assert!(
            e.contains("row[0].baseline") && e.contains("`b` is not another row"),
            "{e}"
        );
        let e = err("seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\nbaseline = \"a\"\n");
        assert!(e.contains("row[0].baseline"), "{e}");
        let e = err("seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"nope\"\n");
        assert!(
            e.contains("row[0]")
                && e.contains("no recipe, built-in config or file is called `nope`"),
            "{e}"
        );
        let e = err("seeds = []\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\n");
        assert!(
            e.contains("row[0].seeds") && e.contains("at least one seed"),
            "{e}"
        );
        let e = err("seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\nseeds = []\n");
        assert!(e.contains("row[0].seeds"), "{e}");
        let e = err("seeds = [1, 1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\n");
        assert!(e.contains("appears twice"), "{e}");
        let e = err("seeds = [1]\n[[row]]\nname = \"a/b\"\nconfig = \"qmix\"\n");
        assert!(e.contains("row[0].name"), "{e}");
        let e = err("seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\n\
             [[row]]\nname = \"a\"\nconfig = \"qmix\"\n");
        assert!(e.contains("row[1].name") && e.contains("twice"), "{e}");
        let e = err("seeds = [1]\nrow = []\n");
        assert!(e.contains("at least one [[row]]"), "{e}");
        let e = err(
            "seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\nset = { qmix = { learning_rate = 1 } }\n",
        );
        assert!(e.contains("row[0]") && e.contains("learning_rate"), "{e}");
        let e = err(
            "seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\nset = { dual = { tau = 2.0 } }\n",
        );
        assert!(e.contains("row[0]") && e.contains("tau"), "{e}");
        let e = err("seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\npaper = \"nope\"\n");
        assert!(e.contains("row[0].paper") && e.contains("nope"), "{e}");
    }

    #[test]
    fn the_shipped_grids_resolve() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 4, "{n} grids in {}", dir.display());
        let t = load(&dir.join("paper-table1.toml"), &[]).unwrap();
        assert_eq!(t.rows.len(), 7);
        assert!(
            t.rows
                .iter()
                .all(|(r, c)| r.seeds.as_deref() == Some(&[1, 2, 3][..])
                    && c.run.t_max == 700_000
                    && c.qmix.truncation_as_terminal)
        );
    }
}
