//! Slurm: the `sbatch`/`squeue` plumbing, and `fairgne experiment GRID --slurm`, which
//! writes the grid as one array batch script (`OUT/slurm/grid.sbatch`, one array index per
//! cell not done) and submits it. Each array task runs `fairgne experiment GRID --cell
//! ROW/sSEED` under `srun`: the local grid's code path for that one cell.
//!
//! Signals: Slurm signals every process of a job step itself (scancel, the time limit,
//! preemption, `--signal`), so nothing started by a Slurm script forwards a signal: each
//! process stops on its own (a run checkpoints) and its parent waits for it. A forwarded
//! signal would be the run's second, which means "exit now, no checkpoint".

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context as _, bail};

use crate::grid::{GridRun, Job, Mode, RunState, settle};

/// Seconds before the time limit at which Slurm sends SIGTERM (`--signal`), so a run
/// checkpoints before it is killed.
pub const SIGNAL_BEFORE_END_S: u32 = 120;

/// The `sbatch` options a user sets for their site (grids and training runs alike).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SbatchArgs {
    /// With --slurm: the partition (`#SBATCH --partition`) [default: the site's].
    #[arg(long, requires = "slurm")]
    pub partition: Option<String>,
    /// With --slurm: the time limit per job or array task (`#SBATCH --time`, e.g. 04:00:00).
    #[arg(long, requires = "slurm")]
    pub time: Option<String>,
    /// With --slurm: CPUs per task (`#SBATCH --cpus-per-task`) [default: 1 for a grid cell].
    #[arg(long, requires = "slurm", value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub cpus_per_task: Option<u32>,
    /// With --slurm: memory per node (`#SBATCH --mem`, e.g. 4G).
    #[arg(long, requires = "slurm")]
    pub mem: Option<String>,
    /// With --slurm: the account to charge (`#SBATCH --account`).
    #[arg(long, requires = "slurm")]
    pub account: Option<String>,
    /// With --slurm: one more `#SBATCH` option, as sbatch takes it (`--sbatch-arg=--qos=long`);
    /// repeatable, written after the others (so it overrides them).
    #[arg(
        long = "sbatch-arg",
        value_name = "ARG",
        allow_hyphen_values = true,
        requires = "slurm"
    )]
    pub sbatch_arg: Vec<String>,
}

/// `fairgne experiment … --slurm [--dry-run]` and the sbatch options.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct GridSlurmArgs {
    /// Submit the cells not done as one Slurm array job (`sbatch`), `--jobs` at a time.
    #[arg(long)]
    pub slurm: bool,
    /// With --slurm: only write the batch script (OUT/slurm/grid.sbatch), to edit and submit.
    #[arg(long, requires = "slurm")]
    pub dry_run: bool,
    #[command(flatten)]
    pub sbatch: SbatchArgs,
}

impl SbatchArgs {
    /// The `#SBATCH` lines of the site options, checked to be one line each.
    pub fn directives(&self) -> anyhow::Result<Vec<String>> {
        let mut out = Vec::new();
        let mut add = |flag: &str, v: &Option<String>| -> anyhow::Result<()> {
            if let Some(v) = v {
                one_word(flag, v)?;
                out.push(format!("--{flag}={v}"));
            }
            Ok(())
        };
        add("partition", &self.partition)?;
        add("time", &self.time)?;
        add("mem", &self.mem)?;
        add("account", &self.account)?;
        for a in &self.sbatch_arg {
            if !a.starts_with('-') || a.contains(['\n', '\r']) {
                bail!("--sbatch-arg takes one sbatch option such as --qos=long, got {a:?}");
            }
            out.push(a.clone());
        }
        Ok(out.into_iter().map(|d| format!("#SBATCH {d}")).collect())
    }
}

fn one_word(flag: &str, v: &str) -> anyhow::Result<()> {
    if v.is_empty() || v.chars().any(|c| c.is_whitespace() || c.is_control()) {
        bail!("--{flag} must be one word, got {v:?}");
    }
    Ok(())
}

/// `name` found on PATH.
fn on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// The Slurm client command `name`, or an error that names it and what to do.
pub fn require(name: &str) -> anyhow::Result<PathBuf> {
    on_path(name).with_context(|| {
        format!(
            "--slurm needs Slurm's `{name}` on PATH, and it is not there (PATH={}); run this on \
             the cluster's login node (perhaps after `module load slurm`), or use --dry-run to \
             only write the batch script",
            std::env::var("PATH").unwrap_or_default()
        )
    })
}

/// Submits `script` with `sbatch --parsable`; the job id. sbatch's own message on refusal.
pub fn sbatch(script: &Path) -> anyhow::Result<String> {
    let exe = require("sbatch")?;
    let out = Command::new(&exe)
        .arg("--parsable")
        .arg(script)
        .output()
        .with_context(|| format!("running {}", exe.display()))?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() {
        bail!(
            "sbatch refused {} ({}): {}",
            script.display(),
            out.status,
            stderr.trim()
        );
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    // `--parsable` prints `JOBID` or `JOBID;CLUSTER`.
    let id = stdout
        .trim()
        .split(';')
        .next()
        .unwrap_or_default()
        .to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!("sbatch printed no job id: {stdout:?} {stderr:?}");
    }
    Ok(id)
}

/// One array task (or plain job) that `squeue` lists.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Queued {
    /// The array job's id (the job's own for a plain job).
    pub job: String,
    /// The array index, if any.
    pub index: Option<usize>,
    /// PENDING, RUNNING, COMPLETING, …
    pub state: String,
    /// The batch script's path as submitted.
    pub command: String,
}

impl Queued {
    /// `JOB_INDEX` (or `JOB`), as scancel and sacct name it.
    pub fn id(&self) -> String {
        match self.index {
            Some(i) => format!("{}_{i}", self.job),
            None => self.job.clone(),
        }
    }

    pub fn is_running(&self) -> bool {
        matches!(
            self.state.as_str(),
            "RUNNING" | "COMPLETING" | "CONFIGURING"
        )
    }
}

/// The user's jobs as `squeue` lists them, one line per array task; `None` when there is no
/// squeue or it does not answer (no controller).
pub fn squeue() -> Option<Vec<Queued>> {
    let exe = on_path("squeue")?;
    let out = Command::new(exe)
        .args(["--noheader", "--array", "--me", "--format=%F|%K|%T|%o"])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    Some(parse_squeue(&String::from_utf8_lossy(&out.stdout)))
}

fn parse_squeue(text: &str) -> Vec<Queued> {
    text.lines()
        .filter_map(|l| {
            let mut f = l.trim().splitn(4, '|');
            let (job, index, state, command) = (f.next()?, f.next()?, f.next()?, f.next()?);
            Some(Queued {
                job: job.to_string(),
                index: index.parse().ok(),
                state: state.to_string(),
                command: command.to_string(),
            })
        })
        .collect()
}

/// Where a grid's batch script lives.
pub fn grid_script(out: &Path) -> PathBuf {
    out.join("slurm").join("grid.sbatch")
}

/// What `fairgne experiment` was given beside the grid, for the array tasks' command line.
pub struct GridSubmit<'a> {
    pub grid_path: &'a Path,
    pub jobs: u32,
    pub t_max: Option<u64>,
    pub mode: Option<Mode>,
}

/// The cells of a grid script, in array-index order (the `cells=( … )` block it was
/// written with, or edited to).
pub fn script_cells(text: &str) -> Vec<String> {
    text.lines()
        .skip_while(|l| l.trim() != "cells=(")
        .skip(1)
        .take_while(|l| l.trim() != ")")
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect()
}

/// The array tasks of this grid's script still queued or running.
pub fn grid_tasks(out: &Path, queue: &[Queued]) -> Vec<Queued> {
    let script = grid_script(out);
    let script = std::fs::canonicalize(&script).unwrap_or(script);
    queue
        .iter()
        .filter(|q| Path::new(&q.command) == script)
        .cloned()
        .collect()
}

/// `fairgne experiment GRID --slurm`: prepares the grid folder as a local grid does, writes
/// the array script for the cells not done and, unless `--dry-run`, submits it.
pub fn submit_grid(g: &GridRun, s: &GridSubmit, args: &GridSlurmArgs) -> anyhow::Result<()> {
    let site = args.sbatch.directives()?;
    let queue = if args.dry_run {
        squeue()
    } else {
        require("sbatch")?;
        Some(squeue().context(
            "`squeue` did not answer: is the Slurm controller up? (it is asked whether the \
             grid is already queued)",
        )?)
    };
    if let Some(q) = &queue {
        refuse_if_queued(&g.out, q)?;
    }
    let jobs = crate::grid::prepare(&g.grid, s.grid_path, &g.out)?;
    let todo: Vec<&Job> = jobs
        .iter()
        .filter(|j| settle(j) != RunState::Done)
        .collect();
    if todo.is_empty() {
        eprintln!(
            "fairgne: every cell of grid {} is done ({}); nothing to submit",
            g.grid.name,
            g.out.display()
        );
        return Ok(());
    }
    let out =
        std::fs::canonicalize(&g.out).with_context(|| format!("resolving {}", g.out.display()))?;
    let text = grid_script_text(g, s, &out, &todo, &site, args.sbatch.cpus_per_task)?;
    let script = grid_script(&out);
    std::fs::create_dir_all(out.join("slurm")).context("creating the slurm folder")?;
    std::fs::write(&script, text).with_context(|| format!("writing {}", script.display()))?;
    if args.dry_run {
        eprintln!(
            "fairgne: wrote {} ({} cells); submit it with `sbatch {}`",
            script.display(),
            todo.len(),
            script.display()
        );
        return Ok(());
    }
    let id = sbatch(&script)?;
    eprintln!(
        "fairgne: submitted grid {} as Slurm array job {id}: {} cells, {} at a time, \
         logs in {}; `fairgne experiment {} --out {} --status` shows each cell",
        g.grid.name,
        todo.len(),
        s.jobs,
        out.join("slurm").display(),
        s.grid_path.display(),
        out.display()
    );
    println!("{id}");
    Ok(())
}

fn refuse_if_queued(out: &Path, queue: &[Queued]) -> anyhow::Result<()> {
    let mine = grid_tasks(out, queue);
    if let Some(first) = mine.first() {
        let ids: Vec<String> = mine.iter().map(Queued::id).collect();
        bail!(
            "the grid in {} is already queued or running as Slurm job {} ({}); wait for it, \
             or `scancel {}`, before submitting it again",
            out.display(),
            first.job,
            ids.join(", "),
            first.job
        );
    }
    Ok(())
}

fn grid_script_text(
    g: &GridRun,
    s: &GridSubmit,
    out: &Path,
    todo: &[&Job],
    site: &[String],
    cpus: Option<u32>,
) -> anyhow::Result<String> {
    let exe = std::env::current_exe().context("locating the fairgne executable")?;
    let grid = std::fs::canonicalize(s.grid_path)
        .with_context(|| format!("resolving {}", s.grid_path.display()))?;
    let mut cmd = vec![
        shell_word(&exe.display().to_string()),
        "experiment".into(),
        shell_word(&grid.display().to_string()),
        "--out".into(),
        shell_word(&out.display().to_string()),
        "--cell".into(),
        "\"$cell\"".into(),
    ];
    if let Some(m) = s.mode {
        let m = if m == Mode::InProcess {
            "in-process"
        } else {
            "distributed"
        };
        cmd.extend(["--mode".into(), m.into()]);
    }
    if let Some(t) = s.t_max {
        cmd.extend(["--t-max".into(), t.to_string()]);
    }
    let logs = out.join("slurm");
    let mut t = String::new();
    t += "#!/bin/bash\n";
    t += &format!(
        "# Written by `fairgne experiment {} --slurm`: grid {} as one Slurm array job, one\n\
         # task per cell not done at submission (the list below; array index = position).\n\
         # Each task runs that cell as a local grid would, resuming from its checkpoint.\n\
         # Edit the #SBATCH lines for your site and submit with `sbatch {}`.\n",
        s.grid_path.display(),
        g.grid.name,
        grid_script(out).display()
    );
    t += &format!("#SBATCH --job-name=fairgne-{}\n", g.grid.name);
    t += &format!("#SBATCH --array=0-{}%{}\n", todo.len() - 1, s.jobs);
    t += "#SBATCH --ntasks=1\n";
    t += &format!("#SBATCH --cpus-per-task={}\n", cpus.unwrap_or(1));
    t += &format!("#SBATCH --output={}/%A_%a.out\n", logs.display());
    // A requeued task (preemption) adds to its output instead of replacing it.
    t += "#SBATCH --open-mode=append\n";
    t += &format!(
        "# SIGTERM to the cell's processes {SIGNAL_BEFORE_END_S} s before the time limit: it \
         checkpoints.\n#SBATCH --signal=TERM@{SIGNAL_BEFORE_END_S}\n"
    );
    for d in site {
        t += d;
        t += "\n";
    }
    t += "\nset -euo pipefail\n";
    t += "# Site set-up (modules, environment) goes here, e.g. `module load gcc`.\n\n";
    t += "cells=(\n";
    for j in todo {
        t += &format!("  {}\n", j.cell());
    }
    t += ")\ncell=${cells[$SLURM_ARRAY_TASK_ID]}\n";
    t += &format!("exec srun --ntasks=1 {}\n", cmd.join(" "));
    Ok(t)
}

/// `s` quoted for bash where it needs it.
pub fn shell_word(s: &str) -> String {
    let plain = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,@%".contains(c));
    if plain {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squeue_lines_parse_into_array_tasks() {
        let q = parse_squeue(
            "12|0|RUNNING|/g/slurm/grid.sbatch\n12|3|PENDING|/g/slurm/grid.sbatch\n7|N/A|RUNNING|/x.sh\n",
        );
        assert_eq!(q.len(), 3);
        assert_eq!((q[0].id(), q[0].is_running()), ("12_0".to_string(), true));
        assert_eq!((q[1].id(), q[1].is_running()), ("12_3".to_string(), false));
        assert_eq!((q[2].id(), q[2].index), ("7".to_string(), None));
    }

    #[test]
    fn a_script_gives_back_its_cells_in_index_order() {
        let text =
            "#!/bin/bash\nset -e\ncells=(\n  a/s1\n  # b/s1 taken out by hand\n  b/s2\n)\ncell=x\n";
        assert_eq!(script_cells(text), ["a/s1", "b/s2"]);
    }

    #[test]
    fn site_options_are_one_line_each() {
        let mut a = SbatchArgs {
            partition: Some("gpu".into()),
            time: Some("01:00:00".into()),
            sbatch_arg: vec!["--qos=long".into()],
            ..SbatchArgs::default()
        };
        assert_eq!(
            a.directives().unwrap(),
            [
                "#SBATCH --partition=gpu",
                "#SBATCH --time=01:00:00",
                "#SBATCH --qos=long"
            ]
        );
        a.partition = Some("gpu\n#SBATCH --x".into());
        assert!(format!("{:#}", a.directives().unwrap_err()).contains("--partition"));
        a.partition = None;
        a.sbatch_arg = vec!["qos=long".into()];
        assert!(format!("{:#}", a.directives().unwrap_err()).contains("--sbatch-arg"));
    }

    #[test]
    fn shell_words_are_quoted_only_when_needed() {
        assert_eq!(shell_word("/a/b-c_d.toml"), "/a/b-c_d.toml");
        assert_eq!(shell_word("/a b/it's"), "'/a b/it'\\''s'");
    }
}
