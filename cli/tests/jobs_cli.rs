//! `fairgne env replay --env jobs` driven the way a checker drives it: the real binary over
//! stdin and stdout (shared/design/jobs.md §15), against the spec's worked sessions and
//! against an independent implementation (jobs/reference/jobs_ref.py, written from the
//! spec alone in Python).

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Output, Stdio};

use fairgne_core::rng::Rng;
use serde_json::Value;

fn run(program: &str, args: &[&str], stdin: &[u8]) -> Output {
    let mut child = Command::new(program)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {program}: {e}"));
    let mut input = child.stdin.take().unwrap();
    let bytes = stdin.to_vec();
    // Written from another thread: the child's answers could fill the stdout pipe first.
    let writer = std::thread::spawn(move || input.write_all(&bytes));
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap().unwrap();
    out
}

fn jobs(args: &[&str], stdin: &str) -> Output {
    let mut all = vec!["env", "replay", "--env", "jobs"];
    all.extend_from_slice(args);
    run(env!("CARGO_BIN_EXE_fairgne"), &all, stdin.as_bytes())
}

fn reference(args: &[&str], stdin: &[u8]) -> Output {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../jobs/reference/jobs_ref.py");
    let mut all = vec![script];
    all.extend_from_slice(args);
    run("python3", &all, stdin)
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn check_9_worked_session_byte_for_byte() {
    let out = jobs(&[], "reset 0\nstep 1 2 3 4\n");
    assert!(out.status.success(), "{}", text(&out.stderr));
    // The two lines of jobs.md §15, copied from the spec.
    let expected = include_str!("data/jobs-worked-session.jsonl");
    assert_eq!(text(&out.stdout), expected);
}

#[test]
fn check_9_second_worked_session_hog_and_truncation() {
    let input = "reset 11\nstep 0 0 0 0\nstep 0 0 0 0\nstep 0 0 0 0\nstep 0 0 0 0\nstep 0 0 0 0\n";
    let out = jobs(&["--episode-limit", "4"], input);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 6);
    let fourth = lines[4];
    for part in [
        "\"rewards\":[0.0,0.0,0.0,1.0]",
        "\"workloads\":[0,0,0,4]",
        "\"utilization\":1.0,\"jfi\":0.25,\"cv\":2.0",
        "\"truncated\":true",
    ] {
        assert!(fourth.contains(part), "{part} not in {fourth}");
    }
    assert!(fourth.ends_with(
        "\"episode\":{\"length\":4,\"utilization\":1.0,\"utilities\":[0.0,0.0,0.0,1.0],\
         \"min_utility\":0.0,\"max_utility\":1.0,\"cv\":2.0,\"jfi\":0.25}}"
    ));
    let fifth: Value = serde_json::from_str(lines[5]).unwrap();
    assert!(fifth["error"].is_string(), "{}", lines[5]);
}

/// A random session: resets with random and edge seeds, many steps (random actions, some
/// long runs of stay so the resource is held), and bad or silent lines in between.
fn random_session(rng: &mut Rng, lines: usize) -> String {
    const NOISE: [&str; 14] = [
        "",
        "   \t ",
        "# a comment",
        "#reset 3",
        "jump 1",
        "reset",
        "reset +4",
        "reset 18446744073709551616",
        "reset 0x10",
        "step 0 0 0",
        "step 0 0 0 5",
        "step 00 0 0 0",
        "step 1 2 3 4 0",
        "quit now",
    ];
    // A step before the first reset is an error; then an episode starts at once.
    let mut s = String::from("step 0 0 0 0\nreset 5\n");
    let mut hold = 0;
    for _ in 0..lines {
        let r = rng.below(100);
        if r < 1 {
            let seed = match rng.below(4) {
                0 => u64::MAX.to_string(),
                1 => format!("000{}", rng.below(100)),
                _ => rng.next_u64().to_string(),
            };
            s += &format!("reset {seed}\n");
        } else if r < 7 {
            s += NOISE[rng.below(NOISE.len() as u64) as usize];
            s += "\n";
        } else {
            if hold == 0 && rng.below(20) == 0 {
                hold = rng.below(40);
            }
            let a: Vec<String> = (0..4)
                .map(|_| if hold > 0 { 0 } else { rng.below(5) }.to_string())
                .collect();
            hold = hold.saturating_sub(1);
            // Tabs, CRs and runs of spaces are white space too.
            let sep = if rng.below(10) == 0 { " \t " } else { " " };
            let end = if rng.below(10) == 0 { "\r\n" } else { "\n" };
            s += &format!("step{sep}{}{end}", a.join(sep));
        }
    }
    s
}

/// Line by line: both an error, or the same success line. For T ≤ 1000 no value is below
/// 1e-4 but 0, so the two printers (ryu, Python's repr) agree on the text as well and the
/// text comparison is the parsed one of §15 made strict.
fn assert_same_answers(ours: &str, theirs: &str, input: &str) {
    let (a, b): (Vec<&str>, Vec<&str>) = (ours.lines().collect(), theirs.lines().collect());
    assert_eq!(a.len(), b.len(), "number of answers");
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        let (vx, vy): (Value, Value) = (
            serde_json::from_str(x).unwrap(),
            serde_json::from_str(y).unwrap(),
        );
        if vx.get("error").is_some() || vy.get("error").is_some() {
            assert!(
                vx.get("error").is_some() && vy.get("error").is_some(),
                "answer {k}: one error only\nours   {x}\ntheirs {y}"
            );
        } else {
            assert_eq!(x, y, "answer {k} differs (input starts {:?})", &input[..80]);
        }
    }
}

#[test]
fn check_9_random_sessions_match_the_independent_implementation() {
    let mut rng = Rng::seed_from_u64(42);
    for (limit, extras, lines) in [
        ("1000", true, 3000),
        ("37", true, 1500),
        ("5", false, 600),
        ("1", true, 200),
    ] {
        let input = random_session(&mut rng, lines) + "quit\nreset 1\n";
        let mut args = vec!["--episode-limit", limit];
        if !extras {
            args.push("--no-extras");
        }
        let ours = jobs(&args, &input);
        assert!(ours.status.success(), "{}", text(&ours.stderr));
        let theirs = reference(&args, input.as_bytes());
        assert!(theirs.status.success(), "python3: {}", text(&theirs.stderr));
        let (o, t) = (text(&ours.stdout), text(&theirs.stdout));
        assert!(o.lines().count() > lines / 2, "the session mostly answers");
        assert_same_answers(&o, &t, &input);
        // The session really truncated (and was refused after) at least once.
        if limit != "1000" {
            assert!(o.contains("\"truncated\":true"), "T = {limit}");
        }
    }
}

#[test]
fn bad_lines_get_one_error_each_and_change_nothing() {
    let input = "step 0 0 0 0\nfoo\nreset\nreset 1 2\nreset -1\nreset 18446744073709551616\n\
                 reset 0\nstep 0 0 0\nstep 0 0 0 9\nstep a 0 0 0\nquit 1\nstep 1 2 3 4\n";
    let out = jobs(&[], input);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let raw: Vec<&str> = stdout.lines().collect();
    let lines: Vec<Value> = raw
        .iter()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 12);
    for (k, v) in lines.iter().enumerate() {
        let is_error = v.as_object().unwrap().keys().eq(["error"]);
        assert_eq!(is_error, k != 6 && k != 11, "line {k}: {v}");
    }
    assert_eq!(lines[0]["error"], "no episode yet; call reset first");
    // The refusals between did not touch the episode: the worked session's step follows.
    let expected = include_str!("data/jobs-worked-session.jsonl");
    assert_eq!([raw[6], raw[11]].join("\n") + "\n", expected);
}

#[test]
fn answers_each_line_before_reading_the_next() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_fairgne"))
        .args(["env", "replay", "--env", "jobs"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut input = child.stdin.take().unwrap();
    let mut output = BufReader::new(child.stdout.take().unwrap());
    for (k, cmd) in ["reset 7", "step 0 1 2 3", "nonsense", "step 4 4 4 4"]
        .iter()
        .enumerate()
    {
        writeln!(input, "{cmd}").unwrap();
        input.flush().unwrap();
        // Blocks until the answer comes: with stdin still open, only a flush delivers it.
        let mut line = String::new();
        output.read_line(&mut line).unwrap();
        let v: Value = serde_json::from_str(&line).unwrap();
        assert_eq!(v.get("error").is_some(), k == 2, "{cmd}: {line}");
    }
    writeln!(input, "quit").unwrap();
    assert!(child.wait().unwrap().success());
}

#[test]
fn options_and_refused_flags() {
    let out = jobs(&["--no-extras"], "reset 0\n");
    let v: Value = serde_json::from_str(text(&out.stdout).trim()).unwrap();
    assert_eq!(v["obs"][0].as_array().unwrap().len(), 13);
    assert_eq!(v["state"].as_array().unwrap().len(), 10);

    for (args, said) in [
        (
            &["--episode-limit", "0"][..],
            "--episode-limit must be in 1..=1000000, got 0",
        ),
        (&["--team", "equal"][..], "--team is a hospital flag"),
        (&["--render"][..], "--render is a hospital flag"),
    ] {
        let out = jobs(args, "");
        assert!(!out.status.success(), "{args:?}");
        assert!(text(&out.stderr).contains(said), "{}", text(&out.stderr));
    }
    let bin = env!("CARGO_BIN_EXE_fairgne");
    let out = run(bin, &["env", "replay", "--episode-limit", "5"], b"");
    assert!(text(&out.stderr).contains("--episode-limit is for --env jobs"));
}
