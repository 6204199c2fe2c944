//! A grid's runs read back: each run folder's evaluations (`metrics.jsonl`), the rows they
//! belong to, and the per-run statistics the report's tables and the plots are made of.

use std::path::Path;

use anyhow::Context as _;
use fairgne_config::{Shaping, TrainConfig};
use fairgne_learner::run::METRICS;
use fairgne_learner::trainer::EvalMetrics;

use crate::grid::{DONE, Grid};
use crate::paper::{PaperRow, paper_row};
use crate::stats::mean;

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

/// Constraint satisfaction of one evaluation, recomputed from its episodes by the one rule
/// (`constraint::meets`: F(w_T) ≥ τ with some work done). Runs that kept no episodes fall
/// back to their own figure.
pub fn constraint_sat(m: &EvalMetrics) -> f64 {
    let e = &m.eval;
    if e.final_jfi.is_empty() || e.workloads.len() != e.final_jfi.len() {
        return m.constraint_sat;
    }
    e.tally(m.lambda_now, m.tau, 0.0).constraint_sat()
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
    if m.eval.final_jfi.is_empty() || m.eval.workloads.len() != m.eval.final_jfi.len() {
        return f64::NAN;
    }
    m.eval.tally(m.lambda_now, m.tau, eps).kkt_sat()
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

pub(crate) fn read_run(dir: &Path, seed: u64) -> anyhow::Result<Option<RunData>> {
    let path = dir.join(METRICS);
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    let mut evals = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let m: EvalMetrics = serde_json::from_str(line)
            .with_context(|| format!("{} line {}", path.display(), i + 1))?;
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

/// Reads the grid folder: every row with the runs that have written an evaluation.
pub fn load(dir: &Path) -> anyhow::Result<(String, Vec<RowData>)> {
    let grid_path = dir.join("grid.toml");
    let text = std::fs::read_to_string(&grid_path).with_context(|| {
        format!(
            "reading {} (is this a `fairgne experiment` folder?)",
            grid_path.display()
        )
    })?;
    let grid: Grid =
        toml::from_str(&text).with_context(|| format!("grid {}", grid_path.display()))?;
    let name = grid.name.clone().unwrap_or_else(|| {
        dir.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    });
    let mut rows = Vec::new();
    for row in &grid.row {
        let cfg_path = dir.join("configs").join(format!("{}.toml", row.name));
        let cfg_text = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("reading {}", cfg_path.display()))?;
        let cfg = TrainConfig::from_toml(&cfg_text)
            .with_context(|| format!("config {}", cfg_path.display()))?;
        let kind = match cfg.shaping {
            Shaping::FairGne | Shaping::FairGnePenalty => Kind::FairGne,
            Shaping::None | Shaping::Gini { .. } => Kind::Fixed,
        };
        let seeds = row.seeds.clone().unwrap_or_else(|| grid.seeds.clone());
        let mut runs = Vec::new();
        for seed in seeds {
            let run_dir = dir.join(&row.name).join(format!("s{seed}"));
            if let Some(r) = read_run(&run_dir, seed)? {
                runs.push(r);
            }
        }
        // A row with finished runs is summarised by those alone: an unfinished run's
        // "final" evaluation is from earlier in training (it is listed as left out).
        let unfinished = runs.iter().filter(|r| !r.done).count();
        let left_out = if unfinished < runs.len() {
            runs.retain(|r| r.done);
            unfinished
        } else {
            0
        };
        rows.push(RowData {
            left_out,
            baseline: row.baseline.clone(),
            name: row.name.clone(),
            label: row.label().to_string(),
            kind,
            paper: row.paper.as_deref().map(paper_row).transpose()?,
            t_max: cfg.run.t_max,
            runs,
        });
    }
    Ok((name, rows))
}

/// A metric's name and how to read it from an evaluation.
pub type Metric = (&'static str, fn(&EvalMetrics) -> f64);
