//! `fairgne env ...`: inspect the simulators from the command line.
//!
//! `replay` is the interface other implementations are checked against: for the hospital
//! (the default) JSON episode lines in, JSON lines out, documented in the README; for
//! `--env jobs` the line protocol of jobs.md §15 (`env_cmd/jobs.rs`). Both must stay stable.

mod jobs;

use fairgne_core::range::Range;
use std::fs;
use std::io::{self, BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, N_ACTIONS, N_AGENTS, Scenario, Task, Team, WorkloadMode};
use serde::{Deserialize, Serialize};

#[derive(Debug, Args)]
pub struct EnvArgs {
    #[command(subcommand)]
    command: EnvCommand,
}

#[derive(Debug, Subcommand)]
enum EnvCommand {
    /// Replay episodes read from stdin, one JSON line each: {"actions": [[a0, a1, a2], ...]}.
    /// Writes one JSON line after each reset and one per round on stdout. With --env jobs:
    /// the job-scheduling task's line protocol (`reset SEED`, `step A0 A1 A2 A3`, `quit`;
    /// docs/jobs.md).
    Replay {
        /// Which environment: hospital or jobs
        #[arg(long, value_enum, default_value_t = EnvKind::Hospital)]
        env: EnvKind,
        #[command(flatten)]
        scenario: ScenarioArgs,
        /// Also draw the grid and stacks after each reset and round (on stderr, so stdout
        /// stays JSON lines). Hospital only.
        #[arg(long)]
        render: bool,
        /// Jobs only: the episode limit T, 1..=1000000 [default: 1000]
        #[arg(long, value_name = "N")]
        episode_limit: Option<u64>,
    },
    /// Run a uniformly random masked policy; print success rate, mean return, mean final
    /// JFI and mean length.
    Random {
        #[arg(long, default_value_t = 100, value_name = "N")]
        episodes: u64,
        #[arg(long, default_value_t = 0, value_name = "S")]
        seed: u64,
        #[command(flatten)]
        scenario: ScenarioArgs,
    },
    /// Draw the grid and stacks of the initial state.
    Show {
        #[command(flatten)]
        scenario: ScenarioArgs,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum EnvKind {
    /// MARLHospital (hospital.md)
    Hospital,
    /// FEN's job scheduling (jobs.md)
    Jobs,
}

#[derive(Debug, Args)]
struct ScenarioArgs {
    /// Team: specialists, equal or forced_coop [default: specialists]
    #[arg(long, value_name = "NAME")]
    team: Option<Team>,
    /// Task: rescue_breath or cpr [default: rescue_breath]
    #[arg(long, value_name = "NAME")]
    task: Option<Task>,
    /// Workload counter: progress or actions [default: progress]
    #[arg(long, value_name = "MODE")]
    workload: Option<WorkloadMode>,
    /// Leave the 15 extras out of the observations (obs 58 instead of 73)
    #[arg(long)]
    no_extras: bool,
    /// TOML scenario file (keys: team, task, n_compressions, n_breaths, energy_cost,
    /// energy_recharge, energy_max, episode_limit, extras, workload); flags override it
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

impl ScenarioArgs {
    fn resolve(&self) -> Result<Scenario> {
        let mut sc = match &self.config {
            Some(path) => load_scenario(path)?,
            None => Scenario::default(),
        };
        if let Some(team) = self.team {
            sc.team = team;
        }
        if let Some(task) = self.task {
            sc.task = task;
        }
        if let Some(workload) = self.workload {
            sc.workload = workload;
        }
        if self.no_extras {
            sc.extras = false;
        }
        sc.validate().with_context(|| match &self.config {
            Some(path) => format!("scenario file {}", path.display()),
            None => "scenario".to_owned(),
        })?;
        Ok(sc)
    }
}

/// Reads a TOML scenario; a syntax error, unknown key or bad value is reported as one
/// line naming the file, the line and what is wrong (e.g. "unknown field `teem`").
fn load_scenario(path: &Path) -> Result<Scenario> {
    let text = fs::read_to_string(path)
        .with_context(|| format!("reading scenario file {}", path.display()))?;
    toml::from_str(&text).map_err(|e| {
        let line = e
            .span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
        let msg = e.message().trim().replace('\n', " ");
        match line {
            Some(line) => anyhow::anyhow!("scenario file {} line {line}: {msg}", path.display()),
            None => anyhow::anyhow!("scenario file {}: {msg}", path.display()),
        }
    })
}

pub fn run(args: EnvArgs) -> Result<()> {
    match args.command {
        EnvCommand::Replay {
            env: EnvKind::Hospital,
            scenario,
            render,
            episode_limit,
        } => {
            if episode_limit.is_some() {
                bail!("--episode-limit is for --env jobs; the hospital's is set in --config");
            }
            let sc = scenario.resolve()?;
            let stdin = io::stdin();
            let stdout = io::stdout();
            let result = replay(sc, stdin.lock(), &mut BufWriter::new(stdout.lock()), render);
            quiet_broken_pipe(result)
        }
        EnvCommand::Replay {
            env: EnvKind::Jobs,
            scenario,
            render,
            episode_limit,
        } => {
            let sc = jobs_scenario(&scenario, render, episode_limit)?;
            let stdin = io::stdin();
            let stdout = io::stdout();
            let result = jobs::replay(sc, stdin.lock(), &mut BufWriter::new(stdout.lock()));
            quiet_broken_pipe(result)
        }
        EnvCommand::Random {
            episodes,
            seed,
            scenario,
        } => random(scenario.resolve()?, episodes, seed),
        EnvCommand::Show { scenario } => {
            let sc = scenario.resolve()?;
            let env = Hospital::new(sc)?;
            print!("{}", env.render());
            println!("obs_dim {} state_dim {}", sc.obs_dim(), sc.state_dim());
            Ok(())
        }
    }
}

/// The jobs task's scenario from the flags it has (`--episode-limit`, `--no-extras`);
/// the hospital's own flags are refused by name rather than ignored.
fn jobs_scenario(
    args: &ScenarioArgs,
    render: bool,
    episode_limit: Option<u64>,
) -> Result<fairgne_jobs::Scenario> {
    let hospital_only = [
        ("--team", args.team.is_some()),
        ("--task", args.task.is_some()),
        ("--workload", args.workload.is_some()),
        ("--config", args.config.is_some()),
        ("--render", render),
    ];
    if let Some((flag, _)) = hospital_only.iter().find(|(_, set)| *set) {
        bail!("{flag} is a hospital flag; --env jobs takes --episode-limit and --no-extras");
    }
    let mut sc = fairgne_jobs::Scenario {
        extras: !args.no_extras,
        ..fairgne_jobs::Scenario::default()
    };
    if let Some(limit) = episode_limit {
        let max = fairgne_jobs::Scenario::EPISODE_LIMIT_MAX;
        Range::Ints(1, u64::from(max)).require("--episode-limit", limit)?;
        sc.episode_limit = limit as u32;
    }
    Ok(sc)
}

/// A reader that stops early (`| head`) is not an error of ours.
fn quiet_broken_pipe(result: Result<()>) -> Result<()> {
    match result {
        Err(e) if is_broken_pipe(&e) => Ok(()),
        other => other,
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<io::Error>()
            .is_some_and(|io| io.kind() == io::ErrorKind::BrokenPipe)
    })
}

/// One input line.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EpisodeIn {
    actions: Vec<[usize; N_AGENTS]>,
}

#[derive(Serialize)]
struct ResetOut<'a> {
    episode: u64,
    t: u32,
    obs: &'a [Vec<f32>; N_AGENTS],
    avail: [[u8; N_ACTIONS]; N_AGENTS],
}

#[derive(Serialize)]
struct RoundOut<'a> {
    episode: u64,
    t: u32,
    reward: f64,
    terminated: bool,
    truncated: bool,
    success: bool,
    workloads: [u32; N_AGENTS],
    jfi: f64,
    gini: f64,
    invalid: [u8; N_AGENTS],
    obs: &'a [Vec<f32>; N_AGENTS],
    avail: [[u8; N_ACTIONS]; N_AGENTS],
}

fn observe(env: &Hospital, obs: &mut [Vec<f32>; N_AGENTS]) -> [[u8; N_ACTIONS]; N_AGENTS] {
    for (i, o) in obs.iter_mut().enumerate() {
        env.write_obs(i, o);
    }
    std::array::from_fn(|i| env.avail_actions(i).map(u8::from))
}

/// Replays every episode line of `input`; blank lines are skipped, actions after the
/// episode ended are ignored. Every action index is checked before the episode runs, so
/// an error never leaves half an episode on stdout.
fn replay(sc: Scenario, input: impl BufRead, out: &mut impl Write, render: bool) -> Result<()> {
    let mut env = Hospital::new(sc)?;
    let mut obs: [Vec<f32>; N_AGENTS] = std::array::from_fn(|_| vec![0.0; sc.obs_dim()]);
    let mut episode = 0u64;
    for (idx, line) in input.lines().enumerate() {
        let line_no = idx + 1;
        let line = line.with_context(|| format!("reading stdin line {line_no}"))?;
        if line.trim().is_empty() {
            continue;
        }
        let ep: EpisodeIn = serde_json::from_str(&line).with_context(|| {
            format!("stdin line {line_no}: expected {{\"actions\": [[a0, a1, a2], ...]}}")
        })?;
        for (r, a) in ep.actions.iter().enumerate() {
            if let Some(i) = a.iter().position(|&x| x >= N_ACTIONS) {
                bail!(
                    "stdin line {line_no}: actions[{r}][{i}] = {} is out of range 0..{N_ACTIONS}",
                    a[i]
                );
            }
        }
        env.reset();
        let avail = observe(&env, &mut obs);
        serde_json::to_writer(
            &mut *out,
            &ResetOut {
                episode,
                t: 0,
                obs: &obs,
                avail,
            },
        )?;
        writeln!(out).context("writing stdout")?;
        if render {
            eprintln!("episode {episode} after reset\n{}", env.render());
        }
        for &a in &ep.actions {
            if env.is_done() {
                break;
            }
            let o = env
                .step(a)
                .with_context(|| format!("stdin line {line_no}: round {}", env.t() + 1))?;
            let avail = observe(&env, &mut obs);
            let round = RoundOut {
                episode,
                t: env.t(),
                reward: o.reward,
                terminated: o.terminated,
                truncated: o.truncated,
                success: o.success,
                workloads: o.workloads,
                jfi: o.jfi,
                gini: o.gini,
                invalid: o.invalid.map(u8::from),
                obs: &obs,
                avail,
            };
            serde_json::to_writer(&mut *out, &round)?;
            writeln!(out).context("writing stdout")?;
            if render {
                eprintln!(
                    "episode {episode} round {} actions {a:?} reward {:.4}\n{}",
                    env.t(),
                    o.reward,
                    env.render()
                );
            }
        }
        out.flush().context("writing stdout")?;
        episode += 1;
    }
    out.flush().context("writing stdout")?;
    Ok(())
}

/// Summary of a random-policy run (also what the CLI tests read back).
#[derive(Debug, Clone, Copy, PartialEq)]
struct RandomSummary {
    success_rate: f64,
    mean_return: f64,
    mean_jfi: f64,
    mean_length: f64,
}

fn random_policy(sc: Scenario, episodes: u64, seed: u64) -> Result<RandomSummary> {
    Range::AtLeast(1).require("--episodes", episodes)?;
    let mut env = Hospital::new(sc)?;
    let mut rng = Rng::seed_from_u64(seed);
    let (mut successes, mut ret, mut jfi, mut len) = (0u64, 0.0, 0.0, 0u64);
    for _ in 0..episodes {
        env.reset();
        loop {
            let mut a = [0usize; N_AGENTS];
            for (i, slot) in a.iter_mut().enumerate() {
                // noop is always available, so there is always a choice.
                *slot = rng.choose_set(&env.avail_actions(i)).unwrap_or(0);
            }
            let o = env.step(a)?;
            ret += o.reward;
            if o.done() {
                successes += u64::from(o.success);
                jfi += o.jfi;
                len += u64::from(env.t());
                break;
            }
        }
    }
    let n = episodes as f64;
    Ok(RandomSummary {
        success_rate: successes as f64 / n,
        mean_return: ret / n,
        mean_jfi: jfi / n,
        mean_length: len as f64 / n,
    })
}

fn random(sc: Scenario, episodes: u64, seed: u64) -> Result<()> {
    let s = random_policy(sc, episodes, seed)?;
    println!(
        "random masked policy: episodes {episodes} seed {seed} team {} task {} workload {}",
        sc.team, sc.task, sc.workload
    );
    println!("success_rate {:.4}", s.success_rate);
    println!("mean_return {:.4}", s.mean_return);
    println!("mean_jfi {:.4}", s.mean_jfi);
    println!("mean_length {:.2}", s.mean_length);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_policy_is_seeded_and_sane() {
        let sc = Scenario::default();
        let a = random_policy(sc, 50, 7).unwrap();
        assert_eq!(a, random_policy(sc, 50, 7).unwrap());
        // The seed drives the policy: another seed, other episodes.
        assert_ne!(a, random_policy(sc, 50, 8).unwrap());
        let limit = f64::from(sc.episode_limit);
        assert!(a.mean_length >= 1.0 && a.mean_length <= limit, "{a:?}");
        assert!(a.mean_jfi >= 1.0 / 3.0 - 1e-12 && a.mean_jfi <= 1.0);
        let e = random_policy(sc, 0, 7).unwrap_err().to_string();
        assert_eq!(e, "--episodes must be at least 1, got 0");
    }

    #[test]
    fn replay_skips_blank_lines_and_names_bad_ones() {
        let input = "{\"actions\": [[0, 0, 0]]}\n\n{\"actions\": [[0, 0]]}\n";
        let mut out = Vec::new();
        let err = replay(Scenario::default(), input.as_bytes(), &mut out, false).unwrap_err();
        assert!(format!("{err:#}").contains("stdin line 3"), "{err:#}");
        // The first episode was written in full: reset line and one round.
        assert_eq!(String::from_utf8(out).unwrap().lines().count(), 2);
    }
}
