//! `fairgne report` as a user runs it: on every committed `results/*` grid, on one run
//! folder, and refusing what it cannot read with a message that names the fix.

use std::path::{Path, PathBuf};
use std::process::Command;

fn results() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../results")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("fairgne-report-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Runs `fairgne report` with `args`: whether it succeeded, and its stderr.
fn report(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .arg("report")
        .args(args)
        .output()
        .expect("spawn fairgne");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A committed run's metrics text (kept as metrics.jsonl.gz).
fn committed_metrics(run: &Path) -> String {
    let file = fairgne_learner::run::metrics_file(run)
        .unwrap_or_else(|| panic!("{}: no metrics", run.display()));
    fairgne_learner::run::read_metrics_file(&file).unwrap()
}

fn path(p: &Path) -> &str {
    p.to_str().expect("a UTF-8 temp path")
}

/// The rows of a grid file that have at least one run folder with an evaluation, under
/// `DIR/<row>/s<seed>` or `DIR/runs/<row>/s<seed>`: their labels.
fn rows_with_runs(dir: &Path) -> Vec<String> {
    let grid: toml::Table = toml::from_str(&read(&dir.join("grid.toml"))).unwrap();
    let rows = grid["row"].as_array().expect("[[row]]");
    rows.iter()
        .filter(|row| {
            let name = row["name"].as_str().unwrap();
            [dir.join(name), dir.join("runs").join(name)]
                .iter()
                .filter_map(|d| std::fs::read_dir(d).ok())
                .flatten()
                .flatten()
                .any(|s| {
                    fairgne_learner::run::metrics_file(&s.path())
                        .is_some_and(|f| std::fs::metadata(f).is_ok_and(|m| m.len() > 0))
                })
        })
        .map(|row| {
            row.get("label")
                .or(row.get("name"))
                .and_then(|l| l.as_str())
                .unwrap()
                .to_string()
        })
        .collect()
}

/// Every committed results folder that holds a grid or runs reports, into a temp folder
/// (the committed tables are left as they are), and its table names each row with runs.
#[test]
fn every_committed_results_folder_reports() {
    let mut reported = 0;
    for entry in std::fs::read_dir(results()).unwrap() {
        let dir = entry.unwrap().path();
        if !dir.join("grid.toml").is_file() && !dir.join("runs").is_dir() {
            continue;
        }
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        let out = scratch(&format!("results-{name}"));
        let (ok, err) = report(&[path(&dir), "--out", path(&out)]);
        assert!(ok, "results/{name}: {err}");
        let table = read(&out.join("table.md"));
        let rows = rows_with_runs(&dir);
        assert!(!rows.is_empty(), "results/{name}: no row with runs");
        for label in rows {
            assert!(
                table.contains(&format!("| {label} |")),
                "results/{name}: table.md does not name row `{label}`"
            );
        }
        for file in ["runs.csv", "comparisons.csv", "curves.png", "tradeoff.png"] {
            assert!(out.join(file).is_file(), "results/{name}: no {file}");
        }
        let _ = std::fs::remove_dir_all(&out);
        reported += 1;
    }
    assert!(reported >= 10, "only {reported} results folders found");
}

const RUN: &str = "paper-table1/runs/fair-gne-tau-0.85/s1";

/// A run folder with the committed run's config and its first three evaluations, the
/// last one's episodes replaced: 47 met τ = 0.85, one idle end with F = 1 (never met), one
/// at F = 0.84 and one at F = 0.85 exactly (met): 48 of 50.
fn run_fixture(name: &str) -> PathBuf {
    let dir = scratch(name);
    let src = results().join(RUN);
    std::fs::copy(src.join("config.toml"), dir.join("config.toml")).unwrap();
    let text = committed_metrics(&src);
    let mut lines: Vec<serde_json::Value> = text
        .lines()
        .take(3)
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let last = lines.last_mut().unwrap();
    let mut jfi = vec![0.9; 47];
    jfi.extend([1.0, 0.84, 0.85]);
    let mut work = vec![[3, 3, 2]; 47];
    work.extend([[0, 0, 0], [5, 2, 2], [4, 3, 1]]);
    last["eval"]["final_jfi"] = serde_json::json!(jfi);
    last["eval"]["workloads"] = serde_json::json!(work);
    last["eval"]["success"] = serde_json::json!(vec![true; 50]);
    last["eval"]["length"] = serde_json::json!(vec![20; 50]);
    last["eval"]["return"] = serde_json::json!(vec![1.0; 50]);
    last["workloads"] = serde_json::json!([3.1, 2.9, 2.0]);
    let body: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    std::fs::write(dir.join("metrics.jsonl"), body.join("\n") + "\n").unwrap();
    dir
}

#[test]
fn a_run_folder_reports_its_summary_and_curves() {
    let run = run_fixture("run");
    let (ok, err) = report(&[path(&run)]);
    assert!(ok, "{err}");
    let summary = read(&run.join("summary.md"));
    assert!(
        summary.contains(
            "onstraint met in 48 of 50 evaluation episodes (τ = 0.85), at least 0.88 with \
             95 % confidence"
        ),
        "{summary}"
    );
    assert!(
        summary.contains("| algorithm | qmix, shaping `fair_gne` |"),
        "{summary}"
    );
    assert!(summary.contains("agent 0: 3.10 (39 %)"), "{summary}");
    let png = std::fs::read(run.join("curves.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let _ = std::fs::remove_dir_all(&run);
}

/// A grid folder as `fairgne experiment` lays it out, `DIR/<row>/s<seed>/`, with no
/// `configs/`: the row's config comes from its run's own `config.toml`.
#[test]
fn a_grid_without_its_configs_folder_reads_the_runs_configs() {
    let run = run_fixture("grid-run");
    let grid = scratch("grid");
    std::fs::write(
        grid.join("grid.toml"),
        "seeds = [1, 2]\n[[row]]\nname = \"a\"\nlabel = \"Row A\"\nconfig = \"x\"\n\
         [[row]]\nname = \"b\"\nconfig = \"x\"\n",
    )
    .unwrap();
    std::fs::create_dir_all(grid.join("a")).unwrap();
    std::fs::rename(&run, grid.join("a/s1")).unwrap();
    let out = grid.join("out");
    let (ok, err) = report(&[path(&grid), "--out", path(&out)]);
    assert!(ok, "{err}");
    let table = read(&out.join("table.md"));
    assert!(table.contains("| Row A | 1 (0 finished"), "{table}");
    assert!(table.contains("No evaluation yet: b."), "{table}");
    assert!(out.join("curves.png").is_file() && out.join("tradeoff.png").is_file());
    let _ = std::fs::remove_dir_all(&grid);
}

#[test]
fn what_cannot_be_reported_is_refused_naming_the_fix() {
    let empty = scratch("empty");
    let (ok, err) = report(&[path(&empty)]);
    assert!(!ok);
    assert!(
        err.contains(
            "is neither a run folder (config.toml + metrics.jsonl) nor a grid folder \
             (grid.toml): give the folder `fairgne train` or `fairgne experiment` wrote"
        ),
        "{err}"
    );

    let missing = empty.join("nowhere");
    let (ok, err) = report(&[path(&missing)]);
    assert!(!ok);
    assert!(
        err.contains("nowhere does not exist: give the folder"),
        "{err}"
    );

    let run = run_fixture("bad-run");
    std::fs::write(run.join("metrics.jsonl"), "").unwrap();
    let (ok, err) = report(&[path(&run)]);
    assert!(!ok);
    assert!(err.contains("metrics.jsonl: no evaluation yet"), "{err}");

    let good = committed_metrics(&results().join(RUN));
    let first = good.lines().next().unwrap();
    std::fs::write(
        run.join("metrics.jsonl"),
        format!("{first}\n{{\"env_steps\": 1\n"),
    )
    .unwrap();
    let (ok, err) = report(&[path(&run)]);
    assert!(!ok);
    assert!(
        err.contains("metrics.jsonl line 2: not an evaluation"),
        "{err}"
    );

    for (eps, shown) in [("-0.5", "-0.5"), ("NaN", "NaN"), ("0.1,-1", "-1")] {
        let (ok, err) = report(&[path(&run), "--kkt-eps", eps]);
        assert!(!ok, "--kkt-eps {eps} accepted");
        assert!(
            err.contains(&format!(
                "--kkt-eps: each ε must be a number >= 0, got {shown}"
            )),
            "{eps}: {err}"
        );
    }
    let _ = std::fs::remove_dir_all(&empty);
    let _ = std::fs::remove_dir_all(&run);
}
