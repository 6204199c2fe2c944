//! `fairgne experiment GRID --status`: each cell's state, from its run folder and, where it
//! answers, from `squeue` (the array tasks of the grid's batch script).
//!
//! A cell is `done` (DONE in its folder), `running` (an array task of the grid runs it, or
//! its `experiment.task` marker names a live process), `pending` (queued, or not started)
//! or `failed` (a folder whose run ended before t_max and that nothing runs now).

use std::path::{Path, PathBuf};

use anyhow::Context as _;

use crate::grid::{DONE, GridRun, Job, last_eval, plan};
use crate::slurm::{Queued, grid_script, grid_tasks, script_cells, squeue};

/// Written into a cell's folder while `fairgne experiment --cell` runs it:
/// `HOST PID SLURM_TASK` (`-` outside Slurm).
pub const TASK_MARKER: &str = "experiment.task";

/// Removes the marker when the cell's run ends.
pub struct RunningMarker(PathBuf);

impl Drop for RunningMarker {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

fn slurm_task() -> Option<String> {
    let job = std::env::var("SLURM_ARRAY_JOB_ID").ok()?;
    let index = std::env::var("SLURM_ARRAY_TASK_ID").ok()?;
    Some(format!("{job}_{index}"))
}

pub fn mark_running(dir: &Path) -> anyhow::Result<RunningMarker> {
    let path = dir.join(TASK_MARKER);
    let text = format!(
        "{} {} {}\n",
        hostname(),
        std::process::id(),
        slurm_task().unwrap_or_else(|| "-".into())
    );
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(RunningMarker(path))
}

/// A cell's state.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CellState {
    Done,
    /// Its array task (if known).
    Running(Option<String>),
    /// The run ended before t_max; the last line of its log.
    Failed(String),
    /// Queued as this array task, or not started.
    Pending(Option<String>),
}

impl CellState {
    fn name(&self) -> &'static str {
        match self {
            CellState::Done => "done",
            CellState::Running(_) => "running",
            CellState::Failed(_) => "failed",
            CellState::Pending(_) => "pending",
        }
    }
}

/// Whether the marker in `dir` names a process that still runs the cell: its Slurm task is
/// in the queue (when the queue answered), or its pid lives (on this host, outside Slurm).
fn marker_live(dir: &Path, tasks: Option<&[Queued]>) -> Option<Option<String>> {
    let text = std::fs::read_to_string(dir.join(TASK_MARKER)).ok()?;
    let mut f = text.split_whitespace();
    let (host, pid, task) = (f.next()?, f.next()?, f.next()?);
    if task != "-" {
        let live = tasks.is_none_or(|t| t.iter().any(|q| q.id() == task && q.is_running()));
        return live.then(|| Some(task.to_string()));
    }
    let pid: u32 = pid.parse().ok()?;
    let alive = host == hostname() && Path::new(&format!("/proc/{pid}")).exists();
    alive.then_some(None)
}

fn last_log_line(dir: &Path) -> String {
    let text = std::fs::read_to_string(dir.join("experiment.log")).unwrap_or_default();
    text.lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("(empty log)")
        .trim()
        .to_string()
}

/// The state of one cell; `queued`: the grid's array task for it, if the queue lists one.
fn cell_state(job: &Job, queued: Option<&Queued>, tasks: Option<&[Queued]>) -> CellState {
    if job.dir.join(DONE).exists() {
        return CellState::Done;
    }
    match queued {
        Some(q) if q.is_running() => return CellState::Running(Some(q.id())),
        Some(q) => return CellState::Pending(Some(q.id())),
        None => {}
    }
    if let Some(task) = marker_live(&job.dir, tasks) {
        return CellState::Running(task);
    }
    if job.dir.join("experiment.log").exists() {
        return CellState::Failed(last_log_line(&job.dir));
    }
    CellState::Pending(None)
}

/// Every cell of the grid with its state, in the grid's order.
pub fn cell_states(g: &GridRun, queue: Option<&[Queued]>) -> Vec<(Job, CellState)> {
    let tasks = queue.map(|q| grid_tasks(&g.out, q));
    let cells = std::fs::read_to_string(grid_script(&g.out))
        .map(|t| script_cells(&t))
        .unwrap_or_default();
    let queued_for = |job: &Job| -> Option<Queued> {
        let tasks = tasks.as_deref()?;
        tasks
            .iter()
            .find(|q| q.index.and_then(|i| cells.get(i)) == Some(&job.cell()))
            .cloned()
    };
    plan(&g.grid, &g.out)
        .into_iter()
        .map(|job| {
            let st = cell_state(&job, queued_for(&job).as_ref(), tasks.as_deref());
            (job, st)
        })
        .collect()
}

/// One line of the table: cell, state, env steps, and the task or the last log line.
fn line(job: &Job, st: &CellState, width: usize) -> String {
    let steps = last_eval(&job.dir).map_or(0, |m| m.env_steps);
    let steps = format!("{steps}/{}", job.t_max);
    let what = match st {
        CellState::Done => String::new(),
        CellState::Running(Some(t)) | CellState::Pending(Some(t)) => format!("job {t}"),
        CellState::Running(None) | CellState::Pending(None) => String::new(),
        CellState::Failed(l) => l.clone(),
    };
    let cell = job.cell();
    format!("{cell:<width$}  {:<7}  {steps:>15}  {what}", st.name())
        .trim_end()
        .to_string()
}

pub fn show(g: &GridRun) -> anyhow::Result<()> {
    let queue = squeue();
    let states = cell_states(g, queue.as_deref());
    let width = states
        .iter()
        .map(|(j, _)| j.cell().len())
        .max()
        .unwrap_or(4);
    let count = |name: &str| states.iter().filter(|(_, s)| s.name() == name).count();
    println!(
        "grid {} in {}: {} done, {} running, {} failed, {} pending{}",
        g.grid.name,
        g.out.display(),
        count("done"),
        count("running"),
        count("failed"),
        count("pending"),
        if queue.is_some() {
            ""
        } else {
            " (squeue did not answer: from the run folders only)"
        }
    );
    println!("{:<width$}  {:<7}  {:>15}", "cell", "state", "env steps");
    for (job, st) in &states {
        println!("{}", line(job, st, width));
    }
    Ok(())
}
