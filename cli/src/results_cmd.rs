//! `fairgne results`: keeping committed results checkable.
//!
//! - `rederive PATH…`: rewrites the fields of `metrics.jsonl` lines that are derived from
//!   their evaluation episodes (`constraint_sat`, `kkt_sat`) by the one rule
//!   (`fairgne_core::constraint`), leaving every other byte as it was.
//! - `compare A B`: whether two runs are the same run: their evaluations, compared on what
//!   defines them (each episode's workloads, success, length and return, λ, env steps), not
//!   on derived fields or wall-clock ones.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use fairgne_learner::run::{
    CONFIG, METRICS, METRICS_GZ, metrics_file, read_metrics_file, write_metrics_file,
};
use fairgne_learner::trainer::EvalMetrics;

#[derive(Debug, clap::Args)]
pub struct ResultsArgs {
    #[command(subcommand)]
    command: ResultsCommand,
}

#[derive(Debug, clap::Subcommand)]
enum ResultsCommand {
    /// Rewrite constraint_sat and kkt_sat of every metrics.jsonl under each PATH from the
    /// lines' own episodes (the run's config.toml gives kkt_epsilon).
    Rederive {
        #[arg(required = true)]
        paths: Vec<PathBuf>,
    },
    /// Whether two run folders (or metrics.jsonl files) hold the same evaluations.
    Compare { a: PathBuf, b: PathBuf },
}

pub fn run(args: ResultsArgs) -> anyhow::Result<()> {
    match args.command {
        ResultsCommand::Rederive { paths } => rederive_all(&paths),
        ResultsCommand::Compare { a, b } => compare(&a, &b),
    }
}

/// Every `metrics.jsonl` at or below `path`, in name order.
fn metrics_files(path: &Path, out: &mut Vec<PathBuf>) -> anyhow::Result<()> {
    if path.is_file() {
        out.push(path.to_path_buf());
        return Ok(());
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("reading {}", path.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()?;
    entries.sort();
    for p in entries {
        if p.is_dir() {
            metrics_files(&p, out)?;
        } else if p
            .file_name()
            .is_some_and(|n| n == METRICS || n == METRICS_GZ)
        {
            out.push(p);
        }
    }
    Ok(())
}

fn rederive_all(paths: &[PathBuf]) -> anyhow::Result<()> {
    let mut files = Vec::new();
    for p in paths {
        metrics_files(p, &mut files)?;
    }
    let (mut changed_lines, mut changed_files, mut kept) = (0, 0, 0);
    for f in &files {
        let (n, without) = rederive(f)?;
        changed_lines += n;
        changed_files += (n > 0) as usize;
        kept += without;
    }
    eprintln!(
        "fairgne results rederive: {} files, {changed_lines} lines changed in {changed_files} of them; {kept} lines kept no episodes to rederive from (left as they are)",
        files.len()
    );
    Ok(())
}

/// Rewrites one file; returns the lines it changed and those it could not rederive.
fn rederive(file: &Path) -> anyhow::Result<(usize, usize)> {
    let text = read_metrics_file(file).with_context(|| format!("reading {}", file.display()))?;
    let eps = kkt_epsilon(file)?;
    let (mut out, mut changed, mut without) = (String::with_capacity(text.len()), 0, 0);
    for (i, line) in text.lines().enumerate() {
        let at = || format!("{} line {}", file.display(), i + 1);
        let m: EvalMetrics = serde_json::from_str(line).with_context(at)?;
        let e = &m.eval;
        let new = if e.final_jfi.is_empty() || e.workloads.len() != e.final_jfi.len() {
            without += 1;
            line.to_string()
        } else {
            let t = e.tally(m.lambda_now, m.tau, eps);
            let l = replace_field(line, "constraint_sat", m.constraint_sat, t.constraint_sat())
                .with_context(at)?;
            replace_field(&l, "kkt_sat", m.kkt_sat, t.kkt_sat()).with_context(at)?
        };
        changed += (new != line) as usize;
        out.push_str(&new);
        out.push('\n');
    }
    if changed > 0 {
        write_metrics_file(file, &out).with_context(|| format!("writing {}", file.display()))?;
    }
    Ok((changed, without))
}

/// `run.kkt_epsilon` of the run whose metrics these are (its config.toml beside them).
fn kkt_epsilon(metrics: &Path) -> anyhow::Result<f64> {
    let config = metrics.with_file_name(CONFIG);
    let text = std::fs::read_to_string(&config)
        .with_context(|| format!("reading {} (the run's kkt_epsilon)", config.display()))?;
    let cfg = fairgne_config::TrainConfig::from_toml(&text)
        .with_context(|| format!("config {}", config.display()))?;
    Ok(cfg.run.kkt_epsilon)
}

/// `line` with `"key":old` written as `"key":new`, exactly once (serde_json's own text of
/// both numbers: the line is otherwise unchanged, byte for byte).
fn replace_field(line: &str, key: &str, old: f64, new: f64) -> anyhow::Result<String> {
    let from = format!("\"{key}\":{}", serde_json::to_string(&old)?);
    if line.matches(&from).count() != 1 {
        bail!("`{from}` is not in the line exactly once");
    }
    Ok(line.replacen(
        &from,
        &format!("\"{key}\":{}", serde_json::to_string(&new)?),
        1,
    ))
}

/// What defines one evaluation: the episodes, λ and where in the run it was.
fn defining(m: &EvalMetrics) -> impl PartialEq + std::fmt::Debug + '_ {
    let e = &m.eval;
    (
        (m.env_steps, m.episodes, m.updates),
        (m.lambda_now.to_bits(), m.lambda_version, m.tau.to_bits()),
        (&e.workloads, &e.success, &e.length),
        e.ret.iter().map(|r| r.to_bits()).collect::<Vec<_>>(),
        e.final_jfi.iter().map(|f| f.to_bits()).collect::<Vec<_>>(),
    )
}

fn read_evals(path: &Path) -> anyhow::Result<Vec<EvalMetrics>> {
    let file = if path.is_dir() {
        metrics_file(path).with_context(|| format!("{} holds no {METRICS}", path.display()))?
    } else {
        path.to_path_buf()
    };
    let text = read_metrics_file(&file).with_context(|| format!("reading {}", file.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{} line {}", file.display(), i + 1))
        })
        .collect()
}

fn compare(a: &Path, b: &Path) -> anyhow::Result<()> {
    let (ea, eb) = (read_evals(a)?, read_evals(b)?);
    let n = ea.len().min(eb.len());
    let first_diff = (0..n).find(|&i| defining(&ea[i]) != defining(&eb[i]));
    if let Some(i) = first_diff {
        bail!(
            "evaluation {} (env steps {} / {}) differs: {} and {} are not the same run",
            i + 1,
            ea[i].env_steps,
            eb[i].env_steps,
            a.display(),
            b.display()
        );
    }
    if ea.len() != eb.len() {
        bail!(
            "the first {n} evaluations are equal, but {} has {} and {} has {}",
            a.display(),
            ea.len(),
            b.display(),
            eb.len()
        );
    }
    println!("{n} of {n} evaluations equal (episodes, λ, env steps)");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_field_is_replaced_once_and_nothing_else_moves() {
        let line = r#"{"tau":0.85,"constraint_sat":0.98,"kkt_sat":1.0,"x":0.98}"#;
        let got = replace_field(line, "constraint_sat", 0.98, 0.96).unwrap();
        assert_eq!(
            got,
            r#"{"tau":0.85,"constraint_sat":0.96,"kkt_sat":1.0,"x":0.98}"#
        );
        assert!(replace_field(line, "constraint_sat", 0.5, 0.4).is_err());
    }
}
