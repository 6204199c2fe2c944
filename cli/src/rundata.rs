//! Runs read back: a run folder (`config.toml` + `metrics.jsonl`, what `fairgne train`
//! writes) or a grid's (`grid.toml` and its rows' run folders), the rows they belong to,
//! and the per-run statistics the report's tables and the plots are made of.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use fairgne_config::{AlgorithmKind, Shaping, TrainConfig};
use fairgne_core::constraint::Tally;
use fairgne_learner::run::{CONFIG, METRICS, metrics_file, read_metrics_file};
use fairgne_learner::trainer::EvalMetrics;

use crate::grid::{DONE, Grid};
use crate::paper::{PaperRow, paper_row};
use crate::stats::{clopper_pearson_lower, mean};

/// The grid file of a `fairgne experiment` folder.
pub const GRID: &str = "grid.toml";

/// The confidence of the bound in the constraint sentence.
pub const CONFIDENCE: f64 = 0.95;

/// Whether a row's λ moves (Fair-GNE) or is a fixed penalty (QMIX is Gini λ = 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    FairGne,
    Fixed,
}

/// One run's evaluations.
#[derive(Debug, Clone)]
pub struct RunData {
    pub seed: u64,
    pub done: bool,
    pub evals: Vec<EvalMetrics>,
}

/// One row with its runs.
#[derive(Debug, Clone)]
pub struct RowData {
    pub name: String,
    pub label: String,
    pub kind: Kind,
    /// The learner (`algorithm.kind`): the figures' facets.
    pub backbone: AlgorithmKind,
    pub paper: Option<PaperRow>,
    pub t_max: u64,
    pub runs: Vec<RunData>,
    /// Unfinished runs left out because the row has finished ones.
    pub left_out: usize,
    /// The row this one is compared with in the ablation table (`baseline` in the grid).
    pub baseline: Option<String>,
}

/// The statistics of one run: the final evaluation and the mean of the last ones.
#[derive(Debug, Clone, Copy, Default)]
pub struct Summary {
    pub success: f64,
    pub jfi: f64,
    pub lambda: f64,
    pub constraint_sat: f64,
    pub kkt_sat: f64,
    pub idle: f64,
}

impl Summary {
    pub(crate) fn of(m: &EvalMetrics) -> Self {
        Self {
            success: m.success,
            jfi: m.jfi,
            lambda: m.lambda,
            constraint_sat: constraint_sat(m),
            kkt_sat: m.kkt_sat,
            idle: idle_share(m),
        }
    }

    pub(crate) fn mean_of(ms: &[EvalMetrics]) -> Self {
        let avg = |f: fn(&EvalMetrics) -> f64| mean(&ms.iter().map(f).collect::<Vec<_>>());
        Self {
            success: avg(|m| m.success),
            jfi: avg(|m| m.jfi),
            lambda: avg(|m| m.lambda),
            constraint_sat: avg(constraint_sat),
            kkt_sat: avg(|m| m.kkt_sat),
            idle: avg(idle_share),
        }
    }
}

/// How many of an evaluation's episodes met τ and held KKT at tolerance `eps`, by the one
/// rule (`EvalEpisodes::tally`: `constraint::meets` and `kkt_holds`, λ = `lambda_now`, fixed
/// during an evaluation); None when the run kept no episodes.
pub fn tally(m: &EvalMetrics, eps: f64) -> Option<Tally> {
    let e = &m.eval;
    if e.final_jfi.is_empty() || e.workloads.len() != e.final_jfi.len() {
        return None;
    }
    Some(e.tally(m.lambda_now, m.tau, eps))
}

/// Constraint satisfaction of one evaluation, recomputed from its episodes by the one rule
/// (`constraint::meets`: F(w_T) ≥ τ with some work done). Runs that kept no episodes fall
/// back to their own figure.
pub fn constraint_sat(m: &EvalMetrics) -> f64 {
    tally(m, 0.0).map_or(m.constraint_sat, |t| t.constraint_sat())
}

/// "constraint met in k of n evaluation episodes (τ = …), at least p with 95 % confidence":
/// p is the one-sided Clopper–Pearson lower bound. What `fairgne report` writes for a run
/// and `fairgne train` prints at its end.
pub fn constraint_sentence(k: u64, n: u64, tau: f64) -> String {
    let p = clopper_pearson_lower(k, n, CONFIDENCE);
    format!(
        "constraint met in {k} of {n} evaluation episodes (τ = {tau}), at least {p:.2} with \
         {:.0} % confidence",
        100.0 * CONFIDENCE
    )
}

/// The constraint sentence of one evaluation, counted by the one rule; a run that kept no
/// episodes has only its own share to show.
pub fn eval_constraint_sentence(m: &EvalMetrics) -> String {
    match tally(m, 0.0) {
        Some(t) => constraint_sentence(t.met.into(), t.episodes.into(), m.tau),
        None => format!(
            "constraint met in {:.0} % of the evaluation episodes (τ = {}; the run kept no \
             episodes to count or bound)",
            100.0 * m.constraint_sat,
            m.tau
        ),
    }
}

/// Share of an evaluation's episodes that ended with no work at all (Σw_T = 0); NaN when
/// the run kept no episodes.
pub fn idle_share(m: &EvalMetrics) -> f64 {
    let w = &m.eval.workloads;
    if w.is_empty() {
        return f64::NAN;
    }
    w.iter().filter(|w| w.iter().all(|&x| x == 0)).count() as f64 / w.len() as f64
}

/// A seed whose team stopped acting: at least half of its final evaluation's episodes idle.
pub fn is_idle_run(r: &RunData) -> bool {
    idle_share(r.last()) >= 0.5
}

/// KKT satisfaction of one evaluation recomputed at tolerance `eps` by the one rule
/// (`constraint::kkt_holds`, λ = `lambda_now`, fixed during an evaluation); NaN when the run
/// kept no episodes.
pub fn kkt_at(m: &EvalMetrics, eps: f64) -> f64 {
    tally(m, eps).map_or(f64::NAN, |t| t.kkt_sat())
}

impl RunData {
    pub fn last(&self) -> &EvalMetrics {
        self.evals
            .last()
            .expect("runs without evaluations are skipped")
    }

    pub(crate) fn last_n(&self, n: u64) -> &[EvalMetrics] {
        let k = self.evals.len().saturating_sub(n as usize);
        &self.evals[k..]
    }
}

impl RowData {
    /// The τ its evaluations were judged against (a fixed-penalty row's is its config's).
    pub fn tau(&self) -> Option<f64> {
        self.runs.first().map(|r| r.last().tau)
    }
}

/// What `fairgne report` was given.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    /// One run's folder (`fairgne train`): `config.toml` + `metrics.jsonl`.
    Run,
    /// A grid's folder (`fairgne experiment`): `grid.toml`.
    Grid,
}

/// Which kind of folder `dir` is, or an error naming what to give instead.
pub fn detect(dir: &Path) -> anyhow::Result<Input> {
    let give = "give the folder `fairgne train` or `fairgne experiment` wrote";
    if !dir.is_dir() {
        let what = if dir.exists() {
            "is not a folder"
        } else {
            "does not exist"
        };
        bail!("{} {what}: {give}", dir.display());
    }
    if dir.join(GRID).is_file() {
        return Ok(Input::Grid);
    }
    if dir.join(CONFIG).is_file() && metrics_file(dir).is_some() {
        return Ok(Input::Run);
    }
    bail!(
        "{} is neither a run folder ({CONFIG} + {METRICS}) nor a grid folder ({GRID}): {give}",
        dir.display()
    )
}

/// A run folder's evaluations, one per line of `metrics.jsonl`; None when it has written
/// none yet (or no file).
pub(crate) fn read_run(dir: &Path, seed: u64) -> anyhow::Result<Option<RunData>> {
    let Some(path) = metrics_file(dir) else {
        return Ok(None);
    };
    let text = read_metrics_file(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut evals = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let m: EvalMetrics = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not an evaluation", path.display(), i + 1))?;
        evals.push(m);
    }
    if evals.is_empty() {
        return Ok(None);
    }
    Ok(Some(RunData {
        seed,
        done: dir.join(DONE).exists(),
        evals,
    }))
}

fn read_config(path: &Path) -> anyhow::Result<TrainConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    TrainConfig::from_toml(&text).with_context(|| format!("config {}", path.display()))
}

fn kind_of(cfg: &TrainConfig) -> Kind {
    match cfg.shaping {
        Shaping::FairGne | Shaping::FairGnePenalty => Kind::FairGne,
        Shaping::None | Shaping::Gini { .. } => Kind::Fixed,
    }
}

/// What a lone run is called: its learner and its shaping.
fn run_label(cfg: &TrainConfig) -> String {
    let alg = cfg.algorithm.kind.name().to_uppercase();
    let tau = cfg.dual.tau;
    match cfg.shaping {
        Shaping::None => format!("{alg}, no shaping"),
        Shaping::Gini { lambda } => format!("{alg}, Gini λ = {lambda}"),
        Shaping::FairGne => format!("{alg}, Fair-GNE τ = {tau}"),
        Shaping::FairGnePenalty => format!("{alg}, Fair-GNE (violation only) τ = {tau}"),
    }
}

/// One run folder (`fairgne train`'s) as a row of one run, with its config.
pub fn load_run(dir: &Path) -> anyhow::Result<(RowData, TrainConfig)> {
    let cfg = read_config(&dir.join(CONFIG))?;
    let Some(run) = read_run(dir, cfg.run.seed)? else {
        bail!(
            "{}: no evaluation yet (a run writes one every run.eval_every = {} env steps); \
             report it once it has",
            dir.join(METRICS).display(),
            cfg.run.eval_every
        );
    };
    let name = dir
        .canonicalize()
        .ok()
        .and_then(|d| d.file_name().map(|s| s.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "run".into());
    let row = RowData {
        name,
        label: run_label(&cfg),
        kind: kind_of(&cfg),
        backbone: cfg.algorithm.kind,
        paper: None,
        t_max: cfg.run.t_max,
        runs: vec![run],
        left_out: 0,
        baseline: None,
    };
    Ok((row, cfg))
}

/// A grid read back: its name, the rows with at least one evaluation, and the labels of
/// the rows without one yet.
#[derive(Debug, Clone)]
pub struct GridData {
    pub name: String,
    pub rows: Vec<RowData>,
    pub waiting: Vec<String>,
}

/// A grid's run folder: `DIR/<row>/s<seed>` as `fairgne experiment` writes it, or
/// `DIR/runs/<row>/s<seed>` as `results/collect-grid.sh` copies it.
fn run_dir(dir: &Path, row: &str, seed: u64) -> PathBuf {
    let cell = Path::new(row).join(format!("s{seed}"));
    let direct = dir.join(&cell);
    if direct.is_dir() {
        direct
    } else {
        dir.join("runs").join(cell)
    }
}

/// A row's resolved config: `DIR/configs/<row>.toml` (`fairgne experiment` writes it) or,
/// where absent, a run's own `config.toml` (every run folder has one).
fn row_config(dir: &Path, row: &str, run_dirs: &[PathBuf]) -> anyhow::Result<TrainConfig> {
    let grid_copy = dir.join("configs").join(format!("{row}.toml"));
    if grid_copy.is_file() {
        return read_config(&grid_copy);
    }
    match run_dirs
        .iter()
        .map(|d| d.join(CONFIG))
        .find(|p| p.is_file())
    {
        Some(p) => read_config(&p),
        None => bail!(
            "row `{row}`: no config: neither {} nor a {CONFIG} in its run folders",
            grid_copy.display()
        ),
    }
}

fn read_grid(dir: &Path) -> anyhow::Result<Grid> {
    let path = dir.join(GRID);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("grid {}", path.display()))
}

/// Reads the grid folder: every row with the runs that have written an evaluation.
pub fn load_grid(dir: &Path) -> anyhow::Result<GridData> {
    let grid = read_grid(dir)?;
    let name = grid.name.clone().unwrap_or_else(|| {
        dir.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    });
    let (mut rows, mut waiting) = (Vec::new(), Vec::new());
    for row in &grid.row {
        let seeds = row.seeds.clone().unwrap_or_else(|| grid.seeds.clone());
        let mut runs = Vec::new();
        let mut dirs = Vec::new();
        for seed in seeds {
            let run_dir = run_dir(dir, &row.name, seed);
            if let Some(r) = read_run(&run_dir, seed)? {
                runs.push(r);
                dirs.push(run_dir);
            }
        }
        if runs.is_empty() {
            waiting.push(row.label().to_string());
            continue;
        }
        let cfg = row_config(dir, &row.name, &dirs)?;
        rows.push(grid_row(row, &cfg, runs)?);
    }
    Ok(GridData {
        name,
        rows,
        waiting,
    })
}

fn grid_row(
    row: &crate::grid::Row,
    cfg: &TrainConfig,
    mut runs: Vec<RunData>,
) -> anyhow::Result<RowData> {
    // A row with finished runs is summarised by those alone: an unfinished run's
    // "final" evaluation is from earlier in training (it is listed as left out).
    let unfinished = runs.iter().filter(|r| !r.done).count();
    let left_out = if unfinished < runs.len() {
        runs.retain(|r| r.done);
        unfinished
    } else {
        0
    };
    Ok(RowData {
        left_out,
        baseline: row.baseline.clone(),
        name: row.name.clone(),
        label: row.label().to_string(),
        kind: kind_of(cfg),
        backbone: cfg.algorithm.kind,
        paper: row.paper.as_deref().map(paper_row).transpose()?,
        t_max: cfg.run.t_max,
        runs,
    })
}

/// A metric's name and how to read it from an evaluation.
pub type Metric = (&'static str, fn(&EvalMetrics) -> f64);
