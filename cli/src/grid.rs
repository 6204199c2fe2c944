//! A grid file and its cells: the rows with their resolved configs, each (row, seed) cell's
//! run folder and state (`DONE`, resumable, fresh), and the grid's output folder prepared.
//! Read by the local runner (`experiment`), Slurm (`slurm`), `--status` (`grid_status`)
//! and the report.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use fairgne_config::TrainConfig;
use fairgne_config::recipe::{Override, Request};
use fairgne_learner::run::CHECKPOINT;
use fairgne_learner::trainer::EvalMetrics;
use serde::{Deserialize, Serialize};

/// Marker written into a run folder once its `fairgne train` exited 0.
pub const DONE: &str = "DONE";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    InProcess,
    Distributed,
}

/// A grid file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// The grid's name (default: the file's stem); names the default output folder.
    pub name: Option<String>,
    /// Seeds of every row (a row may name its own).
    pub seeds: Vec<u64>,
    /// Env steps of every run (default: each config's run.t_max).
    pub t_max: Option<u64>,
    #[serde(default)]
    pub mode: Option<Mode>,
    /// `[[row]]` tables.
    pub row: Vec<Row>,
}

/// One row: a config and what is changed in it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Row {
    /// Folder name and key of the row in the report.
    pub name: String,
    /// What the report calls it (default: `name`).
    pub label: Option<String>,
    /// A recipe, a built-in config, or a TOML file (relative to the grid file); or none,
    /// and the recipe of `algo` and `formulation` (as `fairgne train --algo … --formulation …`).
    pub config: Option<String>,
    /// The backbone of the row's recipe: qmix, mappo or ippo.
    pub algo: Option<String>,
    /// constraint, paper or none.
    pub formulation: Option<String>,
    /// τ (as `fairgne train --tau`).
    pub tau: Option<f64>,
    /// Overrides, merged key by key into the config (`set.dual.tau = 0.5`).
    #[serde(default)]
    pub set: toml::Table,
    pub seeds: Option<Vec<u64>>,
    pub t_max: Option<u64>,
    /// The row of the paper's Table 1 to set beside this one (`experiments/paper-table1.csv`).
    pub paper: Option<String>,
    /// Another row of the grid this one is compared with in the report's ablation table
    /// (Welch's t-test per metric): the row without the ingredient this one adds.
    pub baseline: Option<String>,
}

impl Row {
    pub fn label(&self) -> &str {
        self.label.as_deref().unwrap_or(&self.name)
    }
}

/// A grid with every row's config resolved.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub name: String,
    pub mode: Mode,
    pub rows: Vec<(Row, TrainConfig)>,
}

/// A folder-safe name: letters, digits, `.`, `_`, `-`.
pub(crate) fn check_name(key: &str, name: &str) -> anyhow::Result<()> {
    let ok = !name.is_empty()
        && name != "."
        && name != ".."
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if !ok {
        bail!("`{key}` must be letters, digits, '.', '_' or '-', got {name:?}");
    }
    Ok(())
}

/// A row's request: its recipe keys and `set`, then the command line's `--set` (every row).
fn row_request(row: &Row, key: &str, extra: &[Override]) -> anyhow::Result<Request> {
    let named = |what: &'static str| move |e: String| anyhow::anyhow!("`{key}.{what}`: {e}");
    let mut set = Override::from_table(&row.set, &format!("{key}.set"));
    set.extend_from_slice(extra);
    Ok(Request {
        config: row.config.clone(),
        algo: (row.algo.as_deref())
            .map(crate::flags::parse_algo)
            .transpose()
            .map_err(named("algo"))?,
        formulation: (row.formulation.as_deref())
            .map(crate::flags::parse_formulation)
            .transpose()
            .map_err(named("formulation"))?,
        tau: row
            .tau
            .map(crate::flags::check_tau)
            .transpose()
            .map_err(named("tau"))?,
        set,
        origin: key.to_string(),
    })
}

/// Reads and checks a grid file: every row's config resolved and validated.
/// `set`: the command line's `--set`, applied to every row after its own.
pub fn load(path: &Path, set: &[Override]) -> anyhow::Result<Resolved> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let grid: Grid = toml::from_str(&text).with_context(|| format!("grid {}", path.display()))?;
    resolve(grid, path, set).with_context(|| format!("grid {}", path.display()))
}

pub(crate) fn resolve(grid: Grid, path: &Path, set: &[Override]) -> anyhow::Result<Resolved> {
    let name = match &grid.name {
        Some(n) => n.clone(),
        None => path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "grid".into()),
    };
    check_name("name", &name)?;
    if grid.row.is_empty() {
        bail!("`row`: a grid needs at least one [[row]]");
    }
    let grid_dir = path.parent().unwrap_or(Path::new("."));
    let mut seen = BTreeSet::new();
    let mut rows = Vec::new();
    let names: BTreeSet<String> = grid.row.iter().map(|r| r.name.clone()).collect();
    for (i, mut row) in grid.row.into_iter().enumerate() {
        let key = format!("row[{i}]");
        check_name(&format!("{key}.name"), &row.name)?;
        if !seen.insert(row.name.clone()) {
            bail!("`{key}.name`: row `{}` appears twice", row.name);
        }
        let seeds = row.seeds.clone().unwrap_or_else(|| grid.seeds.clone());
        if seeds.is_empty() {
            bail!("`{key}.seeds` (or the grid's `seeds`): at least one seed is needed");
        }
        if seeds.iter().collect::<BTreeSet<_>>().len() != seeds.len() {
            bail!("`{key}.seeds`: a seed appears twice in {seeds:?}");
        }
        row.seeds = Some(seeds);
        let mut cfg = row_request(&row, &key, set)?
            .resolve(grid_dir)
            .with_context(|| format!("`{key}` ({})", row.name))?
            .config;
        if let Some(t) = row.t_max.or(grid.t_max) {
            cfg.run.t_max = t;
        }
        cfg.validate()
            .with_context(|| format!("`{key}` ({})", row.name))?;
        if let Some(b) = &row.baseline
            && (!names.contains(b) || b == &row.name)
        {
            bail!("`{key}.baseline`: `{b}` is not another row of the grid");
        }
        if let Some(p) = &row.paper {
            crate::paper::paper_row(p).with_context(|| format!("`{key}.paper`"))?;
        }
        rows.push((row, cfg));
    }
    Ok(Resolved {
        name,
        mode: grid.mode.unwrap_or(Mode::InProcess),
        rows,
    })
}

/// One run of the grid (a cell: a row at one seed).
#[derive(Debug, Clone)]
pub(crate) struct Job {
    pub(crate) row: String,
    pub(crate) seed: u64,
    pub(crate) dir: PathBuf,
    pub(crate) config: PathBuf,
    pub(crate) t_max: u64,
}

impl Job {
    /// The cell's name, `ROW/sSEED` (its folder under the grid's).
    pub(crate) fn cell(&self) -> String {
        format!("{}/s{}", self.row, self.seed)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum RunState {
    Done,
    Resumable,
    Fresh,
}

pub(crate) fn run_state(dir: &Path) -> RunState {
    if dir.join(DONE).exists() {
        RunState::Done
    } else if dir.join(CHECKPOINT).exists() {
        RunState::Resumable
    } else {
        RunState::Fresh
    }
}

/// A cell's state, a run that reached its t_max without its `DONE` (stopped between its
/// last evaluation and the marker) marked done now: resuming it would have nothing to do.
pub(crate) fn settle(job: &Job) -> RunState {
    let state = run_state(&job.dir);
    let steps = last_eval(&job.dir).map_or(0, |m| m.env_steps);
    if state == RunState::Resumable
        && steps >= job.t_max
        && std::fs::write(job.dir.join(DONE), format!("{steps}\n")).is_ok()
    {
        return RunState::Done;
    }
    state
}

/// The last evaluation written into a run folder, if any.
pub fn last_eval(dir: &Path) -> Option<EvalMetrics> {
    let text =
        fairgne_learner::run::read_metrics_file(&fairgne_learner::run::metrics_file(dir)?).ok()?;
    let line = text.lines().rev().find(|l| !l.trim().is_empty())?;
    serde_json::from_str(line).ok()
}

/// Writes `grid.toml` and the rows' resolved configs; refuses an output folder whose runs
/// were made with other configs.
pub(crate) fn prepare(grid: &Resolved, grid_path: &Path, out: &Path) -> anyhow::Result<Vec<Job>> {
    let configs = out.join("configs");
    std::fs::create_dir_all(&configs).with_context(|| format!("creating {}", configs.display()))?;
    std::fs::copy(grid_path, out.join("grid.toml"))
        .with_context(|| format!("copying the grid into {}", out.display()))?;
    for (row, cfg) in &grid.rows {
        let config = configs.join(format!("{}.toml", row.name));
        let text = cfg.to_toml();
        if let Ok(old) = std::fs::read_to_string(&config)
            && TrainConfig::from_toml(&old).ok().as_ref() != Some(cfg)
            && std::fs::read_dir(out.join(&row.name)).is_ok_and(|mut d| d.next().is_some())
        {
            bail!(
                "row `{}` in {} was run with another config ({}); use another --out or remove that row's folder",
                row.name,
                out.display(),
                config.display()
            );
        }
        std::fs::write(&config, text).with_context(|| format!("writing {}", config.display()))?;
    }
    Ok(plan(grid, out))
}

/// The grid's cells in the order they run, writing nothing. Seed-major: an interrupted grid
/// has every row at its first seeds.
pub(crate) fn plan(grid: &Resolved, out: &Path) -> Vec<Job> {
    let configs = out.join("configs");
    let mut jobs = Vec::new();
    let most = grid
        .rows
        .iter()
        .map(|(r, _)| r.seeds.as_ref().map_or(0, Vec::len))
        .max();
    for k in 0..most.unwrap_or(0) {
        for (row, cfg) in &grid.rows {
            let Some(&seed) = row.seeds.as_deref().unwrap_or_default().get(k) else {
                continue;
            };
            jobs.push(Job {
                row: row.name.clone(),
                seed,
                dir: out.join(&row.name).join(format!("s{seed}")),
                config: configs.join(format!("{}.toml", row.name)),
                t_max: cfg.run.t_max,
            });
        }
    }
    jobs
}

/// A grid as the command line gives it: resolved, with `--t-max` applied, its mode and its
/// output folder.
pub(crate) struct GridRun {
    pub(crate) grid: Resolved,
    pub(crate) mode: Mode,
    pub(crate) out: PathBuf,
}
