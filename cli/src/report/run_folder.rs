//! `fairgne report RUN` on one run folder (`fairgne train`'s): `summary.md`, the final
//! evaluation in a few lines, and `curves.png`, the same panels as a grid's.

use std::fmt::Write as _;
use std::path::Path;

use fairgne_config::{EvalPolicy, TrainConfig};
use fairgne_hospital::N_AGENTS;
use fairgne_learner::trainer::EvalMetrics;

use super::write_file;
use crate::rundata::{eval_constraint_sentence, kkt_at, load_run};

/// Reads the run in `dir` and writes its report into `out`; the names of the files written.
pub fn report(dir: &Path, out: &Path, kkt_eps: &[f64]) -> anyhow::Result<Vec<&'static str>> {
    let (row, cfg) = load_run(dir)?;
    let text = summary_md(&row.label, dir, &cfg, row.runs[0].last(), kkt_eps);
    write_file(out, "summary.md", &text)?;
    crate::plots::curves(std::slice::from_ref(&row), &out.join("curves.png"))?;
    Ok(vec!["summary.md", "curves.png"])
}

/// The final evaluation: who learned what, how fair, who did the work, and how often the
/// constraint was met, with its confidence bound.
fn summary_md(
    label: &str,
    dir: &Path,
    cfg: &TrainConfig,
    m: &EvalMetrics,
    kkt_eps: &[f64],
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# {label}\n");
    let played = match (cfg.algorithm.kind.is_policy_gradient(), cfg.ppo.eval_policy) {
        (false, _) => format!(
            "played at ε = {} (`run.eval_epsilon`)",
            cfg.run.eval_epsilon
        ),
        (true, EvalPolicy::Sample) => "actions sampled from the policy".into(),
        (true, EvalPolicy::Greedy) => "the policy's most probable actions".into(),
    };
    let _ = writeln!(
        s,
        "Run folder `{}`: the final evaluation, at {} of {} env steps ({} episodes, {played}).\n",
        dir.display(),
        m.env_steps,
        cfg.run.t_max,
        m.eval.final_jfi.len(),
    );
    let _ = writeln!(s, "| | |\n|---|---|");
    let _ = writeln!(
        s,
        "| algorithm | {}, shaping `{}` |",
        cfg.algorithm.kind.name(),
        cfg.shaping.name()
    );
    let _ = writeln!(s, "| τ | {} |", m.tau);
    let _ = writeln!(s, "| success | {:.2} |", m.success);
    let _ = writeln!(s, "| JFI F(w_T) | {:.2} |", m.jfi);
    let _ = writeln!(
        s,
        "| λ | {:.2} (mean over the training episodes since the previous evaluation; {:.2} \
         during it) |",
        m.lambda, m.lambda_now
    );
    let _ = writeln!(s, "| workload w_T per agent | {} |", workloads(m));
    for &e in kkt_eps {
        let _ = writeln!(
            s,
            "| KKT sat, λ·\\|τ − F(w_T)\\| ≤ {e} | {:.2} |",
            kkt_at(m, e)
        );
    }
    let mut sentence = eval_constraint_sentence(m);
    sentence[..1].make_ascii_uppercase();
    let _ = writeln!(s, "\n{sentence}.");
    s
}

/// Each agent's mean final workload and its share of the team's.
fn workloads(m: &EvalMetrics) -> String {
    let total: f64 = m.workloads.iter().sum();
    let cells: Vec<String> = (0..N_AGENTS)
        .map(|a| {
            let w = m.workloads[a];
            if total > 0.0 {
                format!("agent {a}: {w:.2} ({:.0} %)", 100.0 * w / total)
            } else {
                format!("agent {a}: {w:.2}")
            }
        })
        .collect();
    cells.join("; ")
}
