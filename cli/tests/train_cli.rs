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

/// Hardening #18, item 11: an error's text is printed once (it was `X: X`), and logs
/// written to a file or pipe carry no ANSI colour codes.
#[test]
fn errors_are_printed_once_and_piped_logs_are_plain() {
    let empty =
        std::env::temp_dir().join(format!("fairgne-train-cli-{}-empty", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args(["train", "--in-process", "--resume", "--run-dir"])
        .arg(&empty)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
    assert!(err.contains("config.toml"), "{err}");

    let dir = empty.join("run");
    let out = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args([
            "train",
            "--in-process",
            "--quiet",
            "--config",
            "qmix",
            "--t-max",
            "60",
        ])
        .args(["--run-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("training in process"), "{err}");
    assert!(!err.contains('\x1b'), "ANSI codes in piped logs: {err:?}");
    let _ = std::fs::remove_dir_all(&empty);
}
