//! `fairgne report DIR`: the tables, statistics and figures of an experiment grid, or the
//! summary and curves of one run.
//!
//! A grid folder (`fairgne experiment`): reads `DIR/grid.toml`, each row's config
//! (`DIR/configs/<row>.toml`, or a run's own `config.toml`) and every run folder
//! (`DIR/<row>/s<seed>/` or `DIR/runs/<row>/s<seed>/`), and writes `table.md`, `runs.csv`,
//! `comparisons.csv`, `curves.png` and `tradeoff.png`. A run folder (`fairgne train`):
//! `summary.md` and `curves.png` (`run_folder.rs`). Into DIR, or `--out`. Every number
//! comes from the evaluations the runs wrote, per evaluation episode where it matters
//! (constraint and KKT satisfaction, by the one rule of `core::constraint`).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use fairgne_hospital::N_AGENTS;
use fairgne_learner::trainer::EvalMetrics;

use crate::rundata::{
    GridData, Input, Kind, Metric, RowData, RunData, Summary, constraint_sat, detect, idle_share,
    is_idle_run, kkt_at, load_grid,
};
use crate::stats::{cohens_d, mean, std, welch};

mod run_folder;

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// A run folder (`fairgne train --run-dir`) or a grid's output folder
    /// (`fairgne experiment --out`).
    dir: PathBuf,
    /// Where to write the report (default: DIR).
    #[arg(long)]
    out: Option<PathBuf>,
    /// KKT tolerances ε (on λ·|τ − F(w_T)|) to show beside the runs' own.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0.1,0.5,2.0",
        allow_negative_numbers = true
    )]
    kkt_eps: Vec<f64>,
    /// Evaluations averaged in the "last evaluations" columns.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..))]
    last: u64,
}

/// One line of `comparisons.csv`.
#[derive(Debug, Clone)]
pub struct Comparison {
    pub row: String,
    pub baseline: String,
    pub metric: &'static str,
    pub mean_row: f64,
    pub mean_baseline: f64,
    pub t: f64,
    pub df: f64,
    pub p: f64,
    pub alpha: f64,
    pub significant: bool,
    pub cohens_d: f64,
}

/// Welch's t-test of every Fair-GNE row against every fixed-penalty row, on the final
/// success and the final JFI of each seed; Bonferroni over the comparisons of one metric
/// (α = 0.05 / their number; the paper uses 0.05 / 3 = 0.0167 for three).
pub fn comparisons(rows: &[RowData]) -> Vec<Comparison> {
    let metrics: [Metric; 2] = [("success", |m| m.success), ("jfi", |m| m.jfi)];
    // Rows without a run yet (an unfinished grid) are left out, and not counted in α.
    let with_runs = |k: Kind| -> Vec<&RowData> {
        rows.iter()
            .filter(|r| r.kind == k && !r.runs.is_empty())
            .collect()
    };
    let (fair, fixed) = (with_runs(Kind::FairGne), with_runs(Kind::Fixed));
    let m = (fair.len() * fixed.len()).max(1);
    let alpha = 0.05 / m as f64;
    let mut out = Vec::new();
    for (metric, f) in metrics {
        for a in &fair {
            for b in &fixed {
                out.push(compare(a, b, metric, f, alpha));
            }
        }
    }
    out
}

/// The ablation: every row that names a `baseline` against that row, by Welch's t-test on
/// the final evaluation's success, JFI, constraint satisfaction and idle share of each seed;
/// Bonferroni over the ablation's comparisons of one metric.
pub fn ablation(rows: &[RowData]) -> Vec<Comparison> {
    let metrics: [Metric; 4] = [
        ("success", |m| m.success),
        ("jfi", |m| m.jfi),
        ("constraint_sat", constraint_sat),
        ("idle", idle_share),
    ];
    let pairs: Vec<(&RowData, &RowData)> = rows
        .iter()
        .filter(|r| !r.runs.is_empty())
        .filter_map(|r| {
            let b = rows.iter().find(|b| Some(&b.name) == r.baseline.as_ref())?;
            (!b.runs.is_empty()).then_some((r, b))
        })
        .collect();
    let alpha = 0.05 / pairs.len().max(1) as f64;
    let mut out = Vec::new();
    for (metric, f) in metrics {
        for &(a, b) in &pairs {
            out.push(compare(a, b, metric, f, alpha));
        }
    }
    out
}

/// Welch's t-test of `a`'s final-evaluation `metric` against `b`'s, one value per seed.
fn compare(
    a: &RowData,
    b: &RowData,
    metric: &'static str,
    f: fn(&EvalMetrics) -> f64,
    alpha: f64,
) -> Comparison {
    let finals = |r: &RowData| -> Vec<f64> { r.runs.iter().map(|run| f(run.last())).collect() };
    let (xa, xb) = (finals(a), finals(b));
    let w = welch(&xa, &xb);
    let (t, df, p) = w.map_or((f64::NAN, f64::NAN, f64::NAN), |w| (w.t, w.df, w.p));
    Comparison {
        row: a.name.clone(),
        baseline: b.name.clone(),
        metric,
        mean_row: mean(&xa),
        mean_baseline: mean(&xb),
        t,
        df,
        p,
        alpha,
        significant: p < alpha,
        cohens_d: cohens_d(&xa, &xb),
    }
}

fn pm(x: &[f64]) -> String {
    if x.is_empty() {
        return "–".into();
    }
    if x.len() == 1 {
        return format!("{:.2}", x[0]);
    }
    format!("{:.2} ± {:.2}", mean(x), std(x))
}

fn paper_pm(v: (f64, Option<f64>)) -> String {
    match v {
        (m, _) if m.is_nan() => "–".into(),
        (m, Some(s)) => format!("{m:.2} ± {s:.2}"),
        (m, None) => format!("{m:.2}"),
    }
}

fn opt(v: Option<f64>) -> String {
    v.map_or("–".into(), |x| format!("{x:.2}"))
}

fn num(x: f64) -> String {
    if x.is_nan() {
        "nan".into()
    } else if x.is_infinite() {
        if x > 0.0 { "inf".into() } else { "-inf".into() }
    } else {
        format!("{x:.4}")
    }
}

fn seeds_cell(r: &RowData) -> String {
    let done = r.runs.iter().filter(|x| x.done).count();
    let seeds: Vec<String> = r.runs.iter().map(|x| x.seed.to_string()).collect();
    let mut s = seeds.join(", ");
    if r.left_out > 0 {
        let _ = write!(s, " ({} unfinished left out)", r.left_out);
    }
    if done < r.runs.len() {
        let least = r.runs.iter().map(|x| x.last().env_steps).min().unwrap_or(0);
        let _ = write!(
            s,
            " ({done} finished; ≥ {}k of {}k steps)",
            least / 1000,
            r.t_max / 1000
        );
    }
    s
}

fn col(r: &RowData, f: impl Fn(&RunData) -> f64) -> Vec<f64> {
    r.runs.iter().map(f).collect()
}

/// `table.md`: the paper's table with ours beside it, the last evaluations, who does the
/// work, KKT at several ε, and the significance tests.
pub fn table_md(
    grid: &GridData,
    cmp: &[Comparison],
    abl: &[Comparison],
    kkt_eps: &[f64],
    last: u64,
) -> String {
    let mut s = String::new();
    let (name, rows) = (&grid.name, &grid.rows[..]);
    let runs: usize = rows.iter().map(|r| r.runs.len()).sum();
    let done: usize = rows
        .iter()
        .map(|r| r.runs.iter().filter(|x| x.done).count())
        .sum();
    let _ = writeln!(s, "# {name}\n");
    let _ = writeln!(
        s,
        "{runs} runs with evaluations, {done} finished. Mean ± sample std (n − 1) over seeds. \
         \"paper\" columns: the paper's Table 1 (`experiments/paper-table1.csv`).\n"
    );
    if !grid.waiting.is_empty() {
        let _ = writeln!(s, "No evaluation yet: {}.\n", grid.waiting.join(", "));
    }
    write_final(&mut s, rows);
    let _ = writeln!(s, "## Mean of the last {last} evaluations\n");
    let _ = writeln!(
        s,
        "| row | success | JFI | λ | constraint sat | idle | KKT sat |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for r in rows.iter().filter(|r| !r.runs.is_empty()) {
        let f = |g: fn(&Summary) -> f64| pm(&col(r, |x| g(&Summary::mean_of(x.last_n(last)))));
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} |",
            r.label,
            f(|m| m.success),
            f(|m| m.jfi),
            f(|m| m.lambda),
            f(|m| m.constraint_sat),
            f(|m| m.idle),
            f(|m| m.kkt_sat)
        );
    }
    write_workloads(&mut s, rows);
    write_kkt(&mut s, rows, kkt_eps, last);
    write_comparisons(&mut s, rows, cmp);
    write_ablation(&mut s, rows, abl);
    s
}

/// The final evaluation of every row beside the paper's, and what the columns mean.
fn write_final(s: &mut String, rows: &[RowData]) {
    let _ = writeln!(s, "## Final evaluation, ours beside the paper\n");
    let _ = writeln!(
        s,
        "| row | seeds | success | paper | JFI | paper | λ | paper | constraint sat | paper | idle | idle seeds | KKT sat | paper |"
    );
    let _ = writeln!(
        s,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for r in rows.iter().filter(|r| !r.runs.is_empty()) {
        let f = |g: fn(&Summary) -> f64| pm(&col(r, |x| g(&Summary::of(x.last()))));
        let p = r.paper.as_ref();
        let idle_seeds = r.runs.iter().filter(|x| is_idle_run(x)).count();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {idle_seeds} of {} | {} | {} |",
            r.label,
            seeds_cell(r),
            f(|m| m.success),
            p.map_or("–".into(), |p| paper_pm(p.success)),
            f(|m| m.jfi),
            p.map_or("–".into(), |p| paper_pm(p.jfi)),
            f(|m| m.lambda),
            p.map_or("–".into(), |p| paper_pm(p.lambda)),
            f(|m| m.constraint_sat),
            p.map_or("–".into(), |p| opt(p.constraint_sat)),
            f(|m| m.idle),
            r.runs.len(),
            f(|m| m.kkt_sat),
            p.map_or("–".into(), |p| opt(p.kkt_sat)),
        );
    }
    let kkt0 = rows
        .iter()
        .flat_map(|r| r.runs.first())
        .map(|x| x.last().tau)
        .next()
        .unwrap_or(0.85);
    let _ = writeln!(
        s,
        "\nsuccess and JFI: the evaluation's episodes (success rate, mean final F(w_T)), played \
         at ε = `run.eval_epsilon` (0.1, the paper's) by QMIX rows and sampled from the policy \
         by MAPPO/IPPO rows (`ppo.eval_policy`); λ: mean over the training episodes since the previous evaluation; constraint \
         sat: share of episodes with F(w_T) ≥ τ and some work done (Σw_T > 0: an idle team is \
         not fair, though F(0) = 1; τ = the row's, {kkt0} for fixed-penalty rows); idle: share \
         of episodes that ended with Σw_T = 0; idle seeds: seeds with at least half their final \
         episodes idle; KKT sat: share with λ·|τ − F(w_T)| ≤ the run's `kkt_epsilon` (0.1).\n"
    );
}

fn write_workloads(s: &mut String, rows: &[RowData]) {
    let _ = writeln!(
        s,
        "\n## Who does the work: mean final workload w_T per agent (final evaluation)\n"
    );
    let head: Vec<String> = (0..N_AGENTS).map(|a| format!("agent {a}")).collect();
    let _ = writeln!(
        s,
        "| row | {} | share of agent 0 / 1 / 2 | JFI |",
        head.join(" | ")
    );
    let _ = writeln!(s, "|---|{}---|---|", "---|".repeat(N_AGENTS));
    for r in rows.iter().filter(|r| !r.runs.is_empty()) {
        let w: Vec<Vec<f64>> = (0..N_AGENTS)
            .map(|a| col(r, |x| x.last().workloads[a]))
            .collect();
        let total: f64 = w.iter().map(|x| mean(x)).sum();
        let shares: Vec<String> = w
            .iter()
            .map(|x| {
                if total > 0.0 {
                    format!("{:.0} %", 100.0 * mean(x) / total)
                } else {
                    "–".into()
                }
            })
            .collect();
        let cells: Vec<String> = w.iter().map(|x| pm(x)).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} |",
            r.label,
            cells.join(" | "),
            shares.join(" / "),
            pm(&col(r, |x| x.last().jfi))
        );
    }
}

fn write_kkt(s: &mut String, rows: &[RowData], kkt_eps: &[f64], last: u64) {
    let _ = writeln!(
        s,
        "\n## KKT satisfaction at several tolerances ε (λ·|τ − F(w_T)| ≤ ε; the paper gives no ε)\n"
    );
    let head: Vec<String> = kkt_eps
        .iter()
        .map(|e| format!("ε = {e} (final) | ε = {e} (last {last})"))
        .collect();
    let _ = writeln!(s, "| row | {} |", head.join(" | "));
    let _ = writeln!(s, "|---|{}", "---|---|".repeat(kkt_eps.len()));
    for r in rows.iter().filter(|r| !r.runs.is_empty()) {
        let cells: Vec<String> = kkt_eps
            .iter()
            .map(|&e| {
                let fin = pm(&col(r, |x| kkt_at(x.last(), e)));
                let avg = pm(&col(r, |x| {
                    mean(
                        &x.last_n(last)
                            .iter()
                            .map(|m| kkt_at(m, e))
                            .collect::<Vec<_>>(),
                    )
                }));
                format!("{fin} | {avg}")
            })
            .collect();
        let _ = writeln!(s, "| {} | {} |", r.label, cells.join(" | "));
    }
}

fn write_comparisons(s: &mut String, rows: &[RowData], cmp: &[Comparison]) {
    let alpha = cmp.first().map_or(0.05, |c| c.alpha);
    let _ = writeln!(
        s,
        "\n## Fair-GNE against the fixed penalties: Welch's t-test on the final evaluation\n"
    );
    let _ = writeln!(
        s,
        "Each Fair-GNE row against each fixed-penalty row, per metric; Bonferroni over the \
         comparisons of a metric: α = 0.05 / {} = {alpha:.4}. d: Cohen's d (pooled std). \
         **bold**: p < α. A test needs at least two seeds in each row (else nan).\n",
        (0.05 / alpha).round()
    );
    write_tests(s, rows, cmp);
}

/// The ablation table: which ingredient moved which number (rows with a `baseline`).
fn write_ablation(s: &mut String, rows: &[RowData], abl: &[Comparison]) {
    if abl.is_empty() {
        return;
    }
    let alpha = abl[0].alpha;
    let _ = writeln!(
        s,
        "\n## Ablation: each row against its baseline (Welch's t-test on the final evaluation)\n"
    );
    let _ = writeln!(
        s,
        "Each row that names a `baseline` in the grid adds one ingredient to it. Bonferroni \
         over the ablation's comparisons of a metric: α = 0.05 / {} = {alpha:.4}. **bold**: \
         p < α.\n",
        (0.05 / alpha).round()
    );
    write_tests(s, rows, abl);
}

fn write_tests(s: &mut String, rows: &[RowData], cmp: &[Comparison]) {
    let label = |n: &str| {
        rows.iter()
            .find(|r| r.name == n)
            .map_or(n.to_string(), |r| r.label.clone())
    };
    let _ = writeln!(
        s,
        "| row | baseline | metric | mean | baseline mean | t | df | p | d |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for c in cmp {
        let p = if c.significant {
            format!("**{}**", num(c.p))
        } else {
            num(c.p)
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.2} | {:.2} | {} | {} | {p} | {} |",
            label(&c.row),
            label(&c.baseline),
            c.metric,
            c.mean_row,
            c.mean_baseline,
            num(c.t),
            num(c.df),
            num(c.cohens_d)
        );
    }
}

pub fn runs_csv(rows: &[RowData]) -> String {
    let mut s =
        String::from("row,seed,env_steps,success,jfi,lambda,constraint_sat,kkt_sat,wall_s,idle\n");
    for r in rows {
        for run in &r.runs {
            let m = run.last();
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{:.1},{}",
                r.name,
                run.seed,
                m.env_steps,
                m.success,
                m.jfi,
                m.lambda,
                constraint_sat(m),
                m.kkt_sat,
                m.wall_s,
                idle_share(m)
            );
        }
    }
    s
}

pub fn comparisons_csv(cmp: &[Comparison]) -> String {
    let mut s = String::from("row,baseline,metric,t,df,p,alpha,significant,cohens_d\n");
    for c in cmp {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{}",
            c.row,
            c.baseline,
            c.metric,
            num(c.t),
            num(c.df),
            num(c.p),
            num(c.alpha),
            c.significant,
            num(c.cohens_d)
        );
    }
    s
}

pub fn run(args: ReportArgs) -> anyhow::Result<()> {
    for &e in &args.kkt_eps {
        if !(e.is_finite() && e >= 0.0) {
            bail!("--kkt-eps: each ε must be a number >= 0, got {e}");
        }
    }
    let input = detect(&args.dir)?;
    let out = args.out.clone().unwrap_or_else(|| args.dir.clone());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let written = match input {
        Input::Run => run_folder::report(&args.dir, &out, &args.kkt_eps)?,
        Input::Grid => grid_report(&args, &out)?,
    };
    println!("wrote {} to {}", written.join(", "), out.display());
    Ok(())
}

/// Writes `text` to `out/file`.
pub(crate) fn write_file(out: &Path, file: &str, text: &str) -> anyhow::Result<()> {
    let p = out.join(file);
    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
}

/// A grid's report: the tables, the CSVs and the figures; the names of the files written.
fn grid_report(args: &ReportArgs, out: &Path) -> anyhow::Result<Vec<&'static str>> {
    let grid = load_grid(&args.dir)?;
    if grid.rows.is_empty() {
        bail!(
            "no run in {} has written an evaluation yet",
            args.dir.display()
        );
    }
    let cmp = comparisons(&grid.rows);
    let abl = ablation(&grid.rows);
    let table = table_md(&grid, &cmp, &abl, &args.kkt_eps, args.last);
    write_file(out, "table.md", &table)?;
    write_file(out, "runs.csv", &runs_csv(&grid.rows))?;
    let all: Vec<Comparison> = cmp.iter().chain(&abl).cloned().collect();
    write_file(out, "comparisons.csv", &comparisons_csv(&all))?;
    crate::plots::curves(&grid.rows, &out.join("curves.png"))?;
    crate::plots::tradeoff(&grid.rows, &out.join("tradeoff.png"))?;
    Ok(vec![
        "table.md",
        "runs.csv",
        "comparisons.csv",
        "curves.png",
        "tradeoff.png",
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper::{paper_row, paper_rows};

    /// One evaluation with no episodes kept, λ = 2, τ = 0.8 and the given constraint_sat.
    fn eval_fixture(constraint_sat: f64) -> EvalMetrics {
        let text = r#"{"env_steps":1,"episodes":1,"updates":0,"success":0,"jfi":0,"lambda":2,
            "lambda_now":2,"lambda_version":1,"tau":0.8,"constraint_sat":CSAT,"kkt_sat":0,
            "return":0,"length":0,"epsilon":0,"train_episodes":0,"train_success":0,"train_jfi":0,
            "train_return":0,"train_length":0,"loss":0,"grad_norm":0,"updates_per_s":0,
            "env_steps_per_s":0,"wall_s":0}"#;
        serde_json::from_str(&text.replace("CSAT", &constraint_sat.to_string())).unwrap()
    }

    #[test]
    fn the_papers_table_is_complete() {
        let rows = paper_rows();
        assert_eq!(rows.len(), 7);
        let r = paper_row("fair-gne-tau-0.85").unwrap();
        assert_eq!(
            (r.success, r.jfi, r.lambda),
            ((0.86, Some(0.05)), (0.89, Some(0.09)), (19.0, Some(0.4)))
        );
        assert_eq!((r.constraint_sat, r.kkt_sat), (Some(0.88), Some(0.95)));
        let g = paper_row("gini-10").unwrap();
        assert_eq!((g.lambda, g.constraint_sat), ((10.0, None), None));
        assert!(format!("{:#}", paper_row("x").unwrap_err()).contains("gini-0"));
    }

    #[test]
    fn kkt_is_recomputed_from_the_episodes() {
        let mut m = eval_fixture(0.0);
        assert!(kkt_at(&m, 0.1).is_nan(), "no episodes kept: unknown, not 0");
        // λ·|τ − F| = 2·{0.0, 0.1, 0.3, 0.8} = {0, 0.2, 0.6, 1.6}.
        m.eval.final_jfi = vec![0.8, 0.7, 0.5, 0.0];
        m.eval.workloads = vec![[1, 1, 1], [2, 1, 1], [3, 1, 0], [4, 0, 0]];
        assert_eq!(kkt_at(&m, 0.1), 0.25);
        assert_eq!(kkt_at(&m, 0.5), 0.5);
        assert_eq!(kkt_at(&m, 2.0), 1.0);
    }

    #[test]
    fn an_idle_episode_never_counts_as_meeting_tau() {
        let mut m = eval_fixture(0.75);
        // No episodes kept: the run's own figure, idle unknown.
        assert_eq!(constraint_sat(&m), 0.75);
        assert!(idle_share(&m).is_nan());
        // F = 1 with no work (idle), F = 1 with work, F = 0.9 with work, F = 0.5.
        m.eval.final_jfi = vec![1.0, 1.0, 0.9, 0.5];
        m.eval.workloads = vec![[0, 0, 0], [2, 2, 2], [3, 2, 2], [4, 0, 0]];
        assert_eq!(constraint_sat(&m), 0.5, "the idle end is a violation");
        assert_eq!(idle_share(&m), 0.25);
        let run = RunData {
            seed: 1,
            done: true,
            evals: vec![m.clone()],
        };
        assert!(!is_idle_run(&run));
        m.eval.workloads = vec![[0, 0, 0], [0, 0, 0], [3, 2, 2], [4, 0, 0]];
        assert!(is_idle_run(&RunData {
            evals: vec![m],
            ..run
        }));
    }
}
