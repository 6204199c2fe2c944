//! `fairgne train`'s launcher flags: bad values are refused by name before anything starts.

use std::process::Command;

fn train(args: &[&str]) -> (bool, String, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!(
        "fairgne-train-cli-{}-{}",
        std::process::id(),
        args.join("_").replace(['-', ' '], "")
    ));
    let out = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .arg("train")
        .args(args)
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .expect("spawn fairgne");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
        dir,
    )
}

#[test]
fn launcher_flags_out_of_range_are_refused_by_name() {
    for (args, expect) in [
        (
            &["--actors", "0"][..],
            "--actors must be in 1..=1024, got 0",
        ),
        (
            &["--envs-per-actor", "0"][..],
            "--envs-per-actor must be in 1..=64, got 0",
        ),
        (
            &["--envs-per-actor", "65"][..],
            "--envs-per-actor must be in 1..=64, got 65",
        ),
        (
            &["--actors", "1", "--lockstep", "--envs-per-actor", "2"][..],
            "--lockstep needs --envs-per-actor 1, got 2",
        ),
    ] {
        let (ok, err, dir) = train(args);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(expect), "{args:?}: {err}");
        // Nothing was trained or written as a run.
        assert!(!dir.join("metrics.jsonl").exists(), "{args:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
