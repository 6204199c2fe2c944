//! fairgne learner: the in-process Fair-GNE training loop over the algorithms of
//! `fairgne-algorithms` (one [`algorithm::Algorithm`] per run: QMIX or MAPPO/IPPO), its
//! evaluation and metrics, checkpoints, TensorBoard, and the run folder both modes write.

pub mod algorithm;
pub mod checkpoint;
pub mod progress;
pub mod run;
pub mod tensorboard;
pub mod trainer;

// The algorithms under the paths they had when they lived here.
pub use fairgne_algorithms::{
    adam, mixer, ppo, ppo_learner, qmix, qmix_learner, recurrent, replay,
};

#[cfg(test)]
mod run_tests;

use std::path::PathBuf;

/// What in-process training can fail with. Each message already holds the inner
/// error's text, so no variant also reports it as `source()` (which would print it twice
/// in an error chain: "X: X").
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] fairgne_config::ConfigError),
    #[error("dual controller: {0}")]
    Dual(fairgne_core::dual::DualError),
    #[error("simulator: {0}")]
    Hospital(fairgne_hospital::HospitalError),
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("run folder {} already holds a run; pass --resume to continue it or choose another --run-dir", .0.display())]
    RunDirInUse(PathBuf),
    #[error("{} holds no checkpoint to resume", .0.display())]
    NoCheckpoint(PathBuf),
    #[error("a fresh run in {} needs a config", .0.display())]
    NoConfig(PathBuf),
}

impl From<fairgne_core::dual::DualError> for TrainError {
    fn from(e: fairgne_core::dual::DualError) -> Self {
        TrainError::Dual(e)
    }
}

impl From<fairgne_hospital::HospitalError> for TrainError {
    fn from(e: fairgne_hospital::HospitalError) -> Self {
        TrainError::Hospital(e)
    }
}
