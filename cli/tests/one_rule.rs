//! One rule for "met τ": an evaluation episode meets the constraint when F(w_T) ≥ τ *and*
//! some work was done (an idle end never meets it, though F(0) = 1), and KKT reads an idle
//! end's F as 0. Spelled out here, independently of `fairgne_core::constraint`, and checked
//! on every committed result and on a fresh run's metrics, summary and TensorBoard scalars.

use std::path::{Path, PathBuf};

use fairgne_learner::trainer::EvalMetrics;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// (constraint_sat, kkt_sat) of an evaluation by the rule, from its episodes.
fn by_the_rule(m: &EvalMetrics, kkt_eps: f64) -> (f64, f64) {
    let e = &m.eval;
    let n = e.final_jfi.len() as f64;
    let (mut met, mut kkt) = (0.0, 0.0);
    for (f, w) in e.final_jfi.iter().zip(&e.workloads) {
        let worked = w.iter().sum::<u32>() > 0;
        met += (worked && *f >= m.tau) as u8 as f64;
        let f = if worked { *f } else { 0.0 };
        kkt += (m.lambda_now * (m.tau - f).abs() <= kkt_eps) as u8 as f64;
    }
    (met / n, kkt / n)
}

fn metrics_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            metrics_files(&p, out);
        } else if p
            .file_name()
            .is_some_and(|n| n == "metrics.jsonl.gz" || n == "metrics.jsonl")
        {
            out.push(p);
        }
    }
}

fn kkt_eps(metrics: &Path) -> f64 {
    let text = std::fs::read_to_string(metrics.with_file_name("config.toml")).unwrap();
    fairgne_config::TrainConfig::from_toml(&text)
        .unwrap()
        .run
        .kkt_epsilon
}

#[test]
fn every_committed_evaluation_counts_met_and_kkt_by_the_one_rule() {
    let mut files = Vec::new();
    metrics_files(&repo().join("results"), &mut files);
    assert!(files.len() >= 200, "{} metrics files", files.len());
    let (mut lines, mut with_idle) = (0, 0);
    for f in &files {
        let eps = kkt_eps(f);
        let text = fairgne_learner::run::read_metrics_file(f).unwrap();
        for (i, line) in text.lines().enumerate() {
            let m: EvalMetrics = serde_json::from_str(line).unwrap();
            let (csat, kkt) = by_the_rule(&m, eps);
            assert_eq!(
                (m.constraint_sat, m.kkt_sat),
                (csat, kkt),
                "{} line {}",
                f.display(),
                i + 1
            );
            lines += 1;
            with_idle += m.eval.workloads.iter().any(|w| w.iter().all(|&x| x == 0)) as usize;
        }
    }
    // The rule matters on these: evaluations with idle ends, where `F >= τ` alone counted
    // them as met.
    assert!(
        lines > 10_000 && with_idle > 500,
        "{lines} lines, {with_idle} with idle ends"
    );
}

/// A fresh run: metrics.jsonl, TensorBoard's scalars and summary.json say the same number.
#[test]
fn a_run_writes_one_constraint_sat_everywhere() {
    let dir = std::env::temp_dir().join(format!("fairgne-one-rule-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args([
            "train",
            "--in-process",
            "--algo",
            "qmix",
            "--tau",
            "0.5",
            "--t-max",
            "400",
        ])
        .args([
            "--set",
            "run.eval_every=100",
            "--set",
            "run.eval_episodes=8",
        ])
        .args(["--set", "qmix.hidden_dim=8", "--set", "qmix.batch_size=4"])
        .args(["--set", "qmix.buffer_size=16", "--json", "--run-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let evals: Vec<EvalMetrics> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(evals.len() >= 4);
    for m in &evals {
        assert_eq!((m.constraint_sat, m.kkt_sat), by_the_rule(m, 0.1));
        let tb = fairgne_learner::tensorboard::eval_scalars(m);
        let get = |k| tb.iter().find(|(t, _)| *t == k).unwrap().1;
        assert_eq!(get("eval/constraint_sat"), m.constraint_sat);
        assert_eq!(get("eval/kkt_sat"), m.kkt_sat);
    }
    let last = evals.last().unwrap();
    assert_eq!(
        summary["constraint_sat"].as_f64().unwrap(),
        last.constraint_sat
    );
    let met = summary["constraint_met"].as_u64().unwrap() as f64;
    assert_eq!(
        met / summary["episodes"].as_f64().unwrap(),
        last.constraint_sat
    );
    let on_disk: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(on_disk, summary);
    let _ = std::fs::remove_dir_all(&dir);
}
