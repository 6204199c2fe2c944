//! `fairgne env replay --env jobs`: the job-scheduling task's reference interface
//! (`shared/design/jobs.md` §15), the line protocol other implementations are checked
//! against step for step. Commands `reset SEED`, `step A0 A1 A2 A3`, `quit`; one JSON line
//! out per command, flushed before the next line is read; a bad line gets
//! `{"error":"…"}` and leaves the environment as it was.
//!
//! Readings of §15 where it leaves room:
//! - White space is ASCII space and tab between tokens (runs count as one separator, as
//!   Python's `split()`), plus CR and LF at either end. Other characters, other Unicode
//!   spaces included, belong to a token.
//! - A line that is not UTF-8 is a bad line: it gets an error and reading goes on.
//! - `quit` with arguments is "a wrong number of arguments" (an error line), not a quit.
//! - Commands are case-sensitive (`RESET` is unknown).
//! - Stepping a truncated episode with bad actions reports the bad actions first (the
//!   line is refused as malformed before the environment is asked).

use std::io::{BufRead, Write};

use anyhow::{Context, Result};
use fairgne_jobs::{EpisodeMetrics, Jobs, N_ACTIONS, N_AGENTS, Scenario, StepOutcome};
use serde::Serialize;

/// One success line, keys in §15's order.
#[derive(Serialize)]
struct Line<'a> {
    event: &'static str,
    t: u32,
    positions: [[u8; 2]; N_AGENTS],
    resource: [u8; 2],
    occupant: i64,
    moved: [bool; N_AGENTS],
    rewards: [f64; N_AGENTS],
    team_reward: f64,
    obs: [&'a [f64]; N_AGENTS],
    state: &'a [f64],
    avail: [[u8; N_ACTIONS]; N_AGENTS],
    workloads: [u32; N_AGENTS],
    utilization: f64,
    jfi: f64,
    cv: f64,
    terminated: bool,
    truncated: bool,
    episode: Option<Episode>,
}

/// The `episode` object of the truncating step (§11), keys in §15's order.
#[derive(Serialize)]
struct Episode {
    length: u32,
    utilization: f64,
    utilities: [f64; N_AGENTS],
    min_utility: f64,
    max_utility: f64,
    cv: f64,
    jfi: f64,
}

impl From<EpisodeMetrics> for Episode {
    fn from(m: EpisodeMetrics) -> Self {
        Self {
            length: m.length,
            utilization: m.utilization,
            utilities: m.utilities,
            min_utility: m.min_utility,
            max_utility: m.max_utility,
            cv: m.cv,
            jfi: m.jfi,
        }
    }
}

fn line(event: &'static str, o: &StepOutcome) -> String {
    let out = Line {
        event,
        t: o.t,
        positions: o.positions.map(|p| [p.x, p.y]),
        resource: [o.resource.x, o.resource.y],
        occupant: o.occupant.map_or(-1, |i| i as i64),
        moved: o.moved,
        rewards: o.rewards,
        team_reward: o.team_reward,
        obs: std::array::from_fn(|i| o.obs(i)),
        state: o.state(),
        avail: o.avail.map(|a| a.map(u8::from)),
        workloads: o.workloads,
        utilization: o.utilization,
        jfi: o.jfi,
        cv: o.cv,
        terminated: o.terminated,
        truncated: o.truncated,
        episode: o.episode.map(Episode::from),
    };
    // serde_json writes floats by ryu: the shortest decimal that reads back, "0.0" style.
    serde_json::to_string(&out).expect("a line of numbers serialises")
}

fn error_line(message: &str) -> String {
    serde_json::json!({ "error": message }).to_string()
}

enum Command {
    Reset(u64),
    Step([usize; N_AGENTS]),
    Quit,
}

/// One input line: `Ok(None)` for blank and comment lines, `Err` for a bad one.
fn parse(line: &str) -> Result<Option<Command>, String> {
    let line = line.trim_matches([' ', '\t', '\r', '\n']);
    let mut tokens = line.split([' ', '\t']).filter(|t| !t.is_empty());
    let Some(name) = tokens.next() else {
        return Ok(None);
    };
    if name.starts_with('#') {
        return Ok(None);
    }
    let args: Vec<&str> = tokens.collect();
    let arity = |n: usize, usage: &str| {
        if args.len() == n {
            Ok(())
        } else {
            Err(format!(
                "wrong number of arguments: `{usage}` takes {n}, got {}",
                args.len()
            ))
        }
    };
    match name {
        "reset" => {
            arity(1, "reset SEED")?;
            parse_seed(args[0]).map(|s| Some(Command::Reset(s)))
        }
        "step" => {
            arity(N_AGENTS, "step A0 A1 A2 A3")?;
            let mut a = [0; N_AGENTS];
            for (i, (slot, tok)) in a.iter_mut().zip(&args).enumerate() {
                *slot = parse_action(tok)
                    .ok_or_else(|| format!("action A{i} `{tok}` is not one of 0, 1, 2, 3, 4"))?;
            }
            Ok(Some(Command::Step(a)))
        }
        "quit" => arity(0, "quit").map(|()| Some(Command::Quit)),
        other => Err(format!(
            "unknown command `{other}`; expected reset, step or quit"
        )),
    }
}

/// ASCII decimal digits only (leading zeros allowed), below 2^64; no sign, no spaces.
fn parse_seed(s: &str) -> Result<u64, String> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("seed `{s}` is not ASCII decimal digits"));
    }
    s.bytes()
        .try_fold(0u64, |acc, b| {
            acc.checked_mul(10)?.checked_add(u64::from(b - b'0'))
        })
        .ok_or_else(|| format!("seed {s} is too large (it must be below 2^64)"))
}

/// Exactly one character of `0`..`4`.
fn parse_action(tok: &str) -> Option<usize> {
    match tok.as_bytes() {
        [b @ b'0'..=b'4'] => Some(usize::from(b - b'0')),
        _ => None,
    }
}

/// The reply to one line: `None` for no output (blank, comment), `Some(Err(()))` to quit.
fn reply(env: &mut Jobs, line: &[u8]) -> Option<Result<String, ()>> {
    let Ok(text) = std::str::from_utf8(line) else {
        return Some(Ok(error_line("the line is not UTF-8")));
    };
    let out = match parse(text) {
        Ok(None) => return None,
        Ok(Some(Command::Quit)) => return Some(Err(())),
        Ok(Some(Command::Reset(seed))) => line_of("reset", Ok(env.reset(seed))),
        Ok(Some(Command::Step(a))) => line_of("step", env.step(&a).map_err(|e| e.to_string())),
        Err(message) => error_line(&message),
    };
    Some(Ok(out))
}

fn line_of(event: &'static str, o: Result<StepOutcome, String>) -> String {
    match o {
        Ok(o) => line(event, &o),
        Err(message) => error_line(&message),
    }
}

/// Speaks the protocol on `input`/`out` until `quit` or the end of input.
pub(super) fn replay(sc: Scenario, mut input: impl BufRead, out: &mut impl Write) -> Result<()> {
    let mut env = Jobs::new(sc)?;
    let mut buf = Vec::new();
    loop {
        buf.clear();
        let n = input.read_until(b'\n', &mut buf).context("reading stdin")?;
        if n == 0 {
            return Ok(());
        }
        match reply(&mut env, &buf) {
            None => continue,
            Some(Err(())) => return Ok(()),
            Some(Ok(text)) => {
                writeln!(out, "{text}").context("writing stdout")?;
                // A driver runs two implementations in lock step: each answer goes out
                // before the next line is read.
                out.flush().context("writing stdout")?;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session(input: &str) -> Vec<String> {
        let mut out = Vec::new();
        replay(Scenario::default(), input.as_bytes(), &mut out).unwrap();
        String::from_utf8(out)
            .unwrap()
            .lines()
            .map(str::to_owned)
            .collect()
    }

    #[test]
    fn blank_comment_and_quit_lines_say_nothing() {
        let lines = session("\n  \t\r\n# reset 0\n   #x\nreset 0\r\nquit\nreset 1\n");
        assert_eq!(lines.len(), 1);
        assert!(lines[0].starts_with("{\"event\":\"reset\",\"t\":0,"));
    }

    #[test]
    fn seeds_and_actions_are_strict() {
        assert_eq!(parse_seed("0018446744073709551615"), Ok(u64::MAX));
        assert!(parse_seed("18446744073709551616").is_err());
        for bad in ["+1", "-1", "1e3", "0x10", "١", ""] {
            assert!(parse_seed(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_action("4"), Some(4));
        for bad in ["5", "00", "+1", "a", ""] {
            assert_eq!(parse_action(bad), None, "{bad}");
        }
    }

    #[test]
    fn every_bad_line_gets_one_error_and_changes_nothing() {
        let bad = [
            "step 0 0 0 0", // before the first reset
            "jump",         // unknown command
            "RESET 0",      // commands are case-sensitive
            "reset",        // arity
            "reset 1 2",    // arity
            "reset -1",     // malformed seed
            "reset 18446744073709551616",
            "step 0 0 0",    // arity
            "step 0 0 0 5",  // action out of range
            "step 0 0 0 00", // one character only
            "quit now",      // arity
            "step 0 0 0 0",  // the refused resets started nothing
        ];
        let lines = session(&bad.join("\n"));
        assert_eq!(lines.len(), bad.len());
        for (l, input) in lines.iter().zip(bad) {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
            assert_eq!(keys, ["error"], "{input}: {l}");
        }
        assert!(lines[0].contains("reset first"), "{}", lines[0]);
        assert!(lines[bad.len() - 1].contains("reset first"));
    }

    #[test]
    fn a_line_that_is_not_utf8_is_a_bad_line() {
        let mut out = Vec::new();
        let input: &[u8] = b"reset 0
step \xff 0 0 0
step 0 0 0 0";
        replay(Scenario::default(), input, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "the last line needs no newline");
        assert_eq!(lines[1], "{\"error\":\"the line is not UTF-8\"}");
        assert!(lines[2].starts_with("{\"event\":\"step\",\"t\":1,"));
    }
}
