//! What a run says at its end: its final evaluation as a person reads it (success, JFI, how
//! many evaluation episodes met τ with a 95 % lower bound, λ, wall time, the command that
//! reports it) on stderr, and the same as JSON in `RUN/summary.json` (and on stdout with
//! `--json`).

use std::path::Path;
use std::time::Duration;

use anyhow::Context as _;
use fairgne_config::TrainConfig;
use fairgne_learner::trainer::EvalMetrics;
use serde::Serialize;

/// The summary's file in a run folder.
pub const SUMMARY: &str = "summary.json";

/// How the summary is shown (`--quiet`, `--json`).
#[derive(Debug, Clone, Copy)]
pub struct Output {
    pub quiet: bool,
    pub json: bool,
}

/// `summary.json`.
#[derive(Debug, Serialize)]
pub struct Summary {
    pub run_dir: String,
    pub algorithm: &'static str,
    pub shaping: &'static str,
    pub tau: f64,
    pub seed: u64,
    pub env_steps: u64,
    pub success: f64,
    pub jfi: f64,
    /// Evaluation episodes that met τ (F(w_T) ≥ τ with some work done), of `episodes`.
    pub constraint_met: u32,
    pub episodes: u32,
    pub constraint_sat: f64,
    /// One-sided 95 % Clopper–Pearson lower bound on the share that meets τ.
    pub constraint_sat_lower_95: f64,
    pub kkt_sat: f64,
    pub lambda: f64,
    pub workloads: Vec<f64>,
    /// This session's wall time.
    pub wall_s: f64,
    pub report: String,
}

impl Summary {
    fn of(dir: &Path, cfg: &TrainConfig, m: &EvalMetrics, wall: Duration) -> Self {
        let t = m.eval.tally(m.lambda_now, m.tau, cfg.run.kkt_epsilon);
        Summary {
            run_dir: dir.display().to_string(),
            algorithm: cfg.algorithm.kind.name(),
            shaping: cfg.shaping.name(),
            tau: m.tau,
            seed: cfg.run.seed,
            env_steps: m.env_steps,
            success: m.success,
            jfi: m.jfi,
            constraint_met: t.met,
            episodes: t.episodes,
            constraint_sat: t.constraint_sat(),
            constraint_sat_lower_95: crate::stats::clopper_pearson_lower(
                t.met as u64,
                t.episodes as u64,
                0.95,
            ),
            kkt_sat: t.kkt_sat(),
            lambda: m.lambda_now,
            workloads: m.workloads.to_vec(),
            wall_s: wall.as_secs_f64(),
            report: format!("fairgne report {}", dir.display()),
        }
    }

    /// The lines a person reads.
    fn text(&self) -> String {
        let w: Vec<String> = self.workloads.iter().map(|w| format!("{w:.1}")).collect();
        format!(
            "fairgne: finished {} env steps in {} ({}, τ = {}, seed {})\n  \
             final evaluation: success {:.2}, JFI {:.2}, λ {:.2}; workloads per agent {}\n  \
             {}\n  \
             run folder {}; plot and summary: {}",
            self.env_steps,
            clock(self.wall_s),
            self.algorithm,
            self.tau,
            self.seed,
            self.success,
            self.jfi,
            self.lambda,
            w.join(" / "),
            crate::rundata::constraint_sentence(
                self.constraint_met as u64,
                self.episodes as u64,
                self.tau
            ),
            self.run_dir,
            self.report,
        )
    }
}

/// `1m 42s`, `2h 05m`.
pub fn clock(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m {:02}s", s / 60, s % 60),
        _ => format!("{}h {:02}m", s / 3600, s / 60 % 60),
    }
}

/// Writes `RUN/summary.json` from the run's last evaluation and says it as `out` asks.
pub fn summarise(dir: &Path, cfg: &TrainConfig, wall: Duration, out: Output) -> anyhow::Result<()> {
    let m = crate::grid::last_eval(dir).with_context(|| {
        format!(
            "the run in {} ended without an evaluation in its metrics.jsonl",
            dir.display()
        )
    })?;
    let s = Summary::of(dir, cfg, &m, wall);
    let json = serde_json::to_string_pretty(&s).context("serialising the summary")?;
    let path = dir.join(SUMMARY);
    std::fs::write(&path, format!("{json}\n"))
        .with_context(|| format!("writing {}", path.display()))?;
    if out.json {
        println!("{json}");
    } else if !out.quiet {
        eprintln!("{}", s.text());
    }
    Ok(())
}
