//! `fairgne env ...` driven the way a user drives it: the real binary, stdin and stdout.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

use serde_json::Value;

fn fairgne(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn fairgne");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

fn stdout_lines(out: &Output) -> Vec<Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("stdout line is JSON"))
        .collect()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A scratch file unique to this test process and name.
fn scratch(name: &str, contents: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("fairgne-env-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, contents).unwrap();
    path
}

/// The winning plan of hospital/tests/spec.rs (returns 150 in 14 rounds), followed by
/// three rounds that must be ignored because the episode is over by then.
const WIN: &str = "[[3,0,7],[0,0,8],[0,0,4],[0,0,9],[0,4,1],[0,1,0],[0,0,0],[0,0,0],\
                   [0,0,1],[8,5,0],[4,0,0],[8,0,0],[0,0,1],[1,0,0],[0,0,0],[1,1,1],[8,8,8]]";

#[test]
fn replay_of_a_winning_episode() {
    let input = format!("{{\"actions\": {WIN}}}\n{{\"actions\": [[0,0,0]]}}\n");
    let out = fairgne(&["env", "replay"], &input);
    assert!(out.status.success(), "{}", stderr(&out));
    let lines = stdout_lines(&out);
    // Episode 0: reset line + 14 rounds (the 3 after the goal are ignored); episode 1:
    // reset line + 1 round.
    assert_eq!(lines.len(), 1 + 14 + 1 + 1);
    let reset = &lines[0];
    assert_eq!(
        (reset["episode"].as_u64(), reset["t"].as_u64()),
        (Some(0), Some(0))
    );
    assert!(reset.get("reward").is_none());
    let obs = reset["obs"].as_array().unwrap();
    assert_eq!(obs.len(), 3);
    assert!(obs.iter().all(|o| o.as_array().unwrap().len() == 73));
    // Agent 1 at the start: loc bits 4, 11, 20 and the BVM on its cart (pick up = 8).
    assert_eq!(obs[1][11].as_f64(), Some(1.0));
    assert_eq!(
        reset["avail"][1],
        serde_json::json!([1, 0, 1, 0, 1, 1, 1, 1, 1, 0])
    );

    let rounds = &lines[1..15];
    let mut total = 0.0;
    for (k, r) in rounds.iter().enumerate() {
        assert_eq!(r["episode"].as_u64(), Some(0));
        assert_eq!(r["t"].as_u64(), Some(k as u64 + 1));
        assert_eq!(r["invalid"], serde_json::json!([0, 0, 0]));
        assert_eq!(r["obs"].as_array().unwrap().len(), 3);
        assert_eq!(r["avail"][0][0].as_u64(), Some(1));
        total += r["reward"].as_f64().unwrap();
    }
    assert!((total - 150.0).abs() < 1e-9);
    let last = &rounds[13];
    assert_eq!(last["terminated"], Value::Bool(true));
    assert_eq!(last["truncated"], Value::Bool(false));
    assert_eq!(last["success"], Value::Bool(true));
    assert_eq!(last["workloads"], serde_json::json!([3, 1, 5]));
    assert!((last["jfi"].as_f64().unwrap() - 27.0 / 35.0).abs() < 1e-12);
    assert!((last["gini"].as_f64().unwrap() - 8.0 / 27.0).abs() < 1e-12);
    assert!((rounds[12]["reward"].as_f64().unwrap() - 10.0).abs() < 1e-9);
    assert_eq!(lines[15]["episode"].as_u64(), Some(1));
    assert_eq!(lines[15]["t"].as_u64(), Some(0));
    assert_eq!(lines[16]["reward"].as_f64(), Some(0.0));
}

#[test]
fn replay_malformed_line_names_the_line() {
    let input = "{\"actions\": [[0,0,0]]}\n\n{\"actions\": [[0, 0]]}\n";
    let out = fairgne(&["env", "replay"], input);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("stdin line 3"), "{err}");
    assert!(err.contains("expected an array of length 3"), "{err}");

    let out = fairgne(&["env", "replay"], "not json\n");
    assert!(!out.status.success());
    assert!(stderr(&out).contains("stdin line 1"), "{}", stderr(&out));

    let out = fairgne(&["env", "replay"], "{\"actions\": [[0,0,0],[0,12,0]]}\n");
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("stdin line 1") && err.contains("actions[1][1] = 12"),
        "{err}"
    );
    assert!(out.stdout.is_empty(), "no half episode on stdout");

    let out = fairgne(&["env", "replay"], "{\"actions\": [], \"seed\": 3}\n");
    assert!(
        stderr(&out).contains("unknown field `seed`"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn config_file_errors_name_the_file_and_key() {
    let path = scratch("unknown-key.toml", "team = \"equal\"\nteem = \"equal\"\n");
    let out = fairgne(&["env", "show", "--config", path.to_str().unwrap()], "");
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains(path.to_str().unwrap()), "{err}");
    assert!(
        err.contains("line 2") && err.contains("unknown field `teem`"),
        "{err}"
    );

    let path = scratch("bad-value.toml", "n_breaths = 0\n");
    let out = fairgne(&["env", "show", "--config", path.to_str().unwrap()], "");
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains(path.to_str().unwrap()) && err.contains("n_breaths"),
        "{err}"
    );

    let path = scratch("bad-team.toml", "team = \"heroes\"\n");
    let out = fairgne(&["env", "show", "--config", path.to_str().unwrap()], "");
    assert!(
        stderr(&out).contains("unknown variant `heroes`"),
        "{}",
        stderr(&out)
    );

    let out = fairgne(&["env", "show", "--team", "heroes"], "");
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("specialists, equal, forced_coop"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn flags_override_the_config_file() {
    let path = scratch(
        "equal.toml",
        "team = \"equal\"\nextras = true\nepisode_limit = 7\n",
    );
    let p = path.to_str().unwrap();
    let out = fairgne(&["env", "show", "--config", p], "");
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(text.contains("round 0/7"), "{text}");
    assert!(
        text.contains("facing cart_left, holds -, energy 3, skills 1/1"),
        "{text}"
    );
    assert!(text.contains("obs_dim 73 state_dim 219"), "{text}");

    let out = fairgne(
        &[
            "env",
            "show",
            "--config",
            p,
            "--team",
            "forced_coop",
            "--no-extras",
        ],
        "",
    );
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        text.contains("facing cart_left, holds -, energy 3, skills 3/0"),
        "{text}"
    );
    assert!(text.contains("obs_dim 58 state_dim 174"), "{text}");

    // replay with --no-extras: 58 values per agent; episode limit 7 from the file.
    let out = fairgne(
        &["env", "replay", "--config", p, "--no-extras"],
        "{\"actions\": [[0,0,0],[0,0,0],[0,0,0],[0,0,0],[0,0,0],[0,0,0],[0,0,0],[0,0,0]]}\n",
    );
    let lines = stdout_lines(&out);
    assert_eq!(lines.len(), 1 + 7);
    assert_eq!(lines[0]["obs"][0].as_array().unwrap().len(), 58);
    assert_eq!(lines[7]["truncated"], Value::Bool(true));
}

#[test]
fn random_policy_is_reproducible() {
    let args = ["env", "random", "--episodes", "20", "--seed", "5"];
    let a = fairgne(&args, "");
    assert!(a.status.success(), "{}", stderr(&a));
    let b = fairgne(&args, "");
    assert_eq!(a.stdout, b.stdout);
    let text = String::from_utf8_lossy(&a.stdout).into_owned();
    for key in ["success_rate ", "mean_return ", "mean_jfi ", "mean_length "] {
        assert!(text.contains(key), "{text}");
    }
    let out = fairgne(&["env", "random", "--episodes", "0"], "");
    assert!(!out.status.success());
}

#[test]
fn replay_render_goes_to_stderr() {
    let out = fairgne(&["env", "replay", "--render"], "{\"actions\": [[3,0,7]]}\n");
    assert!(out.status.success());
    assert_eq!(stdout_lines(&out).len(), 2);
    let err = stderr(&out);
    assert!(err.contains("episode 0 round 1 actions [3, 0, 7]"), "{err}");
    assert!(err.contains("0 at (2, 4) facing cart_right"), "{err}");
}
