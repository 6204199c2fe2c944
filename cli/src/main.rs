//! `fairgne`: the user's entry point.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod certs;
mod env_cmd;
mod experiment;
mod grid;
mod grid_status;
mod launch;
mod paper;
mod plots;
mod report;
mod rundata;
mod slurm;
mod slurm_train;
mod stats;
mod train;

#[derive(Debug, Parser)]
#[command(
    name = "fairgne",
    version,
    about = "Fair-GNE: fairness-constrained multi-agent RL on MARLHospital"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Inspect the hospital simulator: replay, random policy, show.
    Env(env_cmd::EnvArgs),
    /// Train a team (Fair-GNE by default).
    Train(train::TrainArgs),
    /// Run a grid of configs × seeds (resumable): experiments/paper-table1.toml, …
    Experiment(experiment::ExperimentArgs),
    /// Tables, statistics and figures of an experiment folder.
    Report(report::ReportArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Env(args) => env_cmd::run(args),
        Command::Train(args) => train::run(args),
        Command::Experiment(args) => experiment::run(args),
        Command::Report(args) => report::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("fairgne: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
