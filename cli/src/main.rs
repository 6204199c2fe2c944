//! `fairgne`: the user's entry point.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod certs;
mod config_cmd;
mod env_cmd;
mod experiment;
mod finish;
mod flags;
mod grid;
mod grid_status;
mod launch;
mod paper;
mod plots;
mod report;
mod results_cmd;
mod rundata;
mod slurm;
mod slurm_train;
mod stats;
mod train;

#[derive(Debug, Parser)]
#[command(
    name = "fairgne",
    version,
    about = "Fair-GNE: fairness-constrained multi-agent RL on MARLHospital",
    after_help = "Start here: `fairgne train` (a MAPPO team at τ = 0.85 that keeps its constraint), \
                  `fairgne train --algo qmix --tau 0.7`, `fairgne config list`, `fairgne report RUN`."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Inspect the hospital simulator: replay, random policy, show.
    Env(env_cmd::EnvArgs),
    /// Train a team (default: MAPPO keeping F(w_T) ≥ 0.85; --algo, --tau, --formulation, --set).
    Train(train::TrainArgs),
    /// The recipes and built-in configs: list, show (resolved TOML), check FILE.
    Config(config_cmd::ConfigArgs),
    /// Run a grid of configs × seeds (resumable): experiments/paper-table1.toml, …
    Experiment(experiment::ExperimentArgs),
    /// Tables, statistics and figures of a run folder, a grid folder or a results/ folder.
    Report(report::ReportArgs),
    /// Keeping committed results checkable: rederive their derived fields, compare two runs.
    Results(results_cmd::ResultsArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Env(args) => env_cmd::run(args),
        Command::Train(args) => train::run(args),
        Command::Config(args) => config_cmd::run(args),
        Command::Experiment(args) => experiment::run(args),
        Command::Report(args) => report::run(args),
        Command::Results(args) => results_cmd::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("fairgne: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
