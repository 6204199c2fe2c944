//! fairgne learner: EPyMARL's QMIX (hand-written forward/backward), the
//! episode replay buffer with reward shaping at sample time, and the
//! in-process Fair-GNE training loop (evaluation, metrics, checkpoints).

pub mod adam;
pub mod checkpoint;
pub mod config;
pub mod learner;
pub mod qmix;
pub mod replay;
pub mod run;
pub mod tensorboard;
pub mod trainer;

#[cfg(test)]
mod qmix_tests;
#[cfg(test)]
mod reference;
#[cfg(test)]
mod run_tests;

use std::path::PathBuf;

/// What in-process training can fail with.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    #[error("dual controller: {0}")]
    Dual(#[from] fairgne_core::dual::DualError),
    #[error("simulator: {0}")]
    Hospital(#[from] fairgne_hospital::HospitalError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("run folder {} already holds a run; pass --resume to continue it or choose another --run-dir", .0.display())]
    RunDirInUse(PathBuf),
}
