//! `fairgne experiment` and `fairgne report` as a user runs them: the real binary on the
//! shipped smoke grid, killed mid-grid with -9 and rerun, then the report.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_fairgne")
}

fn smoke() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/smoke.toml")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("fairgne-exp-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The smoke grid's run folders, in the order the grid runs them (seed-major).
fn run_dirs(out: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for seed in [1, 2] {
        for row in ["gini-10", "fair-gne-tau-0.85"] {
            v.push(out.join(row).join(format!("s{seed}")));
        }
    }
    v
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn a_grid_killed_midway_resumes_without_redoing_finished_runs_then_reports() {
    let out = scratch("grid");
    let dirs = run_dirs(&out);
    // 1. Start the grid one run at a time; kill -9 it once a run has finished and the
    //    next has written a checkpoint but not finished.
    let mut child = Command::new(bin())
        .arg("experiment")
        .arg(smoke())
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(240);
    let interrupted = loop {
        let done: Vec<bool> = dirs.iter().map(|d| d.join("DONE").exists()).collect();
        let mid = dirs
            .iter()
            .position(|d| d.join("checkpoint.bin").exists() && !d.join("DONE").exists());
        if let (true, Some(i)) = (done[0], mid) {
            child.kill().unwrap();
            break Some(i);
        }
        if let Some(status) = child.try_wait().unwrap() {
            assert!(
                status.success(),
                "the grid failed before it could be interrupted"
            );
            break None; // finished too fast to interrupt: the rerun still must redo nothing
        }
        assert!(Instant::now() < deadline, "the grid made no progress");
        std::thread::sleep(Duration::from_millis(2));
    };
    child.wait().unwrap();
    // The child runs die with the grid (PR_SET_PDEATHSIG): nothing writes afterwards.
    std::thread::sleep(Duration::from_millis(300));
    let before: Vec<Option<String>> = dirs
        .iter()
        .map(|d| {
            d.join("DONE")
                .exists()
                .then(|| read(&d.join("metrics.jsonl")))
        })
        .collect();
    assert!(before[0].is_some());

    // 2. Rerun: it finishes the grid, reports the finished runs as done, redoes none.
    let rerun = Command::new(bin())
        .arg("experiment")
        .arg(smoke())
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&rerun.stderr);
    assert!(rerun.status.success(), "{err}");
    let already = before.iter().filter(|b| b.is_some()).count();
    assert!(err.contains(&format!("{already} already done")), "{err}");
    for (d, b) in dirs.iter().zip(&before) {
        assert!(d.join("DONE").exists(), "{} not finished", d.display());
        if let Some(text) = b {
            assert_eq!(
                &read(&d.join("metrics.jsonl")),
                text,
                "{} was redone",
                d.display()
            );
        }
        let last = read(&d.join("metrics.jsonl"));
        let last: serde_json::Value = serde_json::from_str(last.lines().last().unwrap()).unwrap();
        assert!(last["env_steps"].as_u64().unwrap() >= 1500);
        assert_eq!(last["eval"]["final_jfi"].as_array().unwrap().len(), 8);
    }
    if let Some(i) = interrupted {
        let log = read(&dirs[i].join("experiment.log"));
        assert!(
            log.contains("resumed"),
            "the interrupted run did not resume: {log}"
        );
    }

    // 3. The report.
    let rep = Command::new(bin())
        .arg("report")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        rep.status.success(),
        "{}",
        String::from_utf8_lossy(&rep.stderr)
    );
    let table = read(&out.join("table.md"));
    for want in [
        "Gini λ = 10",
        "Fair-GNE τ = 0.85",
        "0.86 ± 0.05", // the paper's success for τ = 0.85, beside ours
        "ε = 2",
        "Welch",
    ] {
        assert!(table.contains(want), "table.md lacks {want:?}:\n{table}");
    }
    let runs = read(&out.join("runs.csv"));
    assert_eq!(runs.lines().count(), 5, "{runs}");
    assert!(
        runs.starts_with(
            "row,seed,env_steps,success,jfi,lambda,constraint_sat,kkt_sat,wall_s,idle\n"
        )
    );
    let cmp = read(&out.join("comparisons.csv"));
    assert_eq!(cmp.lines().count(), 3, "{cmp}"); // success and JFI, one pair each
    assert!(cmp.contains("fair-gne-tau-0.85,gini-10,jfi,"), "{cmp}");
    for png in ["curves.png", "tradeoff.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert!(
            bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 10_000,
            "{png}"
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bad_grids_and_folders_are_refused_by_name() {
    let dir = scratch("bad");
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        (
            "seeds = [1]\nsedes = 3\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\n",
            "sedes",
        ),
        (
            "seeds = [1]\n[[row]]\nname = \"a\"\nconfig = \"qmixx\"\n",
            "qmixx",
        ),
        (
            "seeds = []\n[[row]]\nname = \"a\"\nconfig = \"qmix\"\n",
            "row[0].seeds",
        ),
    ];
    for (i, (text, key)) in cases.iter().enumerate() {
        let grid = dir.join(format!("g{i}.toml"));
        std::fs::write(&grid, text).unwrap();
        let o = Command::new(bin())
            .arg("experiment")
            .arg(&grid)
            .arg("--out")
            .arg(dir.join("out"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(key), "{key}: {err}");
        assert!(!dir.join("out").exists(), "a refused grid wrote nothing");
    }
    let o = Command::new(bin())
        .arg("report")
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("grid.toml"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `metrics.jsonl` without the wall-clock keys, one value per evaluation.
fn metrics_without_clock(dir: &Path) -> Vec<serde_json::Value> {
    read(&dir.join("metrics.jsonl"))
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            for k in ["wall_s", "updates_per_s", "env_steps_per_s"] {
                v.as_object_mut().unwrap().remove(k);
            }
            v
        })
        .collect()
}

/// The grid's tail: with two jobs and the last run going alone, that run is stopped (it
/// checkpoints), resumed on two threads, and ends with the metrics of the same run done on
/// one thread throughout.
#[test]
fn the_last_run_of_a_grid_widens_to_the_idle_core_with_the_same_results() {
    let dir = scratch("wide");
    std::fs::create_dir_all(&dir).unwrap();
    let set = "set = { qmix = { batch_size = 8, buffer_size = 100 }, \
               run = { eval_every = 500, eval_episodes = 4, checkpoint_every = 500 } }";
    let grid = dir.join("wide.toml");
    std::fs::write(
        &grid,
        format!(
            "name = \"wide\"\nseeds = [1]\nt_max = 1500\n\
             [[row]]\nname = \"a\"\nconfig = \"gini-10\"\nt_max = 500\n{set}\n\
             [[row]]\nname = \"b\"\nconfig = \"gini-10\"\n{set}\n\
             [[row]]\nname = \"c\"\nconfig = \"fair-gne-tau-0.85\"\nt_max = 5000\n{set}\n"
        ),
    )
    .unwrap();
    let out = dir.join("out");
    let o = Command::new(bin())
        .arg("experiment")
        .arg(&grid)
        .arg("--out")
        .arg(&out)
        .arg("--jobs")
        .arg("2")
        .arg("--quiet")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("resuming c s1 on 2 threads (a core is idle)"),
        "the last run was not widened: {err}"
    );
    let log = read(&out.join("c/s1/experiment.log"));
    assert!(log.contains("resumed"), "{log}");
    assert!(read(&out.join("c/s1/config.toml")).contains("threads = 2"));

    let alone = dir.join("alone");
    let o = Command::new(bin())
        .args([
            "train",
            "--in-process",
            "--quiet",
            "--threads",
            "1",
            "--seed",
            "1",
        ])
        .arg("--config")
        .arg(out.join("configs/c.toml"))
        .arg("--t-max")
        .arg("5000")
        .arg("--run-dir")
        .arg(&alone)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (widened, one) = (
        metrics_without_clock(&out.join("c/s1")),
        metrics_without_clock(&alone),
    );
    assert_eq!(widened.len(), 11, "an evaluation at 0 and every 500 steps");
    assert_eq!(widened, one, "widening changed the run's results");
    let _ = std::fs::remove_dir_all(&dir);
}
