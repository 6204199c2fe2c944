//! `fairgne-dual-coordinator`: the shared multiplier λ as a gRPC service.
//!
//! Settings come from flags, their `FAIRGNE_COORD_*` environment variables, an optional
//! TOML file (`--config`), and the defaults, in that order of precedence (`settings`). On
//! start it prints one line `listening on ADDR` on stdout (logs go to stderr), so a caller
//! that asked for port 0 can find the port; `--addr-file` writes the same address to a file.
//! `server::run` serves until SIGINT or SIGTERM.

mod dedup;
mod invariants;
mod metrics;
mod server;
mod service;
mod settings;
mod state;
mod store;

use std::process::ExitCode;

use clap::Parser;
use fairgne_core::shutdown::{SecondSignal, Shutdown};

use crate::settings::{Cli, Settings};

fn main() -> ExitCode {
    let cli = Cli::parse();
    let settings = match Settings::resolve(cli) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("fairgne-dual-coordinator: error: {e:#}");
            return ExitCode::from(2);
        }
    };
    fairgne_service::log::init(settings.log_format);
    let stop = Shutdown::new();
    if let Err(e) = stop.install_signal_handlers(SecondSignal::ExitNow) {
        eprintln!("fairgne-dual-coordinator: error: installing the signal handlers: {e}");
        return ExitCode::FAILURE;
    }
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("fairgne-dual-coordinator: error: starting the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match rt.block_on(server::run(settings, stop)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = format!("{e:#}"), "exiting");
            eprintln!("fairgne-dual-coordinator: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
