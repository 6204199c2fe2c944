//! Bad input to `fairgne train`, `fairgne experiment` and `fairgne config`, as a user types
//! it: each is refused before anything runs, with a message that names the flag or key and
//! the fix, and nothing is written.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn fairgne(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("spawn fairgne")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("fairgne-refusals-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `args` in `cwd`, checks it failed with `expect` in its stderr, and that no run
/// folder appeared under `cwd/runs`.
fn refused(args: &[&str], expect: &str, cwd: &Path) {
    let out = fairgne(args, cwd);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} was accepted: {err}");
    assert!(
        err.contains(expect),
        "{args:?}\nwanted: {expect}\ngot: {err}"
    );
    assert!(!cwd.join("runs").exists(), "{args:?} made a run folder");
}

#[test]
fn bad_train_flags_are_refused_naming_the_flag() {
    let cwd = scratch("train");
    std::fs::write(
        cwd.join("none-with-tau.toml"),
        "[shaping]\nmode = \"none\"\n[dual]\ntau = 0.7\n",
    )
    .unwrap();
    let cases: &[(&[&str], &str)] = &[
        (
            &["--tau", "1.5"],
            "--tau <TAU>': τ is a threshold on Jain's index: it must be in (0, 1], got 1.5",
        ),
        (&["--tau", "-0.5"], "it must be in (0, 1], got -0.5"),
        (
            &["--tau", "high"],
            "`high` is not a number (τ in (0, 1], e.g. 0.7)",
        ),
        (
            &["--algo", "a2c"],
            "`a2c` is not a backbone: qmix, mappo or ippo",
        ),
        (
            &["--formulation", "stepwise"],
            "`stepwise` is not a formulation: constraint, paper or none",
        ),
        (
            &["--t-max", "-5"],
            "--t-max <T_MAX>': must be a whole number ≥ 1, got -5",
        ),
        (&["--t-max", "0"], "must be a whole number ≥ 1, got 0"),
        (
            &["--seed", "-1"],
            "--seed <SEED>': must be a whole number ≥ 0, got -1",
        ),
        (
            &["--threads", "3"],
            "--threads <THREADS>': 3 is not in 1..=2",
        ),
        (&["--set", "dual.tau"], "`dual.tau` is not KEY=VALUE"),
        (&["--set", "dual..tau=1"], "the key must be dotted names"),
        (&["--set", "run.t_max=1.2.3"], "`1.2.3` is not a TOML value"),
        (
            &["--algo", "qmix", "--set", "qmix.lr=2"],
            "--set qmix.lr=2: `qmix.lr` must be in (0, 1], got 2",
        ),
        (
            &["--set", "dual.bogus=1"],
            "--set dual.bogus=1: unknown field `bogus`, expected one of `tau`",
        ),
        (
            &["--set", "qmix.lr=0.1"],
            "--set qmix.lr=0.1: [qmix] does not apply to algorithm.kind = \"mappo\"",
        ),
        (
            &["--set", "run.t_max=-5"],
            "--set run.t_max=-5: invalid value: integer `-5`, expected u64",
        ),
        (
            &["--formulation", "none", "--tau", "0.7"],
            "--tau 0.7: `mappo` has no constraint to set τ of",
        ),
        (
            &["--config", "qmix", "--algo", "mappo"],
            "--algo and --formulation pick a recipe; --config qmix is already a config",
        ),
        (
            &["--config", "fair-gne-tau-0.75.toml"],
            "did you mean `--config fair-gne-tau-0.75`?",
        ),
        (
            &["--config", "nope"],
            "no recipe, built-in config or file is called `nope`",
        ),
        (
            &["--config", "none-with-tau.toml"],
            "`dual.tau` does not apply: shaping.mode = \"none\" has no dual multiplier",
        ),
        (
            &["--in-process", "--actors", "3"],
            "--actors is a flag of the services; --in-process plays every episode in this one process",
        ),
        (
            &["--in-process", "--lockstep"],
            "--lockstep is a flag of the services",
        ),
        (
            &["--in-process", "--remote-actors", "1"],
            "--remote-actors is a flag of the services",
        ),
        (
            &["--json", "--quiet"],
            "--json prints the summary and --quiet prints nothing but errors",
        ),
        (&["--resume"], "--resume needs --run-dir"),
    ];
    for (args, expect) in cases {
        let mut a = vec!["train"];
        a.extend_from_slice(args);
        refused(&a, expect, &cwd);
    }
    let _ = std::fs::remove_dir_all(&cwd);
}

/// A finished tiny run, then what `--resume` must refuse on it: flags that would be ignored,
/// a t_max it has already passed, a finished run with nothing to do.
#[test]
fn resume_refuses_what_it_would_ignore() {
    let cwd = scratch("resume");
    let run = cwd.join("run");
    let out = fairgne(
        &[
            "train",
            "--in-process",
            "--quiet",
            "--algo",
            "qmix",
            "--t-max",
            "300",
            "--set",
            "run.eval_every=100",
            "--set",
            "run.eval_episodes=2",
            "--set",
            "qmix.hidden_dim=8",
            "--set",
            "qmix.batch_size=4",
            "--set",
            "qmix.buffer_size=16",
            "--run-dir",
            run.to_str().unwrap(),
        ],
        &cwd,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.stdout.is_empty() && out.stderr.is_empty(),
        "--quiet printed something"
    );
    let dir = run.to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (
            &["--config", "qmix"],
            "--config does not apply to --resume: a resumed run keeps the config.toml of its folder",
        ),
        (&["--tau", "0.7"], "--tau does not apply to --resume"),
        (&["--algo", "mappo"], "--algo does not apply to --resume"),
        (
            &["--set", "dual.eta=0.1"],
            "--set does not apply to --resume",
        ),
        (
            &["--t-max", "200"],
            "--t-max 200 is not beyond the run's progress",
        ),
        (&[], "is finished"),
        (&["--seed", "9"], "--seed differs from the seed of the run"),
    ];
    let config_before = std::fs::read_to_string(run.join("config.toml")).unwrap();
    for (args, expect) in cases {
        let mut a = vec!["train", "--in-process", "--resume", "--run-dir", dir];
        a.extend_from_slice(args);
        refused(&a, expect, &cwd);
    }
    // Nothing was lost or rewritten.
    assert_eq!(
        std::fs::read_to_string(run.join("config.toml")).unwrap(),
        config_before
    );
    let _ = std::fs::remove_dir_all(&cwd);
}

#[test]
fn bad_grids_and_config_commands_are_refused_naming_the_key() {
    let cwd = scratch("grid");
    let grid = |name: &str, row: &str| {
        let path = cwd.join(format!("{name}.toml"));
        std::fs::write(
            &path,
            format!("seeds = [1]\n[[row]]\nname = \"a\"\n{row}\n"),
        )
        .unwrap();
        path.to_str().unwrap().to_string()
    };
    let ok = grid("ok", "algo = \"mappo\"\ntau = 0.7");
    let a2c = grid("a2c", "algo = \"a2c\"");
    let none_tau = grid(
        "none-tau",
        "algo = \"qmix\"\nformulation = \"none\"\ntau = 0.7",
    );
    let both = grid("both", "config = \"qmix\"\nalgo = \"qmix\"");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["experiment", &ok, "--t-max", "0"],
            "--t-max <T_MAX>': must be a whole number ≥ 1, got 0",
        ),
        (
            vec!["experiment", &ok, "--set", "bogus.key=1"],
            "--set bogus.key=1: unknown field `bogus`",
        ),
        (
            vec!["experiment", &a2c],
            "`row[0].algo`: `a2c` is not a backbone",
        ),
        (
            vec!["experiment", &none_tau],
            "row[0].tau 0.7: `qmix` has no constraint to set τ of",
        ),
        (
            vec!["experiment", &both],
            "row[0].algo and row[0].formulation pick a recipe",
        ),
        (
            vec!["config", "show", "--tau", "2"],
            "it must be in (0, 1], got 2",
        ),
        (
            vec!["config", "show", "nope"],
            "no recipe, built-in config or file is called `nope`",
        ),
        (
            vec!["config", "check", "missing.toml"],
            "reading missing.toml",
        ),
    ];
    for (args, expect) in &cases {
        refused(args, expect, &cwd);
    }
    std::fs::write(cwd.join("bad.toml"), "[qmix]\nlr = 2.0\n").unwrap();
    refused(
        &["config", "check", "bad.toml"],
        "`qmix.lr` must be in (0, 1], got 2",
        &cwd,
    );
    let _ = std::fs::remove_dir_all(&cwd);
}

/// What the flags resolve to, as `fairgne config show` prints it, and `list`/`check` on the
/// good path.
#[test]
fn config_show_list_and_check_say_what_a_run_would_be() {
    let cwd = scratch("show");
    let out = fairgne(
        &[
            "config",
            "show",
            "--algo",
            "ippo",
            "--tau",
            "0.7",
            "--set",
            "dual.eta=0.02",
        ],
        &cwd,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(text.starts_with("# ippo-fair-tau-0.7"), "{text}");
    for want in [
        "kind = \"ippo\"",
        "tau = 0.7",
        "eta = 0.02",
        "cost = \"chance\"",
        "margin = 0.05",
        "t_max = 1000000",
    ] {
        assert!(text.contains(want), "{want}: {text}");
    }
    std::fs::write(cwd.join("shown.toml"), &text).unwrap();
    let out = fairgne(&["config", "check", "shown.toml"], &cwd);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && said.contains("ok — ippo, keeping F(w_T) ≥ 0.7 (chance cost)"),
        "{said}"
    );
    let out = fairgne(&["config", "list"], &cwd);
    let list = String::from_utf8_lossy(&out.stdout);
    assert!(
        list.contains("mappo-fair") && list.contains("fair-gne-tau-0.85"),
        "{list}"
    );
    let _ = std::fs::remove_dir_all(&cwd);
}
