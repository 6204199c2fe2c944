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
    // The logs at info (the command logs warnings only unless RUST_LOG says otherwise).
    let out = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .env("RUST_LOG", "info")
        .args(["train", "--in-process", "--config", "qmix", "--t-max", "60"])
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

/// #14: Ctrl-C in `fairgne train --in-process` stops between two episodes, writes a
/// checkpoint and exits 130; `--resume` then continues from it.
#[test]
fn ctrl_c_in_process_writes_a_checkpoint_exits_130_and_resumes() {
    let dir = std::env::temp_dir().join(format!("fairgne-train-cli-{}-sigint", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("tiny.toml");
    std::fs::write(
        &config,
        "[qmix]\nhidden_dim = 8\nmixing_embed_dim = 4\nhypernet_embed = 8\nbatch_size = 4\n\
         buffer_size = 16\nthreads = 1\n[run]\nt_max = 100000000\nseed = 3\neval_every = 2000\n\
         eval_episodes = 2\ncheckpoint_every = 100000000\n",
    )
    .unwrap();
    let run = dir.join("run");
    let child = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args(["train", "--in-process", "--quiet", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let metrics = run.join("metrics.jsonl");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count()) < 2 {
        assert!(std::time::Instant::now() < deadline, "no second evaluation");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(
        !run.join("checkpoint.bin").exists(),
        "no checkpoint before the signal"
    );
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("SIGINT: stopped with a checkpoint"), "{err}");
    assert!(run.join("checkpoint.bin").is_file(), "{err}");
    let evals = std::fs::read_to_string(&metrics).unwrap().lines().count();
    let resumed = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .env("RUST_LOG", "info")
        .args(["train", "--in-process", "--resume", "--t-max"])
        .arg((2000 * (evals + 1)).to_string())
        .arg("--run-dir")
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{err}");
    assert!(err.contains("resumed"), "{err}");
    let lines = std::fs::read_to_string(&metrics).unwrap().lines().count();
    assert!(
        lines > evals,
        "{lines} lines after the resume, {evals} before"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue #15: MAPPO/IPPO train in-process from a built-in config (metrics carry the PPO
/// figures, the resolved config only its `[ppo]` table, a run resumes); as services they
/// are refused with a message saying why, before anything starts.
#[test]
fn mappo_trains_in_process_and_resumes() {
    // (As services: tests/tests/distributed.rs, which has the service binaries.)
    let args = [
        "--in-process",
        "--config",
        "mappo-fair-gne-tau-0.85-episodic",
        "--t-max",
        "1200",
        "--quiet",
    ];
    let (ok, err, dir) = train(&args);
    assert!(ok, "{err}");
    let last_eval = |dir: &std::path::Path| -> serde_json::Value {
        let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        serde_json::from_str(text.lines().last().unwrap()).unwrap()
    };
    let m = last_eval(&dir);
    assert!(m["env_steps"].as_u64().unwrap() >= 1200, "{m}");
    assert!(m["updates"].as_u64().unwrap() > 0, "{m}");
    assert!(m["ppo"]["entropy"].as_f64().unwrap() > 0.0, "{m}");
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(
        config.contains("[ppo]") && !config.contains("[qmix]"),
        "{config}"
    );
    assert!(
        config.contains("constraint_shaping = \"episodic\""),
        "{config}"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args([
            "train",
            "--in-process",
            "--resume",
            "--quiet",
            "--t-max",
            "2000",
        ])
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(last_eval(&dir)["env_steps"].as_u64().unwrap() >= 2000);
    let _ = std::fs::remove_dir_all(&dir);
}
